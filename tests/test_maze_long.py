"""benchmarks/maze_long.py: the long maze table from its records, on hand-computed numbers."""

import sys

from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import maze_long


def record(method, seed, scores, warned_at=None):
    return {
        "maze": "maze2d-umaze-local", "method": method, "seed": seed, "scores": scores,
        "iterations": [5000 * (i + 1) for i in range(len(scores))], "mean_raw_target": 10.0 * seed,
        "target_outside_fraction": 0.0, "warned_at": warned_at, "diverged": False,
    }  # fmt: skip


def test_best_and_last_three_per_method_and_the_improvement_probability(capsys):
    records = [
        record("DWM-TD3BC", 1, [10.0, 90.0, 40.0, 50.0, 60.0]),  # best 90, last three 50
        record("DWM-TD3BC", 2, [20.0, 70.0, 60.0, 70.0, 80.0], warned_at=5000),  # 80, 70
        record("TD3+BC", 1, [0.0, 5.0, 10.0, 20.0, 30.0]),  # 30, 20
        record("TD3+BC", 2, [0.0, 5.0, 20.0, 30.0, 40.0]),  # 40, 30
    ]
    maze_long.print_table(records)
    printed = capsys.readouterr().out
    assert (
        "| maze2d-umaze-local | DWM-TD3BC | 85.0 ± 5.0 | 60.0 ± 10.0 | 15.0 (0.00%; 1/2, 0/2) | 2 "
        "| 36 |  |" in printed
    )
    twin_row = (
        "| maze2d-umaze-local | TD3+BC | 35.0 ± 5.0 | 25.0 ± 5.0 | 15.0 (0.00%; 0/2, 0/2) | 2 "
    )
    assert twin_row + "| 5 | 99 / 29 |" in printed
    # every DWM run's last three above every TD3+BC run's: P(DWM-TD3BC > TD3+BC) = 1
    assert "P(DWM-TD3BC > TD3+BC) = 1.00" in printed
    assert "DWM-IQL against" not in printed  # no runs of it: no line


def test_the_whole_run_cost_of_the_dwm_runs_against_their_twins(capsys):
    """Printed once a maze has every method's runs: wall and CPU time summed per side."""
    records = []
    for method, wall, cache in (("DWM-TD3BC", 300, "sampled"), ("DWM-IQL", 200, "loaded"),
                                ("TD3+BC", 150, None), ("IQL", 100, None)):  # fmt: skip
        for seed in (1, 2):
            entry = record(method, seed, [1.0, 2.0, 3.0]) | {
                "wall_time_s": wall,
                "cpu_time_s": wall,
            }
            source = "sampled" if cache == "sampled" and seed == 1 else "loaded"
            entry["rollout_cache"] = {"seconds": 90.0, "source": source} if cache else None
            records.append(entry)
    maze_long.print_table(records)
    printed = capsys.readouterr().out
    for unit in ("wall_time_s", "cpu_time_s"):  # (2 * 300 + 2 * 200) / (2 * 150 + 2 * 100) = 2.00
        assert (f"maze2d-umaze-local: DWM-TD3BC + DWM-IQL, 2 seeds each, cost 2.00x TD3+BC + IQL "
                f"in {unit} (the shared cache sampled in 90 s)") in printed  # fmt: skip
    records[0]["rollout_cache"]["source"] = "loaded"  # sampled by a run that was not recorded
    maze_long.print_table(records)
    assert "(its cache sampled by a run not recorded: not in the ratio)" in capsys.readouterr().out
    maze_long.print_table(records[:-1])  # one run short: no cost line
    assert "cost" not in capsys.readouterr().out


def test_dd_has_its_row_without_a_critic(capsys):
    dd = record("DD", 1, [1.0, 3.0, 2.0]) | {"mean_raw_target": None, "warned_at": None}
    maze_long.print_table([dd])
    assert "| maze2d-umaze-local | DD | 3.0 ± 0.0 | 2.0 ± 0.0 | (no critic) | 1 | 40 |  |" in (
        capsys.readouterr().out
    )


def test_each_arm_against_its_twin_and_each_method_at_its_best_setting(capsys):
    """An alpha arm is held against the model-free run at its alpha, a DWM-IQL arm against IQL; at
    each one's best, the arm with the best mean of the last three among those with every seed."""
    records = [
        record("DWM-TD3BC", 1, [0.0, 10.0, 20.0, 30.0]),  # last three 20
        record("DWM-TD3BC alpha 10", 1, [0.0, 60.0, 70.0, 80.0]),  # 70
        record("TD3+BC", 1, [0.0, 40.0, 50.0, 60.0]),  # 50
        record("TD3+BC alpha 10", 1, [0.0, 0.0, 0.0, 0.0]),  # 0
        record("DWM-IQL lambda 1", 1, [0.0, 1.0, 2.0, 3.0]),  # 2
        record("IQL", 1, [0.0, 4.0, 5.0, 6.0]),  # 5
    ]
    records += [r | {"seed": 2} for r in records]
    records.append(record("TD3+BC alpha 5", 1, [0.0, 90.0, 90.0, 90.0]))  # 90, one seed of two
    maze_long.print_table(records)
    maze_long.print_best_settings(records)
    printed = capsys.readouterr().out
    assert "P(DWM-TD3BC alpha 10 > TD3+BC alpha 10) = 1.00" in printed
    assert "P(DWM-IQL lambda 1 > IQL) = 0.00" in printed
    assert (
        "maze2d-umaze-local: each at its best setting, DWM-TD3BC alpha 10 70.0 ± 0.0 against "
        "TD3+BC 50.0 ± 0.0 (last three): +20.0"
    ) in printed
    assert (
        "maze2d-umaze-local: each at its best setting, DWM-IQL lambda 1 2.0 ± 0.0 against "
        "IQL 5.0 ± 0.0 (last three): -3.0"
    ) in printed

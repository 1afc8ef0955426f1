"""benchmarks/horizon_report.py: the long-horizon study's table, the paper's gain and the figure, from
hand-made records whose numbers are known."""

import json

from conftest import run_script


def record(method: str, horizon, seed: int, last_three: float) -> dict:
    """A run whose evaluations end in three of `last_three` after a best of last_three + 10."""
    scores = [0.0, last_three + 10, last_three, last_three, last_three]
    evaluations = [{"iteration": 2000 * (i + 1), "normalized_mean": s, "return_mean": s}
                   for i, s in enumerate(scores)]  # fmt: skip
    cache = {"source": "sampled" if (method, horizon, seed) == ("DWM-TD3BC", 1, 1) else "loaded",
             "seconds": 30.0} if method.startswith("DWM") else None  # fmt: skip
    return {"dataset": "walker2d-medium-local", "method": method, "horizon": horizon, "seed": seed,
            "evaluations": evaluations, "mean_raw_target": 100.0 * seed, "target_outside_fraction": 0.0,
            "warned_at": 4000 if seed == 2 and method == "OneStep-TD3BC" else None,
            "diverged": False, "iterations_per_second": 50.0, "rollout_cache": cache,
            "wall_time_s": 60, "cpu_time_s": 55, "command": "..."}  # fmt: skip


def test_the_report_gives_the_table_the_gain_at_the_best_h_and_the_figure(tmp_path):
    lasts = {("DWM-TD3BC", 1): (10, 20), ("DWM-TD3BC", 3): (30, 40),  # best H 3: 35
             ("DWM-TD3BC", 31): (40, 50),  # best H up to 31: 45
             ("OneStep-TD3BC", 1): (20, 30), ("OneStep-TD3BC", 3): (5, 15),  # best H 1: 25
             ("TD3BC", None): (12, 14)}  # fmt: skip
    folder = tmp_path / "records"
    folder.mkdir()
    for (method, horizon), values in lasts.items():
        for seed, value in enumerate(values, 1):
            path = folder / f"walker2d-medium-local__{method}__H{horizon}__seed{seed}.json"
            path.write_text(json.dumps(record(method, horizon, seed, value)))
    figure = tmp_path / "figure.png"
    result = run_script("benchmarks/horizon_report.py", "--records", folder, "--figure", figure)
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "12 runs recorded" in out
    # best (the last three + 10) and last three, mean ± std over the two seeds; the paper's H = 3
    assert (
        "| walker2d-medium-local | DWM-TD3BC | 3 | 45.0 ± 5.0 | 35.0 ± 5.0 | 150.0 | 0.00% | 0/2, 0/2 | 2 | 74 |"
        in out
    )
    assert (
        "| walker2d-medium-local | OneStep-TD3BC | 1 | 35.0 ± 5.0 | 25.0 ± 5.0 | 150.0 | 0.00% | 1/2, 0/2 | 2 |  |"
        in out
    )
    assert "| walker2d-medium-local | TD3BC | - | 23.0 ± 1.0 | 13.0 ± 1.0 |" in out
    # each side at its best H, the paper's way: 45 / 25 - 1 and, up to H = 7 (the paper's range), 35 / 25 - 1
    assert (
        "best H up to 31 (walker2d-medium-local TD3BC; 2 and 2 seeds, last three): 45.0 against 25.0, +80% ["
        in out
    )
    assert (
        "best H up to 7 (walker2d-medium-local TD3BC; 2 and 2 seeds, last three): 35.0 against 25.0, +40% ["
        in out
    )
    # H = 31 (45) against H = 1 (15) and the best H (31 itself); OneStep-TD3BC has no H = 31
    assert "| walker2d-medium-local | DWM-TD3BC | 15.0 | 45.0 (H 31) | 45.0 | +30.0 [" in out
    assert "] | 0 (the best) |" in out and "| OneStep-TD3BC | 25.0 |" not in out
    assert (
        "| walker2d-medium-local | DWM-TD3BC | 1 | 50.0 | 55 | sampled in 30 s, loaded 1x |" in out
    )
    assert figure.stat().st_size > 10_000

"""benchmarks/grid_cost.py: a probe's numbers multiplied out to a grid, on hand-computed values."""

import json
import runpy

from conftest import ROOT

grid_cost = runpy.run_path(str(ROOT / "benchmarks" / "grid_cost.py"))


def write_probe(folder, **results):
    """A probe's run folder with its results.json, as the scripts write it."""
    (folder / "run").mkdir()
    (folder / "run" / "results.json").write_text(json.dumps(results))


def test_an_rl_probe_becomes_a_task_cost(tmp_path):
    # 50 iterations at 10 it/s (5 s), a 30 s cache, one 25 s evaluation: wall 60 s
    cache = {"path": "rollout_cache/hopper-a1b2.pt", "source": "sampled", "seconds": 30.0}
    write_probe(tmp_path, iterations_done=50, iterations_per_second=10.0, rollout_cache=cache,
                wall_time_s=60.0)  # fmt: skip
    kind = grid_cost["rl_kind"]("DWM-TD3BC", 12, 36_000, tmp_path, 5_000)
    assert (kind.speed, kind.fixed_s, kind.evaluation_s, kind.evaluations) == (
        10.0,
        30.0,
        25.0,
        8,
    )  # 36,000 / 5,000
    assert abs(kind.hours() - (3_600 + 30 + 8 * 25) / 3_600) < 1e-12  # one run: 1.064 hours


def test_a_model_probe_speed_is_its_last_progress_line():
    output = "iteration 10/20 | 3.5 it/s | loss 0.1\niteration 20/20 | 4.25 it/s | loss 0.05 | eta 0 min\n"
    assert grid_cost["model_speed"](output) == 4.25
    kind = grid_cost["Kind"]("DWM", 9, 2_000_000, 4.25)
    assert abs(kind.hours() - 2_000_000 / 4.25 / 3_600) < 1e-9


def test_a_da_probe_counts_its_sampling_once_not_per_evaluation(tmp_path):
    # data_augmentation.py: 40 s to load the model and sample, 50 iterations at 25 it/s (2 s), one
    # 8 s evaluation: wall 50 s
    write_probe(tmp_path, iterations_done=50, iterations_per_second=25.0, model_s=40.0,
                wall_time_s=50.0)  # fmt: skip
    kind = grid_cost["rl_kind"]("DA-IQL", 6, 10_000, tmp_path, 2_000)
    assert (kind.fixed_s, kind.evaluation_s, kind.evaluations) == (40.0, 8.0, 5)
    assert abs(kind.hours() - (400 + 40 + 5 * 8) / 3_600) < 1e-12

"""benchmarks/sweep.py: the smoke grid end to end through a real local Ray, resumption, and a failing run."""

import dataclasses
import hashlib
import json
import os
import platform
import runpy
import shutil
import subprocess
import sys

import pytest
import ray
from conftest import ROOT

# One worker runs this file's tests in order (they share the smoke sweep); Ray starts its workers at
# nice 15, which starves them beside the other test worker: here they run at the suite's priority.
pytestmark = pytest.mark.xdist_group("ray")
RAY_ENV = {"RAY_worker_niceness": "0"}


def run_sweep(output_dir, *flags):
    command = [
        sys.executable,
        str(ROOT / "benchmarks" / "sweep.py"),
        "--grid",
        "smoke",
        "--output-dir",
        str(output_dir),
    ]
    return subprocess.run(
        [*command, "--num-cpus", "2", *flags], capture_output=True, text=True, cwd=ROOT,
        check=False, env=os.environ | RAY_ENV,
    )  # fmt: skip


@pytest.fixture(scope="module")
def smoke_sweep(tmp_path_factory):
    output_dir = tmp_path_factory.mktemp("sweep")
    return output_dir, run_sweep(output_dir)


def test_the_smoke_grid_runs_models_then_rl_runs(smoke_sweep):
    output_dir, result = smoke_sweep
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "sweep smoke: 12 of 12 tasks complete" in result.stdout
    lines = [line for line in result.stdout.splitlines() if line.startswith("[")]
    order = [line.split(": ", 1)[1].split(" (")[0] for line in lines]
    # every RL run finished after the model it needs
    assert order.index("hopper-medium-local DWM") < order.index(
        "hopper-medium-local DWM-TD3BC H3 seed 1"
    )
    assert order.index("hopper-medium-local one-step model") < order.index(
        "hopper-medium-local OneStep-IQL H2 seed 1"
    )
    assert order.index("hopper-medium-local Transformer") < order.index(
        "hopper-medium-local T-TD3BC H2 seed 1"
    )
    assert order.index("hopper-medium-local transition model") < order.index(
        "hopper-medium-local DA-IQL default seed 1"
    )
    for method in ("DWM-IQL(R)", "DWM-IQL-nolambda"):
        assert order.index("hopper-medium-local DWM") < order.index(
            f"hopper-medium-local {method} H2 seed 1"
        )
    data = output_dir / "hopper-medium-local"
    for model in ("dwm-T4.pt", "onestep.pt", "transformer-T4.pt", "da.pt"):
        assert (data / "models" / model).exists()
    runs = (
        "DWM-TD3BC/H3/seed1",
        "OneStep-IQL/H2/seed1",
        "T-TD3BC/H2/seed1",
        "IQL/model-free/seed1",
    )
    runs += ("DA-IQL/default/seed1", "DWM-IQL(R)/H2/seed1", "DWM-IQL-nolambda/H2/seed1")
    for run in (*runs, "DD/default-rtg/seed1"):
        (results_path,) = (data / run).glob("*/results.json")
        results = json.loads(results_path.read_text())
        assert (
            results["iterations_done"]
            == results["config"]["num_iterations"]
            == (5 if "DD" in run else 20)
        )
    dwm_run = json.loads(next((data / "DWM-TD3BC/H3/seed1").glob("*/results.json")).read_text())
    assert (
        dwm_run["dwm_checkpoint"] == str(data / "models" / "dwm-T4.pt")
        and dwm_run["config"]["horizon"] == 3
    )
    da_run = json.loads(next((data / "DA-IQL/default/seed1").glob("*/results.json")).read_text())
    assert da_run["algorithm"] == "DA-IQL" and da_run["model_checkpoint"] == str(
        data / "models/da.pt"
    )
    baseline = next((data / "DWM-IQL-nolambda/H2/seed1").glob("*/results.json")).read_text()
    assert json.loads(baseline)["config"]["lam"] == 1.0  # the ablation's baseline: no lambda


def test_a_second_call_skips_what_is_complete(smoke_sweep):
    output_dir, _ = smoke_sweep
    result = run_sweep(output_dir)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.count("] skipped: ") == 12 and "] done: " not in result.stdout


def test_a_failed_run_is_reported_and_the_others_go_on(smoke_sweep, monkeypatch):
    output_dir, _ = smoke_sweep
    for name, value in RAY_ENV.items():
        monkeypatch.setenv(name, value)
    sweep = runpy.run_path(str(ROOT / "benchmarks" / "sweep.py"))
    grid = dataclasses.replace(
        sweep["GRIDS"]["smoke"], dwm_horizons=(3, 4)
    )  # H = 4 is not below T = 4
    args = sweep["Args"](grid="smoke", output_dir=str(output_dir))
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        results = {result["name"]: result for result in ray.get(sweep["submit"](grid, args))}
    finally:
        ray.shutdown()
    failed = results.pop("hopper-medium-local DWM-TD3BC H4 seed 1")
    assert (
        failed["status"] == "failed"
        and "error: --horizon 4 must be in [1, T) with T = 4" in failed["log"]
    )
    assert {result["status"] for result in results.values()} == {"skipped"}


def test_the_maze_grids_run_the_paper_s_sparse_reward_methods_on_files_the_loader_knows():
    import train_dwm

    sweep = runpy.run_path(str(ROOT / "benchmarks" / "sweep.py"))
    paper, local = sweep["GRIDS"]["paper-mazes"], sweep["GRIDS"]["local-mazes"]
    for grid in (paper, local):  # the paper's table: DWM-TD3BC, DWM-IQL, TD3+BC, IQL, DD
        assert (grid.dwm_algorithms, grid.model_free) == (("td3bc", "iql"), ("td3bc", "iql"))
        assert grid.decision_diffuser and not grid.onestep_algorithms + grid.transformer_algorithms
    assert all(name in train_dwm.D4RL_FILES for name in paper.datasets) and len(paper.datasets) == 3
    for name in local.datasets:
        path, eval_env = sweep["LOCAL_DATA"][name]
        task = train_dwm.task_of(name, None)
        assert (
            "goal_cell" in train_dwm.TASKS[task] and train_dwm.TASKS[task]["eval_env"] == eval_env
        )
        assert path == f"data/{name}.hdf5"  # the name tools/build_dataset.py writes
    assert (ROOT / sweep["LOCAL_DATA"]["maze2d-umaze-local"][0]).exists()  # shipped


def test_the_protocol_study_s_smallest_form_ships_its_models_shares_one_cache_and_resumes(
    hopper_file, dwm_checkpoint, onestep_checkpoint, tmp_path, monkeypatch
):
    """The protocol grid (issue 54) at its smallest: its six methods on the tiny hopper file with the
    suite's models of it (given to the grid as shipped ones) and tiny budgets, one seed. No model task
    for shipped models, one rollout cache for the DWM runs (the first samples it, the other loads
    it), a record per finished run, and a later sitting (runs/ gone) of two methods only (--methods)
    that skips their recorded runs."""
    for name, value in RAY_ENV.items():
        monkeypatch.setenv(name, value)
    sweep = runpy.run_path(str(ROOT / "benchmarks" / "sweep.py"))
    protocol, smoke = sweep["GRIDS"]["protocol-hopper"], sweep["GRIDS"]["smoke"]
    budgets = (
        protocol.dwm_rl_iterations,
        protocol.onestep_rl_iterations,
        protocol.model_free_iterations,
    )
    assert budgets == (500_000, 200_000, 1_000_000) and protocol.seeds == (1, 2, 3)  # paper App. D
    assert protocol.dwm_horizons == protocol.onestep_horizons == (5,)  # the README's command
    sweep["LOCAL_DATA"]["hopper-tiny-v2"] = (str(hopper_file), "Hopper-v4")
    grid = dataclasses.replace(
        protocol, datasets=("hopper-tiny-v2",), seeds=(1,), futures_per_pair=1,
        dwm_rl_iterations=20, onestep_rl_iterations=20, model_free_iterations=20,
        rl_flags=smoke.rl_flags, record_dir=str(tmp_path / "records"),
        dwm_checkpoints={"hopper-tiny-v2": str(dwm_checkpoint)},
        onestep_checkpoints={"hopper-tiny-v2": str(onestep_checkpoint)},
    )  # fmt: skip
    # a relative --output-dir, as a user gives it (the runs' cwd is the repository, as this test's)
    args = sweep["Args"](grid="smoke", output_dir=os.path.relpath(tmp_path / "runs", ROOT))
    monkeypatch.chdir(ROOT)
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        first = ray.get(sweep["submit"](grid, args))
        shutil.rmtree(tmp_path / "runs")  # a later sitting on another machine: the records stay
        args.methods = ("TD3BC", "IQL")
        again = ray.get(sweep["submit"](grid, args))
    finally:
        ray.shutdown()
    assert [r["status"] for r in first] == ["done"] * 6, [r["log"] for r in first]
    assert not any(r["name"].endswith((" DWM", " model")) for r in first)  # shipped: no task
    assert sorted(r["name"] for r in again) == [f"hopper-tiny-v2 {m} model-free seed 1"
                                                 for m in ("IQL", "TD3BC")]  # fmt: skip
    assert {r["status"] for r in again} == {"skipped"}
    records = {path.name: json.loads(path.read_text()) for path in (tmp_path / "records").iterdir()}
    assert sorted(r["method"] for r in records.values()) == sorted(
        ["DWM-TD3BC", "DWM-IQL", "OneStep-TD3BC", "OneStep-IQL", "TD3BC", "IQL"]
    )
    dwm = [r for r in records.values() if r["method"].startswith("DWM-")]
    assert sorted(r["rollout_cache"]["source"] for r in dwm) == ["loaded", "sampled"]
    shared = {r["rollout_cache"]["bytes"] for r in dwm}.pop()  # the one file's size, in both
    assert [r["rollout_cache"]["bytes"] for r in dwm] == [shared, shared] and shared > 1500 * 4 * 8
    record = records["hopper-tiny-v2__OneStep-TD3BC__H5__seed1.json"]
    assert (record["method"], record["horizon"], record["seed"]) == ("OneStep-TD3BC", 5, 1)
    assert [e["iteration"] for e in record["evaluations"]] == [20]
    assert record["cpu_time_s"] > 0 and record["wall_time_s"] > 0  # the script's clocks
    assert record["command"].startswith("onestep_mve.py --algo td3bc --horizon 5")
    assert record["machine"].startswith(f"{platform.machine()}, {os.cpu_count()} CPUs, torch ")
    assert records["hopper-tiny-v2__TD3BC__model-free__seed1.json"]["horizon"] is None
    tiny = hashlib.sha256(hopper_file.read_bytes()).hexdigest()
    assert {(r["transitions"], r["dataset_sha256"]) for r in records.values()} == {(1500, tiny)}
    assert all(set(r) >= {"mean_raw_target", "target_outside_fraction", "warned_at", "diverged"}
               for r in records.values())  # fmt: skip
    # the report from these records: a partial grid says what is missing
    protocol_report = runpy.run_path(str(ROOT / "benchmarks" / "protocol_report.py"))
    text = protocol_report["report"](list(records.values()), "records")
    assert "partial: 6 of 18 runs; missing DWM-TD3BC seed 2, DWM-TD3BC seed 3," in text
    assert all(f"| {method} | " in text for method in protocol_report["METHODS"])
    assert "| TD3BC | " in text and "The DWM's gain over the one-step model" in text
    assert f"Machine(s) the runs ended on: {record['machine']}." in text
    assert f", {shared / 2**30:.2f} GiB, loaded 0x |" in text  # the cache's size in the cost table
    protocol_report["draw"](protocol_report["cells"](list(records.values())), tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 0


def test_a_study_of_two_files_queues_its_runs_seed_by_seed_behind_every_cache(tmp_path):
    """Ray starts a task whose inputs came late after those that had theirs: so every run after the
    first of each file's cache-sampling runs waits on every cache known when it is queued, and the
    runs go seed by seed, not file by file. Another file's failed cache does not fail a run."""
    sweep = runpy.run_path(str(ROOT / "benchmarks" / "sweep.py"))
    queued = []

    class Queue:  # run_task as submit calls it: the names in order, each with the refs it waits on
        def options(self, **_):
            return self

        def remote(self, name, command, log, done, threads, record, *models):
            queued.append((name, list(models)))
            return name

    sweep["submit"].__globals__["run_task"] = Queue()
    grid = dataclasses.replace(
        sweep["GRIDS"]["local-horizon"], seeds=(1, 2), record_dir=str(tmp_path / "records")
    )
    sweep["submit"](grid, sweep["Args"](grid="local-horizon", output_dir=str(tmp_path / "runs")))
    names = [name for name, _ in queued]
    samplers = [name for name, models in queued if not models]
    assert samplers == [f"{data} DWM-TD3BC H1 seed 1" for data in grid.datasets]
    after = names.index(samplers[1]) + 1
    assert all(models == samplers for _, models in queued[after:]) and len(names) == 88
    assert [name[-1] for name in names] == sorted(name[-1] for name in names)  # seed 1, then 2

    run, log = sweep["run_task"]._function, str(tmp_path / "log.txt")
    failed_cache = {"name": f"{grid.datasets[0]} DWM-TD3BC H1 seed 1", "status": "failed"}
    for data, status in zip(grid.datasets, ("failed", "done")):  # its own file's, another's
        run_name = f"{data} TD3BC model-free seed 1"
        assert run(run_name, ["true"], log, False, 1, None, failed_cache)["status"] == status


def test_a_run_cut_mid_way_goes_on_with_resume_and_a_finished_one_is_skipped(tmp_path):
    """A run folder holding a resume.pt but no finished results.json gets `--resume` on its command
    line; a finished run is skipped; the others start anew."""
    sweep = runpy.run_path(str(ROOT / "benchmarks" / "sweep.py"))
    queued = {}

    class Queue:  # run_task as submit calls it: each run's command line and whether it is done
        def options(self, **_):
            return self

        def remote(self, name, command, log, done, threads, record, *models):
            queued[name] = (command, done)
            return name

    sweep["submit"].__globals__["run_task"] = Queue()
    grid = dataclasses.replace(sweep["GRIDS"]["smoke"], model_free=("td3bc", "iql"))
    runs = tmp_path / "runs" / "hopper-medium-local"
    for method, iterations in (("TD3BC", 10), ("IQL", 40)):  # one cut at 10, one finished
        run_dir = runs / method / "model-free" / "seed1" / f"x__{method.lower()}__1__1"
        run_dir.mkdir(parents=True)
        (run_dir / "resume.pt").touch()
        results = {"iterations_done": iterations, "config": {"num_iterations": 40}}
        (run_dir / "results.json").write_text(json.dumps(results))
    sweep["submit"](grid, sweep["Args"](grid="smoke", output_dir=str(tmp_path / "runs")))
    cut, finished = (queued[f"hopper-medium-local {m} model-free seed 1"] for m in ("TD3BC", "IQL"))
    assert "--resume" in cut[0] and not cut[1]
    assert finished[1]  # skipped
    others = [command for name, (command, _) in queued.items() if "model-free" not in name]
    assert others and not any("--resume" in command for command in others)

    log = runs / "log.txt"  # a resumed run's log keeps what the cut sitting printed
    log.write_text("true\nthe first sitting's output\n")
    assert sweep["run_task"]._function("run", ["echo", "resumed"], str(log), False, 1, None)
    assert log.read_text() == "true\nthe first sitting's output\necho resumed\nresumed\n"

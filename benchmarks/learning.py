"""DWM-TD3BC and DWM-IQL against their model-free twins, over seeds, with the scripts' defaults: does it learn?

Each run goes through the real CLI (`--world-model dwm` with the rollout cache, and `--world-model none`) and
is read back from its results.json and tensorboard: the final score, the mean of the last three evaluations, the
mean raw TD target (before the bound) against the range that the data's returns allow, the share the bound clipped,
when the alarm warned and declared divergence, every logging period's raw mean and share outside, and the critic's
last value at the imagined s_hat_{t+H} against its value on dataset states. A run whose results.json
exists is not run again, so an interrupted benchmark continues where it stopped.

    python benchmarks/learning.py --dataset hopper-medium-local:data/hopper-medium-local.hdf5:Hopper-v4:DWM.pt
"""

import json
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = Path(__file__).resolve().parents[1]
ALGORITHMS = {"td3bc": "dwm_td3bc.py", "iql": "dwm_iql.py"}
DATA_VALUE = {"td3bc": "values/q_data", "iql": "values/v_data"}  # the critic on dataset states
WINDOW_TAGS = ("mean_raw_target", "target_outside_fraction")  # per logging window, before the bound


@dataclass
class Args:
    dataset: tuple[str, ...]
    """NAME:FILE:EVAL_ENV:DWM_CHECKPOINT per dataset"""
    algorithms: tuple[str, ...] = ("td3bc", "iql")
    """which of td3bc, iql"""
    world_models: tuple[str, ...] = ("dwm", "none")
    """`dwm` (Diffusion-MVE) and `none` (the model-free twin), or one of them"""
    seeds: tuple[int, ...] = (1, 2, 3)
    """seeds of every run"""
    num_iterations: int = 20_000
    """RL iterations of every run"""
    eval_every: int = 4_000
    """evaluation period"""
    eval_episodes: int = 10
    """episodes per evaluation"""
    futures_per_pair: int = 4
    """M of the rollout cache of the DWM runs"""
    horizon: int = 5
    """H of the DWM runs"""
    dwm_flags: str = ""
    """further flags of the DWM runs, e.g. "--lam 1 --rtg 0.6" (a tuning grid: one output dir per setting)"""
    target_bound: str = "data"
    """--target-bound of every run: `data` (the scripts' default) or `none` (the paper's plain target)"""
    jobs: int = 2
    """runs side by side, one torch thread each"""
    output_dir: str = "runs/benchmarks/learning"
    """where the runs and the JSON go"""


def completed_run(folder: Path) -> Path | None:
    """The results.json of a run that reached its last iteration (the scripts write one at every evaluation;
    one written before `iterations_done` existed was written at the end)."""
    for path in sorted(folder.glob("*/results.json")):
        results = json.loads(path.read_text())
        if (
            results.get("iterations_done", results["config"]["num_iterations"])
            == results["config"]["num_iterations"]
        ):
            return path
    return None


def run(
    name: str,
    path: str,
    eval_env: str,
    checkpoint: str,
    algorithm: str,
    world_model: str,
    seed: int,
    args: Args,
):
    folder = Path(args.output_dir) / name / f"{algorithm}-{world_model}-{seed}"
    done = completed_run(folder)
    if not done:
        command = [
            sys.executable,
            str(ROOT / ALGORITHMS[algorithm]),
            "--dataset-path",
            path,
            "--eval-env",
            eval_env,
        ]
        command += ["--world-model", world_model, "--seed", str(seed), "--output-dir", str(folder)]
        command += [
            "--num-iterations",
            str(args.num_iterations),
            "--eval-every",
            str(args.eval_every),
        ]
        command += ["--eval-episodes", str(args.eval_episodes), "--target-bound", args.target_bound]
        if world_model == "dwm":
            command += [
                "--checkpoint",
                checkpoint,
                "--futures-per-pair",
                str(args.futures_per_pair),
            ]
            command += ["--horizon", str(args.horizon), *args.dwm_flags.split()]
        folder.mkdir(parents=True, exist_ok=True)
        with (folder / "log.txt").open("w") as log:
            log.write(" ".join(command) + "\n")
            log.flush()
            result = subprocess.run(
                command, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, check=False
            )
        done = completed_run(folder)
        if result.returncode != 0 or not done:
            print(f"FAILED {folder}: see {folder / 'log.txt'}", flush=True)
            return None
    results = json.loads(done.read_text())
    events = EventAccumulator(str(done.parent), size_guidance={"scalars": 0}).Reload()
    last = {tag: events.Scalars(tag)[-1].value for tag in events.Tags()["scalars"]}
    scores = [e["normalized_mean"] for e in results["evaluations"]]
    window = {
        f"window_{tag}": [event.value for event in events.Scalars(f"values/{tag}")]
        for tag in WINDOW_TAGS
    }
    row = {
        "dataset": name, "algorithm": results["algorithm"], "seed": seed, "final": scores[-1],
        "last_three": float(np.mean(scores[-3:])), "evaluations": scores,
        "mean_raw_target": results["mean_raw_target"], "target_outside_fraction": results["target_outside_fraction"],
        "evaluation_mean_raw_targets": [e["mean_raw_target"] for e in results["evaluations"]],
        "evaluation_outside_fractions": [e["target_outside_fraction"] for e in results["evaluations"]],
        "window_iterations": [event.step for event in events.Scalars("values/mean_raw_target")], **window,
        "feasible_target_range": results["feasible_target_range"], "data_return_max": results["data_return_max"],
        "warned_at": results["warned_at"], "diverged_at": results["diverged_at"],
        "bootstrap_value": last.get("values/bootstrap"), "data_value": last.get(DATA_VALUE[algorithm]),
        "iterations_per_second": results["iterations_per_second"],
    }  # fmt: skip
    alarm = f"warned at {row['warned_at']}, diverged at {row['diverged_at']}"
    print(f"{name} {row['algorithm']} seed {seed}: final {row['final']:.1f}, last three {row['last_three']:.1f}, "
          f"mean raw target {row['mean_raw_target']:.1f}, {alarm}", flush=True)  # fmt: skip
    return row


if __name__ == "__main__":
    args = tyro.cli(Args)
    os.environ["OMP_NUM_THREADS"] = "1"
    grid = [
        (*spec.split(":"), algorithm, world_model, seed)
        for spec in args.dataset
        for algorithm in args.algorithms
        for world_model in args.world_models
        for seed in args.seeds
    ]
    if any(len(job) != 7 for job in grid):
        sys.exit("error: --dataset takes NAME:FILE:EVAL_ENV:DWM_CHECKPOINT")
    start = time.time()
    with ThreadPoolExecutor(args.jobs) as pool:
        rows = [row for row in pool.map(lambda job: run(*job, args), grid) if row]
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs, {args.jobs} runs side by side, one torch thread each"
    report = {
        "command": " ".join(sys.argv),
        "machine": machine,
        "wall_time_s": time.time() - start,
        "runs": rows,
    }
    output = Path(args.output_dir) / "learning.json"
    output.write_text(json.dumps(report, indent=2))

    print(f"\n{args.num_iterations} iterations, seeds {list(args.seeds)}, {machine}")
    print(f"{'dataset':<24}{'algorithm':<12}{'final':>14}{'last three':>14}{'raw target':>12}{'clipped':>9}"
          f"{'warned':>8}{'diverged':>10}")  # fmt: skip
    for name, algorithm in dict.fromkeys((r["dataset"], r["algorithm"]) for r in rows):
        group = [r for r in rows if r["dataset"] == name and r["algorithm"] == algorithm]
        final, last_three = [r["final"] for r in group], [r["last_three"] for r in group]
        print(f"{name:<24}{algorithm:<12}{np.mean(final):>8.1f} ± {np.std(final):<4.1f}"
              f"{np.mean(last_three):>8.1f} ± {np.std(last_three):<4.1f}"
              f"{np.mean([r['mean_raw_target'] for r in group]):>12.1f}"
              f"{np.mean([r['target_outside_fraction'] for r in group]):>9.2%}"
              f"{sum(r['warned_at'] is not None for r in group):>6}/{len(group)}"
              f"{sum(r['diverged_at'] is not None for r in group):>8}/{len(group)}")  # fmt: skip
    print(f"wrote {output}")

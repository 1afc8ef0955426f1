"""How fast each DWM variant becomes a world model: held-out per-step prediction error at several iteration counts.

Every variant (what the U-Net predicts, how states are normalized) trains through the real CLI of train_dwm.py
with the small preset's network, 5% of the episodes held out, and is stopped at each of `--checkpoints`:
`train_dwm.py --prediction-error` then samples the same held-out windows (fixed by the dataset and the seed),
and `--resume` continues the run exactly as an uninterrupted one. Prints a table, writes JSON and a PNG.

    python benchmarks/dwm_learning_curve.py --dataset-path data/hopper-medium-local.hdf5 --jobs 2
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

ROOT = Path(__file__).resolve().parents[1]
# name: train_dwm.py flags. "paper" is the paper's choice (noise prediction, CDF states) at the small U-Net.
VARIANTS = {
    "paper (epsilon, cdf)": ["--prediction", "epsilon", "--state-normalizer", "cdf"],
    "x0, cdf": ["--prediction", "x0", "--state-normalizer", "cdf"],
    "v, cdf": ["--prediction", "v", "--state-normalizer", "cdf"],
    "x0, gaussian": ["--prediction", "x0", "--state-normalizer", "gaussian"],
    "epsilon, gaussian": ["--prediction", "epsilon", "--state-normalizer", "gaussian"],
}


@dataclass
class Args:
    dataset_path: str
    """D4RL-format HDF5 file"""
    eval_env: str = "Hopper-v4"
    """gymnasium environment of the data"""
    checkpoints: tuple[int, ...] = (1000, 2500, 5000)
    """iteration counts at which the prediction error is measured"""
    variants: tuple[str, ...] = tuple(VARIANTS)
    """which variants to train"""
    holdout_fraction: float = 0.05
    """episodes kept out of training, whose windows are sampled"""
    prediction_windows: int = 100
    """held-out windows per measurement"""
    jobs: int = 1
    """variants trained side by side (each with one torch thread)"""
    output_dir: str = "runs/benchmarks/dwm_learning_curve"
    """where the DWMs, the JSON and the PNG go (the DWM of variant V is in {output-dir}/{V}/dwm)"""


def run(command: list[str], log: Path) -> None:
    with log.open("a") as out:
        out.write(" ".join(command) + "\n")
        out.flush()
        result = subprocess.run(
            command, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, check=False
        )
    if result.returncode != 0:
        sys.exit(f"error: {' '.join(command)} failed; see {log}")


def learning_curve(name: str, args: Args) -> list[dict]:
    """Train one variant up to each checkpoint in turn and measure its prediction error there."""
    folder = Path(args.output_dir) / name.replace(" ", "").replace(",", "_").replace(
        "(", ""
    ).replace(")", "")
    folder.mkdir(parents=True, exist_ok=True)
    common = [sys.executable, str(ROOT / "train_dwm.py"), "--dataset-path", args.dataset_path]
    common += ["--eval-env", args.eval_env, "--output-dir", str(folder)]
    points, train_s = [], 0.0
    for i, iterations in enumerate(args.checkpoints):
        training = [
            "--preset",
            "small",
            *VARIANTS[name],
            "--holdout-fraction",
            str(args.holdout_fraction),
        ]
        training += ["--num-iterations", str(iterations), "--checkpoint-every", str(iterations)]
        start = time.time()
        run(common + training + (["--resume"] if i else []), folder / "log.txt")
        train_s += time.time() - start
        run(
            common + ["--prediction-error", "--prediction-windows", str(args.prediction_windows)],
            folder / "log.txt",
        )
        (report_path,) = (folder / "dwm").glob("*.prediction_error.json")
        report = json.loads(report_path.read_text())
        points.append({
            "iterations": iterations, "train_s": train_s,
            "observation_mse_steps_2_8": float(np.mean(report["observation_mse"][1:])),
            "reward_mse": float(np.mean(report["reward_mse"])),
            "observation_mse": report["observation_mse"], "per_step_reward_mse": report["reward_mse"],
        })  # fmt: skip
        print(f"{name}: {iterations} iterations, observation MSE (steps 2-8) {points[-1]['observation_mse_steps_2_8']:.3f}, "
              f"reward MSE {points[-1]['reward_mse']:.4f}", flush=True)  # fmt: skip
    return points


def plot(curves: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, points in curves.items():
        iterations = [p["iterations"] for p in points]
        axes[0].plot(
            iterations, [p["observation_mse_steps_2_8"] for p in points], marker="o", label=name
        )
        axes[1].plot(iterations, [p["reward_mse"] for p in points], marker="o", label=name)
    for axis, title in zip(axes, ("observation MSE, steps 2-8", "reward MSE, steps 1-8")):
        axis.set(xlabel="DWM training iterations", yscale="log", title=title)
        axis.grid(alpha=0.3)
    axes[0].legend()
    figure.suptitle("held-out DWM prediction error, dataset units")
    figure.tight_layout()
    figure.savefig(path, dpi=120)


if __name__ == "__main__":
    args = tyro.cli(Args)
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        sys.exit(
            f"error: unknown variant {unknown[0]!r}; choose from {', '.join(map(repr, VARIANTS))}"
        )
    os.environ["OMP_NUM_THREADS"] = (
        "1"  # the children inherit it: --jobs runs side by side without contention
    )
    with ThreadPoolExecutor(args.jobs) as pool:
        curves = dict(
            zip(args.variants, pool.map(lambda name: learning_curve(name, args), args.variants))
        )

    output = Path(args.output_dir)
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs, {args.jobs} runs side by side, one torch thread each"
    report = {
        "dataset": args.dataset_path,
        "machine": machine,
        "command": " ".join(sys.argv),
        "curves": curves,
    }
    (output / "learning_curve.json").write_text(json.dumps(report, indent=2))
    plot(curves, output / "learning_curve.png")
    print(
        f"\nheld-out prediction error ({args.prediction_windows} windows, dataset units), {machine}"
    )
    print(f"{'variant':<22}" + "".join(f"{f'obs / reward @ {i}':>26}" for i in args.checkpoints))
    for name, points in curves.items():
        print(
            f"{name:<22}"
            + "".join(
                f"{p['observation_mse_steps_2_8']:>14.3f} / {p['reward_mse']:<9.4f}" for p in points
            )
        )
    print(f"wrote {output / 'learning_curve.json'} and {output / 'learning_curve.png'}")

"""What a grid of benchmarks/sweep.py costs on this machine's device: every kind of run timed briefly, multiplied out.

Each kind of task of the grid (the DWM, the one-step model and the Transformer; DWM-*, OneStep-*, T-*, the
model-free runs, Decision Diffuser, DA's transition model and DA-*, DWM-IQL(R) and its baseline) runs once through
its real command line with the grid's flags for a few iterations, and its measured speed is multiplied by the grid's
budgets and counts: models at their iterations per second, RL runs at theirs plus the rollout cache's build (DA:
the synthetic data's sampling) and one evaluation per `--eval-every` iterations. The RL probes use
the largest `H` of the grid (the one-step and Transformer rollouts grow with `H`, so their cost is an upper
bound), and one dataset stands for all (their sizes differ). Run on a GPU it gives the grid's GPU hours.

    python benchmarks/grid_cost.py --grid paper --device cuda     # writes runs/grid_cost/paper-cuda.json
"""

import json
import platform
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from sweep import GRIDS, Grid, dataset_flags, flag_value  # the grids are sweep.py's

SPEED = re.compile(r"\| ([\d.]+) it/s \|")


@dataclass
class Args:
    grid: str = "paper"
    """which grid of benchmarks/sweep.py to cost"""
    dataset: str = "hopper-medium-local"
    """the dataset the probes run on (a shipped file's name or a D4RL name)"""
    device: str = "auto"
    """--device of every probe"""
    model_iterations: int = 20
    """iterations of each model probe"""
    rl_iterations: int = 50
    """iterations of each RL probe"""
    output_dir: str = "runs/grid_cost"
    """where the probes run and the JSON goes"""


@dataclass
class Kind:
    """A kind of task of the grid: how many there are, their iterations, and what one probe measured."""

    name: str
    count: int
    iterations: int
    speed: float  # iterations per second
    fixed_s: float = 0.0  # per task: the rollout cache's build
    evaluations: int = 0  # per task
    evaluation_s: float = 0.0  # one evaluation

    def hours(self) -> float:
        """One task's hours."""
        return (
            self.iterations / self.speed + self.fixed_s + self.evaluations * self.evaluation_s
        ) / 3600


def probe(command: list[str], log: Path) -> str:
    """Run one probe and return what it printed; stop with its tail if it fails."""
    log.parent.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, check=False)
    log.write_text(result.stdout + result.stderr)
    if result.returncode != 0:
        sys.exit(
            f"error: probe failed: {' '.join(command)}\n{result.stderr.strip().splitlines()[-1]}"
        )
    return result.stdout


def model_speed(output: str) -> float:
    """Iterations per second on the last progress line of a model's training."""
    speeds = SPEED.findall(output)
    if not speeds:
        sys.exit("error: a model probe printed no progress line; raise --model-iterations")
    return float(speeds[-1])


def rl_kind(name: str, count: int, iterations: int, folder: Path, eval_every: int) -> Kind:
    """An RL kind from its probe's results.json: the loop's speed, what comes before it (the rollout
    cache's build, or DA's sampling of synthetic data: `model_s`) and one evaluation."""
    (results_path,) = folder.glob("*/results.json")
    results = json.loads(results_path.read_text())
    train_s = results["iterations_done"] / results["iterations_per_second"]
    cache_s = (results.get("rollout_cache") or {}).get("seconds", 0.0) + results.get("model_s", 0.0)
    evaluation_s = max(results["wall_time_s"] - train_s - cache_s, 0.0)
    evaluations = -(-iterations // eval_every)
    return Kind(
        name,
        count,
        iterations,
        results["iterations_per_second"],
        cache_s,
        evaluations,
        evaluation_s,
    )


def grid_cost(grid: Grid, args: Args) -> list[Kind]:
    out, python = Path(args.output_dir) / args.grid, sys.executable
    data = [*dataset_flags(args.dataset), "--device", args.device]
    datasets, seeds = len(grid.datasets), len(grid.seeds)
    eval_every = flag_value(grid.rl_flags, "--eval-every", 5_000)
    rl_flags = [
        *grid.rl_flags,
        "--num-iterations",
        str(args.rl_iterations),
        "--eval-every",
        str(args.rl_iterations),
    ]
    kinds = []

    dwm = out / "dwm.pt"
    dwm_flags = list(grid.dwm_flags)
    dwm_flags[dwm_flags.index("--num-iterations") + 1] = str(args.model_iterations)
    command = [
        python,
        str(ROOT / "train_dwm.py"),
        *data,
        *dwm_flags,
        "--sequence-length",
        str(grid.sequence_length),
    ]
    command += [
        "--checkpoint",
        str(dwm),
        "--output-dir",
        str(out),
        "--log-every",
        str(args.model_iterations),
    ]
    speed = model_speed(probe(command, out / "dwm.log"))
    kinds.append(Kind("DWM", datasets, flag_value(grid.dwm_flags, "--num-iterations", 0), speed))
    for algorithm in grid.dwm_algorithms:
        folder = out / f"DWM-{algorithm}"
        command = [
            python,
            str(ROOT / f"dwm_{algorithm}.py"),
            *data,
            "--checkpoint",
            str(dwm),
            *rl_flags,
        ]
        command += [
            "--horizon",
            str(max(grid.dwm_horizons)),
            "--futures-per-pair",
            str(grid.futures_per_pair),
        ]
        probe([*command, "--output-dir", str(folder)], folder / "log.txt")
        count = (
            sum(len(grid.rtgs.get(d, (None,))) for d in grid.datasets)
            * len(grid.dwm_horizons)
            * seeds
        )
        kinds.append(
            rl_kind(f"DWM-{algorithm.upper()}", count, grid.dwm_rl_iterations, folder, eval_every)
        )

    if grid.onestep_algorithms:
        onestep = out / "onestep.pt"
        command = [
            python,
            str(ROOT / "onestep_mve.py"),
            *data,
            "--model-only",
            "--model-checkpoint",
            str(onestep),
        ]
        command += [
            "--model-iterations",
            str(args.model_iterations),
            "--log-every",
            str(args.model_iterations),
        ]
        speed = model_speed(probe(command, out / "onestep.log"))
        kinds.append(Kind("one-step model", datasets, grid.onestep_model_iterations, speed))
    for algorithm in grid.onestep_algorithms:
        folder = out / f"OneStep-{algorithm}"
        command = [
            python,
            str(ROOT / "onestep_mve.py"),
            *data,
            "--algo",
            algorithm,
            "--model-checkpoint",
            str(onestep),
        ]
        command += [
            "--horizon",
            str(max(grid.onestep_horizons)),
            *rl_flags,
            "--output-dir",
            str(folder),
        ]
        probe(command, folder / "log.txt")
        count = datasets * len(grid.onestep_horizons) * seeds
        kinds.append(
            rl_kind(
                f"OneStep-{algorithm.upper()}",
                count,
                grid.onestep_rl_iterations,
                folder,
                eval_every,
            )
        )

    if grid.transformer_algorithms:
        transformer = out / "transformer.pt"
        command = [
            python,
            str(ROOT / "transformer_mve.py"),
            *data,
            "--model-only",
            *grid.transformer_flags,
        ]
        command += [
            "--sequence-length",
            str(grid.sequence_length),
            "--model-checkpoint",
            str(transformer),
        ]
        command += [
            "--model-iterations",
            str(args.model_iterations),
            "--log-every",
            str(args.model_iterations),
        ]
        iterations = flag_value(grid.transformer_flags, "--model-iterations", 100_000)
        kinds.append(
            Kind(
                "Transformer",
                datasets,
                iterations,
                model_speed(probe(command, out / "transformer.log")),
            )
        )
    for algorithm in grid.transformer_algorithms:
        folder = out / f"T-{algorithm}"
        command = [python, str(ROOT / "transformer_mve.py"), *data, "--algo", algorithm]
        command += [
            "--model-checkpoint",
            str(transformer),
            "--horizon",
            str(max(grid.transformer_horizons)),
        ]
        command += [
            "--futures-per-pair",
            str(grid.futures_per_pair),
            *rl_flags,
            "--output-dir",
            str(folder),
        ]
        probe(command, folder / "log.txt")
        count = datasets * len(grid.transformer_horizons) * seeds
        kinds.append(
            rl_kind(
                f"T-{algorithm.upper()}", count, grid.transformer_rl_iterations, folder, eval_every
            )
        )

    if grid.decision_diffuser:
        folder = out / "DD"
        command = [
            python,
            str(ROOT / "decision_diffuser.py"),
            *data,
            *grid.decision_diffuser_flags,
            *rl_flags,
        ]
        probe([*command, "--output-dir", str(folder)], folder / "log.txt")
        count = sum(len(grid.rtgs.get(d, (None,))) for d in grid.datasets) * seeds
        iterations = flag_value(grid.decision_diffuser_flags, "--num-iterations", 2_000_000)
        kinds.append(rl_kind("DD", count, iterations, folder, eval_every))
    for algorithm in grid.model_free:
        folder = out / f"model-free-{algorithm}"
        command = [
            python,
            str(ROOT / f"dwm_{algorithm}.py"),
            *data,
            "--world-model",
            "none",
            *rl_flags,
        ]
        probe([*command, "--output-dir", str(folder)], folder / "log.txt")
        kinds.append(
            rl_kind(
                algorithm.upper(), datasets * seeds, grid.model_free_iterations, folder, eval_every
            )
        )

    # DWM-IQL(R) and its baseline, DWM-IQL without lambda: on the fly, as the sweep runs them
    relabel_pair = (("DWM-IQL(R)", "dwm_iql_relabel.py", []),
                    ("DWM-IQL-nolambda", "dwm_iql.py", ["--lam", "1"]))  # fmt: skip
    for name, script, extra in relabel_pair if grid.relabel_horizons else ():
        folder = out / name
        command = [python, str(ROOT / script), *data, "--checkpoint", str(dwm), *extra]
        command += ["--horizon", str(max(grid.relabel_horizons)), *rl_flags]
        probe([*command, "--output-dir", str(folder)], folder / "log.txt")
        count = datasets * len(grid.relabel_horizons) * seeds
        kinds.append(rl_kind(name, count, grid.dwm_rl_iterations, folder, eval_every))

    if grid.da_algorithms:
        da_model = out / "da.pt"
        da_flags = list(grid.da_flags)
        if "--model-iterations" in da_flags:
            da_flags[da_flags.index("--model-iterations") + 1] = str(args.model_iterations)
        else:
            da_flags += ["--model-iterations", str(args.model_iterations)]
        command = [python, str(ROOT / "data_augmentation.py"), *data, *da_flags, "--model-only"]
        command += ["--model-checkpoint", str(da_model), "--log-every", str(args.model_iterations)]
        iterations = flag_value(grid.da_flags, "--model-iterations", 2_000_000)
        speed = model_speed(probe(command, out / "da.log"))
        kinds.append(Kind("transition model", datasets, iterations, speed))
    for algorithm in grid.da_algorithms:
        folder = out / f"DA-{algorithm}"
        command = [python, str(ROOT / "data_augmentation.py"), *data, "--algo", algorithm]
        command += ["--model-checkpoint", str(da_model), *rl_flags, "--output-dir", str(folder)]
        probe(command, folder / "log.txt")
        count = datasets * seeds
        kinds.append(
            rl_kind(
                f"DA-{algorithm.upper()}", count, grid.model_free_iterations, folder, eval_every
            )
        )
    return kinds


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.grid not in GRIDS:
        sys.exit(f"error: --grid {args.grid!r} is not one of {', '.join(GRIDS)}")
    start = time.time()
    kinds = grid_cost(GRIDS[args.grid], args)
    total = sum(kind.count * kind.hours() for kind in kinds)
    print(
        f"\ngrid {args.grid} on {args.device} ({platform.machine()}, {platform.node()}), probes on {args.dataset}"
    )
    print(
        f"{'task':<16} {'count':>6} {'iterations':>11} {'it/s':>9} {'hours each':>11} {'hours':>10}"
    )
    for kind in kinds:
        print(f"{kind.name:<16} {kind.count:>6} {kind.iterations:>11} {kind.speed:>9.2f} {kind.hours():>11.3g} "
              f"{kind.count * kind.hours():>10.3g}")  # fmt: skip
    print(
        f"{'total':<16} {sum(k.count for k in kinds):>6} {'':>11} {'':>9} {'':>11} {total:>10.3g}"
    )
    report = {
        "grid": args.grid, "device": args.device, "machine": platform.machine(), "dataset": args.dataset,
        "kinds": [vars(kind) | {"hours_each": kind.hours()} for kind in kinds], "total_hours": total,
        "probe_wall_s": time.time() - start,
    }  # fmt: skip
    path = Path(args.output_dir) / f"{args.grid}-{args.device}.json"
    path.write_text(json.dumps(report, indent=2))
    print(f"wrote {path}")

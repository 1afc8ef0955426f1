"""Does a refactor keep the numbers? Short runs of the real CLIs, recorded once, compared to the digit.

A refactor that changes a result is a bug. This runs, on the shipped hopper file with seed 1 and one
torch thread and `--device cpu` (so that every run is deterministic, on a GPU machine too):
- `train_dwm.py`: a small DWM for a few hundred iterations (its logged losses and its weights' sum);
- `train_dwm.py --prediction-error` on that DWM and on the shipped walker2d DWM, a fixed checkpoint;
- `dwm_td3bc.py`, `dwm_iql.py` and `dwm_pql.py` with `--world-model none`, and with that DWM on the
  fly (`--futures-per-pair 0`): every evaluation and the mean raw TD target;
- `dwm_iql_relabel.py` with that DWM, fine-tuned on relabelled returns after half the run;
- `onestep_mve.py`, `transformer_mve.py` and `data_augmentation.py` with each learner, on a small model
  of their own (its weights' sum), and `decision_diffuser.py` (its logged losses and its evaluations).
`--record FILE` writes the numbers; `--check FILE` runs the same commands and lists every number
that moved.

    python benchmarks/same_numbers.py --record docs/same_numbers.json    # before the refactor
    python benchmarks/same_numbers.py --check docs/same_numbers.json     # after: exit 1 if one moved
"""

import json
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = Path(__file__).resolve().parents[1]
HOPPER = [
    "--dataset-path",
    "data/hopper-medium-local.hdf5",
    "--eval-env",
    "Hopper-v4",
    "--seed",
    "1",
    "--device",  # on a GPU machine too: the numbers recorded are the CPU's
    "cpu",
]
WALKER = ["--dataset-path", "data/walker2d-medium-local.hdf5", "--eval-env", "Walker2d-v4"]
WALKER += ["--device", "cpu"]
ONLY: tuple[str, ...] = ()  # --only: the scripts whose numbers are measured
RL = ["--eval-every", "100", "--eval-episodes", "2", "--log-every", "50", "--batch-size", "64"]


@dataclass
class Args:
    record: str | None = None
    """write the numbers to this JSON file"""
    check: str | None = None
    """compare the numbers with this JSON file, written by --record"""
    dwm_iterations: int = 300
    """iterations of the small DWM"""
    rl_iterations: int = 200
    """iterations of every RL run"""
    only: tuple[str, ...] = ()
    """with --check: run these scripts' numbers alone (dwm_td3bc.py, ...) and compare those (the
    small DWM is trained for every one)"""


def run(script: str, *flags: str) -> None:
    command = [sys.executable, str(ROOT / script), *flags]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        sys.exit(f"error: {' '.join(command)} failed:\n{result.stderr[-2000:]}")


def weight_sum(path: Path, key: str = "model") -> float:
    weights = torch.load(path, map_location="cpu", weights_only=True)[key]
    return sum(value.double().sum().item() for value in weights.values())


def rl_numbers(script: str, output_dir: Path, *flags: str) -> dict | None:
    if ONLY and script not in ONLY:
        return None
    run(script, *HOPPER, *RL, "--output-dir", str(output_dir), *flags)
    (path,) = output_dir.glob("*/results.json")
    results = json.loads(path.read_text())
    keys = ("iteration", "return_mean", "normalized_mean", "mean_raw_target")
    return {
        "evaluations": [{key: e.get(key) for key in keys} for e in results["evaluations"]],
        "mean_raw_target": results.get("mean_raw_target"),
    }


def measure(args: Args, folder: Path) -> dict:
    dwm = folder / "dwm.pt"
    run("train_dwm.py", *HOPPER, "--preset", "small", "--num-iterations", str(args.dwm_iterations),
        "--log-every", "100", "--holdout-fraction", "0.05", "--output-dir", str(folder),
        "--checkpoint", str(dwm))  # fmt: skip
    events = EventAccumulator(str(next(folder.glob("*__train_dwm__*")))).Reload()
    numbers = {
        "dwm_losses": [event.value for event in events.Scalars("losses/diffusion")],
        "dwm_weight_sum": weight_sum(dwm),
    }
    shipped = folder / "walker2d-medium-local.dwm.pt"  # a copy: the report goes beside it
    shipped.write_bytes((ROOT / "data" / "walker2d-medium-local.dwm.pt").read_bytes())
    checks = (("hopper", [*HOPPER, "--checkpoint", str(dwm)]),
              ("walker2d_shipped", [*WALKER, "--checkpoint", str(shipped)]))  # fmt: skip
    for name, flags in checks if not ONLY or "train_dwm.py" in ONLY else ():
        run("train_dwm.py", *flags, "--prediction-error", "--prediction-windows", "20",
            "--output-dir", str(folder))  # fmt: skip
        report = json.loads(Path(flags[-1]).with_suffix(".prediction_error.json").read_text())
        errors = {key: report[key] for key in ("observation_mse", "reward_mse")}
        numbers[f"prediction_error_{name}"] = errors
    iterations = ["--num-iterations", str(args.rl_iterations)]
    for script in ("dwm_td3bc.py", "dwm_iql.py", "dwm_pql.py"):
        numbers[f"{script} --world-model none"] = rl_numbers(
            script, folder / f"{script}-none", *iterations, "--world-model", "none")  # fmt: skip
        numbers[f"{script} with the DWM on the fly"] = rl_numbers(
            script, folder / f"{script}-dwm", *iterations, "--checkpoint", str(dwm),
            "--futures-per-pair", "0")  # fmt: skip
    numbers["dwm_iql_relabel.py"] = rl_numbers(
        "dwm_iql_relabel.py", folder / "relabel", *iterations, "--checkpoint", str(dwm),
        "--warmup-fraction", "0.5")  # fmt: skip
    models = {"onestep_mve.py": (("td3bc", "iql", "pql"), ["--model-iterations", "200",
                                                          "--horizon", "2"]),
              "transformer_mve.py": (("td3bc", "iql", "pql"), ["--preset", "small",
                                     "--model-iterations", "30", "--model-batch-size", "8",
                                     "--warmup-steps", "2", "--horizon", "2"]),
              "data_augmentation.py": (("td3bc", "iql"), ["--preset", "small",
                                       "--model-iterations", "200", "--synthetic-size", "2000"])}  # fmt: skip
    for script, (algos, model_flags) in models.items():
        for algo in algos:
            model = folder / f"{script}-{algo}.pt"
            numbers[f"{script} --algo {algo}"] = rl_numbers(
                script, folder / f"{script}-{algo}", *iterations, *model_flags, "--algo", algo,
                "--model-checkpoint", str(model))  # fmt: skip
            if model.exists():
                numbers[f"{script} --algo {algo}"]["model_weight_sum"] = weight_sum(model)
    numbers["decision_diffuser.py"] = rl_numbers(
        "decision_diffuser.py", folder / "dd", "--preset", "small", "--num-iterations", "100",
        "--batch-size", "16", "--eval-episodes", "1")  # fmt: skip
    if numbers["decision_diffuser.py"]:
        dd_runs = next((folder / "dd").glob("*"))
        losses = EventAccumulator(str(dd_runs)).Reload().Scalars("losses/diffusion")
        numbers["decision_diffuser.py"]["losses"] = [event.value for event in losses]
    return {name: value for name, value in numbers.items() if value is not None}


def differences(recorded, measured, where: str = "") -> list[str]:
    """Every leaf where the two differ, exactly (a float that moved in its last digit counts)."""
    if isinstance(recorded, dict) and isinstance(measured, dict):
        keys = dict.fromkeys([*recorded, *measured])
        return [
            line
            for key in keys
            for line in differences(recorded.get(key), measured.get(key), f"{where}/{key}")
        ]
    if isinstance(recorded, list) and isinstance(measured, list) and len(recorded) == len(measured):
        return [
            line
            for i, pair in enumerate(zip(recorded, measured))
            for line in differences(*pair, f"{where}[{i}]")
        ]
    return [] if recorded == measured else [f"{where}: recorded {recorded!r}, now {measured!r}"]


if __name__ == "__main__":
    args = tyro.cli(Args)
    ONLY = args.only
    if ONLY and not args.check:
        sys.exit("error: --only compares with a record: pass --check FILE")
    if (args.record is None) == (args.check is None):
        sys.exit("error: pass exactly one of --record FILE and --check FILE")
    os.environ["OMP_NUM_THREADS"] = "1"  # one thread: the same floating-point sums in every run
    with tempfile.TemporaryDirectory() as folder:
        numbers = measure(args, Path(folder))
    config = {"dwm_iterations": args.dwm_iterations, "rl_iterations": args.rl_iterations}
    numbers = {"config": config} | numbers
    if args.record:
        Path(args.record).write_text(json.dumps(numbers, indent=2) + "\n")
        print(f"wrote {args.record}")
    else:
        recorded = json.loads(Path(args.check).read_text())
        if ONLY:  # the DWM's numbers and the scripts named
            recorded = {name: value for name, value in recorded.items() if name in numbers}
        moved = differences(recorded, numbers)
        print("\n".join(moved) if moved else f"the same numbers as {args.check}, to the digit")
        sys.exit(1 if moved else 0)

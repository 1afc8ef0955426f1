"""Check a machine's device path in one command: every CLI for a few hundred iterations on `--device`.

On a GPU machine, `python benchmarks/gpu_check.py` runs, on the shipped hopper file, with `--device cuda`:
`train_dwm.py` at both presets (the small one cut at half its iterations, then `--resume`d); the rollout
cache built by DWM-TD3BC and loaded by DWM-IQL; every RL script; a model-free TD3+BC run killed after its
first evaluation and `--resume`d; then its `policy.pt` loaded back on the CPU and evaluated as the README
does. It prints, per run, its iterations per second (results.json's, the loop alone; train_dwm's last
progress line), the peak GPU memory that torch allocated, and the cache's futures per second: paste its
output into an issue. The suite runs it with `--device cpu` at a tiny budget, so that it never goes stale.

    python benchmarks/gpu_check.py                                  # --device cuda, 300 iterations
    python benchmarks/gpu_check.py --device cpu --iterations 20     # the same on this machine
"""

import json
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import dwm_td3bc  # the README's way to load and score a policy

# Runs a script as `__main__` in a child process and prints the peak memory torch allocated on the
# GPU when it exits, whichever way it exits.
WRAPPER = """import atexit, runpy, sys, torch
atexit.register(lambda: print(f"peak GPU memory: {torch.cuda.max_memory_allocated() / 2**20:.0f} MiB"
                              if torch.cuda.is_initialized() else "peak GPU memory: none"))
script, sys.argv = sys.argv[1], sys.argv[1:]
runpy.run_path(script, run_name="__main__")
"""


@dataclass
class Args:
    device: str = "cuda"
    """the device every run is given (`cpu` checks the command itself)"""
    iterations: int = 300
    """iterations of every run (a model trained first by its script gets as many)"""
    dataset_path: str = "data/hopper-medium-local.hdf5"
    """a D4RL-format hopper file (the suite gives a tiny one)"""
    paper_iterations: int | None = None
    """iterations of the paper preset's DWM (None: --iterations; on a CPU it is 0.3 it/s)"""
    batch_size: int | None = None
    """every run's batch size (None: each script's default)"""
    output_dir: str | None = None
    """where the runs write (None: a temporary folder)"""


def run(args: Args, script: str, *flags, output_dir: Path) -> tuple[str, dict | None]:
    """One CLI through WRAPPER: what it printed, and its results.json if it wrote one."""
    batch = ["--batch-size", str(args.batch_size)] if args.batch_size else []
    command = [sys.executable, "-c", WRAPPER, str(ROOT / script), "--dataset-path",
               args.dataset_path, "--device", args.device, *batch, *map(str, flags),
               "--output-dir", str(output_dir)]  # fmt: skip
    start = time.time()
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=False)
    print(f"{time.time() - start:6.1f} s  {script} {' '.join(map(str, flags))}", flush=True)
    if result.returncode != 0:
        sys.exit(f"error: {script} {' '.join(map(str, flags))} failed:\n{result.stderr[-2000:]}")
    paths = sorted(output_dir.glob("*__*/results.json"), key=lambda path: path.stat().st_mtime)
    return result.stdout, json.loads(paths[-1].read_text()) if paths else None


def row(name: str, printed: str, results: dict | None, note: str = "") -> str:
    if results:
        speed = results["iterations_per_second"]
    else:  # train_dwm.py: its last progress line
        speed = float(printed.rsplit(" it/s", 1)[0].rsplit("| ", 1)[1])
    memory = printed.rsplit("peak GPU memory: ", 1)[1].split("\n")[0]
    return f"| {name} | {speed:.1f} | {memory} | {note} |"


def main(args: Args, folder: Path) -> list[str]:
    n, half = str(args.iterations), str(max(args.iterations // 2, 1))
    evaluate = ["--num-iterations", n, "--eval-every", half, "--eval-episodes", "2"]
    rows, dwm = [], folder / "dwm" / "small.pt"
    small = ["--preset", "small", "--holdout-fraction", "0.05", "--checkpoint", dwm]
    run(args, "train_dwm.py", *small, "--num-iterations", half, output_dir=folder / "dwm")
    printed, _ = run(args, "train_dwm.py", *small, "--num-iterations", n, "--resume",
                     output_dir=folder / "dwm")  # fmt: skip
    assert f"resuming from iteration {half}" in printed, printed
    rows.append(row("train_dwm.py --preset small (resumed at half)", printed, None))
    paper = str(args.paper_iterations or args.iterations)
    printed, _ = run(args, "train_dwm.py", "--preset", "paper", "--num-iterations", paper,
                     "--checkpoint", folder / "dwm" / "paper.pt", output_dir=folder / "dwm")  # fmt: skip
    rows.append(row("train_dwm.py --preset paper", printed, None))

    cached = ["--checkpoint", dwm, "--futures-per-pair", "1", *evaluate]
    for script in ("dwm_td3bc.py", "dwm_iql.py"):  # the second loads the first's cache
        printed, results = run(args, script, *cached, output_dir=folder / "cache")
        cache = results["rollout_cache"]
        pairs = (
            int(printed.split("caching futures: ")[-1].split("/")[0]) if "caching" in printed else 0
        )
        speed = f"{pairs / cache['seconds']:.0f} futures/s" if cache["source"] == "sampled" else ""
        rows.append(row(f"{script} (cache {cache['source']})", printed, results, speed))
    for script, flags in (
        ("dwm_pql.py", ["--checkpoint", dwm]),  # futures sampled at every iteration
        ("dwm_iql_relabel.py", ["--checkpoint", dwm]),
        ("onestep_mve.py", ["--model-iterations", n]),
        ("transformer_mve.py", ["--preset", "small", "--model-iterations", n]),
        ("data_augmentation.py", ["--preset", "small", "--model-iterations", n]),
        ("decision_diffuser.py", ["--preset", "small"]),
    ):
        printed, results = run(args, script, *flags, *evaluate, output_dir=folder / script[:-3])
        rows.append(row(script, printed, results))

    # a run killed after its first evaluation, resumed; then its policy.pt on the CPU
    cut, long = folder / "cut", max(args.iterations, 200)  # long enough to be cut before its end
    evaluate = [
        "--num-iterations",
        str(long),
        "--eval-every",
        str(long // 2),
        "--eval-episodes",
        "2",
    ]
    batch = ["--batch-size", str(args.batch_size)] if args.batch_size else []
    command = [sys.executable, str(ROOT / "dwm_td3bc.py"), "--dataset-path", args.dataset_path,
               "--device", args.device, "--world-model", "none", *evaluate, *batch,
               "--output-dir", str(cut)]  # fmt: skip
    child = subprocess.Popen(
        command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    while not list(cut.glob("*/resume.pt")) and child.poll() is None:
        time.sleep(0.01)
    child.kill()
    child.wait()
    printed, results = run(args, "dwm_td3bc.py", "--world-model", "none", *evaluate, "--resume",
                           output_dir=cut)  # fmt: skip
    assert "resuming " in printed, printed
    rows.append(row("dwm_td3bc.py --world-model none (killed, resumed)", printed, results))
    (policy_path,) = cut.glob("*/policy.pt")
    policy = torch.load(policy_path, map_location="cpu", weights_only=False)  # the README's line
    actor = dwm_td3bc.Actor(len(policy["obs_mean"]), policy["act_dim"])
    actor.load_state_dict(policy["actor"])
    returns = dwm_td3bc.evaluate(actor, policy["evaluation"], 2, 0, policy["obs_mean"],
                                 policy["obs_std"])  # fmt: skip
    rows.append(f"| policy.pt on the CPU | - | - | return {returns.mean():.1f} |")
    return rows


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("error: --device cuda but no CUDA device is here; --device cpu checks the command")
    card = torch.cuda.get_device_name() if args.device == "cuda" else platform.processor() or "CPU"
    print(f"gpu_check on {card}, torch {torch.__version__}, {args.iterations} iterations a run, "
          f"{args.dataset_path}")  # fmt: skip
    with tempfile.TemporaryDirectory() as scratch:
        rows = main(args, Path(args.output_dir or scratch))
    print("| run | it/s | peak GPU memory | note |\n| --- | --- | --- | --- |")
    print("\n".join(rows))

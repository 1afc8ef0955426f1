"""RL iterations/s of each DWM algorithm with on-the-fly DWM sampling, with the rollout cache and with
`--world-model none`, the cache's build time, and the DWM's sampling time, in one run on this machine.

Each script runs for real through its CLI with one evaluation episode, `--num-iterations` on the fly and
`--fast-iterations` with the cache and without a model;
`iterations_per_second` comes from its results.json (the RL loop alone: evaluation, set-up and the cache
build excluded). The ratios are the figures that matter: absolute times move with the machine's load.

    python benchmarks/rl_speed.py --dataset-path FILE --checkpoint runs/dwm/NAME.pt --num-iterations 300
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
import train_dwm  # the benchmark times the sampler of the scripts themselves

SCRIPTS = ("dwm_td3bc.py", "dwm_iql.py", "dwm_pql.py")
MODES = {
    "on the fly": ["--world-model", "dwm"],
    "cache": ["--world-model", "dwm"],
    "none": ["--world-model", "none"],
}


@dataclass
class Args:
    dataset_path: str
    """D4RL-format HDF5 file"""
    checkpoint: str
    """DWM checkpoint of that file, written by train_dwm.py"""
    eval_env: str = "Hopper-v4"
    """gymnasium environment of the data"""
    num_iterations: int = 300
    """RL iterations of the on-the-fly runs"""
    fast_iterations: int = 5000
    """RL iterations of the cache and --world-model none runs: they go about 20 times faster, and a loop of a few
    seconds gives no steady rate"""
    futures_per_pair: int = 1
    """M of the cached runs"""
    scripts: tuple[str, ...] = SCRIPTS
    """which algorithm scripts to time"""
    device: str = "auto"
    """passed to every script"""
    compile: bool = True
    """also time the sampler with its U-Net under torch.compile (CUDA graphs on a GPU); compiling takes a minute"""
    output: str = "runs/benchmarks/rl_speed.json"
    """where the table is written as JSON"""


def run(script: str, args: Args, mode: str) -> dict:
    iterations = str(args.num_iterations if mode == "on the fly" else args.fast_iterations)
    with tempfile.TemporaryDirectory() as output_dir:
        command = [
            sys.executable, str(ROOT / script), "--dataset-path", args.dataset_path, "--checkpoint", args.checkpoint,
            "--eval-env", args.eval_env, *MODES[mode], "--num-iterations", iterations, "--device", args.device,
            "--eval-every", iterations, "--eval-episodes", "1", "--log-every", iterations,
            "--output-dir", output_dir,
        ]  # fmt: skip
        if mode == "cache":
            command += ["--futures-per-pair", str(args.futures_per_pair)]
        result = subprocess.run(command, capture_output=True, text=True, check=False)
        if result.returncode != 0:
            sys.exit(f"error: {script} ({mode}) failed: {result.stderr.strip().splitlines()[-1]}")
        (results_path,) = Path(output_dir).glob("*/results.json")
        return json.loads(results_path.read_text())


def sampling_seconds(
    args: Args, compiled: bool, batch: int = 128, repeats: int = 10
) -> tuple[float, float]:
    """Seconds per call of sample_futures for `batch` futures at N = 3 (the paper's 0.031 s on an A6000).

    With `compiled`, the U-Net runs under torch.compile (mode reduce-overhead, CUDA graphs, on a GPU). Returns
    the time and the largest difference from the eager samples drawn with the same seed.
    """
    device = train_dwm.resolve_device(args.device)
    dataset = train_dwm.load_dataset("unused", args.dataset_path, "unused", args.eval_env)
    model = train_dwm.load_dwm_checkpoint(Path(args.checkpoint), dataset, device)
    states = torch.as_tensor(dataset.observations[:batch], device=device)
    actions = torch.as_tensor(dataset.actions[:batch], device=device)
    rtg = torch.full((batch,), 0.7, device=device)

    def sample() -> torch.Tensor:
        torch.manual_seed(0)
        return train_dwm.sample_futures(model, states, actions, rtg, 1.2, 3).states

    eager = sample()
    if compiled:
        model.unet.compile(
            mode="reduce-overhead" if device.type == "cuda" else "default", dynamic=False
        )
    difference = (sample() - eager).abs().max().item()  # also the warm-up (and the compilation)
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(repeats):
        sample()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - start) / repeats, difference


if __name__ == "__main__":
    args = tyro.cli(Args)
    rows = []
    for script in args.scripts:
        results = {mode: run(script, args, mode) for mode in MODES}
        speed = {mode: results[mode]["iterations_per_second"] for mode in MODES}
        rows.append({
            "script": script, "on_the_fly_it_s": speed["on the fly"], "cache_it_s": speed["cache"],
            "none_it_s": speed["none"], "cache_over_none": speed["cache"] / speed["none"],
            "on_the_fly_over_none": speed["on the fly"] / speed["none"],
            "cache_build_s": results["cache"]["rollout_cache"]["seconds"],  # sampled: a new folder
        })  # fmt: skip
    sampling, _ = sampling_seconds(args, compiled=False)
    compiled_sampling, compiled_difference = (
        sampling_seconds(args, compiled=True) if args.compile else (None, None)
    )
    accelerator = (
        torch.cuda.get_device_name()
        if torch.cuda.is_available() and args.device != "cpu"
        else "no GPU"
    )
    machine = f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, {accelerator}"
    report = {
        "machine": machine, "dataset_path": args.dataset_path, "checkpoint": args.checkpoint,
        "num_iterations": args.num_iterations, "fast_iterations": args.fast_iterations,
        "futures_per_pair": args.futures_per_pair, "rows": rows,
        "sample_128_futures_s": sampling, "sample_128_futures_compiled_s": compiled_sampling,
        "compiled_max_state_difference": compiled_difference,
    }  # fmt: skip
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(report, indent=2))
    print(f"RL iterations/s on {machine}: {args.num_iterations} iterations on the fly, {args.fast_iterations} with "
          f"the cache (M = {args.futures_per_pair}) and without a model")  # fmt: skip
    print(
        "| script | on the fly | cache | none | cache / none | on the fly / none | cache build (s) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for row in rows:
        print(f"| {row['script']} | {row['on_the_fly_it_s']:.1f} | {row['cache_it_s']:.1f} | {row['none_it_s']:.1f} "
              f"| {row['cache_over_none']:.2f} | {row['on_the_fly_over_none']:.3f} | {row['cache_build_s']:.1f} |")  # fmt: skip
    print(f"DWM sampling, 128 futures at N = 3: {sampling * 1000:.1f} ms per call")
    if args.compile:
        print(f"  with the U-Net under torch.compile: {compiled_sampling * 1000:.1f} ms per call "
              f"({sampling / compiled_sampling:.2f}x eager; samples within {compiled_difference:.1e})")  # fmt: skip
    print(f"wrote {args.output}")

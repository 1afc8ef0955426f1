"""RL iterations/s of each DWM algorithm with the DWM and with `--world-model none`, in one run on this machine.

Each script runs for real through its CLI with a tiny budget and one evaluation episode;
`iterations_per_second` comes from its results.json (the RL loop alone, evaluation and set-up excluded).

    python benchmarks/rl_speed.py --dataset-path FILE --checkpoint runs/dwm/NAME.pt --num-iterations 300
"""

import json
import platform
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ("dwm_td3bc.py", "dwm_iql.py", "dwm_pql.py")


@dataclass
class Args:
    dataset_path: str
    """D4RL-format HDF5 file"""
    checkpoint: str
    """DWM checkpoint of that file, written by train_dwm.py"""
    num_iterations: int = 300
    """RL iterations of each run"""
    device: str = "auto"
    """passed to every script"""
    output: str = "runs/benchmarks/rl_speed.json"
    """where the table is written as JSON"""


def iterations_per_second(script: str, args: Args, world_model: str) -> float:
    with tempfile.TemporaryDirectory() as output_dir:
        command = [
            sys.executable, str(ROOT / script), "--dataset-path", args.dataset_path, "--checkpoint", args.checkpoint,
            "--world-model", world_model, "--num-iterations", str(args.num_iterations), "--device", args.device,
            "--eval-every", str(args.num_iterations), "--eval-episodes", "1", "--log-every", str(args.num_iterations),
            "--output-dir", output_dir,
        ]  # fmt: skip
        result = subprocess.run(command, capture_output=True, text=True, check=False)
        if result.returncode != 0:
            sys.exit(f"error: {script} --world-model {world_model} failed: {result.stderr.strip().splitlines()[-1]}")
        (results_path,) = Path(output_dir).glob("*/results.json")
        return json.loads(results_path.read_text())["iterations_per_second"]


if __name__ == "__main__":
    args = tyro.cli(Args)
    rows = []
    for script in SCRIPTS:
        with_dwm = iterations_per_second(script, args, "dwm")
        model_free = iterations_per_second(script, args, "none")
        rows.append({"script": script, "dwm_it_s": with_dwm, "none_it_s": model_free, "ratio": with_dwm / model_free})
    machine = f"{platform.machine()}, {torch.get_num_threads()} torch threads, cuda={torch.cuda.is_available()}"
    report = {"machine": machine, "num_iterations": args.num_iterations, "checkpoint": args.checkpoint, "rows": rows}
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(report, indent=2))
    print(f"RL iterations/s, {args.num_iterations} iterations, {machine}")
    print("| script | with DWM | --world-model none | DWM / none |\n| --- | --- | --- | --- |")
    for row in rows:
        print(f"| {row['script']} | {row['dwm_it_s']:.1f} | {row['none_it_s']:.1f} | {row['ratio']:.3f} |")
    print(f"wrote {args.output}")

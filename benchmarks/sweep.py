"""The paper's experiments as one command: a grid of the scripts' real command lines, run as Ray tasks.

A grid has two stages. First the world models, one task per dataset: the DWM (`train_dwm.py`) and the
one-step model (`onestep_mve.py --model-only`) and the Transformer (`transformer_mve.py --model-only`). Then the RL
runs, each a task that waits for its dataset's model (a Ray object ref): DWM-TD3BC / -IQL / -PQL, OneStep-TD3BC /
-IQL / -PQL, T-TD3BC / -IQL, the model-free TD3+BC and IQL, and Decision Diffuser (which trains and acts in one run).
DA-TD3BC / -IQL wait for the transition model of `data_augmentation.py --model-only`; DWM-IQL(R) and its baseline,
DWM-IQL without lambda, for the DWM.
Every run writes into `{output-dir}/{dataset}/{method}/{setting}/seed{seed}/`. A run whose results.json covers
all its iterations is skipped and one cut mid-way goes on from its last evaluation (`--resume`), so an
interrupted sweep continues where it stopped. A failed run is reported
with the tail of its log and does not stop the others. A grid with a `record_dir` writes each finished run's
record there (its evaluations, mean raw target, alarm, wall and CPU time, command line: one JSON file a run, to
commit as it ends) and skips a run that has one, so that a study too long for one machine's life is finished
over several sittings; its models may be shipped files (`dwm_checkpoints`, `onestep_checkpoints`), and its DWM
runs of a dataset may share one rollout cache (`shared_cache`).

    python benchmarks/sweep.py --grid local --output-dir runs/sweep            # Ray on this machine
    python benchmarks/sweep.py --grid paper --address auto --gpus-per-run 0.25  # on a Ray cluster
    python benchmarks/sweep.py --grid local-horizon --output-dir runs/horizon   # records in docs/horizon/
    python benchmarks/sweep.py --grid protocol-hopper --output-dir runs/protocol  # records in docs/protocol/

The maze grids (`paper-mazes` on D4RL's maze2d files, `local-mazes` on the local ones) run the paper's
sparse-reward table; `local-mazes` first builds the medium and large files into data/ when missing.
"""

import dataclasses
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import ray
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
# Files made here (name: path, gymnasium env); any other dataset name is a D4RL one. The locomotion
# files and maze2d-umaze-local are shipped in data/; the other two mazes are built there when missing.
LOCAL_DATA = {
    "hopper-medium-local": ("data/hopper-medium-local.hdf5", "Hopper-v4"),
    "walker2d-medium-local": ("data/walker2d-medium-local.hdf5", "Walker2d-v4"),
    "maze2d-umaze-local": ("data/maze2d-umaze-local.hdf5", "PointMaze_UMaze-v3"),
    "maze2d-medium-local": ("data/maze2d-medium-local.hdf5", "PointMaze_Medium-v3"),
    "maze2d-large-local": ("data/maze2d-large-local.hdf5", "PointMaze_Large-v3"),
    # hopper-medium at D4RL's size (issue 54), too large to ship: docs/datasets.md builds it
    "hopper-medium-1m-local": ("data/hopper-medium-1m-local.hdf5", "Hopper-v4"),
}
# The shipped maze's recipe: D4RL's maze2d controller, 100,000 steps (D4RL's files hold 1-4 million).
MAZE_BUILD = ("--maze-size", "100000", "--reference-episodes", "10")
LOCAL_MAZES = ("maze2d-umaze-local", "maze2d-medium-local", "maze2d-large-local")
D4RL_MAZES = ("maze2d-umaze-v1", "maze2d-medium-v1", "maze2d-large-v1")
D4RL_LOCOMOTION = tuple(
    f"{task}-{split}-v2"
    for task in ("hopper", "walker2d", "halfcheetah")
    for split in ("medium", "medium-replay", "medium-expert")
)
# The evaluation RTGs the paper searched per dataset (its hyperparameter table: "0.6-0.8" read as 0.6, 0.7, 0.8).
PAPER_RTGS = {
    **{
        f"{task}-{split}-v2": (0.6, 0.7, 0.8)
        for task in ("hopper", "walker2d")
        for split in ("medium", "medium-replay")
    },
    "hopper-medium-expert-v2": (0.7, 0.8, 0.9),
    "walker2d-medium-expert-v2": (0.8, 0.9, 1.0),
    "halfcheetah-medium-v2": (0.4, 0.5, 0.6),
    "halfcheetah-medium-replay-v2": (0.4, 0.5, 0.6),
    "halfcheetah-medium-expert-v2": (0.6, 0.7, 0.8),
}


@dataclass(frozen=True)
class Grid:
    """Datasets x algorithms x horizons x RTGs x seeds, and the budgets of every stage."""

    datasets: tuple[str, ...]
    dwm_algorithms: tuple[str, ...]  # of td3bc, iql, pql: DWM-* with Diffusion-MVE
    dwm_horizons: tuple[int, ...]
    rtgs: dict[str, tuple[float | None, ...]]  # per dataset; None takes the script's default
    onestep_algorithms: tuple[str, ...]  # OneStep-* with MVE
    onestep_horizons: tuple[int, ...]
    # T-* with Diffusion-MVE from the Transformer (the paper's ablation)
    transformer_algorithms: tuple[str, ...]
    transformer_horizons: tuple[int, ...]
    model_free: tuple[str, ...]  # of td3bc, iql: the scripts with --world-model none
    decision_diffuser: bool  # DD over the grid's RTGs (it trains and acts in one run)
    decision_diffuser_flags: tuple[str, ...]  # its budget, preset and evaluation
    seeds: tuple[int, ...]
    sequence_length: int  # T of the DWM
    dwm_flags: tuple[str, ...]  # train_dwm.py: its budget and preset
    onestep_model_iterations: int
    transformer_flags: tuple[str, ...]  # transformer_mve.py's model: its budget and preset
    dwm_rl_iterations: int
    onestep_rl_iterations: int
    transformer_rl_iterations: int
    model_free_iterations: int
    rl_flags: tuple[str, ...]  # every RL run: its evaluation
    futures_per_pair: int  # the rollout cache of the DWM and Transformer runs (0: sampled on the fly, as in the paper)
    # of td3bc, iql: DA-* on the data and a transition model's samples (data_augmentation.py)
    da_algorithms: tuple[str, ...] = ()
    da_flags: tuple[str, ...] = ()  # data_augmentation.py's transition model: its budget and preset
    # DWM-IQL(R) (dwm_iql_relabel.py) and its baseline DWM-IQL without lambda at these H, on the fly
    relabel_horizons: tuple[int, ...] = ()
    # shipped models (dataset: path under the repository), trained once for every sitting: no task
    dwm_checkpoints: dict[str, str] = dataclasses.field(default_factory=dict)
    onestep_checkpoints: dict[str, str] = dataclasses.field(default_factory=dict)
    # one rollout cache for the DWM runs of a dataset: the first not yet done samples it, the others
    # load it ({output-dir}/{dataset}/rollout_cache), and every later run waits for the caches
    shared_cache: bool = False
    # a folder (under the repository) for one record per finished run; a run with a record is done
    record_dir: str = ""


PAPER = Grid(  # the paper's protocol (App. D): 5 seeds, its budgets, H in {1, 3, 5, 7} and its RTG search
    datasets=D4RL_LOCOMOTION, dwm_algorithms=("td3bc", "iql", "pql"), dwm_horizons=(1, 3, 5, 7), rtgs=PAPER_RTGS,
    onestep_algorithms=("td3bc", "iql", "pql"), onestep_horizons=(1, 2, 3, 4, 5),
    transformer_algorithms=("td3bc", "iql"), transformer_horizons=(1, 3, 5, 7), model_free=("td3bc", "iql"),
    decision_diffuser=True, decision_diffuser_flags=(),
    seeds=(1, 2, 3, 4, 5), sequence_length=8, dwm_flags=("--num-iterations", "2000000"),
    onestep_model_iterations=1_000_000, transformer_flags=(), dwm_rl_iterations=500_000,
    onestep_rl_iterations=200_000, transformer_rl_iterations=500_000, model_free_iterations=1_000_000, rl_flags=(),
    futures_per_pair=0, da_algorithms=("td3bc", "iql"), relabel_horizons=(1, 3, 5, 7),
)  # fmt: skip
# the same shape on the shipped locomotion files at a budget for 2 CPU cores (about an hour), the
# rollout cache on
LOCAL = Grid(
    datasets=("hopper-medium-local", "walker2d-medium-local"),
    dwm_algorithms=("td3bc", "iql"),
    dwm_horizons=(1, 5),
    rtgs={},
    onestep_algorithms=("td3bc", "iql"),
    onestep_horizons=(1, 3),
    transformer_algorithms=("td3bc",),
    transformer_horizons=(5,),
    model_free=("td3bc", "iql"),
    decision_diffuser=False,  # 12 minutes a seed here: BENCHMARKS.md has its own runs
    decision_diffuser_flags=(),
    seeds=(1, 2, 3),
    sequence_length=8,
    dwm_flags=("--preset", "small", "--num-iterations", "5000"),
    onestep_model_iterations=20_000,
    transformer_flags=("--preset", "small", "--model-iterations", "5000")
    + ("--model-batch-size", "64", "--warmup-steps", "500"),
    dwm_rl_iterations=6_000,
    onestep_rl_iterations=6_000,
    transformer_rl_iterations=6_000,
    model_free_iterations=6_000,
    rl_flags=("--eval-every", "2000"),
    futures_per_pair=4,
)
HORIZONS = (1, 3, 7, 15, 31)  # the paper's table "rollout_length": up to T - 1 of a T = 32 DWM
LOCAL_HORIZON_DATA = ("walker2d-medium-local", "maze2d-umaze-local")
GRIDS = {
    "paper": PAPER,
    # the long-horizon study: a T = 32 DWM, H up to 31 (the paper's figure of return against H)
    "paper-long-horizon": dataclasses.replace(
        PAPER,
        dwm_algorithms=("td3bc", "iql"),
        dwm_horizons=(1, 3, 7, 15, 31),
        onestep_algorithms=(),
        transformer_algorithms=(),
        model_free=(),
        decision_diffuser=False,
        sequence_length=32,
        da_algorithms=(),
        relabel_horizons=(),
    ),
    # the paper's sparse-reward table (App. "Additional Environments: Sparse-reward Tasks"), "the
    # same protocol as the main experiments": its methods on D4RL's maze2d files
    "paper-mazes": dataclasses.replace(
        PAPER,
        datasets=D4RL_MAZES,
        dwm_algorithms=("td3bc", "iql"),
        onestep_algorithms=(),
        transformer_algorithms=(),
        da_algorithms=(),
        relabel_horizons=(),
    ),
    "local": LOCAL,
    # BENCHMARKS.md's maze table: the paper's sparse-reward methods on the three local mazes, at the
    # H = 7 and default g_eval (0.3) chosen on umaze, 20,000 RL iterations (about 2 hours on 2 cores)
    "local-mazes": dataclasses.replace(
        LOCAL,
        datasets=LOCAL_MAZES,
        dwm_horizons=(7,),
        onestep_algorithms=(),
        transformer_algorithms=(),
        decision_diffuser=True,
        decision_diffuser_flags=("--preset", "small", "--num-iterations", "2000"),
        dwm_flags=("--preset", "small", "--num-iterations", "5000", "--holdout-fraction", "0.05"),
        dwm_rl_iterations=20_000,
        model_free_iterations=20_000,
        rl_flags=("--eval-every", "4000"),
    ),
    # BENCHMARKS.md's DA table (paper App. "Data Augmentation"): DA-TD3BC and DA-IQL on the shipped
    # files, with a transition model of the DWM's budget there (small preset, 5,000 iterations) and
    # the RL budget of the DWM runs they are compared with (20,000 iterations, evaluated every 4,000)
    "local-da": dataclasses.replace(
        LOCAL,
        datasets=("hopper-medium-local", "walker2d-medium-local", "maze2d-umaze-local"),
        dwm_algorithms=(),
        onestep_algorithms=(),
        transformer_algorithms=(),
        model_free=(),
        model_free_iterations=20_000,
        rl_flags=("--eval-every", "4000"),
        da_algorithms=("td3bc", "iql"),
        da_flags=("--preset", "small", "--model-iterations", "5000"),
    ),
    # BENCHMARKS.md's relabelling table (paper App. "Ablation: RTG Relabeling"): DWM-IQL(R) against
    # DWM-IQL without lambda on the walker2d file, both sampling on the fly, 5,000 RL iterations
    "local-relabel": dataclasses.replace(
        LOCAL,
        datasets=("walker2d-medium-local",),
        dwm_algorithms=(),
        onestep_algorithms=(),
        transformer_algorithms=(),
        model_free=(),
        relabel_horizons=(5,),
        dwm_flags=("--preset", "small", "--num-iterations", "5000", "--holdout-fraction", "0.05"),
        dwm_rl_iterations=5_000,
        rl_flags=("--eval-every", "1000"),
    ),
    # the paper's central experiment on the shipped files (issue 42): return against H up to 31 with
    # a T = 32 DWM (its figure "one_step_compare", its table "rollout_length"), DWM-TD3BC and DWM-IQL
    # against OneStep-TD3BC and OneStep-IQL at the same H, the model-free twins as the reference; the
    # DWMs and one-step models shipped in data/ (small preset, 95% of the episodes, the shipped
    # budgets); one rollout cache per file; 20,000 RL iterations evaluated every 2,000; a record per
    # run in docs/horizon/
    "local-horizon": dataclasses.replace(
        LOCAL,
        datasets=LOCAL_HORIZON_DATA,
        dwm_horizons=HORIZONS,
        onestep_horizons=HORIZONS,
        transformer_algorithms=(),
        sequence_length=32,
        dwm_rl_iterations=20_000,
        onestep_rl_iterations=20_000,
        model_free_iterations=20_000,
        rl_flags=("--eval-every", "2000"),
        dwm_checkpoints={name: f"data/{name}.t32.dwm.pt" for name in LOCAL_HORIZON_DATA},
        onestep_checkpoints={name: f"data/{name}.onestep.pt" for name in LOCAL_HORIZON_DATA},
        shared_cache=True,
        record_dir="docs/horizon",
    ),
    # the paper's protocol at its budgets (App. D) on hopper-medium at D4RL's size (issue 54): DWM-TD3BC and
    # DWM-IQL to 5e5 iterations, OneStep-TD3BC and -IQL to 2e5, TD3+BC and IQL to 1e6, H = 5 for both models
    # (the README's command), the default g_eval, seeds 1-3, 10 episodes every 25,000 iterations; the models
    # trained beforehand with their held-out error measured (docs/protocol.md), one rollout cache shared by
    # the DWM runs, a record per run in docs/protocol/
    "protocol-hopper": dataclasses.replace(
        PAPER,
        datasets=("hopper-medium-1m-local",),
        dwm_algorithms=("td3bc", "iql"),
        dwm_horizons=(5,),
        rtgs={},
        onestep_algorithms=("td3bc", "iql"),
        onestep_horizons=(5,),
        transformer_algorithms=(),
        decision_diffuser=False,
        seeds=(1, 2, 3),
        da_algorithms=(),
        relabel_horizons=(),
        rl_flags=("--eval-every", "25000", "--eval-episodes", "10"),
        futures_per_pair=4,
        dwm_checkpoints={"hopper-medium-1m-local": "data/hopper-medium-1m-local.dwm.pt"},
        onestep_checkpoints={"hopper-medium-1m-local": "data/hopper-medium-1m-local.onestep.pt"},
        shared_cache=True,
        record_dir="docs/protocol",
    ),
    # a handful of tiny runs, for the test
    "smoke": Grid(
        datasets=("hopper-medium-local",),
        dwm_algorithms=("td3bc",),
        dwm_horizons=(3,),
        rtgs={},
        onestep_algorithms=("iql",),
        onestep_horizons=(2,),
        transformer_algorithms=("td3bc",),
        transformer_horizons=(2,),
        model_free=("iql",),
        decision_diffuser=True,
        decision_diffuser_flags=(
            "--preset",
            "small",
            "--sequence-length",
            "8",
            "--num-iterations",
            "5",
        ),
        seeds=(1,),
        sequence_length=4,
        dwm_flags=("--preset", "small", "--num-iterations", "20", "--log-every", "10"),
        onestep_model_iterations=20,
        transformer_flags=("--preset", "small", "--model-iterations", "5")
        + ("--model-batch-size", "8", "--warmup-steps", "2"),
        dwm_rl_iterations=20,
        onestep_rl_iterations=20,
        transformer_rl_iterations=20,
        model_free_iterations=20,
        rl_flags=("--eval-every", "20", "--eval-episodes", "1", "--log-every", "10"),
        futures_per_pair=0,  # on the fly: 20 iterations need 2,560 futures, a cache all 20,000 pairs
        da_algorithms=("iql",),
        da_flags=("--preset", "small", "--model-iterations", "20", "--log-every", "10"),
        relabel_horizons=(2,),
    ),
}


@dataclass
class Args:
    grid: str = "local"
    """one of GRIDS: paper, paper-long-horizon, paper-mazes, local, local-mazes, local-da, local-relabel,
    local-horizon, protocol-hopper, smoke"""
    output_dir: str = "runs/sweep"
    """where every model and run goes"""
    address: str | None = None
    """None starts Ray on this machine; `auto` or HOST:PORT joins a running Ray cluster"""
    num_cpus: int | None = None
    """CPUs of the Ray started on this machine (None: all of them)"""
    cpus_per_run: float = 1.0
    """CPUs Ray reserves for each task (its torch threads)"""
    gpus_per_run: float = 0.0
    """GPUs Ray reserves for each task: a fraction lets several runs share one GPU"""
    methods: tuple[str, ...] = ()
    """only the RL runs of these methods (TD3BC IQL, say, while the models still train); empty: all"""


def flag_value(flags: tuple[str, ...], name: str, default: int) -> int:
    """The value of `name` among a grid's flags, or the script's default."""
    return int(flags[flags.index(name) + 1]) if name in flags else default


def dataset_flags(dataset: str) -> list[str]:
    if dataset in LOCAL_DATA:
        path, eval_env = LOCAL_DATA[dataset]
        return ["--dataset-path", str(ROOT / path), "--eval-env", eval_env]
    return ["--env", dataset]


def build_missing_mazes(datasets: tuple[str, ...]) -> None:
    """A local maze file missing from data/ is built first, by the shipped one's recipe (seconds)."""
    for dataset in datasets:
        path, eval_env = LOCAL_DATA.get(dataset, ("", ""))
        if dataset in LOCAL_MAZES and not (ROOT / path).exists():
            build = [sys.executable, str(ROOT / "tools" / "build_dataset.py"), "--env", eval_env]
            print(f"building {path}", flush=True)
            subprocess.run([*build, *MAZE_BUILD, "--output-dir", str(ROOT / "data")], check=True)


def completed(folder: Path) -> bool:
    """Whether a run under `folder` reached its last iteration (the scripts rewrite results.json per evaluation)."""
    for path in folder.glob("*/results.json"):
        results = json.loads(path.read_text())
        if results["iterations_done"] == results["config"]["num_iterations"]:
            return True
    return False


def dwm_done(checkpoint: Path, iterations: int) -> bool:
    return (
        checkpoint.exists()
        and torch.load(checkpoint, map_location="cpu", weights_only=False)["iteration"]
        >= iterations
    )


def write_record(record: dict, command: list[str]) -> None:
    """A finished run's record (`record`: its path, run folder, dataset, method, H and seed), from its
    results.json, written atomically: what the study's tables read once runs/ is gone. Its clocks
    are the script's, every sitting's to the end (a sitting's own would miss those cut before)."""
    results_path = max(Path(record["folder"]).glob("*/results.json"), key=os.path.getmtime)
    results = json.loads(results_path.read_text())
    keys = ("mean_raw_target", "target_outside_fraction", "target_bound", "warned_at", "diverged",
            "diverged_at", "data_return_max", "iterations_per_second")  # fmt: skip
    entry = {key: record[key] for key in ("dataset", "method", "horizon", "seed")}
    entry |= {"evaluations": results["evaluations"], **{key: results.get(key) for key in keys}}
    cache = results.get("rollout_cache")  # its path is the machine's, not the record's; its size
    entry["rollout_cache"] = {key: cache[key] for key in ("source", "seconds")} if cache else None
    if cache and Path(cache["path"]).exists():
        entry["rollout_cache"]["bytes"] = Path(cache["path"]).stat().st_size
    shown = [Path(part).relative_to(ROOT).as_posix() if part.startswith(str(ROOT)) else part
             for part in command[1:]]  # fmt: skip
    clocks = {key: round(results[key], 1) for key in ("wall_time_s", "cpu_time_s")}
    gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else "no GPU"  # the run's view
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {gpu}"
    entry |= clocks | {"command": " ".join(shown), "machine": machine}
    if "--dataset-path" in command:  # the file the run read, by its size and hash
        data = Path(command[command.index("--dataset-path") + 1])
        with h5py.File(data, "r") as file:
            entry["transitions"] = len(file["rewards"])
        entry["dataset_sha256"] = hashlib.sha256(data.read_bytes()).hexdigest()
    path = Path(record["path"])
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(handle, "w") as out:
        json.dump(entry, out, indent=1)
    os.replace(tmp, path)


@ray.remote
def run_task(
    name: str,
    command: list[str],
    log: str,
    done: bool,
    threads: int,
    record: dict | None,
    *models: dict,
) -> dict:
    """Run one command line, its output into `log`, unless it is already complete; after the model tasks it needs.
    With `record`, a finished run's record is written (write_record)."""
    dataset = name.split(" ")[0]  # another file's cache only orders the queue (submit)
    failed = [model["name"] for model in models
              if model["status"] == "failed" and model["name"].split(" ")[0] == dataset]  # fmt: skip
    if failed:
        return {
            "name": name,
            "status": "failed",
            "seconds": 0.0,
            "log": f"its model {failed[0]} failed",
        }
    if done:
        return {"name": name, "status": "skipped", "seconds": 0.0, "log": ""}
    log_path, start = Path(log), time.time()
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("a") as out:  # a resumed run's log keeps its earlier sittings
        out.write(" ".join(command) + "\n")
        out.flush()
        env = os.environ | {"OMP_NUM_THREADS": str(threads)}
        child = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
        status = "done" if child.wait() == 0 else "failed"
    if status == "done" and record:
        write_record(record, command)
    tail = "\n".join(log_path.read_text().splitlines()[-5:]) if status == "failed" else ""
    return {"name": name, "status": status, "seconds": time.time() - start, "log": tail}


def submit(grid: Grid, args: Args) -> list:
    """Both stages of the grid as Ray tasks; an RL task receives its model task's ref, so Ray runs it after."""
    out, python, threads = Path(args.output_dir), sys.executable, max(1, int(args.cpus_per_run))
    task = run_task.options(num_cpus=args.cpus_per_run, num_gpus=args.gpus_per_run)
    refs, queue = [], []  # the models' tasks; the runs (seed, dataset, its flags, the run)
    for dataset in grid.datasets:
        data = dataset_flags(dataset)
        models = out / dataset / "models"
        shipped_dwm = grid.dwm_checkpoints.get(dataset)
        dwm = ROOT / shipped_dwm if shipped_dwm else models / f"dwm-T{grid.sequence_length}.pt"
        dwm_command = [
            python,
            str(ROOT / "train_dwm.py"),
            *data,
            "--sequence-length",
            str(grid.sequence_length),
        ]
        dwm_command += [*grid.dwm_flags, "--checkpoint", str(dwm), "--output-dir", str(models)]
        dwm_command += ["--resume"] if dwm.with_suffix(".resume.pt").exists() else []
        iterations = flag_value(grid.dwm_flags, "--num-iterations", 2_000_000)
        dwm_ref = None
        if (grid.dwm_algorithms or grid.relabel_horizons) and not shipped_dwm:
            log, done = str(dwm.with_suffix(".log")), dwm_done(dwm, iterations)
            dwm_ref = task.remote(f"{dataset} DWM", dwm_command, log, done, threads, None)
        da_model = models / "da.pt"
        da_command = [python, str(ROOT / "data_augmentation.py"), *data, *grid.da_flags]
        da_command += ["--model-only", "--model-checkpoint", str(da_model)]
        da_ref = None
        if grid.da_algorithms:
            log = str(da_model.with_suffix(".log"))
            da_ref = task.remote(
                f"{dataset} transition model", da_command, log, da_model.exists(), threads, None
            )
        shipped_onestep = grid.onestep_checkpoints.get(dataset)
        onestep = ROOT / shipped_onestep if shipped_onestep else models / "onestep.pt"
        onestep_command = [
            python,
            str(ROOT / "onestep_mve.py"),
            *data,
            "--model-only",
            "--model-checkpoint",
        ]
        onestep_command += [str(onestep), "--model-iterations", str(grid.onestep_model_iterations)]
        onestep_ref = None
        if grid.onestep_algorithms and not shipped_onestep:
            log = str(onestep.with_suffix(".log"))
            onestep_ref = task.remote(
                f"{dataset} one-step model", onestep_command, log, onestep.exists(), threads, None
            )
        transformer = models / f"transformer-T{grid.sequence_length}.pt"
        transformer_command = [python, str(ROOT / "transformer_mve.py"), *data, "--model-only"]
        transformer_command += [
            "--sequence-length",
            str(grid.sequence_length),
            *grid.transformer_flags,
        ]
        transformer_command += ["--model-checkpoint", str(transformer)]
        transformer_ref = None
        if grid.transformer_algorithms:
            log = str(transformer.with_suffix(".log"))
            transformer_ref = task.remote(
                f"{dataset} Transformer",
                transformer_command,
                log,
                transformer.exists(),
                threads,
                None,
            )
        refs += [ref for ref in (dwm_ref, onestep_ref, transformer_ref, da_ref) if ref]

        runs = []  # (method, setting, command, model ref or None)
        for algorithm in grid.dwm_algorithms:
            for horizon in grid.dwm_horizons:
                for rtg in grid.rtgs.get(dataset, (None,)):
                    flags = ["--checkpoint", str(dwm), "--horizon", str(horizon)]
                    flags += ["--futures-per-pair", str(grid.futures_per_pair)]
                    flags += ["--rtg", str(rtg)] if rtg is not None else []
                    setting = f"H{horizon}" + (f"-rtg{rtg}" if rtg is not None else "")
                    command = [python, str(ROOT / f"dwm_{algorithm}.py"), *flags]
                    runs.append(
                        (
                            f"DWM-{algorithm.upper()}",
                            setting,
                            command,
                            grid.dwm_rl_iterations,
                            dwm_ref,
                        )
                    )
        for algorithm in grid.onestep_algorithms:
            for horizon in grid.onestep_horizons:
                command = [
                    python,
                    str(ROOT / "onestep_mve.py"),
                    "--algo",
                    algorithm,
                    "--horizon",
                    str(horizon),
                ]
                command += ["--model-checkpoint", str(onestep)]
                runs.append(
                    (
                        f"OneStep-{algorithm.upper()}",
                        f"H{horizon}",
                        command,
                        grid.onestep_rl_iterations,
                        onestep_ref,
                    )
                )
        for algorithm in grid.transformer_algorithms:
            for horizon in grid.transformer_horizons:
                command = [
                    python,
                    str(ROOT / "transformer_mve.py"),
                    "--algo",
                    algorithm,
                    "--horizon",
                    str(horizon),
                ]
                command += [
                    "--model-checkpoint",
                    str(transformer),
                    "--futures-per-pair",
                    str(grid.futures_per_pair),
                ]
                runs.append(
                    (
                        f"T-{algorithm.upper()}",
                        f"H{horizon}",
                        command,
                        grid.transformer_rl_iterations,
                        transformer_ref,
                    )
                )
        for algorithm in grid.model_free:
            command = [python, str(ROOT / f"dwm_{algorithm}.py"), "--world-model", "none"]
            runs.append(
                (algorithm.upper(), "model-free", command, grid.model_free_iterations, None)
            )
        for horizon in grid.relabel_horizons:  # the paper's ablation pair: both without lambda
            flags = ["--checkpoint", str(dwm), "--horizon", str(horizon)]
            for method, script, extra in (("DWM-IQL(R)", "dwm_iql_relabel.py", []),
                                          ("DWM-IQL-nolambda", "dwm_iql.py", ["--lam", "1"])):  # fmt: skip
                command = [python, str(ROOT / script), *flags, *extra]
                runs.append((method, f"H{horizon}", command, grid.dwm_rl_iterations, dwm_ref))
        for algorithm in grid.da_algorithms:
            command = [python, str(ROOT / "data_augmentation.py"), "--algo", algorithm]
            command += ["--model-checkpoint", str(da_model)]
            runs.append(
                (f"DA-{algorithm.upper()}", "default", command, grid.model_free_iterations, da_ref)
            )
        if grid.decision_diffuser:
            for rtg in grid.rtgs.get(dataset, (None,)):
                command = [
                    python,
                    str(ROOT / "decision_diffuser.py"),
                    *grid.decision_diffuser_flags,
                ]
                command += ["--rtg", str(rtg)] if rtg is not None else []
                iterations = flag_value(grid.decision_diffuser_flags, "--num-iterations", 2_000_000)
                runs.append(
                    (
                        "DD",
                        f"rtg{rtg}" if rtg is not None else "default-rtg",
                        command,
                        iterations,
                        None,
                    )
                )
        methods = dict.fromkeys(run[0] for run in runs)  # the grid's, in its order
        unknown = set(args.methods) - set(methods)
        if unknown:
            sys.exit(f"error: --methods {min(unknown)} is not a method of this grid; choose from "
                     f"{', '.join(methods)}")  # fmt: skip
        runs = [run for run in runs if not args.methods or run[0] in args.methods]
        queue += [(seed, dataset, data, *run) for run in runs for seed in grid.seeds]
    cache_refs = {}  # dataset: the run that samples its shared cache
    for seed, dataset, data, method, setting, command, iterations, model_ref in sorted(
        queue, key=lambda run: run[0]
    ):  # seed by seed: a sitting that stops early leaves whole seeds, not whole methods
        folder = out / dataset / method / setting / f"seed{seed}"
        command_line = [*command, *data, "--seed", str(seed), "--num-iterations", str(iterations)]
        command_line += [*grid.rl_flags, "--output-dir", str(folder)]
        name = f"{dataset} {method} {setting} seed {seed}"
        record = None
        if grid.record_dir:
            path = ROOT / grid.record_dir / f"{dataset}__{method}__{setting}__seed{seed}.json"
            horizon = int(setting[1:]) if setting.startswith("H") else None
            record = {"path": str(path), "folder": str(folder), "dataset": dataset,
                      "method": method, "horizon": horizon, "seed": seed}  # fmt: skip
        done = completed(folder) or bool(record) and Path(record["path"]).exists()
        # a run cut mid-way (its resume.pt, written at each evaluation) goes on from its last one
        command_line += ["--resume"] if not done and any(folder.glob("*/resume.pt")) else []
        models = [model_ref] if model_ref else []
        if grid.shared_cache and method.startswith("DWM-"):
            (out / dataset / "rollout_cache").mkdir(parents=True, exist_ok=True)
            folder.mkdir(parents=True, exist_ok=True)
            if not (folder / "rollout_cache").is_symlink():
                (folder / "rollout_cache").symlink_to((out / dataset / "rollout_cache").absolute())
        samples_cache = grid.shared_cache and method.startswith("DWM-") and not done
        samples_cache = samples_cache and dataset not in cache_refs
        if grid.shared_cache and not samples_cache:  # every later run waits for every cache known
            # so far, not only the DWM runs of its file: Ray starts a task whose inputs came late
            # after those that had theirs, so runs waiting on different caches would go file by file
            models += list(cache_refs.values())
        ref = task.remote(name, command_line, str(folder / "log.txt"), done, threads, record,
                          *models)  # fmt: skip
        if samples_cache:
            cache_refs[dataset] = ref
        refs.append(ref)
    return refs


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.grid not in GRIDS:
        sys.exit(f"error: --grid {args.grid!r} is not one of {', '.join(GRIDS)}")
    if args.cpus_per_run <= 0 or args.gpus_per_run < 0:
        sys.exit("error: --cpus-per-run must be positive and --gpus-per-run at least 0")
    ray.init(
        address=args.address,
        num_cpus=args.num_cpus if args.address is None else None,
        include_dashboard=False,
    )
    start = time.time()
    build_missing_mazes(GRIDS[args.grid].datasets)
    pending = submit(GRIDS[args.grid], args)
    total, finished = len(pending), []
    print(
        f"{total} tasks of grid {args.grid} on Ray ({ray.cluster_resources().get('CPU', 0):.0f} CPUs)",
        flush=True,
    )
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        result = ray.get(ready[0])
        finished.append(result)
        ran = [r["seconds"] for r in finished if r["status"] == "done"]
        slots = max(1, int(ray.cluster_resources().get("CPU", 1) / args.cpus_per_run))
        eta = f"{sum(ran) / len(ran) * len(pending) / slots / 60:.0f} min" if ran else "-"
        counts = {
            status: sum(r["status"] == status for r in finished)
            for status in ("done", "skipped", "failed")
        }
        print(f"[{len(finished)}/{total}] {result['status']}: {result['name']} ({result['seconds']:.0f} s) | "
              f"done {counts['done']}, skipped {counts['skipped']}, failed {counts['failed']}, "
              f"queued or running {len(pending)} | eta {eta}", flush=True)  # fmt: skip
        if result["status"] == "failed":
            print("    " + result["log"].replace("\n", "\n    "), flush=True)
    failed = [r["name"] for r in finished if r["status"] == "failed"]
    print(
        f"sweep {args.grid}: {total - len(failed)} of {total} tasks complete in {(time.time() - start) / 60:.1f} min"
    )
    if failed:
        sys.exit(f"error: {len(failed)} tasks failed, first {failed[0]}; rerun to retry only those")

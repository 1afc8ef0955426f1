"""BENCHMARKS.md's long maze table: DWM-TD3BC, TD3+BC, DWM-IQL and IQL on the three local mazes at
100,000 RL iterations (5x the first table's), evaluated every 5,000, seeds 1-3; Decision Diffuser at
the budget that fits this machine (`--dd-iterations`, after all the others).

Every run is the script's own command line on the shipped files (`data/maze2d-{maze}-local.hdf5` and
the small DWM beside it, so that every run uses the same one), one torch thread each; the DWM runs
share one rollout cache per maze (`{output-dir}/rollout_cache`). Each finished run is appended to
`--record` (atomically) with its evaluations, the mean raw target and the alarm, the data's size,
the wall time and whether its cache was sampled or loaded: a run already recorded is skipped and
one cut mid-way goes on from its last evaluation (`--resume`), so a table too long for one sitting
is finished later from the records. `--table` prints the table:
best and last three evaluations (CORL's columns), rliable's IQM and P(DWM-X > X) over the runs;
`--figure` draws the learning curves from them.

    python benchmarks/maze_long.py --jobs 2                  # run what is not recorded yet
    python benchmarks/maze_long.py --table                   # the table from the records
    python benchmarks/maze_long.py --table --seeds 1 2       # of seeds 1 and 2 alone
    python benchmarks/maze_long.py --table --mazes umaze     # of one maze
    python benchmarks/maze_long.py --figure docs/maze2d/long_curves.png   # the curves
"""

import itertools
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from dwm_td3bc import load_dataset, save_atomically  # the scripts' loader and atomic write

# method: script, its flags beside the data's (the DWM ones at the maze table's H = 7)
METHODS = {
    "DWM-TD3BC": ("dwm_td3bc.py", ("--horizon", "7")),
    "TD3+BC": ("dwm_td3bc.py", ("--world-model", "none")),
    "DWM-IQL": ("dwm_iql.py", ("--horizon", "7")),
    "IQL": ("dwm_iql.py", ("--world-model", "none")),
    "DD": ("decision_diffuser.py", ("--preset", "small")),  # its own U-Net, at --dd-iterations
    # the settings' arms (issue 44), not run unless --methods names them: less behaviour cloning
    # (BENCHMARKS.md, DWM-TD3BC's fall), and DWM-IQL's target without the lambda-return's mix of
    # imagined steps (lambda 1: the H-step return alone) or with one imagined step (H 1: IQL's target on the model's step)
    "DWM-TD3BC alpha 10": ("dwm_td3bc.py", ("--horizon", "7", "--alpha", "10")),
    "TD3+BC alpha 10": ("dwm_td3bc.py", ("--world-model", "none", "--alpha", "10")),
    "DWM-TD3BC alpha 5": ("dwm_td3bc.py", ("--horizon", "7", "--alpha", "5")),
    "TD3+BC alpha 5": ("dwm_td3bc.py", ("--world-model", "none", "--alpha", "5")),
    "DWM-IQL lambda 1": ("dwm_iql.py", ("--horizon", "7", "--lam", "1")),
    "DWM-IQL H 1": ("dwm_iql.py", ("--horizon", "1")),
}
# the paper's numbers on D4RL's files (its sparse-reward table, 0-1 times 100) and CORL's last
# scores on D4RL's maze2d files: other data, other references
PAPER = {"umaze": {"DWM-TD3BC": 36, "TD3+BC": 5, "DWM-IQL": 39, "IQL": 8, "DD": 40},
         "medium": {"DWM-TD3BC": 57, "TD3+BC": 0, "DWM-IQL": 41, "IQL": 10, "DD": 20},
         "large": {"DWM-TD3BC": 28, "TD3+BC": -1, "DWM-IQL": 11, "IQL": 1, "DD": 2}}  # fmt: skip
CORL = {"umaze": {"TD3+BC": "99 / 29", "IQL": "51 / 42"},  # best / last, as CORL's tables give them
        "medium": {"TD3+BC": "151 / 59", "IQL": "123 / 35"},
        "large": {"TD3+BC": "198 / 97", "IQL": "162 / 62"}}  # fmt: skip


@dataclass
class Args:
    mazes: tuple[str, ...] = ("umaze", "medium", "large")
    """the local mazes to run (maze2d-{maze}-local)"""
    methods: tuple[str, ...] = ("DWM-TD3BC", "TD3+BC", "DWM-IQL", "IQL", "DD")
    """of METHODS (DD's runs after the others: the slowest per iteration; the settings' arms last)"""
    seeds: tuple[int, ...] = (1, 2, 3)
    """seeds of every method"""
    num_iterations: int = 100_000
    """RL iterations of every run but DD's"""
    dd_iterations: int = 2_000
    """DD's training iterations: it trains its own T = 32 U-Net (2.5 it/s here) and plans at every
    evaluation step (about 75 ms an action), so 2,000 and one evaluation fit a sitting of 2 cores"""
    eval_every: int = 5_000
    """evaluations every this many iterations"""
    futures_per_pair: int = 4
    """M of the DWM runs' shared rollout cache"""
    jobs: int = 1
    """runs at once (one torch thread each)"""
    output_dir: str = "runs/maze_long"
    """the runs' folders and the shared caches"""
    record: str = "docs/maze2d/long.json"
    """the records, one per finished run"""
    table: bool = False
    """print the table from the records instead of running"""
    figure: str | None = None
    """draw the learning curves from the records into this PNG instead of running"""


def run(args: Args, maze: str, method: str, seed: int) -> dict:
    """One run as its command line; its record from its results.json. Every run writes under the
    one --output-dir, where the DWM runs of a maze find the rollout cache that the first wrote."""
    script, flags = METHODS[method]
    data = f"data/maze2d-{maze}-local"
    checkpoint = ("--checkpoint", f"{data}.dwm.pt") if "DWM" in method else ()
    cache = ("--futures-per-pair", str(args.futures_per_pair)) if "DWM" in method else ()
    iterations = args.dd_iterations if method == "DD" else args.num_iterations
    exp_name = method.lower().replace("+", "").replace("-", "_").replace(" ", "_")  # dwm_td3bc, ...
    command = [sys.executable, script, "--dataset-path", f"{data}.hdf5", *flags, *checkpoint,
               *cache, "--seed", str(seed), "--num-iterations", str(iterations),
               "--eval-every", str(args.eval_every), "--output-dir", args.output_dir,
               "--exp-name", exp_name]  # fmt: skip
    runs = f"maze2d-{maze}-local__{exp_name}__{seed}__*"  # a run cut mid-way goes on (--resume)
    command += ["--resume"] if any(Path(args.output_dir).glob(f"{runs}/resume.pt")) else []
    start, log = time.time(), Path(args.output_dir) / "logs" / f"{maze}-{method}-{seed}.txt"
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as out:
        env = os.environ | {"OMP_NUM_THREADS": "1"}
        child = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
        _, status, usage = os.wait4(child.pid, 0)  # the run's own CPU time, whatever runs beside it
    if os.waitstatus_to_exitcode(status) != 0:
        return {"maze": maze, "method": method, "seed": seed, "failed": log.read_text()[-300:]}
    folders = Path(args.output_dir).glob(runs)
    results = json.loads((max(folders, key=os.path.getmtime) / "results.json").read_text())
    return {
        "maze": f"maze2d-{maze}-local", "method": method, "seed": seed,
        "iterations": [e["iteration"] for e in results["evaluations"]],
        "scores": [round(e["normalized_mean"], 2) for e in results["evaluations"]],
        **{key: results.get(key) for key in ("mean_raw_target", "target_outside_fraction",
                                             "warned_at", "diverged", "data_return_max")},
        "transitions": len(load_dataset(None, f"{data}.hdf5", "", None).rewards),
        "rollout_cache": results.get("rollout_cache"),
        "wall_time_s": round(time.time() - start),
        "cpu_time_s": round(usage.ru_utime + usage.ru_stime),
        "command": " ".join(command[1:]),
    }  # fmt: skip


def print_table(records: list[dict]) -> None:
    from report import bootstrap, iqm_and_mean, probability_of_improvement

    runs = {}
    for r in records:
        runs.setdefault((r["maze"], r["method"]), []).append(np.array(r["scores"]))
    print("| maze | method | best | last three | mean raw target (outside; warned, diverged) | "
          "seeds | the paper | CORL best / last |\n" + "| --- " * 8 + "|")  # fmt: skip
    for (maze, method), scores in sorted(runs.items()):
        rows = [r for r in records if (r["maze"], r["method"]) == (maze, method)]
        best = [s.max() for s in scores]
        last = [s[-3:].mean() for s in scores]
        watch = "(no critic)"  # DD's: it has no TD target
        if method != "DD":
            target = np.mean([r["mean_raw_target"] for r in rows])
            outside = np.mean([r["target_outside_fraction"] for r in rows])
            warned = sum(r["warned_at"] is not None for r in rows)
            diverged = sum(r["diverged"] for r in rows)
            watch = f"{target:.1f} ({outside:.2%}; {warned}/{len(rows)}, {diverged}/{len(rows)})"
        paper, corl = (table[maze.split("-")[1]].get(method, "") for table in (PAPER, CORL))
        print(f"| {maze} | {method} | {np.mean(best):.1f} ± {np.std(best):.1f} | "
              f"{np.mean(last):.1f} ± {np.std(last):.1f} | {watch} | "
              f"{len(rows)} | {paper} | {corl} |")  # fmt: skip
    for maze in sorted({r["maze"] for r in records}):  # the whole-run cost that a sweep pays
        rows = {x: [r for r in records if (r["maze"], r["method"]) == (maze, x)]
                for x in ("DWM-TD3BC", "DWM-IQL", "TD3+BC", "IQL")}  # fmt: skip
        counts = {len(runs_of_method) for runs_of_method in rows.values()}
        if len(counts) > 1 or counts == {0}:
            continue  # the maze's runs are not all in
        dwm_rows = rows["DWM-TD3BC"] + rows["DWM-IQL"]
        sampled = sum(r["rollout_cache"]["seconds"] for r in dwm_rows
                      if r["rollout_cache"]["source"] == "sampled")  # fmt: skip
        cache = (f"the shared cache sampled in {sampled:.0f} s" if sampled else
                 "its cache sampled by a run not recorded: not in the ratio")  # fmt: skip
        for unit in ("wall_time_s", "cpu_time_s"):  # CPU time: the runs' own, whatever ran beside
            if all(unit in r for v in rows.values() for r in v):
                total = {x: sum(r[unit] for r in v) for x, v in rows.items()}
                ratio = (total["DWM-TD3BC"] + total["DWM-IQL"]) / (total["TD3+BC"] + total["IQL"])
                print(f"\n{maze}: DWM-TD3BC + DWM-IQL, {len(rows['IQL'])} seeds each, cost "
                      f"{ratio:.2f}x TD3+BC + IQL in {unit} ({cache})")  # fmt: skip
    for dwm, twin in ((x, twin_of(x)) for x in METHODS if x.startswith("DWM-")):
        mazes = sorted({m for m, x in runs if x == dwm} & {m for m, x in runs if x == twin})
        seeds = min((len(runs[m, x]) for m in mazes for x in (dwm, twin)), default=0)
        if not mazes or seeds == 0:
            continue
        last = {x: np.array([[s[-3:].mean() for s in runs[m, x][:seeds]] for m in mazes]).T
                for x in (dwm, twin)}  # fmt: skip  # (seeds, mazes)
        (iqm_dwm, _), (low, high) = bootstrap(iqm_and_mean, last[dwm])
        (iqm_twin, _), (low_t, high_t) = bootstrap(iqm_and_mean, last[twin])
        p, (p_low, p_high) = bootstrap(probability_of_improvement, last[dwm], last[twin])
        print(f"\n{dwm} against {twin} on {', '.join(mazes)} ({seeds} seeds, last three): IQM "
              f"{iqm_dwm:.1f} [{low[0]:.1f}, {high[0]:.1f}] against {iqm_twin:.1f} "
              f"[{low_t[0]:.1f}, {high_t[0]:.1f}]; P({dwm} > {twin}) = {float(np.ravel(p)[0]):.2f} "
              f"[{float(np.ravel(p_low)[0]):.2f}, {float(np.ravel(p_high)[0]):.2f}]")  # fmt: skip


def twin_of(method: str) -> str:
    """The model-free run a DWM run is held against: at the same alpha (TD3+BC alpha 10 for DWM-TD3BC
    alpha 10), else the family's default (IQL for every DWM-IQL arm)."""
    twin = method.replace("DWM-TD3BC", "TD3+BC").replace("DWM-IQL", "IQL")
    return twin if twin in METHODS else twin.split(" ")[0]


def print_best_settings(records: list[dict]) -> None:
    """Each method at its own best setting per maze (the paper's protocol: the best mean of the last
    three over the settings run for all its seeds), DWM-X against X."""
    last = {}
    for r in records:
        last.setdefault((r["maze"], r["method"]), []).append(np.mean(r["scores"][-3:]))

    def best_arm(maze: str, side: str) -> str | None:  # of the arms with the side's most seeds
        arms = [x for m, x in last if m == maze and x.split(" ")[0] == side]
        if not arms:
            return None
        seeds = max(len(last[maze, x]) for x in arms)
        full = [x for x in arms if len(last[maze, x]) == seeds]
        return max(full, key=lambda x: np.mean(last[maze, x]))

    for maze, family, twin in sorted({(m, x.split(" ")[0], twin_of(x.split(" ")[0]))
                                      for m, x in last if x.startswith("DWM-")}):  # fmt: skip
        dwm, other = best_arm(maze, family), best_arm(maze, twin)
        if other is None:  # no model-free run on this maze among the records chosen
            continue
        dwm_scores, other_scores = last[maze, dwm], last[maze, other]
        print(f"\n{maze}: each at its best setting, {dwm} {np.mean(dwm_scores):.1f} ± "
              f"{np.std(dwm_scores):.1f} against {other} {np.mean(other_scores):.1f} ± "
              f"{np.std(other_scores):.1f} (last three): "
              f"{np.mean(dwm_scores) - np.mean(other_scores):+.1f}")  # fmt: skip


def draw_curves(records: list[dict], path: Path) -> None:
    """DWM-X against X on every maze (a panel each), normalized score against RL iterations: the
    seeds' mean and, shaded, their lowest and highest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mazes = sorted({r["maze"] for r in records}, key=lambda m: ["umaze", "medium", "large"].index(
        m.split("-")[1]))  # fmt: skip
    pairs = (("DWM-TD3BC", "TD3+BC"), ("DWM-IQL", "IQL"))
    figure, axes = plt.subplots(2, len(mazes), figsize=(4 * len(mazes), 6.5), squeeze=False)
    for (row, pair), (column, maze) in itertools.product(enumerate(pairs), enumerate(mazes)):
        ax = axes[row, column]
        for method, color in zip(pair, ("tab:red", "tab:blue")):
            runs = [r for r in records if (r["maze"], r["method"]) == (maze, method)]
            if not runs:
                continue
            scores = np.array([r["scores"] for r in runs])  # (seeds, evaluations)
            x = np.array(runs[0]["iterations"]) / 1000
            ax.plot(x, scores.mean(0), color=color, label=f"{method} ({len(runs)} seeds)")
            ax.fill_between(x, scores.min(0), scores.max(0), color=color, alpha=0.2)
        ax.axhline(0, color="gray", lw=0.5)
        ax.set_title(maze, fontsize=10)
        ax.set_xlabel("RL iterations (thousands)")
        if column == 0:
            ax.set_ylabel("normalized score")
        ax.legend(fontsize=8, loc="upper right")
    figure.suptitle("The local mazes at 100,000 iterations: the seeds' mean and range "
                    "(docs/maze2d/long.json)", fontsize=10)  # fmt: skip
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    args = tyro.cli(Args)
    record = ROOT / args.record
    records = json.loads(record.read_text())["runs"] if record.exists() else []
    if args.figure:
        draw_curves([r for r in records if "failed" not in r], ROOT / args.figure)
        sys.exit(0)
    if args.table:  # of the runs that --mazes and --seeds name (--seeds 1 2: before seed 3 is in)
        named = [f"maze2d-{maze}-local" for maze in args.mazes]
        chosen = [r for r in records if "failed" not in r and r["seed"] in args.seeds
                  and r["maze"] in named]  # fmt: skip
        print_table(chosen)
        print_best_settings(chosen)
        sys.exit(0)
    done = {(r["maze"], r["method"], r["seed"]) for r in records if "failed" not in r}

    def order(task: tuple) -> tuple:
        """Maze by maze; in each, the first DWM run (it samples the maze's cache), the model-free
        runs beside it, then the DWM runs that load the cache; DD's runs after all the others, and
        the settings' arms last (there each DWM-TD3BC arm's seed 1 goes first, the cache's sampler)."""
        maze, method, seed = task
        loads_cache = "DWM" in method and (method.split(" ")[0], seed) != ("DWM-TD3BC", 1)
        return " " in method, method == "DD", args.mazes.index(maze), loads_cache, seed

    tasks = itertools.product(args.mazes, args.methods, args.seeds)
    todo = [t for t in sorted(tasks, key=order) if (f"maze2d-{t[0]}-local", *t[1:]) not in done]
    print(f"{len(todo)} runs to go, {args.jobs} at a time; records in {record}")

    def run_and_record(task: tuple) -> None:
        entry = run(args, *task)
        records.append(entry)  # one thread appends at a time: list.append is atomic in CPython
        save_atomically({"what": __doc__.splitlines()[0], "runs": records}, record)
        outcome = f"failed {entry['failed']}" if "failed" in entry else entry["scores"]
        print(f"{task}: {outcome}", flush=True)

    with ThreadPoolExecutor(args.jobs) as pool:
        list(pool.map(run_and_record, todo))

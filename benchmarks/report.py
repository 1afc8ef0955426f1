"""The paper's tables and figures from a folder of runs (a sweep's, or any): Markdown and PNG.

Every complete results.json under the folder (its `iterations_done` equal to its `num_iterations`) is one run;
runs of one dataset, algorithm, H and g_eval are the seeds of one setting. Two protocols stand side by side:
- the paper's: per dataset and algorithm, the (H, g_eval) with the best mean final score over seeds;
- a stricter one: one fixed H for every dataset (`--dwm-horizon`, `--onestep-horizon`) and the scripts' default
  g_eval, with the mean of the last three evaluations beside the final one, because selecting over a grid, or
  one noisy evaluation, flatters every method.
Each score is the mean +- std over seeds (D4RL normalized, 0-100), with the runs' mean TD target beside it, so
that a diverging critic shows in the table; for a D4RL dataset the paper's own number stands in a column beside.

    python benchmarks/report.py runs/sweep_local      # writes runs/sweep_local/report.md and its PNGs
"""

import json
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
import tyro

matplotlib.use("Agg")
import matplotlib.pyplot as plt

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from dwm_td3bc import DEFAULT_RTG  # the g_eval every DWM script takes by default

ONESTEP = ("OneStep-TD3BC", "OneStep-IQL", "OneStep-PQL")
DWM = ("DWM-TD3BC", "DWM-IQL", "DWM-PQL")
MODEL_FREE_TWIN = {"DWM-TD3BC": "TD3+BC", "DWM-IQL": "IQL"}
# The paper's scores (its tables of one-step against DWM and DWM against model-free, normalized 0-1), per D4RL
# dataset: OneStep-TD3BC, -IQL, -PQL, DWM-TD3BC, -IQL, -PQL, TD3+BC, IQL.
PAPER_COLUMNS = (*ONESTEP, *DWM, "TD3+BC", "IQL")
PAPER_SCORES = {
    "hopper-medium-v2": (0.39, 0.45, 0.63, 0.65, 0.54, 0.50, 0.58, 0.48),
    "walker2d-medium-v2": (0.39, 0.52, 0.74, 0.70, 0.76, 0.79, 0.77, 0.75),
    "halfcheetah-medium-v2": (0.44, 0.44, 0.45, 0.46, 0.44, 0.44, 0.47, 0.46),
    "hopper-medium-replay-v2": (0.26, 0.25, 0.32, 0.53, 0.61, 0.39, 0.53, 0.25),
    "walker2d-medium-replay-v2": (0.23, 0.24, 0.62, 0.46, 0.35, 0.35, 0.75, 0.48),
    "halfcheetah-medium-replay-v2": (0.43, 0.42, 0.42, 0.43, 0.41, 0.43, 0.43, 0.44),
    "hopper-medium-expert-v2": (0.31, 0.39, 0.43, 1.03, 0.90, 0.80, 0.90, 0.86),
    "walker2d-medium-expert-v2": (0.60, 0.57, 0.61, 1.10, 1.04, 1.10, 1.08, 1.09),
    "halfcheetah-medium-expert-v2": (0.27, 0.61, 0.61, 0.75, 0.71, 0.69, 0.73, 0.60),
}


@dataclass
class Args:
    folder: tyro.conf.Positional[str]
    """the folder of runs (searched for results.json at any depth)"""
    dwm_horizon: int = 5
    """H of the DWM methods in the strict protocol"""
    onestep_horizon: int = 1
    """H of the one-step methods in the strict protocol"""


@dataclass
class Setting:
    """The seeds of one dataset, algorithm, H and g_eval."""

    final: list[float]
    last_three: list[float]
    mean_target: list[float]

    def cell(self, scores: list[float]) -> str:
        return f"{np.mean(scores):.1f} ± {np.std(scores):.1f}"


def load_runs(folder: Path) -> dict[tuple, Setting]:
    """(dataset, algorithm, H, g_eval) -> its seeds; H and g_eval are None where the algorithm has none."""
    settings: dict[tuple, Setting] = {}
    for path in sorted(folder.rglob("results.json")):
        results = json.loads(path.read_text())
        if results.get("iterations_done") != results["config"]["num_iterations"]:
            continue  # an unfinished run
        algorithm, config = results["algorithm"], results["config"]
        horizon = config["horizon"] if algorithm in DWM + ONESTEP else None
        rtg = config["rtg"] if algorithm in DWM else None
        scores = [e["normalized_mean"] for e in results["evaluations"]]
        setting = settings.setdefault((results["dataset"], algorithm, horizon, rtg), Setting([], [], []))
        setting.final.append(scores[-1])
        setting.last_three.append(float(np.mean(scores[-3:])))
        setting.mean_target.append(results["mean_target"])
    return settings


def default_rtg(dataset: str) -> float:
    return DEFAULT_RTG[dataset.split("-")[0]][int("medium-expert" in dataset)]


def paper_choice(settings: dict[tuple, Setting], dataset: str, algorithm: str) -> tuple | None:
    """The paper's protocol: the setting with the best mean final score."""
    keys = [key for key in settings if key[:2] == (dataset, algorithm)]
    return max(keys, key=lambda key: np.mean(settings[key].final), default=None)


def strict_choice(settings: dict[tuple, Setting], dataset: str, algorithm: str, args: Args) -> tuple | None:
    """The strict protocol: one fixed H and the default g_eval for every dataset."""
    horizon = args.dwm_horizon if algorithm in DWM else args.onestep_horizon if algorithm in ONESTEP else None
    rtg = default_rtg(dataset) if algorithm in DWM else None
    key = (dataset, algorithm, horizon, rtg)
    return key if key in settings else None


def table(settings: dict[tuple, Setting], datasets: list[str], algorithms: tuple[str, ...], args: Args) -> str:
    """Markdown: a row per dataset and the average row; per algorithm, both protocols and the mean targets."""
    header = ["dataset"]
    for algorithm in algorithms:
        header += [f"{algorithm} paper's (final)", f"{algorithm} strict (final / last three)", "mean target"]
        header += [f"{algorithm} in the paper"] if any(d in PAPER_SCORES for d in datasets) else []
    rows, columns = [], defaultdict(list)
    for dataset in datasets:
        row = [dataset]
        for algorithm in algorithms:
            paper_key, strict_key = (
                paper_choice(settings, dataset, algorithm),
                strict_choice(settings, dataset, algorithm, args),
            )
            if paper_key:
                chosen = settings[paper_key]
                row.append(chosen.cell(chosen.final) + (f" (H {paper_key[2]})" if paper_key[2] else ""))
                columns[algorithm, "paper"].append(np.mean(chosen.final))
            else:
                row.append("")
            if strict_key:
                strict = settings[strict_key]
                row.append(f"{strict.cell(strict.final)} / {strict.cell(strict.last_three)}")
                row.append(f"{np.mean(strict.mean_target):.1f}")
                columns[algorithm, "strict"].append(np.mean(strict.final))
                columns[algorithm, "strict last three"].append(np.mean(strict.last_three))
            else:
                row += ["", ""]
            if any(d in PAPER_SCORES for d in datasets):
                paper = PAPER_SCORES.get(dataset)
                row.append(f"{100 * paper[PAPER_COLUMNS.index(algorithm)]:.1f}" if paper else "")
        rows.append(row)
    average = ["average"]
    for algorithm in algorithms:
        complete = {kind: values for (name, kind), values in columns.items() if name == algorithm}
        paper_mean = complete.get("paper", [])
        average.append(f"{np.mean(paper_mean):.1f}" if len(paper_mean) == len(datasets) else "")
        strict, last = complete.get("strict", []), complete.get("strict last three", [])
        average.append(f"{np.mean(strict):.1f} / {np.mean(last):.1f}" if len(strict) == len(datasets) else "")
        average.append("")
        if any(d in PAPER_SCORES for d in datasets):
            known = [PAPER_SCORES[d][PAPER_COLUMNS.index(algorithm)] for d in datasets if d in PAPER_SCORES]
            average.append(f"{100 * np.mean(known):.1f}" if len(known) == len(datasets) else "")
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows + [average]])


def plot_against(settings: dict[tuple, Setting], datasets: list[str], index: int, label: str, path: Path) -> bool:
    """Mean final score against H (index 2, log axis) or g_eval (index 3), a line per dataset and algorithm."""
    figure, axis = plt.subplots(figsize=(7, 4))
    drawn = False
    for dataset in datasets:
        for algorithm in DWM + ONESTEP:
            points = sorted(
                (key[index], np.mean(s.final)) for key, s in settings.items() if key[:2] == (dataset, algorithm)
            )
            if len({x for x, _ in points}) > 1:
                axis.plot(*zip(*points), marker="o", label=f"{algorithm}, {dataset}")
                drawn = True
    if drawn:
        axis.set(xlabel=label, ylabel="normalized score (final, mean over seeds)")
        if index == 2:
            axis.set_xscale("log")
        axis.legend(fontsize=7)
        figure.tight_layout()
        figure.savefig(path, dpi=120)
    plt.close(figure)
    return drawn


if __name__ == "__main__":
    args = tyro.cli(Args)
    folder = Path(args.folder)
    settings = load_runs(folder)
    if not settings:
        sys.exit(f"error: no complete results.json under {folder}; run benchmarks/sweep.py first")
    datasets = sorted({key[0] for key in settings})
    runs = sum(len(s.final) for s in settings.values())
    present = {key[1] for key in settings}
    parts = [
        f"# Results of {folder}\n",
        f"{runs} complete runs, {len(settings)} settings, {len(datasets)} datasets. D4RL normalized scores (0-100),",
        "mean ± std over seeds. The paper's protocol takes per dataset the (H, g_eval) with the best mean final score;",
        f"the strict one takes H = {args.dwm_horizon} (DWM), H = {args.onestep_horizon} (one-step) and the default",
        "g_eval everywhere. The mean target is the strict setting's mean TD target over the run.\n",
    ]
    onestep_vs_dwm = tuple(a for a in ONESTEP + DWM if a in present)
    if onestep_vs_dwm:
        parts += ["## One-step models against DWM\n", table(settings, datasets, onestep_vs_dwm, args), ""]
    pairs = tuple(a for dwm in MODEL_FREE_TWIN for a in (MODEL_FREE_TWIN[dwm], dwm) if a in present)
    if pairs:
        parts += ["## DWM against its model-free counterparts\n", table(settings, datasets, pairs, args), ""]
    for index, label, name in (
        (2, "simulation horizon H", "return_vs_horizon.png"),
        (3, "g_eval", "return_vs_rtg.png"),
    ):
        if plot_against(settings, datasets, index, label, folder / name):
            parts += [f"![score against {label}]({name})\n"]
    report = folder / "report.md"
    report.write_text("\n".join(parts))
    print(f"wrote {report} ({runs} runs)")

"""The paper's tables and figures from a folder of runs (a sweep's, or any): Markdown and PNG.

Every complete results.json under the folder (its `iterations_done` equal to its `num_iterations`) is one run;
runs of one dataset, algorithm, H and g_eval are the seeds of one setting. Two protocols stand side by side:
- the paper's: per dataset and algorithm, the (H, g_eval) with the best mean final score over seeds;
- a stricter one: one fixed H for every dataset (`--dwm-horizon`, `--onestep-horizon`) and the scripts' default
  g_eval, with the mean of the last three evaluations beside the final one, because selecting over a grid, or
  one noisy evaluation, flatters every method.
Each score is the mean +- std over seeds (D4RL normalized, 0-100), with the runs' mean raw TD target, the share
the bound clipped and the alarm's counts beside it, so that a diverging critic shows in the table; for a D4RL
dataset the paper's own number stands in a column beside.
The per-step prediction-error studies under the folder (`train_dwm.py --prediction-error`,
`benchmarks/prediction_error.py`) become one figure per dataset: the DWM, the one-step model and the
Transformer on the same held-out windows, the paper's compounding-error comparison.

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
from dwm_td3bc import DEFAULT_RTG, task_of  # the g_eval every DWM script takes by default
from transformer_mve import DEFAULT_RTG as TRANSFORMER_RETURN  # DT's return, the Transformer's
from transformer_mve import TASKS

ONESTEP = ("OneStep-TD3BC", "OneStep-IQL", "OneStep-PQL")
DWM = ("DWM-TD3BC", "DWM-IQL", "DWM-PQL")
TRANSFORMER = ("T-TD3BC", "T-IQL", "T-PQL")
SEQUENCE_MODELS = DWM + ONESTEP + TRANSFORMER  # the methods with a horizon H
RTG_CONDITIONED = DWM + TRANSFORMER + ("DD",)  # the methods with a g_eval
MODEL_FREE_TWIN = {"DWM-TD3BC": "TD3+BC", "DWM-IQL": "IQL"}
# The paper's scores (its tables of one-step against DWM, DWM against model-free and DWM against the Transformer,
# normalized 0-1), per D4RL dataset: OneStep-TD3BC, -IQL, -PQL, DWM-TD3BC, -IQL, -PQL, TD3+BC, IQL, T-TD3BC, T-IQL,
# and its table of DWM-TD3BC against Decision Diffuser: DD.
PAPER_COLUMNS = (*ONESTEP, *DWM, "TD3+BC", "IQL", "T-TD3BC", "T-IQL", "DD")
PAPER_SCORES = {
    "hopper-medium-v2": (0.39, 0.45, 0.63, 0.65, 0.54, 0.50, 0.58, 0.48, 0.58, 0.55, 0.49),
    "walker2d-medium-v2": (0.39, 0.52, 0.74, 0.70, 0.76, 0.79, 0.77, 0.75, 0.60, 0.72, 0.67),
    "halfcheetah-medium-v2": (0.44, 0.44, 0.45, 0.46, 0.44, 0.44, 0.47, 0.46, 0.42, 0.43, 0.49),
    "hopper-medium-replay-v2": (0.26, 0.25, 0.32, 0.53, 0.61, 0.39, 0.53, 0.25, 0.25, 0.26, 0.66),
    "walker2d-medium-replay-v2": (0.23, 0.24, 0.62, 0.46, 0.35, 0.35, 0.75, 0.48, 0.13, 0.23, 0.44),
    "halfcheetah-medium-replay-v2": (0.43, 0.42, 0.42, 0.43, 0.41, 0.43, 0.43, 0.44, 0.40, 0.39,
                                     0.38),
    "hopper-medium-expert-v2": (0.31, 0.39, 0.43, 1.03, 0.90, 0.80, 0.90, 0.86, 0.66, 0.62, 1.06),
    "walker2d-medium-expert-v2": (0.60, 0.57, 0.61, 1.10, 1.04, 1.10, 1.08, 1.09, 0.58, 1.03, 0.99),
    "halfcheetah-medium-expert-v2": (0.27, 0.61, 0.61, 0.75, 0.71, 0.69, 0.73, 0.60, 0.36, 0.44,
                                     0.91),
    # its sparse-reward table (App. "Additional Environments: Sparse-reward Tasks"): DWM-TD3BC, DWM-IQL,
    # TD3+BC, IQL and DD alone
    "maze2d-umaze-v1": (None, None, None, 0.36, 0.39, None, 0.05, 0.08, None, None, 0.40),
    "maze2d-medium-v1": (None, None, None, 0.57, 0.41, None, 0.00, 0.10, None, None, 0.20),
    "maze2d-large-v1": (None, None, None, 0.28, 0.11, None, -0.01, 0.01, None, None, 0.02),
}  # fmt: skip
# The models of the prediction-error studies, as their JSON files name them.
STUDY_MODELS = {"dwm": "DWM", "one_step": "one-step model", "transformer": "Transformer"}


@dataclass
class Args:
    folder: tyro.conf.Positional[str]
    """the folder of runs (searched for results.json at any depth)"""
    dwm_horizon: int = 5
    """H of the DWM and Transformer methods in the strict protocol"""
    onestep_horizon: int = 1
    """H of the one-step methods in the strict protocol"""


@dataclass
class Setting:
    """The seeds of one dataset, algorithm, H and g_eval."""

    final: list[float]
    last_three: list[float]
    mean_target: list[float | None]  # the raw mean TD target; None for DD, which has no critic
    clipped: list[float | None]  # the share of targets beyond the feasible range
    warned: list[bool]
    diverged: list[bool]

    def cell(self, scores: list[float]) -> str:
        return f"{np.mean(scores):.1f} ± {np.std(scores):.1f}"

    def alarm_cell(self) -> str:
        """The mean raw target, the share clipped, and how many seeds warned and diverged."""
        if None in self.mean_target:
            return ""
        seeds = len(self.mean_target)
        return (
            f"{np.mean(self.mean_target):.1f} ({np.mean(self.clipped):.2%}, {sum(self.warned)}/{seeds}, "
            f"{sum(self.diverged)}/{seeds})"
        )


def load_runs(folder: Path) -> dict[tuple, Setting]:
    """(dataset, algorithm, H, g_eval) -> its seeds; H and g_eval are None where the algorithm has none."""
    settings: dict[tuple, Setting] = {}
    for path in sorted(folder.rglob("results.json")):
        results = json.loads(path.read_text())
        if results.get("iterations_done") != results["config"]["num_iterations"]:
            continue  # an unfinished run
        algorithm, config = results["algorithm"], results["config"]
        horizon = config["horizon"] if algorithm in SEQUENCE_MODELS else None
        rtg = config["rtg"] if algorithm in RTG_CONDITIONED else None
        scores = [e["normalized_mean"] for e in results["evaluations"]]
        setting = settings.setdefault(
            (results["dataset"], algorithm, horizon, rtg), Setting([], [], [], [], [], [])
        )
        setting.final.append(scores[-1])
        setting.last_three.append(float(np.mean(scores[-3:])))
        setting.mean_target.append(results.get("mean_raw_target"))
        setting.clipped.append(results.get("target_outside_fraction"))
        setting.warned.append(bool(results.get("warned")))
        setting.diverged.append(bool(results.get("diverged")))
    return settings


def default_rtg(dataset: str, algorithm: str) -> float:
    task = task_of(dataset, None)
    if algorithm in TRANSFORMER:  # DT's target return, or the maze's expert return
        return TRANSFORMER_RETURN.get(task, TASKS[task]["expert"]) / TASKS[task]["rtg_scale"]
    return DEFAULT_RTG[task][int("medium-expert" in dataset)]


def paper_row(dataset: str) -> str:
    """The paper's row of a dataset: its own, or for a local maze D4RL's file of that maze (other data
    and other references, so a number beside ours, not the same measurement)."""
    task = task_of(dataset, None)
    return f"{task}-v1" if "goal_cell" in TASKS.get(task, {}) else dataset


def paper_score(dataset: str, algorithm: str) -> float | None:
    scores = PAPER_SCORES.get(paper_row(dataset))
    return scores[PAPER_COLUMNS.index(algorithm)] if scores and algorithm in PAPER_COLUMNS else None


def paper_choice(settings: dict[tuple, Setting], dataset: str, algorithm: str) -> tuple | None:
    """The paper's protocol: the setting with the best mean final score."""
    keys = [key for key in settings if key[:2] == (dataset, algorithm)]
    return max(keys, key=lambda key: np.mean(settings[key].final), default=None)


def strict_choice(
    settings: dict[tuple, Setting], dataset: str, algorithm: str, args: Args
) -> tuple | None:
    """The strict protocol: one fixed H and the default g_eval for every dataset."""
    horizon = (
        args.onestep_horizon
        if algorithm in ONESTEP
        else args.dwm_horizon
        if algorithm in SEQUENCE_MODELS
        else None
    )
    rtg = default_rtg(dataset, algorithm) if algorithm in RTG_CONDITIONED else None
    key = (dataset, algorithm, horizon, rtg)
    return key if key in settings else None


def table(
    settings: dict[tuple, Setting], datasets: list[str], algorithms: tuple[str, ...], args: Args
) -> str:
    """Markdown: a row per dataset and the average row; per algorithm, both protocols and the mean targets."""
    header = ["dataset"]
    for algorithm in algorithms:
        header += [f"{algorithm} paper's (final)", f"{algorithm} strict (final / last three)"]
        header += ["mean raw target (clipped, warned, diverged)"]
        header += (
            [f"{algorithm} in the paper"]
            if any(paper_row(d) in PAPER_SCORES for d in datasets)
            else []
        )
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
                row.append(
                    chosen.cell(chosen.final) + (f" (H {paper_key[2]})" if paper_key[2] else "")
                )
                columns[algorithm, "paper"].append(np.mean(chosen.final))
            else:
                row.append("")
            if strict_key:
                strict = settings[strict_key]
                row.append(f"{strict.cell(strict.final)} / {strict.cell(strict.last_three)}")
                row.append(strict.alarm_cell())
                columns[algorithm, "strict"].append(np.mean(strict.final))
                columns[algorithm, "strict last three"].append(np.mean(strict.last_three))
            else:
                row += ["", ""]
            if any(paper_row(d) in PAPER_SCORES for d in datasets):
                paper = paper_score(dataset, algorithm)
                row.append(f"{100 * paper:.1f}" if paper is not None else "")
        rows.append(row)
    average = ["average"]
    for algorithm in algorithms:
        complete = {kind: values for (name, kind), values in columns.items() if name == algorithm}
        paper_mean = complete.get("paper", [])
        average.append(f"{np.mean(paper_mean):.1f}" if len(paper_mean) == len(datasets) else "")
        strict, last = complete.get("strict", []), complete.get("strict last three", [])
        average.append(
            f"{np.mean(strict):.1f} / {np.mean(last):.1f}" if len(strict) == len(datasets) else ""
        )
        average.append("")
        if any(paper_row(d) in PAPER_SCORES for d in datasets):
            known = [paper_score(d, algorithm) for d in datasets]
            known = [score for score in known if score is not None]
            average.append(f"{100 * np.mean(known):.1f}" if len(known) == len(datasets) else "")
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows + [average]])


def plot_against(
    settings: dict[tuple, Setting], datasets: list[str], index: int, label: str, path: Path
) -> bool:
    """Mean final score against H (index 2, log axis) or g_eval (index 3), a line per dataset and algorithm."""
    figure, axis = plt.subplots(figsize=(7, 4))
    drawn = False
    for dataset in datasets:
        for algorithm in SEQUENCE_MODELS:
            points = sorted(
                (key[index], np.mean(s.final))
                for key, s in settings.items()
                if key[:2] == (dataset, algorithm)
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


def load_studies(folder: Path) -> dict[str, list[dict]]:
    """Per dataset, every model's per-step MSE curves found under the folder, with the windows they were taken on."""
    curves: dict[str, list[dict]] = defaultdict(list)
    for path in sorted([*folder.rglob("*.study.json"), *folder.rglob("*.prediction_error.json")]):
        study = json.loads(path.read_text())
        found = (
            {"dwm": study} if "observation_mse" in study else study
        )  # train_dwm.py's file is the DWM's alone
        for model, name in STUDY_MODELS.items():
            if model in found:
                curve = {
                    "model": name,
                    "steps": study["steps"],
                    "windows": study.get("window_starts"),
                    "file": path,
                }
                curves[study["dataset"]].append(
                    curve | {key: found[model][key] for key in ("observation_mse", "reward_mse")}
                )
    return curves


def curve_label(curve: dict, curves: list[dict]) -> str:
    """The model's name, and its file's where two files hold the same model."""
    twins = sum(other["model"] == curve["model"] for other in curves)
    return curve["model"] if twins == 1 else f"{curve['model']} ({curve['file'].name})"


def prediction_error_section(dataset: str, curves: list[dict], path: Path) -> list[str]:
    """The dataset's curves as a PNG (log axis) and a Markdown table, saying whether they share their windows."""
    figure, axes = plt.subplots(1, 2, figsize=(10, 4))
    for axis, key, title in zip(
        axes, ("observation_mse", "reward_mse"), ("observation MSE", "reward MSE")
    ):
        for curve in curves:
            axis.plot(
                curve["steps"][1:], curve[key][1:], marker="o", label=curve_label(curve, curves)
            )  # step 1 is given
        axis.set(
            xlabel="prediction step",
            ylabel=f"{title} (dataset units)",
            title=f"{title}, {dataset}",
            yscale="log",
        )
        axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    windows = {tuple(curve["windows"]) if curve["windows"] else None for curve in curves}
    same = len(windows) == 1 and None not in windows
    note = (
        f"all on the same {len(next(iter(windows)))} held-out windows"
        if same
        else "not all on the same windows (the files differ in held-out episodes, T or --seed, or predate the check)"
    )
    steps = curves[0]["steps"]
    lines = [f"### Per-step prediction error, {dataset}\n", f"Observation MSE per step, {note}.\n"]
    lines += ["| model | " + " | ".join(map(str, steps)) + " |", "|" + " --- |" * (len(steps) + 1)]
    lines += [
        f"| {curve_label(c, curves)} | "
        + " | ".join(f"{x:.3g}" for x in c["observation_mse"])
        + " |"
        for c in curves
    ]
    return lines + ["", f"![per-step prediction error, {dataset}]({path.name})\n"]


if __name__ == "__main__":
    args = tyro.cli(Args)
    folder = Path(args.folder)
    settings, studies = load_runs(folder), load_studies(folder)
    if not settings and not studies:
        sys.exit(
            f"error: no complete results.json or study under {folder}; run benchmarks/sweep.py first"
        )
    everything = sorted({key[0] for key in settings})
    mazes = [dataset for dataset in everything if "goal_cell" in TASKS[task_of(dataset, None)]]
    datasets = [dataset for dataset in everything if dataset not in mazes]
    runs = sum(len(s.final) for s in settings.values())
    present = {key[1] for key in settings}
    parts = [
        f"# Results of {folder}\n",
        f"{runs} complete runs, {len(settings)} settings, {len(everything)} datasets. D4RL normalized scores (0-100),",
        "mean ± std over seeds. The paper's protocol takes per dataset the (H, g_eval) with the best mean final score;",
        f"the strict one takes H = {args.dwm_horizon} (DWM, Transformer), H = {args.onestep_horizon} (one-step) and the default",
        "g_eval everywhere. Beside it: the strict setting's mean raw TD target over the run (before the bound), the",
        "share of targets the bound clipped, and how many seeds the alarm warned about and declared diverged.\n",
    ]
    onestep_vs_dwm = tuple(a for a in ONESTEP + DWM if a in present)
    if onestep_vs_dwm and datasets:
        parts += [
            "## One-step models against DWM\n",
            table(settings, datasets, onestep_vs_dwm, args),
            "",
        ]
    pairs = tuple(a for dwm in MODEL_FREE_TWIN for a in (MODEL_FREE_TWIN[dwm], dwm) if a in present)
    if pairs and datasets:
        parts += [
            "## DWM against its model-free counterparts\n",
            table(settings, datasets, pairs, args),
            "",
        ]
    transformer_vs_dwm = tuple(a for a in TRANSFORMER + DWM if a in present)
    if any(a in present for a in TRANSFORMER) and datasets:
        parts += [
            "## DWM against the Transformer world model\n",
            table(settings, datasets, transformer_vs_dwm, args),
        ]
        parts += [""]
    if "DD" in present and datasets:
        planners = tuple(a for a in ("DD", "DWM-TD3BC") if a in present)
        parts += [
            "## DWM-TD3BC against Decision Diffuser\n",
            table(settings, datasets, planners, args),
            "",
        ]
    sparse = tuple(a for a in ("TD3+BC", "DWM-TD3BC", "IQL", "DWM-IQL", "DD") if a in present)
    if mazes and sparse:
        parts += [
            "## Sparse-reward mazes\n",
            "Normalized by the random policy and D4RL's waypoint controller measured on gymnasium-robotics'",
            "point mazes, the evaluation envs here (not D4RL's references, which are for its own env). The",
            "paper's column is its number for D4RL's file of the maze: other data, other references.\n",
            table(settings, mazes, sparse, args),
            "",
        ]
    for index, label, name in (
        (2, "simulation horizon H", "return_vs_horizon.png"),
        (3, "g_eval", "return_vs_rtg.png"),
    ):
        if plot_against(settings, datasets, index, label, folder / name):
            parts += [f"![score against {label}]({name})\n"]
    if studies:
        parts += ["## The world models' prediction error\n"]
    for dataset, curves in sorted(studies.items()):
        parts += prediction_error_section(
            dataset, curves, folder / f"prediction_error_{dataset}.png"
        )
    report = folder / "report.md"
    report.write_text("\n".join(parts))
    print(f"wrote {report} ({runs} runs)")

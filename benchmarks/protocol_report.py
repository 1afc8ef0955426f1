"""The protocol study's report (issue 54): the paper's six hopper methods at its budgets on hopper-medium of
D4RL's size, from the records that `benchmarks/sweep.py --grid protocol-hopper` writes (one JSON file a finished
run, in docs/protocol/), so that a study run over many sittings is reported from what was committed.

Per method: the best evaluation, the mean of the last three and the final one, each as the seeds' mean ± std
and rliable's 95% stratified-bootstrap interval of the mean, beside the paper's hopper-medium-v2 row; the mean
raw target, the share of raw targets outside the feasible range and the alarm; the differences that answer the
study's question per family (DWM against its model-free twin and against the one-step model, last three, with
intervals); the paper's gain of the DWM over the one-step model; the cost (RL it/s, CPU hours, the cache); and
the learning curves of all methods in one figure. A grid not yet complete is reported as far as it goes, with
the runs still missing named.

    python benchmarks/protocol_report.py                       # docs/protocol/*__seed*.json
    python benchmarks/protocol_report.py --records DIR --output DIR/report.md --figure DIR/curves.png
"""

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from horizon_report import (  # the same statistics
    best,
    cells,
    cost,
    family_of,
    gain,
    last_three,
    load_records,
)
from report import bootstrap  # rliable's stratified bootstrap, seeded as the other reports

# The paper's hopper-medium-v2 row (its main table of D4RL results, x 100)
PAPER = {
    "OneStep-TD3BC": 39,
    "OneStep-IQL": 45,
    "DWM-TD3BC": 65,
    "DWM-IQL": 54,
    "TD3BC": 58,
    "IQL": 48,
}
METHODS = ("DWM-TD3BC", "OneStep-TD3BC", "TD3BC", "DWM-IQL", "OneStep-IQL", "IQL")
SEEDS = (1, 2, 3)


@dataclass
class Args:
    records: str = "docs/protocol"
    """the folder of the study's records"""
    output: str = "docs/protocol/report.md"
    """the report to write as Markdown ('' prints it only)"""
    figure: str = "docs/protocol/learning_curves.png"
    """the learning curves to write ('' for none)"""


def final(record: dict) -> float:
    return float(record["evaluations"][-1]["normalized_mean"])


def estimate(func, *scores: np.ndarray) -> tuple[float, float, float]:
    """rliable's point estimate of func and its 95% stratified-bootstrap interval."""
    point, (low, high) = bootstrap(func, *scores)
    return tuple(float(np.ravel(x)[0]) for x in (point, low, high))


def interval(scores: list[float]) -> str:
    """The seeds' mean ± std [rliable's 95% interval of the mean]."""
    mean, low, high = estimate(lambda x: x.mean(), np.array(scores)[:, None])
    return f"{mean:.1f} ± {np.std(scores):.1f} [{low:.1f}, {high:.1f}]"


def table(grouped: dict[tuple, list[dict]]) -> list[str]:
    head = (
        "method | H | seeds | best | last three | final | paper | mean raw target | outside | alarm"
    )
    lines = [f"| {head} (warned, diverged) |", "| --- " * 10 + "|"]
    for (_, method, horizon), runs in sorted(grouped.items(), key=lambda i: METHODS.index(i[0][1])):
        target = np.mean([r["mean_raw_target"] for r in runs])
        outside = np.mean([r["target_outside_fraction"] for r in runs])
        warned = sum(r["warned_at"] is not None for r in runs)
        diverged = sum(bool(r["diverged"]) for r in runs)
        scores = [interval([f(r) for r in runs]) for f in (best, last_three, final)]
        lines.append(f"| {method} | {horizon or '-'} | {len(runs)} | {' | '.join(scores)} | "
                     f"{PAPER.get(method, '')} | {target:.1f} | {outside:.2%} | "
                     f"{warned}/{len(runs)}, {diverged}/{len(runs)} |")  # fmt: skip
    return lines


def comparisons(grouped: dict[tuple, list[dict]]) -> list[str]:
    """Per family, the DWM's last three minus its model-free twin's and minus the one-step model's,
    with a 95% bootstrap interval (each side's seeds resampled on their own), and the paper's."""
    by_method = {method: runs for (_, method, _), runs in grouped.items()}
    lines = ["| family | DWM - model-free [95% CI] | paper | DWM - one-step [95% CI] | paper |",
             "| --- " * 5 + "|"]  # fmt: skip
    for family in ("TD3BC", "IQL"):
        row, dwm = [], by_method.get(f"DWM-{family}")
        for other in (family, f"OneStep-{family}"):
            runs, shown = by_method.get(other), "(not yet)"
            if dwm and runs:
                a, b = (np.array([[last_three(r)] for r in side]) for side in (dwm, runs))
                point, low, high = estimate(lambda x, y: x.mean() - y.mean(), a, b)
                shown = f"{point:+.1f} [{low:+.1f}, {high:+.1f}]"
            row += [shown, f"{PAPER[f'DWM-{family}'] - PAPER[other]:+d}"]
        lines.append(f"| {family} | {' | '.join(row)} |")
    return lines


def hours(grouped: dict[tuple, list[dict]]) -> list[str]:
    lines = [
        "| method | CPU hours a run | wall hours a run | CPU hours, all seeds |",
        "| --- " * 4 + "|",
    ]
    for (_, method, _), runs in sorted(grouped.items(), key=lambda i: METHODS.index(i[0][1])):
        cpu = [r["cpu_time_s"] / 3600 for r in runs]
        wall = np.mean([r["wall_time_s"] / 3600 for r in runs])
        lines.append(f"| {method} | {np.mean(cpu):.1f} | {wall:.1f} | {sum(cpu):.1f} |")
    return lines


def draw(grouped: dict[tuple, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    colors = {"DWM": "tab:red", "OneStep": "tab:blue"}
    for (_, method, _), runs in sorted(grouped.items(), key=lambda i: METHODS.index(i[0][1])):
        ax = axes[("TD3BC", "IQL").index(family_of(method))]
        steps = [e["iteration"] for e in runs[0]["evaluations"]]
        curves = np.array(
            [[e["normalized_mean"] for e in r["evaluations"]][: len(steps)] for r in runs]
        )
        color = colors.get(method.split("-")[0], "gray")
        ax.plot(steps, curves.mean(0), color=color, label=f"{method} (seeds: {len(runs)})")
        ax.fill_between(steps, curves.min(0), curves.max(0), color=color, alpha=0.15)
        ax.axhline(PAPER[method], color=color, ls=":", lw=1)
    for ax, family in zip(axes, ("TD3BC", "IQL")):
        ax.set(title=f"{family} family (dotted: the paper's score)", xlabel="RL iterations")
        if ax.get_legend_handles_labels()[0]:  # a partial grid may have no run of a family yet
            ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("normalized score (seeds' mean, lowest to highest)")
    figure.suptitle("hopper-medium at D4RL's size, the paper's budgets")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)


def report(records: list[dict], folder: str) -> str:
    grouped = cells(records)
    dataset = records[0]["dataset"]
    found = {(r["method"], r["seed"]) for r in records}
    missing = [f"{m} seed {s}" for m in METHODS for s in SEEDS if (m, s) not in found]
    data = {(r.get("transitions"), r.get("dataset_sha256")) for r in records}
    named = ", ".join(f"{n:,} transitions, SHA-256 {h[:8]}...{h[-8:]}" for n, h in data if h)
    status = (f"complete: all {len(records)} runs" if not missing
              else f"partial: {len(records)} of {len(METHODS) * len(SEEDS)} runs; missing {', '.join(missing)}")  # fmt: skip
    machines = "; ".join(sorted({r.get("machine") or "not recorded" for r in records}))
    parts = [f"{dataset} ({named}), records in {folder}/: {status}.", f"Machine(s) the runs ended on: {machines}.",
             "", "Normalized scores, the seeds' mean ± std [95% interval of the mean]:", "",
             *table(grouped), "", "The DWM against its model-free twin and the one-step model (last three):",
             "", *comparisons(grouped), "", *gain(grouped, 5), "", *hours(grouped), "", *cost(grouped)]  # fmt: skip
    return "\n".join(parts) + "\n"


if __name__ == "__main__":
    args = tyro.cli(Args)
    records = load_records(args.records, "protocol-hopper")
    text = report(records, args.records)
    print(text)
    if args.output:
        (ROOT / args.output).write_text(text)
        print(f"wrote {args.output}")
    if args.figure:
        draw(cells(records), ROOT / args.figure)
        print(f"wrote {args.figure}")

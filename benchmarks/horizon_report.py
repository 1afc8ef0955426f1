"""The long-horizon study's report (issue 42): return against the simulation horizon H, the DWM against
the one-step model, from the records that `benchmarks/sweep.py --grid local-horizon` writes (one JSON file
a finished run, in docs/horizon/), so that a study run over several sittings is reported from what was
committed, not from runs/.

For every file and family (TD3BC, IQL): the paper's figure "one_step_compare" (normalized return against
H on a log axis, the DWM and the one-step model, the seeds' mean and their lowest and highest, the
model-free twin as a line); a table of best and last three per H with the mean raw target, the share of
raw targets outside the feasible range (what the bound clips) and the alarm; the DWM's gain over the
one-step model as the paper computes its 44% (each method at its best H, averaged over files and
families: sum of DWM over sum of one-step, minus 1) with a 95% stratified-bootstrap interval (rliable,
over the seeds), at the best H up to 31 and up to 7 (the paper's range); whether each method holds its
return from H = 1 to H = 31 (the differences, with intervals); and the cost of each H (RL iterations
per second, CPU seconds a run, the shared cache).

    python benchmarks/horizon_report.py                          # docs/horizon/*__seed*.json
    python benchmarks/horizon_report.py --records DIR --figure PNG
"""

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from report import bootstrap  # rliable's stratified bootstrap, seeded as the other reports

# The paper's table "rollout_length" (D4RL's medium files, best over its RTGs, x 100) at H = 1, 3, 7, 15, 31
PAPER = {
    ("walker2d", "DWM-TD3BC"): (56, 74, 74, 73, 75),
    ("walker2d", "DWM-IQL"): (65, 74, 71, 66, 67),
    ("hopper", "DWM-TD3BC"): (68, 63, 66, 77, 79),
    ("hopper", "DWM-IQL"): (54, 55, 56, 58, 61),
}


@dataclass
class Args:
    records: str = "docs/horizon"
    """the folder of the study's records"""
    figure: str = "docs/horizon/return_against_h.png"
    """the figure to write ('' for none)"""


def load_records(records: str, grid: str) -> list[dict]:
    """A study's records (the sweep's one JSON file a finished run), or a one-line error naming its grid."""
    folder = ROOT / records
    found = [json.loads(path.read_text()) for path in sorted(folder.glob("*__seed*.json"))]
    if not found:
        sys.exit(f"error: no records in {folder}; run `python benchmarks/sweep.py --grid {grid}`")
    return found


def last_three(record: dict) -> float:
    return float(np.mean([e["normalized_mean"] for e in record["evaluations"][-3:]]))


def best(record: dict) -> float:
    return float(max(e["normalized_mean"] for e in record["evaluations"]))


def cells(records: list[dict]) -> dict[tuple, list[dict]]:
    """The records of each (dataset, method, H), H None for a model-free twin, sorted by seed."""
    grouped = {}
    for record in sorted(records, key=lambda r: r["seed"]):
        grouped.setdefault((record["dataset"], record["method"], record["horizon"]), []).append(
            record
        )
    return grouped


def family_of(method: str) -> str:
    return method.split("-")[-1]  # DWM-TD3BC, OneStep-TD3BC, TD3BC: TD3BC


def table(grouped: dict[tuple, list[dict]]) -> list[str]:
    lines = ["| data | method | H | best | last three | mean raw target | outside | warned, diverged | seeds | paper |",
             "| --- " * 10 + "|"]  # fmt: skip
    order = {"DWM": 0, "OneStep": 1}
    for (dataset, method, horizon), runs in sorted(
        grouped.items(),
        key=lambda item: (item[0][0], family_of(item[0][1]), order.get(item[0][1].split("-")[0], 2),
                          item[0][2] or 0),
    ):  # fmt: skip
        bests, lasts = [best(r) for r in runs], [last_three(r) for r in runs]
        target = np.mean([r["mean_raw_target"] for r in runs])
        outside = np.mean([r["target_outside_fraction"] for r in runs])
        warned = sum(r["warned_at"] is not None for r in runs)
        diverged = sum(bool(r["diverged"]) for r in runs)
        paper = PAPER.get((dataset.split("-")[0], method), ())
        shown = (
            paper[(1, 3, 7, 15, 31).index(horizon)]
            if paper and horizon in (1, 3, 7, 15, 31)
            else ""
        )
        lines.append(f"| {dataset} | {method} | {horizon or '-'} | {np.mean(bests):.1f} ± {np.std(bests):.1f} | "
                     f"{np.mean(lasts):.1f} ± {np.std(lasts):.1f} | {target:.1f} | {outside:.2%} | "
                     f"{warned}/{len(runs)}, {diverged}/{len(runs)} | {len(runs)} | {shown} |")  # fmt: skip
    return lines


def gain(grouped: dict[tuple, list[dict]], most_h: int) -> list[str]:
    """The paper's 44%: each method at its best H up to most_h (the seeds' mean of the last three),
    summed over the files and families, DWM over one-step, minus 1. Its interval resamples each side's
    seeds (rliable's stratified bootstrap: a side's every H must have the same number of seeds)."""
    grouped = {key: runs for key, runs in grouped.items() if (key[2] or 0) <= most_h}
    groups = sorted({(d, family_of(m)) for d, m, _ in grouped if m.startswith("OneStep")})
    groups = [g for g in groups if any((g[0], f"DWM-{g[1]}") == (d, m) for d, m, _ in grouped)]
    matrices, sizes = {}, {}
    for side in ("DWM", "OneStep"):
        columns, sizes[side] = [], []
        for dataset, family in groups:
            horizons = sorted(h for d, m, h in grouped if (d, m) == (dataset, f"{side}-{family}"))
            columns += [
                [last_three(r) for r in grouped[dataset, f"{side}-{family}", h]] for h in horizons
            ]
            sizes[side].append(len(horizons))
        if not columns or len({len(column) for column in columns}) != 1:
            return [f"(no gain yet: {side}'s H have different numbers of seeds, or none)"]
        matrices[side] = np.array(columns).T  # (seeds, every H of every file and family)

    def at_best_h(matrix: np.ndarray, side: str) -> np.ndarray:
        means, ends = matrix.mean(0), np.cumsum(sizes[side])
        return np.array([means[end - size : end].max() for size, end in zip(sizes[side], ends)])

    def relative_gain(dwm: np.ndarray, onestep: np.ndarray) -> float:
        return at_best_h(dwm, "DWM").sum() / at_best_h(onestep, "OneStep").sum() - 1

    point, (low, high) = bootstrap(relative_gain, matrices["DWM"], matrices["OneStep"])
    dwm, onestep = at_best_h(matrices["DWM"], "DWM"), at_best_h(matrices["OneStep"], "OneStep")
    named = ", ".join(f"{d} {f}" for d, f in groups)
    seeds = f"{len(matrices['DWM'])} and {len(matrices['OneStep'])} seeds"
    line = (f"The DWM's gain over the one-step model, each at its best H up to {most_h} ({named}; {seeds}, last three): "
            f"{dwm.mean():.1f} against {onestep.mean():.1f}, {float(np.ravel(point)[0]):+.0%} "
            f"[{float(np.ravel(low)[0]):+.0%}, {float(np.ravel(high)[0]):+.0%}] (the paper: +44% on "
            "D4RL's 9 tasks, H in 1-7)")  # fmt: skip
    return [line]


def holds(grouped: dict[tuple, list[dict]]) -> list[str]:
    """Whether a method keeps its return from H = 1 to H = 31: the seeds' mean of the last three at
    H = 1, at its best H and at H = 31, and H = 31's difference from each with a 95% bootstrap
    interval (each side's seeds resampled on their own: they are different runs)."""
    lines = ["| data | method | H = 1 | best H | H = 31 | H = 31 - H = 1 [95% CI] | H = 31 - best H [95% CI] |",
             "| --- " * 7 + "|"]  # fmt: skip
    for dataset, method in sorted({(d, m) for d, m, h in grouped if h == 31}):
        scores = {h: np.array([[last_three(r)] for r in runs])
                  for (d, m, h), runs in grouped.items() if (d, m) == (dataset, method)}  # fmt: skip
        if 1 not in scores:
            continue
        best_h = max(scores, key=lambda h: scores[h].mean())
        differences = []
        for other in (1, best_h):
            if other == 31:  # H = 31 is the best: against itself, 0
                differences.append("0 (the best)")
                continue
            point, (low, high) = bootstrap(
                lambda a, b: a.mean() - b.mean(), scores[31], scores[other]
            )
            differences.append(f"{float(np.ravel(point)[0]):+.1f} [{float(np.ravel(low)[0]):+.1f}, "
                               f"{float(np.ravel(high)[0]):+.1f}]")  # fmt: skip
        lines.append(f"| {dataset} | {method} | {scores[1].mean():.1f} | {scores[best_h].mean():.1f} "
                     f"(H {best_h}) | {scores[31].mean():.1f} | {' | '.join(differences)} |")  # fmt: skip
    return lines


def cost(grouped: dict[tuple, list[dict]]) -> list[str]:
    lines = ["| data | method | H | RL it/s | CPU s a run | its cache |", "| --- " * 6 + "|"]
    for (dataset, method, horizon), runs in sorted(
        grouped.items(), key=lambda i: (i[0][0], i[0][1], i[0][2] or 0)
    ):
        speed = np.mean([r["iterations_per_second"] for r in runs])
        cpu = np.mean([r["cpu_time_s"] for r in runs])
        caches = [r["rollout_cache"] for r in runs if r.get("rollout_cache")]
        sampled = [c["seconds"] for c in caches if c["source"] != "loaded"]
        size = next((f", {c['bytes'] / 2**30:.2f} GiB" for c in caches if "bytes" in c), "")
        cache = f"sampled in {sampled[0]:.0f} s{size}, loaded {len(caches) - len(sampled)}x" if sampled else (
            f"loaded {len(caches)}x" if caches else "-")  # fmt: skip
        lines.append(
            f"| {dataset} | {method} | {horizon or '-'} | {speed:.1f} | {cpu:.0f} | {cache} |"
        )
    return lines


def draw(grouped: dict[tuple, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = sorted({d for d, _, _ in grouped})
    families = sorted({family_of(m) for _, m, _ in grouped})
    figure, axes = plt.subplots(len(datasets), len(families), figsize=(5 * len(families), 3.6 * len(datasets)),
                                squeeze=False)  # fmt: skip
    for row, dataset in enumerate(datasets):
        for column, family in enumerate(families):
            ax = axes[row, column]
            for method, color in ((f"DWM-{family}", "tab:red"), (f"OneStep-{family}", "tab:blue")):
                horizons = sorted(h for d, m, h in grouped if (d, m) == (dataset, method))
                if not horizons:
                    continue
                scores = [[last_three(r) for r in grouped[dataset, method, h]] for h in horizons]
                mean = [np.mean(s) for s in scores]
                spread = np.array([[m - min(s), max(s) - m] for m, s in zip(mean, scores)]).T
                ax.errorbar(
                    horizons, mean, yerr=spread, color=color, marker="o", capsize=3, label=method
                )
            twin = grouped.get((dataset, family, None))
            if twin:
                scores = [last_three(r) for r in twin]
                ax.axhline(np.mean(scores), color="gray", ls="--", label=f"{family} (model-free)")
                ax.axhspan(min(scores), max(scores), color="gray", alpha=0.15)
            ax.set_xscale("log", base=2)
            ax.set_xticks([1, 3, 7, 15, 31], ["1", "3", "7", "15", "31"])
            ax.set_title(f"{dataset}: {family}", fontsize=10)
            ax.set_xlabel("simulation horizon H")
            ax.set_ylabel("normalized score, last three")
            ax.legend(fontsize=8)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    args = tyro.cli(Args)
    records = load_records(args.records, "local-horizon")
    grouped = cells(records)
    print(f"{len(records)} runs recorded in {ROOT / args.records}\n")
    print(
        "\n".join(table(grouped))
        + "\n\n"
        + "\n".join(gain(grouped, 31) + gain(grouped, 7))  # 7: the paper's range for its 44%
        + "\n\n"
        + "\n".join(holds(grouped))
        + "\n\n"
        + "\n".join(cost(grouped))
    )
    if args.figure:
        draw(grouped, ROOT / args.figure)

"""
One figure of several ``sb3-memo compare`` outputs: each folder an arm (a recipe), each line a seed.

    python benchmarks/plot_compare_arms.py --out fig.png --title "T-Maze 200" \
        "old recipe=runs/tmaze200_base" "update=runs/tmaze200_update"

Each argument is ``label=folder``; the folder holds compare's ``results.json``. The figure has one panel per arm
(eval return against env-steps, one line per seed and algo); ``--metric success`` (or ``spl``) plots that instead.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def plot_arms(
    arms: list[tuple[str, Path]],
    title: str = "",
    ylabel: str = "eval return",
    columns: int | None = None,
    metric: str = "return_mean",
):
    """
    One panel per arm: its runs' evaluations (``metric``) against env-steps, one line per run.

    :param arms: ``(label, folder)`` per arm; the folder holds compare's ``results.json``.
    :param title: The figure's title.
    :param ylabel: The y-axis label.
    :param columns: Panels per row (default: all in one row).
    :param metric: The key of compare's evaluation records to plot: ``return_mean``, or ``success`` or ``spl``.
    :return: The matplotlib figure.
    """
    cols = min(columns or len(arms), len(arms))
    rows = -(-len(arms) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.0 * rows), sharey=True, squeeze=False)
    for ax in axes.flat[len(arms) :]:
        ax.set_visible(False)
    for ax, (label, folder) in zip(axes.flat, arms, strict=False):
        results = json.loads((Path(folder) / "results.json").read_text())
        for run in results["runs"]:
            evals = run.get("evaluations") or []
            if evals:
                steps = [e["env_steps"] for e in evals]
                values = [e[metric] for e in evals]
                ax.plot(steps, values, marker=".", label=f"{run['algo']} seed {run['seed']}")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("env-steps")
        ax.grid(alpha=0.3)
    for row in axes:
        row[0].set_ylabel(ylabel)
    # One legend serves all panels only when they plot the same runs; otherwise each panel names its own.
    used = list(axes.flat[: len(arms)])
    same_runs = len({tuple(ax.get_legend_handles_labels()[1]) for ax in used}) == 1
    for ax in used[-1:] if same_runs else used:
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def main() -> None:
    parser = argparse.ArgumentParser(description="Plot several sb3-memo compare outputs side by side.")
    parser.add_argument("arms", nargs="+", help="label=folder with a results.json")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--title", default="")
    parser.add_argument("--ylabel", default="eval return")
    parser.add_argument("--columns", type=int, help="panels per row (default: all in one row)")
    parser.add_argument("--metric", default="return_mean", help="evaluation key to plot: return_mean, success or spl")
    args = parser.parse_args()
    arms = [(label, Path(folder)) for label, folder in (a.rsplit("=", 1) for a in args.arms)]
    fig = plot_arms(arms, args.title, args.ylabel, args.columns, args.metric)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

"""
One figure of several ``sb3-memo compare`` outputs: each folder an arm (a recipe), each line a seed.

    python benchmarks/plot_compare_arms.py --out fig.png --title "T-Maze 200" \
        "old recipe=runs/tmaze200_base" "update=runs/tmaze200_update"

Each argument is ``label=folder``; the folder holds compare's ``results.json``. The figure has one panel per arm
(eval return against env-steps, one line per seed and algo).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def main() -> None:
    parser = argparse.ArgumentParser(description="Plot several sb3-memo compare outputs side by side.")
    parser.add_argument("arms", nargs="+", help="label=folder with a results.json")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--title", default="")
    parser.add_argument("--ylabel", default="eval return")
    parser.add_argument("--columns", type=int, help="panels per row (default: all in one row)")
    args = parser.parse_args()
    arms = [a.rsplit("=", 1) for a in args.arms]
    cols = min(args.columns or len(arms), len(arms))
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
                ax.plot(steps, [e["return_mean"] for e in evals], marker=".", label=f"{run['algo']} seed {run['seed']}")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("env-steps")
        ax.grid(alpha=0.3)
    for row in axes:
        row[0].set_ylabel(args.ylabel)
    axes.flat[len(arms) - 1].legend(fontsize=7)
    fig.suptitle(args.title, fontsize=10)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

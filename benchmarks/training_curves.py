"""
The training-episode return of every run in an ``sb3-memo compare`` folder, from its monitor files.

``compare``'s evaluations are deterministic: the argmax of the policy. The training episodes are the policy's
sampled actions, the ones PPO improves, so their return is the learning curve PPO itself sees. Where an
evaluation holds at the top while the training return lags, the argmax is ahead of the policy; a curve of
training returns also has many episodes per point instead of one evaluation's 20.

Each env of a run writes one ``<i>.monitor.csv``. All envs step together, so an episode that ends after ``k``
steps of its env ends at ``k * n_envs`` env-steps of the run. Prints, per run, the mean training return over
windows of the budget, and the env-steps at which the mean of the last ``--episodes`` training episodes first
reaches ``--threshold`` (``-`` where it never does):

    python benchmarks/training_curves.py runs/compare/<env>-<time> --threshold 475

It also reads ``benchmarks/patched_arm.py --run-dir`` folders, and a folder holding several of them.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import re
from pathlib import Path

import numpy as np


def monitor_episodes(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """
    The run's training episodes, ordered by the env-steps at which they ended.

    :param run_dir: A folder holding one ``<i>.monitor.csv`` per env.
    :return: ``(steps, returns)``: each episode's end in env-steps of the whole run, and its return.
    """
    # Read file by file, not with SB3's load_results: that merges the envs' files, and an episode's env-steps
    # come from its own env's lengths.
    files = sorted(run_dir.glob("*.monitor.csv"))
    steps, returns = [], []
    for path in files:
        with path.open() as f:
            next(f)  # the monitor's JSON header line
            rows = list(csv.DictReader(f))
        lengths = np.array([int(row["l"]) for row in rows])
        steps.append(np.cumsum(lengths) * len(files))
        returns.append(np.array([float(row["r"]) for row in rows]))
    if not files:
        return np.array([], dtype=int), np.array([])
    steps_, returns_ = np.concatenate(steps), np.concatenate(returns)
    order = np.argsort(steps_, kind="stable")
    return steps_[order], returns_[order]


def window_means(steps: np.ndarray, returns: np.ndarray, edges: np.ndarray) -> list[float]:
    """Mean return of the episodes ending in each window ``(edges[i], edges[i + 1]]`` (NaN where none ends)."""
    means = []
    for lo, hi in itertools.pairwise(edges):
        inside = (steps > lo) & (steps <= hi)
        means.append(float(returns[inside].mean()) if inside.any() else float("nan"))
    return means


def first_reach(steps: np.ndarray, returns: np.ndarray, threshold: float, episodes: int) -> int | None:
    """The env-steps at which the mean of the last ``episodes`` episodes first reaches ``threshold`` (or ``None``)."""
    if len(returns) < episodes:
        return None
    rolling = np.convolve(returns, np.ones(episodes) / episodes, mode="valid")
    hit = np.flatnonzero(rolling >= threshold)
    return int(steps[hit[0] + episodes - 1]) if len(hit) else None


def group_of(folder: Path, run: Path) -> str:
    """``<folder>/<algo>``, or for a folder of ``patched_arm.py`` run folders ``<run folder without -s<seed>>/<algo>``."""
    parts = run.relative_to(folder).parts
    outer = parts[: parts.index("zoo")]
    name = re.sub(r"-s\d+$", "", outer[0]) if outer else folder.name
    return f"{name}/{run.parent.name}"


def _rerun_index(run: Path) -> int:
    suffix = run.name.rpartition("_")[2]
    return int(suffix) if suffix.isdigit() else 0


def run_dirs(folder: Path) -> list[Path]:
    """
    The run folders (those with monitor files) under ``folder``: ``zoo/seed*/<algo>/<run>`` at any depth.

    rl-zoo3 numbers a seed's reruns ``<env>_1``, ``<env>_2``, ...: only the newest of each seed and algo is kept.
    """
    newest: dict[Path, Path] = {}
    for run in {path.parent for path in folder.glob("**/zoo/seed*/*/*/*.monitor.csv")}:
        kept = newest.get(run.parent)
        if kept is None or _rerun_index(run) > _rerun_index(kept):
            newest[run.parent] = run
    return sorted(newest.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", type=Path, nargs="+", help="compare output folders, or patched_arm.py run folders")
    parser.add_argument("--budget", type=int, default=None, help="env-steps the windows cover (default: the longest run's)")
    parser.add_argument("--windows", type=int, default=8, help="windows over the budget")
    parser.add_argument("--threshold", type=float, required=True, help="training return to reach")
    parser.add_argument("--episodes", type=int, default=20, help="training episodes the threshold's mean is over")
    args = parser.parse_args()
    runs = [(folder, run, *monitor_episodes(run)) for folder in args.folders for run in run_dirs(folder)]
    if not runs:
        raise SystemExit(f"no monitor files under {', '.join(map(str, args.folders))}")
    budget = args.budget or max(int(steps[-1]) for *_, steps, _ in runs if len(steps))
    edges = np.linspace(0, budget, args.windows + 1)
    window = budget / args.windows
    print(f"mean training return per window of {window:,.0f} env-steps; first mean of {args.episodes} at {args.threshold}")
    reached: dict[str, list[int | None]] = {}
    for folder, run, steps, returns in runs:
        group = group_of(folder, run)
        label = f"{group} {run.parents[1].name}"
        first = first_reach(steps, returns, args.threshold, args.episodes)
        reached.setdefault(group, []).append(first)
        means = " ".join(f"{m:6.0f}" for m in window_means(steps, returns, edges))
        print(f"{label:<40} {means}   first at {first if first is not None else '-'}")
    for algo, firsts in reached.items():
        hits = sorted(f for f in firsts if f is not None)
        print(f"{algo}: reached in {len(hits)} of {len(firsts)} runs, at {', '.join(f'{f:,}' for f in hits) or '-'}")


if __name__ == "__main__":
    main()

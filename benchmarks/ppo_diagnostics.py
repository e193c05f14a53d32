"""
The PPO diagnostics of every run in an ``sb3-memo compare`` folder, averaged over phases of training.

Each run's ``progress.csv`` (SB3's logger) holds one row per update. This prints, per run and per phase
(``--phases``, fractions of the budget), the mean approx-KL, clip fraction, clip range, entropy loss, explained
variance and training episode return. Where an algo's PPO ratio does not start at 1 (MemoPPO with
``old_policy="behaviour"`` and segment randomisation), approx-KL and clip fraction keep a floor as the learning
rate decays; that is what this shows.

    python benchmarks/ppo_diagnostics.py runs/compare/CartPoleNoVel-v1-...
"""

from __future__ import annotations

import argparse
import csv
import itertools
from pathlib import Path

import numpy as np

COLUMNS = {
    "approx_kl": "train/approx_kl",
    "clip_frac": "train/clip_fraction",
    "clip_range": "train/clip_range",
    "entropy": "train/entropy_loss",
    "expl_var": "train/explained_variance",
    "ep_return": "rollout/ep_rew_mean",
}


def phase_means(progress: Path, edges: list[float]) -> list[dict[str, float]]:
    """
    Mean of each of :data:`COLUMNS` over the updates of each phase.

    :param progress: A run's ``progress.csv``.
    :param edges: Phase edges as fractions of the run's last logged env-step, from 0 to 1.
    :return: One dict per phase (NaN where a column has no value in it).
    """
    with progress.open() as f:
        rows = list(csv.DictReader(f))

    def column(key: str) -> np.ndarray:
        return np.array([float(r[key]) if r.get(key) not in (None, "") else np.nan for r in rows])

    steps = column("time/total_timesteps")
    total = np.nanmax(steps) if len(steps) else 0.0
    means = []
    for lo, hi in itertools.pairwise(edges):
        inside = (steps > lo * total) & (steps <= hi * total)
        phase = {}
        for name, key in COLUMNS.items():
            values = column(key)[inside] if key in (rows[0] if rows else {}) else np.array([])
            phase[name] = float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")
        means.append(phase)
    return means


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", help="an sb3-memo compare output folder")
    parser.add_argument("--phases", type=float, nargs="+", default=[0.25, 0.5, 0.75, 0.9], help="inner phase edges")
    args = parser.parse_args()
    edges = [0.0, *sorted(args.phases), 1.0]
    files = sorted(Path(args.folder).glob("zoo/seed*/*/*/progress.csv"))
    if not files:
        raise SystemExit(f"no zoo/seed*/<algo>/<env>/progress.csv under {args.folder}")
    header = "phase".ljust(12) + "".join(name.rjust(11) for name in COLUMNS)
    for progress in files:
        seed, algo = progress.parts[-4], progress.parts[-3]
        print(f"{algo} {seed}\n  {header}")
        for (lo, hi), phase in zip(itertools.pairwise(edges), phase_means(progress, edges), strict=True):
            cells = "".join(f"{phase[name]:11.4g}" for name in COLUMNS)
            print(f"  {f'{lo:.2f}-{hi:.2f}':12}{cells}")


if __name__ == "__main__":
    main()

"""
Statistics over seeds, as the field reports RL results (rliable's method, without the dependency).

- :func:`interquartile_mean`: the mean of the middle 50 % of the values, as ``scipy.stats.trim_mean(x, 0.25)``
  (which rliable's IQM calls): ``floor(n / 4)`` values are cut from each end, so 3 seeds give their plain mean.
- :func:`bootstrap_ci`: a percentile bootstrap confidence interval over runs. With one task, rliable's
  stratified bootstrap resamples the runs of that task with replacement, which is what this does.
- :func:`seed_summary`: the per-seed values with their mean, sample standard deviation (``ddof=1``), IQM and
  its 95 % interval, the record that ``sb3-memo compare`` and the docs' tables report.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np


def interquartile_mean(values: Sequence[float]) -> float:
    """
    The interquartile mean: the mean after cutting ``floor(n / 4)`` values from each end.

    :param values: One value per run (at least one).
    :return: The IQM.
    """
    x = np.sort(np.asarray(values, dtype=np.float64))
    if x.size == 0:
        raise ValueError("interquartile_mean needs at least one value.")
    cut = x.size // 4
    return float(x[cut : x.size - cut].mean())


def bootstrap_ci(
    values: Sequence[float],
    statistic: Callable[[np.ndarray], float] = interquartile_mean,
    level: float = 0.95,
    reps: int = 10_000,
    seed: int = 0,
) -> tuple[float, float]:
    """
    Percentile bootstrap confidence interval of ``statistic`` over runs.

    :param values: One value per run (at least one).
    :param statistic: The aggregate (default: the IQM).
    :param level: Coverage of the interval.
    :param reps: Bootstrap resamples.
    :param seed: Seed of the resampling (fixed, so reports are reproducible).
    :return: ``(low, high)``.
    """
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("bootstrap_ci needs at least one value.")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}.")
    rng = np.random.default_rng(seed)
    samples = x[rng.integers(0, x.size, size=(reps, x.size))]
    if statistic is interquartile_mean:  # vectorised: sort each resample, cut, average
        cut = x.size // 4
        stats = np.sort(samples, axis=1)[:, cut : x.size - cut].mean(axis=1)
    else:
        stats = np.array([statistic(s) for s in samples])
    tail = (1.0 - level) / 2.0 * 100.0
    low, high = np.percentile(stats, [tail, 100.0 - tail])
    return float(low), float(high)


def seed_summary(values: Sequence[float | None]) -> dict[str, Any] | None:
    """
    Per-seed values and their aggregates: ``mean``, ``std`` (sample, ``ddof=1``; 0 for one run), ``iqm``,
    ``iqm_ci`` (95 % percentile bootstrap), ``values`` and ``n``.

    :param values: One value per run; ``None`` entries (runs that do not report it) are left out.
    :return: The summary, or ``None`` if no run reports a value.
    """
    kept = [float(v) for v in values if v is not None]
    if not kept:
        return None
    x = np.asarray(kept)
    return {
        "mean": float(x.mean()),
        "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
        "iqm": interquartile_mean(x),
        "iqm_ci": list(bootstrap_ci(x, reps=2_000)),
        "values": kept,
        "n": len(kept),
    }

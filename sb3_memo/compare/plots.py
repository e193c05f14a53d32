"""
PNG figures of ``sb3-memo compare`` (matplotlib, no display needed); ``sb3-memo ablate`` draws with the same helpers.

- ``learning_curves.png``: eval return (and success, where reported) against env-steps, mean ± std over seeds;
- ``icl_curve.png`` (trial envs): return, success and SPL of the final models by episode index within the trial
  (the indices that at least half of the evaluated trials reached);
- ``streaming.png`` (with ``--stream-window``): the final models with full memory and with each window, as
  in-context-learning curves for trial envs, as bars otherwise.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sb3_memo.common.callbacks import ICL_METRICS, common_episodes
from sb3_memo.compare.report import done_runs


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the ``Agg`` backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def band(ax: Any, x: np.ndarray, rows: list[list[float | None]], label: str) -> None:
    """
    Plot the mean over rows (seeds) with a ± std band; rows may be ragged and hold ``None``.

    :param ax: The matplotlib axes.
    :param x: The x values (at least as many as the longest row).
    :param rows: One row of y values per seed.
    :param label: The line's label.
    """
    width = max(len(r) for r in rows)
    values = np.full((len(rows), width), np.nan)
    for i, row in enumerate(rows):
        values[i, : len(row)] = [np.nan if v is None else v for v in row]
    keep = ~np.all(np.isnan(values), axis=0)
    if not keep.any():
        return
    mean, std = np.nanmean(values[:, keep], axis=0), np.nanstd(values[:, keep], axis=0)
    (line,) = ax.plot(x[:width][keep], mean, marker="o", markersize=3, label=label)
    ax.fill_between(x[:width][keep], mean - std, mean + std, alpha=0.2, color=line.get_color())


def plot_learning_curves(path: Path, meta: dict[str, Any], runs: list[dict[str, Any]]) -> Path | None:
    """Eval return (and success) against env-steps, one line per algorithm (mean ± std over seeds)."""
    curves = {algo: done_runs(runs, algo) for algo in meta["algos"]}
    if not any(curves.values()):
        return None
    with_success = any(e.get("success") is not None for rs in curves.values() for r in rs for e in r["evaluations"])
    plt = pyplot()
    fig, axes = plt.subplots(1, 2 if with_success else 1, figsize=(11 if with_success else 6, 4), squeeze=False)
    for algo, algo_runs in curves.items():
        if not algo_runs:
            continue
        steps = [[e["env_steps"] for e in r["evaluations"]] for r in algo_runs]
        x = np.array([np.mean(column) for column in _columns(steps)])
        band(axes[0, 0], x, [[e["return_mean"] for e in r["evaluations"]] for r in algo_runs], algo)
        if with_success:
            band(axes[0, 1], x, [[e.get("success") for e in r["evaluations"]] for r in algo_runs], algo)
    axes[0, 0].set_ylabel("eval return")
    if with_success:
        axes[0, 1].set_ylabel("eval success")
    for ax in axes[0]:
        ax.set_xlabel("env-steps")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"{meta['env']}: mean ± std over seeds")
    return save_figure(fig, path)


def _columns(rows: list[list[float]]) -> list[list[float]]:
    width = max(len(r) for r in rows)
    return [[r[k] for r in rows if len(r) > k] for k in range(width)]


def _icl_axes(plt: Any, metrics: list[str], title: str) -> tuple[Any, Any]:
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.5 * len(metrics), 4), squeeze=False)
    for ax, metric in zip(axes[0], metrics, strict=True):
        ax.set_xlabel("episode index within the trial")
        ax.set_ylabel(f"episode {metric}")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    return fig, axes[0]


def _icl_metrics(curves: list[dict[str, Any]]) -> list[str]:
    return [m for m in ICL_METRICS if any(m in c for c in curves)]


def plot_icl(path: Path, meta: dict[str, Any], runs: list[dict[str, Any]]) -> Path | None:
    """The in-context-learning curve of the final models (trial envs only): metric by episode index."""
    finals = {algo: [r["evaluations"][-1].get("icl") for r in done_runs(runs, algo)] for algo in meta["algos"]}
    finals = {algo: [common_episodes(c) for c in curves if c] for algo, curves in finals.items()}
    metrics = _icl_metrics([c for curves in finals.values() for c in curves])
    if not metrics:
        return None
    plt = pyplot()
    trial = f" ({meta['eval_trial_steps']}-step eval trials)" if meta.get("eval_trial_steps") else ""
    fig, axes = _icl_axes(plt, metrics, f"{meta['env']}: in-context learning of the final models{trial}")
    for algo, curves in finals.items():
        if curves:
            for ax, metric in zip(axes, metrics, strict=True):
                rows = [c.get(metric, []) for c in curves]
                band(ax, np.arange(max(len(r) for r in rows)), rows, algo)
    for ax in axes:
        ax.legend()
    return save_figure(fig, path)


def plot_streaming(path: Path, meta: dict[str, Any], runs: list[dict[str, Any]]) -> Path | None:
    """Final models with full memory against each ``--stream-window``: ICL curves (trial envs) or bars."""
    finished = [r for algo in meta["algos"] for r in done_runs(runs, algo)]
    entries = [(r, e) for r in finished for e in r.get("streaming", []) if "error" not in e]
    if not entries:
        return None
    plt = pyplot()
    windows = sorted({e["window"] for _, e in entries})
    algos = [a for a in meta["algos"] if any(r["algo"] == a for r, _ in entries)]
    metrics = _icl_metrics([e.get("icl") or {} for _, e in entries])
    if metrics:  # trial env: ICL curves per algo and window, full memory dashed
        fig, axes = _icl_axes(plt, metrics, f"{meta['env']}: streaming evaluation (KV window T)")
        for algo in algos:
            done = done_runs(runs, algo)
            settings = [("full", [common_episodes(r["evaluations"][-1].get("icl") or {}) for r in done])]
            for window in windows:
                curves = [
                    common_episodes(e.get("icl") or {})
                    for r in done
                    for e in r["streaming"]
                    if e["window"] == window and "error" not in e
                ]
                settings.append((f"T={window}", curves))
            for label, curves in settings:
                for ax, metric in zip(axes, metrics, strict=True):
                    rows = [c.get(metric, []) for c in curves if c.get(metric)]
                    if rows:
                        band(ax, np.arange(max(len(r) for r in rows)), rows, f"{algo} {label}")
        for ax in axes:
            ax.legend(fontsize=7)
    else:  # bars: eval return with full memory and with each window
        fig, ax = plt.subplots(figsize=(2 + 1.5 * len(algos) * (len(windows) + 1) / 2, 4))
        labels = ["full", *(f"T={w}" for w in windows)]
        width = 0.8 / len(labels)
        for j, label in enumerate(labels):
            means, stds = [], []
            for algo in algos:
                if label == "full":
                    values = [r["evaluations"][-1]["return_mean"] for r in done_runs(runs, algo)]
                else:
                    window = windows[j - 1]
                    values = [e["return_mean"] for r, e in entries if r["algo"] == algo and e["window"] == window]
                means.append(np.mean(values) if values else np.nan)
                stds.append(np.std(values) if values else 0.0)
            ax.bar(np.arange(len(algos)) + j * width, means, width, yerr=stds, label=label, capsize=3)
        ax.set_xticks(np.arange(len(algos)) + width * (len(labels) - 1) / 2, algos)
        ax.set_ylabel("eval return of the final model")
        ax.legend()
        ax.set_title(f"{meta['env']}: streaming evaluation (KV window T)")
    return save_figure(fig, path)


def save_figure(fig: Any, path: Path) -> Path:
    """
    Write ``fig`` as a PNG and close it.

    :param fig: The matplotlib figure.
    :param path: The file.
    :return: ``path``.
    """
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    pyplot().close(fig)
    return path


def plot_all(out: Path, meta: dict[str, Any], runs: list[dict[str, Any]]) -> list[Path]:
    """
    Write every figure that the results support into ``out``.

    :param out: The output folder.
    :param meta: The comparison's settings (``env``, ``algos``, ``eval_trial_steps``).
    :param runs: Run records.
    :return: The files written.
    """
    written = [
        plot_learning_curves(out / "learning_curves.png", meta, runs),
        plot_icl(out / "icl_curve.png", meta, runs),
        plot_streaming(out / "streaming.png", meta, runs),
    ]
    return [path for path in written if path is not None]

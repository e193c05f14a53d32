"""
The figures of ``sb3-memo ablate``, drawn with :mod:`sb3_memo.compare.plots`' helpers: ``learning_<claim>.png`` per
trained claim, ``streaming.png``, ``l_seg.png`` and ``train_memory.png`` (:func:`plot_all`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sb3_memo.ablate.claims import CLAIMS, on_budget_axis
from sb3_memo.compare import plots as compare_plots


def _claim_runs(meta: dict[str, Any], claim: str, runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    # The runs of a claim's variants under the claim's names (a merged variant's runs appear under each name).
    aliases = meta["aliases"]
    runs = on_budget_axis(runs, meta["timesteps"])
    return [
        {**r, "algo": name} for name in CLAIMS[claim].variants if name in aliases for r in runs if r["algo"] == aliases[name]
    ]


def plot_learning_curves(out: Path, meta: dict[str, Any], runs: list[dict[str, Any]]) -> list[Path]:
    """``learning_<claim>.png`` per trained claim: eval return against env-steps of its variants (mean ± std)."""
    written = []
    for claim in meta["claims"]:
        names = [n for n in CLAIMS[claim].variants if n in meta["aliases"]]
        if names:
            path = compare_plots.plot_learning_curves(
                out / f"learning_{claim}.png",
                {"env": f"{meta['env']} ({claim})", "algos": names},
                _claim_runs(meta, claim, runs),
            )
            written += [path] if path is not None else []
    return written


def _per_episode(result: dict[str, Any]) -> float | None:
    # A trial's return over its mean number of episodes (icl's n_trials counts the trials reaching each index).
    reached = (result.get("icl") or {}).get("n_trials") or []
    if not reached or not reached[0] or result.get("return_mean") is None:
        return None
    return result["return_mean"] * reached[0] / sum(reached)


def _posthoc_mean(
    records: list[dict[str, Any]], variant: str, kind: str, per_episode: bool = False, **setting: Any
) -> tuple[float, float] | None:
    values = [
        _per_episode(e) if per_episode else e["return_mean"]
        for r in records
        if r["algo"] == variant and r.get("kind") == kind and r["status"] == "done"
        for e in r["results"]
        if "return_mean" in e and all(e.get(k) == v for k, v in setting.items())
    ]
    values = [v for v in values if v is not None]
    return (float(np.mean(values)), float(np.std(values))) if values else None


def plot_streaming(path: Path, meta: dict[str, Any], posthoc: list[dict[str, Any]]) -> Path | None:
    """
    ``streaming.png``: return of the final models against the eval trial length, with full memory (dashed) and
    with each streaming budget; beside it, the return by episode index at the longest trial length (trial envs).
    On trial envs the left panel shows the return per episode, so that trials of every length share one scale.
    """
    records = [r for r in posthoc if r.get("kind") == "stream" and r["status"] == "done"]
    if not records:
        return None
    plt = compare_plots.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    settings = [e for e in records[0]["settings"]]
    lengths = sorted({s["trial_steps"] for s in settings if s["trial_steps"] is not None}) or [None]
    windows = list(dict.fromkeys(s["window"] for s in settings))
    per_episode = all(_per_episode(e) is not None for r in records for e in r["results"] if "error" not in e)
    for name in CLAIMS["streaming"].variants:
        variant = meta["aliases"].get(name)
        for window in windows:
            points = [_posthoc_mean(records, variant, "stream", per_episode, trial_steps=n, window=window) for n in lengths]
            x = np.arange(len(lengths))
            y = np.array([np.nan if p is None else p[0] for p in points])
            label = f"{name} {'full memory' if window is None else f'T={window}'}"
            axes[0].plot(x, y, marker="o", linestyle="--" if window is None else "-", label=label)
            icl = [
                compare_plots.common_episodes(e.get("icl") or {}).get("return")
                for r in records
                if r["algo"] == variant
                for e in r["results"]
                if e.get("trial_steps") == lengths[-1] and e.get("window") == window and e.get("icl")
            ]
            icl = [c for c in icl if c]
            if icl:
                compare_plots.band(axes[1], np.arange(max(len(c) for c in icl)), icl, label)
    axes[0].set_xticks(np.arange(len(lengths)), ["training" if n is None else str(n) for n in lengths])
    axes[0].set_xlabel("eval trial length (steps)")
    axes[0].set_ylabel("eval return per episode" if per_episode else "eval return of the final model")
    axes[1].set_xlabel(f"episode index within the trial ({lengths[-1] or 'training'}-step trials)")
    axes[1].set_ylabel("episode return")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{meta['env']}: streaming evaluation of the final models, mean over seeds")
    return compare_plots.save_figure(fig, path)


def plot_segment_lengths(path: Path, meta: dict[str, Any], posthoc: list[dict[str, Any]]) -> Path | None:
    """``l_seg.png``: return of the final models against the eval segment length, per variant."""
    records = [r for r in posthoc if r.get("kind") == "l_seg" and r["status"] == "done"]
    if not records:
        return None
    plt = compare_plots.pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in CLAIMS["seg_jitter"].variants:
        variant = meta["aliases"].get(name)
        lengths = sorted({e["l_seg"] for r in records if r["algo"] == variant for e in r["results"]})
        points = [_posthoc_mean(records, variant, "l_seg", l_seg=n) for n in lengths]
        kept = [(n, p) for n, p in zip(lengths, points, strict=True) if p is not None]
        if kept:
            x, y, e = np.array([n for n, _ in kept]), np.array([p[0] for _, p in kept]), np.array([p[1] for _, p in kept])
            (line,) = ax.plot(x, y, marker="o", label=name)
            ax.fill_between(x, y - e, y + e, alpha=0.2, color=line.get_color())
    ax.set_xlabel("l_seg at evaluation")
    ax.set_ylabel("eval return of the final model")
    ax.grid(alpha=0.3)
    ax.legend()
    title = f"{meta['env']}: l_seg changed at evaluation\n(mean ± std over seeds; trained at the entry's l_seg)"
    ax.set_title(title, fontsize=10)
    return compare_plots.save_figure(fig, path)


def plot_train_memory(path: Path, results: dict[str, Any] | None) -> Path | None:
    """``train_memory.png``: peak training memory and tokens attended per step against the trial length."""
    rows = (results or {}).get("rows", [])
    if not rows:
        return None
    plt = compare_plots.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for variant in dict.fromkeys(r["variant"] for r in rows):
        mine = [r for r in rows if r["variant"] == variant]
        measured = [r for r in mine if "train_peak_mb" in r]
        if measured:
            axes[0].plot([r["steps"] for r in measured], [r["train_peak_mb"] for r in measured], marker="o", label=variant)
        axes[1].plot([r["steps"] for r in mine], [r["attended_tokens"] for r in mine], marker="o", label=variant)
    axes[0].set_ylabel("peak training memory, MB (RSS over idle)")
    axes[1].set_ylabel("tokens attended / step")
    for ax in axes:
        ax.set_xscale("log", base=2)
        ax.set_xlabel("trial length of the training row (steps)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("one training row (forward_trials + backward)")
    return compare_plots.save_figure(fig, path)


def plot_all(
    out: Path,
    meta: dict[str, Any],
    runs: list[dict[str, Any]],
    posthoc: list[dict[str, Any]],
    train_memory: dict[str, Any] | None,
) -> list[Path]:
    """
    Write every figure that the results support into ``out``.

    :param out: The output folder.
    :param meta: The ablation's settings (``env``, ``claims``, ``aliases``).
    :param runs: Training records.
    :param posthoc: :func:`~sb3_memo.ablate.evaluate.evaluate_final` records.
    :param train_memory: The memory measurement, or ``None``.
    :return: The files written.
    """
    written = plot_learning_curves(out, meta, runs)
    written += [plot_streaming(out / "streaming.png", meta, posthoc), plot_segment_lengths(out / "l_seg.png", meta, posthoc)]
    written.append(plot_train_memory(out / "train_memory.png", train_memory))
    return [path for path in written if path is not None]

"""
The report of an ablation: the claims table as metric rows (:func:`claim_metrics`), ``results.json``,
``results.csv`` (one row per metric, variant and seed), ``claims.md`` (per-seed values, IQM with a 95 % bootstrap
interval, mean ± std) and the figures (:func:`write_outputs`).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_memo.ablate.claims import CLAIMS, VARIANTS, on_budget_axis
from sb3_memo.ablate.plan import AblationPlan, memory_config
from sb3_memo.ablate.plots import plot_all
from sb3_memo.common.stats import seed_summary
from sb3_memo.compare import done_runs, summarize


def _episode_lengths(run: dict[str, Any]) -> list[int]:
    # The final evaluation's episode (trial) lengths, from the run's evaluations.npz.
    path = Path(run.get("run_dir", "")) / "evaluations.npz"
    if not path.is_file():
        return []
    with np.load(path) as npz:
        return [int(n) for n in npz["ep_lengths"][-1]] if len(npz["ep_lengths"]) else []


def attended_per_step(config: Any, lengths: Sequence[int]) -> float | None:
    """
    Tokens attended per step over episodes of the given lengths (each from an empty memory).

    :param config: The memory config.
    :param lengths: Episode (trial) lengths.
    :return: The mean over all their steps, or ``None`` without episodes.
    """
    from sb3_memo.bench.train_memory import attended_tokens

    total = sum(attended_tokens(config, n) * n for n in lengths)
    return total / sum(lengths) if sum(lengths) else None


def _metric(claim: str, variant: str, metric: str, values: dict[int, float | None], **extra: Any) -> dict[str, Any]:
    stat = seed_summary(list(values.values()))
    return {"claim": claim, "variant": variant, "metric": metric, "per_seed": values, **extra, "stat": stat}


def claim_metrics(
    plan: AblationPlan,
    runs: list[dict[str, Any]],
    posthoc: list[dict[str, Any]],
    train_memory: dict[str, Any] | None,
    threshold: float | None,
) -> list[dict[str, Any]]:
    """
    The claims table as metric rows: per claim and variant, each metric's per-seed values and their summary.

    :param plan: The plan.
    :param runs: Training records.
    :param posthoc: :func:`~sb3_memo.ablate.evaluate.evaluate_final` records.
    :param train_memory: The ``train_memory`` measurement (:func:`sb3_memo.bench.train_memory.run_train_memory_bench`).
    :param threshold: Eval return counted as solved.
    :return: Rows with ``claim``, ``variant``, ``metric``, ``per_seed`` (``{seed: value}``), ``stat`` (see
        ``sb3_memo.common.stats.seed_summary``) and, for the trained variants, ``trained_as`` (the run that
        stands for it).
    """
    rows: list[dict[str, Any]] = []
    runs = on_budget_axis(runs, plan.base.timesteps)
    for claim in plan.claims:
        if CLAIMS[claim].posthoc == "train_memory":
            rows += _memory_metrics(claim, train_memory)
            continue
        for name in CLAIMS[claim].variants:
            if name in plan.skipped:
                rows.append({"claim": claim, "variant": name, "metric": "skipped", "note": plan.skipped[name]})
            else:
                rows += _variant_metrics(plan, claim, name, runs, posthoc, threshold)
    return rows


def _variant_metrics(
    plan: AblationPlan,
    claim: str,
    name: str,
    runs: list[dict[str, Any]],
    posthoc: list[dict[str, Any]],
    threshold: float | None,
) -> list[dict[str, Any]]:
    # The metric rows of one variant of a claim: final return, steps to threshold, and the claim's own.
    trained = plan.aliases[name]
    done = done_runs(runs, trained)
    extra: dict[str, Any] = {"trained_as": trained} if trained != name else {}
    if VARIANTS[trained].budget != 1.0 or VARIANTS[trained].starts_at:
        start, end = VARIANTS[trained].starts_at, VARIANTS[trained].starts_at + VARIANTS[trained].budget
        extra["note"] = f"trains from {start:.0%} to {end:.0%} of the budget"
    rows = [_metric(claim, name, "final return", {r["seed"]: r["evaluations"][-1]["return_mean"] for r in done}, **extra)]
    if threshold is not None:
        hits = {
            r["seed"]: next((e["env_steps"] for e in r["evaluations"] if e["return_mean"] >= threshold), None) for r in done
        }
        reached = f"{sum(v is not None for v in hits.values())}/{len(hits)}"
        rows.append(_metric(claim, name, f"env-steps to {threshold:g}", hits, **extra, reached=reached))
    if claim == "fct":
        config = memory_config(plan.entries[trained])
        tokens = {r["seed"]: attended_per_step(config, _episode_lengths(r)) for r in done}
        rows.append(_metric(claim, name, "tokens attended / step", tokens, **extra))
        seconds = {r["seed"]: 1000 * r["train_s"] / max(r["env_steps"], 1) for r in done}
        rows.append(_metric(claim, name, "train ms / env-step", seconds, **extra))
    for setting, values in _posthoc_values(posthoc, trained, CLAIMS[claim].posthoc).items():
        rows.append(_metric(claim, name, f"return {setting}", values, **extra))
    return rows


def setting_label(setting: dict[str, Any]) -> str:
    """A post-hoc evaluation setting in words, e.g. ``@ 2000-step trials, T=256`` or ``@ l_seg=32``."""
    parts = []
    if setting.get("trial_steps") is not None:
        parts.append(f"{setting['trial_steps']}-step trials")
    if setting.get("l_seg") is not None:
        parts.append(f"l_seg={setting['l_seg']}")
    if "window" in setting:
        parts.append("full memory" if setting["window"] is None else f"T={setting['window']}")
    parts = parts or ["the training setting"]
    return "@ " + ", ".join(parts)


def _posthoc_values(posthoc: list[dict[str, Any]], variant: str, kind: str | None) -> dict[str, dict[int, Any]]:
    values: dict[str, dict[int, Any]] = {}
    for record in posthoc:
        if record["algo"] != variant or record.get("kind") != kind or record["status"] != "done":
            continue
        for entry in record["results"]:
            label = setting_label(entry)
            values.setdefault(label, {})[record["seed"]] = entry.get("return_mean")
    return values


def _memory_metrics(claim: str, results: dict[str, Any] | None) -> list[dict[str, Any]]:
    rows = []
    for row in (results or {}).get("rows", []):
        steps, variant = row["steps"], row["variant"]
        rows.append(_metric(claim, variant, f"peak train MB @ {steps} steps", {0: row.get("train_peak_mb")}))
        if "train_peak_mb" not in row:
            rows[-1]["note"] = row["status"]
        rows.append(_metric(claim, variant, f"tokens attended / step @ {steps} steps", {0: row["attended_tokens"]}))
    return rows


def _fmt(value: float | None) -> str:
    if value is None:
        return "—"
    return f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3g}"


def _cells(row: dict[str, Any]) -> tuple[str, tuple[str, str, str], str]:
    # A metric row as the tables show it: the variant (and the run that stands for it), the per-seed, IQM and
    # mean ± std cells, and the note.
    stat = row.get("stat")
    variant = row["variant"] + (f" (= {row['trained_as']})" if "trained_as" in row else "")
    cells = ("—", "—", "—")
    if stat is not None:
        cells = (
            ", ".join(_fmt(v) for v in stat["values"]),
            f"{_fmt(stat['iqm'])} [{_fmt(stat['iqm_ci'][0])}, {_fmt(stat['iqm_ci'][1])}]",
            f"{_fmt(stat['mean'])} ± {_fmt(stat['std'])}",
        )
    note = row.get("note") or (f"reached {row['reached']}" if "reached" in row else "")
    return variant, cells, note


def claims_markdown(meta: dict[str, Any], metrics: list[dict[str, Any]]) -> str:
    """
    The claims table in Markdown: one line per claim, variant and metric, with per-seed values, the IQM with its
    95 % bootstrap interval, and mean ± sample std.

    :param meta: The ablation's settings.
    :param metrics: :func:`claim_metrics`'s rows.
    :return: The document.
    """
    lines = [
        f"# Claims table: {meta['env']}",
        "",
        f"{meta['seeds']} seed(s), {meta['timesteps']:,} env-steps per run; IQM with a 95 % percentile bootstrap "
        "interval over seeds (`sb3_memo.common.stats`). `train_memory` is one measurement per row (no seeds).",
        "",
    ]
    for name, about in meta.get("claim_text", {}).items():
        lines.append(f"- **{name}**: {about}")
    lines += [
        "",
        "| claim | variant | metric | per seed | IQM [95% CI] | mean ± std | note |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in metrics:
        variant, (per_seed, iqm, mean), note = _cells(row)
        lines.append(f"| {row['claim']} | {variant} | {row['metric']} | {per_seed} | {iqm} | {mean} | {note} |")
    for note in meta.get("notes", []):
        lines += ["", f"Note: {note}"]
    return "\n".join(lines) + "\n"


CSV_COLUMNS = ("claim", "variant", "trained_as", "metric", "seed", "value")


def write_outputs(
    out: Path,
    meta: dict[str, Any],
    runs: list[dict[str, Any]],
    posthoc: list[dict[str, Any]],
    train_memory: dict[str, Any] | None,
    metrics: list[dict[str, Any]],
) -> list[Path]:
    """
    Write ``results.json``, ``results.csv``, ``claims.md`` and the figures into ``out``.

    :param out: The output folder.
    :param meta: The ablation's settings (the JSON's top-level keys).
    :param runs: Training records.
    :param posthoc: :func:`~sb3_memo.ablate.evaluate.evaluate_final` records.
    :param train_memory: The memory measurement, or ``None``.
    :param metrics: :func:`claim_metrics`'s rows.
    :return: The files written.
    """
    out.mkdir(parents=True, exist_ok=True)
    payload = {**meta, "claims": metrics, "runs": runs, "posthoc": posthoc, "train_memory": train_memory}
    payload["summary"] = summarize(
        on_budget_axis(runs, meta["timesteps"]), meta["variants"], meta["timesteps"], meta["threshold"]
    )
    (out / "results.json").write_text(json.dumps(payload, indent=1, default=str) + "\n")
    with open(out / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in metrics:
            for seed, value in row.get("per_seed", {}).items():
                trained = row.get("trained_as", row["variant"])
                writer.writerow(
                    {
                        **{k: row[k] for k in ("claim", "variant", "metric")},
                        "trained_as": trained,
                        "seed": seed,
                        "value": "" if value is None else value,
                    }
                )
    (out / "claims.md").write_text(claims_markdown(meta, metrics))
    return [out / "results.json", out / "results.csv", out / "claims.md", *plot_all(out, meta, runs, posthoc, train_memory)]


def claims_table(metrics: list[dict[str, Any]], env_id: str) -> Any:
    """The claims table as a rich table (see :func:`claims_markdown`)."""
    from rich.table import Table

    table = Table(title=f"{env_id}: claims, IQM with a 95% bootstrap interval over seeds", title_justify="left")
    for column in ("claim", "variant", "metric", "per seed", "IQM [95% CI]", "mean ± std", "note"):
        table.add_column(column, justify="left" if column in ("claim", "variant", "metric", "note") else "right")
    for row in metrics:
        variant, cells, note = _cells(row)
        table.add_row(row["claim"], variant, row["metric"], *cells, note[:60])
    return table

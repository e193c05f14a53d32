"""
The report of a comparison: the summary over seeds (:func:`summarize`), the final tables, ``results.json``,
``results.csv``, the figures (:mod:`sb3_memo.compare.plots`) and the ``evaluations/`` folder that rl-zoo3's
plotting scripts read (:func:`write_outputs`).

The summary holds, per algorithm, the mean ± sample std over seeds, the IQM with its bootstrap interval
(:func:`~sb3_memo.common.stats.seed_summary`) and the per-seed values of the eval return, success and SPL where the
env reports them, at fixed checkpoints and at the end; for trial envs, the final models' in-context gain (later episodes
of a trial against the first, :func:`~sb3_memo.common.callbacks.in_context_gain`); env-steps to a threshold;
env-steps/s; wall time; peak RSS.
"""

from __future__ import annotations

import csv
import json
import shutil
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_memo.common.callbacks import ICL_METRICS, in_context_gain
from sb3_memo.common.stats import seed_summary

CHECKPOINTS = (0.25, 0.5, 0.75)  # fractions of the budget reported beside the final evaluation


def done_runs(runs: list[dict[str, Any]], algo: str) -> list[dict[str, Any]]:
    """
    The finished runs of ``algo`` that have evaluations: those a summary, a table or a figure reports.

    :param runs: Run records.
    :param algo: The algorithm (a run's ``algo``, its label).
    :return: The runs, in ``runs`` order.
    """
    return [r for r in runs if r["algo"] == algo and r["status"] == "done" and r["evaluations"]]


def _evaluation_at(run: dict[str, Any], env_steps: float) -> dict[str, Any] | None:
    """The run's first evaluation at or after ``env_steps``."""
    return next((e for e in run["evaluations"] if e["env_steps"] >= env_steps), None)


def summarize(runs: list[dict[str, Any]], algos: Sequence[str], timesteps: int, threshold: float | None) -> dict[str, Any]:
    """
    Per algorithm, aggregate the finished runs over seeds.

    :param runs: Run records.
    :param algos: Algorithms, in the order to report.
    :param timesteps: The budget (checkpoints are fractions of it).
    :param threshold: Eval return counted as solved (``None``: no env-steps-to-threshold).
    :return: ``{algo: {...}}`` with ``final``, ``checkpoints``, ``success``, ``spl``, ``icl_gain`` (the final
        models' in-context gain per metric: ``{"return": ..., "success": ..., "spl": ...}``, trial envs only),
        ``steps_to_threshold``, ``env_steps_per_s``, ``wall_s``, ``peak_rss_mb`` and ``streaming`` (mean/std/n dicts,
        ``None`` where no run reports the value).
    """
    summary: dict[str, Any] = {}
    for algo in algos:
        done = done_runs(runs, algo)
        finals = [r["evaluations"][-1] for r in done]
        checkpoints = []
        for fraction in CHECKPOINTS:
            at = [_evaluation_at(r, fraction * timesteps) for r in done]
            steps = [e["env_steps"] for e in at if e is not None]
            checkpoints.append(
                {
                    "fraction": fraction,
                    "env_steps": int(np.median(steps)) if steps else None,
                    "return": seed_summary([e["return_mean"] for e in at if e is not None]),
                }
            )
        reached = []
        if threshold is not None:
            for run in done:
                hit = next((e["env_steps"] for e in run["evaluations"] if e["return_mean"] >= threshold), None)
                reached.append(hit)
        summary[algo] = {
            "runs": sum(r["algo"] == algo for r in runs),
            "done": len(done),
            "final": seed_summary([e["return_mean"] for e in finals]),
            "success": seed_summary([e.get("success") for e in finals]),
            "spl": seed_summary([e.get("spl") for e in finals]),
            "icl_gain": {m: seed_summary([in_context_gain(e.get("icl"), m) for e in finals]) for m in ICL_METRICS},
            "checkpoints": checkpoints,
            "steps_to_threshold": {
                "threshold": threshold,
                "reached": sum(hit is not None for hit in reached),
                "of": len(reached),
                "env_steps": seed_summary([hit for hit in reached if hit is not None]),
            },
            "env_steps_per_s": seed_summary([r["env_steps_per_s"] for r in done]),
            "wall_s": seed_summary([r["wall_s"] for r in done]),
            "peak_rss_mb": max((r["peak_rss_mb"] for r in done), default=None),
            "streaming": _summarize_streaming(done),
        }
    return summary


def _summarize_streaming(done: list[dict[str, Any]]) -> list[dict[str, Any]]:
    by_window: dict[int, list[dict[str, Any]]] = defaultdict(list)
    errors: dict[int, str] = {}
    for run in done:
        for entry in run.get("streaming", []):
            if "error" in entry:
                errors[entry["window"]] = entry["error"]
            else:
                by_window[entry["window"]].append(entry)
    windows = sorted(set(by_window) | set(errors))
    out = []
    for window in windows:
        entries = by_window.get(window, [])
        row: dict[str, Any] = {"window": window, "return": seed_summary([e["return_mean"] for e in entries])}
        row["success"] = seed_summary([e.get("success") for e in entries])
        if not entries and window in errors:
            row["error"] = errors[window]
        out.append(row)
    return out


def _num(value: float, spec: str) -> str:
    return f"{value:,.0f}" if spec == ".3g" and abs(value) >= 100 else format(value, spec)


def _pm(stat: dict[str, float] | None, spec: str = ".3g") -> str:
    return "—" if stat is None else f"{_num(stat['mean'], spec)} ± {_num(stat['std'], spec)}"


def _iqm(stat: dict[str, Any] | None, spec: str = ".3g") -> str:
    if stat is None:
        return "—"
    low, high = stat["iqm_ci"]
    return f"{_num(stat['iqm'], spec)} [{_num(low, spec)}, {_num(high, spec)}]"


def _per_seed(stat: dict[str, Any] | None, spec: str = ".3g") -> str:
    return "—" if stat is None else ", ".join(_num(v, spec) for v in stat["values"])


def summary_table(summary: dict[str, Any], env_id: str, seeds: int, timesteps: int) -> Any:
    """The final rich table, one row per algorithm, mean ± std over seeds; checkpoints before ``timesteps``."""
    from rich.table import Table

    table = Table(
        title=f"{env_id}: eval return, mean ± sample std over {seeds} seed(s); IQM with a 95% bootstrap interval",
        title_justify="left",
    )
    reference = next((s for s in summary.values() if s["done"]), next(iter(summary.values())))
    table.add_column("algo")
    table.add_column("runs", justify="right")
    # Checkpoint columns at distinct evaluations before the final one (few evaluations map several onto one).
    shown, seen = [], set()
    for k, checkpoint in enumerate(reference["checkpoints"]):
        steps = checkpoint["env_steps"]
        if steps is not None and steps not in seen and steps < timesteps:
            seen.add(steps)
            shown.append(k)
            table.add_column(f"@{steps:,}", justify="right")
    table.add_column("final", justify="right")
    table.add_column("final IQM [95% CI]", justify="right")
    table.add_column("final per seed", justify="right")
    show_success = any(s["success"] is not None for s in summary.values())
    show_spl = any(s["spl"] is not None for s in summary.values())
    if show_success:
        table.add_column("success", justify="right")
    if show_spl:
        table.add_column("SPL", justify="right")
    show_gain = any(s.get("icl_gain", {}).get("return") is not None for s in summary.values())
    if show_gain:
        table.add_column("in-context gain per seed", justify="right")
    threshold = reference["steps_to_threshold"]["threshold"]
    table.add_column(f"steps to {threshold:g}" if threshold is not None else "steps to threshold", justify="right")
    for column in ("env-steps/s", "wall s/run", "peak RSS MB"):
        table.add_column(column, justify="right")
    for algo, s in summary.items():
        row = [algo, f"{s['done']}/{s['runs']}", *(_pm(s["checkpoints"][k]["return"]) for k in shown), _pm(s["final"])]
        row += [_iqm(s["final"]), _per_seed(s["final"])]
        if show_success:
            row.append(_pm(s["success"], ".2f"))
        if show_spl:
            row.append(_pm(s["spl"], ".2f"))
        if show_gain:
            row.append(_per_seed(s.get("icl_gain", {}).get("return"), ".2f"))
        hit = s["steps_to_threshold"]
        if threshold is None:
            row.append("—")
        else:
            steps = f"{hit['env_steps']['mean']:,.0f}" if hit["env_steps"] else "—"
            row.append(f"{steps} ({hit['reached']}/{hit['of']})")
        row += [_pm(s["env_steps_per_s"], ".0f"), _pm(s["wall_s"], ".0f")]
        row.append("—" if s["peak_rss_mb"] is None else f"{s['peak_rss_mb']:.0f}")
        table.add_row(*row)
    return table


def streaming_table(summary: dict[str, Any]) -> Any | None:
    """Eval return (and success) of the final models under each ``--stream-window``; ``None`` without windows."""
    from rich.table import Table

    rows = [(algo, entry) for algo, s in summary.items() for entry in s["streaming"]]
    if not rows:
        return None
    table = Table(title="streaming evaluation of the final models", title_justify="left")
    for column in ("algo", "window", "full-memory return", "streamed return", "streamed success"):
        table.add_column(column, justify="left" if column == "algo" else "right")
    for algo, entry in rows:
        streamed = entry.get("error", "")[:60] if entry["return"] is None else _pm(entry["return"])
        table.add_row(algo, str(entry["window"]), _pm(summary[algo]["final"]), streamed, _pm(entry["success"], ".2f"))
    return table


CSV_COLUMNS = ("algo", "seed", "kind", "window", "env_steps", "return_mean", "return_std", "success", "spl")


def write_outputs(out: Path, meta: dict[str, Any], runs: list[dict[str, Any]], summary: dict[str, Any]) -> list[Path]:
    """
    Write ``results.json``, ``results.csv``, the PNG figures and the ``evaluations/`` folder into ``out``.

    :param out: The output folder.
    :param meta: The comparison's settings and machine (the JSON's top-level keys).
    :param runs: Run records.
    :param summary: :func:`summarize`'s output.
    :return: The files written.
    """
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps({**meta, "summary": summary, "runs": runs}, indent=1, default=str) + "\n")
    with open(out / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for run in runs:
            for e in run["evaluations"]:
                writer.writerow({"algo": run["algo"], "seed": run["seed"], "kind": "eval", "window": "", **_csv_values(e)})
            for e in run.get("streaming", []):
                if "error" not in e:
                    row = {"algo": run["algo"], "seed": run["seed"], "kind": "stream", "window": e["window"]}
                    writer.writerow({**row, **_csv_values({**e, "env_steps": run["env_steps"]})})
    from sb3_memo.compare import plots

    layout = write_evaluations_layout(out / "evaluations", meta["env"], runs)
    return [out / "results.json", out / "results.csv", *plots.plot_all(out, meta, runs), *layout]


def write_evaluations_layout(folder: Path, env_id: str, runs: list[dict[str, Any]]) -> list[Path]:
    """
    Copy the finished runs' ``evaluations.npz`` into the layout that rl-zoo3's ``all_plots`` reads.

    ``all_plots -f DIR`` takes every ``DIR/<algo>/<name>_<k>/evaluations.npz`` as a run of ``algo``, where ``name``
    contains its ``-e`` argument. The zoo layout of compare has one folder per seed (``zoo/seed<k>/``), which it would
    take as separate experiments; here they are together, as ``<folder>/<algo>/<env name>_<seed>/``, with the env
    name as the zoo writes it (``sb3_memo/TMaze50-v0`` is ``sb3_memo-TMaze50-v0``). The folder is rebuilt each time,
    so it holds exactly the finished runs.

    :param folder: The folder to (re)build.
    :param env_id: The env id.
    :param runs: Run records (``run_dir`` of the finished ones).
    :return: The files written.
    """
    from huggingface_sb3 import EnvironmentName

    shutil.rmtree(folder, ignore_errors=True)
    written = []
    for run in runs:
        source = Path(run.get("run_dir", "")) / "evaluations.npz"
        if run["status"] != "done" or not source.is_file():
            continue
        target = folder / run["algo"] / f"{EnvironmentName(env_id)}_{run['seed']}" / "evaluations.npz"
        target.parent.mkdir(parents=True)
        shutil.copyfile(source, target)
        written.append(target)
    return written


def _csv_values(evaluation: dict[str, Any]) -> dict[str, Any]:
    return {k: ("" if evaluation.get(k) is None else evaluation[k]) for k in CSV_COLUMNS[4:]}


def machine_info(jobs: int, threads: int) -> dict[str, Any]:
    """
    Where the comparison ran: the machine (:func:`~sb3_memo.bench.inference.machine_facts`), the parallel runs and
    the torch threads per run.

    :param jobs: Runs in parallel.
    :param threads: Torch threads per run.
    :return: The ``machine`` entry of ``results.json``.
    """
    from sb3_memo.bench.inference import machine_facts

    return {**machine_facts(), "jobs": jobs, "torch_threads_per_run": threads}


def report_end(console: Any, records: list[dict[str, Any]], interrupted: bool, duration: float, where: str) -> int:
    """
    Print the failed records and the closing line of a command; return its exit status.

    :param console: The rich console.
    :param records: The run (or evaluation) records, each with ``algo``, ``seed``, ``status``.
    :param interrupted: Whether the command was interrupted.
    :param duration: Seconds this invocation took.
    :param where: Where the results are, for the closing line.
    :return: 130 if interrupted, 1 if a record failed, else 0.
    """
    for record in records:
        if record["status"] == "failed":
            console.print(f"[red]{record['algo']} seed {record['seed']} failed[/red]: {record.get('error', '')}")
    console.print(f"{'interrupted after' if interrupted else 'done in'} {duration:.0f} s; {where}")
    if interrupted:
        return 130
    return 1 if any(r["status"] == "failed" for r in records) else 0

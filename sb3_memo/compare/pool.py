"""
Run the runs: up to ``--jobs`` spawned worker processes at a time, under a rich live view (:func:`run_all`).

The live view has one progress bar per run and a status table, fed by the workers' messages
(:func:`~sb3_memo.compare.run.report_to_parent`).
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

from sb3_memo.compare.plan import RunSpec
from sb3_memo.compare.run import worker_main


def run_label(spec: Any) -> str:
    """
    The name of ``spec``'s run in records: its ``label`` where it has one, else its ``algo``.

    :param spec: A :class:`~sb3_memo.compare.plan.RunSpec`, or another spec with ``algo`` and ``seed``.
    :return: The name.
    """
    return getattr(spec, "label", spec.algo)


def failed_record(spec: Any, error: str) -> dict[str, Any]:
    """
    The record of a run that failed without a record of its own (its process died, or it could not start).

    :param spec: The run.
    :param error: The one-line reason.
    :return: A record with ``status`` ``failed``.
    """
    return {"algo": run_label(spec), "seed": spec.seed, "status": "failed", "error": error, "evaluations": []}


def run_all(
    specs: list[RunSpec],
    jobs: int,
    on_result: Callable[[list[dict[str, Any]]], None],
    console: Any,
    work: Callable[[Any], dict[str, Any]] | None = None,
) -> tuple[list[dict[str, Any]], bool]:
    """
    Run ``specs`` in up to ``jobs`` spawned processes (a fresh process per run) under a rich live view.

    A run whose process dies without a result (killed, out of memory) is recorded as ``failed``; Ctrl-C or a SIGTERM
    terminates the running processes and records the unfinished runs as ``interrupted``.

    :param specs: The runs.
    :param jobs: Parallel processes.
    :param on_result: Called with the list of finished records after each run ends (to write results so far).
    :param console: The rich console.
    :param work: What each process runs on its spec, returning the record (default
        :func:`~sb3_memo.compare.run.train_and_evaluate`); a module-level function, as it is pickled into the
        process. Other specs than :class:`~sb3_memo.compare.plan.RunSpec` need its ``key``, ``algo``, ``seed`` and
        ``timesteps`` (the bar's length).
    :return: The records, in ``specs`` order, and whether the comparison was interrupted.
    """
    from rich.console import Group
    from rich.live import Live
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    context = mp.get_context("spawn")
    messages = context.Queue()
    status = {spec.key: {"state": "queued", "steps": 0, "fps": None, "eval": None, "success": None} for spec in specs}
    bars = Progress(
        TextColumn("{task.description:<22}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
    )
    tasks = {spec.key: bars.add_task(spec.key, total=spec.timesteps, start=False) for spec in specs}
    records: dict[str, dict[str, Any]] = {}
    waiting, running = list(specs), {}
    interrupted = False

    def finish(spec: RunSpec, process: Any) -> None:
        process.join()
        _drain(messages, status, bars, tasks, records)
        if spec.key not in records:
            records[spec.key] = failed_record(spec, f"the run's process exited with code {process.exitcode} and no result")
        status[spec.key]["state"] = records[spec.key]["status"]
        bars.update(tasks[spec.key], completed=spec.timesteps)
        bars.stop_task(tasks[spec.key])
        on_result([records[s.key] for s in specs if s.key in records])

    def stop(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    # A SIGTERM (a job scheduler, `kill`) must stop the runs too: only the parent gets it, and spawned workers
    # would otherwise train on as orphans, writing into the folders a resumed comparison uses.
    in_main_thread = threading.current_thread() is threading.main_thread()  # only there can Python set handlers
    previous_sigterm = signal.signal(signal.SIGTERM, stop) if in_main_thread else None
    try:
        with Live(Group(bars, _status_table(status)), console=console, refresh_per_second=4) as live:
            while waiting or running:
                while waiting and len(running) < jobs:
                    spec = waiting.pop(0)
                    process = context.Process(target=worker_main, args=(spec, messages, work), name=f"compare {spec.key}")
                    process.start()
                    running[spec.key] = (spec, process)
                _drain(messages, status, bars, tasks, records)
                for key, (spec, process) in list(running.items()):
                    if not process.is_alive():
                        del running[key]
                        finish(spec, process)
                live.update(Group(bars, _status_table(status)))
                time.sleep(0.2)
        console.print()
    except KeyboardInterrupt:
        interrupted = True
        for _spec, process in running.values():
            process.terminate()
        for _spec, process in running.values():
            process.join()
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous_sigterm)
    interrupted_record = {"status": "interrupted", "evaluations": []}
    ordered = [records.get(spec.key) or {"algo": run_label(spec), "seed": spec.seed, **interrupted_record} for spec in specs]
    return ordered, interrupted


def _drain(messages: Any, status: dict, bars: Any, tasks: dict, records: dict) -> None:
    while True:
        try:
            kind, key, *values = messages.get_nowait()
        except queue.Empty:
            return
        entry = status[key]
        if kind == "start":
            entry["state"] = "running"
            bars.start_task(tasks[key])
        elif kind == "progress":
            entry["steps"], entry["fps"] = values
            bars.update(tasks[key], completed=min(values[0], bars.tasks[tasks[key]].total))
        elif kind == "eval":
            entry["steps"], entry["eval"], entry["success"] = values
        elif kind == "result":
            records[key] = values[0]


def _status_table(status: dict[str, dict[str, Any]]) -> Any:
    from rich.table import Table

    table = Table(title="runs", title_justify="left")
    for column in ("run", "state", "env-steps", "env-steps/s", "last eval return", "last eval success"):
        table.add_column(column, justify="left" if column in ("run", "state") else "right")
    for key, entry in status.items():
        table.add_row(
            key,
            entry["state"],
            f"{entry['steps']:,}",
            _fmt(entry["fps"], ".0f"),
            _fmt(entry["eval"], ".3g"),
            _fmt(entry["success"], ".2f"),
        )
    return table


def _fmt(value: float | None, spec: str) -> str:
    return "—" if value is None else format(value, spec)

"""
``sb3-memo bench train-memory``: peak memory of one training row, Memo against the full-context transformer.

One measurement is one training row of ``steps`` trial steps through the memory core: ``forward_trials`` with
gradients (the fixed segment length ``l_seg``) and the backward pass of a loss on its outputs, as a PPO update runs
it on a minibatch of whole trials. Each runs in a fresh Python process, because torch's CPU allocator keeps no
statistics: the process reports its peak resident memory (``ru_maxrss``), and the bench subtracts the peak of an
idle process that imported the same modules and built the same model and input but ran nothing. The difference is
the activations, the attention weights and the gradients that the row needs.

Beside it, the tokens attended per step (:func:`attended_tokens`, averaged over the row's steps): ``fct`` attends
to every earlier step of the trial, ``memo`` to ``n * l_sum`` memory tokens plus the steps of its segment so far.

A measurement that runs out of memory (the process's address space is capped at ``--max-gb``) or time is
reported as such, and the bench goes on.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_memo.memory.config import MemoConfig

VARIANTS: tuple[str, ...] = ("memo", "fct", "rmt")
DEFAULT_STEPS: tuple[int, ...] = (1024, 4096, 16384)
#: The memory config of the measured rows (``variant`` is set per measurement): the core's CPU defaults.
DEFAULT_CONFIG: dict[str, int] = {"d_model": 64, "n_layers": 2, "n_heads": 4, "d_ff": 256, "l_seg": 64, "l_sum": 8}
DEFAULT_MAX_GB = 12.0  # address-space cap of each measuring process: an FCT row grows as steps^2
_CHILD = "from sb3_memo.bench.train_memory import _child_main; _child_main()"


@dataclass
class TrainMemorySettings:
    """
    What ``sb3-memo bench train-memory`` measures.

    :param steps: Trial lengths (steps of one training row).
    :param variants: Memory variants (``memo``, ``fct``, ``rmt``).
    :param config: The memory config of every variant (``variant`` is replaced per measurement).
    :param rows: Trials in the training batch.
    :param threads: Torch threads of each measuring process.
    :param max_gb: Address-space cap of each measuring process, in GiB (``None``: none).
    :param timeout_s: Seconds before a measurement is given up.
    :param json_path: Where the results go.
    """

    steps: list[int] = field(default_factory=lambda: list(DEFAULT_STEPS))
    variants: list[str] = field(default_factory=lambda: ["memo", "fct"])
    # A bare dict: Sphinx's signature parser breaks ``dict[str, Any]`` before a ``<factory>`` default.
    config: dict = field(default_factory=lambda: dict(DEFAULT_CONFIG))
    rows: int = 1
    threads: int = 1
    max_gb: float | None = DEFAULT_MAX_GB
    timeout_s: float = 600.0
    json_path: Path = Path("bench_results/train_memory.json")


def attended_tokens(config: MemoConfig, steps: int) -> float:
    """
    Tokens that one step attends to, averaged over the steps ``0 .. steps - 1`` of a trial.

    The step itself counts. ``fct``: every step so far (at most ``stream_window``). ``memo``: ``n * l_sum`` memory
    tokens after ``n`` closed segments (at most the streaming memory budget) plus the steps of the current segment.
    ``rmt``: the latest ``l_sum`` summary tokens plus the steps of the current segment. The training forward
    attends to the same keys per observation as acting does.

    :param config: The memory config.
    :param steps: Trial length.
    :return: The mean count.
    """
    t = np.arange(steps)
    if not config.uses_summaries:
        held = t + 1
    else:
        closed, within = t // config.l_seg, t % config.l_seg + 1
        memory = closed * config.l_sum if config.variant == "memo" else config.l_sum * (closed > 0)
        held = (memory if config.memory_budget is None else np.minimum(memory, config.memory_budget)) + within
    if not config.uses_summaries and config.stream_window is not None:
        held = np.minimum(held, config.stream_window)
    return float(held.mean()) if steps > 0 else 0.0


def _peak_rss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return peak / (2**20 if sys.platform == "darwin" else 2**10)


def _child_main() -> None:
    # One measurement in this fresh process: the job is argv[1], the result one JSON line on stdout.
    job = json.loads(sys.argv[1])
    import torch as th

    from sb3_memo.memory import MemoTransformer

    th.set_num_threads(job["threads"])
    th.manual_seed(0)
    config = MemoConfig(**job["config"])
    core = MemoTransformer(config)
    x = th.randn(job["rows"], job["steps"], config.d_model, requires_grad=True)  # (B, T, d)
    result: dict[str, Any] = {"status": "ok"}
    if not job["idle"]:
        try:
            start = time.perf_counter()
            y, _ = core.forward_trials(x, segment_length=config.l_seg)  # (B, T, d)
            y.square().mean().backward()
            result["seconds"] = time.perf_counter() - start
        except (MemoryError, RuntimeError) as error:
            if not isinstance(error, MemoryError) and "alloc" not in str(error).lower():
                raise
            result = {"status": "out of memory", "error": str(error).strip().splitlines()[0][:200]}
    result["peak_rss_mb"] = _peak_rss_mb()
    print(json.dumps(result), flush=True)


def measure_one(config: dict[str, Any], steps: int, settings: TrainMemorySettings, idle: bool = False) -> dict[str, Any]:
    """
    One measurement in a fresh process.

    :param config: The memory config's fields.
    :param steps: Trial length of the row.
    :param settings: Rows, threads, memory cap and timeout.
    :param idle: Build the model and input but run nothing (the baseline).
    :return: ``status`` (``ok``, ``out of memory``, ``timeout`` or ``failed``), ``peak_rss_mb`` and ``seconds``
        where measured, ``error`` otherwise.
    """
    job = dict(config=config, steps=steps, rows=settings.rows, threads=settings.threads, idle=idle)
    limit = None if settings.max_gb is None else int(settings.max_gb * 2**30)

    def cap() -> None:
        if limit is not None:
            resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    env = {**os.environ, "OMP_NUM_THREADS": str(settings.threads), "MKL_NUM_THREADS": str(settings.threads)}
    try:
        done = subprocess.run(
            [sys.executable, "-c", _CHILD, json.dumps(job)],
            capture_output=True,
            text=True,
            timeout=settings.timeout_s,
            env=env,
            preexec_fn=cap if os.name == "posix" else None,
        )
    except subprocess.TimeoutExpired:
        return {"status": "timeout", "error": f"gave up after {settings.timeout_s:g} s"}
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode == 0 and lines:
        return json.loads(lines[-1])
    tail = (done.stderr.strip().splitlines() or [""])[-1][:200]
    if done.returncode < 0 or "alloc" in tail.lower() or "MemoryError" in tail:
        # killed (the kernel's OOM killer sends SIGKILL) or an allocation that the cap refused outside the try
        return {"status": "out of memory", "error": f"exit code {done.returncode}: {tail}"}
    return {"status": "failed", "error": f"exit code {done.returncode}: {tail}"}


def run_train_memory_bench(settings: TrainMemorySettings, console: Any | None = None) -> dict[str, Any]:
    """
    Measure every (trial length, variant), print the table and write the JSON.

    :param settings: What to measure.
    :param console: A rich console (default: a new one).
    :return: ``meta`` (settings, machine), ``baseline`` (the idle process per trial length) and ``rows``: per measurement
        ``variant``, ``steps``, ``status``, ``train_peak_mb`` (peak RSS over the idle process's), ``peak_rss_mb``,
        ``seconds``, ``attended_tokens``, and against ``memo`` at the same length ``peak_vs_memo`` and
        ``attended_vs_memo``.
    """
    from rich.console import Console

    console = console or Console()
    started = time.perf_counter()
    base = {k: v for k, v in settings.config.items() if k != "variant"}
    baseline: dict[int, dict[str, Any]] = {}
    rows = []
    for steps in settings.steps:
        baseline[steps] = measure_one({**base, "variant": "memo"}, steps, settings, idle=True)
        if baseline[steps]["status"] != "ok":
            raise RuntimeError(f"the idle process for {steps} steps failed: {baseline[steps].get('error')}")
        console.print(f"idle process @ {steps}: {baseline[steps]['peak_rss_mb']:.0f} MB peak RSS (imports, model, input)")
        for variant in settings.variants:
            config = MemoConfig(**{**base, "variant": variant})
            row: dict[str, Any] = {"variant": variant, "steps": steps, "attended_tokens": attended_tokens(config, steps)}
            row.update(measure_one(vars(config), steps, settings))
            if row["status"] == "ok":
                row["train_peak_mb"] = max(row["peak_rss_mb"] - baseline[steps]["peak_rss_mb"], 0.0)
            rows.append(row)
            console.print(_line(row))
    for row in rows:
        memo = next((r for r in rows if r["variant"] == "memo" and r["steps"] == row["steps"]), None)
        if memo is not None:
            row["attended_vs_memo"] = row["attended_tokens"] / memo["attended_tokens"]
            if "train_peak_mb" in row and memo.get("train_peak_mb"):
                row["peak_vs_memo"] = row["train_peak_mb"] / memo["train_peak_mb"]
    from sb3_memo.bench.inference import machine_facts  # the one description of the machine

    meta = {**asdict(settings), "json_path": str(settings.json_path), "machine": machine_facts()["description"]}
    meta["duration_s"] = time.perf_counter() - started
    results = {"meta": meta, "baseline": {str(k): v for k, v in baseline.items()}, "rows": rows}
    console.print(results_table(results))
    settings.json_path.parent.mkdir(parents=True, exist_ok=True)
    settings.json_path.write_text(json.dumps(results, indent=1) + "\n")
    console.print(f"wrote {settings.json_path} ({meta['duration_s']:.0f} s)")
    return results


def _line(row: dict[str, Any]) -> str:
    if row["status"] != "ok":
        return f"{row['variant']} @ {row['steps']}: {row['status']} ({row.get('error', '')})"
    return f"{row['variant']} @ {row['steps']}: {row['train_peak_mb']:.0f} MB in {row['seconds']:.1f} s"


def results_table(results: dict[str, Any]) -> Any:
    """The rich table of :func:`run_train_memory_bench`'s results, one row per measurement."""
    from rich.table import Table

    meta = results["meta"]
    title = (
        f"training row peak memory (RSS over an idle process), {meta['rows']} trial(s) per batch, {meta['threads']} thread(s)"
    )
    table = Table(title=title, title_justify="left")
    for column in ("steps", "variant", "peak MB", "fwd+bwd s", "tokens attended / step", "peak / memo's", "tokens / memo's"):
        table.add_column(column, justify="left" if column == "variant" else "right")
    for row in results["rows"]:
        ok = row["status"] == "ok"
        table.add_row(
            f"{row['steps']:,}",
            row["variant"],
            f"{row['train_peak_mb']:.0f}" if ok else row["status"],
            f"{row['seconds']:.1f}" if ok else "—",
            f"{row['attended_tokens']:.0f}",
            f"{row['peak_vs_memo']:.1f}x" if "peak_vs_memo" in row else "—",
            f"{row['attended_vs_memo']:.1f}x" if "attended_vs_memo" in row else "—",
        )
    return table


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """
    Register the options of ``sb3-memo bench train-memory``.

    :param parser: The sub-command's parser.
    """
    defaults = TrainMemorySettings()
    parser.add_argument("--steps", type=int, nargs="+", default=list(DEFAULT_STEPS), help="trial lengths of the row")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=defaults.variants, help="default: memo fct")
    for name in ("d_model", "n_layers", "n_heads", "d_ff", "l_seg", "l_sum"):
        flag = "--" + name.replace("_", "-")
        parser.add_argument(
            flag, type=int, default=defaults.config[name], help=f"memory config (default {defaults.config[name]})"
        )
    parser.add_argument("--rows", type=int, default=defaults.rows, help="trials in the training batch (default 1)")
    parser.add_argument("--threads", type=int, default=defaults.threads, help="torch threads per measurement (default 1)")
    parser.add_argument(
        "--max-gb",
        type=float,
        default=DEFAULT_MAX_GB,
        help=f"address-space cap per measurement, GiB (default {DEFAULT_MAX_GB:g})",
    )
    parser.add_argument("--timeout", type=float, default=defaults.timeout_s, help="seconds per measurement (default 600)")
    parser.add_argument("--json", type=Path, default=defaults.json_path)
    parser.set_defaults(handler=main)


def main(args: argparse.Namespace) -> int:
    """
    Run the train-memory bench from parsed arguments.

    :param args: Parsed command-line arguments.
    :return: Exit status: 0, or 2 for a bad memory config.
    """
    config = {name: getattr(args, name) for name in ("d_model", "n_layers", "n_heads", "d_ff", "l_seg", "l_sum")}
    try:
        MemoConfig(**config)
    except ValueError as error:
        print(f"sb3-memo bench train-memory: error: {error}", file=sys.stderr)
        return 2
    settings = TrainMemorySettings(
        steps=list(args.steps),
        variants=list(args.variants),
        config=config,
        rows=args.rows,
        threads=args.threads,
        max_gb=args.max_gb if args.max_gb > 0 else None,
        timeout_s=args.timeout,
        json_path=args.json,
    )
    run_train_memory_bench(settings)
    return 0


__all__ = ["TrainMemorySettings", "add_arguments", "attended_tokens", "main", "measure_one", "run_train_memory_bench"]

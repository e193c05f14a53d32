"""
The ``sb3-memo compare`` command: its options (:func:`add_arguments`) and its run from plan to report (:func:`main`).
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_memo.compare.plan import (
    DEFAULT_THRESHOLDS,
    QUICK_FRACTION,
    SMOKE_STEPS,
    CompareError,
    RunSpec,
    describe_default,
    plan_runs,
    write_default_configs,
)
from sb3_memo.compare.pool import run_all
from sb3_memo.compare.report import (
    CHECKPOINTS,
    machine_info,
    report_end,
    streaming_table,
    summarize,
    summary_table,
    write_outputs,
)
from sb3_memo.compare.resume import attach_checkpoints, earlier_duration, finished_runs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """
    The options of ``sb3-memo compare``.

    :param parser: The subcommand's parser.
    """
    from rl_zoo3.utils import StoreDict

    from sb3_memo.zoo import StoreParams

    parser.add_argument("--env", required=True, help="env id, e.g. sb3_memo/TMaze200-v0 or CartPoleNoVel-v1")
    parser.add_argument(
        "--algos", nargs="+", default=["memo_ppo", "ppo_lstm"], help="zoo algo names (default: memo_ppo ppo_lstm)"
    )
    parser.add_argument("--seeds", type=int, default=3, help="seeds per algo: first .. first+N-1 (default 3)")
    parser.add_argument(
        "--first-seed", type=int, default=0, help="the first seed, e.g. 3 with --seeds 3 for seeds 3, 4, 5 (default 0)"
    )
    parser.add_argument("--timesteps", type=int, default=None, help="env-steps per run (default: the config's n_timesteps)")
    parser.add_argument(
        "--quick", action="store_true", help=f"a short run: {QUICK_FRACTION:.0%}% of the config budget, 4 evaluations"
    )
    parser.add_argument("--smoke", action="store_true", help=f"try a setup: {SMOKE_STEPS} env-steps per run, 2 evaluations")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="with --out of an earlier compare: keep its finished runs (same env, budget and --params), continue the "
        "unfinished ones from their checkpoints and run the rest",
    )
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel, one process each (default 2)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads per run (default: cores / jobs)")
    parser.add_argument("--n-evals", type=int, default=None, help="evaluations per run, evenly spaced (default 8; --quick 4)")
    parser.add_argument("--eval-episodes", type=int, default=20, help="episodes (trials) per evaluation (default 20)")
    parser.add_argument("--eval-trial-steps", type=int, default=None, help="trial length of the eval envs (trial envs only)")
    parser.add_argument(
        "--stream-window", type=int, nargs="+", default=[], help="also evaluate the final models with these KV windows"
    )
    parser.add_argument("--threshold", type=float, default=None, help="eval return counted as solved (default: per env)")
    parser.add_argument(
        "--conf-dir", default=None, help="folder of <algo>.yml zoo configs (default: the bundled zoo_configs/)"
    )
    parser.add_argument(
        "--params", type=str, nargs="+", action=StoreParams, help="override hyperparameters of every algo (k:v)"
    )
    parser.add_argument(
        "--env-kwargs",
        type=str,
        nargs="+",
        action=StoreDict,
        help="keyword arguments of gym.make for every run and its eval envs (k:v), as rl_zoo3.train takes them",
    )
    parser.add_argument("--out", default=None, help="output folder (default: runs/compare/<env>-<time>)")
    parser.set_defaults(handler=main)


def _announce_defaults(console: Any, specs: list[RunSpec], algos: Sequence[str], env_id: str) -> list[str]:
    # One line per algo on the matched default pair; a note when other algos keep unmatched entries of their own.
    defaulted = [algo for algo in algos if any(s.algo == algo and s.matched_default for s in specs)]
    for algo in defaulted:
        console.print(describe_default(algo, next(s.config for s in specs if s.algo == algo), env_id))
    others = [algo for algo in algos if algo not in defaulted]
    if defaulted and others:
        console.print(
            f"[yellow]note[/yellow]: {', '.join(others)} use their own entries, not matched to the default pair of "
            f"{', '.join(defaulted)}"
        )
    return defaulted


def set_output_folder(args: argparse.Namespace, command: str, what: str) -> bool:
    """
    Default ``args.out`` to ``runs/<command>/<env>-<time>``; ``--resume`` needs it given.

    :param args: Parsed options of ``sb3-memo compare`` or ``sb3-memo ablate`` (``out``, ``env``, ``resume``).
    :param command: The subcommand, for the folder and the error.
    :param what: What the folder holds, for the error ("comparison").
    :return: ``False`` (after printing the error) when ``--resume`` has no ``--out``.
    """
    from huggingface_sb3 import EnvironmentName

    if getattr(args, "resume", False) and args.out is None:
        print(f"sb3-memo {command}: error: --resume needs --out, the folder of the {what} to resume", file=sys.stderr)
        return False
    if args.out is None:
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        args.out = str(Path("runs") / command / f"{EnvironmentName(args.env)}-{stamp}")
    return True


def main(args: argparse.Namespace) -> int:
    """
    Run ``sb3-memo compare``.

    :param args: Parsed options.
    :return: Exit status: 0, 1 if a run failed, 2 for bad input, 130 if interrupted.
    """
    from rich.console import Console

    console = Console() if sys.stdout.isatty() else Console(width=160)
    if args.n_evals is None:
        args.n_evals = 2 if getattr(args, "smoke", False) else 4 if args.quick else 8
    if not set_output_folder(args, "compare", "comparison"):
        return 2
    try:
        specs = plan_runs(args)
    except CompareError as error:
        print(f"sb3-memo compare: error: {error}", file=sys.stderr)
        return 2

    out = Path(args.out)
    defaulted = _announce_defaults(console, specs, args.algos, args.env)
    write_default_configs(out, specs)
    jobs = min(args.jobs, len(specs))
    threshold = args.threshold if args.threshold is not None else DEFAULT_THRESHOLDS.get(args.env)
    meta = {
        "command": getattr(args, "command_line", ""),
        "env": args.env,
        "algos": list(args.algos),
        "seeds": args.seeds,
        "first_seed": args.first_seed,
        "timesteps": specs[0].timesteps,
        "params": {k: repr(v) for k, v in (args.params or {}).items()},
        "env_kwargs": {k: repr(v) for k, v in (args.env_kwargs or {}).items()},
        "quick": args.quick,
        "n_evals": args.n_evals,
        "eval_episodes": args.eval_episodes,
        "eval_trial_steps": args.eval_trial_steps,
        "stream_windows": list(args.stream_window),
        "threshold": threshold,
        "checkpoints": list(CHECKPOINTS),
        "configs": {spec.algo: spec.config for spec in specs},
        "entries": {spec.algo: spec.entry for spec in specs},
        "matched_default": defaulted,
        "machine": machine_info(jobs, specs[0].threads),
        "started": dt.datetime.now().isoformat(timespec="seconds"),
    }
    console.print(
        f"[bold]compare[/bold] {args.env}: {', '.join(args.algos)} x {args.seeds} seed(s), {specs[0].timesteps:,} env-steps "
        f"each, {jobs} at a time ({specs[0].threads} torch thread(s) each) -> {out}"
    )
    started = time.perf_counter()
    before = earlier_duration(out, meta) if getattr(args, "resume", False) else 0.0

    def save(runs: list[dict[str, Any]]) -> None:
        meta["duration_s"] = before + time.perf_counter() - started
        write_outputs(out, meta, runs, summarize(runs, args.algos, specs[0].timesteps, threshold))

    kept = finished_runs(out, meta) if getattr(args, "resume", False) else []
    if kept:
        console.print(f"resuming: {len(kept)} finished run(s) kept from {out / 'results.json'}")
    todo = [spec for spec in specs if (spec.algo, spec.seed) not in {(r["algo"], r["seed"]) for r in kept}]
    if getattr(args, "resume", False):
        attach_checkpoints(todo, console)
    order = {(spec.algo, spec.seed): k for k, spec in enumerate(specs)}

    def merged(new_runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return sorted([*kept, *new_runs], key=lambda r: order[(r["algo"], r["seed"])])

    runs, interrupted = run_all(todo, jobs, lambda new_runs: save(merged(new_runs)), console) if todo else ([], False)
    runs = merged(runs)
    meta["interrupted"] = interrupted
    save(runs)
    summary = summarize(runs, args.algos, specs[0].timesteps, threshold)
    console.print(summary_table(summary, args.env, args.seeds, specs[0].timesteps))
    table = streaming_table(summary)
    if table is not None:
        console.print(table)
    return report_end(console, runs, interrupted, time.perf_counter() - started, f"results in {out}")

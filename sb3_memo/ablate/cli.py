"""
The ``sb3-memo ablate`` command: its options (:func:`add_arguments`) and its phases (:func:`main`).

Every (variant, seed) trains with :mod:`sb3_memo.compare`'s machinery: the same zoo pipeline, periodic evaluations,
checkpoints, ``--resume`` and live view. The ``ac_tbtt`` variant is the paper's split of one budget: an FCT trained
for the first half (``fct_pretrain``), then AC-TBTT from that model for the second half (MemoPPO's ``init_from``),
so it trains after the ``fct_pretrain`` runs. Then the final models are evaluated again where a claim is about
inference (:mod:`sb3_memo.ablate.evaluate`), and the peak training memory of Memo and FCT rows is measured
(:mod:`sb3_memo.bench.train_memory`).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import time
from pathlib import Path
from typing import Any

from sb3_memo.ablate.claims import CLAIMS, VARIANTS
from sb3_memo.ablate.evaluate import TRIAL_MULTIPLES, eval_specs, evaluate_final, kept_evaluations
from sb3_memo.ablate.plan import DEFAULT_ENV, AblateError, AblationPlan, memory_config, plan_ablation, run_specs, write_configs
from sb3_memo.ablate.report import claim_metrics, claims_table, write_outputs
from sb3_memo.compare.cli import set_output_folder
from sb3_memo.compare import (
    DEFAULT_THRESHOLDS,
    QUICK_FRACTION,
    SMOKE_STEPS,
    RunSpec,
    attach_checkpoints,
    earlier_duration,
    failed_record,
    finished_in,
    machine_info,
    report_end,
    run_all,
)

MEMORY_STEPS = (1024, 4096, 16384)  # train_memory row: trial lengths of the measured training rows
SMOKE_MEMORY_STEPS = (256, 1024)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """
    The options of ``sb3-memo ablate``.

    :param parser: The subcommand's parser.
    """
    from sb3_memo.zoo import StoreParams

    parser.add_argument("--env", default=DEFAULT_ENV, help=f"env id (default {DEFAULT_ENV})")
    parser.add_argument(
        "--claims", nargs="+", default=list(CLAIMS), metavar="CLAIM", help=f"rows to run (default all: {' '.join(CLAIMS)})"
    )
    parser.add_argument("--seeds", type=int, default=3, help="seeds per variant: 0 .. N-1 (default 3)")
    parser.add_argument("--timesteps", type=int, default=None, help="env-steps per run (default: the entry's n_timesteps)")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_FRACTION:.0%}% of the entry's budget, 4 evaluations")
    parser.add_argument("--smoke", action="store_true", help=f"try a setup: {SMOKE_STEPS} env-steps per run")
    parser.add_argument(
        "--resume", action="store_true", help="with --out of an earlier ablation: keep its finished runs, continue the rest"
    )
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel, one process each (default 2)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads per run (default: cores / jobs)")
    parser.add_argument("--n-evals", type=int, default=None, help="evaluations per run (default 8; --quick 4; --smoke 2)")
    parser.add_argument("--eval-episodes", type=int, default=20, help="episodes (trials) per evaluation (default 20)")
    parser.add_argument("--threshold", type=float, default=None, help="eval return counted as solved (default: per env)")
    parser.add_argument(
        "--stream-window",
        type=int,
        nargs="+",
        default=None,
        help="streaming row: KV budget(s) T, each evaluated (default 4 l_seg of the entry)",
    )
    parser.add_argument(
        "--trial-multiples",
        type=int,
        nargs="+",
        default=list(TRIAL_MULTIPLES),
        help="streaming row: eval trial lengths in training trial lengths, trial envs (default 1 2 4 8)",
    )
    parser.add_argument(
        "--memory-steps", type=int, nargs="+", default=None, help="train_memory row: trial lengths (default 1024 4096 16384)"
    )
    parser.add_argument("--conf-dir", default=None, help="folder of memo_ppo.yml (default: the bundled zoo_configs/)")
    parser.add_argument(
        "--params", type=str, nargs="+", action=StoreParams, help="override hyperparameters of every run (k:v)"
    )
    parser.add_argument("--out", default=None, help="output folder (default: runs/ablate/<env>-<time>)")
    parser.set_defaults(handler=main)


def _read_earlier(out: Path) -> dict[str, Any]:
    try:
        return json.loads((out / "results.json").read_text())
    except (OSError, ValueError):
        return {}


def _kept_runs(earlier: dict[str, Any], meta: dict[str, Any], specs: list[RunSpec]) -> list[dict]:
    # compare's rule (same env, budget, evaluation settings, --params; status done), and the same config entry.
    # Read from the results of the start: the first phase rewrites results.json before the second decides.
    entries = {(s.label, s.seed): s.entry for s in specs}
    return [r for r in finished_in(earlier, meta) if entries.get((r["algo"], r["seed"]), {}) == r.get("entry")]


def _train(
    specs: list[RunSpec],
    kept: list[dict[str, Any]],
    jobs: int,
    resume: bool,
    console: Any,
    on_result: Any,
) -> tuple[list[dict[str, Any]], bool]:
    # One phase of training runs through compare's run_all; each record keeps the entry it was trained with.
    write_configs(specs)
    if kept:
        console.print(f"resuming: {len(kept)} finished run(s) kept")
    done = {(r["algo"], r["seed"]) for r in kept}
    todo = [s for s in specs if (s.label, s.seed) not in done]
    failed = [s for s in todo if s.entry.get("init_from") == ""]
    todo = [s for s in todo if s not in failed]
    if resume:
        attach_checkpoints(todo, console)
    by_key = {(s.label, s.seed): s for s in specs}
    order = {key: k for k, key in enumerate(by_key)}
    missing = [
        failed_record(s, f"needs the trained {VARIANTS[s.label].init_from} model of seed {s.seed}, which failed")
        for s in failed
    ]

    def merged(new: list[dict[str, Any]]) -> list[dict[str, Any]]:
        records = [*kept, *missing, *new]
        for r in records:
            r.setdefault("entry", by_key[(r["algo"], r["seed"])].entry)
        return sorted(records, key=lambda r: order[(r["algo"], r["seed"])])

    new, interrupted = run_all(todo, jobs, lambda rs: on_result(merged(rs)), console) if todo else ([], False)
    return merged(new), interrupted


def _model_path(run: dict[str, Any], env_id: str) -> str:
    from huggingface_sb3 import EnvironmentName

    return str(Path(run["run_dir"]) / f"{EnvironmentName(env_id)}.zip")


def _memory_settings(plan: AblationPlan, out: Path, args: argparse.Namespace) -> Any:
    from sb3_memo.bench.train_memory import TrainMemorySettings

    config = vars(memory_config(plan.base.entry)).copy()
    for name in ("variant", "stream_window", "tbptt_segments", "seg_jitter"):
        config.pop(name)
    steps = args.memory_steps or list(SMOKE_MEMORY_STEPS if args.smoke else MEMORY_STEPS)
    return TrainMemorySettings(steps=list(steps), variants=["memo", "fct"], config=config, json_path=out / "train_memory.json")


def _run_training(
    plan: AblationPlan,
    out: Path,
    earlier: dict[str, Any],
    meta: dict[str, Any],
    args: argparse.Namespace,
    console: Any,
    save: Any,
) -> bool:
    # The variants that start from scratch, then those that start from one of them (ac_tbtt from fct_pretrain).
    first = run_specs(plan, out)
    kept = _kept_runs(earlier, meta, first)
    runs, interrupted = _train(first, kept, args.jobs, args.resume, console, lambda rs: save(runs=rs))
    if not interrupted:
        init_paths = {(r["algo"], r["seed"]): _model_path(r, args.env) for r in runs if r["status"] == "done"}
        second = run_specs(plan, out, init_paths)
        if second:
            kept = _kept_runs(earlier, meta, second)
            more, interrupted = _train(second, kept, args.jobs, args.resume, console, lambda rs: save(runs=[*runs, *rs]))
            runs = [*runs, *more]
    save(runs=runs)
    return interrupted


def _run_posthoc(
    plan: AblationPlan,
    runs: list[dict[str, Any]],
    out: Path,
    earlier: dict[str, Any],
    meta: dict[str, Any],
    args: argparse.Namespace,
    console: Any,
    save: Any,
) -> bool:
    # The extra evaluations of the final models, one process per model, through compare's run_all.
    evals = eval_specs(plan, out, runs, args)
    kept = kept_evaluations(earlier, meta, evals)
    if kept:
        console.print(f"resuming: {len(kept)} finished evaluation(s) kept")
    done = {(r["algo"], r["seed"], r["kind"]) for r in kept}
    todo = [s for s in evals if (s.algo, s.seed, s.kind) not in done]
    if not todo:
        save(posthoc=kept)
        return False
    new, interrupted = run_all(todo, args.jobs, lambda rs: save(posthoc=[*kept, *rs]), console, work=evaluate_final)
    for record, spec in zip(new, todo, strict=True):  # interrupted records carry no kind
        record.setdefault("kind", spec.kind)
    save(posthoc=[*kept, *new])
    return interrupted


def _run_train_memory(
    plan: AblationPlan, out: Path, args: argparse.Namespace, console: Any, save: Any, earlier: dict[str, Any] | None
) -> None:
    from sb3_memo.bench.train_memory import run_train_memory_bench

    settings = _memory_settings(plan, out, args)
    keys = ("steps", "variants", "config", "rows", "threads")
    if earlier and all(earlier.get("meta", {}).get(k) == getattr(settings, k) for k in keys):
        console.print("resuming: the train_memory measurement is kept")
        return
    try:
        save(train_memory=run_train_memory_bench(settings, console))
    except RuntimeError as error:
        console.print(f"[red]train_memory failed[/red]: {error}")


def main(args: argparse.Namespace) -> int:
    """
    Run ``sb3-memo ablate``.

    :param args: Parsed options.
    :return: Exit status: 0, 1 if a run failed, 2 for bad input, 130 if interrupted.
    """
    from rich.console import Console

    console = Console() if sys.stdout.isatty() else Console(width=160)
    if not set_output_folder(args, "ablate", "ablation"):
        return 2
    try:
        plan = plan_ablation(args)
    except AblateError as error:
        print(f"sb3-memo ablate: error: {error}", file=sys.stderr)
        return 2
    out = Path(args.out)
    for name, reason in plan.skipped.items():
        console.print(f"[yellow]skipped[/yellow] {name}: {reason}")
    for note in plan.notes:
        console.print(f"[yellow]note[/yellow]: {note}")
    threshold = args.threshold if args.threshold is not None else DEFAULT_THRESHOLDS.get(args.env)
    meta: dict[str, Any] = {
        "command": getattr(args, "command_line", ""),
        "env": args.env,
        "claims": plan.claims,
        "claim_text": {name: CLAIMS[name].claim for name in plan.claims},
        "variants": plan.variants,
        "algos": plan.variants,  # compare's name for them (finished_runs, summarize)
        "aliases": plan.aliases,
        "skipped": plan.skipped,
        "notes": plan.notes,
        "seeds": args.seeds,
        "timesteps": plan.base.timesteps,
        "params": {k: repr(v) for k, v in (args.params or {}).items()},
        "n_evals": args.n_evals,
        "eval_episodes": args.eval_episodes,
        "eval_trial_steps": None,
        "stream_windows": [],
        "stream_window": args.stream_window,
        "trial_multiples": list(args.trial_multiples),
        "threshold": threshold,
        "base_entry": plan.base.entry,
        "init_from_supported": plan.init_from_supported,
        "machine": machine_info(args.jobs, plan.base.threads),
        "started": dt.datetime.now().isoformat(timespec="seconds"),
    }
    earlier = _read_earlier(out) if args.resume else {}
    jobs = max(1, args.jobs)
    console.print(
        f"[bold]ablate[/bold] {args.env}: claims {', '.join(plan.claims)}; variants {', '.join(plan.variants) or 'none'} "
        f"x {args.seeds} seed(s), {plan.base.timesteps:,} env-steps each, {jobs} at a time -> {out}"
    )
    started = time.perf_counter()
    before = earlier_duration(out, meta) if args.resume else 0.0
    state: dict[str, Any] = {"runs": [], "posthoc": [], "train_memory": earlier.get("train_memory")}

    def save(**changes: Any) -> None:
        state.update(changes)
        meta["duration_s"] = before + time.perf_counter() - started
        state["metrics"] = claim_metrics(plan, state["runs"], state["posthoc"], state["train_memory"], threshold)
        write_outputs(out, meta, state["runs"], state["posthoc"], state["train_memory"], state["metrics"])

    interrupted = _run_training(plan, out, earlier, meta, args, console, save)
    if not interrupted:
        interrupted = _run_posthoc(plan, state["runs"], out, earlier, meta, args, console, save)
    if not interrupted and "train_memory" in plan.claims:
        _run_train_memory(plan, out, args, console, save, state["train_memory"])
    meta["interrupted"] = interrupted
    save()
    console.print(claims_table(state["metrics"], args.env))
    records = [*state["runs"], *state["posthoc"]]
    return report_end(console, records, interrupted, time.perf_counter() - started, f"results in {out} (claims.md)")

"""
``sb3-memo compare``: train algorithms from the zoo configs on one env, over seeds, and compare them.

Top to bottom, one module each:

1. **Plan** (:mod:`sb3_memo.compare.plan`): check the input in this process: the env id, the algorithms, the
   seeds and every algorithm's config entry for the env (``zoo_configs/<algo>.yml``), and list the runs.
2. **Run** (:mod:`sb3_memo.compare.run`): every (algorithm, seed) in its own spawned process, through rl-zoo3's
   pipeline, evaluated periodically on separate eval envs (:func:`~sb3_memo.common.callbacks.evaluate_episodes`,
   the evaluator that ``sb3-memo ablate`` and :func:`~sb3_memo.common.callbacks.evaluate_in_context` share), with a
   checkpoint after every evaluation that ``--resume`` continues from (:mod:`sb3_memo.compare.resume`).
3. **Watch** (:mod:`sb3_memo.compare.pool`): up to ``--jobs`` runs at a time under a rich live view with one
   progress bar per run and a status table.
4. **Report** (:mod:`sb3_memo.compare.report`, :mod:`sb3_memo.compare.plots`): a final table (mean ± std over
   seeds, IQM, per-seed values), ``results.json``, ``results.csv``, PNG figures and the ``evaluations/`` folder that
   rl-zoo3's plotting scripts read. Results are written after every finished run, so an interrupted comparison keeps
   what finished.

:mod:`sb3_memo.compare.cli` ties them together as the command. The names below are importable from
``sb3_memo.compare`` itself.
"""

from sb3_memo.common.callbacks import evaluate_episodes as evaluate
from sb3_memo.common.callbacks import common_episodes, icl_curve, in_context_gain
from sb3_memo.compare.cli import add_arguments, main
from sb3_memo.compare.plan import (
    DEFAULT_THRESHOLDS,
    EVAL_SEED,
    MATCHED_DEFAULT,
    MATCHED_DEFAULT_ALGOS,
    QUICK_FRACTION,
    SMOKE_STEPS,
    CompareError,
    EnvFacts,
    RunSpec,
    config_entry,
    config_path,
    describe_default,
    env_facts,
    matched_default_entry,
    plan_runs,
    write_default_configs,
)
from sb3_memo.compare.pool import failed_record, run_all, run_label
from sb3_memo.compare.report import (
    CHECKPOINTS,
    CSV_COLUMNS,
    done_runs,
    machine_info,
    report_end,
    streaming_table,
    summarize,
    summary_table,
    write_evaluations_layout,
    write_outputs,
)
from sb3_memo.compare.resume import (
    CHECKPOINT_DIR,
    RESUME_KEYS,
    attach_checkpoints,
    earlier_duration,
    find_checkpoint,
    finished_in,
    finished_runs,
    read_checkpoint,
    remove_checkpoint,
    run_fingerprint,
    save_checkpoint,
)
from sb3_memo.compare.run import (
    KILL_AFTER_EVALS_ENV,
    acting_config,
    build_runs,
    make_eval_callback,
    report_to_parent,
    stream_window,
    train_and_evaluate,
    worker_main,
)

__all__ = [
    "CHECKPOINTS",
    "CHECKPOINT_DIR",
    "CSV_COLUMNS",
    "DEFAULT_THRESHOLDS",
    "EVAL_SEED",
    "KILL_AFTER_EVALS_ENV",
    "MATCHED_DEFAULT",
    "MATCHED_DEFAULT_ALGOS",
    "QUICK_FRACTION",
    "RESUME_KEYS",
    "SMOKE_STEPS",
    "CompareError",
    "EnvFacts",
    "RunSpec",
    "acting_config",
    "add_arguments",
    "attach_checkpoints",
    "build_runs",
    "common_episodes",
    "config_entry",
    "config_path",
    "describe_default",
    "done_runs",
    "earlier_duration",
    "env_facts",
    "evaluate",
    "failed_record",
    "find_checkpoint",
    "finished_in",
    "finished_runs",
    "icl_curve",
    "in_context_gain",
    "machine_info",
    "main",
    "make_eval_callback",
    "matched_default_entry",
    "plan_runs",
    "read_checkpoint",
    "remove_checkpoint",
    "report_end",
    "report_to_parent",
    "run_all",
    "run_fingerprint",
    "run_label",
    "save_checkpoint",
    "stream_window",
    "streaming_table",
    "summarize",
    "summary_table",
    "train_and_evaluate",
    "worker_main",
    "write_default_configs",
    "write_evaluations_layout",
    "write_outputs",
]

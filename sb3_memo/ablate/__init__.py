"""
``sb3-memo ablate``: the paper's claims as rows of one table, each row a small controlled comparison on one env.

Top to bottom, one module each:

1. **Claims** (:mod:`sb3_memo.ablate.claims`): the claims (:data:`~sb3_memo.ablate.claims.CLAIMS`) name the
   variants they compare (:data:`~sb3_memo.ablate.claims.VARIANTS`).
2. **Plan** (:mod:`sb3_memo.ablate.plan`): each variant is the env's ``memo_ppo.yml`` entry with ``memory_kwargs``
   overrides, so every env is treated alike; equal entries are one run, rejected ones are skipped with the reason.
3. **Train** every (variant, seed) with :mod:`sb3_memo.compare`'s machinery (:mod:`sb3_memo.ablate.cli`): the same
   zoo pipeline, periodic evaluations, checkpoints, ``--resume`` and live view; ``ac_tbtt`` continues the trained
   ``fct_pretrain`` model for the second half of the budget.
4. **Evaluate the final models again** where a claim is about inference (:mod:`sb3_memo.ablate.evaluate`), with
   the evaluator that ``sb3-memo compare`` uses (:func:`~sb3_memo.common.callbacks.evaluate_episodes`).
5. **Measure** peak training memory of Memo and FCT rows (:mod:`sb3_memo.bench.train_memory`).
6. **Report** (:mod:`sb3_memo.ablate.report`, :mod:`sb3_memo.ablate.plots`): ``results.json``, ``results.csv``,
   ``claims.md`` and figures. Everything is rewritten after every finished run, so an interrupted ablation keeps
   what finished.

The names below are importable from ``sb3_memo.ablate`` itself.
"""

from sb3_memo.ablate.claims import CLAIMS, VARIANTS, Claim, Variant, on_budget_axis
from sb3_memo.ablate.cli import MEMORY_STEPS, SMOKE_MEMORY_STEPS, add_arguments, main
from sb3_memo.ablate.evaluate import (
    L_SEG_FACTORS,
    STREAM_WINDOW_SEGMENTS,
    TRIAL_MULTIPLES,
    EvalSpec,
    eval_specs,
    evaluate_final,
    kept_evaluations,
    posthoc_settings,
    segment_length,
)
from sb3_memo.ablate.plan import (
    DEFAULT_ENV,
    ZOO_ALGO,
    AblateError,
    AblationPlan,
    memory_config,
    override_entry,
    plan_ablation,
    run_specs,
    write_configs,
)
from sb3_memo.ablate.plots import plot_all
from sb3_memo.ablate.report import (
    CSV_COLUMNS,
    attended_per_step,
    claim_metrics,
    claims_markdown,
    claims_table,
    setting_label,
    write_outputs,
)

__all__ = [
    "CLAIMS",
    "CSV_COLUMNS",
    "DEFAULT_ENV",
    "L_SEG_FACTORS",
    "MEMORY_STEPS",
    "SMOKE_MEMORY_STEPS",
    "STREAM_WINDOW_SEGMENTS",
    "TRIAL_MULTIPLES",
    "VARIANTS",
    "ZOO_ALGO",
    "AblateError",
    "AblationPlan",
    "Claim",
    "EvalSpec",
    "Variant",
    "add_arguments",
    "attended_per_step",
    "claim_metrics",
    "claims_markdown",
    "claims_table",
    "eval_specs",
    "evaluate_final",
    "kept_evaluations",
    "main",
    "memory_config",
    "on_budget_axis",
    "override_entry",
    "plan_ablation",
    "plot_all",
    "posthoc_settings",
    "run_specs",
    "segment_length",
    "setting_label",
    "write_configs",
    "write_outputs",
]

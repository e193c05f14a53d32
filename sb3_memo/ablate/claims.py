"""
The variants that ``sb3-memo ablate`` trains (:data:`VARIANTS`) and the claims that compare them (:data:`CLAIMS`).

Each variant is the env's ``memo_ppo.yml`` entry with ``memory_kwargs`` overrides, so every env is treated alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Variant:
    """
    One trained configuration: the env's ``memo_ppo`` entry with some memory settings changed.

    :param memory: ``memory_kwargs`` overrides (fields of :class:`~sb3_memo.memory.MemoConfig`).
    :param about: What it is, for the table.
    :param init_from: The variant whose trained model (same seed) initialises this one (MemoPPO's ``init_from``).
    :param budget: The share of the ablation's env-steps this variant trains for.
    :param starts_at: The share of the budget already spent when it starts (its source's training): its
        evaluations are reported at that many env-steps more, so curves and steps to threshold count every step.
    """

    memory: dict[str, Any]
    about: str
    init_from: str | None = None
    budget: float = 1.0
    starts_at: float = 0.0


#: Every variant a claim can compare.
VARIANTS: dict[str, Variant] = {
    "memo": Variant({}, "the env's memo_ppo entry"),
    "fct": Variant({"variant": "fct"}, "full-context transformer"),
    "rmt": Variant({"variant": "rmt"}, "RMT: the latest summary only"),
    # The paper's AC baseline: half the budget as a full-context model, the other half with truncated gradients.
    "fct_pretrain": Variant({"variant": "fct"}, "full-context transformer, the first half of the budget", budget=0.5),
    "ac_tbtt": Variant(
        {"tbptt_segments": 2},
        "AC-TBTT: gradients through 2 segments, from fct_pretrain, the second half of the budget",
        "fct_pretrain",
        budget=0.5,
        starts_at=0.5,
    ),
    "direct_kv": Variant({"direct_kv": True}, "summary KV used directly, not re-encoded"),
    "jitter": Variant({"seg_jitter": 0.2}, "segment lengths drawn in [0.8, 1.2] l_seg"),
    "no_jitter": Variant({"seg_jitter": 0.0}, "fixed segment length"),
    **{f"l_sum{n}": Variant({"l_sum": n}, f"{n} summary tokens per segment") for n in (1, 2, 4, 8)},
}


@dataclass(frozen=True)
class Claim:
    """
    One row of the claims table.

    :param claim: The paper's claim.
    :param variants: The variants it trains and compares.
    :param posthoc: The extra evaluation of the final models: ``"stream"``, ``"l_seg"``, or ``"train_memory"``
        (a measurement, no training); ``None``: the training evaluations only.
    """

    claim: str
    variants: tuple[str, ...]
    posthoc: str | None = None


#: The claims, in table order.
CLAIMS: dict[str, Claim] = {
    "fct": Claim("Memo matches FCT in return while attending to fewer tokens", ("memo", "fct")),
    "rmt": Claim("accumulating memory beats RMT's overwrite", ("memo", "rmt")),
    "streaming": Claim(
        "Memo holds past the training context under streaming; streaming FCT degrades", ("memo", "fct"), "stream"
    ),
    "seg_jitter": Claim("segment-length randomisation helps generalise across l_seg", ("jitter", "no_jitter"), "l_seg"),
    "tbptt": Claim("full gradients beat AC-TBTT", ("memo", "fct_pretrain", "ac_tbtt")),
    "direct_kv": Claim("re-encoding summaries beats direct KV", ("memo", "direct_kv")),
    "l_sum": Claim("the number of summary tokens l_sum matters", ("l_sum1", "l_sum2", "l_sum4", "l_sum8")),
    "train_memory": Claim("Memo trains with less memory than FCT", (), "train_memory"),
}


def on_budget_axis(runs: list[dict[str, Any]], timesteps: int) -> list[dict[str, Any]]:
    """
    The runs with each evaluation at the env-steps of the whole budget: a variant that starts from another's
    model (``starts_at``) is shifted by the steps its source trained, so ``ac_tbtt`` lies on the second half.

    :param runs: Training records (as ``results.json`` stores them: each run's own env-steps).
    :param timesteps: The ablation's env-steps per full-budget run; the shift when the source run of the same
        seed is not among ``runs`` is its share of this.
    :return: Copies where shifted, the same records elsewhere.
    """
    trained = {(r["algo"], r["seed"]): r.get("env_steps") for r in runs if r.get("status") == "done"}
    shifted = []
    for run in runs:
        variant = VARIANTS.get(run["algo"])
        offset = 0
        if variant is not None and variant.starts_at:
            # whole rollouts: the source trains a little past its share of the budget
            source_steps = trained.get((variant.init_from, run["seed"]))
            offset = int(source_steps) if source_steps else round(variant.starts_at * timesteps)
        if offset and run.get("evaluations"):
            evaluations = [{**e, "env_steps": e["env_steps"] + offset} for e in run["evaluations"]]
            run = {**run, "evaluations": evaluations, "starts_at_env_steps": offset}
        shifted.append(run)
    return shifted

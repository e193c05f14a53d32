"""
``sb3-memo ablate``: the paper's claims as rows of one table, each row a small controlled comparison on one env.

Top to bottom:

1. **Plan** (:func:`plan_ablation`): the claims (:data:`CLAIMS`) name the variants they compare
   (:data:`VARIANTS`); each variant is the env's ``memo_ppo.yml`` entry with ``memory_kwargs`` overrides
   (:func:`override_entry`), so every env is treated alike. Variants whose entries come out equal are one run
   (on an entry with ``seg_jitter=0.2``, ``jitter`` *is* ``memo``), and variants that the memory config rejects
   (``l_sum=8`` with ``l_seg=8``) are skipped with their reason.
2. **Train** every (variant, seed) with :mod:`sb3_memo.compare`'s machinery: the same zoo pipeline, periodic
   evaluations, checkpoints, ``--resume`` and live view. The ``ac_tbtt`` variant is the paper's split of one
   budget: an FCT trained for the first half (``fct_pretrain``), then AC-TBTT from that model for the second half
   (MemoPPO's ``init_from``), so it trains after the ``fct_pretrain`` runs and its curve starts at half the budget.
3. **Evaluate the final models again** where a claim is about inference (:func:`evaluate_final`, one process per
   model): ``streaming`` at longer trials (trial envs) with a streaming KV window, ``seg_jitter`` at other segment
   lengths (the config's ``l_seg`` changed at evaluation only, :func:`segment_length`).
4. **Measure** peak training memory of Memo and FCT rows (``train_memory``, :mod:`sb3_memo.bench.train_memory`).
5. **Report** (:func:`claim_metrics`, :func:`write_outputs`): ``results.json``, ``results.csv`` (one row per
   metric, variant and seed), ``claims.md`` (per-seed values, IQM with a 95 % bootstrap interval, mean ± std) and
   figures. Everything is rewritten after every finished run, so an interrupted ablation keeps what finished.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import csv
import datetime as dt
import inspect
import json
import os
import sys
import time
import traceback
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_memo import compare
from sb3_memo.common.stats import seed_summary

DEFAULT_ENV = "sb3_memo/TMaze50-v0"
ZOO_ALGO = "memo_ppo"  # every variant is a MemoPPO run of this algo's config entry
#: The ``streaming`` row's eval trial lengths, in training trial lengths (trial envs).
TRIAL_MULTIPLES = (1, 2, 4, 8)
#: The ``seg_jitter`` row's eval segment lengths, in the trained ``l_seg``.
L_SEG_FACTORS = (0.5, 0.75, 1.0, 1.5, 2.0)
STREAM_WINDOW_SEGMENTS = 4  # default streaming budget T = 4 l_seg (the paper's 1024 at l_seg 256)
MEMORY_STEPS = (1024, 4096, 16384)  # train_memory row: trial lengths of the measured training rows
SMOKE_MEMORY_STEPS = (256, 1024)


class AblateError(ValueError):
    """Bad input for ``sb3-memo ablate``: reported as one line, without a traceback."""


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


# ------------------------------------------------------------------ 1. the plan
def _kwargs_node(node: ast.expr) -> dict[str, ast.expr] | None:
    # The keys of a dict(...) call or a {...} literal with string keys.
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
        return {kw.arg: kw.value for kw in node.keywords if kw.arg is not None}
    if isinstance(node, ast.Dict) and all(isinstance(k, ast.Constant) and isinstance(k.value, str) for k in node.keys):
        return {k.value: v for k, v in zip(node.keys, node.values, strict=True)}
    return None


def _dict_call(items: dict[str, ast.expr]) -> ast.Call:
    return ast.Call(ast.Name("dict", ast.Load()), [], [ast.keyword(k, v) for k, v in items.items()])


def override_entry(entry: dict[str, Any], memory: dict[str, Any]) -> dict[str, Any]:
    """
    A copy of a zoo config entry with ``policy_kwargs``' ``memory_kwargs`` overridden.

    ``policy_kwargs`` stays a string that rl-zoo3 evaluates (``nn.ReLU`` and the like are kept as written); it is
    rewritten as a ``dict(...)`` call.

    :param entry: The entry (as the YAML file holds it).
    :param memory: ``memory_kwargs`` fields to set.
    :return: The new entry.
    :raise AblateError: When ``policy_kwargs`` is not a ``dict(...)`` or ``{...}`` expression.
    """
    if not memory:
        return dict(entry)
    source = entry.get("policy_kwargs", "dict()")
    if not isinstance(source, str):
        source = repr(source)
    try:
        tree = ast.parse(" ".join(source.split()), mode="eval").body
    except SyntaxError as error:
        raise AblateError(f"cannot read policy_kwargs {source!r}: {error.msg}") from error
    items = _kwargs_node(tree)
    if items is None:
        raise AblateError(f"policy_kwargs must be a dict(...) or {{...}} expression, got {source!r}")
    inner = _kwargs_node(items["memory_kwargs"]) if "memory_kwargs" in items else {}
    if inner is None:
        raise AblateError(f"memory_kwargs in policy_kwargs must be a dict(...) or {{...}} expression, got {source!r}")
    inner = {**inner, **{k: ast.Constant(v) for k, v in memory.items()}}
    items = {**items, "memory_kwargs": _dict_call(inner)}
    return {**entry, "policy_kwargs": ast.unparse(_dict_call(items))}


def memory_config(entry: dict[str, Any]) -> Any:
    """
    The :class:`~sb3_memo.memory.MemoConfig` of a config entry's ``memory_kwargs`` (defaults where it has none).

    :param entry: A zoo config entry.
    :return: The validated config.
    :raise ValueError: When the memory config rejects the settings.
    """
    from sb3_memo.common.policies import make_memory_config

    source = entry.get("policy_kwargs")
    fields: dict[str, Any] = {}
    if isinstance(source, dict):
        fields = dict(source.get("memory_kwargs") or {})
    elif isinstance(source, str):
        items = _kwargs_node(ast.parse(" ".join(source.split()), mode="eval").body) or {}
        inner = _kwargs_node(items["memory_kwargs"]) if "memory_kwargs" in items else {}
        fields = {k: ast.literal_eval(v) for k, v in (inner or {}).items()}
    return make_memory_config(fields)


def _same_run(name: str, entry: dict[str, Any], other: str, other_entry: dict[str, Any]) -> bool:
    # One run can stand for two variants when they train the same entry, from scratch, for the same budget.
    a, b = VARIANTS[name], VARIANTS[other]
    if a.init_from is not None or b.init_from is not None or a.budget != b.budget:
        return False
    return _run_identity(entry) == _run_identity(other_entry)


def _run_identity(entry: dict[str, Any]) -> str:
    # What makes two entries the same run: the resolved memory config, not how memory_kwargs spell it.
    rest = dict(entry)
    source = rest.pop("policy_kwargs", None)
    items = _kwargs_node(ast.parse(" ".join(source.split()), mode="eval").body) if isinstance(source, str) else None
    if items is not None:
        items.pop("memory_kwargs", None)
        rest["policy_kwargs"] = ast.unparse(_dict_call(items))
    elif source is not None:
        rest["policy_kwargs"] = repr(source)
    return json.dumps({**rest, "memory": vars(memory_config(entry))}, sort_keys=True, default=str)


@dataclass
class AblationPlan:
    """
    What an ablation runs.

    :param claims: The claims (table rows), in order.
    :param variants: The trained variants (after merging equal ones), in order.
    :param aliases: Per claim variant name, the trained variant that stands for it.
    :param skipped: Variants left out, with the reason.
    :param base: The ``memo_ppo`` run of seed 0 that every variant derives from (entry, budget, threads).
    :param entries: Each trained variant's config entry (before ``init_from`` is set).
    :param seeds: Seeds per variant.
    """

    claims: list[str]
    variants: list[str]
    aliases: dict[str, str]
    skipped: dict[str, str]
    base: compare.RunSpec
    entries: dict[str, dict[str, Any]]
    seeds: int
    init_from_supported: bool = True
    notes: list[str] = field(default_factory=list)


def _compare_args(args: argparse.Namespace) -> argparse.Namespace:
    # The same run under sb3-memo compare's options: its checks and its budget rules apply unchanged.
    return argparse.Namespace(
        env=args.env,
        algos=[ZOO_ALGO],
        seeds=args.seeds,
        timesteps=args.timesteps,
        quick=args.quick,
        smoke=args.smoke,
        jobs=args.jobs,
        threads=args.threads,
        n_evals=args.n_evals,
        eval_episodes=args.eval_episodes,
        eval_trial_steps=None,
        stream_window=[],
        conf_dir=args.conf_dir,
        params=args.params,
        out=args.out,
        command_line=getattr(args, "command_line", ""),
    )


def _supports_init_from() -> bool:
    from sb3_memo.memo_ppo import MemoPPO

    return "init_from" in inspect.signature(MemoPPO.__init__).parameters


def plan_ablation(args: argparse.Namespace) -> AblationPlan:
    """
    Check the input and list the variants to train.

    :param args: Parsed ``sb3-memo ablate`` options.
    :return: The plan.
    :raise AblateError: On bad input (a one-line message).
    """
    if args.n_evals is None:
        args.n_evals = 2 if args.smoke else 4 if args.quick else 8
    unknown = [name for name in args.claims if name not in CLAIMS]
    if unknown:
        raise AblateError(f"unknown claim(s) {', '.join(map(repr, unknown))}: use some of {', '.join(CLAIMS)}")
    claims = list(dict.fromkeys(args.claims))
    if args.stream_window is not None and any(w < 1 for w in args.stream_window):
        raise AblateError(f"--stream-window must be >= 1, got {args.stream_window}")
    if any(m < 1 for m in args.trial_multiples) or any(n < 1 for n in args.memory_steps or []):
        raise AblateError(
            f"--trial-multiples and --memory-steps must be >= 1, got {args.trial_multiples}, {args.memory_steps}"
        )
    try:
        base = compare.plan_runs(_compare_args(args))[0]
    except compare.CompareError as error:
        raise AblateError(str(error)) from error
    wanted = list(dict.fromkeys(v for name in claims for v in CLAIMS[name].variants))
    for name in list(wanted):  # a variant's source trains first
        source = VARIANTS[name].init_from
        if source is not None and source not in wanted:
            wanted.insert(wanted.index(name), source)
    entries: dict[str, dict[str, Any]] = {}
    aliases: dict[str, str] = {}
    skipped: dict[str, str] = {}
    for name in wanted:
        entry = override_entry(base.entry, VARIANTS[name].memory)
        try:
            memory_config(entry)
        except ValueError as error:
            skipped[name] = str(error)
            continue
        same = next((other for other, e in entries.items() if _same_run(name, e, other, entry)), None)
        if same is not None:
            aliases[name] = same
        else:
            entries[name], aliases[name] = entry, name
    for name in list(entries):
        source = VARIANTS[name].init_from
        if source is not None and source not in entries:
            skipped[name] = f"it starts from the trained {source} model, and {source} is skipped: {skipped.get(source)}"
            del entries[name], aliases[name]
    plan = AblationPlan(claims, list(entries), aliases, skipped, base, entries, args.seeds)
    plan.init_from_supported = _supports_init_from()
    for name in entries:
        if VARIANTS[name].init_from is not None and not plan.init_from_supported:
            plan.notes.append(f"MemoPPO has no init_from argument: {name} trains from scratch")
    return plan


def run_specs(plan: AblationPlan, out: Path, init_paths: dict[tuple[str, int], str] | None = None) -> list[compare.RunSpec]:
    """
    The training runs of the plan's variants that start from scratch, or (with ``init_paths``) of those that start
    from another variant's model.

    :param plan: The plan.
    :param out: The ablation's folder; variant ``v`` runs in ``<out>/runs/<v>/``.
    :param init_paths: ``(variant, seed) -> model.zip`` of the trained models that initialise others; ``None``:
        list the runs that need none.
    :return: The runs, seed-major.
    """
    specs = []
    for seed in range(plan.seeds):
        for name in plan.variants:
            source = VARIANTS[name].init_from
            if (source is None) != (init_paths is None):
                continue
            entry = dict(plan.entries[name])
            if source is not None and plan.init_from_supported:
                path = (init_paths or {}).get((source, seed))
                entry["init_from"] = path or ""  # "" when the source run failed: reported, not trained
            config = out / "configs" / name / f"{ZOO_ALGO}.yml"
            share = VARIANTS[name].budget
            specs.append(
                compare.RunSpec(
                    **{
                        **vars(plan.base),
                        # the same evaluation interval as the full-budget variants
                        "timesteps": max(round(share * plan.base.timesteps), 1),
                        "n_evals": max(round(share * plan.base.n_evals), 1),
                        "seed": seed,
                        "config": str(config),
                        "entry": entry,
                        "out_dir": str(out / "runs" / name),
                        "matched_default": False,
                        "resume": None,
                        "name": name,
                    }
                )
            )
    return specs


def write_configs(specs: list[compare.RunSpec]) -> None:
    """Write each run's entry as the config file it reads (``<out>/configs/<variant>/memo_ppo.yml``)."""
    import yaml

    for spec in specs:
        path = Path(spec.config)
        text = f"# sb3-memo ablate: variant {spec.label} ({VARIANTS[spec.label].about}).\n"
        text += yaml.safe_dump({spec.env_id: spec.entry}, sort_keys=False)
        if not path.is_file() or path.read_text() != text:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)


# ------------------------------------------------------------------ 3. evaluating the final models again
@dataclass
class EvalSpec:
    """
    Extra evaluations of one trained model, in a worker process (see :func:`evaluate_final`).

    :param algo: The variant.
    :param seed: The seed.
    :param kind: ``"stream"`` or ``"l_seg"``.
    :param settings: One evaluation per entry: ``trial_steps`` (eval trial length, ``None``: the env's), ``window``
        (streaming KV budget, ``None``: full memory) and ``l_seg`` (``None``: the trained one).
    :param run_dir: The training run's folder (the zoo's save path).
    :param env_id: The env id.
    :param eval_episodes: Episodes (trials) per evaluation.
    :param threads: Torch threads.
    :param log: The log file.
    """

    algo: str
    seed: int
    kind: str
    settings: list[dict[str, Any]]
    run_dir: str
    env_id: str
    eval_episodes: int
    threads: int
    log: str
    timesteps: int = 1  # the live view's bar: one step, done when the process ends

    @property
    def key(self) -> str:
        return f"{self.algo}/seed{self.seed}/{self.kind}"


@contextlib.contextmanager
def segment_length(model: Any, l_seg: int | None) -> Iterator[None]:
    """
    Act with another segment length than the model was trained with, then restore.

    The weights do not depend on ``l_seg`` (only ``l_sum`` sizes a parameter), but the acting state's layout does
    (``l_seg`` observation slots before the summary scratch): the policy's and its cores' configs are replaced, so
    that the fresh state of each evaluation is built for the new length.

    :param model: A MemoPPO model.
    :param l_seg: The segment length (``None``: unchanged).
    :raise ValueError: When the memory config rejects it (``l_seg <= l_sum``).
    """
    if l_seg is None:
        yield
        return
    policy = model.policy
    cores = [core for core in (policy.memory, policy.critic_memory) if core is not None]
    saved = policy.memory_config, [core.config for core in cores]
    try:
        policy.memory_config = policy.memory_config.replace(l_seg=l_seg)
        for core in cores:
            core.config = core.config.replace(l_seg=l_seg)
        yield
    finally:
        policy.memory_config = saved[0]
        for core, config in zip(cores, saved[1], strict=True):
            core.config = config


def _eval_env(spec: EvalSpec, trial_steps: int | None) -> Any:
    # The zoo's test env: the training run's saved hyperparameters and VecNormalize statistics, frozen.
    from huggingface_sb3 import EnvironmentName
    from rl_zoo3.utils import create_test_env, get_saved_hyperparams
    from stable_baselines3.common.vec_env import DummyVecEnv

    params_path = str(Path(spec.run_dir) / str(EnvironmentName(spec.env_id)))
    hyperparams, stats_path = get_saved_hyperparams(params_path, norm_reward=False, test_mode=True)
    return create_test_env(
        spec.env_id,
        n_envs=min(spec.eval_episodes, 8),
        stats_path=stats_path,
        seed=compare.EVAL_SEED,
        should_render=False,
        hyperparams=hyperparams,
        env_kwargs={} if trial_steps is None else {"trial_steps": trial_steps},
        vec_env_cls=DummyVecEnv,
    )


def evaluate_final(spec: EvalSpec) -> dict[str, Any]:
    """
    Evaluate a trained model under each of ``spec.settings`` (in a worker process; errors do not escape).

    A setting the memory config rejects (a window ``<= l_seg``, an ``l_seg <= l_sum``, a window for ``rmt``) gets
    its ``error`` and the others go on.

    :param spec: The model and the settings.
    :return: The record: ``algo``, ``seed``, ``kind``, ``status``, ``run_dir`` and ``results`` (per setting, the
        setting with ``return_mean``, ``success``, ``spl`` and ``icl`` of :func:`sb3_memo.compare.evaluate`).
    """
    import rl_zoo3.import_envs  # noqa: F401
    import torch as th
    from huggingface_sb3 import EnvironmentName

    from sb3_memo.common.wrappers import TrialWrapper
    from sb3_memo.memo_ppo import MemoPPO
    from sb3_memo.zoo import register_zoo

    compare._report("start", spec.key, os.getpid())
    record: dict[str, Any] = {"algo": spec.algo, "seed": spec.seed, "kind": spec.kind, "status": "failed"}
    record.update(run_dir=spec.run_dir, settings=spec.settings, results=[], evaluations=[])
    Path(spec.log).parent.mkdir(parents=True, exist_ok=True)
    with open(spec.log, "w", buffering=1) as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        try:
            th.set_num_threads(spec.threads)
            register_zoo()
            model = MemoPPO.load(Path(spec.run_dir) / f"{EnvironmentName(spec.env_id)}.zip", device="cpu")
            for setting in spec.settings:
                entry = dict(setting)
                env = _eval_env(spec, setting.get("trial_steps"))
                try:
                    with segment_length(model, setting.get("l_seg")), contextlib.ExitStack() as stack:
                        if setting.get("window") is not None:
                            stack.enter_context(compare.stream_window(model, setting["window"]))
                        result = compare.evaluate(model, env, spec.eval_episodes, env.env_is_wrapped(TrialWrapper)[0])
                    entry.update({k: v for k, v in result.items() if k not in ("episode_returns", "episode_lengths")})
                except ValueError as error:
                    entry["error"] = str(error)
                finally:
                    env.close()
                record["results"].append(entry)
            record["status"] = "done"
        except Exception as error:
            traceback.print_exc()
            record["error"] = f"{type(error).__name__}: {str(error).strip()[:200]} (see {spec.log})"
    return record


def _trial_steps(env_id: str) -> int | None:
    # The training trial length of a trial env (None: not a trial env, or one whose trials count episodes).
    import gymnasium as gym

    from sb3_memo.common.wrappers import TrialWrapper

    env = gym.make(env_id)
    try:
        layer = env
        while isinstance(layer, gym.Wrapper):
            if isinstance(layer, TrialWrapper):
                return layer.trial_steps
            layer = layer.env
        return None
    finally:
        env.close()


def posthoc_settings(
    kind: str,
    config: Any,
    trial_steps: int | None,
    window: int | Sequence[int] | None,
    multiples: Sequence[int] = TRIAL_MULTIPLES,
) -> list[dict[str, Any]]:
    """
    The extra evaluations of a claim.

    ``stream``: at each multiple of the training trial length (``multiples``; the training length only
    when the env has no ``trial_steps``), with full memory and with each streaming budget of ``window``. ``l_seg``: at
    each factor of the trained segment length (:data:`L_SEG_FACTORS`) that the config accepts.

    :param kind: ``"stream"`` or ``"l_seg"``.
    :param config: The ``memo`` variant's memory config.
    :param trial_steps: The training trial length (``None``: not a trial env).
    :param window: The streaming budget ``T``, or several (``None``: ``4 l_seg``).
    :param multiples: The ``stream`` eval trial lengths, in training trial lengths.
    :return: The settings.
    """
    if kind == "stream":
        if window is None:
            windows = [STREAM_WINDOW_SEGMENTS * config.l_seg]
        else:
            windows = [window] if isinstance(window, int) else list(window)
        lengths = [None] if trial_steps is None else [m * trial_steps for m in multiples]
        return [{"trial_steps": n, "window": w, "l_seg": None} for n in lengths for w in (None, *windows)]
    lengths = sorted({max(round(f * config.l_seg), 1) for f in L_SEG_FACTORS})
    return [{"trial_steps": None, "l_seg": n} for n in lengths if n > config.l_sum]


# ------------------------------------------------------------------ 5. the claims table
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


def _stat(values: Sequence[float | None]) -> dict[str, Any] | None:
    return seed_summary(list(values))


def _metric(claim: str, variant: str, metric: str, values: dict[int, float | None], **extra: Any) -> dict[str, Any]:
    return {"claim": claim, "variant": variant, "metric": metric, "per_seed": values, **extra, "stat": _stat(values.values())}


def _done_runs(runs: list[dict[str, Any]], variant: str) -> list[dict[str, Any]]:
    return [r for r in runs if r["algo"] == variant and r["status"] == "done" and r["evaluations"]]


def on_budget_axis(runs: list[dict[str, Any]], timesteps: int) -> list[dict[str, Any]]:
    """
    The runs with each evaluation at the env-steps of the whole budget: a variant that starts from another's
    model (``starts_at``) is shifted by the steps its source trained, so ``ac_tbtt`` lies on the second half.

    :param runs: Training records (as ``results.json`` stores them: each run's own env-steps).
    :param timesteps: The ablation's env-steps per full-budget run.
    :return: Copies where shifted, the same records elsewhere.
    """
    shifted = []
    for run in runs:
        variant = VARIANTS.get(run["algo"])
        offset = round(variant.starts_at * timesteps) if variant is not None else 0
        if offset and run.get("evaluations"):
            evaluations = [{**e, "env_steps": e["env_steps"] + offset} for e in run["evaluations"]]
            run = {**run, "evaluations": evaluations, "starts_at_env_steps": offset}
        shifted.append(run)
    return shifted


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
    :param posthoc: :func:`evaluate_final` records.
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
    done = _done_runs(runs, trained)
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
        stat = row.get("stat")
        variant = row["variant"] + (f" (= {row['trained_as']})" if "trained_as" in row else "")
        if row["metric"] == "skipped" or stat is None:
            per_seed, iqm, mean = "—", "—", "—"
        else:
            per_seed = ", ".join(_fmt(v) for v in stat["values"])
            iqm = f"{_fmt(stat['iqm'])} [{_fmt(stat['iqm_ci'][0])}, {_fmt(stat['iqm_ci'][1])}]"
            mean = f"{_fmt(stat['mean'])} ± {_fmt(stat['std'])}"
        note = row.get("note") or (f"reached {row['reached']}" if "reached" in row else "")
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
    :param posthoc: :func:`evaluate_final` records.
    :param train_memory: The memory measurement, or ``None``.
    :param metrics: :func:`claim_metrics`'s rows.
    :return: The files written.
    """
    out.mkdir(parents=True, exist_ok=True)
    payload = {**meta, "claims": metrics, "runs": runs, "posthoc": posthoc, "train_memory": train_memory}
    payload["summary"] = compare.summarize(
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


# ------------------------------------------------------------------ figures
def _claim_runs(meta: dict[str, Any], claim: str, runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    # The runs of a claim's variants under the claim's names (a merged variant's runs appear under each name).
    aliases = meta["aliases"]
    runs = on_budget_axis(runs, meta["timesteps"])
    return [
        {**r, "algo": name} for name in CLAIMS[claim].variants if name in aliases for r in runs if r["algo"] == aliases[name]
    ]


def plot_learning_curves(out: Path, meta: dict[str, Any], runs: list[dict[str, Any]]) -> list[Path]:
    """``learning_<claim>.png`` per trained claim: eval return against env-steps of its variants (mean ± std)."""
    from sb3_memo import compare_plots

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


def _posthoc_mean(records: list[dict[str, Any]], variant: str, kind: str, **setting: Any) -> tuple[float, float] | None:
    values = [
        e["return_mean"]
        for r in records
        if r["algo"] == variant and r.get("kind") == kind and r["status"] == "done"
        for e in r["results"]
        if "return_mean" in e and all(e.get(k) == v for k, v in setting.items())
    ]
    return (float(np.mean(values)), float(np.std(values))) if values else None


def plot_streaming(path: Path, meta: dict[str, Any], posthoc: list[dict[str, Any]]) -> Path | None:
    """
    ``streaming.png``: return of the final models against the eval trial length, with full memory (dashed) and
    with the streaming budget; beside it, the return by episode index at the longest trial length (trial envs).
    """
    from sb3_memo import compare_plots

    records = [r for r in posthoc if r.get("kind") == "stream" and r["status"] == "done"]
    if not records:
        return None
    plt = compare_plots._pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    settings = [e for e in records[0]["settings"]]
    lengths = sorted({s["trial_steps"] for s in settings if s["trial_steps"] is not None}) or [None]
    windows = list(dict.fromkeys(s["window"] for s in settings))
    for name in CLAIMS["streaming"].variants:
        variant = meta["aliases"].get(name)
        for window in windows:
            points = [_posthoc_mean(records, variant, "stream", trial_steps=n, window=window) for n in lengths]
            x = np.arange(len(lengths))
            y = np.array([np.nan if p is None else p[0] for p in points])
            label = f"{name} {'full memory' if window is None else f'T={window}'}"
            axes[0].plot(x, y, marker="o", linestyle="--" if window is None else "-", label=label)
            icl = [
                compare_plots._common_episodes(e.get("icl") or {}).get("return")
                for r in records
                if r["algo"] == variant
                for e in r["results"]
                if e.get("trial_steps") == lengths[-1] and e.get("window") == window and e.get("icl")
            ]
            icl = [c for c in icl if c]
            if icl:
                compare_plots._band(axes[1], np.arange(max(len(c) for c in icl)), icl, label)
    axes[0].set_xticks(np.arange(len(lengths)), ["training" if n is None else str(n) for n in lengths])
    axes[0].set_xlabel("eval trial length (steps)")
    axes[0].set_ylabel("eval return of the final model")
    axes[1].set_xlabel(f"episode index within the trial ({lengths[-1] or 'training'}-step trials)")
    axes[1].set_ylabel("episode return")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{meta['env']}: streaming evaluation of the final models, mean over seeds")
    return compare_plots._save(fig, path)


def plot_segment_lengths(path: Path, meta: dict[str, Any], posthoc: list[dict[str, Any]]) -> Path | None:
    """``l_seg.png``: return of the final models against the eval segment length, per variant."""
    from sb3_memo import compare_plots

    records = [r for r in posthoc if r.get("kind") == "l_seg" and r["status"] == "done"]
    if not records:
        return None
    plt = compare_plots._pyplot()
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
    return compare_plots._save(fig, path)


def plot_train_memory(path: Path, results: dict[str, Any] | None) -> Path | None:
    """``train_memory.png``: peak training memory and tokens attended per step against the trial length."""
    from sb3_memo import compare_plots

    rows = (results or {}).get("rows", [])
    if not rows:
        return None
    plt = compare_plots._pyplot()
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
    return compare_plots._save(fig, path)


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
    :param posthoc: :func:`evaluate_final` records.
    :param train_memory: The memory measurement, or ``None``.
    :return: The files written.
    """
    written = plot_learning_curves(out, meta, runs)
    written += [plot_streaming(out / "streaming.png", meta, posthoc), plot_segment_lengths(out / "l_seg.png", meta, posthoc)]
    written.append(plot_train_memory(out / "train_memory.png", train_memory))
    return [path for path in written if path is not None]


# ------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """
    The options of ``sb3-memo ablate``.

    :param parser: The subcommand's parser.
    """
    from rl_zoo3.utils import StoreDict

    parser.add_argument("--env", default=DEFAULT_ENV, help=f"env id (default {DEFAULT_ENV})")
    parser.add_argument(
        "--claims", nargs="+", default=list(CLAIMS), metavar="CLAIM", help=f"rows to run (default all: {' '.join(CLAIMS)})"
    )
    parser.add_argument("--seeds", type=int, default=3, help="seeds per variant: 0 .. N-1 (default 3)")
    parser.add_argument("--timesteps", type=int, default=None, help="env-steps per run (default: the entry's n_timesteps)")
    parser.add_argument(
        "--quick", action="store_true", help=f"{compare.QUICK_FRACTION:.0%}% of the entry's budget, 4 evaluations"
    )
    parser.add_argument("--smoke", action="store_true", help=f"try a setup: {compare.SMOKE_STEPS} env-steps per run")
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
    parser.add_argument("--params", type=str, nargs="+", action=StoreDict, help="override hyperparameters of every run (k:v)")
    parser.add_argument("--out", default=None, help="output folder (default: runs/ablate/<env>-<time>)")
    parser.set_defaults(handler=main)


def _read_earlier(out: Path) -> dict[str, Any]:
    try:
        return json.loads((out / "results.json").read_text())
    except (OSError, ValueError):
        return {}


def _kept_runs(out: Path, earlier: dict[str, Any], meta: dict[str, Any], specs: list[compare.RunSpec]) -> list[dict]:
    # compare's rule (same env, budget, evaluation settings, --params; status done), and the same config entry.
    if not earlier:
        return []
    entries = {(s.label, s.seed): s.entry for s in specs}
    return [r for r in compare.finished_runs(out, meta) if entries.get((r["algo"], r["seed"]), {}) == r.get("entry")]


def _train(
    specs: list[compare.RunSpec],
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
        compare.attach_checkpoints(todo, console)
    by_key = {(s.label, s.seed): s for s in specs}
    order = {key: k for k, key in enumerate(by_key)}
    missing = [
        {**compare._failed(s, f"needs the trained {VARIANTS[s.label].init_from} model of seed {s.seed}, which failed")}
        for s in failed
    ]

    def merged(new: list[dict[str, Any]]) -> list[dict[str, Any]]:
        records = [*kept, *missing, *new]
        for r in records:
            r.setdefault("entry", by_key[(r["algo"], r["seed"])].entry)
        return sorted(records, key=lambda r: order[(r["algo"], r["seed"])])

    new, interrupted = compare.run_all(todo, jobs, lambda rs: on_result(merged(rs)), console) if todo else ([], False)
    return merged(new), interrupted


def _model_path(run: dict[str, Any], env_id: str) -> str:
    from huggingface_sb3 import EnvironmentName

    return str(Path(run["run_dir"]) / f"{EnvironmentName(env_id)}.zip")


def eval_specs(plan: AblationPlan, out: Path, runs: list[dict[str, Any]], args: argparse.Namespace) -> list[EvalSpec]:
    """
    The extra evaluations of the claims that have them, one per trained model.

    :param plan: The plan.
    :param out: The ablation's folder (logs go to ``<out>/logs/``).
    :param runs: Training records (only finished runs are evaluated).
    :param args: The options (``env``, ``eval_episodes``, ``stream_window``, ``threads``).
    :return: The evaluations.
    """
    trial_steps = _trial_steps(args.env)
    specs: dict[str, EvalSpec] = {}
    for claim in plan.claims:
        kind = CLAIMS[claim].posthoc
        if kind not in ("stream", "l_seg"):
            continue
        names = [plan.aliases[n] for n in CLAIMS[claim].variants if n in plan.aliases]
        reference = memory_config(plan.entries[names[0]]) if names else None
        for variant in dict.fromkeys(names):
            config = reference if kind == "stream" else memory_config(plan.entries[variant])
            settings = posthoc_settings(kind, config, trial_steps, args.stream_window, args.trial_multiples)
            for run in _done_runs(runs, variant):
                spec = EvalSpec(
                    variant,
                    run["seed"],
                    kind,
                    settings,
                    run["run_dir"],
                    args.env,
                    args.eval_episodes,
                    plan.base.threads,
                    str(out / "logs" / f"eval-{variant}-seed{run['seed']}-{kind}.log"),
                )
                specs[spec.key] = spec
    return list(specs.values())


def _kept_posthoc(earlier: dict[str, Any], meta: dict[str, Any], specs: list[EvalSpec]) -> list[dict[str, Any]]:
    if not earlier or earlier.get("eval_episodes") != meta["eval_episodes"]:
        return []
    wanted = {(s.algo, s.seed, s.kind): s for s in specs}
    kept = []
    for record in earlier.get("posthoc", []):
        spec = wanted.get((record["algo"], record["seed"], record.get("kind")))
        if spec is not None and record["status"] == "done" and record["settings"] == spec.settings:
            if record["run_dir"] == spec.run_dir:
                kept.append(record)
    return kept


def _memory_settings(plan: AblationPlan, out: Path, args: argparse.Namespace) -> Any:
    from sb3_memo.bench.train_memory import TrainMemorySettings

    config = vars(memory_config(plan.base.entry)).copy()
    for name in ("variant", "stream_window", "tbptt_segments", "seg_jitter"):
        config.pop(name)
    steps = args.memory_steps or list(SMOKE_MEMORY_STEPS if args.smoke else MEMORY_STEPS)
    return TrainMemorySettings(steps=list(steps), variants=["memo", "fct"], config=config, json_path=out / "train_memory.json")


def claims_table(metrics: list[dict[str, Any]], env_id: str) -> Any:
    """The claims table as a rich table (see :func:`claims_markdown`)."""
    from rich.table import Table

    table = Table(title=f"{env_id}: claims, IQM with a 95% bootstrap interval over seeds", title_justify="left")
    for column in ("claim", "variant", "metric", "per seed", "IQM [95% CI]", "mean ± std", "note"):
        table.add_column(column, justify="left" if column in ("claim", "variant", "metric", "note") else "right")
    for row in metrics:
        stat = row.get("stat")
        variant = row["variant"] + (f" (= {row['trained_as']})" if "trained_as" in row else "")
        cells = ["—", "—", "—"]
        if stat is not None:
            cells = [
                ", ".join(_fmt(v) for v in stat["values"]),
                f"{_fmt(stat['iqm'])} [{_fmt(stat['iqm_ci'][0])}, {_fmt(stat['iqm_ci'][1])}]",
                f"{_fmt(stat['mean'])} ± {_fmt(stat['std'])}",
            ]
        note = row.get("note") or (f"reached {row['reached']}" if "reached" in row else "")
        table.add_row(row["claim"], variant, row["metric"], *cells, note[:60])
    return table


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
    kept = _kept_runs(out, earlier, meta, first)
    runs, interrupted = _train(first, kept, args.jobs, args.resume, console, lambda rs: save(runs=rs))
    if not interrupted:
        init_paths = {(r["algo"], r["seed"]): _model_path(r, args.env) for r in runs if r["status"] == "done"}
        second = run_specs(plan, out, init_paths)
        if second:
            kept = _kept_runs(out, earlier, meta, second)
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
    from sb3_memo.compare import run_all

    evals = eval_specs(plan, out, runs, args)
    kept = _kept_posthoc(earlier, meta, evals)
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
    from huggingface_sb3 import EnvironmentName
    from rich.console import Console

    console = Console() if sys.stdout.isatty() else Console(width=160)
    if args.resume and args.out is None:
        print("sb3-memo ablate: error: --resume needs --out, the folder of the ablation to resume", file=sys.stderr)
        return 2
    if args.out is None:
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        args.out = str(Path("runs") / "ablate" / f"{EnvironmentName(args.env)}-{stamp}")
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
    threshold = args.threshold if args.threshold is not None else compare.DEFAULT_THRESHOLDS.get(args.env)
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
        "machine": compare.machine_info(args.jobs, plan.base.threads),
        "started": dt.datetime.now().isoformat(timespec="seconds"),
    }
    earlier = _read_earlier(out) if args.resume else {}
    jobs = max(1, args.jobs)
    console.print(
        f"[bold]ablate[/bold] {args.env}: claims {', '.join(plan.claims)}; variants {', '.join(plan.variants) or 'none'} "
        f"x {args.seeds} seed(s), {plan.base.timesteps:,} env-steps each, {jobs} at a time -> {out}"
    )
    started = time.perf_counter()
    before = compare.earlier_duration(out, meta) if args.resume else 0.0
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
    return compare.report_end(console, records, interrupted, time.perf_counter() - started, f"results in {out} (claims.md)")


__all__ = [
    "CLAIMS",
    "VARIANTS",
    "AblateError",
    "AblationPlan",
    "Claim",
    "EvalSpec",
    "Variant",
    "add_arguments",
    "claim_metrics",
    "evaluate_final",
    "main",
    "override_entry",
    "plan_ablation",
    "segment_length",
    "write_outputs",
]

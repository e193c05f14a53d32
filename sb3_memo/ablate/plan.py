"""
The plan of an ablation (:func:`plan_ablation`): the claims' variants as config entries, and their runs.

Each variant is the env's ``memo_ppo.yml`` entry with ``memory_kwargs`` overrides (:func:`override_entry`).
Variants whose entries come out equal are one run (on an entry with ``seg_jitter=0.2``, ``jitter`` *is* ``memo``),
and variants that the memory config rejects (``l_sum=8`` with ``l_seg=8``) are skipped with their reason. The
checks and the budget rules are ``sb3-memo compare``'s (:func:`~sb3_memo.compare.plan.plan_runs`).
"""

from __future__ import annotations

import argparse
import ast
import inspect
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sb3_memo.ablate.claims import CLAIMS, VARIANTS
from sb3_memo.compare import CompareError, RunSpec, plan_runs

DEFAULT_ENV = "sb3_memo/TMaze50-v0"
ZOO_ALGO = "memo_ppo"  # every variant is a MemoPPO run of this algo's config entry


class AblateError(ValueError):
    """Bad input for ``sb3-memo ablate``: reported as one line, without a traceback."""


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
    base: RunSpec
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
        first_seed=0,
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
        base = plan_runs(_compare_args(args))[0]
    except CompareError as error:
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


def run_specs(plan: AblationPlan, out: Path, init_paths: dict[tuple[str, int], str] | None = None) -> list[RunSpec]:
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
                RunSpec(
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


def write_configs(specs: list[RunSpec]) -> None:
    """Write each run's entry as the config file it reads (``<out>/configs/<variant>/memo_ppo.yml``)."""
    import yaml

    for spec in specs:
        path = Path(spec.config)
        text = f"# sb3-memo ablate: variant {spec.label} ({VARIANTS[spec.label].about}).\n"
        text += yaml.safe_dump({spec.env_id: spec.entry}, sort_keys=False)
        if not path.is_file() or path.read_text() != text:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)

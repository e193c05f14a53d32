"""
The extra evaluations of the final models, where a claim is about inference (:func:`evaluate_final`, one worker
process per model): ``streaming`` at longer trials (trial envs) with a streaming KV window, ``seg_jitter`` at other
segment lengths (the config's ``l_seg`` changed at evaluation only, :func:`segment_length`).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import traceback
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_memo.ablate.claims import CLAIMS
from sb3_memo.ablate.plan import AblationPlan, memory_config
from sb3_memo.common.callbacks import evaluate_episodes
from sb3_memo.compare import EVAL_SEED, acting_config, done_runs, env_facts, report_to_parent, stream_window

#: The ``streaming`` row's eval trial lengths, in training trial lengths (trial envs).
TRIAL_MULTIPLES = (1, 2, 4, 8)
#: The ``seg_jitter`` row's eval segment lengths, in the trained ``l_seg``.
L_SEG_FACTORS = (0.5, 0.75, 1.0, 1.5, 2.0)
STREAM_WINDOW_SEGMENTS = 4  # default streaming budget T = 4 l_seg (the paper's 1024 at l_seg 256)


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
    with acting_config(model, l_seg=l_seg):
        yield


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
        seed=EVAL_SEED,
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
        setting with ``return_mean``, ``success``, ``spl`` and ``icl`` of
        :func:`~sb3_memo.common.callbacks.evaluate_episodes`).
    """
    import rl_zoo3.import_envs  # noqa: F401
    import torch as th
    from huggingface_sb3 import EnvironmentName

    from sb3_memo.memo_ppo import MemoPPO
    from sb3_memo.zoo import register_zoo

    report_to_parent("start", spec.key, os.getpid())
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
                            stack.enter_context(stream_window(model, setting["window"]))
                        result = evaluate_episodes(model, env, spec.eval_episodes, seed=EVAL_SEED)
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


def eval_specs(plan: AblationPlan, out: Path, runs: list[dict[str, Any]], args: argparse.Namespace) -> list[EvalSpec]:
    """
    The extra evaluations of the claims that have them, one per trained model.

    :param plan: The plan.
    :param out: The ablation's folder (logs go to ``<out>/logs/``).
    :param runs: Training records (only finished runs are evaluated).
    :param args: The options (``env``, ``eval_episodes``, ``stream_window``, ``threads``).
    :return: The evaluations.
    """
    trial_steps = env_facts(args.env).trial_steps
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
            for run in done_runs(runs, variant):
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


def kept_evaluations(earlier: dict[str, Any], meta: dict[str, Any], specs: list[EvalSpec]) -> list[dict[str, Any]]:
    """
    The extra evaluations of an earlier ablation that ``--resume`` keeps: done, with the same settings, on the same
    trained model, and with as many episodes.

    :param earlier: The earlier ``results.json`` (empty: nothing is kept).
    :param meta: This ablation's settings.
    :param specs: This ablation's extra evaluations.
    :return: The kept records.
    """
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

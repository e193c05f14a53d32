"""
In-context-learning metrics: how return and success grow with the episode index inside a trial.

- :class:`InContextCallback` logs the curve seen during training rollouts.
- :func:`evaluate_episodes` is the one evaluator of the package: ``sb3-memo compare``, ``sb3-memo ablate`` and
  :func:`evaluate_in_context` all run it. It returns a JSON-ready record.
- :func:`find_trial_wrapper` and :func:`is_trial_env` are the one test of whether an env runs trials.

**Missing values.** A record of :func:`evaluate_episodes` holds ``None`` where the env reports nothing: ``success``
or ``spl`` of an env without them, an in-context metric at an episode index that no trial reported. So a record
goes to ``results.json`` as it is (``nan`` is not JSON). :func:`evaluate_in_context` is the numpy view of the same
curve, with ``nan`` where the record has ``None``.
"""

import warnings
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_memo.common.wrappers import TrialWrapper

#: The metrics of a trial that are rates over its finished episodes (a trial's value is their mean).
TRIAL_RATES = ("success", "spl")
#: The keys of ``info["inner_episode"]`` that make the in-context-learning curve.
ICL_METRICS = ("return", *TRIAL_RATES)


class InContextCallback(BaseCallback):
    """
    Logs the in-context-learning curve seen during rollouts: ``icl/<metric>_ep<k>`` for each episode index ``k``.

    It reads ``info["inner_episode"]`` from :class:`~sb3_memo.common.wrappers.TrialWrapper` (through
    ``self.locals["infos"]``) and records each value with ``logger.record_mean``, so every dump shows the mean over
    all episodes finished since the previous dump, whatever ``log_interval`` is. The default metrics give
    ``icl/return_ep0``, ``icl/return_ep1``, ..., ``icl/success_ep0``, ... and, for envs that report SPL,
    ``icl/spl_ep0``, ....

    :param metrics: keys of ``info["inner_episode"]`` to log (missing ones are skipped)
    :param max_episodes: log episode indices ``0 .. max_episodes - 1`` only, to bound the number of keys
    :param verbose: verbosity level
    """

    def __init__(self, metrics: Sequence[str] = ICL_METRICS, max_episodes: int = 50, verbose: int = 0):
        super().__init__(verbose)
        if max_episodes < 1:
            raise ValueError(f"max_episodes must be a positive number of episodes, got {max_episodes}")
        self.metrics = tuple(metrics)
        self.max_episodes = max_episodes
        self.n_episodes_seen = 0

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            episode = info.get("inner_episode")
            if episode is None:
                continue
            self.n_episodes_seen += 1
            if episode["index"] >= self.max_episodes:
                continue
            for metric in self.metrics:
                if metric in episode:
                    self.logger.record_mean(f"icl/{metric}_ep{episode['index']}", float(episode[metric]))
        return True

    def _on_training_end(self) -> None:
        if self.n_episodes_seen == 0:
            warnings.warn(
                "InContextCallback saw no info['inner_episode']: wrap the training env in TrialWrapper "
                "(e.g. with make_trial_vec_env) to get the in-context-learning curve"
            )


def find_trial_wrapper(env: gym.Env) -> TrialWrapper | None:
    """
    The :class:`~sb3_memo.common.wrappers.TrialWrapper` in ``env``'s wrapper chain, outermost first.

    :param env: A gymnasium env, e.g. from ``gym.make``.
    :return: The wrapper (its ``trial_steps`` is the trial length), or ``None`` when ``env`` does not run trials.
    """
    layer = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, TrialWrapper):
            return layer
        layer = layer.env
    return None


def is_trial_env(env: gym.Env | VecEnv) -> bool:
    """
    Whether ``env`` runs trials (:class:`~sb3_memo.common.wrappers.TrialWrapper` in its chain).

    :param env: A gymnasium env, or a VecEnv (its first sub-env is asked, wherever it runs).
    :return: ``True`` for a trial env.
    """
    if isinstance(env, VecEnv):
        return bool(env.env_is_wrapped(TrialWrapper)[0])
    return find_trial_wrapper(env) is not None


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def icl_curve(trials: list[list[dict[str, Any]]], metrics: Sequence[str] = ICL_METRICS) -> dict[str, list[Any]]:
    """
    The in-context-learning curve of evaluated trials.

    :param trials: Per trial, its ``info["inner_episode"]`` dicts in order.
    :param metrics: Keys of those dicts to average.
    :return: ``n_trials`` (how many trials reached episode index ``k``) and, per metric that any episode reported,
        its mean by episode index (``None`` at an index where no trial reported it).
    """
    length = max((len(t) for t in trials), default=0)
    curve: dict[str, list[Any]] = {"n_trials": [sum(len(t) > k for t in trials) for k in range(length)]}
    for metric in metrics:
        column = [[float(t[k][metric]) for t in trials if len(t) > k and metric in t[k]] for k in range(length)]
        if any(column):
            curve[metric] = [_mean(values) for values in column]
    return curve


def common_episodes(curve: dict[str, Any], share: float = 0.5) -> dict[str, Any]:
    """
    ``curve`` cut to the episode indices that at least ``share`` of its trials finished.

    A later index is finished only by the trials whose earlier episodes were short (often: succeeded), so its
    mean is taken over a selected few and would read as an in-context gain (or loss) that is not there. The plots
    keep half of the trials; :func:`in_context_gain` takes ``share=1``, so that every index is a mean over the same
    trials (those that finished an episode at all).

    :param curve: An in-context-learning curve (:func:`icl_curve`).
    :param share: Fraction of the trials (those that finished a first episode) an index must keep.
    :return: The cut curve (``curve`` itself when it has no ``n_trials``).
    """
    counts = curve.get("n_trials")
    if not counts:
        return curve
    keep = sum(1 for n in counts if n >= share * counts[0])
    return {k: (v[:keep] if isinstance(v, list) else v) for k, v in curve.items()}


def in_context_gain(curve: dict[str, Any] | None, metric: str = "return") -> float | None:
    """
    How much the later episodes of a trial beat its first: the mean of ``metric`` over episode indices ``2..K``
    minus its value at the first episode, where ``K`` is the last index that every trial finished
    (:func:`common_episodes` with ``share=1``), so that each index is averaged over the same trials.

    A memoryless policy has no gain in expectation (where a trial's episodes are alike); a policy that learns in
    context has a positive one.

    :param curve: An in-context-learning curve (:func:`icl_curve`), or ``None``.
    :param metric: The metric (``"return"``, ``"success"`` or ``"spl"``).
    :return: The gain, or ``None`` when the curve has fewer than two such episodes with the metric.
    """
    if not curve:
        return None
    values = [v for v in common_episodes(curve, share=1.0).get(metric) or [] if v is not None]
    if len(values) < 2:
        return None
    return float(np.mean(values[1:]) - values[0])


def evaluate_episodes(
    model: Any,
    env: gym.Env | VecEnv,
    n_episodes: int,
    trial: bool | None = None,
    deterministic: bool = True,
    seed: int | None = None,
    metrics: Sequence[str] = ICL_METRICS,
) -> dict[str, Any]:
    """
    Evaluate ``model`` for ``n_episodes`` episodes (trials, for trial envs) with SB3's ``evaluate_policy``.

    Recurrent and Memo policies get their state and episode starts from it. A trial's success (SPL) is the mean over
    its finished episodes: :class:`~sb3_memo.common.wrappers.TrialWrapper` does not report the one cut off by the
    trial end, and a trial with no finished episode counts 0, as it reached no goal.

    :param model: The agent (anything with SB3's ``predict``).
    :param env: The eval env (a VecEnv, or an env that is wrapped in one).
    :param n_episodes: Episodes (trials) to run.
    :param trial: Whether ``env`` runs trials, for per-trial metrics (``None``: :func:`is_trial_env` asks it).
    :param deterministic: Use deterministic actions.
    :param seed: Reseed ``env`` with this first, so that every evaluation meets the same tasks (``None``: as it is).
    :param metrics: The keys of ``info["inner_episode"]`` in the in-context-learning curve.
    :return: ``return_mean``, ``return_std``, ``success`` and ``spl`` (``None`` where the env reports none),
        ``episode_returns`` and ``episode_lengths``, and for trial envs ``icl`` (:func:`icl_curve`).
    """
    if not isinstance(env, VecEnv):
        single = env
        env = DummyVecEnv([lambda: single])
    trial = is_trial_env(env) if trial is None else trial
    inner: dict[tuple[int, int], list[dict[str, Any]]] = defaultdict(list)
    successes: list[float] = []

    def collect(locals_: dict[str, Any], _globals: dict[str, Any]) -> None:
        info, i = locals_["info"], locals_["i"]
        episode = info.get("inner_episode")
        if episode is not None:
            inner[(i, int(locals_["episode_counts"][i]))].append(episode)
        elif locals_["done"] and "success" in info:
            successes.append(float(info["success"]))

    if seed is not None:
        env.seed(seed)
    # Without a Monitor, evaluate_policy counts `done`, which a TrialWrapper raises only at trial ends: also right.
    returns, lengths = evaluate_policy(
        model,
        env,
        n_eval_episodes=n_episodes,
        deterministic=deterministic,
        return_episode_rewards=True,
        callback=collect,
        warn=False,
    )
    result: dict[str, Any] = {"return_mean": float(np.mean(returns)), "return_std": float(np.std(returns))}
    result["episode_returns"], result["episode_lengths"] = [float(r) for r in returns], [int(n) for n in lengths]
    result["success"], result["spl"] = _mean(successes), None
    if trial:
        targets = [(n_episodes + i) // env.num_envs for i in range(env.num_envs)]  # evaluate_policy's split
        trials = [inner.get((i, k), []) for i in range(env.num_envs) for k in range(targets[i])]
        for metric in TRIAL_RATES:
            reported = any(metric in e for t in trials for e in t)
            per_trial = [np.mean([e[metric] for e in t if metric in e] or [0.0]) for t in trials]
            result[metric] = _mean(per_trial) if reported else None
        result["icl"] = icl_curve(trials, metrics)
    return result


def evaluate_in_context(
    model: BaseAlgorithm,
    env: gym.Env | VecEnv,
    n_eval_trials: int = 10,
    deterministic: bool = True,
    metrics: Sequence[str] = ICL_METRICS,
) -> dict[str, np.ndarray]:
    """
    The in-context-learning curve of :func:`evaluate_episodes` as arrays: each metric by episode index in the trial.

    :param model: the agent (anything with SB3's ``predict``)
    :param env: a trial env, e.g. from :func:`~sb3_memo.common.wrappers.make_trial_vec_env`
    :param n_eval_trials: number of trials to run
    :param deterministic: use deterministic actions
    :param metrics: keys of ``info["inner_episode"]`` to average
    :return: ``{metric: array}`` with entry ``k`` the mean over the ``k``-th episodes of all trials (``nan`` where a
        metric was not reported), plus ``"n_episodes"``: how many trials reached episode ``k``
    """
    curve = evaluate_episodes(model, env, n_eval_trials, trial=True, deterministic=deterministic, metrics=metrics)["icl"]
    missing = [None] * len(curve["n_trials"])
    arrays = {m: np.array([np.nan if v is None else v for v in curve.get(m, missing)], dtype=float) for m in metrics}
    arrays["n_episodes"] = np.array(curve["n_trials"])
    return arrays

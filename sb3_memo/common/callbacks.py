"""In-context-learning metrics: how return and success grow with the episode index inside a trial."""

import warnings
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv

ICL_METRICS = ("return", "success", "spl")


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


def evaluate_in_context(
    model: BaseAlgorithm,
    env: gym.Env | VecEnv,
    n_eval_trials: int = 10,
    deterministic: bool = True,
    metrics: Sequence[str] = ICL_METRICS,
) -> dict[str, np.ndarray]:
    """
    The in-context-learning curve from ``evaluate_policy``: the mean of each metric by episode index in the trial.

    It runs SB3's ``evaluate_policy`` (so recurrent and Memo policies get their state and episode starts) on a
    trial env, counting trials, and collects ``info["inner_episode"]`` from every step it evaluates.

    :param model: the agent (anything with SB3's ``predict``)
    :param env: a trial env, e.g. from :func:`~sb3_memo.common.wrappers.make_trial_vec_env`
    :param n_eval_trials: number of trials to run
    :param deterministic: use deterministic actions
    :param metrics: keys of ``info["inner_episode"]`` to average
    :return: ``{metric: array}`` with entry ``k`` the mean over the ``k``-th episodes of all trials (``nan`` where a
        metric was not reported), plus ``"n_episodes"``: how many trials reached episode ``k``
    """
    values: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    counts: dict[int, int] = defaultdict(int)

    def collect(locals_: dict[str, Any], _globals: dict[str, Any]) -> None:
        episode = locals_["info"].get("inner_episode")
        if episode is None:
            return
        counts[episode["index"]] += 1
        for metric in metrics:
            if metric in episode:
                values[metric][episode["index"]].append(float(episode[metric]))

    # Without a Monitor, evaluate_policy counts `done`, which a TrialWrapper raises only at trial ends: also right.
    evaluate_policy(model, env, n_eval_episodes=n_eval_trials, deterministic=deterministic, callback=collect, warn=False)
    n_indices = max(counts) + 1 if counts else 0
    curve = {
        metric: np.array([np.mean(values[metric][k]) if values[metric][k] else np.nan for k in range(n_indices)])
        for metric in metrics
    }
    curve["n_episodes"] = np.array([counts[k] for k in range(n_indices)])
    return curve

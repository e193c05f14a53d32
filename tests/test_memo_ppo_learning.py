"""Learning checks: a fast memory task in the default suite, CartPoleNoVel as a slow check."""

from __future__ import annotations

import tempfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecNormalize

from sb3_memo import MemoPPO


class CueRecall(gym.Env):
    """
    A cue (+1 or -1) is shown at step 0 only; after ``delay`` blank steps the agent must name it.

    Reward 1 for the right answer at the last step, else 0. The query observation is the same for
    both cues, so a memoryless policy scores 0.5 in expectation. With ``delay > l_seg`` the cue
    reaches the answer only through a written summary.
    """

    def __init__(self, delay: int = 12) -> None:
        self.delay = delay
        self.observation_space = spaces.Box(-1, 1, (3,), np.float32)
        self.action_space = spaces.Discrete(2)
        self.cue, self.t = 1.0, 0

    def _obs(self) -> np.ndarray:
        cue = self.cue if self.t == 0 else 0.0
        return np.array([cue, self.t / (self.delay + 1), float(self.t == self.delay + 1)], np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.cue, self.t = float(self.np_random.choice([-1.0, 1.0])), 0
        return self._obs(), {}

    def step(self, action):
        if self.t == self.delay + 1:
            return self._obs(), float((action == 1) == (self.cue > 0)), True, False, {}
        self.t += 1
        return self._obs(), 0.0, False, False, {}


SEEDS = (0, 1, 2)
# At 9k env-steps the `state` recipe learned the recall in 3 or 4 of 6 seeds on one CPU (its float rounding decides
# which); at 15k in 6 of 6 there, at one and at two torch threads.
RECALL_STEPS = 15_000
RECALL = dict(n_steps=56, batch_size=112, n_epochs=8, learning_rate=1e-3, ent_coef=0.01, seed=0)


def score(model) -> float:
    mean, _ = evaluate_policy(model, make_vec_env(CueRecall, n_envs=8, seed=100), n_eval_episodes=200, warn=False)
    return mean


@pytest.mark.parametrize("train_prefix", ["window", "grad", "state"])
def test_memo_ppo_solves_cue_recall_where_memoryless_ppo_cannot(train_prefix):
    """A majority of 3 seeds learns the recall (a seed's float rounding, and so its run, differs between CPUs)."""
    memory = dict(d_model=32, n_layers=1, n_heads=2, d_ff=64, l_seg=8, l_sum=2)  # delay 12 > l_seg: needs a summary
    memoryless = PPO("MlpPolicy", make_vec_env(CueRecall, n_envs=8, seed=0), policy_kwargs=dict(net_arch=[32]), **RECALL)
    memoryless.learn(RECALL_STEPS)
    assert score(memoryless) < 0.62  # chance is 0.5 (std of the 200-episode mean: 0.035)
    scores: list[float] = []
    for seed in SEEDS:
        memo = MemoPPO(
            "MlpPolicy",
            make_vec_env(CueRecall, n_envs=8, seed=0),
            train_prefix=train_prefix,
            policy_kwargs=dict(memory_kwargs=memory, net_arch=[32]),
            **{**RECALL, "seed": seed},
        )
        memo.learn(RECALL_STEPS)
        scores.append(score(memo))
        if sum(s > 0.9 for s in scores) >= 2 or sum(s <= 0.9 for s in scores) >= 2:
            break  # the majority is decided
    assert sum(s > 0.9 for s in scores) >= 2, scores


# ---------------------------------------------------------------------- slow: 3 seeds, a majority must learn


def _on_seeds(train, seeds=SEEDS) -> list[float]:
    """Run ``train(seed)`` for each seed, two processes at a time with one torch thread each."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn")) as pool:
        return list(pool.map(train, seeds))


def _tmaze50_final_eval(seed: int) -> float:
    """zoo_configs/memo_ppo.yml's TMaze50 entry for 50k env-steps (``compare --quick``'s budget), then 40 trials."""
    th.set_num_threads(1)
    import sb3_memo  # noqa: F401  (registers the env ids in the spawned worker)

    model = MemoPPO(
        "MlpPolicy",
        make_vec_env("sb3_memo/TMaze50-v0", n_envs=8, seed=seed),
        n_steps=128,
        batch_size=128,
        n_epochs=10,
        ent_coef=0.01,
        learning_rate=3e-4,
        train_prefix="grad",
        old_policy="behaviour",
        seed=seed,
        policy_kwargs=dict(
            ortho_init=False,
            activation_fn=th.nn.ReLU,
            net_arch=dict(pi=[64], vf=[64]),
            memory_kwargs=dict(d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=16, l_sum=2, seg_jitter=0.2),
        ),
    )
    model.learn(50_000)
    env = make_vec_env("sb3_memo/TMaze50-v0", n_envs=1, seed=1000 + seed)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=40, deterministic=True, warn=False)
    return float(mean)


@pytest.mark.slow
def test_tmaze50_is_solved_by_a_majority_of_seeds():
    """
    T-Maze 50: the clue at step 0, the decision at step 51, three summaries apart; a memoryless policy scores
    0.5. At least 2 of 3 seeds must score >= 0.95 after 50k env-steps (the docs' T-Maze 50 results: 3 of 3).
    """
    finals = _on_seeds(_tmaze50_final_eval)
    assert sum(f >= 0.95 for f in finals) >= 2, f"final evaluations of seeds {SEEDS}: {finals}"


def _cartpole_no_vel_best_eval(seed: int) -> float:
    """
    zoo_configs/memo_ppo.yml's CartPoleNoVel-v1 entry (the zoo's tuned ppo_lstm settings, Tanh,
    ``train_prefix="window"`` with ``window_grad=False`` and ``reuse_prefix=True``, learning rate ``lin_5e-4``, a
    separate critic core like the zoo's ``enable_critic_lstm=True``, ``VecNormalize`` without reward normalisation)
    for 100k env-steps, with an ``EvalCallback`` every 10k steps (10 deterministic episodes on a separate env with
    the synced normalisation), as rl-zoo3 and SB3 measure "reaches within 100k". Returns the best evaluation.
    """
    # One thread: the result is then the same from run to run on a machine (with more, the order of float sums
    # changes, and so does the trajectory of this noisy run).
    th.set_num_threads(1)
    import rl_zoo3.import_envs  # noqa: F401  (registers CartPoleNoVel-v1)
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.utils import LinearSchedule

    env = VecNormalize(make_vec_env("CartPoleNoVel-v1", n_envs=8, seed=seed), norm_reward=False)
    eval_env = VecNormalize(make_vec_env("CartPoleNoVel-v1", n_envs=1, seed=1000 + seed), norm_reward=False, training=False)
    model = MemoPPO(
        "MlpPolicy",
        env,
        n_steps=32,
        batch_size=256,
        gae_lambda=0.8,
        gamma=0.98,
        n_epochs=20,
        ent_coef=0.0,
        learning_rate=LinearSchedule(5e-4, 0.0, 1.0),
        clip_range=LinearSchedule(0.2, 0.0, 1.0),
        train_prefix="window",
        window_grad=False,  # the prefix from one segment before the rollout, under no_grad
        prefix_grad_segments=1,
        reuse_prefix=True,  # that prefix run once per update
        old_policy="behaviour",  # the entry as measured: segment randomisation, a length per minibatch
        seed=seed,
        policy_kwargs=dict(
            ortho_init=False,
            shared_memory=False,
            net_arch=dict(pi=[64], vf=[64]),
            memory_kwargs=dict(d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=64, l_sum=2, seg_jitter=0.2),
        ),
    )
    with tempfile.TemporaryDirectory() as log_path:  # EvalCallback keeps its history only with a log_path
        evaluation = EvalCallback(
            eval_env, n_eval_episodes=10, eval_freq=10_000 // 8, deterministic=True, warn=False, log_path=log_path
        )
        model.learn(100_000, callback=evaluation)
    assert len(evaluation.evaluations_results) == 10
    return float(evaluation.best_mean_reward)


@pytest.mark.slow
def test_cartpole_no_vel_reaches_450_in_a_majority_of_seeds():
    """Within the zoo's tuned ppo_lstm budget (100k steps), the best evaluation reaches 450 in 2 of 3 seeds."""
    best = _on_seeds(_cartpole_no_vel_best_eval)
    assert sum(b >= 450 for b in best) >= 2, f"best evaluations of seeds {SEEDS}: {best}"

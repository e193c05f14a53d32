"""
Algorithm-level anchor: what MemoPPO recorded while acting equals what its training path recomputes,
for every variant and prefix mode, with ragged trials and trials continuing across rollouts.
"""

from __future__ import annotations

import contextlib

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_memo import MemoPPO

TOL = 1e-5


class RaggedEnv(gym.Env):
    """Random observations; episodes end at random, so envs' trials are ragged."""

    def __init__(self, seed: int, p_end: float = 0.04, dict_obs: bool = False) -> None:
        box = spaces.Box(-1, 1, (3,), np.float32)
        flag = spaces.Box(0, 1, (1,), np.float32)  # like TrialWrapper's inner-episode-start feature
        self.observation_space = (
            spaces.Dict({"vec": box, "tag": spaces.Discrete(3), "episode_start": flag}) if dict_obs else box
        )
        self.action_space = spaces.Discrete(3)
        self.rng = np.random.default_rng(seed)
        self.p_end, self.dict_obs = p_end, dict_obs

    def _obs(self):
        vec = self.rng.uniform(-1, 1, 3).astype(np.float32)
        if not self.dict_obs:
            return vec
        return {"vec": vec, "tag": int(self.rng.integers(3)), "episode_start": np.float32([self.rng.random() < 0.2])}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._obs(), {}

    def step(self, action):
        done = bool(self.rng.random() < self.p_end)
        return self._obs(), float(action == 1), done, False, {}


def make_model(
    variant: str,
    prefix: str,
    dict_obs: bool = False,
    shared: bool = True,
    batch_size: int = 13,
    memory_extra: dict | None = None,
    policy_extra: dict | None = None,
    env_p_end: float = 0.04,
    **kwargs,
) -> MemoPPO:
    env = DummyVecEnv([lambda i=i: RaggedEnv(i, p_end=env_p_end, dict_obs=dict_obs) for i in range(3)])
    memory = dict(variant=variant, d_model=16, n_layers=2, n_heads=2, d_ff=32, l_seg=4, l_sum=2, seg_jitter=0.0)
    memory.update(memory_extra or {})
    return MemoPPO(
        "MultiInputPolicy" if dict_obs else "MlpPolicy",
        env,
        n_steps=13,  # l_seg does not divide n_steps: segments straddle rollouts
        batch_size=batch_size,
        train_prefix=prefix,
        seed=0,
        policy_kwargs=dict(memory_kwargs=memory, shared_memory=shared, net_arch=[16], **(policy_extra or {})),
        **kwargs,
    )


def recompute_matches_rollout(model: MemoPPO) -> int:
    """Compare every loss step of the buffer; return how many were checked."""
    model.policy.set_training_mode(True)  # training mode: dropout is off and segments are fixed here
    checked = 0
    for batch in model.rollout_buffer.get(model.batch_size):
        actions = batch.actions.long().flatten() if isinstance(model.action_space, spaces.Discrete) else batch.actions
        with th.no_grad():
            values, log_prob, _ = model.policy.evaluate_actions(batch.observations, actions, batch.lstm_states)
        th.testing.assert_close(log_prob, batch.old_log_prob, atol=TOL, rtol=0)
        th.testing.assert_close(values.flatten(), batch.old_values, atol=TOL, rtol=0)
        checked += len(log_prob)
    return checked


def check_rollouts(model: MemoPPO, n_rollouts: int) -> None:
    """Collect rollouts, check every loss step against the training path, then update history and refresh."""
    model._setup_learn(total_timesteps=10_000, callback=None)
    callback = model._init_callback(None)
    for rollout in range(n_rollouts):
        assert model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
        if model.train_prefix == "window":
            model._set_windows()
        starts = model.rollout_buffer.episode_starts
        if rollout > 0:
            # Some env's first row continues a trial from an earlier rollout, others start fresh mid-rollout.
            assert (starts[0] == 0).any() and (starts[1:] > 0).any()
        assert recompute_matches_rollout(model) == model.n_steps * model.n_envs
        model._advance_history()
        model.refresh_memory()


ALL_PREFIXES = ["window", "grad", "no_grad", "state"]


@pytest.mark.parametrize("variant", ["memo", "rmt", "fct"])
@pytest.mark.parametrize("prefix", ALL_PREFIXES)
def test_rollout_log_probs_and_values_are_recomputed_by_training(variant, prefix):
    check_rollouts(make_model(variant, prefix), 3)


@pytest.mark.parametrize("variant", ["memo", "rmt", "fct"])
@pytest.mark.parametrize("window", [0, 1, 3])
def test_window_rows_continue_the_state_at_their_window_start(variant, window):
    """ "window" rows of trials from earlier rollouts start mid-history from a rebuilt state, and still agree."""
    model = make_model(variant, "window", prefix_grad_segments=window, env_p_end=0.01)
    model._setup_learn(total_timesteps=10_000, callback=None)
    callback = model._init_callback(None)
    used = 0
    for _ in range(5):
        assert model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
        model._set_windows()
        starts = model.rollout_buffer.window_starts
        lengths = model.trial_history.lengths
        l_seg = model.policy.memory_config.l_seg
        continuing = model.rollout_buffer.episode_starts[0] < 0.5
        expected = np.where(continuing, np.maximum(lengths // l_seg - window, 0) * l_seg, 0)
        np.testing.assert_array_equal(starts, expected)
        used += int((starts > 0).sum())
        assert recompute_matches_rollout(model) == model.n_steps * model.n_envs
        model._advance_history()
        model.refresh_memory()
    assert used > 0  # some rows really started from a window state


@pytest.mark.parametrize("prefix", ALL_PREFIXES)
def test_rows_split_inside_a_rollout(prefix):
    """batch_size < n_steps: rows are cut every 5 steps; "state" rows start from states stored mid-rollout."""
    constant = prefix in ("no_grad", "state")
    with pytest.warns(UserWarning, match="summary writer") if constant else contextlib.nullcontext():
        model = make_model("memo", prefix, batch_size=5)
    check_rollouts(model, 2)
    if prefix == "state":
        assert sorted(model.rollout_buffer.row_start_states) == [0, 5, 10]


@pytest.mark.parametrize("prefix", ALL_PREFIXES)
def test_no_inter_episode_attention_reads_inner_episode_starts_from_observations(prefix):
    model = make_model(
        "fct",
        prefix,
        dict_obs=True,
        memory_extra=dict(inter_episode_attention=False),
        policy_extra=dict(inner_episode_flag="episode_start"),
    )
    check_rollouts(model, 2)
    assert (model._last_lstm_states.pi.episode > 1).any()  # inner episodes were counted while acting


@pytest.mark.parametrize("prefix", ALL_PREFIXES)
@pytest.mark.parametrize("shared", [True, False])
def test_the_paper_fct_positions_read_inner_episode_starts_from_observations(prefix, shared):
    model = make_model(
        "fct",
        prefix,
        dict_obs=True,
        shared=shared,
        memory_extra=dict(fct_positions="paper", max_episode_steps=64),
        policy_extra=dict(inner_episode_flag="episode_start"),
    )
    check_rollouts(model, 2)
    state = model._last_lstm_states.pi
    assert (state.episode > 1).any()  # inner episodes were counted while acting
    assert (state.episode_step < state.trial_step).any()  # and the within-episode step restarted with them


@pytest.mark.parametrize(
    "memory_extra", [dict(inter_episode_attention=False), dict(fct_positions="paper", max_episode_steps=64)]
)
def test_memories_that_read_inner_episodes_need_the_flag(memory_extra):
    with pytest.raises(ValueError, match="inner_episode_flag"):
        make_model("fct", "grad", dict_obs=True, memory_extra=memory_extra)


def test_dict_observations_and_separate_critic():
    model = make_model("memo", "grad", dict_obs=True, shared=False)
    check_rollouts(model, 2)


@pytest.mark.parametrize("prefix", ALL_PREFIXES)
@pytest.mark.parametrize("shared", [True, False])
def test_features_skipping_the_memory_are_the_loss_steps_own(prefix, shared):
    """With ``skip_features``, the heads' features in training are each loss step's own, as when acting."""
    model = make_model("memo", prefix, shared=shared, policy_extra=dict(skip_features=True))
    assert model.policy.mlp_extractor.policy_net[0].in_features == 16 + model.policy.features_dim
    check_rollouts(model, 3)


@pytest.mark.parametrize("variant", ["memo", "rmt", "fct"])
def test_refresh_rebuilds_the_acting_state(variant):
    """After real updates, the refreshed acting state equals one rebuilt from scratch from the history."""
    model = make_model(variant, "grad", learning_rate=1e-2)
    weights_before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(3 * model.n_steps * model.n_envs)
    assert any(not th.equal(a, b) for a, b in zip(weights_before, model.policy.parameters(), strict=True))
    ongoing = [e for e in range(model.n_envs) if model.trial_history.lengths[e] > 0 and not model._last_episode_starts[e]]
    assert ongoing
    rebuilt = model.rebuild_state(ongoing)
    acting = model._last_lstm_states.pi.select(ongoing)
    for name in ("seg_len", "mem_len", "n_segments", "trial_step"):
        assert th.equal(getattr(acting, name), getattr(rebuilt.pi, name)), name
    assert_states_act_alike(model, ongoing, model._last_lstm_states.select(ongoing), rebuilt)


def assert_states_act_alike(model: MemoPPO, envs: list[int], a, b) -> None:
    """Two states of the given envs give the same next values and log-probabilities on the model's next observation."""
    obs = obs_as_tensor(model._last_obs, model.device)[envs]
    no_reset = th.zeros(len(envs), dtype=th.bool)
    model.policy.set_training_mode(False)
    with th.no_grad():
        _, v_a, lp_a, _ = model.policy.forward(obs, a, no_reset, deterministic=True)
        _, v_b, lp_b, _ = model.policy.forward(obs, b, no_reset, deterministic=True)
    th.testing.assert_close(v_a, v_b, atol=TOL, rtol=0)
    th.testing.assert_close(lp_a, lp_b, atol=TOL, rtol=0)


def test_without_refresh_the_cache_is_stale():
    """The refresh matters: with it off, acting diverges from the history after an update."""
    model = make_model("memo", "grad", learning_rate=1e-2, refresh=False)
    model.learn(3 * model.n_steps * model.n_envs)
    ongoing = [e for e in range(model.n_envs) if model.trial_history.lengths[e] > 4 and not model._last_episode_starts[e]]
    assert ongoing
    rebuilt = model.rebuild_state(ongoing)
    obs = obs_as_tensor(model._last_obs, model.device)[ongoing]
    no_reset = th.zeros(len(ongoing), dtype=th.bool)
    with th.no_grad():
        _, v_a, _, _ = model.policy.forward(obs, model._last_lstm_states.select(ongoing), no_reset)
        _, v_b, _, _ = model.policy.forward(obs, rebuilt, no_reset)
    assert (v_a - v_b).abs().max() > 1e-4

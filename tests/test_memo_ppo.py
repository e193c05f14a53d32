"""RecurrentPPO's test patterns, re-done for MemoPPO, plus spaces, predict, save/load, logging and errors."""

from __future__ import annotations

import csv
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import (
    FakeImageEnv,
    IdentityEnv,
    IdentityEnvBox,
    IdentityEnvMultiBinary,
    IdentityEnvMultiDiscrete,
)
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from sb3_memo import MemoPolicy, MemoPPO
from sb3_memo.common.buffers import MemoRolloutBuffer
from sb3_memo.common.type_aliases import ActorCriticStates

TINY = dict(d_model=16, n_layers=1, n_heads=2, d_ff=32, l_seg=8, l_sum=2)


def tiny_kwargs(**memory):
    return dict(memory_kwargs={**TINY, **memory}, net_arch=[16])


class ToDictWrapper(gym.Wrapper):
    """sb3-contrib's test wrapper: a Box observation as a Dict."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = spaces.Dict({"obs": self.env.observation_space})

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return {"obs": obs}, info

    def step(self, action):
        obs, *rest = self.env.step(action)
        return {"obs": obs}, *rest


class ObsSpaceEnv(gym.Env):
    """Random observations from any space, short random episodes."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space | None = None) -> None:
        self.observation_space, self.action_space = observation_space, action_space or spaces.Discrete(2)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.observation_space.seed(seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t += 1
        return self.observation_space.sample(), 0.0, self.t >= 10, False, {}


# ---------------------------------------------------------------------- test_lstm.py patterns
# sb3-contrib's tests/test_lstm.py calls, with only the names changed (MlpLstmPolicy -> MlpMemoPolicy, the LSTM's
# options -> the memory's): RecurrentPPO's default arguments, so batch_size=128 above n_steps=16 (a warning, then
# every minibatch is the rollout) and the default memory.
CRITIC_KWARGS = [
    {},
    dict(share_features_extractor=False, shared_memory=False),
    dict(shared_memory=False),
    dict(shared_memory=False, memory_kwargs=dict(d_model=8, n_heads=2, dropout=0.5, n_layers=2)),
    dict(detach_critic_memory=True),
    dict(memory_kwargs=dict(d_model=8, n_heads=2, dropout=0.5, n_layers=2)),
    dict(memory_kwargs=dict(variant="rmt")),
    dict(memory_kwargs=dict(variant="fct")),
]
WHOLE_ROLLOUT = pytest.mark.filterwarnings("ignore:batch_size=128 is larger than a rollout:UserWarning")


def learns_finitely(model: MemoPPO, steps: int) -> None:
    model.learn(total_timesteps=steps)
    assert model.num_timesteps >= steps
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


@WHOLE_ROLLOUT
@pytest.mark.parametrize("policy_kwargs", CRITIC_KWARGS)
def test_cnn(policy_kwargs):
    model = MemoPPO(
        "CnnMemoPolicy",
        FakeImageEnv(screen_height=40, screen_width=40, n_channels=3),
        n_steps=16,
        seed=0,
        policy_kwargs=dict(**policy_kwargs, features_extractor_kwargs=dict(features_dim=32)),
        n_epochs=2,
    )
    learns_finitely(model, 32)


@WHOLE_ROLLOUT
@pytest.mark.parametrize("policy_kwargs", CRITIC_KWARGS)
def test_policy_kwargs(policy_kwargs):
    model = MemoPPO("MlpMemoPolicy", "CartPole-v1", n_steps=16, seed=0, policy_kwargs=policy_kwargs)
    learns_finitely(model, 32)


def test_check():
    with pytest.raises(ValueError, match="shared_memory=False"):
        MemoPPO("MlpPolicy", "CartPole-v1", policy_kwargs=dict(share_features_extractor=False, shared_memory=True))
    with pytest.raises(ValueError, match="pass shared_memory=True, or drop detach_critic_memory"):
        MemoPPO("MlpPolicy", "CartPole-v1", policy_kwargs=dict(shared_memory=False, detach_critic_memory=True))


@WHOLE_ROLLOUT
@pytest.mark.parametrize("env", ["Pendulum-v1", "CartPole-v1"])
def test_run(env):
    learns_finitely(MemoPPO("MlpMemoPolicy", env, n_steps=16, seed=0), 32)


@WHOLE_ROLLOUT
def test_run_sde():
    model = MemoPPO("MlpMemoPolicy", "Pendulum-v1", n_steps=16, seed=0, sde_sample_freq=4, use_sde=True, clip_range_vf=0.1)
    learns_finitely(model, 200)


@WHOLE_ROLLOUT
@pytest.mark.parametrize("policy_kwargs", [{}, dict(shared_memory=False), CRITIC_KWARGS[3]])
def test_dict_obs(policy_kwargs):
    env = make_vec_env("CartPole-v1", n_envs=1, wrapper_class=ToDictWrapper)
    model = MemoPPO("MultiInputMemoPolicy", env, n_steps=32, policy_kwargs=policy_kwargs).learn(64)
    rewards, lengths = evaluate_policy(model, env, n_eval_episodes=3, warn=False, return_episode_rewards=True)
    assert len(rewards) == 3 and rewards == [float(n) for n in lengths]  # CartPole pays 1 per step


def test_multi_dimensional_box_action_space():
    env = ObsSpaceEnv(spaces.Box(-1, 1, (3,), np.float32), spaces.Box(-1, 1, (2, 2), np.float32))
    model = MemoPPO("MlpPolicy", env, n_steps=16, batch_size=16, seed=0, policy_kwargs=tiny_kwargs())
    model.learn(32)
    evaluate_policy(model, model.get_env(), n_eval_episodes=2, warn=False)
    action, _ = model.predict(env.observation_space.sample())
    assert action.shape == (2, 2)


@pytest.mark.parametrize("normalize_images", [True, False])
def test_channel_first_images_under_vec_normalize(normalize_images):
    env = DummyVecEnv([lambda: FakeImageEnv(screen_height=36, screen_width=36, n_channels=1, channel_first=True)])
    env = VecNormalize(env)  # float images: NatureCNN must refuse them unless normalize_images=False
    kwargs = dict(policy_kwargs={**tiny_kwargs(), "normalize_images": normalize_images}, n_steps=64, batch_size=64, seed=0)
    if normalize_images:
        with pytest.raises(AssertionError):
            MemoPPO("CnnPolicy", env, **kwargs)
    else:
        MemoPPO("CnnPolicy", env, **kwargs).learn(128)


def _deterministic_run():
    model = MemoPPO("MlpPolicy", "Pendulum-v1", n_steps=50, batch_size=50, n_epochs=2, seed=1, policy_kwargs=tiny_kwargs())
    model.learn(100)
    env = model.get_env()
    obs = env.reset()
    state, starts = None, np.ones(1, dtype=bool)
    total_action, total_reward = 0.0, 0.0
    for _ in range(100):
        action, state = model.predict(obs, state=state, episode_start=starts, deterministic=False)
        obs, reward, starts, _ = env.step(action)
        total_action += float(np.sum(action))
        total_reward += float(np.sum(reward))
    return total_action, total_reward


def test_deterministic_seeded_runs():
    assert _deterministic_run() == _deterministic_run()


def test_subproc_vec_env():
    env = make_vec_env("CartPole-v1", n_envs=2, vec_env_cls=SubprocVecEnv)
    model = MemoPPO("MlpPolicy", env, n_steps=16, batch_size=32, seed=0, policy_kwargs=tiny_kwargs())
    model.learn(64)
    actions, state = model.predict(env.reset())
    assert actions.shape == (2,) and state.pi.batch_size == 2
    env.close()


def test_callbacks_can_stop_training():
    model = MemoPPO("MlpPolicy", "CartPole-v1", n_steps=32, batch_size=32, seed=0, policy_kwargs=tiny_kwargs())
    stop = StopTrainingOnMaxEpisodes(max_episodes=2)
    model.learn(10_000, callback=stop)
    assert model.num_timesteps < 10_000


def test_eval_and_checkpoint_callbacks(tmp_path):
    model = MemoPPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, seed=0, policy_kwargs=tiny_kwargs())
    eval_cb = EvalCallback(make_vec_env("CartPole-v1", n_envs=2), eval_freq=32, n_eval_episodes=2, warn=False)
    model.learn(64, callback=CallbackList([eval_cb, CheckpointCallback(32, str(tmp_path))]), progress_bar=True)
    assert eval_cb.last_mean_reward > 0
    assert list(tmp_path.glob("*.zip"))


# ---------------------------------------------------------------------- spaces
@pytest.mark.parametrize(
    "obs_space",
    [
        spaces.Discrete(5),
        spaces.MultiDiscrete([3, 4]),
        spaces.MultiBinary(4),
        spaces.Box(0, 255, (8, 8, 1), np.uint8),
        spaces.Dict({"a": spaces.Box(-1, 1, (2,)), "b": spaces.MultiDiscrete([2, 3]), "c": spaces.Discrete(3)}),
    ],
)
def test_observation_spaces(obs_space):
    policy = "MultiInputPolicy" if isinstance(obs_space, spaces.Dict) else "MlpPolicy"
    model = MemoPPO(policy, ObsSpaceEnv(obs_space), n_steps=16, batch_size=16, seed=0, policy_kwargs=tiny_kwargs())
    model.learn(32)


@pytest.mark.parametrize(
    "env",
    [
        IdentityEnv(4),
        IdentityEnvMultiDiscrete(3),
        IdentityEnvMultiBinary(3),  # RecurrentPPO crashes here (uncast int8 actions)
        IdentityEnvBox(eps=0.5),
    ],
)
def test_action_spaces(env):
    model = MemoPPO("MlpPolicy", env, n_steps=16, batch_size=16, seed=0, policy_kwargs=tiny_kwargs())
    model.learn(32)
    action, _ = model.predict(env.observation_space.sample())
    assert env.action_space.contains(action.astype(env.action_space.dtype))


def test_unsupported_space_raises_a_value_error():
    env = ObsSpaceEnv(spaces.Tuple([spaces.Discrete(2), spaces.Discrete(3)]))
    with pytest.raises(ValueError, match="does not support Tuple observations"):
        MemoPPO("MlpPolicy", env)


# ---------------------------------------------------------------------- predict
def test_predict_shapes_and_state():
    env = make_vec_env("CartPole-v1", n_envs=3)
    model = MemoPPO("MlpPolicy", env, n_steps=16, batch_size=16, seed=0, policy_kwargs=tiny_kwargs())
    obs = env.reset()
    actions, state = model.predict(obs)
    assert actions.shape == (3,) and isinstance(state, ActorCriticStates) and state.pi.batch_size == 3
    single, single_state = model.predict(obs[0])  # a single observation is a batch of one
    assert np.shape(single) == () and single_state.pi.batch_size == 1
    with pytest.raises(ValueError, match="state holds 3 envs"):
        model.predict(obs[:2], state=state)
    # Threading the state changes the memory; resetting it with episode_start restores a fresh one.
    a1, s1 = model.predict(obs, deterministic=True)
    for _ in range(5):
        _, s1 = model.predict(obs, state=s1, deterministic=True)
    a2, _ = model.predict(obs, state=s1, episode_start=np.ones(3, dtype=bool), deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    assert (s1.pi.trial_step == 1).all()


def test_the_old_state_name_still_imports_with_a_warning():
    with pytest.warns(DeprecationWarning, match="ActorCriticStates"):
        from sb3_memo.common.type_aliases import MemoStates
    assert MemoStates is ActorCriticStates


def test_state_rows_keep_the_acting_state_given_to_add():
    """With ``prefix="state"``, ``add`` keeps its ``memo_states`` where a row may start (every ``row_len`` steps)."""
    space, actions = spaces.Box(-1, 1, (1,), np.float32), spaces.Discrete(2)
    with pytest.raises(ValueError, match="initial_state"):
        MemoRolloutBuffer(4, space, actions, "cpu", prefix="state")
    buffer = MemoRolloutBuffer(4, space, actions, "cpu", row_len=2, prefix="state", initial_state=lambda n: None)
    step = (np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1), np.zeros(1), th.zeros(1), th.zeros(1))
    with pytest.raises(ValueError, match="memo_states"):
        buffer.add(*step)
    for t in range(4):
        buffer.add(*step, memo_states=f"state before step {t}" if buffer.needs_memo_states() else None)
    assert buffer.row_start_states == {0: "state before step 0", 2: "state before step 2"}


def test_predict_is_deterministic_in_eval_mode_with_dropout():
    model = MemoPPO("MlpPolicy", "CartPole-v1", seed=0, policy_kwargs=tiny_kwargs(dropout=0.5))
    obs = model.get_env().reset()
    a = [model.predict(obs, deterministic=True)[0] for _ in range(3)]
    assert all(np.array_equal(a[0], x) for x in a)


# ---------------------------------------------------------------------- save / load
def test_save_load(tmp_path):
    env = make_vec_env("CartPole-v1", n_envs=2)
    model = MemoPPO("MlpPolicy", env, n_steps=16, batch_size=16, seed=0, policy_kwargs=tiny_kwargs())
    model.learn(64)
    obs = env.reset()
    state = model.policy.initial_state(2)
    for _ in range(11):  # crosses a segment close
        _, state = model.predict(obs, state=state)
    before = model.predict(obs, state=state.clone(), deterministic=True)[0]
    model.save(tmp_path / "memo")
    loaded = MemoPPO.load(tmp_path / "memo", env=env)
    after = loaded.predict(obs, state=state.clone(), deterministic=True)[0]
    np.testing.assert_array_equal(before, after)
    for p, q in zip(model.policy.parameters(), loaded.policy.parameters(), strict=True):
        assert th.equal(p, q)
    loaded.learn(32)  # learning continues
    # Another number of envs.
    bigger = MemoPPO.load(tmp_path / "memo", env=make_vec_env("CartPole-v1", n_envs=3))
    bigger.learn(48)
    assert bigger._last_lstm_states.pi.batch_size == 3


def test_policy_save_load(tmp_path):
    model = MemoPPO(
        "MlpPolicy", "CartPole-v1", seed=0, policy_kwargs=tiny_kwargs(variant="rmt", l_seg=6), n_steps=16, batch_size=16
    )
    obs = model.get_env().reset()
    model.policy.save(tmp_path / "policy.pth")
    policy = MemoPolicy.load(tmp_path / "policy.pth")
    assert policy.memory_config == model.policy.memory_config
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_skip_features_is_saved(tmp_path):
    model = MemoPPO(
        "MlpPolicy", "CartPole-v1", seed=0, n_steps=16, batch_size=16, policy_kwargs={**tiny_kwargs(), "skip_features": True}
    )
    model.learn(32)
    model.save(tmp_path / "memo")
    loaded = MemoPPO.load(tmp_path / "memo")
    assert loaded.policy.skip_features
    for p, q in zip(model.policy.parameters(), loaded.policy.parameters(), strict=True):
        assert th.equal(p, q)
    obs = model.get_env().reset()
    state = model.policy.initial_state(1)
    np.testing.assert_array_equal(
        model.predict(obs, state=state.clone(), deterministic=True)[0],
        loaded.predict(obs, state=state.clone(), deterministic=True)[0],
    )


def test_live_cache_is_not_saved(tmp_path):
    model = MemoPPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, seed=0, policy_kwargs=tiny_kwargs())
    model.learn(32)
    model.save(tmp_path / "m")
    import zipfile

    data = zipfile.ZipFile(tmp_path / "m.zip").read("data").decode()
    assert "_last_lstm_states" not in data and "trial_history" not in data


# ---------------------------------------------------------------------- logging and errors
def test_memory_logging_and_tensorboard(tmp_path):
    model = MemoPPO(
        "MlpPolicy",
        "CartPole-v1",
        n_steps=32,
        batch_size=32,
        seed=0,
        policy_kwargs=tiny_kwargs(),
        tensorboard_log=str(tmp_path),
    )
    model.learn(64)
    logger = configure(str(tmp_path / "csv"), ["csv"])
    model.set_logger(logger)
    model.learn(64, reset_num_timesteps=False)
    header = (tmp_path / "csv" / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("memory/attended_tokens", "memory/summaries_held", "memory/refresh_s", "memory/history_truncated_steps"):
        assert key in header
    assert any(tmp_path.glob("MemoPPO_1/events.out.tfevents*"))


def test_update_logs_the_gradient_norm_of_each_module(tmp_path):
    """With its own critic core, the critic's memory gets the value loss's gradient and the actor's does not."""
    model = MemoPPO(
        "MlpPolicy",
        "CartPole-v1",
        n_steps=32,
        batch_size=32,
        n_epochs=2,
        seed=0,
        vf_coef=0.0,
        policy_kwargs={**tiny_kwargs(), "shared_memory": False},
    )
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(64)  # SB3 writes an update's train/ keys with the next rollout's
    row = list(csv.DictReader((tmp_path / "progress.csv").open()))[-1]
    norms = {k.removeprefix("train/grad_norm/"): float(v) for k, v in row.items() if k.startswith("train/grad_norm/")}
    assert {"memory", "memory_in", "mlp_extractor", "action_net"} <= set(norms)
    assert all(np.isfinite(v) for v in norms.values()) and norms["memory"] > 0
    assert norms.get("critic_memory", 0.0) == 0.0  # vf_coef=0: nothing reaches the critic's own core


def test_grad_norms_are_each_modules_total_norm():
    """The fused per-module norms equal ``get_total_norm`` of each module's gradients; modules without any are left out."""
    model = MemoPPO("MlpPolicy", "CartPole-v1", n_steps=32, batch_size=32, seed=0, policy_kwargs=tiny_kwargs())
    modules = [(name, list(module.parameters())) for name, module in model.policy.named_children()]
    gen = th.Generator().manual_seed(0)
    for name, params in modules:
        for p in params:
            p.grad = None if name == "action_net" else th.randn(p.shape, generator=gen)
    norms: dict[str, list[th.Tensor]] = {}
    for _ in range(2):
        MemoPPO._note_grad_norms(modules, norms)
    expected = {
        name: th.nn.utils.get_total_norm([p.grad for p in params])
        for name, params in modules
        if params and name != "action_net"
    }
    assert set(norms) == set(expected) and "memory" in norms
    for name, value in expected.items():
        assert len(norms[name]) == 2
        th.testing.assert_close(norms[name][0], value)


@pytest.mark.parametrize("detach", [False, True])
def test_detached_critic_keeps_the_value_loss_out_of_the_shared_memory(tmp_path, detach):
    """With ``detach_critic_memory``, the value loss trains only the critic's head; without, the shared trunk too."""
    model = MemoPPO(
        "MlpPolicy",
        "CartPole-v1",
        n_steps=32,
        batch_size=32,
        n_epochs=1,
        seed=0,
        policy_kwargs={**tiny_kwargs(), "detach_critic_memory": detach},
    )
    model.learn(32)
    buffer, policy = model.rollout_buffer, model.policy
    policy.set_training_mode(True)
    samples = next(buffer.get(model.batch_size))
    values, log_prob, _ = policy.evaluate_actions(samples.observations, samples.actions.long().flatten(), samples.lstm_states)
    trunk = [*policy.memory.parameters(), *policy.memory_in.parameters()]
    value_grads = th.autograd.grad(values.sum(), trunk, allow_unused=True, retain_graph=True)
    reached = [g is not None and bool(g.abs().sum() > 0) for g in value_grads]
    assert not any(reached) if detach else all(reached)
    head = th.autograd.grad(values.sum(), [*policy.value_net.parameters()], allow_unused=True, retain_graph=True)
    assert all(g is not None and g.abs().sum() > 0 for g in head)
    policy_grads = th.autograd.grad(log_prob.sum(), trunk, allow_unused=True)
    assert all(g is not None and g.abs().sum() > 0 for g in policy_grads)  # the policy loss still trains the memory
    model.save(tmp_path / "model")
    assert MemoPPO.load(tmp_path / "model").policy.detach_critic_memory is detach


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(policy_kwargs=dict(memory_kwargs=dict(l_seg=4, l_sum=4))), "l_sum < l_seg"),
        (dict(policy_kwargs=dict(memory_kwargs=dict(varient="memo"))), "Unknown memory_kwargs"),
        (dict(batch_size=0, n_steps=16), "batch_size must be >= 1"),
        (dict(old_policy="acting"), "Unknown old_policy"),
        (dict(train_prefix="cached"), "Unknown train_prefix"),
        (dict(train_prefix="state", prefix_grad_segments=2), "prefix_grad_segments"),
        (dict(max_history=0), "max_history"),
    ],
)
def test_bad_configs_raise_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MemoPPO("MlpPolicy", "CartPole-v1", **kwargs)


class NaNEnv(ObsSpaceEnv):
    def step(self, action):
        obs, *rest = super().step(action)
        obs = obs.copy()
        if self.t == 3:
            obs[0] = np.nan
        return obs, *rest


def test_nan_observation_names_env_and_step():
    env = DummyVecEnv([lambda: ObsSpaceEnv(spaces.Box(-1, 1, (2,))), lambda: NaNEnv(spaces.Box(-1, 1, (2,)))])
    model = MemoPPO("MlpPolicy", env, n_steps=16, batch_size=16, policy_kwargs=tiny_kwargs())
    with pytest.raises(ValueError, match=r"Env 1 returned a NaN or inf observation at timestep 6"):
        model.learn(32)


def test_short_rows_warn_that_the_summary_writer_gets_no_gradient():
    with pytest.warns(UserWarning, match="summary writer"):
        MemoPPO("MlpPolicy", "CartPole-v1", n_steps=12, batch_size=12, train_prefix="no_grad", policy_kwargs=tiny_kwargs())


@pytest.mark.parametrize(("prefix", "k", "warns"), [("window", 0, False), ("window", None, False), ("grad", 0, True)])
def test_short_rows_warn_only_where_the_prefix_is_constant(prefix, k, warns):
    """A window of no whole segment keeps its gradients; ``"grad"`` with none runs a constant prefix."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        MemoPPO(
            "MlpPolicy",
            "CartPole-v1",
            n_steps=12,
            batch_size=12,
            train_prefix=prefix,
            prefix_grad_segments=k,
            policy_kwargs=tiny_kwargs(),
        )
    assert any("summary writer" in str(w.message) for w in caught) == warns


def test_batch_size_above_the_rollout_warns_and_trains():
    """RecurrentPPO's default batch_size=128 with n_steps=16: a warning, and every minibatch is the rollout."""
    with pytest.warns(UserWarning, match="whole rollout"):
        model = MemoPPO("MlpMemoPolicy", "CartPole-v1", n_steps=16, seed=0, policy_kwargs=tiny_kwargs())
    model.learn(32)
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


def test_batch_size_one_with_advantage_normalisation_is_an_error():
    with pytest.raises(ValueError, match="normalize_advantage"):
        MemoPPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=1, policy_kwargs=tiny_kwargs())
    model = MemoPPO(
        "MlpPolicy", "CartPole-v1", n_steps=4, batch_size=1, normalize_advantage=False, policy_kwargs=tiny_kwargs()
    )
    model.learn(8)
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


def test_a_rollout_of_one_transition_with_advantage_normalisation_is_an_error():
    """Stock PPO refuses n_steps * n_envs = 1 for the same reason (a NaN advantage std)."""
    with pytest.raises(ValueError, match=r"n_steps \* n_envs = 1"):
        MemoPPO("MlpPolicy", "CartPole-v1", n_steps=1, policy_kwargs=tiny_kwargs())
    model = MemoPPO("MlpPolicy", "CartPole-v1", n_steps=1, normalize_advantage=False, policy_kwargs=tiny_kwargs())
    model.learn(4)
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


def test_schedules_never_see_a_negative_progress():
    """learn(40) with 16-step rollouts ends at 48 steps: SB3 would call the last update's schedules at -0.2."""
    seen: list[float] = []

    def linear(progress_remaining: float) -> float:
        seen.append(progress_remaining)
        return progress_remaining * 1e-3

    model = MemoPPO(
        "MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, n_epochs=1, learning_rate=linear, clip_range=linear,
        seed=0, policy_kwargs=tiny_kwargs(),
    )  # fmt: skip
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(40)
    assert model.num_timesteps == 48
    assert min(seen) == 0.0 and seen[-1] == 0.0
    assert model.policy.optimizer.param_groups[0]["lr"] == 0.0
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))


def test_a_remainder_of_one_transition_is_not_its_own_minibatch():
    """n_steps=33, batch_size=32: the packer would leave a minibatch of 1 (NaN advantage std); it is merged."""
    model = MemoPPO("MlpPolicy", "CartPole-v1", n_steps=33, batch_size=32, n_epochs=2, seed=0, policy_kwargs=tiny_kwargs())
    model.learn(66)
    assert all(th.isfinite(p).all() for p in model.policy.parameters())
    sizes = [len(b.actions) for b in model.rollout_buffer.get(model.batch_size)]
    assert sum(sizes) == 33 and min(sizes) > 1


# ---------------------------------------------------------------------- predict() guards
def test_predict_advances_every_memory_core():
    """With a critic core of its own, predict() advances both cores: the state stays one trial."""
    model = MemoPPO(
        "MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, policy_kwargs={**tiny_kwargs(), "shared_memory": False}
    )
    env = model.get_env()
    obs, state = env.reset(), None
    for _ in range(6):
        _, state = model.predict(obs, state=state, episode_start=np.zeros(1, dtype=bool))
    assert int(state.pi.trial_step[0]) == int(state.vf.trial_step[0]) == 6
    # A value computed from the predicted state equals one from a state that acted with forward().
    acted = model.policy.initial_state(1)
    obs = env.reset()
    states = [model.policy.initial_state(1), acted]
    with th.no_grad():
        for _ in range(3):
            obs_t = th.as_tensor(obs)
            model.policy.predict(obs, state=states[0], episode_start=np.zeros(1, dtype=bool))
            model.policy.forward(obs_t, states[1], th.zeros(1, dtype=th.bool))
            obs = env.step(np.zeros(1, dtype=np.int64))[0]
        v0 = model.policy.predict_values(th.as_tensor(obs), states[0].clone(), th.zeros(1, dtype=th.bool))
        v1 = model.policy.predict_values(th.as_tensor(obs), states[1].clone(), th.zeros(1, dtype=th.bool))
    th.testing.assert_close(v0, v1)


@pytest.mark.parametrize("length", [0, 1, 3])
def test_predict_checks_the_length_of_episode_start(length):
    model = MemoPPO("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2), n_steps=16, batch_size=16, policy_kwargs=tiny_kwargs())
    obs = model.get_env().reset()
    with pytest.raises(ValueError, match="episode_start has"):
        model.predict(obs, episode_start=np.zeros(length, dtype=bool))


def test_predict_rejects_a_nan_observation_and_the_state_stays_usable():
    model = MemoPPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, policy_kwargs=tiny_kwargs())
    obs = model.get_env().reset()
    _, state = model.predict(obs)
    bad = obs.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN or inf observation"):
        model.predict(bad, state=state)
    _, state = model.predict(obs, state=state, episode_start=np.ones(1, dtype=bool))
    assert all(th.isfinite(t).all() for t in (state.pi.k, state.pi.v))


@pytest.mark.parametrize(
    "other",
    [dict(d_model=32), dict(n_layers=2), dict(l_seg=16), dict(l_sum=4), dict(variant="rmt")],
)
def test_predict_rejects_a_state_of_another_memory(other):
    model = MemoPPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, policy_kwargs=tiny_kwargs())
    stranger = MemoPPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, policy_kwargs=tiny_kwargs(**other))
    obs = model.get_env().reset()
    _, state = stranger.predict(obs)
    key = next(iter(other))
    with pytest.raises(ValueError, match=f"another memory config: {key}="):
        model.predict(obs, state=state)


def test_predict_rejects_a_state_without_the_critic_core():
    shared = MemoPPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, policy_kwargs=tiny_kwargs())
    separate = MemoPPO(
        "MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, policy_kwargs={**tiny_kwargs(), "shared_memory": False}
    )
    obs = shared.get_env().reset()
    _, state = shared.predict(obs)
    with pytest.raises(ValueError, match="separate critic"):
        separate.predict(obs, state=state)


class NaNAtEndEnv(ObsSpaceEnv):
    """Finite observations, except the terminal observation of each episode (or the rollout's last new_obs)."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        if self.t >= 10:
            return np.full_like(obs, np.nan), reward, False, True, info  # truncated: bootstrapped from it
        return obs, reward, terminated, truncated, info


def test_nan_in_the_observations_memo_ppo_bootstraps_from_is_caught():
    env = DummyVecEnv([lambda: NaNAtEndEnv(spaces.Box(-1, 1, (2,)))])
    model = MemoPPO("MlpPolicy", env, n_steps=16, batch_size=16, policy_kwargs=tiny_kwargs())
    with pytest.raises(ValueError, match="NaN or inf observation"):
        model.learn(32)
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


class NaNAfterRolloutEnv(ObsSpaceEnv):
    """Finite observations, except the one after step 16: the rollout's last ``new_obs``, never acted on."""

    def step(self, action):
        obs, reward, _, _, info = super().step(action)
        obs = np.full_like(obs, np.nan) if self.t == 16 else obs
        return obs, reward, False, False, info


def test_nan_in_the_last_new_obs_of_a_rollout_is_caught_before_the_update():
    env = DummyVecEnv([lambda: NaNAfterRolloutEnv(spaces.Box(-1, 1, (2,)))])
    model = MemoPPO("MlpPolicy", env, n_steps=16, batch_size=16, policy_kwargs=tiny_kwargs())
    with pytest.raises(ValueError, match="NaN or inf observation"):
        model.learn(16)
    assert model._n_updates == 0
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


def test_load_of_another_algorithms_file_names_it(tmp_path):
    from sb3_contrib import RecurrentPPO
    from stable_baselines3 import PPO

    RecurrentPPO("MlpLstmPolicy", "CartPole-v1", n_steps=16, batch_size=16).save(tmp_path / "rppo")
    PPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16).save(tmp_path / "ppo")
    with pytest.raises(ValueError, match="RecurrentActorCriticPolicy model, not a MemoPPO one"):
        MemoPPO.load(tmp_path / "rppo.zip")
    with pytest.raises(ValueError, match="ActorCriticPolicy model, not a MemoPPO one"):
        MemoPPO.load(tmp_path / "ppo.zip")


def test_load_without_reset_warns_that_trials_restart(tmp_path):
    model = MemoPPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, policy_kwargs=tiny_kwargs())
    model.learn(32)
    model.save(tmp_path / "memo")
    with pytest.warns(UserWarning, match="ongoing trials' memory"):
        loaded = MemoPPO.load(tmp_path / "memo.zip", env=model.get_env(), force_reset=False)
    assert loaded._last_episode_starts.all()
    loaded.learn(32, reset_num_timesteps=False)

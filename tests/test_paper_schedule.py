"""
The paper's training recipe as options of MemoPPO: GAE across or within inner episodes (``gae_boundary``),
ReLIC's partial updates inside a rollout (``partial_updates``) and the AC baseline's initialisation from a
trained full-context transformer (``init_from``).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_memo import MemoPPO
from sb3_memo.common.buffers import MemoRolloutBuffer
from sb3_memo.common.wrappers import make_trial_vec_env

TOL = 1e-5
MEMORY = dict(d_model=16, n_layers=2, n_heads=2, d_ff=32, l_seg=4, l_sum=2, seg_jitter=0.0)


class ShortEpisodes(gym.Env):
    """Random observations; episodes of 2 to 4 steps, reward 1 on the last one (an inner env for trials)."""

    def __init__(self, seed: int = 0) -> None:
        self.observation_space = spaces.Box(-1, 1, (3,), np.float32)
        self.action_space = spaces.Discrete(2)
        self.rng = np.random.default_rng(seed)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.left = int(self.rng.integers(2, 5))
        return self.rng.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        self.left -= 1
        return self.rng.uniform(-1, 1, 3).astype(np.float32), float(self.left == 0), self.left == 0, False, {}


class RaggedEnv(gym.Env):
    """Random observations; episodes end at random (no inner episodes): ragged trials."""

    def __init__(self, seed: int, p_end: float = 0.04, n_actions: int = 3) -> None:
        self.observation_space = spaces.Box(-1, 1, (3,), np.float32)
        self.action_space = spaces.Discrete(n_actions)
        self.rng = np.random.default_rng(seed)
        self.p_end = p_end

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.rng.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        return (
            self.rng.uniform(-1, 1, 3).astype(np.float32),
            float(action == 1),
            bool(self.rng.random() < self.p_end),
            False,
            {},
        )


def trial_env(n_envs: int = 2, trial_episodes: int = 3, flatten: bool = True):
    # Trials end with an inner episode: time_feature=False reports the end as a truncation, which SB3 bootstraps.
    return make_trial_vec_env(
        lambda seed=0: ShortEpisodes(seed),
        n_envs=n_envs,
        trial_episodes=trial_episodes,
        seed=0,
        trial_kwargs=dict(flatten=flatten),
    )


def ragged_env(n_envs: int = 3, n_actions: int = 3):
    return DummyVecEnv([lambda i=i: RaggedEnv(i, n_actions=n_actions) for i in range(n_envs)])


def make_model(env, variant: str = "memo", prefix: str = "grad", n_steps: int = 12, **kwargs) -> MemoPPO:
    memory = dict(MEMORY, variant=variant, **kwargs.pop("memory_extra", {}))
    return MemoPPO(
        "MultiInputPolicy" if isinstance(env.observation_space, spaces.Dict) else "MlpPolicy",
        env,
        n_steps=n_steps,
        batch_size=kwargs.pop("batch_size", 13),
        train_prefix=prefix,
        seed=0,
        policy_kwargs=dict(memory_kwargs=memory, net_arch=[16], **kwargs.pop("policy_extra", {})),
        **kwargs,
    )


def collect(model: MemoPPO, setup: bool = True) -> None:
    """One rollout (with its partial updates) without the update at its end; ``setup=False`` continues the trials."""
    if setup:
        model._setup_learn(total_timesteps=10_000, callback=None)
    assert model.collect_rollouts(model.env, model._init_callback(None), model.rollout_buffer, model.n_steps)


def reference_gae(buffer: MemoRolloutBuffer, last_values: np.ndarray, dones: np.ndarray, inner: bool) -> np.ndarray:
    """GAE written out once more, from the buffer's arrays."""
    n = buffer.buffer_size
    advantages, gae = np.zeros_like(buffer.rewards), 0.0
    for t in reversed(range(n)):
        starts_next = dones if t == n - 1 else buffer.episode_starts[t + 1]
        values_next = last_values if t == n - 1 else buffer.values[t + 1]
        keep = (1.0 - starts_next) * (1.0 - (buffer.inner_episode_ends[t] if inner else 0.0))
        delta = buffer.rewards[t] + buffer.gamma * values_next * keep - buffer.values[t]
        gae = delta + buffer.gamma * buffer.gae_lambda * keep * gae
        advantages[t] = gae
    return advantages


# ---------------------------------------------------------------------- gae_boundary
def hand_buffer(boundary: str) -> MemoRolloutBuffer:
    """One env, 4 steps: an inner episode ends on step 1 (the trial goes on)."""
    space = spaces.Box(-1, 1, (1,), np.float32)
    buffer = MemoRolloutBuffer(4, space, spaces.Discrete(2), "cpu", gae_lambda=0.5, gamma=0.5, n_envs=1, gae_boundary=boundary)
    for t, (reward, value) in enumerate(zip([1.0, 0.0, 2.0, 1.0], [0.5, 0.4, 0.3, 0.2], strict=True)):
        buffer.mark_inner_episode_ends(np.array([t == 1]))
        buffer.add(np.zeros((1, 1)), np.zeros((1, 1)), np.array([reward]), np.array([t == 0]), th.tensor([value]), th.zeros(1))
    return buffer


@pytest.mark.parametrize(
    ("boundary", "expected"),
    [
        # delta_t = r_t + 0.5 V_{t+1} - V_t; A_t = delta_t + 0.25 A_{t+1}; V_4 = 0.1
        ("trial", [0.7 + 0.25 * 0.253125, -0.25 + 0.25 * 2.0125, 1.8 + 0.25 * 0.85, 0.85]),
        # step 1 ends its episode: delta_1 = 0 - 0.4, and nothing of steps 2-3 flows back past it
        ("inner_episode", [0.7 + 0.25 * -0.4, -0.4, 1.8 + 0.25 * 0.85, 0.85]),
    ],
)
def test_gae_by_hand(boundary, expected):
    buffer = hand_buffer(boundary)
    buffer.compute_returns_and_advantage(th.tensor([0.1]), np.array([False]))
    np.testing.assert_allclose(buffer.advantages[:, 0], expected, atol=1e-6)
    np.testing.assert_allclose(buffer.returns[:, 0], np.add(expected, [0.5, 0.4, 0.3, 0.2]), atol=1e-6)


def test_gae_over_the_first_steps_bootstraps_from_the_next_value():
    """A partial update's GAE covers the steps so far, bootstrapped from the next observation's value."""
    buffer = hand_buffer("trial")
    buffer.compute_returns_and_advantage(th.tensor([0.3]), np.array([False]), n_steps=2)
    np.testing.assert_allclose(buffer.advantages[:, 0], [0.7 + 0.25 * -0.25, -0.25, 0.0, 0.0], atol=1e-6)


def test_trial_gae_is_sb3s():
    rng = np.random.default_rng(0)
    space = spaces.Box(-1, 1, (1,), np.float32)
    ours = MemoRolloutBuffer(9, space, spaces.Discrete(2), "cpu", gae_lambda=0.9, gamma=0.97, n_envs=3)
    sb3 = RolloutBuffer(9, space, spaces.Discrete(2), "cpu", gae_lambda=0.9, gamma=0.97, n_envs=3)
    for _ in range(9):
        step = (np.zeros((3, 1)), np.zeros((3, 1)), rng.normal(size=3), rng.random(3) < 0.2, th.randn(3), th.zeros(3))
        ours.mark_inner_episode_ends(rng.random(3) < 0.5)  # ignored by "trial"
        ours.add(*step)
        sb3.add(*step)
    last, dones = th.randn(3), rng.random(3) < 0.3
    ours.compute_returns_and_advantage(last, dones)
    sb3.compute_returns_and_advantage(last, dones)
    np.testing.assert_allclose(ours.advantages, sb3.advantages, atol=1e-6)
    np.testing.assert_allclose(ours.returns, sb3.returns, atol=1e-6)


def test_inner_episode_ends_come_from_the_trial_wrapper():
    """With a VecEnv of trials: the marks are TrialWrapper's inner-episode ends, and GAE stops there."""
    models = {}
    for boundary in ("trial", "inner_episode"):  # one after the other: both act from the same seeded RNG state
        models[boundary] = make_model(trial_env(), gae_boundary=boundary, n_steps=16)
        collect(models[boundary])
    buffer = models["inner_episode"].rollout_buffer
    # The next observation's inner-episode-start flag (TrialWrapper's last feature) says where episodes ended;
    # with trial_episodes every trial ends with an inner episode.
    next_flags = buffer.observations[1:, :, -1]
    np.testing.assert_array_equal(buffer.inner_episode_ends[:-1], next_flags)
    assert buffer.inner_episode_ends.sum() > buffer.episode_starts[1:].sum() > 0  # trials of several episodes
    other = models["trial"].rollout_buffer
    np.testing.assert_array_equal(other.observations, buffer.observations)  # the same rollout
    last_values = th.as_tensor(buffer.values[-1])  # only for the parity check below: any values will do
    for name, model in models.items():
        b = model.rollout_buffer
        b.compute_returns_and_advantage(last_values, np.zeros(2, dtype=bool))
        np.testing.assert_allclose(
            b.advantages, reference_gae(b, last_values.numpy(), np.zeros(2), name == "inner_episode"), atol=1e-6
        )
    # A trial cut off where an inner episode ends: bootstrapped into the reward with "trial", not with "inner_episode".
    ends = buffer.episode_starts[1:] > 0.5
    np.testing.assert_array_equal(buffer.rewards[:-1][ends], 1.0)
    assert np.all(other.rewards[:-1][ends] != 1.0)
    assert not np.allclose(buffer.advantages, other.advantages)


def test_inner_episode_boundary_is_a_no_op_without_trials():
    models = []
    for boundary in ("trial", "inner_episode"):
        models.append(make_model(ragged_env(), gae_boundary=boundary))
        collect(models[-1])
    a, b = (m.rollout_buffer for m in models)
    assert not b.inner_episode_ends.any()
    np.testing.assert_array_equal(a.advantages, b.advantages)
    np.testing.assert_array_equal(a.returns, b.returns)


def test_bad_options_are_errors():
    with pytest.raises(ValueError, match="gae_boundary"):
        make_model(ragged_env(), gae_boundary="episode")
    with pytest.raises(ValueError, match="not a multiple of 4"):
        make_model(ragged_env(), partial_updates=3, n_steps=10)
    with pytest.raises(ValueError, match="partial_updates must be"):
        make_model(ragged_env(), partial_updates=-1)
    with pytest.raises(ValueError, match="init_from must be"):
        make_model(ragged_env(), init_from=3)
    with pytest.raises(FileNotFoundError, match="init_from"):
        make_model(ragged_env(), init_from="no/such/model")


# ---------------------------------------------------------------------- partial_updates
def test_partial_updates_follow_the_schedule(monkeypatch):
    model = make_model(ragged_env(), partial_updates=3, n_epochs=2)
    ranges = []
    update = model._ppo_update

    def spy(partial: bool = False) -> None:
        ranges.append((model.rollout_buffer.loss_range, partial))
        update(partial)

    monkeypatch.setattr(model, "_ppo_update", spy)
    model.learn(2 * model.n_steps * model.n_envs)
    one_rollout = [((0, 3), True), ((3, 6), True), ((6, 9), True), ((0, 12), False)]
    assert ranges == 2 * one_rollout
    assert model._n_updates == 2 * 4 * model.n_epochs


def recompute_matches_acting(model: MemoPPO) -> int:
    """The buffer's loss steps, acted with the current weights, recomputed by the training path."""
    if model.train_prefix == "window":
        model._set_windows()
    model.policy.set_training_mode(True)
    checked = 0
    for batch in model.rollout_buffer.get(model.batch_size):
        with th.no_grad():
            values, log_prob, _ = model.policy.evaluate_actions(
                batch.observations, batch.actions.long().flatten(), batch.lstm_states
            )
        th.testing.assert_close(log_prob, batch.old_log_prob, atol=TOL, rtol=0)
        th.testing.assert_close(values.flatten(), batch.old_values, atol=TOL, rtol=0)
        checked += len(log_prob)
    return checked


@pytest.mark.parametrize("variant", ["memo", "fct"])
@pytest.mark.parametrize("prefix", ["window", "grad", "no_grad", "state"])
def test_partial_updates_keep_acting_and_training_equal(variant, prefix, monkeypatch):
    """
    Before every partial update, the steps acted since the previous one (with the cache refreshed after it)
    are what training recomputes: the refresh inside the rollout rebuilt the acting memory with the new weights.
    """
    model = make_model(ragged_env(), variant, prefix, partial_updates=3, learning_rate=1e-2)
    update, checked, changed = model._ppo_update, [], []

    def check_then_update(partial: bool = False) -> None:
        if partial:
            start, end = model.rollout_buffer.loss_range
            assert recompute_matches_acting(model) == (end - start) * model.n_envs
            checked.append(start)
        before = [p.detach().clone() for p in model.policy.parameters()]
        update(partial)
        changed.append(any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True)))

    monkeypatch.setattr(model, "_ppo_update", check_then_update)
    model.learn(3 * model.n_steps * model.n_envs)  # trials continue across rollouts (from the trial history)
    assert checked == 3 * [0, 3, 6] and all(changed)


@pytest.mark.parametrize("prefix", ["window", "grad", "state"])
def test_the_last_part_of_a_rollout_is_acted_with_the_last_partial_update(prefix):
    model = make_model(ragged_env(), "memo", prefix, partial_updates=2, learning_rate=1e-2)
    model.learn(model.n_steps * model.n_envs)  # one full rollout and update: the next one continues its trials
    collect(model, setup=False)  # its partial updates ran; the full update did not
    assert (model.rollout_buffer.episode_starts[0] == 0).any()
    if prefix == "state":  # rows start at the rollout start and where each partial update's loss range begins
        assert sorted(model.rollout_buffer.row_start_states) == [0, 4, 8]
    model.rollout_buffer.set_loss_range(8, 12)
    assert recompute_matches_acting(model) == 4 * model.n_envs


def test_full_update_after_partial_updates_recomputes_the_old_policy():
    """The full update's old log-probabilities are the pre-update weights', for steps acted before partial updates."""
    model = make_model(ragged_env(), partial_updates=2, learning_rate=1e-2, old_policy="update")
    collect(model)
    buffer = model.rollout_buffer
    acted = buffer.log_probs.copy()
    buffer.set_loss_range(0, 12)
    model._recompute_old_policy()
    buffer.recompute_returns_and_advantage()
    assert not np.allclose(buffer.log_probs[:4], acted[:4], atol=TOL)  # acted before the first partial update
    np.testing.assert_allclose(buffer.log_probs[8:], acted[8:], atol=TOL)  # acted with these weights
    assert recompute_matches_acting(model) == 12 * model.n_envs


@pytest.mark.parametrize("old_policy", ["update", "behaviour"])
def test_only_update_recomputes_the_old_policy_of_the_full_update(old_policy):
    """The full update after partial updates recomputes the stale old policy with ``"update"``; the default keeps it."""
    model = make_model(ragged_env(), partial_updates=2, old_policy=old_policy)
    collect(model)
    recomputed, recompute = [], model._recompute_old_policy
    model._recompute_old_policy = lambda: (recomputed.append(True), recompute())
    acted = model.rollout_buffer.log_probs.copy()
    model.train()
    assert recomputed == ([True] if old_policy == "update" else [])
    if old_policy == "behaviour":
        np.testing.assert_array_equal(model.rollout_buffer.log_probs, acted)  # the acting ones, as the paper's code


@pytest.mark.parametrize("flatten", [True, False])
def test_partial_updates_with_trials_learn_save_and_load(flatten, tmp_path):
    model = make_model(
        trial_env(flatten=flatten), "memo", "window", partial_updates=3, gae_boundary="inner_episode", n_steps=16
    )
    model.learn(2 * model.n_steps * model.n_envs)
    collect(model, setup=False)  # continues the trials (Dict observations: the refresh joins dict pieces)
    model.rollout_buffer.set_loss_range(12, 16)
    assert recompute_matches_acting(model) == 4 * model.n_envs
    model.save(tmp_path / "model")
    loaded = MemoPPO.load(tmp_path / "model", env=trial_env(flatten=flatten))
    assert (loaded.partial_updates, loaded.gae_boundary) == (3, "inner_episode")
    loaded.learn(loaded.n_steps * loaded.n_envs)
    obs = loaded.get_env().reset()
    action, _ = loaded.predict(obs, episode_start=np.ones(2, dtype=bool))
    assert action.shape == (2,)


# ---------------------------------------------------------------------- lr_warmup_steps
class RecordedLearningRates(BaseCallback):
    """The optimizer's learning rate and ``num_timesteps`` at the start of each rollout (after the last update)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[tuple[int, float]] = []

    def _on_rollout_start(self) -> None:
        self.seen.append((self.model.num_timesteps, self.model.policy.optimizer.param_groups[0]["lr"]))

    def _on_step(self) -> bool:
        return True


@pytest.mark.parametrize("partial_updates", [0, 2])
def test_lr_warmup_rises_linearly_then_follows_the_schedule(partial_updates):
    """Each update's learning rate is the schedule's times num_timesteps / lr_warmup_steps, then the schedule's."""
    model = make_model(
        ragged_env(), learning_rate=lambda progress: 1e-3 * progress, lr_warmup_steps=100, partial_updates=partial_updates
    )
    per_update = model.n_envs * model.partial_update_interval
    applied: list[tuple[int, float, float]] = []
    original = model._update_learning_rate

    def record(optimizers):
        original(optimizers)
        lr = optimizers.param_groups[0]["lr"]
        assert model.logger.name_to_value["train/learning_rate"] == lr  # SB3's log shows the rate really used
        applied.append((model.num_timesteps, model._current_progress_remaining, lr))

    model._update_learning_rate = record
    total = 6 * model.n_steps * model.n_envs  # 216 steps: warm-up over the first 100
    model.learn(total)
    assert len(applied) == 6 * (partial_updates + 1)
    assert [t for t, _, _ in applied] == [per_update * (i + 1) for i in range(len(applied))]
    for t, progress, lr in applied:
        expected = 1e-3 * progress * min(1.0, t / 100)
        assert lr == pytest.approx(expected, rel=1e-9)
    assert applied[0][2] < 0.5 * 1e-3 * applied[0][1]  # warmed-up updates are really scaled down
    assert applied[-1][2] == pytest.approx(1e-3 * applied[-1][1], rel=1e-9)  # then none is


def test_lr_warmup_is_counted_across_learn_calls_and_saved(tmp_path):
    model = make_model(ragged_env(), learning_rate=1e-3, lr_warmup_steps=144)
    steps = model.n_steps * model.n_envs  # 36
    model.learn(steps)
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * 36 / 144)
    model.save(tmp_path / "model")
    loaded = MemoPPO.load(tmp_path / "model", env=ragged_env())
    assert loaded.lr_warmup_steps == 144
    callback = RecordedLearningRates()
    loaded.learn(3 * steps, callback=callback, reset_num_timesteps=False)
    assert [t for t, _ in callback.seen] == [36, 72, 108]
    assert [lr for _, lr in callback.seen[1:]] == pytest.approx([1e-3 * 72 / 144, 1e-3 * 108 / 144])
    assert loaded.policy.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)  # at 144 steps: warmed up


def test_no_lr_warmup_is_sb3s_schedule():
    model = make_model(ragged_env(), learning_rate=lambda progress: 1e-3 * progress)
    model.learn(2 * model.n_steps * model.n_envs)
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * model._current_progress_remaining)


@pytest.mark.parametrize("bad", [-1, 1.5, True, "100"])
def test_bad_lr_warmup_steps_is_an_error(bad):
    with pytest.raises(ValueError, match="lr_warmup_steps must be an integer >= 0"):
        make_model(ragged_env(), lr_warmup_steps=bad)


# ---------------------------------------------------------------------- init_from
@pytest.fixture(scope="module")
def fct_checkpoint(tmp_path_factory):
    model = make_model(ragged_env(), "fct", "grad", learning_rate=1e-2)
    model.learn(model.n_steps * model.n_envs)
    path = tmp_path_factory.mktemp("fct") / "fct_model.zip"
    model.save(path)
    return path, {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


def test_init_from_an_fct_checkpoint_copies_the_shared_parameters(fct_checkpoint, capsys):
    path, fct_weights = fct_checkpoint
    model = make_model(ragged_env(), "memo", "window", init_from=str(path), verbose=1)
    report = model.init_report
    assert report["variant"] == "fct" and report["fresh"] == ["memory.summary_queries"]
    assert not report["shape_differs"] and not report["unused"]
    weights = model.policy.state_dict()
    assert set(report["loaded"]) == set(fct_weights) and len(report["loaded"]) > 10
    for name in report["loaded"]:
        assert th.equal(weights[name], fct_weights[name]), name
    printed = capsys.readouterr().out
    assert "memory.summary_queries" in printed and "memory.blocks.0.attn.qkv.weight" in printed
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(model.n_steps * model.n_envs)
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))


def test_init_from_is_not_applied_again_on_load(fct_checkpoint, tmp_path):
    path, _ = fct_checkpoint
    model = make_model(ragged_env(), "memo", "grad", init_from=str(path))
    model.learn(model.n_steps * model.n_envs)
    model.save(tmp_path / "memo")
    trained = {k: v.clone() for k, v in model.policy.state_dict().items()}
    loaded = MemoPPO.load(tmp_path / "memo", env=ragged_env())
    assert loaded.init_from == str(path)
    for name, value in loaded.policy.state_dict().items():
        assert th.equal(value, trained[name]), name


def test_init_from_a_misfit_checkpoint_lists_the_parameters(fct_checkpoint):
    path, _ = fct_checkpoint
    with pytest.raises(ValueError, match=r"(?s)memory_in\.weight: checkpoint \(16, 3\), this model \(8, 3\).*d_model"):
        make_model(ragged_env(), "memo", init_from=str(path), memory_extra=dict(d_model=8, d_ff=16))
    with pytest.raises(ValueError, match=r"memory\.blocks\.1\.attn\.qkv\.weight: in the checkpoint only"):
        make_model(ragged_env(), "memo", init_from=str(path), memory_extra=dict(n_layers=1))


def test_init_from_keeps_a_head_that_does_not_fit_fresh(fct_checkpoint):
    """Another action space: the memory core is copied, the action head stays fresh and is reported."""
    path, fct_weights = fct_checkpoint
    model = make_model(ragged_env(n_actions=5), "fct", init_from=str(path))
    assert model.init_report["shape_differs"] == ["action_net.bias", "action_net.weight"]
    assert th.equal(
        model.policy.state_dict()["memory.blocks.0.attn.qkv.weight"], fct_weights["memory.blocks.0.attn.qkv.weight"]
    )


def test_init_from_another_algorithm_is_an_error(tmp_path):
    PPO("MlpPolicy", ragged_env(), n_steps=8, batch_size=8).save(tmp_path / "ppo")
    with pytest.raises(ValueError, match="not a MemoPPO model"):
        make_model(ragged_env(), init_from=str(tmp_path / "ppo"))


def test_init_from_in_a_zoo_config(tmp_path):
    """rl-zoo3 passes a hyperparameter YAML's ``init_from`` string to the constructor."""
    from rl_zoo3.exp_manager import ExperimentManager
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_memo import zoo

    zoo.register_zoo()
    fct = make_model(make_vec_env("CartPole-v1", n_envs=2, seed=0), "fct")
    fct.save(tmp_path / "fct")
    config = tmp_path / "memo_ppo.yml"
    config.write_text(
        "CartPole-v1:\n"
        "  n_envs: 2\n  n_timesteps: 48\n  policy: 'MlpPolicy'\n  n_steps: 12\n  batch_size: 12\n"
        f"  init_from: '{tmp_path / 'fct.zip'}'\n"
        f'  policy_kwargs: "dict(memory_kwargs={MEMORY!r}, net_arch=[16])"\n'
    )
    manager = ExperimentManager(
        argparse.Namespace(), "memo_ppo", "CartPole-v1", str(tmp_path / "logs"), config=str(config), verbose=0
    )
    model, _ = manager.setup_experiment()
    assert model.init_report["variant"] == "fct" and model.init_report["fresh"] == ["memory.summary_queries"]
    weights = fct.policy.state_dict()
    for name in model.init_report["loaded"]:
        assert th.equal(model.policy.state_dict()[name], weights[name]), name

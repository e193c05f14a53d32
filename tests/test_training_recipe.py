"""
MemoPPO's training recipe: how far a loss reaches back into the trial, and the update's segmentation.

- ``train_prefix`` decides which earlier steps a loss gets gradients from: a loss must reach the summary
  written from a clue more than one row (one rollout) earlier with ``"window"`` and ``"grad"``, and
  cannot with ``"state"`` or ``"no_grad"``.
- ``old_policy="update"`` fixes one segment length per update and recomputes PPO's old log-probs under
  it, so the update's ratio starts at exactly 1 even with segment-length randomisation.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv
from test_memo_ppo_equivalence import TOL, RaggedEnv, assert_states_act_alike

from sb3_memo import MemoPPO

N_STEPS = 13


def make_model(prefix: str, seg_jitter: float = 0.0, **kwargs) -> MemoPPO:
    env = DummyVecEnv([lambda i=i: RaggedEnv(i, p_end=0.0) for i in range(2)])  # trials never end
    memory = dict(d_model=16, n_layers=2, n_heads=2, d_ff=32, l_seg=4, l_sum=2, seg_jitter=seg_jitter)
    return MemoPPO(
        "MlpPolicy",
        env,
        n_steps=N_STEPS,
        batch_size=N_STEPS * 2,
        train_prefix=prefix,
        seed=0,
        policy_kwargs=dict(memory_kwargs=memory, net_arch=[16], ortho_init=False),  # a policy far from uniform
        **kwargs,
    )


def collect(model: MemoPPO, n_rollouts: int) -> None:
    """Collect rollouts as ``learn`` does, without updates; the buffer holds the last one."""
    model._setup_learn(total_timesteps=10_000, callback=None)
    callback = model._init_callback(None)
    for rollout in range(n_rollouts):
        assert model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
        if rollout < n_rollouts - 1:
            model._advance_history()
            model.refresh_memory()
    if model.train_prefix == "window":
        model._set_windows()


def discrete(model: MemoPPO, actions: th.Tensor) -> th.Tensor:
    return actions.long().flatten() if isinstance(model.action_space, spaces.Discrete) else actions


def reach(model: MemoPPO) -> tuple[int, float]:
    """
    For the first row: how many steps before its first loss step the row starts, and the gradient norm of
    that first loss step's log-prob with respect to the row's first observation.
    """
    model.policy.set_training_mode(True)
    batch = next(model.rollout_buffer.get(model.batch_size))
    rows = batch.lstm_states
    rows.observations.requires_grad_(True)
    _, log_prob, _ = model.policy.evaluate_actions(batch.observations, discrete(model, batch.actions), rows)
    log_prob[0].backward()  # the first row's first loss step
    return int(rows.loss_start[0]), float(rows.observations.grad[0, 0].norm())


@pytest.mark.parametrize("prefix", ["window", "grad"])
def test_a_loss_reaches_a_clue_more_than_one_rollout_earlier(prefix):
    model = make_model(prefix, prefix_grad_segments=4 if prefix == "window" else None)
    collect(model, 4)
    distance, grad = reach(model)
    # The row starts before the previous rollout began: the clue there is more than one row earlier.
    assert distance > N_STEPS
    assert grad > 1e-8


@pytest.mark.parametrize("prefix", ["state", "no_grad"])
def test_constant_prefixes_do_not_reach_earlier_rollouts(prefix):
    model = make_model(prefix)
    collect(model, 4)
    distance, grad = reach(model)
    if prefix == "state":
        assert distance == 0  # the row holds only its loss steps
    else:
        assert distance > N_STEPS and grad == 0.0


@pytest.mark.parametrize("window", [0, 2])
def test_window_reach_is_its_segments_before_the_rollout_start(window):
    """
    Window k: rows of continuing trials start at the k-th segment boundary before the rollout start. With k=0
    that is the start of the segment open at the rollout start, whose first steps are in the previous rollout.
    """
    model = make_model("window", prefix_grad_segments=window)
    collect(model, 3)
    history = model.trial_history.lengths
    assert history[0] % 4 > 0  # the rollout starts inside a segment: k=0 still reaches before it
    np.testing.assert_array_equal(model.rollout_buffer.window_starts, (history // 4 - window) * 4)
    distance, grad = reach(model)  # the only minibatch holds the whole rollout: its first row is env 0's
    assert distance == history[0] % 4 + window * 4
    assert grad > 1e-8


@pytest.mark.parametrize("window", [0, 2])
def test_window_without_grad_changes_gradients_not_values(window):
    """
    ``window_grad=False`` runs the window before the rollout start under ``no_grad``: the log-probs and values
    are the window recipe's, and a loss no longer reaches the row's first observation (before the rollout).
    """
    results = []
    for window_grad in (True, False):
        model = make_model("window", seg_jitter=0.5, prefix_grad_segments=window, window_grad=window_grad)
        collect(model, 3)
        model.policy.fix_segment_lengths()
        model.policy.update_segment_lengths = [6]  # segments that do not line up with the window's l_seg=4 start
        model._recompute_old_policy()
        results.append((model.rollout_buffer.log_probs.copy(), model.rollout_buffer.values.copy(), *reach(model)))
    (lp, v, distance, grad), (lp_ng, v_ng, distance_ng, grad_ng) = results
    np.testing.assert_allclose(lp_ng, lp, atol=TOL, rtol=0)
    np.testing.assert_allclose(v_ng, v, atol=TOL, rtol=0)
    assert distance_ng == distance > 0  # the same rows, starting before the rollout
    assert grad > 1e-8 and grad_ng == 0.0


def prefix_gradients(model: MemoPPO) -> list[float]:
    """Per row of the first minibatch: the gradient norm of all its loss steps' log-probs over its steps before them."""
    model.policy.set_training_mode(True)
    batch = next(model.rollout_buffer.get(model.batch_size))
    rows = batch.lstm_states
    rows.observations.requires_grad_(True)
    _, log_prob, _ = model.policy.evaluate_actions(batch.observations, discrete(model, batch.actions), rows)
    log_prob.sum().backward()
    grad = rows.observations.grad
    return [float(grad[r, : int(rows.loss_start[r])].norm()) for r in range(grad.shape[0])]


@pytest.mark.parametrize("loss_from", [0, 6])
def test_window_without_grad_stops_every_row_at_its_loss_steps(loss_from):
    """
    No row's loss reaches a step before its loss steps, with the update's loss range at the rollout start or
    (as in a partial update) inside the rollout, where a row's prefix also holds the rollout's earlier steps.
    """
    norms = {}
    for window_grad in (True, False):
        model = make_model("window", prefix_grad_segments=1, window_grad=window_grad)
        collect(model, 3)
        model.rollout_buffer.set_loss_range(loss_from, N_STEPS)
        norms[window_grad] = prefix_gradients(model)
    assert max(norms[True]) > 1e-8  # the window recipe reaches back before the loss steps
    assert all(n == 0.0 for n in norms[False])


def test_window_grad_survives_save_and_load(tmp_path):
    model = make_model("window", window_grad=False)
    model.learn(2 * N_STEPS * 2)
    model.save(tmp_path / "model")
    loaded = MemoPPO.load(tmp_path / "model", env=model.get_env())
    assert loaded.window_grad is False and loaded.rollout_buffer.prefix_grad_segments == 0


def test_window_grad_needs_the_window():
    with pytest.raises(ValueError, match="pass train_prefix='window', or drop window_grad"):
        make_model("grad", window_grad=False)


def test_fixed_segment_lengths_hold_until_released():
    model = make_model("window", seg_jitter=0.5)
    policy = model.policy
    draws = set()
    for _ in range(40):
        (s,) = policy.fix_segment_lengths()
        draws.add(s)
        assert policy.update_segment_lengths == [s]
    assert draws == {3, 4, 5, 6}  # l_seg 4 +- 50 %, at least l_sum + 1
    policy.release_segment_lengths()
    assert policy.update_segment_lengths is None


@pytest.mark.parametrize("prefix", ["window", "grad", "state", "no_grad"])
def test_update_old_policy_is_the_update_segmentation(prefix):
    """
    Under segment-length randomisation, the acting log-probs differ from the training path's; with
    old_policy="update" the recomputed old log-probs equal the training path's, epoch after epoch.
    """
    kwargs = dict(prefix_grad_segments=1) if prefix == "window" else {}
    model = make_model(prefix, seg_jitter=0.5, **kwargs)
    collect(model, 3)
    acting = model.rollout_buffer.log_probs.copy()
    model.policy.fix_segment_lengths()
    model.policy.update_segment_lengths = [6]  # a training segmentation other than acting's l_seg=4
    model._recompute_old_policy()
    recomputed = model.rollout_buffer.log_probs
    assert np.abs(recomputed - acting).max() > 1e-4  # the segmentation matters for these weights
    model.policy.set_training_mode(True)
    for _epoch in range(2):
        for batch in model.rollout_buffer.get(model.batch_size):
            with th.no_grad():
                values, log_prob, _ = model.policy.evaluate_actions(
                    batch.observations, discrete(model, batch.actions), batch.lstm_states
                )
            th.testing.assert_close(log_prob, batch.old_log_prob, atol=TOL, rtol=0)
            th.testing.assert_close(values.flatten(), batch.old_values, atol=TOL, rtol=0)


@pytest.mark.parametrize("segment", [4, 6, 9])
def test_no_grad_prefix_changes_gradients_not_values(segment):
    """
    ``"no_grad"`` runs the rows' prefix without a graph and continues from the state it builds; the log-probs
    and values are the full-gradient recipe's. With a segment of 9 that state's segment in progress is longer
    than the acting layout's ``l_seg + l_sum = 6`` slots.
    """
    recomputed = []
    for prefix in ("grad", "no_grad"):
        model = make_model(prefix, seg_jitter=0.5)
        collect(model, 3)
        model.policy.fix_segment_lengths()
        model.policy.update_segment_lengths = [segment]
        model._recompute_old_policy()
        recomputed.append((model.rollout_buffer.log_probs.copy(), model.rollout_buffer.values.copy()))
    (grad_lp, grad_v), (no_grad_lp, no_grad_v) = recomputed
    np.testing.assert_allclose(no_grad_lp, grad_lp, atol=TOL, rtol=0)
    np.testing.assert_allclose(no_grad_v, grad_v, atol=TOL, rtol=0)


def test_learn_logs_the_behaviour_gap_and_releases_the_segmentation():
    model = make_model("window", seg_jitter=0.5, old_policy="update", verbose=0)
    model.learn(2 * N_STEPS * 2)
    assert model.policy.update_segment_lengths is None
    assert model.logger.name_to_value["train/old_log_prob_gap"] >= 0.0
    model = make_model("window", seg_jitter=0.5)  # the default, "behaviour"
    assert model.old_policy == "behaviour"
    model.learn(2 * N_STEPS * 2)
    assert "train/old_log_prob_gap" not in model.logger.name_to_value


def test_bad_old_policy_is_an_error():
    with pytest.raises(ValueError, match="old_policy"):
        make_model("window", old_policy="acting")


@pytest.mark.parametrize("window", [0, 1, 3])
def test_refresh_builds_the_window_states_the_update_would_rebuild(window):
    """The refresh builds the next update's window states on the way; they equal states rebuilt from scratch."""
    model = make_model("window", prefix_grad_segments=window, learning_rate=1e-2)
    model.learn(4 * N_STEPS * 2)
    starts, stash = model._window_stash
    fresh = model._window_starts(~np.asarray(model._last_episode_starts, dtype=bool))
    np.testing.assert_array_equal(starts, fresh)
    envs = np.flatnonzero(starts > 0).tolist()
    assert envs
    rebuilt = model.rebuild_state(envs, starts[envs])
    chosen = stash.pi.select(envs)
    for name in ("seg_len", "mem_len", "n_segments", "trial_step"):
        assert th.equal(getattr(chosen, name), getattr(rebuilt.pi, name)), name
    # The acting state continued from the window states equals the acting state rebuilt in one pass.
    ongoing = [e for e in range(model.n_envs) if not model._last_episode_starts[e]]
    assert_states_act_alike(model, ongoing, model._last_lstm_states.select(ongoing), model.rebuild_state(ongoing))


REUSE_RECIPES = [
    ("window", dict(prefix_grad_segments=1, window_grad=False)),
    ("no_grad", {}),
    ("grad", dict(prefix_grad_segments=1)),
]


def spy_prefix_runs(model: MemoPPO) -> dict:
    """
    From now on, count the memory core's prefix runs (``"runs"``: no graph, a state returned) and list the
    ``(segment_length, state_segment_length)`` of every call continuing a prefix's state with gradients (``"continued"``).
    """
    core, spy = model.policy.memory, {"runs": 0, "continued": []}
    forward = core.forward_trials

    def spied(*args, **kwargs):
        spy["runs"] += int(kwargs.get("return_state", False) and not th.is_grad_enabled() and core.training)
        if th.is_grad_enabled() and kwargs.get("state_segment_length") is not None:
            spy["continued"].append((kwargs["segment_length"], kwargs["state_segment_length"]))
        return forward(*args, **kwargs)

    core.forward_trials = spied
    return spy


def epoch_outputs(model: MemoPPO, segment: int) -> tuple[th.Tensor, th.Tensor]:
    """Log-probs and values of the first minibatch, as an epoch of the update computes them."""
    model.policy.update_segment_lengths = [segment]
    batch = next(model.rollout_buffer.get(model.batch_size))
    values, log_prob, _ = model.policy.evaluate_actions(batch.observations, discrete(model, batch.actions), batch.lstm_states)
    return log_prob.detach(), values.detach().flatten()


@pytest.mark.parametrize(("prefix", "kwargs"), REUSE_RECIPES)
def test_reuse_prefix_runs_the_prefix_once_per_minibatch(prefix, kwargs):
    """
    ``reuse_prefix`` gives the first epoch's outputs unchanged, then continues later epochs from that epoch's
    prefix state: its weights, and its segment length for the segment it left open (the later epochs draw another).
    A change to the heads reaches both alike; a change to the memory core only reaches the prefix that is re-run.
    """
    models = []
    for reuse in (False, True):  # each built and collected from the same seed
        models.append(make_model(prefix, seg_jitter=0.5, reuse_prefix=reuse, **kwargs))
        collect(models[-1], 3)
        models[-1].policy.set_training_mode(True)
    np.testing.assert_array_equal(models[0].rollout_buffer.actions, models[1].rollout_buffer.actions)
    spies = [spy_prefix_runs(model) for model in models]
    first = [epoch_outputs(model, 6) for model in models]
    th.testing.assert_close(first[1], first[0], atol=TOL, rtol=0)
    assert spies[0]["runs"] == spies[1]["runs"] == 1

    for model in models:  # the heads only: the prefix is the same either way
        with th.no_grad():
            model.policy.action_net.weight.mul_(2.0)
    heads = [epoch_outputs(model, 6) for model in models]
    th.testing.assert_close(heads[1], heads[0], atol=TOL, rtol=0)
    assert (heads[0][0] - first[0][0]).abs().max() > 1e-3
    assert spies[0]["runs"] == 2 and spies[1]["runs"] == 1

    for model in models:  # the memory core: only the re-run prefix sees it
        with th.no_grad():
            model.policy.memory.blocks[0].attn.qkv.weight.mul_(1.5)
    core = [epoch_outputs(model, 6) for model in models]
    assert (core[1][0] - core[0][0]).abs().max() > 1e-4
    assert spies[0]["runs"] == 3 and spies[1]["runs"] == 1

    # Another segment length for the rest: the reused prefix's open segment still closes at its own 6 steps.
    other = epoch_outputs(models[1], 5)
    assert spies[1]["runs"] == 1 and th.isfinite(other[0]).all()
    assert spies[1]["continued"][-1] == (5, 6) and spies[0]["continued"][-1] == (6, 6)
    assert (other[0] - core[1][0]).abs().max() > 1e-6


def test_reuse_prefix_resets_every_update():
    """``learn`` runs the prefix once per update and memory core with ``reuse_prefix``, ``n_epochs`` times without."""
    counts = []
    for reuse in (False, True):
        model = make_model("window", prefix_grad_segments=1, window_grad=False, reuse_prefix=reuse, n_epochs=3)
        collect(model, 2)
        model._advance_history()
        model.refresh_memory()
        spy = spy_prefix_runs(model)
        model.learn(2 * N_STEPS * 2, reset_num_timesteps=False)  # two updates of one minibatch each
        counts.append(spy["runs"])
    assert counts == [6, 2]


@pytest.mark.parametrize(
    ("prefix", "kwargs"), [("window", {}), ("state", {}), ("grad", {}), ("window", dict(prefix_grad_segments=2))]
)
def test_reuse_prefix_needs_a_prefix_without_gradients(prefix, kwargs):
    with pytest.raises(ValueError, match="reuse_prefix=True reuses the part of a row that runs without gradients"):
        make_model(prefix, reuse_prefix=True, **kwargs)


def test_reuse_prefix_survives_save_and_load(tmp_path):
    model = make_model("no_grad", reuse_prefix=True)
    model.learn(N_STEPS * 2)
    model.save(tmp_path / "model")
    loaded = MemoPPO.load(tmp_path / "model", env=model.get_env())
    assert loaded.reuse_prefix is True and loaded.rollout_buffer.reuse_prefix is True

"""Memory accounting, gradients, validation and state handling of the memory core."""

from __future__ import annotations

import copy
import pickle

import pytest
import torch as th

from sb3_memo.memory import MemoConfig, MemoState, MemoTransformer

L_SEG, L_SUM = 6, 2


def make(**kwargs) -> MemoTransformer:
    th.manual_seed(0)
    return MemoTransformer(MemoConfig(d_model=16, n_layers=2, n_heads=2, d_ff=32, l_seg=L_SEG, l_sum=L_SUM, **kwargs)).eval()


def expected_tokens(variant: str, t: int, window: int | None) -> int:
    n, j = divmod(t, L_SEG)
    if variant == "memo":
        return (min(n * L_SUM, window - L_SEG) if window else n * L_SUM) + j
    if variant == "rmt":
        return L_SUM * (n > 0) + j
    return min(t, window) if window else t


@pytest.mark.parametrize(
    "variant,window",
    [("memo", None), ("rmt", None), ("fct", None), ("fct", 9), ("memo", L_SEG + 3 * L_SUM), ("memo", L_SEG + 3)],
)
def test_memory_accounting(variant, window):
    model = make(variant=variant, stream_window=window)
    B, steps = 3, 50
    state = model.initial_state(B)
    starts = th.zeros(B, steps, dtype=th.bool)
    starts[1, 17] = starts[2, 5] = True
    offset = th.zeros(B, dtype=th.long)
    for t in range(steps):
        offset = th.where(starts[:, t], t, offset)
        model.step(th.randn(B, 16), state, episode_start=starts[:, t])
        trial_t = t + 1 - offset
        want = [expected_tokens(variant, int(tt), window) for tt in trial_t]
        assert state.tokens_held().tolist() == want, (t, state)
        if window is not None:  # a budget is never exceeded, not even in the allocation
            assert state.mem_capacity == (window - L_SEG if variant == "memo" else window)
    per_token = 2 * 2 * 16 * 4  # K and V, 2 layers, d_model 16, float32
    assert state.bytes_held().tolist() == [w * per_token for w in want]


@pytest.mark.parametrize("variant", ["memo", "rmt"])
def test_gradient_reaches_segment_zero(variant):
    model = make(variant=variant).train()
    x = th.randn(2, 5 * L_SEG + 2, 16, requires_grad=True)
    y, _ = model.forward_trials(x, segment_length=L_SEG)
    y[:, 4 * L_SEG :].pow(2).sum().backward()
    grad = x.grad.abs().sum(-1)  # (B, T)
    assert (grad[:, :L_SEG].sum(-1) > 0).all()


def test_without_tbptt_every_segment_gets_gradient():
    model = make(variant="memo").train()
    x = th.randn(1, 6 * L_SEG, 16, requires_grad=True)
    y, _ = model.forward_trials(x, segment_length=L_SEG)
    y[:, 5 * L_SEG :].sum().backward()
    assert (x.grad.abs().sum(-1).view(6, L_SEG).sum(-1) > 0).all()


def test_segment_length_randomised_only_in_training():
    model = make(variant="memo", seg_jitter=0.2)
    model.config.l_seg = 50  # widen the range to see the distribution (config fields stay validated values)
    model.train()
    draws = {model.draw_segment_length() for _ in range(400)}
    assert min(draws) >= 40 and max(draws) <= 60 and len(draws) > 10
    model.eval()
    assert {model.draw_segment_length() for _ in range(20)} == {50}


def test_dropout_and_depth_dropout_only_in_training():
    model = make(variant="memo", dropout=0.2, depth_dropout=0.5)
    x = th.randn(2, 20, 16)
    model.eval()
    a, _ = model.forward_trials(x)
    b, _ = model.forward_trials(x)
    th.testing.assert_close(a, b, atol=0, rtol=0)
    model.train()
    th.manual_seed(3)
    c, _ = model.forward_trials(x, segment_length=L_SEG)
    assert not th.allclose(a, c)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(l_sum=6, l_seg=6), "l_sum < l_seg"),
        (dict(l_sum=8, l_seg=6), "l_sum < l_seg"),
        (dict(l_seg=0), "l_seg must be > 0"),
        (dict(d_model=18, n_heads=4), "divisible"),
        (dict(d_model=12, n_heads=4), "even"),
        (dict(variant="lstm"), "Unknown memory variant"),
        (dict(stream_window=6), "stream_window"),
        (dict(stream_window=4), "stream_window"),
        (dict(variant="memo", inter_episode_attention=False), "variant='fct'"),
        (dict(mlp="relu"), "Unknown mlp"),
        (dict(residual="gated"), "Unknown residual"),
        (dict(tbptt_segments=0), "tbptt_segments"),
        (dict(variant="memo", fct_positions="paper", max_episode_steps=8), "variant='fct'"),
        (dict(variant="fct", direct_kv=True), "direct_kv"),
        (dict(direct_kv=True, n_layers=1), "n_layers >= 2"),
        (dict(dropout=1.5), "dropout"),
    ],
)
def test_bad_configs_raise_with_the_fix(kwargs, match):
    base = dict(d_model=16, n_heads=2, l_seg=6, l_sum=2)
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        MemoConfig(**base)


def test_paper_preset():
    cfg = MemoConfig.paper()
    assert (cfg.n_layers, cfg.n_heads, cfg.d_model, cfg.d_ff, cfg.l_seg, cfg.l_sum) == (4, 8, 256, 1024, 256, 32)
    assert (cfg.seg_jitter, cfg.depth_dropout) == (0.2, 0.1)
    assert MemoConfig().seg_jitter == 0.0  # the default: no randomisation (see the docs' learning page)
    assert MemoConfig.paper(variant="memo", stream_window=1024).memory_budget == 24 * 32


def _drive(model, state, xs):
    return th.stack([model.step(xs[:, t], state) for t in range(xs.shape[1])], 1)


@pytest.mark.parametrize("variant", ["memo", "fct", "rmt"])
def test_state_select_copy_pickle_and_device(variant):
    model = make(variant=variant)
    state = model.initial_state(3)
    _drive(model, state, th.randn(3, 2 * L_SEG + 3, 16))
    more = th.randn(3, L_SEG + 2, 16)
    copies = [copy.deepcopy(state), pickle.loads(pickle.dumps(state)), copy.deepcopy(state).to("cpu"), state.clone()]
    sub = state.select([2, 0])
    expected = _drive(model, state, more)
    for c in copies:
        th.testing.assert_close(_drive(model, c, more), expected, atol=0, rtol=0)
    # A batch of two may round differently from a batch of three (the kernels are chosen by shape and CPU);
    # a wrong or stale row would differ by far more than this.
    th.testing.assert_close(_drive(model, sub, more[[2, 0]]), expected[[2, 0]], atol=1e-6, rtol=0)


@pytest.mark.parametrize("variant", ["memo", "rmt", "fct"])
def test_a_reset_masks_the_old_trial_and_leaves_nothing_non_finite(variant):
    """After a reset the row acts as a fresh one, even if the old trial wrote NaN into its slots."""
    model = make(variant=variant)
    state = model.initial_state(2)
    poisoned = th.randn(2, 2 * L_SEG + 1, 16)
    poisoned[0, L_SEG + 1] = float("nan")  # row 0's memory and segment slots get NaN
    _drive(model, state, poisoned)
    assert not th.isfinite(state.k[:, 0]).all()
    fresh = model.initial_state(2)
    xs = th.randn(2, L_SEG + 2, 16)
    starts = th.tensor([True, True])
    y_reset = th.stack([model.step(xs[:, t], state, episode_start=starts if t == 0 else None) for t in range(xs.shape[1])], 1)
    y_fresh = _drive(model, fresh, xs)
    assert th.isfinite(y_reset).all()
    th.testing.assert_close(y_reset, y_fresh, atol=1e-6, rtol=0)


def test_unbounded_memory_grows_and_stays_exact():
    model = make(variant="memo")
    state = MemoState.zeros(model.config, 2)  # small initial ring: must grow
    cap0 = state.mem_capacity
    xs = th.randn(2, 30 * L_SEG, 16)
    acted = _drive(model, state, xs)
    assert state.mem_capacity > cap0
    trained, _ = model.forward_trials(xs)
    th.testing.assert_close(acted, trained, atol=1e-5, rtol=0)


@pytest.mark.parametrize(
    "bad,match",
    [
        (dict(d_model=32.0), "d_model must be an integer"),
        (dict(l_seg="8"), "l_seg must be an integer"),
        (dict(n_layers=True), "n_layers must be an integer"),
        (dict(stream_window=100.5), "stream_window must be an integer"),
        (dict(rope_base=0), "rope_base must be > 1"),
        (dict(norm_eps=-1), "norm_eps must be > 0"),
        (dict(dropout="0.1"), "dropout must be a number"),
        (dict(seg_jitter=float("nan")), "seg_jitter must be finite"),
        (dict(direct_kv=1), "direct_kv must be True or False"),
    ],
)
def test_config_types_and_ranges_are_checked(bad, match):
    with pytest.raises(ValueError, match=match):
        MemoConfig(**bad)


def test_config_accepts_numpy_integers():
    import numpy as np

    cfg = MemoConfig(d_model=np.int64(32), l_seg=np.int32(16), l_sum=4)
    assert type(cfg.d_model) is int and type(cfg.l_seg) is int

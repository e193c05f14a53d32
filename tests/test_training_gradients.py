"""
The training path's own consistency: a batch of ragged rows (run chunk by chunk on the rows still active)
gives each row the outputs and gradients it gets alone, a reused plan gives exactly a fresh one's, and
selected outputs equal the full outputs at those steps.
"""

from __future__ import annotations

import pytest
import torch as th

from sb3_memo.memory import MemoConfig, MemoTransformer

D, H = 16, 2


VARIANTS = {
    "memo": dict(variant="memo"),
    "rmt": dict(variant="rmt"),
    "fct": dict(variant="fct"),
    "memo-direct-kv": dict(variant="memo", direct_kv=True),
    "memo-tbptt2": dict(variant="memo", tbptt_segments=2),
    "fct-paper": dict(variant="fct", fct_positions="paper", max_episode_steps=32),
}


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("from_state", [False, True])
def test_ragged_batch_gives_each_row_its_own_gradients(variant, from_state):
    """Rows taking 1 to 4 chunks, out of order: batched outputs and gradients equal each row run alone."""
    th.manual_seed(0)
    cfg = MemoConfig(d_model=D, n_layers=2, n_heads=H, d_ff=32, l_seg=5, l_sum=2, **VARIANTS[variant])
    model = MemoTransformer(cfg).train()
    lengths = th.tensor([3, 17, 0, 9, 12, 5])
    B, T = len(lengths), int(lengths.max())
    x = th.randn(B, T, D)
    inner = th.rand(B, T) < 0.2
    state = None
    if from_state:  # rows start mid-segment, at different fills
        with th.no_grad():
            fills = th.tensor([7, 2, 4, 0, 6, 3])
            state = model.forward_trials(th.randn(B, 8, D), fills, segment_length=5, return_state=True)[1]

    def loss_and_grads(rows: list[int]):
        model.zero_grad()
        xb = x[rows].clone().requires_grad_(True)
        sb = None if state is None else state.select(rows)
        y, _ = model.forward_trials(xb, lengths[rows], state=sb, inner_episode_starts=inner[rows], segment_length=4)
        if y.requires_grad:  # a row of length 0 alone has no graph: its gradients are zero
            (y * th.linspace(-1, 1, D)).square().sum().backward()
        grad_x = xb.grad if xb.grad is not None else th.zeros_like(xb)
        return y.detach(), grad_x, [p.grad.clone() if p.grad is not None else th.zeros_like(p) for p in model.parameters()]

    y_all, gx_all, gp_all = loss_and_grads(list(range(B)))
    gp_sum = [th.zeros_like(p) for p in model.parameters()]
    for b in range(B):
        y_b, gx_b, gp_b = loss_and_grads([b])
        th.testing.assert_close(y_all[b], y_b[0], atol=1e-5, rtol=0)
        th.testing.assert_close(gx_all[b], gx_b[0], atol=1e-5, rtol=0)
        gp_sum = [a + g for a, g in zip(gp_sum, gp_b, strict=True)]
    for a, b in zip(gp_all, gp_sum, strict=True):
        th.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    assert any(g.abs().sum() > 0 for g in gp_all)


@pytest.mark.parametrize("variant", ["memo", "rmt", "fct"])
def test_a_cached_plan_gives_the_same_outputs_and_gradients(variant):
    """forward_trials with plan_cache: a second call on the same rows reuses the plan and matches a fresh one."""
    th.manual_seed(0)
    model = MemoTransformer(MemoConfig(d_model=D, n_layers=2, n_heads=H, d_ff=32, l_seg=5, l_sum=2, variant=variant)).train()
    lengths = th.tensor([3, 17, 0, 9, 12, 5])
    x = th.randn(len(lengths), int(lengths.max()), D)
    with th.no_grad():
        state = model.forward_trials(
            x, th.tensor([7, 2, 4, 0, 6, 3]).clamp(max=x.shape[1]), segment_length=5, return_state=True
        )[1]
    cache: dict = {}

    def run(plan_cache):
        model.zero_grad()
        xb = x.clone().requires_grad_(True)
        y, new_state = model.forward_trials(
            xb, lengths, state=state, segment_length=4, return_state=True, plan_cache=plan_cache
        )
        y.square().sum().backward()
        return y.detach(), xb.grad, [p.grad.clone() for p in model.parameters() if p.grad is not None], new_state

    first = run(cache)
    assert len(cache) == 1
    plan = next(iter(cache.values()))
    cached = run(cache)
    assert next(iter(cache.values())) is plan  # reused, not re-planned
    fresh = run(None)
    for got in (cached, first):
        th.testing.assert_close(got[0], fresh[0], atol=0, rtol=0)
        th.testing.assert_close(got[1], fresh[1], atol=0, rtol=0)
        for a, b in zip(got[2], fresh[2], strict=True):
            th.testing.assert_close(a, b, atol=0, rtol=0)
        for name in ("seg_len", "mem_len", "mem_written", "n_segments", "trial_step"):
            assert th.equal(getattr(got[3], name), getattr(fresh[3], name))
        th.testing.assert_close(got[3].k, fresh[3].k, atol=0, rtol=0)


@pytest.mark.parametrize("variant", ["memo", "fct"])
def test_selected_outputs_equal_the_full_outputs_at_those_steps(variant):
    th.manual_seed(0)
    model = MemoTransformer(MemoConfig(d_model=D, n_layers=1, n_heads=H, d_ff=32, l_seg=5, l_sum=2, variant=variant)).train()
    lengths = th.tensor([3, 17, 0, 9, 12])
    x = th.randn(len(lengths), int(lengths.max()), D)
    inside = th.arange(x.shape[1]) < lengths[:, None]
    select = inside & (th.rand(inside.shape) < 0.6)
    full, _ = model.forward_trials(x, lengths, segment_length=4)
    picked, _ = model.forward_trials(x, lengths, segment_length=4, select=select)
    th.testing.assert_close(picked, full[select], atol=0, rtol=0)
    with pytest.raises(ValueError, match="within each row's length"):
        model.forward_trials(x, lengths, segment_length=4, select=~inside)

"""
The heart of the suite: the cached acting path, the training path and a plain per-trial reference
give the same outputs, for every variant, with ragged trial resets and segment closes.
"""

from __future__ import annotations

import itertools

import pytest
import torch as th

from independent_reference import split_trials
from memory_reference import reference
from sb3_memo.memory import MemoConfig, MemoTransformer

TOL = 1e-5
L_SEG, L_SUM, T = 5, 3, 37  # 37 steps span 7 segments; l_seg does not divide T

VARIANTS = {
    "memo": dict(variant="memo"),
    "memo-gated": dict(variant="memo", mlp="gated"),
    "memo-gru": dict(variant="memo", residual="gru"),
    "rmt-gru-direct-kv": dict(variant="rmt", residual="gru", direct_kv=True),
    "rmt": dict(variant="rmt"),
    "fct": dict(variant="fct"),
    "fct-no-iea": dict(variant="fct", inter_episode_attention=False),
    "memo-tbptt2": dict(variant="memo", tbptt_segments=2),
    "rmt-tbptt1": dict(variant="rmt", tbptt_segments=1),
    "memo-direct-kv": dict(variant="memo", direct_kv=True),
    "rmt-direct-kv": dict(variant="rmt", direct_kv=True),
    "memo-direct-kv-stream": dict(variant="memo", direct_kv=True, stream_window=L_SEG + 2 * L_SUM),
    "memo-stream": dict(variant="memo", stream_window=L_SEG + 2 * L_SUM),
    "memo-stream-ragged-budget": dict(variant="memo", stream_window=L_SEG + L_SUM + 1),
    "fct-stream": dict(variant="fct", stream_window=7),
    # The paper's FCT: attention sink, learned within-episode positions, RoPE over the inner-episode index.
    "fct-paper": dict(variant="fct", fct_positions="paper", max_episode_steps=T),
    "fct-paper-no-iea": dict(variant="fct", fct_positions="paper", max_episode_steps=T, inter_episode_attention=False),
    "fct-paper-stream": dict(variant="fct", fct_positions="paper", max_episode_steps=T, stream_window=7),
    "fct-paper-tbptt2": dict(variant="fct", fct_positions="paper", max_episode_steps=T, tbptt_segments=2),
}


def make_model(seed: int = 0, **kwargs) -> MemoTransformer:
    th.manual_seed(seed)
    cfg = MemoConfig(d_model=16, n_layers=2, n_heads=2, d_ff=32, l_seg=L_SEG, l_sum=L_SUM, **kwargs)
    model = MemoTransformer(cfg).eval()
    # Larger than the default init so that attention patterns (and so any mask error) matter.
    with th.no_grad():
        for p in model.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.3)
    return model


def make_stream(B: int = 3, seed: int = 1):
    """Per-env streams with trial resets at different steps, and inner-episode starts."""
    g = th.Generator().manual_seed(seed)
    x = th.randn(B, T, 16, generator=g)
    trial_start = th.zeros(B, T, dtype=th.bool)
    trial_start[:, 0] = True
    trial_start[1, 13] = True
    trial_start[2, 29] = True
    trial_start[0, 31] = True
    inner_start = th.rand(B, T, generator=g) < 0.15
    return x, trial_start, inner_start


def act(model: MemoTransformer, x, trial_start, inner_start):
    state = model.initial_state(x.shape[0])
    ys = [
        model.step(x[:, t], state, episode_start=trial_start[:, t], inner_episode_start=inner_start[:, t])
        for t in range(x.shape[1])
    ]
    return th.stack(ys, 1), state


@pytest.mark.parametrize("name", list(VARIANTS))
def test_step_equals_training_path_and_reference(name):
    model = make_model(**VARIANTS[name])
    x, trial_start, inner_start = make_stream()
    acted, _ = act(model, x, trial_start, inner_start)
    rows, lengths, inner, pieces = split_trials(x, trial_start, inner_start)
    assert len(set(lengths.tolist())) >= 3  # ragged rows
    trained, _ = model.forward_trials(rows, lengths, inner_episode_starts=inner)
    for i, (b, a, e) in enumerate(pieces):
        ref = reference(model, rows[i, : e - a], inner[i, : e - a])
        th.testing.assert_close(acted[b, a:e], ref, atol=TOL, rtol=0)
        th.testing.assert_close(trained[i, : e - a], ref, atol=TOL, rtol=0)
    padding = th.arange(rows.shape[1])[None, :] >= lengths[:, None]
    assert padding.any() and (trained[padding] == 0).all()


@pytest.mark.parametrize("name", ["memo", "rmt", "memo-direct-kv"])
@pytest.mark.parametrize("seg_len", [4, 6])
def test_training_path_with_other_segment_length(name, seg_len):
    """Randomised training segments: forward_trials at length s equals the reference at s."""
    model = make_model(**VARIANTS[name])
    x, _, _ = make_stream()
    lengths = th.tensor([T, 23, 11])
    out, _ = model.forward_trials(x, lengths, segment_length=seg_len)
    for b in range(3):
        th.testing.assert_close(out[b, : lengths[b]], reference(model, x[b, : lengths[b]], seg_len=seg_len), atol=TOL, rtol=0)


@pytest.mark.parametrize("name", ["memo", "rmt", "memo-direct-kv", "memo-gru"])
def test_continuing_a_state_built_at_a_longer_segment_length(name):
    """
    A training forward under a randomised segment length ``s`` builds a state whose segment in progress is
    longer than the acting layout's ``l_seg + l_sum`` slots (``train_prefix="no_grad"`` cuts rows there); the
    rows continued from it still match the reference at ``s``.
    """
    model = make_model(**VARIANTS[name])
    x, _, _ = make_stream()
    s = 2 * L_SEG + 2  # segments of 12 observations; the state holds up to 11 of them, above 5 + 3 slots
    cut = th.tensor([10, 23, 11])  # 10 and 11 into the first or second segment, 23 at 11 into the second
    assert int((cut % s).max()) > L_SEG + L_SUM
    width = int((T - cut).max())
    head = x[:, : int(cut.max())]
    tail = th.stack([th.cat([x[b, cut[b] :], x.new_zeros(width - (T - cut[b]), 16)]) for b in range(3)])
    _, state = model.forward_trials(head, cut, segment_length=s, return_state=True)
    assert state.seg_capacity > L_SEG + L_SUM
    ys, _ = model.forward_trials(tail, T - cut, state=state, segment_length=s, state_segment_length=s)
    for b in range(3):
        expected = reference(model, x[b], seg_len=s)[cut[b] :]
        th.testing.assert_close(ys[b, : T - cut[b]], expected, atol=TOL, rtol=0)


@pytest.mark.parametrize("name", ["memo", "rmt", "memo-gru"])
@pytest.mark.parametrize("rest", [4, 7])
def test_continuing_a_state_at_another_segment_length(name, rest):
    """
    Rows continued from a state built at segment length 6 with ``segment_length=rest`` and
    ``state_segment_length=6`` (MemoPPO's ``reuse_prefix``, under segment randomisation): the segment the state
    left open closes at 6 observations, the segments after it at ``rest``, as in the reference with those
    segment lengths.
    """
    from memory_reference import reference_rerun

    model = make_model(**VARIANTS[name])
    x, _, _ = make_stream()
    first = 6
    cut = th.tensor([8, 15, 3])  # 2, 3 and 3 observations into an open segment
    width = int((T - cut).max())
    head = x[:, : int(cut.max())]
    tail = th.stack([th.cat([x[b, cut[b] :], x.new_zeros(width - (T - cut[b]), 16)]) for b in range(3)])
    _, state = model.forward_trials(head, cut, segment_length=first, return_state=True)
    ys, _ = model.forward_trials(tail, T - cut, state=state, segment_length=rest, state_segment_length=first)
    for b in range(3):
        closed = int(cut[b]) // first + 1  # the segments of 6, the open one included
        expected = reference_rerun(model, x[b], [first] * closed + [rest])[cut[b] :]
        th.testing.assert_close(ys[b, : T - cut[b]], expected, atol=TOL, rtol=0)


@pytest.mark.parametrize("name", ["memo", "rmt", "memo-direct-kv", "memo-stream"])
@pytest.mark.parametrize("with_state", [False, True])
def test_one_plan_serves_every_segment_length_that_closes_nothing(name, with_state):
    """
    Where no segment begun in a call closes in it, its plan is the same for every segment length: a plan cache
    keeps one plan for segment lengths 4 and 7, whose outputs and states equal uncached calls at each length.
    Where one does close, each length gets its own plan.
    """
    model = make_model(**VARIANTS[name], seg_jitter=0.5)  # plans are shared only where lengths are randomised
    x, _, _ = make_stream()
    cut = th.tensor([8, 15, 3])  # open segments of 6 with 4, 3 and 3 observations left
    _, state = model.forward_trials(x[:, :15], cut, segment_length=6, return_state=True)
    state = state if with_state else None
    # Rows of ``width``, ``width - 1`` and ``width`` steps; after the state's open segments, 4 steps close one of 4.
    cases = ((3, False), (6, False), (7, True), (13, True)) if with_state else ((3, False), (4, True), (13, True))
    for width, closes in cases:
        rows, lengths = x[:, 20 : 20 + width], th.tensor([width, width - 1, width])
        cache: dict = {}
        for s in (4, 7):
            kwargs = dict(state=state, segment_length=s, state_segment_length=6, return_state=True)
            cached, cached_state = model.forward_trials(rows, lengths, plan_cache=cache, **kwargs)
            fresh, fresh_state = model.forward_trials(rows, lengths, **kwargs)
            th.testing.assert_close(cached, fresh, atol=TOL, rtol=0)
            for a, b in zip(cached_state.k + cached_state.v, fresh_state.k + fresh_state.v, strict=True):
                th.testing.assert_close(a, b, atol=TOL, rtol=0)
            assert th.equal(cached_state.seg_len, fresh_state.seg_len)
            assert th.equal(cached_state.n_segments, fresh_state.n_segments)
        assert len(cache) == (2 if closes else 1), (width, closes)


@pytest.mark.parametrize("name", list(VARIANTS))
def test_continuing_from_a_state_and_rebuilding_it(name):
    """Rows that start mid-trial from a state (mid-segment, ragged), and the rebuilt acting state."""
    model = make_model(**VARIANTS[name])
    x, _, inner_start = make_stream()
    B = x.shape[0]
    no_reset = th.zeros(B, T, dtype=th.bool)
    acted, acting_state = act(model, x, no_reset, inner_start)
    cut = th.tensor([7, 12, 3])  # ragged, mid-segment and at a segment boundary (after 10 closes for none)

    def rows_between(lo: th.Tensor, hi: th.Tensor):
        width = int((hi - lo).max())
        xs, inner = x.new_zeros(B, width, 16), th.zeros(B, width, dtype=th.bool)
        for b in range(B):
            xs[b, : hi[b] - lo[b]], inner[b, : hi[b] - lo[b]] = x[b, lo[b] : hi[b]], inner_start[b, lo[b] : hi[b]]
        return xs, hi - lo, inner

    # The middle call stays inside the segment in progress: the rebuilt state's segment is the continued state's
    # tokens followed by the call's own.
    cuts = [th.zeros(B, dtype=th.long), cut, cut + th.tensor([1, 2, 1]), th.full((B,), T)]
    s2 = None
    for lo, hi in itertools.pairwise(cuts):
        xs, lens, inner = rows_between(lo, hi)
        ys, s2 = model.forward_trials(xs, lens, state=s2, inner_episode_starts=inner, return_state=True)
        for b in range(B):
            th.testing.assert_close(ys[b, : lens[b]], acted[b, lo[b] : hi[b]], atol=TOL, rtol=0)
    for name_ in ("seg_len", "mem_len", "mem_written", "n_segments", "trial_step", "episode", "episode_step"):
        assert th.equal(getattr(s2, name_), getattr(acting_state, name_)), name_
    # The rebuilt state acts exactly like the one that stepped through the trial.
    more = th.randn(B, 2 * L_SEG + 1, 16)
    ya = th.stack([model.step(more[:, t], acting_state) for t in range(more.shape[1])], 1)
    yb = th.stack([model.step(more[:, t], s2) for t in range(more.shape[1])], 1)
    th.testing.assert_close(ya, yb, atol=TOL, rtol=0)


def test_the_reference_catches_the_known_position_bugs():
    """The check is sharp: AMAGO's rollout query positions (0..l_sum-1) break the equivalence."""
    model = make_model(variant="memo")
    x, _, _ = make_stream()
    row = x[0]
    correct = reference(model, row)
    original = model._run

    def amago_query_positions(tokens, positions, mask, kvs, scales=None):
        if tokens.shape[1] == L_SUM and th.equal(tokens[0], model.summary_queries) and positions.shape[1] == L_SUM:
            positions = th.arange(L_SUM).expand_as(positions)
        return original(tokens, positions, mask, kvs, scales)

    model._run = amago_query_positions
    try:
        acted, _ = act(model, x[:1], th.zeros(1, T, dtype=th.bool), th.zeros(1, T, dtype=th.bool))
    finally:
        model._run = original
    assert (acted[0, L_SEG:] - correct[L_SEG:]).abs().max() > 1e-3
    th.testing.assert_close(acted[0, :L_SEG], correct[:L_SEG], atol=TOL, rtol=0)

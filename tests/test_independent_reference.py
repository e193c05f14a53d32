"""
The model's acting path (``step``) and training path (``forward_trials``) against a reference that shares nothing
with the model but its weights (``independent_reference.py``: float64, plain torch, no ``sb3_memo`` import).

Tolerance: ``TOL = 1e-5`` absolute on the final-normed outputs (magnitude about 1 to 4), float32 model against
float64 reference. With the weight scale used here the largest error seen is about 6e-6; a wrong position,
mask, rotation or memory rule moves the outputs by 1e-2 to 1.
"""

from __future__ import annotations


import pytest
import torch as th
import torch.nn.functional as F

import independent_reference as ir
from sb3_memo.memory import MemoConfig, MemoTransformer
from sb3_memo.memory.layers import apply_rope, rope_angles

TOL = 1e-5
D, L_SEG, L_SUM, T = 16, 5, 3, 37  # 37 steps span 7 segments; l_seg does not divide T

CASES = {
    "memo-L1": dict(variant="memo", n_layers=1),
    "memo-L2": dict(variant="memo", n_layers=2),
    "memo-gated-L2": dict(variant="memo", n_layers=2, mlp="gated"),
    "memo-gru-L2": dict(variant="memo", n_layers=2, residual="gru"),
    "rmt-L1": dict(variant="rmt", n_layers=1),
    "rmt-L2": dict(variant="rmt", n_layers=2),
    "rmt-gated-L2": dict(variant="rmt", n_layers=2, mlp="gated"),
    "fct-gru-L1": dict(variant="fct", n_layers=1, residual="gru"),
    "fct-L1": dict(variant="fct", n_layers=1),
    "fct-L2": dict(variant="fct", n_layers=2),
    "fct-no-iea": dict(variant="fct", n_layers=2, inter_episode_attention=False),
    "fct-stream": dict(variant="fct", n_layers=2, stream_window=7),
    "fct-paper": dict(variant="fct", n_layers=2, fct_positions="paper", max_episode_steps=T),
    "fct-paper-no-iea-stream": dict(
        variant="fct", n_layers=1, fct_positions="paper", max_episode_steps=T, inter_episode_attention=False, stream_window=7
    ),
    "memo-stream": dict(variant="memo", n_layers=2, stream_window=L_SEG + 2 * L_SUM),
    "memo-stream-ragged-budget": dict(variant="memo", n_layers=1, stream_window=L_SEG + L_SUM + 1),
    "memo-direct-kv": dict(variant="memo", n_layers=2, direct_kv=True),
    "rmt-direct-kv": dict(variant="rmt", n_layers=2, direct_kv=True),
    "memo-direct-kv-stream": dict(variant="memo", n_layers=2, direct_kv=True, stream_window=L_SEG + 2 * L_SUM),
    "memo-tbptt2": dict(variant="memo", n_layers=2, tbptt_segments=2),
}
SEGMENTED = ["memo-L2", "rmt-L2", "memo-direct-kv", "rmt-direct-kv", "memo-stream"]


def make_model(seed: int = 0, **kwargs) -> MemoTransformer:
    th.manual_seed(seed)
    model = MemoTransformer(MemoConfig(d_model=D, n_heads=2, d_ff=32, l_seg=L_SEG, l_sum=L_SUM, **kwargs)).eval()
    # Sharper than the default init, so that attention patterns (and any mask or position error) matter; the
    # gains (norms) and the sink are randomised too, so that a block ignoring them is seen.
    with th.no_grad():
        for p in model.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.25)
            else:
                p.copy_(1 + 0.2 * th.randn_like(p))
        if model.attention_sink is not None:
            model.attention_sink.normal_(0, 1.0)
    return model


def make_stream(B: int = 4, seed: int = 1):
    """Per-env streams with trial resets at different steps (mid-segment, on a boundary, a 1-step trial)."""
    g = th.Generator().manual_seed(seed)
    x = th.randn(B, T, D, generator=g)
    trial_start = th.zeros(B, T, dtype=th.bool)
    trial_start[:, 0] = True
    trial_start[1, 13] = True  # mid-segment, after 2 closes
    trial_start[2, 29] = True
    trial_start[0, 31] = True
    trial_start[3, [10, 11]] = True  # right after a close, then a trial of one step
    inner_start = (th.rand(B, T, generator=g) < 0.15) | trial_start  # as TrialWrapper flags them
    return x, trial_start, inner_start


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny tensors: several threads only contend (on a busy 2-core machine, 8x slower); restored afterwards."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


_REFERENCE: dict = {}


def reference_outputs(name: str, seg_len: int | None = None) -> th.Tensor:
    """The reference on the test streams (cached: several tests read it)."""
    key = (name, seg_len)
    if key not in _REFERENCE:
        ref = ir.ReferenceModel.from_model(make_model(**CASES[name]))
        x, trial_start, inner_start = make_stream()
        if seg_len is None:
            _REFERENCE[key] = ir.reference_streams(ref, x, trial_start, inner_start)
        else:  # one trial per env, no resets, at another segment length
            _REFERENCE[key] = th.stack([ir.reference_trial(ref, x[b], seg_len=seg_len) for b in range(len(x))])
    return _REFERENCE[key]


def close(actual: th.Tensor, expected: th.Tensor) -> None:
    th.testing.assert_close(actual.to(ir.DTYPE), expected, atol=TOL, rtol=0)


# ---------------------------------------------------------------------------------------------- the two paths
@pytest.mark.parametrize("name", list(CASES))
def test_acting_path_matches_the_independent_reference(name):
    model = make_model(**CASES[name])
    x, trial_start, inner_start = make_stream()
    state = model.initial_state(x.shape[0])
    acted = th.stack(
        [model.step(x[:, t], state, episode_start=trial_start[:, t], inner_episode_start=inner_start[:, t]) for t in range(T)],
        1,
    )
    close(acted, reference_outputs(name))


@pytest.mark.parametrize("name", list(CASES))
def test_training_path_matches_the_independent_reference(name):
    model = make_model(**CASES[name])
    x, trial_start, inner_start = make_stream()
    rows, lengths, inner, pieces = ir.split_trials(x, trial_start, inner_start)
    assert len(set(lengths.tolist())) >= 5 and 1 in lengths.tolist()  # ragged rows, a one-step trial
    trained, _ = model.forward_trials(rows, lengths, inner_episode_starts=inner)  # with autograd, as in training
    expected = reference_outputs(name)
    for i, (b, a, e) in enumerate(pieces):
        close(trained[i, : e - a], expected[b, a:e])


@pytest.mark.parametrize("name", SEGMENTED)
@pytest.mark.parametrize("seg_len", [4, 7])
def test_training_path_at_another_segment_length(name, seg_len):
    """Randomised training segments: ``forward_trials`` at length ``s`` is the reference at ``s``."""
    model = make_model(**CASES[name])
    x, _, _ = make_stream()
    lengths = th.tensor([T, 23, 11, 8])
    out, _ = model.forward_trials(x, lengths, segment_length=seg_len)
    expected = reference_outputs(name, seg_len)
    for b in range(len(lengths)):
        close(out[b, : lengths[b]], expected[b, : lengths[b]])


@pytest.mark.parametrize("name", ["memo-L2", "rmt-L2", "memo-stream", "memo-direct-kv", "fct-paper", "fct-no-iea"])
def test_refreshed_state_then_acting_matches_the_independent_reference(name):
    """The refresh path: ``forward_trials(..., return_state=True)`` on a ragged prefix, then ``step`` on."""
    model = make_model(**CASES[name])
    x, _, inner_start = make_stream()
    B = x.shape[0]
    cut = th.tensor([7, 12, 3, 10])  # mid-segment, mid-segment, first segment, on a boundary
    prefix, inner = x.new_zeros(B, int(cut.max()), D), th.zeros(B, int(cut.max()), dtype=th.bool)
    for b in range(B):
        prefix[b, : cut[b]], inner[b, : cut[b]] = x[b, : cut[b]], inner_start[b, : cut[b]]
    with th.no_grad():
        y, state = model.forward_trials(prefix, cut, inner_episode_starts=inner, return_state=True)
    ref = ir.ReferenceModel.from_model(model)
    for b in range(B):
        expected = ir.reference_trial(ref, x[b], inner_start[b])
        close(y[b, : cut[b]], expected[: cut[b]])
        one = state.select([b])
        acted = th.cat(
            [model.step(x[b : b + 1, t], one, inner_episode_start=inner_start[b : b + 1, t]) for t in range(int(cut[b]), T)]
        )
        close(acted, expected[cut[b] :])


# ---------------------------------------------------------------------------------------------- the reference itself
def test_reference_primitives_match_torch():
    """The hand-written norm, GELU and attention against torch's own (not the package's) implementations."""
    g = th.Generator().manual_seed(0)
    x, gain = th.randn(5, 16, generator=g, dtype=ir.DTYPE), th.randn(16, generator=g, dtype=ir.DTYPE)
    th.testing.assert_close(ir.rms_norm(x, gain, 1e-6), F.rms_norm(x, (16,), gain, 1e-6))
    th.testing.assert_close(ir.gelu_tanh(x), F.gelu(x, approximate="tanh"))
    q, k, v = (th.randn(2, 6, 8, generator=g, dtype=ir.DTYPE) for _ in range(3))
    mask = th.rand(6, 6, generator=g) < 0.5
    mask[:, 0] = True
    th.testing.assert_close(ir.attention(q, k, v, mask), F.scaled_dot_product_attention(q, k, v, attn_mask=mask))


@pytest.mark.parametrize("name", ["memo-L2", "rmt-L2", "memo-gated-L2"])
def test_reference_kv_formulation_equals_the_rerun_formulation(name):
    """Memory as carried KV (used under streaming) equals re-running ``[P_n ; X_n ; Q]`` per segment."""
    ref = ir.ReferenceModel.from_model(make_model(**CASES[name]))
    x = make_stream()[0][0].to(ir.DTYPE)
    th.testing.assert_close(ir.memo_kv_trial(ref, x), ir.memo_rerun_trial(ref, x), atol=1e-12, rtol=0)


def test_memory_carries_information_across_segments():
    """The check is not vacuous: for memo and rmt, the first observation moves outputs several segments later."""
    x = make_stream()[0][0].to(ir.DTYPE)
    y = x.clone()
    y[0] += 1.0
    for name in ("memo-L2", "rmt-L2"):
        ref = ir.ReferenceModel.from_model(make_model(**CASES[name]))
        a, b = ir.reference_trial(ref, x), ir.reference_trial(ref, y)
        assert (a[4 * L_SEG :] - b[4 * L_SEG :]).abs().max() > 1e-3, name


# ---------------------------------------------------------------------------------------------- RoPE
def _model_rope(x: th.Tensor, positions: th.Tensor) -> th.Tensor:
    """The model's RoPE on ``(T, hd)`` vectors at ``(T,)`` positions."""
    cos, sin = rope_angles(positions[None], x.shape[-1], 10000.0)
    return apply_rope(x[None, None], cos, sin)[0, 0]


def _reference_rope(pairing: str):
    return lambda x, positions: ir.rope(x, positions, 10000.0, pairing)


ROPES = {
    "model": _model_rope,
    "reference-half": _reference_rope("half"),
    "reference-interleaved": _reference_rope("interleaved"),
}


@pytest.mark.parametrize("which", list(ROPES))
def test_rope_scores_depend_only_on_the_offset(which):
    """``rot(q, i) . rot(k, j)`` is a function of ``i - j`` alone, and not a constant one."""
    rotate = ROPES[which]
    dtype = th.float32 if which == "model" else ir.DTYPE
    g = th.Generator().manual_seed(0)
    q, k = th.randn(1, 8, generator=g).to(dtype), th.randn(1, 8, generator=g).to(dtype)

    def score(i: int, j: int) -> float:
        return float((rotate(q, th.tensor([i])) * rotate(k, th.tensor([j]))).sum())

    tol = 1e-4 if which == "model" else 1e-10
    for i, j in [(0, 0), (3, 0), (0, 3), (7, 2), (1, 12)]:
        for shift in (1, 5, 40):
            assert abs(score(i + shift, j + shift) - score(i, j)) < tol, (i, j, shift)
    offsets = [score(i, 0) for i in range(6)]
    assert max(offsets) - min(offsets) > 0.1  # the scores do depend on the offset
    norms = rotate(q.expand(6, 8), th.arange(6)).norm(dim=-1)
    th.testing.assert_close(norms, q.norm().expand(6), atol=tol, rtol=0)  # a rotation


def test_model_rope_is_the_half_split_convention():
    """The pairing the reference uses is the model's (dimension i with i + hd/2), and the other one is not."""
    x, positions = th.randn(9, 8, dtype=ir.DTYPE), th.arange(9) * 3
    model = _model_rope(x.float(), positions).to(ir.DTYPE)
    th.testing.assert_close(model, ir.rope(x, positions, 10000.0, "half"), atol=1e-5, rtol=0)
    assert (model - ir.rope(x, positions, 10000.0, "interleaved")).abs().max() > 0.1


def test_model_attention_is_translation_invariant():
    """Shifting every position of one forward by a constant changes nothing (fct, no sink: RoPE is relative)."""
    model = make_model(**CASES["fct-L2"])
    x = make_stream()[0][:1, :12]
    a, _ = model.forward_trials(x)
    state = model.initial_state(1)
    state.trial_step += 100  # the acting path reads its positions from the trial step
    b = th.stack([model.step(x[:, t], state) for t in range(12)], 1)
    close(b, a.to(ir.DTYPE))

"""
The paper's baselines in the memory core: AC-TBTT's sliding gradient window, the paper's FCT positions
(attention sink, learned within-episode positions, RoPE over the inner-episode index) and the direct-KV
ablation's stream positions.
"""

from __future__ import annotations

import pytest
import torch as th

import sb3_memo.memory.layers as layers_module
import sb3_memo.memory.positions as positions_module
from memory_reference import within_episode_steps
from sb3_memo.memory import MemoConfig, MemoTransformer

D, L_SEG, L_SUM, N_SEG = 16, 6, 2, 7


def make(seed: int = 0, **kwargs) -> MemoTransformer:
    th.manual_seed(seed)
    return MemoTransformer(MemoConfig(d_model=D, n_layers=2, n_heads=2, d_ff=32, l_seg=L_SEG, l_sum=L_SUM, **kwargs))


def record_rope_positions(monkeypatch) -> list[th.Tensor]:
    """Every ``(B, q)`` position tensor the model turns into RoPE tables, in call order."""
    calls: list[th.Tensor] = []
    real = positions_module.rope_angles

    def recording(positions, *args):
        calls.append(positions.clone())
        return real(positions, *args)

    monkeypatch.setattr(positions_module, "rope_angles", recording)
    return calls


# ---------------------------------------------------------------------------------------------- AC-TBTT
TBPTT_VARIANTS = {
    "memo": dict(variant="memo"),
    "rmt": dict(variant="rmt"),
    "memo-direct-kv": dict(variant="memo", direct_kv=True),
    "fct": dict(variant="fct"),  # chunks of l_seg steps play the segments
}


@pytest.mark.parametrize("name", list(TBPTT_VARIANTS))
@pytest.mark.parametrize("k", [1, 2])
def test_tbptt_is_a_sliding_window_over_the_k_preceding_segments(name, k):
    """A loss in segment j reaches the inputs of segments j-k..j (through their summaries) and exactly nothing older."""
    model = make(tbptt_segments=k, **TBPTT_VARIANTS[name]).train()
    x = th.randn(2, N_SEG * L_SEG, D)
    for j in sorted({0, 1, k, k + 1, N_SEG - 2, N_SEG - 1}):
        xr = x.clone().requires_grad_(True)
        y, _ = model.forward_trials(xr, segment_length=L_SEG)
        y[:, j * L_SEG + L_SEG // 2].pow(2).sum().backward()
        per_segment = xr.grad.abs().sum(-1).view(2, N_SEG, L_SEG).sum(-1)  # (B, N_SEG)
        first = max(0, j - k)
        assert (per_segment[:, :first] == 0).all(), (j, per_segment)
        assert (per_segment[:, first : j + 1] > 0).all(), (j, per_segment)
        assert (per_segment[:, j + 1 :] == 0).all(), (j, per_segment)  # causality


@pytest.mark.parametrize("k", [1, 2])
def test_tbptt_changes_the_gradients_only(k):
    """With dropout and depth dropout in training, ragged rows: the values are exactly the untruncated forward's."""
    truncated = make(tbptt_segments=k, dropout=0.1, depth_dropout=0.3).train()
    with th.no_grad():  # larger than the default init, so that old segments' gradients are not negligible
        for p in truncated.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.3)
    full = make(dropout=0.1, depth_dropout=0.3).train()
    full.load_state_dict(truncated.state_dict())
    x = th.randn(3, N_SEG * L_SEG, D, requires_grad=True)  # under autograd, so that the windows run
    lengths = th.tensor([N_SEG * L_SEG, 25, 9])
    outputs = []
    for model in (truncated, full):
        th.manual_seed(5)
        outputs.append(model.forward_trials(x, lengths, segment_length=L_SEG - 1)[0])
    th.testing.assert_close(outputs[0], outputs[1], atol=0, rtol=0)
    grads = [th.autograd.grad(y.square().sum(), x)[0] for y in outputs]
    assert not th.allclose(grads[0], grads[1])


def test_tbptt_from_a_state_counts_the_rest_of_its_segment_as_the_first():
    """Continuing a trial: the state is a constant prefix, and the window slides over the segments after it."""
    model = make(tbptt_segments=1).train()
    with th.no_grad():
        _, state = model.forward_trials(th.randn(1, 2 * L_SEG + 2, D), return_state=True)
    x = th.randn(1, 3 * L_SEG - 2, D, requires_grad=True)  # the 4 steps left of segment 2, then segments 3 and 4
    y, _ = model.forward_trials(x, state=state, segment_length=L_SEG)
    y[0, -1].sum().backward()
    per_step = x.grad.abs().sum(-1)[0]
    assert (per_step[: L_SEG - 2] == 0).all()  # segment 2: two segments back
    assert (per_step[L_SEG - 2 :] > 0).all()  # segments 3 and 4


# ---------------------------------------------------------------------------------------------- paper FCT
def paper_fct(**kwargs) -> MemoTransformer:
    model = make(variant="fct", fct_positions="paper", max_episode_steps=kwargs.pop("max_episode_steps", 40), **kwargs)
    with th.no_grad():  # a sink key that matters
        model.attention_sink.normal_(0, 1.0)
    return model.eval()


def inner_starts(T: int) -> th.Tensor:
    """``(2, T)`` inner-episode starts."""
    inner = th.zeros(2, T, dtype=th.bool)
    inner[0, [0, 5, 6, 15]] = True  # a one-step episode, and a start at the first step
    inner[1, [9, 20]] = True
    return inner


@pytest.mark.parametrize("iea", [True, False])
def test_paper_fct_positions_and_sink_in_both_paths(monkeypatch, iea):
    """RoPE angle = episode index, learned position = within-episode step (reset at starts), sink key in every row."""
    model = paper_fct(inter_episode_attention=iea)
    B, T = 2, 23
    x, inner = th.randn(B, T, D), inner_starts(T)
    episode = inner.long().cumsum(1)
    steps = th.tensor([within_episode_steps(inner[b]) for b in range(B)])
    rope = record_rope_positions(monkeypatch)
    embedded: list[th.Tensor] = []
    model.episode_position.register_forward_hook(lambda module, args, out: embedded.append(args[0].clone()))
    attended: list[tuple[th.Tensor, th.Tensor, th.Tensor]] = []
    real_attend = layers_module.attend

    def recording_attend(q, k, v, mask, dropout_p=0.0):
        attended.append((k, v, mask))
        return real_attend(q, k, v, mask, dropout_p)

    monkeypatch.setattr(layers_module, "attend", recording_attend)

    def check_sink():
        for call, (k, v, mask) in enumerate(attended):
            assert mask[..., 0].all()  # never masked, not even at an episode start under no-IEA
            sink = model.attention_sink[call % model.config.n_layers]  # (H, hd), layers run in order
            th.testing.assert_close(k[:, :, 0], sink.expand_as(k[:, :, 0]), atol=0, rtol=0)
            assert (v[:, :, 0] == 0).all()
        attended.clear()

    state = model.initial_state(B)
    for t in range(T):
        model.step(x[:, t], state, inner_episode_start=inner[:, t])
    assert th.equal(th.cat(rope, dim=1), episode)
    assert th.equal(th.stack(embedded, dim=1), steps)
    check_sink()
    rope.clear(), embedded.clear()

    model.forward_trials(x, inner_episode_starts=inner)
    assert th.equal(th.cat(rope, dim=1), episode)  # one call per chunk of l_seg steps
    assert th.equal(embedded[0], steps)
    check_sink()


def test_paper_fct_learns_the_sink_and_the_positions_it_uses():
    model = paper_fct().train()
    T = 23
    inner = inner_starts(T)[:1]
    y, _ = model.forward_trials(th.randn(1, T, D), inner_episode_starts=inner)
    y.square().sum().backward()
    assert model.attention_sink.grad.abs().sum() > 0
    used = max(within_episode_steps(inner[0])) + 1
    table = model.episode_position.weight.grad.abs().sum(-1)
    assert (table[:used] > 0).all() and (table[used:] == 0).all()


def test_paper_fct_episode_table_overflow_names_the_fix():
    model = paper_fct(max_episode_steps=4)
    state = model.initial_state(1)
    for _ in range(4):
        model.step(th.randn(1, D), state)
    with pytest.raises(ValueError, match="raise max_episode_steps"):
        model.step(th.randn(1, D), state)
    model.step(th.randn(1, D), state, inner_episode_start=th.tensor([True]))  # a new inner episode starts at 0

    x = th.randn(2, 10, D)
    with pytest.raises(ValueError, match="raise max_episode_steps"):
        model.forward_trials(x)
    starts = th.zeros(2, 10, dtype=th.bool)
    starts[:, [4, 8]] = True
    model.forward_trials(x, inner_episode_starts=starts)
    model.forward_trials(x, lengths=th.tensor([4, 2]))  # padding past the lengths is never checked


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(fct_positions="learned"), "Unknown fct_positions"),
        (dict(fct_positions=1), "Unknown fct_positions"),
        (dict(variant="memo", fct_positions="paper", max_episode_steps=10), "set variant='fct'"),
        (dict(variant="rmt", fct_positions="paper", max_episode_steps=10), "set variant='fct'"),
        (dict(variant="fct", fct_positions="paper"), "set max_episode_steps"),
        (dict(variant="fct", fct_positions="paper", max_episode_steps=0), "max_episode_steps must be >= 1"),
        (dict(variant="fct", fct_positions="paper", max_episode_steps=2.5), "max_episode_steps must be an integer"),
        (dict(variant="fct", max_episode_steps=10), "only used by fct_positions='paper'"),
    ],
)
def test_bad_position_configs_raise_with_the_fix(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MemoConfig(d_model=16, n_heads=2, l_seg=6, l_sum=2, **kwargs)


def test_position_config_defaults_and_flags():
    assert MemoConfig(variant="fct").fct_positions == "trial"
    cfg = MemoConfig(variant="fct", fct_positions="paper", max_episode_steps=50)
    assert cfg.attention_sink and cfg.uses_inner_episodes
    assert not MemoConfig(variant="fct").uses_inner_episodes
    assert MemoConfig(variant="fct", inter_episode_attention=False).uses_inner_episodes


# ---------------------------------------------------------------------------------------------- direct-KV
@pytest.mark.parametrize("variant", ["memo", "rmt"])
def test_direct_kv_positions_follow_the_interleaved_stream(monkeypatch, variant):
    """Observations and summary queries sit at consecutive positions, so memory keys precede their readers."""
    model = make(variant=variant, direct_kv=True).eval()
    T = 3 * L_SEG + 2
    x = th.randn(1, T, D)
    rope = record_rope_positions(monkeypatch)
    state = model.initial_state(1)
    for t in range(T):
        model.step(x[:, t], state)
    stream = th.cat(rope, dim=1)[0]
    assert th.equal(stream, th.arange(T + 3 * L_SUM))
    rope.clear()
    for s in (L_SEG, L_SEG - 1):  # a training segment length other than l_seg: the same rule
        model.forward_trials(x, segment_length=s)
        stream = th.cat(rope, dim=1)[0]  # an unfinished last segment runs no queries: nothing would read them
        assert th.equal(stream, th.arange(T + (T // s) * L_SUM))
        rope.clear()

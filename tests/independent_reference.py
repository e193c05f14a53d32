"""
An independent float64 reference of the Memo memory core, sharing nothing with the model but its weights.

``memory_reference.py`` recomputes segmentation, positions and masks, but runs them through the model's own
blocks (``_run``, ``ConcatKV``), so a bug inside a block (RoPE, attention, norm, MLP) is invisible to it. This
module imports nothing from ``sb3_memo``: it reads the parameter tensors of a model's ``state_dict`` and its
config values, and re-implements everything else in plain torch, in float64:

- RMSNorm ``x / sqrt(mean(x^2) + eps) * g``, the tanh GELU from its formula, the GELU and gated MLPs;
- RoPE from the rotation formula, with the pairing as a parameter: ``"half"`` (dimension ``i`` with ``i + hd/2``,
  the rotate-half / GPT-NeoX / LLaMA-HF layout the model uses) or ``"interleaved"`` (``2i`` with ``2i+1``,
  RoFormer's), with frequencies ``base^(-2i/hd)``;
- multi-head attention with an explicit boolean mask, pre-norm residual blocks (or GTrXL's gates) and the final norm;
- the memory semantics, written from the paper and the design's position table, step by step from a fresh
  memory for every trial:

  * ``memo`` / ``rmt`` (paper §3.2, official code): segment ``n`` is a fresh causal forward over
    ``[P_n ; X_n ; Q]`` with ``P_n = [S_0; ...; S_{n-1}]`` (memo) or ``S_{n-1}`` (rmt). ``S_n`` is the final-normed
    output at the ``l_sum`` query positions, fed back as *input* tokens (so it is re-encoded in every later
    segment). The output of step ``t`` is the last output of a forward over ``[P_n ; X_n[: j+1]]``: the future
    is not even in the input. Positions: memory slot ``m`` at ``m`` (rmt: ``k``), observation ``j`` at
    ``n*l_sum + j`` (rmt: ``l_sum*[n>0] + j``), query ``k`` at that base ``+ s + k``.
  * ``stream_window`` (memo): the memory is the per-layer KV of the re-encoded summaries, fixed when written,
    and only the newest ``T - l_seg`` memory tokens are kept; positions are never re-indexed
    (:func:`memo_kv_trial`, which without a window equals the re-running formulation above).
  * ``direct_kv``: one interleaved stream ``X_0, Q, X_1, Q, ...`` at positions ``0, 1, 2, ...`` (the paper's
    appendix), masked so that an observation sees its own segment causally and the earlier query blocks
    (memo: all, within the window; rmt: the latest), and a query sees the same memory, its segment and the
    earlier queries of its block: the queries' per-layer KV *is* the memory.
  * ``fct``: every earlier token of the trial, RoPE over the trial step, optional window of the newest ``T``
    tokens and no-IEA mask (same inner episode only). ``fct_positions="paper"``: a learned within-episode
    step embedding added to the input, RoPE over the inner-episode index, and one unrotated sink key per layer
    with value zero that no query is masked from.

Conventions read from the config docs (not from the code): a trial's inner-episode index counts the inner
episode starts up to and including the step (so a start flag on the trial's first step makes it 1); the
within-episode step is 0 at the trial start and at each inner-episode start.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch as th

DTYPE = th.float64


# ---------------------------------------------------------------------------------------------- weights
@dataclass
class LayerWeights:
    attn_norm: th.Tensor  # (d,)
    wq: th.Tensor  # (d, d): rows are output features, head h owns rows h*hd:(h+1)*hd
    wk: th.Tensor
    wv: th.Tensor
    wo: th.Tensor  # (d, d)
    mlp_norm: th.Tensor
    up: th.Tensor  # (d_ff, d)
    gate: th.Tensor | None  # (d_ff, d) for the gated MLP
    down: th.Tensor  # (d, d_ff)
    sink: th.Tensor | None = None  # (H, hd) attention-sink key (fct_positions="paper")
    attn_gate: dict[str, th.Tensor] | None = None  # residual="gru": GTrXL gate weights w, u, u_g, bias
    mlp_gate: dict[str, th.Tensor] | None = None


@dataclass
class ReferenceModel:
    """The weights of a model, in float64, and the config values the reference reads."""

    variant: str
    d_model: int
    n_heads: int
    l_seg: int
    l_sum: int
    rope_base: float
    norm_eps: float
    direct_kv: bool
    stream_window: int | None
    inter_episode_attention: bool
    fct_positions: str
    layers: list[LayerWeights]
    final_norm: th.Tensor
    summary_queries: th.Tensor | None  # (l_sum, d)
    episode_position: th.Tensor | None  # (max_episode_steps, d)
    rope_pairing: str = "half"

    @classmethod
    def from_model(cls, model, rope_pairing: str = "half") -> ReferenceModel:
        """Read the parameters of a ``MemoTransformer`` (by their ``state_dict`` names) and its config values."""
        cfg = model.config
        sd = {name: t.detach().to(DTYPE).clone() for name, t in model.state_dict().items()}
        d = cfg.d_model
        layers = []
        for i in range(cfg.n_layers):
            p = f"blocks.{i}."
            qkv = sd[p + "attn.qkv.weight"]  # (3d, d): q, k, v stacked
            layers.append(
                LayerWeights(
                    attn_norm=sd[p + "attn_norm.weight"],
                    wq=qkv[:d],
                    wk=qkv[d : 2 * d],
                    wv=qkv[2 * d :],
                    wo=sd[p + "attn.proj.weight"],
                    mlp_norm=sd[p + "mlp_norm.weight"],
                    up=sd[p + "mlp.up.weight"],
                    gate=sd.get(p + "mlp.gate.weight"),
                    down=sd[p + "mlp.down.weight"],
                    sink=sd["attention_sink"][i] if "attention_sink" in sd else None,
                    attn_gate=_gate_weights(sd, p + "attn_gate."),
                    mlp_gate=_gate_weights(sd, p + "mlp_gate."),
                )
            )
        return cls(
            variant=cfg.variant,
            d_model=d,
            n_heads=cfg.n_heads,
            l_seg=cfg.l_seg,
            l_sum=cfg.l_sum,
            rope_base=float(cfg.rope_base),
            norm_eps=float(cfg.norm_eps),
            direct_kv=bool(cfg.direct_kv),
            stream_window=cfg.stream_window,
            inter_episode_attention=bool(cfg.inter_episode_attention),
            fct_positions=cfg.fct_positions,
            layers=layers,
            final_norm=sd["norm.weight"],
            summary_queries=sd.get("summary_queries"),
            episode_position=sd.get("episode_position.weight"),
            rope_pairing=rope_pairing,
        )

    @property
    def head_dim(self) -> int:
        return self.d_model // self.n_heads

    @property
    def memory_budget(self) -> int | None:
        """Memory tokens kept under streaming: ``T - l_seg`` (memo), ``T`` (fct), or ``None``."""
        if self.stream_window is None:
            return None
        return self.stream_window - self.l_seg if self.variant != "fct" else self.stream_window


# ---------------------------------------------------------------------------------------------- primitives
def rms_norm(x: th.Tensor, gain: th.Tensor, eps: float) -> th.Tensor:
    return x / th.sqrt((x * x).mean(dim=-1, keepdim=True) + eps) * gain


def gelu_tanh(x: th.Tensor) -> th.Tensor:
    """GELU, tanh approximation: ``0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))``."""
    return 0.5 * x * (1.0 + th.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3)))


def rope_pairs(head_dim: int, pairing: str) -> tuple[th.Tensor, th.Tensor]:
    """The two dimensions rotated together by frequency ``i``: ``(i, i + hd/2)`` or ``(2i, 2i + 1)``."""
    i = th.arange(head_dim // 2)
    if pairing == "half":
        return i, i + head_dim // 2
    if pairing == "interleaved":
        return 2 * i, 2 * i + 1
    raise ValueError(pairing)


def rope(x: th.Tensor, positions: th.Tensor, base: float, pairing: str = "half") -> th.Tensor:
    """
    Rotate ``(..., T, hd)`` vectors by their ``(T,)`` positions: pair ``i`` ``(a, b)`` becomes
    ``(a cos(p w_i) - b sin(p w_i), a sin(p w_i) + b cos(p w_i))`` with ``w_i = base^(-2i/hd)``.
    """
    hd = x.shape[-1]
    first, second = rope_pairs(hd, pairing)
    w = base ** (-2.0 * th.arange(hd // 2, dtype=DTYPE) / hd)
    angle = positions.to(DTYPE)[:, None] * w  # (T, hd/2)
    cos, sin = th.cos(angle), th.sin(angle)
    a, b = x[..., first], x[..., second]
    out = th.empty_like(x)
    out[..., first] = a * cos - b * sin
    out[..., second] = a * sin + b * cos
    return out


def attention(q: th.Tensor, k: th.Tensor, v: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Softmax attention of ``(H, q, hd)`` queries over ``(H, k, hd)`` keys; ``mask`` ``(q, k)``: True = may attend."""
    assert mask.shape == (q.shape[1], k.shape[1]), (mask.shape, q.shape, k.shape)
    assert bool(mask.any(dim=1).all()), "every query must see at least one key"
    scores = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
    scores = scores.masked_fill(~mask, -math.inf)
    return th.softmax(scores, dim=-1) @ v


def _gate_weights(sd: dict[str, th.Tensor], prefix: str) -> dict[str, th.Tensor] | None:
    if prefix + "bias" not in sd:
        return None
    return {name: sd[prefix + name + (".weight" if name != "bias" else "")] for name in ("w", "u", "u_g", "bias")}


def gru_gate(x: th.Tensor, y: th.Tensor, g: dict[str, th.Tensor]) -> th.Tensor:
    """GTrXL's gate, from its equations: r, z, h, then ``(1 - z) x + z h``."""
    d = x.shape[-1]
    w_r, w_z, w_g = g["w"][:d], g["w"][d : 2 * d], g["w"][2 * d :]
    u_r, u_z = g["u"][:d], g["u"][d:]
    r = th.sigmoid(y @ w_r.T + x @ u_r.T)
    z = th.sigmoid(y @ w_z.T + x @ u_z.T - g["bias"])
    h = th.tanh(y @ w_g.T + (r * x) @ g["u_g"].T)
    return (1 - z) * x + z * h


def _residual(x: th.Tensor, y: th.Tensor, gate: dict[str, th.Tensor] | None) -> th.Tensor:
    return x + y if gate is None else gru_gate(x, th.clamp(y, min=0), gate)


def mlp(x: th.Tensor, lw: LayerWeights) -> th.Tensor:
    if lw.gate is not None:
        return (gelu_tanh(x @ lw.gate.T) * (x @ lw.up.T)) @ lw.down.T
    return gelu_tanh(x @ lw.up.T) @ lw.down.T


def block(
    ref: ReferenceModel,
    lw: LayerWeights,
    x: th.Tensor,
    positions: th.Tensor,
    mask: th.Tensor,
    prefix: tuple[th.Tensor, th.Tensor] | None = None,
) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
    """
    One pre-norm block on ``(T, d)`` tokens: ``x + attn(norm(x))``, then ``x + mlp(norm(x))``.

    :param prefix: ``(H, m, hd)`` keys (already rotated) and values attended before the tokens' own.
    :param mask: ``(T, m + T)`` over ``[prefix ; tokens]``.
    :return: The new tokens and their ``(H, T, hd)`` rotated keys and values.
    """
    T, H, hd = x.shape[0], ref.n_heads, ref.head_dim
    h = rms_norm(x, lw.attn_norm, ref.norm_eps)

    def heads(w: th.Tensor) -> th.Tensor:
        return (h @ w.T).reshape(T, H, hd).transpose(0, 1)  # (H, T, hd)

    q = rope(heads(lw.wq), positions, ref.rope_base, ref.rope_pairing)
    k = rope(heads(lw.wk), positions, ref.rope_base, ref.rope_pairing)
    v = heads(lw.wv)
    keys, values = (k, v) if prefix is None else (th.cat([prefix[0], k], 1), th.cat([prefix[1], v], 1))
    y = attention(q, keys, values, mask).transpose(0, 1).reshape(T, H * hd)
    x = _residual(x, y @ lw.wo.T, lw.attn_gate)
    x = _residual(x, mlp(rms_norm(x, lw.mlp_norm, ref.norm_eps), lw), lw.mlp_gate)
    return x, (k, v)


def run_stack(
    ref: ReferenceModel,
    x: th.Tensor,
    positions: th.Tensor,
    mask: th.Tensor,
    prefixes: list[tuple[th.Tensor, th.Tensor] | None] | None = None,
) -> tuple[th.Tensor, list[tuple[th.Tensor, th.Tensor]]]:
    """All blocks, then the final norm; returns the outputs and every layer's new keys and values."""
    kvs = []
    for i, lw in enumerate(ref.layers):
        x, kv = block(ref, lw, x, positions, mask, None if prefixes is None else prefixes[i])
        kvs.append(kv)
    return rms_norm(x, ref.final_norm, ref.norm_eps), kvs


def causal(n: int) -> th.Tensor:
    return th.ones(n, n, dtype=th.bool).tril()


def _arange(a: int, n: int) -> th.Tensor:
    return a + th.arange(n)


# ---------------------------------------------------------------------------------------------- memo / rmt
def _memory_positions(m: int) -> th.Tensor:
    """Positions of the ``m`` memory tokens fed back: slot ``m`` at ``m`` (memo); rmt's one summary at ``0..l_sum-1``."""
    return th.arange(m)


def _segment_base(ref: ReferenceModel, n: int) -> int:
    """Position of observation 0 of segment ``n``."""
    return n * ref.l_sum if ref.variant == "memo" else ref.l_sum * (n > 0)


def memo_rerun_trial(ref: ReferenceModel, xs: th.Tensor, seg_len: int | None = None) -> th.Tensor:
    """
    Memo / RMT as the paper and the official code state it, one step at a time from an empty memory.

    :param xs: ``(T, d)`` float64 input tokens of one trial.
    :param seg_len: Segment length (default ``l_seg``; training may use another).
    :return: ``(T, d)`` output per step.
    """
    s, l_sum, Q = seg_len or ref.l_seg, ref.l_sum, ref.summary_queries
    memory = xs.new_zeros(0, ref.d_model)  # the summary tokens fed back as inputs
    segment: list[th.Tensor] = []
    n, outs = 0, []
    for t in range(len(xs)):
        segment.append(xs[t])
        X = th.stack(segment)
        base = _segment_base(ref, n)
        mem_pos = _memory_positions(len(memory))
        tokens = th.cat([memory, X])
        positions = th.cat([mem_pos, _arange(base, len(X))])
        y, _ = run_stack(ref, tokens, positions, causal(len(tokens)))
        outs.append(y[-1])
        if len(segment) == s:  # segment close: the queries read [P ; X] and write S_n
            tokens = th.cat([memory, X, Q])
            positions = th.cat([mem_pos, _arange(base, s), _arange(base + s, l_sum)])
            y, _ = run_stack(ref, tokens, positions, causal(len(tokens)))
            summaries = y[-l_sum:]
            memory = th.cat([memory, summaries]) if ref.variant == "memo" else summaries
            segment, n = [], n + 1
    return th.stack(outs) if outs else xs.new_zeros(0, ref.d_model)


def memo_kv_trial(ref: ReferenceModel, xs: th.Tensor, seg_len: int | None = None) -> th.Tensor:
    """
    Memo / RMT with the memory held as the re-encoded summaries' per-layer KV, fixed when written; with
    ``stream_window`` only the newest ``T - l_seg`` memory tokens are kept (never re-indexed). Without a window
    this equals :func:`memo_rerun_trial` (tested), which is how it is trusted.
    """
    s, l_sum, Q, budget = seg_len or ref.l_seg, ref.l_sum, ref.summary_queries, ref.memory_budget
    L = len(ref.layers)
    mem: list[list[tuple[th.Tensor, th.Tensor]]] = [[] for _ in range(L)]  # per layer, per token (H, 1, hd) k, v

    def held() -> tuple[list[tuple[th.Tensor, th.Tensor] | None], int]:
        if not mem[0]:
            return [None] * L, 0
        keep = mem[0] if budget is None else mem[0][-budget:]
        m = len(keep)
        return [(th.cat([k for k, _ in mem[i][-m:]], 1), th.cat([v for _, v in mem[i][-m:]], 1)) for i in range(L)], m

    segment: list[th.Tensor] = []
    n, outs = 0, []
    for t in range(len(xs)):
        segment.append(xs[t])
        X = th.stack(segment)
        base = _segment_base(ref, n)
        prefixes, m = held()
        mask = th.cat([th.ones(len(X), m, dtype=th.bool), causal(len(X))], 1)
        y, _ = run_stack(ref, X, _arange(base, len(X)), mask, prefixes)
        outs.append(y[-1])
        if len(segment) < s:
            continue
        tokens = th.cat([X, Q])
        mask = th.cat([th.ones(len(tokens), m, dtype=th.bool), causal(len(tokens))], 1)
        y, _ = run_stack(ref, tokens, th.cat([_arange(base, s), _arange(base + s, l_sum)]), mask, prefixes)
        summaries = y[-l_sum:]
        if ref.variant == "memo":  # re-encoded at n*l_sum + k over the held memory
            mask = th.cat([th.ones(l_sum, m, dtype=th.bool), causal(l_sum)], 1)
            _, new = run_stack(ref, summaries, _arange(n * l_sum, l_sum), mask, prefixes)
        else:  # rmt: re-encoded alone at 0..l_sum-1, replacing the memory
            _, new = run_stack(ref, summaries, th.arange(l_sum), causal(l_sum))
            mem = [[] for _ in range(L)]
        for i in range(L):
            mem[i].extend(zip(new[i][0].split(1, dim=1), new[i][1].split(1, dim=1), strict=True))
        segment, n = [], n + 1
    return th.stack(outs) if outs else xs.new_zeros(0, ref.d_model)


# ---------------------------------------------------------------------------------------------- direct KV
def direct_kv_trial(ref: ReferenceModel, xs: th.Tensor, seg_len: int | None = None) -> th.Tensor:
    """
    The direct-KV ablation as one interleaved stream ``X_0, Q, X_1, Q, ...`` at positions ``0, 1, 2, ...``,
    rerun up to each step (so the queries' per-layer KV, computed in the stream, is the memory).
    """
    s, l_sum, Q, budget = seg_len or ref.l_seg, ref.l_sum, ref.summary_queries, ref.memory_budget
    outs = []
    for t in range(len(xs)):
        tokens, kind, seg, index = [], [], [], []  # kind: 0 obs, 1 query; index: query's memory index
        for u in range(t + 1):
            tokens.append(xs[u])
            kind.append(0)
            seg.append(u // s)
            index.append(-1)
            if (u + 1) % s == 0 and u < t:  # a closed segment's queries follow its last observation
                for k in range(l_sum):
                    tokens.append(Q[k])
                    kind.append(1)
                    seg.append(u // s)
                    index.append((u // s) * l_sum + k)
        N = len(tokens)
        kind_, seg_, index_ = th.tensor(kind), th.tensor(seg), th.tensor(index)
        reader_query, key_query = kind_[:, None] == 1, kind_[None, :] == 1
        same = seg_[:, None] == seg_[None, :]
        older = seg_[None, :] < seg_[:, None]
        if ref.variant == "rmt":  # only the latest query block is memory
            older &= seg_[None, :] == seg_[:, None] - 1
        if budget is not None:  # the newest `budget` memory tokens written before the reader's segment
            older &= index_[None, :] >= seg_[:, None] * l_sum - budget
        mask = th.where(
            key_query,
            th.where(same, reader_query, older),  # own block: queries only, causally; older blocks: memory
            same,  # observations: only those of the reader's own segment
        ) & causal(N)
        y, _ = run_stack(ref, th.stack(tokens), th.arange(N), mask)
        outs.append(y[-1])
    return th.stack(outs) if outs else xs.new_zeros(0, ref.d_model)


# ---------------------------------------------------------------------------------------------- fct
def fct_trial(ref: ReferenceModel, xs: th.Tensor, inner_starts: th.Tensor | None = None) -> th.Tensor:
    """The full-context transformer over one trial, rerun up to each step."""
    T = len(xs)
    starts = th.zeros(T, dtype=th.bool) if inner_starts is None else inner_starts.bool()
    episode = th.cumsum(starts.long(), 0)  # inner-episode index, counting the starts up to the step
    within = []
    for t in range(T):
        within.append(0 if t == 0 or starts[t] else within[-1] + 1)
    paper = ref.fct_positions == "paper"
    tokens = xs + ref.episode_position[th.tensor(within, dtype=th.long)] if paper else xs
    positions = episode if paper else th.arange(T)
    outs = []
    for t in range(T):
        n = t + 1
        i = th.arange(n)
        mask = i[None, :] <= i[:, None]
        if ref.memory_budget is not None:
            mask &= i[None, :] > i[:, None] - ref.memory_budget
        if not ref.inter_episode_attention:
            mask &= episode[:n][None, :] == episode[:n][:, None]
        prefixes = None
        if paper:  # the sink: one unrotated key per layer, value zero, never masked
            mask = th.cat([th.ones(n, 1, dtype=th.bool), mask], 1)
            prefixes = [(lw.sink[:, None, :], th.zeros_like(lw.sink[:, None, :])) for lw in ref.layers]
        y, _ = run_stack(ref, tokens[:n], positions[:n], mask, prefixes)
        outs.append(y[-1])
    return th.stack(outs) if outs else xs.new_zeros(0, ref.d_model)


# ---------------------------------------------------------------------------------------------- entry points
def reference_trial(
    ref: ReferenceModel, xs: th.Tensor, inner_starts: th.Tensor | None = None, seg_len: int | None = None
) -> th.Tensor:
    """``(T, d)`` outputs of one trial from an empty memory, for the variant of ``ref``."""
    xs = xs.to(DTYPE)
    if ref.variant == "fct":
        return fct_trial(ref, xs, inner_starts)
    if ref.direct_kv:
        return direct_kv_trial(ref, xs, seg_len)
    if ref.stream_window is not None:
        return memo_kv_trial(ref, xs, seg_len)
    return memo_rerun_trial(ref, xs, seg_len)


def reference_streams(
    ref: ReferenceModel, x: th.Tensor, trial_start: th.Tensor, inner_start: th.Tensor | None = None
) -> th.Tensor:
    """
    ``(B, T, d)`` outputs of ``B`` envs' streams: each env's stream is cut at its trial starts and every trial
    runs from an empty memory.
    """
    B, T, _ = x.shape
    out = th.zeros(B, T, ref.d_model, dtype=DTYPE)
    for b in range(B):
        cuts = [t for t in range(T) if t == 0 or bool(trial_start[b, t])] + [T]
        for a, e in itertools.pairwise(cuts):
            inner = None if inner_start is None else inner_start[b, a:e]
            out[b, a:e] = reference_trial(ref, x[b, a:e], inner)
    return out


def split_trials(x: th.Tensor, trial_start: th.Tensor, inner_start: th.Tensor):
    """
    Test input layout, not model code: each env's ``(B, T, d)`` stream cut at its trial starts into zero-padded
    rows, one row per trial, as ``forward_trials`` takes them.

    :return: ``rows``, their lengths, their inner-episode starts, and ``pieces``: ``(env, first step, end step)``.
    """
    pieces = []
    for b in range(x.shape[0]):
        cuts = [t for t in range(x.shape[1]) if trial_start[b, t]] + [x.shape[1]]
        pieces += [(b, a, e) for a, e in itertools.pairwise(cuts)]
    width = max(e - a for _, a, e in pieces)
    rows = x.new_zeros(len(pieces), width, x.shape[-1])
    inner = th.zeros(len(pieces), width, dtype=th.bool)
    for i, (b, a, e) in enumerate(pieces):
        rows[i, : e - a], inner[i, : e - a] = x[b, a:e], inner_start[b, a:e]
    return rows, th.tensor([e - a for _, a, e in pieces]), inner, pieces

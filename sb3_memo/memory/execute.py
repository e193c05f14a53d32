"""
Running a :class:`~sb3_memo.memory.plan.Plan`: the weight-dependent part of
:meth:`~sb3_memo.memory.MemoTransformer.forward_trials`.

The memory's keys and values are carried from piece to piece inside the autograd graph, as one
:class:`BlockKV` per memory block, instead of re-running the prefix in every segment.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import torch as th

from sb3_memo.memory.config import MemoConfig
from sb3_memo.memory.layers import ConcatKV
from sb3_memo.memory.pieces import Piece
from sb3_memo.memory.plan import STATE_BLOCK, Plan, Reencode
from sb3_memo.memory.state import MemoState, state_from_plan

if TYPE_CHECKING:
    from sb3_memo.memory.transformer import MemoTransformer


class BlockKV(NamedTuple):
    """Keys and values of some tokens: per layer, ``(b, H, m, hd)`` each."""

    k: list[th.Tensor]
    v: list[th.Tensor]

    def span(self, start: int, stop: int) -> BlockKV:
        """Tokens ``[start, stop)``."""
        if start == 0 and stop == self.k[0].shape[2]:
            return self  # a no-op slice would still add autograd nodes
        return BlockKV([k[:, :, start:stop] for k in self.k], [v[:, :, start:stop] for v in self.v])

    def detached(self) -> BlockKV:
        return BlockKV([k.detach() for k in self.k], [v.detach() for v in self.v])


class _Graph:
    """The memory one autograd graph of a call carries (several under ``tbptt_segments``)."""

    def __init__(self, kv: dict[int, BlockKV], summaries: th.Tensor | None = None) -> None:
        self.kv = kv  # memory block id -> its keys and values
        self.summaries = summaries  # the last closed segment's summaries, re-encoded by the next piece

    def detached(self) -> _Graph:
        """A graph with the same memory values and no gradient path into them."""
        kv = {block: block_kv.detached() for block, block_kv in self.kv.items()}
        return _Graph(kv, None if self.summaries is None else self.summaries.detach())


class _RngState:
    """The random state of the CPU and of ``device``, to replay the same dropout draws."""

    def __init__(self, device: th.device) -> None:
        self.device = device
        self.cpu = th.get_rng_state()
        self.cuda = th.cuda.get_rng_state(device) if device.type == "cuda" else None

    def restore(self) -> None:
        th.set_rng_state(self.cpu)
        if self.cuda is not None:
            th.cuda.set_rng_state(self.cuda, self.device)


def _head(t: th.Tensor, rows: int) -> th.Tensor:
    # Slicing all rows is a no-op, but under autograd it would still add a node to the graph.
    return t if t.shape[0] == rows else t[:rows]


def _cat_keys(parts: list[th.Tensor]) -> th.Tensor | None:
    if not parts:
        return None
    return parts[0] if len(parts) == 1 else th.cat(parts, dim=2)


def run_plan(
    core: MemoTransformer, plan: Plan, x: th.Tensor, state: MemoState | None, scales: list[float | None] | None
) -> tuple[th.Tensor, MemoState | None]:
    """
    Run a plan on the rows of ``x`` (in the callers' order).

    With ``tbptt_segments=k`` under autograd, piece ``c`` (the ``c``-th segment of the call) is run once
    per graph that still needs it: graph ``g`` starts at piece ``g`` from the memory so far, detached, and
    runs to piece ``g+k``, whose outputs it gives (graph 0 gives pieces ``0..k``). So a loss in piece ``c``
    reaches exactly the pieces ``c-k..c``. Every graph computes the same values, so which one feeds the
    returned state does not matter.

    :param core: The memory core whose weights run.
    :param plan: The plan of the call.
    :param x: ``(B, T, d_model)`` input tokens.
    :param state: The state the rows continue, or ``None``.
    :param scales: Depth-dropout factor per block (``None`` in a list: dropped; ``None``: all kept).
    :return: The outputs as :meth:`~sb3_memo.memory.MemoTransformer.forward_trials` gives them, and the state or ``None``.
    """
    cfg, d = core.config, x.shape[-1]
    if plan.order is not None:
        x = x[plan.order]
    if plan.episode_step is not None:
        x = x + core.episode_position(plan.episode_step)
    memory_kv, state_segment = _state_kv(cfg, plan, state)
    window = cfg.tbptt_segments if th.is_grad_enabled() else None  # without a graph, one run is the same
    n_pieces = len(plan.pieces)
    graphs: dict[int, _Graph] = {0: _Graph(memory_kv)}  # first piece with gradient -> its memory
    latest = graphs[0]
    replay_rng = core.training and cfg.dropout > 0 and window is not None
    outs, segment_kv = [], []
    for c, piece in enumerate(plan.pieces):
        if window is not None and 0 < c and c + window < n_pieces:
            graphs[c] = graphs[max(graphs)].detached()
        output_graph = 0 if window is None else max(0, c - window)
        # Each graph must draw the same dropout masks, or their values would differ.
        rng = _RngState(x.device) if replay_rng and len(graphs) > 1 else None
        for g, graph in graphs.items():
            if rng is not None:
                rng.restore()
            out, new_kv = _run_piece(core, piece, x, graph, state_segment, scales)
            if g != output_graph:
                continue
            b, C, P = piece.rows, piece.width, piece.n_summaries
            outs.append(out[:, P : P + C].reshape(b * C, d))
            if plan.end is not None and cfg.uses_summaries:
                segment_kv.append(new_kv.span(P, P + C))
        latest = graphs[max(graphs)]
        if window is not None:
            graphs = {g: graph for g, graph in graphs.items() if g + window > c}
    if outs:
        y = th.cat(outs)[plan.output_index]
        y = y if plan.output_mask is None else y * plan.output_mask
    else:
        y = x.new_zeros(*plan.output_index.shape, d)
    if plan.end is None:
        return y, None
    memory_kv = dict(latest.kv)
    reencode = plan.end.reencode
    if reencode is not None:  # the last summaries are only re-encoded when a state is wanted
        memory_kv[reencode.block] = _reencode_last(core, reencode, latest, scales)
    new_state = state_from_plan(cfg, plan, memory_kv, state_segment, segment_kv, core.norm.weight.dtype)
    return y, new_state if plan.inverse is None else new_state.select(plan.inverse)


def _state_kv(config: MemoConfig, plan: Plan, state: MemoState | None) -> tuple[dict[int, BlockKV], BlockKV | None]:
    """
    The keys and values of a continued state's memory ring and of its in-progress segment, rows sorted as planned.

    They are copied under autograd: the caller's state may be updated in place later, and the graph's inputs
    must stay intact (sorted rows are copies already).
    """
    if state is None:
        return {}, None
    order, copy = plan.order, th.is_grad_enabled()

    def rows_of(t: th.Tensor) -> th.Tensor:
        if order is not None:
            return t[order]
        return t.clone() if copy else t

    L, S, P = config.n_layers, state.seg_capacity, plan.state_segment
    memory = BlockKV([rows_of(state.k[i][:, :, S:]) for i in range(L)], [rows_of(state.v[i][:, :, S:]) for i in range(L)])
    if P == 0:
        return {STATE_BLOCK: memory}, None
    segment = BlockKV([rows_of(state.k[i][:, :, :P]) for i in range(L)], [rows_of(state.v[i][:, :, :P]) for i in range(L)])
    return {STATE_BLOCK: memory}, segment


def _run_piece(
    core: MemoTransformer,
    piece: Piece,
    x: th.Tensor,
    graph: _Graph,
    state_segment: BlockKV | None,
    scales: list[float | None] | None,
) -> tuple[th.Tensor, BlockKV]:
    """Run one piece on ``graph``'s memory and add what it writes to it; return its outputs and its new KV."""
    cfg = core.config
    b, C, P = piece.rows, piece.width, piece.n_summaries
    xc = _head(x, b).gather(1, piece.source[..., None].expand(b, C, x.shape[-1]))
    parts = [_head(graph.summaries, b)] if P else []
    if piece.n_queries:
        tokens = th.cat([*parts, xc, core.summary_queries.expand(b, piece.n_queries, -1)], dim=1)
    else:
        tokens = th.cat([*parts, xc], dim=1) if parts else xc
    kvs = []
    for i in range(cfg.n_layers):
        ks = [_head(graph.kv[block].k[i], b) for block in piece.memory]
        vs = [_head(graph.kv[block].v[i], b) for block in piece.memory]
        if piece.state_segment:
            ks.append(_head(state_segment.k[i], b))
            vs.append(_head(state_segment.v[i], b))
        if core.attention_sink is not None:  # the first key of every fct piece's mask
            sink = core.attention_sink[i][None, :, None].expand(b, -1, 1, -1).to(x.dtype)
            ks.insert(0, sink)
            vs.insert(0, th.zeros_like(sink))
        kvs.append(ConcatKV(_cat_keys(ks), _cat_keys(vs)))
    out = core._run_rotated(tokens, piece.cos, piece.sin, piece.mask, kvs, scales)
    new_kv = _new_kv(cfg, kvs, b, tokens.shape[1], x.device, x.dtype)
    for block in piece.new_blocks:
        graph.kv[block.id] = new_kv.span(block.start, block.stop)
    if piece.writes_summaries:
        graph.summaries = out[:, P + C :]
    return out, new_kv


def _reencode_last(core: MemoTransformer, reencode: Reencode, graph: _Graph, scales: list[float | None] | None) -> BlockKV:
    """Re-encode ``graph``'s last summaries on their own (after the last piece); return their KV."""
    cfg, b, summaries = core.config, reencode.rows, graph.summaries
    kvs = [
        ConcatKV(
            _cat_keys([graph.kv[block].k[i][:b] for block in reencode.memory]),
            _cat_keys([graph.kv[block].v[i][:b] for block in reencode.memory]),
        )
        for i in range(cfg.n_layers)
    ]
    core._reencode(summaries, reencode.n_segments, reencode.mask, kvs, scales)
    return _new_kv(cfg, kvs, b, cfg.l_sum, summaries.device, summaries.dtype)


def _new_kv(config: MemoConfig, kvs: list[ConcatKV], rows: int, q: int, device: th.device, dtype: th.dtype) -> BlockKV:
    """The new tokens' KV per layer (zeros for a block dropped by depth dropout: never read in this call)."""
    if all(kv.new_k is not None for kv in kvs):
        return BlockKV([kv.new_k for kv in kvs], [kv.new_v for kv in kvs])
    empty = th.zeros(rows, config.n_heads, q, config.head_dim, device=device, dtype=dtype)
    return BlockKV(
        [kv.new_k if kv.new_k is not None else empty for kv in kvs],
        [kv.new_v if kv.new_v is not None else empty for kv in kvs],
    )

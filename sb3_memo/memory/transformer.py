"""
``MemoTransformer``: the Memo memory core, with its cached acting path and its training path.

A segment is processed as ``[memory ; observations of the segment ; summary queries]``. The
final-normed outputs at the query positions are the segment's summaries; they are re-encoded
through the stack as memory tokens, and the segment's raw observations are dropped. Positions
(reference §2.3)::

    memory slot m                      m               (rmt: k, re-encoded alone)
    observation j of segment n         n*l_sum + j     (rmt: l_sum*[n>0] + j; fct: trial step)
    summary query k                    n*l_sum + s + k (s: this segment's length)
    re-encoded new summary k           n*l_sum + k     (rmt: k)

``step`` and ``forward_trials`` share one block stack; they differ only in their
:class:`~sb3_memo.memory.layers.KVSource`. Every mask is explicit and bottom-right aligned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch as th
from torch import nn

from sb3_memo.memory.config import MemoConfig
from sb3_memo.memory.layers import Block, ConcatKV, KVSource, RMSNorm, rope_angles
from sb3_memo.memory.state import CacheKV, MemoState


@dataclass
class _MemoryBlock:
    """Memory tokens added at once during a training forward (per-layer KV, per-row metadata)."""

    k: list[th.Tensor]  # n_layers x (B, H, m, hd)
    v: list[th.Tensor]
    valid: th.Tensor  # (B, m) bool
    index: th.Tensor  # (B, m) trial-global memory index (fct: trial step)
    episode: th.Tensor | None = None  # (B, m) inner-episode id (no-IEA only)


@dataclass
class _PendingSummaries:
    """Summaries written at the end of a chunk, re-encoded at the start of the next one."""

    summaries: th.Tensor  # (B, l_sum, d) final-normed query outputs
    valid: th.Tensor  # (B,) rows whose segment closed
    n: th.Tensor  # (B,) index of the closed segment (positions n*l_sum + k)

    def head(self: _PendingSummaries | None, rows: int) -> _PendingSummaries | None:
        """The leading ``rows`` rows (those still active in the next chunk); ``None`` stays ``None``."""
        if self is None or rows == len(self.valid):
            return self
        return _PendingSummaries(self.summaries[:rows], self.valid[:rows], self.n[:rows])


@dataclass
class _TrainingMemory:
    """
    The memory KV carried from segment to segment inside the autograd graph.

    Rows are sorted so that each chunk runs on a prefix of them; a block holds the rows that were
    active when it was written, so every method takes the number of leading rows it is asked about.
    """

    window: int | None  # memory tokens visible (streaming budget; rmt: l_sum)
    total: th.Tensor  # (B,) memory tokens written so far this trial
    blocks: list[_MemoryBlock] = field(default_factory=list)

    def append(self, block: _MemoryBlock) -> None:
        self.blocks.append(block)
        if self.window is not None:  # drop blocks no row can see any more
            self.blocks = [
                b for b in self.blocks if (b.valid & (b.index >= self.total[: len(b.valid), None] - self.window)).any()
            ]

    def kv(self, layer: int, rows: int) -> tuple[th.Tensor | None, th.Tensor | None]:
        if not self.blocks:
            return None, None
        if len(self.blocks) == 1:
            return self.blocks[0].k[layer][:rows], self.blocks[0].v[layer][:rows]
        return th.cat([b.k[layer][:rows] for b in self.blocks], dim=2), th.cat([b.v[layer][:rows] for b in self.blocks], dim=2)

    def meta(self, rows: int) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        valid = th.cat([b.valid[:rows] for b in self.blocks], dim=1)
        index = th.cat([b.index[:rows] for b in self.blocks], dim=1)
        episode = None if self.blocks[0].episode is None else th.cat([b.episode[:rows] for b in self.blocks], dim=1)
        return valid, index, episode

    def visible(self, rows: int) -> th.Tensor:
        """``(rows, M)`` entries a summary-based segment may attend to (independent of the query)."""
        valid, index, _ = self.meta(rows)
        if self.window is not None:
            valid = valid & (index >= self.total[:rows, None] - self.window)
        return valid

    def add_total(self, added: th.Tensor) -> None:
        """Count ``added`` new tokens for the leading ``len(added)`` rows."""
        self.total = self.total + nn.functional.pad(added, (0, len(self.total) - len(added)))

    def detach(self) -> None:
        for b in self.blocks:
            b.k, b.v = [k.detach() for k in b.k], [v.detach() for v in b.v]


def _take_rows(rows, order: th.Tensor):
    """The given rows of a tensor or a :class:`MemoState` (``None`` stays ``None``)."""
    if rows is None:
        return None
    return rows.select(order) if isinstance(rows, MemoState) else rows[order]


class MemoTransformer(nn.Module):
    """
    The Memo memory core over ``d_model``-sized input tokens.

    :param config: The memory config (variant, sizes, segments, windows).
    """

    def __init__(self, config: MemoConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.n_layers))
        self.norm = RMSNorm(config.d_model, config.norm_eps)
        self.summary_queries = nn.Parameter(th.randn(config.l_sum, config.d_model) * 0.02) if config.uses_summaries else None
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)

    def initial_state(self, batch_size: int, device: th.device | str | None = None, max_steps: int | None = None) -> MemoState:
        """
        An empty :class:`MemoState` for ``batch_size`` envs.

        :param batch_size: Number of envs.
        :param device: Defaults to the parameters' device.
        :param max_steps: Expected longest trial, to size the cache once.
        :return: The state.
        """
        device = device if device is not None else self.norm.weight.device
        return MemoState.zeros(self.config, batch_size, device=device, dtype=self.norm.weight.dtype, max_steps=max_steps)

    # ------------------------------------------------------------------ shared stack
    def _run(
        self,
        x: th.Tensor,
        positions: th.Tensor,
        mask: th.Tensor,
        kvs: list[KVSource],
        scales: list[float | None] | None = None,
    ) -> th.Tensor:
        """Run ``(B, q, d)`` tokens at ``(B, q)`` positions through every kept block, then the final norm."""
        cos, sin = rope_angles(positions, self.config.head_dim, self.config.rope_base)
        for i, block in enumerate(self.blocks):
            scale = 1.0 if scales is None else scales[i]
            if scale is not None:  # None: block dropped by depth dropout for this call
                x = block(x, cos, sin, mask, kvs[i], scale)
        return self.norm(x)

    def _base_position(self, n_segments: th.Tensor) -> th.Tensor:
        """Position of the first observation of the current segment."""
        if self.config.variant == "rmt":
            return self.config.l_sum * (n_segments > 0).long()
        return n_segments * self.config.l_sum

    # ------------------------------------------------------------------ acting path
    @th.no_grad()
    def step(
        self,
        x: th.Tensor,
        state: MemoState,
        episode_start: th.Tensor | None = None,
        inner_episode_start: th.Tensor | None = None,
    ) -> th.Tensor:
        """
        One cached step for every env (the acting path). ``state`` is updated in place.

        Envs are ragged: each has its own trial step, and a segment closes per env when its
        within-segment count reaches ``l_seg``; then its summaries are written, re-encoded as memory,
        and the segment's KV is dropped.

        :param x: ``(B, d_model)`` input tokens.
        :param state: The envs' state.
        :param episode_start: ``(B,)`` bool: the token is the first of a new trial (memory is reset first).
        :param inner_episode_start: ``(B,)`` bool: the token starts an inner episode (used by no-IEA).
        :return: ``(B, d_model)`` final-normed outputs.
        """
        cfg = self.config
        if episode_start is not None:
            state.reset(episode_start)
        if state.slot_episode is not None and inner_episode_start is not None:
            state.episode += inner_episode_start.to(state.device).long()
        S = state.seg_capacity
        if cfg.uses_summaries:
            slot, positions = state.seg_len, self._base_position(state.n_segments) + state.seg_len
            attend_len = S + int(state.mem_len.max())
            ar = th.arange(attend_len, device=state.device)
            valid = (ar < state.seg_len[:, None] + 1) | ((ar >= S) & (ar < S + state.mem_len[:, None]))
        else:
            if cfg.memory_budget is None:
                state.grow_memory(int(state.mem_written.max()) + 1)
            cap = state.mem_capacity
            slot, positions = th.remainder(state.mem_written, cap), state.trial_step
            held = th.clamp(state.mem_written + 1, max=cap)
            attend_len = int(held.max())
            valid = th.arange(attend_len, device=state.device) < held[:, None]
        if state.slot_episode is not None:
            state.slot_episode[th.arange(state.batch_size, device=state.device), slot] = state.episode
            valid = valid & (state.slot_episode[:, :attend_len] == state.episode[:, None])
        slots = slot[:, None]
        row_index = CacheKV.row_index_for(state, slots)
        kvs: list[KVSource] = [CacheKV(state, i, slots, attend_len, row_index=row_index) for i in range(cfg.n_layers)]
        y = self._run(x[:, None], positions[:, None], valid[:, None, None, :], kvs)[:, 0]

        state.trial_step += 1
        if cfg.uses_summaries:
            state.seg_len += 1
            closing = (state.seg_len >= cfg.l_seg).nonzero(as_tuple=True)[0]
            if len(closing) > 0:
                self._close_segments(state, closing)
        else:
            state.mem_written += 1
            state.mem_len.copy_(th.clamp(state.mem_written, max=state.mem_capacity))
        return y

    def _close_segments(self, state: MemoState, rows: th.Tensor) -> None:
        """Write the summaries of the envs ``rows`` (whose segment is full) into their memory."""
        cfg, S, l_seg, l_sum = self.config, state.seg_capacity, self.config.l_seg, self.config.l_sum
        if cfg.memory_budget is None and cfg.variant == "memo":
            state.grow_memory(int(state.mem_written[rows].max()) + l_sum)
        sub_rows = None if len(rows) == state.batch_size else rows
        b, dev = len(rows), state.device
        n, mem_len = state.n_segments[rows], state.mem_len[rows]
        qk = th.arange(l_sum, device=dev)

        # 1. Summary queries attend to the whole segment, the memory, and earlier queries.
        attend_len = S + int(mem_len.max())
        ar = th.arange(attend_len, device=dev)
        held = (ar < l_seg) | ((ar >= S) & (ar < S + mem_len[:, None]))  # (b, K)
        scratch = (ar >= l_seg) & (ar < S) & (ar - l_seg <= qk[:, None])  # (l_sum, K), causal among queries
        mask = held[:, None, None, :] | scratch[None, None]
        slots = (l_seg + qk).expand(b, l_sum)
        query_pos = (self._base_position(n) + l_seg)[:, None] + qk
        row_index = CacheKV.row_index_for(state, slots, rows)
        kvs: list[KVSource] = [CacheKV(state, i, slots, attend_len, sub_rows, row_index) for i in range(cfg.n_layers)]
        summaries = self._run(self.summary_queries.expand(b, l_sum, -1), query_pos, mask, kvs)

        # 2. Their memory KV: the queries' own KV (direct_kv ablation) or a re-encoding pass. The
        #    re-encoding writes into the query scratch slots (no longer needed) and attends to them
        #    causally plus the held memory, in place: no copy or concatenation of the memory KV.
        if not cfg.direct_kv:
            if cfg.variant == "memo":
                enc_len, mem_held = attend_len, held & (ar >= S)  # (b, K): the held memory, not the segment
            else:  # rmt re-encodes alone
                enc_len, mem_held = S, th.zeros(b, S, dtype=th.bool, device=dev)
            enc_mask = mem_held[:, None, None, :] | scratch[None, None, :, :enc_len]
            enc_pos = (n * l_sum)[:, None] + qk if cfg.variant == "memo" else qk.expand(b, l_sum)
            enc_kvs: list[KVSource] = [CacheKV(state, i, slots, enc_len, sub_rows, row_index) for i in range(cfg.n_layers)]
            self._run(summaries, enc_pos, enc_mask, enc_kvs)
        new_k = [state.k[i][rows, :, l_seg:S] for i in range(cfg.n_layers)]  # (b, H, l_sum, hd) copies
        new_v = [state.v[i][rows, :, l_seg:S] for i in range(cfg.n_layers)]

        # 3. Write them into the ring (evicting the oldest under a budget) and drop the segment.
        ring = S + th.remainder(state.mem_written[rows][:, None] + qk, state.mem_capacity)  # (b, l_sum)
        b_idx = rows[:, None].expand_as(ring)
        for i in range(cfg.n_layers):
            state.k[i][b_idx, :, ring] = new_k[i].transpose(1, 2).to(state.k.dtype)
            state.v[i][b_idx, :, ring] = new_v[i].transpose(1, 2).to(state.v.dtype)
        state.mem_written[rows] += l_sum
        state.mem_len[rows] = th.clamp(state.mem_written[rows], max=state.mem_capacity)
        state.n_segments[rows] += 1
        state.seg_len[rows] = 0

    # ------------------------------------------------------------------ training / refresh path
    def draw_segment_length(self) -> int:
        """The segment length for one ``forward_trials`` call: randomised in training mode only."""
        cfg = self.config
        if not self.training or cfg.seg_jitter == 0 or not cfg.uses_summaries:
            return cfg.l_seg
        low = max(cfg.l_sum + 1, math.ceil((1 - cfg.seg_jitter) * cfg.l_seg))
        high = max(low, math.floor((1 + cfg.seg_jitter) * cfg.l_seg))
        return int(th.randint(low, high + 1, (1,)).item())

    def _depth_scales(self) -> list[float | None] | None:
        p = self.config.depth_dropout
        if not self.training or p == 0:
            return None
        keep = th.rand(self.config.n_layers) >= p
        return [1.0 / (1.0 - p) if k else None for k in keep.tolist()]

    def forward(self, x: th.Tensor, lengths: th.Tensor | None = None, **kwargs) -> th.Tensor:
        """Alias of :meth:`forward_trials` returning only the outputs."""
        return self.forward_trials(x, lengths, **kwargs)[0]

    def forward_trials(
        self,
        x: th.Tensor,
        lengths: th.Tensor | None = None,
        state: MemoState | None = None,
        inner_episode_starts: th.Tensor | None = None,
        segment_length: int | None = None,
        return_state: bool = False,
        state_segment_length: int | None = None,
    ) -> tuple[th.Tensor, MemoState | None]:
        """
        The training and refresh path: rows of whole trials, segment by segment, with gradients
        through every summary (unless ``tbptt_segments`` truncates them).

        Each row starts at its trial's first step, or, with ``state``, continues that state's
        trial (its memory and in-progress segment are a constant prefix; the in-progress segment
        keeps the acting length ``l_seg``). The memory KV is carried from segment to segment
        rather than re-running the prefix.

        :param x: ``(B, T, d_model)`` input tokens; row ``b`` holds ``lengths[b]`` valid steps.
        :param lengths: ``(B,)`` valid steps per row (default: all ``T``).
        :param state: Optional state the rows continue from (one env per row).
        :param inner_episode_starts: ``(B, T)`` bool, inner-episode starts (used by no-IEA).
        :param segment_length: Override the segment length (default: :meth:`draw_segment_length`).
        :param return_state: Also build the :class:`MemoState` after the last valid step of each row.
        :param state_segment_length: Length at which the segment in progress in ``state`` closes
            (default ``l_seg``, as for a state built by acting; pass the training length when the state
            came from a ``forward_trials`` call at that length).
        :return: ``(B, T, d_model)`` outputs (zero past each row's length) and the state or ``None``.
        """
        cfg = self.config
        B, T, _ = x.shape
        dev = x.device
        lengths = th.full((B,), T, dtype=th.long, device=dev) if lengths is None else th.as_tensor(lengths, device=dev).long()
        if lengths.shape != (B,) or (lengths < 0).any() or (lengths > T).any():
            raise ValueError(f"lengths must be a ({B},) tensor with values in [0, {T}], got {lengths.tolist()}.")
        if state is not None and state.batch_size != B:
            raise ValueError(f"state holds {state.batch_size} envs but x has {B} rows.")
        s = segment_length if segment_length is not None else self.draw_segment_length()
        if cfg.uses_summaries and s <= cfg.l_sum:
            raise ValueError(f"segment_length={s} must exceed l_sum={cfg.l_sum}.")
        scales = self._depth_scales()
        zeros = th.zeros(B, dtype=th.long, device=dev)
        j = state.seg_len.clone() if state is not None else zeros.clone()
        # The segment in progress in ``state`` closes at its own length; later ones at ``s``.
        in_progress = state_segment_length if state_segment_length is not None else cfg.l_seg
        seg_total = th.where(j > 0, in_progress, s) if cfg.uses_summaries else zeros
        if cfg.uses_summaries and (j >= seg_total).any():
            raise ValueError(f"state_segment_length={in_progress} is not above the state's segment fill {j.max().item()}.")

        # Rows run chunk by chunk, a chunk being each row's next piece up to a segment close. Ragged rows
        # need different numbers of chunks; sorted by that number, chunk c runs on a prefix of the rows
        # only, instead of carrying finished rows along as padding.
        chunks = self._chunks_per_row(lengths, j, seg_total, s, return_state)
        order = th.argsort(chunks, descending=True, stable=True)
        if bool((order == th.arange(B, device=dev)).all()):
            return self._forward_sorted(x, lengths, state, inner_episode_starts, s, return_state, j, seg_total, chunks, scales)
        rows = (x[order], lengths[order], _take_rows(state, order), _take_rows(inner_episode_starts, order))
        y, new_state = self._forward_sorted(*rows, s, return_state, j[order], seg_total[order], chunks[order], scales)
        inverse = th.argsort(order)
        return y[inverse], _take_rows(new_state, inverse)

    def _forward_sorted(
        self,
        x: th.Tensor,
        lengths: th.Tensor,
        state: MemoState | None,
        inner_episode_starts: th.Tensor | None,
        s: int,
        return_state: bool,
        j: th.Tensor,
        seg_total: th.Tensor,
        chunks: th.Tensor,
        scales: list[float | None] | None,
    ) -> tuple[th.Tensor, MemoState | None]:
        """:meth:`forward_trials` for rows sorted by ``chunks``, the number of chunks each takes (descending)."""
        cfg = self.config
        B, T, _ = x.shape
        dev = x.device
        zeros = th.zeros(B, dtype=th.long, device=dev)
        active = (chunks[None, :] > th.arange(max(chunks.tolist(), default=0), device=dev)[:, None]).sum(1).tolist()
        n = state.n_segments.clone() if state is not None else zeros.clone()
        t0 = state.trial_step.clone() if state is not None else zeros.clone()
        episode = None
        if not cfg.inter_episode_attention:
            starts = th.zeros(B, T, dtype=th.long, device=dev) if inner_episode_starts is None else inner_episode_starts.long()
            episode = (state.episode[:, None] if state is not None else zeros[:, None]) + starts.cumsum(1)

        memory, seg_prefix = self._memory_from_state(state, B, dev)
        start = zeros.clone()
        outs, gather_index, offset = [], th.zeros(B, T, dtype=th.long, device=dev), 0
        last_chunk = th.full((B,), -1, dtype=th.long, device=dev)  # -1: the state's segment, -2: closed
        chunk_kv: list[tuple[list[th.Tensor], list[th.Tensor], th.Tensor]] = []
        pending: _PendingSummaries | None = None
        for chunk_i, b in enumerate(active):
            remaining = lengths - start
            clen = th.clamp(
                th.minimum(remaining, seg_total - j if cfg.uses_summaries else th.full_like(remaining, cfg.l_seg)), min=0
            )
            C = int(clen.max()) if B > 0 else 0
            if C == 0:
                break
            p = th.arange(C, device=dev)
            tok_valid = p < clen[:b, None]  # (b, C)
            src = th.clamp(start[:b, None] + p, max=T - 1)
            xc = x[:b].gather(1, src[..., None].expand(b, C, x.shape[-1]))
            if cfg.uses_summaries:
                closing = (j + clen == seg_total) & (clen > 0)
                out, obs_kv, pending = self._summary_chunk(
                    xc,
                    tok_valid,
                    n[:b],
                    j[:b],
                    seg_total[:b],
                    memory,
                    seg_prefix if chunk_i == 0 else None,
                    _PendingSummaries.head(pending, b),
                    closing[:b],
                    scales,
                )
                if return_state:
                    chunk_kv.append((*obs_kv, clen))
                    last_chunk = th.where(clen > 0, th.where(closing, -2, chunk_i), last_chunk)
                n, j = n + closing.long(), th.where(closing, 0, j + clen)
                seg_total = th.where(closing, s, seg_total)
            else:
                steps = t0[:b, None] + start[:b, None] + p
                tok_episode = None if episode is None else episode[:b].gather(1, src)
                out, kv_new = self._full_context_chunk(xc, tok_valid, steps, tok_episode, memory, scales)
                memory.append(_MemoryBlock(kv_new[0], kv_new[1], tok_valid, steps, tok_episode))
                memory.add_total(clen[:b])
            outs.append(out.reshape(b * C, cfg.d_model))
            rows, cols = tok_valid.nonzero(as_tuple=True)
            gather_index[rows, start[rows] + cols] = offset + rows * C + cols
            offset += b * C
            start = start + clen
            if cfg.tbptt_segments is not None and (chunk_i + 1) % cfg.tbptt_segments == 0:
                memory.detach()
                if pending is not None:
                    pending = _PendingSummaries(pending.summaries.detach(), pending.valid, pending.n)
        if pending is not None and return_state:  # the last summaries are only re-encoded when a state is wanted
            self._append_summaries(memory, *self._reencode(pending.summaries, pending.n, memory, scales), pending.valid)
        if not outs:
            y = x.new_zeros(B, T, cfg.d_model)
        else:
            y = th.cat(outs)[gather_index]
            y = y * (th.arange(T, device=dev) < lengths[:, None])[..., None]
        new_state = None
        if return_state:
            new_state = self._state_from_memory(
                memory, state, seg_prefix, chunk_kv, last_chunk, n, j, t0 + lengths, episode, lengths
            )
        return y, new_state

    def _chunks_per_row(self, lengths: th.Tensor, j: th.Tensor, seg_total: th.Tensor, s: int, return_state: bool) -> th.Tensor:
        """``(B,)`` chunks each row takes in :meth:`forward_trials` (its pieces between segment closes)."""
        cfg = self.config
        if not cfg.uses_summaries:
            return (lengths + cfg.l_seg - 1) // cfg.l_seg
        first = th.minimum(lengths, seg_total - j)
        chunks = th.where(lengths > 0, 1 + (lengths - first + s - 1) // s, 0)
        if return_state and not cfg.direct_kv:
            # A row whose last piece closes a segment stays for one more chunk: its summaries are
            # re-encoded there, as the state needs them.
            after_first = lengths - (seg_total - j)
            chunks = chunks + ((lengths > 0) & (after_first >= 0) & (th.remainder(after_first, s) == 0)).long()
        return chunks

    def _memory_from_state(self, state: MemoState | None, B: int, dev: th.device):
        """The carried memory and the in-progress segment's KV, taken from an acting state."""
        cfg = self.config
        window = cfg.l_sum if cfg.variant == "rmt" else cfg.memory_budget
        if state is None:
            return _TrainingMemory(window, th.zeros(B, dtype=th.long, device=dev)), None
        copy = th.is_grad_enabled()  # the state may be updated in place later; keep the graph's inputs intact
        S = state.seg_capacity
        index = state.memory_slots()
        ks = [state.k[i][:, :, S:] for i in range(cfg.n_layers)]
        vs = [state.v[i][:, :, S:] for i in range(cfg.n_layers)]
        if copy:
            ks, vs = [k.clone() for k in ks], [v.clone() for v in vs]
        episode = None if state.slot_episode is None else state.slot_episode[:, S:]
        memory = _TrainingMemory(window, state.mem_written.clone())
        memory.blocks.append(_MemoryBlock(ks, vs, index >= 0, index, episode))
        seg_prefix = None
        if cfg.uses_summaries and int(state.seg_len.max()) > 0:
            P = int(state.seg_len.max())
            pk = [state.k[i][:, :, :P].clone() if copy else state.k[i][:, :, :P] for i in range(cfg.n_layers)]
            pv = [state.v[i][:, :, :P].clone() if copy else state.v[i][:, :, :P] for i in range(cfg.n_layers)]
            seg_prefix = (pk, pv, th.arange(P, device=dev) < state.seg_len[:, None])
        return memory, seg_prefix

    def _summary_chunk(
        self,
        xc: th.Tensor,
        tok_valid: th.Tensor,
        n: th.Tensor,
        j: th.Tensor,
        seg_total: th.Tensor,
        memory: _TrainingMemory,
        seg_prefix: tuple[list[th.Tensor], list[th.Tensor], th.Tensor] | None,
        pending: _PendingSummaries | None,
        closing: th.Tensor,
        scales: list[float | None] | None,
    ) -> tuple[th.Tensor, tuple[list[th.Tensor], list[th.Tensor]], _PendingSummaries | None]:
        """
        One segment (or the rest of one) for memo/rmt: ``[new summaries ; obs ; queries]`` over the memory.

        The previous segment's summaries are re-encoded as the first tokens of this forward rather than
        in a pass of their own: they attend only to the older memory and to each other, so their KV is
        exactly that of a separate re-encoding, and the observations after them see them as memory.
        """
        cfg, l_sum = self.config, self.config.l_sum
        B, C, _ = xc.shape
        dev = xc.device
        p, qk = th.arange(C, device=dev), th.arange(l_sum, device=dev)
        base = self._base_position(n)
        P = 0 if pending is None else l_sum
        parts, positions = [], []
        if pending is not None:
            parts.append(pending.summaries)
            positions.append((pending.n * l_sum)[:, None] + qk if cfg.variant == "memo" else qk.expand(B, l_sum))
        parts += [xc, self.summary_queries.expand(B, l_sum, -1)]
        positions += [base[:, None] + j[:, None] + p, (base + seg_total)[:, None] + qk]
        tokens, positions = th.cat(parts, dim=1), th.cat(positions, dim=1)
        Q = P + C + l_sum

        # Keys: [memory | in-progress segment prefix | new summaries | chunk obs | queries]. Summary rows see the
        # older memory (memo) and earlier summaries; obs rows see the memory with the new summaries, and obs
        # causally; query rows see every valid obs and earlier queries; padded rows see themselves.
        ii = th.arange(Q, device=dev)
        is_summary = ii < P
        key_parts = []
        total = memory.total[:B]
        total_after = total if pending is None else total + l_sum * pending.valid.long()
        if memory.blocks:
            valid, index, _ = memory.meta(B)
            if cfg.variant == "rmt" or memory.window is None:
                old_for_summaries = valid if cfg.variant == "memo" else th.zeros_like(valid)
            else:
                old_for_summaries = valid & (index >= total[:, None] - memory.window)
            old_for_rest = valid if memory.window is None else valid & (index >= total_after[:, None] - memory.window)
            key_parts.append(th.where(is_summary[None, :, None], old_for_summaries[:, None, :], old_for_rest[:, None, :]))
        if seg_prefix is not None:
            key_parts.append(seg_prefix[2][:B, None, :].expand(B, Q, -1) & ~is_summary[None, :, None])
        if pending is not None:
            new_index = total[:, None] + qk
            new_ok = pending.valid[:, None].expand(B, l_sum)
            if memory.window is not None:
                new_ok = new_ok & (new_index >= total_after[:, None] - memory.window)
            causal = (ii[:, None] >= qk[None, :]) & is_summary[:, None]  # summary rows: causal among themselves
            summary_keys = th.where(
                is_summary[None, :, None], causal[None] | (ii[:, None] == qk[None, :])[None], new_ok[:, None, :]
            )
            key_parts.append(summary_keys)
        obs_keys = (ii[:, None] >= P + p[None, :]) & tok_valid[:, None, :] & ~is_summary[:, None]
        obs_keys = obs_keys | (ii[:, None] == P + p[None, :])
        query_keys = (ii[:, None] >= P + C + qk[None, :]).expand(B, Q, l_sum)
        mask = th.cat([*key_parts, obs_keys, query_keys], dim=-1)[:, None]  # (B, 1, Q, K)

        kvs = []
        for i in range(cfg.n_layers):
            mk, mv = memory.kv(i, B)
            if seg_prefix is not None:
                pk, pv = seg_prefix[0][i][:B], seg_prefix[1][i][:B]
                mk = pk if mk is None else th.cat([mk, pk], dim=2)
                mv = pv if mv is None else th.cat([mv, pv], dim=2)
            kvs.append(ConcatKV(mk, mv))
        out = self._run(tokens, positions, mask, kvs, scales)
        kv_new = self._new_kv(kvs, B, Q, dev, xc.dtype)

        if pending is not None:
            self._append_summaries(memory, [k[:, :, :P] for k in kv_new[0]], [v[:, :, :P] for v in kv_new[1]], pending.valid)
        obs_kv = ([k[:, :, P : P + C] for k in kv_new[0]], [v[:, :, P : P + C] for v in kv_new[1]])
        new_pending = None
        if closing.any():
            if cfg.direct_kv:
                q_kv = ([k[:, :, P + C :] for k in kv_new[0]], [v[:, :, P + C :] for v in kv_new[1]])
                self._append_summaries(memory, *q_kv, closing)
            else:
                new_pending = _PendingSummaries(out[:, P + C :], closing, n)
        return out[:, P : P + C], obs_kv, new_pending

    @staticmethod
    def _append_summaries(memory: _TrainingMemory, new_k, new_v, valid: th.Tensor) -> None:
        """Add one summary block to the memory for the rows in ``valid``."""
        l_sum = new_k[0].shape[2]
        index = memory.total[: len(valid), None] + th.arange(l_sum, device=valid.device)
        memory.add_total(l_sum * valid.long())
        memory.append(_MemoryBlock(new_k, new_v, valid[:, None].expand(-1, l_sum), index))

    def _reencode(
        self, summaries: th.Tensor, n: th.Tensor, memory: _TrainingMemory, scales: list[float | None] | None
    ) -> tuple[list[th.Tensor], list[th.Tensor]]:
        """Feed the new summaries back through the stack as memory tokens; return their per-layer KV."""
        cfg, l_sum = self.config, self.config.l_sum
        B, dev = summaries.shape[0], summaries.device
        qk = th.arange(l_sum, device=dev)
        causal = th.ones(l_sum, l_sum, dtype=th.bool, device=dev).tril().expand(B, l_sum, l_sum)
        if cfg.variant == "memo" and memory.blocks:
            mask = th.cat([memory.visible(B)[:, None, :].expand(B, l_sum, -1), causal], dim=-1)
            kvs = [ConcatKV(*memory.kv(i, B)) for i in range(cfg.n_layers)]
        else:  # rmt re-encodes alone, at 0..l_sum-1
            mask = causal
            kvs = [ConcatKV(None, None) for _ in range(cfg.n_layers)]
        positions = (n * l_sum)[:, None] + qk if cfg.variant == "memo" else qk.expand(B, l_sum)
        self._run(summaries, positions, mask[:, None], kvs, scales)
        return self._new_kv(kvs, B, l_sum, dev, summaries.dtype)

    def _full_context_chunk(
        self,
        xc: th.Tensor,
        tok_valid: th.Tensor,
        steps: th.Tensor,
        tok_episode: th.Tensor | None,
        memory: _TrainingMemory,
        scales: list[float | None] | None,
    ) -> tuple[th.Tensor, tuple[list[th.Tensor], list[th.Tensor]]]:
        """A chunk of fct: every earlier token is memory (windowed and episode-masked if configured)."""
        cfg = self.config
        B, C, _ = xc.shape
        p = th.arange(C, device=xc.device)
        chunk_keys = (p[:, None] >= p[None, :]) & tok_valid[:, None, :]
        key_steps, key_parts = steps, []
        if memory.blocks:
            valid, index, episode = memory.meta(B)
            key_parts.append(valid[:, None, :].expand(B, C, -1))
            key_steps = th.cat([index, steps], dim=1)
            key_episode = None if tok_episode is None else th.cat([episode, tok_episode], dim=1)
        else:
            key_episode = tok_episode
        mask = th.cat([*key_parts, chunk_keys.expand(B, C, C)], dim=-1)
        if cfg.memory_budget is not None:
            mask = mask & (key_steps[:, None, :] > steps[:, :, None] - cfg.memory_budget)
        if key_episode is not None:
            mask = mask & (key_episode[:, None, :] == tok_episode[:, :, None])
        mask = mask | th.cat([th.zeros_like(mask[..., : mask.shape[-1] - C]), (p[:, None] == p[None, :]).expand(B, C, C)], -1)
        kvs = [ConcatKV(*memory.kv(i, B)) for i in range(cfg.n_layers)]
        out = self._run(xc, steps, mask[:, None], kvs, scales)
        return out, self._new_kv(kvs, B, C, xc.device, xc.dtype)

    def _new_kv(self, kvs: list[ConcatKV], B: int, q: int, dev: th.device, dtype: th.dtype):
        """The new tokens' KV per layer (zeros for a block dropped by depth dropout: never read in this call)."""
        if all(kv.new_k is not None for kv in kvs):
            return [kv.new_k for kv in kvs], [kv.new_v for kv in kvs]
        cfg = self.config
        empty = th.zeros(B, cfg.n_heads, q, cfg.head_dim, device=dev, dtype=dtype)
        return [kv.new_k if kv.new_k is not None else empty for kv in kvs], [
            kv.new_v if kv.new_v is not None else empty for kv in kvs
        ]

    def _state_from_memory(
        self,
        memory: _TrainingMemory,
        state: MemoState | None,
        seg_prefix,
        chunk_kv,
        last_chunk: th.Tensor,
        n: th.Tensor,
        j: th.Tensor,
        trial_step: th.Tensor,
        episode: th.Tensor | None,
        lengths: th.Tensor,
    ) -> MemoState:
        """Pack the carried memory and each row's unfinished segment into an acting state."""
        cfg = self.config
        B, dev = len(n), n.device
        with th.no_grad():
            max_total = int(memory.total.max()) if B > 0 else 0
            new = MemoState.zeros(
                cfg, B, device=dev, dtype=self.norm.weight.dtype, max_steps=int(trial_step.max()) if B else 0
            )
            if cfg.memory_budget is None and cfg.variant != "rmt":
                new.grow_memory(max_total)
            S, cap = new.seg_capacity, new.mem_capacity
            for block in memory.blocks:  # blocks may hold only the leading rows (see _TrainingMemory)
                keep = block.valid & (block.index >= memory.total[: len(block.valid), None] - cap)
                b_idx, m_idx = keep.nonzero(as_tuple=True)
                slot = S + th.remainder(block.index[b_idx, m_idx], cap)
                for i in range(cfg.n_layers):
                    new.k[i][b_idx, :, slot] = block.k[i][b_idx, :, m_idx].to(new.k.dtype)
                    new.v[i][b_idx, :, slot] = block.v[i][b_idx, :, m_idx].to(new.v.dtype)
                if new.slot_episode is not None and block.episode is not None:
                    new.slot_episode[b_idx, slot] = block.episode[b_idx, m_idx]
            new.mem_written.copy_(memory.total)
            new.mem_len.copy_(th.clamp(memory.total, max=cap))
            new.n_segments.copy_(n)
            new.trial_step.copy_(trial_step)
            if episode is not None:
                last = th.clamp(lengths - 1, min=0)
                ep_now = episode.gather(1, last[:, None])[:, 0] if episode.shape[1] > 0 else th.zeros_like(n)
                new.episode.copy_(th.where(lengths > 0, ep_now, state.episode if state is not None else th.zeros_like(n)))
            if cfg.uses_summaries:
                self._pack_segments(new, seg_prefix, chunk_kv, last_chunk)
        return new

    def _pack_segments(self, new: MemoState, seg_prefix, chunk_kv, last_chunk: th.Tensor) -> None:
        """Copy each row's in-progress segment KV (state prefix and/or its last chunk) into the segment region."""
        for b in range(new.batch_size):
            parts_k, parts_v = [], []
            c = int(last_chunk[b])
            if c == -2:
                continue
            if seg_prefix is not None and c in (-1, 0):
                length = int(seg_prefix[2][b].sum())
                parts_k.append([k[b, :, :length] for k in seg_prefix[0]])
                parts_v.append([v[b, :, :length] for v in seg_prefix[1]])
            if c >= 0:
                ks, vs, clen = chunk_kv[c]
                parts_k.append([k[b, :, : int(clen[b])] for k in ks])
                parts_v.append([v[b, :, : int(clen[b])] for v in vs])
            if not parts_k:
                continue
            for i in range(self.config.n_layers):
                seg_k = th.cat([pk[i] for pk in parts_k], dim=1)
                seg_v = th.cat([pv[i] for pv in parts_v], dim=1)
                new.k[i, b, :, : seg_k.shape[1]] = seg_k
                new.v[i, b, :, : seg_v.shape[1]] = seg_v
            new.seg_len[b] = seg_k.shape[1]

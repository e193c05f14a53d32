"""
``MemoState``: the per-env KV cache of the acting path.

Layout of the slot axis, per layer and env::

    [ segment region: l_seg obs slots + l_sum query scratch | memory ring: mem_capacity slots ]

The segment region comes first so that the slots worth attending to are always the prefix
``[0, seg_capacity + max(mem_len))``, whatever each env's memory length. ``fct`` has no segment
region: every token goes to the memory ring, after one attention-sink slot with
``fct_positions="paper"`` (rewritten from the weights at every step, never masked).

A memory token with trial-global index ``g`` lives in ring slot ``g % mem_capacity``; with a
streaming budget the ring is exactly the budget, so writing the newest token evicts the oldest, and
positions are never re-indexed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import torch as th

from sb3_memo.memory.config import MemoConfig
from sb3_memo.memory.positions import in_window

if TYPE_CHECKING:
    from sb3_memo.memory.execute import BlockKV
    from sb3_memo.memory.plan import Plan


class MemoState:
    """
    Preallocated per-env memory and segment KV, with valid lengths.

    Validity comes from the lengths alone: slots past them are masked out (a zeroed key would still
    receive softmax weight), and a reset zeroes a row's slots only so that nothing non-finite stays
    behind. It holds exactly the memory tokens plus the current
    segment, never a per-step history. Create one with :meth:`zeros`.

    :param config: The memory config the state belongs to.
    :param k: ``(n_layers, B, n_heads, slots, head_dim)`` keys (RoPE already applied).
    :param v: Matching values.
    :param counters: Per-env ``(B,)`` integer tensors: ``seg_len``, ``mem_len``, ``mem_written``,
        ``n_segments``, ``trial_step``, ``episode`` and ``episode_step``.
    :param slot_episode: ``(B, slots)`` inner-episode id per slot, only for the no-IEA baseline.
    :param seg_capacity: Slots before the memory ring (default :meth:`seg_capacity_for`). A state built by a
        training forward under a randomised segment length may hold a longer segment in progress than ``l_seg``.
    """

    COUNTERS: tuple[str, ...] = ("seg_len", "mem_len", "mem_written", "n_segments", "trial_step", "episode", "episode_step")

    def __init__(
        self,
        config: MemoConfig,
        k: th.Tensor,
        v: th.Tensor,
        counters: dict[str, th.Tensor],
        slot_episode: th.Tensor | None = None,
        seg_capacity: int | None = None,
    ) -> None:
        self.config = config
        self._seg_capacity = self.seg_capacity_for(config) if seg_capacity is None else int(seg_capacity)
        self.k, self.v = k, v
        # seg_len: obs tokens in the current segment; mem_len: memory tokens held;
        # mem_written: memory tokens written this trial (ring pointer, and fct's trial step);
        # n_segments: segments closed this trial (positions use it, not mem_len, so streaming never re-indexes);
        # episode: inner episodes started this trial; episode_step: steps taken in the current inner episode
        # (both only kept by configs that read inner-episode starts).
        self.seg_len, self.mem_len, self.mem_written = counters["seg_len"], counters["mem_len"], counters["mem_written"]
        self.n_segments, self.trial_step, self.episode = counters["n_segments"], counters["trial_step"], counters["episode"]
        self.episode_step = counters["episode_step"]
        self.slot_episode = slot_episode

    # ------------------------------------------------------------------ construction
    @staticmethod
    def seg_capacity_for(config: MemoConfig) -> int:
        """Slots before the memory ring: the segment region (memo, rmt) or fct's attention sink (if any)."""
        if config.uses_summaries:
            return config.l_seg + config.l_sum
        return 1 if config.attention_sink else 0

    @staticmethod
    def mem_capacity_for(config: MemoConfig, max_steps: int | None = None) -> int:
        """Memory ring slots: the streaming budget, rmt's one summary, or enough for ``max_steps``."""
        if config.variant == "rmt":
            return config.l_sum
        if config.memory_budget is not None:
            return config.memory_budget
        if config.variant == "memo":
            n_closes = (max_steps // config.l_seg) if max_steps is not None else 8
            return max(n_closes, 1) * config.l_sum
        return max(max_steps if max_steps is not None else config.l_seg, 1)

    @classmethod
    def zeros(
        cls,
        config: MemoConfig,
        batch_size: int,
        device: th.device | str = "cpu",
        dtype: th.dtype = th.float32,
        max_steps: int | None = None,
        seg_capacity: int | None = None,
    ) -> MemoState:
        """
        An empty state (every env at the start of a trial).

        :param config: The memory config.
        :param batch_size: Number of envs.
        :param device: Device of the cache.
        :param dtype: Cache dtype (float32 by default).
        :param max_steps: Expected longest trial, to size the cache once; it grows if exceeded.
        :param seg_capacity: Slots before the memory ring (default :meth:`seg_capacity_for`).
        :return: The state.
        """
        seg_capacity = cls.seg_capacity_for(config) if seg_capacity is None else seg_capacity
        slots = seg_capacity + cls.mem_capacity_for(config, max_steps)
        shape = (config.n_layers, batch_size, config.n_heads, slots, config.head_dim)
        counters = {name: th.zeros(batch_size, dtype=th.long, device=device) for name in cls.COUNTERS}
        slot_episode = None
        if not config.inter_episode_attention:
            slot_episode = th.zeros(batch_size, slots, dtype=th.long, device=device)
        return cls(
            config,
            th.zeros(shape, device=device, dtype=dtype),
            th.zeros(shape, device=device, dtype=dtype),
            counters,
            slot_episode,
            seg_capacity,
        )

    # ------------------------------------------------------------------ geometry
    @property
    def batch_size(self) -> int:
        return self.k.shape[1]

    @property
    def device(self) -> th.device:
        return self.k.device

    @property
    def seg_capacity(self) -> int:
        return self._seg_capacity

    @property
    def mem_capacity(self) -> int:
        return self.k.shape[3] - self.seg_capacity

    def tokens_held(self) -> th.Tensor:
        """``(B,)`` memory tokens plus current-segment tokens held per env."""
        return self.mem_len + self.seg_len

    def bytes_held(self) -> th.Tensor:
        """``(B,)`` bytes of KV actually held per env (keys and values, all layers)."""
        per_token = 2 * self.k.shape[0] * self.k.shape[2] * self.k.shape[4] * self.k.element_size()
        return self.tokens_held() * per_token

    def bytes_allocated(self) -> int:
        """Bytes of the preallocated cache, all envs."""
        return 2 * self.k.numel() * self.k.element_size()

    def memory_slots(self) -> th.Tensor:
        """``(B, mem_capacity)`` trial-global index of the memory token in each ring slot (``-1`` if empty)."""
        cap = self.mem_capacity
        slot = th.arange(cap, device=self.device)
        written = self.mem_written[:, None]
        # The newest token with g % cap == slot, among the mem_len held ones.
        g = written - 1 - th.remainder(written - 1 - slot, cap)
        return th.where(in_window(g, written, self.mem_len[:, None]), g, th.full_like(g, -1))

    # ------------------------------------------------------------------ updates
    def reset(self, mask: th.Tensor) -> None:
        """
        Start a new trial for the envs where ``mask`` is true.

        The lengths go to zero, which masks every slot; the slots are zeroed too, because a masked
        NaN or inf (from a corrupt observation before the reset) still gives ``0 * nan`` in attention.

        :param mask: ``(B,)`` boolean.
        """
        if mask.any():
            mask = mask.to(device=self.device, dtype=th.bool)
            for name in self.COUNTERS:
                getattr(self, name).mul_(~mask)
            self.k[:, mask] = 0
            self.v[:, mask] = 0

    def grow_memory(self, min_capacity: int, exact: bool = False) -> None:
        """
        Enlarge the memory ring so it holds ``min_capacity`` tokens; only for unbounded memory.

        :param min_capacity: Memory slots needed.
        :param exact: Grow to exactly ``min_capacity`` instead of at least doubling (amortised growth).
        """
        cap = self.mem_capacity
        if min_capacity <= cap:
            return
        if self.config.memory_budget is not None or self.config.variant == "rmt":
            raise RuntimeError("A bounded memory ring cannot grow.")
        new_cap = min_capacity if exact else max(min_capacity, 2 * cap)
        extra = new_cap - cap
        # Never wrapped (no budget), so ring slot == global index and the old slots stay valid.
        pad = self.k.new_zeros(*self.k.shape[:3], extra, self.k.shape[4])
        self.k, self.v = th.cat([self.k, pad], dim=3), th.cat([self.v, pad.clone()], dim=3)
        if self.slot_episode is not None:
            self.slot_episode = th.cat([self.slot_episode, self.slot_episode.new_zeros(self.batch_size, extra)], dim=1)

    def select(self, indices: Sequence[int] | th.Tensor) -> MemoState:
        """
        A new state holding the given envs (copies).

        :param indices: Env indices (repeats allowed, e.g. to replicate one prefilled env).
        :return: The selected state.
        """
        idx = th.as_tensor(indices, dtype=th.long, device=self.device)
        counters = {name: getattr(self, name)[idx].clone() for name in self.COUNTERS}
        slot_episode = None if self.slot_episode is None else self.slot_episode[idx].clone()
        k, v = self.k[:, idx].clone(), self.v[:, idx].clone()
        return MemoState(self.config, k, v, counters, slot_episode, self.seg_capacity)

    def assign(self, indices: Sequence[int] | th.Tensor, other: MemoState) -> None:
        """
        Overwrite the given envs with the rows of ``other`` (same config); both grow to the larger memory.

        :param indices: Env indices in this state.
        :param other: A state with ``len(indices)`` envs.
        """
        if other.seg_capacity != self.seg_capacity:
            raise ValueError(
                f"Cannot assign a state with {other.seg_capacity} segment slots into one with {self.seg_capacity}: "
                "states built under a randomised segment length only continue training forwards."
            )
        idx = th.as_tensor(indices, dtype=th.long, device=self.device)
        capacity = max(self.mem_capacity, other.mem_capacity)
        self.grow_memory(capacity, exact=True)
        other.grow_memory(capacity, exact=True)
        self.k[:, idx], self.v[:, idx] = other.k.to(self.k), other.v.to(self.v)
        for name in self.COUNTERS:
            getattr(self, name)[idx] = getattr(other, name).to(self.device)
        if self.slot_episode is not None and other.slot_episode is not None:
            self.slot_episode[idx] = other.slot_episode.to(self.device)

    def to(self, device: th.device | str) -> MemoState:
        """
        A copy on another device.

        :param device: Target device.
        :return: The moved state.
        """
        counters = {name: getattr(self, name).to(device) for name in self.COUNTERS}
        slot_episode = None if self.slot_episode is None else self.slot_episode.to(device)
        return MemoState(self.config, self.k.to(device), self.v.to(device), counters, slot_episode, self.seg_capacity)

    def clone(self) -> MemoState:
        """A copy (the config is shared, as in :meth:`select`)."""
        counters = {name: getattr(self, name).clone() for name in self.COUNTERS}
        slot_episode = None if self.slot_episode is None else self.slot_episode.clone()
        return MemoState(self.config, self.k.clone(), self.v.clone(), counters, slot_episode, self.seg_capacity)

    def __repr__(self) -> str:
        return (
            f"MemoState(variant={self.config.variant!r}, envs={self.batch_size}, "
            f"tokens_held={self.tokens_held().tolist()}, slots={self.k.shape[3]})"
        )


class CacheKV:
    """
    :class:`~sb3_memo.memory.layers.KVSource` over one layer of a :class:`MemoState`.

    New keys/values are written into their slots, then the attended slot prefix is returned.

    :param state: The state.
    :param layer: Layer index.
    :param slots: ``(b, q)`` slot of each new token.
    :param attend_len: Number of leading slots to attend to.
    :param rows: Env indices this call covers (``None``: all envs).
    :param row_index: ``(b, q)`` env of each new token; pass it to share one index across layers.
    """

    def __init__(
        self,
        state: MemoState,
        layer: int,
        slots: th.Tensor,
        attend_len: int,
        rows: th.Tensor | None = None,
        row_index: th.Tensor | None = None,
    ) -> None:
        self.state, self.layer, self.slots, self.attend_len, self.rows = state, layer, slots, attend_len, rows
        self.row_index = row_index if row_index is not None else self.row_index_for(state, slots, rows)

    @staticmethod
    def row_index_for(state: MemoState, slots: th.Tensor, rows: th.Tensor | None = None) -> th.Tensor:
        rows = rows if rows is not None else th.arange(state.batch_size, device=state.device)
        return rows[:, None].expand_as(slots)

    def extend(self, k: th.Tensor, v: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        cache_k, cache_v = self.state.k[self.layer], self.state.v[self.layer]  # (B, H, slots, hd)
        cache_k[self.row_index, :, self.slots] = k.transpose(1, 2).to(cache_k.dtype)  # indexed view is (b, q, H, hd)
        cache_v[self.row_index, :, self.slots] = v.transpose(1, 2).to(cache_v.dtype)
        if self.rows is None:
            return cache_k[:, :, : self.attend_len].to(k.dtype), cache_v[:, :, : self.attend_len].to(v.dtype)
        return cache_k[self.rows, :, : self.attend_len].to(k.dtype), cache_v[self.rows, :, : self.attend_len].to(v.dtype)


@th.no_grad()
def state_from_plan(
    config: MemoConfig,
    plan: Plan,
    memory_kv: Mapping[int, BlockKV],
    state_segment: BlockKV | None,
    segment_kv: Sequence[BlockKV],
    dtype: th.dtype,
) -> MemoState:
    """
    The acting state after the rows of a planned ``forward_trials`` call (rows sorted as planned).

    :param config: The memory config.
    :param plan: The call's plan (with ``plan.end``).
    :param memory_kv: Keys and values of every memory block the run wrote.
    :param state_segment: Keys and values of the continued state's in-progress segment (``None``: none read).
    :param segment_kv: Per piece, the keys and values of its observations.
    :param dtype: Cache dtype.
    :return: The state.
    """
    end = plan.end
    B, dev = len(end.n_segments), end.n_segments.device
    seg_capacity, fills = None, None
    if config.uses_summaries:
        fills = _segment_fills(plan, state_segment is not None)
        if B > 0:  # under a randomised segment length the segment in progress can outgrow l_seg + l_sum slots
            seg_capacity = max(MemoState.seg_capacity_for(config), int(fills[0].max()))
    max_steps = int(end.trial_step.max()) if B else 0
    new = MemoState.zeros(config, B, device=dev, dtype=dtype, max_steps=max_steps, seg_capacity=seg_capacity)
    if config.memory_budget is None and config.variant != "rmt":
        new.grow_memory(int(end.mem_written.max()) if B > 0 else 0)
    S, cap = new.seg_capacity, new.mem_capacity
    for block in end.memory:  # blocks may hold only the leading rows (see pieces.Piece)
        keys, kv = block.keys, memory_kv[block.id]
        keep = keys.valid & in_window(keys.index, end.mem_written[: len(keys.valid), None], cap)
        b_idx, m_idx = keep.nonzero(as_tuple=True)
        slot = S + th.remainder(keys.index[b_idx, m_idx], cap)
        for i in range(config.n_layers):
            new.k[i][b_idx, :, slot] = kv.k[i][b_idx, :, m_idx].to(new.k.dtype)
            new.v[i][b_idx, :, slot] = kv.v[i][b_idx, :, m_idx].to(new.v.dtype)
        if new.slot_episode is not None and keys.episode is not None:
            new.slot_episode[b_idx, slot] = keys.episode[b_idx, m_idx]
    new.mem_written.copy_(end.mem_written)
    new.mem_len.copy_(th.clamp(end.mem_written, max=cap))
    new.n_segments.copy_(end.n_segments)
    new.trial_step.copy_(end.trial_step)
    if end.episode_step is not None:
        new.episode_step.copy_(end.episode_step)
    if end.episode is not None:
        new.episode.copy_(end.episode)
    if config.uses_summaries:
        _pack_segments(new, plan, state_segment, segment_kv, *fills)
    return new


def _segment_fills(plan: Plan, continues_state_segment: bool) -> tuple[th.Tensor, th.Tensor]:
    """Per row: the in-progress segment's length after the call, and how many of its tokens come from the state."""
    end = plan.end
    piece = end.segment_piece  # per row: the piece that ends its segment in progress (-1: the state's, -2: none)
    from_state = th.zeros_like(end.n_segments)
    if continues_state_segment:  # the continued state's tokens come first, for rows still in that segment
        from_state = th.where((piece == -1) | (piece == 0), end.state_fill, 0)
    length = from_state.clone()
    for c in sorted(set(piece[piece >= 0].tolist())):
        b = plan.pieces[c].rows  # a piece holds only its leading rows
        length[:b] += th.where(piece[:b] == c, plan.pieces[c].lengths[:b], 0)
    return length, from_state


def _pack_segments(
    new: MemoState,
    plan: Plan,
    state_segment: BlockKV | None,
    segment_kv: Sequence[BlockKV],
    length: th.Tensor,
    fill: th.Tensor,
) -> None:
    """
    Copy each row's in-progress segment KV (the continued state's and/or its last piece's) into the segment region.

    ``length`` and ``fill`` are :func:`_segment_fills`'s: the segment's length, and its tokens from the state.
    """
    piece = plan.end.segment_piece
    if state_segment is not None:
        _copy_tokens(new, state_segment, fill, th.zeros_like(fill))
    for c in sorted(set(piece[piece >= 0].tolist())):
        kv = segment_kv[c]
        b = kv.k[0].shape[0]
        take = th.where(piece[:b] == c, plan.pieces[c].lengths[:b], 0)
        _copy_tokens(new, kv, take, fill[:b])
    new.seg_len.copy_(length)


def _copy_tokens(new: MemoState, kv: BlockKV, count: th.Tensor, offset: th.Tensor) -> None:
    """Write the first ``count[r]`` tokens of ``kv``'s row ``r`` into ``new``'s segment slots from ``offset[r]``."""
    width = kv.k[0].shape[2]
    b_idx, t_idx = (th.arange(width, device=count.device) < count[:, None]).nonzero(as_tuple=True)
    if len(b_idx) == 0:
        return
    slot = offset[b_idx] + t_idx
    for i in range(new.k.shape[0]):
        new.k[i][b_idx, :, slot] = kv.k[i][b_idx, :, t_idx].to(new.k.dtype)
        new.v[i][b_idx, :, slot] = kv.v[i][b_idx, :, t_idx].to(new.v.dtype)

"""
Planning a :meth:`~sb3_memo.memory.MemoTransformer.forward_trials` call: everything about it that does not
depend on the weights, as plain functions of the config and the rows' counters, returning a frozen :class:`Plan`.

Reading a continued state takes its counters only (:func:`read_rows`), never its keys and values; the
run (:mod:`~sb3_memo.memory.execute`) takes those, in the planned row order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch as th

from sb3_memo.memory.config import MemoConfig
from sb3_memo.memory.masks import Keys, reencode_mask
from sb3_memo.memory.pieces import (
    MemoryBlock,
    PendingSummaries,
    Piece,
    PlannedMemory,
    full_context_pieces,
    segment_pieces,
)
from sb3_memo.memory.positions import episode_steps
from sb3_memo.memory.state import MemoState

STATE_BLOCK = 0  # id of the memory block holding a continued state's memory ring


class Rows(NamedTuple):
    """The rows of a call as planning reads them, one entry per row, so that one sort applies to all."""

    n_steps: int  # T, steps per row of x
    lengths: th.Tensor  # (B,) valid steps
    seg_len: th.Tensor  # (B,) observations of the segment in progress before the rows (a state's)
    n_segments: th.Tensor  # (B,) segments closed before the rows
    trial_step: th.Tensor  # (B,) trial step of each row's first step
    episode: th.Tensor  # (B,) inner episodes started before the rows
    episode_step: th.Tensor  # (B,) steps taken in the inner episode in progress
    inner_starts: th.Tensor | None  # (B, T) bool (configs reading inner episodes only)
    mem_written: th.Tensor  # (B,) memory tokens written before the rows
    memory: Keys | None  # a continued state's memory ring (None: no state)

    def take(self, order: th.Tensor) -> Rows:
        """The rows in ``order``."""

        def rows_of(value):
            if isinstance(value, Keys):
                return Keys(*(rows_of(v) for v in value))
            return value[order] if isinstance(value, th.Tensor) else value

        return Rows(*(rows_of(value) for value in self))


class Reencode(NamedTuple):
    """The last closed segment's summaries, re-encoded after the last piece for the state."""

    rows: int
    n_segments: th.Tensor  # (rows,) the segment they summarise
    memory: tuple[int, ...]  # memory blocks attended
    mask: th.Tensor  # (rows, 1, l_sum, K)
    block: int  # the block they become


class PlanEnd(NamedTuple):
    """What the state after the rows is built from (``return_state``), rows sorted as planned."""

    reencode: Reencode | None
    memory: tuple[MemoryBlock, ...]  # the blocks still visible, in key order
    mem_written: th.Tensor  # (B,) memory tokens written in the trial
    n_segments: th.Tensor  # (B,)
    trial_step: th.Tensor  # (B,)
    episode: th.Tensor | None  # (B,) configs reading inner episodes
    episode_step: th.Tensor | None  # (B,) fct_positions="paper"
    segment_piece: th.Tensor | None  # (B,) piece ending the segment in progress (-1: the state's alone, -2: none)
    state_fill: th.Tensor  # (B,) observations of the continued state's in-progress segment


@dataclass(frozen=True, eq=False)
class Plan:
    """A planned :meth:`~sb3_memo.memory.MemoTransformer.forward_trials` call over rows sorted by their number of pieces."""

    order: th.Tensor | None  # the sort (None: already sorted)
    inverse: th.Tensor | None
    pieces: tuple[Piece, ...]
    output_index: th.Tensor  # in the callers' row order: (B, T) each step's output among the pieces', or (N,) selected
    output_mask: th.Tensor | None  # (B, T, 1) valid steps (None with select)
    episode_step: th.Tensor | None  # (B, T) within-episode step of every step (fct_positions="paper")
    state_segment: int  # leading segment slots read from a continued state (0: none)
    end: PlanEnd | None  # for return_state


# ---------------------------------------------------------------------- inputs
def read_rows(
    config: MemoConfig,
    shape: tuple[int, int],
    device: th.device,
    lengths: th.Tensor | None,
    state: MemoState | None,
    inner_episode_starts: th.Tensor | None,
) -> Rows:
    """
    Validate the rows of a call and read the counters of the state they continue (never its keys and values).

    :param config: The memory config.
    :param shape: ``(B, T)`` of the input tokens.
    :param device: Their device.
    :param lengths: ``(B,)`` valid steps per row (default: all ``T``).
    :param state: The state the rows continue, or ``None``.
    :param inner_episode_starts: ``(B, T)`` bool inner-episode starts, or ``None``.
    :return: The rows.
    """
    B, T = shape
    if lengths is None:
        lengths = th.full((B,), T, dtype=th.long, device=device)
    lengths = th.as_tensor(lengths, device=device).long()
    if lengths.shape != (B,) or (lengths < 0).any() or (lengths > T).any():
        raise ValueError(f"lengths must be a ({B},) tensor with values in [0, {T}], got {lengths.tolist()}.")
    if state is not None and state.batch_size != B:
        raise ValueError(f"state holds {state.batch_size} envs but x has {B} rows.")
    starts = None
    if config.uses_inner_episodes:
        starts = th.zeros(B, T, dtype=th.bool, device=device)
        if inner_episode_starts is not None:
            starts = th.as_tensor(inner_episode_starts, device=device).bool()
    if state is None:
        zeros = th.zeros(B, dtype=th.long, device=device)
        return Rows(T, lengths, zeros, zeros, zeros, zeros, zeros, starts, zeros, None)
    index = state.memory_slots()
    episode = None if state.slot_episode is None else state.slot_episode[:, state.seg_capacity :].clone()
    # Clones: a cached plan must not change when the state steps on.
    return Rows(
        n_steps=T,
        lengths=lengths,
        seg_len=state.seg_len.clone(),
        n_segments=state.n_segments.clone(),
        trial_step=state.trial_step.clone(),
        episode=state.episode.clone(),
        episode_step=state.episode_step.clone(),
        inner_starts=starts,
        mem_written=state.mem_written.clone(),
        memory=Keys(index >= 0, index, episode),
    )


def segment_length_key(
    config: MemoConfig,
    n_steps: int,
    lengths: th.Tensor | None,
    state: MemoState | None,
    state_segment_length: int | None,
    segment_length: int,
) -> int | None:
    """
    The segment length as far as a call's plan depends on it: ``None`` where no segment begun in the call closes
    in it (the plan is then the same for every length), else ``segment_length``.

    Segment randomisation draws a length per call; rows too short to close a segment of their own (PPO epochs
    continuing a state over a short rollout) can then reuse one plan for every draw.

    :param config: The memory config.
    :param n_steps: ``T``, steps per row.
    :param lengths: ``(B,)`` valid steps per row (``None``: all ``T``).
    :param state: The state the rows continue, or ``None``.
    :param state_segment_length: Length at which the state's segment in progress closes (default ``l_seg``).
    :param segment_length: The call's segment length.
    :return: ``segment_length`` or ``None``.
    """
    if not config.uses_summaries or segment_length <= config.l_sum:
        return segment_length  # fct plans in l_seg pieces; a bad length is for plan_forward to reject
    new_steps = th.as_tensor(n_steps if lengths is None else lengths)  # steps of segments begun in the call
    if state is not None:  # they begin once the state's open segment closes
        in_progress = state_segment_length if state_segment_length is not None else config.l_seg
        new_steps = new_steps.to(state.seg_len.device) - th.where(state.seg_len > 0, in_progress - state.seg_len, 0)
    longest = int(new_steps.max()) if new_steps.numel() > 0 else 0
    return segment_length if longest >= segment_length else None


# ---------------------------------------------------------------------- the plan
def plan_forward(
    config: MemoConfig,
    rows: Rows,
    segment_length: int,
    state_segment_length: int | None,
    return_state: bool,
    select: th.Tensor | None,
) -> Plan:
    """
    Plan a call: its row order, pieces, masks, positions, and the state after it.

    :param config: The memory config.
    :param rows: The rows (:func:`read_rows`).
    :param segment_length: Length of the segments begun in this call.
    :param state_segment_length: Length at which a continued state's segment in progress closes (default ``l_seg``).
    :param return_state: Plan the state after the rows too.
    :param select: ``(B, T)`` bool, the steps whose outputs are wanted (``None``: all).
    :return: The plan.
    """
    cfg, s = config, segment_length
    B, dev = len(rows.lengths), rows.lengths.device
    if cfg.uses_summaries and s <= cfg.l_sum:
        raise ValueError(f"segment_length={s} must exceed l_sum={cfg.l_sum}.")
    in_progress = state_segment_length if state_segment_length is not None else cfg.l_seg
    closes_at = th.where(rows.seg_len > 0, in_progress, s) if cfg.uses_summaries else th.zeros_like(rows.seg_len)
    if cfg.uses_summaries and (rows.seg_len >= closes_at).any():
        raise ValueError(
            f"state_segment_length={in_progress} is not above the state's segment fill {rows.seg_len.max().item()}."
        )

    # Sorted by their number of pieces, the rows taking part in piece c are a prefix of them.
    n_pieces = _pieces_per_row(cfg, rows, closes_at, s, return_state)
    order = th.argsort(n_pieces, descending=True, stable=True)
    if bool((order == th.arange(B, device=dev)).all()):
        order = None
    else:
        rows, n_pieces, closes_at = rows.take(order), n_pieces[order], closes_at[order]
    inverse = None if order is None else th.argsort(order)
    active = (n_pieces[None, :] > th.arange(max(n_pieces.tolist(), default=0), device=dev)[:, None]).sum(1).tolist()

    episode = step_in_episode = end_episode_step = None
    if cfg.uses_inner_episodes:
        episode = rows.episode[:, None] + rows.inner_starts.long().cumsum(1)  # (B, T)
        if cfg.attention_sink:
            step_in_episode, end_episode_step = episode_steps(cfg, rows.inner_starts, rows.lengths, rows.episode_step)
    memory = PlannedMemory(cfg.l_sum if cfg.variant == "rmt" else cfg.memory_budget, rows.mem_written)
    if rows.memory is not None:
        memory.add(rows.memory)  # id STATE_BLOCK
    state_segment = None
    if cfg.uses_summaries and rows.memory is not None and int(rows.seg_len.max()) > 0:
        state_segment = th.arange(int(rows.seg_len.max()), device=dev) < rows.seg_len[:, None]

    pending, n, segment_piece = None, rows.n_segments, None
    if cfg.uses_summaries:
        pieces, pending, n, segment_piece = segment_pieces(cfg, rows, closes_at, s, active, memory, state_segment)
    else:
        pieces = full_context_pieces(cfg, rows, active, memory, episode)
    output_index, output_mask = _outputs(pieces, rows, inverse, select)
    end = None
    if return_state:
        end = PlanEnd(
            reencode=None if pending is None else _plan_reencode(cfg, memory, pending),
            memory=tuple(memory.blocks),
            mem_written=memory.total,
            n_segments=n,
            trial_step=rows.trial_step + rows.lengths,
            episode=None if episode is None else _end_episode(rows, episode),
            episode_step=end_episode_step,
            segment_piece=segment_piece,
            state_fill=rows.seg_len,
        )
    return Plan(
        order=order,
        inverse=inverse,
        pieces=tuple(pieces),
        output_index=output_index,
        output_mask=output_mask,
        episode_step=step_in_episode,
        state_segment=0 if state_segment is None else state_segment.shape[1],
        end=end,
    )


def _pieces_per_row(config: MemoConfig, rows: Rows, closes_at: th.Tensor, s: int, return_state: bool) -> th.Tensor:
    """``(B,)`` pieces each row takes: its stretches between segment closes."""
    lengths, j = rows.lengths, rows.seg_len
    if not config.uses_summaries:
        return (lengths + config.l_seg - 1) // config.l_seg
    first = th.minimum(lengths, closes_at - j)
    n_pieces = th.where(lengths > 0, 1 + (lengths - first + s - 1) // s, 0)
    if return_state and not config.direct_kv:
        # A row whose last piece closes a segment stays for one more piece: its summaries are
        # re-encoded there, as the state needs them.
        after_first = lengths - (closes_at - j)
        n_pieces = n_pieces + ((lengths > 0) & (after_first >= 0) & (th.remainder(after_first, s) == 0)).long()
    return n_pieces


def _outputs(
    pieces: list[Piece], rows: Rows, inverse: th.Tensor | None, select: th.Tensor | None
) -> tuple[th.Tensor, th.Tensor | None]:
    """Where each step's output sits among the pieces' outputs, in the callers' row order."""
    B, T, dev = len(rows.lengths), rows.n_steps, rows.lengths.device
    index, offset = th.zeros(B, T, dtype=th.long, device=dev), 0
    for piece in pieces:
        b, C = piece.rows, piece.width
        r, col = (th.arange(C, device=dev) < piece.lengths[:b, None]).nonzero(as_tuple=True)
        index[r, piece.source[r, col]] = offset + r * C + col
        offset += b * C
    mask = (th.arange(T, device=dev) < rows.lengths[:, None])[..., None]  # (B, T, 1)
    if inverse is not None:
        index, mask = index[inverse], mask[inverse]
    if select is None:
        return index, mask
    select = th.as_tensor(select, device=dev).bool()
    if select.shape != (B, T) or (select & ~mask[..., 0]).any():
        raise ValueError(f"select must be a ({B}, {T}) bool tensor within each row's length.")
    return index[select], None


def _plan_reencode(config: MemoConfig, memory: PlannedMemory, pending: PendingSummaries) -> Reencode:
    """Plan the re-encoding of the last summaries, which only a state needs, and add them to the memory."""
    b, dev = len(pending.valid), pending.valid.device
    attended = memory.ids() if config.variant == "memo" and memory.blocks else ()  # rmt re-encodes alone
    mask = reencode_mask(memory.visible(memory.keys(b), b) if attended else None, config.l_sum, b, dev)
    return Reencode(b, pending.n, attended, mask, memory.add_summaries(pending.valid, config.l_sum))


def _end_episode(rows: Rows, episode: th.Tensor) -> th.Tensor:
    """``(B,)`` inner episode each row ends in."""
    last = th.clamp(rows.lengths - 1, min=0)
    now = episode.gather(1, last[:, None])[:, 0] if episode.shape[1] > 0 else th.zeros_like(rows.lengths)
    return th.where(rows.lengths > 0, now, rows.episode)

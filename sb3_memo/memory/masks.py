"""
The attention masks of every path, as boolean ``True``-may-attend tensors for :func:`~sb3_memo.memory.layers.attend`.

Every mask is explicit and bottom-right aligned: a query sees the keys before it plus itself, padded
queries see at least themselves (so that no softmax row is empty), and which memory tokens are visible
comes from :func:`~sb3_memo.memory.positions.in_window`. The acting masks index the slot layout of
:class:`~sb3_memo.memory.state.MemoState`; the training masks index the keys of one forward piece.
"""

from __future__ import annotations

from typing import NamedTuple

import torch as th
from torch import nn

from sb3_memo.memory.positions import in_window


class Keys(NamedTuple):
    """What a mask reads of some tokens, row by row: which exist, their index, their inner episode."""

    valid: th.Tensor  # (b, m) bool
    index: th.Tensor  # (b, m) trial-global memory index (fct: trial step)
    episode: th.Tensor | None  # (b, m) inner-episode id (no-IEA only)


# ---------------------------------------------------------------------- acting (MemoState slots)
def held_slots(slot: th.Tensor, segment_len: th.Tensor | int, memory_len: th.Tensor, seg_capacity: int) -> th.Tensor:
    """
    Which of an acting state's slots hold a token: the first ``segment_len`` segment slots and ``memory_len`` ring slots.

    :param slot: ``(K,)`` slot indices.
    :param segment_len: ``(B, 1)`` or an int: segment slots held.
    :param memory_len: ``(B, 1)`` memory tokens held.
    :param seg_capacity: Slots before the memory ring.
    :return: ``(B, K)`` bool.
    """
    return (slot < segment_len) | ((slot >= seg_capacity) & (slot < seg_capacity + memory_len))


def same_episode_slots(slot_episode: th.Tensor, episode: th.Tensor, attend_len: int, seg_capacity: int) -> th.Tensor:
    """
    ``(B, attend_len)`` slots of the current inner episode (no-IEA); fct's leading slot, the sink, is never masked.

    :param slot_episode: ``(B, slots)`` inner-episode id per slot.
    :param episode: ``(B,)`` the current inner episode.
    :param attend_len: Leading slots attended.
    :param seg_capacity: Slots before the memory ring.
    :return: Bool.
    """
    same = slot_episode[:, :attend_len] == episode[:, None]
    return same | (th.arange(attend_len, device=episode.device) < seg_capacity)


def segment_close_masks(l_seg: int, l_sum: int, memory_len: th.Tensor, rmt: bool) -> tuple[th.Tensor, th.Tensor]:
    """
    The two masks of a segment close in an acting state (slots ``[segment | query scratch | ring]``).

    The summary queries see the whole segment, the held memory and the earlier queries. The summaries
    are then re-encoded in the query scratch slots: they see each other causally and the held memory
    (rmt: nothing else).

    :param l_seg: Segment length.
    :param l_sum: Summary tokens.
    :param memory_len: ``(b,)`` memory tokens held by the closing envs.
    :param rmt: The summaries are re-encoded alone.
    :return: ``(b, 1, l_sum, K)`` for the queries and ``(b, 1, l_sum, K_enc)`` for the re-encoding.
    """
    S, dev = l_seg + l_sum, memory_len.device
    slot = th.arange(S + int(memory_len.max()), device=dev)
    held = held_slots(slot, l_seg, memory_len[:, None], S)  # (b, K)
    qk = th.arange(l_sum, device=dev)
    scratch = (slot >= l_seg) & (slot < S) & (slot - l_seg <= qk[:, None])  # (l_sum, K), causal among queries
    query_mask = held[:, None, None, :] | scratch[None, None]
    if rmt:
        memory_held = th.zeros(len(memory_len), S, dtype=th.bool, device=dev)
    else:
        memory_held = held & (slot >= S)  # the memory, not the segment
    reencode_mask = memory_held[:, None, None, :] | scratch[None, None, :, : memory_held.shape[1]]
    return query_mask, reencode_mask


# ---------------------------------------------------------------------- training (keys of a forward piece)
def reencode_mask(memory_visible: th.Tensor | None, l_sum: int, rows: int, device: th.device) -> th.Tensor:
    """
    ``(b, 1, l_sum, K)``: summaries re-encoded on their own see each other causally, after the visible memory.

    :param memory_visible: ``(b, M)`` memory keys they see, or ``None`` (no memory keys).
    :param l_sum: Summary tokens.
    :param rows: ``b``.
    :param device: Device of the mask.
    :return: The mask.
    """
    causal = th.ones(l_sum, l_sum, dtype=th.bool, device=device).tril().expand(rows, l_sum, l_sum)
    if memory_visible is None:
        return causal[:, None]
    return th.cat([memory_visible[:, None, :].expand(rows, l_sum, -1), causal], dim=-1)[:, None]


def segment_piece_mask(
    memory_for_summaries: th.Tensor | None,
    memory_for_tokens: th.Tensor | None,
    state_segment: th.Tensor | None,
    new_summaries: th.Tensor | None,
    tokens_valid: th.Tensor,
    l_sum: int,
    n_queries: int,
) -> th.Tensor:
    """
    The mask of a memo/rmt piece: queries ``[new summaries ; obs ; summary queries]`` over the keys
    ``[memory | state's segment | new summaries | obs | summary queries]``.

    New summaries see the older memory and each other causally; observations see the memory with the
    new summaries and the observations before them; summary queries see every valid observation and
    the earlier queries; padded observations see themselves.

    :param memory_for_summaries: ``(b, M)`` memory the new summaries see (``None``: no memory keys).
    :param memory_for_tokens: ``(b, M)`` memory the observations and queries see.
    :param state_segment: ``(b, P)`` held slots of the state's in-progress segment this piece continues, or ``None``.
    :param new_summaries: ``(b, l_sum)`` which new summaries the observations see (``None``: none re-encoded here).
    :param tokens_valid: ``(b, C)`` the piece's valid observations.
    :param l_sum: Summary tokens.
    :param n_queries: Summary queries at the end of the piece: ``l_sum``, or 0 where no row closes its segment.
    :return: ``(b, 1, Q, K)``.
    """
    b, C = tokens_valid.shape
    dev = tokens_valid.device
    P = 0 if new_summaries is None else l_sum
    Q = P + C + n_queries
    ii, p, qk = th.arange(Q, device=dev), th.arange(C, device=dev), th.arange(l_sum, device=dev)
    is_summary = ii < P
    key_parts = []
    if memory_for_summaries is not None:
        key_parts.append(th.where(is_summary[None, :, None], memory_for_summaries[:, None, :], memory_for_tokens[:, None, :]))
    if state_segment is not None:
        key_parts.append(state_segment[:, None, :].expand(b, Q, -1) & ~is_summary[None, :, None])
    if new_summaries is not None:
        causal = (ii[:, None] >= qk[None, :]) & is_summary[:, None]
        key_parts.append(
            th.where(is_summary[None, :, None], causal[None] | (ii[:, None] == qk[None, :])[None], new_summaries[:, None, :])
        )
    obs_keys = (ii[:, None] >= P + p[None, :]) & tokens_valid[:, None, :] & ~is_summary[:, None]
    obs_keys = obs_keys | (ii[:, None] == P + p[None, :])
    query_keys = (ii[:, None] >= P + C + qk[None, :n_queries]).expand(b, Q, n_queries)
    return th.cat([*key_parts, obs_keys, query_keys], dim=-1)[:, None]


def full_context_piece_mask(memory: Keys | None, tokens: Keys, window: int | None, sink: bool) -> th.Tensor:
    """
    The mask of an fct piece: every earlier token is memory, windowed and episode-masked if configured.

    :param memory: The memory keys before the piece (``None``: none).
    :param tokens: The piece's tokens (``index``: trial steps; ``episode``: set where attention is masked by episode).
    :param window: Streaming budget (``None``: all).
    :param sink: Every query also sees a leading attention-sink key.
    :return: ``(b, 1, C, K)``.
    """
    b, C = tokens.valid.shape
    p = th.arange(C, device=tokens.valid.device)
    own = (p[:, None] >= p[None, :]) & tokens.valid[:, None, :]  # (b, C, C) causal among the piece's tokens
    if memory is None:
        key_index, key_episode, mask = tokens.index, tokens.episode, own.expand(b, C, C)
    else:
        key_index = th.cat([memory.index, tokens.index], dim=1)
        key_episode = None if tokens.episode is None else th.cat([memory.episode, tokens.episode], dim=1)
        mask = th.cat([memory.valid[:, None, :].expand(b, C, -1), own.expand(b, C, C)], dim=-1)
    if window is not None:  # a query at step t has seen t + 1 tokens
        mask = mask & in_window(key_index[:, None, :], tokens.index[:, :, None] + 1, window)
    if key_episode is not None:
        mask = mask & (key_episode[:, None, :] == tokens.episode[:, :, None])
    eye = (p[:, None] == p[None, :]).expand(b, C, C)
    mask = mask | th.cat([th.zeros_like(mask[..., : mask.shape[-1] - C]), eye], -1)
    if sink:  # the sink is the first key (see execute.run_piece)
        mask = nn.functional.pad(mask, (1, 0), value=True)
    return mask[:, None]

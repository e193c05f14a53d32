"""
The forward pieces of a planned :meth:`~sb3_memo.memory.MemoTransformer.forward_trials` call.

A call runs its rows piece by piece. A :class:`Piece` is every active row's next stretch of steps: up to
its next segment close (memo, rmt), or ``l_seg`` steps (fct). Rows are sorted by their number of pieces
(:func:`~sb3_memo.memory.plan.plan_forward`), so piece ``c`` runs on a prefix of the rows only, instead of
carrying finished rows along as padding.

The memory grows by blocks, tokens added at once: a continued state's memory ring, a segment's re-encoded
summaries (direct-KV: its queries), an fct piece's tokens. Pieces name blocks by id; the run
(:mod:`~sb3_memo.memory.execute`) holds their keys and values.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import torch as th

from sb3_memo.memory.config import MemoConfig
from sb3_memo.memory.masks import Keys, full_context_piece_mask, segment_piece_mask
from sb3_memo.memory.positions import (
    full_context_positions,
    in_window,
    observation_positions,
    query_positions,
    rope_tables,
    summary_positions,
)

if TYPE_CHECKING:
    from sb3_memo.memory.plan import Rows


class MemoryBlock(NamedTuple):
    """Memory tokens added at once during a call."""

    id: int
    keys: Keys


class NewBlock(NamedTuple):
    """A piece's tokens ``[start, stop)`` become memory block ``id``."""

    id: int
    start: int
    stop: int


@dataclass(frozen=True, eq=False)
class Piece:
    """One forward piece of a call: the tokens ``[new summaries ; observations ; summary queries]`` of its rows."""

    rows: int  # b, the leading rows that take part
    width: int  # C, observation tokens per row
    source: th.Tensor  # (b, C) step of each observation in its row
    lengths: th.Tensor  # (B,) valid observations per row
    memory: tuple[int, ...]  # memory blocks attended, in key order
    state_segment: bool  # the state's in-progress segment follows the memory blocks
    n_summaries: int  # P, last segment's summaries re-encoded first (0 or l_sum)
    n_queries: int  # summary queries after the observations (l_sum where a row closes its segment, else 0)
    cos: th.Tensor  # RoPE tables of the piece's positions
    sin: th.Tensor
    mask: th.Tensor  # (b, 1, Q, K)
    new_blocks: tuple[NewBlock, ...]  # what of the piece becomes memory
    writes_summaries: bool  # the queries' outputs are re-encoded by the next piece (or the state)


class PendingSummaries(NamedTuple):
    """Rows whose segment closed at the end of a piece: their summaries are re-encoded next."""

    valid: th.Tensor  # (b,)
    n: th.Tensor  # (b,) the closed segment


class _Segment(NamedTuple):
    """Each row's segment in progress, as one piece sees it."""

    n: th.Tensor  # (b,) segments closed before it
    filled: th.Tensor  # (b,) observations it holds before the piece
    length: th.Tensor  # (b,) observations at which it closes
    closing: th.Tensor  # (b,) bool, the piece closes it
    first_step: th.Tensor  # (b,) trial step of the piece's first observation


class _Stretch(NamedTuple):
    """The observations of one piece, row by row."""

    rows: int
    width: int
    source: th.Tensor  # (b, C)
    lengths: th.Tensor  # (B,)
    valid: th.Tensor  # (b, C)


class PlannedMemory:
    """The memory as planning grows it: blocks with ids, and the tokens written per row."""

    def __init__(self, window: int | None, total: th.Tensor) -> None:
        self.window, self.total = window, total  # total: (B,) memory tokens written so far this trial
        self.blocks: list[MemoryBlock] = []
        self.next_id = 0

    def add(self, keys: Keys) -> int:
        """Add a block of the leading ``len(keys.valid)`` rows (dropping blocks no row can see any more)."""
        block = MemoryBlock(self.next_id, keys)
        self.next_id += 1
        self.blocks.append(block)
        if self.window is not None:
            self.blocks = [b for b in self.blocks if self.visible(b.keys, len(b.keys.valid)).any()]
        return block.id

    def add_summaries(self, valid: th.Tensor, l_sum: int) -> int:
        """Add one segment's ``l_sum`` memory tokens for the rows in ``valid``."""
        index = self.total[: len(valid), None] + th.arange(l_sum, device=valid.device)
        self.add_total(l_sum * valid.long())
        return self.add(Keys(valid[:, None].expand(-1, l_sum), index, None))

    def add_total(self, added: th.Tensor) -> None:
        """Count ``added`` new tokens for the leading ``len(added)`` rows."""
        self.total = self.total + th.nn.functional.pad(added, (0, len(self.total) - len(added)))

    def ids(self) -> tuple[int, ...]:
        return tuple(b.id for b in self.blocks)

    def keys(self, rows: int) -> Keys:
        """The leading ``rows`` rows of every block, in key order."""
        blocks = [b.keys for b in self.blocks]
        episode = None if blocks[0].episode is None else th.cat([k.episode[:rows] for k in blocks], dim=1)
        return Keys(th.cat([k.valid[:rows] for k in blocks], dim=1), th.cat([k.index[:rows] for k in blocks], dim=1), episode)

    def visible(self, keys: Keys, rows: int, written: th.Tensor | None = None) -> th.Tensor:
        """Which of ``keys`` are held and in the window after ``written`` tokens (default: those so far)."""
        if self.window is None:
            return keys.valid
        written = self.total[:rows] if written is None else written
        return keys.valid & in_window(keys.index, written[:, None], self.window)


def _stretch(lengths: th.Tensor, start: th.Tensor, rows: int, n_steps: int) -> _Stretch | None:
    """The next piece's observations, ``lengths`` per row from ``start`` (``None`` if there are none)."""
    C = int(lengths.max()) if len(lengths) > 0 else 0
    if C == 0:
        return None
    p = th.arange(C, device=lengths.device)
    return _Stretch(rows, C, th.clamp(start[:rows, None] + p, max=n_steps - 1), lengths, p < lengths[:rows, None])


def segment_pieces(
    config: MemoConfig,
    rows: Rows,
    closes_at: th.Tensor,
    s: int,
    active: list[int],
    memory: PlannedMemory,
    state_segment: th.Tensor | None,
) -> tuple[list[Piece], PendingSummaries | None, th.Tensor, th.Tensor]:
    """The pieces of memo/rmt, and the summaries pending, segments closed and segment-ending piece after them."""
    n, j, start = rows.n_segments, rows.seg_len, th.zeros_like(rows.lengths)
    segment_piece = th.full_like(rows.lengths, -1)
    pending: PendingSummaries | None = None
    pieces = []
    for c, b in enumerate(active):
        clen = th.clamp(th.minimum(rows.lengths - start, closes_at - j), min=0)
        stretch = _stretch(clen, start, b, rows.n_steps)
        if stretch is None:
            break
        closing = (j + clen == closes_at) & (clen > 0)
        if pending is not None and len(pending.valid) != b:
            pending = PendingSummaries(pending.valid[:b], pending.n[:b])
        segment = _Segment(n[:b], j[:b], closes_at[:b], closing[:b], (rows.trial_step + start)[:b])
        piece, pending = _segment_piece(config, stretch, segment, memory, state_segment if c == 0 else None, pending)
        pieces.append(piece)
        segment_piece = th.where(clen > 0, th.where(closing, -2, c), segment_piece)
        n, j = n + closing.long(), th.where(closing, 0, j + clen)
        closes_at = th.where(closing, s, closes_at)
        start = start + clen
    return pieces, pending, n, segment_piece


def _segment_piece(
    config: MemoConfig,
    stretch: _Stretch,
    segment: _Segment,
    memory: PlannedMemory,
    state_segment: th.Tensor | None,
    pending: PendingSummaries | None,
) -> tuple[Piece, PendingSummaries | None]:
    """
    Plan one segment (or the rest of one) for memo/rmt: ``[new summaries ; obs ; queries]`` over the memory.

    The previous segment's summaries are re-encoded as the first tokens of this piece rather than in a
    pass of their own: they attend only to the older memory and to each other, so their KV is exactly that
    of a separate re-encoding, and the observations after them see them as memory.
    """
    cfg, l_sum = config, config.l_sum
    n, j, first_step = segment.n, segment.filled, segment.first_step
    b, C, dev = stretch.rows, stretch.width, stretch.source.device
    p = th.arange(C, device=dev)
    positions = [] if pending is None else [summary_positions(cfg, pending.n)]
    positions.append(observation_positions(cfg, n[:, None], j[:, None] + p, first_step[:, None] + p))
    # Queries only where a row closes its segment: no other token attends to them, so a piece without a close
    # would compute them for nothing, and its plan would depend on the segment length through their positions.
    n_queries = l_sum if bool(segment.closing.any()) else 0
    if n_queries:
        positions.append(query_positions(cfg, n, segment.length, first_step - j))
    cos, sin = rope_tables(cfg, th.cat(positions, dim=1))

    attended, total = memory.ids(), memory.total[:b]
    total_after = total if pending is None else total + l_sum * pending.valid.long()
    for_summaries = for_tokens = new_summaries = None
    if memory.blocks:
        keys = memory.keys(b)
        for_summaries = th.zeros_like(keys.valid) if cfg.variant == "rmt" else memory.visible(keys, b)
        for_tokens = memory.visible(keys, b, total_after)
    if pending is not None:
        new_index = total[:, None] + th.arange(l_sum, device=dev)
        new_summaries = memory.visible(Keys(pending.valid[:, None].expand(b, l_sum), new_index, None), b, total_after)
    state_rows = None if state_segment is None else state_segment[:b]
    mask = segment_piece_mask(for_summaries, for_tokens, state_rows, new_summaries, stretch.valid, l_sum, n_queries)

    P, new_blocks, next_pending = 0 if pending is None else l_sum, [], None
    if pending is not None:
        new_blocks.append(NewBlock(memory.add_summaries(pending.valid, l_sum), 0, P))
    if n_queries:
        if cfg.direct_kv:  # the queries' own KV is the memory
            new_blocks.append(NewBlock(memory.add_summaries(segment.closing, l_sum), P + C, P + C + l_sum))
        else:
            next_pending = PendingSummaries(segment.closing, n)
    piece = Piece(
        rows=b,
        width=C,
        source=stretch.source,
        lengths=stretch.lengths,
        memory=attended,
        state_segment=state_segment is not None,
        n_summaries=P,
        n_queries=n_queries,
        cos=cos,
        sin=sin,
        mask=mask,
        new_blocks=tuple(new_blocks),
        writes_summaries=next_pending is not None,
    )
    return piece, next_pending


def full_context_pieces(
    config: MemoConfig, rows: Rows, active: list[int], memory: PlannedMemory, episode: th.Tensor | None
) -> list[Piece]:
    """The pieces of fct: every earlier token is memory."""
    start, pieces = th.zeros_like(rows.lengths), []
    for b in active:
        clen = th.clamp(th.minimum(rows.lengths - start, th.full_like(start, config.l_seg)), min=0)
        stretch = _stretch(clen, start, b, rows.n_steps)
        if stretch is None:
            break
        steps = rows.trial_step[:b, None] + start[:b, None] + th.arange(stretch.width, device=start.device)
        tok_episode = None if episode is None else episode[:b].gather(1, stretch.source)
        tokens = Keys(stretch.valid, steps, None if config.inter_episode_attention else tok_episode)
        attended = memory.ids()
        memory_keys = memory.keys(b) if memory.blocks else None
        mask = full_context_piece_mask(memory_keys, tokens, config.memory_budget, config.attention_sink)
        cos, sin = rope_tables(config, full_context_positions(config, steps, tok_episode))
        new_block = NewBlock(memory.add(tokens), 0, stretch.width)
        memory.add_total(clen[:b])
        piece = Piece(
            rows=b,
            width=stretch.width,
            source=stretch.source,
            lengths=clen,
            memory=attended,
            state_segment=False,
            n_summaries=0,
            n_queries=0,
            cos=cos,
            sin=sin,
            mask=mask,
            new_blocks=(new_block,),
            writes_summaries=False,
        )
        pieces.append(piece)
        start = start + clen
    return pieces

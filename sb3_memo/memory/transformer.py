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

``direct_kv`` has no re-encoding, so its memory keeps the queries' positions; every token then sits at
its place in the interleaved stream of observations and queries (the paper's direct-KV appendix):
observation ``t`` (trial step) of segment ``n`` at ``t + n*l_sum``, query ``k`` at ``t_end + n*l_sum + k``
(``t_end``: the step after the segment's last). ``fct`` with ``fct_positions="paper"`` rotates by the
inner-episode index instead, adds a learned embedding of the within-episode step to the input, and
gives every layer a learned attention-sink key.

``step`` and ``forward_trials`` share one block stack; they differ only in their
:class:`~sb3_memo.memory.layers.KVSource`. Every mask is explicit and bottom-right aligned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch as th
from torch import nn

from sb3_memo.memory.config import MemoConfig
from sb3_memo.memory.layers import Block, ConcatKV, KVSource, RMSNorm, rope_angles
from sb3_memo.memory.state import CacheKV, MemoState


@dataclass
class _MemoryBlock:
    """Memory tokens added at once during a training forward: per-row metadata and, once run, per-layer KV."""

    valid: th.Tensor  # (b, m) bool
    index: th.Tensor  # (b, m) trial-global memory index (fct: trial step)
    episode: th.Tensor | None = None  # (b, m) inner-episode id (no-IEA only)
    k: list[th.Tensor] | None = None  # n_layers x (b, H, m, hd)
    v: list[th.Tensor] | None = None
    id: int = -1


@dataclass
class _PendingSummaries:
    """
    Which rows wrote summaries at the end of a chunk (re-encoded at the start of the next one).

    Plan metadata only: the summaries themselves are outputs of the run (see ``_execute``).
    """

    valid: th.Tensor  # (B,) rows whose segment closed
    n: th.Tensor  # (B,) index of the closed segment (positions n*l_sum + k)

    def head(self: _PendingSummaries | None, rows: int) -> _PendingSummaries | None:
        """The leading ``rows`` rows (those still active in the next chunk); ``None`` stays ``None``."""
        if self is None or rows == len(self.valid):
            return self
        return _PendingSummaries(self.valid[:rows], self.n[:rows])


@dataclass
class _TrainingMemory:
    """
    The memory carried from segment to segment during a training forward.

    Rows are sorted so that each chunk runs on a prefix of them; a block holds the rows that were
    active when it was written, so every method takes the number of leading rows it is asked about.
    """

    window: int | None  # memory tokens visible (streaming budget; rmt: l_sum)
    total: th.Tensor  # (B,) memory tokens written so far this trial
    blocks: list[_MemoryBlock] = field(default_factory=list)
    next_id: int = 0

    def append(self, block: _MemoryBlock) -> int:
        """Add a block (dropping blocks no row can see any more); return its id."""
        block.id, self.next_id = self.next_id, self.next_id + 1
        self.blocks.append(block)
        if self.window is not None:
            self.blocks = [
                b for b in self.blocks if (b.valid & (b.index >= self.total[: len(b.valid), None] - self.window)).any()
            ]
        return block.id

    def ids(self) -> list[int]:
        return [b.id for b in self.blocks]

    def with_kv(self, kv: dict[int, tuple[list[th.Tensor], list[th.Tensor]]]) -> _TrainingMemory:
        """A copy whose blocks carry the keys and values run for them."""
        blocks = [replace(b, k=kv[b.id][0], v=kv[b.id][1]) for b in self.blocks]
        return _TrainingMemory(self.window, self.total, blocks, self.next_id)

    def kv(self, layer: int, rows: int) -> tuple[th.Tensor | None, th.Tensor | None]:
        return _cat_keys([b.k[layer][:rows] for b in self.blocks]), _cat_keys([b.v[layer][:rows] for b in self.blocks])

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


@dataclass
class _Chunk:
    """One chunk of a planned :meth:`MemoTransformer.forward_trials` call: what does not depend on the weights."""

    b: int  # rows (the leading ones)
    C: int  # observation tokens per row
    src: th.Tensor  # (b, C, d) index of the tokens in the rows
    clen: th.Tensor  # (B,) valid tokens per row
    blocks: list[int]  # ids of the memory blocks attended, in key order
    P: int = 0  # pending summaries re-encoded first (0 or l_sum)
    prefix: bool = False  # the state's in-progress segment follows the memory blocks
    cos: th.Tensor | None = None  # RoPE of the chunk's positions
    sin: th.Tensor | None = None
    mask: th.Tensor | None = None  # (b, 1, Q, K)
    pending_id: int | None = None  # the block the re-encoded summaries become
    query_id: int | None = None  # direct_kv: the block the queries' KV becomes
    obs_id: int | None = None  # fct: the block the chunk's KV becomes
    summaries: bool = False  # the query outputs are the next chunk's pending summaries


@dataclass
class _Plan:
    """A planned :meth:`MemoTransformer.forward_trials` call over rows sorted by their number of chunks."""

    order: th.Tensor | None  # the sort (None: already sorted)
    inverse: th.Tensor | None
    lengths: th.Tensor  # (B,) sorted
    chunks: list[_Chunk] = field(default_factory=list)
    prefix_valid: th.Tensor | None = None  # (B, P) held slots of the state's in-progress segment
    gather_index: th.Tensor | None = None  # (B, T) each step's output among the chunks' outputs
    length_mask: th.Tensor | None = None  # (B, T, 1)
    select_index: th.Tensor | None = None  # (N,) the selected steps' outputs among the chunks' outputs
    # For the state after the rows (return_state):
    memory: _TrainingMemory | None = None
    pending: _PendingSummaries | None = None
    last_chunk: th.Tensor | None = None
    n: th.Tensor | None = None
    j: th.Tensor | None = None
    trial_step: th.Tensor | None = None
    episode: th.Tensor | None = None  # (B, T) inner-episode index of each step (configs reading inner starts)
    episode_step: th.Tensor | None = None  # (B, T) within-episode step (fct_positions="paper")
    end_episode_step: th.Tensor | None = None  # (B,) steps taken in the inner episode after the row


@dataclass
class _Graph:
    """The memory one autograd graph of a training forward carries (several under ``tbptt_segments``)."""

    kv: dict[int, tuple[list[th.Tensor], list[th.Tensor]]]  # memory block id -> per-layer keys and values
    summaries: th.Tensor | None = None  # the last closed segment's summaries, re-encoded in the next chunk

    def detached(self) -> _Graph:
        """A graph with the same memory values and no gradient path into them."""
        kv = {block: ([k.detach() for k in ks], [v.detach() for v in vs]) for block, (ks, vs) in self.kv.items()}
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
        self.episode_position: nn.Embedding | None = None
        self.attention_sink: nn.Parameter | None = None
        if config.attention_sink:
            self.episode_position = nn.Embedding(config.max_episode_steps, config.d_model)
            # One key per layer and head, unrotated; its value is zero (as in the official code), so attending
            # to it only takes weight away from the real tokens. Zero init as there: the sink starts at logit 0.
            self.attention_sink = nn.Parameter(th.zeros(config.n_layers, config.n_heads, config.head_dim))
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, std=0.02)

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
        return self._run_rotated(x, cos, sin, mask, kvs, scales)

    def _run_rotated(
        self,
        x: th.Tensor,
        cos: th.Tensor,
        sin: th.Tensor,
        mask: th.Tensor,
        kvs: list[KVSource],
        scales: list[float | None] | None = None,
    ) -> th.Tensor:
        """:meth:`_run` with the positions' RoPE tables given."""
        for i, block in enumerate(self.blocks):
            scale = 1.0 if scales is None else scales[i]
            if scale is not None:  # None: block dropped by depth dropout for this call
                x = block(x, cos, sin, mask, kvs[i], scale)
        return self.norm(x)

    def _base_position(self, n_segments: th.Tensor, segment_start: th.Tensor | None) -> th.Tensor:
        """
        Position of the first observation of the current segment.

        :param n_segments: ``(B,)`` segments closed before it.
        :param segment_start: ``(B,)`` its first trial step (read by ``direct_kv`` only, may be ``None`` otherwise).
        """
        if self.config.direct_kv:
            return segment_start + n_segments * self.config.l_sum
        if self.config.variant == "rmt":
            return self.config.l_sum * (n_segments > 0).long()
        return n_segments * self.config.l_sum

    def _episode_positions(self, inner_start: th.Tensor, state: MemoState) -> th.Tensor:
        """
        ``(B,)`` within-episode step of the tokens about to be stepped (``fct_positions="paper"``).

        Checked before anything is written, so that a too-small table fails with the fix, not an index error.
        """
        pos = th.where(inner_start, 0, state.episode_step)
        self._check_episode_positions(pos)
        return pos

    def _check_episode_positions(self, pos: th.Tensor) -> None:
        limit = self.config.max_episode_steps
        if pos.numel() > 0 and int(pos.max()) >= limit:
            raise ValueError(
                f"An inner episode reached step {int(pos.max())}, but max_episode_steps={limit} sizes the learned "
                "within-episode positions of fct_positions='paper': raise max_episode_steps to the longest inner "
                "episode, and pass the inner-episode starts (inner_episode_start / inner_episode_starts) if trials "
                "chain several episodes."
            )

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
        :param inner_episode_start: ``(B,)`` bool: the token starts an inner episode (read by no-IEA and
            ``fct_positions="paper"``; ``None``: it does not).
        :return: ``(B, d_model)`` final-normed outputs.
        """
        cfg = self.config
        if episode_start is not None:
            state.reset(episode_start)
        inner = None
        if cfg.uses_inner_episodes:
            inner = th.zeros(state.batch_size, dtype=th.bool, device=state.device)
            if inner_episode_start is not None:
                inner = inner_episode_start.to(state.device).bool().reshape(-1)
        if cfg.attention_sink:
            episode_pos = self._episode_positions(inner, state)
            x = x + self.episode_position(episode_pos)
            state.episode_step.copy_(episode_pos + 1)
        if inner is not None:
            state.episode += inner.long()
        S = state.seg_capacity
        if cfg.uses_summaries:
            slot = state.seg_len
            seg_start = state.trial_step - state.seg_len if cfg.direct_kv else None
            positions = self._base_position(state.n_segments, seg_start) + state.seg_len
            attend_len = S + int(state.mem_len.max())
            ar = th.arange(attend_len, device=state.device)
            valid = (ar < state.seg_len[:, None] + 1) | ((ar >= S) & (ar < S + state.mem_len[:, None]))
        else:
            if cfg.memory_budget is None:
                state.grow_memory(int(state.mem_written.max()) + 1)
            cap = state.mem_capacity
            slot = S + th.remainder(state.mem_written, cap)
            positions = state.episode if cfg.attention_sink else state.trial_step
            held = th.clamp(state.mem_written + 1, max=cap)
            attend_len = S + int(held.max())
            ar = th.arange(attend_len, device=state.device)
            valid = ar < S + held[:, None]  # fct's S leading slots: the sink, never masked
            if cfg.attention_sink:
                # The sink's slot is rewritten from the weights, which change with every update.
                state.k[:, :, :, 0] = self.attention_sink[:, None].to(state.k.dtype)
                state.v[:, :, :, 0] = 0
        if state.slot_episode is not None:
            state.slot_episode[th.arange(state.batch_size, device=state.device), slot] = state.episode
            same_episode = state.slot_episode[:, :attend_len] == state.episode[:, None]
            valid = valid & (same_episode | (th.arange(attend_len, device=state.device) < S))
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
        # At a close, trial_step and seg_len already count the segment's last observation.
        seg_start = state.trial_step[rows] - state.seg_len[rows] if cfg.direct_kv else None
        query_pos = (self._base_position(n, seg_start) + l_seg)[:, None] + qk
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
        plan_cache: dict | None = None,
        select: th.Tensor | None = None,
    ) -> tuple[th.Tensor, MemoState | None]:
        """
        The training and refresh path: rows of whole trials, segment by segment, with gradients
        through every summary (unless ``tbptt_segments`` truncates them).

        Each row starts at its trial's first step, or, with ``state``, continues that state's
        trial (its memory and in-progress segment are a constant prefix; the in-progress segment
        keeps the acting length ``l_seg``). The memory KV is carried from segment to segment
        rather than re-running the prefix.

        With ``tbptt_segments=k`` a loss in segment ``j`` of the call (the state's in-progress segment counts as
        the first) reaches segments ``j-k..j`` and nothing older, exactly: each segment's outputs come from a
        graph that recomputes its ``k`` preceding segments from the memory before them, detached. This costs up
        to ``k+1`` times the forward under autograd; without autograd (refresh) it is one plain run.

        A call is planned, then run. The plan (chunks, masks, positions, which memory each chunk
        sees) does not depend on the weights, so a caller that re-runs the same rows (PPO's epochs
        over one minibatch) can keep the plans in ``plan_cache`` and skip planning.

        :param x: ``(B, T, d_model)`` input tokens; row ``b`` holds ``lengths[b]`` valid steps.
        :param lengths: ``(B,)`` valid steps per row (default: all ``T``).
        :param state: Optional state the rows continue from (one env per row).
        :param inner_episode_starts: ``(B, T)`` bool, inner-episode starts (read by no-IEA and
            ``fct_positions="paper"``).
        :param segment_length: Override the segment length (default: :meth:`draw_segment_length`).
        :param return_state: Also build the :class:`MemoState` after the last valid step of each row.
        :param state_segment_length: Length at which the segment in progress in ``state`` closes
            (default ``l_seg``, as for a state built by acting; pass the training length when the state
            came from a ``forward_trials`` call at that length).
        :param plan_cache: A dict owned by the caller for rows that do not change between calls: the
            same lengths, state counters and inner-episode starts (only the values of ``x`` and of the
            state's keys and values may differ; ``select`` too).
        :param select: ``(B, T)`` bool, the steps whose outputs are wanted (within each row's length):
            they are returned as ``(N, d_model)``, row by row, instead of the whole ``(B, T, d_model)``.
        :return: ``(B, T, d_model)`` outputs (zero past each row's length), or the selected ``(N, d_model)``,
            and the state or ``None``.
        """
        s = segment_length if segment_length is not None else self.draw_segment_length()
        scales = self._depth_scales()
        key = (s, return_state, state_segment_length, x.shape[:2], select is None)
        plan = None if plan_cache is None else plan_cache.get(key)
        if plan is None:
            plan = self._plan(
                x.shape, x.device, lengths, state, inner_episode_starts, s, return_state, state_segment_length, select
            )
            if plan_cache is not None:
                plan_cache[key] = plan
        if plan.order is not None:
            x, state = x[plan.order], _take_rows(state, plan.order)
        y, new_state = self._execute(plan, x, state, scales, return_state, state_is_copy=plan.order is not None)
        if plan.order is not None:
            # Selected outputs come in the callers' row order already (see _plan).
            y = y if select is not None else y[plan.inverse]
            new_state = _take_rows(new_state, plan.inverse)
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

    # ------------------------------------------------------------------ training path: the plan
    def _plan(
        self,
        shape: th.Size,
        dev: th.device,
        lengths: th.Tensor | None,
        state: MemoState | None,
        inner_episode_starts: th.Tensor | None,
        s: int,
        return_state: bool,
        state_segment_length: int | None,
        select: th.Tensor | None = None,
    ) -> _Plan:
        """Validate the inputs of :meth:`forward_trials` and plan its chunks."""
        cfg = self.config
        B, T, _ = shape
        lengths = th.full((B,), T, dtype=th.long, device=dev) if lengths is None else th.as_tensor(lengths, device=dev).long()
        if lengths.shape != (B,) or (lengths < 0).any() or (lengths > T).any():
            raise ValueError(f"lengths must be a ({B},) tensor with values in [0, {T}], got {lengths.tolist()}.")
        if state is not None and state.batch_size != B:
            raise ValueError(f"state holds {state.batch_size} envs but x has {B} rows.")
        if cfg.uses_summaries and s <= cfg.l_sum:
            raise ValueError(f"segment_length={s} must exceed l_sum={cfg.l_sum}.")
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
            order = None
        else:
            lengths, chunks, j, seg_total = lengths[order], chunks[order], j[order], seg_total[order]
            state, inner_episode_starts = _take_rows(state, order), _take_rows(inner_episode_starts, order)
        plan = _Plan(order=order, inverse=None if order is None else th.argsort(order), lengths=lengths)
        active = (chunks[None, :] > th.arange(max(chunks.tolist(), default=0), device=dev)[:, None]).sum(1).tolist()
        n = state.n_segments.clone() if state is not None else zeros.clone()
        t0 = state.trial_step.clone() if state is not None else zeros.clone()
        episode = None
        if cfg.uses_inner_episodes:
            starts = th.zeros(B, T, dtype=th.bool, device=dev) if inner_episode_starts is None else inner_episode_starts.bool()
            episode = (state.episode[:, None] if state is not None else zeros[:, None]) + starts.long().cumsum(1)
            if cfg.attention_sink:
                plan.episode_step, plan.end_episode_step = self._plan_episode_steps(starts, lengths, state)

        memory, plan.prefix_valid = self._plan_memory_from_state(state, B, dev)
        start = zeros.clone()
        gather_index, offset = th.zeros(B, T, dtype=th.long, device=dev), 0
        last_chunk = th.full((B,), -1, dtype=th.long, device=dev)  # -1: the state's segment, -2: closed
        pending: _PendingSummaries | None = None  # metadata only: which rows, which segment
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
            chunk = _Chunk(b=b, C=C, src=src[..., None].expand(b, C, shape[-1]), clen=clen, blocks=memory.ids())
            if cfg.uses_summaries:
                closing = (j + clen == seg_total) & (clen > 0)
                pending = self._plan_summary_chunk(
                    chunk,
                    tok_valid,
                    n[:b],
                    j[:b],
                    (t0 + start - j)[:b],
                    seg_total[:b],
                    memory,
                    plan.prefix_valid if chunk_i == 0 else None,
                    _PendingSummaries.head(pending, b),
                    closing[:b],
                )
                last_chunk = th.where(clen > 0, th.where(closing, -2, chunk_i), last_chunk)
                n, j = n + closing.long(), th.where(closing, 0, j + clen)
                seg_total = th.where(closing, s, seg_total)
            else:
                steps = t0[:b, None] + start[:b, None] + p
                tok_episode = None if episode is None else episode[:b].gather(1, src)
                mask_episode = None if cfg.inter_episode_attention else tok_episode
                rope_positions = tok_episode if cfg.attention_sink else steps
                self._plan_full_context_chunk(chunk, tok_valid, steps, rope_positions, mask_episode, memory)
                chunk.obs_id = memory.append(_MemoryBlock(tok_valid, steps, mask_episode))
                memory.add_total(clen[:b])
            rows, cols = tok_valid.nonzero(as_tuple=True)
            gather_index[rows, start[rows] + cols] = offset + rows * C + cols
            offset += b * C
            start = start + clen
            plan.chunks.append(chunk)
        plan.gather_index = gather_index
        plan.length_mask = (th.arange(T, device=dev) < lengths[:, None])[..., None]
        if select is not None:
            select = th.as_tensor(select, device=dev).bool()
            inside = plan.length_mask[..., 0] if order is None else plan.length_mask[plan.inverse, :, 0]
            if select.shape != (B, T) or (select & ~inside).any():
                raise ValueError(f"select must be a ({B}, {T}) bool tensor within each row's length.")
            plan.select_index = (gather_index if order is None else gather_index[plan.inverse])[select]
        plan.memory, plan.pending, plan.last_chunk, plan.n, plan.j = memory, pending, last_chunk, n, j
        plan.trial_step, plan.episode = t0 + lengths, episode
        return plan

    def _plan_episode_steps(
        self, starts: th.Tensor, lengths: th.Tensor, state: MemoState | None
    ) -> tuple[th.Tensor, th.Tensor]:
        """``(B, T)`` within-episode step of every step of the rows, and ``(B,)`` the steps taken in the episode after them."""
        B, T = starts.shape
        t = th.arange(T, device=starts.device).expand(B, T)
        last_start = th.where(starts, t, -1).cummax(dim=1).values
        before = state.episode_step if state is not None else th.zeros(B, dtype=th.long, device=starts.device)
        pos = th.where(last_start >= 0, t - last_start, before[:, None] + t)
        self._check_episode_positions(pos[t < lengths[:, None]])
        last = th.clamp(lengths - 1, min=0)[:, None]
        end = th.where(lengths > 0, pos.gather(1, last)[:, 0] + 1, before)
        # Padding past a row's length is never read, but must index the table.
        return pos.clamp(max=self.config.max_episode_steps - 1), end

    def _plan_memory_from_state(self, state: MemoState | None, B: int, dev: th.device):
        """The memory metadata of an acting state (block 0), and which of its in-progress segment's slots are held."""
        cfg = self.config
        window = cfg.l_sum if cfg.variant == "rmt" else cfg.memory_budget
        if state is None:
            return _TrainingMemory(window, th.zeros(B, dtype=th.long, device=dev)), None
        index = state.memory_slots()
        episode = None if state.slot_episode is None else state.slot_episode[:, state.seg_capacity :]
        memory = _TrainingMemory(window, state.mem_written.clone())
        memory.append(_MemoryBlock(index >= 0, index, episode))
        prefix_valid = None
        if cfg.uses_summaries and int(state.seg_len.max()) > 0:
            prefix_valid = th.arange(int(state.seg_len.max()), device=dev) < state.seg_len[:, None]
        return memory, prefix_valid

    def _plan_summary_chunk(
        self,
        chunk: _Chunk,
        tok_valid: th.Tensor,
        n: th.Tensor,
        j: th.Tensor,
        seg_start: th.Tensor,
        seg_total: th.Tensor,
        memory: _TrainingMemory,
        prefix_valid: th.Tensor | None,
        pending: _PendingSummaries | None,
        closing: th.Tensor,
    ) -> _PendingSummaries | None:
        """
        Plan one segment (or the rest of one) for memo/rmt: ``[new summaries ; obs ; queries]`` over the memory.

        The previous segment's summaries are re-encoded as the first tokens of this forward rather than
        in a pass of their own: they attend only to the older memory and to each other, so their KV is
        exactly that of a separate re-encoding, and the observations after them see them as memory.
        """
        cfg, l_sum = self.config, self.config.l_sum
        B, C = tok_valid.shape
        dev = tok_valid.device
        p, qk = th.arange(C, device=dev), th.arange(l_sum, device=dev)
        base = self._base_position(n, seg_start)
        P = 0 if pending is None else l_sum
        positions = []
        if pending is not None:
            positions.append((pending.n * l_sum)[:, None] + qk if cfg.variant == "memo" else qk.expand(B, l_sum))
        positions += [base[:, None] + j[:, None] + p, (base + seg_total)[:, None] + qk]
        chunk.cos, chunk.sin = rope_angles(th.cat(positions, dim=1), cfg.head_dim, cfg.rope_base)
        chunk.P, chunk.prefix = P, prefix_valid is not None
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
        if prefix_valid is not None:
            key_parts.append(prefix_valid[:B, None, :].expand(B, Q, -1) & ~is_summary[None, :, None])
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
        chunk.mask = th.cat([*key_parts, obs_keys, query_keys], dim=-1)[:, None]  # (B, 1, Q, K)

        if pending is not None:
            chunk.pending_id = self._append_summaries(memory, pending.valid)
        if not closing.any():
            return None
        if cfg.direct_kv:
            chunk.query_id = self._append_summaries(memory, closing)
            return None
        chunk.summaries = True
        return _PendingSummaries(closing, n)

    def _append_summaries(self, memory: _TrainingMemory, valid: th.Tensor, new_k=None, new_v=None) -> int:
        """Add one summary block to the memory for the rows in ``valid`` (with its KV, once run); return its id."""
        l_sum = self.config.l_sum
        index = memory.total[: len(valid), None] + th.arange(l_sum, device=valid.device)
        memory.add_total(l_sum * valid.long())
        return memory.append(_MemoryBlock(valid[:, None].expand(-1, l_sum), index, k=new_k, v=new_v))

    def _plan_full_context_chunk(
        self,
        chunk: _Chunk,
        tok_valid: th.Tensor,
        steps: th.Tensor,
        positions: th.Tensor,
        tok_episode: th.Tensor | None,
        memory: _TrainingMemory,
    ) -> None:
        """
        Plan a chunk of fct: every earlier token is memory (windowed and episode-masked if configured).

        ``steps`` are the tokens' trial steps (for the window), ``positions`` their RoPE positions, ``tok_episode``
        their inner episode where attention is masked by episode (no-IEA).
        """
        cfg = self.config
        B, C = tok_valid.shape
        p = th.arange(C, device=tok_valid.device)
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
        if cfg.attention_sink:  # the sink is the first key (see _execute)
            mask = nn.functional.pad(mask, (1, 0), value=True)
        chunk.mask = mask[:, None]
        chunk.cos, chunk.sin = rope_angles(positions, cfg.head_dim, cfg.rope_base)

    # ------------------------------------------------------------------ training path: the run
    def _execute(
        self,
        plan: _Plan,
        x: th.Tensor,
        state: MemoState | None,
        scales: list[float | None] | None,
        return_state: bool,
        state_is_copy: bool = False,
    ) -> tuple[th.Tensor, MemoState | None]:
        """
        Run a plan on rows sorted as planned: the weight-dependent part of :meth:`forward_trials`.

        With ``tbptt_segments=k`` under autograd, chunk ``c`` (the ``c``-th segment of the call) is run once
        per graph that still needs it: graph ``g`` starts at chunk ``g`` from the memory so far, detached, and
        runs to chunk ``g+k``, whose outputs it gives (graph 0 gives chunks ``0..k``). So a loss in chunk ``c``
        reaches exactly the chunks ``c-k..c``. Every graph computes the same values, so which one feeds the
        returned state does not matter.
        """
        cfg, d = self.config, x.shape[-1]
        B, T = x.shape[:2]
        if plan.episode_step is not None:
            x = x + self.episode_position(plan.episode_step)
        kv, prefix_kv = self._state_kv(plan, state, copy=th.is_grad_enabled() and not state_is_copy)
        window = cfg.tbptt_segments if th.is_grad_enabled() else None  # without a graph, one run is the same
        n_chunks = len(plan.chunks)
        graphs: dict[int, _Graph] = {0: _Graph(kv)}  # first chunk with gradient -> its memory
        replay_rng = self.training and cfg.dropout > 0 and window is not None
        outs, chunk_kv = [], []
        for c, chunk in enumerate(plan.chunks):
            if window is not None and 0 < c and c + window < n_chunks:
                graphs[c] = graphs[max(graphs)].detached()
            output_graph = 0 if window is None else max(0, c - window)
            # Each graph must draw the same dropout masks, or their values would differ.
            rng = _RngState(x.device) if replay_rng and len(graphs) > 1 else None
            for g, graph in graphs.items():
                if rng is not None:
                    rng.restore()
                out, new_k, new_v = self._run_chunk(chunk, x, graph, prefix_kv, scales)
                if g != output_graph:
                    continue
                b, C, P = chunk.b, chunk.C, chunk.P
                outs.append(out[:, P : P + C].reshape(b * C, d))
                if return_state and cfg.uses_summaries:
                    chunk_kv.append(([k[:, :, P : P + C] for k in new_k], [v[:, :, P : P + C] for v in new_v], chunk.clen))
            latest = graphs[max(graphs)]
            if window is not None:
                graphs = {g: graph for g, graph in graphs.items() if g + window > c}
        if plan.select_index is not None:
            y = th.cat(outs)[plan.select_index] if outs else x.new_zeros(0, d)
        else:
            y = th.cat(outs)[plan.gather_index] * plan.length_mask if outs else x.new_zeros(B, T, d)
        if not return_state:
            return y, None
        if n_chunks == 0:
            latest = graphs[0]
        memory = plan.memory.with_kv(latest.kv)
        if plan.pending is not None:  # the last summaries are only re-encoded when a state is wanted
            reencoded = self._reencode(latest.summaries, plan.pending.n, memory, scales)
            self._append_summaries(memory, plan.pending.valid, *reencoded)
        seg_prefix = None if prefix_kv is None else (*prefix_kv, plan.prefix_valid)
        new_state = self._state_from_memory(memory, state, seg_prefix, chunk_kv, plan)
        return y, new_state

    def _run_chunk(
        self, chunk: _Chunk, x: th.Tensor, graph: _Graph, prefix_kv, scales: list[float | None] | None
    ) -> tuple[th.Tensor, list[th.Tensor], list[th.Tensor]]:
        """Run one chunk on ``graph``'s memory and add what it writes to it; return its outputs and its new KV."""
        cfg, l_sum, L = self.config, self.config.l_sum, self.config.n_layers
        b, C, P = chunk.b, chunk.C, chunk.P
        xc = _head(x, b).gather(1, chunk.src)
        if cfg.uses_summaries:
            parts = [_head(graph.summaries, b)] if P else []
            tokens = th.cat([*parts, xc, self.summary_queries.expand(b, l_sum, -1)], dim=1)
        else:
            tokens = xc
        kvs = []
        for i in range(L):
            ks = [_head(graph.kv[block][0][i], b) for block in chunk.blocks]
            vs = [_head(graph.kv[block][1][i], b) for block in chunk.blocks]
            if chunk.prefix:
                ks.append(_head(prefix_kv[0][i], b))
                vs.append(_head(prefix_kv[1][i], b))
            if self.attention_sink is not None:  # the first key of every fct chunk's mask
                sink = self.attention_sink[i][None, :, None].expand(b, -1, 1, -1).to(x.dtype)
                ks.insert(0, sink)
                vs.insert(0, th.zeros_like(sink))
            kvs.append(ConcatKV(_cat_keys(ks), _cat_keys(vs)))
        out = self._run_rotated(tokens, chunk.cos, chunk.sin, chunk.mask, kvs, scales)
        new_k, new_v = self._new_kv(kvs, b, tokens.shape[1], x.device, x.dtype)
        if not cfg.uses_summaries:
            graph.kv[chunk.obs_id] = (new_k, new_v)
            return out, new_k, new_v
        if chunk.pending_id is not None:
            graph.kv[chunk.pending_id] = ([k[:, :, :P] for k in new_k], [v[:, :, :P] for v in new_v])
        if chunk.query_id is not None:
            graph.kv[chunk.query_id] = ([k[:, :, P + C :] for k in new_k], [v[:, :, P + C :] for v in new_v])
        if chunk.summaries:
            graph.summaries = out[:, P + C :]
        return out, new_k, new_v

    def _state_kv(self, plan: _Plan, state: MemoState | None, copy: bool):
        """
        The keys and values of an acting state's memory (block 0) and of its in-progress segment.

        ``copy`` under autograd: the caller's state may be updated in place later, and the graph's inputs
        must stay intact (a state sorted for the call is already a copy).
        """
        if state is None:
            return {}, None
        L, S = self.config.n_layers, state.seg_capacity
        take = (lambda t: t.clone()) if copy else (lambda t: t)
        kv = {0: ([take(state.k[i][:, :, S:]) for i in range(L)], [take(state.v[i][:, :, S:]) for i in range(L)])}
        if plan.prefix_valid is None:
            return kv, None
        P = plan.prefix_valid.shape[1]
        return kv, ([take(state.k[i][:, :, :P]) for i in range(L)], [take(state.v[i][:, :, :P]) for i in range(L)])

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
        self, memory: _TrainingMemory, state: MemoState | None, seg_prefix, chunk_kv, plan: _Plan
    ) -> MemoState:
        """Pack the carried memory and each row's unfinished segment into an acting state."""
        cfg = self.config
        n, trial_step, episode, lengths = plan.n, plan.trial_step, plan.episode, plan.lengths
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
            if plan.end_episode_step is not None:
                new.episode_step.copy_(plan.end_episode_step)
            if episode is not None:
                last = th.clamp(lengths - 1, min=0)
                ep_now = episode.gather(1, last[:, None])[:, 0] if episode.shape[1] > 0 else th.zeros_like(n)
                new.episode.copy_(th.where(lengths > 0, ep_now, state.episode if state is not None else th.zeros_like(n)))
            if cfg.uses_summaries:
                self._pack_segments(new, seg_prefix, chunk_kv, plan.last_chunk)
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

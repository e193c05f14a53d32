"""
``MemoTransformer``: the Memo memory core, with its cached acting path and its training path.

A segment is processed as ``[memory ; observations of the segment ; summary queries]``. The
final-normed outputs at the query positions are the segment's summaries; they are re-encoded
through the stack as memory tokens, and the segment's raw observations are dropped. Every path
takes its positions and windows from :mod:`~sb3_memo.memory.positions` and its masks from
:mod:`~sb3_memo.memory.masks`.

``step`` and ``forward_trials`` share one block stack; they differ only in their
:class:`~sb3_memo.memory.layers.KVSource`. ``forward_trials`` is planned
(:mod:`~sb3_memo.memory.plan`), then run (:mod:`~sb3_memo.memory.execute`).
"""

from __future__ import annotations

import math

import torch as th
from torch import nn

from sb3_memo.memory.config import MemoConfig
from sb3_memo.memory.execute import run_plan
from sb3_memo.memory.layers import Block, KVSource, RMSNorm
from sb3_memo.memory.masks import held_slots, same_episode_slots, segment_close_masks
from sb3_memo.memory.plan import plan_forward, read_rows, segment_length_key
from sb3_memo.memory.positions import (
    current_episode_step,
    full_context_positions,
    observation_positions,
    query_positions,
    rope_tables,
    summary_positions,
)
from sb3_memo.memory.state import CacheKV, MemoState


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
        cos, sin = rope_tables(self.config, positions)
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

    def _reencode(
        self,
        summaries: th.Tensor,
        n_segments: th.Tensor,
        mask: th.Tensor,
        kvs: list[KVSource],
        scales: list[float | None] | None = None,
    ) -> th.Tensor:
        """
        Feed ``(b, l_sum, d)`` summaries back through the stack as memory tokens; their keys and values go to ``kvs``.

        :param summaries: The summaries of segment ``n_segments``.
        :param n_segments: ``(b,)`` index of the segment they summarise (their positions).
        :param mask: ``(b, 1, l_sum, K)`` attention mask over the keys ``kvs`` hold.
        :param kvs: Per layer, where the keys and values are read from and written to.
        :param scales: Depth-dropout factors, as for :meth:`_run`.
        :return: The final-normed outputs (unused: the KV is what memory keeps).
        """
        return self._run(summaries, summary_positions(self.config, n_segments), mask, kvs, scales)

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
            episode_pos = current_episode_step(cfg, inner, state.episode_step)
            x = x + self.episode_position(episode_pos)
            state.episode_step.copy_(episode_pos + 1)
        if inner is not None:
            state.episode += inner.long()
        S = state.seg_capacity
        if cfg.uses_summaries:
            slot = state.seg_len
            positions = observation_positions(cfg, state.n_segments, state.seg_len, state.trial_step)
            attend_len = S + int(state.mem_len.max())
            ar = th.arange(attend_len, device=state.device)
            valid = held_slots(ar, state.seg_len[:, None] + 1, state.mem_len[:, None], S)
        else:
            if cfg.memory_budget is None:
                state.grow_memory(int(state.mem_written.max()) + 1)
            cap = state.mem_capacity
            slot = S + th.remainder(state.mem_written, cap)
            positions = full_context_positions(cfg, state.trial_step, state.episode)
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
            valid = valid & same_episode_slots(state.slot_episode, state.episode, attend_len, S)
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
        n, qk = state.n_segments[rows], th.arange(l_sum, device=dev)

        # 1. Summary queries attend to the whole segment, the memory, and earlier queries.
        query_mask, reencode_mask = segment_close_masks(l_seg, l_sum, state.mem_len[rows], cfg.variant == "rmt")
        slots = (l_seg + qk).expand(b, l_sum)
        # At a close, trial_step and seg_len already count the segment's last observation.
        query_pos = query_positions(cfg, n, l_seg, state.trial_step[rows] - state.seg_len[rows])
        row_index = CacheKV.row_index_for(state, slots, rows)
        attend_len = query_mask.shape[-1]
        kvs: list[KVSource] = [CacheKV(state, i, slots, attend_len, sub_rows, row_index) for i in range(cfg.n_layers)]
        summaries = self._run(self.summary_queries.expand(b, l_sum, -1), query_pos, query_mask, kvs)

        # 2. Their memory KV: the queries' own KV (direct_kv ablation) or a re-encoding pass. The
        #    re-encoding writes into the query scratch slots (no longer needed) and attends to them
        #    causally plus the held memory, in place: no copy or concatenation of the memory KV.
        if not cfg.direct_kv:
            enc_len = reencode_mask.shape[-1]
            enc_kvs: list[KVSource] = [CacheKV(state, i, slots, enc_len, sub_rows, row_index) for i in range(cfg.n_layers)]
            self._reencode(summaries, n, reencode_mask, enc_kvs)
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

        A call is planned, then run. The plan (pieces, masks, positions, which memory each piece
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
        # Only randomised segment lengths vary from call to call; reading the rows for the key costs a host sync.
        key_s = s
        if self.config.randomises_segments:
            key_s = segment_length_key(self.config, x.shape[1], lengths, state, state_segment_length, s)
        key = (
            key_s,
            return_state,
            state_segment_length,
            x.shape[:2],
            select is None,
        )
        plan = None if plan_cache is None else plan_cache.get(key)
        if plan is None:
            rows = read_rows(self.config, x.shape[:2], x.device, lengths, state, inner_episode_starts)
            plan = plan_forward(self.config, rows, s, state_segment_length, return_state, select)
            if plan_cache is not None:
                plan_cache[key] = plan
        return run_plan(self, plan, x, state, scales)

"""The memory core's configuration: one validated dataclass for every variant and ablation."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

Variant = Literal["memo", "rmt", "fct"]
VARIANTS: tuple[str, ...] = ("memo", "rmt", "fct")
MLP_KINDS: tuple[str, ...] = ("gelu", "gated")
RESIDUALS: tuple[str, ...] = ("add", "gru")
FCT_POSITIONS: tuple[str, ...] = ("trial", "paper")


@dataclass
class MemoConfig:
    """
    Configuration of :class:`~sb3_memo.memory.MemoTransformer`.

    The defaults are a small CPU-friendly model; :meth:`paper` gives the paper's preset
    (4 layers, 8 heads, d=256, MLP 1024, ``l_seg=256``, ``l_sum=32``).

    :param variant: ``"memo"`` accumulates the summaries of every finished segment as memory,
        ``"rmt"`` keeps only the latest summary (re-encoded alone at positions ``0..l_sum-1``),
        ``"fct"`` is a full-context transformer without summaries.
    :param d_model: Width of the residual stream (the size of every token).
    :param n_layers: Number of transformer blocks.
    :param n_heads: Number of attention heads; ``d_model / n_heads`` must be even for RoPE.
    :param d_ff: Hidden width of the MLP.
    :param mlp: ``"gelu"`` (two linear layers) or ``"gated"`` (LLaMA-style ``down(gelu(gate(x)) * up(x))``).
    :param residual: ``"add"`` (the paper's pre-norm residual sums) or ``"gru"`` (GTrXL's GRU-type gates in place
        of both sums of every block, starting near the identity; ``12 d_model^2`` more parameters per block).
    :param l_seg: Segment length: a summary is written every ``l_seg`` steps (memo and rmt).
    :param l_sum: Number of summary tokens written at each segment close (memo and rmt).
    :param seg_jitter: Segment-length randomisation for training: each ``forward_trials`` call in
        training mode draws one length uniformly in ``[(1 - seg_jitter) l_seg, (1 + seg_jitter) l_seg]``
        (MemoPPO draws once per update). Acting, eval mode and refresh always use ``l_seg``. ``0`` (the
        default) turns it off: with it the trained policy's segmentation differs from the acting one's, so
        PPO's ratio starts away from 1, and a long-recall probe learned more slowly (the measurements are in
        the docs' measurement log). ``0.2`` is the paper's, in :meth:`paper`.
    :param dropout: Dropout on attention weights and on both residual branches (training only).
    :param depth_dropout: Probability of skipping a whole block (both residual branches) for a
        training forward call, one draw per block per call. Kept blocks are rescaled by
        ``1 / (1 - depth_dropout)`` so that train and eval residual magnitudes match.
    :param inter_episode_attention: ``False`` is the no-IEA baseline (``fct`` only): a token
        attends only to tokens of its own inner episode within the trial.
    :param tbptt_segments: If set to ``k``, truncated BPTT over a sliding window of ``k`` segments (the
        paper's AC-TBTT baseline, ``k=2``): a loss in segment ``j`` reaches the summaries of segments
        ``j-k..j-1`` and its own segment, and nothing older. The forward values are unchanged; the
        training forward costs up to ``k+1`` times as much (see :meth:`~sb3_memo.memory.MemoTransformer.forward_trials`).
        ``None`` keeps gradients through every summary.
    :param direct_kv: Ablation: use the summary queries' per-layer KV directly as memory instead
        of re-encoding the summaries through the stack (memo and rmt). Positions then follow the
        interleaved stream, as in the paper's appendix: observation ``t`` of segment ``n`` sits at
        ``t + n*l_sum`` and the queries right after their segment's last observation. Needs
        ``n_layers >= 2``: layer ``i``'s memory KV is computed from layer ``i``'s input, which for
        layer 0 is the learned query embedding, the same for every segment.
    :param stream_window: Streaming KV budget ``T`` for acting. Memo keeps the newest
        ``T - l_seg`` memory tokens plus the current segment; fct keeps the newest ``T`` tokens.
        Positions are not re-indexed. ``None`` keeps everything.
    :param fct_positions: Position scheme of ``variant="fct"``. ``"trial"`` (the default) is RoPE over the
        trial step, the rule Memo's own positions follow. ``"paper"`` is the paper's FCT (its hyperparameter
        table): one learned attention-sink key per layer (value zero) that every query attends to, a learned
        absolute embedding of the within-episode step added to the input tokens, and RoPE over the inner-episode
        index. It reads the inner-episode starts (``inner_episode_start(s)``) and needs ``max_episode_steps``.
    :param max_episode_steps: Size of the within-episode position table of ``fct_positions="paper"``: the
        longest inner episode (without inner-episode starts, the longest trial). Longer episodes raise an error.
    :param rope_base: RoPE frequency base.
    :param norm_eps: RMSNorm epsilon.
    """

    variant: Variant = "memo"
    d_model: int = 64
    n_layers: int = 2
    n_heads: int = 4
    d_ff: int = 256
    mlp: str = "gelu"
    residual: str = "add"
    l_seg: int = 64
    l_sum: int = 8
    seg_jitter: float = 0.0
    dropout: float = 0.0
    depth_dropout: float = 0.0
    inter_episode_attention: bool = True
    tbptt_segments: int | None = None
    direct_kv: bool = False
    stream_window: int | None = None
    fct_positions: str = "trial"
    max_episode_steps: int | None = None
    rope_base: float = 10000.0
    norm_eps: float = 1e-6

    def __post_init__(self) -> None:
        self.validate()

    @classmethod
    def paper(cls, **overrides: Any) -> MemoConfig:
        """
        The paper's preset: 4 layers, 8 heads, ``d_model=256``, gated MLP of 1024, ``l_seg=256``, ``l_sum=32``,
        segment randomisation of ±20 % and depth dropout of 0.1 (the paper's hyperparameter table). Its FCT
        baseline also needs ``variant="fct", fct_positions="paper", max_episode_steps=...`` (the default FCT
        positions are ``"trial"``; the guide's memory page says why).

        :param overrides: Fields to change, e.g. ``variant="fct"``.
        :return: The validated config.
        """
        preset = dict(
            d_model=256, n_layers=4, n_heads=8, d_ff=1024, mlp="gated", l_seg=256, l_sum=32, seg_jitter=0.2, depth_dropout=0.1
        )
        preset.update(overrides)
        return cls(**preset)

    @property
    def head_dim(self) -> int:
        return self.d_model // self.n_heads

    @property
    def uses_summaries(self) -> bool:
        return self.variant != "fct"

    @property
    def attention_sink(self) -> bool:
        """Whether every layer has a learned attention-sink key (``fct_positions="paper"``)."""
        return self.variant == "fct" and self.fct_positions == "paper"

    @property
    def uses_inner_episodes(self) -> bool:
        """Whether the core reads the inner-episode starts (no-IEA masks, or the paper FCT's positions)."""
        return not self.inter_episode_attention or self.attention_sink

    @property
    def randomises_segments(self) -> bool:
        """
        Whether training forwards draw segment lengths other than ``l_seg``.

        See :meth:`sb3_memo.memory.MemoTransformer.draw_segment_length`.
        """
        return self.seg_jitter > 0 and self.uses_summaries

    @property
    def memory_budget(self) -> int | None:
        """How many memory tokens acting keeps (``None``: all)."""
        if self.stream_window is None:
            return None
        return self.stream_window - self.l_seg if self.uses_summaries else self.stream_window

    def replace(self, **changes: Any) -> MemoConfig:
        """
        A validated copy with some fields changed.

        :param changes: Fields to change.
        :return: The new config.
        """
        return dataclasses.replace(self, **changes)

    def validate(self) -> None:
        """Raise a ``ValueError`` naming the fix for any inconsistent setting."""
        self._validate_types()
        self._validate_sizes()
        self._validate_segments()
        self._validate_options()

    def _validate_types(self) -> None:
        # bool is an int subclass and numpy ints are not: check what torch's shapes will accept.
        integers = ("d_model", "n_layers", "n_heads", "d_ff", "l_seg", "l_sum")
        optional_integers = ("tbptt_segments", "stream_window", "max_episode_steps")
        for name in integers + optional_integers:
            value = getattr(self, name)
            if value is None and name in optional_integers:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name} must be an integer, got {value!r} ({type(value).__name__}): write e.g. {name}=8.")
            setattr(self, name, int(value))
        for name in ("seg_jitter", "dropout", "depth_dropout", "rope_base", "norm_eps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"{name} must be a number, got {value!r} ({type(value).__name__}).")
            if not np.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value}.")
            setattr(self, name, float(value))
        for name in ("inter_episode_attention", "direct_kv"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}.")
        if self.rope_base <= 1.0:
            raise ValueError(f"rope_base must be > 1 (RoPE's frequency base, default 10000), got {self.rope_base}.")
        if self.norm_eps <= 0.0:
            raise ValueError(f"norm_eps must be > 0 (RMSNorm's epsilon, default 1e-6), got {self.norm_eps}.")

    def _validate_sizes(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"Unknown memory variant {self.variant!r}: use one of {VARIANTS}.")
        if self.mlp not in MLP_KINDS:
            raise ValueError(f"Unknown mlp {self.mlp!r}: use one of {MLP_KINDS}.")
        if self.residual not in RESIDUALS:
            raise ValueError(f"Unknown residual {self.residual!r}: use one of {RESIDUALS}.")
        for name in ("d_model", "n_layers", "n_heads", "d_ff"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}.")
        if self.d_model % self.n_heads != 0:
            raise ValueError(
                f"d_model={self.d_model} is not divisible by n_heads={self.n_heads}: choose n_heads dividing d_model."
            )
        if self.head_dim % 2 != 0:
            raise ValueError(
                f"RoPE needs an even head dimension, but d_model/n_heads = {self.head_dim}: "
                "change d_model or n_heads so that d_model / n_heads is even."
            )

    def _validate_segments(self) -> None:
        if self.l_seg <= 0:
            raise ValueError(f"l_seg must be > 0, got {self.l_seg}: set the segment length to a positive number of steps.")
        if self.uses_summaries:
            if self.l_sum <= 0:
                raise ValueError(
                    f"l_sum must be > 0 for variant {self.variant!r}, got {self.l_sum}; use variant='fct' for no summaries."
                )
            if self.l_sum >= self.l_seg:
                raise ValueError(
                    f"l_sum={self.l_sum} >= l_seg={self.l_seg}: summaries must compress a segment, so choose l_sum < l_seg."
                )

    def _validate_options(self) -> None:
        if not 0.0 <= self.seg_jitter < 1.0:
            raise ValueError(f"seg_jitter must be in [0, 1), got {self.seg_jitter}.")
        for name in ("dropout", "depth_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}.")
        if not self.inter_episode_attention and self.variant != "fct":
            raise ValueError(
                "inter_episode_attention=False (no-IEA) is defined for variant='fct' only: "
                "Memo summaries carry information across episodes by design. Set variant='fct' or keep it True."
            )
        if self.tbptt_segments is not None and self.tbptt_segments < 1:
            raise ValueError(f"tbptt_segments must be >= 1 or None, got {self.tbptt_segments}.")
        if self.direct_kv and not self.uses_summaries:
            raise ValueError("direct_kv is an ablation of the summary re-encoding: use it with variant 'memo' or 'rmt'.")
        if self.direct_kv and self.n_layers < 2:
            # A layer's KV comes from its input; the queries' input to layer 0 is the learned query embedding
            # alone, so one layer would give a memory that holds nothing of its segment.
            raise ValueError(
                "direct_kv=True with n_layers=1: the summary queries' layer-0 keys and values are computed before "
                "the queries attend to anything, so the memory would carry nothing from its segment. Use n_layers >= 2."
            )
        self._validate_fct_positions()
        if self.stream_window is not None:
            if self.variant == "rmt":
                raise ValueError("stream_window applies to 'memo' and 'fct'; rmt already holds a constant memory.")
            if self.stream_window <= 0:
                raise ValueError(f"stream_window must be > 0, got {self.stream_window}.")
            if self.uses_summaries and self.stream_window <= self.l_seg:
                raise ValueError(
                    f"stream_window={self.stream_window} <= l_seg={self.l_seg} leaves no room for memory: "
                    f"use stream_window > l_seg, e.g. l_seg + k * l_sum (the paper uses 1024 = 24 * 32 + 256)."
                )

    def _validate_fct_positions(self) -> None:
        if not isinstance(self.fct_positions, str) or self.fct_positions not in FCT_POSITIONS:
            raise ValueError(f"Unknown fct_positions {self.fct_positions!r}: use one of {FCT_POSITIONS}.")
        if self.fct_positions == "paper":
            if self.variant != "fct":
                raise ValueError(
                    f"fct_positions='paper' is the full-context baseline's position scheme, but variant={self.variant!r}: "
                    "set variant='fct' or keep fct_positions='trial'."
                )
            if self.max_episode_steps is None:
                raise ValueError(
                    "fct_positions='paper' learns an embedding per within-episode step and needs its size: "
                    "set max_episode_steps to the longest inner episode (e.g. the env's time limit)."
                )
            if self.max_episode_steps < 1:
                raise ValueError(f"max_episode_steps must be >= 1, got {self.max_episode_steps}.")
        elif self.max_episode_steps is not None:
            raise ValueError(
                f"max_episode_steps={self.max_episode_steps} is only used by fct_positions='paper': "
                "set variant='fct', fct_positions='paper', or leave max_episode_steps=None."
            )

"""
The position rule and the window rule, written once for every path: acting, training, re-encoding, refresh.

Positions (reference §2.3), for segment ``n`` of a trial::

    memory token m                     m                (rmt: k, re-encoded alone)
    observation j                      n*l_sum + j      (rmt: l_sum*[n>0] + j; fct: trial step)
    summary query k                    n*l_sum + s + k  (s: the segment's length)
    re-encoded new summary k           n*l_sum + k      (rmt: k)

``direct_kv`` has no re-encoding, so its memory keeps the queries' positions; every token then sits at its
place in the interleaved stream of observations and queries (the paper's direct-KV appendix): observation
``t`` (trial step) of segment ``n`` at ``t + n*l_sum``, query ``k`` at ``t_end + n*l_sum + k`` (``t_end``:
the step after the segment's last). ``fct`` with ``fct_positions="paper"`` rotates by the inner-episode
index instead, and adds a learned embedding of the within-episode step to the input.

A memory token is visible while it is among the newest ``window`` written (:func:`in_window`); the window
is the streaming budget, rmt's single summary, or an acting ring's capacity.
"""

from __future__ import annotations

import torch as th

from sb3_memo.memory.config import MemoConfig
from sb3_memo.memory.layers import rope_angles


def observation_positions(config: MemoConfig, n_segments: th.Tensor, index: th.Tensor, trial_step: th.Tensor) -> th.Tensor:
    """
    Position of an observation (memo, rmt); the arguments broadcast together.

    :param config: The memory config.
    :param n_segments: Segments closed before the observation's segment.
    :param index: The observation's index within its segment.
    :param trial_step: Its trial step (read by ``direct_kv`` only).
    :return: The positions.
    """
    if config.direct_kv:
        return trial_step + n_segments * config.l_sum
    if config.variant == "rmt":
        return config.l_sum * (n_segments > 0).long() + index
    return n_segments * config.l_sum + index


def query_positions(config: MemoConfig, n_segments: th.Tensor, length: int | th.Tensor, segment_start: th.Tensor) -> th.Tensor:
    """
    ``(B, l_sum)`` positions of the summary queries that close a segment: right after its last observation.

    :param config: The memory config.
    :param n_segments: ``(B,)`` segments closed before this one.
    :param length: The segment's length (an int or ``(B,)``).
    :param segment_start: ``(B,)`` trial step of the segment's first observation (read by ``direct_kv`` only).
    :return: The positions.
    """
    after_last = observation_positions(config, n_segments, length, segment_start + length)
    return after_last[:, None] + th.arange(config.l_sum, device=n_segments.device)


def summary_positions(config: MemoConfig, n_segments: th.Tensor) -> th.Tensor:
    """
    ``(B, l_sum)`` positions of the summaries of segment ``n_segments`` when they are re-encoded as memory.

    :param config: The memory config.
    :param n_segments: ``(B,)`` index of the segment they summarise.
    :return: The positions.
    """
    k = th.arange(config.l_sum, device=n_segments.device)
    if config.variant == "rmt":  # re-encoded alone
        return k.expand(len(n_segments), -1)
    return (n_segments * config.l_sum)[:, None] + k


def full_context_positions(config: MemoConfig, trial_step: th.Tensor, episode: th.Tensor | None) -> th.Tensor:
    """
    Positions of fct's tokens: the trial step, or the inner-episode index with ``fct_positions="paper"``.

    :param config: The memory config.
    :param trial_step: The tokens' trial steps.
    :param episode: Their inner-episode index (read with ``fct_positions="paper"`` only).
    :return: The positions.
    """
    return episode if config.attention_sink else trial_step


def rope_tables(config: MemoConfig, positions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """
    The RoPE tables of ``(B, T)`` positions: every path turns its positions into rotations here.

    :param config: The memory config.
    :param positions: Integer positions.
    :return: ``cos, sin`` of :func:`~sb3_memo.memory.layers.rope_angles`.
    """
    return rope_angles(positions, config.head_dim, config.rope_base)


def in_window(index: th.Tensor, written: th.Tensor, window: int | th.Tensor) -> th.Tensor:
    """
    Whether memory token ``index`` is among the newest ``window`` of the ``written`` tokens so far.

    Without a window every held token is visible: callers skip the test then (it is on every piece's path).

    :param index: Trial-global indices of memory tokens (fct: trial steps).
    :param written: How many were written, broadcastable against ``index``.
    :param window: Tokens kept.
    :return: Boolean, the broadcast shape.
    """
    return index >= written - window


def current_episode_step(config: MemoConfig, inner_start: th.Tensor, episode_step: th.Tensor) -> th.Tensor:
    """
    ``(B,)`` within-episode step of the tokens about to be stepped (``fct_positions="paper"``).

    :param config: The memory config.
    :param inner_start: ``(B,)`` bool, the token starts an inner episode.
    :param episode_step: ``(B,)`` steps taken so far in the inner episode.
    :return: The steps, checked against ``max_episode_steps``.
    """
    steps = th.where(inner_start, 0, episode_step)
    check_episode_steps(config, steps)
    return steps


def episode_steps(config: MemoConfig, starts: th.Tensor, lengths: th.Tensor, before: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """
    Within-episode steps of whole rows (``fct_positions="paper"``): the rule of :func:`current_episode_step`.

    :param config: The memory config.
    :param starts: ``(B, T)`` bool inner-episode starts.
    :param lengths: ``(B,)`` valid steps per row.
    :param before: ``(B,)`` steps taken in the inner episode in progress before the rows.
    :return: ``(B, T)`` step of every step of the rows, and ``(B,)`` the steps taken in the episode after them.
    """
    B, T = starts.shape
    t = th.arange(T, device=starts.device).expand(B, T)
    last_start = th.where(starts, t, -1).cummax(dim=1).values
    steps = th.where(last_start >= 0, t - last_start, before[:, None] + t)
    check_episode_steps(config, steps[t < lengths[:, None]])
    last = th.clamp(lengths - 1, min=0)[:, None]
    end = th.where(lengths > 0, steps.gather(1, last)[:, 0] + 1, before)
    # Padding past a row's length is never read, but must index the table.
    return steps.clamp(max=config.max_episode_steps - 1), end


def check_episode_steps(config: MemoConfig, steps: th.Tensor) -> None:
    """
    Raise a ``ValueError`` naming the fix if a within-episode step is past the learned table.

    Checked before anything is written, so that a too-small table fails with the fix, not an index error.

    :param config: The memory config.
    :param steps: Within-episode steps about to be embedded.
    """
    limit = config.max_episode_steps
    if steps.numel() > 0 and int(steps.max()) >= limit:
        raise ValueError(
            f"An inner episode reached step {int(steps.max())}, but max_episode_steps={limit} sizes the learned "
            "within-episode positions of fct_positions='paper': raise max_episode_steps to the longest inner "
            "episode, and pass the inner-episode starts (inner_episode_start / inner_episode_starts) if trials "
            "chain several episodes."
        )

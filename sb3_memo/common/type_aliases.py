"""Containers passed between MemoPPO's rollout buffer, its policy and the memory core."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import NamedTuple

import torch as th

from sb3_memo.memory import MemoState

#: Observations as tensors: one tensor, or a dict of them for Dict observation spaces.
TensorObs = th.Tensor | dict[str, th.Tensor]


class ActorCriticStates(NamedTuple):
    """
    Acting state of a :class:`~sb3_memo.common.policies.MemoActorCriticPolicy`: one
    :class:`~sb3_memo.memory.MemoState` per memory core, as RecurrentPPO's ``RNNStates(pi, vf)``.

    :param pi: State of the shared (or actor) memory core.
    :param vf: State of the critic's own core, or ``None`` when the trunk is shared.
    """

    pi: MemoState
    vf: MemoState | None

    def select(self, indices) -> ActorCriticStates:
        return ActorCriticStates(self.pi.select(indices), None if self.vf is None else self.vf.select(indices))

    def clone(self) -> ActorCriticStates:
        return ActorCriticStates(self.pi.clone(), None if self.vf is None else self.vf.clone())

    def assign(self, indices, other: ActorCriticStates) -> None:
        self.pi.assign(indices, other.pi)
        if self.vf is not None and other.vf is not None:
            self.vf.assign(indices, other.vf)


@dataclass
class MemoRows:
    """
    One training minibatch as rows of trial pieces: what the policy re-runs through the memory.

    Row ``r`` holds ``lengths[r]`` observations. Its loss steps are ``[loss_start[r], lengths[r])``;
    the steps before are its history prefix (from the trial's first step, or after ``init_state``).

    :param observations: ``(R, T, *obs_shape)`` row observations (a dict of them for Dict spaces), zero padded.
    :param lengths: ``(R,)`` valid steps per row.
    :param loss_start: ``(R,)`` first loss step of each row.
    :param init_state: States the rows continue from (the ``"state"`` prefix's acting states, or the ``"window"``
        prefix's window states), or ``None`` (rows start at their trial).
    :param prefix_grad_segments: ``None``: gradients through the whole prefix; ``0``: the prefix (after
        ``init_state``, if any) runs under ``no_grad``; ``k``: gradients through the last ``k`` segments before
        the loss steps (rows without ``init_state`` only: the ``"grad"`` prefix).
    :param plans: Per memory core, the plans of its ``forward_trials`` calls on these rows (they do not
        depend on the weights, so later epochs over the same minibatch reuse them).
    :param reuse_prefix: Run the part of each row that has no gradients (before its loss steps, after
        ``init_state``) once, in the first epoch over these rows, and continue from that state in later epochs
        (MemoPPO's ``reuse_prefix``).
    :param prefix_states: Per memory core, with ``reuse_prefix``: the first epoch's prefix as
        ``(grad_start, segment_length, state)``.
    """

    observations: TensorObs
    lengths: th.Tensor
    loss_start: th.Tensor
    init_state: ActorCriticStates | None = None
    prefix_grad_segments: int | None = None
    plans: dict[int, dict] = field(default_factory=dict, repr=False)
    reuse_prefix: bool = False
    prefix_states: dict[int, tuple] = field(default_factory=dict, repr=False)

    @property
    def n_loss_steps(self) -> int:
        return int((self.lengths - self.loss_start).sum())

    def loss_steps(self, width: int) -> th.Tensor:
        """``(R, width)`` bool: each row's loss steps, in the row order the training path returns outputs in."""
        t = th.arange(width, device=self.lengths.device)
        return (t >= self.loss_start[:, None]) & (t < self.lengths[:, None])


class MemoRolloutBufferSamples(NamedTuple):
    """
    A minibatch in the layout ``RecurrentPPO.train`` reads, so that its PPO loss is reused unchanged.

    Every flat field lists the loss steps row by row, in time order; ``lstm_states`` carries the
    rows themselves and ``mask`` is all ones (there is no padding among loss steps).
    """

    observations: TensorObs
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    lstm_states: MemoRows
    episode_starts: th.Tensor
    mask: th.Tensor


def __getattr__(name: str):
    # The pair was named MemoStates, one letter away from the core's MemoState; code that imports the old name
    # (e.g. for an isinstance check on predict()'s state) keeps working, with a warning.
    if name == "MemoStates":
        warnings.warn(
            "sb3_memo.common.type_aliases.MemoStates is now ActorCriticStates: import that name instead.",
            DeprecationWarning,
            stacklevel=2,
        )
        return ActorCriticStates
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""
The trial history and MemoPPO's rollout buffer.

The trial history is the truth: per env, the observations of the current trial from its first
step, kept across rollouts. Training rows, the refresh after an update and any rebuilt acting
state are all computed from it. The rollout buffer is SB3's (same storage and GAE); ``get``
yields rows of per-env trial pieces, with loss steps counted in transitions, and ``add`` also keeps
the acting state where a row may start from it (``prefix="state"``), as RecurrentPPO's buffer does.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Generator
from dataclasses import dataclass

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictRolloutBuffer, RolloutBuffer

from sb3_memo.common.type_aliases import ActorCriticStates, MemoRolloutBufferSamples, MemoRows, TensorObs

ObsArray = np.ndarray | dict[str, np.ndarray]

PREFIX_MODES = ("window", "grad", "no_grad", "state")
#: Where GAE stops bootstrapping: only at trial ends (returns span the trial), or also at inner-episode ends.
GAE_BOUNDARIES = ("trial", "inner_episode")


class TrialHistory:
    """
    Per env, the observations of the ongoing trial from its first step.

    :param n_envs: Number of envs.
    :param max_steps: Keep at most this many steps per env; older steps are dropped and counted in
        :attr:`truncated_steps` (``None``: unbounded). Training and refresh then both start the trial
        at the oldest kept step, so they stay consistent with each other.
    """

    def __init__(self, n_envs: int, max_steps: int | None = None) -> None:
        if max_steps is not None and max_steps <= 0:
            raise ValueError(f"max_history must be a positive number of steps or None, got {max_steps}.")
        self.n_envs, self.max_steps = n_envs, max_steps
        # Per env, the trial's observations as the pieces added since the last read (joined on read).
        self._pieces: list[list[np.ndarray]] = [[] for _ in range(n_envs)]
        self.lengths = np.zeros(n_envs, dtype=np.int64)
        #: Steps dropped so far by ``max_steps``, over all envs.
        self.truncated_steps = 0
        #: How many times steps were dropped (once per ``extend`` that went past ``max_steps``).
        self.truncation_events = 0

    def clear(self, env: int) -> None:
        self._pieces[env], self.lengths[env] = [], 0

    def extend(self, env: int, observations: np.ndarray) -> None:
        """
        Append ``(k, *obs_shape)`` observations of the ongoing trial.

        :param env: Env index.
        :param observations: The new steps.
        """
        if len(observations) == 0:
            return
        self._pieces[env].append(np.array(observations, copy=True))
        self.lengths[env] += len(observations)
        if self.max_steps is not None and self.lengths[env] > self.max_steps:
            drop = int(self.lengths[env] - self.max_steps)
            self._pieces[env] = [self.get(env)[drop:]]
            self.lengths[env] = self.max_steps
            self.truncated_steps += drop
            self.truncation_events += 1

    def get(self, env: int) -> np.ndarray:
        """The env's trial observations, ``(length, *obs_shape)`` (empty before its first step)."""
        pieces = self._pieces[env]
        if len(pieces) > 1:  # consolidate once; later reads are free
            self._pieces[env] = pieces = [np.concatenate(pieces)]
        return pieces[0] if pieces else np.zeros((0,))

    def advance(self, observations: np.ndarray, trial_starts: np.ndarray) -> None:
        """
        Add a rollout: ``(n_steps, n_envs, ...)`` observations and their ``(n_steps, n_envs)`` trial-start flags.

        :param observations: The rollout's observations.
        :param trial_starts: ``True`` where an observation is the first of a trial.
        """
        for env in range(self.n_envs):
            starts = np.flatnonzero(trial_starts[:, env])
            if len(starts) > 0:
                self.clear(env)
                self.extend(env, observations[starts[-1] :, env])
            else:
                self.extend(env, observations[:, env])


class DictTrialHistory:
    """
    :class:`TrialHistory` for Dict observations (one history per key).

    :param n_envs: Number of envs.
    :param keys: Observation keys.
    :param max_steps: See :class:`TrialHistory`.
    """

    def __init__(self, n_envs: int, keys: list[str], max_steps: int | None = None) -> None:
        self.histories = {key: TrialHistory(n_envs, max_steps) for key in keys}
        self.n_envs, self.max_steps = n_envs, max_steps

    @property
    def lengths(self) -> np.ndarray:
        return next(iter(self.histories.values())).lengths

    @property
    def truncated_steps(self) -> int:
        return next(iter(self.histories.values())).truncated_steps

    @property
    def truncation_events(self) -> int:
        return next(iter(self.histories.values())).truncation_events

    def clear(self, env: int) -> None:
        for h in self.histories.values():
            h.clear(env)

    def get(self, env: int) -> dict[str, np.ndarray]:
        return {key: h.get(env) for key, h in self.histories.items()}

    def advance(self, observations: dict[str, np.ndarray], trial_starts: np.ndarray) -> None:
        for key, h in self.histories.items():
            h.advance(observations[key], trial_starts)


def make_trial_history(observation_space: spaces.Space, n_envs: int, max_steps: int | None = None):
    """
    The history matching an observation space.

    :param observation_space: The env's observation space.
    :param n_envs: Number of envs.
    :param max_steps: See :class:`TrialHistory`.
    :return: A :class:`TrialHistory` or a :class:`DictTrialHistory`.
    """
    if isinstance(observation_space, spaces.Dict):
        return DictTrialHistory(n_envs, list(observation_space.spaces), max_steps)
    return TrialHistory(n_envs, max_steps)


@dataclass
class LossSpan:
    """One env's loss steps ``[start, end)`` in this rollout (one training row), and where its trial began."""

    env: int
    start: int
    end: int
    trial_start: int | None  # rollout step of the trial's first step, None if it began in an earlier rollout


class TrialRowsMixin:
    """
    The row logic shared by :class:`MemoRolloutBuffer` and :class:`DictMemoRolloutBuffer`; SB3's buffer after it
    in the bases gives the storage. See :class:`MemoRolloutBuffer` for the parameters.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        gae_lambda: float = 1,
        gamma: float = 0.99,
        n_envs: int = 1,
        history: TrialHistory | DictTrialHistory | None = None,
        row_len: int | None = None,
        prefix: str = "grad",
        prefix_grad_segments: int | None = None,
        gae_boundary: str = "trial",
        initial_state: Callable[[int], ActorCriticStates] | None = None,
        reuse_prefix: bool = False,
    ) -> None:
        if prefix not in PREFIX_MODES:
            raise ValueError(f"Unknown prefix mode {prefix!r}: use one of {PREFIX_MODES}.")
        if gae_boundary not in GAE_BOUNDARIES:
            raise ValueError(f"Unknown gae_boundary {gae_boundary!r}: use one of {GAE_BOUNDARIES}.")
        if prefix in ("state", "window") and initial_state is None:
            raise ValueError(f"prefix={prefix!r} rows start from states: pass initial_state (the policy's initial_state).")
        super().__init__(buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs)
        self.gae_boundary = gae_boundary
        self.history = history if history is not None else make_trial_history(observation_space, n_envs)
        self.row_len = row_len or self.buffer_size
        self.prefix = prefix
        # no_grad is a whole prefix without gradients
        self.prefix_grad_segments = 0 if prefix == "no_grad" else prefix_grad_segments
        self.initial_state = initial_state
        self.reuse_prefix = reuse_prefix

    def reset(self) -> None:
        super().reset()
        #: ``prefix="state"``: the acting state before each rollout step where a row may start, by step.
        self.row_start_states: dict[int, ActorCriticStates] = {}
        self._samples: dict[tuple[int, ...], MemoRolloutBufferSamples] = {}
        self.window_starts, self.window_states = np.zeros(self.n_envs, dtype=np.int64), None
        #: ``(n_steps, n_envs)``: 1 where the step ended an inner episode (also where the trial ended with it).
        self.inner_episode_ends = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        #: The loss steps ``[start, end)`` of the update the next :meth:`get` serves.
        self.loss_range = (0, self.buffer_size)
        self._gae_bootstrap: tuple[np.ndarray, np.ndarray] | None = None
        self._n_gae_steps = self.buffer_size

    def set_windows(self, starts: np.ndarray, states: ActorCriticStates | None) -> None:
        """
        Where ``prefix="window"`` rows of trials begun in earlier rollouts start, and the states there.

        :param starts: ``(n_envs,)`` step of the trial history (0: the trial's first step, no state needed).
        :param states: The acting state after ``starts[e]`` history steps of env ``e`` (rows of envs with
            ``starts[e] == 0`` are unused), or ``None`` when every start is 0.
        """
        if np.any(starts > 0) and states is None:
            raise ValueError("set_windows needs the states at the window starts.")
        self.window_starts, self.window_states = np.asarray(starts, dtype=np.int64), states
        self._samples = {}

    def mark_inner_episode_ends(self, ends: np.ndarray) -> None:
        """
        Mark which envs' next step (the one ``add`` stores next) ends an inner episode of their trial.

        :param ends: ``(n_envs,)`` booleans.
        """
        self.inner_episode_ends[self.pos] = np.asarray(ends, dtype=np.float32)

    # ------------------------------------------------------------------ storage
    def needs_memo_states(self) -> bool:
        """
        Whether the next :meth:`add` keeps its ``memo_states``: with ``prefix="state"``, a row may start at that step.

        The acting state is advanced in place, so the caller copies it before the step only where this is true.
        """
        # Rows start at trial starts (from an empty state), at multiples of row_len, and at a loss range's first
        # step; a partial update's loss range begins where the previous one ended.
        step = self.pos
        return self.prefix == "state" and (step % self.row_len == 0 or step == self.loss_range[1])

    def add(self, *args, memo_states: ActorCriticStates | None = None, **kwargs) -> None:
        """
        Store one step (SB3's ``add``), as RecurrentPPO's buffer does with ``lstm_states``.

        :param args: SB3's ``add`` arguments: observation, action, reward, episode start, value, log-probability.
        :param memo_states: The acting state before this step, kept as given (not copied) where
            :meth:`needs_memo_states`; it may be ``None`` elsewhere.
        :param kwargs: SB3's ``add`` keyword arguments.
        """
        if self.needs_memo_states():
            if memo_states is None:
                raise ValueError(f"prefix='state' rows may start at step {self.pos}: add() needs its memo_states.")
            self.row_start_states[self.pos] = memo_states
        super().add(*args, **kwargs)

    def set_loss_range(self, start: int, end: int) -> None:
        """
        Serve the loss steps ``[start, end)`` of every env in the next :meth:`get` and :meth:`all_rows`
        (a partial update); the steps before stay in the rows as their prefix.

        :param start: First loss step.
        :param end: One past the last loss step; the buffer must hold it.
        """
        if not 0 <= start < end <= self.buffer_size or (end > self.pos and not self.full):
            raise ValueError(f"Loss range [{start}, {end}) is not inside the {self.pos} steps collected.")
        self.loss_range = (start, end)
        self._samples = {}

    # ------------------------------------------------------------------ returns
    def compute_returns_and_advantage(self, last_values: th.Tensor, dones: np.ndarray, n_steps: int | None = None) -> None:
        """
        SB3's GAE over the first ``n_steps`` steps, stopping at trial ends and, with ``gae_boundary="inner_episode"``,
        at inner-episode ends too.

        :param last_values: ``(n_envs,)`` values of the observation after step ``n_steps - 1``.
        :param dones: ``(n_envs,)``: that observation starts a new trial (no bootstrap).
        :param n_steps: Steps to cover (default: the whole buffer); later steps are zeroed.
        """
        self._gae_bootstrap = (last_values.clone().cpu().numpy().flatten(), np.asarray(dones, dtype=np.float32))
        self._n_gae_steps = self.buffer_size if n_steps is None else n_steps
        self.recompute_returns_and_advantage()

    def recompute_returns_and_advantage(self) -> None:
        """GAE again from the current ``values`` (after :meth:`set_old_policy`), with the last bootstrap given."""
        assert self._gae_bootstrap is not None, "compute_returns_and_advantage must run first."
        last_values, dones = self._gae_bootstrap
        n = self._n_gae_steps
        # An inner-episode end is terminal for that episode's returns: no value of the next episode flows back.
        inner_ends = self.inner_episode_ends if self.gae_boundary == "inner_episode" else np.zeros_like(self.rewards)
        self.advantages[n:] = 0.0
        last_gae_lam = 0.0
        for step in reversed(range(n)):
            if step == n - 1:
                next_non_terminal, next_values = 1.0 - dones, last_values
            else:
                next_non_terminal, next_values = 1.0 - self.episode_starts[step + 1], self.values[step + 1]
            next_non_terminal = next_non_terminal * (1.0 - inner_ends[step])
            delta = self.rewards[step] + self.gamma * next_values * next_non_terminal - self.values[step]
            last_gae_lam = delta + self.gamma * self.gae_lambda * next_non_terminal * last_gae_lam
            self.advantages[step] = last_gae_lam
        self.returns = self.advantages + self.values
        self._samples = {}

    # ------------------------------------------------------------------ layout
    def loss_spans(self) -> list[LossSpan]:
        """
        Every env's loss steps (``loss_range``, set by :meth:`set_loss_range`; by default the whole rollout),
        cut at trial starts and at multiples of ``row_len``: one span per training row.
        """
        out = []
        first, end = self.loss_range
        grid = set(range(0, end, self.row_len))
        for env in range(self.n_envs):
            starts = set(np.flatnonzero(self.episode_starts[:end, env] > 0.5).tolist())
            cuts = sorted(grid | starts | {first, end})
            trial_start = 0 if 0 in starts else None
            for a, b in itertools.pairwise(cuts):
                if a in starts:
                    trial_start = a
                if a >= first:
                    out.append(LossSpan(env, a, b, trial_start))
        return out

    def _pack(self, spans: list[LossSpan], batch_size: int) -> list[tuple[int, ...]]:
        """Balance spans over ``ceil(total / batch_size)`` minibatches (longest first, random ties); span indices."""
        total = sum(s.end - s.start for s in spans)
        n_batches = max(1, -(-total // batch_size))
        order = np.random.permutation(len(spans))
        order = sorted(order, key=lambda i: -(spans[i].end - spans[i].start))
        bins: list[list[int]] = [[] for _ in range(n_batches)]
        loads = np.zeros(n_batches, dtype=np.int64)
        for i in order:
            k = int(np.argmin(loads))
            bins[k].append(int(i))
            loads[k] += spans[i].end - spans[i].start
        # A one-transition minibatch has no advantage std (PPO's normalisation gives NaN): merge it into another.
        for k in np.flatnonzero(loads == 1):
            others = [j for j in range(n_batches) if j != k and loads[j] > 0]
            if others:
                j = min(others, key=lambda j: loads[j])
                bins[j] += bins[k]
                loads[j] += 1
                bins[k], loads[k] = [], 0
        return [tuple(sorted(bins[k])) for k in np.random.permutation(n_batches) if bins[k]]

    def _row_observations(self, span: LossSpan) -> tuple[ObsArray, int]:
        """The observations of a span's row and the index of its first loss step."""
        obs = self.observations
        e = span.env
        if self.prefix == "state":
            return _take(obs, slice(span.start, span.end), e), 0
        begin = span.trial_start if span.trial_start is not None else 0
        part = _take(obs, slice(begin, span.end), e)
        if span.trial_start is None and self.history.lengths[e] > 0:
            skip = int(self.window_starts[e]) if self.prefix == "window" else 0
            history = _take(self.history.get(e), slice(skip, None))
            part = _concat(history, part)
            return part, int(self.history.lengths[e]) - skip + span.start - begin
        return part, span.start - begin

    # ------------------------------------------------------------------ sampling
    def get(self, batch_size: int | None = None) -> Generator[MemoRolloutBufferSamples, None, None]:
        """
        The rollout's minibatches, each of about ``batch_size`` loss transitions packed as rows of trial pieces.

        A minibatch of the same rows as one of the previous call (always, when one minibatch holds the whole
        rollout) is reused, not rebuilt: rows do not depend on the weights.

        :param batch_size: Loss transitions per minibatch (default: the whole rollout).
        """
        spans = self._checked_loss_spans()
        batch_size = batch_size or sum(s.end - s.start for s in spans)
        # Rows do not depend on the weights: a minibatch that recurs in the next epoch (always, when one
        # minibatch holds the whole rollout) is reused instead of rebuilt. Only the last epoch's are kept.
        previous, self._samples = self._samples, {}
        for group in self._pack(spans, batch_size):
            samples = previous.get(group)
            if samples is None:
                samples = self._get_samples([spans[i] for i in group])
            self._samples[group] = samples
            yield samples

    def _checked_loss_spans(self) -> list[LossSpan]:
        assert self.full or self.pos >= self.loss_range[1], "The rollout buffer must hold the loss steps before sampling."
        return self.loss_spans()

    def all_rows(
        self, batch_size: int | None = None
    ) -> Generator[tuple[MemoRolloutBufferSamples, np.ndarray, np.ndarray], None, None]:
        """
        Every loss step once, as minibatches (not cached), with each step's ``(t_idx, e_idx)`` in the buffer.

        :param batch_size: Loss transitions per minibatch (default: the whole rollout).
        """
        spans = self._checked_loss_spans()
        batch_size = batch_size or sum(s.end - s.start for s in spans)
        for group in self._pack(spans, batch_size):
            members = [spans[i] for i in group]
            yield self._get_samples(members), *_loss_indices(members)

    def set_old_policy(self, t_idx: np.ndarray, e_idx: np.ndarray, log_probs: np.ndarray, values: np.ndarray) -> None:
        """
        Overwrite the "old" log-probabilities and values that PPO's ratio and value clipping read.

        Returns and advantages are left as computed from the acting values. Call before the first :meth:`get`.

        :param t_idx: Rollout steps.
        :param e_idx: Their envs.
        :param log_probs: The new old log-probabilities.
        :param values: The new old values.
        """
        self.log_probs[t_idx, e_idx] = log_probs
        self.values[t_idx, e_idx] = values
        self._samples = {}

    def _get_samples(self, group: list[LossSpan]) -> MemoRolloutBufferSamples:
        rows, loss_start = zip(*(self._row_observations(s) for s in group), strict=True)
        lengths = np.array([_length(r) for r in rows])
        t_idx, e_idx = _loss_indices(group)
        init_state = None
        if self.prefix == "state":
            init_state = self.initial_state(len(group))
            by_start: dict[int, list[int]] = {}
            for r, s in enumerate(group):
                if s.trial_start != s.start:  # continues the acting state stored at the row's start
                    by_start.setdefault(s.start, []).append(r)
            for start, rows_ in by_start.items():
                init_state.assign(rows_, self.row_start_states[start].select([group[r].env for r in rows_]))
        elif self.prefix == "window":
            windowed = [r for r, s in enumerate(group) if s.trial_start is None and self.window_starts[s.env] > 0]
            if windowed:
                init_state = self.initial_state(len(group))
                init_state.assign(windowed, self.window_states.select([group[r].env for r in windowed]))
        memo_rows = MemoRows(
            observations=self._to_torch_obs(pad_rows(rows, int(lengths.max()))),
            lengths=self.to_torch(lengths).long(),
            loss_start=self.to_torch(np.array(loss_start)).long(),
            init_state=init_state,
            prefix_grad_segments=self.prefix_grad_segments,
            reuse_prefix=self.reuse_prefix,
        )
        n = len(t_idx)
        return MemoRolloutBufferSamples(
            observations=memo_rows.observations,
            actions=self.to_torch(self.actions[t_idx, e_idx].astype(np.float32)),
            old_values=self.to_torch(self.values[t_idx, e_idx]),
            old_log_prob=self.to_torch(self.log_probs[t_idx, e_idx]),
            advantages=self.to_torch(self.advantages[t_idx, e_idx]),
            returns=self.to_torch(self.returns[t_idx, e_idx]),
            lstm_states=memo_rows,
            episode_starts=th.zeros(n, device=self.device),
            mask=th.ones(n, device=self.device),
        )

    def _to_torch_obs(self, obs: ObsArray) -> TensorObs:
        if isinstance(obs, dict):
            return {key: self.to_torch(value) for key, value in obs.items()}
        return self.to_torch(obs)


class MemoRolloutBuffer(TrialRowsMixin, RolloutBuffer):
    """
    SB3's rollout buffer (storage and GAE) whose minibatches are rows of per-env trial pieces.

    Each env's loss steps are cut at trial starts and into spans of at most ``row_len`` steps (see
    :meth:`~TrialRowsMixin.loss_spans`). A span's row is its trial prefix (from the trial history and this rollout)
    followed by its loss steps. With ``prefix="window"`` the prefix from earlier rollouts starts at the
    env's window start (a segment boundary, see :meth:`~TrialRowsMixin.set_windows`) and the row continues the stored
    state there; with ``prefix="state"`` a row is just its loss steps after the acting state that
    :meth:`~TrialRowsMixin.add` kept at the row's start. Rows are packed into minibatches of about ``batch_size`` loss
    transitions.

    :param buffer_size: Steps per env per rollout (``n_steps``).
    :param observation_space: Observation space.
    :param action_space: Action space.
    :param device: Device of the sampled tensors.
    :param gae_lambda: GAE lambda.
    :param gamma: Discount factor.
    :param n_envs: Number of envs.
    :param history: The trial history (prefixes of trials that began in earlier rollouts).
    :param row_len: Longest run of loss steps in one row (default: ``buffer_size``).
    :param prefix: ``"grad"``/``"no_grad"``: rows start at their trial's first step; ``"window"``: rows
        start at their trial's first step or at the env's window start; ``"state"``: rows start from the
        stored acting state (see ``MemoPPO``).
    :param prefix_grad_segments: With ``"grad"``, keep gradients only through the last ``k`` prefix segments.
    :param gae_boundary: ``"trial"``: GAE bootstraps across inner episodes and stops only at trial ends (SB3's
        episode ends); ``"inner_episode"``: it also stops at the inner-episode ends marked with
        :meth:`~TrialRowsMixin.mark_inner_episode_ends` (see ``MemoPPO``).
    :param initial_state: ``n -> ActorCriticStates``, the empty state of ``n`` rows (the policy's
        ``initial_state``), which ``"state"`` and ``"window"`` rows fill with the states they continue.
    :param reuse_prefix: Minibatches run the part of their rows without gradients once, in the first epoch that
        samples them, and reuse it in later epochs (see ``MemoPPO``).
    """


class DictMemoRolloutBuffer(TrialRowsMixin, DictRolloutBuffer):
    """
    :class:`MemoRolloutBuffer` for Dict observations (SB3's ``DictRolloutBuffer`` storage).

    :param buffer_size: Steps per env per rollout (``n_steps``).
    :param observation_space: Observation space.
    :param action_space: Action space.
    :param device: Device of the sampled tensors.
    :param gae_lambda: GAE lambda.
    :param gamma: Discount factor.
    :param n_envs: Number of envs.
    :param history: The trial history (a :class:`DictTrialHistory`).
    :param row_len: See :class:`MemoRolloutBuffer`.
    :param prefix: See :class:`MemoRolloutBuffer`.
    :param prefix_grad_segments: See :class:`MemoRolloutBuffer`.
    :param gae_boundary: See :class:`MemoRolloutBuffer`.
    :param initial_state: See :class:`MemoRolloutBuffer`.
    :param reuse_prefix: See :class:`MemoRolloutBuffer`.
    """


def _loss_indices(group: list[LossSpan]) -> tuple[np.ndarray, np.ndarray]:
    """The ``(t_idx, e_idx)`` of a minibatch's loss steps, row by row, in time order."""
    t_idx = np.concatenate([np.arange(s.start, s.end) for s in group])
    e_idx = np.concatenate([np.full(s.end - s.start, s.env) for s in group])
    return t_idx, e_idx


# ---------------------------------------------------------------------- helpers over array-or-dict observations
def _take(obs: ObsArray, steps: slice, env: int | None = None) -> ObsArray:
    index = steps if env is None else (steps, env)
    if isinstance(obs, dict):
        return {key: value[index] for key, value in obs.items()}
    return obs[index]


def _concat(a: ObsArray, b: ObsArray) -> ObsArray:
    if isinstance(a, dict):
        return {key: np.concatenate([a[key], b[key]]) for key in a}
    return np.concatenate([a, b])


def _length(obs: ObsArray) -> int:
    return len(next(iter(obs.values()))) if isinstance(obs, dict) else len(obs)


def pad_rows(rows: tuple[ObsArray, ...], width: int) -> ObsArray:
    """Stack rows of different lengths into ``(R, width, ...)``, zero padded at the end."""
    if isinstance(rows[0], dict):
        return {key: pad_rows(tuple(r[key] for r in rows), width) for key in rows[0]}
    out = np.zeros((len(rows), width, *rows[0].shape[1:]), dtype=rows[0].dtype)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out

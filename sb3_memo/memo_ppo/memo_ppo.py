"""
MemoPPO: PPO with a Memo transformer memory, a drop-in next to sb3-contrib's ``RecurrentPPO``.

One iteration, top to bottom:

1. ``collect_rollouts``: every env acts through the cached ``step`` of the memory core. Trials are
   ragged; the memory of env ``i`` resets when ``episode_start[i]`` (SB3's episode boundary, a trial
   boundary under ``TrialWrapper``). Only observations and PPO's usual arrays are stored per step.
2. ``train``: RecurrentPPO's PPO loss, unchanged, over minibatches of per-env trial pieces that the
   policy re-runs through ``forward_trials`` with their history prefix (see ``train_prefix``).
3. The trial history takes the rollout, and ongoing trials are re-encoded from it with the new
   weights (the refresh), so the next rollout acts on a cache consistent with the weights.

With ``partial_updates=k`` (ReLIC's schedule), steps 2 and 3 also run ``k`` times inside the rollout:
every ``n_steps / (k + 1)`` steps, a PPO update on the steps collected since the previous update (their
rows keep the whole trial prefix), then a refresh from the history and the rollout so far; the update
at the rollout end covers the whole rollout.
"""

from __future__ import annotations

import os
import time
import warnings
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import RecurrentPPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, obs_as_tensor, update_learning_rate
from stable_baselines3.common.vec_env import VecEnv

from sb3_memo.common.buffers import (
    GAE_BOUNDARIES,
    PREFIX_MODES,
    DictMemoRolloutBuffer,
    MemoRolloutBuffer,
    make_trial_history,
    pad_rows,
)
from sb3_memo.common.policies import MemoActorCriticPolicy
from sb3_memo.common.type_aliases import ActorCriticStates
from sb3_memo.memo_ppo.policies import CnnMemoPolicy, MemoPolicy, MlpMemoPolicy, MultiInputMemoPolicy

#: The type of the model itself: ``learn()`` returns the model it was called on, as in SB3.
SelfMemoPPO = TypeVar("SelfMemoPPO", bound="MemoPPO")

OLD_POLICY_MODES = ("update", "behaviour")
DEFAULT_WINDOW_SEGMENTS = 1
SUPPORTED_OBSERVATION_SPACES = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary, spaces.Dict)
SUPPORTED_ACTION_SPACES = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)


class MemoPPO(RecurrentPPO):
    """
    Proximal Policy Optimization with a Memo transformer memory.

    Same arguments as ``RecurrentPPO``; the memory config lives in ``policy_kwargs["memory_kwargs"]``
    (see :class:`~sb3_memo.memory.MemoConfig`), and these options control how training uses history:

    :param policy: The policy model to use (``MemoPolicy``, ``MlpPolicy``, ``CnnPolicy``, ``MultiInputPolicy``, ...).
    :param env: The environment to learn from (if registered in Gym, can be str).
    :param learning_rate: The learning rate, a constant or a schedule of the remaining progress.
    :param n_steps: Steps per env per rollout.
    :param batch_size: Minibatch size, counted in loss transitions.
    :param n_epochs: Epochs over the rollout per update.
    :param gamma: Discount factor.
    :param gae_lambda: GAE lambda.
    :param clip_range: PPO clipping parameter (constant or schedule).
    :param clip_range_vf: Clipping of the value function (``None``: no clipping).
    :param normalize_advantage: Normalise the advantage.
    :param ent_coef: Entropy coefficient.
    :param vf_coef: Value function coefficient.
    :param max_grad_norm: Gradient clipping norm.
    :param use_sde: Generalised State-Dependent Exploration.
    :param sde_sample_freq: gSDE noise resampling frequency (-1: once per rollout).
    :param target_kl: KL limit between updates (early stop), ``None`` for none.
    :param stats_window_size: Window for the rollout logging averages.
    :param tensorboard_log: TensorBoard log directory (``None``: no logging).
    :param policy_kwargs: Policy arguments, including ``memory_kwargs`` and ``shared_memory``.
    :param verbose: 0 no output, 1 info, 2 debug.
    :param seed: Seed for the pseudo random generators.
    :param device: Device (cpu, cuda, ...).
    :param train_prefix: How a training row uses the part of its trial before its loss steps: ``"window"`` (the
        default) re-runs, with gradients through every summary, this rollout's part of the trial from the start of
        the segment open at the rollout start, and ``prefix_grad_segments`` more segments before it (default 1),
        continuing the acting state at that segment boundary, a constant rebuilt with the current weights: a loss
        reaches every summary written in its rollout and at least one segment before it, at a cost that does not
        grow with the trial. ``"grad"`` re-runs the trial from its first step with gradients through every summary
        (the paper's Algorithm 2 with unbounded reach; costs more as trials grow); ``"no_grad"`` re-runs it under
        ``no_grad``; ``"state"`` starts the row from the acting state stored at the row's start (a constant prefix,
        cheapest, like RecurrentPPO's stored states: a loss reaches no summary written before its row). The docs'
        learning page has the measurements behind the default.
    :param prefix_grad_segments: With ``train_prefix="grad"``, keep gradients only through the last ``k``
        segments before the loss steps (the rest of the prefix runs under ``no_grad``); ``None``: all.
        With ``train_prefix="window"``, the window's width: how many whole segments before the one open at the
        rollout start rows also re-run (with gradients unless ``window_grad=False``; ``None``: 1).
    :param window_grad: With ``train_prefix="window"``, ``False`` re-runs a row's prefix (its window, and the
        rollout's steps before its loss steps) under ``no_grad``: a loss then reaches only the summaries written
        inside its row, as with ``"no_grad"``, but the re-run starts at the window (with
        ``prefix_grad_segments=0``: at the segment open at the rollout start), where ``"no_grad"`` re-runs the
        trial from its first step. The prefix still runs with the current weights in every epoch, unlike
        ``"state"``'s stored acting states (see ``reuse_prefix``).
    :param reuse_prefix: Run the part of a row that has no gradients (the prefix of ``"no_grad"``, of
        ``"window"`` with ``window_grad=False``, or before the last ``prefix_grad_segments`` segments of
        ``"grad"``) once per update, with the weights of the first epoch that samples its minibatch, and continue
        later epochs over the same minibatch from that state instead of re-running it. It is reused when the
        minibatch recurs: always with one minibatch per epoch (``batch_size`` at least the rollout), otherwise
        where the packing draws the same rows again. Saves up to one no-gradient forward pass per epoch;
        ``False`` (the default) re-runs it with the current weights in every epoch.
    :param max_history: Most steps of trial history kept per env (``None``: unbounded); truncation is
        logged under ``memory/history_truncated_steps``.
    :param old_policy: Where PPO's "old" log-probabilities and values come from. It matters only with
        segment-length randomisation (``seg_jitter > 0``) or ``partial_updates``. ``"behaviour"`` (the default, as
        in the paper's code): the acting log-probabilities and values (fixed ``l_seg``), with a new training
        segment length drawn for every minibatch; PPO's ratio then starts away from 1 wherever the training
        segmentation changes the output. ``"update"``: each update draws one training segment length per memory
        core, keeps it for all its epochs, and first recomputes the old log-probabilities and values under that
        segmentation with the pre-update weights (one extra forward pass without gradients), so the ratio starts
        at exactly 1; after partial updates, the full update also recomputes those of the steps acted before
        them. ``"update"`` logs ``train/old_log_prob_gap`` (mean absolute difference between the acting and the
        recomputed log-probabilities) and ``train/old_ratio_clipped``. On the randomised zoo entries measured,
        ``"behaviour"`` learned better (the docs' measurement log).
    :param refresh: Re-encode ongoing trials from their history after each update (turn off only to
        measure its value: acting then uses a cache computed with older weights).
    :param gae_boundary: Where returns and advantages stop bootstrapping. ``"trial"`` (the default): only at
        trial ends (SB3's episode ends), so under :class:`~sb3_memo.common.wrappers.TrialWrapper` returns span
        the trial's inner episodes, as in AMAGO. ``"inner_episode"``: also at every inner-episode end (a step
        whose ``info`` holds TrialWrapper's ``"inner_episode"``), which is then terminal for its episode's
        returns, as in the paper's on-policy (ReLIC) code; a trial that is cut off on such a step is not
        bootstrapped either. Without inner episodes (no ``"inner_episode"`` info) both are the same.
    :param partial_updates: ReLIC's schedule: ``k`` partial PPO updates inside each rollout, one every
        ``n_steps / (k + 1)`` steps (which must be an integer), each on the steps collected since the previous
        update (their rows keep the trial prefix) and each followed by a refresh of the acting memory; the
        update at the rollout end covers the whole rollout. The paper: 15 (16 updates per rollout of 4096).
        ``0`` (the default): one update per rollout.
    :param lr_warmup_steps: The paper's learning-rate warm-up: over the first ``lr_warmup_steps`` env-steps
        (``num_timesteps``, counted across ``learn()`` calls that do not reset it) each update's learning rate is
        ``learning_rate``'s value times ``num_timesteps / lr_warmup_steps``, so it rises linearly from near 0;
        after that it is ``learning_rate``'s value. The paper warms up over 100k env-steps. ``0`` (the default):
        no warm-up.
    :param init_from: Path of a saved MemoPPO model (typically ``variant="fct"``) whose weights initialise this
        one when it is built (the paper's AC baseline: Memo from a pre-trained full-context transformer). The
        memory core's parameters must all fit (a ``ValueError`` lists those that do not); the rest of the
        policy is copied where the shapes match. Parameters the checkpoint lacks (Memo's summary queries
        beside an FCT) stay fresh; :attr:`init_report` lists both, printed with ``verbose >= 1``. Not applied
        again by :meth:`load`.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MemoPolicy": MemoPolicy,
        "MlpMemoPolicy": MlpMemoPolicy,
        "CnnMemoPolicy": CnnMemoPolicy,
        "MultiInputMemoPolicy": MultiInputMemoPolicy,
        "MlpPolicy": MlpMemoPolicy,
        "CnnPolicy": CnnMemoPolicy,
        "MultiInputPolicy": MultiInputMemoPolicy,
    }
    policy: MemoActorCriticPolicy

    def __init__(
        self,
        policy: str | type[MemoActorCriticPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        n_steps: int = 128,
        batch_size: int | None = 128,
        n_epochs: int = 10,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule = 0.2,
        clip_range_vf: float | Schedule | None = None,
        normalize_advantage: bool = True,
        ent_coef: float = 0.0,
        vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        target_kl: float | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        train_prefix: str = "window",
        prefix_grad_segments: int | None = None,
        window_grad: bool = True,
        reuse_prefix: bool = False,
        max_history: int | None = None,
        refresh: bool = True,
        old_policy: str = "behaviour",
        gae_boundary: str = "trial",
        partial_updates: int = 0,
        lr_warmup_steps: int = 0,
        init_from: str | None = None,
        _init_setup_model: bool = True,
    ) -> None:
        if gae_boundary not in GAE_BOUNDARIES:
            raise ValueError(
                f"Unknown gae_boundary {gae_boundary!r}: use 'trial' (returns span the trial, as AMAGO) or "
                "'inner_episode' (bootstrapping stops at each inner episode's end, as ReLIC)."
            )
        if isinstance(partial_updates, bool) or not isinstance(partial_updates, (int, np.integer)) or partial_updates < 0:
            raise ValueError(f"partial_updates must be an integer >= 0, got {partial_updates!r}.")
        if n_steps % (partial_updates + 1) != 0:
            raise ValueError(
                f"partial_updates={partial_updates} splits a rollout into {partial_updates + 1} equal parts, but "
                f"n_steps={n_steps} is not a multiple of {partial_updates + 1}: pick n_steps or partial_updates so "
                "that it is (the paper: n_steps=4096, partial_updates=15, an update every 256 steps)."
            )
        if isinstance(lr_warmup_steps, bool) or not isinstance(lr_warmup_steps, (int, np.integer)) or lr_warmup_steps < 0:
            raise ValueError(
                f"lr_warmup_steps must be an integer >= 0 (env-steps of learning-rate warm-up; 0: none), got "
                f"{lr_warmup_steps!r}."
            )
        self.lr_warmup_steps = int(lr_warmup_steps)
        if init_from is not None and not isinstance(init_from, (str, os.PathLike)):
            raise ValueError(f"init_from must be the path of a saved MemoPPO model (a string), got {init_from!r}.")
        self.gae_boundary, self.partial_updates = gae_boundary, int(partial_updates)
        self.init_from = None if init_from is None else str(init_from)
        #: With ``init_from``: the checkpoint, and which parameters were loaded, stayed fresh or were skipped.
        self.init_report: dict[str, Any] | None = None
        self._last_update_step = 0  # rollout step of the last (partial) update
        self._n_partial_updates = 0
        if old_policy not in OLD_POLICY_MODES:
            raise ValueError(f"Unknown old_policy {old_policy!r}: use one of {OLD_POLICY_MODES}.")
        self.old_policy = old_policy
        if train_prefix not in PREFIX_MODES:
            raise ValueError(f"Unknown train_prefix {train_prefix!r}: use one of {PREFIX_MODES}.")
        if prefix_grad_segments is not None and (prefix_grad_segments < 0 or train_prefix not in ("grad", "window")):
            raise ValueError(
                "prefix_grad_segments needs train_prefix='grad' or 'window' and a value >= 0 (or None for the default)."
            )
        if not window_grad and train_prefix != "window":
            raise ValueError(
                f"window_grad=False runs the window of train_prefix='window' under no_grad, but train_prefix="
                f"{train_prefix!r} has no window: pass train_prefix='window', or drop window_grad."
            )
        if n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {n_steps}.")
        self.train_prefix, self.prefix_grad_segments, self.window_grad = train_prefix, prefix_grad_segments, window_grad
        if reuse_prefix and train_prefix != "no_grad" and self._row_grad_segments() is None:
            raise ValueError(
                f"reuse_prefix=True reuses the part of a row that runs without gradients, but train_prefix="
                f"{train_prefix!r} with window_grad={window_grad} and prefix_grad_segments={prefix_grad_segments} "
                "runs none: use train_prefix='no_grad', 'window' with window_grad=False, or 'grad' with "
                "prefix_grad_segments=k, or drop reuse_prefix."
            )
        self.reuse_prefix = bool(reuse_prefix)
        self.max_history, self.refresh = max_history, refresh
        self.refresh_seconds = 0.0  # total spent refreshing (for benchmarks)
        # (window starts, states there) built by the refresh for the next update's "window" rows
        self._window_stash: tuple[np.ndarray, ActorCriticStates | None] | None = None
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            n_steps=n_steps,
            batch_size=batch_size,
            n_epochs=n_epochs,
            gamma=gamma,
            gae_lambda=gae_lambda,
            clip_range=clip_range,
            clip_range_vf=clip_range_vf,
            normalize_advantage=normalize_advantage,
            ent_coef=ent_coef,
            vf_coef=vf_coef,
            max_grad_norm=max_grad_norm,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            target_kl=target_kl,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if _init_setup_model:
            self._setup_model()
            if self.init_from is not None:
                self.init_from_checkpoint(self.init_from)

    # ------------------------------------------------------------------ setup
    @staticmethod
    def check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
        """
        Raise a ``ValueError`` naming the fix for a space MemoPPO cannot handle.

        :param observation_space: The env's observation space.
        :param action_space: The env's action space.
        """
        if not isinstance(observation_space, SUPPORTED_OBSERVATION_SPACES):
            raise ValueError(
                f"MemoPPO does not support {type(observation_space).__name__} observations: use one of "
                f"{[s.__name__ for s in SUPPORTED_OBSERVATION_SPACES]} (e.g. flatten the space with a wrapper)."
            )
        if isinstance(observation_space, spaces.Dict):
            for key, sub in observation_space.spaces.items():
                if not isinstance(sub, SUPPORTED_OBSERVATION_SPACES[:-1]):
                    raise ValueError(
                        f"Dict observation key {key!r} has an unsupported {type(sub).__name__} space: "
                        "flatten it or split it into Box/Discrete/MultiDiscrete/MultiBinary keys."
                    )
        if not isinstance(action_space, SUPPORTED_ACTION_SPACES):
            raise ValueError(
                f"MemoPPO does not support {type(action_space).__name__} actions: use one of "
                f"{[s.__name__ for s in SUPPORTED_ACTION_SPACES]}."
            )

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        # Checked here, before BaseAlgorithm's assertion, so users get a ValueError naming the fix.
        env = RecurrentPPO._wrap_env(env, verbose, monitor_wrapper)
        MemoPPO.check_spaces(env.observation_space, env.action_space)
        return env

    def _setup_model(self) -> None:
        self.check_spaces(self.observation_space, self.action_space)
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        total = self.n_steps * self.n_envs
        if self.batch_size is None:
            self.batch_size = total
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}.")
        if self.normalize_advantage and self.batch_size == 1 and total > 1:
            raise ValueError(
                "batch_size=1 with normalize_advantage=True normalises the advantage of one transition (its std is "
                "NaN): use batch_size >= 2, or normalize_advantage=False."
            )
        if self.normalize_advantage and total == 1:
            raise ValueError(
                "n_steps * n_envs = 1 with normalize_advantage=True normalises the advantage of one transition (its "
                "std is NaN): use n_steps >= 2 or more envs, or normalize_advantage=False."
            )
        if self.batch_size > total:
            # As PPO and RecurrentPPO: a minibatch larger than the rollout is the whole rollout.
            warnings.warn(
                f"batch_size={self.batch_size} is larger than a rollout (n_steps * n_envs = {total} transitions): "
                f"every minibatch is the whole rollout. Pass batch_size <= {total} to silence this.",
                stacklevel=3,
            )
        self.policy = self.policy_class(
            self.observation_space, self.action_space, self.lr_schedule, use_sde=self.use_sde, **self.policy_kwargs
        )
        self.policy = self.policy.to(self.device)
        if not isinstance(self.policy, MemoActorCriticPolicy):
            raise ValueError("MemoPPO needs a MemoActorCriticPolicy (e.g. 'MemoPolicy', 'MlpPolicy', 'CnnPolicy').")
        cfg = self.policy.memory_config
        row_len = min(self.n_steps, self.batch_size)
        self._warn_about_gradients(cfg.uses_summaries, cfg.l_seg, row_len)

        self.trial_history = make_trial_history(self.observation_space, self.n_envs, self.max_history)
        buffer_cls = DictMemoRolloutBuffer if isinstance(self.observation_space, spaces.Dict) else MemoRolloutBuffer
        self.rollout_buffer = buffer_cls(
            self.n_steps,
            self.observation_space,
            self.action_space,
            self.device,
            gamma=self.gamma,
            gae_lambda=self.gae_lambda,
            n_envs=self.n_envs,
            history=self.trial_history,
            row_len=row_len,
            prefix=self.train_prefix,
            prefix_grad_segments=self._row_grad_segments(),
            gae_boundary=self.gae_boundary,
            initial_state=self.policy.initial_state,
            reuse_prefix=self.reuse_prefix,
        )
        self._last_lstm_states = self.policy.initial_state(self.n_envs)

        self.clip_range = FloatSchedule(self.clip_range)
        if self.clip_range_vf is not None:
            if isinstance(self.clip_range_vf, (float, int)):
                assert self.clip_range_vf > 0, "`clip_range_vf` must be positive, pass `None` to deactivate vf clipping"
            self.clip_range_vf = FloatSchedule(self.clip_range_vf)

    def init_from_checkpoint(self, path: str | os.PathLike) -> dict[str, Any]:
        """
        Copy a saved MemoPPO model's weights into this one (``init_from``): all of the memory core's, which must fit,
        and the rest of the policy's where the shapes match. The optimizer state, the trial history and any
        ``VecNormalize`` statistics are not copied.

        :param path: The saved model (``.zip`` may be left out, as for :meth:`load`).
        :return: :attr:`init_report`: the checkpoint and the variant it was trained as, and the parameter names
            ``loaded``, ``fresh`` (not in the checkpoint), ``shape_differs`` (outside the memory core: kept fresh)
            and ``unused`` (in the checkpoint only).
        """
        from stable_baselines3.common.save_util import load_from_zip_file

        file = Path(path)
        if not file.is_file() and not file.with_name(file.name + ".zip").is_file():
            raise FileNotFoundError(f"init_from={str(path)!r}: no such file (nor {file.name}.zip): pass a model.save() path.")
        data, params, _ = load_from_zip_file(
            path, device=self.device, custom_objects={"learning_rate": 0.0, "lr_schedule": None}
        )
        policy_class = data.get("policy_class") if data else None
        if (
            not params
            or "policy" not in params
            or (isinstance(policy_class, type) and not issubclass(policy_class, MemoActorCriticPolicy))
        ):
            held = policy_class.__name__ if isinstance(policy_class, type) else "no MemoPPO policy"
            raise ValueError(f"init_from={str(path)!r} holds {held}, not a MemoPPO model: pass a MemoPPO.save() file.")
        source, target = params["policy"], self.policy.state_dict()
        memory_kwargs = (data.get("policy_kwargs") or {}).get("memory_kwargs") or {}

        def in_core(name: str) -> bool:
            return name.split(".")[0] in ("memory", "memory_in", "critic_memory", "critic_memory_in")

        differ = sorted(k for k in source.keys() & target.keys() if source[k].shape != target[k].shape)
        unused = sorted(k for k in source if k not in target)
        misfits = [
            f"{k}: checkpoint {tuple(source[k].shape)}, this model {tuple(target[k].shape)}" for k in differ if in_core(k)
        ]
        misfits += [f"{k}: in the checkpoint only" for k in unused if in_core(k)]
        fresh = [k for k in target if k not in source]
        if misfits:
            missing = [k for k in fresh if in_core(k)]
            raise ValueError(
                f"init_from={str(path)!r}: the checkpoint's memory core does not fit this model's. Mismatched "
                "parameters:\n  "
                + "\n  ".join(misfits)
                + (f"\nMissing from the checkpoint: {', '.join(missing)}" if missing else "")
                + f"\nThe checkpoint's memory_kwargs: {memory_kwargs}. Use its d_model, n_layers, n_heads, d_ff and mlp, "
                "and its shared_memory, in policy_kwargs."
            )
        loaded = [k for k in target if k in source and k not in differ]
        self.policy.load_state_dict({k: source[k] for k in loaded}, strict=False)
        self.init_report = dict(
            checkpoint=str(path),
            variant=memory_kwargs.get("variant"),
            loaded=loaded,
            fresh=fresh,
            shape_differs=differ,
            unused=unused,
        )
        if self.verbose >= 1:
            print(
                f"MemoPPO: initialised from {str(path)!r} (variant {memory_kwargs.get('variant')!r}): "
                f"loaded {len(loaded)} parameters: {', '.join(loaded)}; "
                f"fresh (not in the checkpoint): {', '.join(fresh) or 'none'}; "
                f"fresh (shape differs): {', '.join(differ) or 'none'}; "
                f"unused (in the checkpoint only): {', '.join(unused) or 'none'}."
            )
        return self.init_report

    def _warn_about_gradients(self, uses_summaries: bool, l_seg: int, row_len: int) -> None:
        if not uses_summaries:
            return
        # A window row keeps its gradients at any width; "grad" with no gradient segment runs a constant prefix.
        constant_prefix = (
            self.train_prefix in ("no_grad", "state")
            or (self.train_prefix == "grad" and self.prefix_grad_segments == 0)
            or not self.window_grad
        )
        if constant_prefix and row_len < 2 * l_seg:
            warnings.warn(
                f"With train_prefix={self.train_prefix!r}, a training row holds at most {row_len} loss steps "
                f"(min(n_steps, batch_size)) but a summary is written every l_seg={l_seg} steps: the summary writer "
                f"gets gradients only when a row writes and then reads a summary. Use n_steps and batch_size >= "
                f"{2 * l_seg}, or train_prefix='grad' or 'window' (with window_grad=True).",
                stacklevel=3,
            )

    # ------------------------------------------------------------------ 1. rollout
    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: RolloutBuffer,
        n_rollout_steps: int,
    ) -> bool:
        assert self._last_obs is not None, "No previous observation was provided"
        assert isinstance(rollout_buffer, (MemoRolloutBuffer, DictMemoRolloutBuffer))
        self.policy.set_training_mode(False)
        n_steps = 0
        self._last_update_step = 0
        rollout_buffer.reset()
        if self.use_sde:
            self.policy.reset_noise(env.num_envs)
        callback.on_rollout_start()

        state: ActorCriticStates = self._last_lstm_states
        attended = th.zeros((), device=self.device)  # summed on device: no host sync per step
        while n_steps < n_rollout_steps:
            if self.use_sde and self.sde_sample_freq > 0 and n_steps % self.sde_sample_freq == 0:
                self.policy.reset_noise(env.num_envs)
            self._check_finite(self._last_obs)
            # The forward advances the state in place: copy it first only where the buffer keeps it for its rows.
            state_before = state.clone() if rollout_buffer.needs_memo_states() else None

            with th.no_grad():
                obs_tensor = obs_as_tensor(self._last_obs, self.device)
                episode_starts = th.tensor(self._last_episode_starts, dtype=th.bool, device=self.device)
                actions, values, log_probs, state = self.policy.forward(obs_tensor, state, episode_starts)
            attended += state.pi.tokens_held().sum()  # tokens held after the step
            actions = actions.cpu().numpy()

            clipped_actions = actions
            if isinstance(self.action_space, spaces.Box):
                clipped_actions = np.clip(actions, self.action_space.low, self.action_space.high)

            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs

            callback.update_locals(locals())
            if not callback.on_step():
                self._last_lstm_states = state
                return False

            self._update_info_buffer(infos, dones)
            n_steps += 1

            if isinstance(self.action_space, spaces.Discrete):
                actions = actions.reshape(-1, 1)

            # TrialWrapper reports an inner episode ending on this step; with gae_boundary="inner_episode" it is
            # terminal for the returns, so a trial cut off on it has nothing to bootstrap from either (the
            # terminal observation is the next episode's first).
            inner_ends = np.array(["inner_episode" in info for info in infos], dtype=bool)
            stops_at_inner_ends = self.gae_boundary == "inner_episode"
            # Bootstrap on time-outs: the terminal observation is step t+1 of the trial, after this step's state.
            for idx, done_ in enumerate(dones):
                if (
                    done_
                    and infos[idx].get("terminal_observation") is not None
                    and infos[idx].get("TimeLimit.truncated", False)
                    and not (stops_at_inner_ends and inner_ends[idx])
                ):
                    self._check_finite(_batch_of_one(infos[idx]["terminal_observation"]), env_idx=idx)
                    terminal_obs = self.policy.obs_to_tensor(infos[idx]["terminal_observation"])[0]
                    with th.no_grad():
                        no_reset = th.zeros(1, dtype=th.bool, device=self.device)
                        terminal_value = self.policy.predict_values(terminal_obs, state.select([idx]), no_reset)[0]
                    rewards[idx] += self.gamma * terminal_value.item()

            rollout_buffer.mark_inner_episode_ends(inner_ends)
            rollout_buffer.add(
                self._last_obs, actions, rewards, self._last_episode_starts, values, log_probs, memo_states=state_before
            )
            self._last_obs = new_obs
            self._last_episode_starts = dones
            if self.partial_updates and n_steps % self.partial_update_interval == 0 and n_steps < n_rollout_steps:
                state = self._partial_update(n_steps, state)
                if self.use_sde:
                    self.policy.reset_noise(env.num_envs)  # the noise was drawn from the pre-update std

        self._check_finite(new_obs)  # bootstrapped from below: checked like every acted-on observation
        with th.no_grad():
            # The last observation is acted on in the next rollout: peek at its value on a copy of the state.
            episode_starts = th.tensor(dones, dtype=th.bool, device=self.device)
            values = self.policy.predict_values(obs_as_tensor(new_obs, self.device), state.clone(), episode_starts)
        rollout_buffer.compute_returns_and_advantage(last_values=values, dones=dones)
        self._last_lstm_states = state
        self.logger.record("memory/attended_tokens", attended.item() / max(n_steps * env.num_envs, 1))
        self.logger.record(
            "memory/summaries_held", float(state.pi.mem_len.float().mean()) / max(self.policy.memory_config.l_sum, 1)
        )

        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _check_finite(self, obs: np.ndarray | dict[str, np.ndarray], env_idx: int | None = None) -> None:
        for key, value in obs.items() if isinstance(obs, dict) else [(None, obs)]:
            value = np.asarray(value)
            if np.issubdtype(value.dtype, np.floating) and not np.isfinite(value).all():
                if env_idx is None:
                    env_idx = int(np.flatnonzero(~np.isfinite(value.reshape(len(value), -1)).all(axis=1))[0])
                where = f" (key {key!r})" if key is not None else ""
                raise ValueError(
                    f"Env {env_idx} returned a NaN or inf observation{where} at timestep {self.num_timesteps}: "
                    "fix the environment, or wrap it in VecCheckNan(raise_exception=True) to find the cause."
                )

    # ------------------------------------------------------------------ 2. update, 3. history and refresh
    def train(self) -> None:
        """RecurrentPPO's PPO update (its loss, unchanged) over trial rows, then the history update and refresh."""
        self.rollout_buffer.set_loss_range(0, self.rollout_buffer.buffer_size)  # the rollout end's update is full
        self._ppo_update()
        self._advance_history()
        if self.refresh:
            self.refresh_memory()

    def current_learning_rate(self) -> float:
        """The learning rate of the next update: the schedule's value, scaled down during ``lr_warmup_steps``."""
        lr = self.lr_schedule(self._current_progress_remaining)
        if self.num_timesteps < self.lr_warmup_steps:
            lr *= self.num_timesteps / self.lr_warmup_steps
        return lr

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        # SB3's, with the warm-up: it logs and sets the value the update really uses.
        lr = self.current_learning_rate()
        self.logger.record("train/learning_rate", lr)
        for optimizer in optimizers if isinstance(optimizers, list) else [optimizers]:
            update_learning_rate(optimizer, lr)

    @property
    def partial_update_interval(self) -> int:
        """Rollout steps between two updates (``n_steps`` without partial updates)."""
        return self.n_steps // (self.partial_updates + 1)

    def _partial_update(self, t: int, state: ActorCriticStates) -> ActorCriticStates:
        """
        A partial update after ``t`` steps of the rollout: PPO on the steps since the previous update, whose rows
        keep their trial prefix, then the refresh from the history and the rollout so far. Returns the state.
        """
        buffer = self.rollout_buffer
        self._check_finite(self._last_obs)
        with th.no_grad():
            # As at the rollout end: the next observation's value on a copy of the state, with the pre-update weights.
            episode_starts = th.tensor(self._last_episode_starts, dtype=th.bool, device=self.device)
            values = self.policy.predict_values(obs_as_tensor(self._last_obs, self.device), state.clone(), episode_starts)
        buffer.compute_returns_and_advantage(last_values=values, dones=self._last_episode_starts, n_steps=t)
        buffer.set_loss_range(self._last_update_step, t)
        self._last_lstm_states = state
        self._ppo_update(partial=True)
        if self.refresh:
            self._refresh_within_rollout(t)
        self._last_update_step = t
        self._n_partial_updates += 1
        self.logger.record("train/partial_updates", self._n_partial_updates)
        self.policy.set_training_mode(False)
        return self._last_lstm_states

    def _ppo_update(self, partial: bool = False) -> None:
        """One PPO update over the buffer's loss range (see ``train`` and ``_partial_update``)."""
        buffer = self.rollout_buffer
        if self.train_prefix == "window":
            self._set_windows()
        if self.old_policy == "update":
            self.policy.fix_segment_lengths()
            # After partial updates, the steps acted before the last one have older weights' log-probabilities and
            # values: the full update recomputes them (and the advantages from those values), as ReLIC refreshes its
            # values. Otherwise, without segment randomisation, the acting ones are already the update's.
            stale = self.partial_updates > 0 and not partial
            if self.policy.memory_config.randomises_segments or stale:
                self._recompute_old_policy()
                if stale:
                    buffer.recompute_returns_and_advantage()
        grad_norms: dict[str, list[th.Tensor]] = {}
        modules = [(name, list(module.parameters())) for name, module in self.policy.named_children()]
        hook = self.policy.optimizer.register_step_pre_hook(lambda *_: self._note_grad_norms(modules, grad_norms))
        try:
            super().train()
        finally:
            hook.remove()
            self.policy.release_segment_lengths()
        for group, norms in grad_norms.items():
            self.logger.record(f"train/grad_norm/{group}", th.stack(norms).mean().item())

    @staticmethod
    def _note_grad_norms(modules: list[tuple[str, list[th.nn.Parameter]]], grad_norms: dict[str, list[th.Tensor]]) -> None:
        """
        Before each optimizer step (so after SB3's ``max_grad_norm`` clipping), the gradient norm of each module.

        The memory core gets the gradients of the policy and (with a shared trunk) the value loss; a norm that
        grows or vanishes there, against the heads', is what the update's ``train/grad_norm/<module>`` logs show.

        :param modules: The policy's child modules by name, with their parameters.
        :param grad_norms: Each module's norms so far in the update, appended to.
        """
        grads = [[p.grad for p in params if p.grad is not None] for _, params in modules]
        flat = [g for group in grads for g in group]
        if not flat:
            return
        # One fused norm over every parameter, then per module: a per-module clip_grad-style norm costs more than
        # the optimizer step on these small models.
        norms = iter(th._foreach_norm(flat))
        for (name, _), group in zip(modules, grads, strict=True):
            if group:  # kept as tensors: one read at the end of the update, not one per step
                per_param = th.stack([next(norms) for _ in group])
                grad_norms.setdefault(name, []).append(th.linalg.vector_norm(per_param).detach())

    def _row_grad_segments(self) -> int | None:
        # A window row is re-run from its window start: with gradients throughout, or under no_grad before its loss steps.
        if self.train_prefix == "window":
            return None if self.window_grad else 0
        return self.prefix_grad_segments

    @property
    def window_segments(self) -> int:
        """With ``train_prefix="window"``: the window's width, in segments before the rollout start that rows re-run."""
        return DEFAULT_WINDOW_SEGMENTS if self.prefix_grad_segments is None else self.prefix_grad_segments

    def _window_starts(self, continuing: np.ndarray) -> np.ndarray:
        """``(n_envs,)`` window starts: the ``window_segments``-th segment boundary before each history's end."""
        l_seg = self.policy.memory_config.l_seg
        lengths = np.asarray(self.trial_history.lengths)
        return np.where(continuing, np.maximum(lengths // l_seg - self.window_segments, 0) * l_seg, 0)

    def _set_windows(self) -> None:
        """Give the buffer each env's window start and the acting state there (from the refresh, or rebuilt now)."""
        starts = self._window_starts(self.rollout_buffer.episode_starts[0] < 0.5)
        stash, self._window_stash = self._window_stash, None
        if stash is not None and np.array_equal(stash[0], starts):
            self.rollout_buffer.set_windows(*stash)
            return
        envs = np.flatnonzero(starts > 0).tolist()
        states = None
        if envs:
            states = self.policy.initial_state(self.n_envs)
            states.assign(envs, self.rebuild_state(envs, starts[envs]))
        self.rollout_buffer.set_windows(starts, states)

    def _recompute_old_policy(self) -> None:
        """PPO's old log-probabilities and values under this update's segmentation, with the pre-update weights."""
        buffer = self.rollout_buffer
        self.policy.set_training_mode(False)  # no dropout: the old policy is the deterministic network
        gaps, clipped = [], []
        clip_range = self.clip_range(self._current_progress_remaining)
        with th.no_grad():
            for samples, t_idx, e_idx in buffer.all_rows(self.batch_size):
                actions = samples.actions
                if isinstance(self.action_space, spaces.Discrete):
                    actions = actions.long().flatten()
                values, log_prob, _ = self.policy.evaluate_actions(samples.observations, actions, samples.lstm_states)
                gap = log_prob - samples.old_log_prob
                gaps.append(gap.abs().cpu().numpy())
                clipped.append((th.abs(th.exp(gap) - 1) > clip_range).cpu().numpy())
                buffer.set_old_policy(t_idx, e_idx, log_prob.cpu().numpy(), values.flatten().cpu().numpy())
        self.logger.record("train/old_log_prob_gap", float(np.concatenate(gaps).mean()))
        self.logger.record("train/old_ratio_clipped", float(np.concatenate(clipped).mean()))

    def _advance_history(self) -> None:
        buffer = self.rollout_buffer
        before = self.trial_history.truncated_steps
        self.trial_history.advance(buffer.observations, buffer.episode_starts > 0.5)
        self.logger.record("memory/history_steps", float(np.mean(self.trial_history.lengths)))
        self.logger.record("memory/history_truncated_steps", self.trial_history.truncated_steps)
        if self.trial_history.truncated_steps > before and self.verbose >= 1:
            print(f"MemoPPO: trial history truncated to max_history={self.max_history} steps per env.")

    def refresh_memory(self) -> None:
        """
        Re-encode every ongoing trial from its history with the current weights (fixed ``l_seg``, eval mode).

        Envs whose next observation starts a new trial are skipped: their memory resets anyway.
        """
        start = time.perf_counter()
        ongoing = [e for e in range(self.n_envs) if self.trial_history.lengths[e] > 0 and not self._last_episode_starts[e]]
        if ongoing and self.train_prefix == "window":
            # The next update's rows start at the window starts: build the states there on the way.
            starts = self._window_starts(~np.asarray(self._last_episode_starts, dtype=bool))
            windowed = [e for e in ongoing if starts[e] > 0]
            window_states = self.policy.initial_state(self.n_envs)
            if windowed:
                window_states.assign(windowed, self.rebuild_state(windowed, starts[windowed]))
            lengths = self.trial_history.lengths
            rest = [e for e in ongoing if starts[e] < lengths[e]]
            at_start = [e for e in ongoing if 0 < starts[e] == lengths[e]]  # the history ends at its window start
            if rest:
                self._last_lstm_states.assign(rest, self.rebuild_state(rest, start_states=window_states, starts=starts))
            if at_start:
                self._last_lstm_states.assign(at_start, window_states.select(at_start))
            self._window_stash = (starts, window_states if windowed else None)
        elif ongoing:
            self._last_lstm_states.assign(ongoing, self.rebuild_state(ongoing))
        elapsed = time.perf_counter() - start
        self.refresh_seconds += elapsed
        self.logger.record("memory/refresh_s", elapsed)

    def _refresh_within_rollout(self, t: int) -> None:
        """
        The refresh after a partial update: every ongoing trial re-encoded with the new weights from its history
        and the rollout's first ``t`` steps (the history takes the rollout only at its end). With
        ``train_prefix="window"`` the next update's window states are rebuilt on the way, as ``refresh_memory`` does.
        """
        start = time.perf_counter()
        buffer = self.rollout_buffer
        started = buffer.episode_starts[:t] > 0.5  # (t, n_envs) trial starts in this rollout
        from_history = ~started.any(axis=0)  # the trial in progress began before this rollout
        ongoing = [e for e in range(self.n_envs) if not self._last_episode_starts[e]]
        trials = {}
        for e in ongoing:
            if from_history[e]:
                part = _env_steps(buffer.observations, 0, t, e)
                trials[e] = _join(self.trial_history.get(e), part) if self.trial_history.lengths[e] > 0 else part
            else:
                trials[e] = _env_steps(buffer.observations, int(np.flatnonzero(started[:, e])[-1]), t, e)
        scratch = ongoing
        if self.train_prefix == "window":
            starts = self._window_starts(buffer.episode_starts[0] < 0.5)
            windowed = np.flatnonzero(starts > 0).tolist()
            window_states = self.policy.initial_state(self.n_envs)
            if windowed:
                window_states.assign(windowed, self.rebuild_state(windowed, starts[windowed]))
            self._window_stash = (starts, window_states if windowed else None)
            resumed = [e for e in ongoing if from_history[e] and starts[e] > 0]
            scratch = [e for e in ongoing if e not in resumed]
            if resumed:
                rebuilt = self.rebuild_state(
                    resumed, start_states=window_states, starts=starts, trials=[trials[e] for e in resumed]
                )
                self._last_lstm_states.assign(resumed, rebuilt)
        if scratch:
            self._last_lstm_states.assign(scratch, self.rebuild_state(scratch, trials=[trials[e] for e in scratch]))
        elapsed = time.perf_counter() - start
        self.refresh_seconds += elapsed
        self.logger.record("memory/partial_refresh_s", elapsed)

    def rebuild_state(
        self,
        envs: list[int],
        steps: np.ndarray | None = None,
        start_states: ActorCriticStates | None = None,
        starts: np.ndarray | None = None,
        trials: list[np.ndarray | dict[str, np.ndarray]] | None = None,
    ) -> ActorCriticStates:
        """
        The acting state of the given envs, rebuilt from their trial history.

        :param envs: Env indices.
        :param steps: ``(len(envs),)`` history steps to rebuild up to, each at least 1 (default: all of them).
        :param start_states: Continue from these states (one row per env of the VecEnv, not per ``envs``),
            which hold the first ``starts[e]`` history steps of env ``e``; ``None``: from the trial's first step.
        :param starts: ``(n_envs,)`` history steps already in ``start_states`` (segment boundaries).
        :param trials: The envs' trial observations to rebuild from, one per ``envs`` (default: their trial
            history; a partial update's refresh adds the rollout so far).
        :return: Their state (one row per env, in order) after those steps.
        """
        if trials is None:
            trials = [self.trial_history.get(e) for e in envs]
        lengths = np.array([_n_steps(trial) for trial in trials])
        if steps is not None:
            lengths = np.minimum(lengths, np.asarray(steps))
        begin = np.zeros(len(envs), dtype=np.int64) if starts is None else np.asarray(starts)[envs]
        trials = tuple(_steps(trial, int(b), int(n)) for trial, b, n in zip(trials, begin, lengths, strict=True))
        obs = obs_as_tensor(pad_rows(trials, int((lengths - begin).max())), self.device)
        init = None if start_states is None else start_states.select(envs)
        return self.policy.states_from_rows(obs, th.as_tensor(lengths - begin, device=self.device), init)

    # ------------------------------------------------------------------ SB3 plumbing
    def learn(
        self: SelfMemoPPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "MemoPPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMemoPPO:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _update_current_progress_remaining(self, num_timesteps: int, total_timesteps: int) -> None:
        """
        SB3's progress, kept at or above 0.

        The last rollout overshoots ``total_timesteps`` unless it is a multiple of ``n_steps * n_envs``, and
        SB3 computes the last update's progress after that rollout: below 0. A linear schedule (rl-zoo's
        ``lin_1e-3``) then gives a negative learning rate and clip range, so the last update ascends the loss.
        At 0, a linear schedule's last update is a no-op.

        :param num_timesteps: Env steps so far.
        :param total_timesteps: The ``learn`` call's budget.
        """
        super()._update_current_progress_remaining(num_timesteps, total_timesteps)
        self._current_progress_remaining = max(self._current_progress_remaining, 0.0)

    @classmethod
    def load(cls, path, env=None, device="auto", custom_objects=None, print_system_info=False, force_reset=True, **kwargs):
        """
        Load a saved MemoPPO (SB3's ``load``; see its parameters). A file that holds another algorithm's model
        (RecurrentPPO, PPO, ...) is a ``ValueError`` naming it. The trial history and the acting memory are not
        saved: the loaded model starts every env's trial afresh (``force_reset=True``, SB3's default, resets
        the env; with ``force_reset=False`` it warns, and the envs' ongoing episodes continue as new trials).

        :param path: The saved file.
        :param env: The env to continue with (see SB3's ``load``).
        :param device: Device to load onto.
        :param custom_objects: Objects to replace on load (see SB3's ``load``).
        :param print_system_info: Print the saving and loading systems' info.
        :param force_reset: Reset the env before the next ``learn``.
        :param kwargs: Attributes to set on the loaded model.
        :return: The model.
        """
        from stable_baselines3.common.save_util import load_from_zip_file

        data, _, _ = load_from_zip_file(path, device="cpu", custom_objects={"learning_rate": 0.0, "lr_schedule": None})
        policy_class = data.get("policy_class") if data else None
        if isinstance(policy_class, type) and not issubclass(policy_class, MemoActorCriticPolicy):
            raise ValueError(
                f"{path} holds a {policy_class.__name__} model, not a MemoPPO one: load it with the algorithm that "
                "saved it (e.g. sb3_contrib.RecurrentPPO.load or stable_baselines3.PPO.load)."
            )
        if not force_reset:
            warnings.warn(
                "MemoPPO does not save the ongoing trials' memory (it is rebuilt from the trial history, which is not "
                "saved either): with force_reset=False the envs' ongoing episodes continue as new trials, with an "
                "empty memory. Use force_reset=True (the default) to start them afresh.",
                stacklevel=2,
            )
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        # Whatever env it continues with, its trials restart: the memory of an ongoing trial was not saved.
        model._last_episode_starts = np.ones((model.n_envs,), dtype=bool)
        return model

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "trial_history", "_window_stash"]


def _batch_of_one(obs: np.ndarray | dict[str, np.ndarray]) -> np.ndarray | dict[str, np.ndarray]:
    """One env's observation as a batch of one (for the finiteness check)."""
    return {key: np.asarray(value)[None] for key, value in obs.items()} if isinstance(obs, dict) else np.asarray(obs)[None]


def _steps(obs: np.ndarray | dict[str, np.ndarray], begin: int, end: int) -> np.ndarray | dict[str, np.ndarray]:
    """Steps ``[begin, end)`` of an array-or-dict trial."""
    return {key: value[begin:end] for key, value in obs.items()} if isinstance(obs, dict) else obs[begin:end]


def _env_steps(obs: np.ndarray | dict[str, np.ndarray], begin: int, end: int, env: int) -> np.ndarray | dict[str, np.ndarray]:
    """Steps ``[begin, end)`` of one env of ``(n_steps, n_envs, ...)`` rollout observations."""
    return {key: value[begin:end, env] for key, value in obs.items()} if isinstance(obs, dict) else obs[begin:end, env]


def _join(a: np.ndarray | dict[str, np.ndarray], b: np.ndarray | dict[str, np.ndarray]) -> np.ndarray | dict[str, np.ndarray]:
    """Two array-or-dict pieces of a trial, one after the other."""
    return {key: np.concatenate([a[key], b[key]]) for key in a} if isinstance(a, dict) else np.concatenate([a, b])


def _n_steps(obs: np.ndarray | dict[str, np.ndarray]) -> int:
    return len(next(iter(obs.values()))) if isinstance(obs, dict) else len(obs)

"""
``MemoActorCriticPolicy``: SB3's actor-critic with a Memo transformer memory as its trunk.

Per step: features extractor -> ``Linear(features_dim, d_model)`` -> memory core -> ``MlpExtractor``
-> action and value heads. The recurrent signatures of sb3-contrib are mirrored; all state
handling lives in the memory core, behind ``step`` (acting) and ``forward_trials`` (training).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import Distribution
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    MlpExtractor,
    NatureCNN,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_memo.common.type_aliases import ActorCriticStates, MemoRows
from sb3_memo.memory import MemoConfig, MemoTransformer


def make_memory_config(memory_kwargs: dict[str, Any] | MemoConfig | None) -> MemoConfig:
    """
    Build a validated :class:`~sb3_memo.memory.MemoConfig` from ``policy_kwargs["memory_kwargs"]``.

    :param memory_kwargs: A config, a dict of its fields (``{"preset": "paper", ...}`` starts from the
        paper's preset), or ``None`` for the defaults.
    :return: The config.
    """
    if isinstance(memory_kwargs, MemoConfig):
        return memory_kwargs
    kwargs = dict(memory_kwargs or {})
    preset = kwargs.pop("preset", None)
    unknown = set(kwargs) - set(MemoConfig.__dataclass_fields__)
    if unknown:
        raise ValueError(
            f"Unknown memory_kwargs {sorted(unknown)}: valid keys are {sorted(MemoConfig.__dataclass_fields__)} and 'preset'."
        )
    if preset is None:
        return MemoConfig(**kwargs)
    if preset != "paper":
        raise ValueError(f"Unknown memory preset {preset!r}: the only preset is 'paper'.")
    return MemoConfig.paper(**kwargs)


class MemoActorCriticPolicy(ActorCriticPolicy):
    """
    Actor-critic policy whose trunk is a Memo memory core.

    :param observation_space: Observation space.
    :param action_space: Action space.
    :param lr_schedule: Learning rate schedule.
    :param net_arch: The MLP after the memory, for policy and value (see SB3's ``ActorCriticPolicy``).
    :param activation_fn: Activation of that MLP.
    :param ortho_init: Orthogonal initialisation of the extractor, MLP and heads (the memory keeps its own init).
    :param use_sde: Generalised State-Dependent Exploration.
    :param log_std_init: Initial log standard deviation.
    :param full_std: gSDE: use a ``(n_features x n_actions)`` std matrix.
    :param use_expln: gSDE: use ``expln`` instead of ``exp`` for positive std.
    :param squash_output: Squash Box actions with tanh (gSDE only).
    :param features_extractor_class: Per-step features extractor.
    :param features_extractor_kwargs: Its keyword arguments.
    :param share_features_extractor: One extractor for actor and critic; ``False`` needs ``shared_memory=False``.
    :param normalize_images: Divide image observations by 255.
    :param optimizer_class: Optimizer.
    :param optimizer_kwargs: Its keyword arguments, excluding the learning rate (default for Adam: SB3's
        ``eps=1e-5``, with ``fused=True``).
    :param memory_kwargs: The memory config (:class:`~sb3_memo.memory.MemoConfig` or a dict of its fields):
        variant, sizes, ``l_seg``, ``l_sum``, segment randomisation, dropout, windows.
    :param shared_memory: Actor and critic share the memory trunk (the value loss trains it too, unless
        ``detach_critic_memory=True``). ``False`` gives the critic its own memory core of the same config.
    :param detach_critic_memory: With ``shared_memory=True``, the critic reads the shared trunk's output detached,
        so only the policy and entropy losses train the memory (and the features extractor), as sb3-contrib's
        ``shared_lstm=True`` does: the value head then learns on the actor's memory features at a shared trunk's cost.
    :param skip_features: The MLP after the memory also reads the features extractor's output of the current step,
        concatenated to the memory's output, so that the reactive part of a policy need not pass through the memory.
        Off by default (the paper's heads read the memory only).
    :param inner_episode_flag: Where the observation says that an inner episode starts (a Dict key, such as
        :class:`~sb3_memo.common.wrappers.TrialWrapper`'s ``"episode_start"``, or an index into a flat Box).
        Needed by the no-IEA baseline (``inter_episode_attention=False``) and the paper's FCT positions
        (``fct_positions="paper"``); unused otherwise.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        ortho_init: bool = True,
        use_sde: bool = False,
        log_std_init: float = 0.0,
        full_std: bool = True,
        use_expln: bool = False,
        squash_output: bool = False,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = True,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        memory_kwargs: dict[str, Any] | MemoConfig | None = None,
        shared_memory: bool = True,
        inner_episode_flag: str | int | None = None,
        detach_critic_memory: bool = False,
        skip_features: bool = False,
    ) -> None:
        self.memory_config = make_memory_config(memory_kwargs)
        self.skip_features = skip_features
        if self.memory_config.uses_inner_episodes and inner_episode_flag is None:
            raise ValueError(
                "inter_episode_attention=False (no-IEA) and fct_positions='paper' need the inner-episode starts: pass "
                "inner_episode_flag='episode_start' (TrialWrapper's Dict key) or the index of that feature in a flat Box."
            )
        self.inner_episode_flag = inner_episode_flag
        if not share_features_extractor and shared_memory:
            raise ValueError(
                "share_features_extractor=False gives the critic its own features, so it needs its own memory: "
                "also pass shared_memory=False."
            )
        if detach_critic_memory and not shared_memory:
            raise ValueError(
                "detach_critic_memory=True detaches the critic from the shared memory trunk, but shared_memory=False "
                "gives the critic a core of its own: pass shared_memory=True, or drop detach_critic_memory."
            )
        self.shared_memory = shared_memory
        self.detach_critic_memory = detach_critic_memory
        # Segment lengths fixed for one PPO update, one per memory core (see fix_segment_lengths).
        self.update_segment_lengths: list[int] | None = None
        if optimizer_class is th.optim.Adam and optimizer_kwargs is None:
            # SB3's PPO default (eps=1e-5), with the fused kernel: one kernel per step instead of one per tensor.
            optimizer_kwargs = dict(eps=1e-5, fused=True)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch,
            activation_fn,
            ortho_init,
            use_sde,
            log_std_init,
            full_std,
            use_expln,
            squash_output,
            features_extractor_class,
            features_extractor_kwargs,
            share_features_extractor,
            normalize_images,
            optimizer_class,
            optimizer_kwargs,
        )
        # MultiDiscrete observations give a numpy int here, which nn.Linear rejects.
        self.features_dim = int(self.features_dim)
        d_model = self.memory_config.d_model
        self.memory_in = nn.Linear(self.features_dim, d_model)
        self.memory = MemoTransformer(self.memory_config)
        self.critic_memory_in = None if shared_memory else nn.Linear(self.features_dim, d_model)
        self.critic_memory = None if shared_memory else MemoTransformer(self.memory_config)
        # The optimizer made by ActorCriticPolicy._build does not know the memory parameters yet.
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _build_mlp_extractor(self) -> None:
        latent_in = self.memory_config.d_model + (int(self.features_dim) if self.skip_features else 0)
        self.mlp_extractor = MlpExtractor(
            latent_in, net_arch=self.net_arch, activation_fn=self.activation_fn, device=self.device
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            memory_kwargs=dict(vars(self.memory_config)),
            shared_memory=self.shared_memory,
            inner_episode_flag=self.inner_episode_flag,
            detach_critic_memory=self.detach_critic_memory,
            skip_features=self.skip_features,
        )
        return data

    def _features(self, obs: PyTorchObs, extractor: BaseFeaturesExtractor) -> th.Tensor:
        # BasePolicy's version: ActorCriticPolicy's ignores the extractor argument when extractors are not shared.
        return BasePolicy.extract_features(self, obs, extractor)

    # ------------------------------------------------------------------ acting path
    def initial_state(self, n_envs: int, max_steps: int | None = None) -> ActorCriticStates:
        """
        Empty memory for ``n_envs`` envs.

        :param n_envs: Number of envs.
        :param max_steps: Expected longest trial, to size the caches once.
        :return: The state.
        """
        vf = None if self.critic_memory is None else self.critic_memory.initial_state(n_envs, self.device, max_steps)
        return ActorCriticStates(self.memory.initial_state(n_envs, self.device, max_steps), vf)

    def _inner_starts(self, obs: PyTorchObs) -> th.Tensor | None:
        """``(*batch)`` inner-episode-start flags read from the observation, where the memory uses them, else ``None``."""
        if not self.memory_config.uses_inner_episodes:
            return None
        flag = self.inner_episode_flag
        if isinstance(obs, dict):
            value = obs[flag]
            return value.reshape(*value.shape[: value.dim() - len(self.observation_space[flag].shape)], -1)[..., 0] > 0.5
        return obs[..., flag] > 0.5

    def _step_latents(
        self, obs: PyTorchObs, state: ActorCriticStates, episode_starts: th.Tensor, actor: bool = True, critic: bool = True
    ) -> tuple[th.Tensor | None, th.Tensor | None]:
        """
        One cached memory step of every core (all advance, so ``state`` stays one consistent trial); updates
        ``state`` in place. Returns the actor and critic latents (``None`` where not asked for).
        """
        episode_starts = th.as_tensor(episode_starts, device=self.device).bool().reshape(-1)
        inner = self._inner_starts(obs)
        features = self._features(obs, self.pi_features_extractor)
        trunk = self.memory.step(self.memory_in(features), state.pi, episode_starts, inner)
        features_vf, trunk_vf = features, trunk
        if self.critic_memory is not None:
            features_vf = self._features(obs, self.vf_features_extractor)
            trunk_vf = self.critic_memory.step(self.critic_memory_in(features_vf), state.vf, episode_starts, inner)
        if self.skip_features:
            trunk, trunk_vf = th.cat([trunk, features], dim=-1), th.cat([trunk_vf, features_vf], dim=-1)
        latent_pi = self.mlp_extractor.forward_actor(trunk) if actor else None
        latent_vf = self.mlp_extractor.forward_critic(trunk_vf) if critic else None
        return latent_pi, latent_vf

    def forward(
        self, obs: PyTorchObs, state: ActorCriticStates, episode_starts: th.Tensor, deterministic: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, ActorCriticStates]:
        """
        Act for every env (advances ``state`` in place).

        :param obs: Observations, batched over envs.
        :param state: The envs' memory.
        :param episode_starts: ``(n_envs,)``: the observation starts a trial (memory is reset first).
        :param deterministic: Take the distribution's mode.
        :return: Actions, values, log-probabilities and the state.
        """
        latent_pi, latent_vf = self._step_latents(obs, state, episode_starts)
        distribution = self._get_action_dist_from_latent(latent_pi)
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        actions = actions.reshape((-1, *self.action_space.shape))
        return actions, self.value_net(latent_vf), log_prob, state

    def get_distribution(
        self, obs: PyTorchObs, state: ActorCriticStates, episode_starts: th.Tensor
    ) -> tuple[Distribution, ActorCriticStates]:
        """
        The action distribution for every env (advances ``state`` in place).

        :param obs: Observations.
        :param state: The envs' memory.
        :param episode_starts: Trial starts.
        :return: The distribution and the state.
        """
        latent_pi, _ = self._step_latents(obs, state, episode_starts, critic=False)
        return self._get_action_dist_from_latent(latent_pi), state

    def predict_values(self, obs: PyTorchObs, state: ActorCriticStates, episode_starts: th.Tensor) -> th.Tensor:
        """
        Values for every env (advances ``state`` in place: pass a copy to peek, e.g. ``state.select(...)``).

        :param obs: Observations.
        :param state: The envs' memory.
        :param episode_starts: Trial starts.
        :return: ``(n_envs, 1)`` values.
        """
        _, latent_vf = self._step_latents(obs, state, episode_starts, actor=False)
        return self.value_net(latent_vf)

    def _predict(
        self, observation: PyTorchObs, state: ActorCriticStates, episode_start: th.Tensor, deterministic: bool = False
    ) -> tuple[th.Tensor, ActorCriticStates]:
        distribution, state = self.get_distribution(observation, state, episode_start)
        return distribution.get_actions(deterministic=deterministic), state

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: ActorCriticStates | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, ActorCriticStates]:
        """
        Actions for observations, threading the memory as an opaque state.

        Works unchanged with ``evaluate_policy``, ``EvalCallback`` and the zoo's ``enjoy``: start with
        ``state=None``, pass back what is returned, and set ``episode_start`` to the previous ``dones``.
        The state is updated in place and returned (copy it with ``state.clone()`` to branch).

        :param observation: A batch of observations, or a single one (treated as a batch of one).
        :param state: The memory returned by the previous call, or ``None`` to start.
        :param episode_start: ``(n_envs,)``: the observation starts a trial; defaults to all ``False``.
        :param deterministic: Take the distribution's mode.
        :return: The actions and the state.
        """
        self.set_training_mode(False)
        if isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[1], dict):
            raise ValueError(
                "predict() got a tuple (obs, info): you are mixing the Gym API with the SB3 VecEnv API; pass obs only."
            )
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        first = next(iter(obs_tensor.values())) if isinstance(obs_tensor, dict) else obs_tensor
        n_envs = first.shape[0]
        if state is None:
            state = self.initial_state(n_envs)
        elif not isinstance(state, ActorCriticStates):
            raise ValueError(
                f"state must be the ActorCriticStates returned by a previous predict() call (or None), got {type(state)}."
            )
        elif state.pi.batch_size != n_envs:
            raise ValueError(
                f"state holds {state.pi.batch_size} envs but the observation batch has {n_envs}; pass state=None."
            )
        else:
            self.check_state(state)
        self._check_finite_observation(obs_tensor)
        if episode_start is None:
            episode_start = np.zeros(n_envs, dtype=bool)
        episode_start = np.asarray(episode_start).reshape(-1)
        if episode_start.shape[0] != n_envs:
            raise ValueError(
                f"episode_start has {episode_start.shape[0]} entries but the observation batch has {n_envs} envs: "
                "pass one flag per env (the previous step's dones)."
            )
        episode_start = th.as_tensor(episode_start, device=self.device).bool()
        with th.no_grad():
            actions, state = self._predict(obs_tensor, state, episode_start, deterministic=deterministic)
        actions = actions.cpu().numpy().reshape((-1, *self.action_space.shape))
        if isinstance(self.action_space, spaces.Box):
            if self.squash_output:
                actions = self.unscale_action(actions)
            else:
                actions = np.clip(actions, self.action_space.low, self.action_space.high)
        if not vectorized_env:
            actions = actions.squeeze(axis=0)
        return actions, state

    def check_state(self, state: ActorCriticStates) -> None:
        """
        Raise a ``ValueError`` naming the fix if ``state`` was not made for this policy's memory.

        :param state: A state returned by :meth:`predict` or :meth:`initial_state`.
        """
        if (state.vf is None) != (self.critic_memory is None):
            raise ValueError(
                "state was made for a policy with "
                f"{'a shared' if state.vf is None else 'a separate critic'} memory, this one has "
                f"{'a shared' if self.critic_memory is None else 'a separate critic'} memory: pass state=None."
            )
        for core, part in zip((self.memory, self.critic_memory), (state.pi, state.vf), strict=True):
            if part is None or part.config is core.config:  # made by this core: the common case, per step
                continue
            layout = ("variant", "d_model", "n_layers", "n_heads", "l_seg", "l_sum", "stream_window")
            differ = [f"{k}={getattr(part.config, k)!r} (model: {getattr(core.config, k)!r})" for k in layout]
            differ = [d for d, k in zip(differ, layout, strict=True) if getattr(part.config, k) != getattr(core.config, k)]
            if differ:
                raise ValueError(f"state was made for another memory config: {', '.join(differ)}; pass state=None.")

    @staticmethod
    def _check_finite_observation(obs: PyTorchObs) -> None:
        for key, value in obs.items() if isinstance(obs, dict) else [(None, obs)]:
            if value.is_floating_point() and not th.isfinite(value).all():
                where = f" (key {key!r})" if key is not None else ""
                raise ValueError(
                    f"predict() got a NaN or inf observation{where}: fix its source (the memory would carry it into "
                    "every later step of the trial)."
                )

    # ------------------------------------------------------------------ training and refresh path
    def _memory_paths(self) -> list[tuple[MemoTransformer, nn.Linear, BaseFeaturesExtractor]]:
        """The trunk's cores with their input layers and extractors: actor (or shared) first, then critic."""
        paths = [(self.memory, self.memory_in, self.pi_features_extractor)]
        if self.critic_memory is not None:
            paths.append((self.critic_memory, self.critic_memory_in, self.vf_features_extractor))
        return paths

    def _row_features(self, obs: PyTorchObs, extractor: BaseFeaturesExtractor) -> th.Tensor:
        """``(R, T, *obs)`` row observations to ``(R, T, features_dim)`` features."""
        first = next(iter(obs.values())) if isinstance(obs, dict) else obs
        R, T = first.shape[:2]
        if isinstance(obs, dict):
            flat = {key: value.reshape(R * T, *value.shape[2:]) for key, value in obs.items()}
        else:
            flat = obs.reshape(R * T, *obs.shape[2:])
        return self._features(flat, extractor).reshape(R, T, -1)

    def fix_segment_lengths(self) -> list[int]:
        """
        Draw one training segment length per memory core and use it for every training forward until
        :meth:`release_segment_lengths`: MemoPPO fixes them for one update, so that the update's "old"
        log-probabilities can be computed under the segmentation the update itself uses.

        :return: The lengths drawn (actor or shared core first).
        """
        self.update_segment_lengths = None
        modes = [core.training for core, _, _ in self._memory_paths()]
        for core, _, _ in self._memory_paths():
            core.train(True)
        lengths = [core.draw_segment_length() for core, _, _ in self._memory_paths()]
        for (core, _, _), mode in zip(self._memory_paths(), modes, strict=True):
            core.train(mode)
        self.update_segment_lengths = lengths
        return lengths

    def release_segment_lengths(self) -> None:
        """Go back to one random segment length per training forward (see :meth:`fix_segment_lengths`)."""
        self.update_segment_lengths = None

    @staticmethod
    def _trunk_rows(
        core: MemoTransformer,
        x: th.Tensor,
        rows: MemoRows,
        init_state,
        inner: th.Tensor | None,
        plans: dict,
        segment_length: int | None = None,
        prefix_cache: dict | None = None,
    ) -> th.Tensor:
        """
        Re-run rows of tokens through ``core``; return the outputs at the loss steps, ``(N, d_model)``.

        With ``prefix_cache`` (``reuse_prefix``), the part of the rows without gradients is run once and kept there;
        later calls continue from it, at its segment length for the segment it left open.
        """
        R, T, _ = x.shape
        s = segment_length if segment_length is not None else core.draw_segment_length()
        cached = None if prefix_cache is None else prefix_cache.get("prefix")
        if cached is not None:
            grad_start, prefix_s, prefix_state = cached
        else:
            k = rows.prefix_grad_segments
            grad_start, prefix_s, prefix_state = th.zeros_like(rows.lengths), s, None
            if k == 0:  # the whole prefix under no_grad (after init_state, if any)
                grad_start = rows.loss_start.clone()
            elif init_state is None and k is not None:  # from the segment boundary k segments before the loss steps
                grad_start = th.clamp(rows.loss_start // s - k, min=0) * s
            if int(grad_start.max()) == 0:
                return core.forward_trials(
                    x,
                    rows.lengths,
                    state=init_state,
                    inner_episode_starts=inner,
                    segment_length=s,
                    plan_cache=plans,
                    select=rows.loss_steps(T),
                )[0]
        if prefix_state is None:
            with th.no_grad():
                _, prefix_state = core.forward_trials(
                    x.detach(),
                    grad_start,
                    state=init_state,
                    inner_episode_starts=inner,
                    segment_length=s,
                    return_state=True,
                    plan_cache=plans,
                )
            if prefix_cache is not None:
                prefix_cache["prefix"] = (grad_start, s, prefix_state)
        rest = rows.lengths - grad_start
        width = int(rest.max())
        t = th.arange(width, device=x.device)
        src = th.clamp(grad_start[:, None] + t, max=T - 1)
        x_rest = x.gather(1, src[..., None].expand(R, width, x.shape[-1]))
        inner_rest = None if inner is None else inner.gather(1, src)
        return core.forward_trials(
            x_rest,
            rest,
            state=prefix_state,
            inner_episode_starts=inner_rest,
            segment_length=s,
            state_segment_length=prefix_s,
            plan_cache=plans,
            select=(t >= (rows.loss_start - grad_start)[:, None]) & (t < rest[:, None]),
        )[0]

    def evaluate_actions(
        self, obs: PyTorchObs, actions: th.Tensor, lstm_states: MemoRows, episode_starts: th.Tensor | None = None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """
        Values, log-probabilities and entropy at the loss steps of training rows (the PPO update path).

        :param obs: Unused (the observations come with the rows); kept for RecurrentPPO's signature.
        :param actions: Actions of the loss steps, row by row.
        :param lstm_states: The :class:`~sb3_memo.common.type_aliases.MemoRows` of the minibatch.
        :param episode_starts: Unused (rows start at their trial's first step or at their ``init_state``).
        :return: Values ``(N, 1)``, log-probabilities ``(N,)`` and entropy ``(N,)``.
        """
        rows = lstm_states
        trunks = []
        for i, (core, memory_in, extractor) in enumerate(self._memory_paths()):
            init = None if rows.init_state is None else rows.init_state[i]
            features = self._row_features(rows.observations, extractor)
            plans = rows.plans.setdefault(i, {})
            s = None if self.update_segment_lengths is None else self.update_segment_lengths[i]
            prefix_cache = rows.prefix_states.setdefault(i, {}) if rows.reuse_prefix and th.is_grad_enabled() else None
            trunk = self._trunk_rows(
                core, memory_in(features), rows, init, self._inner_starts(rows.observations), plans, s, prefix_cache
            )
            if self.skip_features:  # the loss steps' features, row by row as the trunk gives them
                trunk = th.cat([trunk, features[rows.loss_steps(features.shape[1])]], dim=-1)
            trunks.append(trunk)
        trunk_vf = trunks[0].detach() if self.detach_critic_memory else trunks[-1]
        latent_pi, latent_vf = self.mlp_extractor.forward_actor(trunks[0]), self.mlp_extractor.forward_critic(trunk_vf)
        distribution = self._get_action_dist_from_latent(latent_pi)
        return self.value_net(latent_vf), distribution.log_prob(actions), distribution.entropy()

    @th.no_grad()
    def states_from_rows(
        self, obs: PyTorchObs, lengths: th.Tensor, init_state: ActorCriticStates | None = None
    ) -> ActorCriticStates:
        """
        Acting states rebuilt from whole trials (the refresh): fixed ``l_seg``, as when acting.

        :param obs: ``(R, T, *obs)`` observations of each row's trial from its first step (or after ``init_state``).
        :param lengths: ``(R,)`` valid steps per row.
        :param init_state: States the rows continue from (built by acting or by this method), or ``None``.
        :return: The states after each row's last step.
        """
        self.set_training_mode(False)
        states = []
        for i, (core, memory_in, extractor) in enumerate(self._memory_paths()):
            x = memory_in(self._row_features(obs, extractor))
            inner = self._inner_starts(obs)
            init = None if init_state is None else init_state[i]
            states.append(
                core.forward_trials(
                    x,
                    lengths,
                    state=init,
                    inner_episode_starts=inner,
                    segment_length=core.config.l_seg,
                    return_state=True,
                )[1]
            )
        return ActorCriticStates(states[0], states[1] if len(states) > 1 else None)


class MemoActorCriticCnnPolicy(MemoActorCriticPolicy):
    """:class:`MemoActorCriticPolicy` with SB3's ``NatureCNN`` per-step extractor, for image observations."""

    def __init__(self, *args, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN, **kwargs) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class MultiInputMemoActorCriticPolicy(MemoActorCriticPolicy):
    """:class:`MemoActorCriticPolicy` with SB3's ``CombinedExtractor``, for Dict observations."""

    def __init__(self, *args, features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor, **kwargs) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)

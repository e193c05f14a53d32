"""Trials for in-context RL: :class:`TrialWrapper` chains episodes of one task, :func:`make_trial_vec_env` vectorises it."""

import functools
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

FEATURE_KEYS = ("prev_action", "prev_reward", "episode_start", "time")


class ActionEncoder:
    """
    Encodes an action as a flat ``float32`` vector for the previous-action feature.

    - ``Discrete(n)``: one-hot of size ``n``.
    - ``Box``: the raw action, flattened.
    - ``MultiDiscrete(nvec)``: one one-hot per component, concatenated (size ``sum(nvec)``).
    - ``MultiBinary(n)``: each bit as ``-1`` / ``+1``, so that the all-zeros "no action yet" vector is distinct.

    Before the first action of a trial the feature is all zeros.

    :param action_space: the inner env's action space
    """

    def __init__(self, action_space: spaces.Space):
        if isinstance(action_space, spaces.Discrete):
            self.size = int(action_space.n)
            self.low, self.high = np.zeros(self.size), np.ones(self.size)
        elif isinstance(action_space, spaces.Box):
            self.size = int(np.prod(action_space.shape))
            self.low, self.high = action_space.low.ravel(), action_space.high.ravel()
        elif isinstance(action_space, spaces.MultiDiscrete):
            nvec = action_space.nvec.ravel()
            self.size = int(nvec.sum())
            self._offsets = np.concatenate([[0], np.cumsum(nvec)[:-1]]) - action_space.start.ravel()
            self.low, self.high = np.zeros(self.size), np.ones(self.size)
        elif isinstance(action_space, spaces.MultiBinary):
            self.size = int(np.prod(action_space.shape))
            self.low, self.high = -np.ones(self.size), np.ones(self.size)
        else:
            raise ValueError(
                f"no previous-action encoding for {action_space}; pass prev_action=False to TrialWrapper, "
                "or use a Discrete, Box, MultiDiscrete or MultiBinary action space"
            )
        self.space = action_space
        self.zeros = np.zeros(self.size, dtype=np.float32)

    def __call__(self, action: Any) -> np.ndarray:
        space = self.space
        if isinstance(space, spaces.Discrete):
            encoded = np.zeros(self.size, dtype=np.float32)
            encoded[int(action) - int(space.start)] = 1.0
            return encoded
        if isinstance(space, spaces.Box):
            return np.asarray(action, dtype=np.float32).reshape(self.size)
        if isinstance(space, spaces.MultiDiscrete):
            encoded = np.zeros(self.size, dtype=np.float32)
            encoded[self._offsets + np.asarray(action).ravel()] = 1.0
            return encoded
        return np.asarray(action, dtype=np.float32).reshape(self.size) * 2.0 - 1.0


class TrialWrapper(gym.Wrapper):
    """
    Chains episodes of one task into one trial, the memory-bearing sequence of in-context RL.

    **Resets.** ``reset()`` starts a trial: the inner env gets ``reset(options={"new_task": True})`` (merged with
    any ``options`` passed to ``reset``; pass ``{"new_task": False}`` to replay the current task). When an inner
    episode ends mid-trial, the inner env gets ``reset(options={"new_task": False})`` and the trial goes on from
    the new episode's first observation: the agent never sees an inner terminal observation (as in AMAGO). Envs
    that ignore ``options`` still work; each of their episodes is then a new task.

    **Trial end.** After ``trial_steps`` steps or after ``trial_episodes`` inner episodes (give exactly one). The
    last observation is the one the agent would continue from (a fresh episode's first observation if an inner
    episode ended on the last step), and the end is reported as

    - ``terminated`` when ``time_feature=True``: the trial is then a finite-horizon task whose clock the agent
      sees, so the state at ``t = T`` is truly terminal and value bootstrapping past it would be wrong;
    - ``truncated`` otherwise: the agent cannot tell the end is near, so for it the trial is cut off by a time
      limit, and SB3 bootstraps the value of the last observation (as for ``TimeLimit``), keeping the value
      function a function of what the agent sees.

    **In-band features**, each switchable (the agent sees rewards and episode boundaries through them):

    - ``prev_action``: the previous action, encoded by :class:`ActionEncoder` (one-hot for ``Discrete``, raw for
      ``Box``, concatenated one-hots for ``MultiDiscrete``, ``+-1`` bits for ``MultiBinary``); zeros at the trial start;
    - ``prev_reward``: the previous reward; ``0`` at the trial start;
    - ``episode_start``: ``1.0`` on the first observation of every inner episode (the trial's first included);
    - ``time`` (off by default): trial progress, ``t / trial_steps`` or ``episodes done / trial_episodes``.

    Previous action and reward carry across inner episode boundaries: the first observation of episode ``k + 1``
    shows the last action and reward of episode ``k``, which is how the agent learns whether it succeeded.

    **Observation.** A ``Dict`` with the inner observation under ``obs_key`` (an inner ``Dict`` is merged in
    instead, since SB3 does not support nested dicts) plus one ``Box`` per enabled feature under the names above.
    With ``flatten=True`` and a ``Box`` inner space it is one flat ``float32`` ``Box``: the flattened inner
    observation, then the enabled features in the order above.

    **Per-episode info.** On the step where an inner episode ends, ``info["inner_episode"]`` is a dict with
    ``index`` (0-based, within the trial), ``return``, ``length`` and, when the inner env's last ``info`` has them,
    the ``episode_metrics`` keys (``success``, ``spl`` by default). An episode cut off by the trial end is not
    reported. The rest of ``info`` is the inner env's step info.

    **Monitor placement.** Put SB3's ``Monitor`` *outside* this wrapper (as :func:`make_trial_vec_env` does):
    then ``rollout/ep_rew_mean`` is the mean trial return, ``ep_len_mean`` the trial length, and
    ``evaluate_policy`` counts trials. A ``Monitor`` inside would record inner episodes instead, needs
    ``allow_early_resets=True`` (a trial end resets a running episode) and makes ``evaluate_policy`` count
    inner episodes.

    :param env: the inner env
    :param trial_steps: trial length in steps
    :param trial_episodes: trial length in inner episodes
    :param prev_action: add the previous-action feature
    :param prev_reward: add the previous-reward feature
    :param episode_start: add the inner-episode-start flag
    :param time_feature: add the trial progress ``t/T`` (and report the trial end as ``terminated``)
    :param flatten: return one flat ``Box`` (needs a ``Box`` inner observation space) instead of a ``Dict``
    :param obs_key: key of the inner observation in the ``Dict`` observation
    :param episode_metrics: inner ``info`` keys copied into ``info["inner_episode"]`` when present
    :param reward_bounds: bounds of the previous-reward feature's ``Box`` (only declared, not enforced); finite
        bounds silence gymnasium's "infinite Box" warning when the env's rewards are known to be bounded
    """

    def __init__(
        self,
        env: gym.Env,
        trial_steps: int | None = None,
        trial_episodes: int | None = None,
        prev_action: bool = True,
        prev_reward: bool = True,
        episode_start: bool = True,
        time_feature: bool = False,
        flatten: bool = False,
        obs_key: str = "obs",
        episode_metrics: Sequence[str] = ("success", "spl"),
        reward_bounds: tuple[float, float] = (-np.inf, np.inf),
    ):
        super().__init__(env)
        if (trial_steps is None) == (trial_episodes is None):
            raise ValueError(
                "pass exactly one of trial_steps (trial length in steps) or trial_episodes (in episodes), "
                f"got trial_steps={trial_steps}, trial_episodes={trial_episodes}"
            )
        for name, value in (("trial_steps", trial_steps), ("trial_episodes", trial_episodes)):
            if value is not None and value < 1:
                raise ValueError(f"{name} must be a positive length, got {value}")
        self.trial_steps = trial_steps
        self.trial_episodes = trial_episodes
        self.features = {
            "prev_action": prev_action,
            "prev_reward": prev_reward,
            "episode_start": episode_start,
            "time": time_feature,
        }
        self.time_feature = time_feature
        self.flatten = flatten
        self.obs_key = obs_key
        self.episode_metrics = tuple(episode_metrics)
        self.reward_bounds = (float(reward_bounds[0]), float(reward_bounds[1]))
        self._encoder = ActionEncoder(env.action_space) if prev_action else None
        self.observation_space = self._build_observation_space(env.observation_space)

        self._trial_step = 0
        self._episode_index = 0
        self._episode_return = 0.0
        self._episode_length = 0

    def _feature_spaces(self) -> dict[str, spaces.Box]:
        bounds = {"prev_reward": self.reward_bounds, "episode_start": (0.0, 1.0), "time": (0.0, 1.0)}
        out = {}
        for key in FEATURE_KEYS:
            if not self.features[key]:
                continue
            if key == "prev_action":
                out[key] = spaces.Box(self._encoder.low.astype(np.float32), self._encoder.high.astype(np.float32))
            else:
                out[key] = spaces.Box(*bounds[key], shape=(1,), dtype=np.float32)
        return out

    def _build_observation_space(self, inner: spaces.Space) -> spaces.Space:
        features = self._feature_spaces()
        if self.flatten:
            if not isinstance(inner, spaces.Box):
                raise ValueError(f"flatten=True needs a Box observation space, got {inner}; use flatten=False for a Dict")
            lows = [inner.low.ravel().astype(np.float32)] + [f.low for f in features.values()]
            highs = [inner.high.ravel().astype(np.float32)] + [f.high for f in features.values()]
            self._inner_size = int(np.prod(inner.shape))
            return spaces.Box(np.concatenate(lows), np.concatenate(highs), dtype=np.float32)
        inner_spaces = dict(inner.spaces) if isinstance(inner, spaces.Dict) else {self.obs_key: inner}
        clash = set(inner_spaces) & set(features)
        if clash:
            raise ValueError(f"observation keys {sorted(clash)} clash with TrialWrapper features; rename them or obs_key")
        return spaces.Dict({**inner_spaces, **features})

    def _observation(self, obs: Any, prev_action: np.ndarray | None, prev_reward: float, episode_start: bool) -> Any:
        scalars = []
        if self.features["prev_reward"]:
            scalars.append(prev_reward)
        if self.features["episode_start"]:
            scalars.append(float(episode_start))
        if self.time_feature:
            if self.trial_steps is not None:
                scalars.append(self._trial_step / self.trial_steps)
            else:
                scalars.append(self._episode_index / self.trial_episodes)
        if self.flatten:
            parts = [np.asarray(obs, dtype=np.float32).reshape(self._inner_size)]
            if prev_action is not None:
                parts.append(prev_action)
            parts.append(np.array(scalars, dtype=np.float32))
            return np.concatenate(parts)
        out = dict(obs) if isinstance(obs, dict) else {self.obs_key: obs}
        if prev_action is not None:
            out["prev_action"] = prev_action
        names = [key for key in FEATURE_KEYS[1:] if self.features[key]]
        for name, value in zip(names, scalars, strict=True):
            out[name] = np.array([value], dtype=np.float32)
        return out

    def _reset_inner(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """The inner env's ``reset``, with a clear error for envs that do not follow Gymnasium's reset API."""
        try:
            result = self.env.reset(seed=seed, options=options)
        except TypeError as error:
            if "options" not in str(error) and "seed" not in str(error):
                raise
            raise ValueError(
                f"TrialWrapper resets the inner env with reset(seed=..., options={options}), but "
                f"{type(self.env.unwrapped).__name__}.reset does not accept them ({error}). Gymnasium's API is "
                "reset(self, *, seed=None, options=None) -> (obs, info): add the two keyword arguments (an env may "
                "ignore options; each episode is then a new task)."
            ) from error
        if not (isinstance(result, tuple) and len(result) == 2 and isinstance(result[1], dict)):
            raise ValueError(
                f"{type(self.env.unwrapped).__name__}.reset returned {type(result).__name__}, not (obs, info): "
                "that is the old Gym API. Return (obs, info) as Gymnasium does, or wrap the env in "
                "shimmy's GymV21CompatibilityV0."
            )
        return result

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """
        Start a trial: reset the inner env with ``{"new_task": True, **options}`` and zero the features.

        :param seed: seed forwarded to the inner env
        :param options: extra inner reset options (``{"new_task": False}`` replays the current task)
        :return: the first observation and the inner env's reset info
        """
        obs, info = self._reset_inner(seed=seed, options={"new_task": True, **(options or {})})
        self._trial_step = 0
        self._episode_index = 0
        self._episode_return = 0.0
        self._episode_length = 0
        zeros = self._encoder.zeros.copy() if self._encoder is not None else None
        return self._observation(obs, zeros, 0.0, True), info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """
        Step the inner env, soft-resetting it when its episode ends, and end the trial when it is over.

        :param action: an action of the inner env
        :return: observation, reward, terminated, truncated, info (see the class docstring)
        """
        obs, reward, terminated, truncated, info = self.env.step(action)
        reward = float(reward)
        self._trial_step += 1
        self._episode_return += reward
        self._episode_length += 1
        episode_over = terminated or truncated
        if episode_over:
            info = {**info, "inner_episode": self._episode_summary(info)}
            self._episode_index += 1
            self._episode_return = 0.0
            self._episode_length = 0
            obs, _ = self._reset_inner(options={"new_task": False})
        if self.trial_steps is not None:
            trial_over = self._trial_step >= self.trial_steps
        else:
            trial_over = self._episode_index >= self.trial_episodes
        prev_action = self._encoder(action) if self._encoder is not None else None
        observation = self._observation(obs, prev_action, reward, episode_over)
        return observation, reward, trial_over and self.time_feature, trial_over and not self.time_feature, info

    def _episode_summary(self, info: dict[str, Any]) -> dict[str, Any]:
        summary: dict[str, Any] = {
            "index": self._episode_index,
            "return": self._episode_return,
            "length": self._episode_length,
        }
        for key in self.episode_metrics:
            if key in info:
                summary[key] = info[key]
        return summary


def _make_trial_env(
    env_id: str | Callable[..., gym.Env],
    trial_kwargs: dict[str, Any],
    **env_kwargs: Any,
) -> gym.Env:
    env = gym.make(env_id, **env_kwargs) if isinstance(env_id, str) else env_id(**env_kwargs)
    layer = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, TrialWrapper):
            raise ValueError(f"{env_id} already returns a trial env; pass its single-episode env id instead")
        layer = layer.env
    return TrialWrapper(env, **trial_kwargs)


def make_trial_vec_env(
    env_id: str | Callable[..., gym.Env],
    n_envs: int = 1,
    trial_steps: int | None = None,
    trial_episodes: int | None = None,
    seed: int | None = None,
    trial_kwargs: dict[str, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    start_index: int = 0,
    monitor_dir: str | None = None,
    monitor_kwargs: dict[str, Any] | None = None,
    vec_env_cls: type[DummyVecEnv | SubprocVecEnv] | None = None,
    vec_env_kwargs: dict[str, Any] | None = None,
) -> VecEnv:
    """
    Build a ``VecEnv`` of trials: ``Monitor(TrialWrapper(gym.make(env_id)))`` per env, via SB3's ``make_vec_env``.

    ``Monitor`` sits outside the :class:`TrialWrapper`, so ``rollout/ep_rew_mean`` is the mean trial return and
    ``evaluate_policy`` counts trials; the per-episode curve comes from ``info["inner_episode"]``.

    :param env_id: a registered env id or a callable returning a single-episode env
    :param n_envs: number of envs
    :param trial_steps: trial length in steps (give this or ``trial_episodes``)
    :param trial_episodes: trial length in inner episodes
    :param seed: seed of the first env; env ``i`` gets ``seed + i``
    :param trial_kwargs: further :class:`TrialWrapper` arguments (``time_feature``, ``flatten``, ...)
    :param env_kwargs: arguments of the env constructor
    :param start_index: rank of the first env (offsets the seeds and monitor file names)
    :param monitor_dir: folder for the Monitor CSV files (``None``: none written)
    :param monitor_kwargs: further ``Monitor`` arguments
    :param vec_env_cls: ``DummyVecEnv`` (default) or ``SubprocVecEnv``
    :param vec_env_kwargs: arguments of the ``VecEnv`` constructor
    :return: the vectorised trial env
    """
    trial_kwargs = {"trial_steps": trial_steps, "trial_episodes": trial_episodes, **(trial_kwargs or {})}
    # Fail here, in the caller's process, rather than inside a worker.
    if (trial_kwargs["trial_steps"] is None) == (trial_kwargs["trial_episodes"] is None):
        raise ValueError("pass exactly one of trial_steps or trial_episodes to make_trial_vec_env")
    return make_vec_env(
        functools.partial(_make_trial_env, env_id, trial_kwargs),
        n_envs=n_envs,
        seed=seed,
        start_index=start_index,
        monitor_dir=monitor_dir,
        env_kwargs=env_kwargs,
        vec_env_cls=vec_env_cls,
        vec_env_kwargs=vec_env_kwargs,
        monitor_kwargs=monitor_kwargs,
    )

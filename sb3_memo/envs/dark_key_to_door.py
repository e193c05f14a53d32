"""Dark-Key-To-Door: AMAGO's dark room with a hidden key and door, the key-door task of the Memo paper."""

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_memo.envs import rendering

Cell = tuple[int, int]


class DarkKeyToDoor(gym.Env[np.ndarray, int]):
    """
    A ``size`` x ``size`` dark room (AMAGO's ``RoomKeyDoor(dark=True)``, after Algorithm Distillation).

    A task is a start cell, a key cell and a door cell, drawn independently and uniformly over the grid (so they
    may coincide). The agent sees only its own position, so it has to find the key and the door by exploring
    and, inside a trial, remember where they were.

    - Actions: ``Discrete(5)``; ``0..3`` move by ``(dx, dy)`` = ``(0, -1), (-1, 0), (0, 1), (1, 0)`` and ``4`` is a
      no-op. Moves are clipped to the grid.
    - Reward: ``+1`` the first time the agent stands on the key, ``+1`` when it stands on the door holding the key,
      which terminates the episode. Both are checked after the move, door first, so a key on the start cell is
      collected by the first action and a key sharing the door's cell pays the door one step later.
    - Observation: ``float32`` ``[x / size, y / size, has_key, t / horizon]`` (``x`` is the column, ``y`` the row);
      ``show_has_key`` and ``show_time`` drop the last two.
    - The episode is truncated after ``horizon`` steps. (AMAGO checks ``t >= H`` before incrementing ``t``, so its
      key-less episodes last ``H + 1`` steps; here they last exactly ``horizon``.)
    - ``reset(options={"new_task": False})`` keeps start, key and door and resets position, key and clock: this
      is how :class:`~sb3_memo.common.wrappers.TrialWrapper` chains episodes of one task. ``reset()`` draws a
      new task. ``info["success"]`` (door reached) is given on the last step of each episode.

    :param size: side length of the room in cells
    :param horizon: episode length cap in steps
    :param show_has_key: include the has-key flag in the observation
    :param show_time: include the episode time ``t / horizon`` in the observation
    :param render_mode: ``None`` or ``"rgb_array"``
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012
    MOVES: tuple[Cell, ...] = ((0, -1), (-1, 0), (0, 1), (1, 0), (0, 0))

    def __init__(
        self,
        size: int = 9,
        horizon: int = 50,
        show_has_key: bool = True,
        show_time: bool = True,
        render_mode: str | None = None,
    ):
        if size < 1:
            raise ValueError(f"size must be a positive number of cells, got {size}")
        if horizon < 1:
            raise ValueError(f"horizon must be a positive number of steps, got {horizon}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.size = size
        self.horizon = horizon
        self.show_has_key = show_has_key
        self.show_time = show_time
        self.render_mode = render_mode
        self.action_space = spaces.Discrete(len(self.MOVES))
        n_features = 2 + int(show_has_key) + int(show_time)
        self.observation_space = spaces.Box(0.0, 1.0, shape=(n_features,), dtype=np.float32)
        self.start: Cell | None = None
        self.key: Cell | None = None
        self.door: Cell | None = None
        self._pos: Cell = (0, 0)
        self._has_key = False
        self._t = 0

    @property
    def position(self) -> Cell:
        """The agent's ``(x, y)`` cell."""
        return self._pos

    @property
    def has_key(self) -> bool:
        """Whether the agent holds the key in this episode."""
        return self._has_key

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """
        Start an episode: a new task unless ``options={"new_task": False}``.

        :param seed: seed of the env's random generator
        :param options: reset options
        :return: the first observation and an info dict
        """
        super().reset(seed=seed)
        new_task = True if options is None else bool(options.get("new_task", True))
        if new_task or self.start is None:
            x0, y0, xk, yk, xd, yd = (int(v) for v in self.np_random.integers(0, self.size, size=6))
            self.start, self.key, self.door = (x0, y0), (xk, yk), (xd, yd)
        self._pos = self.start
        self._has_key = False
        self._t = 0
        return self._obs(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """
        Advance one step.

        :param action: an action in ``0..4``
        :return: observation, reward, terminated, truncated, info
        """
        if self.start is None:
            raise RuntimeError("call reset() before step()")
        a = int(action)
        if not 0 <= a < len(self.MOVES):
            raise ValueError(f"action must be in 0..{len(self.MOVES) - 1}, got {action}")
        dx, dy = self.MOVES[a]
        last = self.size - 1
        self._pos = (min(max(self._pos[0] + dx, 0), last), min(max(self._pos[1] + dy, 0), last))
        self._t += 1
        reward, terminated = 0.0, False
        if self._has_key and self._pos == self.door:
            reward, terminated = 1.0, True
        elif not self._has_key and self._pos == self.key:
            reward, self._has_key = 1.0, True
        truncated = not terminated and self._t >= self.horizon
        info = {"success": terminated} if terminated or truncated else {}
        return self._obs(), reward, terminated, truncated, info

    def _obs(self) -> np.ndarray:
        features = [self._pos[0] / self.size, self._pos[1] / self.size]
        if self.show_has_key:
            features.append(float(self._has_key))
        if self.show_time:
            features.append(self._t / self.horizon)
        return np.array(features, dtype=np.float32)

    def render(self) -> np.ndarray | None:
        """Top-down frame: start (pale), key (yellow, until picked up), door (brown) and the agent (blue)."""
        if self.render_mode != "rgb_array" or self.start is None:
            return None
        cell_px = max(4, 160 // self.size)
        cells = np.empty((self.size, self.size, 3), dtype=np.uint8)
        cells[:] = rendering.FLOOR
        frame = rendering.upscale(cells, cell_px)
        rendering.grid_lines(frame, cell_px)
        # Cells are indexed (x, y) = (column, row); later paints sit on top when cells coincide.
        rendering.inset(frame, self.start[1], self.start[0], cell_px, rendering.START, 0.0)
        rendering.inset(frame, self.door[1], self.door[0], cell_px, rendering.DOOR, 0.1)
        if not self._has_key:
            rendering.inset(frame, self.key[1], self.key[0], cell_px, rendering.KEY, 0.25)
        rendering.inset(frame, self._pos[1], self._pos[0], cell_px, rendering.AGENT, 0.33)
        return frame


def make_dark_key_to_door_trial(
    trial_steps: int | None = None,
    trial_episodes: int | None = None,
    time_feature: bool = True,
    flatten: bool = True,
    prev_action: bool = True,
    prev_reward: bool = True,
    episode_start: bool = True,
    **env_kwargs: Any,
) -> gym.Env:
    """
    The paper's key-door task: :class:`DarkKeyToDoor` in a 500-step :class:`~sb3_memo.common.wrappers.TrialWrapper`.

    The defaults match AMAGO's per-step input (reset flag, previous reward, one-hot previous action and trial time
    ``t/T``, concatenated onto the observation), so ``gym.make("sb3_memo/DarkKeyToDoorTrial-v0")`` is the task.

    :param trial_steps: trial length in steps; 500 when neither this nor ``trial_episodes`` is given
    :param trial_episodes: trial length in episodes instead of steps
    :param time_feature: append ``t/T``; the trial end is then reported as ``terminated``
    :param flatten: return one flat ``Box`` instead of a ``Dict``
    :param prev_action: add the previous-action feature to every observation
    :param prev_reward: add the previous-reward feature (``False``: the policy sees no reward, only its critic learns
        from it)
    :param episode_start: add the inner-episode-start flag
    :param env_kwargs: forwarded to :class:`DarkKeyToDoor` (``size``, ``horizon``, ``render_mode``, ...)
    :return: the wrapped env
    """
    # Imported here so that importing sb3_memo.envs (which registers the ids) stays cheap.
    from sb3_memo.common.wrappers import TrialWrapper

    if trial_steps is None and trial_episodes is None:
        trial_steps = 500
    return TrialWrapper(
        DarkKeyToDoor(**env_kwargs),
        trial_steps=trial_steps,
        trial_episodes=trial_episodes,
        time_feature=time_feature,
        flatten=flatten,
        prev_action=prev_action,
        prev_reward=prev_reward,
        episode_start=episode_start,
        reward_bounds=(0.0, 1.0),
    )

"""Passive T-Maze (Ni et al., 2023, as in AMAGO's ``TMazeAltPassive``): remember one bit for a whole corridor."""

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_memo.envs import rendering

MODES = ("auto", "ni2023")


class TMaze(gym.Env[np.ndarray, int]):
    """
    A corridor of ``corridor_length`` cells ending in a T junction; the goal side is shown only at step 0.

    The agent starts at ``x = 0`` and sees ``[0, goal_y]`` with ``goal_y`` in ``{-1, +1}``. Then it sees ``[0, 0]``
    in the corridor and ``[1, y]`` at the junction (``y = 0``) or in a goal cell (``y = +-1``); its position along
    the corridor is never shown (AMAGO's ``ambiguous_position``). Every episode lasts ``corridor_length + 1``
    steps and ends (``terminated``) with reward ``1`` if the agent is in the goal cell on the clue's side, else
    ``0``, so a policy without memory earns ``0.5`` in expectation and a perfect memory earns ``1``.

    Modes:

    - ``"auto"`` (default, pure memory, the paper's "only forward actions"): the corridor advances by itself,
      the action is ignored until the junction, and there ``Discrete(2)`` picks ``0`` = up (``y = +1``) or
      ``1`` = down (``y = -1``). A random junction choice earns exactly ``0.5`` in expectation.
    - ``"ni2023"``: free ``Discrete(4)`` moves ``0`` = right, ``1`` = up, ``2`` = left, ``3`` = down; moves into
      walls leave the agent in place. Every non-right action before the last step costs ``-1 / corridor_length``
      (AMAGO's ``TMazeAlt`` penalty), so the optimum is ``corridor_length`` rights, then up or down: return 1.

    ``info["success"]`` is given on the last step. The clue is redrawn at every ``reset`` (the env has no task
    to keep, so ``options={"new_task": False}`` changes nothing).

    :param corridor_length: number of steps between the clue and the junction (the paper's appendix uses 2000)
    :param mode: ``"auto"`` or ``"ni2023"``
    :param render_mode: ``None`` or ``"rgb_array"``
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012
    # (dx, dy) for the ni2023 actions right, up, left, down.
    MOVES: tuple[tuple[int, int], ...] = ((1, 0), (0, 1), (-1, 0), (0, -1))

    def __init__(self, corridor_length: int = 10, mode: str = "auto", render_mode: str | None = None):
        if corridor_length < 1:
            raise ValueError(f"corridor_length must be a positive number of cells, got {corridor_length}")
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; use one of {MODES}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.corridor_length = corridor_length
        self.mode = mode
        self.render_mode = render_mode
        self.penalty = -1.0 / corridor_length
        self.action_space = spaces.Discrete(2 if mode == "auto" else 4)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.goal_y = 1
        self._x = 0
        self._y = 0
        self._t = 0

    @property
    def episode_length(self) -> int:
        """Steps per episode: ``corridor_length + 1``."""
        return self.corridor_length + 1

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """
        Start an episode: a new clue (``options`` are ignored).

        :param seed: seed of the env's random generator
        :param options: reset options
        :return: the first observation and an info dict
        """
        super().reset(seed=seed)
        self.goal_y = 1 if self.np_random.integers(2) == 0 else -1
        self._x = self._y = self._t = 0
        return self._obs(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """
        Advance one step.

        :param action: an action of ``action_space``
        :return: observation, reward, terminated, truncated, info
        """
        a = int(action)
        if not 0 <= a < self.action_space.n:
            raise ValueError(f"action must be in 0..{self.action_space.n - 1}, got {action}")
        self._t += 1
        done = self._t >= self.episode_length
        if self.mode == "auto":
            reward = self._step_auto(a, done)
        else:
            reward = self._step_free(a, done)
        info = {"success": self._y == self.goal_y} if done else {}
        return self._obs(), reward, done, False, info

    def _step_auto(self, action: int, done: bool) -> float:
        if not done:
            self._x += 1
            return 0.0
        self._y = 1 if action == 0 else -1
        return float(self._y == self.goal_y)

    def _step_free(self, action: int, done: bool) -> float:
        dx, dy = self.MOVES[action]
        x, y = self._x + dx, self._y + dy
        # Open cells: the corridor row y = 0 for x in [0, L], and the two goal cells above and below x = L.
        if (y == 0 and 0 <= x <= self.corridor_length) or (x == self.corridor_length and abs(y) == 1):
            self._x, self._y = x, y
        if done:
            return float(self._y == self.goal_y)
        return self.penalty if action != 0 else 0.0

    def _obs(self) -> np.ndarray:
        if self._x >= self.corridor_length:
            return np.array([1.0, self._y], dtype=np.float32)
        return np.array([0.0, self.goal_y if self._t == 0 else 0.0], dtype=np.float32)

    def render(self) -> np.ndarray | None:
        """Side view: clue cell (purple), corridor, goal cells (green on the clue's side, red on the other), agent."""
        if self.render_mode != "rgb_array":
            return None
        n_cols = self.corridor_length + 1
        cell_px = int(np.clip(640 // n_cols, 1, 24))
        cells = np.empty((3, n_cols, 3), dtype=np.uint8)
        cells[:] = rendering.WALL
        cells[1, :] = rendering.FLOOR
        cells[1, 0] = rendering.CLUE
        # Row 0 is y = +1 (up), row 2 is y = -1 (down).
        cells[1 - self.goal_y, -1] = rendering.GOOD
        cells[1 + self.goal_y, -1] = rendering.BAD
        frame = rendering.upscale(cells, cell_px)
        rendering.inset(frame, 1 - self._y, self._x, cell_px, rendering.AGENT, 0.2 if cell_px >= 5 else 0.0)
        return frame

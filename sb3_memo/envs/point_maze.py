"""Multi-goal PointMaze: the Memo paper's object navigation (ExtObjNav) at CPU scale, on gymnasium-robotics' PointMaze."""

import math
import os
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium_robotics.envs.maze import maps
from gymnasium_robotics.envs.maze.point_maze import PointMazeEnv

from sb3_memo.envs import rendering
from sb3_memo.envs.maze_utils import Cell, bfs_distances, downhill_neighbour, free_mask, spl

MAZES: dict[str, list[list[int | str]]] = {
    "open": maps.OPEN,
    "umaze": maps.U_MAZE,
    "medium": maps.MEDIUM_MAZE,
    "large": maps.LARGE_MAZE,
}
ACTION_TYPES = ("discrete", "continuous")
# PointEnv clips the ball's velocity to this before every step, so it is also the observation's velocity scale.
MAX_SPEED = 5.0
# Discrete actions as (force_x, force_y), in the order of DarkKeyToDoor's moves, then a no-op.
DISCRETE_FORCES = np.array([[0.0, -1.0], [-1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 0.0]])


class MultiGoalPointMaze(gym.Env[np.ndarray, Any]):
    """
    Find hidden objects in a MuJoCo point-mass maze, again and again: a trial is several episodes of one layout.

    A *task* places ``n_objects`` objects at distinct random free cells (at the cell centres). Each *episode* spawns
    the ball at a random free cell other than the target's (plus uniform noise of ``position_noise`` cells) and
    names one target object. The objects' positions are never observed: the agent sees an object only while it is
    within ``sensing_radius`` of it (walls do not occlude), so to go straight to a target it has to remember where
    it saw it, possibly in an earlier episode of the trial. ``reset(options={"new_task": False})`` keeps the layout.

    The dynamics are gymnasium-robotics' ``PointMazeEnv`` (``dt = 0.01`` s, force-actuated ball, speed clipped to
    5 m/s, 1 m cells); each step runs the same velocity clip and ``mj_step`` as its ``PointEnv.step``, minus a
    redundant ``mj_forward``, directly on its MuJoCo model.

    - Actions: ``"discrete"`` (default) ``Discrete(5)``: full force along ``(0, -1), (-1, 0), (0, 1), (1, 0)``
      (``x, y``), then a no-op; ``"continuous"``: the native ``Box(-1, 1, (2,))`` force.
    - Observation, flat ``float32`` of size ``4 + 4 * n_objects``: ball position ``x, y`` divided by the maze's
      half extents (relative to the spawn point when ``relative_position``), velocity divided by 5, the target's
      one-hot id (``n_objects``), then per object id ``k``: ``[seen_k, dx_k / R, dy_k / R]`` with ``R`` the sensing
      radius and ``(dx, dy)`` the object's offset from the ball, all zeros when it is out of range.
    - Reward: ``-slack_penalty`` per step, ``+ geodesic_shaping * (d_prev - d)`` with ``d`` an approximate geodesic
      distance to the target (BFS cells plus the straight-line distance to the next cell on the BFS path), and
      ``+ success_bonus`` on success, which terminates the episode. Defaults are the paper's (2, 0.003, 1).
      With ``sighted_shaping``, the progress term is paid only once the target has been within the sensing radius
      since the task began (in this episode or an earlier one of the trial), so the shaped reward never points to
      an object the agent has had no way to see. ``env.sighted`` holds the per-object flags; a new layout clears them.
    - The episode is truncated after ``horizon`` steps.
    - ``info["success"]`` on every step; at the episode end also ``info["spl"]``, ``info["path_length"]`` (``L``,
      metres travelled) and ``info["shortest_path_length"]`` (``L*``: the BFS geodesic ``d`` above from the spawn
      point, minus ``success_radius`` since the episode ends on entering it), with ``spl = success * L* / max(L, L*)``.

    Reset options (all optional): ``new_task`` (bool, default ``True``), ``object_cells`` (``n_objects`` distinct free
    ``(row, col)`` cells, forcing that layout), ``target`` (object id) and ``spawn_cell`` (``(row, col)``).

    :param maze_map: a gymnasium-robotics map (list of rows, ``1`` = wall) or a name: ``"open"``, ``"umaze"``,
        ``"medium"`` or ``"large"``; ``"g"``, ``"r"`` and ``"c"`` cells count as free
    :param n_objects: number of objects ``K`` per task
    :param action_type: ``"discrete"`` or ``"continuous"``
    :param horizon: episode length cap in steps
    :param sensing_radius: distance (m) within which an object is observed
    :param success_radius: distance (m) to the target that counts as reaching it
    :param success_bonus: reward for reaching the target
    :param slack_penalty: reward subtracted on every step
    :param geodesic_shaping: coefficient of the geodesic-progress reward; ``0`` turns shaping off
    :param sighted_shaping: pay the geodesic progress only towards a target sensed earlier in the task. The paper
        shapes towards every target (``False``); with it, progress towards an unseen object is not rewarded, so
        waiting where the targets are nearest on average earns nothing, while searching and remembering do
    :param position_noise: spawn noise, uniform in ``+-position_noise`` cells on each axis
    :param relative_position: observe the position relative to the episode's spawn point (odometry, as the
        paper's GPS) instead of in the maze frame
    :param render_mode: ``None`` or ``"rgb_array"`` (a numpy top-down view, no OpenGL needed)
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 100}  # noqa: RUF012

    def __init__(
        self,
        maze_map: str | Sequence[Sequence[int | str]] = "medium",
        n_objects: int = 3,
        action_type: str = "discrete",
        horizon: int = 500,
        sensing_radius: float = 1.5,
        success_radius: float = 0.45,
        success_bonus: float = 2.0,
        slack_penalty: float = 0.003,
        geodesic_shaping: float = 1.0,
        sighted_shaping: bool = False,
        position_noise: float = 0.25,
        relative_position: bool = False,
        render_mode: str | None = None,
    ):
        grid = self._validate(maze_map, n_objects, action_type, horizon, sensing_radius, success_radius, position_noise)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.free = free_mask(grid)
        self.free_cells: list[Cell] = [(int(r), int(c)) for r, c in zip(*np.nonzero(self.free), strict=True)]
        self.n_objects = n_objects
        self.action_type = action_type
        self.horizon = horizon
        self.sensing_radius = float(sensing_radius)
        self.success_radius = float(success_radius)
        self.success_bonus = float(success_bonus)
        self.slack_penalty = float(slack_penalty)
        self.geodesic_shaping = float(geodesic_shaping)
        self.sighted_shaping = bool(sighted_shaping)
        self.position_noise = float(position_noise)
        self.relative_position = relative_position
        self.render_mode = render_mode

        # Only the maze and the physics of PointMazeEnv are used; its goal logic is replaced by the objects.
        core = PointMazeEnv(maze_map=[[1 if v == 1 else 0 for v in row] for row in grid], continuing_task=True)
        # The model is compiled; the temporary MJCF file make_maze wrote to /tmp is not needed any more.
        if os.path.exists(core.tmp_xml_file_path):
            os.remove(core.tmp_xml_file_path)
        self._core = core
        self._model = core.point_env.model
        self._data = core.point_env.data
        self.maze = core.maze
        self.cell_size = float(self.maze.maze_size_scaling)
        self._half_extent = (self.maze.x_map_center, self.maze.y_map_center)

        self.action_space = spaces.Discrete(5) if action_type == "discrete" else spaces.Box(-1.0, 1.0, (2,), np.float32)
        pos_bound = 2.0 if relative_position else 1.0
        low = np.concatenate([[-pos_bound] * 2, [-1.0] * 2, np.zeros(n_objects), np.tile([0.0, -1.0, -1.0], n_objects)])
        high = np.concatenate([[pos_bound] * 2, [1.0] * 2, np.ones(n_objects), np.ones(3 * n_objects)])
        self.observation_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)

        self.object_cells: list[Cell] | None = None
        self.object_xy = np.zeros((n_objects, 2))
        # Which objects have been within the sensing radius since the layout was placed.
        self.sighted = np.zeros(n_objects, dtype=bool)
        self._in_range = np.zeros(n_objects, dtype=bool)
        self._offsets = np.zeros((n_objects, 2))
        self.target = 0
        self.spawn_cell: Cell = self.free_cells[0]
        # Per target cell: BFS distances and, per cell, the centre of the next cell towards the target (lists for speed).
        self._geodesic_maps: dict[Cell, tuple[list[list[int]], list[list[tuple[float, float]]]]] = {}
        self._episode_state_defaults()

    @staticmethod
    def _validate(
        maze_map: str | Sequence[Sequence[int | str]],
        n_objects: int,
        action_type: str,
        horizon: int,
        sensing_radius: float,
        success_radius: float,
        position_noise: float,
    ) -> list[list[int | str]]:
        if isinstance(maze_map, str):
            if maze_map not in MAZES:
                raise ValueError(f"unknown maze_map {maze_map!r}; use one of {tuple(MAZES)} or a list of rows")
            maze_map = MAZES[maze_map]
        grid = [list(row) for row in maze_map]
        free = free_mask(grid)
        n_free = int(free.sum())
        if n_free < 2:
            raise ValueError(f"maze_map needs at least 2 free cells, it has {n_free}")
        first = tuple(int(v) for v in np.argwhere(free)[0])
        if int((bfs_distances(free, first) >= 0).sum()) != n_free:
            raise ValueError("maze_map has free cells that cannot reach each other; wall them off or connect them")
        if not 1 <= n_objects <= n_free:
            raise ValueError(f"n_objects must be in 1..{n_free} (the free cells of this maze_map), got {n_objects}")
        if action_type not in ACTION_TYPES:
            raise ValueError(f"unknown action_type {action_type!r}; use one of {ACTION_TYPES}")
        if horizon < 1:
            raise ValueError(f"horizon must be a positive number of steps, got {horizon}")
        if sensing_radius <= 0 or success_radius <= 0:
            raise ValueError(f"sensing_radius and success_radius must be positive, got {sensing_radius}, {success_radius}")
        if not 0 <= position_noise < 0.5:
            raise ValueError(f"position_noise must be in [0, 0.5) cells so spawns stay in their cell, got {position_noise}")
        return grid

    def _episode_state_defaults(self) -> None:
        self._t = 0
        self._xy = (0.0, 0.0)
        self._spawn_xy = (0.0, 0.0)
        self._cell = self.spawn_cell
        self._path_length = 0.0
        self._shortest = 0.0
        self._geodesic = 0.0
        self._target_xy = (0.0, 0.0)

    # ----- geometry -----------------------------------------------------------------------------------------------

    def cell_xy(self, cell: Cell) -> tuple[float, float]:
        """
        Centre of a cell in the MuJoCo frame.

        :param cell: ``(row, col)``
        :return: ``(x, y)`` in metres
        """
        x, y = self.maze.cell_rowcol_to_xy(np.asarray(cell))
        return float(x), float(y)

    def xy_cell(self, x: float, y: float) -> Cell:
        """
        The cell containing a point of the MuJoCo frame.

        :param x: x in metres
        :param y: y in metres
        :return: ``(row, col)``
        """
        return (
            math.floor((self._half_extent[1] - y) / self.cell_size),
            math.floor((x + self._half_extent[0]) / self.cell_size),
        )

    @property
    def agent_xy(self) -> tuple[float, float]:
        """The ball's position ``(x, y)`` in the MuJoCo frame."""
        return self._xy

    @property
    def target_cell(self) -> Cell:
        """The cell of the current target object."""
        if self.object_cells is None:
            raise RuntimeError("call reset() first")
        return self.object_cells[self.target]

    def _geodesic_map(self, target: Cell) -> tuple[list[list[int]], list[list[tuple[float, float]]]]:
        if target not in self._geodesic_maps:
            dist = bfs_distances(self.free, target)
            nxt = [[(0.0, 0.0)] * dist.shape[1] for _ in range(dist.shape[0])]
            for cell in self.free_cells:
                if cell != target:
                    nxt[cell[0]][cell[1]] = self.cell_xy(downhill_neighbour(dist, cell))
            self._geodesic_maps[target] = (dist.tolist(), nxt)
        return self._geodesic_maps[target]

    def geodesic_distance(self, x: float, y: float) -> float:
        """
        Approximate shortest in-maze distance from a point to the current target.

        It is ``(D - 1) * cell_size`` plus the straight line to the centre of the next cell on a BFS path, where
        ``D`` is the BFS distance of the point's cell; in the target's cell it is the straight line to the target.

        :param x: x in metres
        :param y: y in metres
        :return: distance in metres
        """
        row, col = self.xy_cell(x, y)
        if not (0 <= row < self.free.shape[0] and 0 <= col < self.free.shape[1] and self.free[row, col]):
            # Contact margins can push the ball's centre a hair past a wall face; keep its last free cell.
            row, col = self._cell
        self._cell = (row, col)
        dist, nxt = self._geodesic_map(self.target_cell)
        steps = dist[row][col]
        if steps == 0:
            return math.hypot(x - self._target_xy[0], y - self._target_xy[1])
        nx, ny = nxt[row][col]
        return (steps - 1) * self.cell_size + math.hypot(x - nx, y - ny)

    # ----- gymnasium API ------------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """
        Start an episode: see the class docstring for ``options``.

        :param seed: seed of the env's random generator
        :param options: reset options
        :return: the first observation and an info dict
        """
        super().reset(seed=seed)
        options = options or {}
        if "object_cells" in options:
            self._set_layout(options["object_cells"])
        elif options.get("new_task", True) or self.object_cells is None:
            picks = self.np_random.choice(len(self.free_cells), size=self.n_objects, replace=False)
            self._set_layout([self.free_cells[i] for i in picks])
        self.target = int(options["target"]) if "target" in options else int(self.np_random.integers(self.n_objects))
        if not 0 <= self.target < self.n_objects:
            raise ValueError(f"target must be an object id in 0..{self.n_objects - 1}, got {self.target}")
        self.spawn_cell = self._pick_spawn(options.get("spawn_cell"))

        noise = self.np_random.uniform(-self.position_noise, self.position_noise, size=2) * self.cell_size
        cx, cy = self.cell_xy(self.spawn_cell)
        self._xy = self._spawn_xy = (cx + float(noise[0]), cy + float(noise[1]))
        mujoco.mj_resetData(self._model, self._data)
        self._data.qpos[:] = self._xy
        mujoco.mj_forward(self._model, self._data)

        self._t = 0
        self._cell = self.spawn_cell
        self._path_length = 0.0
        self._target_xy = (float(self.object_xy[self.target, 0]), float(self.object_xy[self.target, 1]))
        self._geodesic = self.geodesic_distance(*self._xy)
        # The episode succeeds on entering the success radius, so that much of the geodesic need not be travelled.
        self._shortest = max(self._geodesic - self.success_radius, 0.0)
        self._sense()
        return self._obs(), {"success": False}

    def _set_layout(self, cells: Sequence[Sequence[int]]) -> None:
        layout = [(int(r), int(c)) for r, c in cells]
        if len(layout) != self.n_objects or len(set(layout)) != self.n_objects:
            raise ValueError(f"object_cells must be {self.n_objects} distinct (row, col) cells, got {layout}")
        for cell in layout:
            self._check_free(cell, "object_cells")
        self.object_cells = layout
        self.object_xy = np.array([self.cell_xy(cell) for cell in layout])
        self.sighted[:] = False

    def _pick_spawn(self, spawn_cell: Sequence[int] | None) -> Cell:
        if spawn_cell is not None:
            cell = (int(spawn_cell[0]), int(spawn_cell[1]))
            self._check_free(cell, "spawn_cell")
            if cell == self.target_cell:
                raise ValueError(f"spawn_cell {cell} is the target's cell; pick another free cell")
            return cell
        candidates = [cell for cell in self.free_cells if cell != self.target_cell]
        return candidates[int(self.np_random.integers(len(candidates)))]

    def _check_free(self, cell: Cell, name: str) -> None:
        rows, cols = self.free.shape
        if not (0 <= cell[0] < rows and 0 <= cell[1] < cols and self.free[cell]):
            raise ValueError(f"{name} cell {cell} is not a free cell of the maze; free cells are {self.free_cells}")

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """
        Advance one step.

        :param action: an action of ``action_space``
        :return: observation, reward, terminated, truncated, info
        """
        if self.object_cells is None:
            raise RuntimeError("call reset() before step()")
        if self.action_type == "discrete":
            a = int(action)
            if not 0 <= a < len(DISCRETE_FORCES):
                raise ValueError(f"action must be in 0..{len(DISCRETE_FORCES) - 1}, got {action}")
            force = DISCRETE_FORCES[a]
        else:
            force = np.minimum(np.maximum(action, -1.0), 1.0)
        data = self._data
        # PointEnv.step: clip the velocity, apply the force, advance the physics one step. (np.clip's Python
        # dispatch costs more than the whole check on two numbers, hence the comparisons.)
        vx, vy = data.qvel
        if not (-MAX_SPEED <= vx <= MAX_SPEED and -MAX_SPEED <= vy <= MAX_SPEED):
            np.clip(data.qvel, -MAX_SPEED, MAX_SPEED, out=data.qvel)
        data.ctrl[:] = force
        mujoco.mj_step(self._model, data)

        x, y = float(data.qpos[0]), float(data.qpos[1])
        self._path_length += math.hypot(x - self._xy[0], y - self._xy[1])
        self._xy = (x, y)
        self._t += 1
        success = math.hypot(x - self._target_xy[0], y - self._target_xy[1]) <= self.success_radius
        geodesic = self.geodesic_distance(x, y)
        # Progress counts from the step after the first sighting, so the term telescopes to the distance then left.
        shaped = not self.sighted_shaping or self.sighted[self.target]
        reward = (self.geodesic_shaping * (self._geodesic - geodesic) if shaped else 0.0) - self.slack_penalty
        self._geodesic = geodesic
        self._sense()
        if success:
            reward += self.success_bonus
        truncated = not success and self._t >= self.horizon
        info: dict[str, Any] = {"success": success}
        if success or truncated:
            info["spl"] = spl(success, self._shortest, self._path_length)
            info["path_length"] = self._path_length
            info["shortest_path_length"] = self._shortest
        return self._obs(), reward, success, truncated, info

    def _sense(self) -> None:
        self._offsets = (self.object_xy - self._xy) / self.sensing_radius
        self._in_range = (self._offsets * self._offsets).sum(axis=1) <= 1.0
        self.sighted |= self._in_range

    def _obs(self) -> np.ndarray:
        k = self.n_objects
        x, y = self._xy
        obs = np.zeros(4 + 4 * k, dtype=np.float32)
        if self.relative_position:
            obs[0:2] = ((x - self._spawn_xy[0]) / self._half_extent[0], (y - self._spawn_xy[1]) / self._half_extent[1])
        else:
            obs[0:2] = (x / self._half_extent[0], y / self._half_extent[1])
        vx, vy = self._data.qvel
        obs[2] = min(max(vx, -MAX_SPEED), MAX_SPEED) / MAX_SPEED
        obs[3] = min(max(vy, -MAX_SPEED), MAX_SPEED) / MAX_SPEED
        obs[4 + self.target] = 1.0
        seen = self._in_range
        sightings = obs[4 + k :].reshape(k, 3)
        sightings[seen, 0] = 1.0
        sightings[seen, 1:] = self._offsets[seen]
        return obs

    def render(self) -> np.ndarray | None:
        """Top-down numpy frame: walls, objects (the target ringed by its success radius), sensing range, ball."""
        if self.render_mode != "rgb_array" or self.object_cells is None:
            return None
        cell_px = 32
        cells = np.where(self.free[..., None], np.uint8(rendering.FLOOR), np.uint8(rendering.WALL)).astype(np.uint8)
        frame = rendering.upscale(cells, cell_px)
        scale = cell_px / self.cell_size

        def to_px(x: float, y: float) -> tuple[float, float]:
            return (self._half_extent[1] - y) * scale, (x + self._half_extent[0]) * scale

        for k, (ox, oy) in enumerate(self.object_xy):
            colour = rendering.PALETTE[k % len(rendering.PALETTE)]
            rendering.disk(frame, to_px(ox, oy), 0.2 * scale, colour)
            if k == self.target:
                rendering.disk(frame, to_px(ox, oy), self.success_radius * scale, colour, ring=2.0)
        rendering.disk(frame, to_px(*self._xy), self.sensing_radius * scale, rendering.AGENT, ring=1.0)
        rendering.disk(frame, to_px(*self._xy), 0.12 * scale, rendering.AGENT)
        return frame

    def close(self) -> None:
        self._core.close()

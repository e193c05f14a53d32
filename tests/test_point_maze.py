"""MultiGoalPointMaze and the maze geometry it uses (BFS, shortest paths, SPL)."""

import os

import numpy as np
import pytest
from gymnasium_robotics.envs.maze.point_maze import PointMazeEnv

from sb3_memo.common.wrappers import TrialWrapper
from sb3_memo.envs.maze_utils import bfs_distances, free_mask, shortest_path, spl
from sb3_memo.envs.point_maze import DISCRETE_FORCES, MAZES, MultiGoalPointMaze

CORRIDOR = [
    [1, 1, 1, 1, 1, 1],
    [1, 0, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1],
]
# A U: the two arms are 2 cells apart as the crow flies but 6 moves apart through the maze.
U_MAZE = MAZES["umaze"]


def test_bfs_and_shortest_path_on_hand_worked_grid():
    free = free_mask(U_MAZE)
    dist = bfs_distances(free, (1, 1))
    expected = np.array(
        [
            [-1, -1, -1, -1, -1],
            [-1, 0, 1, 2, -1],
            [-1, -1, -1, 3, -1],
            [-1, 6, 5, 4, -1],
            [-1, -1, -1, -1, -1],
        ]
    )
    assert np.array_equal(dist, expected)
    assert shortest_path(free, (1, 1), (3, 1)) == [(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
    assert shortest_path(free, (2, 3), (2, 3)) == [(2, 3)]
    with pytest.raises(ValueError, match="wall"):
        bfs_distances(free, (0, 0))


def test_spl_formula():
    assert spl(True, 4.0, 4.0) == 1.0
    assert spl(True, 4.0, 8.0) == 0.5
    assert spl(True, 4.0, 3.0) == 1.0  # a path shorter than L* (cutting the radius) is capped at 1
    assert spl(False, 4.0, 4.0) == 0.0


def drive(env: MultiGoalPointMaze, policy, max_steps: int = 10_000):
    """Run one episode; return (total reward, steps, last info, path length summed here)."""
    total, travelled, steps = 0.0, 0.0, 0
    last_xy = np.array(env.agent_xy)
    while True:
        _, reward, terminated, truncated, info = env.step(policy(env))
        xy = np.array(env.agent_xy)
        travelled += float(np.linalg.norm(xy - last_xy))
        last_xy = xy
        total += reward
        steps += 1
        if terminated or truncated or steps >= max_steps:
            return total, steps, info, travelled


def test_geodesic_distance_hand_worked():
    env = MultiGoalPointMaze(maze_map="umaze", n_objects=1, position_noise=0.0)
    env.reset(seed=0, options={"object_cells": [(3, 1)], "spawn_cell": (1, 1)})
    x, y = env.cell_xy((1, 1))
    assert env.geodesic_distance(x, y) == pytest.approx(6.0)  # 6 BFS moves around the U
    # 0.3 m east of the spawn centre: 5 cells from the next BFS cell (1, 2), plus 0.7 m to its centre.
    assert env.geodesic_distance(x + 0.3, y) == pytest.approx(5.7)
    # 0.3 m north (against the wall side): the straight line to (1, 2)'s centre.
    assert env.geodesic_distance(x, y + 0.3) == pytest.approx(5.0 + np.hypot(1.0, 0.3))
    tx, ty = env.cell_xy((3, 1))
    assert env.geodesic_distance(tx + 0.2, ty - 0.1) == pytest.approx(np.hypot(0.2, 0.1))  # in the target cell


def test_spl_on_hand_worked_corridor_and_u_maze():
    env = MultiGoalPointMaze(maze_map=CORRIDOR, n_objects=1, action_type="continuous", position_noise=0.0)
    env.reset(seed=0, options={"object_cells": [(1, 4)], "spawn_cell": (1, 1)})
    _, _, info, travelled = drive(env, lambda e: np.array([1.0, 0.0], dtype=np.float32))
    # 3 cells to the target centre, minus the 0.45 success radius.
    assert info["success"] and info["shortest_path_length"] == pytest.approx(3 - 0.45)
    assert info["path_length"] == pytest.approx(travelled)
    assert travelled >= 2.55  # the ball moves along the corridor axis only
    assert info["spl"] == pytest.approx(2.55 / travelled)

    # Detour: push away from the target into the wall first, then go; SPL drops accordingly.
    env.reset(options={"new_task": False, "spawn_cell": (1, 2)})
    steps = iter(range(10_000))
    _, _, info, travelled = drive(env, lambda e: np.array([-1.0 if next(steps) < 30 else 1.0, 0.0], dtype=np.float32))
    assert info["shortest_path_length"] == pytest.approx(2 - 0.45)
    assert info["spl"] == pytest.approx(1.55 / travelled) and info["spl"] < 0.6

    u_maze = MultiGoalPointMaze(maze_map="umaze", n_objects=1, position_noise=0.0)
    u_maze.reset(seed=0, options={"object_cells": [(3, 1)], "spawn_cell": (1, 1)})
    _, _, info, _ = drive(u_maze, lambda e: 4, max_steps=u_maze.horizon)  # no-ops: never arrives
    assert info["shortest_path_length"] == pytest.approx(6 - 0.45)  # 6 BFS moves, not the 2 m straight line
    assert not info["success"] and info["spl"] == 0.0 and info["path_length"] == 0.0


def bfs_waypoint_oracle(env: MultiGoalPointMaze):
    """Steer at about 2 m/s towards the next cell on a BFS path to the target, slowing down at the last one."""
    x, y = env.agent_xy
    velocity = np.array(env.unwrapped._data.qvel)
    path = shortest_path(env.free, env.xy_cell(x, y), env.target_cell)
    waypoint = np.array(env.cell_xy(path[min(1, len(path) - 1)]))
    error = waypoint - (x, y)
    distance = float(np.linalg.norm(error))
    speed = 2.0 if len(path) > 2 else min(2.0, 3.0 * distance)
    wanted = error / max(distance, 1e-9) * speed
    if env.action_type == "continuous":
        return np.clip(2.0 * (wanted - velocity), -1.0, 1.0).astype(np.float32)
    # Full force changes the velocity by about 0.24 m/s per 0.01 s step; take the push that lands closest.
    return int(np.argmin(((velocity + 0.24 * DISCRETE_FORCES - wanted) ** 2).sum(axis=1)))


@pytest.mark.parametrize("action_type", ["discrete", "continuous"])
def test_bfs_oracle_succeeds_with_high_spl(action_type):
    env = MultiGoalPointMaze(action_type=action_type)
    results = []
    for seed in range(12):
        env.reset(seed=seed)
        total, steps, info, _ = drive(env, bfs_waypoint_oracle)
        results.append((info["success"], info["spl"]))
        # The shaping telescopes: bonus - slack per step + (geodesic at spawn - geodesic at the end).
        geodesic_end = env.geodesic_distance(*env.agent_xy)
        expected = 2.0 - 0.003 * steps + (info["shortest_path_length"] + 0.45 - geodesic_end)
        assert total == pytest.approx(expected, abs=1e-6)
    success, spls = np.array(results).T
    assert success.all()
    assert spls.mean() >= 0.8 and spls.min() >= 0.6


def test_sighted_shaping_pays_progress_only_after_the_target_was_sensed():
    env = MultiGoalPointMaze(maze_map=CORRIDOR, n_objects=2, position_noise=0.0, sighted_shaping=True)
    # Object 1 lies 3 cells east of the spawn: out of sensing range (1.5 m) at the start.
    options = {"object_cells": [(1, 2), (1, 4)], "spawn_cell": (1, 1), "target": 1}
    obs, _ = env.reset(seed=0, options=options)
    assert env.sighted.tolist() == [True, False] and obs[6] == 1.0 and obs[9] == 0.0
    total, steps, first_sight = 0.0, 0, None
    while True:
        _, reward, terminated, truncated, info = env.step(bfs_waypoint_oracle(env))
        total += reward
        steps += 1
        if first_sight is None:
            if env.sighted[1]:
                first_sight = env.geodesic_distance(*env.agent_xy)
            else:
                assert reward == pytest.approx(-0.003, abs=1e-12), "progress paid towards an unseen target"
        if terminated or truncated:
            break
    assert info["success"] and first_sight is not None and first_sight <= 1.5
    # From the first sighting on, the progress telescopes to the geodesic distance left at that step.
    expected = 2.0 - 0.003 * steps + first_sight - env.geodesic_distance(*env.agent_xy)
    assert total == pytest.approx(expected, abs=1e-6)

    # The next episode of the same task is shaped from its first step: the target was sensed earlier in the trial.
    env.reset(options={"new_task": False, "spawn_cell": (1, 1), "target": 1})
    _, reward, *_ = env.step(3)  # push east, towards the target: a little progress on top of the slack penalty
    assert reward > -0.003 + 1e-4
    # A new layout forgets the sightings.
    env.reset(options={**options, "object_cells": [(1, 3), (1, 4)]})
    assert env.sighted.tolist() == [False, False]
    _, reward, *_ = env.step(3)
    assert reward == pytest.approx(-0.003, abs=1e-12)


def test_random_policy_rarely_succeeds_and_has_low_spl():
    env = MultiGoalPointMaze(horizon=300)
    env.action_space.seed(0)
    spls = []
    for seed in range(6):
        env.reset(seed=seed)
        spls.append(drive(env, lambda e: e.action_space.sample())[2]["spl"])
    assert np.mean(spls) < 0.3


def test_layout_fixed_within_trial_target_and_spawn_vary():
    trial = TrialWrapper(MultiGoalPointMaze(horizon=20), trial_episodes=12)
    inner = trial.unwrapped
    layouts = []
    for trial_index in range(4):
        trial.reset(seed=trial_index)
        layout, episodes, done = inner.object_cells, set(), False
        while not done:
            assert inner.object_cells == layout
            episodes.add((inner.target, inner.spawn_cell))
            assert inner.spawn_cell != inner.target_cell
            _, _, terminated, truncated, _ = trial.step(4)
            done = terminated or truncated
        assert len({target for target, _ in episodes}) > 1 and len({spawn for _, spawn in episodes}) > 1
        layouts.append(tuple(layout))
    assert len(set(layouts)) > 1


def test_observation_layout_and_sensing_radius():
    env = MultiGoalPointMaze(maze_map=CORRIDOR, n_objects=2, position_noise=0.0, sensing_radius=1.5)
    obs, _ = env.reset(seed=0, options={"object_cells": [(1, 2), (1, 4)], "spawn_cell": (1, 1), "target": 1})
    x, y = env.cell_xy((1, 1))
    assert obs.shape == (4 + 4 * 2,) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[:2], [x / 3.0, y / 1.5])  # maze half extents: 3 m by 1.5 m
    np.testing.assert_allclose(obs[2:4], 0.0)
    np.testing.assert_allclose(obs[4:6], [0.0, 1.0])  # target one-hot
    np.testing.assert_allclose(obs[6:9], [1.0, 1.0 / 1.5, 0.0], atol=1e-6)  # object 0 is 1 m east: seen
    np.testing.assert_allclose(obs[9:12], 0.0)  # object 1 is 3 m away: unseen, no position leaked
    assert env.observation_space.contains(obs)

    relative = MultiGoalPointMaze(maze_map=CORRIDOR, n_objects=1, relative_position=True)
    obs, _ = relative.reset(seed=0)
    np.testing.assert_allclose(obs[:2], 0.0)


def test_dynamics_match_point_maze_step():
    env = MultiGoalPointMaze(action_type="continuous", horizon=10**6)
    env.reset(seed=3)
    reference = PointMazeEnv(maze_map=MAZES["medium"])
    reference.reset(seed=0)
    reference.point_env.set_state(np.array(env.agent_xy), np.zeros(2))
    rng = np.random.default_rng(0)
    for _ in range(500):
        action = rng.uniform(-1.5, 1.5, size=2).astype(np.float32)  # out-of-range forces are clipped by both
        env.step(action)
        expected, *_ = reference.point_env.step(action)
        np.testing.assert_allclose(env.agent_xy, expected[:2], rtol=0, atol=1e-12)
    reference.close()
    os.remove(reference.tmp_xml_file_path)  # gymnasium-robotics leaves its generated MJCF in /tmp


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"maze_map": "umaze", "n_objects": 8}, "n_objects"),
        ({"n_objects": 0}, "n_objects"),
        ({"action_type": "torque"}, "unknown action_type"),
        ({"maze_map": "huge"}, "unknown maze_map"),
        ({"horizon": -5}, "horizon"),
        ({"sensing_radius": -1.0}, "radius"),
        ({"position_noise": 0.7}, "position_noise"),
        ({"maze_map": [[1, 1, 1, 1, 1], [1, 0, 1, 0, 1], [1, 1, 1, 1, 1]]}, "cannot reach"),
    ],
)
def test_bad_kwargs_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MultiGoalPointMaze(**kwargs)


def test_bad_reset_options_raise():
    env = MultiGoalPointMaze(maze_map=CORRIDOR, n_objects=2)
    with pytest.raises(ValueError, match="not a free cell"):
        env.reset(options={"object_cells": [(0, 0), (1, 1)]})
    with pytest.raises(ValueError, match="distinct"):
        env.reset(options={"object_cells": [(1, 1), (1, 1)]})
    with pytest.raises(ValueError, match="target's cell"):
        env.reset(options={"object_cells": [(1, 1), (1, 2)], "target": 0, "spawn_cell": (1, 1)})
    with pytest.raises(ValueError, match="target"):
        env.reset(options={"target": 5})

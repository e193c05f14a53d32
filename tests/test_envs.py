"""The grid benchmark envs (Dark-Key-To-Door, T-Maze), their registration, and check_env for every env."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import sb3_memo  # registers the ids
from sb3_memo.common.wrappers import TrialWrapper
from sb3_memo.envs import ENV_IDS
from sb3_memo.envs.dark_key_to_door import DarkKeyToDoor
from sb3_memo.envs.point_maze import MultiGoalPointMaze
from sb3_memo.envs.tmaze import TMaze

ENV_FACTORIES = {
    "key_door": lambda **kw: DarkKeyToDoor(**kw),
    "key_door_blind": lambda **kw: DarkKeyToDoor(show_has_key=False, show_time=False, **kw),
    "tmaze_auto": lambda **kw: TMaze(corridor_length=5, **kw),
    "tmaze_ni2023": lambda **kw: TMaze(corridor_length=5, mode="ni2023", **kw),
    "point_maze_discrete": lambda **kw: MultiGoalPointMaze(**kw),
    "point_maze_continuous": lambda **kw: MultiGoalPointMaze(action_type="continuous", relative_position=True, **kw),
}
WRAPS = {
    "bare": lambda env: env,
    "trial_dict": lambda env: TrialWrapper(env, trial_steps=60),
    "trial_flat_time": lambda env: TrialWrapper(env, trial_episodes=2, flatten=True, time_feature=True),
}


@pytest.mark.parametrize("wrap", WRAPS)
@pytest.mark.parametrize("name", ENV_FACTORIES)
def test_check_env_both(name, wrap):
    with warnings.catch_warnings():
        # The checkers' advice that a wrapped env is not the raw one, and that prev_reward is unbounded, is expected.
        warnings.simplefilter("ignore", UserWarning)
        gym_check_env(WRAPS[wrap](ENV_FACTORIES[name](render_mode="rgb_array")))
        sb3_check_env(WRAPS[wrap](ENV_FACTORIES[name]()), warn=True)


@pytest.mark.parametrize("name", ENV_FACTORIES)
def test_render_rgb_array(name):
    env = ENV_FACTORIES[name](render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3
    for _ in range(5):
        env.step(env.action_space.sample())
    assert env.render().shape == first.shape
    assert ENV_FACTORIES[name]().render() is None  # no render_mode: nothing drawn


@pytest.mark.parametrize("name", ENV_FACTORIES)
def test_seeding_is_deterministic(name):
    def rollout(seed):
        env = TrialWrapper(ENV_FACTORIES[name](), trial_steps=200, flatten=True)
        env.action_space.seed(seed)
        obs = [env.reset(seed=seed)[0]]
        for _ in range(120):
            obs.append(env.step(env.action_space.sample())[0])
        return np.stack(obs)

    assert np.array_equal(rollout(1), rollout(1))
    assert not np.array_equal(rollout(1), rollout(2))


def test_registered_ids_make_the_envs():
    assert set(ENV_IDS) == {
        "sb3_memo/DarkKeyToDoor-v0",
        "sb3_memo/DarkKeyToDoorTrial-v0",
        "sb3_memo/TMaze-v0",
        "sb3_memo/MultiGoalPointMaze-v0",
    }
    assert isinstance(gym.make("sb3_memo/DarkKeyToDoor-v0").unwrapped, DarkKeyToDoor)
    assert isinstance(gym.make("sb3_memo/TMaze-v0", corridor_length=7).unwrapped, TMaze)
    assert isinstance(gym.make("sb3_memo/MultiGoalPointMaze-v0").unwrapped, MultiGoalPointMaze)
    trial = gym.make("sb3_memo/DarkKeyToDoorTrial-v0", size=5)
    layer = trial
    while not isinstance(layer, TrialWrapper):
        layer = layer.env
    assert layer.trial_steps == 500 and layer.time_feature and layer.unwrapped.size == 5
    # A flat Box: the 4 observation features, the 5-way one-hot action, reward, episode start and t/T.
    assert trial.observation_space.shape == (4 + 5 + 3,)
    # Importing the package again must not re-register (gymnasium would warn about overriding).
    import importlib

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(sb3_memo.envs)


@pytest.mark.parametrize(
    "env_id, kwargs",
    [
        ("sb3_memo/DarkKeyToDoorTrial-v0", {"size": 5}),
        ("sb3_memo/TMaze50Trial-v0", {}),
        ("sb3_memo/MultiGoalPointMazeTrial-v0", {}),
    ],
)
def test_trial_ids_take_the_wrappers_feature_switches(env_id, kwargs):
    full = gym.make(env_id, **kwargs)
    width, n_actions = full.observation_space.shape[0], int(full.action_space.n)
    bare = gym.make(env_id, prev_action=False, prev_reward=False, episode_start=False, **kwargs)
    assert bare.observation_space.shape == (width - n_actions - 2,)
    no_reward = gym.make(env_id, prev_reward=False, **kwargs)
    assert no_reward.observation_space.shape == (width - 1,)
    # The same seeded steps give the same observations, less the reward feature (after the inner observation and
    # the one-hot action).
    layer = full
    while not isinstance(layer, TrialWrapper):
        layer = layer.env
    reward_index = gym.spaces.flatdim(layer.env.observation_space) + n_actions
    full.action_space.seed(0)
    obs_full, _ = full.reset(seed=3)
    obs_bare, _ = no_reward.reset(seed=3)
    for _ in range(5):
        np.testing.assert_array_equal(np.delete(obs_full, reward_index), obs_bare)
        action = full.action_space.sample()
        obs_full, reward, *_ = full.step(action)
        obs_bare, reward_bare, *_ = no_reward.step(action)
        assert reward == reward_bare
    np.testing.assert_array_equal(np.delete(obs_full, reward_index), obs_bare)


def test_tmaze_trial_holds_episodes_with_their_own_clues():
    def oracle_trial(env, seed):
        # Remember the newest clue (shown only at each episode's first step) and answer it at every step.
        obs, _ = env.reset(seed=seed)
        clue, clues, total, steps = obs[1], [obs[1]], 0.0, 0
        while True:
            obs, reward, terminated, truncated, _ = env.step(0 if clue > 0 else 1)
            total, steps = total + reward, steps + 1
            if terminated or truncated:
                return total, steps, clues
            if obs[1] != 0.0:  # a new episode's clue
                clue = obs[1]
                clues.append(clue)

    env = gym.make("sb3_memo/TMaze50Trial-v0")
    assert env.unwrapped.corridor_length == 50
    total, steps, clues = oracle_trial(env, 0)
    assert (total, steps, len(clues)) == (4.0, 204, 4)
    # Clues are drawn per episode: over a few trials both occur within one trial.
    assert any(len(set(oracle_trial(env, seed)[2])) == 2 for seed in range(6))
    longer = gym.make("sb3_memo/TMaze50Trial-v0", trial_steps=8 * 51)
    total, steps, clues = oracle_trial(longer, 1)
    assert (total, steps, len(clues)) == (8.0, 408, 8)


# ----- Dark-Key-To-Door ------------------------------------------------------------------------------------------

MOVE_TO_ACTION = {move: action for action, move in enumerate(DarkKeyToDoor.MOVES)}


def key_door_oracle(env: DarkKeyToDoor) -> int:
    """Walk to the key, then to the door, knowing both (x first, then y); wait in place to pick up/open."""
    goal = env.door if env.has_key else env.key
    (x, y), (gx, gy) = env.position, goal
    if x != gx:
        return MOVE_TO_ACTION[(int(np.sign(gx - x)), 0)]
    if y != gy:
        return MOVE_TO_ACTION[(0, int(np.sign(gy - y)))]
    return MOVE_TO_ACTION[(0, 0)]


def key_door_optimum(env: DarkKeyToDoor, trial_steps: int) -> float:
    """Best return of a trial of ``trial_steps`` steps for a known layout: full episodes plus a final key."""

    def manhattan(a, b):
        return abs(a[0] - b[0]) + abs(a[1] - b[1])

    # Each reward needs at least one step after the previous event (the check runs after a move).
    to_key = max(1, manhattan(env.start, env.key))
    episode = to_key + max(1, manhattan(env.key, env.door))
    assert episode <= env.horizon  # so no episode is truncated
    full, rest = divmod(trial_steps, episode)
    return 2.0 * full + (1.0 if rest >= to_key else 0.0)


@pytest.mark.parametrize("seed", range(6))
def test_key_door_oracle_scores_known_optimum(seed):
    trial = gym.make("sb3_memo/DarkKeyToDoorTrial-v0")
    inner = trial.unwrapped
    trial.reset(seed=seed)
    total, done, episodes = 0.0, False, []
    while not done:
        _, reward, terminated, truncated, info = trial.step(key_door_oracle(inner))
        total += reward
        done = terminated or truncated
        if "inner_episode" in info:
            episodes.append(info["inner_episode"])
    assert terminated and not truncated  # the paper's trial shows t/T, so its end is a termination
    assert total == key_door_optimum(inner, 500)
    assert all(ep["return"] == 2.0 and ep["success"] for ep in episodes)
    assert [ep["index"] for ep in episodes] == list(range(len(episodes)))


def test_key_door_rewards_and_observation():
    env = DarkKeyToDoor(size=5, horizon=20)
    env.reset(seed=0)
    env.start, env.key, env.door = (0, 0), (0, 0), (2, 0)  # key on the start cell, door two steps right
    obs, _ = env.reset(options={"new_task": False})
    np.testing.assert_allclose(obs, [0.0, 0.0, 0.0, 0.0])
    obs, reward, terminated, _, _ = env.step(MOVE_TO_ACTION[(0, 0)])  # a no-op collects the key under the agent
    assert (reward, terminated) == (1.0, False)
    np.testing.assert_allclose(obs, [0.0, 0.0, 1.0, 1 / 20])
    _, reward, _, _, _ = env.step(MOVE_TO_ACTION[(0, 0)])
    assert reward == 0.0  # the key pays once
    env.step(MOVE_TO_ACTION[(1, 0)])
    obs, reward, terminated, truncated, info = env.step(MOVE_TO_ACTION[(1, 0)])
    assert (reward, terminated, truncated, info) == (1.0, True, False, {"success": True})
    np.testing.assert_allclose(obs, [2 / 5, 0.0, 1.0, 4 / 20])
    # Moves are clipped to the room.
    env.reset(options={"new_task": False})
    assert env.step(MOVE_TO_ACTION[(-1, 0)])[0][0] == 0.0


def test_key_door_key_on_door_cell_pays_door_one_step_later():
    env = DarkKeyToDoor(size=4)
    env.reset(seed=0)
    env.start, env.key, env.door = (0, 0), (1, 0), (1, 0)
    env.reset(options={"new_task": False})
    assert env.step(MOVE_TO_ACTION[(1, 0)])[1:3] == (1.0, False)  # the key only
    assert env.step(MOVE_TO_ACTION[(0, 0)])[1:3] == (1.0, True)  # then the door, by waiting


def test_key_door_truncates_at_horizon_and_hides_key_and_door():
    env = DarkKeyToDoor(horizon=50)
    env.reset(seed=0)
    env.start, env.key, env.door = (0, 0), (8, 8), (8, 0)
    first, _ = env.reset(options={"new_task": False})
    for t in range(50):
        _, reward, terminated, truncated, info = env.step(MOVE_TO_ACTION[(0, 0)])
        assert reward == 0.0 and not terminated and truncated == (t == 49)
    assert info == {"success": False}
    # Same start, another key and door: the first observation is identical (the room is dark).
    env.key, env.door = (3, 3), (5, 1)
    assert np.array_equal(env.reset(options={"new_task": False})[0], first)


def test_key_door_task_fixed_within_trial_and_new_across_trials():
    trial = TrialWrapper(DarkKeyToDoor(), trial_episodes=4)
    inner = trial.unwrapped
    layouts = []
    for trial_index in range(5):
        trial.reset(seed=trial_index)
        seen, done = set(), False
        while not done:
            seen.add((inner.start, inner.key, inner.door))
            _, _, terminated, truncated, info = trial.step(trial.action_space.sample())
            if "inner_episode" in info and not (terminated or truncated):
                assert inner.position == inner.start and not inner.has_key  # soft reset back to the same start
            done = terminated or truncated
        assert len(seen) == 1
        layouts.append(seen.pop())
    assert len(set(layouts)) > 1


def test_key_door_options_hide_features():
    assert DarkKeyToDoor(show_has_key=False).observation_space.shape == (3,)
    assert DarkKeyToDoor(show_time=False, show_has_key=False).reset(seed=0)[0].shape == (2,)


# ----- T-Maze ----------------------------------------------------------------------------------------------------


def run_tmaze(env: TMaze, policy, n_episodes: int, seed: int = 0) -> np.ndarray:
    returns = []
    env.reset(seed=seed)
    for _ in range(n_episodes):
        obs, _ = env.reset()
        clue, total, done = obs[1], 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(env, obs, clue))
            total += reward
            done = terminated or truncated
        returns.append(total)
    return np.array(returns)


def test_tmaze_oracle_and_random_baselines():
    auto = TMaze(corridor_length=20)
    assert np.all(run_tmaze(auto, lambda env, obs, clue: 0 if clue > 0 else 1, 200) == 1.0)
    auto.action_space.seed(0)
    random_returns = run_tmaze(auto, lambda env, obs, clue: env.action_space.sample(), 3000)
    assert set(np.unique(random_returns)) <= {0.0, 1.0}
    assert abs(random_returns.mean() - 0.5) < 0.05  # 0.5 +- 5.5 standard errors

    free = TMaze(corridor_length=20, mode="ni2023")

    def free_oracle(env, obs, clue):
        return (1 if clue > 0 else 3) if obs[0] == 1.0 else 0  # right until the junction, then up or down

    assert np.all(run_tmaze(free, free_oracle, 200) == 1.0)


def test_tmaze_clue_only_at_step_zero_and_episode_length():
    for mode in ("auto", "ni2023"):
        env = TMaze(corridor_length=6, mode=mode)
        obs, _ = env.reset(seed=1)
        assert obs[0] == 0.0 and obs[1] in (-1.0, 1.0) and obs[1] == env.goal_y
        steps = 0
        while True:
            obs, _, terminated, truncated, info = env.step(0)
            steps += 1
            if terminated or truncated:
                break
            assert obs[1] == 0.0
        assert steps == env.episode_length == 7 and terminated and "success" in info


def test_tmaze_ni2023_penalty_and_walls():
    env = TMaze(corridor_length=4, mode="ni2023")
    env.reset(seed=0)
    obs, reward, *_ = env.step(1)  # up in the corridor: a wall, and a non-forward move
    assert reward == pytest.approx(-1 / 4) and obs.tolist() == [0.0, 0.0]
    assert env.step(2)[1] == pytest.approx(-1 / 4)  # left at x = 0 stays put
    assert env.step(0)[1] == 0.0  # forward is free
    assert env.step(0)[2] is False
    # Step 5 of 5 ends the episode; the agent is still in the corridor (x = 3 < 4), so it is unrewarded.
    _, reward, terminated, _, info = env.step(0)
    assert terminated and reward == 0.0 and info == {"success": False}


def test_tmaze_auto_ignores_corridor_actions():
    env_a, env_b = TMaze(corridor_length=8), TMaze(corridor_length=8)
    obs_a, obs_b = env_a.reset(seed=3)[0], env_b.reset(seed=3)[0]
    for t in range(8):
        obs_a, obs_b = env_a.step(0)[0], env_b.step(t % 2)[0]
        assert np.array_equal(obs_a, obs_b)
    assert obs_a.tolist() == [1.0, 0.0]  # at the junction


# ----- bad arguments ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: TMaze(corridor_length=-3), "corridor_length"),
        (lambda: TMaze(mode="active"), "unknown mode"),
        (lambda: DarkKeyToDoor(size=0), "size"),
        (lambda: DarkKeyToDoor(horizon=-1), "horizon"),
        (lambda: DarkKeyToDoor(render_mode="human"), "render_mode"),
    ],
)
def test_bad_grid_env_kwargs_raise(make, match):
    with pytest.raises(ValueError, match=match):
        make()

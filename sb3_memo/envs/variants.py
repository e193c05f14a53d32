"""
Fixed-setting ids of the benchmark envs, for config files keyed by env id (rl-zoo3 YAML, ``sb3-memo compare``).

A zoo hyperparameter file has one entry per env id, so each setting the configs tune separately gets its own id:

- ``sb3_memo/TMaze50-v0``, ``sb3_memo/TMaze200-v0``, ``sb3_memo/TMaze1000-v0``: the passive T-Maze
  (``sb3_memo/TMaze-v0``) with ``corridor_length`` 50, 200 and 1000;
- ``sb3_memo/MultiGoalPointMazeTrial-v0``: ``MultiGoalPointMaze`` in a 2000-step flat
  :class:`~sb3_memo.common.wrappers.TrialWrapper` with the time feature (as ``DarkKeyToDoorTrial-v0`` is for
  Dark-Key-To-Door). ``trial_steps=`` changes the trial length (e.g. for longer evaluation trials);
- ``sb3_memo/TMaze50Trial-v0``: the T-Maze of corridor 50 in 204-step trials (four episodes, each with its own
  clue; :func:`make_tmaze_trial`). Each decision needs the clue of its own episode and none before it, so a
  memory must keep the latest clue apart from the stale ones: a length-generalisation task for evaluations at
  longer trials (``trial_steps=``), e.g. the streaming row of ``sb3-memo ablate``.

Extra ``gym.make`` keywords still reach the constructors. Importing this module stays cheap: entry points are strings.
"""

from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import register, registry

TMAZE_LENGTHS: tuple[int, ...] = (50, 200, 1000)
POINT_MAZE_TRIAL_STEPS = 2000
TMAZE_TRIAL_EPISODES = 4  # episodes per trial of sb3_memo/TMaze50Trial-v0

VARIANT_IDS: dict[str, tuple[str, dict[str, Any]]] = {
    **{f"sb3_memo/TMaze{length}-v0": ("sb3_memo.envs.tmaze:TMaze", {"corridor_length": length}) for length in TMAZE_LENGTHS},
    "sb3_memo/MultiGoalPointMazeTrial-v0": ("sb3_memo.envs.variants:make_multi_goal_point_maze_trial", {}),
    "sb3_memo/TMaze50Trial-v0": (
        "sb3_memo.envs.variants:make_tmaze_trial",
        {"corridor_length": 50, "trial_steps": TMAZE_TRIAL_EPISODES * 51},
    ),
}


def make_multi_goal_point_maze_trial(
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
    ``MultiGoalPointMaze`` in a :class:`~sb3_memo.common.wrappers.TrialWrapper` (flat observation, ``t/T``).

    :param trial_steps: trial length in steps; 2000 when neither this nor ``trial_episodes`` is given
    :param trial_episodes: trial length in episodes instead of steps
    :param time_feature: append ``t/T``; the trial end is then reported as ``terminated``
    :param flatten: return one flat ``Box`` instead of a ``Dict``
    :param prev_action: add the previous-action feature to every observation
    :param prev_reward: add the previous-reward feature (``False``: the policy sees no reward, only its critic learns
        from it)
    :param episode_start: add the inner-episode-start flag
    :param env_kwargs: forwarded to ``MultiGoalPointMaze`` (``maze_map``, ``n_objects``, ``horizon``, ...)
    :return: the wrapped env
    """
    from sb3_memo.common.wrappers import TrialWrapper
    from sb3_memo.envs.point_maze import MultiGoalPointMaze

    if trial_steps is None and trial_episodes is None:
        trial_steps = POINT_MAZE_TRIAL_STEPS
    return TrialWrapper(
        MultiGoalPointMaze(**env_kwargs),
        trial_steps=trial_steps,
        trial_episodes=trial_episodes,
        time_feature=time_feature,
        flatten=flatten,
        prev_action=prev_action,
        prev_reward=prev_reward,
        episode_start=episode_start,
    )


def make_tmaze_trial(
    corridor_length: int = 50,
    trial_steps: int | None = None,
    trial_episodes: int | None = None,
    prev_action: bool = True,
    prev_reward: bool = True,
    episode_start: bool = True,
    **env_kwargs: Any,
) -> gym.Env:
    """
    The passive T-Maze in a flat :class:`~sb3_memo.common.wrappers.TrialWrapper`: consecutive episodes, each with
    a new clue, in one memory. No time feature: an episode's own observations say where it is.

    :param corridor_length: steps between the clue and the junction
    :param trial_steps: trial length in steps; :data:`TMAZE_TRIAL_EPISODES` episodes when neither this nor
        ``trial_episodes`` is given
    :param trial_episodes: trial length in episodes instead of steps
    :param prev_action: add the previous-action feature to every observation
    :param prev_reward: add the previous-reward feature (``False``: the policy sees no reward, only its critic learns
        from it)
    :param episode_start: add the inner-episode-start flag
    :param env_kwargs: forwarded to ``TMaze`` (``mode``, ``render_mode``)
    :return: the wrapped env
    """
    from sb3_memo.common.wrappers import TrialWrapper
    from sb3_memo.envs.tmaze import TMaze

    maze = TMaze(corridor_length=corridor_length, **env_kwargs)
    if trial_steps is None and trial_episodes is None:
        trial_steps = TMAZE_TRIAL_EPISODES * maze.episode_length
    return TrialWrapper(
        maze,
        trial_steps=trial_steps,
        trial_episodes=trial_episodes,
        flatten=True,
        prev_action=prev_action,
        prev_reward=prev_reward,
        episode_start=episode_start,
        reward_bounds=(-1.0, 1.0),
    )


for _env_id, (_entry_point, _kwargs) in VARIANT_IDS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry_point, kwargs=_kwargs)

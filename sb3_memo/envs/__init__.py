"""
Memory benchmark environments, registered with gymnasium under the ``sb3_memo/`` namespace.

Importing this module (which ``import sb3_memo`` does) registers the ids below. Entry points are strings, so
MuJoCo and gymnasium-robotics are only imported when ``sb3_memo/MultiGoalPointMaze-v0`` is made.

- ``sb3_memo/DarkKeyToDoor-v0``: :class:`~sb3_memo.envs.dark_key_to_door.DarkKeyToDoor`, one episode.
- ``sb3_memo/DarkKeyToDoorTrial-v0``: the same in a 500-step trial (the paper's task).
- ``sb3_memo/TMaze-v0``: :class:`~sb3_memo.envs.tmaze.TMaze`, the passive T-Maze.
- ``sb3_memo/MultiGoalPointMaze-v0``: :class:`~sb3_memo.envs.point_maze.MultiGoalPointMaze`.
"""

from typing import Any

from gymnasium.envs.registration import register, registry

ENV_IDS: dict[str, str] = {
    "sb3_memo/DarkKeyToDoor-v0": "sb3_memo.envs.dark_key_to_door:DarkKeyToDoor",
    "sb3_memo/DarkKeyToDoorTrial-v0": "sb3_memo.envs.dark_key_to_door:make_dark_key_to_door_trial",
    "sb3_memo/TMaze-v0": "sb3_memo.envs.tmaze:TMaze",
    "sb3_memo/MultiGoalPointMaze-v0": "sb3_memo.envs.point_maze:MultiGoalPointMaze",
}

# Classes resolved on first attribute access, so importing the package does not import MuJoCo.
_LAZY: dict[str, str] = {
    "DarkKeyToDoor": "sb3_memo.envs.dark_key_to_door",
    "TMaze": "sb3_memo.envs.tmaze",
    "MultiGoalPointMaze": "sb3_memo.envs.point_maze",
}

for _env_id, _entry_point in ENV_IDS.items():
    # Re-importing (e.g. importlib.reload) must not trip gymnasium's "already registered" warning.
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry_point)

from sb3_memo.envs import variants  # noqa: E402, F401  (fixed-setting ids for config files: TMaze50-v0, ...)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["ENV_IDS", "DarkKeyToDoor", "MultiGoalPointMaze", "TMaze"]

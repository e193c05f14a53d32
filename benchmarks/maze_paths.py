"""
Where the final models of a PointMaze compare go: success by the object's cell, and the ball's paths of a few trials.

For each algo of a ``sb3-memo compare`` folder on ``sb3_memo/MultiGoalPointMazeTrial-v0`` (its first seed's final
model), this runs ``--trials`` trials with deterministic actions and draws one row of a figure: the mean success of
the first four episodes of the trials whose first object lay in each cell (white: no trial put it there), then the
ball's paths over the first four episodes of three trials. It prints the success map too. A policy whose success is
set by where the object lies, and whose paths go to one place and stay, has not learned to search, and has nothing
for a memory to keep.

    python benchmarks/maze_paths.py runs/compare/<PointMaze folder> --trials 50 --out paths.png
"""

from __future__ import annotations

import argparse
import importlib.util
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

import sb3_memo  # noqa: F401  (registers the sb3_memo/... env ids)

LABELS = {"memo_ppo": "MemoPPO", "ppo": "memoryless PPO", "ppo_lstm": "RecurrentPPO"}


def run_trial(model: Any, env: Any, maze: Any) -> tuple[tuple[int, int], np.ndarray, list[float]]:
    """
    One trial with deterministic actions.

    :param model: The agent.
    :param env: A one-env VecEnv of the trial env.
    :param maze: Its ``MultiGoalPointMaze``, for the object's cell and the ball's position.
    :return: The first object's cell, the ball's positions (a row of NaN after each finished episode), and each
        finished episode's success.
    """
    obs = env.reset()
    state, starts = None, np.ones(1, dtype=bool)
    cell, positions, successes = maze.object_cells[0], [maze.agent_xy], []
    while True:
        action, state = model.predict(obs, state=state, episode_start=starts, deterministic=True)
        obs, _, starts, infos = env.step(action)
        episode = infos[0].get("inner_episode")
        if episode is not None:
            successes.append(float(episode.get("success", 0.0)))
            positions.append((np.nan, np.nan))
        if starts[0]:
            return cell, np.array(positions), successes
        positions.append(maze.agent_xy)


def success_by_cell(trials: list[tuple[tuple[int, int], np.ndarray, list[float]]], shape: tuple[int, int]) -> np.ndarray:
    """The mean success of the first four episodes of the trials with their object in each cell (NaN: none)."""
    by_cell: dict[tuple[int, int], list[float]] = defaultdict(list)
    for cell, _, successes in trials:
        if successes:
            by_cell[cell].append(float(np.mean(successes[:4])))
    grid = np.full(shape, np.nan)
    for cell, values in by_cell.items():
        grid[cell] = np.mean(values)
    return grid


def _cell_text(free: bool, value: float) -> str:
    if not free:
        return "  ##"
    return "   ." if np.isnan(value) else f"{value:4.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path, help="the --out folder of a compare on the PointMaze trial")
    parser.add_argument("--algos", nargs="+", default=None, help="algos to draw (default: every algo of the folder)")
    parser.add_argument("--trials", type=int, default=50, help="trials per model")
    parser.add_argument("--seed", type=int, default=321, help="seed of the evaluation env")
    parser.add_argument("--out", type=Path, default=Path("maze_paths.png"), help="the figure's file")
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = importlib.util.spec_from_file_location("eval_modes", Path(__file__).with_name("eval_modes.py"))
    eval_modes = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(eval_modes)
    th.set_num_threads(1)
    env_id = json.loads((args.folder / "results.json").read_text())["env"]
    models: dict[str, tuple[Path, Any]] = {}
    for algo, path, model in eval_modes.final_models(args.folder, args.algos):
        models.setdefault(algo, (path, model))  # the first seed's
    if not models:
        raise SystemExit(f"no final models in {args.folder}")
    fig, axes = plt.subplots(len(models), 4, figsize=(15, 3.8 * len(models)), squeeze=False)
    for row, (algo, (path, model)) in zip(axes, models.items(), strict=True):
        env = eval_modes.make_eval_env(env_id, path, args.seed)
        maze = env.unwrapped.envs[0].unwrapped  # through VecNormalize, DummyVecEnv and the trial wrapper
        if not hasattr(maze, "object_cells"):
            raise SystemExit(f"{env_id} is not a MultiGoalPointMaze trial")
        trials = [run_trial(model, env, maze) for _ in range(args.trials)]
        grid = success_by_cell(trials, maze.free.shape)
        label = LABELS.get(algo, algo)
        print(f"{label} ({path.parents[2].name}): success of episodes 1-4 by the object's cell (## wall, . no trial)")
        for r in range(grid.shape[0]):
            cells = [_cell_text(maze.free[r, c], grid[r, c]) for c in range(grid.shape[1])]
            print(" ".join(cells))
        hx, hy = maze._half_extent
        extent = (-hx, hx, -hy, hy)
        row[0].imshow(np.where(maze.free, np.nan, 0.0), cmap="gray", extent=extent, vmin=0, vmax=1)
        image = row[0].imshow(grid, cmap="viridis", vmin=0, vmax=1, extent=extent)
        row[0].set_title(f"{label}: success of episodes 1-4\nby the object's cell ({args.trials} trials)", fontsize=9)
        fig.colorbar(image, ax=row[0], fraction=0.046)
        shown = [t for t in trials if len(t[2]) <= 6][:3] or trials[:3]
        for ax, (cell, positions, successes) in zip(row[1:], shown, strict=False):
            ax.imshow(np.where(maze.free, 1.0, 0.0), cmap="gray", extent=extent, vmin=0, vmax=1)
            for k, piece in enumerate(np.split(positions, np.flatnonzero(np.isnan(positions[:, 0])))[:4]):
                found = "found" if k < len(successes) and successes[k] else "not found"
                ax.plot(piece[:, 0], piece[:, 1], lw=0.7, label=f"episode {k + 1}: {found}")
            ax.plot(*maze.cell_xy(cell), "r*", ms=14)
            ax.legend(fontsize=6, loc="lower left")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{label}: a trial's first 4 episodes", fontsize=9)
    fig.suptitle(f"{args.folder.name}: final models; star: the object", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(f"figure: {args.out}")


if __name__ == "__main__":
    main()

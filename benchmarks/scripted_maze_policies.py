"""
Scripted memoryless policies on the multi-goal PointMaze: how far the last rewards alone steer to a hidden target.

The trial wrapper puts the previous reward in every token, and the env's reward includes geodesic shaping (the
progress towards the target). So even a policy without memory is told, every step, whether its last move brought
it closer. This measures what that signal is worth without any learning: per episode success and SPL of

- ``uniform``: a uniformly random action every step;
- ``persistent:K``: a random direction held for ``K`` steps;
- ``greedy:K``: a direction held for ``K`` steps, kept when the last ``K`` rewards (the last one is the previous
  step's, as in a token) sum to more than 0 (the ball got closer), else changed to another at random. It reads only
  the rewards, as a memoryless policy's input would.

Each policy runs ``--episodes`` episodes of the bare ``MultiGoalPointMaze``, a new task per episode, with and
without shaping (``geodesic_shaping=0``). The rewards it reads are the ones the trial wrapper would feed back.

    python benchmarks/scripted_maze_policies.py --episodes 500 --maze medium open
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

N_MOVES = 4  # the discrete actions 0..3 push along one axis; 4 is the no-op
Policy = Callable[[dict, float, np.random.Generator], int]


def uniform() -> Policy:
    def act(state: dict, reward: float, rng: np.random.Generator) -> int:
        return int(rng.integers(N_MOVES + 1))

    return act


def persistent(k: int) -> Policy:
    def act(state: dict, reward: float, rng: np.random.Generator) -> int:
        state["t"] += 1
        if state["t"] >= k:
            state["t"], state["a"] = 0, int(rng.integers(N_MOVES))
        return state["a"]

    return act


def greedy(k: int) -> Policy:
    def act(state: dict, reward: float, rng: np.random.Generator) -> int:
        state["sum"] += reward
        state["t"] += 1
        if state["t"] >= k:
            if state["sum"] <= 0:
                state["a"] = int(rng.choice([a for a in range(N_MOVES) if a != state["a"]]))
            state["t"], state["sum"] = 0, 0.0
        return state["a"]

    return act


def make_policy(spec: str) -> Policy:
    """``uniform``, ``persistent:K`` or ``greedy:K`` as a policy."""
    name, _, k = spec.partition(":")
    if name == "uniform" and not k:
        return uniform()
    if name in ("persistent", "greedy") and k.isdigit() and int(k) > 0:
        return persistent(int(k)) if name == "persistent" else greedy(int(k))
    raise argparse.ArgumentTypeError(f"bad policy {spec!r}: use uniform, persistent:K or greedy:K (K > 0)")


def run_policy(policy: Policy, episodes: int, seed: int, **env_kwargs) -> tuple[float, float]:
    """
    Mean success and SPL of ``policy`` over ``episodes`` episodes, each of a new task.

    :param policy: Maps (its own state dict, the last reward, a generator) to an action.
    :param episodes: Episodes to run.
    :param seed: Seed of the env and of the policy's generator.
    :param env_kwargs: Forwarded to ``MultiGoalPointMaze``.
    :return: Success rate and mean SPL.
    """
    from sb3_memo.envs.point_maze import MultiGoalPointMaze

    env = MultiGoalPointMaze(**env_kwargs)
    rng = np.random.default_rng(seed)
    success, spl = [], []
    env.reset(seed=seed)
    for episode in range(episodes):
        if episode:
            env.reset()
        state, reward, done, info = {"a": int(rng.integers(N_MOVES)), "t": 0, "sum": 0.0}, 0.0, False, {}
        while not done:
            _, reward, terminated, truncated, info = env.step(policy(state, reward, rng))
            done = terminated or truncated
        success.append(float(info["success"]))
        spl.append(float(info["spl"]))
    return float(np.mean(success)), float(np.mean(spl))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--maze", nargs="+", default=["medium", "open"])
    parser.add_argument(
        "--policies", nargs="+", type=str, default=["uniform", "persistent:10", "persistent:25", "greedy:5", "greedy:10"]
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    policies = [(spec, make_policy(spec)) for spec in args.policies]
    for maze in args.maze:
        for shaping in (1.0, 0.0):
            for spec, policy in policies:
                start = time.perf_counter()
                success, spl = run_policy(policy, args.episodes, args.seed, maze_map=maze, geodesic_shaping=shaping)
                print(
                    f"{maze:8s} shaping {shaping:.0f}  {spec:14s} success {success:.2f}  SPL {spl:.2f}  "
                    f"({time.perf_counter() - start:.0f} s)",
                    flush=True,
                )


if __name__ == "__main__":
    main()

"""
Single-env steps per second of each sb3-memo env, bare and inside a TrialWrapper.

Usage: ``python benchmarks/env_speed.py [--steps 100000] [--repeats 3]``. Actions are sampled up front, resets
are included (they are part of a trial), the best of ``--repeats`` runs is reported. Prints a Markdown table.
"""

import argparse
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import sb3_memo  # noqa: F401  (registers the sb3_memo/... ids)
from sb3_memo.common.wrappers import TrialWrapper

# (label, env id, env kwargs, trial length in steps)
CASES: list[tuple[str, str, dict, int]] = [
    ("DarkKeyToDoor (size 9)", "sb3_memo/DarkKeyToDoor-v0", {}, 500),
    ("TMaze auto (L=100)", "sb3_memo/TMaze-v0", {"corridor_length": 100}, 101),
    ("TMaze ni2023 (L=100)", "sb3_memo/TMaze-v0", {"corridor_length": 100, "mode": "ni2023"}, 101),
    ("MultiGoalPointMaze discrete (medium, K=3)", "sb3_memo/MultiGoalPointMaze-v0", {}, 2000),
    ("MultiGoalPointMaze continuous (medium, K=3)", "sb3_memo/MultiGoalPointMaze-v0", {"action_type": "continuous"}, 2000),
]


def steps_per_second(make_env: Callable[[], gym.Env], n_steps: int, repeats: int) -> float:
    """
    Best-of-``repeats`` steps/s of ``n_steps`` steps with random actions, resetting whenever an episode ends.

    :param make_env: builds the env to time
    :param n_steps: steps per timed run
    :param repeats: timed runs; the fastest is kept
    :return: steps per second
    """
    env = make_env()
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(n_steps)]
    best = 0.0
    for repeat in range(repeats):
        env.reset(seed=repeat)
        start = time.perf_counter()
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        best = max(best, n_steps / (time.perf_counter() - start))
    env.close()
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000, help="steps per timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per case (best is kept)")
    args = parser.parse_args()

    rows = []
    for label, env_id, kwargs, trial_steps in CASES:
        # .unwrapped drops gym.make's order-enforcing and checker wrappers: the env's own cost.
        variants = {
            "bare": lambda env_id=env_id, kwargs=kwargs: gym.make(env_id, **kwargs).unwrapped,
            "gym.make": lambda env_id=env_id, kwargs=kwargs: gym.make(env_id, **kwargs),
            "trial_dict": lambda env_id=env_id, kwargs=kwargs, n=trial_steps: TrialWrapper(
                gym.make(env_id, **kwargs).unwrapped, trial_steps=n
            ),
            "trial_flat": lambda env_id=env_id, kwargs=kwargs, n=trial_steps: TrialWrapper(
                gym.make(env_id, **kwargs).unwrapped, trial_steps=n, flatten=True, time_feature=True
            ),
        }
        rates = [steps_per_second(make, args.steps, args.repeats) for make in variants.values()]
        rows.append((label, trial_steps, *rates))
        print(f"done: {label}", flush=True)

    print()
    print("| env | trial steps | bare env | gym.make | TrialWrapper (Dict) | TrialWrapper (flat + t/T) |")
    print("|---|---:|---:|---:|---:|---:|")
    for label, trial_steps, *rates in rows:
        print(f"| {label} | {trial_steps} | " + " | ".join(f"{rate:,.0f}" for rate in rates) + " |")
    print(
        f"\nsteps/s, best of {args.repeats} runs of {args.steps:,} steps; numpy {np.__version__}, gymnasium {gym.__version__}"
    )


if __name__ == "__main__":
    main()

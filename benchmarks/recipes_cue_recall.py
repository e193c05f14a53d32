"""
Training recipes side by side on a short-memory task: the cue-recall check of the test suite at several seeds.

A cue shown at step 0 must be named 13 steps later, past a segment close (``l_seg=8``): the lag fits inside one
training row (``n_steps=56``), so every recipe can learn it. This measures whether a recipe loses there.

    python benchmarks/recipes_cue_recall.py --seeds 0 1 2

Prints the score (mean return over 200 evaluation episodes) per recipe and seed, and the IQM with its 95 %
bootstrap interval.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch as th
from stable_baselines3.common.env_util import make_vec_env

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_memo_ppo_learning import RECALL, CueRecall, score

from sb3_memo import MemoPPO
from sb3_memo.bench.throughput import parse_recipe
from sb3_memo.common.stats import seed_summary


def train(recipe: str, seed: int, steps: int) -> float:
    kwargs = parse_recipe(recipe)
    memory = dict(d_model=32, n_layers=1, n_heads=2, d_ff=64, l_seg=8, l_sum=2)
    memory.update(kwargs.pop("memory", {}))
    model = MemoPPO(
        "MlpPolicy",
        make_vec_env(CueRecall, n_envs=8, seed=seed),
        policy_kwargs=dict(memory_kwargs=memory, net_arch=[32]),
        **{**RECALL, "seed": seed},
        **kwargs,
    )
    model.learn(steps)
    return score(model)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--recipes", nargs="+", default=["state,old_policy=behaviour,seg_jitter=0.2", "window"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=9_000)
    args = parser.parse_args()
    th.set_num_threads(1)
    for recipe in args.recipes:
        start = time.perf_counter()
        scores = [train(recipe, seed, args.steps) for seed in args.seeds]
        s = seed_summary(scores)
        low, high = s["iqm_ci"]
        print(
            f"{recipe:<45} per seed {', '.join(f'{v:.3f}' for v in scores)}  IQM {s['iqm']:.3f} [{low:.3f}, {high:.3f}]"
            f"  ({time.perf_counter() - start:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()

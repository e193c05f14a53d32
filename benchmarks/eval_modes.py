"""
Evaluate the final models of a ``sb3-memo compare`` folder with deterministic and with sampled actions.

A deterministic evaluation far below the training return (and below a sampled evaluation) means the policy is
right for some observations and undecided for others: argmax then turns "undecided" into a fixed wrong answer.
This separates that from an evaluation bug or a train/eval mismatch.

    python benchmarks/eval_modes.py runs/compare/<env>-<time> --episodes 40

Prints one line per run: algo, seed, the deterministic and the sampled mean return, and the last training
return (``rollout/ep_rew_mean`` of the run's ``progress.csv``).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import rl_zoo3.import_envs  # noqa: F401  (registers CartPoleNoVel-v1 and the other NoVel envs)
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

import sb3_memo  # noqa: F401  (registers the sb3_memo/... env ids)
from sb3_memo import MemoPPO


def last_training_return(run_dir: Path) -> float:
    """The last ``rollout/ep_rew_mean`` of the run's ``progress.csv`` (nan without one)."""
    rows = list(csv.DictReader((run_dir / "progress.csv").open())) if (run_dir / "progress.csv").is_file() else []
    values = [float(r["rollout/ep_rew_mean"]) for r in rows if r.get("rollout/ep_rew_mean")]
    return values[-1] if values else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path, help="the --out folder of a compare")
    parser.add_argument("--episodes", type=int, default=40, help="episodes per evaluation mode")
    parser.add_argument("--seed", type=int, default=123, help="seed of the evaluation env")
    args = parser.parse_args()
    th.set_num_threads(1)
    env_id = json.loads((args.folder / "results.json").read_text())["env"]
    for path in sorted(args.folder.glob("zoo/seed*/memo_*/*/*.zip")):
        if path.stem.startswith(("rl_model_", "best_model")):
            continue
        model = MemoPPO.load(path, device="cpu")
        env = make_vec_env(env_id, n_envs=1, seed=args.seed)
        means = []
        for deterministic in (True, False):
            rewards, _ = evaluate_policy(
                model, env, n_eval_episodes=args.episodes, deterministic=deterministic, return_episode_rewards=True, warn=False
            )
            means.append(float(np.mean(rewards)))
        seed = path.parents[2].name
        train = last_training_return(path.parent)
        print(f"{path.parents[1].name} {seed}: deterministic {means[0]:.3f}, sampled {means[1]:.3f}, training {train:.3f}")


if __name__ == "__main__":
    main()

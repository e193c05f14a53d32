"""
The wall time of two zoo entries to the same budget, trained in one process, one rollout and update at a time.

``sb3-memo compare`` runs each algorithm in its own process, so on a shared machine their wall times are taken
under different loads. Here the two models (built by rl-zoo3 from their config entries, as compare builds them)
take turns, as in ``sb3-memo bench throughput``, so a burst of load lands on both. Unlike the bench, each model
trains on its entry's whole budget with its schedules computed from that budget (not from one ``learn()`` call), so
the episodes lengthen as they do in a real run: a recurrent update gets cheaper as its episodes get longer, which a
fixed-size workload cannot show. At the end, each model is evaluated over deterministic episodes (trials).

    python benchmarks/entry_wall_time.py --env CartPoleNoVel-v1 --seed 0
"""

from __future__ import annotations

import argparse
import json
import tempfile

import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import sync_envs_normalization

from sb3_memo import compare
from sb3_memo.bench.throughput import time_learn_interleaved
from sb3_memo.zoo import register_zoo


def fixed_budget_progress(model, budget: int) -> None:
    """Make ``model``'s schedules follow ``budget`` env-steps across many short ``learn()`` calls."""
    update = model._update_current_progress_remaining

    def progress(num_timesteps: int, _total_timesteps: int) -> None:
        update(num_timesteps, budget)

    model._update_current_progress_remaining = progress


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", required=True, help="env id with an entry in both algos' config files")
    parser.add_argument("--algos", nargs=2, default=["memo_ppo", "ppo_lstm"], help="two zoo algo names")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timesteps", type=int, help="env-steps per model (default: the entries' n_timesteps)")
    parser.add_argument("--conf-dir", help="folder of <algo>.yml zoo configs (default: the bundled ones)")
    parser.add_argument("--eval-episodes", type=int, default=20)
    args = parser.parse_args()

    import rl_zoo3.import_envs  # noqa: F401  (registers the zoo's envs)

    th.set_num_threads(1)
    register_zoo()
    with tempfile.TemporaryDirectory() as out:
        argv = ["--env", args.env, "--algos", *args.algos, "--threads", "1"]
        argv += ["--timesteps", str(args.timesteps)] if args.timesteps else []
        argv += ["--conf-dir", args.conf_dir] if args.conf_dir else []
        runs = compare.build_runs(argv, args.seed, out)
        specs = [spec for spec, _, _ in runs]
        built = [(manager, model) for _, manager, model in runs]
        models = [model for _, model in built]
        budget = specs[0].timesteps
        for model in models:
            fixed_budget_progress(model, budget)
        timings = time_learn_interleaved(models, budget)  # the bench's turns, one rollout and update each
        result = {"env": args.env, "seed": args.seed, "timesteps": budget}
        for spec, (manager, model), timing in zip(specs, built, timings, strict=True):
            eval_env = manager.create_envs(1, eval_env=True)
            sync_envs_normalization(model.get_env(), eval_env)
            mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True)
            episodes = [info["r"] for info in model.ep_info_buffer]
            result[spec.algo] = {
                **{key: round(timing[key], 1) for key in ("wall_s", "collect_s", "train_s")},
                "final_eval": round(float(mean), 2),
                "train_return_last_100": round(float(np.mean(episodes)), 2) if episodes else None,
                "last_learning_rate": float(model.lr_schedule(model._current_progress_remaining)),
            }
        result["wall_ratio"] = round(timings[0]["wall_s"] / timings[1]["wall_s"], 3)
    print(json.dumps(result))


if __name__ == "__main__":
    main()

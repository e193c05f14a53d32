"""
Evaluate the final models of a ``sb3-memo compare`` folder with deterministic and with sampled actions.

A deterministic evaluation far below the training return (and below a sampled evaluation) means the policy is
right for some observations and undecided for others: argmax then turns "undecided" into a fixed wrong answer.
A sampled evaluation far below the deterministic one means the policy's sampled actions, the ones it trains
on, fail where its argmax holds. Comparing the sampled evaluation with the last training episodes (the run's
monitor files) separates that from a difference between training-time acting and a fresh evaluation.

    python benchmarks/eval_modes.py runs/compare/<env>-<time> --episodes 40

Every algo of the folder is evaluated (``--algos`` picks some), with the run's ``VecNormalize`` statistics where
it kept them (frozen, rewards in the env's units). Prints one line per run: algo, seed, the deterministic and the
sampled mean return, the mean return of the run's last ``--last`` training episodes (its monitor files) and the
last ``rollout/ep_rew_mean`` of its ``progress.csv``.
"""

from __future__ import annotations

import argparse
import csv
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import rl_zoo3.import_envs  # noqa: F401  (registers CartPoleNoVel-v1 and the other NoVel envs)
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import get_monitor_files, load_results
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

import sb3_memo  # noqa: F401  (registers the sb3_memo/... env ids)
from sb3_memo.zoo import register_zoo


def last_training_return(run_dir: Path) -> float:
    """The last ``rollout/ep_rew_mean`` of the run's ``progress.csv`` (nan without one)."""
    rows = list(csv.DictReader((run_dir / "progress.csv").open())) if (run_dir / "progress.csv").is_file() else []
    values = [float(r["rollout/ep_rew_mean"]) for r in rows if r.get("rollout/ep_rew_mean")]
    return values[-1] if values else float("nan")


def last_monitor_returns(run_dir: Path, n: int) -> np.ndarray:
    """The returns of the run's last ``n`` training episodes over all its envs, by end time (its monitor files)."""
    if not get_monitor_files(str(run_dir)):
        return np.array([])
    return load_results(str(run_dir))["r"].to_numpy()[-n:]


def run_env_kwargs(model_path: Path) -> dict[str, Any]:
    """
    The ``gym.make`` keywords a run's envs were made with, as ``rl_zoo3.enjoy`` reads them: ``--env-kwargs`` from the
    run's ``args.yml``, else an ``env_kwargs`` key of its ``config.yml`` (``--params env_kwargs:...``), else none.
    """
    import yaml

    folder = model_path.with_suffix("")
    for name in ("args.yml", "config.yml"):
        if (folder / name).is_file():
            saved = yaml.load((folder / name).read_text(), Loader=yaml.UnsafeLoader)
            value = dict(saved or {}).get("env_kwargs")  # rl-zoo3 saves both as an OrderedDict
            if isinstance(value, str):
                value = eval(value)  # the zoo's own reading of a string hyperparameter
            if value:
                return dict(value)
    return {}


def make_eval_env(env_id: str, model_path: Path, seed: int) -> VecEnv:
    """One env as the run saw it: its ``env_kwargs`` (:func:`run_env_kwargs`) and frozen ``VecNormalize`` statistics."""
    env = make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=run_env_kwargs(model_path))
    stats = model_path.with_suffix("") / "vecnormalize.pkl"
    if stats.is_file():
        env = VecNormalize.load(str(stats), env)
        env.training, env.norm_reward = False, False
    return env


def final_models(folder: Path, algos: list[str] | None = None) -> Iterator[tuple[str, Path, Any]]:
    """
    The final models of a compare folder (not its checkpoints), loaded on the CPU, in the order of their paths.

    :param folder: The ``--out`` folder of a compare.
    :param algos: The algos to load (``None``: every algo of the folder).
    :return: ``(algo, path of the model's zip, model)`` per run.
    """
    register_zoo()
    from rl_zoo3 import ALGOS

    for path in sorted(folder.glob("zoo/seed*/*/*/*.zip")):
        algo = path.parents[1].name
        if path.stem.startswith(("rl_model_", "best_model")) or (algos and algo not in algos):
            continue
        yield algo, path, ALGOS[algo].load(path, device="cpu")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path, help="the --out folder of a compare")
    parser.add_argument("--algos", nargs="+", default=None, help="algos to evaluate (default: every algo of the folder)")
    parser.add_argument("--episodes", type=int, default=40, help="episodes per evaluation mode")
    parser.add_argument("--last", type=int, default=40, help="training episodes (the last ones) to average")
    parser.add_argument("--seed", type=int, default=123, help="seed of the evaluation env")
    args = parser.parse_args()
    th.set_num_threads(1)
    env_id = json.loads((args.folder / "results.json").read_text())["env"]
    for algo, path, model in final_models(args.folder, args.algos):
        means = []
        for deterministic in (True, False):
            env = make_eval_env(env_id, path, args.seed)
            rewards, _ = evaluate_policy(
                model, env, n_eval_episodes=args.episodes, deterministic=deterministic, return_episode_rewards=True, warn=False
            )
            means.append(float(np.mean(rewards)))
        monitor = last_monitor_returns(path.parent, args.last)
        print(
            f"{algo} {path.parents[2].name}: deterministic {means[0]:.3f}, sampled {means[1]:.3f}, "
            f"last {len(monitor)} training episodes {monitor.mean() if len(monitor) else float('nan'):.3f}, "
            f"ep_rew_mean {last_training_return(path.parent):.3f}"
        )


if __name__ == "__main__":
    main()

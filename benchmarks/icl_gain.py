"""
The in-context gain of the final models of a ``sb3-memo compare`` folder, over many more trials than compare's.

``sb3-memo compare`` reports each final model's in-context gain (the mean return of a trial's episodes 2..K minus
its first episode's) from the evaluation's 20 trials, where one trial more or less moves it by about 0.1. This
re-evaluates every final model of a trial env over ``--trials`` new trials (another env seed) and gives, per run,
the gain with a 95 % percentile-bootstrap interval over trials, and the mean return by episode index. Per algo it
prints the seeds' gains with their interquartile mean. A memoryless policy has no gain in expectation (it cannot
tell the first episode of a trial from a later one, except by the trial's time feature), so its interval is the
yardstick for a memory agent's.

    python benchmarks/icl_gain.py runs/compare/<trial env>-<time> --trials 100

A trial's gain uses its first ``--episodes`` episodes (10 by default): the mean return of episodes 2..K minus the
first's, with ``K`` the number it reached, up to ``--episodes``. A trial with a single episode has no gain and is
left out. ``--metric success`` (or ``spl``) takes the gain of that per-episode value instead of the return;
``--metric return success spl`` reports each from one evaluation.

Where trials finish different numbers of episodes, a late episode index is finished only by the trials whose
earlier episodes were short (often: succeeded), so the mean by episode index rises past the indices every trial
finished, even for a memoryless policy. The gain above takes each trial's own later episodes, which keeps most of
that selection out, but not all of it: the episode that the trial's end cuts off, not counted, is more often a
long, failed one. So each run also gets the balanced gain: over exactly the first ``N`` episodes of every trial,
``N`` the fewest that any trial finished (or ``--balanced N``: then the trials that finished fewer are left out, and
counted), so every episode index is a mean over the same trials; this is the gain ``sb3-memo compare`` reports.
``--json`` keeps every trial's per-episode values, to compute other statistics without evaluating again.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch as th

import sb3_memo  # noqa: F401  (registers the sb3_memo/... env ids)
from sb3_memo.common.callbacks import evaluate_episodes, is_trial_env
from sb3_memo.common.stats import bootstrap_ci, seed_summary


def trial_gains(episode_returns: list[list[float]], episodes: int = 10) -> np.ndarray:
    """
    Each trial's in-context gain: the mean return of its episodes 2..K minus its first, ``K = min(len, episodes)``.

    :param episode_returns: Per trial, its episodes' returns in order.
    :param episodes: The most episodes of a trial that count.
    :return: One gain per trial with at least two episodes.
    """
    gains = [np.mean(r[1:episodes]) - r[0] for r in episode_returns if len(r) >= 2]
    return np.array(gains, dtype=float)


def balanced_gains(episode_returns: list[list[float]], episodes: int | None = None) -> tuple[np.ndarray, int, int]:
    """
    Each trial's gain over the same episode indices for every trial: the mean of episodes ``2..N`` minus the first.

    :param episode_returns: Per trial, its episodes' returns (or another per-episode value) in order.
    :param episodes: ``N``; the trials that finished fewer are left out. ``None``: the fewest any trial finished.
    :return: The gains of the trials kept, ``N``, and how many trials were left out.
    """
    if not episode_returns:
        raise ValueError("no trials to take a gain over")
    n = min(len(r) for r in episode_returns) if episodes is None else int(episodes)
    if n < 2:
        what = "some trial finished" if episodes is None else "N is"
        raise ValueError(
            f"a balanced gain needs two episodes in every trial counted, but {what} {n}: pass --balanced N with "
            "N >= 2 (trials that finished fewer than N episodes are then left out)"
        )
    kept = [r[:n] for r in episode_returns if len(r) >= n]
    gains = np.array([np.mean(r[1:]) - r[0] for r in kept], dtype=float)
    return gains, n, len(episode_returns) - len(kept)


def reached(episode_returns: list[list[float]], episodes: int = 10) -> list[int]:
    """How many trials finished each of the first ``episodes`` episode indices."""
    counts = [sum(len(r) > k for r in episode_returns) for k in range(episodes)]
    return [c for c in counts if c]


def by_episode(episode_returns: list[list[float]], episodes: int = 10) -> list[float]:
    """The mean return by episode index over the trials that reached it, for the first ``episodes`` indices."""
    at_index = [[r[k] for r in episode_returns if len(r) > k] for k in range(episodes)]
    return [float(np.mean(values)) for values in at_index if values]


def evaluate_trials(
    model, env, n_trials: int, metrics: Sequence[str] = ("return",)
) -> tuple[dict[str, list[list[float]]], list[float]]:
    """
    Run ``n_trials`` trials of ``model`` with deterministic actions, one at a time.

    :param model: The agent.
    :param env: A one-env VecEnv of the trial env (seeded once by the caller, so each trial is a new task).
    :param n_trials: Trials to run.
    :param metrics: The keys of ``info["inner_episode"]`` to read per episode: ``return``, and e.g. ``success``.
    :return: Per metric, per trial, its value in each finished episode in order (``info["inner_episode"]``), and
        each trial's return (the episode cut off by the trial's end included).
    """
    episodes: dict[str, list[list[float]]] = {metric: [] for metric in metrics}
    totals = []
    for _ in range(n_trials):
        result = evaluate_episodes(model, env, 1, trial=True, metrics=tuple(metrics))
        for metric in metrics:
            episodes[metric].append([float(v) for v in result["icl"].get(metric, [])])
        totals.append(result["return_mean"])
    return episodes, totals


def _sibling(name: str):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path, help="the --out folder of a compare on a trial env")
    parser.add_argument("--algos", nargs="+", default=None, help="algos to evaluate (default: every algo of the folder)")
    parser.add_argument("--trials", type=int, default=100, help="trials per final model")
    parser.add_argument("--episodes", type=int, default=10, help="the first episodes of a trial that count")
    parser.add_argument("--seed", type=int, default=123, help="seed of the evaluation env (compare's is another)")
    parser.add_argument(
        "--metric",
        nargs="+",
        default=["return"],
        help="the per-episode values the gain is of, from one evaluation: return (default), success, spl",
    )
    parser.add_argument(
        "--balanced",
        type=int,
        default=None,
        metavar="N",
        help="N of the balanced gain, over the same first N episodes of every trial (default: the fewest any trial "
        "finished); trials that finished fewer are left out",
    )
    parser.add_argument("--json", type=Path, default=None, help="also write every trial's per-episode values here")
    args = parser.parse_args()
    th.set_num_threads(1)
    eval_modes = _sibling("eval_modes")  # its loader of final models, and the run's env with its VecNormalize statistics
    env_id = json.loads((args.folder / "results.json").read_text())["env"]
    seeds: dict[tuple[str, str, str], list[float]] = {}
    records = []
    for algo, path, model in eval_modes.final_models(args.folder, args.algos):
        env = eval_modes.make_eval_env(env_id, path, args.seed)
        if not is_trial_env(env):
            raise SystemExit(f"{env_id} does not run trials (no TrialWrapper): it has no in-context gain")
        episodes, totals = evaluate_trials(model, env, args.trials, args.metric)
        run = path.parents[2].name
        records.append(dict(algo=algo, run=run, env_seed=args.seed, episodes=episodes, trial_returns=totals))
        for metric in args.metric:
            returns = episodes[metric]
            gains_of = {"per-trial": trial_gains(returns, args.episodes)}
            try:
                gains_of["balanced"], n, left_out = balanced_gains(returns, args.balanced)
                balanced_over = f"over episodes 1-{n} ({left_out} trials left out)"
            except ValueError as error:  # some trial finished a single episode: only --balanced N >= 2 has a gain
                balanced_over = f"none ({error})"
            parts = []
            for kind, gains in gains_of.items():
                if len(gains) == 0:
                    continue
                low, high = bootstrap_ci(gains, statistic=np.mean)
                seeds.setdefault((algo, metric, kind), []).append(float(gains.mean()))
                parts.append(f"{kind} {gains.mean():+.3f} [{low:+.3f}, {high:+.3f}]")
            curve = ", ".join(
                f"{v:.2f} ({k})"
                for v, k in zip(by_episode(returns, args.episodes), reached(returns, args.episodes), strict=True)
            )
            print(
                f"{algo} {run}: {metric} gains {', '.join(parts)} (per-trial: {len(gains_of['per-trial'])} trials, "
                f"episodes 2-{args.episodes} at most; balanced: {balanced_over}); trial return {np.mean(totals):.2f}; "
                f"by episode (trials reaching it) {curve}"
            )
    for (algo, metric, kind), values in seeds.items():
        summary = seed_summary(values)
        low, high = summary["iqm_ci"]
        per_seed = ", ".join(f"{v:+.3f}" for v in values)
        print(f"{algo}: {kind} {metric} gains per seed {per_seed}; IQM {summary['iqm']:+.3f} [{low:+.3f}, {high:+.3f}]")
    if args.json is not None:
        args.json.write_text(json.dumps(dict(folder=str(args.folder), trials=args.trials, models=records)))


if __name__ == "__main__":
    main()

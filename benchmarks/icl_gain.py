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
``--json`` keeps every trial's per-episode values, to compute other statistics without evaluating again;
``--from-json FILE ...`` reports the gains of such files without evaluating. ``--plot FILE`` draws, per metric, each
run's balanced curve (the mean by episode index over the same trials) and, with success among the metrics, each
other metric's curve after a first success; a thick line is the mean over an algo's seeds.

With ``--metric success spl`` (success and another value) each run also gets that value's gain after a first
success: over the trials whose first episode succeeded, the mean SPL of their later successful episodes (within the
balanced gain's ``N``) minus the first's. Where success is mostly set by the task's layout, a trial that failed its
first episode fails its later ones too, and the gains above are near 0 for any agent; this one asks whether, having
found the target once, the agent goes back more directly. Among one task's successful episodes a memoryless
policy's SPLs are exchangeable, so its gain here is 0 in expectation, up to what the trial's features let it tell
apart (its time feature, the previous reward at an episode's first step).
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


def gains_after_success(successes: list[list[float]], values: list[list[float]], episodes: int) -> np.ndarray:
    """
    Per trial whose first episode succeeded: the mean value of its later successful episodes minus the first's.

    Over episodes ``1..episodes`` only, which every trial counted must have finished. Among the successful episodes
    of one task, a memoryless policy's values (e.g. SPL) are exchangeable, so its gain here is 0 in expectation; a
    memory agent that goes back to where it found the target takes shorter paths after its first success.

    :param successes: Per trial, each episode's success (0 or 1) in order.
    :param values: Per trial, the value compared (e.g. SPL), in the same episodes.
    :param episodes: The episodes of a trial that count (``N`` of the balanced gain, so none is cut off by the trial's end).
    :return: One gain per trial that finished ``episodes`` episodes, succeeded in the first, and in a later one.
    """
    gains = []
    for success, value in zip(successes, values, strict=True):
        if len(success) < episodes or success[0] < 0.5:
            continue
        later = [v for s, v in zip(success[1:episodes], value[1:episodes], strict=True) if s >= 0.5]
        if later:
            gains.append(np.mean(later) - value[0])
    return np.array(gains, dtype=float)


def curve_after_success(successes: list[list[float]], values: list[list[float]], episodes: int) -> list[float]:
    """
    Over the trials whose first episode succeeded, the mean value of episode ``k`` among those that succeeded in it.

    The curve of :func:`gains_after_success`: index 0 is the first episodes' mean, and an index none succeeded in is
    ``nan``. Over episodes ``1..episodes`` of the trials that finished that many.

    :param successes: Per trial, each episode's success (0 or 1) in order.
    :param values: Per trial, the value compared (e.g. SPL), in the same episodes.
    :param episodes: The episodes of a trial that count.
    :return: One mean per episode index.
    """
    kept = [(s, v) for s, v in zip(successes, values, strict=True) if len(s) >= episodes and s[0] >= 0.5]
    at_index = [[v[k] for s, v in kept if s[k] >= 0.5] for k in range(episodes)]
    return [float(np.mean(x)) if x else float("nan") for x in at_index]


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


def report(records: list[dict], metrics: Sequence[str], episodes: int = 10, balanced: int | None = None) -> None:
    """
    Print each model's gains and by-episode curve, then per algo the seeds' gains with their interquartile mean.

    :param records: Per model, ``algo``, ``run``, ``episodes`` (per metric, per trial, the episodes' values) and
        ``trial_returns``, as :func:`main` evaluates them and ``--json`` keeps them.
    :param metrics: The metrics to report, each a key of every record's ``episodes``.
    :param episodes: The most episodes of a trial that count in the per-trial gain.
    :param balanced: ``N`` of the balanced gain (``None``: the fewest any trial finished).
    """
    seeds: dict[tuple[str, str, str], list[float]] = {}
    for record in records:
        algo, run, totals = record["algo"], record["run"], record["trial_returns"]
        for metric in metrics:
            returns = record["episodes"][metric]
            gains_of = {"per-trial": trial_gains(returns, episodes)}
            n = None
            try:
                gains_of["balanced"], n, left_out = balanced_gains(returns, balanced)
                balanced_over = f"over episodes 1-{n} ({left_out} trials left out)"
            except ValueError as error:  # some trial finished a single episode: only --balanced N >= 2 has a gain
                balanced_over = f"none ({error})"
            if n is not None and metric != "success" and "success" in record["episodes"]:
                gains_of["after a first success"] = gains_after_success(record["episodes"]["success"], returns, n)
            parts = []
            for kind, gains in gains_of.items():
                if len(gains) == 0:
                    continue
                low, high = bootstrap_ci(gains, statistic=np.mean)
                seeds.setdefault((algo, metric, kind), []).append(float(gains.mean()))
                parts.append(f"{kind} {gains.mean():+.3f} [{low:+.3f}, {high:+.3f}] ({len(gains)} trials)")
            curve = ", ".join(
                f"{v:.2f} ({k})" for v, k in zip(by_episode(returns, episodes), reached(returns, episodes), strict=True)
            )
            print(
                f"{algo} {run}: {metric} gains {', '.join(parts)} (per-trial: episodes 2-{episodes} at most; balanced: "
                f"{balanced_over}); trial return {np.mean(totals):.2f}; by episode (trials reaching it) {curve}"
            )
    for (algo, metric, kind), values in seeds.items():
        summary = seed_summary(values)
        low, high = summary["iqm_ci"]
        per_seed = ", ".join(f"{v:+.3f}" for v in values)
        print(f"{algo}: {kind} {metric} gains per seed {per_seed}; IQM {summary['iqm']:+.3f} [{low:+.3f}, {high:+.3f}]")


def plot(records: list[dict], metrics: Sequence[str], out: Path, balanced: int | None = None) -> None:
    """
    Draw each run's balanced curve per metric and, with success among the metrics, the curves after a first success.

    :param records: As :func:`report` takes them.
    :param metrics: The metrics to draw.
    :param out: The figure's file.
    :param balanced: ``N`` of the balanced curves (``None``: per run, the fewest episodes any trial finished).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    after = [m for m in metrics if m != "success" and "success" in metrics]
    panels = [(m, False) for m in metrics] + [(m, True) for m in after]
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.4 * rows), squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    algos = list(dict.fromkeys(record["algo"] for record in records))
    for ax, (metric, after_success) in zip(axes.flat, panels, strict=False):  # the grid may have spare axes
        for colour, algo in enumerate(algos):
            curves = []
            for record in (r for r in records if r["algo"] == algo):
                values = record["episodes"][metric]
                n = balanced or min(len(v) for v in values)
                if after_success:
                    curve = curve_after_success(record["episodes"]["success"], values, n)
                else:
                    curve = [float(np.mean([v[k] for v in values if len(v) >= n])) for k in range(n)]
                curves.append(curve)
                ax.plot(range(1, n + 1), curve, color=f"C{colour}", alpha=0.35, lw=1)
            n = min(len(c) for c in curves)
            mean = np.nanmean([c[:n] for c in curves], axis=0)
            ax.plot(range(1, n + 1), mean, color=f"C{colour}", lw=2.5, marker="o", label=f"{algo} ({len(curves)})")
            ax.set_xticks(range(1, n + 1))
        ax.set_xlabel("episode of the trial")
        ax.set_title(f"{metric}, after a first success" if after_success else f"{metric}, every trial")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path, nargs="?", help="the --out folder of a compare on a trial env")
    parser.add_argument("--algos", nargs="+", default=None, help="algos to evaluate (default: every algo of the folder)")
    parser.add_argument("--trials", type=int, default=100, help="trials per final model")
    parser.add_argument("--episodes", type=int, default=10, help="the first episodes of a trial that count")
    parser.add_argument("--seed", type=int, default=123, help="seed of the evaluation env (compare's is another)")
    parser.add_argument(
        "--metric",
        nargs="+",
        default=None,
        help="the per-episode values the gain is of, from one evaluation: return (default), success, spl, length; with "
        "success and another, also that one's gain after a first-episode success",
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
    parser.add_argument("--plot", type=Path, default=None, metavar="FILE", help="also draw the by-episode curves here")
    parser.add_argument(
        "--from-json",
        type=Path,
        nargs="+",
        default=None,
        metavar="FILE",
        help="report the gains of earlier --json files instead of evaluating (their metrics, or --metric if given)",
    )
    args = parser.parse_args()
    if args.from_json is not None:
        saved = [json.loads(path.read_text()) for path in args.from_json]
        records = [record for data in saved for record in data["models"]]
        metrics = args.metric or (list(records[0]["episodes"]) if records else [])
        missing = sorted({m for record in records for m in metrics if m not in record["episodes"]})
        if missing:
            raise SystemExit(f"{missing} not in the --from-json files: evaluate again with --metric {' '.join(missing)}")
        report(records, metrics, args.episodes, args.balanced)
        if args.plot is not None:
            plot(records, metrics, args.plot, args.balanced)
        return
    if args.folder is None:
        parser.error("give a compare folder to evaluate, or --from-json FILE")
    metrics = args.metric or ["return"]
    th.set_num_threads(1)
    eval_modes = _sibling("eval_modes")  # its loader of final models, and the run's env with its VecNormalize statistics
    env_id = json.loads((args.folder / "results.json").read_text())["env"]
    records = []
    for algo, path, model in eval_modes.final_models(args.folder, args.algos):
        env = eval_modes.make_eval_env(env_id, path, args.seed)
        if not is_trial_env(env):
            raise SystemExit(f"{env_id} does not run trials (no TrialWrapper): it has no in-context gain")
        episodes, totals = evaluate_trials(model, env, args.trials, metrics)
        records.append(dict(algo=algo, run=path.parents[2].name, env_seed=args.seed, episodes=episodes, trial_returns=totals))
    report(records, metrics, args.episodes, args.balanced)
    if args.plot is not None:
        plot(records, metrics, args.plot, args.balanced)
    if args.json is not None:
        args.json.write_text(json.dumps(dict(folder=str(args.folder), trials=args.trials, models=records)))


if __name__ == "__main__":
    main()

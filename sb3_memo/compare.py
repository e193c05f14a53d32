"""
``sb3-memo compare``: train algorithms from the zoo configs on one env, over seeds, and compare them.

Top to bottom:

1. **Check the input** in this process (:func:`plan_runs`): the env id, the algorithms, the seeds and every
   algorithm's config entry for the env (``zoo_configs/<algo>.yml``). Where our file (or the zoo's) has no entry,
   the algorithm gets :func:`matched_default_entry`: one set of PPO settings and one budget for every algorithm.
   Bad input is one line on stderr.
2. **Run** every (algorithm, seed) in its own spawned process, up to ``--jobs`` at a time (:func:`train_and_evaluate`).
   A run is rl-zoo3's own pipeline: its ``ExperimentManager`` reads and preprocesses the hyperparameters (schedules,
   ``normalize``, ``policy_kwargs``, wrappers) and builds the envs and the model, as ``python -m sb3_memo.zoo train``
   would, and saves the model in the zoo's layout. The callback of :func:`make_eval_callback` evaluates it every
   ``timesteps / n_evals`` env-steps on separate eval envs (fixed eval seeds, so every run meets the same tasks)
   and then saves the run's checkpoint (:func:`save_checkpoint`), which ``--resume`` continues from
   (:func:`find_checkpoint`); the final model is also evaluated under each ``--stream-window``.
3. **Watch**: a rich live view with one progress bar per run and a status table.
4. **Report** (:func:`summarize`, :func:`write_outputs`): a final table (mean +- std over seeds of the eval return,
   success and SPL where the env reports them, at fixed checkpoints and at the end; env-steps to a threshold;
   env-steps/s; wall time; peak RSS), ``results.json``, ``results.csv``, PNG figures and the ``evaluations/`` folder
   that rl-zoo3's plotting scripts read. Results are written after every finished run, so an interrupted comparison
   keeps what finished.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime as dt
import json
import math
import multiprocessing as mp
import os
import platform
import queue
import resource
import shutil
import signal
import threading
import sys
import time
import traceback
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_memo.common.stats import seed_summary
from sb3_memo.zoo import CONFIG_DIR

CHECKPOINTS = (0.25, 0.5, 0.75)  # fractions of the budget reported beside the final evaluation
EVAL_SEED = 10_000  # eval envs are reseeded with this before every evaluation: every run meets the same tasks
QUICK_FRACTION = 0.1  # --quick trains for this share of the config's n_timesteps (unless --timesteps is given)
SMOKE_STEPS = 4096  # --smoke: enough env-steps to see every part of a setup run, nothing learnt
# Default "solved" levels for env-steps-to-threshold (--threshold overrides; envs not listed get none):
DEFAULT_THRESHOLDS: dict[str, float] = {
    "CartPoleNoVel-v1": 475.0,  # CartPole-v1's reward threshold
    "PendulumNoVel-v1": -400.0,  # the zoo's ppo_lstm reaches -218 +- 140 at 100k steps
    **{f"sb3_memo/TMaze{length}-v0": 0.9 for length in (50, 200, 1000)},  # 0.5 is chance, 1.0 perfect recall
    "sb3_memo/TMaze50Trial-v0": 3.6,  # 4 episodes of T-Maze 50: 90 % of them right
}


#: The matched default pair: the PPO settings and budget that every algorithm of MATCHED_DEFAULT_ALGOS gets on an env
#: whose config file (one compare reads by default) has no entry. The values are the shared constructor defaults of
#: MemoPPO and RecurrentPPO, written out so that a changed default cannot unmatch them, with 8 envs and the budget
#: of the bundled files' ``default:`` entries.
MATCHED_DEFAULT: dict[str, Any] = {
    "n_envs": 8,
    "n_timesteps": 1_000_000,
    "n_steps": 128,
    "batch_size": 128,
    "n_epochs": 10,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "learning_rate": 3e-4,
    "normalize": False,
}
#: Each algorithm's own network defaults; only the variant of memo_fct and memo_rmt has to be said.
MATCHED_DEFAULT_ALGOS: dict[str, dict[str, Any]] = {
    "memo_ppo": {},
    "memo_fct": {"policy_kwargs": "dict(memory_kwargs=dict(variant='fct'))"},
    "memo_rmt": {"policy_kwargs": "dict(memory_kwargs=dict(variant='rmt'))"},
    "ppo_lstm": {},
    "ppo": {},
}
CHECKPOINT_DIR = "checkpoint"  # the folder, in a run's folder, of its latest checkpoint
# For tests: a run kills its own process (SIGKILL) right after saving the checkpoint of this evaluation, as a crash.
KILL_AFTER_EVALS_ENV = "SB3_MEMO_COMPARE_KILL_AFTER_EVALS"


class CompareError(ValueError):
    """Bad input for ``sb3-memo compare``: reported as one line, without a traceback."""


# ------------------------------------------------------------------ 1. the plan
@dataclass
class RunSpec:
    """One training run of a comparison (everything a worker process needs)."""

    algo: str
    env_id: str
    seed: int
    config: str
    timesteps: int
    n_evals: int
    eval_episodes: int
    n_eval_envs: int
    eval_trial_steps: int | None
    stream_windows: list[int]
    hyperparams: dict[str, Any]
    out_dir: str
    threads: int
    command: str = ""
    entry: dict[str, Any] = field(default_factory=dict)
    matched_default: bool = False
    resume: str | None = None
    name: str = ""  # the run's name in reports (default: ``algo``), for several configs of one algo (sb3-memo ablate)

    @property
    def label(self) -> str:
        """The run's name in records, tables and figures: ``name``, else ``algo``."""
        return self.name or self.algo

    @property
    def key(self) -> str:
        return f"{self.label}/seed{self.seed}"


def config_entry(config: Path, env_id: str) -> dict[str, Any] | None:
    """
    The entry for ``env_id`` in a zoo config file (never its ``default`` entry: compared budgets must be explicit).

    :param config: A zoo YAML file.
    :param env_id: The env id (the entry's key).
    :return: The entry, or ``None`` when the file has none for ``env_id``.
    :raise CompareError: When the file is missing or unreadable.
    """
    import yaml

    if not config.is_file():
        raise CompareError(f"config file {config} not found")
    try:
        entries = yaml.safe_load(config.read_text())
    except yaml.YAMLError as error:
        raise CompareError(f"config file {config} is not valid YAML: {str(error).splitlines()[0]}") from error
    if not isinstance(entries, dict) or not isinstance(entries.get(env_id), dict):
        return None
    return entries[env_id]


def matched_default_entry(algo: str, observation_space: Any) -> dict[str, Any]:
    """
    The entry of ``algo`` in the matched default pair: ``MATCHED_DEFAULT`` and the algorithm's own network.

    :param algo: One of ``MATCHED_DEFAULT_ALGOS``.
    :param observation_space: The env's observation space, which picks the policy (``Mlp``, ``Cnn`` or ``MultiInput``).
    :return: A config entry, as a zoo YAML file would hold it.
    """
    from gymnasium import spaces
    from stable_baselines3.common.preprocessing import is_image_space

    if isinstance(observation_space, spaces.Dict):
        kind = "MultiInput"
    elif is_image_space(observation_space, check_channels=False):
        kind = "Cnn"
    else:
        kind = "Mlp"
    policy = f"{kind}LstmPolicy" if algo == "ppo_lstm" else f"{kind}Policy"
    return {**MATCHED_DEFAULT, "policy": policy, **MATCHED_DEFAULT_ALGOS[algo]}


def describe_default(algo: str, config: str, env_id: str) -> str:
    """The line that says ``algo`` gets the matched default pair on ``env_id``."""
    settings = ", ".join(f"{k} {v}" for k, v in MATCHED_DEFAULT.items() if k != "normalize")
    return (
        f"no entry for {env_id} in {Path(config).name}: using the matched default pair for {algo} ({settings}, "
        f"no normalisation; {algo}'s own network defaults)"
    )


def config_path(algo: str, conf_dir: str | None = None) -> Path:
    """
    The config file of ``algo``: ``<conf_dir>/<algo>.yml``, else ours (``zoo_configs/``), else rl-zoo3's own.

    :param algo: A zoo algorithm name.
    :param conf_dir: A folder of ``<algo>.yml`` files given with ``--conf-dir`` (then the only place looked at).
    :return: The path (it may not exist when ``conf_dir`` is given).
    """
    if conf_dir is not None:
        return Path(conf_dir) / f"{algo}.yml"
    ours = CONFIG_DIR / f"{algo}.yml"
    if ours.is_file():
        return ours
    import rl_zoo3

    theirs = Path(rl_zoo3.__file__).parent / "hyperparams" / f"{algo}.yml"
    return theirs if theirs.is_file() else ours


def is_trial_env(env_id: str, env_kwargs: dict[str, Any] | None = None) -> bool:
    """Whether ``gym.make(env_id)`` returns a :class:`~sb3_memo.common.wrappers.TrialWrapper` env."""
    return _env_facts(env_id, env_kwargs)[0]


def _env_facts(env_id: str, env_kwargs: dict[str, Any] | None = None) -> tuple[bool, Any]:
    # Whether the env is a trial env, and its observation space, from one gym.make.
    import gymnasium as gym

    from sb3_memo.common.wrappers import TrialWrapper

    env = gym.make(env_id, **(env_kwargs or {}))
    try:
        layer = env
        while isinstance(layer, gym.Wrapper):
            if isinstance(layer, TrialWrapper):
                return True, env.observation_space
            layer = layer.env
        return False, env.observation_space
    finally:
        env.close()


def _entries(
    configs: dict[str, Path], env_id: str, own_files: bool, observation_space: Any
) -> tuple[dict[str, dict[str, Any]], set[str]]:
    # Each algo's entry, and the algos that got the matched default pair for want of one.
    entries, defaulted = {}, set()
    for algo, path in configs.items():
        entry = config_entry(path, env_id)
        if entry is None:
            # Files of the user's own (--conf-dir) must say what they compare; ours get the matched default pair.
            if own_files or algo not in MATCHED_DEFAULT_ALGOS:
                covered = "" if own_files else f"; the matched default pair covers {', '.join(MATCHED_DEFAULT_ALGOS)}"
                raise CompareError(
                    f"config file {path} has no entry {env_id!r} (compare needs an explicit entry per env; "
                    f"'default' is not used{covered})"
                )
            entry = matched_default_entry(algo, observation_space)
            defaulted.add(algo)
        entries[algo] = entry
    return entries, defaulted


def plan_runs(args: argparse.Namespace) -> list[RunSpec]:
    """
    Check the command's input and list its runs: every algorithm for every seed.

    :param args: Parsed ``sb3-memo compare`` options.
    :return: The runs, seed-major (``seed 0`` of every algorithm first), so early results cover every algorithm.
    :raise CompareError: On bad input, with a one-line message.
    """
    import gymnasium as gym
    import rl_zoo3.import_envs  # noqa: F401  (registers CartPoleNoVel-v1 and the other NoVel envs)
    from rl_zoo3.utils import ALGOS

    from sb3_memo.zoo import register_zoo

    register_zoo()
    if args.seeds < 1:
        raise CompareError(f"--seeds must be >= 1, got {args.seeds}")
    if args.timesteps is not None and args.timesteps < 1:
        raise CompareError(f"--timesteps must be >= 1, got {args.timesteps}")
    if args.env not in gym.envs.registry:
        raise CompareError(f"unknown env {args.env!r} (not in the gymnasium registry; our ids start with 'sb3_memo/')")
    for algo in args.algos:
        if algo not in ALGOS:
            raise CompareError(f"unknown algo {algo!r}: use one of {sorted(ALGOS)}")
    for name in ("n_evals", "eval_episodes", "jobs"):
        if getattr(args, name) < 1:
            raise CompareError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if any(window < 1 for window in args.stream_window):
        raise CompareError(f"--stream-window values must be >= 1, got {args.stream_window}")
    try:
        trial, observation_space = _env_facts(args.env)
    except Exception as error:
        raise CompareError(f"cannot make env {args.env!r}: {type(error).__name__}: {error}") from error
    if args.eval_trial_steps is not None and (args.eval_trial_steps < 1 or not trial):
        raise CompareError(
            f"--eval-trial-steps needs a trial env and a value >= 1 ({args.env!r} is "
            f"{'a trial env' if trial else 'not a trial env'}, got {args.eval_trial_steps})"
        )

    configs = {algo: config_path(algo, args.conf_dir) for algo in args.algos}
    entries, defaulted = _entries(configs, args.env, args.conf_dir is not None, observation_space)
    budgets = {algo: int(float(entry.get("n_timesteps", 0))) for algo, entry in entries.items()}
    if args.timesteps is not None:
        timesteps = args.timesteps
    else:
        timesteps = max(budgets.values())
        if getattr(args, "smoke", False):
            timesteps = SMOKE_STEPS
        elif args.quick:
            timesteps = max(int(timesteps * QUICK_FRACTION), 1)
    if timesteps < 1:
        raise CompareError(f"no budget: give --timesteps (the config entries for {args.env!r} have no n_timesteps)")

    jobs = min(args.jobs, args.seeds * len(args.algos))
    threads = args.threads or max(1, (os.cpu_count() or 1) // jobs)
    return [
        RunSpec(
            algo=algo,
            env_id=args.env,
            seed=seed,
            config=str(configs[algo]),
            timesteps=timesteps,
            n_evals=args.n_evals,
            eval_episodes=args.eval_episodes,
            n_eval_envs=min(args.eval_episodes, 8),
            eval_trial_steps=args.eval_trial_steps,
            stream_windows=list(args.stream_window),
            hyperparams=dict(args.params or {}),
            out_dir=str(args.out),
            threads=threads,
            command=getattr(args, "command_line", ""),
            entry=entries[algo],
            matched_default=algo in defaulted,
        )
        for seed in range(args.seeds)
        for algo in args.algos
    ]


# ------------------------------------------------------------------ 2. one run (in a worker process)
_messages: Any = None  # the queue to the parent, set in each worker process by _worker_main


def _report(*message: Any) -> None:
    if _messages is not None:
        with contextlib.suppress(Exception):
            _messages.put_nowait(message)


def _finite(value: float) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def evaluate(model: Any, env: Any, n_episodes: int, trial: bool = False) -> dict[str, Any]:
    """
    Evaluate ``model`` for ``n_episodes`` episodes (trials, for trial envs) with deterministic actions.

    :param model: The agent.
    :param env: The eval VecEnv (reseeded with ``EVAL_SEED`` first, so every evaluation meets the same tasks).
    :param n_episodes: Episodes (trials) to run.
    :param trial: ``env`` is a trial env (:class:`~sb3_memo.common.wrappers.TrialWrapper`): per-trial metrics.
    :return: ``return_mean``, ``return_std``, ``success`` and ``spl`` (``None`` where the env reports none),
        ``episode_returns`` and ``episode_lengths``, and for trial envs ``icl``: per metric, its mean by episode
        index within the trial.
    """
    from stable_baselines3.common.evaluation import evaluate_policy

    inner: dict[tuple[int, int], list[dict[str, Any]]] = defaultdict(list)
    successes: list[float] = []

    def collect(locals_: dict[str, Any], _globals: dict[str, Any]) -> None:
        info, i = locals_["info"], locals_["i"]
        episode = info.get("inner_episode")
        if episode is not None:
            inner[(i, int(locals_["episode_counts"][i]))].append(episode)
        elif locals_["done"] and "success" in info:
            successes.append(float(info["success"]))

    env.seed(EVAL_SEED)
    returns, lengths = evaluate_policy(
        model, env, n_eval_episodes=n_episodes, deterministic=True, return_episode_rewards=True, callback=collect, warn=False
    )
    result: dict[str, Any] = {"return_mean": float(np.mean(returns)), "return_std": float(np.std(returns))}
    result["episode_returns"], result["episode_lengths"] = [float(r) for r in returns], [int(n) for n in lengths]
    result["success"], result["spl"] = _mean(successes), None
    if trial:
        # A trial's success (SPL) is the mean over its finished episodes (TrialWrapper does not report the one cut off
        # by the trial end); a trial with no finished episode counts 0, as it reached no goal.
        targets = [(n_episodes + i) // env.num_envs for i in range(env.num_envs)]  # evaluate_policy's split
        trials = [inner.get((i, k), []) for i in range(env.num_envs) for k in range(targets[i])]
        for metric in ("success", "spl"):
            reported = any(metric in e for t in trials for e in t)
            per_trial = [np.mean([e[metric] for e in t if metric in e] or [0.0]) for t in trials]
            result[metric] = _mean(per_trial) if reported else None
        result["icl"] = icl_curve(trials)
    return result


def icl_curve(trials: list[list[dict[str, Any]]]) -> dict[str, list[float | None]]:
    """Mean ``return``, ``success`` and ``spl`` by inner-episode index over trials, and how many trials reached it."""
    length = max((len(t) for t in trials), default=0)
    curve: dict[str, list[float | None]] = {"n_trials": [sum(len(t) > k for t in trials) for k in range(length)]}
    for metric in ("return", "success", "spl"):
        column = [[float(t[k][metric]) for t in trials if len(t) > k and metric in t[k]] for k in range(length)]
        if any(column):
            curve[metric] = [_mean(values) for values in column]
    return curve


@contextlib.contextmanager
def stream_window(model: Any, window: int) -> Iterator[None]:
    """
    Act with a streaming KV budget of ``window`` tokens (MemoPPO ``memo`` and ``fct`` variants), then restore.

    Only the acting path reads it: the memory cores' ``config.stream_window``, picked up by the fresh state that
    ``predict`` builds for an evaluation.

    :param model: A MemoPPO model.
    :param window: The budget ``T`` (for ``memo``: ``T - l_seg`` memory tokens plus the current segment).
    """
    policy = model.policy
    cores = [core for core in (policy.memory, policy.critic_memory) if core is not None]
    saved = [core.config for core in cores]
    try:
        for core in cores:
            core.config = core.config.replace(stream_window=window)  # validated: ValueError names the fix
        yield
    finally:
        for core, config in zip(cores, saved, strict=True):
            core.config = config


def make_eval_callback(
    spec: RunSpec,
    eval_env: Any,
    trial: bool,
    log_path: str | None = None,
    on_evaluation: Callable[[Any], None] | None = None,
) -> Any:
    """
    The SB3 callback of a run: periodic evaluation, time accounting and progress messages.

    With ``log_path``, every evaluation also rewrites ``<log_path>/evaluations.npz`` in the format of SB3's
    ``EvalCallback`` (``timesteps``, ``results`` and ``ep_lengths``, one row per evaluation), which rl-zoo3's
    plotting scripts read.

    :param spec: The run.
    :param eval_env: The eval VecEnv.
    :param trial: ``eval_env`` is a trial env.
    :param log_path: The folder of ``evaluations.npz`` (``None``: not written).
    :param on_evaluation: Called with the callback after each periodic evaluation (not the final one), e.g. to save
        a checkpoint.
    :return: The callback; its ``restore(state)`` continues from a checkpoint's evaluations.
    """
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import sync_envs_normalization

    class _EvalCallback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.evaluations: list[dict[str, Any]] = []
            self.npz: dict[str, list] = {"timesteps": [], "results": [], "ep_lengths": []}
            self.eval_seconds = 0.0
            self.every = spec.timesteps / spec.n_evals
            self._next = 1
            self._last_report = 0.0
            self._start = time.perf_counter()
            self._start_steps = 0

        def restore(self, state: dict[str, Any]) -> None:
            self.evaluations = list(state["evaluations"])
            self.npz = {k: list(v) for k, v in state["npz"].items()}
            self._next = len(self.evaluations) + 1
            self._start_steps = int(state["env_steps"])

        def evaluate_now(self) -> dict[str, Any]:
            start = time.perf_counter()
            sync_envs_normalization(self.model.get_env(), eval_env)
            result = {"env_steps": int(self.model.num_timesteps), **evaluate(self.model, eval_env, spec.eval_episodes, trial)}
            self.npz["timesteps"].append(result["env_steps"])
            self.npz["results"].append(result.pop("episode_returns"))
            self.npz["ep_lengths"].append(result.pop("episode_lengths"))
            if log_path is not None:
                np.savez(Path(log_path) / "evaluations.npz", **{k: np.array(v) for k, v in self.npz.items()})
            self.evaluations.append(result)
            self.eval_seconds += time.perf_counter() - start
            _report("eval", spec.key, result["env_steps"], result["return_mean"], result["success"])
            return result

        def fps(self) -> float:
            seconds = time.perf_counter() - self._start - self.eval_seconds
            return (self.model.num_timesteps - self._start_steps) / max(seconds, 1e-9)

        def _on_step(self) -> bool:
            if self._next <= spec.n_evals and self.num_timesteps >= self._next * self.every - 0.5:
                self._next += 1
                if self._next <= spec.n_evals:  # the last one runs on the final model, after learn()
                    self.evaluate_now()
                    if on_evaluation is not None:
                        on_evaluation(self)
            now = time.perf_counter()
            if now - self._last_report > 0.5:
                self._last_report = now
                _report("progress", spec.key, int(self.num_timesteps), self.fps())
            return True

    return _EvalCallback()


def _zoo_args(spec: RunSpec) -> argparse.Namespace:
    # What rl-zoo3 saves as args.yml (enjoy reads env_kwargs from it): the compare run as zoo train options.
    return argparse.Namespace(
        algo=spec.algo,
        env=spec.env_id,
        seed=spec.seed,
        n_timesteps=spec.timesteps,
        conf_file=spec.config,
        hyperparams=spec.hyperparams or None,
        env_kwargs=None,
        eval_env_kwargs=None,
        log_folder=str(Path(spec.out_dir) / "zoo" / f"seed{spec.seed}"),
        compare=True,
    )


def run_fingerprint(spec: RunSpec) -> dict[str, Any]:
    """
    What a checkpoint must share with a run to be continued by it: the comparison's settings and the config entry.

    :param spec: The run.
    :return: A JSON-able dict, as a checkpoint's ``state.json`` holds it.
    """
    fingerprint = {
        "algo": spec.algo,
        "env_id": spec.env_id,
        "seed": spec.seed,
        "timesteps": spec.timesteps,
        "n_evals": spec.n_evals,
        "eval_episodes": spec.eval_episodes,
        "n_eval_envs": spec.n_eval_envs,
        "eval_trial_steps": spec.eval_trial_steps,
        "stream_windows": spec.stream_windows,
        "hyperparams": {k: repr(v) for k, v in spec.hyperparams.items()},
        "entry": spec.entry,
    }
    return json.loads(json.dumps(fingerprint, default=str))


def save_checkpoint(run_dir: Path, env_name: str, model: Any, state: dict[str, Any]) -> Path:
    """
    Save a run's checkpoint as ``<run_dir>/checkpoint/``, replacing the previous one.

    It holds ``model.zip``, ``<env_name>/vecnormalize.pkl`` when the run normalises (where rl-zoo3's
    ``--trained-agent`` looks for it), a copy of ``progress.csv`` and ``state.json`` (``state`` plus the sizes of the
    monitor files). The new set is written beside the old one and swapped in by renames, so a crash while saving
    leaves one complete checkpoint.

    :param run_dir: The run's folder (the zoo's ``save_path``).
    :param env_name: The zoo's name of the env (its id with ``/`` replaced).
    :param model: The model.
    :param state: What compare needs to continue: ``fingerprint``, ``env_steps``, ``evaluations``, ``npz``, timings.
    :return: The checkpoint folder.
    """
    final, new, old = (run_dir / f"{CHECKPOINT_DIR}{suffix}" for suffix in ("", ".new", ".old"))
    shutil.rmtree(new, ignore_errors=True)
    new.mkdir()
    model.save(new / "model.zip")
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        (new / env_name).mkdir()
        vec_normalize.save(str(new / env_name / "vecnormalize.pkl"))
    if (run_dir / "progress.csv").is_file():  # the logger flushes every row
        shutil.copyfile(run_dir / "progress.csv", new / "progress.csv")
    monitors = {path.name: path.stat().st_size for path in run_dir.glob("*.monitor.csv")}  # flushed every episode
    (new / "state.json").write_text(json.dumps({**state, "monitor_sizes": monitors}, default=str) + "\n")
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
    new.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def read_checkpoint(folder: Path) -> dict[str, Any] | None:
    """A checkpoint's ``state.json``, or ``None`` when ``folder`` holds no complete checkpoint."""
    try:
        state = json.loads((folder / "state.json").read_text())
    except (OSError, ValueError):
        return None
    return state if isinstance(state, dict) and (folder / "model.zip").is_file() else None


def find_checkpoint(spec: RunSpec) -> Path | None:
    """
    The checkpoint that ``spec`` continues from: the newest run folder's of this algorithm, seed and env whose
    fingerprint (:func:`run_fingerprint`) is the run's.

    :param spec: The run.
    :return: The checkpoint folder, or ``None`` (the run starts from scratch).
    """
    from huggingface_sb3 import EnvironmentName

    name = str(EnvironmentName(spec.env_id))
    root = Path(spec.out_dir) / "zoo" / f"seed{spec.seed}" / spec.algo
    runs = [(int(f.name[len(name) + 1 :]), f) for f in root.glob(f"{name}_*") if f.name[len(name) + 1 :].isdigit()]
    wanted = run_fingerprint(spec)
    for _, folder in sorted(runs, reverse=True):
        # checkpoint.old is complete only when a save died between its two renames
        for candidate in (folder / CHECKPOINT_DIR, folder / f"{CHECKPOINT_DIR}.old"):
            state = read_checkpoint(candidate)
            if state is not None and state.get("fingerprint") == wanted:
                return candidate
    return None


def _peak_rss_mb() -> float:
    # Peak resident memory of this worker process (a fresh process per run); Linux reports KiB, macOS bytes.
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (2**20 if sys.platform == "darwin" else 2**10)


def train_and_evaluate(spec: RunSpec) -> dict[str, Any]:
    """
    One run, in a worker process: rl-zoo3 builds the envs and the model from the config; train, evaluate, save.

    Output of the zoo and of training goes to ``<out>/logs/<algo>-seed<k>.log`` (appended to when the run continues
    from a checkpoint). Errors do not escape: the run is reported as ``failed`` with a one-line message (the
    traceback is in the log).

    :param spec: The run (``spec.resume``: the checkpoint to continue from).
    :return: The run's record (see ``results.json`` in the compare guide).
    """
    started = time.perf_counter()
    _report("start", spec.key, os.getpid())
    record: dict[str, Any] = {"algo": spec.label, "seed": spec.seed, "status": "failed", "evaluations": []}
    log_path = Path(spec.out_dir) / "logs" / f"{spec.label}-seed{spec.seed}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    mode = "a" if spec.resume else "w"
    with open(log_path, mode, buffering=1) as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        try:
            record.update(_train_and_evaluate(spec, started))
            record["status"] = "done"
        except Exception as error:
            traceback.print_exc()
            message = str(error).strip().splitlines()[0] if str(error).strip() else ""
            record["error"] = f"{type(error).__name__}: {message} (see {log_path})"
    # A continued run counts its time and memory up to the checkpoint too.
    record["wall_s"] = time.perf_counter() - started + record.pop("prior_wall_s", 0.0)
    record["peak_rss_mb"] = max(_peak_rss_mb(), record.pop("prior_peak_rss_mb", 0.0))
    record["log"] = str(log_path)
    return record


def _continue_csv(logger: Any, earlier: Path) -> None:
    # SB3's CSV writer truncates its file: give it the checkpoint's rows and header keys, so that it appends.
    from stable_baselines3.common.logger import CSVOutputFormat

    text = earlier.read_text() if earlier.is_file() else ""
    if not text:
        return
    for output in logger.output_formats:
        if isinstance(output, CSVOutputFormat):
            output.keys = text.splitlines()[0].split(output.separator)
            output.file.write(text)
            output.file.flush()


def _train_and_evaluate(spec: RunSpec, started: float) -> dict[str, Any]:
    import rl_zoo3.import_envs  # noqa: F401
    import torch as th
    from rl_zoo3.exp_manager import ExperimentManager

    from sb3_memo.common.policies import MemoActorCriticPolicy
    from sb3_memo.common.wrappers import TrialWrapper
    from sb3_memo.zoo import register_zoo

    th.set_num_threads(spec.threads)
    register_zoo()
    checkpoint = Path(spec.resume) if spec.resume else None
    prior = read_checkpoint(checkpoint) if checkpoint is not None else None
    if checkpoint is not None and prior is None:
        raise RuntimeError(f"checkpoint {checkpoint} is incomplete")
    args = _zoo_args(spec)
    manager = ExperimentManager(
        args,
        spec.algo,
        spec.env_id,
        args.log_folder,
        n_timesteps=spec.timesteps,
        eval_freq=-1,  # evaluation is ours (make_eval_callback)
        hyperparams=args.hyperparams,
        seed=spec.seed,
        log_interval=-1,  # the algorithm's default
        verbose=0,
        config=spec.config,
        # The zoo's own continue-training path: Algo.load(path, env=...) and the VecNormalize statistics beside it.
        trained_agent=str(checkpoint / "model.zip") if checkpoint is not None else "",
    )
    if checkpoint is not None and prior is not None:
        print(f"resuming from {checkpoint} at {prior['env_steps']:,} env-steps")
        # The run goes on in its own folder, the monitor files cut back to the checkpoint and appended to.
        run_dir = checkpoint.parent
        manager.save_path, manager.params_path = str(run_dir), str(run_dir / str(manager.env_name))
        for name, size in prior.get("monitor_sizes", {}).items():
            if (run_dir / name).is_file() and (run_dir / name).stat().st_size > size:
                with open(run_dir / name, "r+b") as f:
                    f.truncate(size)
        manager.monitor_kwargs = {**manager.monitor_kwargs, "override_existing": False}
    model, _ = manager.setup_experiment()
    # SB3's own logger as a CSV in the run folder: every train/ diagnostic, one row per update.
    from stable_baselines3.common.logger import configure

    Path(manager.save_path).mkdir(parents=True, exist_ok=True)
    logger = configure(manager.save_path, ["csv"])
    if checkpoint is not None:
        _continue_csv(logger, checkpoint / "progress.csv")
    model.set_logger(logger)
    if spec.command:  # rl-zoo3 wrote this worker's spawn line; the user ran the compare command
        (Path(manager.params_path) / "command.txt").write_text(spec.command + "\n")
    eval_kwargs = dict(manager.env_kwargs)
    if spec.eval_trial_steps is not None:
        eval_kwargs["trial_steps"] = spec.eval_trial_steps
    manager.eval_env_kwargs = eval_kwargs
    eval_env = manager.create_envs(spec.n_eval_envs, eval_env=True)
    trial = eval_env.env_is_wrapped(TrialWrapper)[0]
    before = prior or {}
    resumed_from = [*before.get("resumed_from", []), before["env_steps"]] if prior else []
    kill_after = os.environ.get(KILL_AFTER_EVALS_ENV)

    def save(callback: Any) -> None:
        now = time.perf_counter()
        state = {
            "fingerprint": run_fingerprint(spec),
            "env_steps": int(model.num_timesteps),
            "evaluations": callback.evaluations,
            "npz": callback.npz,
            "train_s": before.get("train_s", 0.0) + now - learn_start - callback.eval_seconds,
            "eval_s": before.get("eval_s", 0.0) + callback.eval_seconds,
            "wall_s": before.get("wall_s", 0.0) + now - started,
            "peak_rss_mb": max(_peak_rss_mb(), before.get("peak_rss_mb", 0.0)),
            "resumed_from": resumed_from,
        }
        save_checkpoint(Path(manager.save_path), str(manager.env_name), model, state)
        if kill_after is not None and len(callback.evaluations) == int(kill_after):
            sys.stdout.flush()
            os.kill(os.getpid(), getattr(signal, "SIGKILL", signal.SIGTERM))

    callback = make_eval_callback(spec, eval_env, trial, log_path=manager.save_path, on_evaluation=save)
    if prior is not None:
        callback.restore(prior)
    manager.callbacks.append(callback)

    learn_start = time.perf_counter()
    if prior is None:
        manager.learn(model)
    else:
        # ExperimentManager.learn restarts the step counter: a continued run keeps it, and so its schedules and logger.
        try:
            remaining = max(spec.timesteps - int(model.num_timesteps), 0)
            model.learn(remaining, callback=manager.callbacks, reset_num_timesteps=False)
        finally:
            model.env.close()
    train_s = before.get("train_s", 0.0) + time.perf_counter() - learn_start - callback.eval_seconds
    callback.evaluate_now()  # the final evaluation
    manager.save_trained_model(model)

    streaming = []  # only MemoPPO has a KV window (RecurrentPPO's state is constant-size anyway)
    for window in spec.stream_windows if isinstance(model.policy, MemoActorCriticPolicy) else []:
        entry: dict[str, Any] = {"window": window}
        try:
            with stream_window(model, window):
                entry.update(evaluate(model, eval_env, spec.eval_episodes, trial))
                del entry["episode_returns"], entry["episode_lengths"]
        except ValueError as error:  # e.g. a window <= l_seg, or the rmt variant
            entry["error"] = str(error)
        streaming.append(entry)
    eval_env.close()
    for suffix in ("", ".new", ".old"):  # the final model is saved: the checkpoint is spent
        shutil.rmtree(Path(manager.save_path) / f"{CHECKPOINT_DIR}{suffix}", ignore_errors=True)
    return {
        "evaluations": callback.evaluations,
        "streaming": streaming,
        "env_steps": int(model.num_timesteps),
        "train_s": train_s,
        "eval_s": before.get("eval_s", 0.0) + callback.eval_seconds,
        "env_steps_per_s": model.num_timesteps / max(train_s, 1e-9),
        "run_dir": manager.save_path,
        **({"resumed_from": resumed_from} if resumed_from else {}),
        "prior_wall_s": before.get("wall_s", 0.0),
        "prior_peak_rss_mb": before.get("peak_rss_mb", 0.0),
    }


# ------------------------------------------------------------------ 3. run them all, with a live view
def run_all(
    specs: list[RunSpec],
    jobs: int,
    on_result: Any,
    console: Any,
    work: Callable[[Any], dict[str, Any]] | None = None,
) -> tuple[list[dict[str, Any]], bool]:
    """
    Run ``specs`` in up to ``jobs`` spawned processes (a fresh process per run) under a rich live view.

    A run whose process dies without a result (killed, out of memory) is recorded as ``failed``; Ctrl-C or a SIGTERM
    terminates the running processes and records the unfinished runs as ``interrupted``.

    :param specs: The runs.
    :param jobs: Parallel processes.
    :param on_result: Called with the list of finished records after each run ends (to write results so far).
    :param console: The rich console.
    :param work: What each process runs on its spec, returning the record (default :func:`train_and_evaluate`); a
        module-level function, as it is pickled into the process. Other specs than :class:`RunSpec` need its
        ``key``, ``algo``, ``seed`` and ``timesteps`` (the bar's length).
    :return: The records, in ``specs`` order, and whether the comparison was interrupted.
    """
    from rich.console import Group
    from rich.live import Live
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    context = mp.get_context("spawn")
    messages = context.Queue()
    status = {spec.key: {"state": "queued", "steps": 0, "fps": None, "eval": None, "success": None} for spec in specs}
    bars = Progress(
        TextColumn("{task.description:<22}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
    )
    tasks = {spec.key: bars.add_task(spec.key, total=spec.timesteps, start=False) for spec in specs}
    records: dict[str, dict[str, Any]] = {}
    waiting, running = list(specs), {}
    interrupted = False

    def finish(spec: RunSpec, process: Any) -> None:
        process.join()
        _drain(messages, status, bars, tasks, records)
        if spec.key not in records:
            records[spec.key] = _failed(spec, f"the run's process exited with code {process.exitcode} and no result")
        status[spec.key]["state"] = records[spec.key]["status"]
        bars.update(tasks[spec.key], completed=spec.timesteps)
        bars.stop_task(tasks[spec.key])
        on_result([records[s.key] for s in specs if s.key in records])

    def stop(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    # A SIGTERM (a job scheduler, `kill`) must stop the runs too: only the parent gets it, and spawned workers
    # would otherwise train on as orphans, writing into the folders a resumed comparison uses.
    in_main_thread = threading.current_thread() is threading.main_thread()  # only there can Python set handlers
    previous_sigterm = signal.signal(signal.SIGTERM, stop) if in_main_thread else None
    try:
        with Live(Group(bars, _status_table(status)), console=console, refresh_per_second=4) as live:
            while waiting or running:
                while waiting and len(running) < jobs:
                    spec = waiting.pop(0)
                    process = context.Process(target=_worker_main, args=(spec, messages, work), name=f"compare {spec.key}")
                    process.start()
                    running[spec.key] = (spec, process)
                _drain(messages, status, bars, tasks, records)
                for key, (spec, process) in list(running.items()):
                    if not process.is_alive():
                        del running[key]
                        finish(spec, process)
                live.update(Group(bars, _status_table(status)))
                time.sleep(0.2)
        console.print()
    except KeyboardInterrupt:
        interrupted = True
        for _spec, process in running.values():
            process.terminate()
        for _spec, process in running.values():
            process.join()
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous_sigterm)
    interrupted_record = {"status": "interrupted", "evaluations": []}
    ordered = [records.get(spec.key) or {"algo": _label(spec), "seed": spec.seed, **interrupted_record} for spec in specs]
    return ordered, interrupted


def _worker_main(spec: RunSpec, messages: Any, work: Callable[[Any], dict[str, Any]] | None = None) -> None:
    # Ctrl-C goes to the whole process group: the parent handles it (terminating the runs), workers ignore it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    global _messages
    _messages = messages
    record = (work or train_and_evaluate)(spec)
    messages.put(("result", spec.key, record))


def _label(spec: Any) -> str:
    return getattr(spec, "label", spec.algo)


def _failed(spec: RunSpec, error: str) -> dict[str, Any]:
    return {"algo": _label(spec), "seed": spec.seed, "status": "failed", "error": error, "evaluations": []}


def _drain(messages: Any, status: dict, bars: Any, tasks: dict, records: dict) -> None:
    while True:
        try:
            kind, key, *values = messages.get_nowait()
        except queue.Empty:
            return
        entry = status[key]
        if kind == "start":
            entry["state"] = "running"
            bars.start_task(tasks[key])
        elif kind == "progress":
            entry["steps"], entry["fps"] = values
            bars.update(tasks[key], completed=min(values[0], bars.tasks[tasks[key]].total))
        elif kind == "eval":
            entry["steps"], entry["eval"], entry["success"] = values
        elif kind == "result":
            records[key] = values[0]


def _status_table(status: dict[str, dict[str, Any]]) -> Any:
    from rich.table import Table

    table = Table(title="runs", title_justify="left")
    for column in ("run", "state", "env-steps", "env-steps/s", "last eval return", "last eval success"):
        table.add_column(column, justify="left" if column in ("run", "state") else "right")
    for key, entry in status.items():
        table.add_row(
            key,
            entry["state"],
            f"{entry['steps']:,}",
            _fmt(entry["fps"], ".0f"),
            _fmt(entry["eval"], ".3g"),
            _fmt(entry["success"], ".2f"),
        )
    return table


def _fmt(value: float | None, spec: str) -> str:
    return "—" if value is None else format(value, spec)


# ------------------------------------------------------------------ 4. summary and outputs
def _mean_std(values: list[float]) -> dict[str, Any] | None:
    # Per-seed values, mean, sample std (ddof=1), IQM and its bootstrap interval (see sb3_memo.common.stats).
    return seed_summary(values)


def _evaluation_at(run: dict[str, Any], env_steps: float) -> dict[str, Any] | None:
    """The run's first evaluation at or after ``env_steps``."""
    return next((e for e in run["evaluations"] if e["env_steps"] >= env_steps), None)


def summarize(runs: list[dict[str, Any]], algos: Sequence[str], timesteps: int, threshold: float | None) -> dict[str, Any]:
    """
    Per algorithm, aggregate the finished runs over seeds.

    :param runs: Run records.
    :param algos: Algorithms, in the order to report.
    :param timesteps: The budget (checkpoints are fractions of it).
    :param threshold: Eval return counted as solved (``None``: no env-steps-to-threshold).
    :return: ``{algo: {...}}`` with ``final``, ``checkpoints``, ``success``, ``spl``, ``steps_to_threshold``,
        ``env_steps_per_s``, ``wall_s``, ``peak_rss_mb`` and ``streaming`` (mean/std/n dicts, ``None`` where no run
        reports the value).
    """
    summary: dict[str, Any] = {}
    for algo in algos:
        done = [r for r in runs if r["algo"] == algo and r["status"] == "done" and r["evaluations"]]
        finals = [r["evaluations"][-1] for r in done]
        checkpoints = []
        for fraction in CHECKPOINTS:
            at = [_evaluation_at(r, fraction * timesteps) for r in done]
            steps = [e["env_steps"] for e in at if e is not None]
            checkpoints.append(
                {
                    "fraction": fraction,
                    "env_steps": int(np.median(steps)) if steps else None,
                    "return": _mean_std([e["return_mean"] for e in at if e is not None]),
                }
            )
        reached = []
        if threshold is not None:
            for run in done:
                hit = next((e["env_steps"] for e in run["evaluations"] if e["return_mean"] >= threshold), None)
                reached.append(hit)
        summary[algo] = {
            "runs": sum(r["algo"] == algo for r in runs),
            "done": len(done),
            "final": _mean_std([e["return_mean"] for e in finals]),
            "success": _mean_std([e.get("success") for e in finals]),
            "spl": _mean_std([e.get("spl") for e in finals]),
            "checkpoints": checkpoints,
            "steps_to_threshold": {
                "threshold": threshold,
                "reached": sum(hit is not None for hit in reached),
                "of": len(reached),
                "env_steps": _mean_std([hit for hit in reached if hit is not None]),
            },
            "env_steps_per_s": _mean_std([r["env_steps_per_s"] for r in done]),
            "wall_s": _mean_std([r["wall_s"] for r in done]),
            "peak_rss_mb": max((r["peak_rss_mb"] for r in done), default=None),
            "streaming": _summarize_streaming(done),
        }
    return summary


def _summarize_streaming(done: list[dict[str, Any]]) -> list[dict[str, Any]]:
    by_window: dict[int, list[dict[str, Any]]] = defaultdict(list)
    errors: dict[int, str] = {}
    for run in done:
        for entry in run.get("streaming", []):
            if "error" in entry:
                errors[entry["window"]] = entry["error"]
            else:
                by_window[entry["window"]].append(entry)
    windows = sorted(set(by_window) | set(errors))
    out = []
    for window in windows:
        entries = by_window.get(window, [])
        row: dict[str, Any] = {"window": window, "return": _mean_std([e["return_mean"] for e in entries])}
        row["success"] = _mean_std([e.get("success") for e in entries])
        if not entries and window in errors:
            row["error"] = errors[window]
        out.append(row)
    return out


def _num(value: float, spec: str) -> str:
    return f"{value:,.0f}" if spec == ".3g" and abs(value) >= 100 else format(value, spec)


def _pm(stat: dict[str, float] | None, spec: str = ".3g") -> str:
    return "—" if stat is None else f"{_num(stat['mean'], spec)} ± {_num(stat['std'], spec)}"


def _iqm(stat: dict[str, Any] | None, spec: str = ".3g") -> str:
    if stat is None:
        return "—"
    low, high = stat["iqm_ci"]
    return f"{_num(stat['iqm'], spec)} [{_num(low, spec)}, {_num(high, spec)}]"


def _per_seed(stat: dict[str, Any] | None, spec: str = ".3g") -> str:
    return "—" if stat is None else ", ".join(_num(v, spec) for v in stat["values"])


def summary_table(summary: dict[str, Any], env_id: str, seeds: int, timesteps: int) -> Any:
    """The final rich table, one row per algorithm, mean ± std over seeds; checkpoints before ``timesteps``."""
    from rich.table import Table

    table = Table(
        title=f"{env_id}: eval return, mean ± sample std over {seeds} seed(s); IQM with a 95% bootstrap interval",
        title_justify="left",
    )
    reference = next((s for s in summary.values() if s["done"]), next(iter(summary.values())))
    table.add_column("algo")
    table.add_column("runs", justify="right")
    # Checkpoint columns at distinct evaluations before the final one (few evaluations map several onto one).
    shown, seen = [], set()
    for k, checkpoint in enumerate(reference["checkpoints"]):
        steps = checkpoint["env_steps"]
        if steps is not None and steps not in seen and steps < timesteps:
            seen.add(steps)
            shown.append(k)
            table.add_column(f"@{steps:,}", justify="right")
    table.add_column("final", justify="right")
    table.add_column("final IQM [95% CI]", justify="right")
    table.add_column("final per seed", justify="right")
    show_success = any(s["success"] is not None for s in summary.values())
    show_spl = any(s["spl"] is not None for s in summary.values())
    if show_success:
        table.add_column("success", justify="right")
    if show_spl:
        table.add_column("SPL", justify="right")
    threshold = reference["steps_to_threshold"]["threshold"]
    table.add_column(f"steps to {threshold:g}" if threshold is not None else "steps to threshold", justify="right")
    for column in ("env-steps/s", "wall s/run", "peak RSS MB"):
        table.add_column(column, justify="right")
    for algo, s in summary.items():
        row = [algo, f"{s['done']}/{s['runs']}", *(_pm(s["checkpoints"][k]["return"]) for k in shown), _pm(s["final"])]
        row += [_iqm(s["final"]), _per_seed(s["final"])]
        if show_success:
            row.append(_pm(s["success"], ".2f"))
        if show_spl:
            row.append(_pm(s["spl"], ".2f"))
        hit = s["steps_to_threshold"]
        if threshold is None:
            row.append("—")
        else:
            steps = f"{hit['env_steps']['mean']:,.0f}" if hit["env_steps"] else "—"
            row.append(f"{steps} ({hit['reached']}/{hit['of']})")
        row += [_pm(s["env_steps_per_s"], ".0f"), _pm(s["wall_s"], ".0f")]
        row.append("—" if s["peak_rss_mb"] is None else f"{s['peak_rss_mb']:.0f}")
        table.add_row(*row)
    return table


def streaming_table(summary: dict[str, Any]) -> Any | None:
    """Eval return (and success) of the final models under each ``--stream-window``; ``None`` without windows."""
    from rich.table import Table

    rows = [(algo, entry) for algo, s in summary.items() for entry in s["streaming"]]
    if not rows:
        return None
    table = Table(title="streaming evaluation of the final models", title_justify="left")
    for column in ("algo", "window", "full-memory return", "streamed return", "streamed success"):
        table.add_column(column, justify="left" if column == "algo" else "right")
    for algo, entry in rows:
        streamed = entry.get("error", "")[:60] if entry["return"] is None else _pm(entry["return"])
        table.add_row(algo, str(entry["window"]), _pm(summary[algo]["final"]), streamed, _pm(entry["success"], ".2f"))
    return table


CSV_COLUMNS = ("algo", "seed", "kind", "window", "env_steps", "return_mean", "return_std", "success", "spl")


def write_outputs(out: Path, meta: dict[str, Any], runs: list[dict[str, Any]], summary: dict[str, Any]) -> list[Path]:
    """
    Write ``results.json``, ``results.csv``, the PNG figures and the ``evaluations/`` folder into ``out``.

    :param out: The output folder.
    :param meta: The comparison's settings and machine (the JSON's top-level keys).
    :param runs: Run records.
    :param summary: :func:`summarize`'s output.
    :return: The files written.
    """
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps({**meta, "summary": summary, "runs": runs}, indent=1, default=str) + "\n")
    with open(out / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for run in runs:
            for e in run["evaluations"]:
                writer.writerow({"algo": run["algo"], "seed": run["seed"], "kind": "eval", "window": "", **_csv_values(e)})
            for e in run.get("streaming", []):
                if "error" not in e:
                    row = {"algo": run["algo"], "seed": run["seed"], "kind": "stream", "window": e["window"]}
                    writer.writerow({**row, **_csv_values({**e, "env_steps": run["env_steps"]})})
    from sb3_memo import compare_plots

    layout = write_evaluations_layout(out / "evaluations", meta["env"], runs)
    return [out / "results.json", out / "results.csv", *compare_plots.plot_all(out, meta, runs), *layout]


def write_evaluations_layout(folder: Path, env_id: str, runs: list[dict[str, Any]]) -> list[Path]:
    """
    Copy the finished runs' ``evaluations.npz`` into the layout that rl-zoo3's ``all_plots`` reads.

    ``all_plots -f DIR`` takes every ``DIR/<algo>/<name>_<k>/evaluations.npz`` as a run of ``algo``, where ``name``
    contains its ``-e`` argument. The zoo layout of compare has one folder per seed (``zoo/seed<k>/``), which it would
    take as separate experiments; here they are together, as ``<folder>/<algo>/<env name>_<seed>/``, with the env
    name as the zoo writes it (``sb3_memo/TMaze50-v0`` is ``sb3_memo-TMaze50-v0``). The folder is rebuilt each time,
    so it holds exactly the finished runs.

    :param folder: The folder to (re)build.
    :param env_id: The env id.
    :param runs: Run records (``run_dir`` of the finished ones).
    :return: The files written.
    """
    from huggingface_sb3 import EnvironmentName

    shutil.rmtree(folder, ignore_errors=True)
    written = []
    for run in runs:
        source = Path(run.get("run_dir", "")) / "evaluations.npz"
        if run["status"] != "done" or not source.is_file():
            continue
        target = folder / run["algo"] / f"{EnvironmentName(env_id)}_{run['seed']}" / "evaluations.npz"
        target.parent.mkdir(parents=True)
        shutil.copyfile(source, target)
        written.append(target)
    return written


def _csv_values(evaluation: dict[str, Any]) -> dict[str, Any]:
    return {k: ("" if evaluation.get(k) is None else evaluation[k]) for k in CSV_COLUMNS[4:]}


def machine_info(jobs: int, threads: int) -> dict[str, Any]:
    """Where the comparison ran: CPU, cores, parallel runs and torch threads per run."""
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jobs": jobs,
        "torch_threads_per_run": threads,
        "python": platform.python_version(),
    }


# ------------------------------------------------------------------ CLI
# What an earlier comparison must share with this one for --resume to keep its runs (and its time).
RESUME_KEYS = ("env", "timesteps", "params", "n_evals", "eval_episodes", "eval_trial_steps", "stream_windows")


def finished_runs(out: Path, meta: dict[str, Any]) -> list[dict[str, Any]]:
    """
    The finished runs of an earlier comparison in ``out`` that this one would repeat exactly.

    A run is kept when the earlier comparison had the same env, budget, evaluation settings and ``--params``,
    and the run's status is ``done``; runs that failed or were interrupted are run again (from their checkpoint, see
    :func:`find_checkpoint`).

    :param out: The output folder of the earlier comparison.
    :param meta: This comparison's metadata (see ``results.json``).
    :return: The kept run records.
    """
    path = out / "results.json"
    if not path.is_file():
        return []
    earlier = json.loads(path.read_text())
    if any(earlier.get(key) != meta.get(key) for key in RESUME_KEYS):
        return []
    wanted = {(algo, seed) for algo in meta["algos"] for seed in range(meta["seeds"])}
    return [r for r in earlier.get("runs", []) if r.get("status") == "done" and (r["algo"], r["seed"]) in wanted]


def earlier_duration(out: Path, meta: dict[str, Any]) -> float:
    """
    The seconds that earlier invocations of a resumed comparison spent, when their runs are kept.

    ``duration_s`` in ``results.json`` is then the time of every invocation together, not only the last.

    :param out: The output folder of the earlier comparison.
    :param meta: This comparison's metadata (see ``results.json``).
    :return: The earlier ``duration_s``, or 0 when nothing of the earlier comparison is kept.
    """
    path = out / "results.json"
    if not path.is_file():
        return 0.0
    earlier = json.loads(path.read_text())
    if any(earlier.get(key) != meta.get(key) for key in RESUME_KEYS):
        return 0.0
    return float(earlier.get("duration_s") or 0.0)


def write_default_configs(out: Path, specs: list[RunSpec]) -> None:
    """
    Write the matched default entries as ``<out>/configs/<algo>.yml`` and point their runs at them.

    rl-zoo3 reads a run's hyperparameters from a config file; the file keeps, beside the results, what the
    algorithms that had no entry got.

    :param out: The output folder.
    :param specs: The runs; those with ``matched_default`` get their ``config`` replaced.
    """
    import yaml

    for spec in specs:
        if spec.matched_default:
            path = out / "configs" / f"{spec.algo}.yml"
            if not path.is_file() or yaml.safe_load(path.read_text()) != {spec.env_id: spec.entry}:
                path.parent.mkdir(parents=True, exist_ok=True)
                text = f"# The matched default pair of sb3-memo compare (no entry in {Path(spec.config).name}).\n"
                path.write_text(text + yaml.safe_dump({spec.env_id: spec.entry}, sort_keys=False))
            spec.config = str(path)


def attach_checkpoints(specs: list[RunSpec], console: Any) -> None:
    """
    Point every run that has a checkpoint (:func:`find_checkpoint`) at it, so that it continues from there.

    :param specs: The runs still to do; their ``resume`` is set.
    :param console: Where each continued run is announced.
    """
    for spec in specs:
        checkpoint = find_checkpoint(spec)
        if checkpoint is not None:
            spec.resume = str(checkpoint)
            steps = (read_checkpoint(checkpoint) or {}).get("env_steps", 0)
            console.print(f"resuming: {spec.key} continues from its checkpoint at {steps:,} env-steps ({checkpoint})")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """
    The options of ``sb3-memo compare``.

    :param parser: The subcommand's parser.
    """
    from rl_zoo3.utils import StoreDict

    parser.add_argument("--env", required=True, help="env id, e.g. sb3_memo/TMaze200-v0 or CartPoleNoVel-v1")
    parser.add_argument(
        "--algos", nargs="+", default=["memo_ppo", "ppo_lstm"], help="zoo algo names (default: memo_ppo ppo_lstm)"
    )
    parser.add_argument("--seeds", type=int, default=3, help="seeds per algo: 0 .. N-1 (default 3)")
    parser.add_argument("--timesteps", type=int, default=None, help="env-steps per run (default: the config's n_timesteps)")
    parser.add_argument(
        "--quick", action="store_true", help=f"a short run: {QUICK_FRACTION:.0%}% of the config budget, 4 evaluations"
    )
    parser.add_argument("--smoke", action="store_true", help=f"try a setup: {SMOKE_STEPS} env-steps per run, 2 evaluations")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="with --out of an earlier compare: keep its finished runs (same env, budget and --params), continue the "
        "unfinished ones from their checkpoints and run the rest",
    )
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel, one process each (default 2)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads per run (default: cores / jobs)")
    parser.add_argument("--n-evals", type=int, default=None, help="evaluations per run, evenly spaced (default 8; --quick 4)")
    parser.add_argument("--eval-episodes", type=int, default=20, help="episodes (trials) per evaluation (default 20)")
    parser.add_argument("--eval-trial-steps", type=int, default=None, help="trial length of the eval envs (trial envs only)")
    parser.add_argument(
        "--stream-window", type=int, nargs="+", default=[], help="also evaluate the final models with these KV windows"
    )
    parser.add_argument("--threshold", type=float, default=None, help="eval return counted as solved (default: per env)")
    parser.add_argument(
        "--conf-dir", default=None, help="folder of <algo>.yml zoo configs (default: the bundled zoo_configs/)"
    )
    parser.add_argument("--params", type=str, nargs="+", action=StoreDict, help="override hyperparameters of every algo (k:v)")
    parser.add_argument("--out", default=None, help="output folder (default: runs/compare/<env>-<time>)")
    parser.set_defaults(handler=main)


def _announce_defaults(console: Any, specs: list[RunSpec], algos: Sequence[str], env_id: str) -> list[str]:
    # One line per algo on the matched default pair; a note when other algos keep unmatched entries of their own.
    defaulted = [algo for algo in algos if any(s.algo == algo and s.matched_default for s in specs)]
    for algo in defaulted:
        console.print(describe_default(algo, next(s.config for s in specs if s.algo == algo), env_id))
    others = [algo for algo in algos if algo not in defaulted]
    if defaulted and others:
        console.print(
            f"[yellow]note[/yellow]: {', '.join(others)} use their own entries, not matched to the default pair of "
            f"{', '.join(defaulted)}"
        )
    return defaulted


def main(args: argparse.Namespace) -> int:
    """
    Run ``sb3-memo compare``.

    :param args: Parsed options.
    :return: Exit status: 0, 1 if a run failed, 2 for bad input, 130 if interrupted.
    """
    from huggingface_sb3 import EnvironmentName
    from rich.console import Console

    console = Console() if sys.stdout.isatty() else Console(width=160)
    if args.n_evals is None:
        args.n_evals = 2 if getattr(args, "smoke", False) else 4 if args.quick else 8
    if getattr(args, "resume", False) and args.out is None:
        print("sb3-memo compare: error: --resume needs --out, the folder of the comparison to resume", file=sys.stderr)
        return 2
    if args.out is None:
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        args.out = str(Path("runs") / "compare" / f"{EnvironmentName(args.env)}-{stamp}")
    try:
        specs = plan_runs(args)
    except CompareError as error:
        print(f"sb3-memo compare: error: {error}", file=sys.stderr)
        return 2

    out = Path(args.out)
    defaulted = _announce_defaults(console, specs, args.algos, args.env)
    write_default_configs(out, specs)
    jobs = min(args.jobs, len(specs))
    threshold = args.threshold if args.threshold is not None else DEFAULT_THRESHOLDS.get(args.env)
    meta = {
        "command": getattr(args, "command_line", ""),
        "env": args.env,
        "algos": list(args.algos),
        "seeds": args.seeds,
        "timesteps": specs[0].timesteps,
        "params": {k: repr(v) for k, v in (args.params or {}).items()},
        "quick": args.quick,
        "n_evals": args.n_evals,
        "eval_episodes": args.eval_episodes,
        "eval_trial_steps": args.eval_trial_steps,
        "stream_windows": list(args.stream_window),
        "threshold": threshold,
        "checkpoints": list(CHECKPOINTS),
        "configs": {spec.algo: spec.config for spec in specs},
        "entries": {spec.algo: spec.entry for spec in specs},
        "matched_default": defaulted,
        "machine": machine_info(jobs, specs[0].threads),
        "started": dt.datetime.now().isoformat(timespec="seconds"),
    }
    console.print(
        f"[bold]compare[/bold] {args.env}: {', '.join(args.algos)} x {args.seeds} seed(s), {specs[0].timesteps:,} env-steps "
        f"each, {jobs} at a time ({specs[0].threads} torch thread(s) each) -> {out}"
    )
    started = time.perf_counter()
    before = earlier_duration(out, meta) if getattr(args, "resume", False) else 0.0

    def save(runs: list[dict[str, Any]]) -> None:
        meta["duration_s"] = before + time.perf_counter() - started
        write_outputs(out, meta, runs, summarize(runs, args.algos, specs[0].timesteps, threshold))

    kept = finished_runs(out, meta) if getattr(args, "resume", False) else []
    if kept:
        console.print(f"resuming: {len(kept)} finished run(s) kept from {out / 'results.json'}")
    todo = [spec for spec in specs if (spec.algo, spec.seed) not in {(r["algo"], r["seed"]) for r in kept}]
    if getattr(args, "resume", False):
        attach_checkpoints(todo, console)
    order = {(spec.algo, spec.seed): k for k, spec in enumerate(specs)}

    def merged(new_runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return sorted([*kept, *new_runs], key=lambda r: order[(r["algo"], r["seed"])])

    runs, interrupted = run_all(todo, jobs, lambda new_runs: save(merged(new_runs)), console) if todo else ([], False)
    runs = merged(runs)
    meta["interrupted"] = interrupted
    save(runs)
    summary = summarize(runs, args.algos, specs[0].timesteps, threshold)
    console.print(summary_table(summary, args.env, args.seeds, specs[0].timesteps))
    table = streaming_table(summary)
    if table is not None:
        console.print(table)
    return report_end(console, runs, interrupted, time.perf_counter() - started, f"results in {out}")


def report_end(console: Any, records: list[dict[str, Any]], interrupted: bool, duration: float, where: str) -> int:
    """
    Print the failed records and the closing line of a command; return its exit status.

    :param console: The rich console.
    :param records: The run (or evaluation) records, each with ``algo``, ``seed``, ``status``.
    :param interrupted: Whether the command was interrupted.
    :param duration: Seconds this invocation took.
    :param where: Where the results are, for the closing line.
    :return: 130 if interrupted, 1 if a record failed, else 0.
    """
    for record in records:
        if record["status"] == "failed":
            console.print(f"[red]{record['algo']} seed {record['seed']} failed[/red]: {record.get('error', '')}")
    console.print(f"{'interrupted after' if interrupted else 'done in'} {duration:.0f} s; {where}")
    if interrupted:
        return 130
    return 1 if any(r["status"] == "failed" for r in records) else 0


__all__ = [
    "CHECKPOINTS",
    "DEFAULT_THRESHOLDS",
    "MATCHED_DEFAULT",
    "MATCHED_DEFAULT_ALGOS",
    "CompareError",
    "RunSpec",
    "add_arguments",
    "attach_checkpoints",
    "evaluate",
    "find_checkpoint",
    "main",
    "matched_default_entry",
    "plan_runs",
    "run_fingerprint",
    "save_checkpoint",
    "summarize",
    "train_and_evaluate",
    "write_evaluations_layout",
    "write_outputs",
]

"""
One run of a comparison, in its own worker process (:func:`train_and_evaluate`).

A run is rl-zoo3's own pipeline: its ``ExperimentManager`` reads and preprocesses the hyperparameters (schedules,
``normalize``, ``policy_kwargs``, wrappers) and builds the envs and the model, as ``python -m sb3_memo.zoo train``
would, and saves the model in the zoo's layout. The callback of :func:`make_eval_callback` evaluates it every
``timesteps / n_evals`` env-steps on separate eval envs (reseeded with ``EVAL_SEED``, so every run meets the same
tasks) and then saves the run's checkpoint (:func:`~sb3_memo.compare.resume.save_checkpoint`); the final model is
also evaluated under each ``--stream-window``. The worker tells the parent's live view how it goes with
:func:`report_to_parent`.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import resource
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from sb3_memo.common.callbacks import evaluate_episodes
from sb3_memo.compare.plan import EVAL_SEED, RunSpec
from sb3_memo.compare.resume import read_checkpoint, remove_checkpoint, run_fingerprint, save_checkpoint

# For tests: a run kills its own process (SIGKILL) right after saving the checkpoint of this evaluation, as a crash.
KILL_AFTER_EVALS_ENV = "SB3_MEMO_COMPARE_KILL_AFTER_EVALS"

_messages: Any = None  # the queue to the parent, set in each worker process by worker_main


def report_to_parent(*message: Any) -> None:
    """
    Send a message to the parent's live view (:func:`~sb3_memo.compare.pool.run_all`); a no-op outside a worker.

    :param message: ``("start", key, pid)``, ``("progress", key, env_steps, fps)`` or
        ``("eval", key, env_steps, return, success)``.
    """
    if _messages is not None:
        with contextlib.suppress(Exception):
            _messages.put_nowait(message)


def worker_main(spec: RunSpec, messages: Any, work: Callable[[Any], dict[str, Any]] | None = None) -> None:
    """
    The entry point of a worker process: run ``work`` on ``spec`` and send its record to the parent.

    :param spec: The run (or another spec with a ``key``).
    :param messages: The queue to the parent.
    :param work: What to run (default :func:`train_and_evaluate`).
    """
    # Ctrl-C goes to the whole process group: the parent handles it (terminating the runs), workers ignore it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    global _messages
    _messages = messages
    record = (work or train_and_evaluate)(spec)
    messages.put(("result", spec.key, record))


@contextlib.contextmanager
def acting_config(model: Any, **changes: Any) -> Iterator[None]:
    """
    Act with the memory config changed, then restore.

    The policy's memory config and its cores' are replaced (``MemoConfig.replace(**changes)``), so that the fresh
    state which ``predict`` builds for an evaluation is made for the new config; the weights are unchanged.

    :param model: A MemoPPO model.
    :param changes: Fields of :class:`~sb3_memo.memory.MemoConfig`.
    :raise ValueError: When the memory config rejects the changes (the message names the fix).
    """
    policy = model.policy
    cores = [core for core, _, _ in policy._memory_paths()]
    saved = policy.memory_config, [core.config for core in cores]
    try:
        policy.memory_config = policy.memory_config.replace(**changes)
        for core in cores:
            core.config = core.config.replace(**changes)
        yield
    finally:
        policy.memory_config = saved[0]
        for core, config in zip(cores, saved[1], strict=True):
            core.config = config


@contextlib.contextmanager
def stream_window(model: Any, window: int) -> Iterator[None]:
    """
    Act with a streaming KV budget of ``window`` tokens (MemoPPO ``memo`` and ``fct`` variants), then restore.

    Only the acting path reads it (:func:`acting_config`).

    :param model: A MemoPPO model.
    :param window: The budget ``T`` (for ``memo``: ``T - l_seg`` memory tokens plus the current segment).
    """
    with acting_config(model, stream_window=window):
        yield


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
            result = evaluate_episodes(self.model, eval_env, spec.eval_episodes, trial, seed=EVAL_SEED)
            result = {"env_steps": int(self.model.num_timesteps), **result}
            self.npz["timesteps"].append(result["env_steps"])
            self.npz["results"].append(result.pop("episode_returns"))
            self.npz["ep_lengths"].append(result.pop("episode_lengths"))
            if log_path is not None:
                np.savez(Path(log_path) / "evaluations.npz", **{k: np.array(v) for k, v in self.npz.items()})
            self.evaluations.append(result)
            self.eval_seconds += time.perf_counter() - start
            report_to_parent("eval", spec.key, result["env_steps"], result["return_mean"], result["success"])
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
                report_to_parent("progress", spec.key, int(self.num_timesteps), self.fps())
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
        env_kwargs=spec.env_kwargs or None,
        eval_env_kwargs=None,
        log_folder=str(Path(spec.out_dir) / "zoo" / f"seed{spec.seed}"),
        compare=True,
    )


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
    report_to_parent("start", spec.key, os.getpid())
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


def _experiment(spec: RunSpec, checkpoint: Path | None, prior: dict[str, Any] | None) -> tuple[Any, Any]:
    # rl-zoo3's ExperimentManager and model for the run; a continued run goes on in its own folder.
    from rl_zoo3.exp_manager import ExperimentManager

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
        env_kwargs=spec.env_kwargs,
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
    return manager, model


def build_runs(argv: list[str], seed: int, out: str | Path) -> list[tuple[RunSpec, Any, Any]]:
    """
    Build one seed's runs of an ``sb3-memo compare`` command in this process, untrained, exactly as compare builds
    them: for scripts that time, patch or instrument a zoo entry (``benchmarks/``).

    :param argv: compare's options without ``--seeds``, ``--first-seed``, ``--n-evals`` and ``--out``, such as
        ``["--env", "CartPoleNoVel-v1", "--algos", "memo_ppo", "--params", "frame_stack:2"]``.
    :param seed: The seed to build.
    :param out: The folder for the zoo's run folders and logs.
    :return: ``(spec, manager, model)`` per algorithm, in ``--algos`` order, with rl-zoo3's ``ExperimentManager``.
    """
    from sb3_memo.compare.cli import add_arguments
    from sb3_memo.compare.plan import plan_runs

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args([*argv, "--seeds", "1", "--first-seed", str(seed), "--n-evals", "1", "--out", str(out)])
    specs = plan_runs(args)
    with contextlib.redirect_stdout(io.StringIO()):  # rl-zoo3 prints every entry's hyperparameters
        return [(spec, *_experiment(spec, None, None)) for spec in specs]


def _stream_evaluations(spec: RunSpec, model: Any, eval_env: Any, trial: bool) -> list[dict[str, Any]]:
    # The final model under each --stream-window; only MemoPPO has a KV window (RecurrentPPO's state is constant-size).
    from sb3_memo.common.policies import MemoActorCriticPolicy

    streaming = []
    for window in spec.stream_windows if isinstance(model.policy, MemoActorCriticPolicy) else []:
        entry: dict[str, Any] = {"window": window}
        try:
            with stream_window(model, window):
                entry.update(evaluate_episodes(model, eval_env, spec.eval_episodes, trial, seed=EVAL_SEED))
                del entry["episode_returns"], entry["episode_lengths"]
        except ValueError as error:  # e.g. a window <= l_seg, or the rmt variant
            entry["error"] = str(error)
        streaming.append(entry)
    return streaming


def _train_and_evaluate(spec: RunSpec, started: float) -> dict[str, Any]:
    import rl_zoo3.import_envs  # noqa: F401
    import torch as th

    from sb3_memo.common.callbacks import is_trial_env
    from sb3_memo.zoo import register_zoo

    th.set_num_threads(spec.threads)
    register_zoo()
    checkpoint = Path(spec.resume) if spec.resume else None
    prior = read_checkpoint(checkpoint) if checkpoint is not None else None
    if checkpoint is not None and prior is None:
        raise RuntimeError(f"checkpoint {checkpoint} is incomplete")
    manager, model = _experiment(spec, checkpoint, prior)
    if spec.command:  # rl-zoo3 wrote this worker's spawn line; the user ran the compare command
        (Path(manager.params_path) / "command.txt").write_text(spec.command + "\n")
    eval_kwargs = dict(manager.env_kwargs)
    if spec.eval_trial_steps is not None:
        eval_kwargs["trial_steps"] = spec.eval_trial_steps
    manager.eval_env_kwargs = eval_kwargs
    eval_env = manager.create_envs(spec.n_eval_envs, eval_env=True)
    trial = is_trial_env(eval_env)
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
    streaming = _stream_evaluations(spec, model, eval_env, trial)
    eval_env.close()
    remove_checkpoint(Path(manager.save_path))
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

"""
The plan of a comparison: check the input in the parent process and list its runs (:func:`plan_runs`).

Every algorithm's entry for the env comes from its config file (:func:`config_path`); where our file (or the zoo's)
has none, the algorithm gets :func:`matched_default_entry`: one set of PPO settings and one budget for every
algorithm. Bad input is a :class:`CompareError`, reported as one line.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sb3_memo.zoo import CONFIG_DIR, bundled_config, zoo_config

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


class CompareError(ValueError):
    """Bad input for ``sb3-memo compare``: reported as one line, without a traceback."""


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
    env_kwargs: dict[str, Any] = field(default_factory=dict)  #: ``gym.make`` keywords of the run's envs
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
        """``<label>/seed<k>``: the run in the live view and in the workers' messages."""
        return f"{self.label}/seed{self.seed}"


@dataclass(frozen=True)
class EnvFacts:
    """What the plan needs to know of an env, from one ``gym.make``."""

    trial: bool  #: it runs trials (:func:`~sb3_memo.common.callbacks.find_trial_wrapper`)
    trial_steps: int | None  #: the trial length (``None``: not a trial env, or trials counted in episodes)
    observation_space: Any


def env_facts(env_id: str, env_kwargs: dict[str, Any] | None = None) -> EnvFacts:
    """
    Make ``env_id`` once and read what the plan needs of it.

    :param env_id: A registered gymnasium env id.
    :param env_kwargs: Keyword arguments of ``gym.make``.
    :return: Whether it runs trials, their length, and the observation space.
    """
    import gymnasium as gym

    from sb3_memo.common.callbacks import find_trial_wrapper

    env = gym.make(env_id, **(env_kwargs or {}))
    try:
        wrapper = find_trial_wrapper(env)
        trial_steps = None if wrapper is None else wrapper.trial_steps
        return EnvFacts(wrapper is not None, trial_steps, env.observation_space)
    finally:
        env.close()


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
    :return: The path (it may not exist: then ours, which the error names).
    """
    if conf_dir is not None:
        return Path(conf_dir) / f"{algo}.yml"
    return bundled_config(algo) or zoo_config(algo) or CONFIG_DIR / f"{algo}.yml"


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


def _check_options(args: argparse.Namespace) -> None:
    # The options that need no env or config file.
    import gymnasium as gym
    from rl_zoo3.utils import ALGOS

    if args.seeds < 1:
        raise CompareError(f"--seeds must be >= 1, got {args.seeds}")
    if args.first_seed < 0:
        raise CompareError(f"--first-seed must be >= 0, got {args.first_seed}")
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


def plan_runs(args: argparse.Namespace) -> list[RunSpec]:
    """
    Check the command's input and list its runs: every algorithm for every seed.

    :param args: Parsed ``sb3-memo compare`` options.
    :return: The runs, seed-major (the first seed of every algorithm first), so early results cover every algorithm.
    :raise CompareError: On bad input, with a one-line message.
    """
    import rl_zoo3.import_envs  # noqa: F401  (registers CartPoleNoVel-v1 and the other NoVel envs)

    from sb3_memo.zoo import register_zoo

    register_zoo()
    _check_options(args)
    env_kwargs = dict(getattr(args, "env_kwargs", None) or {})
    try:
        facts = env_facts(args.env, env_kwargs)
    except Exception as error:
        with_kwargs = f" with --env-kwargs {env_kwargs}" if env_kwargs else ""
        raise CompareError(f"cannot make env {args.env!r}{with_kwargs}: {type(error).__name__}: {error}") from error
    if args.eval_trial_steps is not None and (args.eval_trial_steps < 1 or not facts.trial):
        raise CompareError(
            f"--eval-trial-steps needs a trial env and a value >= 1 ({args.env!r} is "
            f"{'a trial env' if facts.trial else 'not a trial env'}, got {args.eval_trial_steps})"
        )

    configs = {algo: config_path(algo, args.conf_dir) for algo in args.algos}
    entries, defaulted = _entries(configs, args.env, args.conf_dir is not None, facts.observation_space)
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
            env_kwargs=env_kwargs,
            threads=threads,
            command=getattr(args, "command_line", ""),
            entry=entries[algo],
            matched_default=algo in defaulted,
        )
        for seed in range(args.first_seed, args.first_seed + args.seeds)
        for algo in args.algos
    ]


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

"""
The rl-zoo3 bridge: ``python -m sb3_memo.zoo COMMAND [usual rl_zoo3 arguments]``.

rl-zoo3 has no plugin mechanism: ``--algo`` takes ``choices=list(ALGOS)``, fixed when its parser is built, and
``--gym-packages`` is imported only after parsing. So :func:`register_zoo` mutates the zoo's registries in place
(every zoo module imports the same ``ALGOS`` dict), and :func:`main` calls it before handing over to the zoo's own
command. Registered names, all :class:`~sb3_memo.MemoPPO`, each with its own config file:

- ``memo_ppo``: Memo (``zoo_configs/memo_ppo.yml``);
- ``memo_fct``: the full-context transformer baseline (``zoo_configs/memo_fct.yml``, ``variant: fct``);
- ``memo_rmt``: the RMT baseline, latest summary only (``zoo_configs/memo_rmt.yml``, ``variant: rmt``).

Separate names keep each variant's runs under its own ``logs/<algo>/`` folder and its own Optuna sampler.

Configs: without ``-conf``, ``train`` takes the entry for the env from the bundled ``zoo_configs/<algo>.yml``
(also shipped for ``ppo_lstm``: our matched RecurrentPPO configs) when that file has one, else from rl-zoo3's own
``hyperparams/<algo>.yml`` when that one has it, else the first ``default:`` entry of the two
(:func:`resolve_config`). It prints which file and entry it took.

Commands that spawn the zoo: rl-zoo3's ``record_training`` runs ``python -m rl_zoo3.record_video`` in
subprocesses, and a fresh interpreter there knows no memo algo. Our ``record_training`` runs the zoo's own
script with ``subprocess.call`` redirected, for the duration of the command only, so that those calls run
``python -m sb3_memo.zoo record_video`` with the same arguments (and with this interpreter, not whatever
``python`` is on the ``PATH``). That keeps the zoo's behaviour (which models, file names, the ffmpeg steps)
instead of a copy of it. Its ffmpeg steps, and ``push_to_hub``'s replay, call an ``ffmpeg`` command: when none
is on the ``PATH``, the bridge puts the binary of ``imageio-ffmpeg`` (installed with moviepy) there for the
command. ``push_to_hub``: rl-zoo3 2.9.2 imports ``huggingface_sb3.push_to_hub.generate_metadata``, which the
``huggingface_sb3`` of ``sb3-team-hf-integration`` 3.2 (the only release of the package that rl-zoo3 requires)
renamed ``_generate_metadata`` and returns as a ``ModelCardData``; the bridge provides the old name for the
command (:func:`generate_metadata`, returning the old dict).

``python -m rl_zoo3.<script> --algo memo_ppo`` cannot work: the zoo's parser rejects the name before any of our
code could run, and the only ways in would be a startup hook in site-packages or squatting the top-level module
name ``custom_envs`` that the zoo tries to import. Use ``python -m sb3_memo.zoo <script>``.

Optuna: the zoo calls a sampler as ``sampler(trial, n_actions, n_envs, additional_args)``, and
``additional_args`` holds only HER settings, so nothing tells it the env. For ``-optimize``, :func:`main` reads
the episode length from the env (:func:`episode_length`) and registers samplers built for it.

``import sb3_memo`` registers our env ids, so ``--gym-packages sb3_memo`` is accepted but not needed. ``enjoy``
imports the zoo's hub loader, which needs ``requests``.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import optuna
import yaml
from torch import nn

CONFIG_DIR = Path(__file__).resolve().parent / "zoo_configs"  # shipped in the wheel; ./zoo_configs links here
MEMO_ALGOS: dict[str, tuple[str, ...]] = {
    # algo name -> memory variants its Optuna sampler may pick (the first one when it has no choice)
    "memo_ppo": ("memo", "rmt", "fct"),
    "memo_fct": ("fct",),
    "memo_rmt": ("rmt",),
}
# Subcommand -> the rl-zoo3 module it runs (the scripts without a function run as __main__).
COMMANDS: dict[str, str] = {
    "train": "rl_zoo3.train",
    "enjoy": "rl_zoo3.enjoy",
    "record_video": "rl_zoo3.record_video",
    "record_training": "rl_zoo3.record_training",
    "push_to_hub": "rl_zoo3.push_to_hub",
    "load_from_hub": "rl_zoo3.load_from_hub",
}

NET_ARCHS = {"tiny": dict(pi=[64], vf=[64]), "small": dict(pi=[64, 64], vf=[64, 64])}
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}
L_SEG_CHOICES = (16, 32, 64, 128)
N_STEPS_POW_RANGE = (5, 11)  # 32 .. 2048 steps per env
MAX_BATCH_POW = 12  # the transformer's activation memory grows with the minibatch: at most 4096 transitions


# ------------------------------------------------------------------ configs
def bundled_config(algo: str) -> Path | None:
    """
    Our config file for ``algo`` (``zoo_configs/<algo>.yml``), or ``None`` when we ship none.

    :param algo: A zoo algorithm name.
    :return: The path, if the file exists.
    """
    path = CONFIG_DIR / f"{algo}.yml"
    return path if path.is_file() else None


def zoo_config(algo: str) -> Path | None:
    """
    rl-zoo3's own config file for ``algo`` (``rl_zoo3/hyperparams/<algo>.yml``), or ``None`` when it has none.

    :param algo: A zoo algorithm name.
    :return: The path, if the file exists.
    """
    import rl_zoo3

    path = Path(rl_zoo3.__file__).resolve().parent / "hyperparams" / f"{algo}.yml"
    return path if path.is_file() else None


def _is_atari(env_id: str) -> bool:
    import gymnasium as gym

    # The zoo's ExperimentManager.is_atari, without failing on ids that are not registered (yet)
    return env_id in gym.envs.registry and "AtariEnv" in str(gym.envs.registry[env_id].entry_point)


def _env_entry(path: Path, env_id: str) -> str | None:
    """The entry the zoo reads for ``env_id`` from ``path`` other than ``default``: the env's own, or ``atari``."""
    entries = yaml.safe_load(path.read_text()) or {}
    if env_id in entries:
        return env_id
    if _is_atari(env_id) and "atari" in entries:
        return "atari"
    return None


def resolve_config(algo: str, env_id: str) -> tuple[Path | None, str | None]:
    """
    The config file and entry that ``python -m sb3_memo.zoo train`` uses for ``algo`` on ``env_id`` without ``-conf``.

    An entry for the env (or ``atari`` for an Atari env, as the zoo does) in the bundled
    ``zoo_configs/<algo>.yml`` comes first, then one in rl-zoo3's ``hyperparams/<algo>.yml``; only when
    neither has one, the ``default`` entry of the bundled file, then of rl-zoo3's. It reads the files and
    changes nothing.

    :param algo: A zoo algorithm name.
    :param env_id: A gymnasium env id.
    :return: The file (``None`` when there is none for ``algo``) and the entry's key (``None`` when no file has
        one: the zoo then fails with its own message).
    """
    files = [path for path in (bundled_config(algo), zoo_config(algo)) if path is not None]
    for path in files:
        entry = _env_entry(path, env_id)
        if entry is not None:
            return path, entry
    for path in files:
        if "default" in (yaml.safe_load(path.read_text()) or {}):
            return path, "default"
    return (files[0] if files else None), None


def config_message(algo: str, env_id: str, path: Path | None, entry: str | None) -> str:
    """
    The line ``train`` prints about the config that :func:`resolve_config` chose.

    :param algo: A zoo algorithm name.
    :param env_id: A gymnasium env id.
    :param path: The config file.
    :param entry: The entry's key.
    :return: For example ``sb3_memo.zoo: hyperparameters for ppo_lstm on X from <path> (entry 'X')``.
    """
    if path is None:
        return f"sb3_memo.zoo: no config file for {algo}"
    if entry is None:
        return f"sb3_memo.zoo: no entry for {env_id} and no 'default' entry in {path}"
    detail = f"entry {entry!r}" if entry == env_id else f"entry {entry!r}, no entry for {env_id}"
    return f"sb3_memo.zoo: hyperparameters for {algo} on {env_id} from {path} ({detail})"


# ------------------------------------------------------------------ Optuna
def episode_length(env_id: str, env_kwargs: dict[str, Any] | None = None) -> int | None:
    """
    The most steps one episode of ``env_id`` lasts (a trial, for trial envs), when the env says; else ``None``.

    It makes the env once and, from the outermost wrapper in, takes the first of: a ``TimeLimit``'s
    ``max_episode_steps``, a ``trial_steps`` attribute (:class:`~sb3_memo.common.wrappers.TrialWrapper`;
    ``None`` there, for trials counted in episodes, means unknown), an ``episode_length`` or a ``horizon``.

    :param env_id: A registered gymnasium env id.
    :param env_kwargs: Keyword arguments of ``gym.make``, as the zoo passes them.
    :return: The length in steps, or ``None``.
    """
    import gymnasium as gym

    env = gym.make(env_id, **(env_kwargs or {}))
    try:
        layer: Any = env
        while True:
            if isinstance(layer, gym.wrappers.TimeLimit):
                return int(layer._max_episode_steps)
            for name in ("trial_steps", "episode_length", "horizon"):
                # Wrappers forward unknown attributes to the env inside: look at this layer's own ones only
                if name in vars(layer) or isinstance(getattr(type(layer), name, None), property):
                    value = getattr(layer, name)
                    return None if value is None else int(value)
            if not isinstance(layer, gym.Wrapper):
                return None
            layer = layer.env
    finally:
        env.close()


def l_seg_choices(episode_steps: int | None) -> list[int]:
    """
    The segment lengths the memo sampler offers: those of ``L_SEG_CHOICES`` shorter than an episode.

    A segment shorter than the episode gets at least one summary written and read within it. When no choice
    fits, the longest power of 2 below the episode length (at least 2).

    :param episode_steps: The episode length (:func:`episode_length`), ``None`` when unknown: all choices.
    :return: The choices, ascending.
    """
    if episode_steps is None:
        return list(L_SEG_CHOICES)
    fitting = [l_seg for l_seg in L_SEG_CHOICES if l_seg < episode_steps]
    return fitting or [max(2, 2 ** ((episode_steps - 1).bit_length() - 1))]


def convert_memo_params(params: dict[str, Any], variant: str = "memo") -> dict[str, Any]:
    """
    Turn the raw Optuna parameters of :func:`make_memo_sampler` into MemoPPO hyperparameters.

    The zoo also calls it (as ``HYPERPARAMS_CONVERTER[algo]``) on a stored trial's ``params`` for ``--trial-id``, so
    it needs nothing else: ``batch_size`` is ``2**batch_size_pow`` (the sampler bounds it by ``n_envs``; studies
    sampled before that stored ``batch_split_pow``, ``batch_size = n_steps / 2**batch_split_pow``), and ``l_sum``
    is capped at ``l_seg / 4``.

    :param params: Raw parameters (``n_steps_pow``, ``batch_size_pow``, ``one_minus_gamma``, ``d_model``, ...).
    :param variant: The memory variant when ``params`` has none (algorithms with a fixed variant do not sample it).
    :return: Keyword arguments of ``MemoPPO``, with ``policy_kwargs`` holding ``memory_kwargs``.
    """
    p = dict(params)
    n_steps = 2 ** p.pop("n_steps_pow")
    if "batch_size_pow" in p:
        batch_size = 2 ** p.pop("batch_size_pow")
    else:
        batch_size = n_steps // 2 ** p.pop("batch_split_pow")
    variant = p.pop("variant", variant)
    memory = dict(variant=variant, d_model=p.pop("d_model"), n_layers=p.pop("n_layers"), n_heads=p.pop("n_heads"))
    memory["d_ff"] = memory["d_model"] * p.pop("d_ff_ratio")
    memory["l_seg"] = p.pop("l_seg")
    l_sum = p.pop("l_sum", None)
    if variant != "fct":
        # At least 4x compression where l_seg allows it, and always 0 < l_sum < l_seg
        memory["l_sum"] = min(l_sum, max(1, memory["l_seg"] // 4))
    policy_kwargs = dict(
        ortho_init=False,
        net_arch=NET_ARCHS[p.pop("net_arch")],
        activation_fn=ACTIVATIONS[p.pop("activation_fn")],
        memory_kwargs=memory,
    )
    return dict(
        n_steps=n_steps,
        batch_size=batch_size,
        gamma=1 - p.pop("one_minus_gamma"),
        gae_lambda=1 - p.pop("one_minus_gae_lambda"),
        policy_kwargs=policy_kwargs,
        **p,  # learning_rate, ent_coef, clip_range, n_epochs, max_grad_norm, train_prefix
    )


def _two_adic(n: int) -> int:
    """The exponent of the largest power of 2 dividing ``n`` (``n >= 1``)."""
    return (n & -n).bit_length() - 1


def make_memo_sampler(
    variants: Sequence[str], episode_steps: int | None = None
) -> Callable[[optuna.Trial, int, int, dict], dict[str, Any]]:
    """
    A memo-aware Optuna sampler for the zoo's ``-optimize``: PPO's usual parameters plus the memory.

    It samples the memory width, depth, heads and MLP ratio, ``l_seg``, ``l_sum`` (2 to 16, at most ``l_seg / 4``),
    the variant (when ``variants`` offers a choice) and ``train_prefix``. Ranges are CPU-sized, and every sampled
    combination is a valid config, so no trial fails at construction. The draws fit the task:

    - ``l_seg`` is shorter than an episode (:func:`l_seg_choices`);
    - ``n_steps`` (32 to 2048) and ``batch_size`` are at least ``2 * l_seg``, so a training row can write a
      summary and read it;
    - ``batch_size`` is a power of 2 that divides the rollout (``n_steps * n_envs``), at most 4096.

    The ranges of ``n_steps_pow`` and ``batch_size_pow`` depend on earlier draws, so the zoo's multivariate TPE
    samples those two on their own.

    :param variants: Memory variants to choose from (``("fct",)`` fixes it).
    :param episode_steps: The episode (trial) length of the env (:func:`episode_length`), ``None`` when unknown.
    :return: A sampler with the zoo's signature ``(trial, n_actions, n_envs, additional_args) -> hyperparams``.
    """
    l_segs = l_seg_choices(episode_steps)

    def sample(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
        l_seg = trial.suggest_categorical("l_seg", l_segs)
        min_pow = (2 * l_seg - 1).bit_length()  # the smallest k with 2**k >= 2 * l_seg
        n_steps_pow = trial.suggest_int("n_steps_pow", max(N_STEPS_POW_RANGE[0], min_pow), N_STEPS_POW_RANGE[1])
        max_batch_pow = min(n_steps_pow + _two_adic(n_envs), MAX_BATCH_POW)
        params: dict[str, Any] = {
            "l_seg": l_seg,
            "n_steps_pow": n_steps_pow,
            "batch_size_pow": trial.suggest_int("batch_size_pow", min_pow, max_batch_pow),
            "one_minus_gamma": trial.suggest_float("one_minus_gamma", 0.0001, 0.03, log=True),
            "one_minus_gae_lambda": trial.suggest_float("one_minus_gae_lambda", 0.0001, 0.1, log=True),
            "learning_rate": trial.suggest_float("learning_rate", 1e-5, 0.002, log=True),
            "ent_coef": trial.suggest_float("ent_coef", 1e-8, 0.1, log=True),
            "clip_range": trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3]),
            "n_epochs": trial.suggest_categorical("n_epochs", [5, 10, 20]),
            "max_grad_norm": trial.suggest_float("max_grad_norm", 0.3, 2.0),
            "net_arch": trial.suggest_categorical("net_arch", list(NET_ARCHS)),
            "activation_fn": trial.suggest_categorical("activation_fn", list(ACTIVATIONS)),
            "train_prefix": trial.suggest_categorical("train_prefix", ["window", "state", "grad"]),
            "d_model": trial.suggest_categorical("d_model", [32, 64, 128]),
            "n_layers": trial.suggest_int("n_layers", 1, 3),
            "n_heads": trial.suggest_categorical("n_heads", [2, 4]),  # head_dim 8..64: even, as RoPE needs
            "d_ff_ratio": trial.suggest_categorical("d_ff_ratio", [2, 4]),
        }
        if len(variants) > 1:
            params["variant"] = trial.suggest_categorical("variant", list(variants))
        if params.get("variant", variants[0]) != "fct":
            params["l_sum"] = trial.suggest_categorical("l_sum", [2, 4, 8, 16])  # capped at l_seg / 4
        hyperparams = convert_memo_params(params, variants[0])
        for key in ("n_steps", "batch_size", "gamma"):
            trial.set_user_attr(key, hyperparams[key])
        return hyperparams

    return sample


def register_zoo(episode_steps: int | None = None) -> None:
    """
    Put ``memo_ppo``, ``memo_fct`` and ``memo_rmt`` into rl-zoo3's registries (in place; idempotent).

    ``ALGOS`` gets :class:`~sb3_memo.MemoPPO` for each name; ``HYPERPARAMS_SAMPLER`` and ``HYPERPARAMS_CONVERTER``
    get the memo-aware sampler and its converter, for ``-optimize``. Call it before rl-zoo3 builds its parser.

    :param episode_steps: The episode length of the env to tune on (:func:`episode_length`), which bounds the
        sampled ``l_seg``; ``None``: unknown. ``python -m sb3_memo.zoo train -optimize`` passes it.
    """
    from rl_zoo3 import hyperparams_opt
    from rl_zoo3.utils import ALGOS

    import sb3_memo  # registers the sb3_memo/... env ids

    for algo, variants in MEMO_ALGOS.items():
        ALGOS[algo] = sb3_memo.MemoPPO
        hyperparams_opt.HYPERPARAMS_SAMPLER[algo] = make_memo_sampler(variants, episode_steps)
        hyperparams_opt.HYPERPARAMS_CONVERTER[algo] = functools.partial(convert_memo_params, variant=variants[0])


# ------------------------------------------------------------------ zoo scripts
def generate_metadata(model_name: str, env_id: str, mean_reward: float, std_reward: float) -> dict[str, Any]:
    """
    The model card metadata of ``huggingface_sb3.push_to_hub.generate_metadata`` (3.0), which rl-zoo3 imports.

    ``sb3-team-hf-integration`` 3.2 keeps it as ``_generate_metadata``, returning a ``ModelCardData``; rl-zoo3
    passes the result to ``metadata_save``, which takes a dict.

    :param model_name: The model's name in the card (rl-zoo3 passes the algorithm class name).
    :param env_id: The env id.
    :param mean_reward: Mean evaluation return.
    :param std_reward: Standard deviation of the evaluation returns.
    :return: Tags, library name and the ``model-index`` evaluation result.
    """
    from huggingface_sb3.push_to_hub import _generate_metadata

    return _generate_metadata(model_name, env_id, mean_reward, std_reward).to_dict()


@contextlib.contextmanager
def _hub_metadata_compat() -> Iterator[None]:
    """Provide ``huggingface_sb3.push_to_hub.generate_metadata`` while rl-zoo3's ``push_to_hub`` runs, if missing."""
    # Not `from huggingface_sb3 import push_to_hub`: the package's function of that name hides the module
    hf_push = importlib.import_module("huggingface_sb3.push_to_hub")
    added = not hasattr(hf_push, "generate_metadata")
    if added:
        hf_push.generate_metadata = generate_metadata  # type: ignore[attr-defined]
    try:
        yield
    finally:
        if added:
            del hf_push.generate_metadata


@contextlib.contextmanager
def _ffmpeg_on_path() -> Iterator[None]:
    """Put ``imageio-ffmpeg``'s binary on the ``PATH`` as ``ffmpeg`` when no ``ffmpeg`` command is there."""
    if shutil.which("ffmpeg") is not None:
        yield
        return
    try:
        import imageio_ffmpeg

        binary = imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        yield  # the zoo's ffmpeg steps then fail with the shell's message
        return
    old_path = os.environ.get("PATH", "")
    with tempfile.TemporaryDirectory(prefix="sb3_memo_ffmpeg_") as folder:
        os.symlink(binary, Path(folder) / "ffmpeg")
        os.environ["PATH"] = os.pathsep.join([folder, old_path]) if old_path else folder
        try:
            yield
        finally:
            os.environ["PATH"] = old_path


def _through_bridge(args: Any) -> Any:
    """``[python, -m, rl_zoo3.X, ...]`` -> ``[sys.executable, -m, sb3_memo.zoo, X, ...]`` for our commands."""
    if isinstance(args, (list, tuple)) and len(args) >= 3 and args[1] == "-m":
        module = str(args[2])
        command = module.removeprefix("rl_zoo3.")
        if module.startswith("rl_zoo3.") and command in COMMANDS:
            return [sys.executable, "-m", "sb3_memo.zoo", command, *args[3:]]
    return args


@contextlib.contextmanager
def _zoo_subprocesses_through_bridge() -> Iterator[None]:
    """Run the zoo's ``subprocess.call(["python", "-m", "rl_zoo3.<command>", ...])`` through this bridge."""
    original = subprocess.call

    @functools.wraps(original)
    def call(args: Any, *posargs: Any, **kwargs: Any) -> int:
        return original(_through_bridge(args), *posargs, **kwargs)

    subprocess.call = call  # type: ignore[assignment]
    try:
        yield
    finally:
        subprocess.call = original  # type: ignore[assignment]


# ------------------------------------------------------------------ CLI
class StoreParams(argparse.Action):
    """
    rl-zoo3's ``StoreDict`` (``key:value`` pairs, each value evaluated as Python), with a clear error for a bad pair.

    The syntax stays the zoo's, so ``--params`` takes what ``rl_zoo3.train --hyperparams`` takes. Where the zoo
    would end in a raw traceback from ``eval`` (a pair without a colon, or a string not quoted as one), this names
    the pair and the fix.
    """

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option_string=None):
        import rl_zoo3.utils
        from rl_zoo3.utils import StoreDict

        for pair in values:
            key, colon, value = pair.partition(":")
            if not key or not colon:
                parser.error(f"{option_string} {pair!r}: expected key:value, e.g. n_epochs:10")
            try:
                eval(value, vars(rl_zoo3.utils))  # the globals StoreDict evaluates in
            except Exception as err:
                parser.error(
                    f"{option_string} {pair!r}: the value {value!r} is not a Python expression ({type(err).__name__}: "
                    f"{err}). Values are evaluated as in rl-zoo3's --hyperparams: quote a string twice, e.g. "
                    f"{key}:\"'{value}'\""
                )
        StoreDict(self.option_strings, self.dest, nargs=self.nargs)(parser, namespace, values, option_string)


def _probe(argv: Sequence[str]) -> argparse.Namespace:
    """The ``train`` options the bridge itself needs, with the zoo's defaults; the zoo parses the rest."""
    from rl_zoo3.utils import StoreDict

    probe = argparse.ArgumentParser(add_help=False)
    probe.add_argument("--algo", default="ppo")
    probe.add_argument("--env", default="CartPole-v1")
    probe.add_argument("-conf", "--conf-file", default=None)
    probe.add_argument("-optimize", "--optimize-hyperparameters", action="store_true")
    probe.add_argument("--gym-packages", nargs="+", default=[])
    probe.add_argument("--env-kwargs", nargs="+", action=StoreDict)
    known, _ = probe.parse_known_args(list(argv))
    return known


def _with_default_config(argv: list[str]) -> list[str]:
    """
    Add ``--conf-file zoo_configs/<algo>.yml`` to ``train`` arguments that name no config, when
    :func:`resolve_config` picks the bundled file (else the zoo reads its own), and print which entry it is.
    """
    known = _probe(argv)
    if known.conf_file is not None:
        return argv
    path, entry = resolve_config(known.algo, known.env)
    print(config_message(known.algo, known.env, path, entry))
    if path is not None and path == bundled_config(known.algo):
        return [*argv, "--conf-file", str(path)]
    return argv


def _tuning_episode_steps(argv: list[str]) -> int | None:
    """The episode length of the env of a ``train -optimize`` command (:func:`episode_length`), else ``None``."""
    import gymnasium as gym
    import rl_zoo3.import_envs  # noqa: F401  (registers the NoVel envs)

    known = _probe(argv)
    if not known.optimize_hyperparameters:
        return None
    for module in known.gym_packages:
        importlib.import_module(module)
    if known.env not in gym.envs.registry:
        return None  # the zoo reports an unknown env itself
    env_kwargs = known.env_kwargs
    if env_kwargs is None:
        path = Path(known.conf_file) if known.conf_file else resolve_config(known.algo, known.env)[0]
        if path is not None and path.suffix in (".yml", ".yaml") and path.is_file():
            entries = yaml.safe_load(path.read_text()) or {}
            entry = entries.get(known.env) or entries.get("default") or {}
            env_kwargs = entry.get("env_kwargs") if isinstance(entry.get("env_kwargs"), dict) else None
    return episode_length(known.env, env_kwargs)


def usage() -> str:
    """The help text of ``python -m sb3_memo.zoo``: the subcommands and the zoo module each runs."""
    lines = ["usage: python -m sb3_memo.zoo [COMMAND] ARGS", "", "rl-zoo3 with memo_ppo, memo_fct and memo_rmt.", ""]
    lines += ["commands (default: train):"]
    lines += [f"  {name:<16} {module} (its own --help lists its options)" for name, module in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """
    ``python -m sb3_memo.zoo [COMMAND] ARGS``: an rl-zoo3 command (``train`` by default) with our algorithms.

    The commands are ``train``, ``enjoy``, ``record_video``, ``record_training``, ``push_to_hub`` and
    ``load_from_hub``. ``train`` gets the config that :func:`resolve_config` picks unless one is given, and for
    ``-optimize`` samplers bounded by the env's episode length. An unknown command is an error listing them.

    :param argv: Arguments (default: ``sys.argv[1:]``); the zoo's parsers read them from ``sys.argv``.
    """
    import runpy

    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] in ("-h", "--help"):
        print(usage())
        return
    if args and not args[0].startswith("-") and args[0] not in COMMANDS:
        raise SystemExit(f"python -m sb3_memo.zoo: unknown command {args[0]!r}\n\n{usage()}")
    command = args.pop(0) if args and args[0] in COMMANDS else "train"
    register_zoo()
    if command == "train":
        args = _with_default_config(args)
        if "-h" not in args and "--help" not in args:
            register_zoo(episode_steps=_tuning_episode_steps(args))
    sys.argv = [f"{Path(sys.argv[0]).name} {command}", *args]
    if command == "train":
        from rl_zoo3.train import train

        train()
    elif command == "enjoy":
        from rl_zoo3.enjoy import enjoy  # imports the hub loader, which needs `requests`

        enjoy()
    else:
        # These are scripts: run them as __main__, after register_zoo() filled the registries their parsers read.
        with contextlib.ExitStack() as stack:
            if command in ("record_training", "push_to_hub"):
                stack.enter_context(_ffmpeg_on_path())
            if command == "record_training":
                stack.enter_context(_zoo_subprocesses_through_bridge())
            if command == "push_to_hub":
                stack.enter_context(_hub_metadata_compat())
            runpy.run_module(COMMANDS[command], run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()

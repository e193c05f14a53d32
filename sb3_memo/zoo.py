"""
The rl-zoo3 bridge: ``python -m sb3_memo.zoo train|enjoy [usual rl_zoo3 arguments]``.

rl-zoo3 has no plugin mechanism: ``--algo`` takes ``choices=list(ALGOS)``, fixed when its parser is built, and
``--gym-packages`` is imported only after parsing. So :func:`register_zoo` mutates the zoo's registries in place
(every zoo module imports the same ``ALGOS`` dict), and :func:`main` calls it before handing over to the zoo's own
``train`` or ``enjoy``. Registered names, all :class:`~sb3_memo.MemoPPO`, each with its own config file:

- ``memo_ppo``: Memo (``zoo_configs/memo_ppo.yml``);
- ``memo_fct``: the full-context transformer baseline (``zoo_configs/memo_fct.yml``, ``variant: fct``);
- ``memo_rmt``: the RMT baseline, latest summary only (``zoo_configs/memo_rmt.yml``, ``variant: rmt``).

Separate names keep each variant's runs under its own ``logs/<algo>/`` folder and its own Optuna sampler.
Without ``-conf``, ``train`` reads the bundled ``zoo_configs/<algo>.yml`` when there is one (also for ``ppo_lstm``,
our matched RecurrentPPO configs). ``import sb3_memo`` registers our env ids, so ``--gym-packages sb3_memo`` is
accepted but not needed. ``enjoy`` imports the zoo's hub loader, which needs ``requests``.
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import optuna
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
    "load_from_hub": "rl_zoo3.load_from_hub",
}

NET_ARCHS = {"tiny": dict(pi=[64], vf=[64]), "small": dict(pi=[64, 64], vf=[64, 64])}
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}


def bundled_config(algo: str) -> Path | None:
    """
    Our config file for ``algo`` (``zoo_configs/<algo>.yml``), or ``None`` when we ship none.

    :param algo: A zoo algorithm name.
    :return: The path, if the file exists.
    """
    path = CONFIG_DIR / f"{algo}.yml"
    return path if path.is_file() else None


# ------------------------------------------------------------------ Optuna
def convert_memo_params(params: dict[str, Any], variant: str = "memo") -> dict[str, Any]:
    """
    Turn the raw Optuna parameters of :func:`make_memo_sampler` into MemoPPO hyperparameters.

    The zoo also calls it (as ``HYPERPARAMS_CONVERTER[algo]``) on a stored trial's ``params`` for ``--trial-id``, so
    it needs nothing else: ``batch_size`` is ``n_steps / 2**k`` (valid whatever ``n_envs`` is) and ``l_sum`` is capped
    at ``l_seg / 4``.

    :param params: Raw parameters (``n_steps_pow``, ``batch_split_pow``, ``one_minus_gamma``, ``d_model``, ...).
    :param variant: The memory variant when ``params`` has none (algorithms with a fixed variant do not sample it).
    :return: Keyword arguments of ``MemoPPO``, with ``policy_kwargs`` holding ``memory_kwargs``.
    """
    p = dict(params)
    n_steps = 2 ** p.pop("n_steps_pow")
    variant = p.pop("variant", variant)
    memory = dict(variant=variant, d_model=p.pop("d_model"), n_layers=p.pop("n_layers"), n_heads=p.pop("n_heads"))
    memory["d_ff"] = memory["d_model"] * p.pop("d_ff_ratio")
    memory["l_seg"] = p.pop("l_seg")
    l_sum = p.pop("l_sum", None)
    if variant != "fct":
        memory["l_sum"] = min(l_sum, memory["l_seg"] // 4)  # at least 4x compression, so always l_sum < l_seg
    policy_kwargs = dict(
        ortho_init=False,
        net_arch=NET_ARCHS[p.pop("net_arch")],
        activation_fn=ACTIVATIONS[p.pop("activation_fn")],
        memory_kwargs=memory,
    )
    return dict(
        n_steps=n_steps,
        batch_size=n_steps // 2 ** p.pop("batch_split_pow"),
        gamma=1 - p.pop("one_minus_gamma"),
        gae_lambda=1 - p.pop("one_minus_gae_lambda"),
        policy_kwargs=policy_kwargs,
        **p,  # learning_rate, ent_coef, clip_range, n_epochs, max_grad_norm, train_prefix
    )


def make_memo_sampler(variants: Sequence[str]) -> Callable[[optuna.Trial, int, int, dict], dict[str, Any]]:
    """
    A memo-aware Optuna sampler for the zoo's ``-optimize``: PPO's usual parameters plus the memory.

    It samples the memory width, depth, heads and MLP ratio, ``l_seg``, ``l_sum`` (2 to 16, at most ``l_seg / 4``),
    the variant (when ``variants`` offers a choice) and ``train_prefix``. Ranges are CPU-sized, and every sampled
    combination is a valid config, so no trial fails at construction.

    :param variants: Memory variants to choose from (``("fct",)`` fixes it).
    :return: A sampler with the zoo's signature ``(trial, n_actions, n_envs, additional_args) -> hyperparams``.
    """

    def sample(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
        params: dict[str, Any] = {
            "n_steps_pow": trial.suggest_int("n_steps_pow", 5, 11),  # 32 .. 2048 steps per env
            "batch_split_pow": trial.suggest_int("batch_split_pow", 0, 3),  # batch_size = n_steps / 1, 2, 4 or 8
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
            "l_seg": trial.suggest_categorical("l_seg", [16, 32, 64, 128]),
        }
        if len(variants) > 1:
            params["variant"] = trial.suggest_categorical("variant", list(variants))
        if params.get("variant", variants[0]) != "fct":
            params["l_sum"] = trial.suggest_categorical("l_sum", [2, 4, 8, 16])  # capped at l_seg / 4
        trial.set_user_attr("n_steps", 2 ** params["n_steps_pow"])
        trial.set_user_attr("gamma", 1 - params["one_minus_gamma"])
        return convert_memo_params(params, variants[0])

    return sample


def register_zoo() -> None:
    """
    Put ``memo_ppo``, ``memo_fct`` and ``memo_rmt`` into rl-zoo3's registries (in place; idempotent).

    ``ALGOS`` gets :class:`~sb3_memo.MemoPPO` for each name; ``HYPERPARAMS_SAMPLER`` and ``HYPERPARAMS_CONVERTER``
    get the memo-aware sampler and its converter, for ``-optimize``. Call it before rl-zoo3 builds its parser.
    """
    from rl_zoo3 import hyperparams_opt
    from rl_zoo3.utils import ALGOS

    import sb3_memo  # registers the sb3_memo/... env ids

    for algo, variants in MEMO_ALGOS.items():
        ALGOS[algo] = sb3_memo.MemoPPO
        hyperparams_opt.HYPERPARAMS_SAMPLER[algo] = make_memo_sampler(variants)
        hyperparams_opt.HYPERPARAMS_CONVERTER[algo] = functools.partial(convert_memo_params, variant=variants[0])


# ------------------------------------------------------------------ CLI
def _with_default_config(argv: list[str]) -> list[str]:
    """Add ``-conf zoo_configs/<algo>.yml`` to zoo ``train`` arguments that name no config, when we ship one."""
    probe = argparse.ArgumentParser(add_help=False)
    probe.add_argument("--algo", default="ppo")
    probe.add_argument("-conf", "--conf-file", default=None)
    known, _ = probe.parse_known_args(argv)
    config = bundled_config(known.algo)
    if known.conf_file is None and config is not None:
        return [*argv, "--conf-file", str(config)]
    return argv


def usage() -> str:
    """The help text of ``python -m sb3_memo.zoo``: the subcommands and the zoo module each runs."""
    lines = ["usage: python -m sb3_memo.zoo [COMMAND] ARGS", "", "rl-zoo3 with memo_ppo, memo_fct and memo_rmt.", ""]
    lines += ["commands (default: train):"]
    lines += [f"  {name:<14} {module} (its own --help lists its options)" for name, module in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """
    ``python -m sb3_memo.zoo [COMMAND] ARGS``: an rl-zoo3 command (``train`` by default) with our algorithms.

    The commands are ``train``, ``enjoy``, ``record_video`` and ``load_from_hub``. ``train``
    gets the bundled config of a memo algo unless one is given. An unknown command is an error listing them.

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
    sys.argv = [f"{Path(sys.argv[0]).name} {command}", *args]
    if command == "train":
        from rl_zoo3.train import train

        train()
    elif command == "enjoy":
        from rl_zoo3.enjoy import enjoy  # imports the hub loader, which needs `requests`

        enjoy()
    else:
        # These are scripts: run them as __main__, after register_zoo() filled the registries their parsers read.
        runpy.run_module(COMMANDS[command], run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()

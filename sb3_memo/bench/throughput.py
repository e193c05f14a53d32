"""
``sb3-memo bench throughput``: ``learn()`` env-steps/s of MemoPPO against stock RecurrentPPO.

Both algorithms run the same workloads in one process, with the same PPO settings, taking turns
one rollout and update at a time, so their ratio is measured side by side under the same load
(this machine is noisy: compare ratios, not absolute numbers across runs). Time is split into
collection, training (the PPO update) and, for MemoPPO, the refresh after each update.

Workloads:

- ``cartpole``: ``CartPoleNoVel-v1`` with the zoo's tuned ``ppo_lstm`` settings (8 envs, ``n_steps=32``,
  ``batch_size=256``, 20 epochs, LSTM 64 with a critic LSTM), and MemoPPO at a comparable parameter count.
- ``long-trial``: the passive T-Maze with a 500-step corridor (501-step trials), 8 envs, ``n_steps=128``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch as th
from rich.console import Console
from rich.table import Table
from sb3_contrib import RecurrentPPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

from sb3_memo.common.buffers import PREFIX_MODES
from sb3_memo.memo_ppo import MemoPPO


def parse_recipe(spec: str) -> dict[str, Any]:
    """
    A ``--prefix`` value as MemoPPO arguments.

    ``mode`` or ``mode:k`` (``window:4``, ``grad:2``: ``prefix_grad_segments=k``), optionally followed by
    ``,old_policy=behaviour``, ``,window_grad=False`` (the window under ``no_grad``), ``,reuse_prefix=True`` (that
    prefix run once per update), ``,shared_memory=False`` (the critic's own memory core, as RecurrentPPO's
    ``enable_critic_lstm=True``) and memory-config changes to the workload's: ``,seg_jitter=0.2`` (segment
    randomisation), ``,l_seg=64``, ``,l_sum=4`` and ``,residual=gru``.
    E.g. ``state,old_policy=behaviour,seg_jitter=0.2`` is the recipe that was the default before.

    :param spec: The recipe.
    :return: ``train_prefix``, and where given ``prefix_grad_segments``, ``old_policy``, ``window_grad``,
        ``reuse_prefix``, ``shared_memory`` and ``memory`` (the memory-config changes).
    """
    head, *options = spec.split(",")
    mode, _, k = head.partition(":")
    bad = mode not in PREFIX_MODES or (k and (not k.isdigit() or mode not in ("window", "grad")))
    recipe: dict[str, Any] = dict(train_prefix=mode, **({"prefix_grad_segments": int(k)} if k and not bad else {}))
    for option in options:
        key, _, value = option.partition("=")
        if key == "old_policy" and value in ("update", "behaviour"):
            recipe["old_policy"] = value
        elif key == "seg_jitter" and value.replace(".", "", 1).isdigit():
            recipe.setdefault("memory", {})["seg_jitter"] = float(value)
        elif key in ("l_seg", "l_sum") and value.isdigit():
            recipe.setdefault("memory", {})[key] = int(value)
        elif key == "residual" and value in ("add", "gru"):
            recipe.setdefault("memory", {})["residual"] = value
        elif key == "shared_memory" and value in ("True", "False"):
            recipe["shared_memory"] = value == "True"
        elif key == "window_grad" and value in ("True", "False") and mode == "window":
            recipe["window_grad"] = value == "True"
        elif key == "reuse_prefix" and value in ("True", "False"):
            recipe["reuse_prefix"] = value == "True"
        else:
            bad = True
    if bad:
        raise argparse.ArgumentTypeError(
            f"bad recipe {spec!r}: use one of {PREFIX_MODES}, or window:K / grad:K with K segments, then optionally "
            "',old_policy=update|behaviour', ',window_grad=True|False' (window only), ',reuse_prefix=True|False', "
            "',shared_memory=True|False', "
            "',seg_jitter=X', ',l_seg=N', ',l_sum=N' and ',residual=add|gru'"
        )
    return recipe


class PhaseTimer(BaseCallback):
    """Splits ``learn()`` wall time into collection (rollout start to end) and the rest (the update)."""

    def __init__(self) -> None:
        super().__init__()
        self.collect = self.update = 0.0
        self._mark = 0.0
        self._in_rollout = False

    def _on_training_start(self) -> None:
        self._mark = time.perf_counter()

    def _on_rollout_start(self) -> None:
        now = time.perf_counter()
        self.update += now - self._mark
        self._mark, self._in_rollout = now, True

    def _on_rollout_end(self) -> None:
        now = time.perf_counter()
        self.collect += now - self._mark
        self._mark, self._in_rollout = now, False

    def _on_training_end(self) -> None:
        if not self._in_rollout:
            self.update += time.perf_counter() - self._mark

    def _on_step(self) -> bool:
        return True


@dataclass
class Workload:
    """An env and the PPO settings both algorithms share."""

    name: str
    env_id: str
    ppo: dict[str, Any]
    lstm_kwargs: dict[str, Any]
    memo_kwargs: dict[str, Any]
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    normalize: bool = False
    n_envs: int = 8

    def make_env(self, seed: int):
        if self.env_id.endswith("NoVel-v1"):
            import rl_zoo3.import_envs  # noqa: F401  (registers the NoVel envs)
        env = make_vec_env(self.env_id, n_envs=self.n_envs, seed=seed, env_kwargs=self.env_kwargs)
        return VecNormalize(env, norm_reward=False) if self.normalize else env


def workloads() -> dict[str, Workload]:
    zoo_ppo = dict(n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98, n_epochs=20, ent_coef=0.0, learning_rate=1e-3)
    heads = dict(ortho_init=False, activation_fn=nn.ReLU, net_arch=dict(pi=[64], vf=[64]))
    return {
        "cartpole": Workload(
            "cartpole",
            "CartPoleNoVel-v1",
            zoo_ppo,
            lstm_kwargs=dict(**heads, lstm_hidden_size=64, enable_critic_lstm=True),
            memo_kwargs=dict(**heads, memory_kwargs=dict(d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=16, l_sum=2)),
            normalize=True,
        ),
        "long-trial": Workload(
            "long-trial",
            "sb3_memo/TMaze-v0",
            dict(n_steps=128, batch_size=256, n_epochs=10, gamma=0.99, learning_rate=3e-4),
            lstm_kwargs=dict(lstm_hidden_size=64, enable_critic_lstm=True, net_arch=[64]),
            memo_kwargs=dict(
                net_arch=[64], memory_kwargs=dict(d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=64, l_sum=4)
            ),
            env_kwargs=dict(corridor_length=500),
        ),
    }


def n_params(model: BaseAlgorithm) -> int:
    return sum(p.numel() for p in model.policy.parameters())


def time_learn_interleaved(models: list[BaseAlgorithm], timesteps: int) -> list[dict[str, float]]:
    """
    Run ``learn`` for every model, one rollout and update at a time, taking turns; return each model's
    env-steps/s and phase split.

    Taking turns puts every model under the same load as the others: run one after the other, a
    burst of load from elsewhere on this noisy machine lands on one model only and skews the ratio.
    The order is reversed every round, so that no model always runs first.

    :param models: The models (each learns from its own env).
    :param timesteps: Env steps per model.
    :return: One dict per model, in order.
    """
    timers = [PhaseTimer() for _ in models]
    walls = [0.0] * len(models)
    order = list(range(len(models)))
    rounds = 0
    while any(m.num_timesteps < timesteps for m in models):
        for i in order if rounds % 2 == 0 else order[::-1]:
            model = models[i]
            if model.num_timesteps >= timesteps:
                continue
            # One learn() call per rollout: learn() collects a rollout, then updates.
            start = time.perf_counter()
            model.learn(model.n_steps * model.n_envs, callback=timers[i], reset_num_timesteps=rounds == 0)
            walls[i] += time.perf_counter() - start
        rounds += 1
    results = []
    for model, timer, wall in zip(models, timers, walls, strict=True):
        refresh = getattr(model, "refresh_seconds", 0.0)
        results.append(
            dict(
                steps_per_s=model.num_timesteps / wall,
                wall_s=wall,
                collect_s=timer.collect,
                train_s=timer.update - refresh,
                refresh_s=refresh,
                timesteps=model.num_timesteps,
            )
        )
    return results


def _memo(work: Workload, recipe: dict[str, Any], seed: int) -> MemoPPO:
    policy_kwargs = dict(work.memo_kwargs)
    if "memory" in recipe:
        policy_kwargs["memory_kwargs"] = {**policy_kwargs["memory_kwargs"], **recipe.pop("memory")}
    if "shared_memory" in recipe:
        policy_kwargs["shared_memory"] = recipe.pop("shared_memory")
    return MemoPPO("MlpPolicy", work.make_env(seed), seed=seed, policy_kwargs=policy_kwargs, **recipe, **work.ppo)


def _recipe_arg(spec: str) -> str:
    parse_recipe(spec)
    return spec


def bench_workload(work: Workload, timesteps: int, prefixes: list[str], seed: int, console: Console) -> list[dict[str, Any]]:
    lstm = RecurrentPPO("MlpLstmPolicy", work.make_env(seed), seed=seed, policy_kwargs=work.lstm_kwargs, **work.ppo)
    memos = [_memo(work, parse_recipe(p), seed) for p in prefixes]
    timings = time_learn_interleaved([lstm, *memos], timesteps)
    rows = [dict(workload=work.name, algo="RecurrentPPO", prefix="-", params=n_params(lstm), **timings[0])]
    for prefix, memo, timing in zip(prefixes, memos, timings[1:], strict=True):
        rows.append(dict(workload=work.name, algo="MemoPPO", prefix=prefix, params=n_params(memo), **timing))
        rows[-1]["ratio"] = rows[-1]["steps_per_s"] / rows[0]["steps_per_s"]
    for row in rows:
        console.print(_line(row))
    return rows


def _line(row: dict[str, Any]) -> str:
    return (
        f"  {row['workload']:<10} {row['algo']:<12} {row['prefix']:<9} {row['steps_per_s']:8.0f} steps/s "
        f"(collect {row['collect_s']:.1f}s, train {row['train_s']:.1f}s, refresh {row['refresh_s']:.1f}s)"
    )


def results_table(rows: list[dict[str, Any]]) -> Table:
    table = Table(title="learn() throughput: MemoPPO / RecurrentPPO, measured side by side")
    for col in (
        "workload",
        "algo",
        "train_prefix",
        "params",
        "env-steps/s",
        "ratio",
        "collect s",
        "train s",
        "refresh s",
        "wall s",
    ):
        table.add_column(col, justify="left" if col in ("workload", "algo", "train_prefix") else "right")
    for r in rows:
        ratio = f"{r['ratio']:.2f}x" if "ratio" in r else "1.00x"
        table.add_row(
            r["workload"],
            r["algo"],
            r["prefix"],
            f"{r['params']:,}",
            f"{r['steps_per_s']:.0f}",
            ratio,
            f"{r['collect_s']:.1f}",
            f"{r['train_s']:.1f}",
            f"{r['refresh_s']:.1f}",
            f"{r['wall_s']:.1f}",
        )
    return table


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """
    Register the options of ``sb3-memo bench throughput``.

    :param parser: The sub-command's parser.
    """
    parser.add_argument("--workloads", nargs="+", default=list(workloads()), choices=list(workloads()))
    parser.add_argument("--timesteps", type=int, default=16_384, help="env steps per run")
    parser.add_argument(
        "--prefix",
        nargs="+",
        type=_recipe_arg,
        default=list(PREFIX_MODES),
        help="MemoPPO training recipes: train_prefix modes, or window:K / grad:K with prefix_grad_segments=K "
        "(default: every mode; the first listed is the one the target is judged on)",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest for these small models here)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=Path("bench_results/throughput.json"))
    parser.set_defaults(handler=main)


def main(args: argparse.Namespace) -> int:
    """
    Run the throughput bench from parsed arguments.

    :param args: Parsed command-line arguments.
    :return: Exit status.
    """
    console = Console()
    th.set_num_threads(args.threads)
    rows = []
    start = time.perf_counter()
    for name in args.workloads:
        console.print(f"[bold]{name}[/bold]: {args.timesteps} env steps per run")
        rows += bench_workload(workloads()[name], args.timesteps, args.prefix, args.seed, console)
    console.print(results_table(rows))
    for name in args.workloads:
        first = next(r for r in rows if r["workload"] == name and "ratio" in r)
        verdict = "PASS" if first["ratio"] >= 2.0 else "MISS"
        console.print(f"{name}: MemoPPO ({first['prefix']}) / RecurrentPPO = {first['ratio']:.2f}x (target >= 2x: {verdict})")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    payload = dict(
        command=getattr(args, "command_line", ""), threads=args.threads, wall_s=time.perf_counter() - start, rows=rows
    )
    args.json.write_text(json.dumps(payload, indent=2))
    console.print(f"wrote {args.json} ({payload['wall_s']:.0f} s)")
    return 0

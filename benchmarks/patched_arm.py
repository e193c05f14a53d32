"""
Train one MemoPPO zoo entry with one part of its policy network patched, to bisect what in the network changes
learning (the CartPoleNoVel bisection in the learning log).

The arm is built as ``sb3-memo compare`` builds it (rl-zoo3's ``ExperimentManager`` from the bundled or given
config), patched before training, and evaluated over deterministic episodes every ``--eval-freq`` env-steps and
at the end. A patch applies in the acting and the training path alike. Arms:

- ``none``: unpatched (its evaluations are this script's own draws, so compare it with this arm, not with compare);
- ``norm_off``: each core's final RMS norm is the identity;
- ``torch_init``: each core's linear layers at PyTorch's default init instead of normal(0, 0.02);
- ``mlp_actor``, ``mlp_critic``, ``mlp_both``: that core's output is replaced by Tanh of its input projection, the
  projection initialised as SB3's MLP layers (orthogonal, gain sqrt 2). The path through that core is then
  Linear + Tanh, net_arch's layers, and the head: PPO's ``MlpPolicy`` with one more hidden layer. The core still
  runs, so the state advances as before, and its cost stays.

    python benchmarks/patched_arm.py --arm mlp_critic --seed 0 --conf-dir <folder> --params frame_stack:2
"""

from __future__ import annotations

import argparse
import contextlib
import json
import tempfile
import time

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import sync_envs_normalization
from torch import nn

from sb3_memo import compare
from sb3_memo.memory import MemoTransformer
from sb3_memo.zoo import register_zoo

ARMS = ("none", "norm_off", "torch_init", "mlp_actor", "mlp_critic", "mlp_both")


def tanh_of_input(core: MemoTransformer) -> None:
    """Make ``core`` return Tanh of its input tokens in both paths, while its state still advances."""
    step, forward_trials = core.step, core.forward_trials

    def patched_step(x: th.Tensor, state, *args, **kwargs) -> th.Tensor:
        step(x, state, *args, **kwargs)
        return th.tanh(x)

    def patched_forward_trials(x: th.Tensor, lengths: th.Tensor | None = None, *args, **kwargs):
        _, state = forward_trials(x, lengths, *args, **kwargs)
        select = kwargs.get("select")
        if select is not None:
            return th.tanh(x)[select], state
        valid = th.ones(x.shape[:2], dtype=th.bool, device=x.device)
        if lengths is not None:
            valid = th.arange(x.shape[1], device=x.device)[None] < lengths.to(x.device)[:, None]
        return th.tanh(x) * valid[..., None], state

    core.step, core.forward_trials = patched_step, patched_forward_trials


def patch_policy(policy, arm: str) -> None:
    """
    Apply ``arm`` to a :class:`~sb3_memo.common.policies.MemoActorCriticPolicy` before training.

    :param policy: The policy (with its own critic core, or one shared trunk).
    :param arm: One of ``ARMS``.
    """
    if arm not in ARMS:
        raise ValueError(f"Unknown arm {arm!r}: one of {ARMS}.")
    cores = {"actor": (policy.memory, policy.memory_in)}
    if policy.critic_memory is not None:
        cores["critic"] = (policy.critic_memory, policy.critic_memory_in)
    if arm.startswith("mlp_"):
        which = ["actor", "critic"] if arm == "mlp_both" else [arm.removeprefix("mlp_")]
        missing = [name for name in which if name not in cores]
        if missing:
            raise ValueError(f"Arm {arm!r} needs a critic core of its own (shared_memory=False).")
        for name in which:
            core, memory_in = cores[name]
            nn.init.orthogonal_(memory_in.weight, gain=np.sqrt(2))
            nn.init.zeros_(memory_in.bias)
            tanh_of_input(core)
        return
    for core, _ in cores.values():
        if arm == "norm_off":
            core.norm.forward = lambda x: x
        elif arm == "torch_init":
            for module in core.modules():
                if isinstance(module, nn.Linear):
                    module.reset_parameters()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arm", required=True, choices=ARMS)
    parser.add_argument("--env", default="CartPoleNoVel-v1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timesteps", type=int, help="env-steps (default: the entry's n_timesteps)")
    parser.add_argument("--conf-dir", help="folder with a memo_ppo.yml (default: the bundled one)")
    parser.add_argument("--params", nargs="+", help="hyperparameter overrides, as compare's --params")
    parser.add_argument("--eval-freq", type=int, default=12_500)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--out", help="write the result as JSON here too")
    parser.add_argument("--run-dir", help="keep the zoo's run folder here (its progress.csv has every train/ diagnostic)")
    args = parser.parse_args()

    import rl_zoo3.import_envs  # noqa: F401  (registers the zoo's envs)

    th.set_num_threads(1)
    register_zoo()
    with contextlib.ExitStack() as stack:
        out = args.run_dir or stack.enter_context(tempfile.TemporaryDirectory())
        argv = ["--env", args.env, "--algos", "memo_ppo"]
        argv += ["--timesteps", str(args.timesteps)] if args.timesteps else []
        argv += ["--conf-dir", args.conf_dir] if args.conf_dir else []
        argv += ["--params", *args.params] if args.params else []
        [(spec, manager, model)] = compare.build_runs(argv, args.seed, out)
        patch_policy(model.policy, args.arm)
        eval_env = manager.create_envs(1, eval_env=True)
        evaluations: list[float] = []

        def evaluate() -> float:
            sync_envs_normalization(model.get_env(), eval_env)
            mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True)
            return round(float(mean), 1)

        class Evaluate(BaseCallback):
            def _on_step(self) -> bool:
                if self.num_timesteps // args.eval_freq > len(evaluations):
                    evaluations.append(evaluate())
                return True

        start = time.time()
        model.learn(spec.timesteps, callback=Evaluate())
        wall = time.time() - start
        result = {"arm": args.arm, "seed": args.seed, "evals": evaluations, "final": evaluate(), "wall_s": round(wall)}
    print(json.dumps(result))
    if args.out:
        with open(args.out, "w") as file:
            json.dump(result, file)


if __name__ == "__main__":
    main()

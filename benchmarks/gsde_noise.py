"""
How large gSDE's action noise is for the final models of an ``sb3-memo compare`` folder, MemoPPO beside RecurrentPPO.

gSDE's noise is ``latent_pi @ (eps * sigma)``, so its size grows with the policy latent. For each seed's final
model of each algo (with its ``VecNormalize`` statistics), run deterministic steps, read ``latent_pi`` with a
forward hook on the policy net and print its mean norm and the noise's standard deviation
``sqrt(latent_pi^2 @ sigma^2)``. ``--fresh`` does the same for freshly initialised models (the folder's env and
the algos' bundled entries are not read then: PendulumNoVel-v1 with the zoo's ppo_lstm settings).

    python benchmarks/gsde_noise.py runs/compare/PendulumNoVel-v1-...
    python benchmarks/gsde_noise.py --fresh
"""

from __future__ import annotations

import argparse
import glob
import os

import numpy as np
import torch as th
from sb3_contrib import RecurrentPPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

from sb3_memo.memo_ppo import MemoPPO

ALGOS = {"memo_ppo": MemoPPO, "ppo_lstm": RecurrentPPO}


def noise_scale(model, env, steps: int) -> tuple[float, float]:
    """Mean ``latent_pi`` norm and mean gSDE noise standard deviation over ``steps`` deterministic steps."""
    latents = []
    hook = model.policy.mlp_extractor.policy_net.register_forward_hook(lambda m, i, o: latents.append(o.detach()))
    obs, state, starts = env.reset(), None, np.ones(env.num_envs, dtype=bool)
    for _ in range(steps):
        action, state = model.predict(obs, state=state, episode_start=starts, deterministic=True)
        obs, _, starts, _ = env.step(action)
    hook.remove()
    latent = th.cat(latents)
    sigma = th.exp(model.policy.log_std.detach())  # (latent_dim, action_dim)
    noise_std = th.sqrt((latent**2) @ (sigma**2))
    return float(latent.norm(dim=-1).mean()), float(noise_std.mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", nargs="?", help="an sb3-memo compare output folder (of a gSDE env)")
    parser.add_argument("--fresh", action="store_true", help="freshly initialised PendulumNoVel-v1 models instead")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()
    th.set_num_threads(1)
    import rl_zoo3.import_envs  # noqa: F401  (registers the NoVel envs)

    if args.fresh:
        heads = dict(ortho_init=False, activation_fn=nn.ReLU, net_arch=dict(pi=[64], vf=[64]))
        memory = dict(variant="memo", d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=32, l_sum=4)
        kwargs = {
            "memo_ppo": ("MlpPolicy", dict(**heads, memory_kwargs=memory)),
            "ppo_lstm": ("MlpLstmPolicy", dict(**heads, lstm_hidden_size=64, enable_critic_lstm=True)),
        }
        for algo, (policy, policy_kwargs) in kwargs.items():
            for seed in range(3):
                env = VecNormalize(make_vec_env("PendulumNoVel-v1", n_envs=4, seed=seed))
                model = ALGOS[algo](policy, env, use_sde=True, sde_sample_freq=4, seed=seed, policy_kwargs=policy_kwargs)
                norm, std = noise_scale(model, env, args.steps)
                print(f"{algo} seed{seed} (fresh): latent norm {norm:.2f}, gSDE noise std {std:.2f}")
        return
    if args.folder is None:
        parser.error("give a compare folder, or --fresh")
    for algo, cls in ALGOS.items():
        for path in sorted(glob.glob(os.path.join(args.folder, "zoo", "seed*", algo, "*_1", "*.zip"))):
            env_id = os.path.basename(path)[: -len(".zip")]
            env = make_vec_env(env_id, n_envs=4, seed=args.seed)
            stats = os.path.join(path[: -len(".zip")], "vecnormalize.pkl")
            if os.path.exists(stats):
                env = VecNormalize.load(stats, env)
                env.training, env.norm_reward = False, False
            model = cls.load(path, env=env, device="cpu")
            if not model.use_sde:
                raise SystemExit(f"{path} does not use gSDE")
            norm, std = noise_scale(model, env, args.steps)
            print(f"{algo} {path.split(os.sep)[-4]}: latent norm {norm:.2f}, gSDE noise std {std:.2f}")


if __name__ == "__main__":
    main()

"""
How the final models of an ``sb3-memo compare`` folder end their episodes: length, phase in the segment, last observation.

For each seed's final MemoPPO model (with its ``VecNormalize`` statistics, where the run had them), run
deterministic episodes and print the episode lengths, each ending episode's step modulo ``l_seg`` (do episodes
end right after a segment close?) and the first observation features at the end, in the env's units (for
rl-zoo's CartPoleNoVel: cart position, masked velocity, pole angle, masked velocity; ``|x| > 2.4`` is a cart off
the track, ``|angle| > 0.21`` a fallen pole).

    python benchmarks/episode_ends.py runs/compare/CartPoleNoVel-v1-... --episodes 30
"""

from __future__ import annotations

import argparse
import glob
import os

import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

import sb3_memo.envs  # noqa: F401  (registers the sb3_memo/ ids)
from sb3_memo.memo_ppo import MemoPPO


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", help="an sb3-memo compare output folder")
    parser.add_argument("--algo", default="memo_ppo")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--features", type=int, default=2, help="observation features to print at each end")
    parser.add_argument("--seed", type=int, default=123)
    args = parser.parse_args()
    th.set_num_threads(1)
    import rl_zoo3.import_envs  # noqa: F401  (registers CartPoleNoVel-v1 and the other NoVel envs)

    models = sorted(glob.glob(os.path.join(args.folder, "zoo", "seed*", args.algo, "*_1", "*.zip")))
    if not models:
        raise SystemExit(f"no final {args.algo} model under {args.folder}/zoo/seed*/{args.algo}/")
    for path in models:
        env_id = os.path.basename(path)[: -len(".zip")]
        env = make_vec_env(env_id.replace("-", "/", 1) if env_id.startswith("sb3_memo-") else env_id, n_envs=1, seed=args.seed)
        stats = os.path.join(path[: -len(".zip")], "vecnormalize.pkl")
        if os.path.exists(stats):
            env = VecNormalize.load(stats, env)
            env.training, env.norm_reward = False, False
        model = MemoPPO.load(path, env=env)
        l_seg = model.policy.memory_config.l_seg
        lengths, ends = [], []
        obs, state, start, n = env.reset(), None, np.ones(1, dtype=bool), 0
        while len(lengths) < args.episodes:
            action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
            obs, _, done, info = env.step(action)
            n, start = n + 1, done
            if done[0]:
                lengths.append(n)
                last = info[0]["terminal_observation"]
                if isinstance(env, VecNormalize):  # back to the env's own units
                    last = env.unnormalize_obs(last)
                ends.append([round(float(v), 3) for v in last[: args.features]])
                n = 0
        seed = path.split(os.sep)[-4]
        lengths_ = np.array(lengths)
        print(f"{seed}: mean length {lengths_.mean():.1f}, lengths {lengths}")
        ended = lengths_[lengths_ < int(env.get_attr("spec")[0].max_episode_steps or 10**9)]
        phases = sorted((ended % l_seg).tolist())
        print(f"  phase in the segment (length mod l_seg={l_seg}) of the episodes that ended early: {phases}")
        print(f"  first {args.features} observation features at each end (env units): {ends}")


if __name__ == "__main__":
    main()

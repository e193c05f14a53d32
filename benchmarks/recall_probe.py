"""
Supervised long-recall probe of the memory core: how many Adam steps until it carries a clue ``T`` steps.

Each example is a passive-T-Maze observation stream: the clue (+1 or -1) at step 0, blanks, and a junction flag
at step ``T``; a linear head on the core's output at step ``T`` must name the clue (cross-entropy, batches of 16).
This isolates credit assignment through the summaries from RL's noise: it is what PPO's junction loss asks of
the memory, with a clean label on every example. Prints the steps to 95 % accuracy on 256 fresh examples
(evaluated every 50 steps, in eval mode: fixed ``l_seg``).

    python benchmarks/recall_probe.py --T 200 --l-seg 32 --l-sum 4 --lr 1e-3 --seed 0 --seg-jitter 0.2
"""

from __future__ import annotations

import argparse
import time

import torch as th
from torch import nn

from sb3_memo.memory import MemoConfig, MemoTransformer


def batch(n: int, T: int) -> tuple[th.Tensor, th.Tensor]:
    labels = th.randint(0, 2, (n,))
    obs = th.zeros(n, T + 1, 2)
    obs[:, 0, 1] = 1 - 2 * labels.float()
    obs[:, T, 0] = 1
    return obs, labels


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--T", type=int, default=200)
    parser.add_argument("--l-seg", type=int, default=32)
    parser.add_argument("--l-sum", type=int, default=4)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seg-jitter", type=float, default=0.0)
    parser.add_argument("--max-steps", type=int, default=3000)
    args = parser.parse_args()
    th.set_num_threads(1)
    th.manual_seed(args.seed)
    cfg = MemoConfig(
        d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=args.l_seg, l_sum=args.l_sum, seg_jitter=args.seg_jitter
    )
    core, inp, head = MemoTransformer(cfg), nn.Linear(2, 64), nn.Linear(64, 2)
    params = [*core.parameters(), *inp.parameters(), *head.parameters()]
    opt = th.optim.Adam(params, lr=args.lr, eps=1e-5)
    start, acc = time.perf_counter(), 0.0
    label = f"T={args.T} l_seg={args.l_seg} l_sum={args.l_sum} lr={args.lr} seed={args.seed} seg_jitter={args.seg_jitter}"
    for step in range(1, args.max_steps + 1):
        core.train()
        obs, labels = batch(16, args.T)
        loss = nn.functional.cross_entropy(head(core.forward_trials(inp(obs))[0][:, args.T]), labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 50 == 0:
            core.eval()
            with th.no_grad():
                obs, labels = batch(256, args.T)
                acc = (head(core.forward_trials(inp(obs))[0][:, args.T]).argmax(-1) == labels).float().mean().item()
            if acc >= 0.95:
                print(f"{label}: 95% at step {step} ({time.perf_counter() - start:.0f} s)")
                return
    print(f"{label}: not by {args.max_steps} (accuracy {acc:.2f}, {time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()

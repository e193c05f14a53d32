"""
Where PPO's log-ratio is large: every loss sample's log-ratio, by epoch and by the sample's place in its segment.

SB3's ``train/approx_kl`` is one mean per update. This trains one zoo entry as ``sb3-memo compare`` builds it
(rl-zoo3's ``ExperimentManager``) and records, for every loss sample of every epoch, ``log pi_new - log pi_old``
and, for MemoPPO, the sample's trial step (so its place in the acting segment: ``trial step % l_seg``). Then it
prints, per quarter of the budget, the approx-KL (SB3's estimator ``(r - 1) - log r``) of all epochs, of the first
epoch and of the last, quantiles of ``|log r|``, and the share of the approx-KL that the top 1 % of samples carry;
and, for MemoPPO, the approx-KL by place in the segment. A first epoch's approx-KL is the gap between the acting
policy and the update's before any step (with ``old_policy="behaviour"`` and segment randomisation).

    python benchmarks/ratio_by_position.py train --env CartPoleNoVel-v1 --algo memo_ppo --seed 0 --out memo_s0.npz
    python benchmarks/ratio_by_position.py report memo_s0.npz --l-seg 64

The run trains with the entry's settings and no evaluation callback, so its random draws differ from the
same seed's ``sb3-memo compare`` run; the final model is evaluated over 20 deterministic episodes.
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
import time

import numpy as np

FIELDS = ("update", "epoch", "log_ratio", "advantage", "clip_range", "trial_step")


def place_bins(l_seg: int) -> list[tuple[int, int]]:
    """Bins of the place in a segment: the first steps after a close one by one, then quarters of the segment."""
    edges = sorted({0, 1, 2, 4, 8, l_seg // 4, l_seg // 2, 3 * l_seg // 4, l_seg} & set(range(l_seg + 1)))
    return list(itertools.pairwise(edges))


def record_ratios(model) -> dict[str, list[np.ndarray]]:
    """
    Wrap ``model``'s rollout buffer and policy so that every PPO loss sample's log-ratio is recorded.

    :param model: A ``MemoPPO`` or ``RecurrentPPO`` model, before ``learn``.
    :return: The record, filled as the model learns: per minibatch, one array per field of :data:`FIELDS`.
    """
    record: dict[str, list[np.ndarray]] = {key: [] for key in FIELDS}
    buffer, policy = model.rollout_buffer, model.policy
    current: dict[str, object] = {"calls": -1, "samples": None}
    steps_of: dict[int, np.ndarray] = {}
    if hasattr(buffer, "loss_spans"):  # MemoPPO: each row's trial steps, from its span
        get_samples = buffer._get_samples

        def samples_with_steps(group):
            samples = get_samples(group)
            steps = []
            for span in group:
                t = np.arange(span.start, span.end)
                before = t - span.trial_start if span.trial_start is not None else buffer.history.lengths[span.env] + t
                steps.append(before)
            steps_of[id(samples)] = np.concatenate(steps)
            return samples

        buffer._get_samples = samples_with_steps
    get = buffer.get

    def epochs(batch_size=None):
        current["calls"] += 1  # one get() per epoch
        for samples in get(batch_size):
            current["samples"] = samples
            yield samples

    buffer.get = epochs
    evaluate_actions = policy.evaluate_actions

    def evaluate(obs, actions, lstm_states, episode_starts):
        values, log_prob, entropy = evaluate_actions(obs, actions, lstm_states, episode_starts)
        samples = current["samples"]
        mask = (samples.mask > 1e-8).cpu().numpy()
        log_ratio = (log_prob.detach() - samples.old_log_prob).cpu().numpy()[mask]
        update, epoch = divmod(current["calls"], model.n_epochs)
        record["log_ratio"].append(log_ratio.astype(np.float32))
        advantage = samples.advantages.cpu().numpy()[mask]
        if model.normalize_advantage:  # as the loss sees it
            advantage = (advantage - advantage.mean()) / (advantage.std(ddof=1) + 1e-8)
        record["advantage"].append(advantage.astype(np.float32))
        clip_range = model.clip_range(model._current_progress_remaining)
        record["clip_range"].append(np.full(len(log_ratio), clip_range, np.float32))
        record["update"].append(np.full(len(log_ratio), update, np.int32))
        record["epoch"].append(np.full(len(log_ratio), epoch, np.int16))
        record["trial_step"].append(steps_of.get(id(samples), np.full(len(log_ratio), -1)).astype(np.int32))
        return values, log_prob, entropy

    policy.evaluate_actions = evaluate
    return record


def train(args: argparse.Namespace) -> None:
    import rl_zoo3.import_envs  # noqa: F401  (registers the zoo's envs)
    import torch as th
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import sync_envs_normalization

    from sb3_memo import compare
    from sb3_memo.zoo import register_zoo

    th.set_num_threads(1)
    register_zoo()
    with tempfile.TemporaryDirectory() as out:
        argv = ["--env", args.env, "--algos", args.algo]
        argv += ["--timesteps", str(args.timesteps)] if args.timesteps else []
        argv += ["--conf-dir", args.conf_dir] if args.conf_dir else []
        argv += ["--params", *args.params] if args.params else []
        [(spec, manager, model)] = compare.build_runs(argv, args.seed, out)
        record = record_ratios(model)
        start = time.perf_counter()
        model.learn(spec.timesteps)
        wall = time.perf_counter() - start
        eval_env = manager.create_envs(1, eval_env=True)
        sync_envs_normalization(model.get_env(), eval_env)
        final, _ = evaluate_policy(model, eval_env, n_eval_episodes=20, deterministic=True)
    np.savez_compressed(args.out, **{key: np.concatenate(value) for key, value in record.items()}, final=final, wall=wall)
    print(json.dumps({"final_eval": round(float(final), 2), "wall_s": round(wall, 1), "out": args.out}))


def approx_kl(log_ratio: np.ndarray) -> np.ndarray:
    """SB3's per-sample approx-KL estimator, ``(r - 1) - log r``."""
    return np.expm1(log_ratio) - log_ratio


def report(args: argparse.Namespace) -> None:
    curves = {}  # label -> the first epoch's approx-KL at each place in the segment
    labels = args.labels or args.files
    if len(labels) != len(args.files):
        raise SystemExit("--labels needs one label per file")
    for path, label in zip(args.files, labels, strict=True):
        d = np.load(path)
        log_ratio, update, epoch, step = d["log_ratio"].astype(np.float64), d["update"], d["epoch"], d["trial_step"]
        kl = approx_kl(log_ratio)
        print(f"{path}: final eval {float(d['final']):.1f}, {float(d['wall']):.0f} s, {len(kl):,} loss samples")
        n = int(update.max()) + 1
        if "advantage" in d:
            ratio, adv, eps = np.exp(log_ratio), d["advantage"], d["clip_range"]
            # PPO's clipped surrogate passes a gradient of weight r |A| where its unclipped term is the smaller one.
            passes = ~(((adv > 0) & (ratio > 1 + eps)) | ((adv < 0) & (ratio < 1 - eps)))
            weight = np.where(passes, ratio * np.abs(adv), 0.0)
            far = (ratio > 3) | (ratio < 1 / 3)
            share = weight[far].sum() / max(weight.sum(), 1e-12)
            print(f"  samples with r > 3 or r < 1/3: {far.mean():.4f} of all, {share:.4f} of the policy-gradient weight")
        print("  updates     approx-KL  epoch 0  last epoch  |log r| p50    p99  p99.9  top 1 % share")
        for a, b in [(0, n // 4), (n // 4, n // 2), (n // 2, 3 * n // 4), (3 * n // 4, n)]:
            sel = (update >= a) & (update < b)
            k = kl[sel]
            q = np.quantile(np.abs(log_ratio[sel]), [0.5, 0.99, 0.999])
            top = np.sort(k)[::-1][: max(1, len(k) // 100)].sum() / max(k.sum(), 1e-12)
            first, last = kl[sel & (epoch == 0)].mean(), kl[sel & (epoch == epoch.max())].mean()
            quantiles = f"{q[0]:11.4f} {q[1]:6.3f} {q[2]:6.3f}"
            print(f"  {a:4d}-{b:4d}  {k.mean():9.4f}  {first:7.4f}  {last:10.4f}  {quantiles}  {top:13.2f}")
        if (step >= 0).any() and args.l_seg:
            place = step % args.l_seg
            first = epoch == 0
            k = kl[first]
            top = k > np.quantile(k, 0.99)
            print(f"  epoch 0 by place in the acting segment (trial step % {args.l_seg}):")
            print("    place    samples  approx-KL  share of the top 1 %")
            for a, b in place_bins(args.l_seg):
                sel = (place[first] >= a) & (place[first] < b)
                share = (sel & top).sum() / top.sum()
                print(f"    [{a:2d}, {b:2d})  {sel.mean():7.3f}  {k[sel].mean() if sel.any() else 0:9.4f}  {share:19.3f}")
            by_place = np.bincount(place[first], weights=k, minlength=args.l_seg)
            curves[f"{label} (final eval {float(d['final']):.0f})"] = by_place / np.maximum(
                np.bincount(place[first], minlength=args.l_seg), 1
            )
    if args.plot and curves:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4))
        for label, curve in curves.items():
            ax.plot(np.arange(len(curve)), curve, label=label)
        ax.set_yscale("log")
        ax.set_xlabel(f"place in the acting segment (trial step % {args.l_seg}; 0: the first step after a close)")
        ax.set_ylabel("approx-KL, first epoch of each update")
        ax.set_title(args.title or "PPO's first-epoch approx-KL by place in the segment")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"plot: {args.plot}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train one zoo entry and record its log-ratios")
    t.add_argument("--env", required=True)
    t.add_argument("--algo", default="memo_ppo", help="zoo algo name (memo_ppo, ppo_lstm, ...)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--timesteps", type=int, help="env-steps (default: the entry's n_timesteps)")
    t.add_argument("--conf-dir", help="folder of <algo>.yml zoo configs (default: the bundled ones)")
    t.add_argument("--params", nargs="+", help="hyperparameter overrides, as sb3-memo compare's --params")
    t.add_argument("--out", required=True, help=".npz file to write")
    r = sub.add_parser("report", help="print the tables of recorded runs")
    r.add_argument("files", nargs="+")
    r.add_argument("--l-seg", type=int, help="the run's l_seg (for the table by place in the segment)")
    r.add_argument("--plot", help="PNG of the first epoch's approx-KL by place in the segment, one line per file")
    r.add_argument("--title", help="the plot's title")
    r.add_argument("--labels", nargs="+", help="the plot's label of each file (default: the paths)")
    args = parser.parse_args()
    train(args) if args.command == "train" else report(args)


if __name__ == "__main__":
    main()

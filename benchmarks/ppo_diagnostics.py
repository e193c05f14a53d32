"""
The PPO diagnostics of every run in an ``sb3-memo compare`` folder, averaged over phases of training.

Each run's ``progress.csv`` (SB3's logger; of a seed's reruns only the newest) holds one row per update. This
prints, per run and per phase (``--phases``, fractions of the budget), the mean approx-KL, clip fraction, clip
range, entropy loss, explained variance, value loss and training episode return. For MemoPPO it adds the gradient's
split between actor and critic after SB3's global ``max_grad_norm`` clip (``train/grad_norm/<module>``, logged as
each update's mean over its optimizer steps): the actor's part (its memory core, input layer and action head), the
critic's part (its own core and input layer, where it has them, and the value head), and the share of updates whose
total norm reached the clip (within 2 %). The split is from per-update means, so it is approximate where the norm
varies within an update; the heads' shared ``mlp_extractor`` counts in the total only.

Where an algo's PPO ratio does not start at 1 (MemoPPO with ``old_policy="behaviour"`` and segment
randomisation), approx-KL and clip fraction keep a floor as the learning rate decays; that is what this shows.

``--outliers`` prints instead, per run, how many updates were outliers of the kind a phase mean hides: an
approx-KL above ``--kl`` (a few samples with a very large log-ratio), a mean entropy below ``--entropy`` nats (a
policy that has nearly stopped exploring) and a policy-gradient loss above ``--pg-loss`` (SB3's clipped
objective leaves a sample's ratio unbounded where its advantage is negative, so a few such samples can dominate
an update).

    python benchmarks/ppo_diagnostics.py runs/compare/CartPoleNoVel-v1-...
    python benchmarks/ppo_diagnostics.py runs/compare/CartPoleNoVel-v1-... --outliers
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import itertools
from pathlib import Path

import numpy as np

COLUMNS = {
    "approx_kl": "train/approx_kl",
    "clip_frac": "train/clip_fraction",
    "clip_range": "train/clip_range",
    "entropy": "train/entropy_loss",
    "expl_var": "train/explained_variance",
    "value_loss": "train/value_loss",
    "ep_return": "rollout/ep_rew_mean",
}
ACTOR_MODULES = ("memory", "memory_in", "action_net")
CRITIC_MODULES = ("critic_memory", "critic_memory_in", "value_net")
GRADIENT_COLUMNS = ("actor_grad", "critic_grad", "clip_active")


def progress_files(folder: Path) -> list[Path]:
    """
    The ``progress.csv`` of every run under ``folder``, one per seed and algo: a seed's newest rerun (``<env>_2``
    over ``<env>_1``), by the rule of ``training_curves.py``, which this reuses.
    """
    spec = importlib.util.spec_from_file_location("training_curves", Path(__file__).with_name("training_curves.py"))
    curves = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(curves)
    return [run / "progress.csv" for run in curves.run_dirs(folder) if (run / "progress.csv").is_file()]


def phase_means(progress: Path, edges: list[float], max_grad_norm: float = 0.5) -> list[dict[str, float]]:
    """
    Mean of each of :data:`COLUMNS` and :data:`GRADIENT_COLUMNS` over the updates of each phase.

    :param progress: A run's ``progress.csv``.
    :param edges: Phase edges as fractions of the run's last logged env-step, from 0 to 1.
    :param max_grad_norm: The run's gradient clip, for ``clip_active``.
    :return: One dict per phase (NaN where a column has no value in it).
    """
    with progress.open() as f:
        rows = list(csv.DictReader(f))

    def column(key: str) -> np.ndarray:
        return np.array([float(r[key]) if r.get(key) not in (None, "") else np.nan for r in rows])

    steps = column("time/total_timesteps")
    total = np.nanmax(steps) if len(steps) else 0.0
    means = []
    for lo, hi in itertools.pairwise(edges):
        inside = (steps > lo * total) & (steps <= hi * total)
        phase = {}
        for name, key in COLUMNS.items():
            values = column(key)[inside] if key in (rows[0] if rows else {}) else np.array([])
            phase[name] = _mean(values)
        phase.update(_gradient_split(rows, column, inside, max_grad_norm))
        means.append(phase)
    return means


def outlier_updates(progress: Path, kl: float = 0.1, entropy: float = 0.1, pg_loss: float = 0.02) -> dict[str, int]:
    """
    How many of a run's updates had an approx-KL above ``kl``, a mean entropy below ``entropy`` and a
    policy-gradient loss above ``pg_loss``.

    :param progress: A run's ``progress.csv``.
    :param kl: The approx-KL bound.
    :param entropy: The entropy bound, in nats (SB3 logs ``train/entropy_loss``, the negative mean entropy).
    :param pg_loss: The policy-gradient loss bound.
    :return: ``updates`` (rows with an approx-KL), ``kl``, ``entropy`` and ``pg_loss`` counts.
    """
    with progress.open() as f:
        rows = [r for r in csv.DictReader(f) if r.get("train/approx_kl") not in (None, "")]

    def count(key: str, outside) -> int:
        return sum(1 for r in rows if r.get(key) not in (None, "") and outside(float(r[key])))

    return dict(
        updates=len(rows),
        kl=count("train/approx_kl", lambda v: v > kl),
        entropy=count("train/entropy_loss", lambda v: -v < entropy),
        pg_loss=count("train/policy_gradient_loss", lambda v: v > pg_loss),
    )


def _mean(values: np.ndarray) -> float:
    return float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")


def _gradient_split(rows: list[dict[str, str]], column, inside: np.ndarray, max_grad_norm: float) -> dict[str, float]:
    """The actor's and critic's parts of the clipped gradient norm, and the share of updates at the clip."""
    logged = [key for key in (rows[0] if rows else {}) if key.startswith("train/grad_norm/")]
    if not logged:
        return dict.fromkeys(GRADIENT_COLUMNS, float("nan"))

    def part(modules: list[str]) -> np.ndarray:
        return np.sqrt(sum(column(key)[inside] ** 2 for key in modules)) if modules else np.full(inside.sum(), np.nan)

    total = part(logged)
    updates = np.isfinite(total)
    return dict(
        actor_grad=_mean(part([f"train/grad_norm/{m}" for m in ACTOR_MODULES if f"train/grad_norm/{m}" in logged])),
        critic_grad=_mean(part([f"train/grad_norm/{m}" for m in CRITIC_MODULES if f"train/grad_norm/{m}" in logged])),
        clip_active=float((total[updates] >= 0.98 * max_grad_norm).mean()) if updates.any() else float("nan"),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", help="an sb3-memo compare output folder (or a run folder kept by patched_arm.py)")
    parser.add_argument("--phases", type=float, nargs="+", default=[0.25, 0.5, 0.75, 0.9], help="inner phase edges")
    parser.add_argument("--max-grad-norm", type=float, default=0.5, help="the runs' gradient clip (SB3's default 0.5)")
    parser.add_argument("--outliers", action="store_true", help="count each run's outlier updates instead")
    parser.add_argument("--kl", type=float, default=0.1, help="with --outliers: the approx-KL bound")
    parser.add_argument("--entropy", type=float, default=0.1, help="with --outliers: the entropy bound (nats)")
    parser.add_argument("--pg-loss", type=float, default=0.02, help="with --outliers: the policy-gradient loss bound")
    args = parser.parse_args()
    edges = [0.0, *sorted(args.phases), 1.0]
    files = progress_files(Path(args.folder))
    if not files:
        raise SystemExit(f"no zoo/seed*/<algo>/<env>/progress.csv under {args.folder}")
    if args.outliers:
        print(f"updates with approx-KL > {args.kl}, entropy < {args.entropy}, policy-gradient loss > {args.pg_loss}")
        for progress in files:
            counts = outlier_updates(progress, args.kl, args.entropy, args.pg_loss)
            label = f"{progress.parts[-3]} {progress.parts[-4]} ({progress.parts[-2]})"
            print(f"  {label:44} of {counts['updates']}: {counts['kl']:4d} {counts['entropy']:4d} {counts['pg_loss']:4d}")
        return
    names = [*COLUMNS, *GRADIENT_COLUMNS]
    header = "phase".ljust(12) + "".join(name.rjust(12) for name in names)
    for progress in files:
        seed, algo = progress.parts[-4], progress.parts[-3]
        print(f"{algo} {seed}\n  {header}")
        for (lo, hi), phase in zip(itertools.pairwise(edges), phase_means(progress, edges, args.max_grad_norm), strict=True):
            cells = "".join(f"{phase[name]:12.4g}" for name in names)
            print(f"  {f'{lo:.2f}-{hi:.2f}':12}{cells}")


if __name__ == "__main__":
    main()

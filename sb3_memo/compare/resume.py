"""
``--resume``: what an earlier comparison in the same folder left that this one can keep or continue.

- Finished runs are kept when the earlier comparison had the same settings (:data:`RESUME_KEYS`) and their algo
  the same config entry (:func:`finished_runs`), and so is the time they took (:func:`earlier_duration`).
- An unfinished run continues from its latest checkpoint (:func:`find_checkpoint`): the model, the VecNormalize
  statistics and what compare needs to go on, saved after every periodic evaluation (:func:`save_checkpoint`), and
  only when the checkpoint's fingerprint is the run's (:func:`run_fingerprint`).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from sb3_memo.compare.plan import RunSpec

CHECKPOINT_DIR = "checkpoint"  # the folder, in a run's folder, of its latest checkpoint
#: What an earlier comparison must share with this one (its ``results.json`` keys) for ``--resume`` to keep its
#: runs, and its time.
RESUME_KEYS = (
    "env",
    "env_kwargs",
    "timesteps",
    "params",
    "n_evals",
    "eval_episodes",
    "eval_trial_steps",
    "stream_windows",
)
#: The value of a key that an older ``results.json`` (or another command's record) leaves out.
RESUME_DEFAULTS: dict[str, Any] = {"env_kwargs": {}}


def same_settings(earlier: dict[str, Any], meta: dict[str, Any]) -> bool:
    """
    Whether an earlier comparison's record shares every :data:`RESUME_KEYS` setting with this one.

    :param earlier: The earlier ``results.json`` contents.
    :param meta: This comparison's record.
    :return: ``True`` when its runs may be kept.
    """
    return all(earlier.get(key, RESUME_DEFAULTS.get(key)) == meta.get(key, RESUME_DEFAULTS.get(key)) for key in RESUME_KEYS)


def run_fingerprint(spec: RunSpec) -> dict[str, Any]:
    """
    What a checkpoint must share with a run to be continued by it: the comparison's settings and the config entry.

    :param spec: The run.
    :return: A JSON-able dict, as a checkpoint's ``state.json`` holds it.
    """
    fingerprint = {
        "algo": spec.algo,
        "env_id": spec.env_id,
        "seed": spec.seed,
        "timesteps": spec.timesteps,
        "n_evals": spec.n_evals,
        "eval_episodes": spec.eval_episodes,
        "n_eval_envs": spec.n_eval_envs,
        "eval_trial_steps": spec.eval_trial_steps,
        "stream_windows": spec.stream_windows,
        "hyperparams": {k: repr(v) for k, v in spec.hyperparams.items()},
        "entry": spec.entry,
    }
    if spec.env_kwargs:  # only when given, so checkpoints written before the option still match
        fingerprint["env_kwargs"] = {k: repr(v) for k, v in spec.env_kwargs.items()}
    return json.loads(json.dumps(fingerprint, default=str))


def save_checkpoint(run_dir: Path, env_name: str, model: Any, state: dict[str, Any]) -> Path:
    """
    Save a run's checkpoint as ``<run_dir>/checkpoint/``, replacing the previous one.

    It holds ``model.zip``, ``<env_name>/vecnormalize.pkl`` when the run normalises (where rl-zoo3's
    ``--trained-agent`` looks for it), a copy of ``progress.csv`` and ``state.json`` (``state`` plus the sizes of the
    monitor files). The new set is written beside the old one and swapped in by renames, so a crash while saving
    leaves one complete checkpoint.

    :param run_dir: The run's folder (the zoo's ``save_path``).
    :param env_name: The zoo's name of the env (its id with ``/`` replaced).
    :param model: The model.
    :param state: What compare needs to continue: ``fingerprint``, ``env_steps``, ``evaluations``, ``npz``, timings.
    :return: The checkpoint folder.
    """
    final, new, old = (run_dir / f"{CHECKPOINT_DIR}{suffix}" for suffix in ("", ".new", ".old"))
    shutil.rmtree(new, ignore_errors=True)
    new.mkdir()
    model.save(new / "model.zip")
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        (new / env_name).mkdir()
        vec_normalize.save(str(new / env_name / "vecnormalize.pkl"))
    if (run_dir / "progress.csv").is_file():  # the logger flushes every row
        shutil.copyfile(run_dir / "progress.csv", new / "progress.csv")
    monitors = {path.name: path.stat().st_size for path in run_dir.glob("*.monitor.csv")}  # flushed every episode
    (new / "state.json").write_text(json.dumps({**state, "monitor_sizes": monitors}, default=str) + "\n")
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
    new.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def remove_checkpoint(run_dir: Path) -> None:
    """
    Remove a run's checkpoint, with any half-saved set beside it: the final model is saved, the checkpoint is spent.

    :param run_dir: The run's folder.
    """
    for suffix in ("", ".new", ".old"):
        shutil.rmtree(run_dir / f"{CHECKPOINT_DIR}{suffix}", ignore_errors=True)


def read_checkpoint(folder: Path) -> dict[str, Any] | None:
    """A checkpoint's ``state.json``, or ``None`` when ``folder`` holds no complete checkpoint."""
    try:
        state = json.loads((folder / "state.json").read_text())
    except (OSError, ValueError):
        return None
    return state if isinstance(state, dict) and (folder / "model.zip").is_file() else None


def find_checkpoint(spec: RunSpec) -> Path | None:
    """
    The checkpoint that ``spec`` continues from: the newest run folder's of this algorithm, seed and env whose
    fingerprint (:func:`run_fingerprint`) is the run's.

    :param spec: The run.
    :return: The checkpoint folder, or ``None`` (the run starts from scratch).
    """
    from huggingface_sb3 import EnvironmentName

    name = str(EnvironmentName(spec.env_id))
    root = Path(spec.out_dir) / "zoo" / f"seed{spec.seed}" / spec.algo
    runs = [(int(f.name[len(name) + 1 :]), f) for f in root.glob(f"{name}_*") if f.name[len(name) + 1 :].isdigit()]
    wanted = run_fingerprint(spec)
    for _, folder in sorted(runs, reverse=True):
        # checkpoint.old is complete only when a save died between its two renames
        for candidate in (folder / CHECKPOINT_DIR, folder / f"{CHECKPOINT_DIR}.old"):
            state = read_checkpoint(candidate)
            if state is not None and state.get("fingerprint") == wanted:
                return candidate
    return None


def attach_checkpoints(specs: list[RunSpec], console: Any) -> None:
    """
    Point every run that has a checkpoint (:func:`find_checkpoint`) at it, so that it continues from there.

    :param specs: The runs still to do; their ``resume`` is set.
    :param console: Where each continued run is announced.
    """
    for spec in specs:
        checkpoint = find_checkpoint(spec)
        if checkpoint is not None:
            spec.resume = str(checkpoint)
            steps = (read_checkpoint(checkpoint) or {}).get("env_steps", 0)
            console.print(f"resuming: {spec.key} continues from its checkpoint at {steps:,} env-steps ({checkpoint})")


def _same_comparison(out: Path, meta: dict[str, Any]) -> dict[str, Any] | None:
    # The earlier results.json in `out`, when it had this comparison's settings.
    path = out / "results.json"
    if not path.is_file():
        return None
    earlier = json.loads(path.read_text())
    return earlier if same_settings(earlier, meta) else None


def finished_in(earlier: dict[str, Any], meta: dict[str, Any]) -> list[dict[str, Any]]:
    """
    :func:`finished_runs` of an earlier ``results.json`` already read, e.g. at the start of an invocation that
    rewrites the file before it has decided about every run.

    :param earlier: The earlier comparison's ``results.json`` contents.
    :param meta: This comparison's metadata.
    :return: The kept run records.
    """
    if not earlier or not same_settings(earlier, meta):
        return []
    # An algo whose config entry changed (an edited file, another --conf-dir) is run again, seed by seed.
    entries = json.loads(json.dumps(meta.get("entries", {}), default=str))
    same_entry = {algo for algo in meta["algos"] if earlier.get("entries", {}).get(algo) == entries.get(algo)}
    first = meta.get("first_seed", 0)
    wanted = {(algo, seed) for algo in same_entry for seed in range(first, first + meta["seeds"])}
    return [r for r in earlier.get("runs", []) if r.get("status") == "done" and (r["algo"], r["seed"]) in wanted]


def finished_runs(out: Path, meta: dict[str, Any]) -> list[dict[str, Any]]:
    """
    The finished runs of an earlier comparison in ``out`` that this one would repeat exactly.

    A run is kept when the earlier comparison had the same env, budget, evaluation settings and ``--params``, its
    algo the same config entry, and the run's status is ``done``; runs that failed or were interrupted are run again
    (from their checkpoint, see :func:`find_checkpoint`).

    :param out: The output folder of the earlier comparison.
    :param meta: This comparison's metadata (see ``results.json``).
    :return: The kept run records.
    """
    earlier = _same_comparison(out, meta)
    return [] if earlier is None else finished_in(earlier, meta)


def earlier_duration(out: Path, meta: dict[str, Any]) -> float:
    """
    The seconds that earlier invocations of a resumed comparison spent, when their runs are kept.

    ``duration_s`` in ``results.json`` is then the time of every invocation together, not only the last.

    :param out: The output folder of the earlier comparison.
    :param meta: This comparison's metadata (see ``results.json``).
    :return: The earlier ``duration_s``, or 0 when nothing of the earlier comparison is kept.
    """
    earlier = _same_comparison(out, meta)
    return float(earlier.get("duration_s") or 0.0) if earlier is not None and finished_in(earlier, meta) else 0.0

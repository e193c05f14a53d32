"""``sb3-memo compare``: outputs of tiny comparisons, summaries, resuming, rl-zoo3's plots, and bad input."""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import io
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from sb3_memo import cli, compare

# Tiny configs with the bundled files' shape (one entry per env id; policy_kwargs as a string the zoo evaluates).
PPO = "n_envs: 2\n    n_steps: 32\n    batch_size: 32\n    n_epochs: 1\n    n_timesteps: 2560\n"
MEMO = "dict(net_arch=[16], memory_kwargs=dict(d_model=16, n_layers=1, n_heads=2, d_ff=32, l_seg=8, l_sum=2))"
LSTM = "dict(net_arch=[16], lstm_hidden_size=16)"
TINY_CONFIGS = {
    "memo_ppo": f'sb3_memo/TMaze50-v0:\n    policy: MlpPolicy\n    {PPO}    policy_kwargs: "{MEMO}"\n'
    f'sb3_memo/DarkKeyToDoorTrial-v0:\n    policy: MlpPolicy\n    {PPO}    policy_kwargs: "{MEMO}"\n',
    "ppo_lstm": f'sb3_memo/TMaze50-v0:\n    policy: MlpLstmPolicy\n    {PPO}    policy_kwargs: "{LSTM}"\n',
}


@pytest.fixture
def conf_dir(tmp_path: Path) -> Path:
    folder = tmp_path / "configs"
    folder.mkdir()
    for algo, text in TINY_CONFIGS.items():
        (folder / f"{algo}.yml").write_text(text)
    return folder


def run_compare(*args: str) -> int:
    return cli.main(["compare", *args])


def is_png(path: Path) -> bool:
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_quick_compare_writes_json_csv_and_figures(conf_dir, tmp_path, capsys):
    out = tmp_path / "out"
    status = run_compare(
        *("--env", "sb3_memo/TMaze50-v0", "--algos", "memo_ppo", "ppo_lstm", "--seeds", "1", "--quick"),
        *("--conf-dir", str(conf_dir), "--eval-episodes", "4", "--stream-window", "24", "--out", str(out)),
    )
    assert status == 0
    printed = capsys.readouterr().out
    assert "TMaze50-v0: eval return" in printed and "memo_ppo" in printed and "streaming evaluation" in printed

    results = json.loads((out / "results.json").read_text())
    assert results["timesteps"] == 256  # --quick: 10% of the entry's n_timesteps
    assert results["algos"] == ["memo_ppo", "ppo_lstm"] and results["machine"]["jobs"] == 2
    runs = {run["algo"]: run for run in results["runs"]}
    for algo, run in runs.items():
        assert run["status"] == "done", run.get("error")
        assert [e["env_steps"] for e in run["evaluations"]] == [64, 128, 192, 256]  # --quick: 4 evaluations
        assert all(e["return_mean"] in (0.0, 0.25, 0.5, 0.75, 1.0) for e in run["evaluations"])  # 4 episodes of 0 or 1
        assert all(e["success"] == e["return_mean"] for e in run["evaluations"])  # T-Maze: return is success
        assert run["env_steps_per_s"] > 0 and run["peak_rss_mb"] > 50 and run["wall_s"] > run["train_s"] > 0
        assert (Path(run["run_dir"]) / "sb3_memo-TMaze50-v0.zip").is_file()  # the zoo's layout
        # What rl-zoo3's plotting scripts read: EvalCallback's evaluations.npz, one row per evaluation.
        npz = np.load(Path(run["run_dir"]) / "evaluations.npz")
        assert list(npz["timesteps"]) == [64, 128, 192, 256] and npz["results"].shape == npz["ep_lengths"].shape == (4, 4)
        np.testing.assert_allclose(npz["results"].mean(axis=1), [e["return_mean"] for e in run["evaluations"]])
        command = (Path(run["run_dir"]) / "sb3_memo-TMaze50-v0" / "command.txt").read_text()
        assert command.startswith("sb3-memo compare --env sb3_memo/TMaze50-v0")  # not the worker's spawn line
        summary = results["summary"][algo]
        assert summary["done"] == 1 and summary["final"]["n"] == 1
        assert [c["env_steps"] for c in summary["checkpoints"]] == [64, 128, 192]
        assert summary["steps_to_threshold"]["threshold"] == 0.9
    assert [s["window"] for s in runs["memo_ppo"]["streaming"]] == [24]
    assert runs["ppo_lstm"]["streaming"] == []  # only MemoPPO has a KV window

    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == compare.CSV_COLUMNS
    assert sum(r["kind"] == "eval" for r in rows) == 8 and sum(r["kind"] == "stream" for r in rows) == 1
    assert is_png(out / "learning_curves.png") and is_png(out / "streaming.png")
    assert not (out / "icl_curve.png").exists()  # T-Maze is not a trial env


def test_trial_env_gets_the_in_context_learning_curve_over_seeds(conf_dir, tmp_path):
    out = tmp_path / "out"
    status = run_compare(
        *("--env", "sb3_memo/DarkKeyToDoorTrial-v0", "--algos", "memo_ppo", "--seeds", "2", "--timesteps", "128"),
        *("--n-evals", "2", "--eval-episodes", "2", "--eval-trial-steps", "100", "--stream-window", "24"),
        *("--conf-dir", str(conf_dir), "--out", str(out)),
    )
    assert status == 0
    results = json.loads((out / "results.json").read_text())
    assert results["eval_trial_steps"] == 100 and [r["seed"] for r in results["runs"]] == [0, 1]
    for run in results["runs"]:
        icl = run["evaluations"][-1]["icl"]
        assert icl["n_trials"][:2] == [2, 2]  # 100-step eval trials of <= 50-step episodes: at least 2 each
        assert len(icl["return"]) == len(icl["success"]) == len(icl["n_trials"])
        assert "icl" in run["streaming"][0]
    assert results["summary"]["memo_ppo"]["final"]["n"] == 2
    assert is_png(out / "icl_curve.png") and is_png(out / "streaming.png") and is_png(out / "learning_curves.png")


def record(algo: str, seed: int, returns: list[float], status: str = "done") -> dict:
    evaluations = [{"env_steps": 100 * (k + 1), "return_mean": r, "success": None, "spl": None} for k, r in enumerate(returns)]
    extra = {"env_steps_per_s": 500.0, "wall_s": 10.0, "peak_rss_mb": 400.0, "env_steps": 400, "streaming": []}
    return {"algo": algo, "seed": seed, "status": status, "evaluations": evaluations, **(extra if status == "done" else {})}


def test_summary_and_outputs_keep_finished_runs_of_an_interrupted_comparison(tmp_path):
    runs = [
        record("memo_ppo", 0, [0.5, 0.7, 0.95, 1.0]),
        record("memo_ppo", 1, [0.5, 0.5, 0.6, 0.8]),
        record("ppo_lstm", 0, [0.5, 0.5, 0.5, 0.5]),
        {"algo": "ppo_lstm", "seed": 1, "status": "interrupted", "evaluations": []},
    ]
    summary = compare.summarize(runs, ["memo_ppo", "ppo_lstm"], timesteps=400, threshold=0.9)
    memo, lstm = summary["memo_ppo"], summary["ppo_lstm"]
    assert memo["final"]["mean"] == pytest.approx(0.9) and memo["final"]["std"] == pytest.approx(0.1 * 2**0.5)  # ddof=1
    assert memo["final"]["values"] == [1.0, 0.8] and memo["final"]["iqm"] == pytest.approx(0.9)
    lo, hi = memo["final"]["iqm_ci"]
    assert 0.8 <= lo <= 0.9 <= hi <= 1.0
    assert [c["env_steps"] for c in memo["checkpoints"]] == [100, 200, 300]
    assert memo["steps_to_threshold"]["reached"] == 1 and memo["steps_to_threshold"]["env_steps"]["mean"] == 300
    assert (lstm["runs"], lstm["done"], lstm["steps_to_threshold"]["reached"]) == (2, 1, 0)
    meta = {"env": "sb3_memo/TMaze50-v0", "algos": ["memo_ppo", "ppo_lstm"], "interrupted": True}
    written = compare.write_outputs(tmp_path, meta, runs, summary)
    assert {p.name for p in written} == {"results.json", "results.csv", "learning_curves.png"}
    saved = json.loads((tmp_path / "results.json").read_text())
    assert [r["status"] for r in saved["runs"]] == ["done", "done", "done", "interrupted"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--env", "NoSuchEnv-v0"], "unknown env 'NoSuchEnv-v0'"),
        (["--env", "sb3_memo/TMaze50-v0", "--algos", "memo_ppo", "nope"], "unknown algo 'nope'"),
        (["--env", "sb3_memo/TMaze50-v0", "--seeds", "0"], "--seeds must be >= 1, got 0"),
        (["--env", "sb3_memo/TMaze50-v0", "--first-seed", "-1"], "--first-seed must be >= 0, got -1"),
        (["--env", "sb3_memo/TMaze200-v0", "--algos", "memo_ppo"], "memo_ppo.yml has no entry 'sb3_memo/TMaze200-v0'"),
        (["--env", "sb3_memo/TMaze50-v0", "--algos", "memo_rmt"], "memo_rmt.yml not found"),
        (["--env", "sb3_memo/TMaze50-v0", "--eval-trial-steps", "200"], "--eval-trial-steps needs a trial env"),
    ],
)
def test_bad_input_is_one_line_without_a_traceback(conf_dir, tmp_path, capsys, args, message):
    status = run_compare(*args, "--conf-dir", str(conf_dir), "--out", str(tmp_path / "out"))
    err = capsys.readouterr().err
    assert status == 2
    assert err.count("\n") == 1 and err.startswith("sb3-memo compare: error: ") and message in err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("pair", ["learning_rate:lin_2.5e-4", "n_epochs", "gamma:0.99)"])
def test_a_bad_params_pair_is_named_with_its_fix(capsys, pair):
    import argparse

    parser = argparse.ArgumentParser(prog="sb3-memo compare")
    compare.add_arguments(parser)
    with pytest.raises(SystemExit) as exit_:
        parser.parse_args(["--env", "CartPoleNoVel-v1", "--params", "n_epochs:10", pair])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "Traceback" not in err
    assert f"--params {pair!r}" in err
    key, colon, value = pair.partition(":")
    assert (f"{key}:\"'{value}'\"" in err) if colon else ("expected key:value" in err)


def test_params_take_what_rl_zoo3_hyperparams_take():
    import argparse

    from rl_zoo3.utils import StoreDict

    pairs = ["learning_rate:'lin_2.5e-4'", "n_epochs:10", "policy_kwargs:dict(activation_fn=nn.ReLU, net_arch=[8])"]
    ours, zoos = argparse.ArgumentParser(), argparse.ArgumentParser()
    compare.add_arguments(ours)
    zoos.add_argument("--params", nargs="+", action=StoreDict)
    expected = zoos.parse_args(["--params", *pairs]).params
    assert ours.parse_args(["--env", "CartPoleNoVel-v1", "--params", *pairs]).params == expected
    assert expected["learning_rate"] == "lin_2.5e-4" and expected["n_epochs"] == 10


def test_missing_entry_of_an_algo_without_a_default_pair_names_its_file(capsys):
    assert run_compare("--env", "sb3_memo/TMaze-v0", "--algos", "memo_ppo", "dqn") == 2
    err = capsys.readouterr().err
    assert "dqn.yml has no entry 'sb3_memo/TMaze-v0'" in err and "the matched default pair covers memo_ppo" in err


def test_resume_keeps_finished_runs_and_runs_the_rest(conf_dir, tmp_path):
    out = tmp_path / "out"
    common = ("--env", "sb3_memo/TMaze50-v0", "--algos", "memo_ppo", "--timesteps", "128", "--n-evals", "1")
    common += ("--eval-episodes", "2", "--conf-dir", str(conf_dir), "--out", str(out))
    assert run_compare(*common, "--seeds", "1") == 0
    first_results = json.loads((out / "results.json").read_text())
    first = first_results["runs"][0]
    assert run_compare(*common, "--seeds", "2", "--resume") == 0
    resumed = json.loads((out / "results.json").read_text())
    runs = resumed["runs"]
    assert resumed["duration_s"] > first_results["duration_s"]  # both invocations' time, not the last one's
    assert [(r["algo"], r["seed"], r["status"]) for r in runs] == [("memo_ppo", 0, "done"), ("memo_ppo", 1, "done")]
    assert runs[0] == first  # kept as it was, not run again
    # Another budget is another comparison: nothing is kept.
    assert compare.finished_runs(out, {**json.loads((out / "results.json").read_text()), "timesteps": 256}) == []


def test_resume_runs_again_an_algo_whose_config_entry_changed(tmp_path):
    entries = {"memo_ppo": {"n_epochs": 4, "policy_kwargs": "dict(net_arch=(16,))"}, "ppo_lstm": {"n_epochs": 4}}
    meta = {key: None for key in compare.RESUME_KEYS} | {"algos": ["memo_ppo", "ppo_lstm"], "seeds": 2}
    runs = [record(algo, seed, [0.5]) for algo in meta["algos"] for seed in range(2)]
    (tmp_path / "results.json").write_text(json.dumps({**meta, "entries": entries, "runs": runs, "duration_s": 9.0}))

    def kept(memo_entry: dict) -> list[tuple[str, int]]:
        now = {**meta, "entries": {**entries, "memo_ppo": memo_entry}}
        return [(r["algo"], r["seed"]) for r in compare.finished_runs(tmp_path, now)]

    assert kept(dict(entries["memo_ppo"])) == [("memo_ppo", 0), ("memo_ppo", 1), ("ppo_lstm", 0), ("ppo_lstm", 1)]
    assert kept({**entries["memo_ppo"], "n_epochs": 10}) == [("ppo_lstm", 0), ("ppo_lstm", 1)]
    # Nothing kept: none of the earlier time counts either.
    changed = {**meta, "entries": {"memo_ppo": {}, "ppo_lstm": {}}}
    assert compare.finished_runs(tmp_path, changed) == [] and compare.earlier_duration(tmp_path, changed) == 0.0
    assert compare.earlier_duration(tmp_path, {**meta, "entries": entries}) == 9.0


def test_smoke_is_a_few_thousand_steps(conf_dir, tmp_path):
    import argparse

    parser = argparse.ArgumentParser()
    compare.add_arguments(parser)
    args = parser.parse_args(["--env", "sb3_memo/TMaze50-v0", "--algos", "memo_ppo", "--smoke", "--conf-dir", str(conf_dir)])
    args.n_evals, args.out = 2, str(tmp_path)
    assert {spec.timesteps for spec in compare.plan_runs(args)} == {compare.SMOKE_STEPS}


def test_first_seed_shifts_the_seeds_and_resume_keeps_them(conf_dir, tmp_path):
    import argparse

    parser = argparse.ArgumentParser()
    compare.add_arguments(parser)
    common = ["--env", "sb3_memo/TMaze50-v0", "--algos", "memo_ppo", "ppo_lstm", "--conf-dir", str(conf_dir)]
    args = parser.parse_args([*common, "--seeds", "2", "--first-seed", "3"])
    args.n_evals, args.out = 2, str(tmp_path)
    specs = compare.plan_runs(args)
    assert [(s.algo, s.seed) for s in specs] == [("memo_ppo", 3), ("ppo_lstm", 3), ("memo_ppo", 4), ("ppo_lstm", 4)]
    meta = {key: None for key in compare.RESUME_KEYS} | {"algos": ["memo_ppo"], "seeds": 2, "first_seed": 3, "entries": {}}
    runs = [record("memo_ppo", seed, [0.5]) for seed in (0, 3, 4)]
    (tmp_path / "results.json").write_text(json.dumps({**meta, "runs": runs}))
    assert [r["seed"] for r in compare.finished_runs(tmp_path, meta)] == [3, 4]  # seed 0 is not this comparison's


def test_resume_needs_out(capsys):
    assert run_compare("--env", "sb3_memo/TMaze50-v0", "--resume") == 2
    assert "--resume needs --out" in capsys.readouterr().err


# ------------------------------------------------------------------ resuming from a checkpoint
NORMALIZED = TINY_CONFIGS["memo_ppo"].replace(
    "    policy: MlpPolicy\n", "    policy: MlpPolicy\n    normalize: \"{'norm_obs': True, 'norm_reward': False}\"\n", 1
)


def test_resume_continues_an_unfinished_run_from_its_checkpoint(tmp_path, monkeypatch):
    conf = tmp_path / "configs"
    conf.mkdir()
    (conf / "memo_ppo.yml").write_text(NORMALIZED)
    out = tmp_path / "out"
    common = ("--env", "sb3_memo/TMaze50-v0", "--algos", "memo_ppo", "--seeds", "1", "--timesteps", "256")
    common += ("--n-evals", "4", "--eval-episodes", "2", "--conf-dir", str(conf), "--out", str(out))
    run_dir = out / "zoo" / "seed0" / "memo_ppo" / "sb3_memo-TMaze50-v0_1"

    # The run's process dies right after the checkpoint of its 2nd evaluation (at 128 of 256 env-steps).
    monkeypatch.setenv(compare.KILL_AFTER_EVALS_ENV, "2")
    assert run_compare(*common) == 1
    killed = json.loads((out / "results.json").read_text())["runs"][0]
    assert killed["status"] == "failed" and "exited with code -9" in killed["error"]
    state = compare.read_checkpoint(run_dir / "checkpoint")
    assert state["env_steps"] == 128 and [e["env_steps"] for e in state["evaluations"]] == [64, 128]
    before = dict(np.load(run_dir / "evaluations.npz"))

    monkeypatch.delenv(compare.KILL_AFTER_EVALS_ENV)
    assert run_compare(*common, "--resume") == 0
    run = json.loads((out / "results.json").read_text())["runs"][0]
    assert run["status"] == "done" and run["resumed_from"] == [128] and run["env_steps"] == 256
    assert [e["env_steps"] for e in run["evaluations"]] == [64, 128, 192, 256]
    assert run["evaluations"][:2] == state["evaluations"]  # kept, not re-run
    assert run["train_s"] > state["train_s"] and run["wall_s"] > state["wall_s"]  # both segments counted
    after = np.load(run_dir / "evaluations.npz")
    assert list(after["timesteps"]) == [64, 128, 192, 256]
    np.testing.assert_array_equal(after["results"][:2], before["results"])
    # The step counter and the logger went on from 128: the update at 64, then those at 192 and 256.
    with open(run_dir / "progress.csv") as f:
        assert [int(row["time/total_timesteps"]) for row in csv.DictReader(f)] == [64, 192, 256]
    # VecNormalize went on from the checkpoint's statistics: they count every training step of both segments.
    with open(run_dir / "sb3_memo-TMaze50-v0" / "vecnormalize.pkl", "rb") as f:
        assert pickle.load(f).obs_rms.count >= 256
    for monitor in run_dir.glob("*.monitor.csv"):
        assert monitor.read_text().count('"t_start"') == 1  # appended to, not started again
    assert [p.name for p in run_dir.parent.iterdir()] == [run_dir.name]  # the same run folder, no new one
    assert not (run_dir / "checkpoint").exists()  # spent once the run is done
    assert f"resuming from {run_dir / 'checkpoint'} at 128 env-steps" in Path(run["log"]).read_text()


def fake_checkpoint(folder: Path, spec: compare.RunSpec, model: bool = True) -> Path:
    folder.mkdir(parents=True)
    (folder / "state.json").write_text(json.dumps({"fingerprint": compare.run_fingerprint(spec), "env_steps": 64}))
    if model:
        (folder / "model.zip").write_bytes(b"")
    return folder


def test_a_checkpoint_is_continued_only_with_the_settings_it_was_saved_with(tmp_path):
    spec = compare.RunSpec(
        algo="memo_ppo",
        env_id="sb3_memo/TMaze50-v0",
        seed=0,
        config="memo_ppo.yml",
        timesteps=256,
        n_evals=4,
        eval_episodes=2,
        n_eval_envs=2,
        eval_trial_steps=None,
        stream_windows=[],
        hyperparams={},
        out_dir=str(tmp_path),
        threads=1,
        entry={"n_envs": 2, "n_steps": 32},
    )
    runs = tmp_path / "zoo" / "seed0" / "memo_ppo"
    assert compare.find_checkpoint(spec) is None
    fake_checkpoint(runs / "sb3_memo-TMaze50-v0_1" / "checkpoint", spec, model=False)  # incomplete: no model
    assert compare.find_checkpoint(spec) is None
    older = fake_checkpoint(runs / "sb3_memo-TMaze50-v0_2" / "checkpoint.old", spec)  # a save died between renames
    assert compare.find_checkpoint(spec) == older
    newest = fake_checkpoint(runs / "sb3_memo-TMaze50-v0_10" / "checkpoint", spec)
    assert compare.find_checkpoint(spec) == newest
    for other in ({"timesteps": 512}, {"eval_episodes": 4}, {"hyperparams": {"n_epochs": 2}}, {"entry": {"n_envs": 4}}):
        assert compare.find_checkpoint(compare.RunSpec(**{**spec.__dict__, **other})) is None


# ------------------------------------------------------------------ the matched default pair, and rl-zoo3's plots
@pytest.fixture(scope="module")
def no_entry_compare(tmp_path_factory) -> tuple[Path, int, str]:
    """A comparison on an env without bundled entries (sb3_memo/TMaze-v0), 2 seeds, one update per run."""
    out = tmp_path_factory.mktemp("no_entry") / "out"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        status = run_compare(
            *("--env", "sb3_memo/TMaze-v0", "--algos", "memo_ppo", "ppo_lstm", "--seeds", "2", "--timesteps", "1024"),
            *("--n-evals", "2", "--eval-episodes", "2", "--params", "n_epochs:1", "--out", str(out)),
        )
    return out, status, printed.getvalue()


def test_an_env_without_entries_gets_the_matched_default_pair(no_entry_compare):
    out, status, printed = no_entry_compare
    assert status == 0
    assert "no entry for sb3_memo/TMaze-v0 in memo_ppo.yml: using the matched default pair" in printed
    assert "no entry for sb3_memo/TMaze-v0 in ppo_lstm.yml: using the matched default pair" in printed
    results = json.loads((out / "results.json").read_text())
    assert results["matched_default"] == ["memo_ppo", "ppo_lstm"] and results["timesteps"] == 1024
    assert results["entries"]["memo_ppo"] == {**compare.MATCHED_DEFAULT, "policy": "MlpPolicy"}
    assert results["entries"]["ppo_lstm"] == {**compare.MATCHED_DEFAULT, "policy": "MlpLstmPolicy"}
    assert all(run["status"] == "done" for run in results["runs"]) and len(results["runs"]) == 4
    # What rl-zoo3 trained with, per run: the same PPO settings (with --params on top), each algo's own network.
    used = {}
    for run in results["runs"]:
        # rl-zoo3 saves the hyperparameters as an OrderedDict with yaml.dump, hence the loader for Python tags.
        config = (Path(run["run_dir"]) / "sb3_memo-TMaze-v0" / "config.yml").read_text()
        used[(run["algo"], run["seed"])] = dict(yaml.load(config, Loader=yaml.UnsafeLoader))
    policies = {key: config.pop("policy") for key, config in used.items()}
    assert policies == {(a, s): p for a, p in (("memo_ppo", "MlpPolicy"), ("ppo_lstm", "MlpLstmPolicy")) for s in (0, 1)}
    memo = used[("memo_ppo", 0)]
    assert all(config == memo for config in used.values())
    assert memo["n_epochs"] == 1 and memo["n_envs"] == 8 and "policy_kwargs" not in memo


def test_variants_and_observation_spaces_pick_the_default_pair_policy():
    from gymnasium import spaces

    box, image = spaces.Box(-1, 1, (3,)), spaces.Box(0, 255, (3, 32, 32), dtype=np.uint8)
    assert compare.matched_default_entry("memo_fct", box)["policy_kwargs"] == "dict(memory_kwargs=dict(variant='fct'))"
    assert compare.matched_default_entry("memo_rmt", box)["policy_kwargs"] == "dict(memory_kwargs=dict(variant='rmt'))"
    assert compare.matched_default_entry("ppo_lstm", image)["policy"] == "CnnLstmPolicy"
    assert compare.matched_default_entry("memo_ppo", spaces.Dict({"x": box}))["policy"] == "MultiInputPolicy"


def rl_zoo_plot(script: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    command = [sys.executable, "-m", f"rl_zoo3.plots.{script}", *args]
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def test_rl_zoo_plot_scripts_read_the_evaluations_folder(no_entry_compare, tmp_path):
    pytest.importorskip("seaborn", reason="rl-zoo3's plots need its 'plots' extra")
    pytest.importorskip("scipy", reason="rl-zoo3's plots need its 'plots' extra")
    out, status, _ = no_entry_compare
    assert status == 0
    assert sorted(str(p.relative_to(out)) for p in (out / "evaluations").rglob("*.npz")) == [
        f"evaluations/{algo}/sb3_memo-TMaze-v0_{seed}/evaluations.npz" for algo in ("memo_ppo", "ppo_lstm") for seed in (0, 1)
    ]
    gathered = rl_zoo_plot(
        "all_plots",
        *("-a", "memo_ppo", "ppo_lstm", "-e", "sb3_memo-TMaze-v0", "-f", str(out / "evaluations"), "-l", "compare"),
        *("-o", "gathered", "--no-display"),
        cwd=tmp_path,
    )
    assert gathered.returncode == 0, gathered.stderr
    with open(tmp_path / "gathered.pkl", "rb") as f:
        curves = pickle.load(f)["sb3_memo-TMaze-v0"]
    assert set(curves) == {"MEMO_PPO-compare", "PPO_LSTM-compare"}
    for curve in curves.values():
        assert list(curve["timesteps"]) == [512, 1024] and len(curve["last_evals"]) == 2  # both seeds, both evaluations

    rliable = ["--rliable", "--versus", "--iqm"] if importlib.util.find_spec("rliable") else []
    final = rl_zoo_plot(
        "plot_from_file", *("-i", "gathered.pkl", "-o", "final.png", "--format", "png", "--boxplot"), *rliable, cwd=tmp_path
    )
    assert final.returncode == 0, final.stderr
    assert is_png(tmp_path / "final.png")
    if rliable:
        assert "Computing bootstrap CI" in final.stdout


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (Linux's /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, ValueError, IndexError):
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.is_file() and stat.read_text().rsplit(")", 1)[1].split()[0] == "Z")


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads the process table from /proc")
def test_sigterm_stops_the_runs_and_records_them_as_interrupted(conf_dir, tmp_path):
    """A scheduler's SIGTERM reaches only compare's own process: its workers must not train on as orphans."""
    import time

    out = tmp_path / "out"
    args = ["--env", "sb3_memo/TMaze50-v0", "--algos", "memo_ppo", "--seeds", "2", "--jobs", "2", "--threads", "1"]
    args += ["--timesteps", "1000000", "--conf-dir", str(conf_dir), "--out", str(out)]
    parent = subprocess.Popen([sys.executable, "-m", "sb3_memo.cli", "compare", *args], stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while len(list((out / "zoo").glob("seed*/memo_ppo/*"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.5)  # both workers are training once rl-zoo3 made their log folders
        workers = _children(parent.pid)
        assert len(workers) >= 2
        parent.send_signal(subprocess.signal.SIGTERM)
        assert parent.wait(timeout=60) == 130
    finally:
        parent.kill()
    time.sleep(1)
    assert not [pid for pid in workers if _alive(pid)]
    runs = json.loads((out / "results.json").read_text())["runs"]
    assert [r["status"] for r in runs] == ["interrupted", "interrupted"]


def test_icl_curves_keep_the_episode_indices_most_trials_reached():
    """Episode 11 reached by 1 trial of 20 is noise, not an in-context gain: the plotted curve stops before it."""
    from sb3_memo.compare import common_episodes

    curve = {"n_trials": [20, 20, 12, 10, 9, 1], "return": [0.4, 0.5, 0.6, 0.7, 0.9, 2.0], "success": [0, 0, 0, 0, 0, 1]}
    cut = common_episodes(curve)
    assert cut["n_trials"] == [20, 20, 12, 10] and cut["return"] == [0.4, 0.5, 0.6, 0.7] and len(cut["success"]) == 4
    assert common_episodes({"return": [1.0]}) == {"return": [1.0]}


def test_in_context_gain_is_the_later_episodes_against_the_first():
    from sb3_memo.compare import in_context_gain

    # Episodes 2-3 (finished by every one of the 20 trials) against episode 1; indices 4-6 (fewer trials) are left out.
    curve = {
        "n_trials": [20, 20, 20, 12, 10, 1],
        "return": [0.4, 0.5, 0.7, 0.6, 1.0, 2.0],
        "success": [0.2, 0.2, 0.2, 0.2, 0.2, 1.0],
    }
    assert in_context_gain(curve) == pytest.approx(0.6 - 0.4)
    assert in_context_gain(curve, "success") == pytest.approx(0.0)
    assert in_context_gain({"n_trials": [20, 20], "return": [0.9, 0.3]}) == pytest.approx(-0.6)  # a loss is kept
    assert in_context_gain(curve, "spl") is None  # not reported
    assert in_context_gain({"n_trials": [20, 19], "return": [0.4, 1.0]}) is None  # one common episode: no gain
    assert in_context_gain(None) is None


def test_in_context_gain_of_a_memoryless_policy_is_zero_where_episodes_end_early_on_success():
    """Later indices are finished only by trials whose episodes succeeded early: the gain must not read that as learning."""
    from sb3_memo.compare import icl_curve, in_context_gain

    rng = np.random.default_rng(0)
    trials = []
    for _ in range(20_000):  # success: 1 step, failure: 4 steps, whatever came before; trials of 10 steps
        episodes, t = [], 0
        while True:
            success = bool(rng.random() < 0.3)
            t += 1 if success else 4
            if t > 10:
                break
            episodes.append({"return": float(success)})
        trials.append(episodes)
    curve = icl_curve(trials, ("return",))
    assert curve["return"][3] > 0.45  # the fourth episode's mean is the selected trials' (true rate 0.3)
    assert in_context_gain(curve) == pytest.approx(0.0, abs=0.015)  # 3 standard errors


def test_summary_reports_the_final_models_in_context_gain_per_seed():
    """Trial envs: the summary holds each seed's gain of its final evaluation, and the table shows it."""
    from rich.console import Console

    runs = [record("memo_ppo", seed, [0.5, 0.7]) for seed in (0, 1, 2)]
    for run, first, later in zip(runs, (0.2, 0.3, 0.4), (0.8, 0.3, 0.1), strict=True):
        run["evaluations"][-1]["icl"] = {"n_trials": [10, 10, 10], "return": [first, later, later]}
    runs[0]["evaluations"][0]["icl"] = {"n_trials": [10, 10], "return": [0.0, 5.0]}  # not the final: not counted
    summary = compare.summarize(runs, ["memo_ppo"], timesteps=200, threshold=None)
    gain = summary["memo_ppo"]["icl_gain"]
    assert gain["return"]["values"] == pytest.approx([0.6, 0.0, -0.3]) and gain["success"] is None
    console = Console(width=400, record=True)
    console.print(compare.summary_table(summary, "sb3_memo/TMaze50Trial-v0", 3, 200))
    text = console.export_text()
    assert "in-context gain per seed" in text and "0.60, 0.00, -0.30" in text
    plain = compare.summarize([record("memo_ppo", 0, [0.5, 0.7])], ["memo_ppo"], timesteps=200, threshold=None)
    console = Console(width=400, record=True)
    console.print(compare.summary_table(plain, "sb3_memo/TMaze50-v0", 1, 200))
    assert "in-context gain" not in console.export_text()  # not a trial env


def test_run_all_works_off_the_main_thread():
    """Python sets signal handlers only in the main thread: compare called from a thread must not fail on that."""
    import threading

    from rich.console import Console

    errors = []

    def call() -> None:
        try:
            compare.run_all([], 1, lambda records: None, Console(quiet=True))
        except Exception as error:  # reported below, so the test shows it
            errors.append(repr(error))

    thread = threading.Thread(target=call)
    thread.start()
    thread.join()
    assert errors == []


# ------------------------------------------------------------------ --env-kwargs
def test_env_kwargs_reach_the_training_and_eval_envs_and_the_record(conf_dir, tmp_path):
    out = tmp_path / "out"
    common = ("--env", "sb3_memo/TMaze50-v0", "--algos", "memo_ppo", "--seeds", "1", "--timesteps", "128")
    common += ("--n-evals", "1", "--eval-episodes", "2", "--conf-dir", str(conf_dir), "--out", str(out))
    assert run_compare(*common, "--env-kwargs", "corridor_length:6") == 0
    results = json.loads((out / "results.json").read_text())
    assert results["env_kwargs"] == {"corridor_length": "6"}
    (run,) = results["runs"]
    # Every training episode is the short corridor's (a corridor of 50 takes at least 51 steps).
    rows = []
    for monitor in Path(run["run_dir"]).glob("*.monitor.csv"):
        rows += list(csv.DictReader(monitor.read_text().splitlines()[1:]))
    assert rows and all(int(row["l"]) <= 7 for row in rows)
    args = yaml.load((Path(run["run_dir"]) / "sb3_memo-TMaze50-v0" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert dict(dict(args)["env_kwargs"]) == {"corridor_length": 6}  # what rl_zoo3.enjoy makes the env with
    # The eval envs are the short corridor's too: an evaluation trial is one episode of at most 7 steps.
    assert all(length <= 7 for length in np.load(Path(run["run_dir"]) / "evaluations.npz")["ep_lengths"].ravel())
    # Other keywords, or none, are another comparison: --resume keeps nothing.
    assert compare.finished_runs(out, {**results, "env_kwargs": {}}) == []
    assert compare.finished_runs(out, {**results, "env_kwargs": {"corridor_length": "8"}}) == []
    assert len(compare.finished_runs(out, results)) == 1


def test_an_older_record_without_env_kwargs_is_resumed_as_none_given(tmp_path):
    meta = {key: None for key in compare.RESUME_KEYS} | {"algos": ["memo_ppo"], "seeds": 1, "entries": {}}
    del meta["env_kwargs"]
    (tmp_path / "results.json").write_text(json.dumps({**meta, "runs": [record("memo_ppo", 0, [0.5])]}))
    assert len(compare.finished_runs(tmp_path, {**meta, "env_kwargs": {}})) == 1
    assert compare.finished_runs(tmp_path, {**meta, "env_kwargs": {"corridor_length": "6"}}) == []


def test_bad_env_kwargs_are_named_at_planning(conf_dir, tmp_path, capsys):
    status = run_compare(
        *("--env", "sb3_memo/TMaze50-v0", "--algos", "memo_ppo", "--timesteps", "128", "--conf-dir", str(conf_dir)),
        *("--env-kwargs", "no_such_keyword:1", "--out", str(tmp_path / "out")),
    )
    assert status == 2
    err = capsys.readouterr().err
    assert "with --env-kwargs {'no_such_keyword': 1}" in err and "no_such_keyword" in err

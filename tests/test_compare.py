"""``sb3-memo compare``: outputs of tiny comparisons, summaries, and one-line errors for bad input."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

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


def test_missing_bundled_entry_names_the_bundled_file(capsys):
    assert run_compare("--env", "CartPole-v1", "--algos", "memo_ppo") == 2
    err = capsys.readouterr().err
    assert f"{compare.CONFIG_DIR / 'memo_ppo.yml'} has no entry 'CartPole-v1'" in err


def test_resume_keeps_finished_runs_and_runs_the_rest(conf_dir, tmp_path):
    out = tmp_path / "out"
    common = ("--env", "sb3_memo/TMaze50-v0", "--algos", "memo_ppo", "--timesteps", "128", "--n-evals", "1")
    common += ("--eval-episodes", "2", "--conf-dir", str(conf_dir), "--out", str(out))
    assert run_compare(*common, "--seeds", "1") == 0
    first = json.loads((out / "results.json").read_text())["runs"][0]
    assert run_compare(*common, "--seeds", "2", "--resume") == 0
    runs = json.loads((out / "results.json").read_text())["runs"]
    assert [(r["algo"], r["seed"], r["status"]) for r in runs] == [("memo_ppo", 0, "done"), ("memo_ppo", 1, "done")]
    assert runs[0] == first  # kept as it was, not run again
    # Another budget is another comparison: nothing is kept.
    assert compare.finished_runs(out, {**json.loads((out / "results.json").read_text()), "timesteps": 256}) == []


def test_smoke_is_a_few_thousand_steps(conf_dir, tmp_path):
    import argparse

    parser = argparse.ArgumentParser()
    compare.add_arguments(parser)
    args = parser.parse_args(["--env", "sb3_memo/TMaze50-v0", "--algos", "memo_ppo", "--smoke", "--conf-dir", str(conf_dir)])
    args.n_evals, args.out = 2, str(tmp_path)
    assert {spec.timesteps for spec in compare.plan_runs(args)} == {compare.SMOKE_STEPS}


def test_resume_needs_out(capsys):
    assert run_compare("--env", "sb3_memo/TMaze50-v0", "--resume") == 2
    assert "--resume needs --out" in capsys.readouterr().err

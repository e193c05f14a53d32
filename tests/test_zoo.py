"""The rl-zoo3 bridge (``python -m sb3_memo.zoo``) and the bundled zoo_configs/."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest
import yaml

import sb3_memo
from sb3_memo import zoo
from sb3_memo.memory import MemoConfig

TMAZE = "sb3_memo/TMaze50-v0"
RUN_DIR = "sb3_memo-TMaze50-v0_1"  # the zoo replaces "/" in env ids by "-"
TINY = [
    "n_envs:2",
    "n_steps:32",
    "batch_size:32",
    "n_epochs:1",
    "policy_kwargs:dict(net_arch=[16],memory_kwargs=dict(d_model=16,n_layers=1,n_heads=2,d_ff=32,l_seg=8,l_sum=2))",
]
# Budgets are matched; tuned settings (the learning rate, reward normalisation) are each algorithm's own.
MATCHED_KEYS = ("n_timesteps", "n_envs", "n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda")
MATCHED_KEYS += ("clip_range", "ent_coef", "use_sde", "sde_sample_freq")


def load(algo: str) -> dict:
    return yaml.safe_load((zoo.CONFIG_DIR / f"{algo}.yml").read_text())


def normalizes_observations(entry: dict) -> bool:
    """What the zoo does with an entry's ``normalize``: ``True``, or a string of VecNormalize kwargs."""
    normalize = entry.get("normalize", False)
    return eval(normalize).get("norm_obs", True) if isinstance(normalize, str) else bool(normalize)


def memory_kwargs(entry: dict) -> dict:
    from torch import nn  # noqa: F401  (the zoo evaluates policy_kwargs with nn in scope)

    return eval(entry["policy_kwargs"])["memory_kwargs"]


def test_register_zoo_fills_the_zoo_registries_in_place():
    from rl_zoo3 import ALGOS
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    zoo.register_zoo()
    zoo.register_zoo()  # idempotent
    for algo in ("memo_ppo", "memo_fct", "memo_rmt"):
        assert ALGOS[algo] is sb3_memo.MemoPPO
        assert algo in HYPERPARAMS_SAMPLER and algo in HYPERPARAMS_CONVERTER


def test_bundled_config_is_added_only_when_no_config_is_given():
    added = zoo._with_default_config(["--algo", "memo_ppo", "--env", TMAZE])
    assert added[-2:] == ["--conf-file", str(zoo.CONFIG_DIR / "memo_ppo.yml")]
    assert zoo._with_default_config(["--algo=ppo_lstm"])[-1].endswith("zoo_configs/ppo_lstm.yml")
    assert zoo._with_default_config(["--algo", "memo_ppo", "-conf", "mine.yml"]) == ["--algo", "memo_ppo", "-conf", "mine.yml"]
    assert zoo._with_default_config(["--algo", "ppo"]) == ["--algo", "ppo"]  # no bundled file: the zoo's own


def test_config_variants_differ_from_memo_ppo_only_in_the_variant():
    memo = load("memo_ppo")
    for algo, variant in (("memo_fct", "fct"), ("memo_rmt", "rmt")):
        other = load(algo)
        assert other.keys() == memo.keys(), algo
        for env_id, entry in memo.items():
            expected = {**entry}
            if "policy_kwargs" in entry:
                expected["policy_kwargs"] = entry["policy_kwargs"].replace("variant='memo'", f"variant='{variant}'")
            assert other[env_id] == expected, (algo, env_id)


@pytest.mark.parametrize("algo", ["memo_ppo", "memo_fct", "memo_rmt"])
def test_memo_configs_are_valid_and_matched_to_ppo_lstm(algo):
    lstm, memo = load("ppo_lstm"), load(algo)
    assert lstm.keys() == memo.keys()
    for env_id, entry in memo.items():
        if env_id == "default":
            continue
        assert env_id in gym.envs.registry or env_id.endswith("NoVel-v1"), env_id
        for key in MATCHED_KEYS:
            assert entry.get(key) == lstm[env_id].get(key), (env_id, key)
        assert normalizes_observations(entry) == normalizes_observations(lstm[env_id]), env_id
        MemoConfig(**memory_kwargs(entry))  # validates sizes, l_seg / l_sum, variant options


@pytest.mark.parametrize("length", [50, 200, 1000])
def test_tmaze_rollouts_and_minibatches_span_two_episodes(length):
    # RecurrentPPO back-propagates inside a rollout and a minibatch only: give it whole episodes.
    env_id = f"sb3_memo/TMaze{length}-v0"
    assert gym.make(env_id).unwrapped.corridor_length == length
    for algo in ("ppo_lstm", "memo_ppo"):
        entry = load(algo)[env_id]
        assert entry["n_steps"] >= 2 * (length + 1) and entry["batch_size"] >= 2 * (length + 1)


def run_zoo(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sb3_memo.zoo", *args], cwd=cwd, capture_output=True, text=True, timeout=120, check=False
    )


def test_zoo_train_writes_the_zoo_layout_and_enjoy_loads_it(tmp_path):
    train = run_zoo(
        "train",
        *("--algo", "memo_ppo", "--env", TMAZE, "--gym-packages", "sb3_memo", "-n", "1024", "--seed", "1"),
        *("--eval-freq", "512", "--eval-episodes", "2", "--num-threads", "1", "-params", *TINY),
        cwd=tmp_path,
    )
    assert train.returncode == 0, train.stderr[-2000:]
    run = tmp_path / "logs" / "memo_ppo" / RUN_DIR
    assert (run / "sb3_memo-TMaze50-v0.zip").is_file()
    assert (run / "best_model.zip").is_file() and (run / "evaluations.npz").is_file()
    for name in ("config.yml", "args.yml", "command.txt"):
        assert (run / "sb3_memo-TMaze50-v0" / name).is_file()
    config = (run / "sb3_memo-TMaze50-v0" / "config.yml").read_text()
    assert "train_prefix" in config  # read from zoo_configs/memo_ppo.yml without -conf
    assert str(zoo.CONFIG_DIR / "memo_ppo.yml") in train.stdout

    enjoy = run_zoo("enjoy", *("--algo", "memo_ppo", "--env", TMAZE, "-f", "logs", "-n", "120", "--no-render"), cwd=tmp_path)
    assert enjoy.returncode == 0, enjoy.stderr[-2000:]
    assert f"Loading logs/memo_ppo/{RUN_DIR}/sb3_memo-TMaze50-v0.zip" in enjoy.stdout
    assert "Episode Length 51" in enjoy.stdout


def test_optimize_with_sqlite_storage_completes(tmp_path, monkeypatch):
    import optuna
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["zoo"])
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    zoo.main(
        [
            *("train", "--algo", "memo_ppo", "--env", TMAZE, "-n", "128", "--seed", "0", "--num-threads", "1"),
            *("-optimize", "--n-trials", "2", "--n-startup-trials", "1", "--n-evaluations", "1", "--eval-episodes", "2"),
            *("--storage", storage, "--study-name", "memo", "--sampler", "random", "--pruner", "none", "--no-optim-plots"),
            *("-params", "n_envs:2"),
        ]
    )
    study = optuna.load_study(study_name="memo", storage=storage)
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.COMPLETE] * 2
    assert list((tmp_path / "logs" / "memo_ppo").glob("report_*.csv"))
    for trial in study.trials:  # --trial-id reloads a trial through the converter: a valid MemoPPO config
        hyperparams = HYPERPARAMS_CONVERTER["memo_ppo"](trial.params)
        MemoConfig(**hyperparams["policy_kwargs"]["memory_kwargs"])
        assert 1 <= hyperparams["batch_size"] <= hyperparams["n_steps"]


def test_sampler_fixes_the_variant_of_memo_fct_and_memo_rmt():
    import optuna

    for variants in (("memo", "rmt", "fct"), ("fct",), ("rmt",)):
        sample = zoo.make_memo_sampler(variants)
        study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
        for _ in range(30):
            trial = study.ask()
            config = MemoConfig(**sample(trial, 0, 2, {})["policy_kwargs"]["memory_kwargs"])
            assert config.variant in variants
            study.tell(trial, 0.0)


def test_unknown_subcommand_lists_the_commands(capsys):
    from sb3_memo import zoo

    with pytest.raises(SystemExit) as error:
        zoo.main(["recordvideo", "--algo", "memo_ppo"])
    assert "unknown command 'recordvideo'" in str(error.value)
    for command in ("train", "enjoy", "record_video", "load_from_hub"):
        assert command in str(error.value)
    zoo.main(["--help"])
    assert "record_video" in capsys.readouterr().out


@pytest.mark.parametrize("command", ["record_video", "load_from_hub"])
def test_zoo_scripts_accept_the_memo_algos(command, capsys, monkeypatch):
    from sb3_memo import zoo

    monkeypatch.setattr(sys, "argv", ["zoo"])
    with pytest.raises(SystemExit) as exit_:
        zoo.main([command, "--help"])
    assert exit_.value.code == 0
    assert "memo_ppo" in capsys.readouterr().out  # the --algo choices include our algos

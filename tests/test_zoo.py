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


def zoo_file(algo: str) -> Path:
    import rl_zoo3

    return Path(rl_zoo3.__file__).resolve().parent / "hyperparams" / f"{algo}.yml"


@pytest.mark.parametrize(
    ("algo", "env_id", "expected"),
    [
        ("ppo_lstm", TMAZE, (zoo.CONFIG_DIR / "ppo_lstm.yml", TMAZE)),  # ours has it
        ("ppo_lstm", "CartPoleNoVel-v1", (zoo.CONFIG_DIR / "ppo_lstm.yml", "CartPoleNoVel-v1")),  # both: ours first
        ("ppo_lstm", "MountainCarContinuousNoVel-v0", (zoo_file("ppo_lstm"), "MountainCarContinuousNoVel-v0")),
        ("ppo_lstm", "Foo-v0", (zoo.CONFIG_DIR / "ppo_lstm.yml", "default")),  # neither: our fixed default
        ("memo_ppo", "CartPole-v1", (zoo.CONFIG_DIR / "memo_ppo.yml", "default")),
        ("memo_rmt", TMAZE, (zoo.CONFIG_DIR / "memo_rmt.yml", TMAZE)),
        ("ppo", "CartPole-v1", (zoo_file("ppo"), "CartPole-v1")),
        ("no_such_algo", "CartPole-v1", (None, None)),
    ],
)
def test_resolve_config_prefers_an_entry_for_the_env_over_a_default(algo, env_id, expected):
    assert zoo.resolve_config(algo, env_id) == expected


def test_train_gets_the_bundled_file_only_when_its_entry_is_used(capsys):
    added = zoo._with_default_config(["--algo", "memo_ppo", "--env", TMAZE])
    assert added[-2:] == ["--conf-file", str(zoo.CONFIG_DIR / "memo_ppo.yml")]
    out = capsys.readouterr().out
    assert f"hyperparameters for memo_ppo on {TMAZE} from {zoo.CONFIG_DIR / 'memo_ppo.yml'} (entry '{TMAZE}')" in out

    # rl-zoo3's tuned entry (16 envs, normalisation), not our default: the zoo reads its own file
    argv = ["--algo", "ppo_lstm", "--env", "MountainCarNoVel-v0"]
    assert zoo._with_default_config(argv) == argv
    assert f"from {zoo_file('ppo_lstm')} (entry 'MountainCarNoVel-v0')" in capsys.readouterr().out
    assert yaml.safe_load(zoo_file("ppo_lstm").read_text())["MountainCarNoVel-v0"]["n_envs"] == 16

    assert zoo._with_default_config(["--algo=memo_ppo", "--env=Foo-v0"])[-1].endswith("zoo_configs/memo_ppo.yml")
    assert "(entry 'default', no entry for Foo-v0)" in capsys.readouterr().out
    given = ["--algo", "memo_ppo", "-conf", "mine.yml"]
    assert zoo._with_default_config(given) == given
    assert capsys.readouterr().out == ""  # the zoo says which file it reads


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
        assert 2 <= hyperparams["batch_size"] <= 2 * hyperparams["n_steps"]  # n_envs:2
        assert hyperparams["batch_size"] == trial.user_attrs["batch_size"]
        # main() told the sampler the episode length (51 steps): every l_seg it offers is shorter
        assert trial.distributions["l_seg"].choices == (16, 32)


def test_tuning_reads_the_episode_length_of_the_env():
    import rl_zoo3.import_envs  # noqa: F401  (registers CartPoleNoVel-v1)

    assert zoo._tuning_episode_steps(["--algo", "memo_ppo", "--env", TMAZE, "-optimize"]) == 51
    assert zoo._tuning_episode_steps(["--env", TMAZE, "-optimize", "--env-kwargs", "max_episode_steps:20"]) == 20
    assert zoo._tuning_episode_steps(["--algo", "memo_ppo", "--env", TMAZE]) is None  # no tuning: no env made
    assert zoo.episode_length("CartPoleNoVel-v1") == 500  # the zoo's TimeLimit, inside its velocity mask
    assert zoo.episode_length("sb3_memo/DarkKeyToDoorTrial-v0") == 500  # the trial, not the inner episode (50)
    assert zoo.episode_length("sb3_memo/DarkKeyToDoorTrial-v0", {"trial_episodes": 3}) is None


def sample_many(sampler, n_envs: int, n: int = 200, seed: int = 0) -> list[dict]:
    import optuna

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=seed))
    drawn = []
    for _ in range(n):
        trial = study.ask()
        drawn.append(sampler(trial, 0, n_envs, {}))
        study.tell(trial, 0.0)
    return drawn


def test_sampler_fits_short_episodes_and_the_rollout():
    # Without the episode length, 51-step T-Maze episodes got l_seg=128 (no summary ever written) and,
    # with 8 envs, minibatches of 4 transitions.
    for hyperparams in sample_many(zoo.make_memo_sampler(("memo", "rmt", "fct"), episode_steps=51), n_envs=8):
        memory = MemoConfig(**hyperparams["policy_kwargs"]["memory_kwargs"])
        n_steps, batch_size = hyperparams["n_steps"], hyperparams["batch_size"]
        assert memory.l_seg < 51
        assert n_steps >= 2 * memory.l_seg and batch_size >= 2 * memory.l_seg  # a row writes and reads a summary
        assert (n_steps * 8) % batch_size == 0 and batch_size <= min(n_steps * 8, 4096)
        assert memory.variant == "fct" or 1 <= memory.l_sum <= memory.l_seg // 4
    for n_envs in (1, 3, 6):  # minibatches still divide the rollout when n_envs is not a power of 2
        for hyperparams in sample_many(zoo.make_memo_sampler(("memo",), episode_steps=51), n_envs=n_envs, n=50):
            assert (hyperparams["n_steps"] * n_envs) % hyperparams["batch_size"] == 0


def test_sampler_reaches_the_full_range_on_long_episodes():
    for episode_steps in (None, 2000):
        drawn = sample_many(zoo.make_memo_sampler(("memo",), episode_steps=episode_steps), n_envs=8, n=300)
        l_segs = {h["policy_kwargs"]["memory_kwargs"]["l_seg"] for h in drawn}
        assert l_segs == {16, 32, 64, 128}
        assert {h["n_steps"] for h in drawn} == {2**k for k in range(5, 12)}
        assert min(h["batch_size"] for h in drawn) == 32 and max(h["batch_size"] for h in drawn) == 4096
    very_short = sample_many(zoo.make_memo_sampler(("memo",), episode_steps=10), n_envs=1, n=20)
    assert {h["policy_kwargs"]["memory_kwargs"]["l_seg"] for h in very_short} == {8}


def test_converter_is_a_function_of_the_stored_params():
    sample = zoo.make_memo_sampler(("memo", "rmt", "fct"), episode_steps=51)
    import optuna

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=1))
    for _ in range(20):
        trial = study.ask()
        hyperparams = sample(trial, 0, 8, {})
        study.tell(trial, 0.0)
        assert zoo.convert_memo_params(study.trials[-1].params) == hyperparams
    # Studies from before batch_size_pow stored batch_split_pow: batch_size = n_steps / 2**k
    legacy = {**study.trials[-1].params, "n_steps_pow": 7, "batch_split_pow": 2}
    del legacy["batch_size_pow"]
    assert zoo.convert_memo_params(legacy)["batch_size"] == 32


def test_sampler_fixes_the_variant_of_memo_fct_and_memo_rmt():
    for variants in (("memo", "rmt", "fct"), ("fct",), ("rmt",)):
        drawn = sample_many(zoo.make_memo_sampler(variants), n_envs=2, n=30)
        assert {MemoConfig(**h["policy_kwargs"]["memory_kwargs"]).variant for h in drawn} == set(variants)


def test_unknown_subcommand_lists_the_commands(capsys):
    from sb3_memo import zoo

    with pytest.raises(SystemExit) as error:
        zoo.main(["recordvideo", "--algo", "memo_ppo"])
    assert "unknown command 'recordvideo'" in str(error.value)
    for command in ("train", "enjoy", "record_video", "record_training", "push_to_hub", "load_from_hub"):
        assert command in str(error.value)
    zoo.main(["--help"])
    out = capsys.readouterr().out
    for command in zoo.COMMANDS:
        assert f"  {command} " in out


@pytest.mark.parametrize("command", ["record_video", "record_training", "push_to_hub", "load_from_hub"])
def test_zoo_scripts_accept_the_memo_algos(command, capsys, monkeypatch):
    from sb3_memo import zoo

    monkeypatch.setattr(sys, "argv", ["zoo"])
    with pytest.raises(SystemExit) as exit_:
        zoo.main([command, "--help"])
    assert exit_.value.code == 0
    assert "memo_ppo" in capsys.readouterr().out  # the --algo choices include our algos

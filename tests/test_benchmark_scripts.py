"""The benchmark scripts' own logic: diagnostics by phase, and schedules that follow a budget across short runs."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from sb3_memo.memo_ppo import MemoPPO

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_ppo_diagnostics_average_each_phase_of_the_budget(tmp_path):
    diagnostics = load_script("ppo_diagnostics")
    progress = tmp_path / "progress.csv"
    with progress.open("w", newline="") as f:
        writer = csv.DictWriter(f, ["time/total_timesteps", "train/approx_kl", "rollout/ep_rew_mean"])
        writer.writeheader()
        for step, kl in [(100, 0.1), (200, 0.3), (300, 0.01), (400, 0.03)]:
            # The first row of SB3's logger has no train/ values yet: an empty cell is not a 0.
            writer.writerow({"time/total_timesteps": step, "train/approx_kl": "" if step == 100 else kl})
    first, second = diagnostics.phase_means(progress, [0.0, 0.5, 1.0])
    assert first["approx_kl"] == pytest.approx(0.3) and second["approx_kl"] == pytest.approx(0.02)
    assert math.isnan(first["ep_return"]) and math.isnan(second["clip_frac"])  # empty, and not logged at all


def test_ppo_diagnostics_count_the_outlier_updates(tmp_path):
    diagnostics = load_script("ppo_diagnostics")
    progress = tmp_path / "progress.csv"
    keys = ["time/total_timesteps", "train/approx_kl", "train/entropy_loss", "train/policy_gradient_loss"]
    with progress.open("w", newline="") as f:
        writer = csv.DictWriter(f, keys)
        writer.writeheader()
        writer.writerow({"time/total_timesteps": 100})  # before the first update: not an update
        for step, kl, entropy_loss, pg in [(200, 0.3, -0.05, 0.1), (300, 0.01, -0.6, -0.01), (400, 0.12, -0.09, 0.0)]:
            writer.writerow(dict(zip(keys, [step, kl, entropy_loss, pg], strict=True)))
    assert diagnostics.outlier_updates(progress) == dict(updates=3, kl=2, entropy=2, pg_loss=1)
    assert diagnostics.outlier_updates(progress, kl=0.2, entropy=0.01, pg_loss=-0.05) == dict(
        updates=3, kl=1, entropy=0, pg_loss=3
    )


def test_ppo_diagnostics_read_each_seeds_newest_rerun(tmp_path):
    diagnostics = load_script("ppo_diagnostics")
    seed0 = tmp_path / "zoo" / "seed0" / "memo_ppo"
    runs = [seed0 / "CartPole-v1_1", seed0 / "CartPole-v1_2", tmp_path / "zoo" / "seed1" / "memo_ppo" / "CartPole-v1_1"]
    for run in runs:
        run.mkdir(parents=True)
        _write_monitor(run / "0.monitor.csv", [(1.0, 10)])
        (run / "progress.csv").write_text("time/total_timesteps\n100\n")
    assert diagnostics.progress_files(tmp_path) == [runs[1] / "progress.csv", runs[2] / "progress.csv"]


def test_ppo_diagnostics_split_the_clipped_gradient_between_actor_and_critic(tmp_path):
    diagnostics = load_script("ppo_diagnostics")
    progress = tmp_path / "progress.csv"
    modules = ["memory", "action_net", "critic_memory", "value_net", "mlp_extractor"]
    with progress.open("w", newline="") as f:
        writer = csv.DictWriter(f, ["time/total_timesteps", *(f"train/grad_norm/{m}" for m in modules)])
        writer.writeheader()
        # Actor 0.3, then 0.4 (0.24 and 0.32 summed as squares); critic 0.4, then 0.3: both totals 0.5, at the
        # clip. Then an update far below it, where mlp_extractor counts in the total only.
        for step, norms in [
            (100, [0.3, 0.0, 0.4, 0.0, 0.0]),
            (200, [0.24, 0.32, 0.3, 0.0, 0.0]),
            (300, [0.0, 0.1, 0.0, 0.1, 0.1]),
        ]:
            writer.writerow(
                {"time/total_timesteps": step, **{f"train/grad_norm/{m}": n for m, n in zip(modules, norms, strict=True)}}
            )
    first, second = diagnostics.phase_means(progress, [0.0, 0.7, 1.0])
    assert first["actor_grad"] == pytest.approx((0.3 + 0.4) / 2) and first["critic_grad"] == pytest.approx((0.4 + 0.3) / 2)
    assert first["clip_active"] == 1.0 and second["clip_active"] == 0.0
    assert diagnostics.phase_means(progress, [0.0, 1.0], max_grad_norm=5.0)[0]["clip_active"] == 0.0
    assert math.isnan(second["value_loss"])  # not logged


def test_entry_wall_time_schedules_follow_the_whole_budget():
    wall_time = load_script("entry_wall_time")
    model = MemoPPO(
        "MlpPolicy",
        "CartPole-v1",
        n_steps=16,
        batch_size=16,
        n_epochs=1,
        learning_rate=lambda progress: 1e-3 * progress,
        policy_kwargs=dict(memory_kwargs=dict(d_model=16, n_layers=1, n_heads=2, d_ff=32, l_seg=8, l_sum=2)),
    )
    wall_time.fixed_budget_progress(model, budget=64)
    for rollout in range(1, 5):
        model.learn(16, reset_num_timesteps=rollout == 1)
        # learn(16) alone would update every call at progress 0; the budget's schedule goes down by a quarter a call.
        assert model._current_progress_remaining == pytest.approx(1 - rollout / 4)
        assert model.logger.name_to_value["train/learning_rate"] == pytest.approx(1e-3 * (1 - rollout / 4))


@pytest.mark.parametrize("algo", ["memo", "lstm"])
def test_ratio_by_position_records_every_loss_sample_of_every_epoch(algo):
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.env_util import make_vec_env

    ratios = load_script("ratio_by_position")
    # One minibatch per epoch: the first epoch's ratio is 1 wherever the update's policy is the acting one.
    settings = dict(n_steps=32, batch_size=64, n_epochs=3, seed=0)
    if algo == "memo":
        memory = dict(d_model=16, n_layers=1, n_heads=2, d_ff=32, l_seg=8, l_sum=2)
        env = make_vec_env("CartPole-v1", n_envs=2, seed=0)
        model = MemoPPO("MlpPolicy", env, policy_kwargs=dict(memory_kwargs=memory), **settings)
    else:
        model = RecurrentPPO("MlpLstmPolicy", make_vec_env("CartPole-v1", n_envs=2, seed=0), **settings)
    record = ratios.record_ratios(model)
    model.learn(128)
    fields = {key: np.concatenate(value) for key, value in record.items()}
    assert len(fields["log_ratio"]) == 2 * 3 * 32 * 2  # rollouts x epochs x n_steps x n_envs
    assert sorted(set(fields["update"].tolist())) == [0, 1] and sorted(set(fields["epoch"].tolist())) == [0, 1, 2]
    first = fields["epoch"] == 0
    assert np.abs(fields["log_ratio"][first]).max() < 1e-4
    assert np.abs(fields["log_ratio"][~first]).max() > 1e-4  # the later epochs follow the updated weights
    for update in (0, 1):  # as the loss sees them: normalised over the minibatch
        advantage = fields["advantage"][first & (fields["update"] == update)]
        assert abs(advantage.mean()) < 1e-4 and abs(advantage.std(ddof=1) - 1) < 1e-3
    steps = fields["trial_step"]
    if algo == "memo":
        assert steps.min() == 0 and (steps < 500).all()
        # Each rollout's samples of one env come in time order: a trial step is the last one plus 1, or a new trial.
        rows = steps[first].reshape(2, 2, 32)  # update, env, step (one minibatch holds both envs' rows)
        gaps = np.diff(rows, axis=-1)
        assert np.all((gaps == 1) | (rows[..., 1:] == 0))
        # A trial carried into the next rollout goes on counting from the history.
        assert np.all((rows[1, :, 0] == rows[0, :, -1] + 1) | (rows[1, :, 0] == 0))
        assert (rows[1, :, 0] > 0).any()
    else:
        assert (steps == -1).all()


def test_ratio_by_position_place_bins_cover_the_segment():
    ratios = load_script("ratio_by_position")
    for l_seg in (3, 16, 64, 100):
        bins = ratios.place_bins(l_seg)
        assert bins[0] == (0, 1) and bins[-1][1] == l_seg
        assert all(a < b and b == c for (a, b), (c, _) in zip(bins, [*bins[1:], (bins[-1][1], None)], strict=True))
    assert ratios.approx_kl(np.zeros(3)).tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("arm", ["none", "norm_off", "mlp_critic", "mlp_both"])
def test_patched_arm_patches_acting_and_training_alike(arm):
    import torch as th
    from stable_baselines3.common.env_util import make_vec_env

    patched, ratios = load_script("patched_arm"), load_script("ratio_by_position")
    memory = dict(d_model=16, n_layers=1, n_heads=2, d_ff=32, l_seg=8, l_sum=2)
    env = make_vec_env("CartPole-v1", n_envs=2, seed=0)
    kwargs = dict(shared_memory=False, memory_kwargs=memory)
    model = MemoPPO("MlpPolicy", env, policy_kwargs=kwargs, n_steps=32, batch_size=64, n_epochs=2, seed=0)
    patched.patch_policy(model.policy, arm)
    record = ratios.record_ratios(model)
    model.learn(128)
    fields = {key: np.concatenate(value) for key, value in record.items()}
    # The first epoch re-runs the acting policy: a patch that missed one path would move its ratio off 1.
    assert np.abs(fields["log_ratio"][fields["epoch"] == 0]).max() < 1e-4
    x, lengths = th.randn(2, 5, 16), th.tensor([5, 3])
    for name, core in (("actor", model.policy.memory), ("critic", model.policy.critic_memory)):
        with th.no_grad():
            y = core.forward_trials(x, lengths)[0]
        assert th.allclose(y[0], th.tanh(x[0])) == (arm in ("mlp_both", f"mlp_{name}"))
        assert (y[1, 3:] == 0).all()
    if arm == "norm_off":
        assert th.allclose(model.policy.memory.norm(x), x)
    shared = MemoPPO("MlpPolicy", env, policy_kwargs=dict(memory_kwargs=memory), n_steps=32, batch_size=64)
    with pytest.raises(ValueError, match="shared_memory=False"):
        patched.patch_policy(shared.policy, "mlp_critic")
    with pytest.raises(ValueError, match="Unknown arm"):
        patched.patch_policy(shared.policy, "mlp_head")


def test_build_runs_builds_each_algo_of_one_seed_as_compare_does(tmp_path):
    from sb3_contrib import RecurrentPPO

    from sb3_memo import compare

    argv = ["--env", "CartPoleNoVel-v1", "--algos", "memo_ppo", "ppo_lstm", "--timesteps", "2048"]
    runs = compare.build_runs([*argv, "--params", "n_epochs:3"], 2, tmp_path)
    assert [(spec.algo, spec.seed, spec.timesteps) for spec, _, _ in runs] == [("memo_ppo", 2, 2048), ("ppo_lstm", 2, 2048)]
    (_, _, memo), (_, _, lstm) = runs
    assert isinstance(memo, MemoPPO) and isinstance(lstm, RecurrentPPO)
    assert memo.n_epochs == lstm.n_epochs == 3  # --params applied to every entry
    assert memo.n_steps == lstm.n_steps == 32 and memo.seed == lstm.seed == 2  # the bundled entries, the seed


def test_eval_modes_reads_the_last_training_episodes_and_the_runs_normalisation(tmp_path):
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    eval_modes = load_script("eval_modes")
    run_dir = tmp_path / "CartPole-v1_1"
    env = VecNormalize(make_vec_env("CartPole-v1", n_envs=2, seed=0, monitor_dir=str(run_dir)), norm_reward=False)
    env.reset()
    done_returns, totals, rng = [], np.zeros(2), np.random.default_rng(0)
    while len(done_returns) < 7:
        dones = env.step(rng.integers(0, 2, size=2))[2]
        totals += env.get_original_reward()
        done_returns += totals[dones].tolist()  # env 0 before env 1 where both end on one step
        totals[dones] = 0.0
    # The last episodes by end time, over both envs' monitor files; nothing without monitor files.
    last = eval_modes.last_monitor_returns(run_dir, 4)
    assert sorted(last.tolist()) == sorted(done_returns[-4:]) and len(last) == 4
    assert len(eval_modes.last_monitor_returns(tmp_path, 4)) == 0

    # The run's VecNormalize statistics, frozen and without reward scaling; a plain env without them.
    model_path = run_dir / "CartPole-v1.zip"
    (run_dir / "CartPole-v1").mkdir()
    env.save(str(run_dir / "CartPole-v1" / "vecnormalize.pkl"))
    loaded = eval_modes.make_eval_env("CartPole-v1", model_path, seed=1)
    assert isinstance(loaded, VecNormalize) and not loaded.training and not loaded.norm_reward
    np.testing.assert_allclose(loaded.obs_rms.mean, env.obs_rms.mean)
    assert not isinstance(eval_modes.make_eval_env("CartPole-v1", tmp_path / "other.zip", seed=1), VecNormalize)


def test_eval_env_is_made_with_the_runs_env_kwargs(tmp_path):
    from collections import OrderedDict

    import yaml

    eval_modes = load_script("eval_modes")

    def corridor(model_path: Path) -> int:
        return eval_modes.make_eval_env("sb3_memo/TMaze-v0", model_path, seed=0).envs[0].unwrapped.corridor_length

    # As rl-zoo3 saves them: --env-kwargs in args.yml, an entry's env_kwargs key in config.yml.
    for name, kwargs, expected in (("args.yml", {"corridor_length": 7}, 7), ("config.yml", "dict(corridor_length=9)", 9)):
        run = tmp_path / name / "sb3_memo-TMaze-v0"
        run.mkdir(parents=True)
        (run / name).write_text(yaml.dump(OrderedDict([("env_kwargs", kwargs), ("seed", 0)])))
        assert eval_modes.run_env_kwargs(run.with_suffix(".zip")) == {"corridor_length": expected}
        assert corridor(run.with_suffix(".zip")) == expected
    # args.yml's None (no --env-kwargs) falls through to config.yml, and a run with neither gets the defaults.
    run = tmp_path / "both" / "sb3_memo-TMaze-v0"
    run.mkdir(parents=True)
    (run / "args.yml").write_text(yaml.dump(OrderedDict([("env_kwargs", None)])))
    (run / "config.yml").write_text(yaml.dump(OrderedDict([("env_kwargs", {"corridor_length": 4})])))
    assert corridor(run.with_suffix(".zip")) == 4
    assert eval_modes.run_env_kwargs(tmp_path / "none" / "x.zip") == {}


def _write_monitor(path: Path, episodes: list[tuple[float, int]]) -> None:
    with path.open("w") as f:
        f.write('#{"t_start": 0.0, "env_id": "CartPole-v1"}\nr,l,t\n')
        f.writelines(f"{r},{length},{i}.0\n" for i, (r, length) in enumerate(episodes))


def test_training_curves_place_each_episode_at_the_runs_env_steps(tmp_path):
    curves = load_script("training_curves")
    algo_dir = tmp_path / "compare" / "zoo" / "seed0" / "memo_ppo"
    old, run = algo_dir / "CartPole-v1_1", algo_dir / "CartPole-v1_2"
    for folder in (old, run):
        folder.mkdir(parents=True)
    _write_monitor(old / "0.monitor.csv", [(1.0, 10)])  # an earlier run of the seed: left out
    # Two envs stepping together: env 0's episodes end at its steps 10, 30, 40, env 1's at 25 and 45.
    _write_monitor(run / "0.monitor.csv", [(10.0, 10), (20.0, 20), (500.0, 10)])
    _write_monitor(run / "1.monitor.csv", [(25.0, 25), (500.0, 20)])
    assert curves.run_dirs(tmp_path / "compare") == [run]
    assert curves.group_of(tmp_path / "compare", run) == "compare/memo_ppo"
    steps, returns = curves.monitor_episodes(run)
    np.testing.assert_array_equal(steps, [20, 50, 60, 80, 90])
    np.testing.assert_array_equal(returns, [10, 25, 20, 500, 500])
    assert curves.window_means(steps, returns, np.array([0, 50, 100])) == [17.5, 340.0]
    assert math.isnan(curves.window_means(steps, returns, np.array([0, 10, 100]))[0])
    assert curves.first_reach(steps, returns, 340.0, 3) == 90  # mean of 20, 500, 500
    assert curves.first_reach(steps, returns, 600.0, 3) is None and curves.first_reach(steps, returns, 0.0, 6) is None
    # patched_arm.py folders: one run folder per arm and seed, grouped by arm.
    arm_run = tmp_path / "arms" / "run-none-s3" / "zoo" / "seed3" / "memo_ppo" / "CartPole-v1_1"
    arm_run.mkdir(parents=True)
    _write_monitor(arm_run / "0.monitor.csv", [(1.0, 5)])
    assert curves.group_of(tmp_path / "arms", curves.run_dirs(tmp_path / "arms")[0]) == "run-none/memo_ppo"


def test_icl_gain_per_trial_and_by_episode():
    icl = load_script("icl_gain")
    trials = [[0.0, 1.0, 1.0], [1.0], [2.0, 0.0, 0.0, 5.0]]
    # Episodes 2..3 count: the single-episode trial has no gain, the fourth episode is past the cut.
    np.testing.assert_allclose(icl.trial_gains(trials, episodes=3), [1.0, -2.0])
    np.testing.assert_allclose(icl.trial_gains(trials, episodes=4), [1.0, 5.0 / 3 - 2.0])
    assert icl.by_episode(trials, episodes=5) == [1.0, 0.5, 0.5, 5.0]
    assert icl.reached(trials, episodes=5) == [3, 2, 2, 1]


def test_icl_gain_balanced_counts_the_same_episodes_of_every_trial():
    icl = load_script("icl_gain")
    trials = [[0.0, 1.0, 1.0], [1.0, 0.0], [2.0, 0.0, 0.0, 5.0]]
    # N = 2, the fewest any trial finished: every trial counts episodes 1-2 only.
    gains, n, left_out = icl.balanced_gains(trials)
    assert (n, left_out) == (2, 0)
    np.testing.assert_allclose(gains, [1.0, -1.0, -2.0])
    # N = 3: the two-episode trial is left out, the fourth episode of the last one is not counted.
    gains, n, left_out = icl.balanced_gains(trials, episodes=3)
    assert (n, left_out) == (3, 1)
    np.testing.assert_allclose(gains, [1.0, -2.0])
    # A trial of one episode has no balanced gain unless N leaves it out; the error names the fix.
    with pytest.raises(ValueError, match="--balanced N"):
        icl.balanced_gains([[1.0], [0.0, 1.0]])
    np.testing.assert_allclose(icl.balanced_gains([[1.0], [0.0, 1.0]], episodes=2)[0], [1.0])
    with pytest.raises(ValueError, match="--balanced N"):
        icl.balanced_gains(trials, episodes=1)


def test_icl_gain_balanced_removes_the_selection_of_a_memoryless_policy():
    icl = load_script("icl_gain")
    rng = np.random.default_rng(0)
    # A memoryless policy in a trial of 6 steps: each episode succeeds (return 1, 1 step) or fails (return 0, 3
    # steps) with the same chance, whatever came before. Trials whose episodes succeed finish more episodes.
    trials = []
    for _ in range(4000):
        returns, t = [], 0
        while True:
            success = rng.random() < 0.5
            t += 1 if success else 3
            if t > 6:
                break
            returns.append(float(success))
        trials.append(returns)
    # By episode index the selection shows (the true rate is 0.5 at every index); the balanced gain, over the 2
    # episodes every trial finished, does not read it as a gain.
    assert icl.by_episode(trials)[3] > 0.7
    gains, n, left_out = icl.balanced_gains(trials)
    assert (n, left_out) == (2, 0)
    assert abs(gains.mean()) < 3 * gains.std() / np.sqrt(len(gains))


def test_icl_gain_after_a_first_success_compares_later_successes_with_the_first():
    icl = load_script("icl_gain")
    successes = [[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0], [1.0, 1.0]]
    spls = [[0.5, 0.0, 0.9], [0.0, 0.7, 0.8], [0.4, 0.0, 0.0], [0.6, 0.8, 1.0, 0.2], [0.3, 0.9]]
    # N = 3: a failed first episode, no later success, or fewer than 3 episodes leave a trial out; the fourth
    # episode is past N.
    np.testing.assert_allclose(icl.gains_after_success(successes, spls, 3), [0.4, 0.3])
    np.testing.assert_allclose(icl.gains_after_success(successes, spls, 2), [0.2, 0.6])
    # Its curve: the trials kept at N = 3 are the first, third and fourth; per index, their successes' mean SPL.
    np.testing.assert_allclose(icl.curve_after_success(successes, spls, 3), [0.5, 0.8, 0.95])
    assert np.isnan(icl.curve_after_success([[1.0, 0.0]], [[0.5, 0.0]], 2)[1])


def test_icl_gain_after_a_first_success_is_zero_without_memory_and_positive_with_it():
    icl = load_script("icl_gain")
    rng = np.random.default_rng(0)

    def trials(memory: bool, n: int = 4000) -> tuple[list[list[float]], list[list[float]]]:
        # Each task has its own chance of success; a success's SPL is drawn per episode, and an agent with memory
        # adds 0.2 to it once it has found the target in the trial.
        successes, spls = [], []
        for _ in range(n):
            p, found, s_trial, spl_trial = rng.random(), False, [], []
            for _ in range(4):
                success = rng.random() < p
                spl = min(1.0, rng.uniform(0.3, 0.8) + (0.2 if memory and found else 0.0)) if success else 0.0
                found = found or success
                s_trial.append(float(success))
                spl_trial.append(spl)
            successes.append(s_trial)
            spls.append(spl_trial)
        return successes, spls

    memoryless = icl.gains_after_success(*trials(memory=False), 4)
    assert abs(memoryless.mean()) < 3 * memoryless.std() / np.sqrt(len(memoryless))
    with_memory = icl.gains_after_success(*trials(memory=True), 4)
    assert with_memory.mean() > 0.15


def test_icl_gain_reports_saved_evaluations(tmp_path, capsys, monkeypatch):
    icl = load_script("icl_gain")
    record = dict(
        algo="memo_ppo",
        run="seed0",
        episodes={"success": [[1.0, 1.0], [0.0, 1.0]], "spl": [[0.5, 0.9], [0.0, 0.6]]},
        trial_returns=[3.0, 1.0],
    )
    saved = tmp_path / "gains.json"
    saved.write_text(json.dumps(dict(folder="x", trials=2, models=[record])))
    monkeypatch.setattr("sys.argv", ["icl_gain.py", "--from-json", str(saved)])
    icl.main()
    out = capsys.readouterr().out
    # Both metrics from the file; SPL's gain after a first success is the one trial's 0.9 - 0.5.
    assert "memo_ppo seed0: success gains per-trial +0.500" in out
    assert "after a first success +0.400" in out
    figure = tmp_path / "curves.png"
    monkeypatch.setattr("sys.argv", ["icl_gain.py", "--from-json", str(saved), "--plot", str(figure)])
    icl.main()
    assert figure.stat().st_size > 10_000
    monkeypatch.setattr("sys.argv", ["icl_gain.py", "--from-json", str(saved), "--metric", "return"])
    with pytest.raises(SystemExit, match="--metric return"):
        icl.main()


def test_icl_gain_evaluates_each_trials_episodes():
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    icl = load_script("icl_gain")
    make = lambda: gym.make("sb3_memo/DarkKeyToDoorTrial-v0", size=3, horizon=4, trial_steps=12)  # noqa: E731
    env = DummyVecEnv([make])
    env.seed(0)
    model = PPO("MlpPolicy", env, n_steps=16, batch_size=16, seed=0)
    episodes, totals = icl.evaluate_trials(model, env, 3)
    assert list(episodes) == ["return"] and len(episodes["return"]) == len(totals) == 3
    for returns, total in zip(episodes["return"], totals, strict=True):
        # Episodes of at most 4 steps in a 12-step trial: at least 3 finish, and their returns are in the total.
        assert len(returns) >= 3 and all(0.0 <= r <= 2.0 for r in returns)
        assert sum(returns) <= total <= sum(returns) + 2.0
    # Several per-episode values from one evaluation: success is 1.0 exactly where the episode earned the key's and
    # the door's 1, and the returns are those of a run of the return alone.
    env.seed(0)
    both, _ = icl.evaluate_trials(model, env, 3, metrics=("return", "success"))
    env.seed(0)
    again, _ = icl.evaluate_trials(model, env, 3)
    assert both["return"] == again["return"]
    assert [len(t) for t in both["success"]] == [len(t) for t in again["return"]]
    for trial_successes, trial_returns in zip(both["success"], both["return"], strict=True):
        assert set(trial_successes) <= {0.0, 1.0}
        assert trial_successes == [float(r == 2.0) for r in trial_returns]


def test_maze_paths_records_each_trials_cell_paths_and_successes():
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    paths = load_script("maze_paths")
    env = VecNormalize(
        DummyVecEnv(
            [lambda: gym.make("sb3_memo/MultiGoalPointMazeTrial-v0", maze_map="open", n_objects=1, horizon=15, trial_steps=40)]
        )
    )
    env.seed(0)
    maze = env.unwrapped.envs[0].unwrapped
    model = PPO("MlpPolicy", env, n_steps=16, batch_size=16, seed=0)
    trials = [paths.run_trial(model, env, maze) for _ in range(3)]
    for cell, positions, successes in trials:
        assert maze.free[cell]
        # 40 steps: the start, then one row per step, and a NaN row after each of the finished episodes.
        assert len(positions) == 1 + 39 + len(successes)
        assert np.isnan(positions[:, 0]).sum() == len(successes) >= 2
        assert set(successes) <= {0.0, 1.0}
    grid = paths.success_by_cell(trials, maze.free.shape)
    assert np.isnan(grid[~maze.free]).all()
    for cell, _, _ in trials:
        assert 0.0 <= grid[cell] <= 1.0
    assert paths.success_by_cell([((1, 1), np.zeros((1, 2)), [1.0, 0.0, 1.0, 1.0, 0.0])], (3, 3))[1, 1] == 0.75


def _results(folder: Path, runs: list[tuple[str, int]]) -> Path:
    folder.mkdir()
    evaluations = [{"env_steps": s, "return_mean": float(s), "success": s / 100} for s in (10, 20)]
    records = [{"algo": algo, "seed": seed, "evaluations": evaluations} for algo, seed in runs]
    (folder / "results.json").write_text(json.dumps({"runs": records}))
    return folder


def test_plot_compare_arms_names_each_panels_runs_when_they_differ(tmp_path):
    plot_arms = load_script("plot_compare_arms").plot_arms
    memo = _results(tmp_path / "memo", [("memo_ppo", 0), ("memo_ppo", 1)])
    both = _results(tmp_path / "both", [("memo_ppo", 0), ("ppo_lstm", 0)])
    again = _results(tmp_path / "again", [("memo_ppo", 0), ("memo_ppo", 1)])
    legends = [ax.get_legend() for ax in plot_arms([("a", memo), ("b", both), ("c", again)], columns=2).axes[:3]]
    assert all(legend is not None for legend in legends)
    assert [t.get_text() for t in legends[1].get_texts()] == ["memo_ppo seed 0", "ppo_lstm seed 0"]
    same = plot_arms([("a", memo), ("c", again)]).axes
    assert same[0].get_legend() is None and same[1].get_legend() is not None
    assert list(same[0].get_lines()[0].get_ydata()) == [10.0, 20.0]
    assert list(plot_arms([("a", memo)], metric="success").axes[0].get_lines()[0].get_ydata()) == [0.1, 0.2]


def test_scripted_maze_policies_greedy_keeps_a_direction_only_while_it_pays():
    script = load_script("scripted_maze_policies")
    rng = np.random.default_rng(0)
    policy = script.make_policy("greedy:2")
    state = {"a": 1, "t": 0, "sum": 0.0}
    # Two steps of progress: the direction is kept at the decision.
    assert [policy(state, r, rng) for r in (0.0, 0.1)] == [1, 1]
    assert [policy(state, r, rng) for r in (0.1, 0.1)] == [1, 1]
    # Two steps summing to no progress: it turns, to another direction than the one that did not pay.
    policy(state, -0.05, rng)
    assert policy(state, 0.0, rng) != 1
    with pytest.raises(Exception, match="greedy:K"):
        script.make_policy("greedy:0")
    with pytest.raises(Exception, match="persistent:K"):
        script.make_policy("sideways")


def test_scripted_maze_policies_run_whole_episodes():
    script = load_script("scripted_maze_policies")
    success, spl = script.run_policy(script.make_policy("persistent:5"), 3, 0, maze_map="open", horizon=20)
    assert 0.0 <= spl <= success <= 1.0

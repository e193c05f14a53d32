"""TrialWrapper (resets, features, trial ends, episode info), make_trial_vec_env and the in-context metrics."""

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.logger import KVWriter, Logger

import sb3_memo  # noqa: F401  (registers the ids)
from sb3_memo.common.callbacks import InContextCallback, evaluate_in_context
from sb3_memo.common.wrappers import ActionEncoder, TrialWrapper, make_trial_vec_env
from sb3_memo.envs.tmaze import TMaze


class ScriptedEnv(gym.Env):
    """Episodes of ``length`` steps; reward = action; obs = [step in episode, task id]; logs every reset's options."""

    def __init__(self, length: int = 3, action_space: spaces.Space | None = None, report_success: bool = True):
        self.length = length
        self.report_success = report_success
        self.action_space = action_space or spaces.Discrete(3)
        self.observation_space = spaces.Box(0.0, 100.0, shape=(2,), dtype=np.float32)
        self.reset_options: list[Any] = []
        self.task = 0
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.reset_options.append(options)
        if options is None or options.get("new_task", True):
            self.task += 1
        self.t = 0
        return np.array([0.0, self.task], dtype=np.float32), {"reset": True}

    def step(self, action):
        self.t += 1
        reward = float(np.sum(action))
        done = self.t >= self.length
        info = {"success": reward > 1.5, "extra": 1} if done and self.report_success else {}
        return np.array([self.t, self.task], dtype=np.float32), reward, done, False, info


def run_trial(env: TrialWrapper, actions) -> list[tuple]:
    """Step through ``actions`` (or until the trial ends); returns (obs, reward, terminated, truncated, info) per step."""
    out = []
    for action in actions:
        out.append(env.step(action))
        if out[-1][2] or out[-1][3]:
            break
    return out


def test_resets_new_task_at_trial_start_and_soft_between_episodes():
    inner = ScriptedEnv(length=2)
    env = TrialWrapper(inner, trial_steps=5)
    env.reset(seed=0)
    steps = run_trial(env, [0] * 5)
    # Trial start, then after the episodes ending at steps 2 and 4.
    assert inner.reset_options == [{"new_task": True}, {"new_task": False}, {"new_task": False}]
    assert {obs["obs"][1] for obs, *_ in steps} == {1.0}  # one task throughout
    env.reset(options={"spawn": 3})
    assert inner.reset_options[-1] == {"new_task": True, "spawn": 3}  # user options are merged in
    assert env.step(0)[0]["obs"][1] == 2.0  # a new trial, a new task


def test_features_dict_layout_and_values():
    env = TrialWrapper(ScriptedEnv(length=2), trial_steps=6, time_feature=True)
    assert set(env.observation_space.spaces) == {"obs", "prev_action", "prev_reward", "episode_start", "time"}
    obs, _ = env.reset(seed=0)
    assert obs["prev_action"].tolist() == [0, 0, 0] and obs["prev_reward"][0] == 0.0
    assert obs["episode_start"][0] == 1.0 and obs["time"][0] == 0.0
    actions = [2, 1, 0, 2]
    for t, (obs, reward, terminated, truncated, _) in enumerate(run_trial(env, actions), start=1):
        assert obs["prev_action"].tolist() == np.eye(3)[actions[t - 1]].tolist()
        assert obs["prev_reward"][0] == reward == actions[t - 1]
        # The action and reward that ended episode 1 are shown on episode 2's first observation.
        assert obs["episode_start"][0] == float(t % 2 == 0)
        assert obs["time"][0] == pytest.approx(t / 6)
        assert obs["obs"][0] == (0.0 if t % 2 == 0 else 1.0)  # inner terminal observations are never shown
        assert not (terminated or truncated)
        assert env.observation_space.contains(obs)


def test_features_switch_off():
    env = TrialWrapper(ScriptedEnv(), trial_steps=4, prev_action=False, prev_reward=False, episode_start=False)
    assert set(env.observation_space.spaces) == {"obs"}
    flat = TrialWrapper(ScriptedEnv(), trial_steps=4, prev_reward=False, flatten=True)
    assert flat.observation_space.shape == (2 + 3 + 1,)


def test_flat_layout_matches_dict():
    kwargs = {"trial_steps": 7, "time_feature": True}
    as_dict, flat = TrialWrapper(ScriptedEnv(), **kwargs), TrialWrapper(ScriptedEnv(), flatten=True, **kwargs)
    pairs = [(as_dict.reset(seed=1)[0], flat.reset(seed=1)[0])]
    pairs += [(as_dict.step(a)[0], flat.step(a)[0]) for a in [1, 2, 0, 1]]
    for d, f in pairs:
        order = ["obs", "prev_action", "prev_reward", "episode_start", "time"]
        np.testing.assert_array_equal(f, np.concatenate([d[key] for key in order]))
        assert f.dtype == np.float32 and flat.observation_space.contains(f)


@pytest.mark.parametrize("time_feature", [False, True])
def test_trial_steps_end_flags(time_feature):
    env = TrialWrapper(ScriptedEnv(length=3), trial_steps=7, time_feature=time_feature)
    env.reset(seed=0)
    steps = run_trial(env, [1] * 20)
    assert len(steps) == 7
    _, _, terminated, truncated, _ = steps[-1]
    # terminated iff the agent sees the trial clock; truncated (bootstrapped) otherwise.
    assert (terminated, truncated) == (time_feature, not time_feature)
    assert not any(t or tr for _, _, t, tr, _ in steps[:-1])


def test_trial_episodes_end_and_last_observation():
    env = TrialWrapper(ScriptedEnv(length=2), trial_episodes=3, time_feature=True)
    env.reset(seed=0)
    steps = run_trial(env, [0] * 20)
    assert len(steps) == 6
    obs, _, terminated, truncated, info = steps[-1]
    assert terminated and not truncated and info["inner_episode"]["index"] == 2
    # The trial ends on an episode end: the last observation is where the trial would continue from.
    assert obs["episode_start"][0] == 1.0 and obs["obs"][0] == 0.0 and obs["time"][0] == 1.0
    assert [obs["time"][0] for obs, *_ in steps] == pytest.approx([0, 1 / 3, 1 / 3, 2 / 3, 2 / 3, 1])


def test_per_episode_info():
    env = TrialWrapper(ScriptedEnv(length=3), trial_steps=8)
    env.reset(seed=0)
    actions = [2, 2, 2, 0, 1, 0, 2, 2]
    episodes = [info["inner_episode"] for *_, info in run_trial(env, actions) if "inner_episode" in info]
    # Two complete episodes; the third (2 of 3 steps when the trial ends) is not reported.
    assert episodes == [
        {"index": 0, "return": 6.0, "length": 3, "success": True},
        {"index": 1, "return": 1.0, "length": 3, "success": False},
    ]
    silent = TrialWrapper(ScriptedEnv(length=1, report_success=False), trial_steps=2)
    silent.reset(seed=0)
    assert silent.step(1)[4]["inner_episode"] == {"index": 0, "return": 1.0, "length": 1}


def test_action_encodings():
    box = ActionEncoder(spaces.Box(-2.0, 2.0, shape=(2, 2)))
    np.testing.assert_array_equal(box(np.array([[1.5, -2.0], [0.0, 0.25]])), [1.5, -2.0, 0.0, 0.25])
    multi = ActionEncoder(spaces.MultiDiscrete([3, 2], start=[1, 0]))
    np.testing.assert_array_equal(multi(np.array([3, 0])), [0, 0, 1, 1, 0])
    bits = ActionEncoder(spaces.MultiBinary(3))
    np.testing.assert_array_equal(bits(np.array([1, 0, 1])), [1, -1, 1])
    shifted = ActionEncoder(spaces.Discrete(3, start=-1))
    np.testing.assert_array_equal(shifted(-1), [1, 0, 0])
    for encoder in (box, multi, bits, shifted):
        assert encoder.zeros.shape == (encoder.size,) and not encoder.zeros.any()

    env = TrialWrapper(ScriptedEnv(action_space=spaces.Box(-1.0, 1.0, shape=(2,))), trial_steps=3, flatten=True)
    env.reset(seed=0)
    obs = env.step(np.array([0.5, 0.25], dtype=np.float32))[0]
    np.testing.assert_array_equal(obs[2:4], [0.5, 0.25])
    assert obs[4] == 0.75  # reward = sum of the action


def test_inner_dict_observations_are_merged():
    class DictEnv(ScriptedEnv):
        def __init__(self):
            super().__init__()
            self.observation_space = spaces.Dict({"pos": spaces.Box(0.0, 100.0, (2,), np.float32)})

        def reset(self, **kwargs):
            obs, info = super().reset(**kwargs)
            return {"pos": obs}, info

        def step(self, action):
            obs, *rest = super().step(action)
            return {"pos": obs}, *rest

    env = TrialWrapper(DictEnv(), trial_steps=4)
    assert set(env.observation_space.spaces) == {"pos", "prev_action", "prev_reward", "episode_start"}
    assert env.observation_space.contains(env.reset(seed=0)[0])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({}, "exactly one of trial_steps"),
        ({"trial_steps": 10, "trial_episodes": 2}, "exactly one of trial_steps"),
        ({"trial_steps": -5}, "positive"),
        ({"trial_episodes": 0}, "positive"),
        ({"trial_steps": 5, "obs_key": "time", "time_feature": True}, "clash"),
    ],
)
def test_bad_kwargs_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TrialWrapper(ScriptedEnv(), **kwargs)


def test_unsupported_spaces_raise_naming_the_fix():
    with pytest.raises(ValueError, match="prev_action=False"):
        TrialWrapper(ScriptedEnv(action_space=spaces.Tuple([spaces.Discrete(2)])), trial_steps=3)
    TrialWrapper(ScriptedEnv(action_space=spaces.Tuple([spaces.Discrete(2)])), trial_steps=3, prev_action=False)
    env = ScriptedEnv()
    env.observation_space = spaces.Dict({"a": spaces.Box(0.0, 1.0, (1,))})
    with pytest.raises(ValueError, match="flatten=False"):
        TrialWrapper(env, trial_steps=3, flatten=True)


def test_make_trial_vec_env_records_trial_returns():
    vec_env = make_trial_vec_env(
        "sb3_memo/DarkKeyToDoor-v0", n_envs=2, trial_steps=120, seed=0, trial_kwargs={"flatten": True}
    )
    assert vec_env.observation_space.shape == (4 + 5 + 2,)
    vec_env.reset()
    rng = np.random.default_rng(0)
    sums, trials = np.zeros(2), []
    for _ in range(120):
        _, rewards, dones, infos = vec_env.step(rng.integers(5, size=2))
        sums += rewards
        for i in np.flatnonzero(dones):
            trials.append((infos[i]["episode"]["r"], infos[i]["episode"]["l"], sums[i]))
            sums[i] = 0
    # Monitor sits outside the TrialWrapper: its episode is the whole trial.
    assert len(trials) == 2
    for monitor_return, monitor_length, summed in trials:
        assert monitor_length == 120 and monitor_return == pytest.approx(summed)
    # The two envs got different seeds, so different tasks.
    layouts = [(e.unwrapped.start, e.unwrapped.key, e.unwrapped.door) for e in vec_env.envs]
    assert layouts[0] != layouts[1]

    with pytest.raises(ValueError, match="already returns a trial env"):
        make_trial_vec_env("sb3_memo/DarkKeyToDoorTrial-v0", n_envs=1, trial_steps=10)
    with pytest.raises(ValueError, match="exactly one"):
        make_trial_vec_env("sb3_memo/TMaze-v0", n_envs=1)


class CaptureWriter(KVWriter):
    def __init__(self):
        self.records: list[dict[str, Any]] = []

    def write(self, key_values, key_excluded, step=0):
        self.records.append(dict(key_values))


def test_in_context_callback_logs_curve_keys():
    vec_env = make_trial_vec_env(
        TMaze, n_envs=2, trial_episodes=3, seed=0, env_kwargs={"corridor_length": 3}, trial_kwargs={"flatten": True}
    )
    model = PPO("MlpPolicy", vec_env, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    writer = CaptureWriter()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    model.learn(total_timesteps=256, callback=InContextCallback())
    keys = set().union(*writer.records)
    for k in range(3):
        assert {f"icl/return_ep{k}", f"icl/success_ep{k}"} <= keys
    assert not any(key.startswith("icl/spl") or key.endswith("_ep3") for key in keys)
    for record in writer.records:
        for key, value in record.items():
            if key.startswith("icl/"):
                assert 0.0 <= value <= 1.0
    # Trial returns are what Monitor gives SB3: 3 episodes of reward 0 or 1 each.
    assert all(0.0 <= r["rollout/ep_rew_mean"] <= 3.0 for r in writer.records if "rollout/ep_rew_mean" in r)

    capped = InContextCallback(max_episodes=1)
    model.set_logger(Logger(folder=None, output_formats=[writer := CaptureWriter()]))
    model.learn(total_timesteps=128, callback=capped, reset_num_timesteps=False)
    keys = set().union(*writer.records)
    assert "icl/return_ep0" in keys and "icl/return_ep1" not in keys


def test_in_context_callback_warns_without_trials():
    model = PPO("MlpPolicy", "CartPole-v1", n_steps=32, batch_size=32, n_epochs=1, device="cpu")
    model.set_logger(Logger(folder=None, output_formats=[CaptureWriter()]))
    with pytest.warns(UserWarning, match="TrialWrapper"):
        model.learn(total_timesteps=32, callback=InContextCallback())


class GoalReadingModel:
    """A scripted agent for evaluate_policy: peeks at each T-Maze's goal (``always=None``) or always picks one side."""

    def __init__(self, vec_env, always: int | None = None):
        self.vec_env, self.always = vec_env, always

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        goals = [env.unwrapped.goal_y for env in self.vec_env.envs]
        actions = [self.always if self.always is not None else (0 if g > 0 else 1) for g in goals]
        return np.array(actions), state


def test_evaluate_in_context_curve():
    vec_env = make_trial_vec_env(TMaze, n_envs=2, trial_episodes=4, seed=0, env_kwargs={"corridor_length": 2})
    curve = evaluate_in_context(GoalReadingModel(vec_env), vec_env, n_eval_trials=6)
    np.testing.assert_array_equal(curve["n_episodes"], [6, 6, 6, 6])
    np.testing.assert_array_equal(curve["return"], [1.0] * 4)
    np.testing.assert_array_equal(curve["success"], [1.0] * 4)
    assert np.isnan(curve["spl"]).all()  # T-Maze reports no SPL

    vec_env = make_trial_vec_env(TMaze, n_envs=2, trial_episodes=5, seed=1, env_kwargs={"corridor_length": 1})
    curve = evaluate_in_context(GoalReadingModel(vec_env, always=0), vec_env, n_eval_trials=200)
    # A memoryless side choice succeeds half the time at every episode index.
    assert curve["return"].shape == (5,) and np.all(np.abs(curve["return"] - 0.5) < 0.12)
    np.testing.assert_array_equal(curve["return"], curve["success"])


class NoOptionsEnv(ScriptedEnv):
    def reset(self, seed=None):  # an env written before Gymnasium's options argument
        return super().reset(seed=seed)


class OldApiResetEnv(ScriptedEnv):
    def reset(self, *, seed=None, options=None):  # the old Gym API: the observation alone
        return super().reset(seed=seed, options=options)[0]


def test_reset_without_options_names_the_fix():
    env = TrialWrapper(NoOptionsEnv(), trial_episodes=2)
    with pytest.raises(ValueError, match=r"add the two keyword arguments"):
        env.reset()


def test_old_api_reset_is_not_mis_unpacked():
    env = TrialWrapper(OldApiResetEnv(), trial_episodes=2)
    with pytest.raises(ValueError, match="old Gym API"):
        env.reset()

"""The benchmark scripts' own logic: diagnostics by phase, and schedules that follow a budget across short runs."""

from __future__ import annotations

import csv
import importlib.util
import math
from pathlib import Path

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

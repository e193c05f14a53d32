"""``sb3-memo bench throughput``: the models take turns and each gets its own timing."""

from __future__ import annotations

import argparse

import pytest
from sb3_contrib import RecurrentPPO

from sb3_memo.bench import throughput
from sb3_memo.bench.throughput import Workload, bench_workload, time_learn_interleaved
from sb3_memo.memo_ppo import MemoPPO


def test_models_take_turns_and_each_learns_its_budget():
    small = dict(n_steps=16, batch_size=16, n_epochs=1)
    lstm = RecurrentPPO("MlpLstmPolicy", "CartPole-v1", policy_kwargs=dict(lstm_hidden_size=8), **small)
    memo = MemoPPO("MlpPolicy", "CartPole-v1", policy_kwargs=dict(memory_kwargs=dict(d_model=16, l_seg=8, l_sum=2)), **small)
    calls = []
    for model in (lstm, memo):
        learn = model.learn
        model.learn = lambda *a, _m=model, _learn=learn, **k: (calls.append(_m), _learn(*a, **k))[1]
    results = time_learn_interleaved([lstm, memo], 64)
    # 64 steps of 16 per rollout: four rounds, the order reversed every round.
    assert calls == [lstm, memo, memo, lstm, lstm, memo, memo, lstm]
    for model, r in zip((lstm, memo), results, strict=True):
        assert model.num_timesteps == r["timesteps"] == 64
        assert r["wall_s"] > 0 and r["steps_per_s"] == 64 / r["wall_s"]
        assert 0 < r["collect_s"] + r["train_s"] + r["refresh_s"] <= r["wall_s"] * 1.01
    assert results[0]["refresh_s"] == 0 and results[1]["refresh_s"] > 0


def test_bench_workload_rows(capsys):
    from rich.console import Console

    tiny = Workload(
        "tiny",
        "CartPole-v1",
        dict(n_steps=16, batch_size=32, n_epochs=1),
        lstm_kwargs=dict(lstm_hidden_size=8),
        memo_kwargs=dict(memory_kwargs=dict(d_model=16, l_seg=8, l_sum=2)),
        n_envs=2,
    )
    rows = bench_workload(tiny, 64, ["state", "no_grad"], seed=0, console=Console())
    assert [(r["algo"], r["prefix"]) for r in rows] == [("RecurrentPPO", "-"), ("MemoPPO", "state"), ("MemoPPO", "no_grad")]
    assert all(r["timesteps"] == 64 for r in rows)
    assert rows[2]["ratio"] == rows[2]["steps_per_s"] / rows[0]["steps_per_s"]
    assert "steps/s" in capsys.readouterr().out


@pytest.mark.parametrize(
    "spec,recipe",
    [
        ("window", dict(train_prefix="window")),
        ("window:2", dict(train_prefix="window", prefix_grad_segments=2)),
        (
            "state,old_policy=behaviour,seg_jitter=0.2",
            dict(train_prefix="state", old_policy="behaviour", memory=dict(seg_jitter=0.2)),
        ),
        ("window,shared_memory=False", dict(train_prefix="window", shared_memory=False)),
        ("window:0,window_grad=False", dict(train_prefix="window", prefix_grad_segments=0, window_grad=False)),
        ("no_grad,reuse_prefix=True", dict(train_prefix="no_grad", reuse_prefix=True)),
        (
            "no_grad,l_seg=64,l_sum=2,residual=gru",
            dict(train_prefix="no_grad", memory=dict(l_seg=64, l_sum=2, residual="gru")),
        ),
    ],
)
def test_recipes_parse_to_memo_ppo_arguments(spec, recipe):
    assert throughput.parse_recipe(spec) == recipe


@pytest.mark.parametrize(
    "spec",
    [
        "nope",
        "state:2",
        "window:x",
        "window,seg_jitter=a",
        "window,shared_memory=0",
        "window,l_seg=x",
        "window,residual=lstm",
        "grad,window_grad=False",
        "no_grad,reuse_prefix=yes",
    ],
)
def test_bad_recipes_name_the_choices(spec):
    with pytest.raises(argparse.ArgumentTypeError, match="bad recipe"):
        throughput.parse_recipe(spec)

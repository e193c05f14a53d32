"""``sb3-memo ablate``: the plan of variants, a tiny two-claim ablation, resuming, and evaluation-only settings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sb3_memo import ablate, cli

MEMORY = "memory_kwargs=dict(d_model=16, n_layers=2, n_heads=2, d_ff=32, l_seg=8, l_sum=2)"
POLICY = f"dict(net_arch=[16], activation_fn=nn.ReLU, {MEMORY})"
ENTRY = "    policy: MlpPolicy\n    n_envs: 2\n    n_steps: 32\n    batch_size: 32\n    n_epochs: 1\n    n_timesteps: 2560\n"


@pytest.fixture
def conf_dir(tmp_path: Path) -> Path:
    folder = tmp_path / "configs"
    folder.mkdir()
    (folder / "memo_ppo.yml").write_text(f'sb3_memo/TMaze50-v0:\n{ENTRY}    policy_kwargs: "{POLICY}"\n')
    return folder


def parse(*args: str) -> object:
    return cli.build_parser().parse_args(["ablate", *args])


def test_variants_override_memory_kwargs_merge_equal_runs_and_skip_invalid_ones(conf_dir, tmp_path):
    args = parse("--seeds", "2", "--timesteps", "64", "--conf-dir", str(conf_dir), "--out", str(tmp_path / "out"))
    plan = ablate.plan_ablation(args)
    # no_jitter and l_sum2 are the entry itself; l_sum8 >= l_seg 8 is rejected by the memory config.
    assert plan.aliases["no_jitter"] == "memo" and plan.aliases["l_sum2"] == "memo" and plan.aliases["jitter"] == "jitter"
    assert "l_sum8" in plan.skipped and "l_sum8" not in plan.variants
    fct = plan.entries["fct"]["policy_kwargs"]
    assert "variant='fct'" in fct and "activation_fn=nn.ReLU" in fct and "l_seg=8" in fct
    assert ablate.memory_config(plan.entries["direct_kv"]).direct_kv
    # The paper's AC split: an FCT for the first half of the budget, then ac_tbtt from its model for the second.
    first = ablate.run_specs(plan, tmp_path / "out")
    assert "ac_tbtt" not in {s.label for s in first} and {s.seed for s in first} == {0, 1}
    budgets = {s.label: (s.timesteps, s.n_evals) for s in first}
    assert budgets["fct_pretrain"] == (32, 4) and budgets["fct"] == (64, 8)
    assert plan.aliases["fct_pretrain"] == "fct_pretrain"  # not merged with fct: another budget
    second = ablate.run_specs(plan, tmp_path / "out", {("fct_pretrain", 0): "/models/fct0.zip"})
    assert [(s.key, s.algo) for s in second] == [("ac_tbtt/seed0", "memo_ppo"), ("ac_tbtt/seed1", "memo_ppo")]
    assert (second[0].timesteps, second[0].n_evals) == (32, 4)
    assert ablate.memory_config(second[0].entry).tbptt_segments == 2
    if plan.init_from_supported:
        assert second[0].entry["init_from"] == "/models/fct0.zip" and second[1].entry["init_from"] == ""


def test_ac_tbtt_is_reported_on_the_second_half_of_the_budget():
    runs = [
        {"algo": "ac_tbtt", "seed": 0, "status": "done", "evaluations": [{"env_steps": 16, "return_mean": 1.0}]},
        {"algo": "memo", "seed": 0, "status": "done", "evaluations": [{"env_steps": 16, "return_mean": 0.5}]},
    ]
    shifted = ablate.on_budget_axis(runs, 64)
    assert shifted[0]["evaluations"][0]["env_steps"] == 48 and shifted[0]["starts_at_env_steps"] == 32
    assert shifted[1] is runs[1] and runs[0]["evaluations"][0]["env_steps"] == 16  # stored records unchanged
    # With its source run at hand, the shift is the steps that run trained (whole rollouts, past half the budget).
    source = {"algo": "fct_pretrain", "seed": 0, "status": "done", "env_steps": 40, "evaluations": []}
    assert ablate.on_budget_axis([*runs, source], 64)[0]["evaluations"][0]["env_steps"] == 56


def test_a_variant_the_entry_cannot_take_is_skipped_with_the_reason(tmp_path):
    folder = tmp_path / "configs"
    folder.mkdir()
    one_layer = POLICY.replace("n_layers=2", "n_layers=1")
    (folder / "memo_ppo.yml").write_text(f'sb3_memo/TMaze50-v0:\n{ENTRY}    policy_kwargs: "{one_layer}"\n')
    args = parse("--claims", "direct_kv", "--seeds", "1", "--conf-dir", str(folder), "--out", str(tmp_path / "out"))
    plan = ablate.plan_ablation(args)
    assert "direct_kv" not in plan.variants and "n_layers >= 2" in plan.skipped["direct_kv"]


def test_bad_claim_names_the_valid_ones(capsys):
    assert cli.main(["ablate", "--claims", "fct", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown claim(s) 'nope'" in err and all(name in err for name in ablate.CLAIMS)


def test_two_claims_write_results_table_and_figures_and_resume_keeps_them(conf_dir, tmp_path, capsys):
    out = tmp_path / "out"
    common = ["--claims", "fct", "direct_kv", "--seeds", "1", "--timesteps", "64", "--n-evals", "1"]
    common += ["--eval-episodes", "2", "--jobs", "2", "--threads", "1", "--conf-dir", str(conf_dir), "--out", str(out)]
    assert cli.main(["ablate", *common]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["claims"][0]["claim"] == "fct" and results["variants"] == ["memo", "fct", "direct_kv"]
    assert [(r["algo"], r["status"]) for r in results["runs"]] == [("memo", "done"), ("fct", "done"), ("direct_kv", "done")]
    metrics = {(m["claim"], m["variant"], m["metric"]): m for m in results["claims"]}
    tokens = [metrics[("fct", v, "tokens attended / step")]["stat"]["iqm"] for v in ("memo", "fct")]
    assert 0 < tokens[0] < tokens[1]  # memo attends to fewer tokens than fct
    assert metrics[("direct_kv", "direct_kv", "final return")]["stat"]["n"] == 1
    table = (out / "claims.md").read_text()
    assert "| claim | variant | metric | per seed | IQM [95% CI] | mean ± std | note |" in table
    assert "| fct | memo | final return |" in table and "| direct_kv | direct_kv | final return |" in table
    header = (out / "results.csv").read_text().splitlines()[0]
    assert header == "claim,variant,trained_as,metric,seed,value"
    for name in ("learning_fct.png", "learning_direct_kv.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    assert "direct_kv" in (out / "configs" / "direct_kv" / "memo_ppo.yml").read_text()
    capsys.readouterr()
    # Resumed with the same settings: every run is kept as it was, none is trained again.
    assert cli.main(["ablate", *common, "--resume"]) == 0
    assert "resuming: 3 finished run(s) kept" in capsys.readouterr().out
    again = json.loads((out / "results.json").read_text())
    assert again["runs"] == results["runs"]


def test_segment_length_changes_only_the_acting_layout(conf_dir):
    from sb3_memo.memo_ppo import MemoPPO

    policy_kwargs = dict(net_arch=[16], memory_kwargs=dict(d_model=16, n_layers=1, n_heads=2, d_ff=32, l_seg=8, l_sum=2))
    model = MemoPPO("MlpPolicy", "sb3_memo/TMaze50-v0", n_steps=32, batch_size=32, policy_kwargs=policy_kwargs)
    obs = model.get_env().reset()
    with ablate.segment_length(model, 4):
        _, state = model.predict(obs, deterministic=True)
        assert state.pi.seg_capacity == 4 + 2 and model.policy.memory_config.l_seg == 4
        _, state = model.predict(obs, state=state, deterministic=True)  # the state made for l_seg 4 is accepted
    assert model.policy.memory_config.l_seg == 8 and model.policy.memory.config.l_seg == 8
    _, state = model.predict(obs, deterministic=True)
    assert state.pi.seg_capacity == 8 + 2
    with pytest.raises(ValueError, match="l_sum"), ablate.segment_length(model, 2):
        pass


def test_the_streaming_row_evaluates_every_trial_length_with_each_budget():
    from sb3_memo.memory import MemoConfig

    config = MemoConfig(l_seg=16, l_sum=2)
    default = ablate.posthoc_settings("stream", config, 200, None, (1, 2))
    assert [(s["trial_steps"], s["window"]) for s in default] == [(200, None), (200, 64), (400, None), (400, 64)]
    several = ablate.posthoc_settings("stream", config, 200, [32, 64], (4,))
    assert [(s["trial_steps"], s["window"]) for s in several] == [(800, None), (800, 32), (800, 64)]
    # Not a trial env: the training length only.
    assert [s["trial_steps"] for s in ablate.posthoc_settings("stream", config, None, [32], (1, 8))] == [None, None]


def test_resume_keeps_the_runs_that_start_from_another_while_new_variants_train(conf_dir, tmp_path, capsys):
    # The first phase (variants from scratch) rewrites results.json as its runs finish; the second phase
    # (ac_tbtt, from fct_pretrain) must still keep its finished runs of the earlier invocation.
    out = tmp_path / "out"
    common = ["--seeds", "1", "--timesteps", "64", "--n-evals", "2", "--eval-episodes", "2", "--jobs", "1"]
    common += ["--threads", "1", "--conf-dir", str(conf_dir), "--out", str(out)]
    assert cli.main(["ablate", "--claims", "tbptt", *common]) == 0
    first = {r["algo"]: r for r in json.loads((out / "results.json").read_text())["runs"]}
    assert {"memo", "fct_pretrain", "ac_tbtt"} <= set(first) and first["ac_tbtt"]["status"] == "done"
    capsys.readouterr()
    assert cli.main(["ablate", "--claims", "tbptt", "rmt", *common, "--resume"]) == 0
    again = {r["algo"]: r for r in json.loads((out / "results.json").read_text())["runs"]}
    assert again["rmt"]["status"] == "done"  # the new variant trained in the first phase
    assert again["ac_tbtt"] == first["ac_tbtt"]  # and the second phase's run was kept, not trained again

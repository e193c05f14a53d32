"""The inference bench on a tiny config, its target verdicts, and the ``sb3-memo`` command line."""

import io
import json

import pytest
import torch as th
from rich.console import Console

from sb3_memo import __version__
from sb3_memo.bench.inference import (
    QUICK_ENVS,
    QUICK_STEPS,
    VARIANTS,
    InferenceSettings,
    count_flops,
    judge_targets,
    prefill_chain,
    run_inference_bench,
    settings_from_args,
    step_flops,
    variant_config,
)
from sb3_memo.cli import build_parser, main
from sb3_memo.memory import MemoConfig, MemoTransformer

TINY = MemoConfig(d_model=32, n_layers=2, n_heads=2, d_ff=64, l_seg=16, l_sum=4, seg_jitter=0.0)
ROW_KEYS = {
    "variant",
    "envs",
    "trial_step",
    "tokens_held_per_env",
    "bytes_held_per_env",
    "bytes_allocated_per_env",
    "timed_steps",
    "window_mean_ms",
    "step_ms",
    "step_ms_mean",
    "step_ms_p50",
    "step_ms_max",
    "mflops_per_env_step",
    "mflops_normal_step",
    "mflops_closing_step",
    "prefill_s",
}


@pytest.fixture(scope="module")
def tiny_results(tmp_path_factory):
    path = tmp_path_factory.mktemp("bench") / "inference.json"
    settings = InferenceSettings(envs=(1, 2), steps=(64, 128), config=TINY, repeats=1, fct_steps=4, json_path=path)
    run_inference_bench(settings, Console(file=io.StringIO()))
    return json.loads(path.read_text())


def _row(results, variant, envs, t):
    (row,) = [r for r in results["rows"] if (r["variant"], r["envs"], r["trial_step"]) == (variant, envs, t)]
    return row


def test_json_layout(tiny_results):
    assert set(tiny_results) == {"meta", "rows", "targets", "paper_32k"}
    assert {"command", "date", "machine", "threads", "config", "duration_s"} <= set(tiny_results["meta"])
    assert len(tiny_results["rows"]) == len(VARIANTS) * 2 * 2
    for row in tiny_results["rows"]:
        assert set(row) == ROW_KEYS
        assert row["step_ms"] > 0 and row["mflops_per_env_step"] > 0
    assert tiny_results["targets"] == []  # no 32768-step rows to judge


def test_memo_holds_less_than_fct(tiny_results):
    memo, fct = _row(tiny_results, "memo", 2, 128), _row(tiny_results, "fct", 2, 128)
    assert memo["bytes_held_per_env"] < fct["bytes_held_per_env"]
    # 128 steps = 8 closed segments of 16: 8 * l_sum memory tokens against 128 raw tokens.
    assert (memo["tokens_held_per_env"], fct["tokens_held_per_env"]) == (8 * TINY.l_sum, 128)
    assert memo["mflops_closing_step"] > memo["mflops_normal_step"]
    assert memo["timed_steps"] == TINY.l_seg


def test_streaming_bounds_memory(tiny_results):
    window = variant_config("stream_fct", TINY).stream_window
    assert window == 24 * TINY.l_seg and variant_config("stream_memo", TINY).stream_window == 24 * TINY.l_sum + TINY.l_seg
    assert _row(tiny_results, "stream_fct", 1, 128)["tokens_held_per_env"] == min(128, window)


@pytest.mark.parametrize("name", ["memo", "stream_memo"])
def test_amortised_flops_equal_counting_a_whole_segment(name):
    """The bench counts one normal and one closing step; that equals counting every step of a segment."""
    model = MemoTransformer(variant_config(name, TINY)).eval().requires_grad_(False)
    with th.inference_mode():
        _, state, _ = next(prefill_chain(model, [8 * TINY.l_seg], th.Generator().manual_seed(0)))
        normal, closing = step_flops(model, state)
        every = [count_flops(lambda x=x: model.step(x, state)) for x in th.randn(TINY.l_seg, 1, TINY.d_model)]
    assert int(state.n_segments[0]) == 9  # one close happened inside the counted segment
    assert sorted(every) == sorted([normal] * (TINY.l_seg - 1) + [closing])


def test_paper_stream_windows():
    paper = MemoConfig.paper()
    assert variant_config("stream_memo", paper).stream_window == 1024
    assert variant_config("stream_fct", paper).stream_window == 6144


def _fake_row(variant, envs, t, nbytes, ms):
    return {"variant": variant, "envs": envs, "trial_step": t, "bytes_held_per_env": nbytes, "step_ms": ms}


def test_targets_pass_and_miss():
    rows = [
        _fake_row("memo", 16, 32768, 1.0, 10.0),
        _fake_row("fct", 16, 32768, 8.0, 30.0),
        _fake_row("stream_memo", 16, 32768, 1.0, 10.0),
        _fake_row("stream_memo", 16, 4096, 1.0, 10.0),
    ]
    verdicts = {t["name"]: t["passed"] for t in judge_targets(rows)}
    assert verdicts == {
        "memory FCT/Memo at 32768 (per env)": True,
        "latency FCT/Memo at 32768, 16 envs": False,  # 3x < 4x
        "streaming Memo latency 32768/4096, 16 envs": True,
    }


def test_cli(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0 and capsys.readouterr().out.strip() == __version__
    args = build_parser().parse_args(["bench", "inference", "--quick", "--variants", "memo", "fct"])
    settings = settings_from_args(args)
    assert (tuple(settings.envs), tuple(settings.steps), settings.repeats) == (QUICK_ENVS, QUICK_STEPS, 1)
    assert list(settings.variants) == ["memo", "fct"]

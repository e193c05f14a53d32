"""``sb3-memo bench train-memory``: peak training memory per row, measured in fresh processes, and attended tokens."""

from __future__ import annotations

import json

import pytest

from sb3_memo import cli
from sb3_memo.bench.train_memory import TrainMemorySettings, attended_tokens, measure_one
from sb3_memo.memory import MemoConfig

TINY = dict(d_model=32, n_layers=1, n_heads=2, d_ff=64, l_seg=32, l_sum=4)


def test_attended_tokens_count_memory_and_the_segment_so_far():
    # fct: 1, 2, 3, 4 tokens; memo (l_seg 4, l_sum 1): 1..4 in the first segment, then 1 memory token + 1..4.
    assert attended_tokens(MemoConfig(variant="fct", l_seg=4, l_sum=1), 4) == pytest.approx(2.5)
    assert attended_tokens(MemoConfig(variant="memo", l_seg=4, l_sum=1), 8) == pytest.approx(3.0)
    assert attended_tokens(MemoConfig(variant="rmt", l_seg=4, l_sum=1), 12) == pytest.approx((10 + 14 + 14) / 12)
    assert attended_tokens(MemoConfig(variant="fct", l_seg=4, l_sum=1, stream_window=2), 4) == pytest.approx(1.75)


def test_bench_writes_json_and_fct_needs_more_memory_at_the_longest_row(tmp_path, capsys):
    path = tmp_path / "train_memory.json"
    args = ["bench", "train-memory", "--steps", "128", "4096", "--json", str(path)]
    for key, value in TINY.items():
        args += [f"--{key.replace('_', '-')}", str(value)]
    assert cli.main(args) == 0
    results = json.loads(path.read_text())
    assert results["meta"]["steps"] == [128, 4096] and results["meta"]["config"] == TINY
    assert set(results["baseline"]) == {"128", "4096"}
    rows = {(r["variant"], r["steps"]): r for r in results["rows"]}
    assert set(rows) == {(v, n) for v in ("memo", "fct") for n in (128, 4096)}
    for row in rows.values():
        assert row["status"] == "ok" and row["train_peak_mb"] >= 0 and row["seconds"] > 0
        assert {"peak_rss_mb", "attended_tokens", "attended_vs_memo"} <= set(row)
    # Long enough that FCT's growth dominates the noise of RSS (at 2048 steps the two can read within 1 MB).
    memo, fct = rows[("memo", 4096)], rows[("fct", 4096)]
    assert fct["train_peak_mb"] > memo["train_peak_mb"]
    assert fct["attended_vs_memo"] > 4  # 2048.5 against about 270 tokens per step
    assert "peak MB" in capsys.readouterr().out


def test_a_row_too_large_for_the_cap_is_reported_not_raised():
    settings = TrainMemorySettings(max_gb=1.0)  # torch alone maps about 0.6 GiB: an FCT row of 16k steps cannot fit
    result = measure_one({**TINY, "variant": "fct"}, 16384, settings)
    assert result["status"] == "out of memory" and "error" in result


def test_a_bad_memory_config_is_one_line(capsys):
    assert cli.main(["bench", "train-memory", "--l-seg", "4", "--l-sum", "8"]) == 2
    assert "l_sum=8 >= l_seg=4" in capsys.readouterr().err

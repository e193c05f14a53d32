"""Statistics over seeds: the IQM as rliable computes it, and its bootstrap interval."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_memo.common.stats import bootstrap_ci, interquartile_mean, seed_summary


def test_iqm_cuts_a_quarter_from_each_end():
    assert interquartile_mean([1, 0, 1]) == pytest.approx(2 / 3)  # n=3: nothing cut (as scipy's trim_mean)
    assert interquartile_mean([100, 1, 2, 3, -50, 4, 5, 6]) == pytest.approx(3.5)  # 2 cut from each end
    with pytest.raises(ValueError):
        interquartile_mean([])


def test_bootstrap_interval_covers_the_statistic_and_shrinks_with_runs():
    rng = np.random.default_rng(0)
    few, many = rng.normal(size=5), rng.normal(size=200)
    lo_few, hi_few = bootstrap_ci(few)
    lo_many, hi_many = bootstrap_ci(many)
    assert lo_few <= interquartile_mean(few) <= hi_few
    assert lo_many <= interquartile_mean(many) <= hi_many
    assert hi_many - lo_many < hi_few - lo_few
    assert bootstrap_ci([0.5, 0.5, 0.5]) == (0.5, 0.5)
    # The generic path gives the vectorised IQM path's interval.
    assert bootstrap_ci(few, statistic=lambda x: interquartile_mean(x)) == pytest.approx(bootstrap_ci(few))


def test_seed_summary_reports_every_seed_and_sample_std():
    s = seed_summary([1.0, None, 0.0, 1.0])
    assert s["values"] == [1.0, 0.0, 1.0] and s["n"] == 3
    assert s["std"] == pytest.approx(np.std([1, 0, 1], ddof=1))
    assert s["iqm"] == pytest.approx(2 / 3)
    assert seed_summary([None]) is None
    assert seed_summary([2.0])["std"] == 0.0

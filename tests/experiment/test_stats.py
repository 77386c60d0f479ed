"""Means with Student's t intervals over episodes, and paired differences between methods on the same episodes."""

from __future__ import annotations

import math

import pytest

from lmmcodrive.experiment.stats import mean_ci, paired, paired_rows, summary_rows


def test_mean_ci_is_students_t_over_the_finite_values():
    mean, lo, hi, n = mean_ci([1.0, 2.0, 3.0, 4.0, math.nan])
    half = 3.182446305284263 * math.sqrt(5 / 3) / 2  # t(0.975, 3) * s / sqrt(n)
    assert (mean, n) == (2.5, 4) and lo == pytest.approx(2.5 - half) and hi == pytest.approx(2.5 + half)
    assert mean_ci([7.0])[:2] == (7.0, pytest.approx(math.nan, nan_ok=True)) and mean_ci([7.0])[3] == 1
    assert mean_ci([])[3] == 0 and math.isnan(mean_ci([])[0])


def test_paired_difference_uses_the_pairs_both_have():
    a, b = [10.0, 12.0, math.nan, 11.0], [8.0, 9.0, 5.0, 9.5]
    res = paired(a, b)  # b - a over episodes 1, 2, 4: -2, -3, -1.5
    assert res["n"] == 3 and res["diff"] == pytest.approx(-13 / 6)
    assert res["ci_high"] < 0 and 0 < res["p"] < 0.05  # a consistent improvement is real
    noisy = paired([10.0, 12.0, 11.0], [12.0, 9.0, 11.5])
    assert noisy["ci_low"] < 0 < noisy["ci_high"] and noisy["p"] > 0.5
    same = paired([1.0, 2.0], [1.0, 2.0])
    assert same["diff"] == 0.0 and same["p"] == 1.0


def test_rows_group_by_setting_and_method():
    rows = [
        {"map": "m", "grouping": g, "method": meth, "episode": e, "T_atc": t, "wait_mean": 1.0}
        for g, meth, e, t in [
            ("a", "df", 1, 10.0),
            ("a", "df", 2, 12.0),
            ("a", "fcfs", 1, 14.0),
            ("a", "fcfs", 2, 15.0),
            ("b", "df", 1, 9.0),
        ]
    ]
    summary = summary_rows(rows, ["map", "grouping"], ["T_atc"])
    assert [(r["grouping"], r["method"], r["episodes"], r["T_atc"]) for r in summary] == [
        ("a", "df", 2, 11.0),
        ("a", "fcfs", 2, 14.5),
        ("b", "df", 1, 9.0),
    ]
    pairs = paired_rows(rows, ["map", "grouping"], ["T_atc"])
    assert len(pairs) == 1 and (pairs[0]["a"], pairs[0]["b"], pairs[0]["n"]) == ("df", "fcfs", 2)
    assert pairs[0]["diff"] == pytest.approx(3.5)

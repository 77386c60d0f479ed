"""Statistics over episodes: means with 95 % confidence intervals, and paired differences between methods.

Episodes are the samples (each is one seed of demand and spawn positions). A mean's interval is Student's t over
the episodes that delivered something (NaN metrics are left out, and ``n`` says how many were used). Methods are
compared on the same episodes of the same setting: the difference per episode, its mean, the t interval of that
mean and the paired t-test's p-value, so a reader sees whether a difference is more than the spread of episodes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

#: the metrics summarised (lower is better for all but served)
METRICS = ("T_atc", "T_stc", "T_mtc", "wait_mean", "served", "collisions", "deadlocks", "planner_ms_median")


def mean_ci(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float, int]:
    """(mean, low, high, n) over the finite values; the interval is NaN with fewer than two."""
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    n = len(x)
    if n == 0:
        return math.nan, math.nan, math.nan, 0
    m = float(x.mean())
    if n < 2:
        return m, math.nan, math.nan, 1
    from scipy import stats  # imported where an interval is asked for: 0.6 s that a one-episode run never needs

    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return m, m - half, m + half, n


def number(v) -> float:
    """A table cell as a float (a CSV's strings too); NaN for an empty or non-numeric cell."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def cell_text(v, digits: int = 2) -> str:
    """How a table shows a cell: a number to ``digits`` decimals, ``n/a`` for a missing one, other text as it is
    (Table I's Markdown and LaTeX, and the report's tables)."""
    x = number(v)
    if math.isnan(x):
        return "n/a" if v is None or isinstance(v, float) or str(v).lower() in ("", "nan") else str(v)
    return f"{x:.{digits}f}"


def summary_rows(rows: Sequence[dict], keys: Sequence[str], metrics: Sequence[str] = METRICS) -> list[dict]:
    """Per setting and method: mean, 95 % CI and n over episodes, for each metric present."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((*(r[k] for k in keys), r["method"]), []).append(r)
    out = []
    for key, members in groups.items():
        row = dict(zip([*keys, "method"], key, strict=True))
        row["episodes"] = len(members)
        for m in metrics:
            if m not in members[0]:
                continue
            mean, lo, hi, n = mean_ci([number(r[m]) for r in members])
            row.update({m: mean, f"{m}_ci_low": lo, f"{m}_ci_high": hi, f"{m}_n": n})
        out.append(row)
    return out


def paired(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> dict:
    """``b - a`` over pairs where both are finite: mean, CI, n, and the paired t-test's p-value."""
    d = np.asarray([y - x for x, y in zip(a, b, strict=True) if np.isfinite(x) and np.isfinite(y)], dtype=float)
    mean, lo, hi, n = mean_ci(d, level)
    p = math.nan
    if n >= 2:
        from scipy import stats

        p = 1.0 if float(np.ptp(d)) == 0.0 and mean == 0.0 else float(stats.ttest_1samp(d, 0.0).pvalue)
    return {"diff": mean, "ci_low": lo, "ci_high": hi, "n": n, "p": p}


def paired_rows(rows: Sequence[dict], keys: Sequence[str], metrics: Sequence[str] = ("T_atc", "wait_mean")) -> list:
    """For each setting, each pair of methods (in the order they appear) and each metric: the paired difference
    (second method minus first) over the episodes both ran."""
    by_setting: dict[tuple, dict[str, dict[int, dict]]] = {}
    for r in rows:
        setting = tuple(r[k] for k in keys)
        by_setting.setdefault(setting, {}).setdefault(r["method"], {})[int(r["episode"])] = r
    out = []
    for setting, methods in by_setting.items():
        names = list(methods)
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                common = sorted(set(methods[a]) & set(methods[b]))
                for m in metrics:
                    if not common or m not in methods[a][common[0]]:
                        continue
                    res = paired([number(methods[a][e][m]) for e in common], [number(methods[b][e][m]) for e in common])
                    out.append({**dict(zip(keys, setting, strict=True)), "metric": m, "a": a, "b": b, **res})
    return out

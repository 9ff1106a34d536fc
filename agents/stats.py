"""Episode statistics: per-metric means with 95 % intervals, and paired differences between agents.

Success is a proportion (0/1 per episode): its interval is the **Wilson score interval**
(``scipy.stats.binomtest(k, n).proportion_ci(method="wilson")``), which stays inside [0, 1] and is not
degenerate at 0/n or n/n (a Student-t interval on 0/1 data is [0, 0] when no episode succeeds).
The continuous metrics (SPL, SoftSPL, distance to goal, episode length, return) get the Student-t
interval mean ± t_{(1+level)/2, n−1} · s/√n, clipped to the metric's range. Paired differences
(same seeded episodes for every agent) use the t-interval of the per-episode differences and the
paired t-test.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

METRICS = ("success", "spl", "soft_spl", "distance_to_goal", "episode_length", "return")
METRIC_TITLES = {"success": "Success", "spl": "SPL", "soft_spl": "SoftSPL", "distance_to_goal": "Dist. to goal (m)",
                 "episode_length": "Length", "return": "Return"}
#: metrics that are 0/1 per episode: a proportion's (Wilson) interval instead of the t-interval
BINARY_METRICS = frozenset({"success"})
#: the t-interval is clipped to each metric's range (it can cross 0 or 1)
METRIC_RANGE = {"success": (0.0, 1.0), "spl": (0.0, 1.0), "soft_spl": (0.0, 1.0),
                "distance_to_goal": (0.0, math.inf), "episode_length": (0.0, math.inf), "return": (-math.inf, math.inf)}
PAIRED_METRICS = ("success", "spl", "soft_spl")
#: what the intervals of :func:`summarise` and :func:`paired_differences` are (written into results' meta)
CI_DESCRIPTION = ("95% intervals over episodes: Wilson score interval for success "
                  "(scipy.stats.binomtest(...).proportion_ci(method='wilson')); Student-t interval "
                  "(scipy.stats.t.interval) for SPL, SoftSPL, distance, length and return; paired differences: "
                  "Student-t interval of the per-episode differences and paired t-test")


def confidence_interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): Student-t interval mean ± t_{(1+level)/2, n−1} · s/√n (degenerate if n < 2
    or the values are all equal)."""
    from scipy import stats

    v = np.asarray(values, dtype=np.float64)
    mean = float(v.mean()) if len(v) else float("nan")
    if len(v) < 2 or float(v.std(ddof=1)) == 0.0:
        return mean, mean, mean
    lo, hi = stats.t.interval(level, len(v) - 1, loc=mean, scale=float(v.std(ddof=1)) / math.sqrt(len(v)))
    return mean, float(lo), float(hi)


def proportion_interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """(rate, low, high) of 0/1 outcomes: the Wilson score interval of k successes in n trials
    (``scipy.stats.binomtest(k, n).proportion_ci(level, method="wilson")``). Valid at 0/n and n/n
    (0/200 gives [0, 0.019]); (nan, nan, nan) for no values. A value other than 0 or 1 is a ValueError."""
    from scipy import stats

    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        return float("nan"), float("nan"), float("nan")
    if not np.all((v == 0.0) | (v == 1.0)):
        bad = v[(v != 0.0) & (v != 1.0)][:3].tolist()
        raise ValueError(f"proportion_interval: values must be 0 or 1 (one outcome per episode), got {bad}")
    k, n = int(v.sum()), len(v)
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=level, method="wilson")
    return k / n, max(float(ci.low), 0.0), min(float(ci.high), 1.0)


def metric_interval(metric: str, values: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high) of one metric over episodes: Wilson for :data:`BINARY_METRICS`, else the
    t-interval clipped to :data:`METRIC_RANGE`."""
    if metric in BINARY_METRICS:
        return proportion_interval(values, level)
    mean, lo, hi = confidence_interval(values, level)
    a, b = METRIC_RANGE.get(metric, (-math.inf, math.inf))
    return mean, max(lo, a), min(hi, b)


def summarise(episodes: list[dict], level: float = 0.95) -> dict:
    """Episodes (dicts with every key of :data:`METRICS`) -> {"n_episodes", metric: {mean, ci_low, ci_high}}."""
    out: dict = {"n_episodes": len(episodes)}
    for m in METRICS:
        mean, lo, hi = metric_interval(m, [e[m] for e in episodes], level)
        out[m] = {"mean": mean, "ci_low": lo, "ci_high": hi}
    return out


def paired_differences(results: dict, reference: str | None = None, level: float = 0.95) -> dict:
    """``reference`` (default: the first agent) minus every other agent, episode by episode.

    Every agent plays the same seeded episodes (same rooms, objects, targets and starts), so the
    per-episode differences are paired: their t-interval is much tighter than comparing two
    independent intervals. For each metric: mean difference, its interval and the two-sided
    p-value of the paired t-test (``scipy.stats.ttest_rel``); {} with fewer than two agents."""
    from scipy import stats

    names = list(results)
    if len(names) < 2:
        return {}
    ref = reference or names[0]
    a_eps = results[ref]["episodes"]
    out = {}
    for name in names:
        if name == ref:
            continue
        b_eps = results[name]["episodes"]
        if [e.get("seed") for e in a_eps] != [e.get("seed") for e in b_eps]:
            raise ValueError(f"paired_differences: {ref!r} and {name!r} did not play the same episodes")
        row = {}
        for m in PAIRED_METRICS:
            a = np.array([e[m] for e in a_eps], dtype=np.float64)
            b = np.array([e[m] for e in b_eps], dtype=np.float64)
            mean, lo, hi = confidence_interval(a - b, level)
            p = float(stats.ttest_rel(a, b).pvalue) if len(a) > 1 and np.any(a != b) else 1.0
            row[m] = {"mean": mean, "ci_low": lo, "ci_high": hi, "p_value": p}
        out[f"{ref} - {name}"] = row
    return out

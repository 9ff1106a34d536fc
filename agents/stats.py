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


def gap_closed(results: dict, vfe: str, geometry: str, oracle: str, metrics: Sequence[str] = ("success", "spl"),
               reps: int = 5000, seed: int = 0, level: float = 0.95) -> dict:
    """The share of the ``geometry`` → ``oracle`` gap that ``vfe`` closes, per metric, over the paired
    episodes of three rows of an evaluation (``results`` as agents/evaluate.py writes it):
    (mean(vfe) − mean(geometry)) / (mean(oracle) − mean(geometry)). The interval is over episodes,
    given these three agents: for trained agents it holds their training runs fixed (runs pooled as
    episodes are treated as episodes), so it does not include the spread between training seeds.

    Its interval is a paired percentile bootstrap over episodes (each resampled with its three
    scores, since all three rows played the same seeded episodes), ``reps`` resamples from
    ``default_rng(seed)``. The ratio is undefined in a resample whose gap is ≤ 0; the share of those is
    reported as ``undefined_share`` and the interval is then None (written with NumPy rather than
    ``scipy.stats.bootstrap``, which does not expose that share). Where the gap itself is not
    positive, the fraction is None: it means nothing then."""
    for name in (vfe, geometry, oracle):
        if name not in results:
            raise ValueError(f"gap_closed: no row {name!r} (rows: {', '.join(results)})")
    try:
        seeds = {n: [e.get("seed") for e in results[n]["episodes"]] for n in (vfe, geometry, oracle)}
    except (KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"gap_closed: a row has no list of episodes ({err!r})") from err
    for name, ss in seeds.items():  # the pairing rests on the seeds: a row without them cannot be paired
        if any(x is None for x in ss):
            raise ValueError(f"gap_closed: row {name!r} has episodes without a 'seed': cannot pair the rows")
    for name in (geometry, oracle):
        if seeds[name] != seeds[vfe]:
            raise ValueError(f"gap_closed: {vfe!r} and {name!r} did not play the same episodes")
    if not (isinstance(reps, int) and reps >= 1):
        raise ValueError(f"gap_closed: reps must be a positive integer, got {reps!r}")
    out = {}
    for m in metrics:
        try:
            v, g, o = (np.array([e[m] for e in results[n]["episodes"]], dtype=np.float64)
                       for n in (vfe, geometry, oracle))
        except (KeyError, TypeError) as err:
            raise ValueError(f"gap_closed: a row's episodes lack the metric {m!r} ({err!r})") from err
        gap = float(o.mean() - g.mean())
        row = {"vfe": float(v.mean()), "geometry": float(g.mean()), "oracle": float(o.mean()),
               "oracle_minus_geometry": gap, "fraction": (float(v.mean() - g.mean()) / gap) if gap > 0 else None,
               "ci_low": None, "ci_high": None, "undefined_share": None}
        if gap > 0 and len(v) > 1:
            rng = np.random.default_rng(seed)
            idx = rng.integers(0, len(v), size=(reps, len(v)))
            gaps = o[idx].mean(1) - g[idx].mean(1)
            ok = gaps > 0
            row["undefined_share"] = float(1.0 - ok.mean())
            if ok.all():
                frac = (v[idx].mean(1) - g[idx].mean(1)) / gaps
                lo, hi = np.quantile(frac, [(1 - level) / 2, (1 + level) / 2])
                row["ci_low"], row["ci_high"] = float(lo), float(hi)
        out[m] = row
    return out


# -- across training runs: rliable's aggregates --------------------------------------------------
# The interquartile mean and the stratified bootstrap of Agarwal et al. (2021), "Deep RL at the edge
# of the statistical precipice", as its library rliable computes them (rliable.metrics.aggregate_iqm
# = scipy.stats.trim_mean(x, 0.25) over all runs × tasks; rliable.library.StratifiedBootstrap
# resamples the runs of each task independently; percentile intervals). Written here on NumPy/SciPy
# because rliable 1.2.0 pins arch < 8, and arch 7.2 no longer imports with pandas 3 (measured here:
# TypeError in arch.univariate.base, pandas 3.1.2), so it cannot be installed beside this stack.
# The "tasks" are the evaluation episodes: every run plays the same seeded episodes.
def _check_scores(scores, name: str = "scores") -> np.ndarray:
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"{name} must be a (runs, episodes) array, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} holds non-finite values")
    return x


def iqm(scores) -> float:
    """Interquartile mean of all run × episode scores (rliable.metrics.aggregate_iqm)."""
    from scipy import stats

    return float(stats.trim_mean(_check_scores(scores).ravel(), 0.25))


def _stratified_resamples(x: np.ndarray, rng: np.random.Generator, reps: int) -> np.ndarray:
    """(reps, runs, episodes): each episode's runs drawn with replacement, independently per episode."""
    n_runs, n_eps = x.shape
    idx = rng.integers(0, n_runs, size=(reps, n_runs, n_eps))
    return x[idx, np.arange(n_eps)[None, None, :]]


def aggregate_across_runs(scores, reps: int = 2000, seed: int = 0, level: float = 0.95) -> dict:
    """IQM and mean of a (runs, episodes) score matrix, each with its stratified-bootstrap percentile
    interval: ``{"iqm": {"mean", "ci_low", "ci_high"}, "mean": {...}, "runs": R, "episodes": E}``."""
    from scipy import stats

    x = _check_scores(scores)
    boot = _stratified_resamples(x, np.random.default_rng(seed), reps).reshape(reps, -1)
    q = [100 * (1 - level) / 2, 100 * (1 + level) / 2]
    out = {"runs": int(x.shape[0]), "episodes": int(x.shape[1])}
    for name, point, dist in (("iqm", iqm(x), stats.trim_mean(boot, 0.25, axis=1)),
                              ("mean", float(x.mean()), boot.mean(axis=1))):
        lo, hi = np.percentile(dist, q)
        out[name] = {"mean": point, "ci_low": float(lo), "ci_high": float(hi)}
    return out


def probability_of_improvement(scores_x, scores_y, reps: int = 2000, seed: int = 0, level: float = 0.95) -> dict:
    """P(X > Y) of rliable.metrics.probability_of_improvement: per episode, the Mann–Whitney
    probability that a run of X scores above a run of Y (ties count ½), averaged over episodes; with
    its stratified-bootstrap percentile interval (X's and Y's runs resampled independently)."""
    x, y = _check_scores(scores_x, "scores_x"), _check_scores(scores_y, "scores_y")
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"X and Y must score the same episodes, got {x.shape[1]} and {y.shape[1]}")

    def p_improve(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # (..., runs, episodes) -> (...)
        gt = (a[..., :, None, :] > b[..., None, :, :]).mean(axis=(-3, -2))
        eq = (a[..., :, None, :] == b[..., None, :, :]).mean(axis=(-3, -2))
        return (gt + 0.5 * eq).mean(axis=-1)

    rng = np.random.default_rng(seed)
    dist = p_improve(_stratified_resamples(x, rng, reps), _stratified_resamples(y, rng, reps))
    lo, hi = np.percentile(dist, [100 * (1 - level) / 2, 100 * (1 + level) / 2])
    return {"mean": float(p_improve(x, y)), "ci_low": float(lo), "ci_high": float(hi)}

"""Sweep statistics (issue 4 groundwork): per-metric quantiles and failure probabilities with
Wilson score intervals and exact one-sided Clopper–Pearson upper bounds, on host numpy arrays
of per-draw results.

numpy only: it runs on results read back from disk as well as on fresh ones.
"""
from __future__ import annotations

import math

import numpy as np

from ..loop.metrics import STATUS_KINDS

QUANTILES = (5, 50, 95, 99)  # percent
Z_95 = 1.959963984540054     # two-sided 95 % normal quantile


def wilson_interval(k: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n.

    Unlike the normal (Wald) interval it stays inside [0, 1] and is not degenerate at k = 0 or
    k = n, which is the usual case for the failure count of a robust controller."""
    if n <= 0:
        raise ValueError(f"n = {n}: need at least one draw")
    if not 0 <= k <= n:
        raise ValueError(f"k = {k}: must be in [0, n = {n}]")
    p = k / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    # At k = 0 and k = n one end is exactly 0 or 1; rounding would put it just inside.
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """The exact one-sided upper confidence bound of a binomial proportion (Clopper–Pearson):
    the p_u with P(X <= k; n, p_u) = 1 - confidence, i.e. the ``confidence`` quantile of
    Beta(k + 1, n - k) (scipy, a dependency of jax), so that a true failure probability above
    p_u would show k or fewer failures in n draws less than 5 % of the time. At k = 0 it is
    1 - (1 - confidence)^(1/n), ~3/n (the "rule of three"); at k = n it is 1."""
    if n <= 0:
        raise ValueError(f"n = {n}: need at least one draw")
    if not 0 <= k <= n:
        raise ValueError(f"k = {k}: must be in [0, n = {n}]")
    if k == n:
        return 1.0
    from scipy.stats import beta
    return float(beta.ppf(confidence, k + 1, n - k))


def metric_summary(values) -> dict:
    """mean, p5, p50, p95, p99 of one metric over the draws, NaN (undefined, e.g. an empty
    window or a failed draw) excluded; ``n`` counts the finite values. JSON-ready (None when
    there is no finite value)."""
    v = np.asarray(values, float).ravel()
    v = v[np.isfinite(v)]
    out = {"n": int(v.size)}
    if v.size == 0:
        out.update({"mean": None, **{f"p{q}": None for q in QUANTILES}})
        return out
    out["mean"] = float(np.mean(v))
    for q, x in zip(QUANTILES, np.percentile(v, QUANTILES)):
        out[f"p{q}"] = float(x)
    return out


def failure_summary(flags) -> dict:
    """Failure probability with its 95 % Wilson interval (``ci95``) and its exact one-sided 95 %
    upper bound (``upper95``, Clopper–Pearson: the claim to make when no draw failed), overall
    (any status bit) and per kind.

    A draw counts under every kind whose bit it carries (kinds overlap: a non-finite draw may
    also have lost contact before), so the per-kind counts need not add up to the overall."""
    f = np.asarray(flags, np.int64).ravel()
    n = int(f.size)

    def entry(k):
        lo, hi = wilson_interval(k, n)
        return {"count": k, "probability": k / n, "ci95": [lo, hi], "upper95": clopper_pearson_upper(k, n)}

    out = {"draws": n, "any": entry(int(np.count_nonzero(f)))}
    for bit, name in STATUS_KINDS:
        out[name] = entry(int(np.count_nonzero(f & bit)))
    return out


def margin(points, flags, n_points: int) -> dict[str, np.ndarray]:
    """The stability margin of a grid sweep: per grid value (0 .. n_points - 1; ``points``: the
    grid value each draw ran, draw i's being i % n_points: jaxhybrid.sweep.uncertainty), the draws
    that ran it, how many failed (any status bit), the failure probability, its 95 % Wilson
    interval and its one-sided 95 % Clopper–Pearson upper bound. Columns of a table, one row per
    grid value. By position, not by the drawn value: a relative grid, a period rounded to whole
    plant steps or a float32 value need not equal the grid's number."""
    p = np.asarray(points, np.int64).ravel()
    f = np.asarray(flags, np.int64).ravel()
    rows = {"draws": [], "failures": [], "probability": [], "ci95_low": [], "ci95_high": [], "upper95": []}
    for point in range(n_points):
        at = p == point
        n, k = int(at.sum()), int(np.count_nonzero(f[at]))
        lo, hi = wilson_interval(k, n) if n else (np.nan, np.nan)
        for key, x in zip(rows, (n, k, k / n if n else np.nan, lo, hi, clopper_pearson_upper(k, n) if n else np.nan)):
            rows[key].append(x)
    return {key: np.asarray(x) for key, x in rows.items()}


# -- paired comparisons (issue 37: two laws on the same draws) -------------------------------------

BOOTSTRAP = 2000  # resamples of the paired bootstrap


def paired_bootstrap(a, b, stat=np.mean, n_boot: int = BOOTSTRAP, seed: int = 0, level: float = 0.95) -> dict:
    """The paired difference stat(b) - stat(a) of two per-draw samples on the same draws (a[i],
    b[i] from draw i), with its percentile bootstrap interval: the draws resampled with
    replacement as pairs, ``n_boot`` times (numpy's PCG64 with ``seed``: the same numbers each
    run). Draws where either value is NaN are dropped (``n``: the pairs kept). JSON-ready (None
    where there is no pair)."""
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    keep = np.isfinite(a) & np.isfinite(b)
    a, b = a[keep], b[keep]
    n = int(a.size)
    if n == 0:
        return {"n": 0, "difference": None, "ci": [None, None]}
    idx = np.random.default_rng(seed).integers(0, n, size=(n_boot, n))
    diffs = np.array([stat(b[i]) - stat(a[i]) for i in idx])
    lo, hi = np.percentile(diffs, [50 * (1 - level), 50 * (1 + level)])
    return {"n": n, "difference": float(stat(b) - stat(a)), "ci": [float(lo), float(hi)]}


def sign_test(a, b) -> dict:
    """The exact two-sided sign test of paired samples: among the pairs that differ, how many
    have b > a, and the binomial p-value of that count under P(b > a) = 1/2 (no assumption on the
    distribution of the differences). NaN pairs dropped; ties (b = a) carry no sign."""
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    keep = np.isfinite(a) & np.isfinite(b) & (a != b)
    up = int(np.count_nonzero(b[keep] > a[keep]))
    n = int(np.count_nonzero(keep))
    return {"pairs": n, "b_greater": up, "p_value": _binomial_two_sided(up, n)}


def mcnemar(fail_a, fail_b) -> dict:
    """Exact McNemar test of two paired failure indicators: the discordant draws (only a failed,
    only b failed) and the binomial two-sided p-value of their split under no difference."""
    fa, fb = np.asarray(fail_a, bool).ravel(), np.asarray(fail_b, bool).ravel()
    only_a, only_b = int(np.count_nonzero(fa & ~fb)), int(np.count_nonzero(fb & ~fa))
    return {"only_a": only_a, "only_b": only_b, "p_value": _binomial_two_sided(only_b, only_a + only_b)}


def _binomial_two_sided(k: int, n: int) -> float:
    """P-value of k successes in n fair trials, two-sided (1 for n = 0: nothing to test)."""
    if n == 0:
        return 1.0
    from scipy.stats import binomtest
    return float(binomtest(k, n, 0.5).pvalue)

"""jaxhybrid.sweep.statistics against numpy on known samples and the Wilson interval's formula."""
import math

import numpy as np
import pytest

from jaxhybrid.loop import metrics
from jaxhybrid.sweep import statistics


def test_metric_summary_matches_numpy_and_drops_nan():
    rng = np.random.default_rng(0)
    v = rng.lognormal(size=1001)
    with_nan = np.r_[v, np.nan, np.inf]
    s = statistics.metric_summary(with_nan)
    assert s["n"] == v.size
    assert s["mean"] == pytest.approx(v.mean(), rel=1e-12)
    for q in (5, 50, 95, 99):
        assert s[f"p{q}"] == pytest.approx(np.percentile(v, q), rel=1e-12)
    assert s["p50"] == pytest.approx(np.median(v), rel=1e-12)
    empty = statistics.metric_summary([np.nan])
    assert empty["n"] == 0 and empty["mean"] is None and empty["p95"] is None


@pytest.mark.parametrize("k,n", [(0, 10), (3, 10), (10, 10), (17, 4096), (1, 1)])
def test_wilson_interval_formula(k, n):
    """Against the textbook formula (p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)."""
    z = 1.959963984540054
    p = k / n
    den = 1 + z * z / n
    c = p + z * z / (2 * n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    lo, hi = statistics.wilson_interval(k, n)
    assert lo == pytest.approx(max(0.0, (c - h) / den), abs=1e-15)
    assert hi == pytest.approx(min(1.0, (c + h) / den), abs=1e-15)
    assert 0.0 <= lo <= p <= hi <= 1.0
    if k == 0:
        assert lo == 0.0 and hi > 0.0  # never the degenerate [0, 0] of the Wald interval


def test_wilson_interval_known_value_and_errors():
    # 3 of 10 at 95 %: (0.1078, 0.6032), the standard worked example
    lo, hi = statistics.wilson_interval(3, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.1078, 0.6032)
    with pytest.raises(ValueError, match="n = 0"):
        statistics.wilson_interval(0, 0)
    with pytest.raises(ValueError, match="k = 5"):
        statistics.wilson_interval(5, 4)


def test_failure_summary_counts_each_kind():
    flags = np.array([0, 0, metrics.NON_FINITE, metrics.CONTACT_LOST,
                      metrics.NON_FINITE | metrics.CONTACT_LOST, 0, metrics.NO_CONTACT, 0])
    s = statistics.failure_summary(flags)
    assert s["draws"] == 8
    assert s["any"]["count"] == 4 and s["any"]["probability"] == 0.5
    assert s["non_finite"]["count"] == 2 and s["contact_lost"]["count"] == 2
    assert s["no_contact"]["count"] == 1 and s["singular"]["count"] == 0
    assert s["any"]["ci95"] == list(statistics.wilson_interval(4, 8))


def test_clopper_pearson_upper_bound_against_its_definition():
    """The one-sided 95 % upper bound: at k = 0 the closed form 1 - 0.05^(1/n) (~3/n, the rule
    of three); for k > 0 the binomial CDF at the bound is 0.05 (summed here with math.comb,
    independently of the Beta quantile the library takes); it lies above the point estimate and
    below the Wilson interval's upper end at k = 0 (the exact bound is the tighter claim)."""
    import math
    for n in (10, 1024, 4096):
        u = statistics.clopper_pearson_upper(0, n)
        assert u == pytest.approx(1.0 - 0.05 ** (1.0 / n), rel=1e-12)
        assert u == pytest.approx(-math.log(0.05) / n, rel=2.0 / n)  # 1 - e^-x = x (1 - x/2 + ...)
        assert u < statistics.wilson_interval(0, n)[1]
    for k, n in ((1, 10), (5, 10), (3, 1024), (40, 4096)):
        u = statistics.clopper_pearson_upper(k, n)
        cdf = math.fsum(math.comb(n, i) * u**i * (1 - u) ** (n - i) for i in range(k + 1))
        assert cdf == pytest.approx(0.05, rel=1e-9), (k, n, cdf)
        assert k / n < u < 1.0
    assert statistics.clopper_pearson_upper(7, 7) == 1.0
    s = statistics.failure_summary(np.zeros(1024, np.int64))
    assert s["any"]["upper95"] == pytest.approx(1.0 - 0.05 ** (1.0 / 1024), rel=1e-12)


def test_paired_bootstrap_of_a_constant_shift_is_that_shift_exactly():
    """b = a + c on every draw: every resample's mean difference is c (the interval collapses on it);
    NaN pairs are dropped from both samples."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=200)
    b = a + 0.25
    a[7], b[11] = np.nan, np.nan
    d = statistics.paired_bootstrap(a, b)
    assert d["n"] == 198
    assert d["difference"] == pytest.approx(0.25, abs=1e-14)
    assert d["ci"] == pytest.approx([0.25, 0.25], abs=1e-14)


def test_paired_bootstrap_interval_covers_like_the_normal_theory_one():
    """Independent pairs with differences ~ N(mu, 1), n = 400: the percentile interval of the mean
    difference is mu_hat -+ 1.96 s / sqrt(n) to within the bootstrap's own error (a few % of its
    half-width at 2000 resamples), and the same numbers with the same seed."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=400)
    b = a + 0.1 + rng.normal(size=400)
    d = statistics.paired_bootstrap(a, b)
    half = 1.959964 * np.std(b - a, ddof=1) / np.sqrt(400)
    assert d["ci"][0] == pytest.approx(np.mean(b - a) - half, abs=0.1 * half)
    assert d["ci"][1] == pytest.approx(np.mean(b - a) + half, abs=0.1 * half)
    assert statistics.paired_bootstrap(a, b) == d


def test_sign_and_mcnemar_tests_are_the_exact_binomial_ones():
    """10 differing pairs all higher: p = 2 / 2^10; ties carry no sign. McNemar on 0 vs 6
    discordant draws: p = 2 / 2^6; with no discordant draw nothing is tested (p = 1)."""
    a = np.arange(12.0)
    b = a.copy()
    b[:10] += 1.0
    s = statistics.sign_test(a, b)
    assert (s["pairs"], s["b_greater"]) == (10, 10)
    assert s["p_value"] == pytest.approx(2 / 2 ** 10, rel=1e-12)
    fa = np.zeros(20, bool)
    fb = fa.copy()
    fb[:6] = True
    m = statistics.mcnemar(fa, fb)
    assert (m["only_a"], m["only_b"]) == (0, 6) and m["p_value"] == pytest.approx(2 / 2 ** 6, rel=1e-12)
    assert statistics.mcnemar(fb, fb)["p_value"] == 1.0

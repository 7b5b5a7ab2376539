"""The rare-event estimators (jaxhybrid.sweep.rare) on limit states with a known answer.

Linear: g = beta - a.z in d standard normals, p = Phi(-beta) exactly. Curved: g = beta + kappa z_2^2
- z_1, p = E[Phi(-beta - kappa z_2^2)] by Gauss-Hermite quadrature (an independent reference).
Over a fixed set of seeds each estimator's own interval holds the true p in at least 90 % of
seeds, and its reported coefficient of variation is within a factor 2 of the spread of its
estimates over the seeds (the issue's criteria)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from jaxhybrid.errors import ConfigError
from jaxhybrid.sweep import rare

SEEDS = range(100)
DIM = 10


def Phi(x):
    return 0.5 * math.erfc(-x / math.sqrt(2.0))


def linear(beta, dim=DIM):
    a = np.random.default_rng(123).standard_normal(dim)
    a /= np.linalg.norm(a)
    return (lambda tag, Z: beta - Z @ a), Phi(-beta)


def curved(beta=3.0, kappa=0.25, dim=4):
    x, w = np.polynomial.hermite_e.hermegauss(120)  # probabilists' nodes: int f phi = sum w f / sqrt(2 pi)
    p = float(np.sum(w * np.array([Phi(-beta - kappa * t * t) for t in x])) / math.sqrt(2 * math.pi))
    return (lambda tag, Z: beta + kappa * Z[:, 1] ** 2 - Z[:, 0]), p


def _run(method, g, dim, seed):
    if method == "subset":
        return rare.subset_simulation(g, dim, rare.SubsetSettings(samples_per_level=1000, seed=seed))
    return rare.cross_entropy(g, dim, rare.CESettings(samples=1000, seed=seed))


def _check_known(method, g, p, dim):
    est = [_run(method, g, dim, s) for s in SEEDS]
    assert all(e.converged for e in est)
    covered = np.mean([e.interval[0] <= p <= e.interval[1] for e in est])
    values = np.array([e.probability for e in est])
    empirical = np.std(values, ddof=1) / p
    reported = np.mean([e.cov for e in est])
    assert covered >= 0.9, (covered, values.mean() / p)
    assert 0.5 <= reported / empirical <= 2.0, (reported, empirical)
    return est


@pytest.mark.parametrize("method", ["subset", "ce"])
@pytest.mark.parametrize("beta", [3.0, 4.0, 4.75])
def test_estimators_cover_a_linear_limit_state(method, beta):
    g, p = linear(beta)
    est = _check_known(method, g, p, DIM)
    if method == "subset":  # ~log(p)/log(p0) levels of N = 1000 (the cost the issue quotes)
        levels = math.ceil(math.log(p) / math.log(0.1))
        assert all(len(e.levels) in (levels, levels + 1) for e in est)
        assert all(e.simulations == 1000 + (len(e.levels) - 1) * 900 for e in est)


@pytest.mark.parametrize("method", ["subset", "ce"])
def test_estimators_cover_a_curved_limit_state(method):
    g, p = curved()
    assert 1e-4 < p < 1e-3  # the quadrature's value is in the rare range
    _check_known(method, g, p, 4)


def test_failures_are_the_failing_samples_and_nan_counts_as_failed():
    g, p = linear(3.5)
    nan_g = lambda tag, Z: np.where(g(tag, Z) < 0, np.nan, g(tag, Z))
    a = rare.subset_simulation(g, DIM, rare.SubsetSettings(seed=3))
    b = rare.subset_simulation(nan_g, DIM, rare.SubsetSettings(seed=3))
    assert b.interval[0] <= p <= b.interval[1] and np.all(b.failure_margins == -np.inf)  # NaN: the most failed
    assert len(a.failure_margins) > 0 and np.all(np.diff(a.failure_margins) >= 0) and np.all(a.failure_margins < 0)
    np.testing.assert_allclose(g("", a.failures), a.failure_margins, rtol=0, atol=0)
    assert len(np.unique(a.failures, axis=0)) == len(a.failures)


@pytest.mark.parametrize("method", ["subset", "ce"])
def test_a_resumed_run_replays_its_batches_to_the_identical_estimate(method):
    g, _ = linear(4.0)
    cache, calls = {}, []

    def stored(tag, Z):
        cache[tag] = (Z.copy(), g(tag, Z))
        calls.append(tag)
        if len(calls) == (2 if method == "ce" else 17):  # mid-way: CE ends in 3 batches here, subset in ~37
            raise KeyboardInterrupt
        return cache[tag][1]
    with pytest.raises(KeyboardInterrupt):
        _run(method, stored, DIM, 5)

    def resumed(tag, Z):
        if tag in cache:
            np.testing.assert_array_equal(cache[tag][0], Z)  # the same batch is asked for again
            return cache[tag][1]
        return g(tag, Z)
    once, again = _run(method, g, DIM, 5), _run(method, resumed, DIM, 5)
    assert once.to_dict() == again.to_dict()


def test_nothing_failing_gives_an_upper_bound():
    g = lambda tag, Z: 10.0 + 0.0 * Z[:, 0]  # never fails, never moves
    e = rare.subset_simulation(g, 3, rare.SubsetSettings(samples_per_level=100, max_levels=2))
    # a flat margin ends at level 0: the bound of 0 failures in its 100 iid samples
    assert e.probability == 0 and not e.converged and len(e.levels) == 1
    assert e.upper_bound == pytest.approx(1 - 0.05 ** (1 / 100))
    far = rare.subset_simulation(linear(12.0)[0], DIM, rare.SubsetSettings(samples_per_level=100, max_levels=2))
    # p = 1e-33 is out of reach of 2 levels: the bound is p0^2 times that of the last level's 10 chains
    assert far.probability == 0 and len(far.levels) == 3
    assert far.upper_bound == pytest.approx(0.01 * (1 - 0.05 ** (1 / 10)))
    m = rare.monte_carlo(np.zeros((1000, 3)), np.ones(1000))
    assert m.probability == 0 and m.upper_bound == pytest.approx(1 - 0.05 ** (1 / 1000))


def test_monte_carlo_is_the_binomial_count():
    Z = np.random.default_rng(0).standard_normal((200_000, 2))
    m = rare.monte_carlo(Z, 2.0 - Z[:, 0])
    assert m.probability == np.mean(Z[:, 0] > 2.0)
    assert m.interval[0] <= Phi(-2.0) <= m.interval[1]
    assert m.cov == pytest.approx(math.sqrt((1 - m.probability) / (len(Z) * m.probability)))


@pytest.mark.parametrize("settings, field", [
    (rare.SubsetSettings(level_probability=0.7), "rare.level_probability"),
    (rare.SubsetSettings(samples_per_level=1000, level_probability=0.3), "rare.samples_per_level"),
    (rare.SubsetSettings(chain="gibbs"), "rare.chain"),
    (rare.CESettings(elite_fraction=0.9), "rare.elite_fraction"),
    (rare.CESettings(samples=5), "rare.ce_samples"),
])
def test_bad_settings_name_the_field(settings, field):
    check = rare.check_subset if isinstance(settings, rare.SubsetSettings) else rare.check_ce
    with pytest.raises(ConfigError) as e:
        check(settings)
    assert e.value.field == field and field in str(e.value)

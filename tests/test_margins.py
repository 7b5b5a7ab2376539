"""The failure margins (loop.metrics.failure_margins): per failure kind a margin that is negative
exactly when the draw carries that kind's flag, on random signals through the metrics' own update
(a property over 512 random runs: forces that dip below zero for random spells, sigma_min(J_hat)
near its bound, actuator loads near 1, joints near their range, contact early, late or never)."""
from __future__ import annotations

from types import SimpleNamespace as NS

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxhybrid.loop import metrics
from jaxhybrid.loop.base import LoopConfig

LC = LoopConfig(dt=0.01, duration=2.0, record_every=5, steady_start=0.8, settle=0.2, min_window=0.6,
                sigma_singular=0.05, contact_loss_s=0.05)
THRESHOLD = 1.0


def _run(key):
    """Accumulators and summary of one random run of LC.n_steps steps (float64)."""
    u = jax.random.uniform(key, (10,), jnp.float64)
    t_switch = 0.1 + 2.2 * u[0]                      # past the 2-s horizon for ~10 % of runs: no contact
    dip = 1.6 * u[1]                                 # f_n = f_d (1 - dip sin^2(w t)): below 0 when dip > 1
    w = 3.0 + 20.0 * u[2]
    s0 = 0.03 + 0.06 * u[3]                          # sigma_min(J_hat) around its bound 0.05
    load0 = 0.7 + 0.5 * u[4]                         # actuator load around 1
    r0 = -0.05 + 0.2 * u[5]                          # range margin around 0
    approach = 0.4 + 0.7 * u[6]                      # peak measured force before contact / threshold
    z3 = jnp.zeros(3)
    k_switch = jnp.ceil(t_switch / LC.dt)

    def step(acc, k):
        t = k * LC.dt
        touched, switched = k >= k_switch, k == k_switch  # the controller's contact from step k_switch on
        f_n = jnp.where(touched, 10.0 * (1.0 - dip * jnp.sin(w * t) ** 2), approach * THRESHOLD * jnp.sin(t))
        out = NS(e_p=z3, f_d=jnp.asarray(10.0), e_q=jnp.array([1.0, 0, 0, 0]), u=z3, f_n=f_n)
        # the penetration of a 1e4-N/m spring: a separation (d < 0) exactly where the force dips below 0
        contact = NS(n_in=jnp.array([1.0, 0, 0]), depth=jnp.where(touched, f_n / 1e4, -0.01),
                     f_n=jnp.where(touched, f_n, 0.0))
        raw = load0 * (1.0 + 0.2 * jnp.sin(1.7 * t + 3 * u[7]))
        load = jnp.minimum(raw, 1.0)  # a clipped torque sits at its limit
        range_margin = r0 + 0.05 * jnp.sin(2.3 * t + 3 * u[8])
        acc = metrics.update(LC, NS(contact_threshold=THRESHOLD), acc, t, NS(in_contact=touched), switched, contact,
                             out, jnp.asarray(True), sigma_norm=jnp.asarray(0.0), saturated=raw >= 1.0,
                             range_margin=range_margin, load=load)
        s = s0 + 0.02 * jnp.sin(1.3 * t + 3 * u[9])
        acc = jax.lax.cond(k % LC.record_every == 0, lambda a: metrics.observe_sigma(LC, a, s, t), lambda a: a, acc)
        return acc, None

    acc, _ = jax.lax.scan(step, metrics.init_accumulators(jnp.float64), jnp.arange(LC.n_steps))
    ode = NS(a_hat=jnp.ones(3), phi_hat=jnp.asarray(1e-4))
    t = jnp.linspace(0.0, LC.duration, 5)
    return metrics.summarize(LC, acc, ode, t, jnp.ones((5, 3)), jnp.ones(5) * 1e4, jnp.ones(3), jnp.asarray(1e4))


@pytest.fixture(scope="module")
def runs():
    """The 512 runs, float64 (x64 stays on for the tests that use them: conftest's _precision)."""
    jax.config.update("jax_enable_x64", True)
    return jax.jit(jax.vmap(_run))(jax.random.split(jax.random.PRNGKey(0), 512))


def test_each_margin_is_negative_exactly_when_its_kind_is_flagged(runs):
    s = runs
    flags = np.asarray(s.flags)
    for bit, kind in metrics.STATUS_KINDS:
        g = np.asarray(getattr(s, f"margin_{kind}"))
        flagged = (flags & bit) != 0
        assert np.array_equal(g < 0, flagged), kind
        if kind != "non_finite":  # each kind both fails and passes somewhere in the set
            assert 0 < flagged.sum() < len(flags), (kind, flagged.sum())
            assert np.all(np.isfinite(g)), kind
    assert np.array_equal(np.asarray(s.margin_any) < 0, flags != 0)
    assert np.array_equal(np.asarray(s.margin_any), np.min([np.asarray(getattr(s, f"margin_{k}"))
                                                           for _, k in metrics.STATUS_KINDS], axis=0))


def test_a_non_finite_draw_has_every_margin_at_minus_inf(x64):
    s = _run(jax.random.PRNGKey(3))
    bad = metrics.failure_margins(LC, metrics.init_accumulators(jnp.float64), jnp.asarray(metrics.NON_FINITE),
                                  jnp.asarray(0.0))
    assert all(float(v) == -np.inf for v in bad.values())
    assert np.isfinite(float(s.margin_any))


def test_the_contact_lost_margin_ranks_whole_steps_lost_then_the_separation(runs):
    """Below its first step the counted margin b = 1 - lost / contact_loss_s would tie every run
    that lost the same whole steps (subset simulation's levels then stall on a step: docs/rare.md).
    The refined margin ranks runs by (steps lost, deepest separation h), lexicographically, and
    stays in its step's band: (b, b + delta / 2] while b >= 0, [b - delta / 2, b) below, delta =
    dt / contact_loss_s, with the closed form of failure_margins' docstring."""
    k = np.rint(np.asarray(runs.lost_contact_s) / LC.dt).astype(int)
    h, g = np.asarray(runs.peak_separation_m), np.asarray(runs.margin_contact_lost)
    lost = k > 0
    assert len(set(k[lost])) >= 4 and np.all(h[lost] > 0)  # several bands, each with separations
    assert np.all(g[~lost] > g[lost].max())  # nothing lost ranks above any loss
    order = np.lexsort((h[lost], k[lost]))
    ranked = g[lost][order]
    assert np.all(np.diff(ranked) < 0)  # strictly decreasing in (k, h): no ties left
    delta = LC.dt / LC.contact_loss_s
    b = (LC.contact_loss_s - k * LC.dt) / LC.contact_loss_s
    s = h / (h + metrics.SEPARATION_SCALE)
    expect = np.where(b >= 0, b + 0.5 * delta * (1 - s), b - 0.5 * delta * s)
    np.testing.assert_allclose(g[lost], expect[lost], rtol=0, atol=1e-12)
    above, below = lost & (b >= 0), lost & (b < 0)
    assert above.any() and below.any()
    assert np.all((g[above] > b[above]) & (g[above] <= b[above] + delta / 2))
    assert np.all((g[below] < b[below]) & (g[below] >= b[below] - delta / 2))

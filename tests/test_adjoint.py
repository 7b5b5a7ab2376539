"""The tuner's hand-composed reverse mode of the RK4 step (issue 15): the discrete RK4 adjoint
(``integrators.rk4_vjp``) against JAX's reverse mode through the same stages, on a small
nonlinear field with signals, integer state and constants, in float64."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxhybrid.loop import integrators


@pytest.fixture(scope="module")
def x64():
    jax.config.update("jax_enable_x64", True)


def _field_of(consts):
    """A nonlinear field on X = (a (3,), b ()) with constants (W (3, 3), c (), n int) and a signal
    (aux) that the step's end would read."""
    W, c, n = consts

    def field(X, t):
        a, b = X
        da = jnp.tanh(W @ a) * (1.0 + b) + jnp.sin(3.0 * t) * c
        db = -c * b + jnp.sum(a * a) + 0.0 * n
        return (da, db), {"s": jnp.cos(a) * b, "flag": n + 1}
    return field


def test_rk4_vjp_equals_reverse_mode_through_the_stages(x64):
    rng = np.random.default_rng(0)
    W = jnp.asarray(rng.normal(size=(3, 3)))
    consts = (W, jnp.asarray(0.7), jnp.asarray(3, jnp.int32))
    X = (jnp.asarray(rng.normal(size=3)), jnp.asarray(0.3))
    t, dt = jnp.asarray(0.2), 0.05
    X_bar = (jnp.asarray(rng.normal(size=3)), jnp.asarray(-1.3))
    s_bar = jnp.asarray(rng.normal(size=3))

    def step(X, W, c):  # what the step's end reads: X_new and the first stage's signal
        X_new, aux, _ = integrators.rk4_slopes(_field_of((W, c, consts[2])), X, t, dt)
        return X_new, aux["s"]
    _, vjp = jax.vjp(step, X, W, consts[1])
    ref_X, ref_W, ref_c = vjp((X_bar, s_bar))

    X_new, aux, K = integrators.rk4_slopes(_field_of(consts), X, t, dt)
    np.testing.assert_array_equal(X_new[0], step(X, W, consts[1])[0][0])  # the same arithmetic
    np.testing.assert_array_equal(integrators.rk4_increment(X, K, dt)[0], X_new[0])
    aux_bar = {"s": s_bar, "flag": np.zeros((), jax.dtypes.float0)}
    got_X, (got_W, got_c, got_n) = integrators.rk4_vjp(_field_of, consts, X, t, dt, K, X_bar, aux_bar)
    # Same sums in another order: round-off of a few ulps of the largest term.
    for got, ref in ((got_X[0], ref_X[0]), (got_X[1], ref_X[1]), (got_W, ref_W), (got_c, ref_c)):
        np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-14)
    assert got_n.dtype == jax.dtypes.float0


def test_flagged_vjp_is_jax_vjp_on_the_flagged_leaves(x64):
    """integrators.flagged_vjp against jax.vjp: the flagged leaves' cotangents equal, the others'
    zeros (float0 for an integer leaf), and its pullback a pytree of residuals that a scan stacks
    (what the rollout's reverse mode keeps per record period)."""
    rng = np.random.default_rng(1)
    f = lambda p, s: (jnp.sin(p["w"]) * s[0] + p["c"] * jnp.sum(s[1] ** 2), s[2] + 1)
    p = {"w": jnp.asarray(rng.normal(size=3)), "c": jnp.asarray(0.4)}
    s = (jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=2)), jnp.asarray(3, jnp.int32))
    flags = ({"w": True, "c": False}, (True, False, False))
    ct = (jnp.asarray(rng.normal(size=3)), np.zeros((), jax.dtypes.float0))
    out, back = integrators.flagged_vjp(f, (p, s), flags)
    ref_out, ref_vjp = jax.vjp(f, p, s)
    np.testing.assert_array_equal(out[0], ref_out[0])
    (gp, gs), (rp, rs) = back(ct), ref_vjp(ct)
    np.testing.assert_allclose(gp["w"], rp["w"], rtol=1e-15)
    np.testing.assert_allclose(gs[0], rs[0], rtol=1e-15)
    assert float(rp["c"]) != 0 and float(gp["c"]) == 0 and not np.any(np.asarray(gs[1]))
    assert gs[2].dtype == jax.dtypes.float0

    xs = jnp.asarray(rng.normal(size=(4, 3)))
    _, backs = jax.lax.scan(lambda c, x: (c, integrators.flagged_vjp(f, (p, (x, s[1], s[2])), flags)[1]), 0.0, xs)
    for i in range(4):
        one = jax.tree_util.tree_map(lambda r: r[i], backs)
        np.testing.assert_allclose(one(ct)[1][0], jax.vjp(f, p, (xs[i], s[1], s[2]))[1](ct)[1][0], rtol=1e-15)

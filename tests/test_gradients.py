"""jaxhybrid.value_and_grad (issue 35): the gradient of a user's loss of the final loop state, by
the tuner's rollout with its own step adjoint, against central finite differences of the same
loss, per draw of a batch (float64, a 0.3-s horizon that the step start excites)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhybrid as jh
from jaxhybrid.errors import ConfigError

# test_tune.py's tiny scenario: the step start's 0.1-m offset drives the tangential gains at once.
TINY = {"integrator": {"duration": 0.3, "dtype": "float64"}, "scenario": {"gap": 0.0003}, "task": {"start": "step"}}


def loss(final):
    """A user's loss from the documented accumulators: force error and tracking integrals."""
    c = final.acc.cost
    return c.force_err2 + 1e4 * c.xi2


def _cases():
    jax.config.update("jax_enable_x64", True)
    loop, params, draw = jh.build(jh.resolve_config(TINY))
    _, _, other = jh.build(jh.resolve_config(TINY, {"scenario": {"stiffness": 1.3e4, "gap": 0.0005}}))
    return loop, params, draw, other


@pytest.mark.slow  # its default-run sibling: docs/notebooks/gradient_study.ipynb, executed in CI, makes
# the same check (the same loss, case and tolerance) in the notebook
def test_value_and_grad_matches_central_differences():
    loop, params, draw, _ = _cases()
    vg = jh.value_and_grad(loss, wrt="gains")
    J, G = vg(loop, params, draw)
    assert np.ndim(J) == 0 and float(J) > 0
    assert type(G).__name__ == "Gains" and np.shape(G.K_p) == np.shape(params.gains.K_p)
    value = lambda gains: float(vg(loop, params._replace(gains=gains), draw)[0])
    # Central differences with a step of h = 1e-6 of the entry: truncation ~h^2 (1e-12
    # relative); J's round-off ~1e-13 relative through 300 RK4 steps, so the differences carry
    # ~1e-13 J / step: held to 1e-4 relative plus 100x that floor. The contact switch is an event:
    # the gradient is the pathwise one with the switch step held (docs/tuning.md); a small h keeps
    # the switch where it is.
    h = 1e-6
    checked = 0
    for name in ("K_p", "gamma_f", "Lambda", "Gamma_p"):
        base = np.asarray(getattr(params.gains, name), float)
        for i in range(0, base.size, 4 if base.ndim == 2 else 1):  # Gamma_p (3x3): its diagonal
            step = h * abs(base.reshape(-1)[i])
            shifted = lambda d: params.gains._replace(**{name: jnp.asarray(
                (base.reshape(-1) + d * np.eye(base.size)[i]).reshape(base.shape))})
            fd = (value(shifted(step)) - value(shifted(-step))) / (2 * step)
            got = float(np.asarray(getattr(G, name)).reshape(-1)[i])
            floor = 1e-11 * float(J) / step
            assert abs(got - fd) <= 1e-4 * abs(fd) + floor, (name, i, got, fd)
            checked += int(abs(fd) > 100 * floor)
    assert checked >= 6  # the gains do act on this horizon (not a comparison of zeros)


@pytest.mark.slow
def test_batched_value_and_grad_is_each_draws_own():
    """batched=True: the draws sharded over the devices, each draw's value and gradient that of
    the draw alone (loop vs vmap; reassociation of the vectorised lanes only)."""
    loop, params, draw, other = _cases()
    draws = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), draw, other)
    J, G = jh.value_and_grad(loss, wrt="gains", batched=True)(loop, params, draws)
    assert J.shape == (2,) and J[0] != J[1]
    one = jh.value_and_grad(loss, wrt="gains")
    for k, d in enumerate((draw, other)):
        Jk, Gk = one(loop, params, d)
        np.testing.assert_allclose(J[k], Jk, rtol=1e-12)
        for a, b in zip(jax.tree_util.tree_leaves(G), jax.tree_util.tree_leaves(Gk)):
            np.testing.assert_allclose(np.asarray(a)[k], b, rtol=1e-9, atol=1e-12 * float(Jk))


def test_value_and_grad_refuses_what_it_cannot_differentiate():
    with pytest.raises(ConfigError, match="wrt = 'gain': allowed: gains, params, draw"):
        jh.value_and_grad(loss, wrt="gain")
    with pytest.raises(ConfigError, match="loss: str: must be a function"):
        jh.value_and_grad("force_err2")
    with pytest.raises(ConfigError, match="segment = -1"):
        jh.value_and_grad(loss, segment=-1)


def test_the_gradient_study_notebook_runs():
    """docs/notebooks/gradient_study.ipynb (value_and_grad against finite differences): every
    code cell executed, its asserts its checks (tests/notebooks.py); its slow twin is
    test_value_and_grad_matches_central_differences."""
    from notebooks import run_notebook
    run_notebook("gradient_study")

"""The non-finite guard (loop.base): once per record period in the forward programs, every step in
the differentiable ones and with ``integrator.guard = "step"``.

A law that is the paper arm's proportional force law until a time t_fail (a gain) and commands NaN
joint rates from then on fails at a known step: RK4 evaluates the field at t_k, t_k + dt/2 and
t_k + dt, so the first step whose state is NaN is the first k with t_k + dt/2 >= t_fail. Before
it, the run is the same law's run with t_fail beyond the horizon, which gives the reference for
both guards' records: the period guard holds the draw at the start of the record period that
contains that step, the step guard at the step before it.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxhybrid.app import config
from jaxhybrid.loop import base, metrics, scenario
from jaxhybrid.loop import rollout as runner

DT, EVERY, T_FAIL = 1e-3, 10, 0.1234  # the first NaN step: k = 123 (t_k + dt/2 = 0.1235), in period 12

LAW = '''
import jax.numpy as jnp
import jaxhybrid as jh


def init(meas, known):
    del meas, known
    return ()


def step(gains, state, meas, known):
    n_in = known.R_bs[:, 2]
    v_n = 4e-3 * (known.f_d - known.f_n) - 0.5 * jnp.dot(n_in, known.p_dot)
    v, omega = jh.law.hybrid_twist(known, meas, 20.0, 10.0, v_n)
    fail = jnp.where(known.t >= gains["t_fail"], jnp.nan, 1.0)
    return (), fail * jh.law.joint_rates(known, v, omega)


def make():
    return jh.Law(name="fails", init=init, step=step, gains={"t_fail": 1e3})
'''


def _case(folder):
    path = folder / "fails.py"
    path.write_text(LAW)
    cfg = config.resolve({"controller": {"law": f"{path}:make"},
                          "integrator": {"duration": 0.3, "dt": DT, "record_every": EVERY, "dtype": "float64"},
                          "metrics": {"steady_start": 0.1}})
    lc, params, draw = scenario.build(cfg)
    failing = params._replace(gains=params.gains._replace(law={"t_fail": jnp.asarray(T_FAIL, jnp.float64)}))
    return lc, params, failing, draw


def _run(lc, params, draw):
    return jax.tree_util.tree_map(np.asarray, runner.simulate(lc, params, draw))


def test_the_guard_per_period_holds_a_failing_draw_at_its_periods_start_and_changes_no_finite_draw(x64, tmp_path):
    lc, ok_params, failing, draw = _case(tmp_path)
    assert lc.guard == "period" and not base.step_guarded(lc)
    lc_step = dataclasses.replace(lc, guard="step")
    s_ok, r_ok = _run(lc, ok_params, draw)
    s_ok_step, r_ok_step = _run(lc_step, ok_params, draw)
    # A draw that stays finite: the same numbers under either guard (the guard's selects take the new
    # state; without them the step's arithmetic is the same).
    assert not s_ok.flags & metrics.NON_FINITE  # (no contact within 0.3 s: the approach takes longer)
    for a, b in zip(jax.tree_util.tree_leaves((s_ok, r_ok)), jax.tree_util.tree_leaves((s_ok_step, r_ok_step))):
        np.testing.assert_array_equal(a, b)

    s_p, r_p = _run(lc, failing, draw)
    s_s, r_s = _run(lc_step, failing, draw)
    m = 123 // EVERY  # the period of the first NaN step
    for s in (s_p, s_s):
        assert s.flags & metrics.NON_FINITE
    # The records (taken at each period's start) are the finite run's up to the failing period's start,
    np.testing.assert_array_equal(r_p.theta[:m + 1], r_ok.theta[:m + 1])
    np.testing.assert_array_equal(r_s.theta[:m + 1], r_ok.theta[:m + 1])
    # then the period guard holds that start to the end, the clock running on,
    np.testing.assert_array_equal(r_p.theta[m + 1:], np.broadcast_to(r_ok.theta[m], r_p.theta[m + 1:].shape))
    np.testing.assert_array_equal(r_p.t, r_ok.t)
    # while the step guard holds the state after the last finite step (k = 122), 3 steps later.
    assert np.all(np.isfinite(r_s.theta)) and not np.array_equal(r_s.theta[m + 1], r_ok.theta[m])
    np.testing.assert_array_equal(r_s.theta[m + 1:], np.broadcast_to(r_s.theta[m + 1], r_s.theta[m + 1:].shape))
    # The held draw's metrics are its finite ones (the period's start): NaN only where the finite
    # run's are too (here it failed before contact: no window, no contact time); its failure margins -inf.
    for k in s_p._fields:
        if not k.startswith("margin_") and k != "flags":
            np.testing.assert_array_equal(np.isfinite(getattr(s_p, k)), np.isfinite(getattr(s_ok, k)), err_msg=k)
    assert s_p.margin_non_finite == -np.inf
    np.testing.assert_array_equal(s_p.a_hat_final, r_ok.a_hat[m])


def test_the_differentiable_programs_guard_every_step():
    """Their reverse pass must never see the NaN of a step a later select drops."""
    lc = base.LoopConfig()
    assert not base.step_guarded(lc)
    assert base.step_guarded(dataclasses.replace(lc, differentiable=True))
    assert base.step_guarded(dataclasses.replace(lc, guard="step"))
    with pytest.raises(Exception, match="integrator.guard"):
        config.resolve({"integrator": {"guard": "never"}})

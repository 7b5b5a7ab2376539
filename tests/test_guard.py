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
from conftest import expect_exit_2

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


def test_a_mistyped_bench_guard_is_one_line_before_any_work(capsys, tmp_path, no_compile):
    expect_exit_2(capsys, ["bench", "--guard", "steps", "--out", str(tmp_path / "b")], "--guard 'steps'",
                  "period, step")
    assert not (tmp_path / "b").exists()


def test_a_non_finite_draw_has_no_held_out_cost_and_the_others_theirs(no_compile):
    """Its cost integrals stop where the guard held it: J is NaN, left out of J's aggregates
    (compare, the tuner's held-out rows) as the metric statistics leave it out."""
    from jaxhybrid.app import tune
    from jaxhybrid.tune import objective
    case = tune.resolve({"integrator": {"duration": 2.0}})
    cols = {f"m.cost_{k}": np.array([1.0, 2.0, 3.0]) * (i + 1) for i, k in enumerate(metrics.CostIntegrals._fields)}
    res = {**cols, "m.flags": np.array([0, metrics.NON_FINITE | metrics.CONTACT_LOST, metrics.CONTACT_LOST])}
    J = tune.draw_costs(case, res)
    w = objective.CostWeights(**case.weights)
    for i in (0, 2):
        c = metrics.CostIntegrals(*(cols[f"m.cost_{k}"][i] for k in metrics.CostIntegrals._fields))
        assert J[i] == pytest.approx(objective.draw_cost(w, c, 2.0), rel=1e-12)
    assert np.isnan(J[1])
    assert objective.aggregate(J, "mean", 0.9) == pytest.approx((J[0] + J[2]) / 2, rel=1e-12)

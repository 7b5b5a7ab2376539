"""The realistic loop (issue 31 item 3, loop.realistic): control period, actuation delay, the joints'
velocity lag and the force sensor's bias and filter, each against an independent reference:
the ideal loop (bit for bit), the delay line's shift, and the closed forms of the first-order
lag and filter."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import SHORT
from jaxhybrid.app import config
from jaxhybrid.errors import ConfigError
from jaxhybrid.loop import realistic, rollout, sampling, scenario
from jaxhybrid.plants import contact
from jaxhybrid.plants.kinematic import KinematicPlant, KinematicTruth
from jaxhybrid.robot import model


def _build(*overrides):
    return scenario.build(config.resolve(*overrides))


def test_the_ideal_realistic_loop_is_the_euler_loop_bit_for_bit():
    """Period = dt, no delay, no lag, an ideal sensor: the realistic loop's step is the kinematic
    loop's explicit-Euler step, as users get it (float32), with sensor noise and friction on:
    every metric and the series equal to the bit, and the whole trajectory with the guard per step
    (integrator.guard = "step"). With the default guard per record period the two record programs
    fuse their force terms differently: 1-ulp differences in a few recorded forces, which the
    compliance adaptation carries into k_hat_s (docs/performance.md, the guard once per period)."""
    cfg = config.resolve(SHORT, {"integrator": {"method": "euler"},
                                 "scenario": {"force_noise_std": 0.01, "friction": 0.2}})
    lc, params, draw = scenario.build(cfg)
    assert not lc.realistic and rollout.select(lc) is not realistic.LOOP  # period = dt: today's program
    lr = dataclasses.replace(lc, realistic=True)
    assert rollout.select(lr) is realistic.LOOP
    run = lambda c: jax.jit(lambda p, d: rollout.rollout_metrics(c, p, d, 10))(params, draw)
    (sa, xa), (sb, xb) = run(lc), run(lr)
    assert np.isfinite(np.asarray(sa.t_contact_s)), "the run must reach contact to test the force loop"
    same = jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(a, b, equal_nan=True)), (sa, xa), (sb, xb))
    assert all(jax.tree_util.tree_leaves(same)), same
    traj = lambda c: jax.jit(lambda p, d: rollout.rollout(dataclasses.replace(c, guard="step"), p, d)[1])(params,
                                                                                                        draw)
    ra, rb = traj(lc), traj(lr)
    for name in ("theta", "f", "f_n", "a_hat", "k_hat_s", "e_p", "e_q"):
        np.testing.assert_array_equal(getattr(ra, name), getattr(rb, name), err_msg=name)


@pytest.mark.slow  # two float64 cascades through contact: ~1 min; the cheap sibling is the kinematic loop's
# bit-for-bit test above, the same realistic path with period = dt
def test_the_ideal_realistic_cascade_is_the_cascade_to_round_off_in_float64(x64):
    """The cascade's realistic path (loop.cascade with LoopConfig.realistic) at period = dt, no
    delay and an ideal sensor: the cascade's own loop, noise and friction on, through contact
    (6 s), every metric and the series in float64 within what one rounding does: relative to its
    scale, no output further from the cascade than the most sensitive output of the cascade is from
    itself with theta(0) moved by one ulp (twice that, as both are roundings amplified by the
    adaptive force loop). Not to the bit: with one CPU
    device per core and the project's codegen flag, XLA fuses the two programs' contact terms
    differently after contact (measured: tau first differs at 4.48 s, by 3e-14 relative);
    without them the two trajectories are bit-identical."""
    cfg = config.resolve({"plant": {"kind": "chain"}, "integrator": {"duration": 6.0, "dtype": "float64"},
                          "metrics": {"steady_start": 5.0},
                          "scenario": {"force_noise_std": 0.01, "friction": 0.2}})
    lc, params, draw = scenario.build(cfg)
    run = jax.jit(lambda c, p, d: rollout.rollout_metrics(c, p, d, 10), static_argnums=0)
    a, b = run(lc, params, draw), run(dataclasses.replace(lc, realistic=True), params, draw)
    th = draw.truth.theta0
    c = run(lc, params, draw._replace(truth=draw.truth._replace(theta0=jnp.nextafter(th, th + 1.0))))
    assert np.isfinite(np.asarray(a[0].t_contact_s))
    leaves = lambda t: [np.asarray(v, float) for v in jax.tree_util.tree_leaves(t)]
    rel = lambda x, y: float(np.max(np.abs(x - y), initial=0.0) / max(np.max(np.abs(x), initial=0.0), 1e-300))
    paths = [path for path, _ in jax.tree_util.tree_flatten_with_path(a)[0]]
    finite = [(path, x[np.isfinite(x)], y[np.isfinite(x)], z[np.isfinite(x)])
              for path, x, y, z in zip(paths, leaves(a), leaves(b), leaves(c))]
    for path, x, y in zip(paths, leaves(a), leaves(b)):
        assert np.array_equal(np.isfinite(x), np.isfinite(y)), jax.tree_util.keystr(path)
    # the closed loop's amplification of one rounding: the largest relative change any output
    # shows when theta(0) moves by one ulp (a single metric can by chance barely move)
    floor = max(rel(x, z) for _, x, _, z in finite)
    assert 0 < floor < 1e-9
    for path, x, y, _ in finite:
        assert rel(x, y) <= 2.0 * floor + 4 * np.finfo(np.float64).eps, (jax.tree_util.keystr(path), rel(x, y), floor)


def _trace(lc, params, draw, steps):
    """Per plant step: (whether it sampled, the newest command in the line, the applied command,
    theta before the step)."""
    def one(state, _):
        sample, _, d = sampling.schedule(draw.timing, lc.dt, lc.max_delay, state.k)
        new = realistic.step(lc, params, draw, state)
        return new, (sample, new.line[0], sampling.applied(new.line, d), state.plant.theta, new.plant.theta)
    state = realistic.init(lc, params, draw)
    return jax.jit(lambda s: jax.lax.scan(one, s, None, length=steps))(state)[1]


@pytest.mark.parametrize("every,delay", [(2, 3), (1, 4)])
def test_a_delay_of_d_periods_applies_the_command_of_d_samples_before(x64, every, delay):
    """Sample j computes c_j; over the period from sample j the joints receive c_(j-d) (c_0 before
    the first d arrive), held between samples; the kinematic plant (no lag) then moves by
    dt x the applied command per step: the reference is the shifted list of the loop's own commands."""
    dt = 1e-3
    lc, params, draw = _build({"integrator": {"duration": 1.0, "dtype": "float64"},
                               "controller": {"period": every * dt, "delay": delay}})
    assert lc.realistic and lc.max_delay == delay
    sample, newest, applied, theta, theta_next = map(np.asarray, _trace(lc, params, draw, 600))
    np.testing.assert_array_equal(np.flatnonzero(sample), np.arange(0, 600, every))
    c = newest[sample]  # c_j, one per sample
    assert np.abs(c).max() > 1e-3, "the commands must move, or the shift is not tested"
    j = np.arange(600) // every  # the sample whose period holds step k
    np.testing.assert_array_equal(applied, c[np.maximum(j - delay, 0)])
    np.testing.assert_allclose(theta_next, theta + dt * applied, rtol=0, atol=4e-16 * np.abs(theta).max())


def test_the_joints_velocity_lag_is_the_exact_first_order_response(x64):
    """tau theta_ddot = u - theta_dot from rest with u held: theta_dot = u (1 - e^(-t/tau)),
    theta = theta0 + u (t - tau (1 - e^(-t/tau))); a joint with tau = 0 moves by dt u per step."""
    robot, s = model.paper(), config.resolve({})["scenario"]
    tau = jnp.array([0.02, 0.05, 0.0, 0.1, 0.01, 0.0])
    truth = KinematicTruth(a_k=jnp.asarray(s["links"], jnp.float64), contact=None, noise_std=None,
                           theta0=jnp.asarray(s["theta0"], jnp.float64), lag=tau)
    pl = KinematicPlant(robot)
    u = jnp.array([0.3, -0.2, 0.5, 0.1, -0.4, 0.25])
    dt, steps = 1e-3, 250

    def one(carry, _):
        ps, rate = carry
        ps, rate = pl.step_lagged(truth, ps, rate, u, dt)
        return (ps, rate), (ps.theta, rate)
    _, (theta, rate) = jax.jit(lambda: jax.lax.scan(one, (pl.init(truth), jnp.zeros(6)), None, length=steps))()
    t = dt * np.arange(1, steps + 1)[:, None]
    tau_, u_, th0 = np.asarray(tau), np.asarray(u), np.asarray(truth.theta0)
    safe = np.where(tau_ > 0, tau_, 1.0)
    want_rate = np.where(tau_ > 0, u_ * (1 - np.exp(-t / safe)), u_)
    want_theta = th0 + np.where(tau_ > 0, u_ * (t - safe * (1 - np.exp(-t / safe))), u_ * t)
    np.testing.assert_allclose(rate, want_rate, rtol=0, atol=1e-14)
    np.testing.assert_allclose(theta, want_theta, rtol=0, atol=1e-13)


def test_the_force_sensor_filter_is_the_sampled_first_order_lag_and_its_bias_turns_with_the_tool(x64):
    """y_k = alpha x_k + (1 - alpha) y_(k-1) with alpha = 1 - e^(-dt/tau) is tau y' = x - y sampled:
    from y_0 toward a held x, y after k samples is x + (y_0 - x) e^(-k dt / tau); the bias is
    added in the tool's frame, R_be b; tau = 0 passes the force through unchanged."""
    dt, tau = 1e-3, 0.01
    c = np.cos(0.7)
    R = jnp.array([[c, -np.sin(0.7), 0.0], [np.sin(0.7), c, 0.0], [0.0, 0.0, 1.0]])
    s = contact.SensorTruth(bias=jnp.array([0.5, -0.2, 1.0]), tau=jnp.asarray(tau))
    f = jnp.array([1.0, 2.0, -3.0])
    alpha = contact.filter_gain(s.tau, dt)
    y, ys = jnp.zeros(3), []
    for _ in range(40):
        y = contact.sensor_reading(s, f, R, y, alpha)
        ys.append(y)
    x = np.asarray(f) + np.asarray(R) @ np.asarray(s.bias)
    k = np.arange(1, 41)[:, None]
    np.testing.assert_allclose(np.stack(ys), x * (1 - np.exp(-k * dt / tau)), rtol=1e-12, atol=1e-14)
    ideal = contact.SensorTruth(jnp.zeros(3), jnp.asarray(0.0))
    out = contact.sensor_reading(ideal, f, R, jnp.full(3, 7.0), contact.filter_gain(ideal.tau, dt))
    np.testing.assert_array_equal(out, f)


@pytest.mark.parametrize("override,field", [
    ({"controller": {"period": 0.0015}}, "controller.period"),      # not a multiple of dt = 1 ms
    ({"controller": {"period": 0.0005}}, "controller.period"),      # shorter than the plant step
    ({"controller": {"period": 0.004}}, "controller.period"),       # > tau_v / 2: the filters' Euler step
    ({"plant": {"kind": "chain"}, "scenario": {"velocity_lag": 0.01}}, "scenario.velocity_lag"),
])
def test_a_bad_realistic_setting_names_its_field(override, field):
    with pytest.raises(ConfigError) as e:
        config.resolve(override)
    assert e.value.field == field and field in str(e.value)


def test_only_a_realistic_setting_puts_a_run_on_the_realistic_loop():
    base = scenario.make_config(config.resolve({}))
    assert not base.realistic
    assert scenario.make_config(config.resolve({"controller": {"period": 1e-3}})) == base
    for ov in ({"controller": {"period": 2e-3}}, {"controller": {"delay": 1}}, {"scenario": {"velocity_lag": 0.01}},
               {"scenario": {"force_bias": [0.0, 0.1, 0.0]}}, {"scenario": {"force_filter_tau": 0.002}}):
        assert scenario.make_config(config.resolve(ov)).realistic, ov


# --- drawn, and on a grid: the margin sweep ------------------------------------------------------

def test_a_grid_cycles_its_values_and_every_value_meets_the_same_robots():
    """Draw i runs values[i % G]; its other settings and its noise key are those of draw i // G
    (common random numbers), the ordinary draws' numbers of that replicate."""
    from jaxhybrid.app import uncertainty as unc_table
    from jaxhybrid.sweep import uncertainty as unc
    settings = scenario.drawable_settings(config.resolve({}))
    grid = unc_table.parse({"delay": {"dist": "grid", "mode": "absolute", "values": [0, 2, 5]}}, settings, "kinematic")
    plain = unc_table.parse({}, settings, "kinematic")
    assert grid.grid.name == "delay" and plain.grid is None
    idx = np.arange(12)
    v, w = unc.draw_values(grid, settings, 4, idx), unc.draw_values(plain, settings, 4, np.arange(4))
    np.testing.assert_array_equal(v["delay"], np.tile([0.0, 2.0, 5.0], 4))
    np.testing.assert_array_equal(v["links"], np.repeat(w["links"], 3, axis=0))
    np.testing.assert_array_equal(unc.noise_keys(4, idx, grid), np.repeat(unc.noise_keys(4, np.arange(4)), 3, axis=0))
    assert len(np.unique(w["links"], axis=0)) == 4  # the replicates differ


@pytest.mark.parametrize("table,field", [
    ({"delay": {"dist": "grid", "values": []}}, "uncertainty.delay.values"),
    ({"delay": {"dist": "grid", "values": [1, 1]}}, "uncertainty.delay.values"),
    ({"delay": {"dist": "grid", "mode": "absolute", "values": [1, 2]},
      "period": {"dist": "grid", "mode": "absolute", "values": [0.001, 0.002]}}, "uncertainty.period.dist"),
    ({"delay": {"dist": "normal", "mode": "absolute", "mean": 2.0, "std": 1.0}}, "uncertainty.delay.dist"),
])
def test_a_bad_grid_or_an_unbounded_delay_names_its_field(table, field):
    from jaxhybrid.app import uncertainty as unc_table
    with pytest.raises(ConfigError) as e:
        unc_table.parse(table, scenario.drawable_settings(config.resolve({})), "kinematic")
    assert e.value.field == field, e.value


def test_a_drawn_period_longer_than_the_filters_allow_is_refused_before_compiling():
    from jaxhybrid.app import sweep
    sw = sweep.resolve({"uncertainty": {"period": {"dist": "grid", "mode": "absolute", "values": [0.001, 0.004]}},
                        "sweep": {"draws": 4}})
    with pytest.raises(ConfigError, match="uncertainty.period: draw 1 gives controller.period = 0.004"):
        sweep.check(sw, range(4))
    with pytest.raises(ConfigError) as e:
        sweep.grid_table("delay=0,x")
    assert e.value.field == "--grid"


def test_the_margin_counts_failures_per_grid_value_with_its_bounds():
    from jaxhybrid.sweep import statistics as st
    points = np.array([0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1, 2])  # a grid of 4 values, the last one not run
    flags = np.array([0, 0, 4, 0, 8, 4, 0, 0, 4, 0, 0, 1])
    m = st.margin(points, flags, 4)
    np.testing.assert_array_equal(m["draws"], [4, 4, 4, 0])
    np.testing.assert_array_equal(m["failures"][:3], [0, 1, 4])
    np.testing.assert_array_equal(m["probability"][:3], [0.0, 0.25, 1.0])
    assert np.isnan(m["probability"][3])
    for i, k in enumerate([0, 1, 4]):
        assert (m["ci95_low"][i], m["ci95_high"][i]) == st.wilson_interval(k, 4)
        assert m["upper95"][i] == st.clopper_pearson_upper(k, 4)


@pytest.mark.slow  # the UR5e's realistic sweep program: ~45 s; the cheap siblings are the grid tests below and
# test_a_delay_of_d_periods_applies_the_command_of_d_samples_before
def test_the_realistic_example_holds_contact_at_one_period_of_delay_and_loses_it_at_sixty_four(tmp_path):
    """experiments/ur5e_realistic_sweep.toml on a 6-s horizon, its grid cut to delays of 1 and 64
    periods (2 and 128 ms), 2 robots each: at one period of delay (the example's) every draw is
    ok; at 64 none is; margin.csv and summary.json's margin are the status counts of draws.csv per
    value, and the figure is written."""
    import csv
    import json
    from pathlib import Path
    from jaxhybrid.app import sweep
    ex = Path(__file__).resolve().parents[1] / "experiments" / "ur5e_realistic_sweep.toml"
    sw = sweep.resolve(str(ex), {"integrator": {"duration": 6.0}, "metrics": {"steady_start": 5.0},
                                 "sweep": {"draws": 4}}, sweep.grid_table("delay=1,64"))
    summary = sweep.run(tmp_path / "m", sw, progress=False)
    rows = list(csv.DictReader(open(tmp_path / "m" / "draws.csv")))
    status = {d: [r["status"] for r in rows if float(r["delay"]) == d] for d in (1.0, 64.0)}
    assert status[1.0] == ["ok", "ok"], status
    assert "ok" not in status[64.0], status
    margin = list(csv.DictReader(open(tmp_path / "m" / "margin.csv")))
    assert [(float(r["delay"]), int(r["draws"]), int(r["failures"])) for r in margin] == [(1.0, 2, 0), (64.0, 2, 2)]
    assert json.loads((tmp_path / "m" / "summary.json").read_text())["margin"]["failures"] == [0, 2]
    assert summary["margin"]["delay"] == [1.0, 64.0] and (tmp_path / "m" / "margin.png").stat().st_size > 0


def test_a_relative_grid_on_a_vector_setting_is_counted_by_position():
    """A relative grid of the joint friction (one factor for all joints): the drawn values are the
    factors times the nominal ones, never the grid's numbers; draw i counts at grid value i % G,
    and the table has one column, NAME_relative, as the grid gave it."""
    from jaxhybrid.app.sweep_report import margin_table
    from jaxhybrid.sweep.uncertainty import Distribution
    values = np.broadcast_to(np.array([0.0, 1.0, 2.0])[:, None], (3, 6))
    grid = Distribution("joint_friction", "grid", "relative", (("values", values),))
    index = np.arange(9)
    res = {"index": index, "m.flags": np.array([0, 0, 4, 0, 0, 4, 0, 1, 4]),
           "p.joint_friction": values[index % 3] * np.array([2.0, 2.0, 1.5, 0.5, 0.5, 0.5])}
    m = margin_table(res, grid)
    assert list(m)[:2] == ["joint_friction_relative", "draws"]
    assert m["joint_friction_relative"] == [0.0, 1.0, 2.0] and m["draws"] == [3, 3, 3]
    assert m["failures"] == [0, 1, 3]

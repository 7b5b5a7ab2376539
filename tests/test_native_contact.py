"""MuJoCo's own contact (``plant.contact = "native"``) in the closed loop of the cascade, against
the SPEC §3 spring on the same draw (float64).

The case presses early so that a 3 s horizon suffices: the surface is 2 mm ahead of p(0) (the
approach at ~4 mm/s touches at ~0.47 s) and the task amplitude is 20 mm, so the tool slides
while the normal turns by ~5 deg. Two compiled loops (native, spring).
"""
import copy
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from conftest import run_cached
from jaxhybrid.app import config
from jaxhybrid.loop import cascade as cascade_loop
from jaxhybrid.loop import scenario
from jaxhybrid.robot import kinematics
from jaxhybrid.errors import ConfigError
from jaxhybrid.plants import dynamic
from jaxhybrid.plants import mjx_model, native_stiffness
from jaxhybrid.surface import penetration
from jaxhybrid.robot.model import paper as _paper

PAPER = _paper()

EARLY = {"integrator": {"duration": 3.0, "dtype": "float64"}, "metrics": {"steady_start": 2.0},
         "scenario": {"gap": 0.002, "nominal_gap": 0.002, "task_radius": 0.02}}
MJX = {"plant": {"kind": "mjx"}}
NATIVE = {"plant": {"kind": "mjx", "contact": "native"}}


@pytest.mark.slow  # 50-80 s on 2 cores: kept out of CI's 20-min run, as the native-vs-spring closed loops below
def test_native_closed_loop_presses_with_f_d(x64):
    m, _, rec = run_cached(EARLY, NATIVE)
    assert m["status"] == "ok"
    assert 0.4 < m["t_contact_s"] < 0.6
    assert m["peak_force_err_N"] < 0.6          # t in [2, 3] s, still converging (0.42 N)
    assert abs(rec.f_n[-1] - 10.0) < 0.3
    assert m["peak_xi_m"] < 5e-4
    # the sensor reads MuJoCo's force (no noise): along the estimated normal (nominal = true
    # geometry here) it is f_n, up to the MJX normal's ~3e-6 rad tilt: cos = 1 - 5e-12
    after = rec.t > 1.0
    np.testing.assert_allclose(rec.f_n_meas[after], rec.f_n[after], rtol=1e-11)


@pytest.mark.slow  # ~115 s (two MJX closed loops). The default run's sibling: tests/test_mjx_plant.py's
# test_native_contact_mjx_matches_c (MJX's native contact against MuJoCo C's, per step)
def test_native_and_spring_agree_on_the_normal_force(x64):
    """Same draw, same controller. MuJoCo's soft contact is the spring k_s * depth in statics
    (tests/test_mjx_plant.py); in the loop it differs by its added normal mass (~0.03 kg), the
    one-step sensor lag and the 1e-5 friction floor. Measured: |df_n| <= 0.124 N while the force
    rises (0.5-1.5 s), <= 0.014 N in the last second, tool paths within 1.1e-5 m."""
    m_n, _, rn = run_cached(EARLY, NATIVE)
    m_s, _, rs = run_cached(EARLY, MJX)
    assert m_n["status"] == m_s["status"] == "ok"
    assert m_n["t_contact_s"] == pytest.approx(m_s["t_contact_s"], abs=2e-3)
    df = np.abs(rn.f_n - rs.f_n)
    assert df[rn.t > 0.5].max() < 0.15
    assert df[rn.t > 2.0].max() < 0.03
    assert np.abs(rn.p - rs.p).max() < 3e-5
    assert m_n["peak_force_err_N"] == pytest.approx(m_s["peak_force_err_N"], abs=0.05)
    assert m_n["peak_xi_m"] == pytest.approx(m_s["peak_xi_m"], rel=0.05)


@pytest.mark.slow  # the two MJX closed loops of the test above, with friction
def test_friction_native_and_spring(x64):
    """mu = 0.3 (same compiled loops): MuJoCo's Coulomb cone (sticks below it) against the
    smoothed Coulomb law; the sliding friction feeds back into the normal force through the
    tracking. Measured: |df_n| <= 0.12 N for t > 2 s."""
    mu = {"scenario": {"friction": 0.3}}
    m_n, _, rn = run_cached(EARLY, NATIVE, mu)
    m_s, _, rs = run_cached(EARLY, MJX, mu)
    assert m_n["status"] == m_s["status"] == "ok"
    assert np.abs(rn.f_n - rs.f_n)[rn.t > 2.0].max() < 0.2
    assert m_n["peak_xi_m"] == pytest.approx(m_s["peak_xi_m"], rel=0.2)


def _press(m, q0, axis, f_n, f_t, seconds=1.0):
    """MuJoCo C: push the tool with f_n along the inward normal and f_t along the axis, at the
    contact point (no couple, so the tip cannot roll); gravity off, joint damping to settle.
    Returns the contact's normal force, |friction| and slip speed after ``seconds``."""
    m = copy.deepcopy(m)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
    m.dof_damping[:] = 2.0
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    b, g_srf, r_tip = m.nbody - 1, m.geom("surface").id, m.geom_size[m.geom("tool_tip").id, 0]
    for k in range(int(seconds / m.opt.timestep)):
        mujoco.mj_kinematics(m, d)
        rel = d.geom_xpos[g_srf] - d.site_xpos[0]
        n = rel - (rel @ axis) * axis
        n /= np.linalg.norm(n)
        f = min(1.0, (k + 1) / 300) * (f_n * n + f_t * axis)
        d.xfrc_applied[:] = 0.0
        d.xfrc_applied[b, :3] = f
        d.xfrc_applied[b, 3:] = np.cross(d.site_xpos[0] + r_tip * n - d.xipos[b], f)
        mujoco.mj_step(m, d)
    mujoco.mj_forward(m, d)
    f6 = np.zeros(6)
    mujoco.mj_contactForce(m, d, 0, f6)
    adr = d.contact.efc_address[0]
    return f6[0], np.linalg.norm(f6[1:3]), np.linalg.norm(d.efc_vel[adr + 1:adr + 3])


def test_draw_model_places_the_true_surface_with_its_stiffness(x64):
    """The per-draw MJX model, copied into MuJoCo C: its contact depth is the spring model's
    rho - dist(p, axis) at the tool site, quasi-static pressing gives the draw's k_s, and the
    friction sticks below mu f_n and slides at mu f_n above it."""
    cfg = config.resolve(NATIVE, {"integrator": {"dtype": "float64"}}, {"scenario": {
        "links": [0.3, 0.25, 0.1], "masses": [3.3, 2.0, 2.2, 1.2, 1.1, 0.45], "stiffness": 2e4,
        "stiffness_hat_scale": 0.4, "radius": 0.3, "axis_tilt_deg": [10.0, 5.0], "friction": 0.3}})
    lc, _, draw = scenario.build(cfg)
    tr = draw.truth
    mx = jax.jit(lambda t, m: dynamic.native_model(t, m, lc.dynamics))(tr, cascade_loop.plant(lc).model(jnp.float64))
    mc = mjx_model.configure(dynamic.robot_mujoco(lc.dynamics, "native"), contact="native", integrator="euler",
                             mu=mujoco.mjMINMU)
    mc = mjx_model.to_mujoco(mc, mx)
    g = mc.geom("tool_tip").id
    assert mc.geom_condim[g] == 3 and mc.geom_friction[g, 0] == pytest.approx(0.3)

    d = mujoco.MjData(mc)
    rng = np.random.default_rng(3)
    theta0 = np.asarray(tr.theta0)
    J = np.asarray(jax.jacfwd(functools.partial(kinematics.tool_position, PAPER))(tr.theta0, tr.a_k))
    n0 = np.array(tr.contact.surface.center - kinematics.tool_position(PAPER, tr.theta0, tr.a_k))
    n0 -= (n0 @ np.asarray(tr.contact.surface.axis)) * np.asarray(tr.contact.surface.axis)
    n0 /= np.linalg.norm(n0)
    hits = 0
    for s in np.linspace(0.015, 0.025, 21):  # the surface is 20 mm ahead along n0
        q = theta0 + np.linalg.pinv(J) @ (s * n0) + rng.normal(scale=0.01, size=6)
        d.qpos[:] = q
        mujoco.mj_forward(mc, d)
        depth = float(penetration(tr.contact.surface, kinematics.tool_position(PAPER, jnp.asarray(q), tr.a_k)))
        if d.ncon:
            hits += 1
            assert -d.contact.dist[0] == pytest.approx(depth, abs=1e-12)
        else:
            assert depth < 0
    assert 3 <= hits <= 18
    r = native_stiffness.measure_stiffness(mc, np.asarray(tr.theta0))
    assert r.k_s == pytest.approx(2e4, rel=1e-6)

    axis = np.asarray(tr.contact.surface.axis)
    for f_t in (1.0, 2.5):  # below the cone: sticks, friction = push
        f_n, f_f, slip = _press(mc, theta0, axis, 10.0, f_t)
        assert f_n == pytest.approx(10.0, rel=1e-3) and f_f == pytest.approx(f_t, rel=1e-3)
        assert slip < 1e-4
    for f_t in (3.5, 5.0):  # above it: slides on the cone
        f_n, f_f, slip = _press(mc, theta0, axis, 10.0, f_t)
        assert f_f / f_n == pytest.approx(0.3, rel=1e-4) and slip > 1e-2


@pytest.mark.parametrize("override, message", [
    ({"plant": {"contact": "native"}},
     r"plant.contact = 'native' needs plant.kind = 'mjx'.*got plant.kind = 'kinematic'; allowed: "
     r"plant.contact = 'spring' with any plant.kind, 'native' with plant.kind = 'mjx'"),
    ({"plant": {"kind": "chain", "contact": "native"}}, r"needs plant.kind = 'mjx'.*got plant.kind = 'chain'"),
    ({"plant": {"kind": "mjx", "contact": "mujoco"}},
     r"plant.contact = 'mujoco': unknown option; allowed: one of 'spring', 'native'"),
    ({"plant": {"kind": "mjx", "contact": "native"}, "scenario": {"radius": 0.01}},
     r"scenario.radius = 0.01: with plant.contact = 'native' it must exceed the tool tip sphere's radius"),
])
def test_config_errors(override, message):
    with pytest.raises(ConfigError, match=message):
        config.resolve(override)


def test_config_defaults_and_loop_config():
    cfg = config.resolve(MJX)
    assert cfg["plant"]["contact"] == "spring"
    assert scenario.make_config(cfg).plant_contact == "spring"
    cfg = config.resolve(NATIVE, {"scenario": {"friction": 0.5}})  # any mu: condim-3 cone
    assert scenario.make_config(cfg).plant_contact == "native"
    assert 'contact = "native"' in config.to_toml(cfg)

"""Planes, spheres and cylinders against their closed forms; the task paths and force profiles
against their definitions and finite differences; the closed loop on each surface kind
(float64 for the geometry and the paths).

Closed forms at a point p with n_in the inward normal: the cylinder (axis a through c, radius
rho): d = rho - |(I - a a^T)(p - c)|, n_in = -(I - a a^T)(p - c) / |...|, dn/dp = -(I - a a^T -
n n^T) / dist (curvature 1/dist across the axis, 0 along it); the sphere: d = rho - |p - c|,
dn/dp = -(I - n n^T) / |p - c| (curvature 1/|p - c| in every tangent direction); the plane
through c with normal n: d = (p - c) . n, dn/dp = 0.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SHORT, run_cached

from jaxhybrid.control import task
from jaxhybrid.errors import ConfigError
from jaxhybrid.surface import Cylinder, Surface, inward_normal, penetration, surface_ahead_of

EPS = float(np.finfo(np.float64).eps)
FD_STEP = 1e-6
FD_TOL = 4 * EPS / FD_STEP


def _unit(v):
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("kind", ["cylinder", "sphere", "plane"])
def test_signed_distance_normal_and_curvature_against_closed_forms(kind, x64):
    rng = np.random.default_rng(0)
    c, a, rho = rng.normal(size=3), _unit(rng.normal(size=3)), 0.3
    s = Cylinder(jnp.asarray(c), jnp.asarray(a), jnp.asarray(rho)) if kind == "cylinder" else \
        Surface(jnp.asarray(c), jnp.asarray(a), jnp.asarray(rho), jnp.asarray(a), kind)
    for _ in range(5):
        p = c + rng.normal(size=3) * 0.4
        if kind == "cylinder":
            r = (np.eye(3) - np.outer(a, a)) @ (p - c)
            d, n = rho - np.linalg.norm(r), -_unit(r)
            shape = -(np.eye(3) - np.outer(a, a) - np.outer(n, n)) / np.linalg.norm(r)
        elif kind == "sphere":
            r = p - c
            d, n = rho - np.linalg.norm(r), -_unit(r)
            shape = -(np.eye(3) - np.outer(n, n)) / np.linalg.norm(r)
        else:
            d, n, shape = (p - c) @ a, a, np.zeros((3, 3))
        pj = jnp.asarray(p)
        np.testing.assert_allclose(penetration(s, pj), d, atol=16 * EPS)
        np.testing.assert_allclose(inward_normal(s, pj), n, atol=16 * EPS)
        np.testing.assert_allclose(jax.jacfwd(lambda q: inward_normal(s, q))(pj), shape, atol=1e-12)


@pytest.mark.parametrize("kind", ["cylinder", "sphere", "plane"])
def test_each_surface_is_placed_gap_ahead_along_the_approach(kind, x64):
    """From p(0) along the approach direction, the surface starts at distance gap."""
    approach = (0.0, 0.0, -1.0)
    p0, gap = jnp.asarray([0.4, -0.1, 0.5]), 0.02
    s = surface_ahead_of(kind, p0, jnp.asarray(0.25), jnp.asarray(gap), jnp.zeros(3), jnp.zeros(2), approach,
                         task.tangent_basis(approach)[0])
    # linalg.normalize's 1e-12 regulariser scales the unit direction to the axis by 1 - 5e-13
    tol = 0.5e-12 * (gap + 0.25) + 8 * EPS
    np.testing.assert_allclose(penetration(s, p0), -gap, atol=tol)
    np.testing.assert_allclose(penetration(s, p0 + gap * jnp.asarray(approach)), 0.0, atol=tol)
    np.testing.assert_allclose(inward_normal(s, p0), approach, atol=8 * EPS)


def test_task_paths_are_smooth_and_pass_where_they_say(x64):
    """Raster: through every corner at its knot time, straight between; waypoints: through each
    point, at rest at both ends; every path's p_d_dot is the derivative of p_d (central
    differences), and the Lissajous is the paper's for approach +x."""
    p0 = jnp.asarray([0.3, 0.0, 0.04])
    approach = (1.0, 0.0, 0.0)
    t1, t2 = map(np.asarray, task.tangent_basis(approach))
    np.testing.assert_array_equal(t1, [0, 1, 0])
    np.testing.assert_array_equal(t2, [0, 0, 1])
    pts = task.raster_points(0.2, 0.02, 3)
    knots, P, V = task.hermite_knots(pts, 0.02, corners_at_rest=True)
    raster = task.TaskSpec(path="raster", knots=knots, points=P, velocities=V)
    for tk, (u, v) in zip(knots, P):
        pd, pdd = task.reference(raster, p0, jnp.asarray(tk), 0.1, 0.6, approach)
        np.testing.assert_allclose(pd, p0 + u * t1 + v * t2, atol=1e-15)
        np.testing.assert_allclose(pdd, 0.0, atol=1e-15)  # at rest at every corner
    pd, _ = task.reference(raster, p0, jnp.asarray(3.7), 0.1, 0.6, approach)  # on the first line
    assert float(pd[2]) == pytest.approx(float(p0[2]), abs=1e-15)
    wk, wP, wV = task.hermite_knots([(0.0, 0.0), (0.05, 0.0), (0.05, 0.05), (0.0, 0.02)], 0.01, False)
    way = task.TaskSpec(path="waypoints", knots=wk, points=wP, velocities=wV)
    for tk, (u, v) in zip(wk, wP):
        np.testing.assert_allclose(task.reference(way, p0, jnp.asarray(tk), 0.1, 0.6, approach)[0],
                                   p0 + u * t1 + v * t2, atol=1e-15)
    circle = task.TaskSpec(path="circle", start=1.0)
    liss = task.TaskSpec()
    for spec in (raster, way, circle, liss):
        for t in np.linspace(0.3, 30.0, 23):
            f = lambda s: task.reference(spec, p0, jnp.asarray(s), 0.1, 0.6, approach)
            fd = (f(t + FD_STEP)[0] - f(t - FD_STEP)[0]) / (2 * FD_STEP)
            np.testing.assert_allclose(f(t)[1], fd, atol=FD_TOL)
    t = jnp.asarray(2.3)
    pd, _ = task.reference(liss, p0, t, 0.1, 0.6, approach)
    np.testing.assert_allclose(pd, p0 + jnp.stack([0.0, 0.1 * jnp.cos(1.2 * t), 0.1 * jnp.sin(0.6 * t)]), atol=1e-15)


def test_the_smooth_start_leaves_the_tool_at_rest_and_joins_the_path_c2(x64):
    """Issue 31: with the smooth start the desired position equals p(0) at t = 0 with zero rate
    and acceleration, its rate is the derivative of the position and its acceleration is
    continuous (central differences of the analytic rate, at the two ends of the blend too), and
    from blend_time on it is the path itself. The Lissajous (its p_path(0) is r from p(0)) and a
    circle (at rest at p(0) but moving at r w from t = 0)."""
    import jax
    p0 = jnp.asarray([0.3, 0.0, 0.04])
    T = 2.0
    for path in ("lissajous", "circle"):
        smooth, step = task.TaskSpec(path=path, blend=T), task.TaskSpec(path=path)
        ref = lambda spec, s: task.reference(spec, p0, jnp.asarray(s, jnp.float64), 0.1, 0.6)
        pd, vd = ref(smooth, 0.0)
        np.testing.assert_array_equal(pd, p0)
        np.testing.assert_array_equal(vd, 0.0)
        acc = jax.jacfwd(lambda s: ref(smooth, s)[1])  # d(p_d_dot)/dt, analytic
        jerk = jax.jacfwd(acc)
        np.testing.assert_allclose(acc(jnp.asarray(1e-9)), 0.0, atol=1e-9)  # a(0+) = 0: b' = b'' = 0 there
        for t in np.linspace(0.05, 3.95, 28):  # away from the blend's ends (T = 2 is not a sample)
            fd_v = (ref(smooth, t + FD_STEP)[0] - ref(smooth, t - FD_STEP)[0]) / (2 * FD_STEP)
            np.testing.assert_allclose(ref(smooth, t)[1], fd_v, atol=FD_TOL)
            fd_a = (ref(smooth, t + FD_STEP)[1] - ref(smooth, t - FD_STEP)[1]) / (2 * FD_STEP)
            np.testing.assert_allclose(acc(jnp.asarray(t)), fd_a, atol=FD_TOL)
        # C2 at the blend's end: the jerk jumps there (the quintic's third derivative is not 0 at
        # s = 1), the acceleration does not: across +-d it moves by at most d times the jerk on
        # either side (plus round-off)
        d = 1e-6
        bound = d * (np.abs(jerk(jnp.asarray(T - d))) + np.abs(jerk(jnp.asarray(T + d)))) + 1e-12
        assert np.all(np.abs(acc(jnp.asarray(T + d)) - acc(jnp.asarray(T - d))) <= bound)
        for t in (T, 2.5, 7.0):
            np.testing.assert_allclose(ref(smooth, t)[0], ref(step, t)[0], atol=1e-15)
            np.testing.assert_allclose(ref(smooth, t)[1], ref(step, t)[1], atol=1e-15)
    # the step start: the Lissajous begins r = 0.1 m from p(0)
    assert float(jnp.linalg.norm(ref(task.TaskSpec(), 0.0)[0] - p0)) == pytest.approx(0.1)


def test_force_profiles(x64):
    ramp = task.TaskSpec(force="ramp", force_initial=2.0, ramp_start=1.0, ramp_time=4.0)
    steps = task.TaskSpec(force="steps", steps=((3.0, 15.0), (6.0, 5.0)))
    f = lambda spec, t: task.desired_force(spec, jnp.asarray(10.0), jnp.asarray(t))
    assert float(f(ramp, 0.5)[0]) == 2.0 and float(f(ramp, 5.0)[0]) == 10.0 and float(f(ramp, 3.0)[0]) == 6.0
    for t in (1.5, 3.0, 4.2):
        fd = (f(ramp, t + FD_STEP)[0] - f(ramp, t - FD_STEP)[0]) / (2 * FD_STEP)
        np.testing.assert_allclose(f(ramp, t)[1], fd, atol=FD_TOL * 10)
    assert [float(f(steps, t)[0]) for t in (1.0, 3.0, 5.9, 7.0)] == [10.0, 15.0, 15.0, 5.0]


def test_task_and_surface_settings_are_checked():
    from jaxhybrid.app import config
    with pytest.raises(ConfigError, match="task.points: task.path = 'waypoints' needs the points"):
        config.resolve({"task": {"path": "waypoints"}})
    with pytest.raises(ConfigError, match=r"task.steps = .*the times must increase"):
        config.resolve({"task": {"force": "steps", "steps": [[5.0, 12.0], [2.0, 12.0]]}})
    with pytest.raises(ConfigError, match="task.force_initial = 0.01: must exceed controller.contact_threshold"):
        config.resolve({"task": {"force": "ramp", "force_initial": 0.01}})
    with pytest.raises(ConfigError, match=r"task.points = \[\[0.1\]\]: not a non-empty list of \[a, b\] number pairs"):
        config.resolve({"task": {"path": "waypoints", "points": [[0.1]]}})
    with pytest.raises(ConfigError, match="surface.kind = 'cube': unknown option"):
        config.resolve({"surface": {"kind": "cube"}})
    with pytest.raises(ConfigError, match="the cylinder's axis lies within 6 deg of scenario.approach"):
        config.resolve({"scenario": {"approach": [0.0, 1.0, 0.0]}})
    with pytest.raises(ConfigError, match="scenario.radius = 0.005: with plant.contact = 'native' it must exceed"):
        config.resolve({"surface": {"kind": "sphere"}, "plant": {"kind": "mjx", "contact": "native"},
                        "scenario": {"radius": 0.005, "nominal_radius": 0.005}})


@pytest.mark.parametrize("kind", ["plane", "sphere"])
def test_xi_decays_at_rate_Kp_on_planes_and_spheres_with_exact_kinematics(kind):
    """As for the cylinder (test_closed_loop): with exact kinematics and geometry, xi_dot = -K_p xi,
    so |xi| shrinks like exp(-K_p t) over 0.1 s. The sphere's frame turns with p, so its window
    starts at contact (the contact transient); the plane's frame never turns, so its xi is already
    at the rounding floor at contact and the window starts at t = 0, from the Lissajous' start
    offset |p_d(0) - p(0)| = task_radius, which lies in the plane."""
    # a 1-m sphere: the Lissajous' 0.1-m start offset would carry the tool off a 0.25-m one
    # (sagitta r^2 / 2 rho = 20 mm, as much as the gap) before the 8-s horizon's contact
    size = {"radius": 1.0, "nominal_radius": 1.0} if kind == "sphere" else {}
    start = {"task": {"start": "step"}} if kind == "plane" else {}  # the plane's window starts at the step
    m, _, rec = run_cached(SHORT, {"surface": {"kind": kind}, "scenario": {"links_hat_scale": 1.0, **size},
                                   "gains": {"Gamma_p": 0.0}}, start)
    assert m["status"] == "ok"
    xi = np.linalg.norm(rec.xi, axis=1)
    t_c = 0.0 if kind == "plane" else rec.t[np.argmax(rec.in_contact)]
    i0, i1 = np.searchsorted(rec.t, t_c), np.searchsorted(rec.t, t_c + 0.10)
    assert xi[i0] > 5 * xi[i1]
    rate = -np.log(xi[i1] / xi[i0]) / (rec.t[i1] - rec.t[i0])
    assert 18.0 < rate < 22.0  # K_p = 20 /s


def test_the_metrics_norm_has_a_zero_derivative_at_zero_and_sqrts_value(x64):
    """The tuner differentiates |xi|^2 through metrics.norm: at an exact zero error (a symmetric
    approach) the derivative is 0, not sqrt's 0 * inf; elsewhere it is v / |v|."""
    from jaxhybrid.loop.metrics import norm
    np.testing.assert_array_equal(jax.grad(lambda v: norm(v) ** 2)(jnp.zeros(3)), 0.0)
    v = jnp.asarray([0.3, -0.4, 1.2])
    assert float(norm(v)) == float(jnp.sqrt(jnp.sum(v ** 2)))
    np.testing.assert_allclose(jax.grad(norm)(v), v / 1.3, rtol=4 * EPS)


@pytest.mark.parametrize("robot,kind", [("paper", "plane"), ("paper", "sphere"), ("ur5e", "sphere")])
def test_native_surface_of_each_kind_is_the_spring_surface_in_mujoco_c(robot, kind, x64):
    """MuJoCo's own contact on a sphere and on a plane (plants.dynamic.native_model, on the
    paper's arm and on the UR5e's own MJCF): the draw's MJX model carried back to MuJoCo C has,
    at theta0 pressed 2 mm in, the contact distance -d of the spring model's penetration d of
    the tool site (the tip sphere's radius accounted for), and quasi-static pressing measures the
    draw's k_s (the static relation of mjx_model.configure, exact to the settling tolerance)."""
    import mujoco
    from jaxhybrid.app import config
    from jaxhybrid.loop import scenario
    from jaxhybrid.plants import dynamic, mjx_model, native_stiffness
    cfg = config.resolve({"robot": {"model": robot}, "surface": {"kind": kind},
                          "plant": {"kind": "mjx", "contact": "native"}, "integrator": {"dtype": "float64"},
                          "scenario": {"gap": -0.002, "nominal_gap": -0.002, "stiffness": 2e4}})
    lc, _, draw = scenario.build(cfg)
    mx = dynamic.mjx_base("float64", "euler", 1e-3, "native", lc.dynamics, kind)
    m_draw = dynamic.native_model(draw.truth, mx, lc.dynamics)
    c_model = dynamic.robot_mujoco(lc.dynamics, "native", kind)
    base = mjx_model.configure(c_model, contact="native", integrator="euler", mu=mujoco.mjMINMU)
    mc = mjx_model.to_mujoco(base, m_draw)
    d = mujoco.MjData(mc)
    d.qpos[:] = np.asarray(draw.truth.theta0)
    mujoco.mj_forward(mc, d)
    p0 = d.site_xpos[mujoco.mj_name2id(mc, mujoco.mjtObj.mjOBJ_SITE, "tool")]
    depth = float(penetration(draw.truth.contact.surface, p0))
    assert d.ncon == 1 and depth == pytest.approx(0.002, abs=1e-9)
    assert abs(-d.contact.dist[0] - depth) < 1e-12
    r = native_stiffness.measure_stiffness(mc, np.asarray(draw.truth.theta0))
    assert abs(r.k_s / 2e4 - 1.0) < 1e-6, r

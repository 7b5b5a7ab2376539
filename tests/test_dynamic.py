"""The dynamic controller (paper §5) against MuJoCo C, the Christoffel identities and the
Slotine-Li Lyapunov function on the pure-JAX plant (float64).

Every comparison runs one jitted, vmapped program over a fixed batch (len(CASES) x N_STATES
states), so each function compiles once. The MuJoCo models have random link lengths and
randomly scaled masses; the "generic" ones also get random COMs, principal frames, inertias
and armatures, so that every one of the 66 columns of Y_d is exercised (the mjcf arm's own
inertias are diagonal in the body frames and its COMs lie on the link axes).
"""
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxhybrid.robot import kinematics as K
from jaxhybrid.control import dynamic as D
from jaxhybrid.robot.mjcf import LINK_MASSES, arm_mjcf
from jaxhybrid.plants import arm, chain
from jaxhybrid.robot.model import paper as _paper

PAPER = _paper()

# float64 eps x cond(M) (<= 120 here) x the ~40 roundings of a 6-body recursion (as tests/test_chain.py)
TOL = 1e-12
EPS, EPS32 = float(np.finfo(np.float64).eps), float(np.finfo(np.float32).eps)
N_STATES = 6
# (link lengths, mass scale, generic inertials)
CASES = [(np.array([0.2794, 0.2286, 0.0923]), 1.0, False),
         (np.round(np.random.default_rng(11).uniform(0.1, 0.4, 3), 4), 1.7, False),
         (np.round(np.random.default_rng(12).uniform(0.1, 0.4, 3), 4), 0.6, True)]


@pytest.fixture(autouse=True)
def _float64(x64):
    yield


def _unit(v):
    return v / np.linalg.norm(v)


def _mujoco_model(links, mass_scale, generic, seed=0):
    """The mjcf arm, recompiled through MjSpec with the masses (and inertias) scaled and, if
    ``generic``, random COMs, principal frames, inertias and armatures (MjSpec, not edits of
    the compiled model: MuJoCo skips the inertial offset of bodies it compiled as
    ``body_sameframe``)."""
    spec = mujoco.MjSpec.from_string(arm_mjcf(links))
    scale = mass_scale * np.random.default_rng(seed).uniform(0.7, 1.3, 6)
    rng = np.random.default_rng(seed + 1)
    for i in range(6):
        body, joint = spec.body(f"link{i + 1}"), spec.joint(f"joint{i + 1}")
        body.mass = body.mass * scale[i]
        body.inertia = np.asarray(body.inertia) * scale[i]
        if generic:
            body.ipos = np.asarray(body.ipos) + rng.uniform(-0.03, 0.03, 3)
            body.iquat = _unit(rng.normal(size=4))
            second_moments = body.mass * rng.uniform(2e-4, 5e-3, 3)  # any such is physical
            body.inertia = second_moments.sum() - second_moments
            joint.armature = rng.uniform(0.005, 0.02)
    m = spec.compile()
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    return m


def _model_parameters(m):
    """a_d read from a compiled MuJoCo model (an independent path to the (66,) layout)."""
    out = []
    for b in range(1, 7):
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.body_iquat[b])
        R = R.reshape(3, 3)
        I_com = R @ np.diag(m.body_inertia[b]) @ R.T
        out.append(np.r_[D.body_parameters(m.body_mass[b], m.body_ipos[b], I_com),
                         m.dof_armature[b - 1]])
    return np.concatenate(out)


def _close(ours, ref, name, tol=TOL):
    """max |ours - ref| <= tol max(|ref|, 1), per state (relative to the state's scale)."""
    ours, ref = np.asarray(ours), np.asarray(ref)
    assert ours.shape == ref.shape, (name, ours.shape, ref.shape)
    axes = tuple(range(1, ref.ndim))
    err = np.abs(ours - ref).max(axis=axes) / np.maximum(np.abs(ref).max(axis=axes), 1.0)
    assert np.all(err <= tol), f"{name}: max scaled error {err.max():.3e}"


@functools.lru_cache(maxsize=None)
def _states():
    """Random states on every case with MuJoCo's references; stacked over cases."""
    rng = np.random.default_rng(5)
    rows = {k: [] for k in ("q", "qd", "qdd", "links", "a_d", "gravity", "xmat", "xpos", "inverse",
                            "bias", "gravity_bias", "M", "jacp")}
    for c, (links, scale, generic) in enumerate(CASES):
        m = _mujoco_model(links, scale, generic, seed=c)
        d = mujoco.MjData(m)
        a_d = _model_parameters(m)
        for _ in range(N_STATES):
            q = rng.uniform(-np.pi, np.pi, 6)
            qd = rng.normal(size=6) * 2.0
            qdd = rng.normal(size=6) * 5.0
            d.qpos[:], d.qvel[:] = q, 0.0
            mujoco.mj_forward(m, d)
            rows["gravity_bias"].append(d.qfrc_bias.copy())
            d.qvel[:] = qd
            mujoco.mj_forward(m, d)
            rows["bias"].append(d.qfrc_bias.copy())
            M = np.zeros((6, 6))
            mujoco.mj_fullM(m, d, M)
            rows["M"].append(M)
            jacp = np.zeros((3, 6))
            mujoco.mj_jacSite(m, d, jacp, None, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool"))
            rows["jacp"].append(jacp)
            rows["xmat"].append(d.xmat[1:].reshape(6, 3, 3).copy())
            rows["xpos"].append(d.xpos[1:].copy())
            d.qacc[:] = qdd
            mujoco.mj_inverse(m, d)
            rows["inverse"].append(d.qfrc_inverse.copy())
            for k, v in (("q", q), ("qd", qd), ("qdd", qdd), ("links", links), ("a_d", a_d),
                         ("gravity", m.opt.gravity.copy())):
                rows[k].append(v)
    return {k: np.stack(v) for k, v in rows.items()}


# one compiled program per function, shared by the tests
_link_frames = jax.jit(jax.vmap(functools.partial(K.link_frames, PAPER)))
_regressor = jax.jit(jax.vmap(functools.partial(D.slotine_li_regressor, PAPER)))


@jax.jit
@jax.vmap
def _inertia_and_coriolis(q, qd, a_k, a_d):
    """M, C and M_dot (along qd) from Y_d a_d with gravity 0. Y_d is linear in (qd_r, qdd_r), so
    column j of M is Y_d(q, qd, 0, e_j) a_d and of C is Y_d(q, qd, e_j, 0) a_d; a jvp in q along
    qd gives M_dot. (Evaluating the 12 columns under one vmap compiles ~2x faster than
    jacfwd in qdd_r, qd_r plus a jvp of that.)"""
    eye, zero = jnp.eye(6, dtype=q.dtype), jnp.zeros((6, 6), q.dtype)
    column = lambda v, A: jax.jvp(lambda q_: D.slotine_li_regressor(PAPER, q_, qd, v, A, a_k, (0.0, 0.0, 0.0)) @ a_d,
                                  (q,), (qd,))
    cols, cols_dot = jax.vmap(column)(jnp.concatenate([zero, eye]), jnp.concatenate([eye, zero]))
    return cols[:6].T, cols[6:].T, cols_dot[:6].T


@jax.jit
@jax.vmap
def _static(q, f, a_k):
    Jp = K.geometric_jacobian(PAPER, q, a_k)[0][:3]
    return D.static_regressor(q, f, PAPER) @ a_k, D.static_regressor(q, f, PAPER, a_k) @ a_k, Jp.T @ f


def test_link_frames_match_mujoco_bodies():
    s = _states()
    R, o = _link_frames(jnp.asarray(s["q"]), jnp.asarray(s["links"]))
    _close(R, s["xmat"], "xmat", 1e-12)
    _close(o, s["xpos"], "xpos", 1e-12)


def _arm_parameters(links, masses=LINK_MASSES):
    """a_d of the mjcf arm (plants.arm.parameters_of, the scenario's a_hat_d(0) builder)."""
    return np.asarray(arm.parameters_of(arm.paper(), jnp.asarray(links, jnp.float64), jnp.asarray(masses, jnp.float64)))


def test_arm_parameters_match_the_compiled_mjcf_model():
    for links, scale, _ in CASES[:2]:
        m = _mujoco_model(links, scale, generic=False)
        masses = m.body_mass[1:].copy()
        ours = _arm_parameters(links, masses)
        np.testing.assert_allclose(ours, _model_parameters(m), rtol=1e-12, atol=1e-15)
        assert ours.shape == (D.N_D,)
    # the unscaled arm: the mjcf masses and armature
    np.testing.assert_allclose(_arm_parameters(CASES[0][0])[::D.N_BODY], LINK_MASSES)


def test_regressor_reproduces_mujoco_inverse_dynamics_and_bias():
    """Y_d(q, qd, qd, qdd) a_d = qfrc_inverse, and Y_d(q, qd, qd, 0) a_d = qfrc_bias."""
    s = _states()
    args = [jnp.asarray(s[k]) for k in ("q", "qd", "qd", "qdd", "links", "gravity")]
    a_d = s["a_d"]
    Y = np.asarray(_regressor(*args))
    assert Y.shape == (len(a_d), 6, D.N_D)
    _close(np.einsum("bij,bj->bi", Y, a_d), s["inverse"], "qfrc_inverse")
    args[3] = jnp.zeros_like(args[3])
    Y0 = np.asarray(_regressor(*args))
    _close(np.einsum("bij,bj->bi", Y0, a_d), s["bias"], "qfrc_bias")
    # block structure: joint i feels no parameter of a body before it
    for i in range(6):
        assert not np.any(Y[:, i, :D.N_BODY * i])


def test_regressor_in_float32_matches_float64():
    s = _states()
    args = [jnp.asarray(s[k]) for k in ("q", "qd", "qd", "qdd", "links", "gravity")]
    Y64 = np.asarray(_regressor(*args))
    Y32 = _regressor(*[a.astype(jnp.float32) for a in args])
    assert Y32.dtype == jnp.float32
    _close(np.einsum("bij,bj->bi", np.asarray(Y32, float), s["a_d"]),
           np.einsum("bij,bj->bi", Y64, s["a_d"]), "float32", 16 * EPS32)  # a few ulp of a 6-body sum


def test_regressor_gives_mujoco_inertia_and_christoffel_coriolis():
    """M from Y_d equals mj_fullM; M_dot - 2C is skew; C(q, qd) qd is MuJoCo's bias without
    gravity. C is the Christoffel matrix: its bilinear form C(q, x) y is symmetric in (x, y),
    and a symmetric form is fixed by its quadratic form C(q, v) v = c(v), MuJoCo's."""
    s = _states()
    M, C, M_dot = map(np.asarray, _inertia_and_coriolis(
        *(jnp.asarray(s[k]) for k in ("q", "qd", "links", "a_d"))))
    _close(M, s["M"], "M")
    N = M_dot - 2.0 * C
    _close(N + np.swapaxes(N, 1, 2), np.zeros_like(N), "M_dot - 2C + (M_dot - 2C)^T")
    x = np.random.default_rng(9).normal(size=(len(N), 6))
    _close(np.einsum("bi,bij,bj->b", x, N, x)[:, None], np.zeros((len(N), 1)), "x^T (M_dot - 2C) x")
    assert np.abs(N).max() > 1e-3  # the identity is not trivially satisfied
    _close(np.einsum("bij,bj->bi", C, s["qd"]), s["bias"] - s["gravity_bias"], "C qd")
    # symmetry of the Coriolis form, through the same compiled regressor (gravity 0)
    y = np.random.default_rng(10).normal(size=(len(N), 6))
    q, links, zero = jnp.asarray(s["q"]), jnp.asarray(s["links"]), jnp.zeros((len(N), 6))
    no_g = jnp.zeros((len(N), 3))
    B_xy = np.einsum("bij,bj->bi", _regressor(q, jnp.asarray(x), jnp.asarray(y), zero, links, no_g), s["a_d"])
    B_yx = np.einsum("bij,bj->bi", _regressor(q, jnp.asarray(y), jnp.asarray(x), zero, links, no_g), s["a_d"])
    _close(B_xy, B_yx, "C(q, x) y = C(q, y) x")
    assert np.abs(B_xy).max() > 1e-2


def test_static_regressor_matches_mujoco_site_jacobian():
    s = _states()
    f = np.random.default_rng(4).normal(size=(len(s["q"]), 3)) * 10.0
    ys_ones, ys_at_ak, jtf = map(np.asarray, _static(jnp.asarray(s["q"]), jnp.asarray(f),
                                                     jnp.asarray(s["links"])))
    ref = np.einsum("bji,bj->bi", s["jacp"], f)
    _close(ys_ones, ref, "Y_s a_k")
    _close(ys_at_ak, ref, "Y_s(a_k) a_k")
    _close(jtf, ref, "J_p^T f")


# --------------------------------------------------------------------------------------------
# Slotine-Li on the pure-JAX plant (true parameters), no contact

LINKS = np.array([0.2794, 0.2286, 0.0923])
PLANT = chain.chain_from_mujoco(mujoco.MjModel.from_xml_string(arm_mjcf(LINKS)), np.float64)
A_TRUE = _model_parameters(mujoco.MjModel.from_xml_string(arm_mjcf(LINKS)))  # read back from MuJoCo
LAMBDA = 5.0
K_D = np.full(6, 2.0)
H = 5e-4       # RK4 step [s]
N_STEPS = 3000  # 1.5 s
TH0 = K.THETA0_PAPER
AMP = np.array([0.3, 0.25, 0.3, 0.4, 0.3, 0.5])
OMEGA = np.array([2.0, 1.5, 2.5, 3.0, 2.0, 3.5])
PHASE = np.array([0.0, 1.0, 2.0, 0.5, 1.5, 2.5])


def _desired(t):
    arg = OMEGA * t + PHASE
    return TH0 + AMP * jnp.sin(arg), AMP * OMEGA * jnp.cos(arg), -AMP * OMEGA**2 * jnp.sin(arg)


def _reference(t, q, qd):
    q_d, qd_d, qdd_d = _desired(t)
    qr_dot = qd_d - LAMBDA * (q - q_d)
    qr_ddot = qdd_d - LAMBDA * (qd - qd_d)
    return qr_dot, qr_ddot, qd - qr_dot, q - q_d


def _rates(t, x, Gamma):
    q, qd, a_hat = x
    qr_dot, qr_ddot, sigma, _ = _reference(t, q, qd)
    Y = D.slotine_li_regressor(PAPER, q, qd, qr_dot, qr_ddot, jnp.asarray(LINKS))
    tau = D.torque(Y, a_hat, K_D, sigma, jnp.zeros((6, 3)), jnp.zeros(3))
    qdd = chain.forward_dynamics(PLANT, q, qd, tau)
    return (qd, qdd, D.dynamic_rate(Gamma, Y, sigma)), sigma @ (K_D * sigma)


def _lyapunov(t, x, Gamma_inv):
    q, qd, a_hat = x
    sigma = _reference(t, q, qd)[2]
    a_tilde = a_hat - A_TRUE
    return 0.5 * sigma @ chain.mass_matrix(PLANT, q) @ sigma + 0.5 * a_tilde @ (Gamma_inv * a_tilde)


@jax.jit
def _simulate(x0, Gamma, Gamma_inv):
    """RK4 of the continuous closed loop (q, qd, a_hat) plus the dissipation D = int s^T K_d s.
    Per step: V, D, dV/dt along the vector field (jvp), sigma^T K_d sigma and |e|. The four
    RK4 stages are an inner scan, so the vector field compiles once."""
    axpy = lambda x, k, h: jax.tree_util.tree_map(lambda a, b: a + h * b, x, k)
    nodes = jnp.array([0.0, 0.5, 0.5, 1.0])
    weights = jnp.array([1.0, 2.0, 2.0, 1.0]) / 6.0

    def step(carry, t):
        x, diss = carry

        def stage(acc, cw):
            dx, dd, k = acc
            c, w = cw
            k_new, p = _rates(t + c * H, axpy(x, k, c * H), Gamma)
            return (axpy(dx, k_new, w), dd + w * p, k_new), k_new

        zero = jax.tree_util.tree_map(jnp.zeros_like, x)
        (dx, dd, _), ks = jax.lax.scan(stage, (zero, jnp.zeros(()), zero), (nodes, weights))
        k1 = jax.tree_util.tree_map(lambda a: a[0], ks)
        V, dV = jax.jvp(lambda tt, xx: _lyapunov(tt, xx, Gamma_inv), (t, x), (jnp.ones_like(t), k1))
        _, _, sigma, e = _reference(t, x[0], x[1])
        out = (V, diss, dV, sigma @ (K_D * sigma), jnp.linalg.norm(e), x[2])
        return (axpy(x, dx, H), diss + H * dd), out

    times = H * jnp.arange(N_STEPS + 1, dtype=jnp.float64)
    return jax.lax.scan(step, (x0, jnp.zeros(())), times)[1]


def _initial_state(a_hat0):
    q_d0 = np.asarray(_desired(0.0)[0])
    q0 = q_d0 + np.array([0.1, -0.08, 0.12, -0.1, 0.15, -0.2])
    return (jnp.asarray(q0), jnp.zeros(6), jnp.asarray(a_hat0))


def test_slotine_li_lyapunov_function_decreases_at_rate_sigma_K_sigma():
    """Adaptive (44) from a wrong estimate: dV_d/dt = -sigma^T K_d sigma exactly along the vector
    field (checked by jvp at every step, to round-off of sigma^T K_d sigma), so V_d is
    decreasing and V_d(t) + int_0^t sigma^T K_d sigma = V_d(0) to RK4's global error
    (_check_lyapunov); e = q - q_d then obeys e_dot = -Lambda e + sigma (_check_tracking)."""
    rng = np.random.default_rng(2)
    a_hat0 = A_TRUE * rng.uniform(0.5, 1.5, D.N_D) + 0.01 * rng.normal(size=D.N_D)
    Gamma = 2.0 * np.maximum(np.abs(A_TRUE), 0.01) ** 2
    V, diss, dV, power, err, a_hat = map(np.asarray, _simulate(
        _initial_state(a_hat0), jnp.asarray(Gamma), jnp.asarray(1.0 / Gamma)))
    assert np.all(np.isfinite(V))
    _check_lyapunov(V, diss, dV, power)
    a_tilde = a_hat - A_TRUE
    _check_tracking(V - 0.5 * np.sum(a_tilde * a_tilde / Gamma, axis=1), err)
    assert np.abs(a_hat[-1] - a_hat0).max() > 0.1  # the adaptation did act


def test_exact_parameters_track_and_the_error_decays():
    """Exact a_d and no adaptation (Gamma_d = 0): V_d = sigma^T M sigma / 2 decays as above,
    sigma -> 0 exponentially, hence e = q - q_d -> 0."""
    V, diss, dV, power, err, _ = map(np.asarray, _simulate(
        _initial_state(A_TRUE), jnp.zeros(D.N_D), jnp.zeros(D.N_D)))
    _check_lyapunov(V, diss, dV, power)
    _check_tracking(V, err)
    # sigma^T K_d sigma >= (2 K_d / lambda_max(M)) V_d: V_d(T) <= V_d(0) exp(-2 K_d T / lambda_max),
    # lambda_max(M) from MuJoCo C along the desired path (0.53 kg m^2: the bound is 1.3e-5)
    m = mujoco.MjModel.from_xml_string(arm_mjcf(LINKS))
    d, M, lam_max = mujoco.MjData(m), np.zeros((6, 6)), 0.0
    for t in np.linspace(0.0, H * N_STEPS, 151):
        d.qpos[:] = np.asarray(_desired(t)[0])
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, M)
        lam_max = max(lam_max, np.linalg.eigvalsh(M)[-1])
    assert V[-1] <= V[0] * np.exp(-2 * K_D.min() * H * N_STEPS / lam_max), (V[-1] / V[0], lam_max)


# lambda_min(M) >= the joints' armature (M = rigid-body part, positive semi-definite, + armature I)
ARMATURE = 0.01


def _check_lyapunov(V, diss, dV, power):
    # the jvp identity to 64 ulp of its terms' scale
    assert np.abs(dV + power).max() <= 64 * EPS * max(np.abs(power).max(), 1.0), np.abs(dV + power).max()
    # strictly decreasing: a step removes h P >= h (2 K_d / lambda_max(M)) V_sigma ~ 4e-3 V_sigma, far
    # more than RK4's local error (h lam)^5 / 120 V_sigma ~ 1e-7 V_sigma, lam = K_d / lambda_min(M) <= 200 /s
    assert np.diff(V).max() < 0.0, np.diff(V).max() / V[0]
    # RK4's global error on a mode decaying at lam: sum of (h lam)^5 / 60 V_k over ~1 / (2 h lam) steps
    lam = K_D.max() / ARMATURE
    assert np.abs(V + diss - V[0]).max() <= (H * lam) ** 4 / 120 * V[0], np.abs(V + diss - V[0]).max() / V[0]


def _check_tracking(V_sigma, err):
    """|e(T)| <= |e(0)| exp(-Lambda T) + int exp(-Lambda (T - s)) |sigma(s)| ds, |sigma| <= sqrt(2 V_sigma
    / lambda_min(M)): the joint error is driven by sigma alone (theta_r_dot = theta_d_dot - Lambda e)."""
    t = H * np.arange(len(err))
    sigma_max = np.sqrt(np.maximum(2.0 * V_sigma / ARMATURE, 0.0))
    bound = err[0] * np.exp(-LAMBDA * t[-1]) + np.trapezoid(np.exp(-LAMBDA * (t[-1] - t)) * sigma_max, t)
    assert err[-1] <= bound, (err[-1], bound)
    assert bound < 0.5 * err[0]  # the bound itself says the error decayed (0.32 and 0.013 of err(0) here)

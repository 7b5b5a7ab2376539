"""The controller's laws against the paper's identities (float64, algebraic, no rollout)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxhybrid.control import force, frame, hybrid, ik, pose
from jaxhybrid.robot.linalg import cholesky_solve, min_singular_value, skew, spd_solve
from jaxhybrid.surface import Cylinder, Surface, constraint_frame, inward_normal

EPS = float(np.finfo(np.float64).eps)  # 2.2e-16


def _rot(rng):
    A = rng.normal(size=(3, 3))
    Q, R = np.linalg.qr(A)
    return Q * np.sign(np.diag(R)) * (1 if np.linalg.det(Q * np.sign(np.diag(R))) > 0 else -1)


def _random_case(seed):
    rng = np.random.default_rng(seed)
    R = _rot(rng)
    assert np.linalg.det(R) > 0
    return (jnp.asarray(R), jnp.asarray(rng.normal(size=3)), rng)


@pytest.mark.parametrize("seed", range(5))
def test_orientation_term_gives_xi_dot_equal_minus_Kp_xi(x64, seed):
    """Exact kinematics (p_dot = v_h), exact frame: xi = S_p R_bs^T e_p obeys xi_dot = -K_p xi
    with c_p (eq. 31); the classical law (19)-(20) leaves exactly the frame-rotation term
    xi_dot + K_p xi = S_p (R Q(w))^T e_p = -S_p Q(w) R^T e_p."""
    R, w, rng = _random_case(seed)
    p, p_d, p_d_dot = (jnp.asarray(rng.normal(size=3)) for _ in range(3))
    Kp = 20.0 * jnp.ones(3)
    Sp = hybrid.S_P.astype(R.dtype)
    xi = lambda R_, p_, pd_: Sp * (R_.T @ (pd_ - p_))
    for terms in (True, False):
        v_p, e_p = pose.position_law(Kp, p_d, p_d_dot, p)
        v_h = hybrid.hybrid_velocity(R, w, v_p, 0.3, e_p, jnp.zeros(3), 1e-4, orientation_terms=terms)
        _, xi_dot = jax.jvp(xi, (R, p, p_d), (R @ skew(w), v_h, p_d_dot))
        left = 0.0 if terms else -Sp * (skew(w) @ (R.T @ e_p))
        scale = max(np.abs(Kp * xi(R, p, p_d)).max(), np.abs(left).max(), 1.0)
        # 16 ulp of the largest term (a few products and sums in float64)
        assert np.abs(xi_dot + Kp * xi(R, p, p_d) - left).max() <= 16 * EPS * scale
        if not terms:
            assert np.abs(left).max() > 0.1  # the classical residual is O(|w| |e_p|), not round-off


@pytest.mark.parametrize("seed", range(5))
def test_hybrid_velocity_is_eqs_30_32_in_matrix_form(x64, seed):
    """The scalar-entry sum against eqs. (30)-(32) written with numpy matrices:
    v_h = R S_p R^T v_p + v_f R e_3 - R S_p Q(w) R^T e_p - R S_f Q(w) R^T (phi e_f)."""
    R, w, rng = _random_case(seed)
    v_p, e_p, e_f = (rng.normal(size=3) for _ in range(3))
    v_f, phi = float(rng.normal()), float(rng.uniform(1e-4, 1e-2))
    Rn, Q = np.asarray(R), np.asarray(skew(w))
    Sp, Sf = np.diag(hybrid.S_P), np.diag(hybrid.S_F)
    classical = Rn @ Sp @ Rn.T @ v_p + v_f * Rn[:, 2]
    full = classical - Rn @ Sp @ Q @ Rn.T @ e_p - Rn @ Sf @ Q @ Rn.T @ (phi * e_f)
    for terms, want in ((False, classical), (True, full)):
        got = hybrid.hybrid_velocity(R, w, jnp.asarray(v_p), v_f, jnp.asarray(e_p), jnp.asarray(e_f), phi,
                                     orientation_terms=terms)
        # each entry sums ~9 products (two roundings each) of rotation entries and terms of at most
        # `scale`, in either order: 2 x 9 ulp of scale, rounded up to 32
        scale = max(np.abs(v_p).max(), abs(v_f), np.abs(w).max() * np.abs(e_p).max(), 1.0)
        assert np.abs(np.asarray(got) - want).max() <= 32 * EPS * scale


@pytest.mark.parametrize("seed", range(5))
def test_force_term_cancels_frame_rotation_in_force_error(x64, seed):
    """Isotropic spring f = k_s (p - p_s) (eq. 21) and exact compliance: the s-frame force error
    eps = e3^T R_bs^T f - f_m obeys eps_dot = -Lambda eps with c_f (eq. 32); without it exactly the
    frame-rotation term e3^T (R Q(w))^T f = -(Q(w) R^T f)_3 is left."""
    R, w, rng = _random_case(seed)
    k_s, Lam, f_d = 1e4, 2.0, 10.0
    p_s = jnp.asarray(rng.normal(size=3))
    p = p_s + jnp.asarray(rng.normal(size=3)) * 2e-3
    f_m = 8.0
    eps = lambda R_, p_, fm: (R_.T @ (k_s * (p_ - p_s)))[2] - fm
    for terms in (True, False):
        f = k_s * (p - p_s)
        f_n = (R.T @ f)[2]
        v_f, _ = force.mrac_velocity(Lam, 1 / k_s, f_n, f_d)
        v_h = hybrid.hybrid_velocity(R, w, jnp.zeros(3), v_f, jnp.zeros(3), f_m * R[:, 2] - f, 1 / k_s,
                                     orientation_terms=terms)
        fm_dot = force.reference_model_rate(Lam, f_m, f_d)
        _, eps_dot = jax.jvp(eps, (R, p, f_m), (R @ skew(w), v_h, fm_dot))
        left = 0.0 if terms else -float((skew(w) @ (R.T @ f))[2])
        # 64 ulp of the force scale (k_s (p - p_s) then a frame product: |f| (1 + |w| + Lambda) terms)
        tol = 64 * EPS * float(np.abs(f).max()) * (1 + float(np.abs(w).max()) + Lam)
        assert abs(float(eps_dot + Lam * eps(R, p, f_m)) - left) <= tol
        if not terms:
            assert abs(left) > 1.0  # O(|w| |f|), not round-off


@pytest.mark.parametrize("seed", range(5))
def test_force_lyapunov_identity(x64, seed):
    """V = eps_f^2 + (k_s/gamma_f) phi_tilde^2 has V_dot = -2 Lambda eps_f^2 (SPEC §4.2), with
    f_n = k_s d, d_dot = v_f, inside the projection bounds."""
    rng = np.random.default_rng(seed)
    k_s, Lam, gam, f_d = 1e4, 2.0, 2e-3, 10.0
    f_n, f_m = rng.uniform(0, 20, 2)
    phi_hat = rng.uniform(0.5, 2.0) / k_s
    v_f, Omega = force.mrac_velocity(Lam, phi_hat, f_n, f_d)
    eps_f = f_n - f_m
    phi_dot = force.compliance_rate(gam, Omega, eps_f, phi_hat, 1e-6, 1.0, 0.0, 0.0, 0.0)
    eps_dot = k_s * v_f - force.reference_model_rate(Lam, f_m, f_d)
    phi_tilde = 1 / k_s - phi_hat
    a, b = 2 * eps_f * eps_dot, 2 * (k_s / gam) * phi_tilde * (-phi_dot)
    # the two terms cancel in part: 16 ulp of their magnitudes, not of the result
    np.testing.assert_allclose(a + b, -2 * Lam * eps_f ** 2, rtol=0, atol=16 * EPS * (abs(a) + abs(b)))


def test_projection_blocks_only_outward_rates(x64):  # float64 eps below: it asks for float64
    kw = dict(gamma_f=2e-3, Omega=-2.0, phi_min=1.0, phi_max=2.0, sigma_mod=0.0, phi_0=1.5, dead_zone=0.0)
    free = -2e-3 * -2.0 * 1.0  # SPEC §4.2: phi_hat_dot = -gamma_f Omega eps_f = 4e-3 for eps_f = 1
    rate = lambda **k: float(force.compliance_rate(**{**kw, **k}))
    # Omega < 0, eps > 0 gives a positive rate: blocked at the upper bound, free inside.
    assert rate(eps_f=1.0, phi_hat=2.0) == 0.0
    assert rate(eps_f=1.0, phi_hat=1.5) == pytest.approx(free, rel=4 * EPS)
    assert rate(eps_f=-1.0, phi_hat=1.0) == 0.0
    assert rate(eps_f=-1.0, phi_hat=2.0) == pytest.approx(-free, rel=4 * EPS)
    # Dead zone removes small errors; sigma-modification pulls towards phi_0 at -sigma (phi_hat - phi_0).
    assert rate(eps_f=0.05, phi_hat=1.5, dead_zone=0.1) == 0.0
    assert rate(eps_f=0.0, phi_hat=1.8, sigma_mod=1.0) == pytest.approx(-1.0 * (1.8 - 1.5), rel=4 * EPS)


@pytest.mark.parametrize("seed", range(3))
def test_orientation_error_dynamics(x64, seed):
    """With the tool's body rate equal to v_o (eq. 10): d/dt e_qv = -1/2 e_qs K_o e_qv."""
    rng = np.random.default_rng(seed)
    R_be, R_d = jnp.asarray(_rot(rng)), jnp.asarray(_rot(rng))
    w_d = jnp.asarray(rng.normal(size=3))
    K_o = 10.0 * jnp.ones(3)
    v_o, e_q = pose.orientation_law(K_o, R_be, R_d, w_d)
    # Body rate v_o: R_be_dot = R_be Q(v_o); desired: R_d_dot = Q(w_d) R_d.
    _, e_q_dot = jax.jvp(pose.orientation_error, (R_be, R_d), (R_be @ skew(v_o), skew(w_d) @ R_d))
    # 16 ulp of the rate's scale |v_o| (a quaternion product of float64 rotations)
    np.testing.assert_allclose(e_q_dot[1:], -0.5 * e_q[0] * K_o * e_q[1:], rtol=0,
                               atol=16 * EPS * max(float(np.abs(v_o).max()), 1.0))


def test_inverse_kinematics_and_dls(x64):
    rng = np.random.default_rng(0)
    J = jnp.asarray(rng.normal(size=(6, 6)))
    v = jnp.asarray(rng.normal(size=6))
    # backward-stable solves: residual and forward errors <= n eps cond |.| (n = 6)
    bound = lambda M, x: 6 * EPS * np.linalg.cond(np.asarray(M)) * np.linalg.norm(x)
    np.testing.assert_allclose(J @ ik.joint_velocity(J, v, 0.0), v, atol=bound(J, v))
    lam = 0.3
    G = J @ J.T + lam ** 2 * np.eye(6)
    ref = J.T @ np.linalg.solve(G, v)
    np.testing.assert_allclose(ik.joint_velocity(J, v, lam), ref, atol=bound(G, ref))
    A = J.T @ J + np.eye(6)
    x, _ = cholesky_solve(A, v)
    ref = np.linalg.solve(A, v)
    np.testing.assert_allclose(x, ref, atol=bound(A, ref))


def test_spd_solve_value_and_derivatives(x64):
    """spd_solve: the value is cholesky_solve's bit for bit; its reverse- and forward-mode
    derivatives (implicit, through custom_linear_solve) equal those of a dense LU solve
    (jnp.linalg.solve, differentiated through its own factorisation), to the solves' backward
    error n eps cond(A) |.| times the cotangent's size; the IK's matvec J^T J x gives the same."""
    rng = np.random.default_rng(3)
    J = jnp.asarray(rng.normal(size=(6, 6)))
    b = jnp.asarray(rng.normal(size=6))
    w = jnp.asarray(rng.normal(size=6))  # cotangent of x
    A = J.T @ J + 0.1 * jnp.eye(6)
    np.testing.assert_array_equal(spd_solve(A, b), cholesky_solve(A, b)[0])
    bound = 6 * EPS * np.linalg.cond(np.asarray(A)) ** 2 * np.linalg.norm(w) * (1 + np.linalg.norm(b))
    ours = jax.grad(lambda A, b: spd_solve(A, b) @ w, argnums=(0, 1))(A, b)
    dense = jax.grad(lambda A, b: jnp.linalg.solve(A, b) @ w, argnums=(0, 1))(A, b)
    for g, r in zip(ours, dense):
        np.testing.assert_allclose(g, r, rtol=0, atol=bound)
    # the IK's form: A = J^T J + d^2 I with the product in matvec, differentiated in J, b and d
    f_ours = lambda J, b, d: ik.joint_velocity(J, b, d) @ w
    f_dense = lambda J, b, d: jnp.linalg.solve(J.T @ J + d * d * jnp.eye(6), J.T @ b) @ w
    args = (J, b, jnp.asarray(0.3))
    for g, r in zip(jax.grad(f_ours, argnums=(0, 1, 2))(*args), jax.grad(f_dense, argnums=(0, 1, 2))(*args)):
        np.testing.assert_allclose(g, r, rtol=0, atol=bound * (1 + float(np.abs(J).max())) ** 2)
    tangents = (jnp.asarray(rng.normal(size=(6, 6))), jnp.asarray(rng.normal(size=6)), jnp.asarray(0.7))
    _, t_ours = jax.jvp(f_ours, args, tangents)
    _, t_dense = jax.jvp(f_dense, args, tangents)
    np.testing.assert_allclose(t_ours, t_dense, rtol=0, atol=bound * (1 + float(np.abs(J).max())) ** 2)


def test_nominal_frame_rate_matches_finite_differences(x64):
    cyl = Cylinder(jnp.array([0.6, 0.0, 0.04]), jnp.array([0.0, 1.0, 0.0]), jnp.asarray(0.25))
    p = jnp.array([0.36, 0.05, 0.09])
    v = jnp.array([0.01, -0.08, 0.05])
    R, w = frame.nominal_frame(cyl, p, v)
    # normalize(v) = v / sqrt(|v|^2 + 1e-12): n_in is unit to 1e-12 / |radial|^2 (1.7e-11 here), t1 to
    # 1e-12 (|axis| = 1), t2 = n_in x t1 to their sum; plus round-off
    radial = np.asarray(p - cyl.center) * [1.0, 0.0, 1.0]
    np.testing.assert_allclose(R.T @ R, np.eye(3), rtol=0, atol=1e-12 * (1 / (radial @ radial) + 1) + 16 * EPS)
    assert np.linalg.det(R) > 0
    np.testing.assert_allclose(R[:, 2], inward_normal(cyl, p), rtol=0, atol=4 * EPS)
    eps = 1e-6
    Rf = lambda q: constraint_frame(inward_normal(cyl, q), cyl.axis)
    Rdot = (Rf(p + eps * v) - Rf(p - eps * v)) / (2 * eps)
    # central differences: round-off ~4 ulp of |R| <= 1 over eps; truncation eps^2 |v|^3 / dist^3 ~ 1e-13
    np.testing.assert_allclose(Rdot, R @ skew(w), rtol=0, atol=4 * EPS / eps)
    np.testing.assert_allclose(w[1:], 0.0, atol=4 * EPS)  # rotation about t1 (the axis) only
    # ... at the closed-form rate v . t2 / dist(p, axis) (the tool sliding round the cylinder)
    np.testing.assert_allclose(w[0], (v @ R[:, 1]) / np.linalg.norm(radial),
                               rtol=1e-12 / (radial @ radial) + 16 * EPS)  # normalize's 1e-12 again


@pytest.mark.parametrize("which", ["sphere", "plane", "force"])
def test_frame_rates_match_finite_differences(which, x64):
    """omega_s of the sphere's and the plane's nominal frame and of the force estimator's frame
    (written over scalar components, frame._frame_and_rate): R_dot = R Q(omega_s) by central
    differences along the argument's rate, R orthonormal and right-handed."""
    rng = np.random.default_rng(3)
    a, h = jnp.asarray([0.3, 0.9, -0.2]), jnp.asarray([0.0, 1.0, 0.0])
    a = a / jnp.linalg.norm(a)
    x, v = jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=3) * 0.1)
    if which == "force":
        R, w = frame.force_frame(x, v, h)
        Rf = lambda q: constraint_frame(q / jnp.sqrt(q @ q + 1e-12), h)
    else:
        s = Surface(jnp.asarray([0.6, 0.0, 0.04]), a, jnp.asarray(0.25), h, which)
        R, w = frame.nominal_frame(s, x, v)
        Rf = lambda q: constraint_frame(inward_normal(s, q), h)
    np.testing.assert_allclose(R, Rf(x), rtol=0, atol=4 * EPS)
    # normalize's 1e-12 regulariser: unit to 1e-12 / |.|^2 (|x|, |t1 before normalising| >= 0.1 here)
    np.testing.assert_allclose(R.T @ R, np.eye(3), rtol=0, atol=1e-10 + 16 * EPS)
    assert np.linalg.det(R) > 0
    eps = 1e-6
    Rdot = (Rf(x + eps * v) - Rf(x - eps * v)) / (2 * eps)
    # central differences: round-off ~4 ulp of |R| <= 1 over eps; truncation eps^2 |v|^3 / |x|^3 << that
    np.testing.assert_allclose(Rdot, R @ skew(w), rtol=0, atol=4 * EPS / eps)
    if which == "plane":
        np.testing.assert_array_equal(w, 0.0)


def test_force_estimator_removes_friction_along_velocity(x64):
    n = jnp.array([1.0, 0.0, 0.0])
    v = jnp.array([0.0, 0.05, 0.0])
    f = 10.0 * n + 3.0 * v / 0.05  # normal plus a friction component along the velocity
    n_f, n_r = jnp.array([0.9, 0.1, 0.0]), jnp.array([0.01, -0.02, 0.03])
    # First order (SPEC §4.5): n_f' = (n_raw - n_f) / tau_n with n_raw = n exactly.
    rate, r_rate = frame.force_normal_rate(n_f, n_r, f, v, 0.05, 0.01, 0.05, "first_order")
    np.testing.assert_allclose(rate, (n - n_f) / 0.05, atol=1e-9)
    np.testing.assert_allclose(r_rate, 0.0)
    # Second order: n_f' = n_r, n_r' = ((n_raw - n_f) - 2 tau n_r) / tau^2, tau = tau_n / sqrt(2).
    tau = 0.05 / np.sqrt(2.0)
    rate, r_rate = frame.force_normal_rate(n_f, n_r, f, v, 0.05, 0.01, 0.05)
    np.testing.assert_allclose(rate, n_r, atol=0)
    np.testing.assert_allclose(r_rate, ((n - n_f) - 2 * tau * n_r) / tau**2, rtol=1e-12, atol=1e-9)
    # Held below the speed gate: zero rate (first order); the rate state decays (second order).
    slow, _ = frame.force_normal_rate(n_f, n_r, f, v * 0.1, 0.05, 0.01, 0.05, "first_order")
    np.testing.assert_allclose(slow, 0.0)
    _, r_slow = frame.force_normal_rate(n_f, n_r, f, v * 0.1, 0.05, 0.01, 0.05)
    np.testing.assert_allclose(r_slow, -2 * n_r / tau, rtol=1e-12)


def test_min_singular_value_matches_numpy_including_near_singular(x64):
    rng = np.random.default_rng(3)
    A = rng.normal(size=(300, 6, 6))
    U, s, Vt = np.linalg.svd(A[:200])
    s[:, -1] = 10.0 ** rng.uniform(-7, -1, 200)  # near singular, as sigma_singular = 1e-3 must see
    A[:200] = U @ (s[..., None] * Vt)
    A[250:, :, 5] = A[250:, :, 2]  # exactly rank deficient
    ref = np.linalg.svd(A, compute_uv=False)
    got = np.asarray(jax.vmap(min_singular_value)(jnp.asarray(A)))
    np.testing.assert_allclose(got, ref[:, -1], rtol=1e-9, atol=1e-13 * ref[:, 0].max())
    got32 = np.asarray(jax.vmap(min_singular_value)(jnp.asarray(A, jnp.float32)))
    np.testing.assert_allclose(got32, ref[:, -1], atol=5e-7 * ref[:, 0].max())


def test_smooth_min_singular_value_has_the_singular_vector_derivative(x64):
    """d sigma_min = u^T dA v (the tuner's singular-J_hat penalty), against central differences
    of numpy's SVD; the value is min_singular_value's."""
    from jaxhybrid.robot.linalg import min_singular_value_smooth
    rng = np.random.default_rng(4)
    A = rng.normal(size=(6, 6))
    U, s, Vt = np.linalg.svd(A)
    s[-1] = 1e-2  # well separated from the next, as near a singularity
    A = U @ np.diag(s) @ Vt
    g = np.asarray(jax.jit(jax.grad(min_singular_value_smooth))(jnp.asarray(A)))
    assert float(min_singular_value_smooth(jnp.asarray(A))) == float(min_singular_value(jnp.asarray(A)))
    h, fd = 1e-6, np.zeros_like(A)
    for i in range(6):
        for j in range(6):
            E = np.zeros_like(A)
            E[i, j] = h
            fd[i, j] = (np.linalg.svd(A + E, compute_uv=False)[-1]
                        - np.linalg.svd(A - E, compute_uv=False)[-1]) / (2 * h)
    np.testing.assert_allclose(g, fd, atol=1e-8)
    np.testing.assert_allclose(g, np.outer(U[:, -1], Vt[-1]) * np.sign(fd[0, 0] / (U[0, -1] * Vt[-1, 0])), atol=1e-8)

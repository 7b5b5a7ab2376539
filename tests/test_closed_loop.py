"""Closed-loop rollouts on a short horizon (8 s, contact at ~4.45 s, window [6, 8] s).

Each distinct static configuration compiles once for the whole suite (``run_cached``).
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SHORT, deep_merge, run_cached

from jaxhybrid.app import config
from jaxhybrid.loop import kinematic as closed_loop
from jaxhybrid.loop import metrics, scenario
from jaxhybrid.loop import rollout as runner
from jaxhybrid.robot.model import paper as _paper

PAPER = _paper()

EXACT = {"scenario": {"links_hat_scale": 1.0}, "gains": {"Gamma_p": 0.0}}
METRIC_KEYS = ["peak_xi_m", "rms_xi_m", "peak_force_err_N", "rms_force_err_N", "peak_eqv", "rms_eqv"]

# The paper case's constants (SPEC §1, §3), from which the bounds below are derived.
DT, K_P, K_O, LAMBDA, K_S, F_D = 1e-3, 20.0, 10.0, 2.0, 1e4, 10.0
R_TASK, W_TASK, RHO, GAP, TAU_V = 0.1, np.pi / 5, 0.25, 0.020, 5e-3
EPS32 = float(np.finfo(np.float32).eps)
# Orientation floor of the lagged velocity (tau_v) in omega_d: omega_s = v_t2 / dist(p, axis), so the
# feedforward is late by tau_v a_t2 / dist with a_t2 <= r w^2 (p_d's z); e_qv settles at that / K_o.
E_LAG = TAU_V * R_TASK * W_TASK ** 2 / ((RHO - F_D / K_S) * K_O)  # 7.9e-5
# float32 rounding floor: every 1-ms step rounds theta (|theta| < 4 rad, ulp 2.4e-7) by a uniform
# error of std D_THETA per joint; through |J_p|_F = 0.58 m and |J_o|_F = sqrt(6) at theta(0) a loop of
# rate a holds that white disturbance d at a stationary std d / sqrt(2 a dt); a peak moves <= 4 std.
D_THETA = float(np.spacing(np.float32(np.pi))) / np.sqrt(12.0)


def _ou_std(d, rate):
    return d / np.sqrt(2.0 * rate * DT)


SIG_XI = _ou_std(0.58 * D_THETA, K_P)                    # 2.0e-7 m (position loop, rate K_p)
SIG_EQV = _ou_std(np.sqrt(6.0) * D_THETA / 2, K_O / 2)   # 8.4e-7 (e_qv: half angle, rate K_o / 2)


def _sig_force(k_hat):
    """f = k_s d with d held by the force loop at rate Lambda k_s / k_hat_s."""
    return K_S * _ou_std(0.58 * D_THETA, LAMBDA * K_S / k_hat)


def _angle(a, b):
    """Angle between unit-vector rows, in float64 (arccos of a float32 dot is quantised to 3e-4 rad)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))


def _frame_rotation_terms(rec, t_from):
    """max over t >= t_from of the xi that the constraint frame's rotation omega_s = v_t2 / dist drives
    through the normal offset e_n = e_p . n (xi_dot = -K_p xi + omega_s e_n without c_p), and of what
    is left with c_p: omega_s computed from the velocity lagged by tau_v, late by tau_v a_t2 / dist.
    Velocity and acceleration of the recorded p by central differences (10 ms: error ~ (w h)^2)."""
    t, p = np.asarray(rec.t, float), np.asarray(rec.p, float)
    n = np.asarray(rec.n_true, float)
    t2 = np.cross(n, [0.0, 1.0, 0.0])  # n_in x t1, t1 = the axis (base y)
    v = np.gradient(p, t, axis=0)
    a = np.gradient(v, t, axis=0)
    axis_pt = p[0] + np.array([GAP + RHO, 0.0, 0.0])
    dist = np.linalg.norm((p - axis_pt) * [1.0, 0.0, 1.0], axis=1)
    e_n = np.abs(np.sum(np.asarray(rec.e_p, float) * n, axis=1))
    w = t >= t_from
    classical = np.abs(np.sum(v * t2, axis=1)) * e_n / (dist * K_P)
    lagged = TAU_V * np.abs(np.sum(a * t2, axis=1)) * e_n / (dist * K_P)
    return classical[w].max(), lagged[w].max()


def test_paper_case_short_horizon_makes_contact_and_stays_ok():
    m, _, rec = run_cached(SHORT)
    assert m["status"] == "ok"
    t_c = m["t_contact_s"]
    assert 4.4 <= t_c <= 5.0  # SPEC §3: contact near t = 4.4-5 s, where the paper reports it
    # approach speed Lambda f_d phi_hat(0) = 2 * 10 / 5000 = 4 mm/s along +x before contact
    before = (rec.t > 1.0) & (rec.t < 4.0)
    np.testing.assert_allclose(rec.v_f[before], 4e-3, rtol=2 * EPS32)  # float32 1/k_hat and two products
    # R_d is held during the approach (tool z stays on base +x): only the float32 floor, angle = 2 e_qv
    np.testing.assert_allclose(rec.tool_z[rec.t < 4.0], np.array([1.0, 0.0, 0.0]) + 0 * rec.tool_z[rec.t < 4.0],
                               atol=2 * 4 * SIG_EQV)
    # The reorientation starts at contact with a step of the normal's tilt there, the nominal
    # cylinder's slope at the measured p (axis GAP + RHO ahead of p(0)), not +x:
    i_c = np.searchsorted(rec.t, t_c)
    p_c, axis_pt = np.asarray(rec.p[i_c], float), np.asarray(rec.p[0], float) + [GAP + RHO, 0.0, 0.0]
    tilt_c = np.arctan2(p_c[2] - axis_pt[2], axis_pt[0] - p_c[0])
    np.testing.assert_allclose(_angle(rec.n_hat[i_c:i_c + 1], [[1.0, 0.0, 0.0]])[0], abs(tilt_c), atol=1e-6)
    assert np.degrees(abs(tilt_c)) > 5.0  # arcsin(r sin(w t_c) / rho) ~ 7 deg: a real reorientation
    # ... which decays like e_qv_dot = -K_o/2 e_qv (eq. 10) to the E_LAG floor; the tool z axis
    # follows the estimated normal within that (angle <= 2 arcsin |e_qv|, rotation about the axis).
    after = rec.t > t_c + 1.0
    ang = _angle(rec.tool_z[after], rec.n_hat[after])
    bound = abs(tilt_c) * np.exp(-K_O / 2 * (rec.t[after] - t_c)) + 2 * (E_LAG + 4 * SIG_EQV)
    assert np.all(ang <= bound), (ang / bound).max()
    assert m["peak_eqv"] <= E_LAG + 4 * SIG_EQV  # 7.9e-5 (+3e-6 float32); the paper's 2e-2 is far above
    assert m["peak_xi_m"] <= 2.5e-3 and m["peak_force_err_N"] <= 1.0  # SPEC §6: the paper's 2.5 mm, 1.0 N


def test_orientation_term_cuts_tangential_error_with_exact_kinematics():
    """SPEC §4.3: exact kinematics and geometry: xi_dot = -K_p xi with c_p, so the steady
    tangential error nearly vanishes; the classical law leaves ~0.25 mm. Both against the closed
    form of the uncancelled frame rotation (_frame_rotation_terms), to the quasi-steady
    solution's relative error |g'| / (K_p |g|) <= 2 w / K_p (e_n varies at 2 w)."""
    m_new, _, rec_new = run_cached(SHORT, EXACT)
    m_cls, _, rec_cls = run_cached(SHORT, EXACT, {"controller": {"hybrid_law": "classical"}})
    assert m_new["status"] == m_cls["status"] == "ok"
    steady = SHORT["metrics"]["steady_start"]
    quasi = 2 * W_TASK / K_P
    classical, _ = _frame_rotation_terms(rec_cls, steady)
    assert m_cls["peak_xi_m"] == pytest.approx(classical, rel=quasi, abs=4 * SIG_XI)  # ~2.4e-4 m
    _, lagged = _frame_rotation_terms(rec_new, steady)
    assert m_new["peak_xi_m"] <= lagged * (1 + quasi) + 4 * SIG_XI  # ~1.3e-6 m: only tau_v's lag left


def test_xi_decays_at_rate_Kp_after_contact_with_exact_kinematics():
    """Integrated form of xi_dot = -K_p xi: after the contact transient |xi| shrinks like
    exp(-K_p t) down to the floor set by the lagged velocity (tau_v) in omega_s."""
    _, _, rec = run_cached(SHORT, EXACT)
    xi = np.linalg.norm(rec.xi, axis=1)
    t_c = rec.t[np.argmax(rec.in_contact)]
    # first 0.1 s after contact (7 um -> 0.9 um), well above the ~0.3 um floor
    i0 = np.searchsorted(rec.t, t_c)
    i1 = np.searchsorted(rec.t, t_c + 0.10)
    assert xi[i0] > 5 * xi[i1]
    rate = -np.log(xi[i1] / xi[i0]) / (rec.t[i1] - rec.t[i0])
    assert 18.0 < rate < 22.0  # K_p = 20 /s


@pytest.mark.slow  # a third 8-s program (float32 traced with x64 on), ~40 s: CI time (issue 35). Its
# default-run siblings: test_default_path's float32 run against the float64 one (the same case and floor,
# x64 off as users get it) and test_precision's keying of compiled programs on x64.
def test_float32_matches_float64(x64):
    """float32 built and run with x64 enabled (as after any float64 run) stays float32."""
    m64, s64, _ = run_cached(SHORT, {"integrator": {"dtype": "float64"}})
    m32, s32, rec32 = run_cached(SHORT, {"integrator": {"dtype": "float32"}})
    assert all(np.asarray(v).dtype in (np.float32, np.bool_) for v in rec32)
    assert s32.peak_xi_m.dtype == jnp.float32 and s64.peak_xi_m.dtype == jnp.float64
    # the float32 rounding floor (SIG_*): a peak moves by <= 4 std, an RMS by <= 1 std (Minkowski)
    sig_f = _sig_force(m64["k_hat_s_final"])
    atol = {"peak_xi_m": 4 * SIG_XI, "rms_xi_m": SIG_XI, "peak_force_err_N": 4 * sig_f,
            "rms_force_err_N": sig_f, "peak_eqv": 4 * SIG_EQV, "rms_eqv": SIG_EQV}
    for k in METRIC_KEYS:
        np.testing.assert_allclose(m32[k], m64[k], rtol=0, atol=atol[k], err_msg=k)
    # the switch is taken at a step start: the same step or the next one (plus float32's t ~ 8 s)
    assert abs(m32["t_contact_s"] - m64["t_contact_s"]) <= DT + 8.0 * EPS32


def test_rk4_1ms_agrees_with_0p1ms(x64):
    """SPEC §7, in float64: at 0.1 ms float32 rounding of theta (~1e-7 rad per step, i.e. a
    ~1e-3 rad/s disturbance at 10 kHz) alone moves e_qv by ~2e-5, so the reference is float64.
    On this short window ([6, 8] s, near the contact switch, whose time is quantised by dt)
    the force peak differs by 2e-3; stated tolerance 1 % on every metric, contact within 2 ms.
    The full 30-s horizon agrees to 3e-5 (the slow test below)."""
    F64 = {"integrator": {"dtype": "float64"}}
    m1, _, _ = run_cached(SHORT, F64)
    m01, _, _ = run_cached(SHORT, {"integrator": {"dtype": "float64", "dt": 1e-4, "record_every": 100}})
    for k in METRIC_KEYS:
        np.testing.assert_allclose(m1[k], m01[k], rtol=1e-2, err_msg=k)
    # each run switches at its first step start past the true contact: within dt = 1 ms of it
    assert abs(m1["t_contact_s"] - m01["t_contact_s"]) <= DT + 1e-12


def _draw_batch(overrides_list):
    draws = []
    for ov in overrides_list:
        cfg = config.resolve(deep_merge(SHORT, ov))
        lc, params, draw = scenario.build(cfg)
        draws.append(draw)
    return lc, params, draws


def test_vmap_equals_loop_and_a_nan_draw_does_not_poison_the_batch(x64):
    """float64: batched and unbatched programs round differently, and the MRAC ringing
    amplifies rounding: in float32 (test_float32_matches_float64) eps32 = 1.2e-7 grows to <= 0.18 of
    k_hat_s along the run (gain 1.5e6), so eps64 = 2.2e-16 grows to <= 3.4e-10: rtol 5e-10."""
    F64 = {"integrator": {"dtype": "float64"}}
    ovs = [F64, deep_merge(F64, {"scenario": {"links_hat_scale": 0.9, "stiffness": 1.5e4,
                                              "stiffness_hat_scale": 1 / 3}}),
           deep_merge(F64, {"scenario": {"radius": 0.3, "friction": 0.1}}),
           deep_merge(F64, {"scenario": {"links": [0.29, 0.22, 0.1]}})]  # another robot
    lc, params, draws = _draw_batch(ovs)
    bad = draws[0]._replace(truth=draws[0].truth._replace(theta0=draws[0].truth.theta0.at[1].set(jnp.nan)))
    # a draw that fails mid-run: l_hat2 ~ 0 makes J_hat singular, the commands blow up
    late = draws[0]._replace(est0=draws[0].est0._replace(a_hat=draws[0].est0.a_hat.at[1].set(1e-9)))
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *draws, bad, late)
    summ_b, rec_b = runner.simulate_batch(lc, params, batch)
    for i, d in enumerate(draws):
        s, _ = runner.simulate(lc, params, d)
        for k in ["peak_xi_m", "peak_force_err_N", "peak_eqv", "t_contact_s", "k_hat_s_final"]:
            np.testing.assert_allclose(getattr(summ_b, k)[i], getattr(s, k), rtol=5e-10, atol=1e-12, err_msg=k)
        assert metrics.status_name(summ_b.flags[i]) == "ok"
    nb, nl = len(draws), len(draws) + 1
    assert metrics.status_name(summ_b.flags[nb]) == "non_finite"
    assert np.all(np.isfinite(np.asarray(summ_b.peak_xi_m[:nb])))
    # the mid-run failure is flagged, frozen at its last finite state, and stays finite
    assert summ_b.flags[nl] & (metrics.NON_FINITE | metrics.SINGULAR)
    assert np.all(np.isfinite(np.asarray(summ_b.a_hat_final[nl])))
    assert np.all(np.isfinite(np.asarray(rec_b.a_hat[nl]))) and np.all(np.isfinite(np.asarray(rec_b.p[nl])))


def test_jitted_rollout_does_not_recompile_for_new_values():
    cfg = config.resolve(SHORT)
    lc, params, draw = scenario.build(cfg)
    runner.simulate(lc, params, draw)
    n = runner._simulate._cache_size()
    params2 = params._replace(gains=params.gains._replace(K_p=params.gains.K_p * 1.1))
    draw2 = draw._replace(est0=draw.est0._replace(k_hat_s=draw.est0.k_hat_s * 1.2))
    jax.block_until_ready(runner.simulate(lc, params2, draw2))
    assert runner._simulate._cache_size() == n


def test_force_estimator_with_friction_and_noisy_sensor():
    """Estimator (a) with friction (mu = 0.2) and sensor noise stays in contact and tracks."""
    m, _, rec = run_cached(SHORT, {"controller": {"estimator": "force", "contact_threshold": 0.5},
                                   "scenario": {"friction": 0.2, "force_noise_std": 0.05}})
    m0, _, _ = run_cached(SHORT)
    assert m["status"] == "ok" and 4.4 <= m["t_contact_s"] <= 5.0  # SPEC §3
    assert m["peak_force_err_N"] < 3.0
    # After the contact transient the estimated normal follows the true one (friction tilts
    # the raw force by 11 deg); it lags by a few degrees where the Lissajous turns slowly
    # (t ~ 7.5 s), the limitation of the velocity-direction friction removal (SPEC §4.5).
    c = rec.in_contact & (rec.t > rec.t[np.argmax(rec.in_contact)] + 1.0)
    ang = np.degrees(_angle(rec.n_hat[c], rec.n_true[c]))
    assert np.median(ang) < 2.0 and ang.max() < 8.0
    # The frame error leaks the normal offset e_n (20-40 mm) into the true tangent plane: the
    # peak xi is at most the frictionless paper case's plus max |e_n| sin(angle) (triangle inequality).
    w = rec.t >= SHORT["metrics"]["steady_start"]
    e_n = np.abs(np.sum(np.asarray(rec.e_p, float) * np.asarray(rec.n_true, float), axis=1))
    leak = (e_n * np.sin(_angle(rec.n_hat, rec.n_true)))[w].max()
    assert m["peak_xi_m"] <= m0["peak_xi_m"] + leak, (m["peak_xi_m"], m0["peak_xi_m"], leak)


@pytest.mark.slow  # ~170 s; the tuner's gradient against central differences (test_tune) stays in CI
def test_gradient_with_respect_to_gains_matches_finite_differences(x64):
    """jax.grad through the scanned closed loop, unchanged, against central differences
    (float64, 0.6 s, surface 0.5 mm away and a 20 mm Lissajous, so contact and both
    adaptations happen inside the horizon)."""
    # the paper's step start: the 20-mm offset excites the tangential loop within the 0.6 s
    cfg = config.resolve({"integrator": {"duration": 0.6, "dtype": "float64"},
                          "scenario": {"gap": 5e-4, "nominal_gap": 5e-4, "task_radius": 0.02},
                          "metrics": {"steady_start": 0.0}, "task": {"start": "step"}})
    lc, params, draw = scenario.build(cfg)

    def loss(gains):
        final, _ = runner.rollout(lc, params._replace(gains=gains), draw)
        a = final.acc
        return a.sum_xi2 * 1e4 + a.sum_ferr2 * 1e-2 + a.sum_eqv2 * 1e2

    g = jax.jit(jax.grad(loss))(params.gains)
    f = jax.jit(loss)
    final, _ = jax.jit(lambda: runner.rollout(lc, params, draw))()
    assert not np.isnan(final.acc.t_contact)  # contact happened, so adaptation is active
    for name in ["K_p", "K_o", "Lambda", "gamma_f"]:
        x = getattr(params.gains, name)
        h = 1e-6 * jnp.maximum(jnp.abs(x), 1e-3)
        up = f(params.gains._replace(**{name: x + h}))
        dn = f(params.gains._replace(**{name: x - h}))
        fd = (up - dn) / (2 * h) if x.ndim == 0 else None
        if fd is None:  # vector gain: directional derivative along all components
            fd = (up - dn) / 2e-6
            ad = jnp.sum(getattr(g, name) * h / 1e-6)
        else:
            ad = getattr(g, name)
        assert np.isfinite(ad)
        np.testing.assert_allclose(ad, fd, rtol=1e-3, err_msg=name)


_SHARD_SCRIPT = r'''
import json, sys
import jax, jax.numpy as jnp, numpy as np
import jaxhybrid as jh
jh.use_cpu_cores(int(sys.argv[1]))
cfg = jh.resolve_config({"integrator": {"duration": 5.0, "dtype": "float64"}, "metrics": {"steady_start": 4.5}})
loop, params, draw = jh.build(cfg)
scales = jnp.array([0.8, 0.85, 0.9])  # batch 3: padded to 4 on two devices
draws = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 3), draw)
draws = draws._replace(est0=draws.est0._replace(a_hat=draws.est0.a_hat * (scales / 0.8)[:, None]))
summ, _ = jh.simulate_batch(loop, params, draws)
print(json.dumps({"devices": len(jax.devices()),
                  "summary": {k: np.asarray(v).tolist() for k, v in summ._asdict().items()}}))
'''


@pytest.mark.slow  # ~70 s (two processes). The default run's sibling: tests/test_sweep.py's
# test_resume_after_kill_is_bit_identical_across_devices_and_chunk_sizes (one device against all, bit for bit)
def test_sharded_batch_equals_single_device():
    """Draws sharded over two CPU devices (with padding) give the one-device results.
    float64: the per-device batch shape differs (2 vs 3), so XLA's vector loops and their
    scalar tails round differently, and the ringing MRAC amplifies float32 rounding
    (0.7 % on k_hat_s over 5 s); in float64 that gain (<= 1.5e6, see the vmap test) bounds the
    differences by 1.5e6 eps64 = 3.4e-10: rtol 5e-10."""
    import json
    import subprocess
    import sys
    outs = []
    for n in (1, 2):
        r = subprocess.run([sys.executable, "-c", _SHARD_SCRIPT, str(n)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-2000:]
        outs.append(json.loads(r.stdout.strip().splitlines()[-1]))
    assert [o["devices"] for o in outs] == [1, 2]
    for k, v in outs[0]["summary"].items():
        np.testing.assert_allclose(np.asarray(outs[1]["summary"][k], float), np.asarray(v, float),
                                   rtol=5e-10, atol=1e-12, err_msg=k)


def test_fixed_force_law_approaches_at_Kf_fd_and_does_not_adapt():
    """Law (22): v_f = -K_f (f_n - f_d), so the approach runs at K_f f_d = 0.4 m/s and the
    20 mm gap closes in ~50 ms; k_hat_s is not adapted."""
    m, _, _ = run_cached(SHORT, {"controller": {"force_law": "fixed"}})
    assert m["status"] == "ok"
    assert 0.03 < m["t_contact_s"] < 0.07
    assert m["k_hat_s_final"] == pytest.approx(5000.0, rel=EPS32)  # 1 / (1 / 5000) in float32: 2 roundings
    assert m["peak_force_err_N"] < 0.5


def test_coupled_error_feed_runs_like_the_decoupled_one():
    """e_h = P_p e_p - phi_hat eps_f n_in adds the force error, scaled to a position
    (~0.05 mm), to the adaptation: a small change from the decoupled default.

    To first order the extra rate is Gamma_p Y_p^T n phi_hat eps_f, so |Delta a_i| <= Gamma_p
    int phi_hat |eps_f| |Y_p[:, i]| dt: column i of Y_p is the rate of a unit link vector, turned by
    the joints before it (l1: joints 1-2, l2: 1-3, l3 along the tool z: 1-5), hence <= the sum of
    their |u_j|. eps_f = f_n - f_m with f_m = f_d + (f_n(t_c) - f_d) exp(-Lambda (t - t_c)) (eq. 23)."""
    m_c, _, rec = run_cached(SHORT, {"controller": {"e_h": "coupled"}})
    m_d, _, rec_d = run_cached(SHORT)
    assert m_c["status"] == "ok"
    diff = np.abs(np.subtract(m_c["a_hat_final"], m_d["a_hat_final"]))
    t, u = np.asarray(rec.t, float), np.abs(np.asarray(rec.u, float))
    t_c = m_c["t_contact_s"]
    f_n = np.asarray(rec.f_n, float)
    f_m = F_D + (f_n[np.searchsorted(t, t_c)] - F_D) * np.exp(-LAMBDA * (t - t_c))
    gamma_p = 20.0  # the paper's Gamma_p
    weight = np.where(t >= t_c, gamma_p * np.abs(f_n - f_m) / np.asarray(rec.k_hat_s, float), 0.0)
    turn = [u[:, :2].sum(1), u[:, :3].sum(1), u[:, :5].sum(1)]
    first_order = np.array([np.trapezoid(weight * s, t) for s in turn])
    assert np.all(diff <= first_order), (diff, first_order)
    # a real change: above 4 x float32's random walk of a_hat (ulp(0.2)/sqrt(12) per step in contact)
    assert diff.max() > 4 * np.spacing(np.float32(0.2)) / np.sqrt(12) * np.sqrt((t[-1] - t_c) / DT)
    # xi moves by the velocity error Y_p Delta a (|.| <= |u|_1 sum |Delta a_i|) over K_p, plus float32's floor
    d_a = np.abs(np.asarray(rec.a_hat, float) - np.asarray(rec_d.a_hat, float)).sum(1).max()
    w = t >= SHORT["metrics"]["steady_start"]
    assert abs(m_c["peak_xi_m"] - m_d["peak_xi_m"]) <= u[w].sum(1).max() * d_a / K_P + 4 * SIG_XI


def test_nominal_surface_is_placed_from_each_draws_measured_p0():
    """The controller builds its nominal cylinder from the measured p(0) of its own draw, so a
    Monte-Carlo draw with other link lengths keeps the nominal gap (SPEC §3)."""
    from jaxhybrid.robot import kinematics
    from jaxhybrid.surface import penetration
    cfg = config.resolve({"scenario": {"links": [0.31, 0.2, 0.11], "nominal_gap": 0.015}})
    lc, params, draw = scenario.build(cfg)
    st = closed_loop.init(lc, params, draw)
    p0 = kinematics.tool_position(PAPER, draw.truth.theta0, draw.truth.a_k)
    ulp = float(np.spacing(np.float32(0.635)))  # float32 at the axis' distance |center| ~ 0.63 m
    np.testing.assert_allclose(st.ctrl.p0, p0, atol=2 * ulp)  # the same function of theta(0)
    # rho - |p - axis| from a 0.63 m center: a few roundings at that magnitude
    np.testing.assert_allclose(penetration(st.ctrl.surface, p0), -0.015, atol=4 * ulp)
    np.testing.assert_allclose(penetration(draw.truth.contact.surface, p0), -0.020, atol=4 * ulp)


def test_empty_steady_state_window_reports_nan_not_zero():
    acc = metrics.init_accumulators(jnp.float32)
    ode = closed_loop.controller.ControllerODE(jnp.ones(3), jnp.asarray(1e-4), jnp.asarray(0.0),
                                               jnp.zeros(3), jnp.zeros(3), jnp.zeros(3))
    t = jnp.linspace(0.0, 1.0, 5)
    s = metrics.summarize(closed_loop.LoopConfig(), acc, ode, t, jnp.ones((5, 3)), jnp.ones(5) * 1e4, jnp.ones(3),
                          jnp.asarray(1e4))
    assert np.isnan(s.peak_xi_m) and np.isnan(s.rms_force_err_N)


def _window_run(lc, t_switch, n_steps, f_n_before=0.0, f_n_after=10.0):
    """Accumulators after ``n_steps`` steps of dt with the controller's contact switch at
    ``t_switch`` (None: never), f_d = 10 N and the true f_n below (before the switch) and after
    it: the force error is f_d - f_n_before on the approach, 0 after it."""
    from types import SimpleNamespace as NS
    acc = metrics.init_accumulators(jnp.float32)
    z3 = jnp.zeros(3, jnp.float32)
    out = NS(e_p=z3, f_d=jnp.float32(10.0), e_q=jnp.array([1.0, 0, 0, 0], jnp.float32), u=z3)
    for k in range(n_steps):
        t = jnp.float32(k * lc.dt)
        touched = t_switch is not None and k * lc.dt >= t_switch - 1e-9
        switched = t_switch is not None and abs(k * lc.dt - t_switch) < 1e-9
        contact = NS(n_in=jnp.array([1.0, 0, 0], jnp.float32), depth=jnp.float32(0.0),
                     f_n=jnp.float32(f_n_after if touched else f_n_before))
        out.f_n = contact.f_n  # the measured normal force: the true one here
        acc = metrics.update(lc, NS(contact_threshold=1.0), acc, t, NS(in_contact=jnp.asarray(touched)),
                             jnp.asarray(switched), contact, out, jnp.asarray(True), sigma_norm=jnp.float32(jnp.nan))
    return acc


def test_the_steady_window_starts_after_contact_and_a_short_one_is_flagged():
    """Issue 31, metrics that cannot mislead: steady_start 0.5 s, contact at 0.6 s, settle 0.2 s:
    the window is [0.8, 1.0) s, 20 steps of 10 ms, and holds none of the approach's 10-N force
    error (with the window at steady_start, the peak would be exactly f_d). A window shorter than
    min_window flags too_short, ahead of saturated and behind no_contact."""
    ode = closed_loop.controller.ControllerODE(jnp.ones(3), jnp.asarray(1e-4), jnp.asarray(0.0),
                                               jnp.zeros(3), jnp.zeros(3), jnp.zeros(3))
    t, est = jnp.linspace(0.0, 1.0, 5), (jnp.ones((5, 3)), jnp.ones(5) * 1e4, jnp.ones(3), jnp.asarray(1e4))
    base = closed_loop.LoopConfig(dt=0.01, duration=1.0, steady_start=0.5, settle=0.2)
    acc = _window_run(base, 0.6, 100)
    assert int(acc.n_ss) == 20 and float(acc.peak_ferr) == 0.0 and float(acc.t_contact) == pytest.approx(0.6)
    for min_window, short in ((0.2, False), (0.25, True)):
        s = metrics.summarize(dataclasses.replace(base, min_window=min_window), acc, ode, t, *est)
        assert float(s.steady_window_s) == pytest.approx(0.2)
        assert bool(int(s.flags) & metrics.TOO_SHORT) is short, min_window
        assert metrics.status_name(s.flags) == ("too_short" if short else "ok")
        # the margins: (window - (min_window - dt/2)) / min_window; no_contact (T - t_contact) / T
        assert float(s.margin_too_short) == pytest.approx((0.2 - min_window + 0.005) / min_window, rel=1e-5)
        assert (float(s.margin_any) < 0) is short and float(s.margin_no_contact) == pytest.approx(0.4, rel=1e-5)
    # contact before steady_start + settle: the window is steady_start's, as before
    early = _window_run(base, 0.1, 100)
    assert int(early.n_ss) == 50
    # settle 0 counts the switch step itself; never in contact: an empty window, NaN peaks
    assert int(_window_run(dataclasses.replace(base, settle=0.0), 0.6, 100).n_ss) == 40
    never = _window_run(base, None, 100, f_n_before=0.0)
    s = metrics.summarize(dataclasses.replace(base, min_window=0.1), never, ode, t, *est)
    assert int(never.n_ss) == 0 and np.isnan(s.peak_force_err_N)
    assert metrics.status_name(s.flags) == "no_contact" and int(s.flags) & metrics.TOO_SHORT
    # the approach's peak measured force 0 N against a 1-N threshold: 0 / 1 - 1
    assert float(s.margin_no_contact) == -1.0 and float(s.margin_too_short) == pytest.approx(-0.95, rel=1e-5)
    assert float(s.margin_contact_lost) == 2.0  # never in contact: nothing lost, the force term at its cap
    touching = _window_run(base, 0.6, 100, f_n_after=4.0)  # 4 N against f_d = 10 N from the switch on
    s = metrics.summarize(base, touching, ode, t, *est)
    assert float(s.margin_contact_lost) == pytest.approx(1.0 + 0.4, rel=1e-6)
    assert metrics.status_name(metrics.TOO_SHORT | metrics.SATURATED) == "too_short"


def test_noise_draw_under_a_noiseless_config_is_an_error():
    cfg = config.resolve(SHORT)
    lc, params, draw = scenario.build(cfg)
    noisy = draw._replace(truth=draw.truth._replace(noise_std=jnp.asarray(0.1, jnp.float32)))
    with pytest.raises(ValueError, match="sensor_noise"):
        runner.simulate(lc, params, noisy)


@pytest.mark.slow
def test_rk4_1ms_agrees_with_0p1ms_on_the_full_paper_horizon(x64):
    """SPEC §7 on the paper's horizon and window (t in [15, 30] s), float64: measured
    agreement 2e-5 (xi), 3e-5 (force), 4e-8 (e_qv); stated tolerance 1e-3."""
    F64 = {"integrator": {"dtype": "float64"}}
    m1, _, _ = run_cached(F64)
    m01, _, _ = run_cached({"integrator": {"dtype": "float64", "dt": 1e-4, "record_every": 100}})
    assert m1["status"] == m01["status"] == "ok"
    for k in METRIC_KEYS:
        np.testing.assert_allclose(m1[k], m01[k], rtol=1e-3, err_msg=k)
    assert abs(m1["t_contact_s"] - m01["t_contact_s"]) <= DT + 1e-12  # each switches within one step

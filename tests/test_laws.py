"""The controller interface and the baselines (issue 37): each baseline's force loop against the
closed form of its 1-DOF contact, a user's law from a file run and rejected in its bad forms, and
the paper's law untouched by the interface.

The 1-DOF case: the paper arm on a plane with everything known (exact link lengths, the nominal
plane on the true one, no friction, no noise) and the path held at p(0) (task_radius 0). The
kinematic plant realises the commanded twist exactly (theta_dot = u through the true Jacobian, the
one the law inverts), so along the normal the tool moves at the law's v_n and presses f_n = k_s x:
a linear second-order system whose response from any state after the contact switch is a closed
form. RK4 at dt = 1 ms integrates it with a global error below (omega T)(omega dt)^4 / 120 of the
amplitude (the method's error constant for the harmonic oscillator), which bounds the comparison.
"""
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import one_draw_loss, run_cached, tuner_gradient, tuner_value

from jaxhybrid.app import config
from jaxhybrid.control import law as control_law
from jaxhybrid.control.controller import ControllerOptions

K_S, F_D, DT = 1e4, 10.0, 1e-3
ONE_DOF = {"surface": {"kind": "plane"}, "scenario": {"links_hat_scale": 1.0, "task_radius": 0.0},
           "integrator": {"duration": 1.5, "dtype": "float64"}, "metrics": {"steady_start": 1.2}}
USER_LAW = "experiments/laws/proportional_force.py:make_controller"


def _second_order(t, y0, v0, omega, zeta):
    """y(t) of y'' + 2 zeta omega y' + omega^2 y = 0 from y(0) = y0, y'(0) = v0 (0 < zeta < 1)."""
    wd = omega * np.sqrt(1.0 - zeta ** 2)
    return np.exp(-zeta * omega * t) * (y0 * np.cos(wd * t) + (v0 + zeta * omega * y0) / wd * np.sin(wd * t))


def _check_force_response(rec, omega, zeta, f_on=0.0):
    """f_n after the contact switch against f_d + k_s y(t), y from the first record after it; with
    ``f_on``, from the first record with f_n above it (the law is the linear system above f_on only,
    checked over the whole window)."""
    i1 = int(np.argmax(rec.in_contact & (rec.f_n >= f_on))) + 2  # 20 ms on (record_every 10): the kink behind
    assert np.all(rec.f_n[i1:] >= f_on)
    t = rec.t[i1:] - rec.t[i1]
    y0 = (rec.f_n[i1] - F_D) / K_S           # x - x_ss [m]
    v0 = rec.v_f[i1]                          # the tool's normal velocity = the law's v_n [m/s]
    expected = F_D + K_S * _second_order(t, y0, v0, omega, zeta)
    amplitude = K_S * max(abs(y0), abs(v0) / omega)
    bound = omega * t[-1] * (omega * DT) ** 4 / 120 * amplitude + 1e-9 * F_D
    assert np.max(np.abs(rec.f_n[i1:] - expected)) <= bound
    assert abs(rec.f_n[i1] - F_D) > 100 * bound  # the comparison starts inside the transient, not after it


def test_admittance_force_loop_is_the_mass_damper_closed_form(x64):
    """Admittance: M v_n' + D v_n = f_d - f_n with v_n = x', f_n = k_s x: omega^2 = k_s / M,
    2 zeta omega = D / M; zero steady error."""
    gains = {"M": 5.0, "D": 200.0}
    m, _, rec = run_cached(ONE_DOF, {"controller": {"law": "admittance"}, "gains": {"admittance": gains}})
    assert m["status"] == "ok"
    omega = np.sqrt(K_S / gains["M"])
    _check_force_response(rec, omega, gains["D"] / (2 * gains["M"] * omega))  # zeta = 0.45


def test_pi_force_loop_is_its_second_order_closed_form(x64):
    """PI force, once its integral runs fully (f_n >= 0.1 f_d): x' = K_fp (f_d - k_s x) + K_fi z,
    z' = f_d - k_s x: y'' + k_s K_fp y' + k_s K_fi y = 0, omega^2 = k_s K_fi, 2 zeta omega = k_s K_fp;
    zero steady error (the integral)."""
    m, _, rec = run_cached(ONE_DOF, {"controller": {"law": "pi_force"}})
    assert m["status"] == "ok"
    g = control_law.PI_FORCE.gains
    omega = np.sqrt(K_S * g["K_fi"])
    _check_force_response(rec, omega, K_S * g["K_fp"] / (2 * omega), f_on=control_law.PI_FADE * F_D)  # zeta 0.58


def test_baselines_track_the_paper_case_without_adapting():
    """The paper case (k_s = 1e4, a_hat_k(0) = 0.8 a_k): each kinematic-level baseline makes contact and holds f_d
    (its force loop has integral action: the error at the window is the sensor's and the path's
    disturbance, far below the paper's 1 N), its estimates stay at their initial values."""
    short = {"integrator": {"duration": 3.0}, "metrics": {"steady_start": 2.0}}
    for name in [k for k, v in control_law.BASELINES.items() if v.level == "kinematic"]:
        m, _, rec = run_cached(short, {"controller": {"law": name}})
        assert m["status"] == "ok", name
        assert m["peak_force_err_N"] < 1.0, name
        np.testing.assert_array_equal(rec.a_hat, np.broadcast_to(rec.a_hat[0], rec.a_hat.shape))
        np.testing.assert_array_equal(rec.k_hat_s, rec.k_hat_s[0])


def test_the_paper_law_is_not_a_law_object_and_classical_names_its_hybrid_law():
    """The paper's law runs the controller of control.controller (ControllerOptions.law None), so its
    program is the one from before the interface; 'classical' is it with eqs. (19)-(20): the same
    static config (one compiled program), the orientation terms' weight 0 in its settings."""
    from jaxhybrid.loop import scenario
    assert ControllerOptions().law is None
    configs = {}
    for name, weight in (("paper", 1.0), ("classical", 0.0)):
        cfg = config.resolve({"controller": {"law": name}})
        configs[name] = scenario.make_config(cfg)
        assert configs[name].controller.law is None
        assert float(scenario.make_params(cfg, np.float32).settings.orientation_terms) == weight
    assert configs["paper"] == configs["classical"] and hash(configs["paper"]) == hash(configs["classical"])
    cfg = config.resolve({"controller": {"hybrid_law": "classical"}})
    assert float(scenario.make_params(cfg, np.float32).settings.orientation_terms) == 0.0
    assert scenario.make_config(config.resolve({"controller": {"law": "admittance"}})).controller.law \
        is control_law.ADMITTANCE


def test_law_gains_tables_are_checked_by_name_shape_and_sign():
    cfg = config.resolve({"controller": {"law": "admittance"}, "gains": {"admittance": {"M": 2}}})
    assert cfg["gains"]["admittance"] == {**control_law.ADMITTANCE.gains, "M": 2.0}
    bad = [({"controller": {"law": "admitance"}}, "did you mean 'admittance'"),
           ({"gains": {"pi_force": {"K_fq": 1.0}}}, "gains.pi_force.K_fq (did you mean K_fp?)"),
           ({"gains": {"pi_force": {"K_fp": -1.0}}}, "gains.pi_force.K_fp = -1.0: allowed: a number, positive"),
           ({"gains": {"pi_force": {"K_fp": [1.0, 2.0]}}}, "gains.pi_force.K_fp = [1.0, 2.0]: allowed: a number"),
           ({"gains": {"impedanse": {"K": 1.0}}}, "unknown table [gains.impedanse]"),
           ({"gains": {"K_p": {"a": 0}}}, "gains.K_p = {'a': 0}: not a number but a table; allowed: scalar or "
                                           "3-vector"),  # found by tests/test_properties.py: was a TypeError
           ({"controller": {"law": "impedance"}}, "a torque-level law, it needs a dynamic plant")]
    for ov, text in bad:
        with pytest.raises(config.ConfigError) as e:
            config.resolve(ov)
        assert text in str(e.value), str(e.value)


def test_a_users_law_from_a_file_runs_like_a_built_in_one():
    """experiments/laws/proportional_force.py: loaded once per file version, its gains table filled
    with its defaults, and on the paper case it makes contact and holds f_d."""
    assert control_law.load(USER_LAW) is control_law.load(USER_LAW)
    m, _, rec = run_cached({"integrator": {"duration": 3.0}, "metrics": {"steady_start": 2.0}},
                           {"controller": {"law": USER_LAW}, "gains": {"proportional_force": {"K_v": 0.25}}})
    assert m["status"] == "ok" and m["peak_force_err_N"] < 1.0
    cfg = config.resolve({"controller": {"law": USER_LAW}})
    assert cfg["gains"]["proportional_force"] == {"K_p": 20.0, "K_o": 10.0, "K_f": 4e-3, "K_v": 0.5}


_GOOD = """
import jax.numpy as jnp
import jaxhybrid as jh

def init(meas, known):
    return {"z": jnp.zeros((), meas.p.dtype)}

def step(gains, state, meas, known):
    v, w = jh.law.hybrid_twist(known, meas, 20.0, 10.0, gains["K"] * (known.f_d - known.f_n))
    return {"z": known.f_n}, jh.law.joint_rates(known, v, w)
"""
_BAD = {
    "no function": ("", "make", "has no function make"),
    "an import error": ("import not_a_module_anywhere\n", "make", "raised ModuleNotFoundError on import"),
    "not a Law": ("def make():\n    return {'init': 1}\n", "make", "make() returned dict; must return a jaxhybrid.Law"),
    "a wrong output shape": (_GOOD + "def make():\n    return jh.Law('mine', init, lambda g, s, m, k: "
                             "(step(g, s, m, k)[0], step(g, s, m, k)[1][:3]), {'K': 1e-3})\n",
                             "make", "step's u has shape (3,) and dtype float32; must be a float array of shape (6,)"),
    "a state_dot of another shape": (_GOOD + "def make():\n    return jh.Law('mine', init, lambda g, s, m, k: "
                                     "({'z': jnp.zeros(2)}, step(g, s, m, k)[1]), {'K': 1e-3})\n",
                                     "make", "is not shaped as the state"),
    "a print under jit": (_GOOD + "def noisy(g, s, m, k):\n    print('u is', s)\n    return step(g, s, m, k)\n"
                          "def make():\n    return jh.Law('mine', init, noisy, {'K': 1e-3})\n",
                          "make", "step writes output (\"u is"),
    "Python state in the step": (_GOOD + "calls = [0]\ndef counting(g, s, m, k):\n    calls[0] += 1\n"
                                 "    d, u = step(g, s, m, k)\n    return d, u * calls[0]\n"
                                 "def make():\n    return jh.Law('mine', init, counting, {'K': 1e-3})\n",
                                 "make", "step is not pure: two traces of it differ"),
    "a negative gain": (_GOOD + "def make():\n    return jh.Law('mine', init, step, {'K': -1.0})\n",
                        "make", "Law.gains['K'] = -1.0: must be a positive finite number"),
    "a built-in name": (_GOOD + "def make():\n    return jh.Law('admittance', init, step, {'K': 1.0})\n",
                        "make", "Law.name = 'admittance': must be an identifier"),
}


@pytest.mark.parametrize("case", list(_BAD))
def test_a_users_law_in_a_bad_form_is_one_line_naming_the_file_and_function(tmp_path, case):
    body, fn, text = _BAD[case]
    path = tmp_path / "my_law.py"
    path.write_text(textwrap.dedent(body))
    with pytest.raises(config.ConfigError) as e:
        config.resolve({"controller": {"law": f"{path}:{fn}"}})
    message = str(e.value)
    assert text in message and "my_law.py" in message and e.value.field == "controller.law", message
    assert "\n" not in message


def test_a_good_users_law_passes_the_checks(tmp_path):
    """The same file with a valid make(): resolved (its behaviour checked on the config's first
    state), its table named by its Law.name."""
    path = tmp_path / "my_law.py"
    path.write_text(_GOOD + "def make():\n    return jh.Law('mine', init, step, {'K': 1e-3})\n")
    cfg = config.resolve({"controller": {"law": f"{path}:make"}, "gains": {"mine": {"K": 2e-3}}})
    assert cfg["gains"]["mine"] == {"K": 2e-3}


def test_the_cli_reports_a_bad_law_file_in_one_line_with_exit_2(tmp_path):
    path = tmp_path / "broken.py"
    path.write_text("def make():\n    return 1\n")
    cfg = tmp_path / "case.toml"
    cfg.write_text(f'[controller]\nlaw = "{path}:make"\n')
    r = subprocess.run([sys.executable, "-m", "jaxhybrid", "reproduce", "--config", str(cfg), "--no-figures",
                        "--out", str(tmp_path / "run")], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "broken.py:make() returned int" in lines[0], r.stderr


def test_the_law_table_merges_over_a_file_and_keeps_the_others(tmp_path):
    """[gains.<law>] from a TOML file, then a dict override of one of its gains: the rest kept."""
    f = tmp_path / "case.toml"
    f.write_text('[controller]\nlaw = "pi_force"\n[gains.pi_force]\nK_fp = 1e-3\nK_fi = 0.02\n')
    cfg = config.resolve(str(f), {"gains": {"pi_force": {"K_fi": 0.04}}})
    assert cfg["gains"]["pi_force"] == {**control_law.PI_FORCE.gains, "K_fp": 1e-3, "K_fi": 0.04}


# The tuner's tiny case (tests/test_tune.py): 0.3 s, contact within ~15 ms (gap 0.3 mm), float64.
TUNE_TINY = {"integrator": {"duration": 0.3, "dtype": "float64"}, "scenario": {"gap": 0.0003},
             "task": {"start": "step"}, "controller": {"law": USER_LAW},
             "tune": {"iterations": 2, "batch": 2, "heldout_draws": 0, "checkpoint_every": 1,
                      "learning_rate": 0.2}}


def test_a_users_law_is_tuned_over_its_gains_with_the_gradient_of_differences(x64, tmp_path):
    """`tune` on a law from a file: its [gains.<name>] are the tuned gains (all by default); the
    batch gradient (the rollout's own adjoint) matches central differences of the same program's
    value; two iterations write gains.toml as [gains.proportional_force], which resolves again."""
    import jax
    import tomllib

    from jaxhybrid.app import tune
    from jaxhybrid.tune import gain_space
    tn = tune.resolve(TUNE_TINY)
    assert tn.space.law == "proportional_force" and tn.space.names == ("K_p", "K_o", "K_f", "K_v")
    st = tune.setup_of(tn)
    theta = {k: v + 0.05 for k, v in gain_space.initial(tn.space, st.plan.dtype).items()}
    J, g = tuner_gradient(tn, st, theta)
    value = tuner_value(tn, st)
    h = 1e-5  # as tests/test_tune.py: truncation ~1e-10 relative, J's round-off ~1e-12 absolute
    for k in tn.space.names:
        fd = (value({**theta, k: theta[k] + h}) - value({**theta, k: theta[k] - h})) / (2 * h)
        assert np.all(np.abs(np.asarray(g[k]) - fd) <= 1e-3 * np.abs(fd) + 1e-7 * np.asarray(J)), (k, g[k], fd)
        if k in ("K_f", "K_p"):  # the force gain and the tangential one act on this horizon (not vacuous)
            assert np.all(np.abs(np.asarray(g[k])) > 1e-6 * np.asarray(J)), k
    jax.block_until_ready(J)
    tune.run(tmp_path / "run", tn, progress=False, evaluate=False, figures=False)
    gains = tomllib.loads((tmp_path / "run" / "gains.toml").read_text())["gains"]
    assert set(gains) == {"proportional_force"} and set(gains["proportional_force"]) == set(tn.space.names)
    assert gains["proportional_force"] != config.resolve(TUNE_TINY_EXPERIMENT)["gains"]["proportional_force"]
    cfg = config.resolve(TUNE_TINY_EXPERIMENT, config.load_gains(tmp_path / "run" / "gains.toml"))
    assert cfg["gains"]["proportional_force"] == gains["proportional_force"]


TUNE_TINY_EXPERIMENT = {k: v for k, v in TUNE_TINY.items() if k != "tune"}


def test_a_laws_gain_space_scales_its_table_and_round_trips(x64):
    """gain_space with GainSpace.law: theta scales gains.law entry by entry; to_config writes
    [gains.<law>]; entries and from_entries invert it (a vector gain per axis, or one factor)."""
    import jax.numpy as jnp

    from jaxhybrid.loop import scenario
    from jaxhybrid.tune import gain_space
    table = {"M": 5.0, "D": [100.0, 200.0]}
    for per_axis in (True, False):
        space = gain_space.GainSpace(("M", "D"), per_axis, law="mine", law_shapes=(("M", ()), ("D", (2,))))
        theta = {"M": jnp.asarray(np.log(2.0)), "D": jnp.asarray(np.log([3.0, 0.5]) if per_axis else np.log(3.0))}
        params = scenario.make_params(config.resolve({}), jnp.float64)
        params = params._replace(gains=params.gains._replace(law={k: jnp.asarray(v) for k, v in table.items()}))
        scaled = gain_space.from_unconstrained(space, theta, params).gains.law
        d = [300.0, 100.0] if per_axis else [300.0, 600.0]
        np.testing.assert_allclose(scaled["M"], 10.0, rtol=1e-12)
        np.testing.assert_allclose(scaled["D"], d, rtol=1e-12)
        out = gain_space.to_config(space, theta, {"mine": table})
        assert list(out) == ["mine"]
        np.testing.assert_allclose(out["mine"]["D"], d, rtol=1e-12)
        back = gain_space.from_entries(space, gain_space.entries(space, out), {"mine": table}, jnp.float64)
        for k in theta:
            np.testing.assert_allclose(back[k], theta[k], atol=1e-12)


IMPEDANCE_REST = {"controller": {"law": "impedance"}, "plant": {"kind": "chain"}, "surface": {"kind": "plane"},
                  "scenario": {"links_hat_scale": 1.0, "task_radius": 0.0},
                  "integrator": {"duration": 3.0, "dtype": "float64"}, "metrics": {"steady_start": 2.5}}


def test_impedance_steady_force_error_is_its_gravity_mismatch_closed_form(x64):
    """Impedance control with a force feed-forward has no integral action: at rest in contact its
    torque J^T (F, M) + G_hat balances G + J^T (f_n n, 0), so f_n = f_d - n . [J^-T (G - G_hat)]_p.
    The paper arm on the chain plant with the links known and the masses believed at 0.8 x (so
    G_hat = 0.8 G: gravity is linear in the masses, the centres of mass fixed), G and J from MuJoCo C
    at the final posture (the arm's MJCF). The transient left at T is bounded by the last 0.2 s's
    change (the force settles monotonically there: each record is closer than the one before)."""
    import mujoco

    from jaxhybrid.robot.mjcf import arm_mjcf
    m, _, rec = run_cached(IMPEDANCE_REST)
    assert m["status"] == "ok"
    cfg = config.resolve(IMPEDANCE_REST)
    assert cfg["scenario"]["masses_hat_scale"] == 0.8
    model = mujoco.MjModel.from_xml_string(arm_mjcf(cfg["scenario"]["links"], masses=cfg["scenario"]["masses"]))
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    data = mujoco.MjData(model)
    data.qpos[:] = rec.theta[-1]
    mujoco.mj_forward(model, data)
    jp, jr = np.zeros((3, 6)), np.zeros((3, 6))
    mujoco.mj_jacSite(model, data, jp, jr, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tool"))
    wrench = np.linalg.solve(np.vstack([jp, jr]).T, (1.0 - 0.8) * data.qfrc_bias)  # J^-T (G - G_hat), qvel = 0
    expected = F_D - rec.n_true[-1] @ wrench[:3]
    tail = np.abs(np.diff(rec.f_n[-21:]))
    assert np.all(tail[1:] <= tail[:-1] + 1e-12)  # settling monotonically
    assert abs(rec.f_n[-1] - expected) <= np.sum(tail) + 1e-9 * F_D
    assert abs(expected - F_D) > 1.0  # a 2.5-N error: the closed form is not f_d itself


def _impedance_energy_residual(dt):
    """max_t |E(t) - E(0) + int_0^t P_d| of the impedance law on the chain plant away from the
    surface, with the gravity known: E = 1/2 theta_dot^T M theta_dot + 1/2 K_t |P e_p|^2
    - f_d n . (p - p(0)) + 2 K_r (1 - e_qs), P_d = D_t |P v|^2 + D_n (n . v)^2 + D_r |omega|^2 (P the
    tangent projector, v, omega the tool's twist): M, J from MuJoCo C at each step (record_every 1),
    the dissipation by the trapezoid rule. Returns (residual, dissipated energy)."""
    import mujoco

    from jaxhybrid.robot.mjcf import arm_mjcf
    g = control_law.IMPEDANCE.gains
    ov = {"controller": {"law": "impedance"}, "plant": {"kind": "chain"}, "surface": {"kind": "plane"},
          "scenario": {"links_hat_scale": 1.0, "masses_hat_scale": 1.0, "task_radius": 0.0, "gap": 0.1,
                       "nominal_gap": 0.1, "joint_damping": 0.0, "joint_friction": 0.0},
          "integrator": {"duration": 1.0, "dt": dt, "record_every": 1, "dtype": "float64"},
          "metrics": {"steady_start": 0.5}}
    _, _, rec = run_cached(ov)
    assert np.max(rec.f_n) == 0.0  # the tool never reaches the surface: no contact work
    cfg = config.resolve(ov)
    model = mujoco.MjModel.from_xml_string(arm_mjcf(cfg["scenario"]["links"], masses=cfg["scenario"]["masses"]))
    data, M = mujoco.MjData(model), np.zeros((6, 6))
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tool")
    n = rec.n_hat[0]
    P = np.eye(3) - np.outer(n, n)
    E, power = [], []
    for k in range(len(rec.t)):  # the torque law reports the measured joint rates as u
        data.qpos[:], data.qvel[:] = rec.theta[k], rec.u[k]
        mujoco.mj_forward(model, data)
        mujoco.mj_fullM(model, data, M)
        jp, jr = np.zeros((3, 6)), np.zeros((3, 6))
        mujoco.mj_jacSite(model, data, jp, jr, site)
        v, w, e = jp @ rec.u[k], jr @ rec.u[k], P @ (rec.p_d[k] - rec.p[k])
        E.append(0.5 * rec.u[k] @ M @ rec.u[k] + 0.5 * g["K_t"] * e @ e - F_D * n @ (rec.p[k] - rec.p[0])
                 + 2 * g["K_r"] * (1 - rec.e_q[k][0]))
        power.append(g["D_t"] * (P @ v) @ (P @ v) + g["D_n"] * (n @ v) ** 2 + g["D_r"] * w @ w)
    E, power = np.asarray(E), np.asarray(power)
    dissipated = np.concatenate([[0.0], np.cumsum(0.5 * (power[1:] + power[:-1]) * dt)])
    return np.max(np.abs(E - E[0] + dissipated)), dissipated[-1]


@pytest.mark.slow  # two chain-plant programs and 3000 MuJoCo evaluations, ~45 s; its default-run sibling is
# the steady-force closed form above (the same law and plant, the balance at rest)
def test_impedance_law_is_passive_its_energy_balance_closes_to_first_order_in_dt(x64):
    """Passivity of impedance control with exact gravity compensation: dE/dt = -P_d along the
    closed loop (M_dot - 2C skew; the feed-forward f_d is the potential -f_d n . p). The loop holds
    the torque over each step (sampled data), which breaks the balance by O(dt): the residual
    halves with dt (first order, ratio 2 +- 15 %) and is far below the energy dissipated."""
    r1, d1 = _impedance_energy_residual(1e-3)
    r2, _ = _impedance_energy_residual(5e-4)
    assert d1 > 0.1  # J: the feed-forward did work, the dampers took it
    assert r1 < 1e-3 * d1
    assert 1.7 < r1 / r2 < 2.3


_TORQUE = """
import jax.numpy as jnp
import jaxhybrid as jh

def init(meas, known):
    return ()

def step(gains, state, meas, known):  # a joint damper on top of the nominal gravity torque
    return (), known.gravity - gains["D"] * meas.theta_dot

def make():
    return jh.Law("joint_damper", init, step, {"D": 2.0}, level="torque")

def wrong():
    return jh.Law("joint_damper", init, lambda g, s, m, k: ((), k.gravity[:3]), {"D": 2.0}, level="torque")
"""


def test_a_torque_level_law_from_a_file_is_checked_with_its_gravity_on_a_dynamic_plant(tmp_path):
    """A torque-level user law reads known.gravity (the nominal G(theta)) in the resolve-time check
    on the chain plant's first state; a wrong torque shape names the joint torques; on the
    kinematic plant it is refused before anything runs."""
    path = tmp_path / "torque_law.py"
    path.write_text(_TORQUE)
    cfg = config.resolve({"controller": {"law": f"{path}:make"}, "plant": {"kind": "chain"}})
    assert cfg["gains"]["joint_damper"] == {"D": 2.0}
    with pytest.raises(config.ConfigError, match=r"must be a float array of shape \(6,\), the joint torques"):
        config.resolve({"controller": {"law": f"{path}:wrong"}, "plant": {"kind": "chain"}})
    with pytest.raises(config.ConfigError, match="a torque-level law, it needs a dynamic plant"):
        config.resolve({"controller": {"law": f"{path}:make"}})


# The impedance law's tuning case: the chain plant, the surface 0.3 mm ahead, float64.
IMPEDANCE_TUNE = {"controller": {"law": "impedance"}, "plant": {"kind": "chain"}, "scenario": {"gap": 0.0003},
                  "task": {"start": "step"}, "tune": {"per_axis": False, "batch": 2}}


def test_impedance_gains_directional_derivative_matches_central_differences(x64):
    """`tune` on the torque-level law: its [gains.impedance] are the tuned gains, and the tuner's
    cost J of one draw (3 steps of the chain plant, cost from t = 0) differentiated in forward
    mode along d = 1 in each log-gain, op by op (jax.disable_jit: nothing to compile), matches
    central differences of J: the path from the gains through the torque to the plant's state
    that the tuner's reverse mode transposes (the sibling of the slow reverse-mode test below).

    Tolerance as tests/test_tune.py's cascade sibling: h = 1e-5 in log-gain, truncation ~h^2 of
    J's third derivative and float64 round-off over h, ~1e-7 absolute at J ~ 1e4 (measured: 2.5e-7
    for K_t alone): 1e-6 of the derivative (-35). Not vacuous: K_t acts on the first torque through
    the start offset (-38 of it), D_t and D_r on the first motion (+1.1, +1.6); D_n and K_r barely
    within 3 steps (the slow reverse-mode test below checks each gain over 0.1 s)."""
    import jax
    import jax.numpy as jnp

    from jaxhybrid.app import tune
    tn = tune.resolve(IMPEDANCE_TUNE, {"integrator": {"duration": 0.003, "record_every": 1, "dtype": "float64"},
                                       "metrics": {"cost_start": 0.0}})
    assert tn.space.law == "impedance" and tn.space.names == ("K_t", "D_t", "D_n", "K_r", "D_r")
    J, theta = one_draw_loss(tn)
    theta = {k: v + 0.05 for k, v in theta.items()}
    h = 1e-5
    with jax.disable_jit():
        J0, dJ = jax.jvp(J, (theta,), ({k: jnp.ones_like(v) for k, v in theta.items()},))
        fd = (J({k: v + h for k, v in theta.items()}) - J({k: v - h for k, v in theta.items()})) / (2 * h)
    assert np.isfinite(float(dJ)) and float(J0) > 0
    assert abs(float(dJ) - float(fd)) <= 1e-6 * abs(float(fd)) + 1e-7, (float(dJ), float(fd))
    assert abs(float(fd)) > 1e-3 * float(J0), (float(fd), float(J0))


@pytest.mark.slow  # the torque law's gradient program through the chain plant compiles for minutes
def test_impedance_gains_gradient_matches_central_differences(x64):
    """The tuner's own reverse-mode batch gradient of the impedance law's five gains (chain plant,
    float64, 0.1 s: contact within it) against central differences of the same program's value,
    per gain and draw, to the tolerance of tests/test_tune.py's cascade test."""
    from jaxhybrid.app import tune
    from jaxhybrid.tune import gain_space
    tn = tune.resolve(IMPEDANCE_TUNE, {"integrator": {"duration": 0.1, "dtype": "float64"}})
    st = tune.setup_of(tn)
    theta = {k: v + 0.05 for k, v in gain_space.initial(tn.space, st.plan.dtype).items()}
    J, g = tuner_gradient(tn, st, theta)
    value = tuner_value(tn, st)
    h = 1e-5
    for k in tn.space.names:
        fd = (value({**theta, k: theta[k] + h}) - value({**theta, k: theta[k] - h})) / (2 * h)
        assert np.all(np.abs(np.asarray(g[k]) - fd) <= 1e-3 * np.abs(fd) + 1e-7 * np.asarray(J)), (k, g[k], fd)
        assert np.all(np.abs(np.asarray(g[k])) > 1e-6 * np.asarray(J)), k


def test_a_kinematic_law_starting_at_rest_has_a_finite_gradient_through_the_cascade(x64):
    """A baseline that commands u = 0 from rest (the smooth start: p_d(0) = p(0), the attitude held,
    v_n(0) = 0) makes the cascade's sigma exactly 0 on its first steps. |sigma| feeds only metrics J
    does not read, but its plain sqrt's derivative (0 * inf) made every gain's gradient NaN in the
    tuner's reverse pass (the UR5e cascade study's admittance tuning: all 32 draws dropped).
    Reverse mode of J over 1 step of the chain plant (sigma = 0 there): every gain's entry finite
    (NaN before the fix; the gradient itself is ~1e-31 here: one step from rest)."""
    import jax

    from jaxhybrid.app import tune
    tn = tune.resolve({"controller": {"law": "admittance"}, "plant": {"kind": "chain"}, "task": {"start": "smooth"},
                       "integrator": {"duration": 0.001, "record_every": 1, "dtype": "float64"},
                       "metrics": {"cost_start": 0.0}, "tune": {"per_axis": False, "batch": 2}})
    J, theta = one_draw_loss(tn)
    with jax.disable_jit():  # op by op: ~15 s here, where compiling the one-step gradient takes ~65 s
        g = jax.grad(J)(theta)
    assert set(g) == {"K_p", "K_o", "M", "D"} and all(np.isfinite(np.asarray(v)) for v in g.values()), g

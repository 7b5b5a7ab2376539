"""The dynamic cascade (paper §5) in the closed loop: the chain plant + kinematic controller +
Slotine–Li, against the kinematic scheme, and batched against unbatched (float64)."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from conftest import assert_same_loop, deep_merge, run_cached
from jaxhybrid.app import config
from jaxhybrid.loop import metrics, scenario
from jaxhybrid.loop import rollout as runner
from jaxhybrid.robot import kinematics
from jaxhybrid.robot.mjcf import arm_mjcf

# 2 s with the paper's step start: the initial 100-mm task offset is absorbed by ~0.3 s; no contact yet.
FREE = {"integrator": {"duration": 2.0, "dtype": "float64"}, "metrics": {"steady_start": 1.0},
        "task": {"start": "step"}}
EXACT = {"scenario": {"links_hat_scale": 1.0, "masses_hat_scale": 1.0}, "gains": {"Gamma_d": 0.0}}
CHAIN = {"plant": {"kind": "chain"}}


def peak_sigma(rec, t0=1.0):
    """max |sigma| over the records from t0 (FREE's steady_start): these runs are in free space by
    design, where the metrics' steady-state window (after contact, issue 31) is empty."""
    return float(np.linalg.norm(rec.sigma[rec.t >= t0], axis=1).max())


def test_exact_cascade_follows_the_kinematic_scheme(x64):
    """With exact kinematics and dynamics, the cascade's tool path is the kinematic scheme's
    (the plant is then theta_dot = u up to sigma), and sigma is small. Compared in the task's
    yz plane: along the approach direction (base +x here) the motion is velocity-commanded
    (f = 0), so the lag of the first 0.3 s stays there as a constant offset. with 20 % mass error
    and no dynamic adaptation sigma is many times larger (the test can fail)."""
    _, _, kin = run_cached(FREE, EXACT, {"integrator": {"method": "euler"}})
    m, _, cas = run_cached(FREE, EXACT, CHAIN)
    m_bad, _, bad = run_cached(FREE, EXACT, CHAIN, {"scenario": {"masses_hat_scale": 0.8}})
    assert m["status"] == "no_contact" and m_bad["status"] == "no_contact"  # free space, by design
    late = cas.t >= 0.5
    sig = np.linalg.norm(cas.sigma[late], axis=1)
    assert sig.max() < 3e-3, sig.max()
    # The joints move at u + theta_tilde_dot, theta_tilde_dot = sigma - Lambda theta_tilde with
    # |theta_tilde| <= max|sigma| / Lambda: a tool-velocity error <= |J_p|_F 2 max|sigma|, which the
    # position loop holds at that over K_p = 20; |J_p|_F <= sqrt(6) (l1 + l2 + l3) (each column
    # z_j x (p - o_j)).
    dp_yz = np.linalg.norm(cas.p[late, 1:] - kin.p[late, 1:], axis=1)
    J_F = np.sqrt(6.0) * kinematics.LINKS_PAPER.sum()
    assert dp_yz.max() <= J_F * 2 * sig.max() / 20.0, (dp_yz.max(), J_F * 2 * sig.max() / 20.0)
    # 20 % light model, no adaptation: K_d sigma carries the unbalanced fifth of the torque,
    # sigma ~ -0.2 K_d^-1 (M theta_r_ddot + g); g (MuJoCo C, at theta(0): the tool stays within
    # 0.1 m of p(0)) dominates, M theta_r_ddot and g's change along the path are <~ 20 % of it
    mj = mujoco.MjModel.from_xml_string(arm_mjcf(kinematics.LINKS_PAPER))
    d = mujoco.MjData(mj)
    d.qpos[:] = kinematics.THETA0_PAPER
    mujoco.mj_forward(mj, d)
    K_d = np.asarray(config.resolve(CHAIN)["gains"]["K_d"], float)
    assert peak_sigma(bad) == pytest.approx(np.linalg.norm(0.2 * d.qfrc_bias / K_d), rel=0.2)
    assert peak_sigma(bad) > 10 * peak_sigma(cas), (peak_sigma(bad), peak_sigma(cas))
    assert m["peak_sigma"] is None  # no contact: the steady-state window is empty


def test_dynamic_adaptation_reduces_sigma(x64):
    """(44) learns the 20 % mass error: the steady |sigma| drops with Gamma_d > 0."""
    base = (FREE, CHAIN, {"scenario": {"links_hat_scale": 1.0, "masses_hat_scale": 0.8}})
    _, _, r0 = run_cached(*base, {"gains": {"Gamma_d": 0.0}})
    _, _, r1 = run_cached(*base, {"gains": {"Gamma_d": 20.0}})
    assert peak_sigma(r1) < 0.2 * peak_sigma(r0), (peak_sigma(r1), peak_sigma(r0))


@pytest.mark.slow  # ~180 s on 2 cores (a second float64 cascade program, simulate_batch's). The default run's
# sibling: test_a_sweep_of_the_cascade_draws_masses_and_equals_single_runs (the sweep's vmapped block against
# single runs, and a NaN draw flagged without touching its neighbour)
def test_batched_cascade_equals_single_runs_and_flags_a_bad_draw(x64):
    """vmap over draws with other masses equals one-by-one runs; a NaN draw is flagged
    non_finite and leaves its neighbour unchanged."""
    cfg = config.resolve(deep_merge(FREE, CHAIN, {"integrator": {"duration": 0.5}, "metrics": {"steady_start": 0.25}}))
    lc, params, draw = scenario.build(cfg)
    scale = jnp.array([1.0, 1.3, np.nan])
    draws = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 3), draw)
    draws = draws._replace(truth=draws.truth._replace(masses=draws.truth.masses * scale[:, None]))
    summ_b, rec_b = runner.simulate_batch(lc, params, draws)
    flags = np.asarray(summ_b.flags)
    assert not flags[0] & metrics.NON_FINITE and not flags[1] & metrics.NON_FINITE
    assert flags[2] & metrics.NON_FINITE
    for i in range(2):
        d_i = jax.tree_util.tree_map(lambda x: x[i], draws)
        summ, rec = runner.simulate(lc, params, d_i)
        np.testing.assert_allclose(np.asarray(rec_b.p[i]), np.asarray(rec.p), atol=1e-10)
        np.testing.assert_allclose(np.asarray(rec_b.tau[i]), np.asarray(rec.tau), rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(np.asarray(rec_b.sigma[i]), np.asarray(rec.sigma), rtol=1e-8, atol=1e-12)
        assert float(summ_b.peak_tau_Nm[i]) == pytest.approx(float(summ.peak_tau_Nm), rel=1e-8)


def test_torque_limit_clips_the_initial_transient(x64):
    """The task starts 100 mm off p(0), so the unlimited cascade asks for a large torque at
    t = 0; controller.torque_limit bounds every joint, and the loop still settles."""
    m_free, _, _ = run_cached(FREE, EXACT, CHAIN)
    m_lim, _, rec = run_cached(FREE, EXACT, CHAIN, {"controller": {"torque_limit": 40.0}})
    assert m_free["peak_tau_Nm"] > 100.0
    assert m_lim["peak_tau_Nm"] <= 40.0 + 1e-9
    assert np.abs(rec.tau).max() <= 40.0 + 1e-9
    assert peak_sigma(rec) < 3e-3  # settled within the first second


@pytest.mark.slow  # ~100 s (the MJX cascade's program). The default run's siblings, per step against MuJoCo C and
# each other: tests/test_mjx_plant.py's test_euler_step_matches_mj_step_and_chain and
# test_rk4_step_of_a_two_joint_arm_matches_mj_step_and_chain
def test_chain_and_mjx_cascades_agree(x64):
    """The same sampled loop on both backends (one mj_step per 1 ms with tau and the tool force
    held): the MJX plant and the pure-JAX chain give the same closed loop to round-off over
    0.3 s, through the 100-mm initial transient and with the adaptation running."""
    short = {"integrator": {"duration": 0.3, "dtype": "float64"}, "metrics": {"steady_start": 0.1}}
    m_c, _, rc = run_cached(short, CHAIN)
    m_x, _, rx = run_cached(short, {"plant": {"kind": "mjx"}})
    assert m_c["status"] == m_x["status"] == "no_contact"
    # one step of either backend agrees with MuJoCo C to 1e-12 relative (tests/test_chain.py,
    # tests/test_mjx_plant.py); the loop (K_p, K_d) contracts, so round-off does not grow: 1e-11
    tol = 1e-11
    assert_same_loop(rx, rc, tol)
    assert m_x["peak_tau_Nm"] == pytest.approx(m_c["peak_tau_Nm"], rel=tol)


def test_a_sweep_of_the_cascade_draws_masses_and_equals_single_runs(x64, tmp_path):
    """The cheap sibling of tests/test_examples.py's test_ur5e_sphere_cascade_sweep_draws_masses
    (-m slow): a sweep on the chain plant with the link masses drawn (+-20 %, relative). Each
    draw's truth holds its own masses (in the drawn range, the draws.csv columns), they reach the
    plant (the draws' tracking costs differ), and the sweep's block program (vmapped, metrics in the scan)
    gives each draw's metrics as its single run through the recorded rollout (runner.simulate:
    the program of test_batched_cascade_equals_single_runs_and_flags_a_bad_draw, same config),
    to float64 round-off of batched against unbatched code (rtol 1e-8, as that test); and a NaN
    draw in the same block is flagged non_finite without touching its neighbour (as that test,
    -m slow, does through simulate_batch)."""
    from jaxhybrid.app import sweep
    from jaxhybrid.sweep import block
    case = deep_merge(FREE, CHAIN, {"integrator": {"duration": 0.5}, "metrics": {"steady_start": 0.25}})
    sw = sweep.resolve(deep_merge(case, {
        "uncertainty": {"masses": {"dist": "uniform", "mode": "relative", "low": 0.8, "high": 1.2}},
        "sweep": {"draws": 2, "block": 2, "chunk": 2}}))
    sweep.run(tmp_path / "s", sw, progress=False, figures=False)
    res = sweep.load(tmp_path / "s", 2)
    p = block.plan(sw)
    nums, keys, _ = block.numbers_for(sw, p, np.arange(2))
    draws = jax.vmap(lambda n, k: block.make_draw(p.config, p.basis, n, k))(block.batched(p, nums, 2), keys)
    nominal = np.asarray(config.resolve(case)["scenario"]["masses"], float)
    masses = np.asarray(draws.truth.masses)
    ratio = masses / nominal
    assert np.all((ratio >= 0.8) & (ratio <= 1.2)) and np.all(np.abs(ratio - 1.0) > 1e-6)
    assert not np.allclose(masses[0], masses[1])
    np.testing.assert_allclose(res["p.masses"], masses, rtol=1e-15)  # the drawn values, as run
    for i in range(2):
        summ = jax.tree_util.tree_map(np.asarray, runner.simulate(p.config, p.params,
                                                                  jax.tree_util.tree_map(lambda x: x[i], draws))[0])
        for k, v in summ._asdict().items():
            np.testing.assert_allclose(res[f"m.{k}"][i], v, rtol=1e-8, atol=1e-14, err_msg=k)
    # the peak torque is the first step's, the controller's (the same for both); the tracking is the plant's
    assert abs(res["m.cost_xi2"][0] - res["m.cost_xi2"][1]) > 1e-3 * res["m.cost_xi2"][0]
    # A draw with a NaN mass, through the same compiled block program: flagged non_finite, and its
    # neighbour's metrics are those of the sweep, bit for bit.
    bad = nums._replace(masses=nums.masses.copy())
    bad.masses[1, 0] = np.nan
    summ_bad, _ = jax.tree_util.tree_map(np.asarray, block.block_program(p.config, p.stride, p.drawn, p.params,
                                                                         p.basis, bad, keys))
    assert summ_bad.flags[1] & metrics.NON_FINITE and not summ_bad.flags[0] & metrics.NON_FINITE
    for k, v in summ_bad._asdict().items():
        assert np.array_equal(v[0], res[f"m.{k}"][0], equal_nan=True), k

"""Joint friction of the dynamic plants (issue 31, plants.friction): viscous damping and a
smoothed Coulomb law, stepped the same way by the chain and by MJX (float64).

References:
* a closed form: a 6R arm in zero gravity driven at its last joint only, whose last body is
  symmetric about that joint's axis (COM on it, the axis principal) and whose axis is normal to
  every other joint's at the pose, so the spinning body puts only a couple along that axis on
  the joints before it: they stay at rest, and the last joint is a rotor of inertia
  I = I_zz + armature. With damping b alone the implicit Euler step is the linear recursion
  v' = (I v + h tau) / (I + h b), whose k-th iterate is closed form; with Coulomb friction the
  rate settles where b v + F_c v / sqrt(v^2 + v_s^2) = tau (the creep below F_c, sliding above);
* MuJoCo XLA on the same file: the same rollout to round-off (both plants step the law the same
  way, through their own dynamics);
* the config's rules: the defaults are the model's dof_damping and dof_frictionloss.

Tolerances: the recursions are contractions (|dv'/dv| < 1), so the float64 round-off stays at
~eps x the steps' ~10 roundings relative to the state: 1e-12; the settled rates are compared
after 100 time constants of the slowest case (e^-100 of the start), to 1e-10 relative.
"""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxhybrid.app import config
from jaxhybrid.errors import ConfigError
from jaxhybrid.loop import scenario
from jaxhybrid.plants import arm, dynamic
from jaxhybrid.plants.friction import JointFriction, linearised, torque
from jaxhybrid.robot import model

H = 1e-3
I_ZZ, ARMATURE = 0.02, 0.01  # the last body's inertia about its axis, the joint's armature

ROTOR_XML = f"""<mujoco model="rotor6">
  <option timestep="{H}" gravity="0 0 0"/>
  <default><joint type="hinge" damping="0.3" frictionloss="1.5" armature="{ARMATURE}"/></default>
  <worldbody>
    <body name="b0" pos="0 0 0.1"><joint name="j0" axis="0 0 1"/>
      <inertial pos="0 0 0.05" mass="3" diaginertia="0.02 0.02 0.01"/>
      <body name="b1" pos="0 0.1 0.1"><joint name="j1" axis="0 1 0"/>
        <inertial pos="0.2 0 0" mass="2" diaginertia="0.01 0.03 0.03"/>
        <body name="b2" pos="0.4 0 0"><joint name="j2" axis="0 1 0"/>
          <inertial pos="0.15 0 0" mass="1.5" diaginertia="0.005 0.02 0.02"/>
          <body name="b3" pos="0.35 -0.1 0"><joint name="j3" axis="0 1 0"/>
            <inertial pos="0 0 0.03" mass="0.8" diaginertia="0.002 0.002 0.002"/>
            <body name="b4" pos="0 0 0.1"><joint name="j4" axis="0 0 1"/>
              <inertial pos="0 0 0.03" mass="0.8" diaginertia="0.002 0.002 0.002"/>
              <body name="b5" pos="0 -0.1 0.1" euler="0 90 0"><joint name="j5" axis="0 0 1"/>
                <inertial pos="0 0 0.04" mass="1.0" diaginertia="0.03 0.03 {I_ZZ}"/>
                <site name="tip" pos="0 0 0.08"/>
              </body></body></body></body></body></body>
  </worldbody>
  <keyframe><key name="home" qpos="0.3 -1 1.5 -0.5 0 0"/></keyframe>
</mujoco>"""


@pytest.fixture(autouse=True)
def _float64(x64):
    yield


@pytest.fixture(scope="module")
def rotor(tmp_path_factory):
    path = tmp_path_factory.mktemp("friction") / "rotor6.xml"
    path.write_text(ROTOR_XML)
    return str(path), arm.dynamics((str(path), "tip", None, None))


def _rollout(backend, dyn, cases, n_steps):
    """The last joint's rate and the other joints' largest |q| after n_steps of dynamic.step
    from rest at the home pose, per case (tau_6, b, F_c, v_s), through plants.dynamic.step."""
    q0 = jnp.asarray([0.3, -1.0, 1.5, -0.5, 0.0, 0.0])  # the last axis along x', normal to every other
    plant = (dynamic.ChainPlant("euler", dyn, True) if backend == "chain"
             else dynamic.MjxPlant("euler", H, "spring", dyn, joint_friction=True))

    def one(tau6, b, fc, vs):
        truth = dynamic.DynamicTruth(jnp.asarray(model.load(*dyn.key).a_k), jnp.asarray(dyn.mass0), None,
                                     jnp.zeros(()), q0,
                                     joint=JointFriction(jnp.full(6, b), jnp.full(6, fc), vs))
        tau = jnp.zeros(6).at[5].set(tau6)
        contact = dynamic.ContactState(jnp.zeros(3), jnp.zeros(()), jnp.zeros(3), jnp.zeros(()))

        def body(s, _):
            return plant.step(truth, s, tau, contact, H), None
        s, _ = jax.lax.scan(body, plant.init(truth), None, length=n_steps)
        return s.qd[5], jnp.max(jnp.abs(s.q[:5] - q0[:5])), s.qd
    return jax.jit(jax.vmap(one))(*(jnp.asarray(c, jnp.float64) for c in zip(*cases)))


def _settled(tau, b, fc, vs):
    """The root v of b v + F_c v / sqrt(v^2 + v_s^2) = tau (bisection: the left side increases)."""
    lo, hi = -abs(tau) / max(b, 1e-300) - 1.0 if b else -1e3, abs(tau) / max(b, 1e-300) + 1.0 if b else 1e3
    g = lambda v: b * v + fc * v / np.sqrt(v * v + vs * vs) - tau
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if g(mid) < 0 else (lo, mid)
    return 0.5 * (lo + hi)


# (tau_6, b, F_c, v_s): damping alone; creep below F_c both ways; sliding above it
CASES = [(1.0, 0.5, 0.0, 0.01), (1.0, 0.0, 2.0, 0.01), (-1.5, 0.0, 2.0, 0.05), (3.0, 0.5, 1.0, 0.01)]


def test_the_linearised_law_is_the_law_at_the_rate_and_its_slope():
    """tau_c - D qd = tau_f(qd), and D = -d tau_f / d qd (against JAX's derivative)."""
    jf = JointFriction(jnp.asarray([0.0, 0.3, 2.0]), jnp.asarray([1.5, 0.0, 4.0]), jnp.asarray(0.02))
    qd = jnp.asarray([0.013, -0.7, 0.0])
    D, tau_c = linearised(jf, qd)
    np.testing.assert_allclose(tau_c - D * qd, torque(jf, qd), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(D, -jnp.diag(jax.jacfwd(lambda v: torque(jf, v))(qd)), rtol=1e-14)
    assert float(jnp.sum(qd * torque(jf, qd))) < 0.0  # it dissipates


def test_chain_plant_friction_has_the_closed_form_rates(rotor):
    """Damping alone: the last joint's rate is the implicit Euler recursion's closed form at every
    horizon; with Coulomb friction it settles at the root of b v + F_c sigma(v) = tau: a creep
    v_s r / sqrt(1 - r^2) below F_c (r = tau / F_c), sliding above; the other joints stay put."""
    _, dyn = rotor
    I = I_ZZ + ARMATURE
    n = 6000  # 100 time constants of the slowest case, I / (b + F_c sigma'(v)) <= I / b = 0.06 s
    v, others, _ = _rollout("chain", dyn, CASES, n)
    assert float(jnp.max(others)) < 1e-12
    tau, b = CASES[0][:2]
    rho = I / (I + H * b)
    closed = tau / b * (1.0 - rho ** n)  # v_k = v* (1 - rho^k) from rest, v* = tau / b
    np.testing.assert_allclose(float(v[0]), closed, rtol=1e-12)
    for k, (tau, b, fc, vs) in enumerate(CASES[1:], 1):
        np.testing.assert_allclose(float(v[k]), _settled(tau, b, fc, vs), rtol=1e-10)
    r = CASES[1][0] / CASES[1][2]
    np.testing.assert_allclose(float(v[1]), CASES[1][3] * r / np.sqrt(1 - r * r), rtol=1e-10)


def test_chain_and_mjx_step_the_same_friction(rotor):
    """MJX on the same file (its frictionloss row dropped, the implicit damping kept although the
    model's own damping is replaced) and the chain: the same 300 steps to round-off, every case."""
    path, dyn = rotor
    assert not np.any(dynamic.robot_mujoco(dyn).dof_frictionloss)  # the plants' law replaces MuJoCo's
    mx = dynamic.MjxPlant("euler", H, "spring", dyn, joint_friction=True).model(np.float64)
    assert not int(mx.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    _, _, qd_c = _rollout("chain", dyn, CASES, 300)
    _, _, qd_x = _rollout("mjx", dyn, CASES, 300)
    np.testing.assert_allclose(qd_x, qd_c, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(qd_c))))


def test_joint_friction_defaults_to_the_model_and_is_refused_on_the_kinematic_plant(rotor):
    path, _ = rotor
    base = {"robot": {"model": path, "tool": "tip"}, "surface": {"kind": "plane"}}
    cfg = config.resolve(None, {**base, "plant": {"kind": "chain"}})
    assert cfg["scenario"]["joint_damping"] == [0.3] * 6 and cfg["scenario"]["joint_friction"] == [1.5] * 6
    assert scenario.make_config(cfg).joint_friction
    kin = config.resolve(None, base)
    assert kin["scenario"]["joint_friction"] == [0.0] * 6 and not scenario.make_config(kin).joint_friction
    with pytest.raises(ConfigError, match="plant.kind") as e:
        config.resolve(None, {**base, "scenario": {"joint_friction": 2.0}})
    assert e.value.field == "scenario.joint_friction"
    own = config.resolve(None, {**base, "plant": {"kind": "chain"}, "scenario": {"joint_friction": [0, 0, 0, 0, 0, 1]}})
    assert own["scenario"]["joint_friction"] == [0.0] * 5 + [1.0]
    paper = config.resolve(None, {"plant": {"kind": "chain"}})
    assert paper["scenario"]["joint_damping"] == [0.0] * 6 and not scenario.make_config(paper).joint_friction

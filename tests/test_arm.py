"""plants.arm (the per-draw true model) against MuJoCo models compiled with the same link
lengths and masses (float64)."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxhybrid.robot.mjcf import LINK_MASSES, arm_mjcf
from jaxhybrid.plants import arm, chain

RNG = np.random.default_rng(3)
EPS = float(np.finfo(np.float64).eps)
# float64 through a 6-body recursion (~40 roundings): 64 eps relative, against the same model in C
TOL = 64 * EPS


def _draws(n=3):
    links = RNG.uniform(0.1, 0.35, (n, 3))
    masses = LINK_MASSES * RNG.uniform(0.5, 1.5, (n, 6))
    return links, masses


def test_traced_parameters_match_compiled_mjcf(x64):
    links, masses = _draws()
    q = RNG.uniform(-3, 3, 6)
    qd = RNG.uniform(-2, 2, 6)

    @jax.jit
    @jax.vmap
    def ours(l, m):
        cm = arm.chain_model(l, m)
        return chain.mass_matrix(cm, jnp.asarray(q)), chain.bias_forces(cm, jnp.asarray(q), jnp.asarray(qd))

    M, b = ours(jnp.asarray(links), jnp.asarray(masses))
    for i in range(len(links)):
        m = mujoco.MjModel.from_xml_string(arm_mjcf(links[i], masses=masses[i]))
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        Mref = np.zeros((6, 6))
        mujoco.mj_fullM(m, d, Mref)
        np.testing.assert_allclose(np.asarray(M[i]), Mref, rtol=TOL, atol=TOL * np.abs(Mref).max())
        np.testing.assert_allclose(np.asarray(b[i]), d.qfrc_bias, rtol=TOL, atol=TOL * np.abs(d.qfrc_bias).max())
        # And the traced fields are exactly those MuJoCo compiled.
        cm = arm.chain_model(jnp.asarray(links[i]), jnp.asarray(masses[i]))
        np.testing.assert_allclose(np.asarray(cm.body_pos), m.body_pos[1:], atol=1e-15)
        np.testing.assert_allclose(np.asarray(cm.body_inertia), m.body_inertia[1:], rtol=4 * EPS)  # m r^2 products
        np.testing.assert_allclose(np.asarray(cm.body_ipos), m.body_ipos[1:], atol=1e-15)


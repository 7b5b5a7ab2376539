"""plants.arm (the per-draw true model) against MuJoCo models compiled with the same link
lengths and masses (float64): the shipped paper arm's solid-cylinder links, whose inertias follow
their drawn lengths, against the MJCF that robot.mjcf.arm_mjcf writes for those lengths."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxhybrid.robot import model
from jaxhybrid.robot.mjcf import LINK_MASSES, arm_mjcf
from jaxhybrid.plants import arm, chain, dynamic
from jaxhybrid.plants.dynamic import DynamicTruth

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

    dyn = arm.paper()

    @jax.jit
    @jax.vmap
    def ours(l, m):
        I, kin = dynamic.chain_plant_model(DynamicTruth(l, m, None, None, None), dyn)
        return chain.mass_matrix(I, jnp.asarray(q), kin), chain.bias_forces(I, jnp.asarray(q), jnp.asarray(qd), kin)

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
        # And the MuJoCo C model of the draw (plants.arm.mujoco_model_at: the file's model with the
        # rule applied) is the one compiled from the MJCF written at those lengths and masses.
        loaded = model.load("paper")
        mm = arm.mujoco_model_at(dyn, loaded, model.compile_loaded(loaded), links[i], masses[i])
        for f in ("body_pos", "body_ipos", "body_iquat", "site_pos"):
            np.testing.assert_allclose(getattr(mm, f), getattr(m, f), atol=1e-15, err_msg=f)
        for f in ("body_mass", "body_inertia"):  # m r^2 products, and the scale masses / mass0
            np.testing.assert_allclose(getattr(mm, f), getattr(m, f), rtol=4 * EPS, err_msg=f)
        # The controller's a_d at those numbers is MuJoCo's (its inertial moved to the body origin).
        a_d = np.asarray(arm.parameters_of(dyn, links[i], masses[i])).reshape(6, 11)
        np.testing.assert_allclose(a_d[:, 0], m.body_mass[1:], rtol=4 * EPS)
        np.testing.assert_allclose(a_d[:, 1:4], m.body_mass[1:, None] * m.body_ipos[1:], atol=TOL)


def test_a_solid_cylinder_is_checked_where_the_model_is_read():
    """A solid_cylinder numeric on a body that does not move, or with a radius that is not a
    positive number, is a ConfigError naming it."""
    import pytest
    from jaxhybrid.errors import ConfigError
    text = model.model_path("paper").read_text()
    bad = text.replace('name="solid_cylinder/link2" data="0.04"', 'name="solid_cylinder/link2" data="-1"')
    with pytest.raises(ConfigError, match="solid_cylinder/link2.*radius"):
        arm.dynamics_from_mjmodel(mujoco.MjModel.from_xml_string(bad), model.load("paper"))
    bad = text.replace('name="solid_cylinder/link2"', 'name="solid_cylinder/nowhere"')
    with pytest.raises(ConfigError, match="solid_cylinder/nowhere.*names no body"):
        arm.dynamics_from_mjmodel(mujoco.MjModel.from_xml_string(bad), model.load("paper"))


def test_the_shipped_paper_arm_is_the_generators():
    """robot/models/paper.xml is what robot.mjcf.arm_mjcf writes at the paper's lengths (SPEC §2)."""
    from jaxhybrid.robot.kinematics import LINKS_PAPER
    assert model.model_path("paper").read_text() == arm_mjcf(LINKS_PAPER)



def test_parameter_labels_are_read_from_the_model():
    """<text name="label/NAME"> labels a kinematic parameter (the paper's l_1, l_2, l_3); without
    one there is none (the figures then use the name)."""
    assert model.load("paper").labels == ("l_1", "l_2", "l_3")
    ur5e = model.load("ur5e")
    assert ur5e.labels == (None,) * ur5e.robot.n_k
    spec = mujoco.MjSpec.from_file(str(model.model_path("ur5e")))
    spec.add_text(name=f"label/{ur5e.robot.parameters[1]}", data="a_2")
    labelled = model.from_mjmodel(spec.compile(), ur5e.robot.tool.name)
    assert labelled.labels[1] == "a_2" and labelled.labels[0] is None

"""Any real model in (issue 31 item 5): a tool placed on a body (``tool_offset``, ``tool_quat``) for a
model without a tool site, and a URDF from ROS (compiled by MuJoCo, every link a body, its effort
and velocity limits read), against the same arm written in MJCF and against MuJoCo C."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxhybrid.app import config
from jaxhybrid.errors import ConfigError
from jaxhybrid.robot import kinematics, model

# A 6R arm as ROS writes it: joint origins with rpy, a fixed tool0 link, meshes under package://,
# effort and velocity limits, one continuous joint.
URDF = """<?xml version="1.0"?>
<robot name="six_r">
  <link name="base_link">
    <visual><geometry><mesh filename="package://six_r_description/meshes/base.dae"/></geometry></visual>
    <collision><geometry><mesh filename="package://six_r_description/meshes/base.stl"/></geometry></collision>
    <inertial><mass value="4.0"/><origin xyz="0 0 0.05"/>\
<inertia ixx="0.0044" ixy="0" ixz="0" iyy="0.0044" iyz="0" izz="0.0072"/></inertial>
  </link>
{links}
  <link name="tool0"/>
{joints}
  <joint name="tool0_fixed" type="fixed"><parent link="link6"/><child link="tool0"/>
    <origin xyz="0 0.0823 0.011" rpy="-1.570796327 0 0"/></joint>
</robot>
"""
# (xyz, rpy, axis) of joint i's origin in its parent link
JOINTS = [((0, 0, 0.1625), (0, 0, 0), (0, 0, 1)),
          ((0, 0.138, 0), (0, 1.570796327, 0), (0, 1, 0)),
          ((0, -0.131, 0.425), (0, 0, 0), (0, 1, 0)),
          ((0, 0, 0.3922), (0, 1.570796327, 0), (0, 1, 0)),
          ((0, 0.127, 0), (0.1, -0.2, 0.3), (0, 0, 1)),
          ((0, 0, 0.0997), (0, 0, 0), (0, 1, 0))]


def urdf_text(effort=150.0, velocity=3.14):
    links = "\n".join(
        f'  <link name="link{i + 1}"><inertial><mass value="{3.0 - 0.3 * i}"/><origin xyz="0 0 0.05" rpy="0 0 0"/>'
        f'<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.005"/></inertial>'
        f'<collision><geometry><cylinder radius="0.04" length="0.1"/></geometry></collision></link>'
        for i in range(6))
    joints = []
    for i, (xyz, rpy, axis) in enumerate(JOINTS):
        kind = "continuous" if i == 5 else "revolute"
        limit = (f'<limit effort="{effort}" velocity="{velocity}"/>' if kind == "continuous" else
                 f'<limit lower="-3.0" upper="3.0" effort="{effort}" velocity="{velocity}"/>')
        joints.append(f'  <joint name="j{i + 1}" type="{kind}"><parent link="{"base_link" if i == 0 else f"link{i}"}"/>'
                      f'<child link="link{i + 1}"/><origin xyz="{" ".join(map(str, xyz))}"'
                      f' rpy="{" ".join(map(str, rpy))}"/>'
                      f'<axis xyz="{" ".join(map(str, axis))}"/>{limit}</joint>')
    return URDF.format(links=links, joints="\n".join(joints))


def mjcf_twin(tool_site: bool = True) -> str:
    """The same arm in MJCF, written the Menagerie way (nested bodies, euler angles), with the tool
    as a site on link6 (or without any site)."""
    def body(i):
        xyz, rpy, axis = JOINTS[i]
        inner = body(i + 1) if i + 1 < 6 else (
            '<body name="tool0" pos="0 0.0823 0.011" euler="-1.570796327 0 0">'
            + ('<site name="tool" pos="0 0 0"/>' if tool_site else '') + '</body>')
        return (f'<body name="link{i + 1}" pos="{" ".join(map(str, xyz))}" euler="{" ".join(map(str, rpy))}">'
                f'<inertial pos="0 0 0.05" mass="{3.0 - 0.3 * i}" diaginertia="0.01 0.01 0.005"/>'
                f'<joint name="j{i + 1}" axis="{" ".join(map(str, axis))}"/>{inner}</body>')
    return ('<mujoco><compiler angle="radian" eulerseq="XYZ"/><worldbody><body name="base_link">'
            '<inertial pos="0 0 0.05" mass="4" diaginertia="0.0044 0.0044 0.0072"/>'
            + body(0) + '</body></worldbody><keyframe><key name="home" qpos="0 -1.2 1.5 -1.9 -1.57 0"/></keyframe>'
            '</mujoco>')


def _poses(loaded, thetas):
    f = jax.jit(jax.vmap(lambda q: kinematics.tool_pose(loaded.robot, q, jnp.asarray(loaded.a_k))))
    return f(jnp.asarray(thetas))


def test_a_urdf_and_the_same_arm_in_mjcf_have_the_same_kinematics(tmp_path, x64):
    """At 20 random postures (float64): the tool pose of the URDF (its tool0 link, tool_offset 0)
    equals the MJCF twin's tool site to 1e-12, and both equal MuJoCo C's site pose of the URDF."""
    (tmp_path / "six_r.urdf").write_text(urdf_text())
    (tmp_path / "six_r.xml").write_text(mjcf_twin())
    u = model.load(str(tmp_path / "six_r.urdf"), model.ToolMount("tool0"))
    x = model.load(str(tmp_path / "six_r.xml"), "tool")
    assert u.robot.joints == x.robot.joints == tuple(f"j{i}" for i in range(1, 7))
    thetas = np.random.default_rng(0).uniform(-3.0, 3.0, (20, 6))
    (pu, Ru), (px, Rx) = _poses(u, thetas), _poses(x, thetas)
    np.testing.assert_allclose(pu, px, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Ru, Rx, rtol=0, atol=1e-12)
    m = model.compile_loaded(u)
    d = mujoco.MjData(m)
    for q, p, R in zip(thetas, np.asarray(pu), np.asarray(Ru)):
        d.qpos[list(u.qpos_index)] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.site_xpos[u.site_id], p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(d.site_xmat[u.site_id].reshape(3, 3), R, rtol=0, atol=1e-12)


def test_a_urdf_gives_its_effort_and_velocity_limits_and_its_ranges(tmp_path):
    (tmp_path / "six_r.urdf").write_text(urdf_text(effort=87.0, velocity=2.175))
    lim = model.load(str(tmp_path / "six_r.urdf"), model.ToolMount("tool0")).limits
    assert lim.torque == (87.0,) * 6 and lim.velocity == (2.175,) * 6
    assert lim.joint_range[:5] == ((-3.0, 3.0),) * 5 and lim.joint_range[5] == (-np.inf, np.inf)  # continuous


def test_a_tool_on_a_body_is_the_site_at_the_same_place(tmp_path, x64):
    """tool = 'link6', tool_offset and tool_quat placing it where the twin's site is (tool0's pos and
    rotation in link6): the same tool pose; the config resolves and runs its checks."""
    (tmp_path / "with.xml").write_text(mjcf_twin())
    (tmp_path / "bare.xml").write_text(mjcf_twin(tool_site=False))
    q = np.zeros(4)
    mujoco.mju_euler2Quat(q, np.array([-1.570796327, 0.0, 0.0]), "XYZ")
    mounted = model.load(str(tmp_path / "bare.xml"), model.ToolMount("link6", (0.0, 0.0823, 0.011), tuple(q)))
    site = model.load(str(tmp_path / "with.xml"), "tool")
    thetas = np.random.default_rng(1).uniform(-3.0, 3.0, (10, 6))
    (pm, Rm), (ps, Rs) = _poses(mounted, thetas), _poses(site, thetas)
    np.testing.assert_allclose(pm, ps, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Rm, Rs, rtol=0, atol=1e-12)
    cfg = config.resolve({"robot": {"model": str(tmp_path / "bare.xml"), "tool": "link6",
                                    "tool_offset": [0.0, 0.0823, 0.011], "tool_quat": q.tolist()}})
    assert cfg["robot"]["tool_offset"] == [0.0, 0.0823, 0.011]


def test_a_model_without_the_site_says_how_to_place_the_tool(tmp_path):
    (tmp_path / "bare.xml").write_text(mjcf_twin(tool_site=False))
    with pytest.raises(ConfigError, match="it has no sites; or name a body .* robot.tool_offset") as e:
        config.resolve({"robot": {"model": str(tmp_path / "bare.xml")}})
    assert e.value.field == "robot.tool"
    with pytest.raises(ConfigError, match="it has a <body name='link6'>: put the tool on it with robot.tool_offset"):
        config.resolve({"robot": {"model": str(tmp_path / "bare.xml"), "tool": "link6"}})
    with pytest.raises(ConfigError, match="no <body name='link7'>.*did you mean 'link6'") as e:
        config.resolve({"robot": {"model": str(tmp_path / "bare.xml"), "tool": "link7", "tool_offset": [0, 0, 0]}})
    with pytest.raises(ConfigError) as e:
        config.resolve({"robot": {"model": str(tmp_path / "bare.xml"), "tool": "link6", "tool_quat": [1, 0, 0, 0]}})
    assert e.value.field == "robot.tool_quat"

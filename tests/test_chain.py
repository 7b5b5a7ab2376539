"""jaxhybrid.plants.chain against MuJoCo C on the generated MJCF (float64, tolerance 1e-12).

Each model's functions are jitted once (the model closed over, so its constants fold) and
vmapped over the random states. Contacts are disabled in the MuJoCo models (the tool tip
can touch the floor at random q; the chain has no constraints), and non-zero joint damping
is set so that the damping terms are exercised.
"""
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxhybrid.robot.mjcf import arm_mjcf
from jaxhybrid.plants import chain

# float64 eps (2.2e-16) x cond(M) (<= 120 on these states, mj_fullM) x ~40 roundings of a 6-body
# recursion: qacc = M^-1 (...) to ~1e-12 relative; the kinematic and inverse-dynamics terms to ~1e-14.
TOL = 1e-12
EPS32 = float(np.finfo(np.float32).eps)
N_STATES = 10
N_STEPS = 10
LINKS = [np.array([0.2794, 0.2286, 0.0923]),
         np.round(np.random.default_rng(7).uniform(0.1, 0.35, 3), 4)]
DAMPING = np.array([0.3, 0.25, 0.2, 0.15, 0.1, 0.05])


def _close(ours, ref, name=""):
    """|ours - ref| <= TOL max(|ref|, 1) elementwise (relative, absolute near zero)."""
    ours, ref = np.asarray(ours), np.asarray(ref)
    assert ours.shape == ref.shape, (name, ours.shape, ref.shape)
    err = np.abs(ours - ref) / np.maximum(np.abs(ref), 1.0)
    assert np.all(err <= TOL), f"{name}: max scaled error {err.max():.3e}"


def _arm_model(links, damping=DAMPING):
    m = mujoco.MjModel.from_xml_string(arm_mjcf(links))
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    m.dof_damping[:] = damping
    return m


def _generic_mjcf(seed=3) -> str:
    """A serial chain of 6 hinges with tilted axes, off-origin anchors, joint refs, general
    body/inertial/site orientations and a tilted gravity (exercises every model field)."""
    rng = np.random.default_rng(seed)
    f = lambda v: " ".join(repr(float(x)) for x in np.ravel(v))
    unit = lambda v: v / np.linalg.norm(v)
    lines = ['<mujoco model="generic_chain">',
             '  <option timestep="0.002" gravity="0.4 -0.3 -9.6"/>', "  <worldbody>"]
    for i in range(6):
        ind = "    " + "  " * i
        lines.append(f'{ind}<body name="b{i + 1}" pos="{f(rng.uniform(-0.2, 0.2, 3))}"'
                     f' quat="{f(unit(rng.normal(size=4)))}">')
        inertia = rng.uniform(0.01, 0.02, 3)
        lines.append(f'{ind}  <inertial pos="{f(rng.uniform(-0.05, 0.05, 3))}"'
                     f' quat="{f(unit(rng.normal(size=4)))}" mass="{f(rng.uniform(0.5, 2.0))}"'
                     f' diaginertia="{f(inertia)}"/>')
        axis = [0.0, 0.0, -1.0] if i == 2 else unit(rng.normal(size=3))
        lines.append(f'{ind}  <joint name="j{i + 1}" type="hinge" axis="{f(axis)}"'
                     f' pos="{f(rng.uniform(-0.03, 0.03, 3))}" ref="{f(rng.uniform(-1, 1))}"'
                     f' damping="{f(rng.uniform(0.0, 0.3))}" armature="{f(rng.uniform(0.0, 0.02))}"/>')
    lines.append(f'{ind}  <site name="tool" pos="{f(rng.uniform(-0.1, 0.1, 3))}"'
                 f' quat="{f(unit(rng.normal(size=4)))}"/>')
    for i in reversed(range(6)):
        lines.append("    " + "  " * i + "</body>")
    lines += ["  </worldbody>", "  <actuator>"]
    lines += [f'    <motor joint="j{i + 1}"/>' for i in range(6)]
    lines += ["  </actuator>", "</mujoco>"]
    return "\n".join(lines)


def _states(seed=0, n=N_STATES):
    rng = np.random.default_rng(seed)
    return dict(q=rng.uniform(-np.pi, np.pi, (n, 6)), qd=rng.normal(size=(n, 6)),
                tau=rng.normal(size=(n, 6)), qdd=rng.normal(size=(n, 6)), f=rng.normal(size=(n, 3)))


def _ours_all(cm, h, q, qd, tau, qdd, f):
    fk = chain.forward_kinematics(cm, q)
    jacp, jacr = chain.tool_jacobian(cm, q)
    return dict(
        fk=fk, M=chain.mass_matrix(cm, q), bias=chain.bias_forces(cm, q, qd),
        passive=chain.passive_forces(cm, qd), jacp=jacp, jacr=jacr,
        qacc=chain.forward_dynamics(cm, q, qd, tau),
        qacc_f=chain.forward_dynamics(cm, q, qd, tau, f_ext_tool=f),
        inverse=chain.inverse_dynamics(cm, q, qd, qdd),
        inverse_discrete=chain.inverse_dynamics(cm, q, qd, qdd, discrete_dt=h))


def _tool_xfrc(m, d, sid, f):
    """xfrc_applied row (force at the COM + torque) equivalent to force f at the tool site."""
    b = m.site_bodyid[sid]
    return np.r_[f, np.cross(d.site_xpos[sid] - d.xipos[b], f)]


def _mujoco_all(m, s):
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
    last = m.nbody - 1
    d = mujoco.MjData(m)
    out = {k: [] for k in ("xmat", "xpos", "xipos", "xaxis", "xanchor", "site_xpos", "site_xmat",
                           "M", "bias", "passive", "jacp", "jacr", "qacc", "qacc_f", "inverse",
                           "inverse_discrete")}
    for i in range(len(s["q"])):
        d.qpos[:], d.qvel[:], d.ctrl[:] = s["q"][i], s["qd"][i], s["tau"][i]
        d.xfrc_applied[:] = 0.0
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, jacr, sid)
        vals = dict(xmat=d.xmat[1:].reshape(-1, 3, 3), xpos=d.xpos[1:], xipos=d.xipos[1:],
                    xaxis=d.xaxis, xanchor=d.xanchor, site_xpos=d.site_xpos[sid],
                    site_xmat=d.site_xmat[sid].reshape(3, 3), M=M, bias=d.qfrc_bias,
                    passive=d.qfrc_passive, jacp=jacp, jacr=jacr, qacc=d.qacc)
        for k, v in vals.items():
            out[k].append(np.array(v))
        d.xfrc_applied[last] = _tool_xfrc(m, d, sid, s["f"][i])
        mujoco.mj_forward(m, d)
        out["qacc_f"].append(d.qacc.copy())
        d.xfrc_applied[:] = 0.0
        mujoco.mj_forward(m, d)
        d.qacc[:] = s["qdd"][i]
        mujoco.mj_inverse(m, d)
        out["inverse"].append(d.qfrc_inverse.copy())
        # discrete inverse of the (implicit-damping) Euler step
        integ, enable = m.opt.integrator, m.opt.enableflags
        m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
        m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_INVDISCRETE)
        mujoco.mj_inverse(m, d)
        out["inverse_discrete"].append(d.qfrc_inverse.copy())
        m.opt.integrator, m.opt.enableflags = integ, enable
    return {k: np.stack(v) for k, v in out.items()}


def _compare_all(m, jit=True):
    cm = chain.chain_from_mujoco(m)
    s = _states()
    fn = jax.vmap(functools.partial(_ours_all, cm, m.opt.timestep))
    fn = jax.jit(fn) if jit else fn
    ours = jax.tree_util.tree_map(np.asarray, fn(s["q"], s["qd"], s["tau"], s["qdd"], s["f"]))
    ref = _mujoco_all(m, s)
    for k in chain.ChainKinematics._fields:
        _close(getattr(ours["fk"], k), ref[k], k)
    for k in ("M", "bias", "passive", "jacp", "jacr", "qacc", "qacc_f", "inverse",
              "inverse_discrete"):
        _close(ours[k], ref[k], k)
    # the damping matters (so the passive/implicit terms are really tested)
    assert np.abs(ref["inverse_discrete"] - ref["inverse"]).max() > 1e-6
    return cm, s


@pytest.mark.parametrize("links", LINKS, ids=["paper", "random"])
def test_dynamics_match_mujoco(x64, links):
    m = _arm_model(links)
    cm, _ = _compare_all(m)
    # model fields are MuJoCo's
    assert cm.mass.shape == (6,) and cm.body_rot.shape == (6, 3, 3)
    np.testing.assert_allclose(cm.dof_armature, 0.01)
    np.testing.assert_allclose(cm.gravity, [0.0, 0.0, -9.81])


def test_generic_chain_matches_mujoco(x64):
    """Tilted axes, joint anchors off the body origin, joint refs (q - qpos0), general
    inertial/site frames, tilted gravity. Run eagerly: with few structural zeros to fold,
    compiling this model's program takes ~20 s."""
    m = mujoco.MjModel.from_xml_string(_generic_mjcf())
    assert np.any(m.qpos0 != 0) and np.any(m.jnt_pos != 0)
    _compare_all(m, jit=False)


def _rollout(cm, integrator, dt, q, qd, tau, f):
    def body(_, s):
        return chain.step(cm, s[0], s[1], tau, dt, f_ext_tool=f, integrator=integrator)
    return jax.lax.fori_loop(0, N_STEPS, body, (q, qd))


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_step_matches_mj_step(x64, integrator):
    """N_STEPS steps against mj_step. Euler with a tool force (held fixed at the tool site;
    MuJoCo's xfrc_applied is re-set before each step, which is exact for Euler); RK4 with
    joint torques only (xfrc_applied cannot follow the site within an RK4 step)."""
    m = _arm_model(LINKS[0])
    m.opt.integrator = (mujoco.mjtIntegrator.mjINT_EULER if integrator == "euler"
                        else mujoco.mjtIntegrator.mjINT_RK4)
    cm = chain.chain_from_mujoco(m)
    s = _states(seed=1)
    s["qd"] *= 2.0  # visible velocities and accelerations over 10 ms
    use_f = integrator == "euler"
    dt = float(m.opt.timestep)
    if use_f:
        fn = jax.vmap(lambda q, qd, tau, f: _rollout(cm, integrator, dt, q, qd, tau, f))
        args = (s["q"], s["qd"], s["tau"], s["f"])
    else:
        fn = jax.vmap(lambda q, qd, tau: _rollout(cm, integrator, dt, q, qd, tau, None))
        args = (s["q"], s["qd"], s["tau"])
    q1, qd1 = map(np.asarray, jax.jit(fn)(*args))

    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
    d = mujoco.MjData(m)
    for i in range(N_STATES):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.ctrl[:] = s["q"][i], s["qd"][i], s["tau"][i]
        for _ in range(N_STEPS):
            if use_f:
                mujoco.mj_kinematics(m, d)
                mujoco.mj_comPos(m, d)
                d.xfrc_applied[m.nbody - 1] = _tool_xfrc(m, d, sid, s["f"][i])
            mujoco.mj_step(m, d)
        assert np.abs(d.qpos - s["q"][i]).max() > 1e-3  # it moved
        _close(q1[i], d.qpos, f"{integrator} qpos[{i}]")
        _close(qd1[i], d.qvel, f"{integrator} qvel[{i}]")


def test_traced_model_and_explicit_eulerdamp(x64):
    """The model as traced arrays (no constant folding; eager vmap, no compile) gives the
    same numbers, and mjDSBL_EULERDAMP (explicit damping in Euler) is honoured."""
    m = _arm_model(LINKS[1])
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    cm = jax.tree_util.tree_map(jnp.asarray, chain.chain_from_mujoco(m))
    assert float(cm.eulerdamp) == 0.0
    s = _states(seed=2, n=3)
    dt = float(m.opt.timestep)
    q1, qd1 = jax.vmap(lambda q, qd, tau, f: chain.step(cm, q, qd, tau, dt, f_ext_tool=f),
                       )(s["q"], s["qd"], s["tau"], s["f"])
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
    d = mujoco.MjData(m)
    for i in range(3):
        d.qpos[:], d.qvel[:], d.ctrl[:] = s["q"][i], s["qd"][i], s["tau"][i]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        d.xfrc_applied[m.nbody - 1] = _tool_xfrc(m, d, sid, s["f"][i])
        mujoco.mj_step(m, d)
        _close(q1[i], d.qpos, "qpos")
        _close(qd1[i], d.qvel, "qvel")


def test_float32():
    """float32 model and state: float32 results close to MuJoCo's double precision."""
    m = _arm_model(LINKS[0])
    cm = chain.chain_from_mujoco(m, np.float32)
    s = _states(seed=4)
    f32 = {k: v.astype(np.float32) for k, v in s.items()}
    fn = jax.jit(jax.vmap(lambda q, qd, tau: (chain.forward_dynamics(cm, q, qd, tau),
                                              chain.forward_kinematics(cm, q).site_xpos)))
    qacc, p = fn(f32["q"], f32["qd"], f32["tau"])
    assert qacc.dtype == jnp.float32 and p.dtype == jnp.float32
    d = mujoco.MjData(m)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
    M = np.zeros((6, 6))
    for i in range(N_STATES):
        d.qpos[:], d.qvel[:], d.ctrl[:] = f32["q"][i], f32["qd"][i], f32["tau"][i]
        mujoco.mj_forward(m, d)
        # the tool site through 6 float32 rotations: ~8 roundings of the reach (l1 + l2 + l3)
        np.testing.assert_allclose(p[i], d.site_xpos[sid], atol=8 * EPS32 * LINKS[0].sum())
        mujoco.mj_fullM(m, d, M)
        scale = max(1.0, np.abs(d.qacc).max())
        # the solve M qacc = tau - bias loses cond(M); x 4 for the bias and the factorisation
        np.testing.assert_allclose(qacc[i], d.qacc, atol=4 * EPS32 * np.linalg.cond(M) * scale)


def test_rejects_unsupported_models():
    def mjcf(body, extra=""):
        return (f'<mujoco><worldbody>{body}</worldbody>{extra}</mujoco>')
    hinge = '<joint type="hinge"/><geom size="0.1" mass="1"/>'
    site = '<site name="tool"/>'
    ok = mjcf(f'<body>{hinge}<body pos="0 0 1">{hinge}{site}</body></body>')
    cm = chain.chain_from_mujoco(mujoco.MjModel.from_xml_string(ok))
    assert cm.mass.shape == (2,)
    bad = {
        "branched": mjcf(f'<body>{hinge}{site}</body><body>{hinge}</body>'),
        "ball joint": mjcf(f'<body><joint type="ball"/><geom size="0.1"/>{site}</body>'),
        "two hinges": mjcf(f'<body>{hinge}<joint type="hinge" axis="1 0 0"/>{site}</body>'),
        "no joint": mjcf(f'<body>{hinge}<body pos="0 0 1"><geom size="0.1"/>{site}</body></body>'),
        "site not on last body": mjcf(f'<body>{hinge}{site}<body pos="0 0 1">{hinge}</body></body>'),
        "no site": mjcf(f'<body>{hinge}</body>'),
        "spring": mjcf(f'<body><joint type="hinge" stiffness="1"/><geom size="0.1"/>{site}</body>'),
    }
    message = {
        "branched": r"not a serial chain: body 2 has parent 0",
        "ball joint": r"expected 1 joints/dofs for 1 bodies, got njnt=1, nv=3, nq=4",
        "two hinges": r"expected 1 joints/dofs for 1 bodies, got njnt=2, nv=2",
        "no joint": r"expected 2 joints/dofs for 2 bodies, got njnt=1",
        "site not on last body": r"site 'tool' must be on the last body of the chain",
        "no site": r"no site named 'tool'",
        "spring": r"unsupported non-zero model features: \['jnt_stiffness'\]",
    }
    assert set(message) == set(bad)
    for name, xml in bad.items():
        with pytest.raises(ValueError, match=message[name]):
            chain.chain_from_mujoco(mujoco.MjModel.from_xml_string(xml))
    with pytest.raises(ValueError, match=r"unknown integrator 'midpoint' \(expected 'euler' or 'rk4'\)"):
        chain.step(cm, jnp.zeros(2), jnp.zeros(2), jnp.zeros(2), 1e-3, integrator="midpoint")

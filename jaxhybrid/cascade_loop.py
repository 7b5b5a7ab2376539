"""The closed loop of the dynamic cascade (paper §5): dynamic plant + kinematic hybrid controller
+ adaptive Slotine–Li, as pure functions with the API of :mod:`jaxhybrid.closed_loop`.

Sampled data with MuJoCo's semantics (SPEC §7: "for the MJX plant use MuJoCo's
integrators"): at the start of each step the controller reads the measurement, sets the
torque (held over the step, like ``ctrl``) and advances its own state by explicit Euler; the
plant takes one ``mj_step`` (``LoopConfig.plant_integrator``: MuJoCo's semi-implicit Euler or
RK4) with the torque and the contact force of the state being stepped. The ``chain`` and
``mjx`` backends therefore run the same discrete loop and agree to round-off.

``LoopConfig.plant_contact = "native"`` (mjx only) replaces the spring by MuJoCo's own contact
(plants.dynamic): the draw's model is built once in :func:`init` and carried in the plant
state, and the sensor reads the contact force of the previous step's forward pass.
"""
from __future__ import annotations

import functools

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import metrics
from .closed_loop import Draw, LoopConfig, Params, Probe, Record, probe_from, record_period
from .control import cascade
from .plants import dynamic as plant
from .plants.contact import sensor_noise


class LoopState(NamedTuple):
    plant: plant.DynamicPlantState
    ctrl: cascade.CascadeState
    k: jax.Array
    acc: metrics.Accumulators


def options(config: LoopConfig) -> cascade.CascadeOptions:
    return cascade.CascadeOptions(kinematic=config.controller, reference_accel=config.reference_accel,
                                  torque_limit=config.torque_limit)


def mjx_base_mujoco(contact: str = "spring"):
    """The MuJoCo C model the shared MJX model is built from (before mjx_plant.configure).

    Native: with the ``surface`` geom at the paper's cylinder (each draw moves it, sets its
    radius, k_s and mu: plants.dynamic.native_model) and a contact pair (tip, surface), whose
    solreffriction gives MuJoCo's friction its slip damping (mjx_plant.configure). Built
    frictional (condim 3, elliptic cone) so that one compiled program serves every mu, 0
    included (MuJoCo's 1e-5 floor)."""
    import mujoco
    from . import kinematics, mjcf
    from .kinematics import LINKS_PAPER, THETA0_PAPER
    cylinder = None
    if contact == "native":
        with jax.ensure_compile_time_eval():  # may be called while tracing
            p0 = np.asarray(kinematics.tool_position(jnp.asarray(THETA0_PAPER), jnp.asarray(LINKS_PAPER)))
        radius = 0.25  # SPEC §3 placement; only a starting point, every draw sets its own
        cylinder = (p0 + np.array([0.020 + radius, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), radius)
    spec = mujoco.MjSpec.from_string(mjcf.arm_mjcf(LINKS_PAPER, cylinder=cylinder, tool_radius=plant.TOOL_RADIUS))
    if contact == "native":  # a pair: the friction rows get their own damping (mjx_plant.configure)
        spec.add_pair(geomname1="tool_tip", geomname2="surface")
    return spec.compile()


@functools.lru_cache(maxsize=8)
def mjx_base(dtype_name: str, integrator: str, dt: float, contact: str = "spring"):
    """The shared MJX model (paper link lengths; each draw swaps in its own, plants.dynamic)."""
    import mujoco
    from .plants import mjx_plant
    m = mjx_base_mujoco(contact)
    m.opt.timestep = dt
    dtype = np.dtype(dtype_name)
    extra = dict(mu=mujoco.mjMINMU) if contact == "native" else {}
    with jax.ensure_compile_time_eval():  # first called while tracing: build concrete constants
        return mjx_plant.astype_floats(mjx_plant.model(m, contact=contact, integrator=integrator, **extra),
                                       dtype)


def plant_model(config: LoopConfig, dtype):
    """The shared MJX model for the mjx plant (None for the chain, whose model is per draw)."""
    if config.plant != "mjx":
        return None
    return mjx_base(np.dtype(dtype).name, config.plant_integrator, float(config.dt), config.plant_contact)


def init(config: LoopConfig, params: Params, draw: Draw) -> LoopState:
    dtype = draw.truth.theta0.dtype
    mx = plant_model(config, dtype)
    ps = plant.init(config.plant, draw.truth, mx)
    meas0, _ = plant.observe(draw.truth, ps, mx)
    cs = cascade.init(options(config), params.gains, params.settings, draw.est0, meas0)
    return LoopState(ps, cs, jnp.zeros((), jnp.int32), metrics.init_accumulators(dtype))


def step(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> LoopState:
    dtype = state.plant.q.dtype
    t = state.k.astype(dtype) * config.dt
    ps = state.plant
    if config.sensor_noise:
        ps = ps._replace(noise=sensor_noise(draw.key, draw.truth.noise_std, state.k, dtype))
    mx = plant_model(config, dtype)
    meas, contact = plant.observe(draw.truth, ps, mx)
    opts = options(config)
    cs, switched = cascade.detect_contact(opts, params.settings, state.ctrl, meas)
    (d_kin, d_dyn), out = cascade.rates(opts, params.gains, params.dgains, params.settings, params.dsettings,
                                        cs, meas, t)
    axpy = lambda x, dx: jax.tree_util.tree_map(lambda a, b: a + config.dt * b, x, dx)
    cs_new = cs._replace(kin=cs.kin._replace(ode=axpy(cs.kin.ode, d_kin)), dyn=axpy(cs.dyn, d_dyn))
    cs_new = cascade.project(params.settings, cs_new)
    ps_new = plant.step(config.plant, config.plant_integrator, config.dt, draw.truth, ps, out.tau,
                        contact.f, mx)

    ok = metrics.all_finite((ps_new.q, ps_new.qd, cs_new.kin.ode, cs_new.dyn)) \
        & ~metrics.failed(state.acc, metrics.NON_FINITE)
    keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)
    ps_new = keep(ps_new, ps)
    cs_new = cs_new._replace(kin=cs_new.kin._replace(ode=keep(cs_new.kin.ode, cs.kin.ode)),
                             dyn=keep(cs_new.dyn, cs.dyn))
    sigma_norm = jnp.sqrt(jnp.sum(out.sigma * out.sigma))
    acc = metrics.update(config, params.settings, state.acc, t, cs.kin, switched, contact, out.kin, ok,
                         sigma_norm=sigma_norm, tau_abs_max=jnp.max(jnp.abs(out.tau)),
                         saturated=(jnp.any(jnp.abs(out.tau) >= params.dsettings.torque_limit)
                                    if config.torque_limit else None))
    return LoopState(ps_new, cs_new, state.k + 1, acc)


def record(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> Record:
    dtype = state.plant.q.dtype
    t = state.k.astype(dtype) * config.dt
    meas, contact = plant.observe(draw.truth, state.plant, plant_model(config, dtype))
    (_, _), out = cascade.rates(options(config), params.gains, params.dgains, params.settings,
                                params.dsettings, state.ctrl, meas, t)
    k, ode = out.kin, state.ctrl.kin.ode
    return Record(t=t, p=meas.p, p_d=k.p_d, e_p=k.e_p, xi=metrics.tangential_error(contact, k),
                  f_n=contact.f_n, f_n_meas=k.f_n, e_q=k.e_q, u=k.u, v_h=k.v_h, v_o=k.v_o, v_f=k.v_f,
                  a_hat=ode.a_hat, k_hat_s=1.0 / ode.phi_hat, n_hat=k.R_bs[:, 2], n_true=contact.n_in,
                  tool_z=meas.R_be[:, 2], sigma_min=metrics.sigma_min(k.J_hat, config.differentiable),
                  in_contact=state.ctrl.kin.in_contact, sigma=out.sigma, tau=out.tau)


def probe(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> Probe:
    del params, draw  # Unused: the probe reads the measurement and the estimates only.
    return probe_from(config, state.k, state.plant.q, state.ctrl.kin.ode)


def rollout(config: LoopConfig, params: Params, draw: Draw):
    """Run the whole horizon: returns (final LoopState, Record time series)."""
    return jax.lax.scan(record_period(config, params, draw, step, record), init(config, params, draw), None,
                        length=config.n_records)

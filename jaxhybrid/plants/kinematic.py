"""The kinematic plant of the paper's simulations (eq. 5): theta_dot = u.

The plant holds the truth (link lengths, surface, stiffness, friction, sensor noise)
and produces the controller's measurements.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..robot import kinematics, model
from ..robot.measurement import Measurement
from .contact import ContactState, ContactTruth, SensorTruth, contact_force


class KinematicTruth(NamedTuple):
    a_k: jax.Array        # (n_k,) true kinematic parameters [m]
    contact: ContactTruth
    noise_std: jax.Array  # () force-sensor noise standard deviation per axis [N]
    theta0: jax.Array     # (n,) initial joint angles [rad]
    lag: jax.Array | None = None  # (n,) or (): joint-velocity tracking time constants [s] (the realistic
                                  # loop, loop.realistic; 0: theta_dot = u exactly)
    sensor: SensorTruth | None = None  # the force sensor's bias and filter (loop.realistic)


class KinematicPlantState(NamedTuple):
    theta: jax.Array   # (n,) the integrated state
    v_tool: jax.Array  # (3,) tool velocity of the last control sample (friction direction)
    noise: jax.Array   # (3,) force-sensor noise held over the step


def tool_velocity(robot, truth: KinematicTruth, theta, u):
    """True p_dot = J_p(theta, a_k) u (for the next sample's friction direction)."""
    return jax.jvp(lambda q: kinematics.tool_position(robot, q, truth.a_k), (theta,), (u,))[1]


@dataclasses.dataclass(frozen=True)
class KinematicPlant:
    """theta_dot = u (eq. 5), a :class:`jaxhybrid.plants.base.Plant`.

    The kinematic loop integrates theta together with the controller's ODE (RK4 needs the rate
    u at every stage) and observes the plant at each stage's theta; :meth:`step` is the sampled
    update (exact for u held: theta + dt u) and the friction direction of the next sample."""

    robot: model.Robot = dataclasses.field(default_factory=model.paper)

    def init(self, truth: KinematicTruth) -> KinematicPlantState:
        z = jnp.zeros(3, truth.theta0.dtype)
        return KinematicPlantState(truth.theta0, z, z)

    def observe(self, truth: KinematicTruth, state: KinematicPlantState):
        """Measurements at the state's joint angles, and the contact truth for the metrics."""
        theta = state.theta
        p, R_be = kinematics.tool_pose(self.robot, theta, truth.a_k)
        c: ContactState = contact_force(truth.contact, p, state.v_tool)
        meas = Measurement(theta=theta, theta_dot=jnp.zeros_like(theta), p=p, R_be=R_be,
                           f=c.f + state.noise)
        return meas, c

    def step(self, truth: KinematicTruth, state: KinematicPlantState, command, contact: ContactState, dt: float):
        """``command``: the joint rates u, held over the step."""
        del contact  # Unused: the spring acts on the controller through the measurement only.
        u = command
        return state._replace(theta=state.theta + dt * u, v_tool=tool_velocity(self.robot, truth, state.theta, u))

    def step_lagged(self, truth: KinematicTruth, state: KinematicPlantState, rate, command, dt: float):
        """(state, rate) after one step dt of the joints' velocity tracking tau theta_ddot = u - theta_dot
        (per joint, time constant ``truth.lag``) with the command u held, solved exactly:
        theta_dot(dt) = u + (theta_dot - u) e^(-dt/tau), theta(dt) = theta + u dt + (theta_dot - u)
        tau (1 - e^(-dt/tau)). A joint with tau = 0 follows u at once (eq. 5: theta + dt u). The
        friction direction of the next sample is the tool velocity at the new joint rates."""
        u, tau = command, truth.lag
        safe = jnp.where(tau > 0, tau, 1.0)
        decay = -jnp.expm1(-dt / safe)  # 1 - e^(-dt/tau)
        lagged = state.theta + dt * u + (rate - u) * safe * decay
        theta = jnp.where(tau > 0, lagged, state.theta + dt * u)
        rate = jnp.where(tau > 0, u + (rate - u) * jnp.exp(-dt / safe), u)
        return state._replace(theta=theta, v_tool=tool_velocity(self.robot, truth, state.theta, rate)), rate

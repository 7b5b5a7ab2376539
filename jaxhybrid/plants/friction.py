"""Joint friction of the dynamic plants (issue 31): viscous damping plus a smoothed Coulomb law.

Per joint i the friction torque on the joint is

    tau_f,i = -b_i qd_i - F_c,i sigma(qd_i),   sigma(v) = v / sqrt(v^2 + v_s^2),

b the viscous damping [N m s/rad] (MuJoCo's ``dof_damping``), F_c the Coulomb level [N m]
(MuJoCo's ``dof_frictionloss``) and v_s the smoothing speed [rad/s]: sigma is the smooth sign of
the contact's friction (plants.contact), differentiable at qd = 0, so a joint loaded below F_c
creeps at v_s r / sqrt(1 - r^2) (r = load / F_c) instead of sticking.

Both plants step it the same way (:func:`linearised`), MuJoCo's way of stepping damping: the
Coulomb term is linearised about the step's initial rate, and its slope joins the damping,
D = b + F_c sigma'(qd) with a held torque tau_c = F_c (sigma'(qd) qd - sigma(qd)), so that
tau_c - D qd = tau_f at qd. MuJoCo's Euler step (and the chain's) integrates D implicitly,
(M + h D) qdd = tau + tau_c - D qd - bias + J^T f: stable at any v_s, a stiff smoothing then
only costs a few steps of ringing after a reversal. RK4 steps it explicitly (as MuJoCo does its
damping), held over the step: keep h F_c / (v_s M) small there.

MuJoCo's own ``frictionloss`` is a soft constraint row; the plants replace it by this law at the
same level (the MJX model carries no friction loss, mjx_model), so the chain and MJX agree.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class JointFriction(NamedTuple):
    damping: jax.Array  # (n,) viscous damping b [N m s/rad]
    coulomb: jax.Array  # (n,) Coulomb friction level F_c [N m]
    speed: jax.Array    # () smoothing speed v_s [rad/s]


def torque(jf: JointFriction, qd):
    """tau_f = -b qd - F_c qd / sqrt(qd^2 + v_s^2): the friction torque on the joints (n,)."""
    return -jf.damping * qd - jf.coulomb * qd / jnp.sqrt(qd * qd + jf.speed * jf.speed)


def linearised(jf: JointFriction, qd):
    """(D, tau_c): the damping and held torque of the step from rate qd (module doc), with
    tau_c - D qd = :func:`torque` at qd and D = -d torque / d qd."""
    s2 = jf.speed * jf.speed
    r = jnp.sqrt(qd * qd + s2)
    sigma = qd / r
    slope = s2 / (r * r * r)  # sigma'(qd)
    return jf.damping + jf.coulomb * slope, jf.coulomb * (slope * qd - sigma)


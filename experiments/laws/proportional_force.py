"""A user's own control law, as a researcher writes one for jaxhybrid (docs/laws.md).

``controller.law = "experiments/laws/proportional_force.py:make_controller"`` runs it through
``reproduce``, ``sweep`` and ``tune`` like the built-in laws; its gains are ``[gains.proportional_force]``.

The law: explicit proportional force control along the nominal normal with a velocity damping
term, v_n = K_f (f_d - f_n) - K_v (n_in . p_dot), position control in the tangent plane and the
attitude law of the paper (its helpers ``jaxhybrid.law.hybrid_twist`` and ``joint_rates``). It keeps
no state of its own. On a contact of stiffness k_s its steady force error is 0 (the plant
integrates v_n) and its force loop is first order, (1 + K_v) x_dot = K_f (f_d - k_s x), time constant
(1 + K_v) / (k_s K_f) (the velocity filter's lag tau_v aside).
"""
import jax.numpy as jnp

import jaxhybrid as jh


def init(meas, known):
    del meas, known  # no state of its own
    return ()


def step(gains, state, meas, known):
    n_in = known.R_bs[:, 2]
    v_n = gains["K_f"] * (known.f_d - known.f_n) - gains["K_v"] * jnp.dot(n_in, known.p_dot)
    v, omega = jh.law.hybrid_twist(known, meas, gains["K_p"], gains["K_o"], v_n)
    return (), jh.law.joint_rates(known, v, omega)


def make_controller():
    return jh.Law(name="proportional_force", init=init, step=step,
                  gains={"K_p": 20.0, "K_o": 10.0, "K_f": 4e-3, "K_v": 0.5})

"""Cylindrical contact surface geometry (SPEC §3).

Pure geometry, used twice: by the plant with the TRUE cylinder, and by the
controller's nominal-geometry estimator (§4.5 b) with its NOMINAL cylinder.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .linalg import cross, dot, normalize


class Cylinder(NamedTuple):
    center: jax.Array  # (3,) a point on the axis [m]
    axis: jax.Array    # (3,) unit axis direction (t1 of the constraint frame)
    radius: jax.Array  # () [m]


def radial(cyl: Cylinder, p):
    """Vector from the axis to p, orthogonal to the axis."""
    r = p - cyl.center
    return r - dot(r, cyl.axis) * cyl.axis


def penetration(cyl: Cylinder, p):
    """d = rho - dist(p, axis): positive when the tool is inside the cylinder."""
    r = radial(cyl, p)
    return cyl.radius - jnp.sqrt(dot(r, r) + 1e-18)


def inward_normal(cyl: Cylinder, p):
    """n_in: unit normal at p pointing into the cylinder (towards the axis)."""
    return -normalize(radial(cyl, p))


def constraint_frame(n_in, axis_hint):
    """R_bs = [t1, t2, n_in] (SPEC §4): t1 along the axis hint projected off n_in, t2 = n_in x t1."""
    t1 = normalize(axis_hint - dot(axis_hint, n_in) * n_in)
    t2 = cross(n_in, t1)
    return jnp.stack([t1, t2, n_in], axis=1)


def paper_cylinder(p0, radius=0.25, gap=0.020, dtype=jnp.float32):
    """The paper's cylinder: axis along base y at the height of p(0), surface `gap` ahead of p(0) in +x."""
    p0 = jnp.asarray(p0, dtype)
    center = p0 + jnp.array([gap + radius, 0.0, 0.0], dtype)
    return Cylinder(center, jnp.array([0.0, 1.0, 0.0], dtype), jnp.asarray(radius, dtype))

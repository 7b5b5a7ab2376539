"""Contact surface geometry (SPEC §3): cylinders, spheres and planes.

Pure geometry, used twice: by the plant with the TRUE surface, and by the controller's
nominal-geometry estimator (§4.5 b) with its NOMINAL surface. One :class:`Surface` pytree for
the three kinds; the kind is static (pytree metadata, so a vmapped batch shares it), the numbers
are leaves:

=========  ==================  ========================  ==================  ==========
kind       center              axis                      radius              hint
=========  ==================  ========================  ==================  ==========
cylinder   a point on the axis  unit axis                 radius              the axis
sphere     the centre          (unused: the hint)        radius              t1
plane      a point on it       unit inward normal n_in   (unused)            t1
=========  ==================  ========================  ==================  ==========

``hint`` is the tangent direction the constraint frame's t1 follows (SPEC §4: the axis for the
cylinder; for the sphere and the plane the task basis' t1, :func:`jaxhybrid.control.task.tangent_basis`).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..robot import folding
from ..robot.linalg import dot, normalize, normalize_parts, parts

KINDS = ("cylinder", "plane", "sphere")


@functools.partial(jax.tree_util.register_dataclass, data_fields=["center", "axis", "radius", "hint"],
                   meta_fields=["kind"])
@dataclasses.dataclass(frozen=True)
class Surface:
    center: jax.Array  # (3,) [m]
    axis: jax.Array    # (3,) unit: the cylinder's axis, the plane's inward normal
    radius: jax.Array  # () [m] (cylinder, sphere)
    hint: jax.Array    # (3,) the constraint frame's t1 direction (projected off n_in)
    kind: str = "cylinder"

    def _replace(self, **kw):
        return dataclasses.replace(self, **kw)


def Cylinder(center, axis, radius) -> Surface:
    """The paper's surface (SPEC §3): a cylinder of ``radius`` about the unit ``axis`` through ``center``."""
    return Surface(center, axis, radius, axis, "cylinder")


def radial_parts(s: Surface, p: list) -> list:
    """:func:`radial` over p's scalar components (a list of 3), returning its components."""
    r = [pi - ci for pi, ci in zip(p, parts(s.center))]
    if s.kind == "sphere":
        return r
    a = parts(s.axis)
    ra = folding.dot(r, a)
    return [ri - ra * ai for ri, ai in zip(r, a)]


def radial(s: Surface, p):
    """Vector from the cylinder's axis (the sphere's centre) to p, orthogonal to the axis."""
    return jnp.stack(radial_parts(s, parts(p)))


def penetration(s: Surface, p):
    """Signed penetration d: positive when the tool is inside the surface. Cylinder: rho -
    dist(p, axis); sphere: rho - |p - c|; plane: (p - c) . n_in."""
    if s.kind == "plane":
        return dot(p - s.center, s.axis)
    r = radial(s, p)
    return s.radius - jnp.sqrt(dot(r, r) + 1e-18)


def inward_normal_parts(s: Surface, p: list) -> list:
    """:func:`inward_normal` over p's scalar components (a list of 3), returning its components."""
    if s.kind == "plane":
        return parts(s.axis)
    return [-x for x in normalize_parts(radial_parts(s, p))]


def inward_normal(s: Surface, p):
    """n_in: unit normal at (the surface point nearest to) p, pointing into the surface."""
    if s.kind == "plane":
        return s.axis + jnp.zeros_like(p)
    return jnp.stack(inward_normal_parts(s, parts(p)))


def constraint_frame_parts(n_in: list, axis_hint: list) -> list:
    """:func:`constraint_frame` over components: its columns [t1, t2, n_in], each a list of 3 scalars."""
    hn = folding.dot(axis_hint, n_in)
    t1 = normalize_parts([h - hn * n for h, n in zip(axis_hint, n_in)])
    return [t1, folding.cross(n_in, t1), list(n_in)]


def constraint_frame(n_in, axis_hint):
    """R_bs = [t1, t2, n_in] (SPEC §4): t1 along the axis hint projected off n_in, t2 = n_in x t1."""
    cols = constraint_frame_parts(parts(n_in), parts(axis_hint))
    return jnp.stack([jnp.stack(c) for c in cols], axis=1)


def tilted_axis(tilt_deg):
    """Rz(tilt_z) Rx(tilt_x) e_y: the axis, tilted about base x then base z [deg]."""
    tx, tz = jnp.deg2rad(tilt_deg[0]), jnp.deg2rad(tilt_deg[1])
    return jnp.stack([-jnp.sin(tz) * jnp.cos(tx), jnp.cos(tz) * jnp.cos(tx), jnp.sin(tx)])


def tilted(v, tilt_deg):
    """Rz(tilt_z) Rx(tilt_x) v for a static 3-vector v: a plane's normal, tilted about base x then z."""
    tx, tz = jnp.deg2rad(tilt_deg[0]), jnp.deg2rad(tilt_deg[1])
    cx, sx, cz, sz = jnp.cos(tx), jnp.sin(tx), jnp.cos(tz), jnp.sin(tz)
    x, y, z = (float(c) for c in v)
    y1, z1 = cx * y - sx * z, sx * y + cx * z
    return jnp.stack([cz * x - sz * y1, sz * x + cz * y1, z1])


def cylinder_ahead_of(p0, radius, gap, offset, tilt_deg, approach=(1.0, 0.0, 0.0)):
    """Cylinder whose surface is `gap` ahead of p0, along the direction from p0 to the axis
    that is closest to the static ``approach`` direction (so tilting the axis keeps the gap),
    shifted by `offset`.

    The paper's cylinder (SPEC §3): approach +x, no tilt, axis through p0 + [gap + radius, 0, 0].
    """
    axis = tilted_axis(tilt_deg)
    ex = jnp.asarray(approach, axis.dtype)
    towards = normalize(ex - dot(ex, axis) * axis)
    return Cylinder(p0 + (gap + radius) * towards + offset, axis, radius)


def surface_ahead_of(kind: str, p0, radius, gap, offset, tilt_deg, approach=(1.0, 0.0, 0.0), hint=None):
    """The surface of ``kind`` placed from the tool's initial position p0 (one config, any robot):

    * cylinder: :func:`cylinder_ahead_of`;
    * sphere: centre p0 + (gap + radius) approach + offset (its nearest point is gap ahead of p0);
    * plane: through p0 + gap approach + offset, inward normal the approach tilted by ``tilt_deg``
      (about base x then z; the tool is gap (approach . n_in) from it).

    ``hint``: the static t1 direction of the sphere's and the plane's constraint frame."""
    if kind == "cylinder":
        return cylinder_ahead_of(p0, radius, gap, offset, tilt_deg, approach)
    a = jnp.asarray(approach, p0.dtype)
    h = jnp.asarray(np.zeros(3) if hint is None else hint, p0.dtype)
    if kind == "sphere":
        return Surface(p0 + (gap + radius) * a + offset, h, radius, h, "sphere")
    if kind == "plane":
        return Surface(p0 + gap * a + offset, tilted(approach, tilt_deg).astype(p0.dtype), radius, h, "plane")
    raise ValueError(f"unknown surface kind {kind!r}; allowed: {', '.join(KINDS)}")

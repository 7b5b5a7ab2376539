"""The task references (paper §6 and beyond): the path p_d(t) with its rate, in the plane
orthogonal to the approach direction through p(0), and the desired normal force f_d(t).

Paths (``TaskSpec.path``):

* ``lissajous`` (the paper's): p(0) + r cos(2 w t) t1 + r sin(w t) t2;
* ``circle``: p(0) + r ((cos(w t') - 1) t1 + sin(w t') t2), t' = max(t - start, 0), through p(0);
* ``raster``: back-and-forth lines along t1 of ``length``, ``spacing`` apart along t2, from p(0),
  each segment a straight cubic ease (zero velocity at every corner, so the lines are exact);
* ``waypoints``: a C1 cubic (Catmull–Rom in time, at rest at both ends) through p(0) and the
  given tangent-plane points.

Raster and waypoints are cubic Hermite segments on STATIC knots (times, points, velocities
fixed by the config, Python floats), so p_d and p_d_dot are exact and smooth (C1); segment i
lasts |P_{i+1} - P_i| / speed. Force profiles (``force``): ``constant`` f_d, ``ramp`` from
``force_initial`` at ``ramp_start`` to f_d over ``ramp_time`` (a C1 smoothstep), ``steps``:
f_d, then f_i from each t_i on (the reference model (23) smooths the jumps).
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ..robot import folding

PATHS = ("lissajous", "circle", "raster", "waypoints")
FORCES = ("constant", "ramp", "steps")
START_MODES = ("smooth", "step")


def _xp(t):
    """numpy for a numpy time (the config's checks before any compile: app.posture), else jax.numpy."""
    return np if isinstance(t, (np.ndarray, np.generic, float)) else jnp


def tangent_basis(approach) -> tuple[tuple, tuple]:
    """(t1, t2): a static right-handed basis of the plane orthogonal to the unit ``approach``
    direction (Python floats, folded): t2 along base z off the approach (base x when the
    approach is vertical), t1 = t2 x approach. The paper's approach +x gives (e_y, e_z)."""
    a = np.asarray(approach, float)
    a = a / np.linalg.norm(a)
    ref = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    t2 = ref - (ref @ a) * a
    t2 /= np.linalg.norm(t2)
    t1 = np.cross(t2, a)
    clean = lambda v: tuple(0.0 if abs(x) < 1e-15 else float(x) for x in v)
    return clean(t1), clean(t2)


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Static structure of the task (changing it recompiles)."""

    path: str = "lissajous"
    start: float = 0.0       # path time origin [s] (circle, raster, waypoints)
    knots: tuple = ()        # Hermite knot times [s] (raster, waypoints)
    points: tuple = ()       # knot points (u, v) in (t1, t2) [m]
    velocities: tuple = ()   # knot velocities (u, v) [m/s]
    force: str = "constant"
    force_initial: float = 0.0  # ramp: f at ramp_start [N]
    ramp_start: float = 0.0     # [s]
    ramp_time: float = 1.0      # [s]
    steps: tuple = ()           # ((t_i, f_i), ...) [s, N]
    blend: float = 0.0          # smooth start: p_d blends from p(0) into the path over this time [s]
                                # (0: the path from t = 0, a step of |p_path(0) - p(0)|)

    @property
    def duration(self) -> float:
        """When the path ends (raster, waypoints; inf for the periodic ones)."""
        return self.start + self.knots[-1] if self.knots else float("inf")


def hermite_knots(points, speed: float, corners_at_rest: bool):
    """(knots, points, velocities) of the C1 cubic through ``points`` ((u, v) list, the first
    being p(0) = (0, 0)): segment i lasts |P_{i+1} - P_i| / speed; knot velocities zero at every
    point (``corners_at_rest``: straight segments) or Catmull–Rom (P_{i+1} - P_{i-1}) / (t_{i+1} -
    t_{i-1}) inside, zero at the ends."""
    P = np.asarray(points, float)
    chords = np.linalg.norm(np.diff(P, axis=0), axis=1)
    T = np.concatenate([[0.0], np.cumsum(chords / speed)])
    V = np.zeros_like(P)
    if not corners_at_rest:
        V[1:-1] = (P[2:] - P[:-2]) / (T[2:] - T[:-2])[:, None]
    tup = lambda a: tuple(tuple(float(x) for x in row) for row in a)
    return tuple(float(t) for t in T), tup(P), tup(V)


def raster_points(length: float, spacing: float, lines: int):
    """Corners of a back-and-forth raster from (0, 0): lines along u of ``length``, ``spacing``
    apart along v."""
    pts = [(0.0, 0.0)]
    for k in range(lines):
        u_end = length if k % 2 == 0 else 0.0
        pts.append((u_end, k * spacing))
        if k + 1 < lines:
            pts.append((u_end, (k + 1) * spacing))
    return pts


def _hermite(spec: TaskSpec, t):
    """(u, v) and (u_dot, v_dot) of the static Hermite path at t (held at the last point after it)."""
    xp = _xp(t)
    T = np.asarray(spec.knots)
    P, V = np.asarray(spec.points), np.asarray(spec.velocities)
    tp = xp.maximum(t - spec.start, 0.0)
    i = xp.clip(xp.searchsorted(xp.asarray(T[1:-1], t.dtype), tp, side="right"), 0, len(T) - 2)
    t0 = xp.asarray(T[:-1], t.dtype)[i]
    h = xp.asarray(np.diff(T), t.dtype)[i]
    s = xp.clip((tp - t0) / h, 0.0, 1.0)
    s2, s3 = s * s, s * s * s
    b = (2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2)
    db = (6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s)
    moving = ((tp - t0) < h) & (tp > 0)
    get = lambda A: xp.asarray(A, t.dtype)[i]
    Pi, Pj, Vi, Vj = get(P[:-1]), get(P[1:]), get(V[:-1]), get(V[1:])
    pos = b[0] * Pi + b[1] * h * Vi + b[2] * Pj + b[3] * h * Vj
    vel = (db[0] * Pi + db[1] * h * Vi + db[2] * Pj + db[3] * h * Vj) / h
    return pos, xp.where(moving, vel, 0.0)


def _plane(t, u, v, approach):
    """u t1 + v t2 with the basis' zeros and units folded."""
    xp = _xp(t)
    t1, t2 = tangent_basis(approach)
    z = xp.zeros_like(t)
    comps = [folding.add(folding.mul(u, t1[m]), folding.mul(v, t2[m])) for m in range(3)]
    if xp is np:  # numbers, not a trace: a numpy float is a float to the folding, so no zero is structural
        return np.stack([z + c for c in comps])
    return xp.stack([z if folding.isconst(c) else c for c in comps])


def lissajous(p0, t, radius, omega, approach=(1.0, 0.0, 0.0)):
    """p_d(t) = p(0) + r cos(2 w t) t1 + r sin(w t) t2 and its time derivative, in the plane
    orthogonal to the approach direction (:func:`tangent_basis`; the paper's: p(0) + [0, r cos(2 w t),
    r sin(w t)])."""
    xp = _xp(t)
    a, b = radius * xp.cos(2 * omega * t), radius * xp.sin(omega * t)
    a_dot, b_dot = -2 * omega * radius * xp.sin(2 * omega * t), omega * radius * xp.cos(omega * t)
    return p0 + _plane(t, a, b, approach), _plane(t, a_dot, b_dot, approach)


def reference(spec: TaskSpec, p0, t, radius, omega, approach=(1.0, 0.0, 0.0)):
    """(p_d, p_d_dot) of the task at t: the path, entered by the smooth start (:func:`smooth_start`)."""
    return smooth_start(spec, p0, t, *path(spec, p0, t, radius, omega, approach))


def path(spec: TaskSpec, p0, t, radius, omega, approach=(1.0, 0.0, 0.0)):
    """(p, p_dot) of the task's path at t."""
    if spec.path == "lissajous":
        return lissajous(p0, t, radius, omega, approach)
    if spec.path == "circle":
        xp = _xp(t)
        tp = xp.maximum(t - spec.start, 0.0)
        on = (t > spec.start).astype(t.dtype)
        u, v = radius * (xp.cos(omega * tp) - 1.0), radius * xp.sin(omega * tp)
        u_dot, v_dot = -on * radius * omega * xp.sin(omega * tp), on * radius * omega * xp.cos(omega * tp)
        return p0 + _plane(t, u, v, approach), _plane(t, u_dot, v_dot, approach)
    uv, uv_dot = _hermite(spec, t)
    return p0 + _plane(t, uv[0], uv[1], approach), _plane(t, uv_dot[0], uv_dot[1], approach)


def blend(t, duration: float):
    """(b, b_dot) of the quintic smoothstep b(s) = 10 s^3 - 15 s^4 + 6 s^5, s = t / duration
    clipped to [0, 1]: 0 at the start and 1 from ``duration`` on, with b' and b'' zero at both
    ends (C2), and max b' = 15/8 (at s = 1/2)."""
    s = _xp(t).clip(t / duration, 0.0, 1.0)
    b = s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
    b_dot = 30.0 * s * s * (1.0 - s) * (1.0 - s) / duration
    return b, b_dot


def smooth_start(spec: TaskSpec, p0, t, p_path, p_path_dot):
    """The smooth start (issue 31): p_d = p(0) + b(t) (p_path - p(0)) and its rate
    b_dot (p_path - p(0)) + b p_path_dot (:func:`blend`), so p_d(0) = p(0), p_d_dot(0) = 0 and
    p_d is C2 wherever the path is; from ``spec.blend`` on, p_d is the path. The blend's own
    speed peaks at 15/8 |p_path - p(0)| / blend (the Lissajous' r = 0.1 m over 2 s: 94 mm/s)."""
    if spec.blend <= 0.0:
        return p_path, p_path_dot
    b, b_dot = blend(t, spec.blend)
    offset = p_path - p0
    return p0 + b * offset, b_dot * offset + b * p_path_dot


def desired_force(spec: TaskSpec, f_d, t):
    """(f_d(t), f_d_dot(t)) of the force profile; ``f_d`` the configured (final) force."""
    if spec.force == "constant":
        return f_d, 0.0
    if spec.force == "ramp":
        x = jnp.clip((t - spec.ramp_start) / spec.ramp_time, 0.0, 1.0)
        span = f_d - spec.force_initial
        return spec.force_initial + span * (3 * x * x - 2 * x * x * x), \
            span * (6 * x - 6 * x * x) / spec.ramp_time
    f = f_d + jnp.zeros_like(t)
    for t_i, f_i in spec.steps:
        f = jnp.where(t >= t_i, jnp.asarray(f_i, t.dtype), f)
    return f, jnp.zeros_like(t)

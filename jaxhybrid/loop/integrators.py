"""Fixed-step integrators over pytree states (SPEC §7).

``field(X, t) -> (X_dot, aux)``; every integrator returns the new state and the
aux of the first evaluation (the signals at the start of the step).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

INTEGRATORS = ("rk4", "euler", "sampled")


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def euler(field, X, t, dt):
    k1, aux = field(X, t)
    return _axpy(dt, k1, X), aux


_RK4 = ((0.0, 1 / 6), (0.5, 2 / 6), (0.5, 2 / 6), (1.0, 1 / 6))  # (c_s, b_s): stage s at X + c_s dt k_{s-1}


def _inexact(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


def tree_add(a, b):
    """a + b over the float leaves of two cotangent trees (an integer leaf's float0 is kept)."""
    return jax.tree_util.tree_map(lambda x, y: x + y if _inexact(x) else x, a, b)


def _scale(a, s):
    return jax.tree_util.tree_map(lambda x: x * s if _inexact(x) else x, a)


def zeros_as(x):
    """Zeros shaped as the float array x that depend on it: select(isnan(x), 0, 0), which XLA
    folds to a constant. Under ``vmap`` a batched x gives batched zeros, so a scan whose carry
    starts from them is batched from its first pass: JAX's scan batching rule traces the body
    once, not a second time after the first pass finds the carry batched."""
    zero = jnp.zeros((), jnp.result_type(x))
    return jnp.where(jnp.isnan(x), zero, zero)


def zero_cotangent(x):
    """The zero cotangent of x: zeros of its shape and dtype, float0 for an integer or bool leaf."""
    if _inexact(x):
        return jnp.zeros(jnp.shape(x), jnp.result_type(x))
    return np.zeros(jnp.shape(x), jax.dtypes.float0)


def cotangent_leaves(like, keep=None):
    """(flat, unflat) of the cotangents of a pytree shaped as ``like`` (what ``jax.vjp`` takes
    and gives): the list of the cotangents of its inexact leaves flagged in ``keep`` (a bool per
    leaf; None: all), and back, with zeros for the others (float0 for an integer leaf). A
    symbolic zero (``jax.custom_derivatives.SymbolicZero``) is made a zero array."""
    leaves, treedef = jax.tree_util.tree_flatten(like)
    keep = [True] * len(leaves) if keep is None else keep
    kept = [k and _inexact(x) for x, k in zip(leaves, keep, strict=True)]
    zero = zero_cotangent

    def flat(ct):
        return [zero(c) if isinstance(c, SymbolicZero) else c
                for c, k in zip(jax.tree_util.tree_leaves(ct), kept, strict=True) if k]

    def unflat(cts):
        it = iter(cts)
        return jax.tree_util.tree_unflatten(treedef, [next(it) if k else zero(x) for x, k in zip(leaves, kept)])
    return flat, unflat


def flagged_vjp(f, args: tuple, flags=None):
    """``jax.vjp(f, *args)`` over the leaves of args flagged True in ``flags`` (a pytree of bools
    shaped as args; None: every leaf), the others held as constants, so no cotangent is formed
    for them: (f(*args), back), back(ct) giving the args' cotangents with zeros for the unflagged
    leaves (:func:`zero_cotangent`). ``back`` is a ``jax.tree_util.Partial``, a pytree of the
    linearization's residuals (a scan may stack it)."""
    if flags is None:
        return jax.vjp(f, *args)
    leaves, tree = jax.tree_util.tree_flatten(args)
    flags = tuple(bool(m) for m in jax.tree_util.tree_leaves(flags))

    def of_flagged(*moving):
        it = iter(moving)
        return f(*jax.tree_util.tree_unflatten(tree, [next(it) if m else x
                                                      for x, m in zip(leaves, flags, strict=True)]))
    out, vjp = jax.vjp(of_flagged, *[x for x, m in zip(leaves, flags, strict=True) if m])
    like = tuple(jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)) for x in leaves)
    return out, jax.tree_util.Partial(functools.partial(_flagged_back, tree, flags, like), vjp)


def _flagged_back(tree, flags, like, vjp, ct):
    it = iter(vjp(ct))
    return tuple(jax.tree_util.tree_unflatten(tree, [next(it) if m else zero_cotangent(x)
                                                     for x, m in zip(like, flags)]))


def rk4_slopes(field, X, t, dt):
    """Classical RK4, its four stages a ``lax.scan``: the field is traced once instead of four
    times, so a program compiles ~2x faster and runs as fast (docs/performance.md); the increment
    is summed stage by stage, sum_s b_s k_s. Returns (X_new, aux of the first stage, K: the stage
    slopes k_1..k_4 stacked on a leading axis, what :func:`rk4_vjp` takes)."""
    dtype = jax.tree_util.tree_leaves(X)[0].dtype

    def stage(carry, c):
        incr, k = carry
        k_new, aux = field(_axpy(c[0] * dt, k, X), t + c[0] * dt)
        return (_axpy(c[1], k_new, incr), k_new), (k_new, aux)

    zero = jax.tree_util.tree_map(zeros_as, X)
    (incr, _), (K, aux) = jax.lax.scan(stage, (zero, zero), jnp.array(_RK4, dtype))
    return _axpy(dt, incr, X), jax.tree_util.tree_map(lambda x: x[0], aux), K


def rk4_increment(X, K, dt):
    """X_new of :func:`rk4_slopes` from X and its slopes K (the same sum, in the same order)."""
    incr = jax.tree_util.tree_map(jnp.zeros_like, X)
    for s, (_, b) in enumerate(_RK4):
        incr = _axpy(b, jax.tree_util.tree_map(lambda k: k[s], K), incr)
    return _axpy(dt, incr, X)


def rk4_vjp(field_of, consts, X, t, dt, K, X_new_bar, aux_bar, flags=None):
    """The discrete adjoint of one RK4 step (:func:`rk4_slopes`): (X_bar, consts_bar) from the
    cotangent of X_new and ``aux_bar``, that of the first stage's signals (the aux the step's end
    read), for the field ``field_of(consts)``. ``flags``: the leaves of consts differentiated
    (:func:`flagged_vjp`; None: all).

    Stages in reverse, s = 4..1: k_s's cotangent is b_s dt X_new_bar plus c_{s+1} dt times the
    cotangent of stage s+1's input X + c_{s+1} dt k_s; the field's VJP at stage s's input
    (recomputed from X and the stored k_{s-1}) takes it with the signals' cotangent (aux_bar at
    stage 1, zeros at the others) and sends the input's cotangent to X and to k_{s-1}, and its
    share to consts. The four stages are one reverse scan: the field's VJP is traced once, and
    each stage's residuals live within one iteration, so nothing is stacked per residual leaf."""
    dtype = jax.tree_util.tree_leaves(X)[0].dtype
    incr_bar = _scale(X_new_bar, dt)
    flat, unflat = cotangent_leaves(consts, None if flags is None else jax.tree_util.tree_leaves(flags))

    def stage(carry, xs):
        back, X_acc, c_acc = carry
        c, k_prev = xs
        k_bar = _axpy(c[1], incr_bar, back)
        Xs = _axpy(c[0] * dt, k_prev, X)
        _, vjp = flagged_vjp(lambda Y, cs: field_of(cs)(Y, t + c[0] * dt), (Xs, consts),
                             None if flags is None else (jax.tree_util.tree_map(lambda _: True, Xs), flags))
        Xs_bar, cs_bar = vjp((k_bar, _scale(aux_bar, c[2])))
        return (_scale(Xs_bar, c[0] * dt), tree_add(X_acc, Xs_bar), [a + b for a, b in zip(c_acc, flat(cs_bar))]), None

    zero = jax.tree_util.tree_map(zeros_as, X)
    # k_3, k_2, k_1, and 0: the inputs of stages 4, 3, 2, 1 (stage 1's is X + 0 dt 0 = X)
    K_prev = jax.tree_util.tree_map(lambda k: jnp.concatenate([k[2::-1], jnp.zeros_like(k[:1])]), K)
    batched = zeros_as(jax.tree_util.tree_leaves(K)[0][0].ravel()[0])  # see zeros_as
    zero_c = [x + batched for x in flat(jax.tree_util.tree_map(zero_cotangent, consts))]
    coef = jnp.array([(c, b, float(s == 0)) for s, (c, b) in enumerate(_RK4)][::-1], dtype)  # (c_s, b_s, first)
    (_, X_acc, c_acc), _ = jax.lax.scan(stage, (zero, zero, zero_c), (coef, K_prev))
    return tree_add(X_new_bar, X_acc), unflat(c_acc)

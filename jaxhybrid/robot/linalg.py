"""Small dense linear algebra and SO(3)/quaternion helpers, written for one draw.

Everything here acts on tiny fixed-size arrays (3-vectors, 3x3, 6x6). XLA on CPU
runs batched LAPACK calls one matrix at a time, so the solves are unrolled
element-wise programs that vectorise over a ``vmap`` batch instead.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from . import folding


def parts(x, axis: int = 0) -> list:
    """The slices of x along ``axis`` as a list (``jnp.unstack``). Reading the components of a
    small array through ONE unstack, rather than x[k] each, matters to reverse mode: the
    transpose of an unstack is one stack, where every x[k] becomes its own padded, unfused
    kernel (measured: ~1,100 pad kernels per step in the tuner's backward pass)."""
    return list(jnp.unstack(x, axis=axis))


def entries(A) -> list:
    """A small matrix's entries as a list of rows of scalars (``A[i][j]``), via :func:`parts`."""
    return [parts(r) for r in parts(A)]


def _unrolled_sum(term, n):
    """term(0) + ... + term(n-1) for a static n (a batched dot_general is an Eigen call per
    op on CPU; unrolled, the products fuse into the surrounding element-wise code)."""
    out = term(0)
    for k in range(1, n):
        out = out + term(k)
    return out


def dot(a, b):
    """a . b for small vectors."""
    a, b = parts(a), parts(b)
    return _unrolled_sum(lambda k: a[k] * b[k], len(a))


def mv(A, x):
    """A x."""
    A, x = parts(A, 1), parts(x)
    return _unrolled_sum(lambda k: A[k] * x[k], len(x))


def mtv(A, x):
    """A^T x."""
    A, x = parts(A), parts(x)
    return _unrolled_sum(lambda k: A[k] * x[k], len(x))


def mm(A, B):
    """A B."""
    A, B = parts(A, 1), parts(B)
    return _unrolled_sum(lambda k: A[k][:, None] * B[k][None, :], len(A))


def mtm(A, B):
    """A^T B."""
    A, B = parts(A), parts(B)
    return _unrolled_sum(lambda k: A[k][:, None] * B[k][None, :], len(A))


def cross(a, b):
    a, b = parts(a), parts(b)
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def skew(w):
    """Q(w): the skew-symmetric matrix with Q(w) v = w x v."""
    z = jnp.zeros_like(w[0])
    return jnp.stack([
        jnp.stack([z, -w[2], w[1]]),
        jnp.stack([w[2], z, -w[0]]),
        jnp.stack([-w[1], w[0], z]),
    ])


def normalize(v, eps=1e-12):
    return v / jnp.sqrt(dot(v, v) + eps)


def normalize_parts(v: list, eps=1e-12) -> list:
    """:func:`normalize` over a list of scalar components (the same values)."""
    s = jnp.sqrt(folding.dot(v, v) + eps)
    return [x / s for x in v]


def quat_from_rot(R):
    """Unit quaternion [w, x, y, z] of a rotation matrix, with w >= 0 (shortest arc).

    Shepperd's method: pick the best-conditioned of the four formulas, so it is
    accurate for every rotation (the trace formula alone fails near 180 deg).
    """
    R = entries(R)
    tr = R[0][0] + R[1][1] + R[2][2]
    cands_sq = jnp.stack([1.0 + tr, 1.0 + 2 * R[0][0] - tr, 1.0 + 2 * R[1][1] - tr,
                          1.0 + 2 * R[2][2] - tr])
    i = jnp.argmax(cands_sq)
    r = 0.5 * jnp.sqrt(jnp.maximum(cands_sq[i], 1e-30))
    s = 0.25 / r
    q0 = jnp.stack([r, (R[2][1] - R[1][2]) * s, (R[0][2] - R[2][0]) * s, (R[1][0] - R[0][1]) * s])
    q1 = jnp.stack([(R[2][1] - R[1][2]) * s, r, (R[0][1] + R[1][0]) * s, (R[0][2] + R[2][0]) * s])
    q2 = jnp.stack([(R[0][2] - R[2][0]) * s, (R[0][1] + R[1][0]) * s, r, (R[1][2] + R[2][1]) * s])
    q3 = jnp.stack([(R[1][0] - R[0][1]) * s, (R[0][2] + R[2][0]) * s, (R[1][2] + R[2][1]) * s, r])
    q = jnp.select([i == 0, i == 1, i == 2], [q0, q1, q2], q3)
    return jnp.where(q[0] < 0, -q, q)


def rot_from_quat(q):
    w, x, y, z = q
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
    ])


def cholesky_factor(A) -> list:
    """The lower Cholesky factor of a small symmetric positive-definite A, unrolled, as a list
    of rows of scalars (``L[i][j]`` for j <= i). Pivots are floored at 1e-30 before the root."""
    n = A.shape[0]
    A = entries(A)
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = A[j][j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        s = jnp.maximum(s, 1e-30)
        L[j][j] = jnp.sqrt(s)
        inv = 1.0 / L[j][j]
        for i in range(j + 1, n):
            t = A[i][j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t * inv
    return L


def cholesky_substitute(L, b):
    """x with L L^T x = b: forward then back substitution over the factor of
    :func:`cholesky_factor` (linear in b)."""
    n = len(L)
    b = parts(b)
    y = [None] * n
    for i in range(n):
        t = b[i]
        for k in range(i):
            t = t - L[i][k] * y[k]
        y[i] = t / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        t = y[i]
        for k in range(i + 1, n):
            t = t - L[k][i] * x[k]
        x[i] = t / L[i][i]
    return jnp.stack(x)


def cholesky_solve(A, b):
    """Solve A x = b for a small symmetric positive-definite A by unrolled Cholesky.

    Unrolled over the (static) size: under ``vmap`` every operation is an
    element-wise op over the batch, ~2x faster on CPU than ``jnp.linalg.solve``.
    Returns ``(x, min_pivot)``; the smallest pivot of L (squared) bounds the
    smallest eigenvalue of A from above and flags near-singularity.
    """
    L = cholesky_factor(A)
    min_pivot = L[0][0]
    for j in range(1, len(L)):
        min_pivot = jnp.minimum(min_pivot, L[j][j])
    return cholesky_substitute(L, b), min_pivot


def spd_solve(A, b, matvec=None):
    """x = A^{-1} b for a small symmetric positive-definite A, differentiated implicitly.

    The value is :func:`cholesky_solve`'s, bit for bit. The derivative is the implicit
    function's, dx = A^{-1} (db - dA x), through ``jax.lax.custom_linear_solve``: reverse mode
    then runs one more pair of substitutions with the same factor and the transpose of
    ``matvec`` (default ``v -> A v``; pass e.g. ``v -> J^T (J v)`` to never differentiate the
    product that formed A), instead of the adjoint of every step of the factorisation (the
    square roots and divisions of the unrolled Cholesky were 45 % of the tuner's backward
    pass, docs/performance.md). Forward mode (``jax.jvp``, the cascade's theta_r_ddot) works
    the same way."""
    L = cholesky_factor(jax.lax.stop_gradient(A))
    if matvec is None:
        matvec = lambda v: mv(A, v)
    return jax.lax.custom_linear_solve(matvec, b, lambda _, r: cholesky_substitute(L, r), symmetric=True)


def _jacobi_columns(A, sweeps: int, vectors: bool):
    """One-sided (Hestenes) Jacobi on the columns of A: returns (the rotated columns A V, and V's
    columns when ``vectors``, else None). A sweep (the n(n-1)/2 plane rotations) is written out;
    the sweeps are a ``fori_loop`` over it, so the program holds one sweep, not ``sweeps`` copies
    (the unrolled sweeps were ~40 % of a recording rollout's traced program and of its compile,
    docs/performance.md; the arithmetic is the same)."""
    n = A.shape[1]
    eye = jnp.eye(n, dtype=A.dtype)
    cols = tuple(A[:, k] for k in range(n))
    V = tuple(eye[:, k] for k in range(n)) if vectors else ()

    def sweep(_, carry):
        cols, V = list(carry[0]), list(carry[1])
        for p in range(n - 1):
            for q in range(p + 1, n):
                a, b = cols[p], cols[q]
                alpha, beta, gamma = dot(a, a), dot(b, b), dot(a, b)
                d = beta - alpha
                sgn = jnp.where(d >= 0, 1.0, -1.0).astype(d.dtype)
                den = jnp.abs(d) + jnp.sqrt(d * d + 4.0 * gamma * gamma)
                t = jnp.where(den > 0, 2.0 * gamma * sgn / jnp.where(den > 0, den, 1.0), 0.0)
                c = jax.lax.rsqrt(1.0 + t * t)
                s = c * t
                cols[p], cols[q] = c * a - s * b, s * a + c * b
                if vectors:
                    V[p], V[q] = c * V[p] - s * V[q], s * V[p] + c * V[q]
        return tuple(cols), tuple(V)
    cols, V = jax.lax.fori_loop(0, sweeps, sweep, (cols, V))
    return list(cols), (list(V) if vectors else None)


def min_singular_value(A, sweeps: int = 6):
    """sigma_min(A) of a small square matrix by one-sided (Hestenes) Jacobi.

    ``jnp.linalg.svd`` is a LAPACK call per matrix on CPU: under ``vmap`` it dominated the
    loop, and in a program sharded over several CPU devices it deadlocked at batch >= 256
    (measured, docs/performance.md). Plane rotations orthogonalise the columns; the singular
    values are then the column norms, with relative accuracy even near singularity. Six
    sweeps converge a 6x6 to float32 round-off (quadratic convergence, tested against numpy).
    A diagnostic, not differentiated: the input's gradient is stopped (see
    :func:`min_singular_value_smooth`).
    """
    cols, _ = _jacobi_columns(jax.lax.stop_gradient(A), sweeps, vectors=False)
    norms = [dot(v, v) for v in cols]
    smallest = norms[0]
    for v in norms[1:]:
        smallest = jnp.minimum(smallest, v)
    return jnp.sqrt(smallest)


def min_singular_value_smooth(A, sweeps: int = 6):
    """sigma_min(A) with its derivative u^T dA v (u, v the singular vectors).

    The value is :func:`min_singular_value`'s. The derivative is that of |A v| at the Jacobi
    right singular vector v held fixed: v minimises |A v| over unit vectors, so its own
    variation does not enter (first order), and differentiating the rotations, whose angles
    are ill-conditioned at repeated singular values, is avoided."""
    cols, V = _jacobi_columns(jax.lax.stop_gradient(A), sweeps, vectors=True)
    norms = jnp.stack([dot(v, v) for v in cols])
    i = jnp.argmin(norms)
    v = jax.lax.stop_gradient(jnp.stack(V, axis=1)[:, i])
    Av = mv(A, v)
    smooth = jnp.sqrt(dot(Av, Av) + 1e-30)
    sigma = jnp.sqrt(norms[i])
    return sigma + (smooth - jax.lax.stop_gradient(smooth))

"""Scalar algebra with constant folding, shared by the rigid-body code (plants.chain, the
plant; control.dynamic, the controller's regressor).

A scalar is a Python float (a model constant, folded here) or a 0-d JAX value. XLA cannot
drop 0 * x (NaN semantics), so structural zeros and units of a model are resolved in Python
before XLA sees them. Vectors are lists of 3 scalars, matrices lists of rows.
"""
from __future__ import annotations


def isconst(a) -> bool:
    return isinstance(a, float)


def mul(a, b):
    if isconst(a):
        if isconst(b):
            return a * b
        a, b = b, a
    elif not isconst(b):
        return a * b
    # a traced, b constant
    if b == 0.0:
        return 0.0
    if b == 1.0:
        return a
    if b == -1.0:
        return -a
    return a * b


def add(a, b):
    if isconst(a) and a == 0.0:
        return b
    if isconst(b) and b == 0.0:
        return a
    return a + b


def neg(a):
    return 0.0 if isconst(a) and a == 0.0 else -a


def sub(a, b):
    if isconst(b) and b == 0.0:
        return a
    if isconst(a) and a == 0.0:
        return -b
    return a - b


def total(terms):
    out = 0.0
    for t in terms:
        out = add(out, t)
    return out


def dot(u, v):
    return total(mul(a, b) for a, b in zip(u, v))


def vadd(u, v):
    return [add(a, b) for a, b in zip(u, v)]


def vsub(u, v):
    return [sub(a, b) for a, b in zip(u, v)]


def vscale(s, v):
    return [mul(s, a) for a in v]


def cross(a, b):
    return [sub(mul(a[1], b[2]), mul(a[2], b[1])),
            sub(mul(a[2], b[0]), mul(a[0], b[2])),
            sub(mul(a[0], b[1]), mul(a[1], b[0]))]


def mv(A, v):
    return [dot(row, v) for row in A]


def mm(A, B):
    return [[total(mul(A[r][k], B[k][c]) for k in range(3)) for c in range(3)] for r in range(3)]

"""Small dense solvers of the ``model`` fit: exact 3-unknown NNLS, weighted normal equations, Cholesky.

The linear half of the variable projection in :mod:`btfscan.reconstruct._fit`:
for given nonlinear parameters the three linear coefficients of a channel
(diffuse, specular, retro) are the exact nonnegative least-squares solution,
found by enumerating all seven active sets.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _nnls3(G, r, yy, c):
    """Exact NNLS for 3 unknowns: min cᵀGc − 2cᵀr + yy, c ≥ 0 (all 7 active sets).

    Writes c and returns the objective (≥ 0 up to rounding).
    """
    best = yy
    c[0] = 0.0
    c[1] = 0.0
    c[2] = 0.0
    tr = G[0, 0] + G[1, 1] + G[2, 2]
    eps = 1e-12 * tr + 1e-300
    for mask in range(1, 8):
        i0 = mask & 1
        i1 = (mask >> 1) & 1
        i2 = (mask >> 2) & 1
        k = i0 + i1 + i2
        idx0 = 0
        idx1 = 0
        idx2 = 0
        m = 0
        for j in range(3):
            if (mask >> j) & 1:
                if m == 0:
                    idx0 = j
                elif m == 1:
                    idx1 = j
                else:
                    idx2 = j
                m += 1
        x0 = 0.0
        x1 = 0.0
        x2 = 0.0
        if k == 1:
            g = G[idx0, idx0] + eps
            x0 = r[idx0] / g
            if x0 < 0.0:
                continue
        elif k == 2:
            a = G[idx0, idx0] + eps
            b = G[idx0, idx1]
            d = G[idx1, idx1] + eps
            det = a * d - b * b
            if det <= 1e-14 * a * d:
                continue
            x0 = (d * r[idx0] - b * r[idx1]) / det
            x1 = (a * r[idx1] - b * r[idx0]) / det
            if x0 < 0.0 or x1 < 0.0:
                continue
        else:
            a = G[0, 0] + eps
            b = G[0, 1]
            cc = G[0, 2]
            d = G[1, 1] + eps
            e = G[1, 2]
            f = G[2, 2] + eps
            A00 = d * f - e * e
            A01 = cc * e - b * f
            A02 = b * e - cc * d
            det = a * A00 + b * A01 + cc * A02
            if det <= 1e-12 * a * d * f:
                continue
            A11 = a * f - cc * cc
            A12 = b * cc - a * e
            A22 = a * d - b * b
            x0 = (A00 * r[0] + A01 * r[1] + A02 * r[2]) / det
            x1 = (A01 * r[0] + A11 * r[1] + A12 * r[2]) / det
            x2 = (A02 * r[0] + A12 * r[1] + A22 * r[2]) / det
            if x0 < 0.0 or x1 < 0.0 or x2 < 0.0:
                continue
        if k == 1:
            s0 = x0 if idx0 == 0 else 0.0
            s1 = x0 if idx0 == 1 else 0.0
            s2 = x0 if idx0 == 2 else 0.0
        elif k == 2:
            s0 = x0 if idx0 == 0 else 0.0
            s1 = x0 if idx0 == 1 else (x1 if idx1 == 1 else 0.0)
            s2 = x1 if idx1 == 2 else 0.0
        else:
            s0 = x0
            s1 = x1
            s2 = x2
        obj = (yy - 2.0 * (s0 * r[0] + s1 * r[1] + s2 * r[2])
               + s0 * s0 * G[0, 0] + s1 * s1 * G[1, 1] + s2 * s2 * G[2, 2]
               + 2.0 * (s0 * s1 * G[0, 1] + s0 * s2 * G[0, 2] + s1 * s2 * G[1, 2]))
        if obj < best:
            best = obj
            c[0] = s0
            c[1] = s1
            c[2] = s2
    return best


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _solve_linear(B, y, w, c, G, r):
    """Weighted NNLS of y ≈ cᵀB (weights w); fills c; uses scratch G (3,3), r (3)."""
    S = y.shape[0]
    B0 = B[0]
    B1 = B[1]
    B2 = B[2]
    g00 = 0.0
    g01 = 0.0
    g02 = 0.0
    g11 = 0.0
    g12 = 0.0
    g22 = 0.0
    r0 = 0.0
    r1 = 0.0
    r2 = 0.0
    yy = 0.0
    # local sums (no stores in the loop), no skip of w = 0 (those terms add 0): the loop vectorises
    for s in range(S):
        ws = w[s]
        b0 = B0[s]
        b1 = B1[s]
        b2 = B2[s]
        ys = y[s]
        wb0 = ws * b0
        wb1 = ws * b1
        wb2 = ws * b2
        g00 += wb0 * b0
        g01 += wb0 * b1
        g02 += wb0 * b2
        g11 += wb1 * b1
        g12 += wb1 * b2
        g22 += wb2 * b2
        r0 += wb0 * ys
        r1 += wb1 * ys
        r2 += wb2 * ys
        yy += ws * ys * ys
    G[0, 0] = g00
    G[0, 1] = g01
    G[0, 2] = g02
    G[1, 1] = g11
    G[1, 2] = g12
    G[2, 2] = g22
    G[1, 0] = g01
    G[2, 0] = g02
    G[2, 1] = g12
    r[0] = r0
    r[1] = r1
    r[2] = r2
    _nnls3(G, r, yy, c)


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _solve_sym(A, g, x):
    """Solve the small SPD system A x = g by Cholesky; returns False if not SPD."""
    n = g.shape[0]
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    z = np.zeros(n)
    for i in range(n):
        s = g[i]
        for k in range(i):
            s -= L[i, k] * z[k]
        z[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = z[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return True

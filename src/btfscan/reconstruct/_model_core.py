"""Numerical core of the ``model`` reconstruction method (issue 5, item 2).

A compact, physically based per-texel reflectance model and its batched,
bounded, robust least-squares fit. Values follow SPEC §6: a texel reads what a
linear camera records under a directional light of unit irradiance at normal
incidence, so every term includes the cosine of the light with the (tilted)
texel normal and a white Lambertian texel reads cos θi.

Model (per texel, per channel c)::

    f_c(l, v) = kd_c · (l·n)                                   diffuse (Lambert)
              + ks_c · D(h) G(l, v) F(h·l) / (F0 · 4 (v·n))    anisotropic GGX lobe
              + kr_c · (l·n) / (1 + (1 − l·v) / w)²             retro-reflection

* ``n``: texel normal from the two slopes (sx, sy): n ∝ (sx, sy, 1); it tilts the
  diffuse term and the lobe alike (a normal map).
* D: anisotropic GGX (Trowbridge–Reitz) with roughnesses αx, αy along the tangents
  rotated by ψ about n; G: Smith height-correlated shadowing-masking, exact for
  GGX: G = 1 / (1 + Λ(l) + Λ(v)); F: Schlick, F = F0 + (1 − F0)(1 − h·l)^5,
  divided by F0 so that ks_c is the specular reflectance at normal incidence and
  F0 only sets how much the lobe brightens towards grazing angles.
* The retro-reflective term (width w) covers back-scattering (dusty, fibrous and
  retro-reflective samples) that a forward lobe cannot.

GGX rather than Ward: GGX's long tails match measured materials better than Ward's
Gaussian-like falloff, it has an exact Smith shadowing-masking term (Ward has
none, and its normalisation is off at grazing angles), and it stays finite and
smooth for rough lobes, which keeps the fit well conditioned.

Parameter vector (``PARAM_NAMES``, 16 per texel): 7 nonlinear (sx, sy, ψ [rad],
ln αx, ln αy, F0, ln w) and 9 linear (kd RGB, ks RGB, kr RGB). The fit uses
variable projection: for given nonlinear parameters the 3 linear coefficients of
each channel are the exact nonnegative least-squares solution (3 basis
functions: all 7 active sets enumerated), so Levenberg–Marquardt only searches
the 7 nonlinear parameters (on the channel mean, the linear colours are solved
per channel at the end). Starts: a small grid of normals (half-vector of the
brightest sample, light of the brightest sample, +z) × roughness/anisotropy
candidates, the best one is refined by projected LM with forward-difference
Jacobians, a soft-L1 robust loss (IRLS weights) and saturated samples treated as
lower bounds. Everything runs in numba, in parallel over texels.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan.geometry import angles_to_vectors

#: Names of the 16 per-texel parameters, in order.
PARAM_NAMES: tuple[str, ...] = (
    "slope_x", "slope_y", "psi", "log_alpha_x", "log_alpha_y", "f0", "log_retro_width",
    "kd_r", "kd_g", "kd_b", "ks_r", "ks_g", "ks_b", "kr_r", "kr_g", "kr_b",
)
N_NONLINEAR = 7
N_PARAMS = 16

#: Bounds of the nonlinear parameters (ψ is periodic and unbounded). Roughness ≥ 0.05: the
#: rig samples azimuth in 15° steps, a narrower lobe is not resolved and fitting one to a
#: glint extrapolates it as a spurious highlight (sandpaper01 at α = 180°: +2.5 dB).
LOWER = np.array([-0.8, -0.8, -1e9, math.log(0.05), math.log(0.05), 0.02, math.log(0.02)])
UPPER = np.array([0.8, 0.8, 1e9, math.log(1.0), math.log(1.0), 1.0, math.log(2.0)])

_INV_PI = 1.0 / math.pi


def direction_geometry(directions: ArrayLike) -> NDArray[np.float64]:
    """Per-direction constants (S, 11): l (3), v (3), h (3), l·v, (1 − h·l)^5.

    ``directions`` rows are (θi, φi, θv, φv) in degrees (SPEC §2).
    """
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 4)
    l = angles_to_vectors(d[:, 0], d[:, 1])
    v = angles_to_vectors(d[:, 2], d[:, 3])
    h = l + v
    hn = np.linalg.norm(h, axis=1, keepdims=True)
    h = np.where(hn > 1e-12, h / np.maximum(hn, 1e-12), np.array([0.0, 0.0, 1.0]))
    lv = np.sum(l * v, axis=1)
    hl = np.clip(np.sum(h * l, axis=1), 0.0, 1.0)
    return np.ascontiguousarray(np.column_stack([l, v, h, lv, (1.0 - hl) ** 5]))


# --------------------------------------------------------------------------- numba kernels


@nb.njit(cache=True, fastmath=True, inline="always")
def _frame(th):
    """Normal n and rotated tangents u, w (each 3 floats) of nonlinear parameters ``th``."""
    sx = th[0]
    sy = th[1]
    inv = 1.0 / math.sqrt(1.0 + sx * sx + sy * sy)
    nx = sx * inv
    ny = sy * inv
    nz = inv
    # t = e_x − nx n, normalised (nz ≥ 0.78, so e_x is never along n)
    tx = 1.0 - nx * nx
    ty = -nx * ny
    tz = -nx * nz
    tn = 1.0 / math.sqrt(tx * tx + ty * ty + tz * tz)
    tx *= tn
    ty *= tn
    tz *= tn
    # b = n × t
    bx = ny * tz - nz * ty
    by = nz * tx - nx * tz
    bz = nx * ty - ny * tx
    c = math.cos(th[2])
    s = math.sin(th[2])
    return (nx, ny, nz, c * tx + s * bx, c * ty + s * by, c * tz + s * bz,
            -s * tx + c * bx, -s * ty + c * by, -s * tz + c * bz)


@nb.njit(cache=True, fastmath=True)
def _basis(th, geo, B):
    """Fill B (3, S) with the diffuse, specular and retro basis functions at ``th``.

    ``geo`` is the transposed direction geometry (11, S). Branch-free, so it vectorises.
    """
    nx, ny, nz, ux, uy, uz, wx, wy, wz = _frame(th)
    ax = math.exp(th[3])
    ay = math.exp(th[4])
    ax2 = ax * ax
    ay2 = ay * ay
    iax2 = 1.0 / ax2
    iay2 = 1.0 / ay2
    dnorm = 0.25 * _INV_PI / (ax * ay)
    kf = 1.0 / th[5] - 1.0
    iw = 1.0 / math.exp(th[6])
    S = geo.shape[1]
    gl0 = geo[0]
    gl1 = geo[1]
    gl2 = geo[2]
    gv0 = geo[3]
    gv1 = geo[4]
    gv2 = geo[5]
    gh0 = geo[6]
    gh1 = geo[7]
    gh2 = geo[8]
    glv = geo[9]
    gf5 = geo[10]
    B0 = B[0]
    B1 = B[1]
    B2 = B[2]
    for s in range(S):
        lx = gl0[s]
        ly = gl1[s]
        lz = gl2[s]
        vx = gv0[s]
        vy = gv1[s]
        vz = gv2[s]
        hx = gh0[s]
        hy = gh1[s]
        hz = gh2[s]
        ln = lx * nx + ly * ny + lz * nz
        vn = vx * nx + vy * ny + vz * nz
        hn = hx * nx + hy * ny + hz * nz
        lnc = max(ln, 0.0)
        z = 1.0 + (1.0 - glv[s]) * iw
        lns = max(ln, 1e-6)
        vns = max(vn, 1e-4)
        hu = hx * ux + hy * uy + hz * uz
        hw = hx * wx + hy * wy + hz * wz
        q = hu * hu * iax2 + hw * hw * iay2 + hn * hn
        lu = lx * ux + ly * uy + lz * uz
        lw = lx * wx + ly * wy + lz * wz
        vu = vx * ux + vy * uy + vz * uz
        vw = vx * wx + vy * wy + vz * wz
        a2l = (lu * lu * ax2 + lw * lw * ay2) / (lns * lns)
        a2v = (vu * vu * ax2 + vw * vw * ay2) / (vns * vns)
        spec = dnorm * (1.0 + kf * gf5[s]) / (q * q * vns * 0.5 * (math.sqrt(1.0 + a2l) + math.sqrt(1.0 + a2v)))
        ok = (ln > 0.0) and (vn > 1e-4) and (hn > 0.0)
        B0[s] = lnc
        B1[s] = spec if ok else 0.0
        B2[s] = lnc / (z * z)


@nb.njit(cache=True, fastmath=True)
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


@nb.njit(cache=True, fastmath=True)
def _solve_linear(B, y, w, c, G, r):
    """Weighted NNLS of y ≈ cᵀB (weights w); fills c; uses scratch G (3,3), r (3)."""
    S = y.shape[0]
    for i in range(3):
        r[i] = 0.0
        for j in range(3):
            G[i, j] = 0.0
    yy = 0.0
    for s in range(S):
        ws = w[s]
        if ws == 0.0:
            continue
        b0 = B[0, s]
        b1 = B[1, s]
        b2 = B[2, s]
        ys = y[s]
        G[0, 0] += ws * b0 * b0
        G[0, 1] += ws * b0 * b1
        G[0, 2] += ws * b0 * b2
        G[1, 1] += ws * b1 * b1
        G[1, 2] += ws * b1 * b2
        G[2, 2] += ws * b2 * b2
        r[0] += ws * b0 * ys
        r[1] += ws * b1 * ys
        r[2] += ws * b2 * ys
        yy += ws * ys * ys
    G[1, 0] = G[0, 1]
    G[2, 0] = G[0, 2]
    G[2, 1] = G[1, 2]
    _nnls3(G, r, yy, c)


@nb.njit(cache=True, fastmath=True)
def _model_and_cost(B, c, y, sat, delta, m):
    """Model m = cᵀB and robust (soft-L1) cost; saturated samples are lower bounds."""
    S = y.shape[0]
    cost = 0.0
    d2 = delta * delta
    for s in range(S):
        ms = c[0] * B[0, s] + c[1] * B[1, s] + c[2] * B[2, s]
        m[s] = ms
        rs = y[s] - ms
        if sat[s] and rs < 0.0:
            rs = 0.0
        cost += 2.0 * d2 * (math.sqrt(1.0 + rs * rs / d2) - 1.0)
    return cost


@nb.njit(cache=True, fastmath=True)
def _weights(y, m, sat, delta, w):
    """IRLS weights of the soft-L1 loss; 0 for saturated samples the model already exceeds."""
    d2 = delta * delta
    for s in range(y.shape[0]):
        rs = y[s] - m[s]
        if sat[s] and rs <= 0.0:
            w[s] = 0.0
        else:
            w[s] = 1.0 / math.sqrt(1.0 + rs * rs / d2)


@nb.njit(cache=True, fastmath=True)
def _clip(th, lo, hi):
    for j in range(th.shape[0]):
        if th[j] < lo[j]:
            th[j] = lo[j]
        elif th[j] > hi[j]:
            th[j] = hi[j]


@nb.njit(cache=True, fastmath=True)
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


@nb.njit(cache=True, fastmath=True)
def _basis_jac(th, geo, c, B, J):
    """Columns 2–6 of J (S, 7): derivative of the model cᵀB w.r.t. ψ, ln αx, ln αy, F0, ln w."""
    nx, ny, nz, ux, uy, uz, wx, wy, wz = _frame(th)
    ax = math.exp(th[3])
    ay = math.exp(th[4])
    ax2 = ax * ax
    ay2 = ay * ay
    iax2 = 1.0 / ax2
    iay2 = 1.0 / ay2
    f0 = th[5]
    kf = 1.0 / f0 - 1.0
    wr = math.exp(th[6])
    iw = 1.0 / wr
    c1 = c[1]
    c2 = c[2]
    for s in range(geo.shape[1]):
        J[s, 2] = 0.0
        J[s, 3] = 0.0
        J[s, 4] = 0.0
        J[s, 5] = 0.0
        J[s, 6] = 0.0
        lx = geo[0, s]
        ly = geo[1, s]
        lz = geo[2, s]
        ln = lx * nx + ly * ny + lz * nz
        if ln <= 0.0:
            continue
        z = (1.0 - geo[9, s]) * iw
        J[s, 6] = c2 * B[2, s] * 2.0 * z / (1.0 + z)
        b1 = B[1, s]
        if b1 == 0.0:
            continue
        vx = geo[3, s]
        vy = geo[4, s]
        vz = geo[5, s]
        hx = geo[6, s]
        hy = geo[7, s]
        hz = geo[8, s]
        vn = vx * nx + vy * ny + vz * nz
        hn = hx * nx + hy * ny + hz * nz
        hu = hx * ux + hy * uy + hz * uz
        hw = hx * wx + hy * wy + hz * wz
        q = hu * hu * iax2 + hw * hw * iay2 + hn * hn
        lu = lx * ux + ly * uy + lz * uz
        lw = lx * wx + ly * wy + lz * wz
        vu = vx * ux + vy * uy + vz * uz
        vw = vx * wx + vy * wy + vz * wz
        il2 = 1.0 / (ln * ln)
        iv2 = 1.0 / (vn * vn)
        Sl = math.sqrt(1.0 + (lu * lu * ax2 + lw * lw * ay2) * il2)
        Sv = math.sqrt(1.0 + (vu * vu * ax2 + vw * vw * ay2) * iv2)
        iSS = 1.0 / (Sl + Sv)
        iq = 1.0 / q
        cb = c1 * b1
        # ψ
        dq = 2.0 * hu * hw * (iax2 - iay2)
        d2 = 2.0 * (ax2 - ay2)
        dS = 0.5 * (lu * lw * d2 * il2 / Sl + vu * vw * d2 * iv2 / Sv)
        J[s, 2] = cb * (-2.0 * dq * iq - dS * iSS)
        # ln αx
        dq = -2.0 * hu * hu * iax2
        dS = 0.5 * (2.0 * lu * lu * ax2 * il2 / Sl + 2.0 * vu * vu * ax2 * iv2 / Sv)
        J[s, 3] = cb * (-1.0 - 2.0 * dq * iq - dS * iSS)
        # ln αy
        dq = -2.0 * hw * hw * iay2
        dS = 0.5 * (2.0 * lw * lw * ay2 * il2 / Sl + 2.0 * vw * vw * ay2 * iv2 / Sv)
        J[s, 4] = cb * (-1.0 - 2.0 * dq * iq - dS * iSS)
        # F0: b1 ∝ (1 + kf F5), dkf/dF0 = −1/F0²
        f5 = geo[10, s]
        J[s, 5] = cb * (-f5 / (f0 * f0)) / (1.0 + kf * f5)


@nb.njit(cache=True, fastmath=True)
def _kaufman(B, c, w, J):
    """Project J's columns off the span of the free basis functions (weighted), in place."""
    S = B.shape[1]
    P = J.shape[1]
    f0 = 1.0 if c[0] > 0.0 else 0.0
    f1 = 1.0 if c[1] > 0.0 else 0.0
    f2 = 1.0 if c[2] > 0.0 else 0.0
    if f0 + f1 + f2 == 0.0:
        return
    g00 = 0.0
    g01 = 0.0
    g02 = 0.0
    g11 = 0.0
    g12 = 0.0
    g22 = 0.0
    R = np.zeros((3, P))
    for s in range(S):
        ws = w[s]
        b0 = ws * B[0, s] * f0
        b1 = ws * B[1, s] * f1
        b2 = ws * B[2, s] * f2
        g00 += b0 * B[0, s]
        g01 += b0 * B[1, s]
        g02 += b0 * B[2, s]
        g11 += b1 * B[1, s]
        g12 += b1 * B[2, s]
        g22 += b2 * B[2, s]
        for j in range(P):
            x = J[s, j]
            R[0, j] += b0 * x
            R[1, j] += b1 * x
            R[2, j] += b2 * x
    # inactive rows/cols -> identity (their R rows are 0, so their coefficients are 0)
    g01 *= f0 * f1
    g02 *= f0 * f2
    g12 *= f1 * f2
    tr = g00 + g11 + g22
    eps = 1e-12 * tr + 1e-300
    g00 = g00 * f0 + (1.0 - f0) + eps
    g11 = g11 * f1 + (1.0 - f1) + eps
    g22 = g22 * f2 + (1.0 - f2) + eps
    A00 = g11 * g22 - g12 * g12
    A01 = g02 * g12 - g01 * g22
    A02 = g01 * g12 - g02 * g11
    A11 = g00 * g22 - g02 * g02
    A12 = g01 * g02 - g00 * g12
    A22 = g00 * g11 - g01 * g01
    det = g00 * A00 + g01 * A01 + g02 * A02
    if not (det > 0.0):
        return
    idet = 1.0 / det
    Z = np.empty((3, P))
    for j in range(P):
        r0 = R[0, j]
        r1 = R[1, j]
        r2 = R[2, j]
        Z[0, j] = (A00 * r0 + A01 * r1 + A02 * r2) * idet * f0
        Z[1, j] = (A01 * r0 + A11 * r1 + A12 * r2) * idet * f1
        Z[2, j] = (A02 * r0 + A12 * r1 + A22 * r2) * idet * f2
    for s in range(S):
        b0 = B[0, s]
        b1 = B[1, s]
        b2 = B[2, s]
        for j in range(P):
            J[s, j] -= b0 * Z[0, j] + b1 * Z[1, j] + b2 * Z[2, j]


@nb.njit(cache=True, fastmath=True)
def _lm(th, y, sat, w, delta, geo, lo, hi, max_iter, tol, B, c):
    """Projected Levenberg–Marquardt on the variable-projection residual, from ``th`` (in place).

    Kaufman's Jacobian: the model derivative at fixed linear coefficients c (analytic
    for ψ, αx, αy, F0, w; forward differences for the two slopes), projected off the
    span of the active basis functions. IRLS weights ``w`` (soft-L1) are updated every
    iteration. On return B, c, w belong to ``th``; returns (robust cost, iterations).
    """
    S = geo.shape[1]
    P = 7
    J = np.empty((S, P))
    A = np.empty((P, P))
    Ad = np.empty((P, P))
    g = np.empty(P)
    step = np.empty(P)
    trial = np.empty(P)
    m = np.empty(S)
    mt = np.empty(S)
    ct = np.empty(3)
    Bt = np.empty((3, S))
    G = np.empty((3, 3))
    rr = np.empty(3)
    lam = 1e-2
    n_it = 0
    _basis(th, geo, B)
    _solve_linear(B, y, w, c, G, rr)
    cost = _model_and_cost(B, c, y, sat, delta, m)
    for it in range(max_iter):
        n_it += 1
        _weights(y, m, sat, delta, w)
        _solve_linear(B, y, w, c, G, rr)
        cost = _model_and_cost(B, c, y, sat, delta, m)
        if cost <= 1e-30 or c[1] <= 0.0 and c[2] <= 0.0:
            break  # exact, or no nonlinear term left to adjust
        _basis_jac(th, geo, c, B, J)
        for j in range(2):
            for i in range(P):
                trial[i] = th[i]
            trial[j] = th[j] + 1e-6
            _basis(trial, geo, Bt)
            for s in range(S):
                J[s, j] = ((c[0] * Bt[0, s] + c[1] * Bt[1, s] + c[2] * Bt[2, s]) - m[s]) * 1e6
        _kaufman(B, c, w, J)
        for i in range(P):
            g[i] = 0.0
            for k in range(P):
                A[i, k] = 0.0
        for s in range(S):
            ws = w[s]
            if ws == 0.0:
                continue
            rs = ws * (y[s] - m[s])
            for i in range(P):
                wj = ws * J[s, i]
                g[i] += J[s, i] * rs
                for k in range(i + 1):
                    A[i, k] += wj * J[s, k]
        for i in range(P):
            for k in range(i):
                A[k, i] = A[i, k]
        accepted = False
        tcost = cost
        for tries in range(8):
            for i in range(P):
                for k in range(P):
                    Ad[i, k] = A[i, k]
                Ad[i, i] = A[i, i] * (1.0 + lam) + 1e-12 * (1.0 + A[i, i])
            if not _solve_sym(Ad, g, step):
                lam *= 10.0
                continue
            for i in range(P):
                trial[i] = th[i] + step[i]
            _clip(trial, lo, hi)
            _basis(trial, geo, Bt)
            _solve_linear(Bt, y, w, ct, G, rr)
            tcost = _model_and_cost(Bt, ct, y, sat, delta, mt)
            if tcost < cost and tcost == tcost:
                accepted = True
                break
            lam *= 5.0
        if not accepted:
            break
        rel = (cost - tcost) / max(cost, 1e-300)
        for i in range(P):
            th[i] = trial[i]
        for s in range(S):
            m[s] = mt[s]
            B[0, s] = Bt[0, s]
            B[1, s] = Bt[1, s]
            B[2, s] = Bt[2, s]
        c[0] = ct[0]
        c[1] = ct[1]
        c[2] = ct[2]
        cost = tcost
        lam = max(lam * 0.3, 1e-7)
        if rel < tol:
            break
    return cost, n_it


@nb.njit(cache=True, fastmath=True)
def _start_cost(th, y, sat, w, delta, geo, lo, hi, B, c, G, rr, m):
    _clip(th, lo, hi)
    _basis(th, geo, B)
    _solve_linear(B, y, w, c, G, rr)
    return _model_and_cost(B, c, y, sat, delta, m)


@nb.njit(cache=True, fastmath=True)
def _fit_texel(y3, sat3, geo, lo, hi, grid_alpha, delta_rel, max_iter, tol, n_starts, out):
    """Fit one texel: y3 (3, S) samples, sat3 (3, S) saturation flags; writes out (16,).

    Returns (robust cost of the channel mean, LM iterations).
    """
    S = geo.shape[1]
    P = 7
    y = np.empty(S)
    sat = np.zeros(S, dtype=nb.boolean)
    ymax = 0.0
    ibest = 0
    for s in range(S):
        v = (y3[0, s] + y3[1, s] + y3[2, s]) / 3.0
        y[s] = v
        sat[s] = sat3[0, s] or sat3[1, s] or sat3[2, s]
        if v > ymax:
            ymax = v
            ibest = s
    delta = max(delta_rel * ymax, 1e-6)
    B = np.empty((3, S))
    m = np.empty(S)
    w0 = np.ones(S)
    for s in range(S):
        if sat[s]:
            w0[s] = 0.0  # lower bounds enter only once the model falls below them
    w = w0.copy()
    c = np.zeros(3)
    G = np.empty((3, 3))
    rr = np.empty(3)
    th = np.empty(P)
    # ---- starts: normals (half-vector of the brightest sample, its light, +z) with a medium
    #      isotropic lobe; then roughness/anisotropy candidates at the best normal
    NC = 3 + grid_alpha.shape[0]
    cand = np.empty((NC, P))
    ccost = np.empty(NC)
    hz = max(geo[8, ibest], 0.2)
    lz = max(geo[2, ibest], 0.2)
    for a in range(3):
        if a == 0:
            cand[a, 0] = geo[6, ibest] / hz
            cand[a, 1] = geo[7, ibest] / hz
        elif a == 1:
            cand[a, 0] = 0.5 * geo[0, ibest] / lz
            cand[a, 1] = 0.5 * geo[1, ibest] / lz
        else:
            cand[a, 0] = 0.0
            cand[a, 1] = 0.0
        cand[a, 2] = 0.0
        cand[a, 3] = math.log(0.15)
        cand[a, 4] = math.log(0.15)
        cand[a, 5] = 0.3
        cand[a, 6] = math.log(0.15)
        for j in range(P):
            th[j] = cand[a, j]
        ccost[a] = _start_cost(th, y, sat, w, delta, geo, lo, hi, B, c, G, rr, m)
        for j in range(P):
            cand[a, j] = th[j]
    besta = 0
    for a in range(1, 3):
        if ccost[a] < ccost[besta]:
            besta = a
    for k in range(grid_alpha.shape[0]):
        i = 3 + k
        cand[i, 0] = cand[besta, 0]
        cand[i, 1] = cand[besta, 1]
        cand[i, 2] = grid_alpha[k, 2]
        cand[i, 3] = grid_alpha[k, 0]
        cand[i, 4] = grid_alpha[k, 1]
        cand[i, 5] = 0.3
        cand[i, 6] = math.log(0.15)
        for j in range(P):
            th[j] = cand[i, j]
        ccost[i] = _start_cost(th, y, sat, w, delta, geo, lo, hi, B, c, G, rr, m)
        for j in range(P):
            cand[i, j] = th[j]
    order = np.argsort(ccost)
    # ---- LM from the best start; more starts if asked for, or if the lobe vanished
    best_cost = 1e300
    best_th = np.empty(P)
    n_it = 0
    tries = 0
    for r in range(NC):
        if tries >= max(n_starts, 1) and not (r == 1 and (c[1] <= 0.0 or th[3] >= hi[3] - 1e-9)):
            break
        if r >= 2 and tries >= max(n_starts, 1):
            break
        for j in range(P):
            th[j] = cand[order[r], j]
        for s in range(S):
            w[s] = w0[s]
        cost, it = _lm(th, y, sat, w, delta, geo, lo, hi, max_iter, tol, B, c)
        n_it += it
        tries += 1
        if cost < best_cost:
            best_cost = cost
            for j in range(P):
                best_th[j] = th[j]
    for j in range(P):
        th[j] = best_th[j]
    # canonical form: αx ≥ αy (swapping the tangents turns ψ by 90°), ψ in [−π/2, π/2)
    if th[4] > th[3]:
        tmp = th[3]
        th[3] = th[4]
        th[4] = tmp
        th[2] += 0.5 * math.pi
    th[2] = th[2] - math.pi * math.floor(th[2] / math.pi + 0.5)
    for j in range(P):
        out[j] = th[j]
    # ---- final linear colours, per channel, with the final robust weights
    _basis(th, geo, B)
    for s in range(S):
        w[s] = w0[s]
    _solve_linear(B, y, w, c, G, rr)
    _model_and_cost(B, c, y, sat, delta, m)
    _weights(y, m, sat, delta, w)
    _solve_linear(B, y, w, c, G, rr)
    best_cost = _model_and_cost(B, c, y, sat, delta, m)
    wc = np.empty(S)
    yc = np.empty(S)
    ct = np.empty(3)
    for ch in range(3):
        for s in range(S):
            yc[s] = y3[ch, s]
            rs = y[s] - m[s]
            wc[s] = 0.0 if sat3[ch, s] else 1.0 / math.sqrt(1.0 + rs * rs / (delta * delta))
        # saturated samples are lower bounds: add the violated ones, re-solve (active set)
        for rep in range(5):
            _solve_linear(B, yc, wc, ct, G, rr)
            changed = False
            for s in range(S):
                if sat3[ch, s]:
                    ms = ct[0] * B[0, s] + ct[1] * B[1, s] + ct[2] * B[2, s]
                    if ms < yc[s] - 1e-9 and wc[s] == 0.0:
                        wc[s] = 1.0
                        changed = True
            if not changed:
                break
        out[7 + ch] = ct[0]
        out[10 + ch] = ct[1]
        out[13 + ch] = ct[2]
    return best_cost, n_it


@nb.njit(cache=True, parallel=True)
def _fit_all(Y, SAT, geo, lo, hi, grid_alpha, delta_rel, max_iter, tol, n_starts, out, cost, iters):
    T = Y.shape[0]
    for t in nb.prange(T):
        cost[t], iters[t] = _fit_texel(Y[t], SAT[t], geo, lo, hi, grid_alpha, delta_rel, max_iter, tol, n_starts, out[t])


@nb.njit(cache=True, fastmath=True)
def _texel_constants(params, F):
    """Per-texel constants F (T, 25) of :func:`_evaluate_all` (frame, roughness, colours)."""
    for t in range(params.shape[0]):
        p = params[t]
        nx, ny, nz, ux, uy, uz, wx, wy, wz = _frame(p[:7])
        ax = math.exp(p[3])
        ay = math.exp(p[4])
        F[t, 0] = nx
        F[t, 1] = ny
        F[t, 2] = nz
        F[t, 3] = ux
        F[t, 4] = uy
        F[t, 5] = uz
        F[t, 6] = wx
        F[t, 7] = wy
        F[t, 8] = wz
        F[t, 9] = ax * ax
        F[t, 10] = ay * ay
        F[t, 11] = _INV_PI / (ax * ay)
        F[t, 12] = 1.0 / p[5] - 1.0
        F[t, 13] = 1.0 / math.exp(p[6])
        F[t, 14] = 1.0 if (p[10] > 0.0 or p[11] > 0.0 or p[12] > 0.0) else 0.0
        F[t, 15] = 1.0 if (p[13] > 0.0 or p[14] > 0.0 or p[15] > 0.0) else 0.0
        for k in range(9):
            F[t, 16 + k] = p[7 + k]


@nb.njit(cache=True, parallel=True, fastmath=True)
def _evaluate_all(params, geo, out):
    """out (S, T, 3) float32 = model(params (T, 16)) at geo (S, 11), never negative.

    Parallel over directions; each direction's row of texels is written contiguously.
    """
    T = params.shape[0]
    S = geo.shape[0]
    F = np.empty((T, 25))
    _texel_constants(params, F)
    for s in nb.prange(S):
        lx = geo[s, 0]
        ly = geo[s, 1]
        lz = geo[s, 2]
        vx = geo[s, 3]
        vy = geo[s, 4]
        vz = geo[s, 5]
        hx = geo[s, 6]
        hy = geo[s, 7]
        hz = geo[s, 8]
        lv1 = geo[s, 9] - 1.0
        f5 = geo[s, 10]
        for t in range(T):
            f = F[t]
            ln = lx * f[0] + ly * f[1] + lz * f[2]
            if ln <= 0.0:
                out[s, t, 0] = 0.0
                out[s, t, 1] = 0.0
                out[s, t, 2] = 0.0
                continue
            b2 = 0.0
            if f[15] > 0.0:
                z = 1.0 - lv1 * f[13]
                b2 = ln / (z * z)
            b1 = 0.0
            if f[14] > 0.0:
                vn = vx * f[0] + vy * f[1] + vz * f[2]
                hn = hx * f[0] + hy * f[1] + hz * f[2]
                if vn > 1e-4 and hn > 0.0:
                    ax2 = f[9]
                    ay2 = f[10]
                    hu = hx * f[3] + hy * f[4] + hz * f[5]
                    hw = hx * f[6] + hy * f[7] + hz * f[8]
                    q = hu * hu / ax2 + hw * hw / ay2 + hn * hn
                    lu = lx * f[3] + ly * f[4] + lz * f[5]
                    lw = lx * f[6] + ly * f[7] + lz * f[8]
                    vu = vx * f[3] + vy * f[4] + vz * f[5]
                    vw = vx * f[6] + vy * f[7] + vz * f[8]
                    a2l = (lu * lu * ax2 + lw * lw * ay2) / (ln * ln)
                    a2v = (vu * vu * ax2 + vw * vw * ay2) / (vn * vn)
                    G = 2.0 / (math.sqrt(1.0 + a2l) + math.sqrt(1.0 + a2v))
                    b1 = f[11] / (q * q) * G * (1.0 + f[12] * f5) / (4.0 * vn)
            for ch in range(3):
                v = f[16 + ch] * ln + f[19 + ch] * b1 + f[22 + ch] * b2
                out[s, t, ch] = v if v > 0.0 else 0.0


@nb.njit(cache=True, parallel=True, fastmath=True)
def _csr_scale_add(indptr, indices, data, X, kappa_out, out):
    """out[t] = kappa_out · out[t] + Σ_j data[j] · X[indices[j]] over CSR row t (float32, in place).

    X (S, N), out (T, N), kappa_out (N,); parallel over target rows t.
    """
    T = out.shape[0]
    N = out.shape[1]
    for t in nb.prange(T):
        row = out[t]
        for n in range(N):
            row[n] *= kappa_out[n]
        for j in range(indptr[t], indptr[t + 1]):
            a = np.float32(data[j])
            xr = X[indices[j]]
            for n in range(N):
                row[n] += a * xr[n]


def csr_scale_add(matrix, X: NDArray[np.float32], out: NDArray[np.float32], scale: NDArray | None = None) -> None:
    """In place: out = scale · out + matrix @ X for a sparse (T, S) ``matrix``, X (S, N), out (T, N).

    ``scale`` (N,) multiplies each column of ``out`` first (1 if None). Memory-bound and
    parallel: far cheaper than a dense GEMM for the ~30 nonzeros per row of a linear method.
    """
    m = matrix.tocsr()
    n = out.shape[1]
    k = np.ones(n, dtype=np.float32) if scale is None else np.ascontiguousarray(scale, dtype=np.float32).reshape(n)
    _csr_scale_add(m.indptr.astype(np.int64), m.indices.astype(np.int64), m.data.astype(np.float64),
                   np.ascontiguousarray(X, dtype=np.float32), k, out)


# --------------------------------------------------------------------------- public functions


def _default_grid() -> NDArray[np.float64]:
    """Roughness/anisotropy starts: (ln αx, ln αy, ψ) rows."""
    rows = [(a, a, 0.0) for a in (0.04, 0.12, 0.35)]
    for psi in (0.0, 0.25 * math.pi, 0.5 * math.pi, 0.75 * math.pi):
        rows.append((0.05, 0.3, psi))
    return np.array([(math.log(ax), math.log(ay), p) for ax, ay, p in rows], dtype=np.float64)


def evaluate_model(directions: ArrayLike, params: ArrayLike) -> NDArray[np.float32]:
    """Model values (S, T, 3) float32 at ``directions`` (S, 4) deg for ``params`` (T, 16).

    Values follow SPEC §6 (they include the cosine of the light); never negative.

    >>> p = np.zeros((1, 16)); p[0, 3:5] = np.log(0.2); p[0, 5] = 1.0; p[0, 6] = 0.0
    >>> p[0, 7:10] = 1.0            # white Lambertian, flat
    >>> evaluate_model([[60.0, 0.0, 10.0, 40.0]], p)[0, 0].round(6).tolist()
    [0.5, 0.5, 0.5]
    """
    geo = direction_geometry(directions)
    p = np.ascontiguousarray(np.asarray(params, dtype=np.float64).reshape(-1, N_PARAMS))
    out = np.empty((geo.shape[0], p.shape[0], 3), dtype=np.float32)
    if p.shape[0] and geo.shape[0]:
        _evaluate_all(p, geo, out)
    return out


def fit_model(
    samples: ArrayLike,
    directions: ArrayLike,
    *,
    saturation: float | None = None,
    robust_scale: float = 0.1,
    max_iter: int = 15,
    n_starts: int = 1,
    tol: float = 1e-3,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Fit the model to every texel at once.

    ``samples``: (S, T, 3) values at ``directions`` (S, 4) deg (any finite values;
    non-finite ones are ignored). ``saturation``: samples at or above it (per
    channel) are treated as lower bounds (8-bit clipping); None: no clipping.
    ``robust_scale``: scale of the soft-L1 loss relative to the texel's brightest
    sample. Returns ``(params (T, 16), cost (T,))``; parameters are finite and the
    linear coefficients nonnegative.
    """
    y = np.asarray(samples, dtype=np.float64)
    if y.ndim != 3 or y.shape[2] != 3:
        raise ValueError(f"samples must have shape (S, T, 3), got {y.shape}")
    geo = direction_geometry(directions)
    if geo.shape[0] != y.shape[0]:
        raise ValueError(f"{geo.shape[0]} directions for {y.shape[0]} samples")
    Y = np.ascontiguousarray(y.transpose(1, 2, 0))  # (T, 3, S)
    finite = np.isfinite(Y)
    if saturation is None:
        SAT = np.zeros(Y.shape, dtype=np.bool_)
    else:
        SAT = finite & (Y >= saturation)
    # a non-finite sample: value 0 as a lower bound, i.e. no information
    SAT |= ~finite
    Y = np.where(finite, Y, 0.0)
    T = Y.shape[0]
    out = np.zeros((T, N_PARAMS), dtype=np.float64)
    cost = np.zeros(T, dtype=np.float64)
    iters = np.zeros(T, dtype=np.int64)
    if T:
        _fit_all(Y, SAT, np.ascontiguousarray(geo.T), LOWER, UPPER, _default_grid(), float(robust_scale), int(max_iter), float(tol), int(n_starts), out, cost, iters)
    fit_model.last_iterations = iters
    bad = ~np.isfinite(out).all(axis=1)
    if bad.any():  # cannot happen by construction; never hand NaN downstream
        out[bad] = 0.0
        out[bad, 3:5] = math.log(0.3)
        out[bad, 5] = 1.0
    out[:, 7:] = np.maximum(out[:, 7:], 0.0)
    return out, cost


def parameter_maps(params: ArrayLike, shape: tuple[int, int]) -> dict[str, NDArray[np.float32]]:
    """Named per-texel maps (h, w, k) float32 of fitted ``params`` (h·w, 16).

    ``normal`` (3, unit, sample frame), ``albedo`` (3, diffuse kd), ``specular``
    (3, ks: reflectance at normal incidence), ``roughness`` (2, αx, αy),
    ``anisotropy`` (1, orientation ψ of the αx tangent, degrees in [0, 180)),
    ``fresnel_f0`` (1), ``retro`` (3, kr), ``retro_width`` (1, w).
    """
    p = np.asarray(params, dtype=np.float64).reshape(-1, N_PARAMS)
    h, w = shape
    n = np.column_stack([p[:, 0], p[:, 1], np.ones(len(p))])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    maps = {
        "normal": n,
        "albedo": p[:, 7:10],
        "specular": p[:, 10:13],
        "roughness": np.exp(p[:, 3:5]),
        "anisotropy": np.mod(np.degrees(p[:, 2:3]), 180.0),
        "fresnel_f0": p[:, 5:6],
        "retro": p[:, 13:16],
        "retro_width": np.exp(p[:, 6:7]),
    }
    return {k: np.ascontiguousarray(v.reshape(h, w, -1), dtype=np.float32) for k, v in maps.items()}

"""Projected Levenberg–Marquardt of the ``model`` fit on the variable-projection residual.

The robust (soft-L1, IRLS) cost with saturated samples as lower bounds, the
analytic Jacobian of the model of :mod:`btfscan.reconstruct._reflectance` in all 7
nonlinear parameters, Kaufman's projection of it off the span of the active basis
functions, and the LM loop over the 7 nonlinear parameters. All numba, called once
per texel by :mod:`btfscan.reconstruct._fit`.

The Jacobian agrees with central differences of the model (paper §III's slices: two elevations):

>>> from btfscan.reconstruct._reflectance import direction_geometry
>>> d = np.array([(a, p, b, p + q) for a in (30, 65) for b in (30, 65) for p in range(5, 360, 45)
...               for q in (20, 95, 170, 250)], dtype=float)
>>> geo = np.ascontiguousarray(direction_geometry(d).T)
>>> th = np.array([0.2, -0.3, 0.4, math.log(0.3), math.log(0.15), 0.4, math.log(0.3)])
>>> c = np.array([0.3, 0.5, 0.2])
>>> def model(t):
...     B = np.empty((3, len(d))); _basis(t, geo, B); return B
>>> J = np.empty((7, len(d))); _jacobian(th, geo, c, model(th), J)
>>> fd = np.array([c @ (model(th + 1e-6 * e) - model(th - 1e-6 * e)) / 2e-6 for e in np.eye(7)])
>>> bool(np.abs(J - fd).max() < 1e-5 * np.abs(fd).max())
True
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from btfscan.reconstruct._nnls import _solve_linear, _solve_sym
from btfscan.reconstruct._numba_cache import flush_if_changed
from btfscan.reconstruct._reflectance import _basis, _frame, _frame_slope


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _model_and_cost(B, c, y, sat, delta, m):
    """Model m = cᵀB and robust (soft-L1) cost; saturated samples are lower bounds."""
    S = y.shape[0]
    cost = 0.0
    d2 = delta * delta
    c0 = c[0]
    c1 = c[1]
    c2 = c[2]
    B0 = B[0]
    B1 = B[1]
    B2 = B[2]
    for s in range(S):
        ms = c0 * B0[s] + c1 * B1[s] + c2 * B2[s]
        m[s] = ms
        rs = y[s] - ms
        rs = 0.0 if (sat[s] & (rs < 0.0)) else rs
        cost += 2.0 * d2 * (math.sqrt(1.0 + rs * rs / d2) - 1.0)
    return cost


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _weights(y, m, sat, delta, w):
    """IRLS weights of the soft-L1 loss; 0 for saturated samples the model already exceeds."""
    d2 = delta * delta
    for s in range(y.shape[0]):
        rs = y[s] - m[s]
        w[s] = 0.0 if (sat[s] & (rs <= 0.0)) else 1.0 / math.sqrt(1.0 + rs * rs / d2)


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _clip(th, lo, hi):
    for j in range(th.shape[0]):
        if th[j] < lo[j]:
            th[j] = lo[j]
        elif th[j] > hi[j]:
            th[j] = hi[j]


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _jacobian(th, geo, c, B, J):
    """J (7, S): derivative of the model cᵀB w.r.t. the 7 nonlinear parameters (sx, sy, ψ, ln αx,
    ln αy, F0, ln w) at fixed linear coefficients c, analytic, in one branch-free pass over the samples.

    The lobe's rows are its logarithmic derivatives times c₁·B₁ (0 where the lobe is, so they need no
    test: q ≥ 1 and sl, sv > 0 keep them finite), in the form of
    :func:`~btfscan.reconstruct._reflectance._basis`, 2·dnorm·F·lns / (q² (vns·sl + lns·sv)), its floors
    of l·n and v·n included. The slopes tilt the frame (u, w, n) of all three basis functions: a
    rotation at rate ω (:func:`~btfscan.reconstruct._reflectance._frame_slope` gives dn, du, dw);
    diffuse and retro follow d(l·n), 0 where l·n ≤ 0."""
    nx, ny, nz, ux, uy, uz, wx, wy, wz = _frame(th)
    xnx, xny, xnz, xux, xuy, xuz, xwx, xwy, xwz = _frame_slope(th, 0)
    ynx, yny, ynz, yux, yuy, yuz, ywx, ywy, ywz = _frame_slope(th, 1)
    # the frame's turning rate ω = (ω_u, ω_w, ω_n) per slope, in the frame's coordinates
    xou = -(xnx * wx + xny * wy + xnz * wz)
    xow = xnx * ux + xny * uy + xnz * uz
    xon = xux * wx + xuy * wy + xuz * wz
    you = -(ynx * wx + yny * wy + ynz * wz)
    yow = ynx * ux + yny * uy + ynz * uz
    yon = yux * wx + yuy * wy + yuz * wz
    ax = math.exp(th[3])
    ay = math.exp(th[4])
    ax2 = ax * ax
    ay2 = ay * ay
    iax2 = 1.0 / ax2
    iay2 = 1.0 / ay2
    f0 = th[5]
    kf = 1.0 / f0 - 1.0
    kf0 = -1.0 / (f0 * f0)
    iw = 1.0 / math.exp(th[6])
    dax = ax2 - ay2
    dq_psi = 2.0 * (iax2 - iay2)
    c0 = c[0]
    c1 = c[1]
    c2 = c[2]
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
    B1 = B[1]
    B2 = B[2]
    J0 = J[0]
    J1 = J[1]
    J2 = J[2]
    J3 = J[3]
    J4 = J[4]
    J5 = J[5]
    J6 = J[6]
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
        hu = hx * ux + hy * uy + hz * uz
        hw = hx * wx + hy * wy + hz * wz
        lu = lx * ux + ly * uy + lz * uz
        lw = lx * wx + ly * wy + lz * wz
        vu = vx * ux + vy * uy + vz * uz
        vw = vx * wx + vy * wy + vz * wz
        lns = max(ln, 1e-6)
        vns = max(vn, 1e-4)
        sl = math.sqrt(lns * lns + (lu * lu * ax2 + lw * lw * ay2))
        sv = math.sqrt(vns * vns + (vu * vu * ax2 + vw * vw * ay2))
        zz = (1.0 - glv[s]) * iw
        iz = 1.0 / (1.0 + zz)
        pos = 1.0 if ln > 0.0 else 0.0
        fl = 1.0 if ln > 1e-6 else 0.0
        fv = 1.0 if vn > 1e-4 else 0.0
        kd = (c0 + c2 * iz * iz) * pos
        cb = c1 * B1[s]
        iq = 1.0 / (hu * hu * iax2 + hw * hw * iay2 + hn * hn)
        hsl = 0.5 / sl
        hsv = 0.5 / sv
        iden = 1.0 / (vns * sl + lns * sv)
        ilns = 1.0 / lns
        # ψ, ln αx, ln αy: dlog b1 = −2 dq/q − (vns·dsl + lns·dsv)/den (+ −1 for dnorm ∝ 1/(αx αy))
        a = vns * hsl
        b = lns * hsv
        J2[s] = cb * (-2.0 * dq_psi * hu * hw * iq - 2.0 * dax * (a * lu * lw + b * vu * vw) * iden)
        J3[s] = cb * (-1.0 + 4.0 * hu * hu * iax2 * iq - 2.0 * ax2 * (a * lu * lu + b * vu * vu) * iden)
        J4[s] = cb * (-1.0 + 4.0 * hw * hw * iay2 * iq - 2.0 * ay2 * (a * lw * lw + b * vw * vw) * iden)
        f5 = gf5[s]
        J5[s] = cb * kf0 * f5 / (1.0 + kf * f5)  # B1 ∝ 1 + kf·F5, dkf/dF0 = −1/F0²
        J6[s] = c2 * B2[s] * 2.0 * zz * iz  # B2 ∝ 1/z², z = 1 + (1 − l·v)/w
        # slopes: the frame turns at ω = (ω_u, ω_w, ω_n); a fixed vector's frame coordinates change by
        # d(x_u) = ω_n x_w − ω_w x_n, d(x_w) = ω_u x_n − ω_n x_u, d(x_n) = ω_w x_u − ω_u x_w; hdq = ½ dq
        dln = xow * lu - xou * lw
        dvn = (xow * vu - xou * vw) * fv
        dls = dln * fl
        hdq = hu * (xon * hw - xow * hn) * iax2 + hw * (xou * hn - xon * hu) * iay2 + hn * (xow * hu - xou * hw)
        dsl = (lns * dls + ax2 * lu * (xon * lw - xow * ln) + ay2 * lw * (xou * ln - xon * lu)) * 2.0 * hsl
        dsv = (vns * dvn + ax2 * vu * (xon * vw - xow * vn) + ay2 * vw * (xou * vn - xon * vu)) * 2.0 * hsv
        J0[s] = kd * dln + cb * (dls * ilns - 4.0 * hdq * iq - (dvn * sl + vns * dsl + dls * sv + lns * dsv) * iden)
        dln = yow * lu - you * lw
        dvn = (yow * vu - you * vw) * fv
        dls = dln * fl
        hdq = hu * (yon * hw - yow * hn) * iax2 + hw * (you * hn - yon * hu) * iay2 + hn * (yow * hu - you * hw)
        dsl = (lns * dls + ax2 * lu * (yon * lw - yow * ln) + ay2 * lw * (you * ln - yon * lu)) * 2.0 * hsl
        dsv = (vns * dvn + ax2 * vu * (yon * vw - yow * vn) + ay2 * vw * (you * vn - yon * vu)) * 2.0 * hsv
        J1[s] = kd * dln + cb * (dls * ilns - 4.0 * hdq * iq - (dvn * sl + vns * dsl + dls * sv + lns * dsv) * iden)


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _kaufman(B, c, w, J):
    """Project J's rows (J (P, S)) off the span of the free basis functions (weighted), in place."""
    S = B.shape[1]
    P = J.shape[0]
    f0 = 1.0 if c[0] > 0.0 else 0.0
    f1 = 1.0 if c[1] > 0.0 else 0.0
    f2 = 1.0 if c[2] > 0.0 else 0.0
    if f0 + f1 + f2 == 0.0:
        return
    B0 = B[0]
    B1 = B[1]
    B2 = B[2]
    g00 = 0.0
    g01 = 0.0
    g02 = 0.0
    g11 = 0.0
    g12 = 0.0
    g22 = 0.0
    for s in range(S):
        ws = w[s]
        b0 = B0[s]
        b1 = B1[s]
        b2 = B2[s]
        g00 += ws * b0 * b0
        g01 += ws * b0 * b1
        g02 += ws * b0 * b2
        g11 += ws * b1 * b1
        g12 += ws * b1 * b2
        g22 += ws * b2 * b2
    g00 *= f0
    g11 *= f1
    g22 *= f2
    R = np.empty((3, P))
    for j in range(P):
        Jj = J[j]
        r0 = 0.0
        r1 = 0.0
        r2 = 0.0
        for s in range(S):
            ws = w[s]
            x = Jj[s]
            r0 += ws * B0[s] * x
            r1 += ws * B1[s] * x
            r2 += ws * B2[s] * x
        R[0, j] = r0 * f0
        R[1, j] = r1 * f1
        R[2, j] = r2 * f2
    # inactive rows/cols -> identity (their R rows are 0, so their coefficients are 0)
    g01 *= f0 * f1
    g02 *= f0 * f2
    g12 *= f1 * f2
    tr = g00 + g11 + g22
    eps = 1e-12 * tr + 1e-300
    g00 = g00 + (1.0 - f0) + eps
    g11 = g11 + (1.0 - f1) + eps
    g22 = g22 + (1.0 - f2) + eps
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
    for j in range(P):
        r0 = R[0, j]
        r1 = R[1, j]
        r2 = R[2, j]
        z0 = (A00 * r0 + A01 * r1 + A02 * r2) * idet * f0
        z1 = (A01 * r0 + A11 * r1 + A12 * r2) * idet * f1
        z2 = (A02 * r0 + A12 * r1 + A22 * r2) * idet * f2
        Jj = J[j]
        for s in range(S):
            Jj[s] -= B0[s] * z0 + B1[s] * z1 + B2[s] * z2


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _normal_equations(J, w, y, m, A, g):
    """A (P, P) = Jᵀ diag(w) J and g (P) = Jᵀ diag(w) (y − m) of J (P, S): one dot product over the
    samples per entry, so each vectorises."""
    P = J.shape[0]
    S = J.shape[1]
    for i in range(P):
        Ji = J[i]
        gi = 0.0
        for s in range(S):
            gi += Ji[s] * (w[s] * (y[s] - m[s]))
        g[i] = gi
        for k in range(i + 1):
            Jk = J[k]
            aik = 0.0
            for s in range(S):
                aik += w[s] * Ji[s] * Jk[s]
            A[i, k] = aik
            A[k, i] = aik


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _lm(th, y, sat, w, delta, geo, lo, hi, max_iter, tol, B, c):
    """Projected Levenberg–Marquardt on the variable-projection residual, from ``th`` (in place).

    Kaufman's Jacobian: the model derivative at fixed linear coefficients c (analytic
    in all seven parameters), projected off the
    span of the active basis functions. IRLS weights ``w`` (soft-L1) are updated every
    iteration. On return B, c, w belong to ``th``; returns (robust cost, iterations).
    """
    S = geo.shape[1]
    P = 7
    J = np.empty((P, S))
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
        _jacobian(th, geo, c, B, J)
        _kaufman(B, c, w, J)
        # Gauss–Newton system of the IRLS-weighted residual (weights w; w = 0 terms add nothing)
        _normal_equations(J, w, y, m, A, g)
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


flush_if_changed(__name__, ("btfscan.reconstruct._nnls", "btfscan.reconstruct._reflectance"))

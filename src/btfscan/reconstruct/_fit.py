"""Per-texel fit of the ``model`` reflectance model: starts, LM refinement, final colours.

Variable projection: for given nonlinear parameters the 3 linear coefficients of
each channel are the exact nonnegative least-squares solution
(:mod:`btfscan.reconstruct._nnls`), so Levenberg–Marquardt
(:mod:`btfscan.reconstruct._lm`) only searches the 7 nonlinear parameters (on the
channel mean, the linear colours are solved per channel at the end). Starts: a
small grid of normals (half-vector of the brightest sample, light of the brightest
sample, +z) × roughness/anisotropy candidates, the best one is refined by
projected LM with analytic Jacobians, a soft-L1 robust loss (IRLS
weights) and saturated samples treated as lower bounds. Everything runs in numba,
in parallel over texels.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan.reconstruct._lm import _clip, _lm, _model_and_cost, _weights
from btfscan.reconstruct._numba_cache import flush_if_changed
from btfscan.reconstruct._nnls import _solve_linear
from btfscan.reconstruct._reflectance import LOWER, N_PARAMS, UPPER, _basis, direction_geometry


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _start_cost(th, y, sat, w, delta, geo, lo, hi, B, c, G, rr, m):
    _clip(th, lo, hi)
    _basis(th, geo, B)
    _solve_linear(B, y, w, c, G, rr)
    return _model_and_cost(B, c, y, sat, delta, m)


@nb.njit(cache=True, fastmath=True, error_model="numpy")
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


@nb.njit(cache=True, parallel=True, error_model="numpy")
def _fit_all(X, level, geo, lo, hi, grid_alpha, delta_rel, max_iter, tol, n_starts, out, cost, iters):
    """Fit every texel of X (S, T, 3) (float32 or float64, as given: no copy of the block). A sample at
    or above ``level`` (+inf: none) is a lower bound; a non-finite one is a lower bound of 0 (no
    information). Each texel's samples become float64 (3, S) rows here, in parallel."""
    S = X.shape[0]
    T = X.shape[1]
    for t in nb.prange(T):
        y3 = np.empty((3, S))
        sat3 = np.empty((3, S), dtype=nb.boolean)
        for s in range(S):
            for c in range(3):
                v = np.float64(X[s, t, c])
                fin = np.isfinite(v)
                y3[c, s] = v if fin else 0.0
                sat3[c, s] = (not fin) or (v >= level)
        cost[t], iters[t] = _fit_texel(y3, sat3, geo, lo, hi, grid_alpha, delta_rel, max_iter, tol, n_starts, out[t])


def _default_grid() -> NDArray[np.float64]:
    """Roughness/anisotropy starts: (ln αx, ln αy, ψ) rows."""
    rows = [(a, a, 0.0) for a in (0.04, 0.12, 0.35)]
    for psi in (0.0, 0.25 * math.pi, 0.5 * math.pi, 0.75 * math.pi):
        rows.append((0.05, 0.3, psi))
    return np.array([(math.log(ax), math.log(ay), p) for ax, ay, p in rows], dtype=np.float64)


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
    y = np.asarray(samples)
    if y.dtype not in (np.float32, np.float64):
        y = y.astype(np.float64)
    if y.ndim != 3 or y.shape[2] != 3:
        raise ValueError(f"samples must have shape (S, T, 3), got {y.shape}")
    geo = direction_geometry(directions)
    if geo.shape[0] != y.shape[0]:
        raise ValueError(f"{geo.shape[0]} directions for {y.shape[0]} samples")
    y = np.ascontiguousarray(y)
    T = y.shape[1]
    out = np.zeros((T, N_PARAMS), dtype=np.float64)
    cost = np.zeros(T, dtype=np.float64)
    iters = np.zeros(T, dtype=np.int64)
    level = math.inf if saturation is None else float(saturation)
    if T:
        _fit_all(y, level, np.ascontiguousarray(geo.T), LOWER, UPPER, _default_grid(), float(robust_scale), int(max_iter), float(tol), int(n_starts), out, cost, iters)
    fit_model.last_iterations = iters
    bad = ~np.isfinite(out).all(axis=1)
    if bad.any():  # cannot happen by construction; never hand NaN downstream
        out[bad] = 0.0
        out[bad, 3:5] = math.log(0.3)
        out[bad, 5] = 1.0
    out[:, 7:] = np.maximum(out[:, 7:], 0.0)
    return out, cost


flush_if_changed(__name__, ("btfscan.reconstruct._lm", "btfscan.reconstruct._nnls", "btfscan.reconstruct._reflectance"))

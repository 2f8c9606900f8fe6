"""The bound on what the ``model`` method may extrapolate (docs/model.md, "Bounded extrapolation").

The rig measures two elevations (paper §IV-A: 30° and 65°); at a target direction whose light or
view elevation is not a measured one (outside the measured range, or between the two: ``where``
"unmeasured"; only outside: "extrapolated"), the fitted lobe is an extrapolation from the slices.
There the output may not exceed

    U_t = max( B_t , (L·x)_t ),
    B_t = d_t + max_{s ∈ N(t)} [x_s − d_s]₊ · g_t / g_s ,      g = G(l, v) · F(h·l) / (F0 · (v·n))

where ``x`` are the texel's samples, ``L`` the linear method's map (its own value at t), ``d`` the
fitted diffuse and retro-reflective terms, N(t) the samples whose half-vector lies within
``cone_deg`` of the target's, and g the lobe's factors other than the microfacet distribution D,
with the fitted normal, roughness and F0 (Smith height-correlated G, Schlick F). The reason:
a microfacet lobe at one half-vector h has one facet density D(h) whatever l and v; between a
measured direction pair and an extrapolated one with (nearly) the same h, the lobe can only gain
what shadowing-masking, Fresnel and foreshortening give it. A lobe peak between the measured
half-vectors is not bracketed by any sample and may not be invented; where no sample lies near
the target's half-vector (N(t) empty) the lobe is unconstrained and the output falls back to the
linear method (paper §III) plus the fitted diffuse.

Where every sample of N(t) agrees with the fit (to ``agreement``), the lobe may exceed B_t by at
most 1/κ (κ = ``CONFIRM_FRACTION``): U_t = max( d_t + max_s [x_s − d_s]₊ · g_t / (κ g_s) , (L·x)_t ).
Agreement alone does not show that a sample sees the lobe at the target: samples on a sharp lobe's
tail agree with the fit while their facet density q_s = [x_s − d_s]₊ / g_s is orders of magnitude
below the fit's D at the target's half-vector; a confirmation counts only as far as the confirming
samples' q_s reach κ of the facet density the output implies.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan.reconstruct._numba_cache import flush_if_changed
from btfscan.reconstruct._reflectance import _frame, direction_geometry

#: Half-angle (degrees) of the cone of half-vectors around a target's in which samples bound its lobe.
DEFAULT_CONE_DEG = 15.0
#: Relative disagreement (|samples − model| / max of the two, over RGB) under which a sample confirms the fit.
DEFAULT_AGREEMENT = 0.1
#: κ: a fit that every half-vector neighbour confirms may exceed the lobe bound B_t by at most 1/κ
#: (the confirming samples' facet densities must reach κ of the fit's at the target).
CONFIRM_FRACTION = 0.25
#: Foreshortening floor: v·n below it counts as this (the lobe's 1/(v·n) would otherwise diverge).
_VN_FLOOR = 0.05


def extrapolated_targets(slice_directions: ArrayLike, target_directions: ArrayLike, *, tol: float = 1e-3) -> NDArray:
    """Boolean mask (T,): targets whose light or view elevation lies outside the samples' elevation range.

    >>> d = np.array([[30.0, 0, 30, 180], [65, 0, 65, 180]])
    >>> extrapolated_targets(d, [[45.0, 0, 45, 0], [75, 0, 30, 0], [30, 0, 15, 0]]).tolist()
    [False, True, True]
    """
    s = np.asarray(slice_directions, dtype=np.float64).reshape(-1, 4)
    t = np.asarray(target_directions, dtype=np.float64).reshape(-1, 4)
    lo = float(min(s[:, 0].min(), s[:, 2].min())) - tol
    hi = float(max(s[:, 0].max(), s[:, 2].max())) + tol
    inside = (t[:, 0] >= lo) & (t[:, 0] <= hi) & (t[:, 2] >= lo) & (t[:, 2] <= hi)
    return ~inside


def unmeasured_targets(slice_directions: ArrayLike, target_directions: ArrayLike, *, tol: float = 1e-3) -> NDArray:
    """Boolean mask (T,): targets whose light or view elevation is not one of the samples' elevations
    (the extrapolated targets and those between the measured elevations).

    >>> d = np.array([[30.0, 0, 30, 180], [65, 0, 65, 180]])
    >>> unmeasured_targets(d, [[45.0, 0, 45, 0], [65, 0, 30, 0], [30, 0, 15, 0]]).tolist()
    [True, False, True]
    """
    s = np.asarray(slice_directions, dtype=np.float64).reshape(-1, 4)
    t = np.asarray(target_directions, dtype=np.float64).reshape(-1, 4)
    el = np.unique(np.round(np.concatenate([s[:, 0], s[:, 2]]), 6))
    meas = lambda th: np.any(np.abs(th[:, None] - el[None, :]) <= tol, axis=1)  # noqa: E731
    return ~(meas(t[:, 0]) & meas(t[:, 2]))


def half_vector_neighbours(slice_directions: ArrayLike, target_directions: ArrayLike, *,
                           cone_deg: float = DEFAULT_CONE_DEG) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """CSR (indptr (T + 1,), indices) of the samples whose half-vector lies within ``cone_deg`` of each target's."""
    hs = direction_geometry(slice_directions)[:, 6:9]
    ht = direction_geometry(target_directions)[:, 6:9]
    near = ht @ hs.T >= math.cos(math.radians(float(cone_deg)))
    indptr = np.concatenate([[0], np.cumsum(near.sum(axis=1))]).astype(np.int64)
    return indptr, np.nonzero(near)[1].astype(np.int64)


@nb.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _factors(p, fr, c, lx, ly, lz, vx, vy, vz, lv, f5):
    """(d_r, d_g, d_b, g): the fitted diffuse + retro terms and the lobe's G·F/(F0·v·n) at one direction pair.

    ``c`` = (αx², αy², 1/w, 1/F0 − 1) of the texel."""
    nx, ny, nz, ux, uy, uz, wx, wy, wz = fr
    ax2, ay2, iw, f0c = c
    ln = lx * nx + ly * ny + lz * nz
    if ln <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    z = 1.0 + (1.0 - lv) * iw
    r = ln / (z * z)
    d0 = p[7] * ln + p[13] * r
    d1 = p[8] * ln + p[14] * r
    d2 = p[9] * ln + p[15] * r
    vn = vx * nx + vy * ny + vz * nz
    if vn <= 1e-4:
        return d0, d1, d2, 0.0
    lu = lx * ux + ly * uy + lz * uz
    lw = lx * wx + ly * wy + lz * wz
    vu = vx * ux + vy * uy + vz * uz
    vw = vx * wx + vy * wy + vz * wz
    G = 2.0 / (math.sqrt(1.0 + (lu * lu * ax2 + lw * lw * ay2) / (ln * ln))
               + math.sqrt(1.0 + (vu * vu * ax2 + vw * vw * ay2) / (vn * vn)))
    F = 1.0 + f0c * f5
    return d0, d1, d2, G * F / max(vn, _VN_FLOOR)


@nb.njit(cache=True, parallel=True, fastmath=True, error_model="numpy")
def _bound_all(params, X, agree, gs, gt, tsel, nb_ptr, nb_idx, l_ptr, l_idx, l_dat, out, clamp):
    """Per texel n: U (len(tsel), 3) at the targets ``tsel``; ``clamp``: out[tsel] = min(out, U), else out[tsel] = U
    (the lobe part scaled by 1/κ where every neighbour confirms the fit).

    X (S, N, 3) samples, agree (S, N) whether each sample confirms the fit, gs (S, 11) / gt (T, 11)
    direction geometry, nb_* the half-vector neighbours of each selected target (CSR over tsel),
    l_* the linear method's rows of the selected targets.
    """
    S = X.shape[0]
    N = X.shape[1]
    for n in nb.prange(N):
        p = params[n]
        fr = _frame(p[:7])
        c = (math.exp(2.0 * p[3]), math.exp(2.0 * p[4]), math.exp(-p[6]), 1.0 / p[5] - 1.0)
        x = np.empty((S, 3))
        q = np.zeros((S, 3))
        ok = np.empty(S, dtype=np.bool_)
        for s in range(S):
            x[s, 0] = X[s, n, 0]
            x[s, 1] = X[s, n, 1]
            x[s, 2] = X[s, n, 2]
            ok[s] = agree[s, n]
            d0, d1, d2, g = _factors(p, fr, c, gs[s, 0], gs[s, 1], gs[s, 2], gs[s, 3], gs[s, 4], gs[s, 5],
                                     gs[s, 9], gs[s, 10])
            if g > 1e-6:
                q[s, 0] = max(x[s, 0] - d0, 0.0) / g
                q[s, 1] = max(x[s, 1] - d1, 0.0) / g
                q[s, 2] = max(x[s, 2] - d2, 0.0) / g
        for j in range(tsel.shape[0]):
            t = tsel[j]
            if clamp:
                # cheap exit: at or below the fitted diffuse + retro terms (≤ B_t) nothing is clamped
                o0 = out[t, n, 0]
                o1 = out[t, n, 1]
                o2 = out[t, n, 2]
                if o0 <= 0.0 and o1 <= 0.0 and o2 <= 0.0:
                    continue
                ln = gt[t, 0] * fr[0] + gt[t, 1] * fr[1] + gt[t, 2] * fr[2]
                if ln > 0.0:
                    z = 1.0 + (1.0 - gt[t, 9]) * c[2]
                    r = ln / (z * z)
                    if o0 <= p[7] * ln + p[13] * r and o1 <= p[8] * ln + p[14] * r and o2 <= p[9] * ln + p[15] * r:
                        continue
            # a fit confirmed by every neighbour may exceed the lobe bound by at most 1/κ: the
            # confirming samples must see at least κ of the lobe's facet density at the target
            trusted = nb_ptr[j + 1] > nb_ptr[j]
            for k in range(nb_ptr[j], nb_ptr[j + 1]):
                if not ok[nb_idx[k]]:
                    trusted = False
                    break
            d0, d1, d2, g = _factors(p, fr, c, gt[t, 0], gt[t, 1], gt[t, 2], gt[t, 3], gt[t, 4], gt[t, 5],
                                     gt[t, 9], gt[t, 10])
            if trusted:
                g = g / CONFIRM_FRACTION
            m0 = 0.0
            m1 = 0.0
            m2 = 0.0
            for k in range(nb_ptr[j], nb_ptr[j + 1]):
                s = nb_idx[k]
                m0 = max(m0, q[s, 0])
                m1 = max(m1, q[s, 1])
                m2 = max(m2, q[s, 2])
            b0 = d0 + m0 * g
            b1 = d1 + m1 * g
            b2 = d2 + m2 * g
            if clamp and out[t, n, 0] <= b0 and out[t, n, 1] <= b1 and out[t, n, 2] <= b2:
                continue  # within the lobe bound: the linear value is not needed
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            for k in range(l_ptr[j], l_ptr[j + 1]):
                s = l_idx[k]
                w = l_dat[k]
                a0 += w * x[s, 0]
                a1 += w * x[s, 1]
                a2 += w * x[s, 2]
            u0 = max(b0, a0)
            u1 = max(b1, a1)
            u2 = max(b2, a2)
            if clamp:
                out[t, n, 0] = min(out[t, n, 0], u0)
                out[t, n, 1] = min(out[t, n, 1], u1)
                out[t, n, 2] = min(out[t, n, 2], u2)
            else:
                out[t, n, 0] = u0
                out[t, n, 1] = u1
                out[t, n, 2] = u2


class ExtrapolationBound:
    """The bound U of the module docstring for one geometry and one linear map ``matrix`` (T, S).

    The ``model`` method applies it in its one pass over the targets (``_model._apply_fused``, from
    ``bsel``, the neighbours and the map's rows ``m_*``); :meth:`clamp` and :meth:`values` are the
    same bound as a separate step on finished outputs.
    """

    def __init__(self, slice_directions: ArrayLike, target_directions: ArrayLike, matrix, *,
                 cone_deg: float = DEFAULT_CONE_DEG, agreement: float = DEFAULT_AGREEMENT,
                 where: str = "unmeasured"):
        self.agreement = float(agreement)
        self.where = where
        sd = np.asarray(slice_directions, dtype=np.float64).reshape(-1, 4)
        td = np.asarray(target_directions, dtype=np.float64).reshape(-1, 4)
        self.cone_deg = float(cone_deg)
        self.mask = extrapolated_targets(sd, td) if where == "extrapolated" else unmeasured_targets(sd, td)
        self.tsel = np.nonzero(self.mask)[0].astype(np.int64)
        self.gs = direction_geometry(sd)
        self.gt = direction_geometry(td)
        ptr, idx = half_vector_neighbours(sd, td[self.tsel], cone_deg=self.cone_deg)
        self.nb_ptr, self.nb_idx = ptr, idx
        full = matrix.tocsr()
        #: the linear map's rows (CSR, all targets) and, per target, its row j of the bound (−1: none)
        self.m_ptr = full.indptr.astype(np.int64)
        self.m_idx = full.indices.astype(np.int64)
        self.m_dat = full.data.astype(np.float64)
        self.bsel = np.full(len(td), -1, dtype=np.int64)
        self.bsel[self.tsel] = np.arange(len(self.tsel))
        m = full[self.tsel]
        self.l_ptr = m.indptr.astype(np.int64)
        self.l_idx = m.indices.astype(np.int64)
        self.l_dat = m.data.astype(np.float64)

    def _run(self, params: NDArray, x: NDArray, model_s: NDArray, out: NDArray, clamp: bool) -> None:
        s = x.shape[0]
        xs = x.reshape(s, -1, 3)
        ms = np.asarray(model_s, dtype=np.float32).reshape(s, -1, 3)
        agree = np.sum(np.abs(xs - ms), axis=2) <= self.agreement * np.sum(np.maximum(xs, ms), axis=2) + 1e-3
        _bound_all(np.ascontiguousarray(params, dtype=np.float64), xs, agree, self.gs, self.gt,
                   self.tsel, self.nb_ptr, self.nb_idx, self.l_ptr, self.l_idx, self.l_dat,
                   out.reshape(out.shape[0], -1, 3), clamp)

    def clamp(self, params: NDArray, x: NDArray[np.float32], model_s: NDArray, out: NDArray[np.float32]) -> None:
        """In place: out = min(out, U) at the extrapolated targets; x and the model at the samples
        ``model_s`` (S, h, w, 3), out (T, h, w, 3)."""
        self._run(params, x, model_s, out, True)

    def values(self, params: NDArray, x: NDArray[np.float32], model_s: NDArray) -> NDArray[np.float32]:
        """U (T, h, w, 3): the bound at the unmeasured (``where``) targets, +inf at the others."""
        out = np.full((len(self.mask),) + x.shape[1:], np.inf, dtype=np.float32)
        self._run(params, x, model_s, out, False)
        return out


flush_if_changed(__name__, ("btfscan.reconstruct._reflectance",))

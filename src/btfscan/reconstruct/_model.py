"""The ``model`` reconstruction method (docs/model.md).

Per texel: fit the compact physically based model of
:mod:`btfscan.reconstruct._reflectance` (Lambert + anisotropic GGX lobe with its
own normal, Smith shadowing-masking, Schlick Fresnel + a retro-reflective term)
to the slice samples, evaluate it at the targets, and add the residual
(samples − model at the sample directions) reconstructed by a linear method
("additive" by default), so the measured samples are reproduced (the
two-stage linear methods of paper §III handle what the model cannot). The fitted parameters
are returned as per-texel maps (an SVBRDF): ``normal``, ``albedo``,
``specular``, ``roughness``, ``anisotropy``, ``fresnel_f0``, ``retro``,
``retro_width``, ``fit_rms``.

>>> from btfscan.reconstruct import METHODS
>>> METHODS["model"].linear
False
"""

from __future__ import annotations

import hashlib
import math
from typing import Any

import numba as nb
import numpy as np
from numpy.typing import NDArray

from btfscan._errors import BtfscanError
from btfscan.reconstruct._bound import _VN_FLOOR, CONFIRM_FRACTION, DEFAULT_CONE_DEG, ExtrapolationBound
from btfscan.reconstruct._fit import fit_model
from btfscan.reconstruct._numba_cache import flush_if_changed
from btfscan.reconstruct._reflectance import _texel_constants, direction_geometry, evaluate_model, parameter_maps
from btfscan.reconstruct._registry import METHODS, LinearPrepared, Prepared, prepare, register_method

#: 8-bit clipping level (a consumer camera, paper §IV-A) for ``saturation="auto"``.
CLIP_LEVEL = 0.99


# --------------------------------------------------------------------------- fused apply
# One pass per block of texels over every target: the model's value, the residual's linear map and
# the extrapolation bound (docs/model.md, "Bounded extrapolation"), each output written once. The
# inner loops run over the block's texels, branch-free and in float32 (the outputs' type: 8 lanes
# a vector instruction), so they vectorise.

#: 1/κ: how far a fit all half-vector neighbours confirm may exceed the lobe bound (docs/model.md).
_INV_CONFIRM = 1.0 / CONFIRM_FRACTION
#: Texels per block of :func:`_apply_fused` (its scratch, ≈ 3·S·3·K + S·K float32: ≈ 1.2 MB for the
#: rig's 240 samples, in the L2 and L3 caches; each target's outputs are written as one 1536-byte run).
_LANES = 128
#: :func:`_lanes`' constants (0, 1, 2, 4, the floor of squared cosines, v·n's front limit, v·n's
#: floor) in its two precisions: float32 at the targets, float64 at the samples.
_K32 = np.array([0.0, 1.0, 2.0, 4.0, 1e-30, 1e-4, _VN_FLOOR], dtype=np.float32)
_K64 = np.array([0.0, 1.0, 2.0, 4.0, 1e-300, 1e-4, _VN_FLOOR])


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _lanes(C, lx, ly, lz, vx, vy, vz, hx, hy, hz, lv, f5, W, K):
    """At one direction pair, for the _LANES texels of a block (their constants C (25·K), row r at
    r·K): W (7·K) = model RGB, diffuse + retro RGB, and the lobe's G·F/(F0·max(v·n, floor)), row by
    row, in the precision of C, W, the direction and the constants K (``_K32`` or ``_K64``): float32 at
    the targets (8 lanes a vector instruction), float64 at the samples, where the residual, the fit's
    R² and which samples confirm the fit are decided.

    One array in, one out, constant offsets, one precision throughout: the loop vectorises (rows of
    2-d arrays would need more run-time alias checks than the vectoriser makes). No value over- or
    underflows: q ≥ 1 (h is a unit vector and α ≤ 1), the squared cosines are floored (K[4])."""
    zero, one, two, four, tiny, vmin, vfloor = K[0], K[1], K[2], K[3], K[4], K[5], K[6]
    lv1 = lv - one
    for i in range(_LANES):
        nx = C[0 * _LANES + i]
        ny = C[1 * _LANES + i]
        nz = C[2 * _LANES + i]
        ux = C[3 * _LANES + i]
        uy = C[4 * _LANES + i]
        uz = C[5 * _LANES + i]
        wx = C[6 * _LANES + i]
        wy = C[7 * _LANES + i]
        wz = C[8 * _LANES + i]
        ax2 = C[9 * _LANES + i]
        ay2 = C[10 * _LANES + i]
        ln = lx * nx + ly * ny + lz * nz
        vn = vx * nx + vy * ny + vz * nz
        hn = hx * nx + hy * ny + hz * nz
        lnc = max(ln, zero)
        z = one - lv1 * C[13 * _LANES + i]
        b2 = lnc / (z * z)
        hu = hx * ux + hy * uy + hz * uz
        hw = hx * wx + hy * wy + hz * wz
        q = hu * hu / ax2 + hw * hw / ay2 + hn * hn
        lu = lx * ux + ly * uy + lz * uz
        lw = lx * wx + ly * wy + lz * wz
        vu = vx * ux + vy * uy + vz * uz
        vw = vx * wx + vy * wy + vz * wz
        a2l = (lu * lu * ax2 + lw * lw * ay2) / max(ln * ln, tiny)
        a2v = (vu * vu * ax2 + vw * vw * ay2) / max(vn * vn, tiny)
        gfr = two / (math.sqrt(one + a2l) + math.sqrt(one + a2v)) * (one + C[12 * _LANES + i] * f5)
        front = (ln > zero) & (vn > vmin)  # not `and`: no branches, the loop vectorises
        lobe = C[11 * _LANES + i] / (q * q) * gfr / (four * vn)
        b1 = lobe if (front & (hn > zero)) else zero
        W[6 * _LANES + i] = gfr / max(vn, vfloor) if front else zero
        d0 = C[16 * _LANES + i] * lnc + C[22 * _LANES + i] * b2
        d1 = C[17 * _LANES + i] * lnc + C[23 * _LANES + i] * b2
        d2 = C[18 * _LANES + i] * lnc + C[24 * _LANES + i] * b2
        W[3 * _LANES + i] = d0
        W[4 * _LANES + i] = d1
        W[5 * _LANES + i] = d2
        W[0 * _LANES + i] = max(d0 + C[19 * _LANES + i] * b1, zero)
        W[1 * _LANES + i] = max(d1 + C[20 * _LANES + i] * b1, zero)
        W[2 * _LANES + i] = max(d2 + C[21 * _LANES + i] * b1, zero)


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _row_sum(o, src, ptr, idx, dat, t):
    """o (M) = Σ over the CSR row t of dat · src[idx] (src (S, M) or a column range of one, dat float32).

    Four entries of the row per pass over o: a quarter of the loads and stores of o. With src the
    side-by-side residual and samples (S, 6·K), one pass gives both linear maps of a target."""
    M = o.shape[0]
    for i in range(M):
        o[i] = 0.0
    e = ptr[t]
    end = ptr[t + 1]
    while e + 4 <= end:
        s0 = idx[e]
        s1 = idx[e + 1]
        s2 = idx[e + 2]
        s3 = idx[e + 3]
        w0 = dat[e]
        w1 = dat[e + 1]
        w2 = dat[e + 2]
        w3 = dat[e + 3]
        for i in range(M):
            o[i] += (w0 * src[s0, i] + w1 * src[s1, i]) + (w2 * src[s2, i] + w3 * src[s3, i])
        e += 4
    while e < end:
        s0 = idx[e]
        w0 = dat[e]
        for i in range(M):
            o[i] += w0 * src[s0, i]
        e += 1


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _neighbour_max(mx, nbad, qb, bad, ptr, idx, j):
    """mx (3·K) = max over the CSR row j of qb[idx] (qb (S, 3·K)), nbad (K) = Σ bad[idx].

    qb ≥ 0 (facet densities), so mx and qb come as their int32 bit patterns (``.view(np.int32)``):
    non-negative IEEE floats order as their bits do, and an integer max vectorises where a float
    max of a loaded and a stored value does not (8 lanes an instruction instead of one)."""
    for i in range(3 * _LANES):
        mx[i] = 0
    for i in range(_LANES):
        nbad[i] = 0.0
    # two passes, one output array each: few alias checks, so both inner loops vectorise
    for e in range(ptr[j], ptr[j + 1]):
        s = idx[e]
        for i in range(_LANES):
            nbad[i] += bad[s, i]
    for e in range(ptr[j], ptr[j + 1]):
        s = idx[e]
        for i in range(3 * _LANES):
            mx[i] = max(mx[i], qb[s, i])


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _with_residual(o, W, kap):
    """o (3·K) = max(κ·model + o, 0): the model (rows 0–2 of W) plus its residual's map."""
    zero = np.float32(0.0)
    for c in range(3):
        for i in range(_LANES):
            o[c * _LANES + i] = max(kap[i] * W[c * _LANES + i] + o[c * _LANES + i], zero)


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _model_only(o, W):
    for i in range(3 * _LANES):
        o[i] = W[i]


@nb.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _bound_at(mx, W, nbad, some, c, i):
    """B of channel c, lane i = diffuse + retro + max_s q_s · g (the lobe bound, mx the max_s q_s;
    g ÷ CONFIRM_FRACTION where every neighbour confirms the fit: such a fit may exceed the lobe
    bound by at most 1/κ, see :mod:`btfscan.reconstruct._bound`)."""
    confirmed = (nbad[i] == 0.0) & (some > 0.0)
    gi = W[6 * _LANES + i] * (np.float32(_INV_CONFIRM) if confirmed else np.float32(1.0))
    return W[(3 + c) * _LANES + i] + mx[c * _LANES + i] * gi


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _lobe_bound(ub, mx, W, nbad, some, o, values):
    """ub (3·K) := B (:func:`_bound_at`); returns how many values of o exceed it (all of them if
    ``values``)."""
    over = 0
    for c in range(3):
        for i in range(_LANES):
            b = _bound_at(mx, W, nbad, some, c, i)
            ub[c * _LANES + i] = b
            over += 1 if (values | (o[c * _LANES + i] > b)) else 0
    return over


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _bound_held(o, mx, W, nbad, some, a):
    """o (3·K) := min(o, max(B, a)): :func:`_lobe_bound` and :func:`_held` in one pass, for a linear
    value a already known."""
    for c in range(3):
        for i in range(_LANES):
            u = max(_bound_at(mx, W, nbad, some, c, i), a[c * _LANES + i])
            ov = o[c * _LANES + i]
            o[c * _LANES + i] = ov if ov <= u else u


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _held(o, ub, a, values):
    """o (3·K) := min(o, max(B, linear value)) (``values``: that bound)."""
    for c in range(3):
        for i in range(_LANES):
            u = max(ub[c * _LANES + i], a[c * _LANES + i])
            ov = o[c * _LANES + i]
            if values:
                o[c * _LANES + i] = u
            else:
                o[c * _LANES + i] = ov if ov <= u else u


@nb.njit(cache=True, parallel=True, fastmath=True, error_model="numpy")
def _apply_fused(Fs, Fs32, X, gs, gt, r_ptr, r_idx, r_dat, b_ptr, b_idx, b_dat, use_res, r2, bsel,
                 nb_ptr, nb_idx, nb_set, order, same, agreement, values, out):
    """out (T, N, 3) float32 of the ``model`` method for samples X (S, N, 3) (a non-finite one counts
    as 0) and texel constants Fs (25, N) of :func:`_texel_constants` (Fs32: the same in float32);
    gs (float64), gt (float32): the direction geometry of samples and targets; the CSR data r_dat,
    b_dat float32.

    out = κ·model + R·(x − κ·model at the samples), ≥ 0, when ``use_res`` (else the model), κ the fit's
    R² when ``r2`` (else 1), R the residual's linear map (CSR r_*); then, at the targets with
    bsel[t] = j ≥ 0, out = min(out, U), U the bound of :mod:`btfscan.reconstruct._bound` (its lobe part
    ÷ CONFIRM_FRACTION where the half-vector neighbours, nb_* CSR over j, all confirm the fit) with the
    linear value of the map b_* (computed only where some texel of the block exceeds the lobe bound,
    or together with the residual's where ``same``: b_* is R). ``values``: out = U there, +inf at
    every other target. Targets are visited in ``order``, which keeps the rows j of one neighbour set
    (nb_set[j]) together: its maxima are computed once. Parallel over blocks of _LANES texels; the
    per-target work runs over the block's texels (rows of 3·K floats: channel-major, then texel), so it
    vectorises.
    """
    S = X.shape[0]
    N = X.shape[1]
    T = gt.shape[0]
    K = _LANES
    Xbits = X.view(np.int32)
    n_blocks = (N + K - 1) // K
    for blk in nb.prange(n_blocks):
        n0 = blk * K
        k = min(K, N - n0)
        # the residual (columns 0 … 3K−1) and the samples (3K … 6K−1) side by side: one row sum, both maps
        rx = np.zeros((S, 6 * K), dtype=np.float32)
        rb = rx[:, :3 * K]
        xb = rx[:, 3 * K:]
        qb = np.zeros((S, 3 * K), dtype=np.float32)
        bad = np.zeros((S, K), dtype=np.float32)
        C = np.empty(25 * K, dtype=np.float32)
        W = np.zeros(7 * K, dtype=np.float32)
        C64 = np.empty(25 * K)
        W64 = np.zeros(7 * K)
        for r in range(25):
            for i in range(K):
                C64[r * K + i] = Fs[r, n0 + min(i, k - 1)]  # the tail repeats the block's last texel
                C[r * K + i] = Fs32[r, n0 + min(i, k - 1)]
        for s in range(S):
            for i in range(k):
                for c in range(3):
                    # a non-finite sample (all exponent bits set: tested on the bits, which fastmath
                    # cannot assume away as it does isfinite) carries no information: 0
                    fin = (Xbits[s, n0 + i, c] & 0x7F800000) != 0x7F800000
                    xb[s, c * K + i] = X[s, n0 + i, c] if fin else np.float32(0.0)
        # ---- the model at the samples: residual, R², and what the bound needs of each sample
        kap = np.ones(K, dtype=np.float32)
        mean = np.zeros(3 * K)
        ss_res = np.zeros(K)
        ss_tot = np.zeros(K)
        for s in range(S):
            g = gs[s]
            _lanes(C64, g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9], g[10], W64, _K64)
            for i in range(K):
                sa = 0.0
                sm = 0.0
                gi = W64[6 * K + i]
                for c in range(3):
                    xv = np.float64(xb[s, c * K + i])
                    mv = np.float64(np.float32(W64[c * K + i]))
                    rb[s, c * K + i] = mv
                    ss_res[i] += (xv - mv) * (xv - mv)
                    mean[c * K + i] += xv
                    sa += abs(xv - mv)
                    sm += max(xv, mv)
                    qb[s, c * K + i] = max(xv - W64[(3 + c) * K + i], 0.0) / gi if gi > 1e-6 else 0.0
                bad[s, i] = 0.0 if sa <= agreement * sm + 1e-3 else 1.0
        if use_res and r2:
            for s in range(S):
                for c in range(3):
                    for i in range(K):
                        e = np.float64(xb[s, c * K + i]) - mean[c * K + i] / S
                        ss_tot[i] += e * e
            for i in range(K):
                st = ss_tot[i]
                sr = ss_res[i]
                v = 1.0 - sr / max(st, 1e-20) if st > 1e-20 else (1.0 if sr <= 1e-20 else 0.0)
                kap[i] = np.float32(min(max(v, 0.0), 1.0))
        if use_res:
            for s in range(S):
                for c in range(3):
                    for i in range(K):
                        rb[s, c * K + i] = xb[s, c * K + i] - kap[i] * rb[s, c * K + i]
        # ---- every target
        oa = np.zeros(6 * K, dtype=np.float32)
        o = oa[:3 * K]
        a = oa[3 * K:]
        mx = np.zeros(3 * K, dtype=np.float32)
        mxi = mx.view(np.int32)
        qbi = qb.view(np.int32)
        ub = np.zeros(3 * K, dtype=np.float32)
        nbad = np.zeros(K, dtype=np.float32)
        cur = -1
        for tt in range(T):
            t = order[tt]
            j = bsel[t]
            if values and j < 0:
                for i in range(k):
                    for c in range(3):
                        out[t, n0 + i, c] = np.inf
                continue
            g = gt[t]
            _lanes(C, g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9], g[10], W, _K32)
            both = use_res and same and j >= 0
            if both:
                _row_sum(oa, rx, r_ptr, r_idx, r_dat, t)
                _with_residual(o, W, kap)
            elif use_res:
                _row_sum(o, rb, r_ptr, r_idx, r_dat, t)
                _with_residual(o, W, kap)
            else:
                _model_only(o, W)
            if j >= 0:
                if nb_set[j] != cur:
                    _neighbour_max(mxi, nbad, qbi, bad, nb_ptr, nb_idx, j)
                    cur = nb_set[j]
                some = np.float32(1.0) if nb_ptr[j + 1] > nb_ptr[j] else np.float32(0.0)
                if both:
                    _bound_held(o, mx, W, nbad, some, a)
                elif _lobe_bound(ub, mx, W, nbad, some, o, values):
                    _row_sum(a, xb, b_ptr, b_idx, b_dat, t)
                    _held(o, ub, a, values)
                else:
                    a[:] = 0.0
                    _held(o, ub, a, values)
            for i in range(k):
                for c in range(3):
                    out[t, n0 + i, c] = o[c * K + i]


def explained_variance(samples: NDArray, model: NDArray) -> NDArray[np.float32]:
    """Per-texel R² (h, w) in [0, 1] of ``model`` for ``samples``, both (S, h, w, 3).

    R² = 1 − Σ(samples − model)² / Σ(samples − mean over S)², over samples and channels.
    """
    x = np.asarray(samples, dtype=np.float64)
    ss_res = np.sum((x - model) ** 2, axis=(0, 3))
    ss_tot = np.sum((x - x.mean(axis=0, keepdims=True)) ** 2, axis=(0, 3))
    r2 = np.where(ss_tot > 1e-20, 1.0 - ss_res / np.maximum(ss_tot, 1e-20), np.where(ss_res <= 1e-20, 1.0, 0.0))
    return np.clip(r2, 0.0, 1.0).astype(np.float32)


class ModelPrepared(Prepared):
    """The ``model`` method prepared for one geometry (see the module docstring)."""

    linear = False
    #: ``apply`` takes ``out=``: a buffer the caller reuses across blocks
    apply_into = True

    def __init__(
        self,
        *,
        slice_directions: NDArray,
        target_directions: NDArray,
        residual: LinearPrepared | Prepared | None,
        saturation: float | str | None,
        robust_scale: float,
        max_iter: int,
        n_starts: int,
        tol: float = 1e-3,
        shrink: str = "r2",
        bound: ExtrapolationBound | None = None,
    ):
        self.bound = bound
        self.tol = float(tol)
        self.shrink = shrink
        self.slice_directions = np.asarray(slice_directions, dtype=np.float64)
        self.target_directions = np.asarray(target_directions, dtype=np.float64)
        self.n_samples = len(self.slice_directions)
        self.n_targets = len(self.target_directions)
        self.residual = residual
        self.saturation = saturation
        self.robust_scale = float(robust_scale)
        self.max_iter = int(max_iter)
        self.n_starts = int(n_starts)
        self._cache: tuple[bytes, NDArray, NDArray] | None = None
        self._geo: tuple | None = None  # direction geometry and the residual's CSR arrays, made once

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_cache"] = None
        return state

    # -- fitting ------------------------------------------------------------------------------

    def _check(self, block: Any) -> NDArray[np.float32]:
        x = np.ascontiguousarray(block, dtype=np.float32)
        if x.ndim != 4 or x.shape[0] != self.n_samples or x.shape[-1] != 3:
            raise BtfscanError(f"a texel block must be ({self.n_samples}, h, w, 3), got {x.shape}")
        return x

    def _saturation_level(self, x: NDArray) -> float | None:
        if self.saturation is None:
            return None
        if self.saturation == "auto":
            # an 8-bit-range capture (nothing above 1) has its top values clipped;
            # HDR data (a dense reference, the simulator without clipping) are left alone
            top = float(np.max(x, where=np.isfinite(x), initial=-np.inf))
            return CLIP_LEVEL if math.isfinite(top) and top <= 1.0 + 1e-6 else None
        return float(self.saturation)

    def fit(self, block: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Parameters (h·w, 16) and robust cost (h·w,) of a block (S, h, w, 3); cached per block."""
        x = self._check(block)
        # SHA-256 (hardware-accelerated where the CPU has SHA extensions: twice BLAKE2's speed here),
        # read in place (one pass over the block, a few % of fitting it)
        key = hashlib.sha256(memoryview(x).cast("B")).digest() + repr(x.shape).encode()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1], self._cache[2]
        s, h, w, _ = x.shape
        params, cost = fit_model(
            x.reshape(s, h * w, 3),
            self.slice_directions,
            saturation=self._saturation_level(x),
            robust_scale=self.robust_scale,
            max_iter=self.max_iter,
            n_starts=self.n_starts,
            tol=self.tol,
        )
        self._cache = (key, params, cost)
        return params, cost

    # -- Prepared API -----------------------------------------------------------------------

    def _fused(self, x: NDArray[np.float32], params: NDArray, *, values: bool = False,
               out: NDArray[np.float32] | None = None) -> NDArray[np.float32]:
        """The outputs (``values``: the bound U) of a block x (S, h, w, 3) in one pass (:func:`_apply_fused`),
        written into ``out`` (T, h, w, 3) float32 C-contiguous if given."""
        s = x.shape[0]
        xs = x.reshape(s, -1, 3)  # non-finite samples count as 0 (in the kernel)
        n = xs.shape[1]
        F = np.empty((n, 25))
        _texel_constants(np.ascontiguousarray(params, dtype=np.float64), F)
        shape = (self.n_targets,) + x.shape[1:]
        given = out
        if given is None or given.shape != shape or given.dtype != np.float32 or not given.flags.c_contiguous:
            out = np.empty(shape, dtype=np.float32)
        out = out.reshape(self.n_targets, n, 3)
        b = self.bound
        if self._geo is None:
            m = self.residual.matrix.tocsr() if isinstance(self.residual, LinearPrepared) else None
            f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
            r = None if m is None else (m.indptr.astype(np.int64), m.indices.astype(np.int64), f32(m.data))
            # the bound's linear map is the residual's: both row sums in one pass
            same = (r is not None and b is not None and np.array_equal(r[0], b.m_ptr)
                    and np.array_equal(r[1], b.m_idx) and np.array_equal(r[2], b.m_dat))
            self._geo = (direction_geometry(self.slice_directions), f32(direction_geometry(self.target_directions)),
                         r, same)
        gs, gt, r, same = self._geo
        none_i = np.zeros(1, dtype=np.int64)
        none_f = np.zeros(0, dtype=np.float32)
        use_res = r is not None and not values
        if not use_res:
            r = (np.zeros(self.n_targets + 1, dtype=np.int64), none_i[:0], none_f)
        if b is not None:
            lb = (b.m_ptr, b.m_idx, b.m_dat)
            bsel, nb_ptr, nb_idx, nb_set, order = b.bsel, b.nb_ptr, b.nb_idx, b.nb_set, b.order
            agreement = b.agreement
        else:
            lb, bsel, nb_ptr, nb_idx = r, np.full(self.n_targets, -1, dtype=np.int64), none_i, none_i[:0]
            nb_set, order = none_i[:0], np.arange(self.n_targets, dtype=np.int64)
            agreement = 0.0
        if n:
            _apply_fused(np.ascontiguousarray(F.T), np.ascontiguousarray(F.T, dtype=np.float32), xs, gs, gt, *r, *lb, use_res,
                         self.shrink == "r2", bsel, nb_ptr, nb_idx, nb_set, order, same and use_res, agreement, values, out)
        out = out.reshape(shape)
        if given is not None and out is not given:
            given[...] = out
            return given
        return out

    def apply(self, block: Any, *, out: NDArray[np.float32] | None = None) -> NDArray[np.float32]:
        """float32 (S, h, w, 3) -> float32 (T, h, w, 3); written into ``out`` if given (a C-contiguous
        float32 array of that shape is filled in place: a caller that streams blocks reuses one buffer
        and saves the first touch of a fresh T·h·w·3 array)."""
        x = self._check(block)
        _, h, w, _ = x.shape
        if out is not None and out.shape != (self.n_targets, h, w, 3):
            raise BtfscanError(f"method 'model': out must have shape {(self.n_targets, h, w, 3)}, got {out.shape}")
        params, _ = self.fit(x)
        if self.residual is None or isinstance(self.residual, LinearPrepared):
            return self._fused(x, params, out=out)
        # a non-linear residual method (the bound needs a linear one): the steps one after another
        res = evaluate_model(self.target_directions, params).reshape(self.n_targets, h, w, 3)
        m_s = evaluate_model(self.slice_directions, params).reshape(x.shape)
        xf = np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
        if self.shrink == "r2":
            # trust in the model per texel: out = κ·(model + L·residual) + (1 − κ)·L·samples
            kappa = explained_variance(xf, m_s)
            m_s *= kappa[None, :, :, None]
            res *= kappa[None, :, :, None]
        res += self.residual.apply(xf - m_s)
        np.maximum(res, 0.0, out=res)
        if out is not None:
            out[...] = res
            return out
        return res  # finite by construction (sanitised inputs, bounded parameters)

    def extrapolation_bound(self, block: Any) -> NDArray[np.float32]:
        """The bound U (T, h, w, 3) that ``bound=True`` holds the outputs to: +inf where it does not
        apply (both elevations measured, or a fit its half-vector neighbours confirm), elsewhere the
        larger of the lobe bound and the linear method's value (docs/model.md, "Bounded
        extrapolation"). Needs ``bound=True``."""
        if self.bound is None:
            raise BtfscanError("method 'model': extrapolation_bound needs the option bound=True")
        x = self._check(block)
        params, _ = self.fit(x)
        return self._fused(x, params, values=True)

    def maps(self, block: Any) -> dict[str, NDArray[np.float32]]:
        x = self._check(block)
        s, h, w, _ = x.shape
        params, cost = self.fit(x)
        maps = parameter_maps(params, (h, w))
        # RMS of the model residual over the samples (all channels), a per-texel quality map
        res = x - evaluate_model(self.slice_directions, params).reshape(x.shape)
        maps["fit_rms"] = np.sqrt(np.mean(np.nan_to_num(res) ** 2, axis=(0, 3)))[..., None].astype(np.float32)
        maps["fit_r2"] = explained_variance(np.nan_to_num(x), x - res)[..., None]
        return maps


@register_method(
    "model",
    linear=False,
    description="per-texel fit of Lambert + anisotropic GGX + retro model, plus the linearly interpolated residual",
)
class ModelMethod:
    """Options: ``residual`` (bool, default True: add the interpolated residual),
    ``residual_method`` (a linear method, default "additive"), ``saturation``
    ("auto", a level, or None: samples at or above it are lower bounds),
    ``robust_scale`` (soft-L1 scale relative to each texel's brightest sample),
    ``max_iter``, ``tol`` (relative cost decrease that stops LM), ``n_starts`` (LM starts per texel), ``shrink`` ("r2": blend
    per texel, out = κ·(model + L·residual) + (1 − κ)·L·samples with κ the fit's
    R² over the samples; "none": κ = 1), ``residual_extrapolation`` ("constant"
    by default; None follows ``extrapolation``), and any option of the residual
    method (passed on). Either way the samples are reproduced wherever L
    reproduces them. ``bound`` (default True): at targets whose light or view elevation is not
    a measured one (``bound_where="unmeasured"``; ``"extrapolated"``: only those outside the measured
    range) the output may not exceed the larger of the linear method's value and what the lobe measured near
    the same half-vector (within ``bound_cone_deg``, default 15°) gains from shadowing-masking,
    Fresnel and foreshortening alone (docs/model.md, "Bounded extrapolation"; the linear methods
    are those of paper §III).
    """

    #: the model fits values with their cosine; the residual method gets ``cosine``
    handles_cosine = True

    def __init__(
        self,
        *,
        residual: bool = True,
        residual_method: str = "additive",
        saturation: float | str | None = "auto",
        robust_scale: float = 0.1,
        max_iter: int = 15,
        n_starts: int = 1,
        tol: float = 1e-3,
        shrink: str = "r2",
        residual_extrapolation: str | None = "constant",
        bound: bool = True,
        bound_cone_deg: float = DEFAULT_CONE_DEG,
        bound_where: str = "unmeasured",
        **residual_options: Any,
    ):
        if bound_where not in ("extrapolated", "unmeasured"):
            raise BtfscanError(f"method 'model': bound_where must be 'extrapolated' or 'unmeasured', got {bound_where!r}")
        self.bound_where = bound_where
        if not (isinstance(bound_cone_deg, (int, float)) and 0.0 < float(bound_cone_deg) <= 90.0):
            raise BtfscanError(f"method 'model': bound_cone_deg must lie in (0, 90] degrees, got {bound_cone_deg!r}")
        self.bound = bool(bound)
        self.bound_cone_deg = float(bound_cone_deg)
        if shrink not in ("r2", "none"):
            raise BtfscanError(f"method 'model': shrink must be 'r2' or 'none', got {shrink!r}")
        if residual_extrapolation not in (None, "linear", "constant"):
            raise BtfscanError(
                f"method 'model': residual_extrapolation must be 'linear', 'constant' or None, got {residual_extrapolation!r}"
            )
        self.shrink = shrink
        self.residual_extrapolation = residual_extrapolation
        if residual_method == "model":
            raise BtfscanError("method 'model': residual_method must be a linear method, not 'model'")
        if residual_method not in METHODS:
            known = ", ".join(sorted(k for k in METHODS if k != "model"))
            raise BtfscanError(f"method 'model': unknown residual_method {residual_method!r}; known: {known}")
        if isinstance(saturation, str) and saturation != "auto":
            raise BtfscanError(f"method 'model': saturation must be 'auto', a number or None, got {saturation!r}")
        if not robust_scale > 0:
            raise BtfscanError(f"method 'model': robust_scale must be > 0, got {robust_scale!r}")
        self.residual = bool(residual)
        self.residual_method = residual_method
        self.saturation = saturation
        self.robust_scale = float(robust_scale)
        self.max_iter = int(max_iter)
        self.n_starts = int(n_starts)
        self.tol = float(tol)
        self.residual_options = residual_options

    def prepare(
        self,
        *,
        slice_directions: NDArray,
        slice_index: NDArray,
        slices: list,
        target_directions: NDArray,
        extrapolation: str = "linear",
        cosine: bool = False,
    ) -> ModelPrepared:
        inner: Prepared | None = None
        linear: Prepared | None = None
        if self.residual or self.bound:
            linear = prepare(
                self.residual_method,
                slice_directions=slice_directions,
                slice_index=slice_index,
                slices=slices,
                target_directions=target_directions,
                extrapolation=self.residual_extrapolation or extrapolation,
                cosine=cosine,
                **self.residual_options,
            )
            inner = linear
            if isinstance(inner, LinearPrepared):
                inner = LinearPrepared(inner.matrix, clamp=False)  # residuals are signed
        if not self.residual:
            inner = None
        bound = None
        if self.bound:
            if not isinstance(linear, LinearPrepared):
                raise BtfscanError(f"method 'model': bound=True needs a linear residual_method, got {self.residual_method!r}")
            bound = ExtrapolationBound(slice_directions, target_directions, linear.matrix, cone_deg=self.bound_cone_deg,
                                         where=self.bound_where)
        return ModelPrepared(
            slice_directions=slice_directions,
            target_directions=target_directions,
            residual=inner,
            saturation=self.saturation,
            robust_scale=self.robust_scale,
            max_iter=self.max_iter,
            n_starts=self.n_starts,
            tol=self.tol,
            shrink=self.shrink,
            bound=bound,
        )


flush_if_changed(__name__, ("btfscan.reconstruct._bound", "btfscan.reconstruct._reflectance"))

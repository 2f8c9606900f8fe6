"""Numba kernels of the micro-geometry shading model (see ``_model.py``).

Tables live in "table space": one period of the material sampled on an
(Ny, Nx) grid with cell sizes (dy, dx) mm; every lookup is bilinear with
wrap-around, so any position in millimetres is valid and the material tiles
exactly.

Table ``tab`` (Ny, Nx, KT) channels (see ``T_*``); height ``hgt`` (Ny, Nx) mm;
horizon ``hor`` (Ny, Nx, NA, 2) uint16: the horizon elevation's tangent τ per
azimuth bin, stored as round(65535·τ/(1 + τ)); [..., 0] sharp (shadows),
[..., 1] blurred (scattered light). Interpolation happens on the stored code
t = τ/(1 + τ), then τ = t/(1 − t) (same in every path).

Gathered per-texel attributes ``G`` (KG) (see ``G_*``): everything a texel
needs once its visible surface point is known.

Inter-reflection: a cavity whose walls hide a fraction 1 − V of the sky
receives from them about ρ̄·(1 − V)·cos θi (walls lit like the mean plane, mean
albedo ρ̄): channel ``T_CAV`` holds ρ̄·(1 − V).

Model parameters ``prm`` (float64): 0 scatter fraction σ, 1 shadow softness
(sine of the half-width of the penumbra), 2 softness of the scattered light's
shadow, 3 glint roughness.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# table channels
T_ALB = 0  # 3: diffuse albedo
T_N = 3  # 3: surface normal from the height field (unit)
T_PSI2 = 6  # 2: cos 2ψ, sin 2ψ of the fibre/grain tangent azimuth ψ (sign-free)
T_KS1 = 8  # anisotropic lobe weight
T_AT = 9  # its roughness along the tangent
T_AB = 10  # its roughness across
T_KS2 = 11  # isotropic lobe weight
T_A2 = 12  # its roughness
T_GS = 13  # glint weight
T_GN = 14  # 3: glint facet normal
T_ABL = 17  # 3: blurred albedo (scattered light)
T_NBL = 20  # 3: blurred normals (not renormalised)
T_CAV = 23  # mean albedo × occluded fraction of the sky (cavity inter-reflection)
KT = 24

# gathered channels
G_ALB = 0
G_N = 3
G_T = 6
G_B = 9
G_KS1 = 12
G_AT = 13
G_AB = 14
G_KS2 = 15
G_A2 = 16
G_GS = 17
G_GN = 18
G_ABL = 21
G_NBL = 24
G_CAV = 27
KG = 28

_FM = {"nnan", "ninf", "nsz", "arcp", "contract", "afn", "reassoc"}


@njit(cache=True, fastmath=_FM, inline="always")
def _taps(x, y, dx, dy, nx, ny):
    # table sizes are powers of two: wrap-around by bit masks (exact for negatives)
    fx = x * (1.0 / dx)
    fy = y * (1.0 / dy)
    fi = math.floor(fx)
    fj = math.floor(fy)
    wx = fx - fi
    wy = fy - fj
    ii = int(fi)
    jj = int(fj)
    mx = nx - 1
    my = ny - 1
    return ii & mx, (ii + 1) & mx, jj & my, (jj + 1) & my, wx, wy


@njit(cache=True, fastmath=_FM, inline="always")
def _height(hgt, x, y, dx, dy):
    ny, nx = hgt.shape
    i0, i1, j0, j1, wx, wy = _taps(x, y, dx, dy, nx, ny)
    a = hgt[j0, i0] + wx * (hgt[j0, i1] - hgt[j0, i0])
    b = hgt[j1, i0] + wx * (hgt[j1, i1] - hgt[j1, i0])
    return a + wy * (b - a)


@njit(cache=True, fastmath=_FM)
def _march(hgt, dx, dy, hmin, hmax, px, py, vx, vy, vz, maxsteps):
    """Visible surface point (x, y) mm for the view ray through reference point
    (px, py, 0) towards direction v: first intersection from above with the
    height field (masking + parallax)."""
    if hmax - hmin <= 1e-9:
        return px, py
    if vz < 0.02:
        vz = 0.02
    sx = vx / vz
    sy = vy / vz
    span = (hmax - hmin) * math.sqrt(sx * sx + sy * sy)
    n = int(span / (1.5 * min(dx, dy))) + 2
    if n > maxsteps:
        n = maxsteps
    dz = (hmax - hmin) / n
    zp = hmax
    fp = hmax - _height(hgt, px + hmax * sx, py + hmax * sy, dx, dy)
    if fp < 0.0:
        fp = 0.0
    for k in range(1, n + 1):
        z = hmax - k * dz
        f = z - _height(hgt, px + z * sx, py + z * sy, dx, dy)
        if f <= 0.0:
            # bracketed between zp (above) and z (below): one secant refinement
            zm = zp + (z - zp) * fp / (fp - f + 1e-30)
            fm = zm - _height(hgt, px + zm * sx, py + zm * sy, dx, dy)
            if fm > 0.0:
                zm = zm + (z - zm) * fm / (fm - f + 1e-30)
            else:
                zm = zp + (zm - zp) * fp / (fp - fm + 1e-30)
            return px + zm * sx, py + zm * sy
        zp = z
        fp = f
    return px + hmin * sx, py + hmin * sy


@njit(cache=True, fastmath=_FM)
def _gather(tab, dx, dy, x, y, tmp, G):
    """Bilinear table lookup at (x, y) mm, then normalise normals and build the
    tangent frame: fills G (KG,). tmp is scratch of length KT."""
    ny, nx, kt = tab.shape
    i0, i1, j0, j1, wx, wy = _taps(x, y, dx, dy, nx, ny)
    w00 = (1.0 - wx) * (1.0 - wy)
    w01 = wx * (1.0 - wy)
    w10 = (1.0 - wx) * wy
    w11 = wx * wy
    for k in range(kt):
        tmp[k] = w00 * tab[j0, i0, k] + w01 * tab[j0, i1, k] + w10 * tab[j1, i0, k] + w11 * tab[j1, i1, k]
    for k in range(3):
        G[G_ALB + k] = tmp[T_ALB + k]
        G[G_ABL + k] = tmp[T_ABL + k]
        G[G_NBL + k] = tmp[T_NBL + k]
    nxv = tmp[T_N]
    nyv = tmp[T_N + 1]
    nzv = tmp[T_N + 2]
    nn = math.sqrt(nxv * nxv + nyv * nyv + nzv * nzv)
    if nn < 1e-12:
        nxv, nyv, nzv, nn = 0.0, 0.0, 1.0, 1.0
    nxv /= nn
    nyv /= nn
    nzv /= nn
    G[G_N] = nxv
    G[G_N + 1] = nyv
    G[G_N + 2] = nzv
    # tangent azimuth ψ from (cos 2ψ, sin 2ψ) by the half-angle formulas
    c2 = tmp[T_PSI2]
    s2 = tmp[T_PSI2 + 1]
    r2 = math.sqrt(c2 * c2 + s2 * s2)
    if r2 < 1e-9:
        c2, r2 = 1.0, 1.0
    c2 /= r2
    tx = math.sqrt(max(0.5 * (1.0 + c2), 0.0))
    ty = math.sqrt(max(0.5 * (1.0 - c2), 0.0))
    if s2 < 0.0:
        ty = -ty
    d = tx * nxv + ty * nyv
    tx -= d * nxv
    ty -= d * nyv
    tz = -d * nzv
    tn = math.sqrt(tx * tx + ty * ty + tz * tz)
    if tn < 1e-9:  # tangent along the normal: any perpendicular will do
        tx, ty, tz = nzv, 0.0, -nxv
        tn = math.sqrt(tx * tx + tz * tz) + 1e-30
    tx /= tn
    ty /= tn
    tz /= tn
    G[G_T] = tx
    G[G_T + 1] = ty
    G[G_T + 2] = tz
    G[G_B] = nyv * tz - nzv * ty
    G[G_B + 1] = nzv * tx - nxv * tz
    G[G_B + 2] = nxv * ty - nyv * tx
    G[G_CAV] = tmp[T_CAV]
    G[G_KS1] = tmp[T_KS1]
    G[G_AT] = max(tmp[T_AT], 1e-3)
    G[G_AB] = max(tmp[T_AB], 1e-3)
    G[G_KS2] = tmp[T_KS2]
    G[G_A2] = max(tmp[T_A2], 1e-3)
    G[G_GS] = tmp[T_GS]
    gx = tmp[T_GN]
    gy = tmp[T_GN + 1]
    gz = tmp[T_GN + 2]
    gn = math.sqrt(gx * gx + gy * gy + gz * gz)
    if gn < 1e-12:
        gx, gy, gz, gn = nxv, nyv, nzv, 1.0
    G[G_GN] = gx / gn
    G[G_GN + 1] = gy / gn
    G[G_GN + 2] = gz / gn


@njit(cache=True, fastmath=_FM, inline="always")
def _horizon(hor, dx, dy, x, y, a0, a1, wa):
    """Interpolated codes t (sharp, blurred) at (x, y) mm between azimuth bins a0, a1."""
    ny, nx = hor.shape[0], hor.shape[1]
    i0, i1, j0, j1, wx, wy = _taps(x, y, dx, dy, nx, ny)
    w00 = (1.0 - wx) * (1.0 - wy)
    w01 = wx * (1.0 - wy)
    w10 = (1.0 - wx) * wy
    w11 = wx * wy
    wb = 1.0 - wa
    s0 = (w00 * (wb * hor[j0, i0, a0, 0] + wa * hor[j0, i0, a1, 0])
          + w01 * (wb * hor[j0, i1, a0, 0] + wa * hor[j0, i1, a1, 0])
          + w10 * (wb * hor[j1, i0, a0, 0] + wa * hor[j1, i0, a1, 0])
          + w11 * (wb * hor[j1, i1, a0, 0] + wa * hor[j1, i1, a1, 0]))
    s1 = (w00 * (wb * hor[j0, i0, a0, 1] + wa * hor[j0, i0, a1, 1])
          + w01 * (wb * hor[j0, i1, a0, 1] + wa * hor[j0, i1, a1, 1])
          + w10 * (wb * hor[j1, i0, a0, 1] + wa * hor[j1, i0, a1, 1])
          + w11 * (wb * hor[j1, i1, a0, 1] + wa * hor[j1, i1, a1, 1]))
    return s0 * (1.0 / 65535.0), s1 * (1.0 / 65535.0)


@njit(cache=True, fastmath=_FM, inline="always")
def _tan_from_code(t):
    if t > 0.99998:
        t = 0.99998
    return t / (1.0 - t)


@njit(cache=True, fastmath=_FM, inline="always")
def _azimuth_bins(lx, ly, na):
    a = math.atan2(ly, lx) * (na / (2.0 * math.pi))
    fa = math.floor(a)
    wa = a - fa
    a0 = int(fa) % na
    a1 = a0 + 1
    if a1 == na:
        a1 = 0
    return a0, a1, wa


@njit(cache=True, fastmath=_FM, inline="always")
def _lambda(wx, wy, wz, G, at, ab, frame_t):
    """Smith Λ of GGX for direction w; frame_t: use the anisotropic frame."""
    wn = wx * G[G_N] + wy * G[G_N + 1] + wz * G[G_N + 2]
    if wn <= 1e-6:
        return 1e6
    if frame_t:
        wt = wx * G[G_T] + wy * G[G_T + 1] + wz * G[G_T + 2]
        wb = wx * G[G_B] + wy * G[G_B + 1] + wz * G[G_B + 2]
        a2t = (at * at * wt * wt + ab * ab * wb * wb) / (wn * wn)
    else:
        a2t = at * at * (1.0 - wn * wn) / (wn * wn)
    return 0.5 * (-1.0 + math.sqrt(1.0 + a2t))


@njit(cache=True, fastmath=_FM)
def _radiance(G, ths, thb, lx, ly, lz, vx, vy, vz, prm, out, o):
    """Value of one texel (``docs/conventions.md`` "Values") for unit light l and view v given
    its gathered attributes and horizon tangents; adds into out[o:o+3]."""
    if lz <= 0.0 or vz <= 0.0:
        out[o] = 0.0
        out[o + 1] = 0.0
        out[o + 2] = 0.0
        return
    sigma = prm[0]
    r = math.sqrt(lx * lx + ly * ly)
    d = (lz - r * ths) / math.sqrt(1.0 + ths * ths)
    s = min(max(0.5 + d / (2.0 * prm[1]), 0.0), 1.0)
    db = (lz - r * thb) / math.sqrt(1.0 + thb * thb)
    sb = min(max(0.5 + db / (2.0 * prm[2]), 0.0), 1.0)
    nl = lx * G[G_N] + ly * G[G_N + 1] + lz * G[G_N + 2]
    cd = (1.0 - sigma) * s * max(nl, 0.0)
    nbl = lx * G[G_NBL] + ly * G[G_NBL + 1] + lz * G[G_NBL + 2]
    cb = sigma * sb * max(nbl, 0.0)
    cd += G[G_CAV] * lz  # light inter-reflected by the walls of the cavity
    spec = 0.0
    if s > 0.0 and nl > 0.0:
        nv = vx * G[G_N] + vy * G[G_N + 1] + vz * G[G_N + 2]
        if nv > 1e-4:
            hx = lx + vx
            hy = ly + vy
            hz = lz + vz
            hn = math.sqrt(hx * hx + hy * hy + hz * hz)
            hx /= hn
            hy /= hn
            hz /= hn
            hN = hx * G[G_N] + hy * G[G_N + 1] + hz * G[G_N + 2]
            if hN > 0.0:
                ks1 = G[G_KS1]
                if ks1 > 0.0:
                    at = G[G_AT]
                    ab = G[G_AB]
                    ht = hx * G[G_T] + hy * G[G_T + 1] + hz * G[G_T + 2]
                    hb = hx * G[G_B] + hy * G[G_B + 1] + hz * G[G_B + 2]
                    q = ht * ht / (at * at) + hb * hb / (ab * ab) + hN * hN
                    pd = 1.0 / (at * ab * q * q)  # π·D
                    g = 1.0 / (1.0 + _lambda(lx, ly, lz, G, at, ab, True) + _lambda(vx, vy, vz, G, at, ab, True))
                    spec += ks1 * pd * g / (4.0 * nv)
                ks2 = G[G_KS2]
                if ks2 > 0.0:
                    a = G[G_A2]
                    q = (1.0 - hN * hN) / (a * a) + hN * hN
                    pd = 1.0 / (a * a * q * q)
                    g = 1.0 / (1.0 + _lambda(lx, ly, lz, G, a, a, False) + _lambda(vx, vy, vz, G, a, a, False))
                    spec += ks2 * pd * g / (4.0 * nv)
        gs = G[G_GS]
        if gs > 0.0:
            gx = G[G_GN]
            gy = G[G_GN + 1]
            gz = G[G_GN + 2]
            gl = lx * gx + ly * gy + lz * gz
            gv = vx * gx + vy * gy + vz * gz
            if gl > 0.0 and gv > 1e-4:
                hx = lx + vx
                hy = ly + vy
                hz = lz + vz
                hn = math.sqrt(hx * hx + hy * hy + hz * hz)
                hg = (hx * gx + hy * gy + hz * gz) / hn
                if hg > 0.0:
                    a = prm[3]
                    q = (1.0 - hg * hg) / (a * a) + hg * hg
                    spec += gs / (a * a * q * q) / (4.0 * gv)
    spec *= s
    for k in range(3):
        out[o + k] = G[G_ALB + k] * cd + G[G_ABL + k] * cb + spec


# --------------------------------------------------------------------------------------
# directional view: gather once per view, then shade many lights


@njit(cache=True, parallel=True, fastmath=_FM)
def view_gather(hgt, tab, hor, dx, dy, hmin, hmax, X, Y, vx, vy, vz, maxsteps, Gout, Hout):
    """For one directional view: per texel visible point, its attributes
    Gout (H, W, KG) and horizon codes Hout (H, W, NA, 2) float32."""
    H = Y.shape[0]
    W = X.shape[0]
    ny, nx = hgt.shape
    na = hor.shape[2]
    for r in prange(H):
        tmp = np.empty(KT)
        for c in range(W):
            qx, qy = _march(hgt, dx, dy, hmin, hmax, X[c], Y[r], vx, vy, vz, maxsteps)
            _gather(tab, dx, dy, qx, qy, tmp, Gout[r, c])
            i0, i1, j0, j1, wx, wy = _taps(qx, qy, dx, dy, nx, ny)
            w00 = (1.0 - wx) * (1.0 - wy)
            w01 = wx * (1.0 - wy)
            w10 = (1.0 - wx) * wy
            w11 = wx * wy
            for a in range(na):
                for k in range(2):
                    Hout[r, c, a, k] = (
                        w00 * hor[j0, i0, a, k] + w01 * hor[j0, i1, a, k]
                        + w10 * hor[j1, i0, a, k] + w11 * hor[j1, i1, a, k]
                    ) * (1.0 / 65535.0)


@njit(cache=True, parallel=True, fastmath=_FM)
def shade_lights(G, Hg, L, v, prm, out):
    """Images out (nL, H, W, 3) for directional lights L (nL, 3) and the view v
    whose attributes G, Hg came from :func:`view_gather`."""
    H, W = G.shape[0], G.shape[1]
    na = Hg.shape[2]
    nL = L.shape[0]
    bins0 = np.empty(nL, np.int64)
    bins1 = np.empty(nL, np.int64)
    wts = np.empty(nL)
    for li in range(nL):
        a0, a1, wa = _azimuth_bins(L[li, 0], L[li, 1], na)
        bins0[li] = a0
        bins1[li] = a1
        wts[li] = wa
    vx, vy, vz = v[0], v[1], v[2]
    for r in prange(H):
        px = np.empty(3)
        for li in range(nL):
            lx, ly, lz = L[li, 0], L[li, 1], L[li, 2]
            a0 = bins0[li]
            a1 = bins1[li]
            wa = wts[li]
            for c in range(W):
                hs = _tan_from_code((1.0 - wa) * Hg[r, c, a0, 0] + wa * Hg[r, c, a1, 0])
                hb = _tan_from_code((1.0 - wa) * Hg[r, c, a0, 1] + wa * Hg[r, c, a1, 1])
                _radiance(G[r, c], hs, hb, lx, ly, lz, vx, vy, vz, prm, px, 0)
                out[li, r, c, 0] = px[0]
                out[li, r, c, 1] = px[1]
                out[li, r, c, 2] = px[2]


# --------------------------------------------------------------------------------------
# per-texel directions (point light / perspective camera): one fused pass per frame


@njit(cache=True, parallel=True, fastmath=_FM)
def shade_frame(hgt, tab, hor, dx, dy, hmin, hmax, X, Y, WI, WO, prm, maxsteps, out):
    """One image out (H, W, 3) for per-texel unit vectors WI, WO (H, W, 3)."""
    H = Y.shape[0]
    W = X.shape[0]
    na = hor.shape[2]
    for r in prange(H):
        tmp = np.empty(KT)
        G = np.empty(KG)
        px = np.empty(3)
        for c in range(W):
            lx, ly, lz = WI[r, c, 0], WI[r, c, 1], WI[r, c, 2]
            ln = math.sqrt(lx * lx + ly * ly + lz * lz)
            lx /= ln
            ly /= ln
            lz /= ln
            vx, vy, vz = WO[r, c, 0], WO[r, c, 1], WO[r, c, 2]
            vn = math.sqrt(vx * vx + vy * vy + vz * vz)
            vx /= vn
            vy /= vn
            vz /= vn
            if lz <= 0.0 or vz <= 0.0:
                out[r, c, 0] = 0.0
                out[r, c, 1] = 0.0
                out[r, c, 2] = 0.0
                continue
            qx, qy = _march(hgt, dx, dy, hmin, hmax, X[c], Y[r], vx, vy, vz, maxsteps)
            _gather(tab, dx, dy, qx, qy, tmp, G)
            a0, a1, wa = _azimuth_bins(lx, ly, na)
            ts, tb = _horizon(hor, dx, dy, qx, qy, a0, a1, wa)
            hs = _tan_from_code(ts)
            hb = _tan_from_code(tb)
            _radiance(G, hs, hb, lx, ly, lz, vx, vy, vz, prm, px, 0)
            out[r, c, 0] = px[0]
            out[r, c, 1] = px[1]
            out[r, c, 2] = px[2]


# --------------------------------------------------------------------------------------
# table construction


@njit(cache=True, parallel=True, fastmath=_FM)
def horizon_map(hgt, dx, dy, na, dmax):
    """tan(horizon elevation) ≥ 0 per cell and azimuth bin φ_a = a·360/na,
    searching up to dmax mm along each azimuth."""
    ny, nx = hgt.shape
    out = np.zeros((ny, nx, na), np.float32)
    hmax = hgt.max()
    step = min(dx, dy)
    nsteps = int(dmax / step) + 1
    for j in prange(ny):
        for i in range(nx):
            x0 = i * dx
            y0 = j * dy
            h0 = hgt[j, i]
            for a in range(na):
                phi = 2.0 * math.pi * a / na
                cx = math.cos(phi)
                cy = math.sin(phi)
                best = 0.0
                for k in range(1, nsteps + 1):
                    dd = k * step
                    if (hmax - h0) / dd <= best:
                        break
                    t = (_height(hgt, x0 + dd * cx, y0 + dd * cy, dx, dy) - h0) / dd
                    if t > best:
                        best = t
                out[j, i, a] = best
    return out

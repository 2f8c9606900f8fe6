"""Per-pixel BTF shading kernels (numba).

For every covered pixel the light and view directions are taken in the surface's
tangent frame (T, B, N), interpolated over the sampled directions (3 light × 3
view taps, :mod:`btfscan.render._lookup`) and the texel position bilinearly
(4 texel taps, wrapping as a tile). An environment light uses all sampled light
directions with their solid-angle weights instead of the 3 light taps.

Two paths share the tap code: a fused kernel reading a dense texel-major array
(the fast path for image sets), and one that lists the taps so that any object
with ``sample(image_index, rows, cols)`` can be read (``docs/rendering.md``).
"""

from __future__ import annotations

import numba
import numpy as np
from numba import prange

from btfscan.render._lookup import lookup_local

LIGHT_DIRECTIONAL = 0
LIGHT_POINT = 1
LIGHT_ENV = 2
CHUNK = 256


@numba.njit(cache=True, inline="always")
def _dot(a, b0, b1, b2):
    return a[0] * b0 + a[1] * b1 + a[2] * b2


@numba.njit(cache=True)
def env_lookup(envmap, dx, dy, dz, out):
    """Bilinear lookup of a lat-long map (rows: elevation +90° → −90°, columns: azimuth 0 → 360°)."""
    eh, ew = envmap.shape[0], envmap.shape[1]
    r = np.sqrt(dx * dx + dy * dy + dz * dz)
    phi = np.arctan2(dy, dx)
    if phi < 0.0:
        phi += 2.0 * np.pi
    el = np.arcsin(min(max(dz / r, -1.0), 1.0))
    u = phi / (2.0 * np.pi) * ew - 0.5
    v = (0.5 - el / np.pi) * eh - 0.5
    u0 = int(np.floor(u))
    v0 = int(np.floor(v))
    fu = u - u0
    fv = v - v0
    for c in range(3):
        out[c] = 0.0
    for dv in range(2):
        vv = min(max(v0 + dv, 0), eh - 1)
        wv = fv if dv == 1 else 1.0 - fv
        for du in range(2):
            uu = (u0 + du) % ew
            wu = fu if du == 1 else 1.0 - fu
            for c in range(3):
                out[c] += wv * wu * envmap[vv, uu, c]


@numba.njit(cache=True, inline="always")
def _texel_taps(u_mm, v_mm, pitch_x, pitch_y, h, w, rows, cols, tw):
    # texel (r, c) covers x in [c, c+1)·pitch, y in (−(r+1), −r]·pitch: its centre is at integer r, c
    x = u_mm / pitch_x - 0.5
    y = -v_mm / pitch_y - 0.5
    c0 = np.floor(x)
    r0 = np.floor(y)
    fx = x - c0
    fy = y - r0
    ci = int(c0) % w
    ri = int(r0) % h
    c1 = (ci + 1) % w
    r1 = (ri + 1) % h
    rows[0], cols[0], tw[0] = ri, ci, (1.0 - fy) * (1.0 - fx)
    rows[1], cols[1], tw[1] = ri, c1, (1.0 - fy) * fx
    rows[2], cols[2], tw[2] = r1, ci, fy * (1.0 - fx)
    rows[3], cols[3], tw[3] = r1, c1, fy * fx


@numba.njit(cache=True)
def _pixel_taps(
    i, tan, bit, nor, pos, cam, kind, lvec, lrgb, envmap, lloc, lw,
    lp, lt, lcs, lct, lr, vp, vt, vcs, vct, vr, index, imgs, wts, li, lwk, vi, vwk, ev,
):
    """Direction taps of pixel ``i`` into ``imgs`` (T,) and RGB weights ``wts`` (T, 3); returns T."""
    t = tan[i]
    b = bit[i]
    n = nor[i]
    vx = cam[0] - pos[i, 0]
    vy = cam[1] - pos[i, 1]
    vz = cam[2] - pos[i, 2]
    lvx = _dot(t, vx, vy, vz)
    lvy = _dot(b, vx, vy, vz)
    lvz = _dot(n, vx, vy, vz)
    vn = np.sqrt(lvx * lvx + lvy * lvy + lvz * lvz)
    if lvz < 1e-3 * vn:
        lvz = 1e-3 * vn
    lookup_local(lvx, lvy, lvz, vp, vt, vcs, vct, vr, False, vi, vwk)
    nt = 0
    if kind == LIGHT_ENV:
        nl = lloc.shape[0]
        # the map at each sampled light direction, then the taps view by view (for a product
        # sampling stored view-major, consecutive taps are consecutive images)
        for k in range(nl):
            dx = t[0] * lloc[k, 0] + b[0] * lloc[k, 1] + n[0] * lloc[k, 2]
            dy = t[1] * lloc[k, 0] + b[1] * lloc[k, 1] + n[1] * lloc[k, 2]
            dz = t[2] * lloc[k, 0] + b[2] * lloc[k, 1] + n[2] * lloc[k, 2]
            env_lookup(envmap, dx, dy, dz, ev)
            wts[2 * nl + k, 0] = lw[k] * ev[0]  # scratch in the last third of wts
            wts[2 * nl + k, 1] = lw[k] * ev[1]
            wts[2 * nl + k, 2] = lw[k] * ev[2]
        for j in range(3):
            if vwk[j] == 0.0:
                continue
            for k in range(nl):
                e0 = wts[2 * nl + k, 0]
                e1 = wts[2 * nl + k, 1]
                e2 = wts[2 * nl + k, 2]
                if e0 == 0.0 and e1 == 0.0 and e2 == 0.0:
                    continue
                imgs[nt] = index[vi[j], k]
                wts[nt, 0] = vwk[j] * e0
                wts[nt, 1] = vwk[j] * e1
                wts[nt, 2] = vwk[j] * e2
                nt += 1
        return nt
    if kind == LIGHT_DIRECTIONAL:
        lx, ly, lz = lvec[0], lvec[1], lvec[2]
        e0, e1, e2 = lrgb[0], lrgb[1], lrgb[2]
    else:
        lx = lvec[0] - pos[i, 0]
        ly = lvec[1] - pos[i, 1]
        lz = lvec[2] - pos[i, 2]
        d2 = lx * lx + ly * ly + lz * lz
        e0, e1, e2 = lrgb[0] / d2, lrgb[1] / d2, lrgb[2] / d2
    llx = _dot(t, lx, ly, lz)
    lly = _dot(b, lx, ly, lz)
    llz = _dot(n, lx, ly, lz)
    if not lookup_local(llx, lly, llz, lp, lt, lcs, lct, lr, True, li, lwk):
        return 0
    for j in range(3):
        if vwk[j] == 0.0:
            continue
        for k in range(3):
            if lwk[k] == 0.0:
                continue
            s = vwk[j] * lwk[k]
            imgs[nt] = index[vi[j], li[k]]
            wts[nt, 0] = s * e0
            wts[nt, 1] = s * e1
            wts[nt, 2] = s * e2
            nt += 1
    return nt


@numba.njit(cache=True, parallel=True)
def shade_dense(
    tan, bit, nor, pos, uv, level, cam, pitch, kind, lvec, lrgb, envmap, lloc, lw,
    lp, lt, lcs, lct, lr, vp, vt, vcs, vct, vr, index, data, off, lh, lwd, lut, out,
):
    """Fused kernel over a texel pyramid.

    ``data`` (T, N, 3) uint16 codes of float16 values (``lut``: their float32 values), level l's
    texel (r, c) at ``off[l] + r·lwd[l] + c``; ``level`` (P,) the fractional pyramid level of each
    pixel (trilinear between its two levels).
    """
    npx = tan.shape[0]
    nlev = off.shape[0]
    tmax = 9 if kind != LIGHT_ENV else 3 * lloc.shape[0]
    nchunk = (npx + CHUNK - 1) // CHUNK
    for ch in prange(nchunk):
        imgs = np.empty(tmax, np.int64)
        wts = np.empty((tmax, 3), np.float64)
        li = np.empty(3, np.int64)
        vi = np.empty(3, np.int64)
        lwk = np.empty(3, np.float64)
        vwk = np.empty(3, np.float64)
        ev = np.empty(3, np.float64)
        rows = np.empty(4, np.int64)
        cols = np.empty(4, np.int64)
        tw = np.empty(4, np.float64)
        for i in range(ch * CHUNK, min(npx, (ch + 1) * CHUNK)):
            nt = _pixel_taps(
                i, tan, bit, nor, pos, cam, kind, lvec, lrgb, envmap, lloc, lw,
                lp, lt, lcs, lct, lr, vp, vt, vcs, vct, vr, index, imgs, wts, li, lwk, vi, vwk, ev,
            )
            lev = min(max(level[i], 0.0), nlev - 1.0)
            l0 = int(lev)
            fl = lev - l0
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            for dl in range(2):
                wl = 1.0 - fl if dl == 0 else fl
                if wl == 0.0 or l0 + dl >= nlev:
                    continue
                ll = l0 + dl
                _texel_taps(uv[i, 0], uv[i, 1], pitch * lwd[0] / lwd[ll], pitch * lh[0] / lh[ll], lh[ll], lwd[ll],
                            rows, cols, tw)
                for q in range(4):
                    if tw[q] == 0.0:
                        continue
                    cell = data[off[ll] + rows[q] * lwd[ll] + cols[q]]
                    b0 = 0.0
                    b1 = 0.0
                    b2 = 0.0
                    for k in range(nt):
                        m = imgs[k]
                        b0 += wts[k, 0] * lut[cell[m, 0]]
                        b1 += wts[k, 1] * lut[cell[m, 1]]
                        b2 += wts[k, 2] * lut[cell[m, 2]]
                    a0 += wl * tw[q] * b0
                    a1 += wl * tw[q] * b1
                    a2 += wl * tw[q] * b2
            out[i, 0] = a0
            out[i, 1] = a1
            out[i, 2] = a2


@numba.njit(cache=True, parallel=True)
def list_taps(
    tan, bit, nor, pos, uv, cam, pitch, h, w, kind, lvec, lrgb, envmap, lloc, lw,
    lp, lt, lcs, lct, lr, vp, vt, vcs, vct, vr, index, imgs, wts, rows, cols, tw,
):
    """The taps of every pixel: ``imgs`` (P, T), ``wts`` (P, T, 3) (zero past a pixel's taps), texel taps (P, 4)."""
    npx = tan.shape[0]
    nchunk = (npx + CHUNK - 1) // CHUNK
    for ch in prange(nchunk):
        li = np.empty(3, np.int64)
        vi = np.empty(3, np.int64)
        lwk = np.empty(3, np.float64)
        vwk = np.empty(3, np.float64)
        ev = np.empty(3, np.float64)
        for i in range(ch * CHUNK, min(npx, (ch + 1) * CHUNK)):
            nt = _pixel_taps(
                i, tan, bit, nor, pos, cam, kind, lvec, lrgb, envmap, lloc, lw,
                lp, lt, lcs, lct, lr, vp, vt, vcs, vct, vr, index, imgs[i], wts[i], li, lwk, vi, vwk, ev,
            )
            for k in range(nt, imgs.shape[1]):
                imgs[i, k] = 0
                wts[i, k, 0] = 0.0
                wts[i, k, 1] = 0.0
                wts[i, k, 2] = 0.0
            _texel_taps(uv[i, 0], uv[i, 1], pitch, pitch, h, w, rows[i], cols[i], tw[i])


@numba.njit(cache=True, parallel=True)
def env_many(envmap, dirs):
    """:func:`env_lookup` of many world directions (M, 3) -> (M, 3)."""
    out = np.empty((dirs.shape[0], 3), np.float64)
    for i in prange(dirs.shape[0]):
        env_lookup(envmap, dirs[i, 0], dirs[i, 1], dirs[i, 2], out[i])
    return out

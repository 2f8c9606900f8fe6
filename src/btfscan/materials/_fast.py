"""Fast per-frame kernel (point light / perspective camera): the gantry's path.

Same model and the same numbers (up to float rounding: mean |Δ| ~1e-7 of the
mean value, see ``tests/test_materials.py``) as the exact reference kernel
:func:`btfscan.materials._kernels.shade_frame`, restructured for a scalar CPU
(this LLVM/CPU combination emits no SIMD gathers, so texels cannot be
vectorised; the cost is instructions, divider throughput and mispredictions):

- two passes per row: the view-ray march (masking / parallax) of every texel
  first, then attributes, horizon and shading; the march's data-dependent exit
  no longer stalls the shading, whose texels overlap in the pipeline;
- short marches (≤ 4 steps: most materials at most views) run every step with
  selects instead of an exit branch; the lookup at the top of the march is
  only made when the first step already hits (it only feeds that secant); the
  second secant picks its bracket by a select (one division);
- height lookups read one 16-byte record of the four bilinear taps ("quad"
  table) with unsigned indices (no negative-index wrap-around code);
- attributes: all 24 channels in float32 by fixed-length contiguous loops
  (SIMD over channels) instead of a float64 scratch array;
- horizon: float32 codes with the first azimuth bin repeated at the end (bins
  a and a + 1 adjacent: one 4-value run per tap), azimuth from a polynomial
  atan2 (|error| < 2e-5 rad) instead of libm's; saturated shadow steps
  (fully lit or fully shadowed, most texels) need no square root or division;
- GGX lobes with Smith G rearranged to one division each (and the fibre
  tangent built without normalisations: the lobe depends on squares only);
  unit input directions are not renormalised.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from btfscan.materials import _kernels as K

_FM = K._FM
KT = K.KT
# marches of at most this many steps run without branches
_BRANCHLESS_STEPS = 4


def build_fast_tables(tab: np.ndarray, hgt: np.ndarray, hor: np.ndarray) -> dict:
    """Derived tables of the fast kernel: lobe flags (anisotropic, isotropic, glints
    present anywhere), the quad height table (the four bilinear taps of every cell
    side by side: one 16-byte read per lookup) and the horizon codes with the
    first azimuth bin repeated at the end (bins a and a + 1 always adjacent)."""
    hi = tab.reshape(-1, tab.shape[-1]).max(axis=0)
    flags = np.array([hi[K.T_KS1] > 0.0, hi[K.T_KS2] > 0.0, hi[K.T_GS] > 0.0], np.bool_)
    h = np.asarray(hgt, np.float32)
    h_x = np.roll(h, -1, axis=1)
    quad = np.stack([h, h_x, np.roll(h, -1, axis=0), np.roll(h_x, -1, axis=0)], axis=-1)
    ny, nx, na, _ = hor.shape
    if na & (na - 1):
        raise ValueError(f"the number of horizon azimuth bins must be a power of two, got {na}")
    horp = np.concatenate([hor, hor[:, :, :1]], axis=2).reshape(ny, nx, 2 * (na + 1))
    horp = horp.astype(np.float32) * np.float32(1.0 / 65535.0)
    return {"flags": flags, "quad": np.ascontiguousarray(quad), "hor": np.ascontiguousarray(horp)}


@njit(cache=True, fastmath=_FM, inline="always")
def fast_atan2(y, x):
    """atan2 by a minimax polynomial, |error| < 1e-5 rad (a numba kernel of the fast evaluation path)."""
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    if mx == 0.0:
        return 0.0
    t = min(ax, ay) / mx
    t2 = t * t
    p = -0.013480470
    p = p * t2 + 0.057477314
    p = p * t2 - 0.121239071
    p = p * t2 + 0.195635925
    p = p * t2 - 0.332994597
    p = p * t2 + 0.999995630
    a = p * t
    if ay > ax:
        a = 1.5707963267948966 - a
    if x < 0.0:
        a = 3.141592653589793 - a
    if y < 0.0:
        a = -a
    return a


@njit(cache=True, fastmath=_FM, inline="always")
def _hq(quad, fx, fy, mx, my):
    """Bilinear height at cell coordinates (fx, fy) from the quad table; unsigned
    indices (no negative-index wrap-around code), wrap-around by masks."""
    fi = math.floor(fx)
    fj = math.floor(fy)
    wx = fx - fi
    wy = fy - fj
    q = quad[np.uint64(fj) & my, np.uint64(fi) & mx]
    a = q[0] + wx * (q[1] - q[0])
    b = q[2] + wx * (q[3] - q[2])
    return a + wy * (b - a)


@njit(cache=True, fastmath=_FM, inline="always")
def _lam(a2t):
    return 0.5 * (-1.0 + math.sqrt(1.0 + a2t))


@njit(cache=True, parallel=True, fastmath=_FM)
def shade_frame_fast(quad, tab, horp, flags, dx, dy, hmin, hmax, X, Y, WI, WO, prm, maxsteps, out):
    """One image out (H, W, 3) for per-texel unit vectors WI, WO (H, W, 3)
    (see :func:`btfscan.materials._kernels.shade_frame`, the reference); tables
    from :func:`build_fast_tables`."""
    H = Y.shape[0]
    W = X.shape[0]
    ny, nx = quad.shape[0], quad.shape[1]
    mxm = np.uint64(nx - 1)
    mym = np.uint64(ny - 1)
    one = np.uint64(1)
    na = (horp.shape[2] - 2) // 2
    idx = 1.0 / dx
    idy = 1.0 / dy
    hr = hmax - hmin
    flat = hr <= 1e-9
    istep = 1.0 / (1.5 * min(dx, dy))
    ks1_on = flags[0]
    ks2_on = flags[1]
    gs_on = flags[2]
    sigma = prm[0]
    isoft = 1.0 / (2.0 * prm[1])
    isoftb = 1.0 / (2.0 * prm[2])
    soft2 = prm[1] * prm[1]
    softb2 = prm[2] * prm[2]
    ga2 = prm[3] * prm[3]
    abins = na / (2.0 * math.pi)
    dzs = np.empty(maxsteps + 1)  # step heights hr/n
    dzs[0] = hr
    for k in range(1, maxsteps + 1):
        dzs[k] = hr / k
    for r in prange(H):
        t = np.empty(KT, np.float32)
        hacc = np.empty(4, np.float32)
        QX = np.empty(W)
        QY = np.empty(W)
        py = Y[r]
        # pass 1: visible points (masking / parallax). The march has data-dependent
        # exits; kept apart from the shading, whose texels then overlap in the pipeline.
        for c in range(W):
            px = X[c]
            ax = px * idx
            ay = py * idy
            if flat:
                QX[c] = ax
                QY[c] = ay
                continue
            vx, vy, vz = WO[r, c, 0], WO[r, c, 1], WO[r, c, 2]
            # slopes of the ray: scale-free, so v needs no normalisation unless its
            # z-component has to be clamped (|v| ≥ 0.02 above the surface)
            v2 = vx * vx + vy * vy + vz * vz
            if vz > 0.0 and vz * vz >= 0.0004 * v2:
                ivz = 1.0 / vz
            else:  # as the reference: normalised vz clamped to 0.02
                ivz = 50.0 / math.sqrt(v2)
            sx = vx * ivz
            sy = vy * ivz
            n = int(hr * math.sqrt(sx * sx + sy * sy) * istep) + 2
            if n > maxsteps:
                n = maxsteps
            dz = dzs[n]
            # cell coordinates of the ray at height z: (ax + z·bx, ay + z·by)
            bx = sx * idx
            by = sy * idy
            qx = ax + hmin * bx
            qy = ay + hmin * by
            zp = hmax
            fp = 0.0
            if n <= _BRANCHLESS_STEPS:
                # short march: all n steps without an exit and selects instead of
                # branches (no mispredictions; the same first hit and secants)
                fp = max(hmax - _hq(quad, ax + hmax * bx, ay + hmax * by, mxm, mym), 0.0)
                found = False
                zh = hmin
                fh = -1.0
                zq = hmin
                fq = 1.0
                for k in range(1, n + 1):
                    z = hmax - k * dz
                    f = z - _hq(quad, ax + z * bx, ay + z * by, mxm, mym)
                    hit = (f <= 0.0) & (not found)
                    zh = z if hit else zh
                    fh = f if hit else fh
                    zq = zp if hit else zq
                    fq = fp if hit else fq
                    found = found | hit
                    zp = z
                    fp = f
                zm = zq + (zh - zq) * fq / (fq - fh + 1e-30)
                fm = zm - _hq(quad, ax + zm * bx, ay + zm * by, mxm, mym)
                # second secant on the side of zm that still brackets the hit
                above = fm > 0.0
                z0 = zm if above else zq
                z1 = zh if above else zm
                g0 = fm if above else fq
                g1 = fh if above else fm
                zr = z0 + (z1 - z0) * g0 / (g0 - g1 + 1e-30)
                zr = zr if found else hmin
                QX[c] = ax + zr * bx
                QY[c] = ay + zr * by
                continue
            for k in range(1, n + 1):
                z = hmax - k * dz
                f = z - _hq(quad, ax + z * bx, ay + z * by, mxm, mym)
                if f <= 0.0:
                    if k == 1:  # f at the top of the march, only needed for this secant
                        fp = max(hmax - _hq(quad, ax + hmax * bx, ay + hmax * by, mxm, mym), 0.0)
                    # bracketed between zp (above) and z (below): one secant refinement
                    zm = zp + (z - zp) * fp / (fp - f + 1e-30)
                    fm = zm - _hq(quad, ax + zm * bx, ay + zm * by, mxm, mym)
                    if fm > 0.0:
                        zm = zm + (z - zm) * fm / (fm - f + 1e-30)
                    else:
                        zm = zp + (zm - zp) * fp / (fp - fm + 1e-30)
                    qx = ax + zm * bx
                    qy = ay + zm * by
                    break
                zp = z
                fp = f
            QX[c] = qx
            QY[c] = qy
        # pass 2: attributes, horizon and shading at the visible points
        for c in range(W):
            # unit vectors (the documented input) are used as they are
            lx, ly, lz = WI[r, c, 0], WI[r, c, 1], WI[r, c, 2]
            l2 = lx * lx + ly * ly + lz * lz
            if abs(l2 - 1.0) > 1e-12:
                ln = 1.0 / math.sqrt(l2)
                lx *= ln
                ly *= ln
                lz *= ln
            vx, vy, vz = WO[r, c, 0], WO[r, c, 1], WO[r, c, 2]
            v2 = vx * vx + vy * vy + vz * vz
            if abs(v2 - 1.0) > 1e-12:
                vn = 1.0 / math.sqrt(v2)
                vx *= vn
                vy *= vn
                vz *= vn
            if lz <= 0.0 or vz <= 0.0:
                out[r, c, 0] = 0.0
                out[r, c, 1] = 0.0
                out[r, c, 2] = 0.0
                continue
            qx = QX[c]
            qy = QY[c]
            # ---- attributes at the visible point (cell coordinates qx, qy)
            fi = math.floor(qx)
            fj = math.floor(qy)
            wx = qx - fi
            wy = qy - fj
            ui = np.uint64(fi)
            uj = np.uint64(fj)
            i0 = ui & mxm
            i1 = (ui + one) & mxm
            j0 = uj & mym
            j1 = (uj + one) & mym
            w00 = (1.0 - wx) * (1.0 - wy)
            w01 = wx * (1.0 - wy)
            w10 = (1.0 - wx) * wy
            w11 = wx * wy
            # all KT channels in float32: fixed-length contiguous loops (SIMD over channels)
            a00 = np.float32(w00)
            a01 = np.float32(w01)
            a10 = np.float32(w10)
            a11 = np.float32(w11)
            r00 = tab[j0, i0]
            r01 = tab[j0, i1]
            r10 = tab[j1, i0]
            r11 = tab[j1, i1]
            for k in range(KT):
                t[k] = a00 * r00[k] + a01 * r01[k] + a10 * r10[k] + a11 * r11[k]
            # ---- horizon codes along the light azimuth: bins a0, a0 + 1, (sharp, blurred)
            a = fast_atan2(ly, lx) * abins
            fa = math.floor(a)
            wa = a - fa
            a0 = int(fa) & (na - 1)  # na is a power of two
            o = np.uint64(2 * a0)
            h00 = horp[j0, i0]
            h01 = horp[j0, i1]
            h10 = horp[j1, i0]
            h11 = horp[j1, i1]
            for k in range(4):
                ok = o + np.uint64(k)
                hacc[k] = a00 * h00[ok] + a01 * h01[ok] + a10 * h10[ok] + a11 * h11[ok]
            wb = 1.0 - wa
            s0 = wb * hacc[0] + wa * hacc[2]
            s1 = wb * hacc[1] + wa * hacc[3]
            if s0 > 0.99998:
                s0 = 0.99998
            if s1 > 0.99998:
                s1 = 0.99998
            # horizon tangent τ = t/(1 − t): the signed distance of the light above the
            # horizon, (lz − r·τ)/√(1 + τ²) = (lz(1 − t) − r·t)/√((1 − t)² + t²), through a
            # soft step of half-width soft; saturated (0 or 1, most texels) without √ or ÷
            rl = math.sqrt(lx * lx + ly * ly)
            u0 = 1.0 - s0
            e0 = lz * u0 - rl * s0
            q0 = u0 * u0 + s0 * s0
            if e0 * e0 >= soft2 * q0:
                s = 1.0 if e0 > 0.0 else 0.0
            else:
                s = min(max(0.5 + e0 / math.sqrt(q0) * isoft, 0.0), 1.0)
            u1 = 1.0 - s1
            e1 = lz * u1 - rl * s1
            q1 = u1 * u1 + s1 * s1
            if e1 * e1 >= softb2 * q1:
                sb = 1.0 if e1 > 0.0 else 0.0
            else:
                sb = min(max(0.5 + e1 / math.sqrt(q1) * isoftb, 0.0), 1.0)
            # ---- shading (as _kernels._radiance)
            nxv = t[K.T_N]
            nyv = t[K.T_N + 1]
            nzv = t[K.T_N + 2]
            nn = math.sqrt(nxv * nxv + nyv * nyv + nzv * nzv)
            if nn < 1e-12:
                nxv, nyv, nzv, nn = 0.0, 0.0, 1.0, 1.0
            inn = 1.0 / nn
            nxv *= inn
            nyv *= inn
            nzv *= inn
            nl = lx * nxv + ly * nyv + lz * nzv
            cd = (1.0 - sigma) * s * max(nl, 0.0) + t[K.T_CAV] * lz
            nbl = lx * t[K.T_NBL] + ly * t[K.T_NBL + 1] + lz * t[K.T_NBL + 2]
            cb = sigma * sb * max(nbl, 0.0)
            spec = 0.0
            if s > 0.0 and nl > 0.0:
                nv = vx * nxv + vy * nyv + vz * nzv
                hx = lx + vx
                hy = ly + vy
                hz = lz + vz
                ihn = 1.0 / math.sqrt(hx * hx + hy * hy + hz * hz)
                hx *= ihn
                hy *= ihn
                hz *= ihn
                if nv > 1e-4:
                    hN = hx * nxv + hy * nyv + hz * nzv
                    if hN > 0.0:
                        # GGX lobes with Smith G, rearranged to one division each:
                        # Λ(w) = (S_w/(w·n) − 1)/2 with S_w = √((w·n)² + X_w), so
                        # 1 + Λl + Λv = (nv·Sl + nl·Sv)/(2·nl·nv) and
                        # ks·π·D·G/(4 nv) = ks·π·D·nl/(2·(nv·Sl + nl·Sv))
                        ks1 = t[K.T_KS1]
                        if ks1_on and ks1 > 0.0:
                            at = max(t[K.T_AT], 1e-3)
                            ab = max(t[K.T_AB], 1e-3)
                            # tangent azimuth ψ from (cos 2ψ, sin 2ψ): (r + c, s) ∥ (s, r − c)
                            # ∥ (cos ψ, sin ψ) up to sign and length (the lobe depends on
                            # squares only; the length is divided out below)
                            c2 = t[K.T_PSI2]
                            s2 = t[K.T_PSI2 + 1]
                            r2 = math.sqrt(c2 * c2 + s2 * s2)
                            if r2 < 1e-9:
                                c2, s2, r2 = 1.0, 0.0, 1.0
                            if c2 >= 0.0:
                                tx = r2 + c2
                                ty = s2
                            else:
                                tx = s2
                                ty = r2 - c2
                            dd = tx * nxv + ty * nyv
                            tx -= dd * nxv
                            ty -= dd * nyv
                            tz = -dd * nzv
                            tn2 = tx * tx + ty * ty + tz * tz
                            if tn2 < 1e-18 * r2 * r2:  # tangent along the normal
                                tx, ty, tz = nzv, 0.0, -nxv
                                tn2 = tx * tx + tz * tz + 1e-30
                            # b = n × t has the length of t (t ⟂ n, |n| = 1)
                            bx_ = nyv * tz - nzv * ty
                            by_ = nzv * tx - nxv * tz
                            bz_ = nxv * ty - nyv * tx
                            at2 = at * at
                            ab2 = ab * ab
                            ht = hx * tx + hy * ty + hz * tz
                            hb = hx * bx_ + hy * by_ + hz * bz_
                            lt = lx * tx + ly * ty + lz * tz
                            lb = lx * bx_ + ly * by_ + lz * bz_
                            vt = vx * tx + vy * ty + vz * tz
                            vb = vx * bx_ + vy * by_ + vz * bz_
                            # q·at²·ab²·tn² = ht²·ab² + hb²·at² + hN²·at²·ab²·tn²
                            hh = hN * hN * at2 * ab2
                            qq = ht * ht * ab2 + hb * hb * at2 + hh * tn2
                            sl = math.sqrt(nl * nl * tn2 + at2 * lt * lt + ab2 * lb * lb)  # Sl·tn
                            sv = math.sqrt(nv * nv * tn2 + at2 * vt * vt + ab2 * vb * vb)  # Sv·tn
                            # π·D = 1/(at·ab·q²) = at³·ab³·tn⁴/qq²; nv·Sl + nl·Sv = (nv·sl + nl·sv)/tn
                            tn = math.sqrt(tn2)
                            pdq = at2 * ab2 * at * ab * tn2 * tn2  # π·D·qq²
                            if nl <= 1e-6:
                                spec += ks1 * pdq / (qq * qq * (1.0 + 1e6 + 0.5 * (sv / (nv * tn) - 1.0)) * 4.0 * nv)
                            else:
                                spec += ks1 * pdq * tn * nl / (2.0 * qq * qq * (nv * sl + nl * sv))
                        ks2 = t[K.T_KS2]
                        if ks2_on and ks2 > 0.0:
                            a2 = max(t[K.T_A2], 1e-3)
                            aa = a2 * a2
                            qa = (1.0 - hN * hN) + hN * hN * aa  # q·α²
                            sl = math.sqrt(nl * nl + aa * (1.0 - nl * nl))
                            sv = math.sqrt(nv * nv + aa * (1.0 - nv * nv))
                            # π·D = 1/(α²q²) = α²/qa²
                            if nl <= 1e-6:
                                spec += ks2 * aa / (qa * qa * (1.0 + 1e6 + 0.5 * (sv / nv - 1.0)) * 4.0 * nv)
                            else:
                                spec += ks2 * aa * nl / (2.0 * qa * qa * (nv * sl + nl * sv))
                if gs_on:
                    gs = t[K.T_GS]
                    if gs > 0.0:
                        gx = t[K.T_GN]
                        gy = t[K.T_GN + 1]
                        gz = t[K.T_GN + 2]
                        gn = math.sqrt(gx * gx + gy * gy + gz * gz)
                        if gn < 1e-12:
                            gx, gy, gz, gn = nxv, nyv, nzv, 1.0
                        ign = 1.0 / gn
                        gx *= ign
                        gy *= ign
                        gz *= ign
                        gl = lx * gx + ly * gy + lz * gz
                        gv = vx * gx + vy * gy + vz * gz
                        if gl > 0.0 and gv > 1e-4:
                            hg = hx * gx + hy * gy + hz * gz
                            if hg > 0.0:
                                qg = (1.0 - hg * hg) + hg * hg * ga2  # q·α²; π·D = α²/qg²
                                spec += gs * ga2 / (qg * qg * 4.0 * gv)
            spec *= s
            out[r, c, 0] = t[K.T_ALB] * cd + t[K.T_ABL] * cb + spec
            out[r, c, 1] = t[K.T_ALB + 1] * cd + t[K.T_ABL + 1] * cb + spec
            out[r, c, 2] = t[K.T_ALB + 2] * cd + t[K.T_ABL + 2] * cb + spec

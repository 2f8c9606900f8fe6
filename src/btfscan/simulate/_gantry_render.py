"""Frame rendering of the virtual gantry (numba kernel + per-frame textures).

Per frame, the material is shaded in the sample plane (``Material.shade_frame`` with per-texel
light and view vectors of the point light and the camera at finite distance, border shadow and
LED falloff), the board's shading (white/chart Lambertian, black material from the UTIA table)
is computed on a coarse grid, and one fused kernel maps every pixel (distorted -> normalised
camera coordinates -> board plane / sample plane by homographies, with the border occluding the
sample and antialiased border edges) and applies the camera colour matrix. Motion blur sums k
sub-pose images (warps of the first, by doubling: log2 k warps); one more pass applies exposure,
sensor noise (counter-based generator, fresh per frame) and the tone curve to 8 bits.

Speed (720p, CPU ms per frame on the shared 2-core machine, see benchmarks/bench_simulate.py):
float32 rays and a 16-bit board texture halve the pixel kernel's memory traffic; per-texel
sample geometry, texture blending, noise + tone curve and RGB -> YCbCr 4:2:0 for the encoder are
single numba passes.
"""

from __future__ import annotations

import math

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

from btfscan.io._capture import load_chart
from btfscan.io._utia_brdf import UtiaBrdf
from btfscan.simulate._gantry_scene import (
    Scene,
    SliceTruth,
    camera_pose,
    irradiance,
    light_position,
    phi_v_at,
    plane_homographies,
)

LUT_SIZE = 65536
EDGE_BAND_MM = 0.6


# --------------------------------------------------------------------------------------------
# tone curves
# --------------------------------------------------------------------------------------------
def encode_response(v: NDArray, response: str) -> NDArray:
    v = np.clip(np.asarray(v, np.float64), 0.0, 1.0)
    if response == "srgb":
        return np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(v, 1 / 2.4) - 0.055)
    if response == "gamma2.2":
        return np.power(v, 1 / 2.2)
    return v


def decode_response(e: NDArray, response: str) -> NDArray:
    """Inverse of :func:`encode_response` for values in [0, 1]."""
    e = np.clip(np.asarray(e, np.float64), 0.0, 1.0)
    if response == "srgb":
        return np.where(e <= 0.04045, e / 12.92, np.power((e + 0.055) / 1.055, 2.4))
    if response == "gamma2.2":
        return np.power(e, 2.2)
    return e


def response_lut(response: str) -> NDArray[np.uint8]:
    x = (np.arange(LUT_SIZE) + 0.0) / (LUT_SIZE - 1)
    return np.clip(np.floor(255.0 * encode_response(x, response) + 0.5), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# the fused pixel kernel
# --------------------------------------------------------------------------------------------
@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _taps(T, u, v):
    """Clamped bilinear taps of T (h, w, c) at continuous index (u: column, v: row)."""
    h, w = T.shape[0], T.shape[1]
    u = min(max(u, 0.0), w - 1.001)
    v = min(max(v, 0.0), h - 1.001)
    i0 = int(u)
    j0 = int(v)
    return i0, j0, u - i0, v - j0


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _lerp3(T, u, v):
    i0, j0, fu, fv = _taps(T, u, v)
    w00 = (1 - fu) * (1 - fv)
    w01 = fu * (1 - fv)
    w10 = (1 - fu) * fv
    w11 = fu * fv
    r = w00 * T[j0, i0, 0] + w01 * T[j0, i0 + 1, 0] + w10 * T[j0 + 1, i0, 0] + w11 * T[j0 + 1, i0 + 1, 0]
    g = w00 * T[j0, i0, 1] + w01 * T[j0, i0 + 1, 1] + w10 * T[j0 + 1, i0, 1] + w11 * T[j0 + 1, i0 + 1, 1]
    b = w00 * T[j0, i0, 2] + w01 * T[j0, i0 + 1, 2] + w10 * T[j0 + 1, i0, 2] + w11 * T[j0 + 1, i0 + 1, 2]
    return r, g, b


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _lerp4(T, u, v):
    i0, j0, fu, fv = _taps(T, u, v)
    w00 = (1 - fu) * (1 - fv)
    w01 = fu * (1 - fv)
    w10 = (1 - fu) * fv
    w11 = fu * fv
    a = w00 * T[j0, i0, 0] + w01 * T[j0, i0 + 1, 0] + w10 * T[j0 + 1, i0, 0] + w11 * T[j0 + 1, i0 + 1, 0]
    b = w00 * T[j0, i0, 1] + w01 * T[j0, i0 + 1, 1] + w10 * T[j0 + 1, i0, 1] + w11 * T[j0 + 1, i0 + 1, 1]
    c = w00 * T[j0, i0, 2] + w01 * T[j0, i0 + 1, 2] + w10 * T[j0 + 1, i0, 2] + w11 * T[j0 + 1, i0 + 1, 2]
    d = w00 * T[j0, i0, 3] + w01 * T[j0, i0 + 1, 3] + w10 * T[j0 + 1, i0, 3] + w11 * T[j0 + 1, i0 + 1, 3]
    return a, b, c, d


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _board_value(bx, by, alb, b_half, b_p, base_alb, S4, g_half, g_p):
    """Radiance of the board at (bx, by): albedo x Lambert shading + black fraction x black shading.

    alb: the board texture in 16-bit fixed point (value x 65535; half the memory traffic)."""
    sl, s1, s2, s3 = _lerp4(S4, (bx + g_half) / g_p, (g_half - by) / g_p)
    if abs(bx) < b_half and abs(by) < b_half:
        ar, ag, ab, bf = _lerp4(alb, (bx + b_half) / b_p - 0.5, (b_half - by) / b_p - 0.5)
        q = 1.0 / 65535.0
        sl *= q
        bf *= q
        return ar * sl + bf * s1, ag * sl + bf * s2, ab * sl + bf * s3
    return base_alb[0] * sl, base_alb[1] * sl, base_alb[2] * sl


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _hom(Hm, xn, yn):
    iw = 1.0 / (Hm[2, 0] * xn + Hm[2, 1] * yn + Hm[2, 2])
    return (Hm[0, 0] * xn + Hm[0, 1] * yn + Hm[0, 2]) * iw, (Hm[1, 0] * xn + Hm[1, 1] * yn + Hm[1, 2]) * iw


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def render_linear(XN, YN, Hb, Hs, half_open, alb, b_half, b_p, base_alb, S4, g_half, g_p,
                  TEX, s_half, s_p, colour, out):
    """Linear camera RGB (H, W, 3) float32 of one pose (no blur, exposure, noise or coding).

    Each pixel's ray (normalised undistorted coordinates XN, YN) meets the board plane through the
    homography Hb and the sample plane through Hs; inside the border's opening the camera sees the
    sample (texture TEX in the material frame), elsewhere the board. The opening's edge is
    antialiased by the pixel's coverage (signed distance over the pixel footprint)."""
    H, W = XN.shape
    band = EDGE_BAND_MM
    TS = 16  # tiles keep the texture fetches of neighbouring pixels in cache (16: fastest measured)
    for ty in range(0, H, TS):
        for tx in range(0, W, TS):
            for y in range(ty, min(ty + TS, H)):
                for x in range(tx, min(tx + TS, W)):
                    xn = XN[y, x]
                    yn = YN[y, x]
                    bx, by = _hom(Hb, xn, yn)
                    d = half_open - max(abs(bx), abs(by))
                    if d > -band:
                        sx, sy = _hom(Hs, xn, yn)
                        r, g, b = _lerp3(TEX, (sx + s_half) / s_p - 0.5, (s_half - sy) / s_p - 0.5)
                        if d < band:
                            x2 = x + 1 if x + 1 < W else x - 1
                            y2 = y + 1 if y + 1 < H else y - 1
                            ax, ay = _hom(Hb, XN[y, x2], YN[y, x2])
                            cx_, cy_ = _hom(Hb, XN[y2, x], YN[y2, x])
                            if abs(bx) >= abs(by):
                                fp = abs(ax - bx) + abs(cx_ - bx)
                            else:
                                fp = abs(ay - by) + abs(cy_ - by)
                            al = min(max(0.5 + d / max(fp, 1e-9), 0.0), 1.0)
                            r2, g2, b2 = _board_value(bx, by, alb, b_half, b_p, base_alb, S4, g_half, g_p)
                            r = al * r + (1 - al) * r2
                            g = al * g + (1 - al) * g2
                            b = al * b + (1 - al) * b2
                    else:
                        r, g, b = _board_value(bx, by, alb, b_half, b_p, base_alb, S4, g_half, g_p)
                    out[y, x, 0] = colour[0, 0] * r + colour[0, 1] * g + colour[0, 2] * b
                    out[y, x, 1] = colour[1, 0] * r + colour[1, 1] * g + colour[1, 2] * b
                    out[y, x, 2] = colour[2, 0] * r + colour[2, 1] * g + colour[2, 2] * b


_U64_1 = np.uint64(0x9E3779B97F4A7C15)
_U64_2 = np.uint64(0xBF58476D1CE4E5B9)
_U64_3 = np.uint64(0x94D049BB133111EB)


@numba.njit(cache=True, inline="always")
def _mix64(z):
    """splitmix64 finaliser: a counter-based generator (independent streams per key and counter)."""
    z = (z ^ (z >> np.uint64(30))) * _U64_2
    z = (z ^ (z >> np.uint64(27))) * _U64_3
    return z ^ (z >> np.uint64(31))


_M32 = np.uint64(0xFFFFFFFF)


@numba.njit(cache=True, fastmath=True, inline="always")
def _h32(x):
    """lowbias32 integer hash (a bijection of 32-bit words, good avalanche); x: uint64 < 2^32
    (numba widens 32-bit integer arithmetic to 64 bits, hence the masks)."""
    x ^= x >> np.uint64(16)
    x = (x * np.uint64(0x7FEB352D)) & _M32
    x ^= x >> np.uint64(15)
    x = (x * np.uint64(0x846CA68B)) & _M32
    x ^= x >> np.uint64(16)
    return x


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def finish_frame(lin, exposure, key, shot, read, lut, out, meter_step):
    """One pass from the linear (blurred) frame to 8 bits: exposure, sensor noise
    (σ² = shot·e + read², drawn fresh per pixel, channel and ``key``), clipping and the tone
    curve. Returns the camera's meter reading: centre-weighted mean luminance of the exposed
    (clipped, noise-free) frame.

    The noise is a counter-based generator: two 32-bit hashes of (value index, key) give four
    16-bit uniforms whose sum (Irwin-Hall), rescaled, is a unit-variance normal deviate (exact
    mean and variance, tails cut at ±3.46σ); the same key gives the same noise, another key
    independent noise. Integer hashing of a whole row vectorises (SIMD), unlike a noise bank."""
    H, W = lin.shape[0], lin.shape[1]
    n = W * 3
    buf = np.empty(n, np.float32)
    r2 = np.float32(read * read)
    shot32 = np.float32(shot)
    ex = np.float32(exposure)
    noisy = shot > 0.0 or read > 0.0
    scale = np.float32(LUT_SIZE - 1)
    uk = _mix64(np.uint64(key))
    k1 = uk & _M32
    k2 = uk >> np.uint64(32)
    m16 = np.uint64(0xFFFF)
    s16 = np.uint64(16)
    inv = np.float32(1.0 / 65536.0)
    off = np.float32(2.0 - 2.0 / 65536.0)  # mean of the sum of four uniforms on {0, .., 65535}/65536
    s3 = np.float32(1.7320508)  # 1 / sd of that sum
    zero = np.float32(0.0)
    one = np.float32(1.0)
    half = np.float32(0.5)
    lin2 = lin.reshape(H, n)
    out2 = out.reshape(H, n)
    for y in range(H):
        base = np.uint64(y * n)
        if noisy:
            for i in range(n):
                e = max(lin2[y, i] * ex, zero)
                c = base + np.uint64(i)
                h1 = _h32(c ^ k1)
                h2 = _h32(((c ^ k2) + np.uint64(0x9E3779B9)) & _M32)
                g = (np.float32(h1 & m16) + np.float32(h1 >> s16) + np.float32(h2 & m16)
                     + np.float32(h2 >> s16))
                v = e + math.sqrt(shot32 * e + r2) * ((g * inv - off) * s3)
                buf[i] = min(max(v, zero), one) * scale + half
        else:
            for i in range(n):
                buf[i] = min(max(lin2[y, i] * ex, zero), one) * scale + half
        for i in range(n):
            out2[y, i] = lut[int(buf[i])]
    msum = 0.0
    mw = 0.0
    cx = 0.5 * W
    cy = 0.5 * H
    sig2 = 2.0 * (0.3 * W) ** 2
    if meter_step > 0:
        for y in range(0, H, meter_step):
            for x in range(0, W, meter_step):
                wgt = math.exp(-((x - cx) ** 2 + (y - cy) ** 2) / sig2)
                lum = (0.2126 * min(max(lin[y, x, 0] * exposure, 0.0), 1.0)
                       + 0.7152 * min(max(lin[y, x, 1] * exposure, 0.0), 1.0)
                       + 0.0722 * min(max(lin[y, x, 2] * exposure, 0.0), 1.0))
                msum += wgt * lum
                mw += wgt
    return msum / mw if mw > 0 else 0.0


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def rgb_to_yuvj420(img, out):
    """8-bit RGB (H, W, 3) to full-range (JPEG/JFIF) BT.601 YCbCr 4:2:0 planes, stacked as the
    (H·3/2, W) uint8 array of PyAV's ``yuvj420p`` (chroma: mean of each 2x2 block), which the
    M-JPEG encoder takes without a colour conversion of its own."""
    H, W = img.shape[0], img.shape[1]
    h2, w2 = H // 2, W // 2
    flat = out.reshape(-1)
    ou = H * W
    ov = ou + h2 * w2
    for y2 in range(h2):
        for x2 in range(w2):
            cb = np.float32(0.0)
            cr = np.float32(0.0)
            for dy in range(2):
                y = 2 * y2 + dy
                for dx in range(2):
                    x = 2 * x2 + dx
                    r = np.float32(img[y, x, 0])
                    g = np.float32(img[y, x, 1])
                    b = np.float32(img[y, x, 2])
                    flat[y * W + x] = np.uint8(np.float32(0.299) * r + np.float32(0.587) * g
                                               + np.float32(0.114) * b + np.float32(0.5))
                    cb += np.float32(-0.168736) * r - np.float32(0.331264) * g + np.float32(0.5) * b
                    cr += np.float32(0.5) * r - np.float32(0.418688) * g - np.float32(0.081312) * b
            iu = y2 * w2 + x2
            flat[ou + iu] = np.uint8(min(max(np.float32(0.25) * cb + np.float32(128.5), np.float32(0.0)), np.float32(255.0)))
            flat[ov + iu] = np.uint8(min(max(np.float32(0.25) * cr + np.float32(128.5), np.float32(0.0)), np.float32(255.0)))


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def sample_geometry(P, C, L, R, axis, led_pow, inv_half2, half_open, s_p, WI, WO, F):
    """Per texel of the sample (points P (n, n, 3), board frame): unit light and view vectors in
    the sample frame (rows of R are not used: wi_s = wi @ R), and F = irradiance × border shadow."""
    n0, n1 = P.shape[0], P.shape[1]
    ln2 = math.log(2.0)
    for i in range(n0):
        for j in range(n1):
            px, py, pz = P[i, j, 0], P[i, j, 1], P[i, j, 2]
            lx, ly, lz = L[0] - px, L[1] - py, L[2] - pz
            r2 = lx * lx + ly * ly + lz * lz
            rn = math.sqrt(r2)
            lx, ly, lz = lx / rn, ly / rn, lz / rn
            vx, vy, vz = C[0] - px, C[1] - py, C[2] - pz
            vn = math.sqrt(vx * vx + vy * vy + vz * vz)
            vx, vy, vz = vx / vn, vy / vn, vz / vn
            for a in range(3):
                WI[i, j, a] = lx * R[0, a] + ly * R[1, a] + lz * R[2, a]
                WO[i, j, a] = vx * R[0, a] + vy * R[1, a] + vz * R[2, a]
            # LED falloff (irradiance(), 1 at the origin): |L|² g(ψ) / r², ψ off the LED axis
            cospsi = min(max(-(lx * axis[0] + ly * axis[1] + lz * axis[2]), -1.0), 1.0)
            psi = math.degrees(math.acos(cospsi))
            E = led_pow * math.exp(-ln2 * psi * psi * inv_half2) / r2
            # border shadow: the ray to the LED leaves the board plane z = 0 outside the opening
            t0 = -pz / (L[2] - pz)
            qx = px + t0 * (L[0] - px)
            qy = py + t0 * (L[1] - py)
            m = max(abs(qx), abs(qy))
            sh = min(max(0.5 + (half_open - m) / s_p, 0.0), 1.0)
            F[i, j] = E * sh


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def lerp_textures(Ta, Tb, a, out):
    """out = Ta + a (Tb - Ta) (float32, in one pass)."""
    fa = np.float32(a)
    Ta1 = Ta.reshape(-1)
    Tb1 = Tb.reshape(-1)
    o1 = out.reshape(-1)
    for i in range(Ta1.shape[0]):
        o1[i] = Ta1[i] + fa * (Tb1[i] - Ta1[i])


# --------------------------------------------------------------------------------------------
# static and per-frame textures
# --------------------------------------------------------------------------------------------
def undistorted_grid(K: NDArray, dist: NDArray, width: int, height: int) -> tuple[NDArray, NDArray]:
    """Normalised undistorted camera coordinates of every pixel centre: XN, YN (H, W) float64."""
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pts = np.stack([xs.ravel(), ys.ravel()], -1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, K, dist).reshape(height, width, 2)
    x, y = und[..., 0].copy(), und[..., 1].copy()
    # refine to the exact inverse of the OpenCV model (fixed-point steps on the pixel residual)
    xd = (xs - K[0, 2]) / K[0, 0]
    yd = (ys - K[1, 2]) / K[1, 1]
    for _ in range(20):
        fx, fy = distort_normalised(x, y, dist)
        rx, ry = fx - xd, fy - yd
        x -= rx
        y -= ry
        if max(np.abs(rx).max(), np.abs(ry).max()) * K[0, 0] < 1e-7:
            break
    return np.ascontiguousarray(x), np.ascontiguousarray(y)


def distort_normalised(x: NDArray, y: NDArray, dist: NDArray) -> tuple[NDArray, NDArray]:
    """OpenCV's radial/tangential model (k1, k2, p1, p2, k3) on normalised coordinates."""
    k1, k2, p1, p2, k3 = (list(np.ravel(dist)) + [0.0] * 5)[:5]
    r2 = x * x + y * y
    rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def board_textures(scene: Scene, pitch_mm: float) -> tuple[NDArray, float]:
    """Static board texture (h, w, 4): albedo RGB and black-material fraction; its half-size (mm).

    Area-averaged over 3x3 sub-samples per texel; the opening is white (the border's colour), so
    that antialiased border edges blend sample and white."""
    rig, s = scene.rig, scene.settings
    b = rig.board
    half = b.black_outer_mm + 2.0
    n = int(math.ceil(2 * half / pitch_mm))
    half = n * pitch_mm / 2
    ss = 3
    alb = np.zeros((n, n, 3), np.float32)
    blk = np.zeros((n, n, 1), np.float32)
    chart = load_chart()
    centres = chart.patch_centers_mm(rig.chart)
    hp = rig.chart.patch_mm / 2
    for oy in range(ss):
        for ox in range(ss):
            x = -half + (np.arange(n) + (ox + 0.5) / ss) * pitch_mm
            y = half - (np.arange(n) + (oy + 0.5) / ss) * pitch_mm
            X, Y = np.meshgrid(x, y)
            m = np.maximum(np.abs(X), np.abs(Y))
            white = m <= b.border_outer_mm
            black = (m > b.border_outer_mm) & (m <= b.black_outer_mm)
            base = m > b.black_outer_mm
            dot = np.hypot(X - b.dot_center_mm[0], Y - b.dot_center_mm[1]) <= b.dot_diameter_mm / 2
            a = np.zeros((n, n, 3), np.float32)
            a[white | dot] = s.white_albedo
            a[base] = s.base_albedo
            black &= ~dot
            for (cxm, cym), rgb in zip(centres, chart.rgb):
                ix = np.nonzero(np.abs(x - cxm) <= hp)[0]
                iy = np.nonzero(np.abs(y - cym) <= hp)[0]
                if ix.size and iy.size:
                    a[iy[0]:iy[-1] + 1, ix[0]:ix[-1] + 1] = rgb
                    black[iy[0]:iy[-1] + 1, ix[0]:ix[-1] + 1] = False
            alb += a / ss**2
            blk[..., 0] += black / ss**2
    return np.ascontiguousarray(np.concatenate([alb, blk], axis=-1)), half


class SliceRenderer:
    """Renders the frames of one slice; keeps per-slice state (textures, exposure)."""

    def __init__(self, scene: Scene, material, black: UtiaBrdf, *, grid=None, board=None):
        self.scene = scene
        s = scene.settings
        self.material = material
        self.black = black
        W, H = s.resolution
        self.W, self.H = W, H
        XN, YN = grid if grid is not None else undistorted_grid(scene.K, scene.dist, W, H)
        # float32 rays: half the memory traffic of the pixel kernel (1e-4 px of precision)
        self.XN = np.ascontiguousarray(XN, dtype=np.float32)
        self.YN = np.ascontiguousarray(YN, dtype=np.float32)
        px_per_mm = s.focal_px / s.camera_distance_mm
        if board is None:
            board = board_textures(scene, min(0.75 / px_per_mm, 0.25))
        self.alb, self.b_half = board
        self.b_p = 2 * self.b_half / self.alb.shape[1]
        self.alb16 = np.ascontiguousarray(np.round(np.clip(self.alb, 0, 1) * 65535.0).astype(np.uint16))
        self.base_alb = np.full(3, s.base_albedo)
        # sample texture grid (material frame), about one camera pixel per texel
        self.s_p = float(s.render_pitch_mm or max(0.0747, min(1.0 / px_per_mm, 1.0)))
        rig = scene.rig
        half_s = rig.board.sample_size_mm / 2 + s.sample_margin_mm
        n = int(math.ceil(2 * half_s / self.s_p))
        self.s_n = n
        self.s_half = n * self.s_p / 2
        self.X, self.Y = material.texel_centres((n, n), self.s_p, (0.0, 0.0))
        Xg, Yg = np.meshgrid(self.X, self.Y)
        R = scene.R_tilt
        self.P = np.ascontiguousarray(scene.origin_s + Xg[..., None] * R[:, 0] + Yg[..., None] * R[:, 1])  # board frame
        self._WI = np.empty((n, n, 3), np.float64)
        self._WO = np.empty((n, n, 3), np.float64)
        self._F = np.empty((n, n), np.float32)
        # coarse board shading grid
        self.g_half = 110.0
        self.g_p = 4.0
        gx = np.arange(-self.g_half, self.g_half + 1e-9, self.g_p)
        GX, GY = np.meshgrid(gx, gx[::-1])
        self.G = np.stack([GX, GY, np.zeros_like(GX)], -1)
        self.lut = response_lut(rig.camera.response)
        self.noise_seed = int(np.random.default_rng([s.seed, 99]).integers(0, 2**62))
        self.pad = 64  # range of the legacy ``noise_offset`` keys drawn per frame
        self.out_u8 = np.empty((H, W, 3), np.uint8)
        self.lin = np.empty((H, W, 3), np.float32)
        self.acc = np.empty((H, W, 3), np.float32)
        self.last_subframes = 1

    # -- per-frame pieces -----------------------------------------------------------------
    def sample_texture(self, C: NDArray, L: NDArray) -> NDArray[np.float32]:
        """Radiance of the sample in its own frame (n, n, 3) for camera centre C and LED L."""
        scene = self.scene
        P = self.P
        C = np.asarray(C, np.float64)
        L = np.asarray(L, np.float64)
        wi_s = self._WI
        wo_s = self._WO
        F = self._F
        axis = -L / np.linalg.norm(L)
        half = scene.settings.led_beam_deg / 2
        # per-texel light/view vectors in the sample frame, LED falloff (irradiance()) and the
        # border's shadow (the board plane z = 0 outside the opening), in one numba pass
        sample_geometry(P, C, L, scene.R_tilt, axis, float(L @ L), 1.0 / half**2,
                        scene.rig.board.sample_size_mm / 2, self.s_p, wi_s, wo_s, F)
        if hasattr(self.material, "shade_frame"):
            img = self.material.shade_frame(wi_s, wo_s, X=self.X, Y=self.Y)
        else:
            img = self.material.shade(wi_s[None], wo_s[None], size=(self.s_n, self.s_n), pitch_mm=self.s_p)[0]
        img *= F[..., None]
        return img

    def board_shading(self, C: NDArray, L: NDArray) -> NDArray:
        """(G, G, 4) on the coarse grid: Lambert factor E·cos θi and the black material's RGB radiance."""
        G = self.G
        wi = L - G
        wi /= np.linalg.norm(wi, axis=-1, keepdims=True)
        wo = C - G
        wo /= np.linalg.norm(wo, axis=-1, keepdims=True)
        E = irradiance(self.scene, L, G) * np.clip(wi[..., 2], 0, None)
        ti = np.degrees(np.arccos(np.clip(wi[..., 2], -1, 1)))
        tv = np.degrees(np.arccos(np.clip(wo[..., 2], -1, 1)))
        pi = np.degrees(np.arctan2(wi[..., 1], wi[..., 0]))
        pv = np.degrees(np.arctan2(wo[..., 1], wo[..., 0]))
        fb = self.black.evaluate(ti, pi, tv, pv) * np.pi
        return np.ascontiguousarray(np.concatenate([E[..., None], fb * E[..., None]], -1), dtype=np.float32)

    def pose(self, sl: SliceTruth, frame: int):
        """Mid-exposure camera pose and LED position of a frame: (R, t, C, L)."""
        t_mid = frame / self.scene.settings.fps
        R, t, C = camera_pose(self.scene, sl, t_mid, frame)
        return R, t, C, light_position(self.scene, sl, t_mid)

    def render_lin(self, sl: SliceTruth, frame: int, tex: NDArray, *, shutter: float, C_L=None) -> NDArray:
        """Linear camera RGB of a frame (float32 (H, W, 3), a reused buffer), motion blur included."""
        lin, k = self._render_blurred(sl, frame, tex, shutter=shutter, C_L=C_L)
        if k > 1:
            np.multiply(lin, np.float32(1.0 / k), out=lin)
        return lin

    def _render_blurred(self, sl: SliceTruth, frame: int, tex: NDArray, *, shutter: float, C_L=None):
        """(S, k): the sum S of the k sub-pose images over the exposure (self.lin) and k.

        Motion blur: the frame is the mean of k images at equally spaced times over the shutter
        time (sub-poses at most 2 px apart at the black ring; k a power of two). The first is
        rendered by the pixel kernel; the others are board-plane warps of it (the arm's rotation
        about the board axis makes the map from sub-pose j to sub-pose 0 the j-th power of one
        map T_1, affine to < 0.01 px over the frame), summed by doubling: g <- g + g∘T_(2^i),
        i.e. log2(k) warps instead of k - 1."""
        R, t, C, L = self.pose(sl, frame)
        if C_L is not None:
            C, L = C_L
        S4 = self.board_shading(C, L)
        maps, k, R0, t0 = self._blur(sl, frame, shutter, R, t) if shutter > 0 else ([], 1, R, t)
        self.last_subframes = k
        Hb, Hs = plane_homographies(self.scene, R0, t0)
        render_linear(self.XN, self.YN, Hb, Hs, self.scene.rig.board.sample_size_mm / 2,
                      self.alb16, self.b_half, self.b_p, self.base_alb, S4, self.g_half, self.g_p,
                      tex, self.s_half, self.s_p, self.scene.colour, self.lin)
        for M in maps:  # self.lin(q) += self.lin(M q)
            cv2.warpAffine(self.lin, M, (self.W, self.H), dst=self.acc,
                           flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
            cv2.add(self.lin, self.acc, dst=self.lin)
        return self.lin, k

    def _blur(self, sl: SliceTruth, frame: int, shutter: float, R: NDArray, t: NDArray):
        """The blur's sub-poses: (maps, k, R0, t0): the affine maps T_(2^i) (pixel of sub-pose
        2^i -> pixel of sub-pose 0, i < log2 k), k and the pose of the first sub-pose."""
        s = self.scene.settings
        K = self.scene.K
        Kinv = np.linalg.inv(K)
        t_mid = frame / s.fps
        # blur extent at the outer corners of the black ring (what processing looks at), in px
        to_board = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))
        Ms = []
        for tj in (t_mid - shutter / 2, t_mid + shutter / 2):
            Rj, tvj, _ = camera_pose(self.scene, sl, tj, frame)
            Ms.append(K @ np.column_stack([Rj[:, 0], Rj[:, 1], tvj]) @ to_board @ Kinv)
        b = self.scene.rig.board.black_outer_mm
        X = np.array([[-b, -b, 1], [b, -b, 1], [b, b, 1], [-b, b, 1.0]]).T
        M0 = K @ np.column_stack([R[:, 0], R[:, 1], t])
        q = M0 @ X
        q = q / q[2]
        p0 = Ms[0] @ q
        p1 = Ms[1] @ q
        blur_px = float(np.max(np.hypot(*(p0[:2] / p0[2] - p1[:2] / p1[2]))))
        self.last_blur_px = blur_px
        if blur_px < 0.2:
            return [], 1, R, t
        k = 1
        while k < 16 and blur_px / k > 2.0:  # sub-poses at most 2 px apart at the black ring
            k *= 2
        k = max(k, 2)
        times = t_mid + shutter * ((np.arange(k) + 0.5) / k - 0.5)
        R0, t0, _ = camera_pose(self.scene, sl, float(times[0]), frame)
        P0 = K @ np.column_stack([R0[:, 0], R0[:, 1], t0])
        gx, gy = np.meshgrid(np.linspace(0, self.W - 1, 5), np.linspace(0, self.H - 1, 5))
        grid = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)])
        maps = []
        step = 1
        while step < k:
            Rj, tvj, _ = camera_pose(self.scene, sl, float(times[step]), frame)
            T = P0 @ np.linalg.inv(K @ np.column_stack([Rj[:, 0], Rj[:, 1], tvj]))  # sub-pose step -> 0
            q = T @ grid
            maps.append(np.linalg.lstsq(grid.T, (q[:2] / q[2]).T, rcond=None)[0].T)
            step *= 2
        return maps, k, R0, t0

    def render(self, sl: SliceTruth, frame: int, tex: NDArray, *, exposure: float, shutter: float,
               noise: bool = True, noise_offset: tuple[int, int] = (0, 0), noise_key: int | None = None,
               C_L=None) -> tuple[NDArray[np.uint8], float]:
        """Render frame ``frame`` of slice ``sl`` with sample texture ``tex``; returns (uint8 image, meter).

        The sensor noise is drawn fresh from a counter-based generator keyed by ``noise_key`` (or,
        if None, by ``noise_offset``): the same key gives the same noise, distinct keys independent
        noise. Exposure, noise and the tone curve are one pass (finish_frame)."""
        s = self.scene.settings
        lin, k = self._render_blurred(sl, frame, tex, shutter=shutter, C_L=C_L)
        if noise_key is None:
            noise_key = (int(noise_offset[0]) * 1_000_003 + int(noise_offset[1])) & (2**62 - 1)
        key = (self.noise_seed ^ int(noise_key)) & (2**63 - 1)
        meter = finish_frame(lin, float(exposure) / k, key,
                                  float(s.noise_shot if noise else 0.0), float(s.noise_read if noise else 0.0),
                                  self.lut, self.out_u8, 4)
        return self.out_u8, float(meter)

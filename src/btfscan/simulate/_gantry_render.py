"""Frame rendering of the virtual gantry (numba kernels, OpenCV remaps, per-frame textures).

Per frame, the material is shaded in the sample plane (``Material.shade_frame`` with per-texel
light and view vectors of the point light and the camera at finite distance, border shadow and
LED falloff) and the board's shading (white/chart Lambertian, black material from the UTIA table)
on a coarse grid. Every pixel (distorted -> normalised camera coordinates -> board plane / sample
plane by homographies) samples the board texture, the opening's coverage (the border occludes the
sample; its edges are antialiased by 3x3 supersampled coverage) and the sample; one pass composes
them, applies the camera colour matrix, exposure, sensor noise and the tone curve to 8 bits.
Motion blur is a rotational blur of the textures about the rotation axis over the exposure.
"""

from __future__ import annotations

import math

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

from btfscan.colour import srgb_decode, srgb_encode
from btfscan.geometry import DEFAULT_PITCH_MM
from btfscan.io import UtiaBrdf, load_chart
from btfscan.simulate._gantry_scene import (
    Scene,
    SliceTruth,
    camera_pose,
    irradiance,
    light_position,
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
        return srgb_encode(v, dtype=np.float64)
    if response == "gamma2.2":
        return np.power(v, 1 / 2.2)
    return v


def decode_response(e: NDArray, response: str) -> NDArray:
    """Inverse of :func:`encode_response` for values in [0, 1]."""
    e = np.clip(np.asarray(e, np.float64), 0.0, 1.0)
    if response == "srgb":
        return srgb_decode(e, dtype=np.float64)
    if response == "gamma2.2":
        return np.power(e, 2.2)
    return e


def response_lut(response: str) -> NDArray[np.uint8]:
    x = (np.arange(LUT_SIZE) + 0.0) / (LUT_SIZE - 1)
    return np.clip(np.floor(255.0 * encode_response(x, response) + 0.5), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# pixel kernels
# --------------------------------------------------------------------------------------------
# Per frame: every pixel's ray (normalised undistorted coordinates) is mapped to the board plane
# and, near the opening, to the sample plane by homographies (``plane_map``); OpenCV's SIMD remap
# samples the board texture (albedo, black fraction), the opening's coverage and the sample's
# radiance there; the smooth board shading is evaluated on a coarse pixel grid and upsampled;
# one pass composes the layers and applies the camera colour matrix (``compose_linear``), another
# exposure, sensor noise and the tone curve (``finish_frame``); a video frame does both in one pass
# over the rows (``compose_finish``), upsampling the coarse shading on the way, so that neither the
# linear image nor the full-size shading goes through memory, and the board's albedo is remapped
# from a 16-bit copy (half the bytes of float32; steps of 1/65535, far below the 8-bit output's).
# float32 arithmetic throughout. Motion blur is done in the textures, not in the image (see
# :func:`rotational_blur`).
BLOCK = 8  # pixels per coarse shading-grid cell


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def plane_map(XN, YN, Hm, half, inv_pitch, y0, y1, x0, x1, out):
    """Texture index (column, row) of each pixel's ray on a plane: ``out[y - y0, x - x0]``.

    ``Hm`` maps normalised camera coordinates to plane mm (x right, y up); the texture's texel
    (i, j) is centred at (-half + (i + 0.5)·pitch, half - (j + 0.5)·pitch)."""
    # float32 throughout (8 lanes): plane points to ~1e-5 mm, texture indices to ~1e-4 texel
    f = np.float32
    h00, h01, h02 = f(Hm[0, 0]), f(Hm[0, 1]), f(Hm[0, 2])
    h10, h11, h12 = f(Hm[1, 0]), f(Hm[1, 1]), f(Hm[1, 2])
    h20, h21, h22 = f(Hm[2, 0]), f(Hm[2, 1]), f(Hm[2, 2])
    hf, ip, one, c5 = f(half), f(inv_pitch), f(1.0), f(0.5)
    for y in range(y0, y1):
        for x in range(x0, x1):
            xn = XN[y, x]
            yn = YN[y, x]
            iw = one / (h20 * xn + h21 * yn + h22)
            out[y - y0, x - x0, 0] = ((h00 * xn + h01 * yn + h02) * iw + hf) * ip - c5
            out[y - y0, x - x0, 1] = (hf - (h10 * xn + h11 * yn + h12) * iw) * ip - c5


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def compose_linear(A, G, S, M, y0, y1, x0, x1, colour, out, a_scale=1.0):
    """Camera-linear RGB (H, W, 3) of the layers: board albedo × Lambert shading + black fraction ×
    black radiance, and where the opening's coverage M is > 0 (pixel box y0:y1, x0:x1) the sample.
    ``A`` may be fixed point (uint16): its values are multiplied by ``a_scale``."""
    H, W = out.shape[0], out.shape[1]
    f4 = np.float32  # float32 throughout: 8 lanes
    c00, c01, c02 = f4(colour[0, 0]), f4(colour[0, 1]), f4(colour[0, 2])
    c10, c11, c12 = f4(colour[1, 0]), f4(colour[1, 1]), f4(colour[1, 2])
    c20, c21, c22 = f4(colour[2, 0]), f4(colour[2, 1]), f4(colour[2, 2])
    one4 = f4(1.0)
    q = np.float32(a_scale)
    for y in range(H):
        for x in range(W):  # the board (branch-free: vectorised)
            sl = G[y, x, 0] * q
            bf = np.float32(A[y, x, 3]) * q
            r = np.float32(A[y, x, 0]) * sl + bf * G[y, x, 1]
            g = np.float32(A[y, x, 1]) * sl + bf * G[y, x, 2]
            b = np.float32(A[y, x, 2]) * sl + bf * G[y, x, 3]
            out[y, x, 0] = c00 * r + c01 * g + c02 * b
            out[y, x, 1] = c10 * r + c11 * g + c12 * b
            out[y, x, 2] = c20 * r + c21 * g + c22 * b
    for y in range(y0, y1):  # the sample where the opening's coverage is > 0
        for x in range(x0, x1):
            al = min(M[y - y0, x - x0], one4)
            if al > 0.0:
                r = S[y - y0, x - x0, 0]
                g = S[y - y0, x - x0, 1]
                b = S[y - y0, x - x0, 2]
                out[y, x, 0] = al * (c00 * r + c01 * g + c02 * b) + (one4 - al) * out[y, x, 0]
                out[y, x, 1] = al * (c10 * r + c11 * g + c12 * b) + (one4 - al) * out[y, x, 1]
                out[y, x, 2] = al * (c20 * r + c21 * g + c22 * b) + (one4 - al) * out[y, x, 2]


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _coarse_source(p, inv, n):
    """The coarse cell and weight (s, f) of pixel p for a bilinear upsampling of n cells by 1/inv, as
    ``cv2.resize`` picks them (centres aligned, clamped at both ends)."""
    f = np.float32((p + 0.5) * inv - 0.5)
    s = int(math.floor(f))
    f -= np.float32(s)
    if s < 0:
        s, f = 0, np.float32(0.0)
    if s >= n - 1:
        s, f = n - 1, np.float32(0.0)
    return s, f


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _finish_constants(H, W, exposure, shot, read):
    """The meter's centre and Gaussian width, and the float32 constants of :func:`_finish_row`."""
    f = np.float32
    return (0.5 * W, 0.5 * H, 2.0 * (0.3 * W) ** 2, f(exposure), f(shot), f(read * read), f(0.0), f(1.0),
            f(LUT_SIZE - 1), f(0.5))


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _finish_row(row, nrow, o3, orow, idx, ex, sh, r2, zero, one, scale, half, lut):
    """One row (flat RGB) exposed, with sensor noise ``nrow[o3:]``, clipped and toned to 8 bits."""
    n = row.shape[0]
    for i in range(n):  # branch-free: vectorised
        e = max(row[i] * ex, zero)
        e2 = min(max(e + math.sqrt(sh * e + r2) * nrow[o3 + i], zero), one)
        idx[i] = np.int32(e2 * scale + half)
    for i in range(n):
        orow[i] = lut[idx[i]]


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _meter_row(lin_row, y, exposure, meter_step, cx, cy, sig2, msum, mw):
    """The centre-weighted meter's running sum and weight, with every ``meter_step``-th pixel of
    row ``y`` added (``lin_row`` (W, 3), linear, before noise)."""
    for x in range(0, lin_row.shape[0], meter_step):
        wgt = math.exp(-((x - cx) ** 2 + (y - cy) ** 2) / sig2)
        lum = (0.2126 * min(lin_row[x, 0] * exposure, 1.0) + 0.7152 * min(lin_row[x, 1] * exposure, 1.0)
               + 0.0722 * min(lin_row[x, 2] * exposure, 1.0))
        msum += wgt * lum
        mw += wgt
    return msum, mw


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def finish_frame(lin, exposure, bank, oy, ox, shot, read, lut, out, meter_step):
    """Exposure, sensor noise, clipping and the tone curve to 8 bits; returns the camera's meter
    reading: centre-weighted mean luminance of the exposed (clipped, noise-free) frame on every
    ``meter_step``-th pixel."""
    H, W = lin.shape[0], lin.shape[1]
    msum = 0.0
    mw = 0.0
    cx, cy, sig2, ex, sh, r2, zero, one, scale, half = _finish_constants(H, W, exposure, shot, read)
    idx = np.empty(W * 3, np.int32)
    for y in range(H):
        row = lin[y].reshape(W * 3)
        nrow = bank[y + oy].reshape(bank.shape[1] * 3)
        o3 = 3 * ox
        orow = out[y].reshape(W * 3)
        _finish_row(row, nrow, o3, orow, idx, ex, sh, r2, zero, one, scale, half, lut)
        if meter_step > 0 and y % meter_step == 0:
            msum, mw = _meter_row(lin[y], y, exposure, meter_step, cx, cy, sig2, msum, mw)
    return msum / mw if mw > 0 else 0.0


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def compose_finish(A, Gc, S, M, y0, y1, x0, x1, colour, a_scale, exposure, bank, oy, ox, shot, read, lut, out,
                   meter_step):
    """:func:`compose_linear` then :func:`finish_frame` in one pass over the rows (the same
    arithmetic, a row of the linear image in cache instead of the whole image in memory); returns
    the meter reading. The shading is the coarse grid ``Gc`` (one value per BLOCK × BLOCK
    pixels), upsampled here as ``cv2.resize`` (bilinear) does: each coarse row interpolated
    along x, then two of them along y."""
    H, W = out.shape[0], out.shape[1]
    nby, nbx = Gc.shape[0], Gc.shape[1]
    inv = 1.0 / BLOCK
    sxs = np.empty(W, np.int64)
    fxs = np.empty(W, np.float32)
    for x in range(W):
        sxs[x], fxs[x] = _coarse_source(x, inv, nbx)
    rows = np.empty((2, W, 4), np.float32)  # coarse rows sy, sy + 1 interpolated along x
    have = (-1, -1)
    G = np.empty((W, 4), np.float32)
    f4 = np.float32  # float32 throughout: 8 lanes
    c00, c01, c02 = f4(colour[0, 0]), f4(colour[0, 1]), f4(colour[0, 2])
    c10, c11, c12 = f4(colour[1, 0]), f4(colour[1, 1]), f4(colour[1, 2])
    c20, c21, c22 = f4(colour[2, 0]), f4(colour[2, 1]), f4(colour[2, 2])
    one4 = f4(1.0)
    q = np.float32(a_scale)
    lin = np.empty((W, 3), np.float32)
    row = lin.reshape(W * 3)
    msum = 0.0
    mw = 0.0
    cx, cy, sig2, ex, sh, r2, zero, one, scale, half = _finish_constants(H, W, exposure, shot, read)
    idx = np.empty(W * 3, np.int32)
    for y in range(H):
        sy, fy = _coarse_source(y, inv, nby)
        sy1 = min(sy + 1, nby - 1)
        if have != (sy, sy1):
            for k in range(2):
                src = sy if k == 0 else sy1
                for x in range(W):
                    a1 = fxs[x]
                    a0 = np.float32(1.0) - a1
                    j = sxs[x]
                    j1 = min(j + 1, nbx - 1)
                    for c in range(4):
                        rows[k, x, c] = Gc[src, j, c] * a0 + Gc[src, j1, c] * a1
            have = (sy, sy1)
        b1 = fy
        b0 = np.float32(1.0) - b1
        for x in range(W):
            for c in range(4):
                G[x, c] = rows[0, x, c] * b0 + rows[1, x, c] * b1
        for x in range(W):  # the board (branch-free: vectorised)
            sl = G[x, 0] * q
            bf = np.float32(A[y, x, 3]) * q
            r = np.float32(A[y, x, 0]) * sl + bf * G[x, 1]
            g = np.float32(A[y, x, 1]) * sl + bf * G[x, 2]
            b = np.float32(A[y, x, 2]) * sl + bf * G[x, 3]
            lin[x, 0] = c00 * r + c01 * g + c02 * b
            lin[x, 1] = c10 * r + c11 * g + c12 * b
            lin[x, 2] = c20 * r + c21 * g + c22 * b
        if y0 <= y < y1:  # the sample where the opening's coverage is > 0
            for x in range(x0, x1):
                al = min(M[y - y0, x - x0], one4)
                if al > 0.0:
                    r = S[y - y0, x - x0, 0]
                    g = S[y - y0, x - x0, 1]
                    b = S[y - y0, x - x0, 2]
                    lin[x, 0] = al * (c00 * r + c01 * g + c02 * b) + (one4 - al) * lin[x, 0]
                    lin[x, 1] = al * (c10 * r + c11 * g + c12 * b) + (one4 - al) * lin[x, 1]
                    lin[x, 2] = al * (c20 * r + c21 * g + c22 * b) + (one4 - al) * lin[x, 2]
        nrow = bank[y + oy].reshape(bank.shape[1] * 3)
        o3 = 3 * ox
        orow = out[y].reshape(W * 3)
        _finish_row(row, nrow, o3, orow, idx, ex, sh, r2, zero, one, scale, half, lut)
        if meter_step > 0 and y % meter_step == 0:
            msum, mw = _meter_row(lin, y, exposure, meter_step, cx, cy, sig2, msum, mw)
    return msum / mw if mw > 0 else 0.0


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def rgb_to_yuvj420(rgb, Y, U, V):
    """JFIF (full-range BT.601) YCbCr 4:2:0 planes of an 8-bit RGB image (even size); chroma from
    the mean of each 2×2 block (centred siting, as JPEG decoders assume)."""
    H, W = rgb.shape[0], rgb.shape[1]
    f = np.float32
    kr, kg, kb, half = f(0.299), f(0.587), f(0.114), f(0.5)
    for y in range(H):  # luma: a vectorised loop per row
        row = rgb[y].reshape(W * 3)
        for x in range(W):
            Y[y, x] = np.uint8(kr * f(row[3 * x]) + kg * f(row[3 * x + 1]) + kb * f(row[3 * x + 2]) + half)
    q = f(0.25)
    for j in range(H // 2):
        r0 = rgb[2 * j].reshape(W * 3)
        r1 = rgb[2 * j + 1].reshape(W * 3)
        for i in range(W // 2):
            o = 6 * i
            sr = q * (f(r0[o]) + f(r0[o + 3]) + f(r1[o]) + f(r1[o + 3]))
            sg = q * (f(r0[o + 1]) + f(r0[o + 4]) + f(r1[o + 1]) + f(r1[o + 4]))
            sb = q * (f(r0[o + 2]) + f(r0[o + 5]) + f(r1[o + 2]) + f(r1[o + 5]))
            U[j, i] = np.uint8(min(max(f(128.5) - f(0.168736) * sr - f(0.331264) * sg + half * sb, f(0.0)), f(255.0)))
            V[j, i] = np.uint8(min(max(f(128.5) + half * sr - f(0.418688) * sg - f(0.081312) * sb, f(0.0)), f(255.0)))


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _acos(x):
    """arccos to |error| < 3e-8 rad (Abramowitz & Stegun 4.4.46), without a libm call."""
    a = abs(x)
    p = (((((((-0.0012624911 * a + 0.0066700901) * a - 0.0170881256) * a + 0.0308918810) * a
             - 0.0501743046) * a + 0.0889789874) * a - 0.2145988016) * a + 1.5707963050)
    r = math.sqrt(1.0 - a) * p
    return r if x >= 0 else math.pi - r


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def sample_geometry(P, R, C, L, half_beam_deg, half_sample, inv_pitch, WI, WO, F):
    """Per texel at board-frame points P (n, n, 3): unit light and view vectors in the sample frame
    (rows of R: board -> sample axes are its columns), and F = LED irradiance (1 at the origin,
    inverse square and the beam profile of :func:`irradiance`) × the border's shadow (coverage of
    the light's ray by the opening at the board plane z = 0)."""
    n0, n1 = P.shape[0], P.shape[1]
    lx, ly, lz = L[0], L[1], L[2]
    ll = lx * lx + ly * ly + lz * lz
    il = 1.0 / math.sqrt(ll)
    ax, ay, az = -lx * il, -ly * il, -lz * il
    k = -math.log(2.0) / (half_beam_deg * half_beam_deg)
    for i in range(n0):
        for j in range(n1):
            px, py, pz = P[i, j, 0], P[i, j, 1], P[i, j, 2]
            dx, dy, dz = lx - px, ly - py, lz - pz
            r2 = dx * dx + dy * dy + dz * dz
            ir = 1.0 / math.sqrt(r2)
            wx, wy, wz = dx * ir, dy * ir, dz * ir
            vx, vy, vz = C[0] - px, C[1] - py, C[2] - pz
            iv = 1.0 / math.sqrt(vx * vx + vy * vy + vz * vz)
            vx *= iv
            vy *= iv
            vz *= iv
            for c in range(3):
                WI[i, j, c] = wx * R[0, c] + wy * R[1, c] + wz * R[2, c]
                WO[i, j, c] = vx * R[0, c] + vy * R[1, c] + vz * R[2, c]
            psi = math.degrees(_acos(min(max(-(wx * ax + wy * ay + wz * az), -1.0), 1.0)))
            E = ll * math.exp(k * psi * psi) / r2
            t0 = -pz / (lz - pz)
            m = max(abs(px + t0 * (lx - px)), abs(py + t0 * (ly - py)))
            F[i, j] = E * min(max(0.5 + (half_sample - m) * inv_pitch, 0.0), 1.0)


def rotational_blur(T: NDArray[np.float32], span_deg: float, *, max_step_texels: float = 1.0) -> NDArray[np.float32]:
    """Mean of ``T`` rotated about its centre over angles spread evenly in ±span/2 (a box in time).

    The arm turns about the board's vertical axis during the exposure; for the (planar) board and
    sample that is the same as the scene turning under a still camera, so the motion-blurred
    frame is the mid-exposure frame of rotationally blurred textures (the LED's own motion during
    the exposure is neglected, as is the sample's tilt of < 1°). Sub-rotations are at most
    ``max_step_texels`` apart at the texture's corners (texels are about one camera pixel)."""
    h, w = T.shape[:2]
    radius = 0.5 * math.hypot(w, h)
    k = int(min(512, math.ceil(math.radians(abs(span_deg)) * radius / max_step_texels) + 1))
    if k <= 1 or span_deg == 0:
        return T
    centre = ((w - 1) / 2.0, (h - 1) / 2.0)
    acc = np.zeros(T.shape, np.float32)
    for j in range(k):
        M = cv2.getRotationMatrix2D(centre, span_deg * ((j + 0.5) / k - 0.5), 1.0)
        cv2.accumulate(cv2.warpAffine(T, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), acc)
    acc *= np.float32(1.0 / k)
    return acc


# --------------------------------------------------------------------------------------------
# static and per-frame textures
# --------------------------------------------------------------------------------------------
def undistorted_grid(K: NDArray, dist: NDArray, width: int, height: int) -> tuple[NDArray, NDArray]:
    """Normalised undistorted camera coordinates of every pixel centre: XN, YN (H, W) float32."""
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    x, y = undistort_pixels(K, dist, xs, ys)
    return np.ascontiguousarray(x, np.float32), np.ascontiguousarray(y, np.float32)


def undistort_pixels(K: NDArray, dist: NDArray, xs: NDArray, ys: NDArray) -> tuple[NDArray, NDArray]:
    """Normalised undistorted coordinates (float64) of pixel positions ``xs``, ``ys`` (any shape)."""
    shape = np.shape(xs)
    pts = np.stack([np.ravel(xs), np.ravel(ys)], -1).astype(np.float64).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, K, dist).reshape(*shape, 2)
    x, y = und[..., 0].copy(), und[..., 1].copy()
    # refine to the exact inverse of the OpenCV model (fixed-point steps on the pixel residual)
    xd = (np.asarray(xs) - K[0, 2]) / K[0, 0]
    yd = (np.asarray(ys) - K[1, 2]) / K[1, 1]
    for _ in range(20):
        fx, fy = distort_normalised(x, y, dist)
        rx, ry = fx - xd, fy - yd
        x -= rx
        y -= ry
        if max(np.abs(rx).max(), np.abs(ry).max()) * K[0, 0] < 1e-7:
            break
    return x, y


def distort_normalised(x: NDArray, y: NDArray, dist: NDArray) -> tuple[NDArray, NDArray]:
    """OpenCV's radial/tangential model (k1, k2, p1, p2, k3) on normalised coordinates."""
    k1, k2, p1, p2, k3 = (list(np.ravel(dist)) + [0.0] * 5)[:5]
    r2 = x * x + y * y
    rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def board_textures(scene: Scene, pitch_mm: float) -> tuple[NDArray, NDArray, float]:
    """Static board textures: (h, w, 4) albedo RGB and black-material fraction, (h, w) coverage
    of the border's opening (where the sample is seen), and their half-size (mm).

    Area-averaged over 3x3 sub-samples per texel; the opening is white (the border's colour) in
    the albedo, so that antialiased border edges blend sample and white."""
    rig, s = scene.rig, scene.settings
    b = rig.board
    half = b.black_outer_mm + 2.0
    n = int(math.ceil(2 * half / pitch_mm))
    half = n * pitch_mm / 2
    ss = 3
    alb = np.zeros((n, n, 3), np.float32)
    blk = np.zeros((n, n, 1), np.float32)
    opening = np.zeros((n, n), np.float32)
    chart = load_chart()
    centres = chart.patch_centers_mm(rig.chart)
    chart_rgb = np.asarray(chart.rgb, np.float32) * np.float32(s.chart_gain)
    hp = rig.chart.patch_mm / 2
    for oy in range(ss):
        for ox in range(ss):
            x = -half + (np.arange(n) + (ox + 0.5) / ss) * pitch_mm
            y = half - (np.arange(n) + (oy + 0.5) / ss) * pitch_mm
            X, Y = np.meshgrid(x, y)
            m = np.maximum(np.abs(X), np.abs(Y))
            opening += (m < b.sample_size_mm / 2) / np.float32(ss**2)
            white = m <= b.border_outer_mm
            black = (m > b.border_outer_mm) & (m <= b.black_outer_mm)
            base = m > b.black_outer_mm
            dot = np.hypot(X - b.dot_center_mm[0], Y - b.dot_center_mm[1]) <= b.dot_diameter_mm / 2
            a = np.zeros((n, n, 3), np.float32)
            a[white | dot] = s.white_albedo
            a[base] = s.base_albedo
            black &= ~dot
            for (cxm, cym), rgb in zip(centres, chart_rgb):
                ix = np.nonzero(np.abs(x - cxm) <= hp)[0]
                iy = np.nonzero(np.abs(y - cym) <= hp)[0]
                if ix.size and iy.size:
                    a[iy[0]:iy[-1] + 1, ix[0]:ix[-1] + 1] = rgb
                    black[iy[0]:iy[-1] + 1, ix[0]:ix[-1] + 1] = False
            alb += a / ss**2
            blk[..., 0] += black / ss**2
    return np.ascontiguousarray(np.concatenate([alb, blk], axis=-1)), opening, half


class SliceRenderer:
    """Renders the frames of one slice; keeps per-slice state (textures, exposure)."""

    def __init__(self, scene: Scene, material, black: UtiaBrdf, *, grid=None, board=None):
        self.scene = scene
        s = scene.settings
        self.material = material
        self.black = black
        W, H = s.resolution
        self.W, self.H = W, H
        self.XN, self.YN = grid if grid is not None else undistorted_grid(scene.K, scene.dist, W, H)
        px_per_mm = s.focal_px / s.camera_distance_mm
        if board is None:
            board = board_textures(scene, min(0.75 / px_per_mm, 0.25))
        self.alb, self.opening, self.b_half = board
        self.b_p = 2 * self.b_half / self.alb.shape[1]
        self.border_value = (float(s.base_albedo),) * 3 + (0.0,)
        # sample texture grid (material frame), about one camera pixel per texel
        self.s_p = float(s.render_pitch_mm or max(DEFAULT_PITCH_MM, min(1.0 / px_per_mm, 1.0)))
        rig = scene.rig
        half_s = rig.board.sample_size_mm / 2 + s.sample_margin_mm
        n = int(math.ceil(2 * half_s / self.s_p))
        self.s_n = n
        self.s_half = n * self.s_p / 2
        # each texel is the mean of ss² point samples: the pixel-area integration of a real sensor,
        # which texture detail finer than a pixel (fabric38's 0.02 mm fibres) needs to not alias
        self.ss = max(1, int(s.render_supersample))
        self.X, self.Y = material.texel_centres((n * self.ss, n * self.ss), self.s_p / self.ss, (0.0, 0.0))
        Xg, Yg = np.meshgrid(self.X, self.Y)
        R = scene.R_tilt
        self.P = scene.origin_s + Xg[..., None] * R[:, 0] + Yg[..., None] * R[:, 1]  # (n·ss, n·ss, 3) board frame
        # coarse board shading grid (board plane) and the coarse pixel grid it is evaluated on
        self.g_half = 110.0
        self.g_p = 4.0
        gx = np.arange(-self.g_half, self.g_half + 1e-9, self.g_p)
        GX, GY = np.meshgrid(gx, gx[::-1])
        self.G = np.stack([GX, GY, np.zeros_like(GX)], -1)
        nbx, nby = -(-W // BLOCK), -(-H // BLOCK)
        cxs, cys = np.meshgrid(BLOCK * np.arange(nbx) + (BLOCK - 1) / 2, BLOCK * np.arange(nby) + (BLOCK - 1) / 2)
        self.coarse_rays = np.stack([*undistort_pixels(scene.K, scene.dist, cxs, cys), np.ones(cxs.shape)], -1)
        self.lut = response_lut(rig.camera.response)
        rng = np.random.default_rng([s.seed, 99])
        self.pad = 64
        self.bank = rng.standard_normal((H + self.pad, W + self.pad, 3), dtype=np.float32)
        self.out_u8 = np.empty((H, W, 3), np.uint8)
        self.yuv = np.empty((H * 3 // 2, W), np.uint8)
        self.lin = np.empty((H, W, 3), np.float32)
        self._amap = np.empty((H, W, 2), np.float32)
        self._A = np.empty((H, W, 4), np.uint16)
        self._G = np.empty((nby * BLOCK, nbx * BLOCK, 4), np.float32)
        self._blurred: dict = {}
        self._board16: tuple = (None, None)
        self._pose: tuple = (None, None)

    # -- per-frame pieces -----------------------------------------------------------------
    def sample_texture(self, C: NDArray, L: NDArray) -> NDArray[np.float32]:
        """Radiance of the sample in its own frame (n, n, 3) for camera centre C and LED L."""
        n, ss = self.s_n, self.ss
        m = n * ss
        WI, WO = np.empty((m, m, 3)), np.empty((m, m, 3))
        F = np.empty((m, m))
        sample_geometry(self.P, self.scene.R_tilt, np.asarray(C, np.float64), np.asarray(L, np.float64),
                        self.scene.settings.led_beam_deg / 2, self.scene.rig.board.sample_size_mm / 2,
                        ss / self.s_p, WI, WO, F)
        if hasattr(self.material, "shade_frame"):
            img = self.material.shade_frame(WI, WO, X=self.X, Y=self.Y)
        else:
            img = self.material.shade(WI[None], WO[None], size=(m, m), pitch_mm=self.s_p / ss)[0]
        img *= F.astype(np.float32)[..., None]
        if ss > 1:
            img = np.ascontiguousarray(img.reshape(n, ss, n, ss, 3).mean(axis=(1, 3)), dtype=np.float32)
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
        """Mid-exposure camera pose and LED position of a frame: (R, t, C, L); the last frame's is
        kept (the frame's render and its truth row both ask for it)."""
        key = (id(sl), sl.index, int(frame))
        if self._pose[0] != key:
            t_mid = frame / self.scene.settings.fps
            R, t, C = camera_pose(self.scene, sl, t_mid, frame)
            self._pose = (key, (R, t, C, light_position(self.scene, sl, t_mid)))
        return self._pose[1]

    # -- motion blur ----------------------------------------------------------------------
    def blur_span_deg(self, sl: SliceTruth, shutter: float) -> float:
        """Angle the arm turns during the exposure."""
        return float(sl.speed_deg_s) * float(shutter)

    def board_layers(self, sl: SliceTruth, shutter: float) -> tuple[NDArray, NDArray]:
        """Board albedo and opening coverage, rotationally blurred over the exposure (cached per slice)."""
        key = (sl.index, float(shutter))
        if key not in self._blurred:
            span = self.blur_span_deg(sl, shutter)
            self._blurred = {key: (rotational_blur(self.alb, span), rotational_blur(self.opening, span))}
        return self._blurred[key]

    def board_layers16(self, sl: SliceTruth, shutter: float) -> tuple[NDArray[np.uint16], float, NDArray]:
        """:meth:`board_layers` with the albedo in 16-bit fixed point (value = stored / 65535, steps
        far below the 8-bit output's): half the bytes the per-frame remap reads; returns (albedo,
        scale, opening coverage). Albedos above 1 (a chart made brighter with ``chart_gain``) keep
        float32, scale 1."""
        key = (sl.index, float(shutter))
        if self._board16[0] != key:
            alb, opening = self.board_layers(sl, shutter)
            if float(alb.max()) <= 1.0 and float(alb.min()) >= 0.0:
                q = np.round(alb * np.float32(65535.0)).astype(np.uint16)
                self._board16 = (key, (np.ascontiguousarray(q), 1.0 / 65535.0, opening))
            else:
                self._board16 = (key, (alb, 1.0, opening))
        return self._board16[1]

    def blur_sample(self, sl: SliceTruth, tex: NDArray, shutter: float) -> NDArray[np.float32]:
        """The sample's radiance rotationally blurred over the exposure (about the rotation axis)."""
        return rotational_blur(np.ascontiguousarray(tex, np.float32), self.blur_span_deg(sl, shutter))

    # -- frames -----------------------------------------------------------------------------
    def _layers(self, sl: SliceTruth, frame: int, tex: NDArray, shutter: float, C_L, shading, tex_blurred,
                coarse: bool = False):
        """The remapped layers of a frame: board albedo A (and its scale), shading G (with
        ``coarse``, the coarse grid that is upsampled to G), and in the opening's pixel box
        (y0, y1, x0, x1) the sample S and the opening coverage M."""
        R, t, C, L = self.pose(sl, frame)
        if C_L is not None:
            C, L = C_L
        Hb, Hs = plane_homographies(self.scene, R, t)
        alb16, a_scale, opening = self.board_layers16(sl, shutter)
        if shutter > 0 and not tex_blurred:
            tex = self.blur_sample(sl, tex, shutter)
        H, W = self.H, self.W
        plane_map(self.XN, self.YN, Hb, self.b_half, 1.0 / self.b_p, 0, H, 0, W, self._amap)
        A = cv2.remap(alb16, self._amap, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                      dst=self._A if alb16.dtype == self._A.dtype else None,
                      borderValue=tuple(v / a_scale for v in self.border_value))
        # smooth shading: the board-plane grid sampled at the coarse pixel grid, upsampled
        S4 = shading if shading is not None else self.board_shading(C, L)
        q = self.coarse_rays @ Hb.T
        gmap = np.stack([(q[..., 0] / q[..., 2] + self.g_half) / self.g_p,
                         (self.g_half - q[..., 1] / q[..., 2]) / self.g_p], -1).astype(np.float32)
        Gc = cv2.remap(S4, gmap, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        G = Gc if coarse else cv2.resize(Gc, (self._G.shape[1], self._G.shape[0]), dst=self._G,
                                         interpolation=cv2.INTER_LINEAR)[:H, :W]
        # the opening (and its blurred edge) seen in the frame: a pixel box around its projection
        y0, y1, x0, x1 = self._opening_box(R, t, self.blur_span_deg(sl, shutter))
        if y1 > y0 and x1 > x0:
            smap = np.empty((y1 - y0, x1 - x0, 2), np.float32)
            plane_map(self.XN, self.YN, Hs, self.s_half, 1.0 / self.s_p, y0, y1, x0, x1, smap)
            S = cv2.remap(np.ascontiguousarray(tex, np.float32), smap, None, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
            M = cv2.remap(opening, self._amap[y0:y1, x0:x1], None, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        else:
            S = np.zeros((1, 1, 3), np.float32)
            M = np.zeros((1, 1), np.float32)
            y0 = y1 = x0 = x1 = 0
        return A, G, S, M, (y0, y1, x0, x1), a_scale

    def _opening_box(self, R: NDArray, t: NDArray, span_deg: float) -> tuple[int, int, int, int]:
        """Pixel box (y0, y1, x0, x1) holding every pixel whose board point can see the sample."""
        h = self.scene.rig.board.sample_size_mm / 2
        # the coverage spreads by the blur's arc at the opening's corners and by a few texels
        h += math.radians(abs(span_deg)) * h * math.sqrt(2) + 3 * self.b_p
        u = np.linspace(-h, h, 65)
        sq = np.concatenate([np.stack([u, np.full_like(u, s_), 0 * u], -1) for s_ in (-h, h)]
                            + [np.stack([np.full_like(u, s_), u, 0 * u], -1) for s_ in (-h, h)])
        cam = sq @ R.T + t
        if np.any(cam[:, 2] <= 1e-6):
            return 0, self.H, 0, self.W
        p, _ = cv2.projectPoints(sq, cv2.Rodrigues(R)[0], t, self.scene.K, self.scene.dist)
        p = p.reshape(-1, 2)
        x0 = int(np.clip(np.floor(p[:, 0].min()) - 2, 0, self.W))
        x1 = int(np.clip(np.ceil(p[:, 0].max()) + 3, 0, self.W))
        y0 = int(np.clip(np.floor(p[:, 1].min()) - 2, 0, self.H))
        y1 = int(np.clip(np.ceil(p[:, 1].max()) + 3, 0, self.H))
        return y0, y1, x0, x1

    def render_lin(self, sl: SliceTruth, frame: int, tex: NDArray, *, shutter: float, C_L=None,
                   shading=None, tex_blurred: bool = False) -> NDArray:
        """Linear camera RGB of a frame (float32 (H, W, 3), a reused buffer), motion blur included.

        ``tex``: the sample's radiance (:meth:`sample_texture`), blurred here unless
        ``tex_blurred``; ``shading``: the board shading (:meth:`board_shading`) if precomputed."""
        A, G, S, M, (y0, y1, x0, x1), a_scale = self._layers(sl, frame, tex, shutter, C_L, shading, tex_blurred)
        compose_linear(A, G, S, M, y0, y1, x0, x1, self.scene.colour, self.lin, a_scale)
        return self.lin

    def render(self, sl: SliceTruth, frame: int, tex: NDArray, *, exposure: float, shutter: float,
               noise: bool = True, noise_offset: tuple[int, int] = (0, 0), C_L=None, shading=None,
               tex_blurred: bool = False) -> tuple[NDArray[np.uint8], float]:
        """Render frame ``frame`` of slice ``sl`` with sample texture ``tex``; returns (uint8 image, meter)."""
        s = self.scene.settings
        A, Gc, S, M, (y0, y1, x0, x1), a_scale = self._layers(sl, frame, tex, shutter, C_L, shading, tex_blurred,
                                                             coarse=True)
        meter = compose_finish(A, Gc, S, M, y0, y1, x0, x1, self.scene.colour, a_scale, float(exposure), self.bank,
                               int(noise_offset[0]), int(noise_offset[1]), float(s.noise_shot if noise else 0.0),
                               float(s.noise_read if noise else 0.0), self.lut, self.out_u8, 4)
        return self.out_u8, float(meter)

    def yuvj420(self) -> NDArray[np.uint8]:
        """The last rendered image as JFIF YCbCr 4:2:0 planes stacked (H·3/2, W), for the encoder."""
        H, W = self.H, self.W
        flat = self.yuv.reshape(-1)
        Y = flat[: H * W].reshape(H, W)
        U = flat[H * W: H * W + H * W // 4].reshape(H // 2, W // 2)
        V = flat[H * W + H * W // 4:].reshape(H // 2, W // 2)
        rgb_to_yuvj420(self.out_u8, Y, U, V)
        return self.yuv

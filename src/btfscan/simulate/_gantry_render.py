"""Frame rendering of the virtual gantry (numba kernel + per-frame textures).

Per frame, the material is shaded in the sample plane (``Material.shade_frame`` with per-texel
light and view vectors of the point light and the camera at finite distance, border shadow and
LED falloff), the board's shading (white/chart Lambertian, black material from the UTIA table)
is computed on a coarse grid, and one fused kernel maps every pixel (distorted -> normalised
camera coordinates -> board plane / sample plane by homographies, with the border occluding the
sample and antialiased border edges), averages sub-poses over the shutter time (motion blur),
applies the camera colour matrix, exposure, sensor noise and the tone curve to 8 bits.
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
    """Radiance of the board at (bx, by): albedo x Lambert shading + black fraction x black shading."""
    sl, s1, s2, s3 = _lerp4(S4, (bx + g_half) / g_p, (g_half - by) / g_p)
    if abs(bx) < b_half and abs(by) < b_half:
        ar, ag, ab, bf = _lerp4(alb, (bx + b_half) / b_p - 0.5, (b_half - by) / b_p - 0.5)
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
    TS = 32  # tiles keep the texture fetches of neighbouring pixels in cache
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


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def finish_frame(lin, exposure, bank, oy, ox, shot, read, lut, out, meter_step):
    """Exposure, sensor noise, clipping and the tone curve to 8 bits; returns the camera's meter
    reading: centre-weighted mean luminance of the exposed (clipped, noise-free) frame."""
    H, W = lin.shape[0], lin.shape[1]
    msum = 0.0
    mw = 0.0
    cx = 0.5 * W
    cy = 0.5 * H
    sig2 = 2.0 * (0.3 * W) ** 2
    r2 = read * read
    scale = LUT_SIZE - 1
    for y in range(H):
        meter_row = meter_step > 0 and y % meter_step == 0
        for x in range(W):
            for ch in range(3):
                e = lin[y, x, ch] * exposure
                if e < 0.0:
                    e = 0.0
                e2 = e + math.sqrt(shot * e + r2) * bank[y + oy, x + ox, ch]
                e2 = min(max(e2, 0.0), 1.0)
                out[y, x, ch] = lut[int(e2 * scale + 0.5)]
            if meter_row and x % meter_step == 0:
                wgt = math.exp(-((x - cx) ** 2 + (y - cy) ** 2) / sig2)
                lum = (0.2126 * min(lin[y, x, 0] * exposure, 1.0) + 0.7152 * min(lin[y, x, 1] * exposure, 1.0)
                       + 0.0722 * min(lin[y, x, 2] * exposure, 1.0))
                msum += wgt * lum
                mw += wgt
    return msum / mw if mw > 0 else 0.0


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
        self.XN, self.YN = grid if grid is not None else undistorted_grid(scene.K, scene.dist, W, H)
        px_per_mm = s.focal_px / s.camera_distance_mm
        if board is None:
            board = board_textures(scene, min(0.75 / px_per_mm, 0.25))
        self.alb, self.b_half = board
        self.b_p = 2 * self.b_half / self.alb.shape[1]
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
        self.P = scene.origin_s + Xg[..., None] * R[:, 0] + Yg[..., None] * R[:, 1]  # (n, n, 3) board frame
        # coarse board shading grid
        self.g_half = 110.0
        self.g_p = 4.0
        gx = np.arange(-self.g_half, self.g_half + 1e-9, self.g_p)
        GX, GY = np.meshgrid(gx, gx[::-1])
        self.G = np.stack([GX, GY, np.zeros_like(GX)], -1)
        self.lut = response_lut(rig.camera.response)
        rng = np.random.default_rng([s.seed, 99])
        self.pad = 64
        self.bank = rng.standard_normal((H + self.pad, W + self.pad, 3), dtype=np.float32)
        self.out_u8 = np.empty((H, W, 3), np.uint8)
        self.lin = np.empty((H, W, 3), np.float32)
        self.acc = np.empty((H, W, 3), np.float32)
        self.last_subframes = 1

    # -- per-frame pieces -----------------------------------------------------------------
    def sample_texture(self, C: NDArray, L: NDArray) -> NDArray[np.float32]:
        """Radiance of the sample in its own frame (n, n, 3) for camera centre C and LED L."""
        scene = self.scene
        P = self.P
        R = scene.R_tilt
        wi = L - P
        wi /= np.linalg.norm(wi, axis=-1, keepdims=True)
        wo = C - P
        wo /= np.linalg.norm(wo, axis=-1, keepdims=True)
        wi_s = wi @ R
        wo_s = wo @ R
        E = irradiance(scene, L, P)
        # shadow of the border (the board plane z = 0 outside the opening)
        t0 = -P[..., 2] / (L[2] - P[..., 2])
        Q = P[..., :2] + t0[..., None] * (L[:2] - P[..., :2])
        m = np.maximum(np.abs(Q[..., 0]), np.abs(Q[..., 1]))
        sh = np.clip(0.5 + (scene.rig.board.sample_size_mm / 2 - m) / self.s_p, 0.0, 1.0)
        if hasattr(self.material, "shade_frame"):
            img = self.material.shade_frame(wi_s, wo_s, X=self.X, Y=self.Y)
        else:
            img = self.material.shade(wi_s[None], wo_s[None], size=(self.s_n, self.s_n), pitch_mm=self.s_p)[0]
        img *= (E * sh).astype(np.float32)[..., None]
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
        R, t, C, L = self.pose(sl, frame)
        if C_L is not None:
            C, L = C_L
        Hb, Hs = plane_homographies(self.scene, R, t)
        S4 = self.board_shading(C, L)
        render_linear(self.XN, self.YN, Hb, Hs, self.scene.rig.board.sample_size_mm / 2,
                      self.alb, self.b_half, self.b_p, self.base_alb, S4, self.g_half, self.g_p,
                      tex, self.s_half, self.s_p, self.scene.colour, self.lin)
        if shutter > 0:
            self._blur(sl, frame, shutter, R, t)
        return self.lin

    def _blur(self, sl: SliceTruth, frame: int, shutter: float, R: NDArray, t: NDArray) -> None:
        """Average of the frame warped to sub-poses over the exposure (board-plane homographies)."""
        s = self.scene.settings
        K = self.scene.K
        Kinv = np.linalg.inv(K)
        to_board = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))
        t_mid = frame / s.fps
        Ms = []
        for tj in (t_mid - shutter / 2, t_mid + shutter / 2):
            Rj, tvj, _ = camera_pose(self.scene, sl, tj, frame)
            Ms.append(K @ np.column_stack([Rj[:, 0], Rj[:, 1], tvj]) @ to_board @ Kinv)
        # blur extent at the outer corners of the black ring (what processing looks at), in px
        b = self.scene.rig.board.black_outer_mm
        X = np.array([[-b, -b, 1], [b, -b, 1], [b, b, 1], [-b, b, 1.0]]).T
        M0 = K @ np.column_stack([R[:, 0], R[:, 1], t])
        q = M0 @ X
        q = q / q[2]
        p0 = Ms[0] @ q
        p1 = Ms[1] @ q
        blur_px = float(np.max(np.hypot(*(p0[:2] / p0[2] - p1[:2] / p1[2]))))
        self.last_blur_px = blur_px
        k = int(min(12, math.ceil(blur_px / 2.0) + 1))  # sub-poses at most 2 px apart at the black ring
        self.last_subframes = k
        if blur_px < 0.2:
            return
        acc = self.acc
        acc[...] = 0
        gx, gy = np.meshgrid(np.linspace(0, self.W - 1, 5), np.linspace(0, self.H - 1, 5))
        grid = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)])
        for j in range(k):
            tj = t_mid + shutter * ((j + 0.5) / k - 0.5)
            Rj, tvj, _ = camera_pose(self.scene, sl, tj, frame)
            M = K @ np.column_stack([Rj[:, 0], Rj[:, 1], tvj]) @ to_board @ Kinv
            # the sub-pose motion is a fraction of a degree: its homography is affine to < 0.01 px
            # over the frame, and an affine warp is twice as fast
            q = M @ grid
            A = np.linalg.lstsq(grid.T, (q[:2] / q[2]).T, rcond=None)[0].T
            cv2.accumulate(cv2.warpAffine(self.lin, A, (self.W, self.H), flags=cv2.INTER_LINEAR,
                                          borderMode=cv2.BORDER_REPLICATE), acc)
        np.multiply(acc, 1.0 / k, out=self.lin)

    def render(self, sl: SliceTruth, frame: int, tex: NDArray, *, exposure: float, shutter: float,
               noise: bool = True, noise_offset: tuple[int, int] = (0, 0), C_L=None) -> tuple[NDArray[np.uint8], float]:
        """Render frame ``frame`` of slice ``sl`` with sample texture ``tex``; returns (uint8 image, meter)."""
        s = self.scene.settings
        lin = self.render_lin(sl, frame, tex, shutter=shutter, C_L=C_L)
        meter = finish_frame(lin, float(exposure), self.bank, int(noise_offset[0]), int(noise_offset[1]),
                             float(s.noise_shot if noise else 0.0), float(s.noise_read if noise else 0.0),
                             self.lut, self.out_u8, 4)
        return self.out_u8, float(meter)

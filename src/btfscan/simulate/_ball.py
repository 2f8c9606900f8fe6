"""The light calibration recording of the virtual gantry: stills of a chrome ball (``docs/lights.md``).

For each LED the simulator takes ``GantrySettings.light_stills`` stills with that LED lit, at arm
positions evenly around the turn, the gears in the rig file's ``lights.kind`` coupling and the
camera at the lower elevation C1. A grey card replaces the sample and a chrome ball of
``ball_diameter_mm`` rests on it near the centre; the board around (border, black ring, dot,
chart) is rendered as in the slices, so that each still's pose can be measured from the border
(paper §IV-C). The ball is ray traced per pixel (4×4 sub-samples): a mirror with Schlick's
Fresnel term, reflecting the LED (a frosted emitter with a Gaussian radiance profile of
``led_size_deg``), the dark room above the board and the lit board below; the ball's shadow
falls on the card. The true LED directions go to ``truth/truth.toml`` (``[lights]``).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from btfscan.io import SliceEntry
from btfscan.simulate._gantry_render import SliceRenderer, finish_frame
from btfscan.simulate._gantry_scene import Scene, SliceTruth, camera_pose, irradiance, light_position

SUB = 4  # sub-samples per pixel and axis on the ball
ROOM = 0.004  # what the ball reflects of the dark room above the board (linear, relative)
BLACK_ALBEDO = 0.03


class _Card:
    """A matte grey card in place of the sample (Lambertian, the value convention's cos θi)."""

    name = "grey card"
    seed = 0

    def __init__(self, albedo: float):
        self.albedo = float(albedo)

    @staticmethod
    def texel_centres(size, pitch_mm, origin_mm=(0.0, 0.0)):
        H, W = (size, size) if isinstance(size, int) else size
        X = origin_mm[0] + (np.arange(W) + 0.5 - W / 2) * pitch_mm
        Y = origin_mm[1] + (H / 2 - np.arange(H) - 0.5) * pitch_mm
        return X, Y

    def shade_frame(self, wi, wo, *, X, Y, out=None):
        cos = np.clip(wi[..., 2], 0, None)[..., None]
        return np.repeat(self.albedo * cos, 3, axis=-1).astype(np.float32)


def _board_albedo(scene: Scene, card: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    b = scene.rig.board
    m = np.maximum(np.abs(x), np.abs(y))
    s = scene.settings
    return np.where(m < b.sample_size_mm / 2, card,
                    np.where(m <= b.border_outer_mm, s.white_albedo,
                             np.where(m <= b.black_outer_mm, BLACK_ALBEDO, s.base_albedo)))


def _sphere_hit(C: np.ndarray, d: np.ndarray, B: np.ndarray, r: float):
    """Ray parameter of the first hit of rays C + t·d (d unit, (..., 3)) with the sphere (B, r); NaN: miss."""
    oc = C - B
    b = d @ oc
    disc = b * b - (oc @ oc - r * r)
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    return np.where((disc > 0) & (t > 0), t, np.nan)


def ball_radiance(scene: Scene, S: np.ndarray, n: np.ndarray, d: np.ndarray, L: np.ndarray, *,
                  card: float) -> np.ndarray:
    """Linear value (the value convention's units, before the camera's colour) seen on the ball at
    points S with normals n along view rays d: Fresnel × (LED + room above, lit board below)."""
    s = scene.settings
    cosi = np.clip(-np.sum(d * n, axis=-1), 0.0, 1.0)
    refl = d + 2.0 * cosi[..., None] * n
    F = s.ball_reflectance + (1 - s.ball_reflectance) * (1 - cosi) ** 5
    to_led = L - S
    dist = np.linalg.norm(to_led, axis=-1)
    cosg = np.clip(np.sum(refl * to_led, axis=-1) / dist, -1.0, 1.0)
    gamma = np.arccos(cosg)
    sig = math.radians(s.led_size_deg)
    # a Gaussian emitter of irradiance E: peak radiance E/(2πσ²); a value is π × radiance
    E = irradiance(scene, L, S)
    led = E * np.exp(-0.5 * (gamma / sig) ** 2) / (2 * sig * sig)
    env = np.full(cosi.shape, ROOM)
    down = refl[..., 2] < -1e-6
    if np.any(down):
        Sd, rd = S[down], refl[down]
        t = -Sd[:, 2] / rd[:, 2]
        Q = Sd + t[:, None] * rd
        lq = L - Q
        cq = np.clip(lq[:, 2] / np.linalg.norm(lq, axis=-1), 0, None)
        env[down] = _board_albedo(scene, card, Q[:, 0], Q[:, 1]) * irradiance(scene, L, Q) * cq
    return F * (led + env)


def render_ball_still(scene: Scene, renderer: SliceRenderer, sl: SliceTruth, frame: int, B: np.ndarray, *,
                      card: float, exposure: float | None = None) -> tuple[np.ndarray, float, dict]:
    """One still (uint8 RGB, exposure, pose record) of slice-like recording ``sl`` at ``frame``."""
    s = scene.settings
    t = frame / s.fps
    R, tv, C = camera_pose(scene, sl, t, None)
    L = light_position(scene, sl, t)
    tex = renderer.sample_texture(C, L)
    lin = renderer.render_lin(sl, frame, tex, shutter=0.0, C_L=(C, L), tex_blurred=True).copy()
    if exposure is None:  # the camera's auto exposure, metered without the ball's highlight
        H, W = lin.shape[:2]
        c = lin[H // 4: 3 * H // 4, W // 4: 3 * W // 4]
        lum = 0.2126 * c[..., 0] + 0.7152 * c[..., 1] + 0.0722 * c[..., 2]
        exposure = s.ae_target * 2.0 ** s.exposure_compensation_ev / max(float(lum.mean()), 1e-6)
    r = s.ball_diameter_mm / 2
    u = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    sphere = np.concatenate([B + r * np.stack([np.cos(u) * np.cos(v), np.sin(u) * np.cos(v),
                                               np.full_like(u, np.sin(v))], -1)
                             for v in np.linspace(-np.pi / 2, np.pi / 2, 9)])
    ld = (sphere - L) / np.linalg.norm(sphere - L, axis=-1, keepdims=True)
    zc = -scene.depth_mm
    shadow = sphere + ((zc - sphere[:, 2]) / np.minimum(ld[:, 2], -1e-6))[:, None] * ld
    rv = cv2.Rodrigues(R)[0]
    grey = np.asarray(scene.colour, np.float64) @ np.ones(3)  # a neutral reflector under the LED
    half_opening = scene.rig.board.sample_size_mm / 2
    # the ball's shadow on the card, per pixel (it is smooth), then the ball, 4×4 sub-samples a pixel
    for pts, sub in ((shadow, 1), (sphere, SUB)):
        box = _pixel_box(pts, rv, tv, scene, lin.shape)
        if box is None:
            continue
        y0, y1, x0, x1 = box
        h, w = y1 - y0, x1 - x0
        d = _rays(renderer, R, box, sub)
        th = _sphere_hit(C, d, B, r)
        hit = np.isfinite(th)
        region = lin[y0:y1, x0:x1].astype(np.float64)
        if sub == 1:
            tc = (zc - C[2]) / d[..., 2]
            P = C + tc[..., None] * d
            toL = L - P
            toL /= np.linalg.norm(toL, axis=-1, keepdims=True)
            shadowed = (~hit & np.isfinite(_sphere_hit_many(P, toL, B, r))
                        & (np.maximum(np.abs(P[..., 0]), np.abs(P[..., 1])) < half_opening))
            region[shadowed] = ROOM * grey
        else:
            val = np.zeros(th.shape)
            if np.any(hit):
                S = C + th[hit][:, None] * d[hit]
                val[hit] = ball_radiance(scene, S, (S - B) / r, d[hit], L, card=card)
            hitf = hit.reshape(h, sub, w, sub).mean(axis=(1, 3))
            ball = val.reshape(h, sub, w, sub).mean(axis=(1, 3))
            region = region * (1 - hitf)[..., None] + ball[..., None] * grey
        lin[y0:y1, x0:x1] = region.astype(np.float32)
    H, W = lin.shape[:2]
    out = np.empty((H, W, 3), np.uint8)
    rng = np.random.default_rng([s.seed, 8282, sl.index, frame])
    finish_frame(lin, float(exposure), renderer.bank, int(rng.integers(0, renderer.pad)),
                 int(rng.integers(0, renderer.pad)), float(s.noise_shot), float(s.noise_read), renderer.lut, out, 0)
    rvec = cv2.Rodrigues(R)[0].ravel()
    rec = {"rvec": [float(v) for v in rvec], "tvec": [float(v) for v in tv], "camera": [float(v) for v in C],
           "light": [float(v) for v in L]}
    return out, float(exposure), rec


def _pixel_box(pts, rv, tv, scene: Scene, shape) -> tuple[int, int, int, int] | None:
    p, _ = cv2.projectPoints(pts, rv, tv, scene.K, scene.dist)
    p = p.reshape(-1, 2)
    H, W = shape[:2]
    x0, y0 = (max(0, int(np.floor(v)) - 3) for v in p.min(axis=0))
    x1, y1 = min(W, int(np.ceil(p[:, 0].max())) + 4), min(H, int(np.ceil(p[:, 1].max())) + 4)
    return (y0, y1, x0, x1) if x1 > x0 and y1 > y0 else None


def _rays(renderer: SliceRenderer, R: np.ndarray, box, sub: int) -> np.ndarray:
    """Unit board-frame rays (h·sub, w·sub, 3) through sub-pixel points of a pixel box."""
    y0, y1, x0, x1 = box
    off = (np.arange(sub) + 0.5) / sub - 0.5
    xs = (np.arange(x0, x1)[:, None] + off[None, :]).ravel().astype(np.float32)
    ys = (np.arange(y0, y1)[:, None] + off[None, :]).ravel().astype(np.float32)
    mx, my = np.meshgrid(xs, ys)
    xn = cv2.remap(renderer.XN, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    yn = cv2.remap(renderer.YN, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    d = np.stack([xn, yn, np.ones_like(xn)], -1) @ R  # board frame (rows of R are the camera axes)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return d


def _sphere_hit_many(P: np.ndarray, d: np.ndarray, B: np.ndarray, r: float) -> np.ndarray:
    """:func:`_sphere_hit` for rays of their own origins P (..., 3)."""
    oc = P - B
    b = np.sum(d * oc, axis=-1)
    disc = b * b - (np.sum(oc * oc, axis=-1) - r * r)
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    return np.where((disc > 0) & (t > 0), t, np.nan)


def render_light_stills(scene: Scene, black, out_dir: Path, *, grid=None, board=None) -> dict:
    """Write ``L1_*.png`` and ``L2_*.png`` into ``out_dir``; returns the truth of the recording
    (ball centre, each LED's true elevation and azimuth at φv = 0, the stills' poses)."""
    s, rig = scene.settings, scene.rig
    n = int(s.light_stills)
    if n <= 0:
        return {}
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([s.seed, 8181])
    r = s.ball_diameter_mm / 2
    off = rng.uniform(-1, 1, 2) if s.ball_offset_mm is None else np.asarray(s.ball_offset_mm, float)
    B = np.array([off[0], off[1], -scene.depth_mm + r])
    card = 0.45
    renderer = SliceRenderer(scene, _Card(card), black, grid=grid, board=board)
    g = rig.gantry
    kind = rig.lights.kind
    leds, stills = [], []
    for k in (0, 1):
        entry = SliceEntry(name=f"lights_L{k + 1}", kind=kind, light_elevation_deg=g.light_elevations_deg[k],
                           camera_elevation_deg=g.camera_elevations_deg[0], video="")
        azimuth_error = s.led_azimuth_offset_deg[k] + s.arm_offset_error_deg
        sl = SliceTruth(entry=entry, index=100 + k, speed_deg_s=360.0 / n * s.fps,
                        start_phi_v=g.start_camera_azimuth_deg + rng.uniform(0, 360.0 / n),
                        theta_v=entry.camera_elevation_deg + rng.uniform(-1, 1) * s.elevation_error_deg,
                        theta_i=entry.light_elevation_deg + s.led_elevation_offset_deg[k],
                        led_phi_error=azimuth_error, roll_deg=rng.uniform(-1, 1) * s.roll_error_deg,
                        aim_mm=tuple(rng.uniform(-1, 1, 2) * s.aim_error_mm), jitter=None, n_frames=n)
        exposure = None
        for j in range(n):
            img, exposure, rec = render_ball_still(scene, renderer, sl, j, B, card=card, exposure=exposure)
            name = f"L{k + 1}_{j:02d}.png"
            cv2.imwrite(str(out_dir / name), img[..., ::-1])
            stills.append({"file": name, "led": k + 1, **rec})
        leds.append({"name": f"L{k + 1}", "elevation_deg": float(sl.theta_i),
                     "azimuth_offset_deg": float(g.arm_offset_deg + azimuth_error)})
    return {"ball_centre_mm": [float(v) for v in B], "ball_diameter_mm": float(s.ball_diameter_mm),
            "arm_offset_deg": float(g.arm_offset_deg + s.arm_offset_error_deg),
            "leds": leds, "stills": stills}

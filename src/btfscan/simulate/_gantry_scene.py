"""Scene of the virtual gantry: settings, the true (hidden) rig, camera and light poses (paper §IV-A; docs/capture-format.md).

Board frame (mm): origin on the rotation axis in the border plane, +z up, +y towards the dot.
Camera poses follow OpenCV: X_cam = R·X_board + t, x right, y down, z forward (optical axis).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from btfscan.geometry import DEFAULT_ARM_OFFSET_DEG, vectors_to_angles, wrap_degrees
from btfscan.io import Rig, SliceEntry


@dataclass(frozen=True)
class GantrySettings:
    """Everything the simulator varies. Defaults are realistic; the truth records the drawn values.

    Errors marked "(random)" are drawn per capture (or per slice) from ``seed``; set them to 0 for
    a rig that matches its nominal values exactly.
    """

    seconds_per_slice: float = 30.0
    fps: float = 30.0
    resolution: tuple[int, int] = (1280, 720)
    arm_offset_deg: float = DEFAULT_ARM_OFFSET_DEG
    seed: int = 0
    camera_distance_mm: float = 250.0
    light_distance_mm: float = 250.0
    focal_px_1280: float = 3200.0  # focal length in px for a 1280-px-wide image (scaled with width)
    principal_offset_px_1280: tuple[float, float] = (6.0, -4.0)
    dist_coeffs: tuple[float, float, float, float, float] = (-0.20, 0.30, 0.0010, -0.0008, 0.0)
    sample_depth_mm: float | None = None  # below the border plane; None: random in [0.1, 0.5]
    sample_tilt_deg: tuple[float, float] | None = None  # about x, about y; None: random within ±0.5
    sample_margin_mm: float = 1.6  # sample texture beyond the border opening (parallax under the border)
    motor_speed_error: float = 0.03  # (random) relative speed error, uniform in ±this, per slice
    start_azimuth_error_deg: float = 0.5  # (random) camera azimuth at t = 0, per slice
    elevation_error_deg: float = 0.3  # (random) true camera / LED elevations vs nominal
    led_azimuth_error_deg: float = 0.2  # (random) LED azimuth vs the arm coupling
    # fixed errors of the two LEDs (L1, L2) on every slice each lights, on top of the random ones,
    # and of the arm offset α (the rig file keeps the nominal values): what the light calibration
    # recording measures (docs/lights.md)
    led_elevation_offset_deg: tuple[float, float] = (0.0, 0.0)
    led_azimuth_offset_deg: tuple[float, float] = (0.0, 0.0)
    arm_offset_error_deg: float = 0.0
    # the light calibration recording (calibration/lights/): stills of a chrome ball per LED
    light_stills: int = 12  # stills per LED, at arm positions evenly around the turn; 0: none
    ball_diameter_mm: float = 15.0
    ball_offset_mm: tuple[float, float] | None = None  # ball centre off the board centre; None: random within ±1
    ball_reflectance: float = 0.04  # at normal incidence, Schlick's Fresnel towards grazing: a black glossy (ceramic) ball; chrome: 0.6
    led_size_deg: float = 0.6  # angular std of the frosted LED's radiance profile seen from the board
    roll_error_deg: float = 0.3  # (random) camera roll about its axis
    aim_error_mm: float = 0.5  # (random) where the optical axis meets the board
    jitter_rot_deg: float = 0.015  # vibration: std of the camera's rotation per frame
    jitter_trans_mm: float = 0.02  # vibration: std of the camera centre per frame and axis
    jitter_corr: float = 0.6  # vibration: AR(1) correlation from frame to frame
    shutter_s: float = 1.0 / 60.0  # exposure time (motion blur); 0 = no blur
    auto_exposure: bool = True
    ae_speed: float = 0.35  # fraction of the log-brightness error corrected per frame
    exposure_compensation_ev: float = -0.667
    ae_target: float = 0.18  # metered linear mean at 0 EV
    fixed_exposure: float = 1.0  # used when auto_exposure is False
    noise_shot: float = 2.0e-4  # variance per unit linear signal (signal in [0, 1] = clip level)
    noise_read: float = 0.002  # read-noise std (linear)
    jpeg_qscale: int = 3  # M-JPEG quantiser scale (2 best .. 31 worst)
    # the videos as a camera writes them (docs/capture-format.md): codec mjpeg | h264 | hevc, container
    # avi | mp4 | mov | mts, YCbCr range limited | full and matrix bt601 | bt709 ("auto": the codec's
    # usual: M-JPEG full-range BT.601, H.264/HEVC limited-range BT.709), all tagged in the stream
    codec: str = "mjpeg"
    container: str = "avi"
    video_range: str = "auto"
    video_matrix: str = "auto"
    video_crf: int = 16  # H.264/HEVC constant-rate quality (x264/x265 CRF; lower is better)
    gop_seconds: float = 1.0  # H.264/HEVC key frame interval (cameras: 0.5-1 s)
    display_rotation_deg: int = 0  # frames stored turned by −this, with a display matrix turning them back
    # share of frames the camera drops (at random, seeded; never the first or last): the others keep
    # their capture times as timestamps, a variable frame rate as phones record
    dropped_frames: float = 0.0
    led_colour: tuple[float, float, float] = (1.0, 0.97, 0.92)
    camera_matrix_rgb: tuple[tuple[float, float, float], ...] = (
        (1.04, -0.03, -0.01), (-0.02, 1.03, -0.01), (0.00, -0.04, 1.08))
    white_albedo: float = 0.88
    base_albedo: float = 0.30
    # the colour chart's patches as the camera sees them, relative to the chart file's values
    # (targets/chart.toml): 1 the chart as made; 0 a chart covered by a matte black card (never
    # visible); 40 a chart far too bright for the exposure, clipped in every frame
    chart_gain: float = 1.0
    led_beam_deg: float = 20.0  # full width at half maximum of the frosted 20° optics
    # the material and the board's shading are rendered exactly at key frames at most this many
    # degrees of arm rotation apart and blended linearly between (0: every frame). At 6° the
    # blended frames differ from exact ones by 0.2-0.6 % RMS (glossy materials) to 3 % (fabric38,
    # whose micro-parallax ghosts) on the sample and < 1 % on the black reference
    shade_step_deg: float = 6.0
    render_pitch_mm: float | None = None  # sample texture pitch; None: about one camera pixel
    render_supersample: int = 1  # point samples per texel and axis, averaged (pixel-area integration)
    calibration_views: int = 14
    truth_size: int = 300  # texels of truth/reference.zarr over the crop
    write_truth: bool = True
    workers: int = 2

    @property
    def frames_per_slice(self) -> int:
        return int(round(self.seconds_per_slice * self.fps))

    @property
    def shade_every(self) -> int:
        """Frames between key frames (see ``shade_step_deg``)."""
        deg_per_frame = 360.0 / max(self.frames_per_slice, 1)
        return max(1, int(self.shade_step_deg / deg_per_frame + 1e-9))

    @property
    def focal_px(self) -> float:
        return self.focal_px_1280 * self.resolution[0] / 1280.0

    def replace(self, **kw) -> "GantrySettings":
        return dataclasses.replace(self, **kw)


@dataclass
class SliceTruth:
    """True motion of one slice (drawn from the seed)."""

    entry: SliceEntry
    index: int  # recording order
    speed_deg_s: float  # true camera-arm speed (signed: + is ccw)
    start_phi_v: float
    theta_v: float  # true camera elevation
    theta_i: float  # true LED elevation
    led_phi_error: float
    roll_deg: float
    aim_mm: tuple[float, float]  # aim offset in the arm frame (radial, tangential)
    jitter: NDArray[np.float64] = field(repr=False, default=None)  # (N, 6) rot (rad) + trans (mm)
    n_frames: int = 0  # frames recorded: at least seconds × fps, and at least one full turn


@dataclass
class Scene:
    settings: GantrySettings
    rig: Rig
    K: NDArray[np.float64]
    dist: NDArray[np.float64]
    depth_mm: float
    tilt_deg: tuple[float, float]
    R_tilt: NDArray[np.float64]  # columns: sample x, y, normal in the board frame
    origin_s: NDArray[np.float64]  # sample-frame origin in the board frame
    slices: list[SliceTruth]
    colour: NDArray[np.float64]  # 3x3: linear scene RGB (times LED colour) -> camera RGB


def _rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def build_scene(settings: GantrySettings, rig: Rig) -> Scene:
    """Draw the hidden true rig from ``settings.seed``."""
    s = settings
    rng = np.random.default_rng([s.seed, 7771])
    W, H = s.resolution
    f = s.focal_px
    sc = W / 1280.0
    K = np.array([[f, 0, W / 2 - 0.5 + s.principal_offset_px_1280[0] * sc],
                  [0, f, H / 2 - 0.5 + s.principal_offset_px_1280[1] * sc], [0, 0, 1.0]])
    dist = np.asarray(s.dist_coeffs, np.float64)
    depth = float(rng.uniform(0.1, 0.5)) if s.sample_depth_mm is None else float(s.sample_depth_mm)
    tilt = tuple(rng.uniform(-0.5, 0.5, 2)) if s.sample_tilt_deg is None else tuple(map(float, s.sample_tilt_deg))
    R_tilt = _rot_y(math.radians(tilt[1])) @ _rot_x(math.radians(tilt[0]))
    slices = []
    lows = rig.gantry.light_elevations_deg[0]
    for k, e in enumerate(rig.slices):
        led = 0 if math.isclose(e.light_elevation_deg, lows) else 1
        sgn = 1.0 if e.camera_rotation == "ccw" else -1.0
        speed = sgn * 360.0 / s.seconds_per_slice * (1 + rng.uniform(-1, 1) * s.motor_speed_error)
        # the operator stops the recording once the arm has come round: a slow motor's video runs
        # longer (processing needs the whole turn), a fast one's is not cut short
        n = max(s.frames_per_slice, math.ceil(360.0 / abs(speed) * s.fps - 1e-6))
        jit = np.zeros((n, 6))
        sd = np.array([math.radians(s.jitter_rot_deg)] * 3 + [s.jitter_trans_mm] * 3)
        if np.any(sd > 0):
            a = s.jitter_corr
            jrng = np.random.default_rng([s.seed, 555, k])  # own stream: other draws do not depend on it
            eps = jrng.standard_normal((n, 6)) * sd * math.sqrt(1 - a * a)
            jit[0] = jrng.standard_normal(6) * sd
            for i in range(1, n):
                jit[i] = a * jit[i - 1] + eps[i]
        slices.append(SliceTruth(
            entry=e, index=k, speed_deg_s=speed,
            start_phi_v=rig.gantry.start_camera_azimuth_deg + rng.uniform(-1, 1) * s.start_azimuth_error_deg,
            theta_v=e.camera_elevation_deg + rng.uniform(-1, 1) * s.elevation_error_deg,
            theta_i=e.light_elevation_deg + rng.uniform(-1, 1) * s.elevation_error_deg
            + s.led_elevation_offset_deg[led],
            led_phi_error=rng.uniform(-1, 1) * s.led_azimuth_error_deg + s.led_azimuth_offset_deg[led]
            + s.arm_offset_error_deg,
            roll_deg=rng.uniform(-1, 1) * s.roll_error_deg,
            aim_mm=tuple(rng.uniform(-1, 1, 2) * s.aim_error_mm),
            jitter=jit, n_frames=n,
        ))
    colour = np.asarray(s.camera_matrix_rgb, np.float64) @ np.diag(s.led_colour)
    return Scene(settings=s, rig=rig, K=K, dist=dist, depth_mm=depth, tilt_deg=tilt, R_tilt=R_tilt,
                 origin_s=np.array([0.0, 0.0, -depth]), slices=slices, colour=colour)


def _look_at(C: NDArray, target: NDArray, roll_deg: float) -> NDArray:
    z = target - C
    z /= np.linalg.norm(z)
    down = np.array([0.0, 0.0, -1.0])
    y = down - (down @ z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    r = math.radians(roll_deg)
    x, y = math.cos(r) * x + math.sin(r) * y, -math.sin(r) * x + math.cos(r) * y
    return np.stack([x, y, z])  # rows: camera axes in the board frame


def phi_v_at(sl: SliceTruth, t: float | NDArray) -> NDArray:
    """True camera-arm azimuth (degrees, unwrapped) at time t."""
    return sl.start_phi_v + sl.speed_deg_s * np.asarray(t, np.float64)


def light_azimuth(scene: Scene, sl: SliceTruth, phi_v: float | NDArray) -> NDArray:
    a = scene.rig.gantry.arm_offset_deg
    pv = np.asarray(phi_v, np.float64)
    base = pv + a if sl.entry.kind == "axial" else 360.0 + a - pv
    return base + sl.led_phi_error


def camera_pose(scene: Scene, sl: SliceTruth, t: float, frame: int | None) -> tuple[NDArray, NDArray, NDArray]:
    """(R, tvec, C): board->camera rotation, translation and camera centre (mm) at time t.

    ``frame`` selects the vibration jitter (None: no jitter)."""
    D = scene.settings.camera_distance_mm
    pv = math.radians(float(phi_v_at(sl, t)))
    tv = math.radians(sl.theta_v)
    radial = np.array([math.cos(pv), math.sin(pv), 0.0])
    tangential = np.array([-math.sin(pv), math.cos(pv), 0.0])
    C = D * np.array([math.sin(tv) * math.cos(pv), math.sin(tv) * math.sin(pv), math.cos(tv)])
    target = sl.aim_mm[0] * radial + sl.aim_mm[1] * tangential
    R = _look_at(C, target, sl.roll_deg)
    if frame is not None and sl.jitter is not None:
        j = sl.jitter[min(frame, len(sl.jitter) - 1)]
        Rj, _ = cv2.Rodrigues(j[:3].reshape(3, 1))
        R = Rj @ R
        C = C + j[3:]
    return R, -R @ C, C


def light_position(scene: Scene, sl: SliceTruth, t: float) -> NDArray:
    D = scene.settings.light_distance_mm
    pi = math.radians(float(light_azimuth(scene, sl, phi_v_at(sl, t))))
    ti = math.radians(sl.theta_i)
    return D * np.array([math.sin(ti) * math.cos(pi), math.sin(ti) * math.sin(pi), math.cos(ti)])


def irradiance(scene: Scene, L: NDArray, P: NDArray) -> NDArray:
    """Irradiance on a surface facing the LED at points P (..., 3): I·g(ψ)/r², 1 at the origin."""
    d = P - L
    r2 = np.sum(d * d, axis=-1)
    axis = -L / np.linalg.norm(L)
    cospsi = np.clip(np.sum(d * axis, axis=-1) / np.sqrt(r2), -1, 1)
    psi = np.degrees(np.arccos(cospsi))
    half = scene.settings.led_beam_deg / 2
    g = np.exp(-math.log(2) * (psi / half) ** 2)
    return float(L @ L) * g / r2


def centre_directions(scene: Scene, C: NDArray, L: NDArray) -> tuple[float, float, float, float]:
    """Exact (θi, φi, θv, φv) at the sample centre in the sample's own frame (degrees)."""
    wi = (L - scene.origin_s) @ scene.R_tilt
    wo = (C - scene.origin_s) @ scene.R_tilt
    ti, pi = vectors_to_angles(wi)
    tv, pv = vectors_to_angles(wo)
    return float(ti), float(pi), float(tv), float(pv)


def plane_homographies(scene: Scene, R: NDArray, t: NDArray) -> tuple[NDArray, NDArray]:
    """Maps from normalised camera coordinates (x, y, 1) to (board plane x, y) and (sample plane x, y)."""
    Hb = np.column_stack([R[:, 0], R[:, 1], t])
    e1, e2 = scene.R_tilt[:, 0], scene.R_tilt[:, 1]
    Hs = np.column_stack([R @ e1, R @ e2, R @ scene.origin_s + t])
    return np.linalg.inv(Hb), np.linalg.inv(Hs)


def nominal_phi_v(scene: Scene, sl: SliceTruth, t: NDArray) -> NDArray:
    sgn = 1.0 if sl.entry.camera_rotation == "ccw" else -1.0
    return wrap_degrees(scene.rig.gantry.start_camera_azimuth_deg + sgn * 360.0 / scene.settings.seconds_per_slice * t)

"""The virtual gantry: ``btfscan simulate`` writes a capture folder (paper §IV-A/B; docs/capture-format.md).

>>> s = GantrySettings(seconds_per_slice=2, fps=10)
>>> s.frames_per_slice
20
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import os
import shutil
import signal
import time
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import cv2
import numba
import numpy as np
import tomli_w
from tqdm import tqdm

from btfscan import __version__
from btfscan._errors import BtfscanError
from btfscan.geometry import DEFAULT_PITCH_MM
from btfscan.io import (
    Calibration,
    Rig,
    default_chart_path,
    default_rig,
    save_rig,
    write_truth_frames,
)
from btfscan.io import black_reference_brdf, write_utia_brdf
from btfscan.io import check_output, commit_output, prepare_output
from btfscan.simulate._ball import render_light_stills
from btfscan.simulate._gantry_render import (
    SliceRenderer,
    board_textures,
    encode_response,
    undistorted_grid,
)
from btfscan.simulate._gantry_scene import (
    GantrySettings,
    Scene,
    SliceTruth,
    build_scene,
    camera_pose,
    centre_directions,
    irradiance,
    light_position,
    nominal_phi_v,
)

__all__ = ["GantrySettings", "simulate", "make_rig", "load_material"]


# --------------------------------------------------------------------------------------------
# material
# --------------------------------------------------------------------------------------------
class _StandIn:
    """Stand-in material (used only if btfscan.materials is missing): Lambert checker + Blinn."""

    name = "stand-in"
    seed = 0

    @staticmethod
    def texel_centres(size, pitch_mm=DEFAULT_PITCH_MM, origin_mm=(0.0, 0.0)):
        H, W = (size, size) if isinstance(size, int) else size
        X = origin_mm[0] + (np.arange(W) + 0.5 - W / 2) * pitch_mm
        Y = origin_mm[1] + (H / 2 - np.arange(H) - 0.5) * pitch_mm
        return X, Y

    def shade_frame(self, wi, wo, *, X, Y, out=None):
        Xg, Yg = np.meshgrid(X, Y)
        chk = ((np.floor(Xg / 1.0) + np.floor(Yg / 1.0)) % 2)[..., None]
        alb = np.where(chk > 0, np.array([0.6, 0.3, 0.2]), np.array([0.2, 0.4, 0.6]))
        h = wi + wo
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        cos = np.clip(wi[..., 2], 0, None)[..., None]
        spec = 0.2 * np.clip(h[..., 2], 0, 1)[..., None] ** 50
        return ((alb + spec) * cos).astype(np.float32)


def load_material(name: str, *, seed: int = 0):
    try:
        from btfscan.materials import get_material
    except ImportError:  # pragma: no cover - only before the materials package exists
        return _StandIn()
    return get_material(name, seed=seed)


# --------------------------------------------------------------------------------------------
# rig file of a simulated capture
# --------------------------------------------------------------------------------------------
def make_rig(settings: GantrySettings) -> Rig:
    """The rig file a user of this (simulated) rig would write: nominal values only."""
    rig = default_rig()
    return dataclasses.replace(
        rig,
        name="btfscan virtual gantry",
        notes=f"simulated by btfscan {__version__} (btfscan simulate)",
        gantry=dataclasses.replace(rig.gantry, arm_offset_deg=float(settings.arm_offset_deg),
                                   camera_distance_mm=float(settings.camera_distance_mm),
                                   light_distance_mm=float(settings.light_distance_mm),
                                   led_beam_deg=float(settings.led_beam_deg),
                                   speed_deg_s=360.0 / float(settings.seconds_per_slice)),
        camera=dataclasses.replace(rig.camera, resolution=tuple(int(v) for v in settings.resolution),
                                   fps=float(settings.fps), auto_exposure=bool(settings.auto_exposure),
                                   exposure_compensation_ev=float(settings.exposure_compensation_ev),
                                   codec=video_format(settings)[0]),
        slices=tuple(dataclasses.replace(e, video=str(Path(e.video).with_suffix(CONTAINERS[settings.container][1])))
                     for e in rig.slices),
    )


# --------------------------------------------------------------------------------------------
# per-process state (of this process, or of each spawned worker)
# --------------------------------------------------------------------------------------------
_STATE: dict[str, Any] = {}


#: containers the simulator writes: FFmpeg format and file extension (docs/capture-format.md)
CONTAINERS = {"avi": ("avi", ".avi"), "mp4": ("mp4", ".mp4"), "mov": ("mov", ".mov"), "mts": ("mpegts", ".mts")}
CODECS = {"mjpeg": "mjpeg", "h264": "libx264", "hevc": "libx265"}
#: codec and container pairs FFmpeg cannot write (M-JPEG is not carried in MPEG-TS, HEVC not in AVI)
_UNSUPPORTED = {("mjpeg", "mts"), ("hevc", "avi")}


def video_format(settings: GantrySettings) -> tuple[str, str, str, str]:
    """(codec, container, range, matrix) of the simulated videos, 'auto' resolved: M-JPEG full
    range BT.601, H.264/HEVC limited range BT.709, as cameras write them (docs/capture-format.md).

    >>> video_format(GantrySettings(codec="h264", container="mp4"))
    ('h264', 'mp4', 'limited', 'bt709')
    """
    s = settings
    if s.codec not in CODECS:
        raise BtfscanError(f"codec {s.codec!r}: expected one of {', '.join(map(repr, CODECS))}")
    if s.container not in CONTAINERS:
        raise BtfscanError(f"container {s.container!r}: expected one of {', '.join(map(repr, CONTAINERS))}")
    if (s.codec, s.container) in _UNSUPPORTED:
        raise BtfscanError(f"codec {s.codec!r} cannot be written in container {s.container!r} "
                           "(M-JPEG: avi, mp4, mov; HEVC: mp4, mov, mts)")
    rng = s.video_range if s.video_range != "auto" else ("full" if s.codec == "mjpeg" else "limited")
    mat = s.video_matrix if s.video_matrix != "auto" else ("bt601" if s.codec == "mjpeg" else "bt709")
    if rng not in ("limited", "full"):
        raise BtfscanError(f"video range {s.video_range!r}: expected 'auto', 'limited' or 'full'")
    if mat not in ("bt601", "bt709"):
        raise BtfscanError(f"video matrix {s.video_matrix!r}: expected 'auto', 'bt601' or 'bt709'")
    if int(s.display_rotation_deg) % 90:
        raise BtfscanError(f"display rotation {s.display_rotation_deg}: expected a multiple of 90 degrees")
    if not 0.0 <= s.dropped_frames < 0.5:
        raise BtfscanError(f"dropped frames {s.dropped_frames}: expected a share from 0 to below 0.5")
    if s.dropped_frames and s.container == "avi":
        raise BtfscanError("dropped frames: a variable frame rate needs timestamps, which AVI does not keep; "
                           "expected container mp4, mov or mts")
    return s.codec, s.container, rng, mat


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _rgb_to_yuv420(rgb, kr, kb, full, Y, U, V):  # pragma: no cover - compiled
    """YCbCr 4:2:0 planes of 8-bit RGB with matrix (kr, kb), full or limited range, chroma from
    the mean of each 2×2 block; rounded."""
    H, W = rgb.shape[0], rgb.shape[1]
    kg = 1.0 - kr - kb
    ys, yo, cs = (1.0, 0.0, 1.0) if full else (219.0 / 255.0, 16.0, 224.0 / 255.0)
    for y in range(H):
        for x in range(W):
            v = kr * rgb[y, x, 0] + kg * rgb[y, x, 1] + kb * rgb[y, x, 2]
            Y[y, x] = np.uint8(min(max(yo + ys * v + 0.5, 0.0), 255.0))
    for j in range(H // 2):
        for i in range(W // 2):
            r = 0.25 * (float(rgb[2 * j, 2 * i, 0]) + rgb[2 * j, 2 * i + 1, 0] + rgb[2 * j + 1, 2 * i, 0]
                        + rgb[2 * j + 1, 2 * i + 1, 0])
            g = 0.25 * (float(rgb[2 * j, 2 * i, 1]) + rgb[2 * j, 2 * i + 1, 1] + rgb[2 * j + 1, 2 * i, 1]
                        + rgb[2 * j + 1, 2 * i + 1, 1])
            b = 0.25 * (float(rgb[2 * j, 2 * i, 2]) + rgb[2 * j, 2 * i + 1, 2] + rgb[2 * j + 1, 2 * i, 2]
                        + rgb[2 * j + 1, 2 * i + 1, 2])
            lum = kr * r + kg * g + kb * b
            U[j, i] = np.uint8(min(max(128.0 + cs * (b - lum) / (2 * (1 - kb)) + 0.5, 0.0), 255.0))
            V[j, i] = np.uint8(min(max(128.0 + cs * (r - lum) / (2 * (1 - kr)) + 0.5, 0.0), 255.0))


class _VideoWriter:
    """One slice's video as the settings' camera writes it: codec, container, range and matrix
    (tagged in the stream), key frame interval and display rotation."""

    def __init__(self, path: Path, settings: GantrySettings):
        from av.video.reformatter import ColorRange, Colorspace

        codec, box, rng, mat = video_format(settings)
        self.full, self.rot = rng == "full", int(settings.display_rotation_deg) % 360
        self.kr, self.kb = (0.299, 0.114) if mat == "bt601" else (0.2126, 0.0722)
        self.native = codec == "mjpeg" and self.full and mat == "bt601"  # the renderer's own JFIF planes
        self.container = av.open(str(path), mode="w", format=CONTAINERS[box][0])
        rate = Fraction(settings.fps).limit_denominator(1001)
        st = self.container.add_stream(CODECS[codec], rate=rate)
        W, H = settings.resolution
        if self.rot in (90, 270):
            W, H = H, W
        st.width, st.height = W, H
        cc = st.codec_context
        self.pix = ("yuvj420p" if self.full else "yuv420p") if codec == "mjpeg" else "yuv420p"
        st.pix_fmt = self.pix
        cc.color_range = ColorRange.JPEG if self.full else ColorRange.MPEG
        cc.colorspace = Colorspace.ITU601 if mat == "bt601" else Colorspace.ITU709
        cc.color_primaries = cc.color_trc = 6 if mat == "bt601" else 1
        gop = max(1, int(round(settings.gop_seconds * settings.fps)))
        if codec == "mjpeg":
            cc.flags |= av.codec.context.Flags.qscale if hasattr(av.codec.context, "Flags") else 0
            cc.qmin = cc.qmax = int(settings.jpeg_qscale)
            if not self.full:
                cc.options = {"strict": "-1"}  # limited-range M-JPEG is non-standard JPEG
        elif codec == "h264":
            st.options = {"crf": str(int(settings.video_crf)), "preset": "veryfast", "g": str(gop)}
        else:
            st.options = {"crf": str(int(settings.video_crf)), "preset": "ultrafast",
                          "x265-params": f"log-level=error:keyint={gop}:min-keyint={gop}"}
        if self.rot:
            st.set_display_rotation(self.rot)
        self.stream, self.cc = st, cc
        self.planes = np.empty((H * 3 // 2, W), np.uint8)
        self.n = 0

    def write(self, renderer: SliceRenderer, pts: int | None = None) -> None:
        if self.native and not self.rot:
            # JFIF YCbCr 4:2:0 computed by the renderer is what the encoder would convert rgb24 to
            buf = renderer.yuvj420()
        else:
            rgb = np.rot90(renderer.out_u8, -self.rot // 90) if self.rot else renderer.out_u8
            H, W = rgb.shape[:2]
            flat = self.planes.reshape(-1)
            Y = flat[: H * W].reshape(H, W)
            U = flat[H * W: H * W + H * W // 4].reshape(H // 2, W // 2)
            V = flat[H * W + H * W // 4:].reshape(H // 2, W // 2)
            _rgb_to_yuv420(np.ascontiguousarray(rgb), self.kr, self.kb, self.full, Y, U, V)
            buf = self.planes
        vf = av.VideoFrame.from_ndarray(buf, format=self.pix)
        vf.pts = self.n if pts is None else int(pts)  # the frame's capture time in frames of the rate
        vf.color_range, vf.colorspace = self.cc.color_range, self.cc.colorspace
        self.n += 1
        for pkt in self.stream.encode(vf):
            self.container.mux(pkt)

    def close(self, *, flush: bool = True) -> None:
        if flush:
            for pkt in self.stream.encode():
                self.container.mux(pkt)
        self.container.close()


def _auto_exposure_target(s: GantrySettings) -> float:
    return s.ae_target * 2.0 ** s.exposure_compensation_ev


def render_slice(scene: Scene, sl: SliceTruth, renderer: SliceRenderer, video: Path | None, *,
                 counter=None, frames: range | None = None) -> dict[str, np.ndarray]:
    """Render every frame of slice ``sl`` (to ``video`` if given); returns its truth columns."""
    s = scene.settings
    frames = frames if frames is not None else range(sl.n_frames)
    rng = np.random.default_rng([s.seed, 1000 + sl.index])
    target = _auto_exposure_target(s)
    every = max(1, int(s.shade_every))
    cols: dict[str, list] = {c: [] for c in (
        "frame", "time_s", "exposure", "shutter_s", "rvec_x", "rvec_y", "rvec_z", "tvec_x", "tvec_y",
        "tvec_z", "camera_x", "camera_y", "camera_z", "light_x", "light_y", "light_z", "theta_i", "phi_i",
        "theta_v", "phi_v", "nominal_phi_v", "nominal_phi_i", "irradiance")}
    writer = _VideoWriter(video, s) if video is not None else None
    dropped = np.zeros(sl.n_frames, bool)  # frames the camera drops (a variable frame rate)
    if s.dropped_frames > 0 and sl.n_frames > 2:
        dropped[1:-1] = np.random.default_rng([s.seed, 2000 + sl.index]).random(sl.n_frames - 2) < s.dropped_frames
    written = int(np.count_nonzero(~dropped[: frames[0]])) if len(frames) else 0  # index of the next one in the video
    key_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    shutter = s.shutter_s

    def key_layers(k: int) -> tuple[np.ndarray, np.ndarray]:
        """Sample radiance (motion-blurred) and board shading at key frame k."""
        if k not in key_cache:
            tk = k / s.fps
            _, _, C = camera_pose(scene, sl, tk, k)
            L = light_position(scene, sl, tk)
            tex_k = renderer.sample_texture(C, L)
            if shutter > 0:
                tex_k = renderer.blur_sample(sl, tex_k, shutter)
            key_cache[k] = (tex_k, renderer.board_shading(C, L))
            for old in [j for j in key_cache if j < k - every]:
                del key_cache[old]
        return key_cache[k]

    try:
        exposure = s.fixed_exposure
        first = frames[0] if len(frames) else 0
        if s.auto_exposure:  # the camera has settled before the motor starts
            t0, g0 = key_layers((first // every) * every)
            exposure = 1.0
            for _ in range(4):
                _, m = renderer.render(sl, first, t0, exposure=exposure, shutter=shutter, noise=False, shading=g0,
                                       tex_blurred=True)
                exposure *= target / max(m, 1e-6)
        for f in frames:
            # the material and the board's shading are rendered exactly every `every` frames and
            # blended linearly in between (they change slowly with the arm's angle)
            ka = (f // every) * every
            kb = min(ka + every, sl.n_frames - 1)
            Ta, Ga = key_layers(ka)
            if kb == ka or f == ka:
                tex, shade = Ta, Ga
            else:
                Tb, Gb = key_layers(kb)
                a = np.float32((f - ka) / (kb - ka))
                tex, shade = Ta + a * (Tb - Ta), Ga + a * (Gb - Ga)
            off = (int(rng.integers(0, renderer.pad)), int(rng.integers(0, renderer.pad)))
            img, meter = renderer.render(sl, f, tex, exposure=exposure, shutter=shutter, noise_offset=off,
                                         shading=shade, tex_blurred=True)
            if dropped[f]:  # rendered (the exposure control saw it) but not recorded
                if s.auto_exposure:
                    exposure *= (target / max(meter, 1e-6)) ** s.ae_speed
                if counter is not None:
                    with counter.get_lock():
                        counter.value += 1
                continue
            if writer is not None:
                writer.write(renderer, pts=f)
            t = f / s.fps
            R, tv, C, L = renderer.pose(sl, f)  # camera_pose and light_position at t, as rendered
            rvec, _ = cv2.Rodrigues(R)
            ti, pi, thv, pv = centre_directions(scene, C, L)
            E0 = float(irradiance(scene, L, scene.origin_s))
            npv = float(nominal_phi_v(scene, sl, np.array(t)))
            a_ = scene.rig.gantry.arm_offset_deg
            npi = (npv + a_) % 360.0 if sl.entry.kind == "axial" else (360.0 + a_ - npv) % 360.0
            for name, v in (("frame", written), ("time_s", t), ("exposure", exposure), ("shutter_s", s.shutter_s),
                            ("rvec_x", rvec[0, 0]), ("rvec_y", rvec[1, 0]), ("rvec_z", rvec[2, 0]),
                            ("tvec_x", tv[0]), ("tvec_y", tv[1]), ("tvec_z", tv[2]),
                            ("camera_x", C[0]), ("camera_y", C[1]), ("camera_z", C[2]),
                            ("light_x", L[0]), ("light_y", L[1]), ("light_z", L[2]),
                            ("theta_i", ti), ("phi_i", pi), ("theta_v", thv), ("phi_v", pv),
                            ("nominal_phi_v", npv), ("nominal_phi_i", npi), ("irradiance", E0)):
                cols[name].append(v)
            written += 1
            if s.auto_exposure:
                exposure *= (target / max(meter, 1e-6)) ** s.ae_speed
            if counter is not None:
                with counter.get_lock():
                    counter.value += 1
        if writer is not None:
            writer.close()
            writer = None
    finally:
        if writer is not None:
            writer.close(flush=False)
    out = {k: np.asarray(v, np.float64) for k, v in cols.items()}
    out["frame"] = out["frame"].astype(np.int64)
    out["slice"] = np.full(len(out["frame"]), sl.index, np.int64)
    return out


def _init_worker(settings: GantrySettings, rig: Rig, material: str, root: Path, counter) -> None:
    """Per-process state of a (spawned) render worker, rebuilt from the settings and the seed."""
    # Ctrl-C reaches the whole process group: the parent alone handles it (ends the pool, removes
    # the .partial, exits 130), so the workers do not each print a traceback
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # one thread per worker: the workers already fill the cores
    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    scene = build_scene(settings, rig)
    W, H = settings.resolution
    px_per_mm = settings.focal_px / settings.camera_distance_mm
    _STATE.update(scene=scene, material=load_material(material, seed=settings.seed), black=black_reference_brdf(),
                  grid=undistorted_grid(scene.K, scene.dist, W, H),
                  board=board_textures(scene, min(0.75 / px_per_mm, 0.25)), root=root, counter=counter)


def _worker(k: int) -> tuple[int, dict]:
    st = _STATE
    scene: Scene = st["scene"]
    sl = scene.slices[k]
    renderer = SliceRenderer(scene, st["material"], st["black"], grid=st["grid"], board=st["board"])
    return k, render_slice(scene, sl, renderer, st["root"] / sl.entry.video, counter=st.get("counter"))


# --------------------------------------------------------------------------------------------
# calibration recording
# --------------------------------------------------------------------------------------------
def render_calibration(scene: Scene, grid, out_dir: Path) -> list[dict]:
    """Checkerboard stills from several poses (PNG, 8-bit, same camera); returns their true poses."""
    s = scene.settings
    cal: Calibration = scene.rig.calibration
    rng = np.random.default_rng([s.seed, 4242])
    XN, YN = grid
    W, H = s.resolution
    cols, rows = cal.inner_corners
    sq = cal.square_mm
    bw, bh = (cols + 1) * sq, (rows + 1) * sq  # the checkered area
    margin = sq
    out_dir.mkdir(parents=True, exist_ok=True)
    poses = []
    fmm = s.focal_px / s.camera_distance_mm  # px per mm at the nominal distance
    lut_resp = scene.rig.camera.response
    for v in range(s.calibration_views):
        for _attempt in range(50):
            tilt = np.radians(rng.uniform(-35, 35, 2))
            spin = math.radians(rng.uniform(-30, 30) + (90 if v % 3 == 2 else 0))
            Rb = cv2.Rodrigues(np.array([tilt[0], tilt[1], 0.0]))[0] @ cv2.Rodrigues(np.array([0, 0, spin]))[0]
            z = s.camera_distance_mm * rng.uniform(0.85, 1.15)
            half_w = 0.5 * W / fmm * z / s.camera_distance_mm
            half_h = 0.5 * H / fmm * z / s.camera_distance_mm
            tx = rng.uniform(-0.35, 0.35) * half_w
            ty = rng.uniform(-0.3, 0.3) * half_h
            # board point (u, v) in mm, origin at the first inner corner, u along columns
            origin = np.array([tx, ty, z]) - Rb @ np.array([bw / 2 - sq, bh / 2 - sq, 0.0])
            corners = np.array([[-margin - sq, -margin - sq, 0], [bw + margin - sq, -margin - sq, 0],
                                [bw + margin - sq, bh + margin - sq, 0], [-margin - sq, bh + margin - sq, 0]], float)
            img_pts, _ = cv2.projectPoints(corners, cv2.Rodrigues(Rb)[0], origin, scene.K, scene.dist)
            p = img_pts.reshape(-1, 2)
            if np.all((p[:, 0] > 10) & (p[:, 0] < W - 10) & (p[:, 1] > 10) & (p[:, 1] < H - 10)):
                break
        Hc = np.linalg.inv(np.column_stack([Rb[:, 0], Rb[:, 1], origin]))
        w = Hc[2, 0] * XN + Hc[2, 1] * YN + Hc[2, 2]
        u = (Hc[0, 0] * XN + Hc[0, 1] * YN + Hc[0, 2]) / w
        vv = (Hc[1, 0] * XN + Hc[1, 1] * YN + Hc[1, 2]) / w
        fu = np.abs(np.gradient(u, axis=1)) + np.abs(np.gradient(u, axis=0))
        fv = np.abs(np.gradient(vv, axis=1)) + np.abs(np.gradient(vv, axis=0))
        su = np.clip(np.sin(np.pi * (u / sq + 1)) * sq / (np.pi * np.maximum(fu, 1e-6)), -1, 1)
        sv = np.clip(np.sin(np.pi * (vv / sq + 1)) * sq / (np.pi * np.maximum(fv, 1e-6)), -1, 1)
        checker = 0.5 + 0.5 * su * sv
        inside_sq = (u > -sq) & (u < bw - sq) & (vv > -sq) & (vv < bh - sq)
        inside_card = (u > -sq - margin) & (u < bw - sq + margin) & (vv > -sq - margin) & (vv < bh - sq + margin)
        alb = np.where(inside_sq, 0.04 + 0.8 * checker, np.where(inside_card, 0.84, 0.12))
        shade = 0.9 + 0.1 * (XN * 0.5 + YN * 0.3)
        lin = (alb * shade)[..., None] * np.array([0.5, 0.5, 0.5]) * 0.9
        lin = lin + np.sqrt(s.noise_shot * lin + s.noise_read**2) * rng.standard_normal(lin.shape)
        img = np.clip(np.floor(255 * encode_response(lin, lut_resp) + 0.5), 0, 255).astype(np.uint8)
        name = f"calib_{v:02d}.png"
        cv2.imwrite(str(out_dir / name), img[..., ::-1])
        rvec = cv2.Rodrigues(Rb)[0].ravel()
        poses.append({"file": name, "rvec": [float(x) for x in rvec], "tvec": [float(x) for x in origin]})
    return poses


# --------------------------------------------------------------------------------------------
# the whole capture
# --------------------------------------------------------------------------------------------
def _truth_toml(scene: Scene, material, calib_poses, reference: str | None, elapsed: float) -> dict:
    s = scene.settings
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(s).items()
                if v is not None}
    settings["camera_matrix_rgb"] = [list(r) for r in s.camera_matrix_rgb]
    return {
        "format": "btfscan-truth",
        "version": 1,
        "material": getattr(material, "name", "?"),
        "material_seed": int(getattr(material, "seed", s.seed)),
        "camera_matrix": [list(map(float, r)) for r in scene.K],
        "dist_coeffs": [float(x) for x in scene.dist],
        "sample_depth_mm": float(scene.depth_mm),
        "sample_tilt_deg": [float(x) for x in scene.tilt_deg],
        "sample_frame_axes": [list(map(float, r)) for r in scene.R_tilt.T],
        "colour_matrix": [list(map(float, r)) for r in scene.colour],
        "led_colour": list(map(float, s.led_colour)),
        "auto_exposure_target": _auto_exposure_target(s),
        "reference": reference or "",
        "reference_pitch_mm": scene.rig.board.crop_size_mm / s.truth_size if s.truth_size else 0.0,
        "render_seconds": elapsed,
        "settings": settings,
        "slices": [{"name": sl.entry.name, "speed_deg_s": sl.speed_deg_s, "start_phi_v_deg": sl.start_phi_v,
                    "theta_v_deg": sl.theta_v, "theta_i_deg": sl.theta_i, "led_phi_error_deg": sl.led_phi_error,
                    "roll_deg": sl.roll_deg, "aim_mm": list(sl.aim_mm)} for sl in scene.slices],
        "calibration": calib_poses,
    }


def simulate(material: str, out_dir: str | os.PathLike, *, settings: GantrySettings | None = None,
             progress: bool = True, overwrite: bool = False) -> Path:
    """Record the eight slices of ``material`` on the virtual gantry into the capture folder ``out_dir``.

    Writes ``rig.toml``, ``videos/`` (one video per slice in ``settings``' codec and container),
    ``calibration/``, ``targets/`` and (unless
    ``settings.write_truth`` is False) ``truth/`` (docs/capture-format.md). The folder is written
    under ``<out_dir>.partial`` and renamed at the end; an existing capture folder (one with
    ``rig.toml``) is replaced only with ``overwrite``, anything else never (``docs/conventions.md``).
    """
    s = settings or GantrySettings()
    if s.seconds_per_slice <= 0 or s.fps <= 0:
        raise BtfscanError(f"seconds per slice and fps must be > 0, got {s.seconds_per_slice}, {s.fps}")
    W, H = s.resolution
    if W < 64 or H < 36 or W % 2 or H % 2:
        raise BtfscanError(f"resolution must be even and at least 64x36, got {W}x{H}")
    if s.frames_per_slice < 2:
        raise BtfscanError("a slice needs at least 2 frames (seconds per slice × fps)")
    if not (math.isfinite(s.chart_gain) and s.chart_gain >= 0):
        raise BtfscanError(f"chart_gain must be a finite number >= 0, got {s.chart_gain}")
    video_format(s)
    out = check_output(out_dir, force=overwrite, kind="capture")
    t_start = time.perf_counter()
    mat = load_material(material, seed=s.seed)
    tmp = prepare_output(out, force=overwrite, kind="capture")
    (tmp / "videos").mkdir(parents=True)
    (tmp / "targets").mkdir()
    rig = make_rig(s)
    save_rig(rig, tmp / "rig.toml")
    black = black_reference_brdf()
    write_utia_brdf(black, tmp / "targets" / "black.brdf")
    shutil.copy(default_chart_path(), tmp / "targets" / "chart.toml")
    scene = build_scene(s, rig)
    grid = undistorted_grid(scene.K, scene.dist, W, H)
    n_total = sum(sl.n_frames for sl in scene.slices)
    results: dict[int, dict] = {}
    counter = mp.get_context("spawn").Value("l", 0)
    workers = max(1, min(int(s.workers), len(rig.slices), os.cpu_count() or 1))
    if workers == 1:
        px_per_mm = s.focal_px / s.camera_distance_mm
        _STATE.update(scene=scene, material=mat, black=black, grid=grid, root=tmp, counter=counter,
                      board=board_textures(scene, min(0.75 / px_per_mm, 0.25)))
    bar = tqdm(total=n_total, desc=f"simulate {getattr(mat, 'name', material)}", unit="frame",
               disable=None if progress else True)
    calib_dir = tmp / rig.calibration.path
    try:
        if workers == 1:
            for k in range(len(rig.slices)):
                results[k] = _worker(k)[1]
                bar.update(counter.value - bar.n)
            calib_poses = render_calibration(scene, grid, calib_dir)
            light_truth = render_light_stills(scene, black, tmp / rig.lights.path, grid=grid,
                                              board=_STATE.get("board"))
        else:
            # spawned workers (a forked OpenCV thread pool can deadlock) rebuild the same scene
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_init_worker,
                          initargs=(s, rig, material, tmp, counter)) as pool:
                pending = pool.imap_unordered(_worker, range(len(rig.slices)))
                # the calibration stills meanwhile, here: 8 slices split evenly over the workers,
                # so a ninth task would only add its time to one of them
                calib_poses = render_calibration(scene, grid, calib_dir)
                light_truth = render_light_stills(scene, black, tmp / rig.lights.path, grid=grid)
                done = 0
                while done < len(rig.slices):
                    try:
                        k, res = pending.next(timeout=0.25)
                        results[k] = res
                        done += 1
                    except mp.TimeoutError:
                        pass
                    bar.update(counter.value - bar.n)
        bar.update(counter.value - bar.n)
        elapsed = time.perf_counter() - t_start
        if s.write_truth:
            (tmp / "truth").mkdir()
            cols = {c: np.concatenate([results[k][c] for k in range(len(rig.slices))]) for c in results[0]}
            names = [sl.entry.name for sl in scene.slices]
            write_truth_frames(tmp / "truth" / "frames.csv", cols, names)
            ref = None
            if s.truth_size > 0:
                from btfscan.materials import write_reference

                ref = "truth/reference.zarr"
                write_reference(mat, tmp / ref, size=s.truth_size, pitch_mm=rig.board.crop_size_mm / s.truth_size,
                                seed=s.seed, progress=progress)
            with open(tmp / "truth" / "truth.toml", "wb") as fh:
                tomli_w.dump({**_truth_toml(scene, mat, calib_poses, ref, elapsed),
                              **({"lights": light_truth} if light_truth else {})}, fh)
    except BaseException:
        bar.close()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        _STATE.clear()
    bar.close()
    return commit_output(tmp, out, force=overwrite, kind="capture")

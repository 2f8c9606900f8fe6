"""The processing pipeline: capture folder -> slice set (paper §IV-B, IV-C; SPEC §4; issue 4).

Stages (each cached in ``<out>.work/`` by a hash of its inputs and settings):

  calibrate   checkerboard stills/video -> camera intrinsics and distortion
  scan        per slice: reduced-size decode -> brightness, sharpness, saturation per frame
  select      per slice: frame choice (nominal rotation), full-resolution decode of the chosen
              frames, border detection and pose; the rotation is then fitted to the measured
              azimuths and the choice repeated with it (frames already measured are reused)
  plane       height and tilt of the sample plane (PCA-compression criterion) over a subset
  slices      per slice: registration onto the sample plane, directions, black-reference
              compensation (Eq. 1–2), chart readings, azimuth resampling
  colour      3×3 matrix from the chart readings, ΔE2000
  flatten     each image's large-scale trend across the crop (per-texel directions), removed
  write       the slice set (atomic), and the report
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from btfscan import __version__
from btfscan._errors import BtfscanError
from btfscan.geometry import SliceKind, SliceSpec, circular_difference, wrap_degrees
from btfscan.process._cache import StageCache, file_fingerprint
from btfscan.process._calib import CameraModel, Undistorter, calibrate_camera
from btfscan.process._directions import (
    light_angles,
    light_position,
    point_directions,
    view_angles,
)
from btfscan.process._frames import (
    FrameScan,
    FrameSelection,
    RotationModel,
    VideoInfo,
    decode_frames,
    fit_rotation,
    grid_window,
    iter_frames,
    scan_video,
    usable_frames,
    select_frames,
    video_info,
)
from btfscan.process._photometric import (
    black_ring_points,
    block_log_means,
    compensation_factor,
    delta_e2000,
    fit_colour_matrix,
    fit_flat_fields,
    flat_field,
    led_irradiance,
    linearize,
    resample_azimuth,
)
from btfscan.process._register import (
    BoardLayout,
    SamplePlane,
    camera_centre,
    detect_border,
    fit_sample_plane,
    from_lattice,
    lattice_nodes,
    projection_map,
    solve_pose,
    texel_grid_mm,
    warp,
)


#: ``ProcessSettings.warp_interpolation`` names and their OpenCV flags
WARP_INTERPOLATION = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC, "lanczos": cv2.INTER_LANCZOS4}


@dataclass(frozen=True)
class ProcessSettings:
    """Every setting of the pipeline (all part of the stage cache keys)."""

    scan_reduce: int = 4
    step_deg: float = 15.0
    window: int | None = None  # ± frames for the sharpest; None: 4 per 900 frames a turn (paper), scaled
    n_bright: int = 2
    specular_offset_deg: float = 1.0
    dark: float = 3.0
    saturated: float = 0.5
    rotation_rounds: int = 2
    fit_plane: bool = True
    plane_frames_per_slice: int = 12  # 6 left fabric78 (0.5 mm relief) 0.08 mm too deep; 12: 0.007 mm
    plane_fit_size: int = 96
    plane_pca_k: int = 6  # 3 left the lighting variation of rough samples in the residual and biased the height
    plane_height_range_mm: tuple[float, float] = (0.0, 1.0)
    plane_prior_height_mm: float = 0.2  # kept when the sample has no texture to align (SPEC §3: ≥ 0.1 mm)
    plane_min_gain: float = 0.05
    black_degree: int = 1
    black_per_point_brdf: bool = True
    black_beam_model: bool = True  # divide by the LED's modelled irradiance before interpolating
    resample: bool = True
    # > 0: each grid image is the flat-top weighted mean (``window_weights``; half-width in
    # degrees of azimuth, 1.6° being the paper's ±4-frame search window) of the registered frames
    # around its azimuth, instead of the sharpest frame resampled: wood01 end to end 1.80 dB
    # (0) -> 1.53 (±1.6°, hat) -> 1.48 (±3.2°, flat top) (docs/processing.md); it replaces the
    # resampling, so it applies only with ``resample``
    grid_average_deg: float = 3.2
    # interpolation of the raw frame at the registered texels: bicubic keeps the frame's resolution
    # (bilinear at random sub-pixel offsets is a low-pass of variance 1/6 px² per axis, which cost
    # 0.3 dB of per-image PSNR against the truth; see docs/processing.md, accuracy)
    warp_interpolation: str = "cubic"
    colour: bool = True
    # remove each image's large-scale brightness trend across the crop (``fit_flat_fields``): every
    # texel sees the LED and the camera from its own directions, not the centre's that label the
    # image; wood01 end to end 1.48 -> 0.71 dB (docs/processing.md). Not in the paper.
    flatten: bool = True
    flatten_degree: int = 2  # of the fitted log surface: 0 plane, 1 bilinear, 2 quadratic
    flatten_blocks: int = 15  # the fit reads the mean of flatten_blocks² equal areas of the crop
    dtype: str = "float16"

    def __post_init__(self):
        if not self.grid_average_deg >= 0:
            raise BtfscanError(f"grid_average_deg (--grid-average) must be >= 0 degrees, got {self.grid_average_deg}")
        if self.flatten_degree not in (0, 1, 2):
            raise BtfscanError(f"flatten_degree (--flatten-degree) must be 0, 1 or 2, got {self.flatten_degree}")
        if not 3 <= self.flatten_blocks <= 100:
            raise BtfscanError(f"flatten_blocks must be 3 to 100, got {self.flatten_blocks}")
        if self.warp_interpolation not in WARP_INTERPOLATION:
            raise BtfscanError(f"warp_interpolation must be one of {', '.join(WARP_INTERPOLATION)}, "
                               f"got {self.warp_interpolation!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["plane_height_range_mm"] = list(self.plane_height_range_mm)
        return d

    def subset(self, prefix_or_names) -> dict:
        """The settings one stage depends on (its part of the cache key)."""
        d = self.to_dict()
        return {k: d[k] for k in d if any(k.startswith(n) for n in prefix_or_names)}


def search_window(settings: ProcessSettings, n_frames: int) -> int:
    """± frames searched for the sharpest frame: the paper's ±4 at 900 frames a turn, scaled
    to the video's length (so short test captures keep the same angular window)."""
    if settings.window is not None:
        return int(settings.window)
    return max(1, int(round(4 * n_frames / 900)))


_SELECT_KEYS = ("step_deg", "window", "n_bright", "specular_offset_deg", "dark", "saturated", "rotation_rounds")
_PLANE_KEYS = ("fit_plane", "plane_")
_SLICE_KEYS = ("black_", "resample", "warp_", "grid_", "dark", "saturated")


def _layout(board) -> BoardLayout:
    return BoardLayout(window_mm=board.sample_size_mm, border_mm=board.border_width_mm,
                       black_mm=board.black_width_mm, dot_xy_mm=tuple(board.dot_center_mm),
                       dot_radius_mm=board.dot_diameter_mm / 2)


class _Timer:
    def __init__(self):
        self.times: dict[str, float] = {}

    def add(self, name: str, dt: float) -> None:
        self.times[name] = self.times.get(name, 0.0) + dt


def _per_slice(fn, items: list, *, workers: int, desc: str, progress: bool, timer: _Timer,
               stage: str | None = None) -> list:
    """``fn(item, inner_progress)`` for every slice, in order; ``workers`` > 1 runs slices on a
    thread pool (PyAV decoding, OpenCV and most of numpy release the GIL), with one bar over
    the slices.

    A result's ``"times"`` (stage -> seconds of that slice) are summed into ``timer`` as wall
    time: split between the stages in proportion to their summed per-slice times when slices ran
    in parallel. Without them the whole wall time goes to ``stage``.
    """
    from threadpoolctl import threadpool_limits

    t0 = time.perf_counter()
    # one BLAS thread: the per-frame products are small, and idle BLAS threads spinning beside
    # the decoder and the slice threads cost more than they gave (register stage 27 -> 24 s)
    with threadpool_limits(limits=1, user_api="blas"):
        out = _run_slices(fn, items, max(1, min(int(workers), len(items))), desc, progress)
    wall = time.perf_counter() - t0
    per: dict[str, float] = {}
    for r in out:
        for k, v in r.pop("times", {}).items():
            per[k] = per.get(k, 0.0) + v
    if not per:
        timer.add(stage or desc, wall)
    else:
        total = sum(per.values()) or 1.0
        for k, v in per.items():
            timer.add(k, wall * v / total)
    return out


def _run_slices(fn, items: list, workers: int, desc: str, progress: bool) -> list:
    bar = dict(desc=desc, disable=None if progress else True)
    if workers == 1:
        return [fn(it, progress) for it in tqdm(items, **bar)]
    with ThreadPoolExecutor(workers, thread_name_prefix="btfscan-slice") as pool:
        futures = [pool.submit(fn, it, False) for it in items]
        for f in tqdm(as_completed(futures), total=len(futures), **bar):
            if f.exception() is not None:  # stop early: slices not started are not run
                for g in futures:
                    g.cancel()
                break
    failed = [f for f in futures if not f.cancelled() and f.exception() is not None]
    if failed:
        raise failed[0].exception()  # the first failing slice in slice order
    return [f.result() for f in futures]


# --------------------------------------------------------------------------------------------
# checks of the capture against the rig


def _check_videos(capture, infos: list[VideoInfo]) -> None:
    rig = capture.rig
    W, H = rig.camera.resolution
    for entry, path, info in zip(rig.slices, capture.videos, infos):
        if (info.width, info.height) != (W, H):
            raise BtfscanError(f"{path}: slice {entry.name}: video is {info.width}×{info.height}, "
                               f"rig.toml camera.resolution says {W}×{H}")
        if abs(info.fps - rig.camera.fps) > 0.01 * rig.camera.fps:
            raise BtfscanError(f"{path}: slice {entry.name}: video runs at {info.fps:g} fps, "
                               f"rig.toml camera.fps says {rig.camera.fps:g}")
        if rig.camera.codec and info.codec != rig.camera.codec:
            raise BtfscanError(f"{path}: slice {entry.name}: video codec is {info.codec!r}, "
                               f"rig.toml camera.codec says {rig.camera.codec!r}")
    # extra videos in the videos folder(s) the rig does not name
    named = {p.resolve() for p in capture.videos}
    for folder in {p.parent for p in capture.videos}:
        for f in sorted(folder.iterdir()):
            if f.suffix.lower() in (".avi", ".mov", ".mp4", ".mkv") and f.resolve() not in named:
                raise BtfscanError(f"{f}: video not listed in rig.toml [[slices]] (expected only "
                                   f"{', '.join(sorted(p.name for p in capture.videos))}); remove it or add its slice")
    canon = sorted(rig.canonical_index(e) for e in rig.slices)
    if canon != list(range(8)):
        have = {rig.canonical_index(e) for e in rig.slices}
        missing = [i for i in range(8) if i not in have]
        raise BtfscanError(f"{capture.root / 'rig.toml'}: [[slices]]: expected the 8 slices "
                           f"(axial and diagonal × θi/θv pairs), missing canonical slice(s) {missing}")


def _canonical_specs(rig) -> list[SliceSpec]:
    lo, hi = rig.gantry.light_elevations_deg
    clo, chi = rig.gantry.camera_elevations_deg
    a = rig.gantry.arm_offset_deg
    pairs = [(lo, clo), (lo, chi), (hi, clo), (hi, chi)]
    return [SliceSpec(k, ti, tv, a) for ti, tv in pairs for k in (SliceKind.AXIAL, SliceKind.DIAGONAL)]


# --------------------------------------------------------------------------------------------
# calibration


def _calibration_frames(capture):
    rig = capture.rig
    if rig.calibration.kind == "stills":
        for p in capture.calibration:
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise BtfscanError(f"{p}: calibration image unreadable")
            yield img
    else:
        info = video_info(capture.calibration[0])
        n = info.n_frames or 300
        idx = np.unique(np.linspace(0, n - 1, min(n, 25)).astype(int))
        for f in decode_frames(capture.calibration[0], idx, progress=False):
            yield cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)


def _calibrate(capture, cache: StageCache, progress: bool) -> CameraModel:
    rig = capture.rig
    key = cache.key("calibrate", {"files": [file_fingerprint(p) for p in capture.calibration],
                                  "pattern": list(rig.calibration.inner_corners), "square": rig.calibration.square_mm})
    hit = cache.load(key)
    if hit is not None:
        return CameraModel.from_dict(hit[1]["camera"])
    cam = calibrate_camera(_calibration_frames(capture), pattern=tuple(rig.calibration.inner_corners),
                           square_mm=rig.calibration.square_mm,
                           label=str(capture.root / rig.calibration.path), progress=progress)
    W, H = rig.camera.resolution
    if (cam.width, cam.height) != (W, H):
        raise BtfscanError(f"{capture.root / rig.calibration.path}: calibration images are {cam.width}×{cam.height}, "
                           f"rig.toml camera.resolution says {W}×{H}")
    cache.save(key, {}, {"camera": cam.to_dict()})
    return cam


# --------------------------------------------------------------------------------------------
# per-slice frame choice with measured rotation


@dataclass
class FrameGeometry:
    frame: int
    corners: np.ndarray  # (4, 2) undistorted px
    rvec: np.ndarray
    tvec: np.ndarray
    phi_v_board: float


def _rotated_pose(rvec, tvec, dphi_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The pose of a camera moved by ``dphi_deg`` of arm azimuth about the board's z axis."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
    a = np.radians(dphi_deg)
    Rz = np.array([[np.cos(a), np.sin(a), 0.0], [-np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])  # Rz(−Δφ)
    rv, _ = cv2.Rodrigues(R @ Rz)
    return rv.ravel(), np.asarray(tvec, np.float64)


def _frame_geometry(img, k: int, cam, und, layout, label, predict=None, near=None) -> FrameGeometry | str:
    """Border, pose and camera azimuth of frame ``k`` (or the reason it failed). ``predict(frame)``,
    the azimuth expected from the arm's rotation, settles an ambiguous orientation dot. ``near``:
    (rvec, tvec, Δφ) of a measured frame Δφ of azimuth away, whose corners moved by the rotation
    seed a faster search (the full search runs if they miss)."""
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    det = None
    if near is not None:  # undistort and search only the border's neighbourhood
        rv, tv = _rotated_pose(*near)
        hint, _ = cv2.projectPoints(layout.outer_corners(), rv, tv, cam.K, None)
        hint = hint.reshape(4, 2)
        pad = 24
        x0, y0 = (max(0, int(v) - pad) for v in hint.min(axis=0))
        x1, y1 = int(hint[:, 0].max()) + pad, int(hint[:, 1].max()) + pad
        if x1 <= und.camera.width and y1 <= und.camera.height:
            roi = und.region(gray, x0, y0, x1, y1)
            try:
                d = detect_border(roi, layout, cam.K, label=f"{label} frame {k}", hint=hint - [x0, y0])
                det = replace(d, corners=d.corners + [x0, y0])
            except BtfscanError:
                det = None
    try:
        if det is None:
            det = detect_border(und(gray), layout, cam.K, label=f"{label} frame {k}",
                                allow_ambiguous=predict is not None)
    except BtfscanError as exc:
        return str(exc)
    options = [det.corners] if det.alternative is None else [det.corners, det.alternative]
    poses = []
    for corners in options:
        rvec, tvec = solve_pose(corners, layout, cam.K)
        C = camera_centre(rvec, tvec)
        poses.append((corners, rvec, tvec, float(np.degrees(np.arctan2(C[1], C[0])) % 360.0)))
    if len(poses) > 1:
        expected = float(predict(int(k)))
        poses.sort(key=lambda p: abs(float(circular_difference(p[3], expected))))
    corners, rvec, tvec, phi = poses[0]
    return FrameGeometry(int(k), corners, rvec, tvec, phi)


def _measure_frames(path, frames, cam, und, layout, label, progress, predict=None) -> dict[int, FrameGeometry | str]:
    """:func:`_frame_geometry` of each of ``frames`` of the video at ``path``."""
    return {int(k): _frame_geometry(img, int(k), cam, und, layout, label, predict)
            for k, img in iter_frames(path, frames, progress=progress, label=label)}


def _replace_failed(sel: FrameSelection, geo: dict, scan: FrameScan, settings: ProcessSettings, label: str):
    """Frames whose border was not found: replace by the nearest usable neighbour not yet chosen."""
    frames = sel.frames.copy()
    warnings = list(sel.warnings)
    chosen = set(int(f) for f in frames)
    need = []
    for i, f in enumerate(frames):
        g = geo.get(int(f))
        if isinstance(g, str):
            warnings.append(g + "; using a neighbouring frame")
            reach = search_window(settings, scan.n_frames) if sel.role[i] == "grid" else 2
            cands = sorted((k for k in range(int(f) - reach, int(f) + reach + 1)
                            if 0 <= k < scan.n_frames and k not in chosen
                            and not isinstance(geo.get(k), str)),
                           key=lambda k: (abs(k - int(f)), -scan.sharpness[k]))
            if not cands:
                raise BtfscanError(f"{g}, and no neighbouring frame within ±{reach} frames shows it either")
            frames[i] = cands[0]
            chosen.add(cands[0])
            need.append(cands[0])
    return FrameSelection(frames, sel.role, sel.target_azimuth, warnings), need


def _select_slice(capture, entry, path, scan: FrameScan, cam, und, layout, settings, progress, label):
    rig = capture.rig
    sign = 1.0 if entry.camera_rotation == "ccw" else -1.0
    rot = RotationModel(rig.gantry.start_camera_azimuth_deg, sign * 360.0 / scan.n_frames)
    geo: dict[int, Any] = {}
    sel = None
    rounds = max(1, settings.rotation_rounds)
    for _round in range(rounds + 2):
        if _round < rounds:
            sel = select_frames(scan, rot, step_deg=settings.step_deg, window=search_window(settings, scan.n_frames),
                                n_bright=settings.n_bright, specular_offset_deg=settings.specular_offset_deg,
                                dark=settings.dark, saturated=settings.saturated, label=label)
        new = [int(f) for f in sel.frames if int(f) not in geo]
        predict = (lambda k, _rot=rot: float(_rot.azimuth(k)))
        geo.update(_measure_frames(path, new, cam, und, layout, label, progress, predict))
        for _ in range(4):
            sel, need = _replace_failed(sel, geo, scan, settings, label)
            if not need:
                break
            geo.update(_measure_frames(path, [k for k in need if k not in geo], cam, und, layout, label, progress,
                                       predict))
        good = [g for g in geo.values() if not isinstance(g, str)]
        if len(good) < 3:
            raise BtfscanError(f"{label}: the border was found in only {len(good)} frames")
        rot = fit_rotation([g.frame for g in good], [g.phi_v_board for g in good])
        if rot.frames_per_turn > scan.n_frames * 1.02:
            raise BtfscanError(f"{label}: the camera turns {360 * scan.n_frames / rot.frames_per_turn:.0f}° "
                               f"during the video; expected a full turn (360°)")
        # frames whose azimuth contradicts the fitted rotation (e.g. a misread orientation dot)
        tol = max(5.0, 3 * abs(rot.deg_per_frame))
        bad = 0
        for g in good:
            if abs(float(circular_difference(g.phi_v_board, rot.azimuth(g.frame)))) > tol:
                geo[g.frame] = (f"{label} frame {g.frame}: measured azimuth {g.phi_v_board:.1f}° contradicts the "
                                f"rotation fitted to the other frames ({float(rot.azimuth(g.frame)):.1f}°)")
                bad += 1
        if _round >= rounds - 1 and bad == 0:
            break
    sel, need = _replace_failed(sel, geo, scan, settings, label)
    if need:
        raise BtfscanError(f"{label}: could not measure frames {need} consistently")
    return sel, rot, geo


class _FrameRegistrar:
    """Registration and compensation of single frames onto the sample plane (SPEC §4 steps 3–6):
    the crop at the texel grid, the frame's directions, the black-reference compensation
    (paper Eq. 1–2) and the chart readings."""

    def __init__(self, rig, chart, black, cam: CameraModel, plane: SamplePlane, settings: ProcessSettings):
        self.rig, self.black, self.cam, self.plane, self.settings = rig, black, cam, plane, settings
        board = rig.board
        self.n_px, self.pitch = board.crop_px, board.crop_pitch_mm
        self.x_mm, self.y_mm = texel_grid_mm(self.n_px, self.pitch)
        self.centres = centres = chart.patch_centers_mm(rig.chart)
        half_chart = np.array([(chart.cols * (rig.chart.patch_mm + rig.chart.gap_mm)) / 2,
                               (chart.rows * (rig.chart.patch_mm + rig.chart.gap_mm)) / 2])
        cc = np.asarray(rig.chart.center_mm)
        dot = np.asarray(board.dot_center_mm)
        rdot = board.dot_diameter_mm / 2
        excl = [(cc[0] - half_chart[0], cc[1] - half_chart[1], cc[0] + half_chart[0], cc[1] + half_chart[1]),
                (dot[0] - rdot, dot[1] - rdot, dot[0] + rdot, dot[1] + rdot)]
        self.bpts = black_ring_points(board.border_outer_mm, board.black_outer_mm, exclude=excl, margin_mm=0.8,
                                      step_mm=1.0)
        # chart sampling: 4×4 points within the inner 50% of each patch
        off = (np.arange(4) - 1.5) / 4 * 0.5 * rig.chart.patch_mm
        ox, oy = np.meshgrid(off, off)
        self.patch_pts = (centres[:, None, :] + np.column_stack([ox.ravel(), oy.ravel()])[None]).reshape(-1, 2)
        self.centres_3d = np.column_stack([centres, np.zeros(len(centres))])
        self.bpts_3d = np.column_stack([self.bpts, np.zeros(len(self.bpts))])
        self.patch_3d = np.column_stack([self.patch_pts, np.zeros(len(self.patch_pts))])
        # K is smooth over the crop: computed on a lattice of texels and interpolated
        self.lat_rows, self.lat_cols = lattice_nodes(self.n_px), lattice_nodes(self.n_px)
        self.lat_x, self.lat_y = self.x_mm[np.ix_(self.lat_rows, self.lat_cols)], self.y_mm[np.ix_(self.lat_rows,
                                                                                                    self.lat_cols)]
        self.lat_3d = np.stack([self.lat_x, self.lat_y, plane.z(self.lat_x, self.lat_y)], axis=-1)

    def __call__(self, raw: np.ndarray, rvec, tvec, spec: SliceSpec, label: str, *, chart: bool = True):
        """(compensated crop (n, n, 3) float32, directions (θi, φi, θv, φv), chart readings (24, 3)
        divided by cos θi (NaN where clipped; None unless ``chart``), exposure factor K at the crop
        centre)."""
        pm = projection_map(rvec, tvec, self.cam.K, self.cam.dist, size=self.n_px, pitch_mm=self.pitch,
                            plane=self.plane)
        # black reference points (board plane) and chart points
        bp3 = self.bpts_3d
        img_pts, _ = cv2.projectPoints(bp3, rvec, tvec, self.cam.K, self.cam.dist)
        ip = img_pts.reshape(-1, 2).astype(np.float32)
        ipc = None
        if chart:
            ipc, _ = cv2.projectPoints(self.patch_3d, rvec, tvec, self.cam.K, self.cam.dist)
            ipc = ipc.reshape(-1, 2).astype(np.float32)
        # linearise only the part of the frame that is read (with the interpolation's margin)
        pts = [pm.reshape(-1, 2), ip] + ([ipc] if ipc is not None else [])
        xy = np.concatenate([np.ascontiguousarray(p.T) for p in pts], axis=1)  # (2, N): fast row reductions
        lo, hi = xy.min(axis=1), xy.max(axis=1)
        x0, y0 = (max(0, int(np.floor(v)) - 4) for v in lo)
        x1, y1 = min(raw.shape[1], int(np.ceil(hi[0])) + 5), min(raw.shape[0], int(np.ceil(hi[1])) + 5)
        if x1 - x0 < 2 or y1 - y0 < 2:
            raise BtfscanError(f"{label}: the sample is not in the frame")
        off = np.array([x0, y0], np.float32)
        lin = linearize(raw[y0:y1, x0:x1], self.rig.camera.response)
        crop = warp(lin, pm - off, interpolation=WARP_INTERPOLATION[self.settings.warp_interpolation])
        np.maximum(crop, 0.0, out=crop)  # cubic/Lanczos ring below zero at dark edges
        tv, pv = view_angles(rvec, tvec, self.plane)
        C = camera_centre(rvec, tvec)
        L = light_position(spec, pv, distance_mm=self.rig.gantry.light_distance_mm)
        ti, pi = light_angles(L, self.plane)
        meas = np.array([ti, pi, tv, pv])
        ipl = ip - off
        vals = cv2.remap(lin, ipl[:, 0:1], ipl[:, 1:2], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(np.nan, np.nan, np.nan)).reshape(-1, 3)
        rawv = cv2.remap(raw, ip[:, 0:1], ip[:, 1:2], cv2.INTER_NEAREST).reshape(-1, 3)
        okp = np.all(np.isfinite(vals), axis=1) & np.all(rawv < 250, axis=1)
        if okp.sum() < 12:
            raise BtfscanError(f"{label}: the black reference beyond the border is not visible "
                               f"({int(okp.sum())} usable points)")
        if self.settings.black_per_point_brdf:
            d = point_directions(bp3[okp], C, L)
            Bref = self.black.image_value(d[:, 0], d[:, 1], d[:, 2], d[:, 3])
        else:
            Bref = self.black.image_value(ti, pi, tv, pv)
        mb = mt = mc = None
        if self.settings.black_beam_model:
            beam = self.rig.gantry.led_beam_deg
            mb = led_irradiance(bp3[okp], L, beam_deg=beam)
            mt = led_irradiance(self.lat_3d, L, beam_deg=beam)
            mc = led_irradiance(self.centres_3d, L, beam_deg=beam)
        K_lat = compensation_factor(self.bpts[okp], vals[okp], Bref, self.lat_x, self.lat_y,
                                    degree=self.settings.black_degree, label=label, model_black=mb, model_target=mt)
        K = from_lattice(K_lat, self.lat_rows, self.lat_cols, (self.n_px, self.n_px))
        crop *= K[..., None]
        kscale = float(K[self.n_px // 2, self.n_px // 2])
        if not chart:
            return crop, meas, None, kscale
        # chart readings, compensated and divided by cos θi at each patch
        ipcl = ipc - off
        cv_ = cv2.remap(lin, ipcl[:, 0:1], ipcl[:, 1:2], cv2.INTER_LINEAR).reshape(len(self.centres), -1, 3)
        cr = cv2.remap(raw, ipc[:, 0:1], ipc[:, 1:2], cv2.INTER_NEAREST).reshape(len(self.centres), -1, 3)
        ratio = np.asarray(compensation_factor(self.bpts[okp], vals[okp], Bref, self.centres[:, 0],
                                               self.centres[:, 1], degree=self.settings.black_degree,
                                               model_black=mb, model_target=mc), np.float64)
        cos_t = L[2] / np.linalg.norm(L[None, :] - self.centres_3d, axis=1)
        pv_ = cv_.mean(axis=1) * ratio[:, None] / cos_t[:, None]
        sat = np.any(cr >= 250, axis=(1, 2)) | np.any(cr <= 2, axis=(1, 2))
        pv_[sat] = np.nan
        return crop, meas, pv_, kscale


# --------------------------------------------------------------------------------------------
# main entry


def process_capture(
    capture_dir: str | os.PathLike,
    out: str | os.PathLike,
    *,
    report: str | os.PathLike | None = None,
    settings: ProcessSettings = ProcessSettings(),
    progress: bool = True,
    workers: int | None = None,
) -> Path:
    """Process a capture folder into a slice set at ``out`` (``.zarr``); see the module docstring.

    ``workers``: slices processed at once in the scan/select and register stages (threads;
    default: one per core, at most 8). The result does not depend on it.
    """
    from btfscan.io import create_imageset, load_capture

    t_all = time.perf_counter()
    timer = _Timer()
    if workers is None:  # the cores this process may use (a container's share, not the host's)
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        workers = min(8, cores or 1)
    workers = int(workers)
    if workers < 1:
        raise BtfscanError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    if not out.name.endswith(".zarr"):
        raise BtfscanError(f"{out}: the output slice set's name must end in '.zarr'")
    t0 = time.perf_counter()
    capture = load_capture(capture_dir)
    rig = capture.rig
    chart = capture.load_chart()
    black = capture.load_black_brdf()
    infos = [video_info(p) for p in capture.videos]
    _check_videos(capture, infos)
    layout = _layout(rig.board)
    cache = StageCache(Path(str(out) + ".work"))
    timer.add("load", time.perf_counter() - t0)

    t0 = time.perf_counter()
    cam = _calibrate(capture, cache, progress)
    und = Undistorter(cam)
    timer.add("calibrate", time.perf_counter() - t0)

    specs = _canonical_specs(rig)
    entries = sorted(zip(rig.slices, capture.videos), key=lambda ev: rig.canonical_index(ev[0]))
    cam_key = cam.to_dict()
    sdict = settings.to_dict()

    # ---- scan + select per slice (slices in parallel: decoding and OpenCV release the GIL)
    def scan_select(item, inner_progress: bool) -> dict[str, Any]:
        entry, path = item
        label = f"slice {entry.name} ({path.name})"
        t0 = time.perf_counter()
        skey = cache.key("scan", {"video": file_fingerprint(path), "reduce": settings.scan_reduce})
        hit = cache.load(skey)
        if hit is None:
            scan = scan_video(path, reduce=settings.scan_reduce, progress=inner_progress, label=entry.name)
            cache.save(skey, scan.to_arrays(), {"info": asdict(scan.info), "scale": scan.scale})
        else:
            a, m = hit
            scan = FrameScan(VideoInfo(**m["info"]), a["brightness"], a["sharpness"], a["saturated"], m["scale"])
        t_scan = time.perf_counter() - t0
        t0 = time.perf_counter()
        selkey = cache.key("select", {"scan": skey, "camera": cam_key, "layout": layout.to_dict(),
                                      "settings": settings.subset(_SELECT_KEYS), "rig": [rig.gantry.start_camera_azimuth_deg,
                                                                 entry.camera_rotation]})
        hit = cache.load(selkey)
        if hit is None:
            sel, rot, geo = _select_slice(capture, entry, path, scan, cam, und, layout, settings, inner_progress, label)
            gs = [geo[int(f)] for f in sel.frames]
            if any(isinstance(g, str) for g in gs):  # measured in round 1 only: measure now
                raise BtfscanError(next(g for g in gs if isinstance(g, str)))
            arrays = {"corners": np.stack([g.corners for g in gs]), "rvec": np.stack([g.rvec for g in gs]),
                      "tvec": np.stack([g.tvec for g in gs])}
            cache.save(selkey, arrays, {"selection": sel.to_dict(), "rotation": rot.to_dict()})
        else:
            arrays, m = hit
            sel = FrameSelection.from_dict(m["selection"])
            rot = RotationModel(**m["rotation"])
        return {"entry": entry, "path": path, "scan": scan, "sel": sel, "rot": rot, "geo": arrays,
                "index": rig.canonical_index(entry), "selkey": selkey,
                "times": {"scan": t_scan, "select": time.perf_counter() - t0}}

    per_slice = _per_slice(scan_select, entries, workers=workers, desc="slices: scan+select", progress=progress,
                           timer=timer)

    # ---- plane fit
    t0 = time.perf_counter()
    pkey = cache.key("plane", {"select": [s["selkey"] for s in per_slice], "settings": settings.subset(_PLANE_KEYS),
                               "response": rig.camera.response, "crop_mm": rig.board.crop_size_mm})
    hit = cache.load(pkey)
    if not settings.fit_plane:
        plane_fit = {"plane": SamplePlane().to_dict(), "residual": None, "residual_at_zero": None}
    elif hit is not None:
        plane_fit = hit[1]
    else:
        frames, poses = [], []
        for s in per_slice:
            grid = [i for i, r in enumerate(s["sel"].role) if r == "grid"]
            pick = [grid[j] for j in np.linspace(0, len(grid) - 1, settings.plane_frames_per_slice).astype(int)]
            imgs = decode_frames(s["path"], s["sel"].frames[pick], progress=False)
            for i, img in zip(pick, imgs):
                g = linearize(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), rig.camera.response)
                c = s["geo"]["corners"][i]
                px_per_mm = np.mean(np.hypot(*(np.roll(c, -1, 0) - c).T)) / (2 * layout.outer_half)
                sigma = 0.5 * (rig.board.crop_size_mm / settings.plane_fit_size) * px_per_mm
                if sigma > 0.7:
                    g = cv2.GaussianBlur(g, (0, 0), sigma)
                frames.append(g)
                poses.append((s["geo"]["rvec"][i], s["geo"]["tvec"][i]))
        fit = fit_sample_plane(frames, poses, cam.K, cam.dist, extent_mm=rig.board.crop_size_mm,
                               size=settings.plane_fit_size, k=settings.plane_pca_k,
                               height_range=settings.plane_height_range_mm,
                               x0=SamplePlane(settings.plane_prior_height_mm), min_gain=settings.plane_min_gain)
        plane_fit = {"plane": fit.plane.to_dict(), "residual": fit.residual,
                     "residual_at_zero": fit.residual_at_zero, "evaluations": fit.evaluations,
                     "constrained": fit.constrained, "tilt_fitted": fit.tilt_fitted}
        cache.save(pkey, {}, plane_fit)
    plane = SamplePlane(**plane_fit["plane"])
    timer.add("plane", time.perf_counter() - t0)

    # ---- per slice: register, directions, compensate, resample
    register = _FrameRegistrar(rig, chart, black, cam, plane, settings)
    n_px, pitch = register.n_px, register.pitch

    def register_slice(s, inner_progress: bool) -> dict[str, Any]:
        entry, spec = s["entry"], specs[s["index"]]
        rkey = cache.key("slice", {"select": s["selkey"], "plane": plane_fit["plane"],
                                   "settings": settings.subset(_SLICE_KEYS),
                                   "black": file_fingerprint(capture.black_brdf),
                                   "chart": file_fingerprint(capture.chart), "board": layout.to_dict(),
                                   "crop": [n_px, pitch], "gantry": asdict(rig.gantry),
                                   "response": rig.camera.response})
        hit = cache.load(rkey)
        if hit is not None:
            return {**s, **hit[0], **hit[1]}
        sel = s["sel"]
        n = len(sel.frames)
        crops = np.empty((n, n_px, n_px, 3), np.float32)
        meas = np.empty((n, 4))
        chart_vals = np.full((n, len(register.centres), 3), np.nan)
        kscale = np.empty(n)
        grid = np.array([i for i, r in enumerate(sel.role) if r == "grid"])
        start = rig.gantry.start_camera_azimuth_deg
        targets = wrap_degrees(start + np.asarray(sel.target_azimuth)[grid])
        averaging = settings.resample and settings.grid_average_deg > 0  # --no-resample: measured azimuths
        members: dict[int, list[tuple[int, float]]] = {}
        if averaging:
            ok = usable_frames(s["scan"], dark=settings.dark, saturated=settings.saturated)
            for j, t in enumerate(targets):
                for f, w in zip(*grid_window(s["rot"], t, settings.grid_average_deg, n_frames=s["scan"].n_frames,
                                             usable=ok)):
                    members.setdefault(int(f), []).append((j, float(w)))
        acc = np.zeros((len(grid), n_px, n_px, 3), np.float32) if averaging else None
        wsum, tv_sum, dphi_sum = np.zeros(len(grid)), np.zeros(len(grid)), np.zeros(len(grid))
        index: dict[int, list[int]] = {}  # a frame may be chosen twice (e.g. bright and specular)
        for i, f in enumerate(sel.frames):
            index.setdefault(int(f), []).append(i)
        predict = (lambda k, _rot=s["rot"]: float(_rot.azimuth(k)))
        tol = max(5.0, 3 * abs(s["rot"].deg_per_frame))
        # the extra frames' poses are a stage of their own: a compensation setting does not re-detect them
        wkey = cache.key("window", {"select": s["selkey"], "settings": settings.subset(("grid_", "dark", "saturated"))})
        whit = cache.load(wkey) if averaging else None
        window_pose: dict[int, tuple[np.ndarray, np.ndarray] | None] = {}
        if whit is not None:
            wa = whit[0]
            window_pose = {int(f): None for f in wa["failed"]}
            window_pose.update({int(f): (r, t) for f, r, t in zip(wa["frames"], wa["rvec"], wa["tvec"])})
        for k, img in iter_frames(s["path"], sorted(set(index) | set(members)), progress=inner_progress, label=entry.name):
            frame_label = f"slice {entry.name} frame {k}"
            if k in index:  # a chosen frame: its failures were handled by the selection
                i = index[k][0]
                reg = register(img, s["geo"]["rvec"][i], s["geo"]["tvec"][i], spec, frame_label)
                for i in index[k]:
                    crops[i], meas[i], chart_vals[i], kscale[i] = reg
            else:  # a neighbour only averaged into grid images: skipped where it cannot be measured
                if k not in window_pose:
                    gi = grid[members[k][0][0]]  # the chosen frame of the (first) window it is in
                    near = (s["geo"]["rvec"][gi], s["geo"]["tvec"][gi],
                            float(circular_difference(predict(k), predict(int(sel.frames[gi])))))
                    geo = _frame_geometry(img, k, cam, und, layout, f"slice {entry.name}", predict, near=near)
                    bad = isinstance(geo, str) or abs(float(circular_difference(geo.phi_v_board, predict(k)))) > tol
                    window_pose[k] = None if bad else (geo.rvec, geo.tvec)
                if window_pose[k] is None:
                    continue
                try:
                    reg = register(img, *window_pose[k], spec, frame_label, chart=False)
                except BtfscanError:
                    continue
            for j, w in members.get(k, ()):
                acc[j] += w * reg[0]
                wsum[j] += w
                tv_sum[j] += w * reg[1][2]
                dphi_sum[j] += w * float(circular_difference(predict(k), targets[j]))  # fitted rotation
        if averaging and whit is None:
            good = sorted(f for f, p in window_pose.items() if p is not None)
            cache.save(wkey, {"frames": np.array(good, np.int64),
                              "rvec": np.array([window_pose[f][0] for f in good]).reshape(-1, 3),
                              "tvec": np.array([window_pose[f][1] for f in good]).reshape(-1, 3),
                              "failed": np.array([f for f, p in window_pose.items() if p is None], np.int64)})
        images = crops.copy()
        directions = meas.copy()
        if averaging:
            # each grid image: the weighted mean of the frames around its azimuth, labelled with
            # the grid azimuth unless frames left out of the window moved their mean azimuth (by the
            # fitted rotation) by more than a tenth of a frame; the chosen frame stands for it where
            # none was usable
            for j, gi in enumerate(grid):
                if wsum[j] > 0:
                    images[gi] = acc[j] / wsum[j]
                    shift = dphi_sum[j] / wsum[j]
                    pv = float(targets[j] if abs(shift) <= 0.1 * abs(s["rot"].deg_per_frame)
                               else wrap_degrees(targets[j] + shift))
                    ti, pi = light_angles(light_position(spec, pv, distance_mm=rig.gantry.light_distance_mm), plane)
                    directions[gi] = (ti, pi, tv_sum[j] / wsum[j], pv)
        elif settings.resample:
            # resampling onto the uniform azimuth grid (grid frames only; others keep their azimuth)
            res, lo, hi, w = resample_azimuth(crops, meas[:, 3], targets, max_gap_deg=3 * settings.step_deg)
            images[grid] = res
            tv_i = (1 - w) * meas[lo, 2] + w * meas[hi, 2]
            for j, gi in enumerate(grid):
                L = light_position(spec, targets[j], distance_mm=rig.gantry.light_distance_mm)
                ti, pi = light_angles(L, plane)
                directions[gi] = (ti, pi, tv_i[j], targets[j])
        order = np.argsort(directions[:, 3], kind="stable")
        r = {"images": images[order].astype(np.float16), "directions": directions[order],
             "measured": meas[order], "frames": sel.frames[order], "chart": chart_vals[order],
             "kscale": kscale[order], "rvec": np.asarray(s["geo"]["rvec"])[order],
             "tvec": np.asarray(s["geo"]["tvec"])[order]}
        meta = {"roles": [sel.role[i] for i in order], "warnings": sel.warnings,
                "rotation": s["rot"].to_dict()}
        cache.save(rkey, r, meta)
        return {**s, **r, **meta}

    results = _per_slice(register_slice, per_slice, workers=workers, desc="slices: register+compensate",
                         progress=progress, timer=timer, stage="register+compensate")

    # ---- colour
    t0 = time.perf_counter()
    M = np.eye(3)
    de_before = de_after = None
    ref = chart.rgb
    allv = np.concatenate([r["chart"][[i for i, ro in enumerate(r["roles"]) if ro == "grid"]] for r in results])
    seen = np.any(np.all(np.isfinite(allv), axis=2), axis=0)  # patches readable in at least one frame
    mean_meas = np.full(allv.shape[1:], np.nan)
    mean_meas[seen] = np.nanmedian(allv[:, seen], axis=0)  # (24, 3)
    okc = np.all(np.isfinite(mean_meas), axis=1)
    chart_warnings = []
    if not okc.all():
        missing = ", ".join(chart.names[i] for i in np.flatnonzero(~okc))
        chart_warnings.append(f"{capture.chart}: patches {missing} saturated or unreadable in every grid frame; "
                              f"colour matrix fitted on the other {int(okc.sum())}")
    if okc.sum() < 6:
        raise BtfscanError(f"{capture.chart}: the colour chart could not be read (only {int(okc.sum())} patches "
                           "unsaturated in the frames); expected it on the black ring at chart.center_mm")
    if settings.colour:
        M = fit_colour_matrix(mean_meas[okc], ref[okc])
    de_before = delta_e2000(mean_meas[okc], ref[okc])
    de_after = delta_e2000(mean_meas[okc] @ M.T, ref[okc])
    timer.add("colour", time.perf_counter() - t0)

    # ---- flat fields (SPEC §4 step 6, beyond the paper): each image's trend across the crop
    t0 = time.perf_counter()

    def final(r):  # colour-corrected images of one slice
        return np.clip(np.asarray(r["images"], np.float32) @ M.T.astype(np.float32), 0, None)

    flat = flat_span_pct = None
    surface = {"degree": settings.flatten_degree, "scale": n_px * pitch / 2}
    if settings.flatten:
        nb = settings.flatten_blocks
        bx, by = texel_grid_mm(nb, n_px * pitch / nb)  # block centres, laid out as the texels
        logs = np.concatenate([[block_log_means(im, nb) for im in final(r)] for r in results])
        flat = fit_flat_fields(logs, np.column_stack([bx.ravel(), by.ravel()]), **surface)
        # how much each image's trend spans over the crop (the report plots it)
        fields = flat_field(flat, register.x_mm[::10, ::10], register.y_mm[::10, ::10], **surface).mean(axis=-1)
        flat_span_pct = 100 * (fields.max(axis=(1, 2)) / fields.min(axis=(1, 2)) - 1)
    timer.add("flatten", time.perf_counter() - t0)

    # ---- write
    t0 = time.perf_counter()
    dirs = np.concatenate([r["directions"] for r in results])
    sidx = np.concatenate([np.full(len(r["directions"]), r["index"]) for r in results])
    prov = {"capture": str(capture.root), "process_settings": sdict,
            "camera": cam.to_dict(), "plane": plane_fit, "colour_matrix": M.tolist(),
            "delta_e2000_mean": float(np.mean(de_after)), "delta_e2000_before_mean": float(np.mean(de_before)),
            "flat_field_span_pct": None if flat is None else {"median": float(np.median(flat_span_pct)),
                                                               "max": float(flat_span_pct.max())},
            "rotation": {r["entry"].name: r["rotation"] for r in results},
            "warnings": [w for r in results for w in r["warnings"]] + chart_warnings, "stage_times_s": timer.times}
    with create_imageset(out, directions=dirs, height=n_px, width=n_px, kind="slices", sampling="slices",
                         dtype=settings.dtype, pixel_pitch_mm=pitch, provenance=prov, slice_index=sidx,
                         slices=specs) as w:
        start = 0
        for r in results:
            img = final(r)
            if flat is not None:
                img *= flat_field(flat[start:start + len(img)], register.x_mm, register.y_mm, **surface)
            w.write(start, img)
            start += len(img)
        if flat is not None:  # log-surface coefficients (flat_field): a user can undo or inspect them
            w.add_array("flat_field", flat.astype(np.float32))
        w.add_array("frame_index", np.concatenate([r["frames"] for r in results]).astype(np.int32))
        w.add_array("measured_directions", np.concatenate([r["measured"] for r in results]))
        w.add_array("exposure_factor", np.concatenate([r["kscale"] for r in results]))
        w.add_array("rvec", np.concatenate([r["rvec"] for r in results]))
        w.add_array("tvec", np.concatenate([r["tvec"] for r in results]))
        timer.add("write", time.perf_counter() - t0)
        timer.times["total"] = time.perf_counter() - t_all
        w.update_attrs(provenance={**prov, "tool": "btfscan", "tool_version": __version__,
                                   "stage_times_s": timer.times})
    if report is not None:
        from btfscan.process._report import write_report

        t0 = time.perf_counter()
        write_report(report, capture=capture, results=results, camera=cam, plane_fit=plane_fit, colour_matrix=M,
                     chart_measured=mean_meas, chart_reference=ref, delta_e_before=de_before,
                     delta_e_after=de_after, times=timer.times, layout=layout, undistorter=und,
                     flat_span_pct=flat_span_pct)
        timer.add("report", time.perf_counter() - t0)
    return w.path

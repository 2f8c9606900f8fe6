"""Per-slice stage 2: registration and compensation of the chosen frames (paper §IV-C, Eq. 1–2).

:class:`FrameRegistrar` maps one raw frame onto the sample plane: the crop at the texel grid,
the frame's directions, the black-reference compensation and the chart readings.
:func:`slice_stage` runs it on a slice's chosen frames (and, for grid images averaged over
a window of azimuth, on their neighbours), builds the grid images and caches the result,
a :class:`RegisteredSlice`.
"""

from __future__ import annotations

import functools
import threading
from dataclasses import asdict, dataclass

import cv2
import numba
import numpy as np

from btfscan._errors import BtfscanError
from btfscan.geometry import SliceSpec, circular_difference, wrap_degrees
from btfscan.process._cache import StageCache, stage_key
from btfscan.process._calib import CameraModel, Undistorter
from btfscan.process._directions import arm_azimuth, light_angles, light_position, point_directions, view_angles
from btfscan.process._frames import grid_window, iter_frames, usable_frames
from btfscan.process._photometric import (
    black_ring_points,
    compensation_factor,
    led_irradiance,
    linearize,
    resample_azimuth,
)
from btfscan.process._pixels import FramePixels
from btfscan.process._register import (
    BeyondBand,
    SamplePlane,
    camera_centre,
    detect_border,
    from_lattice,
    hint_band,
    lattice_nodes,
    projection_map,
    solve_pose,
    texel_grid_mm,
)
from btfscan.process._select import FrameGeometry, SliceSelection, border_window, frame_geometry
from btfscan.process._settings import SLICE_KEYS, WARP_INTERPOLATION, WINDOW_KEYS, ProcessSettings
from btfscan.process._stages import CaptureInputs, PlaneFit


class FrameRegistrar:
    """Registration and compensation of single frames onto the sample plane (paper §IV-C):
    the crop at the texel grid, the frame's directions, the black-reference compensation
    (paper Eq. 1–2) and the chart readings."""

    def __init__(self, rig, chart, black, cam: CameraModel, plane: SamplePlane, settings: ProcessSettings, *,
                 lights=None):
        self.rig, self.black, self.cam, self.plane, self.settings = rig, black, cam, plane, settings
        self.lights = lights  # LightEstimate of the light calibration recording, or None: nominal LEDs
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

    def __call__(self, raw, rvec, tvec, spec: SliceSpec, label: str, *, chart: bool = True):
        """(compensated crop (n, n, 3) float32, directions (θi, φi, θv, φv), chart readings (24, 3)
        divided by cos θi (NaN where clipped; None unless ``chart``), exposure factor K at the crop
        centre). ``raw``: the frame, upright 8-bit RGB (H, W, 3) or a :class:`FramePixels` (of
        which only the pixels read are converted)."""
        px = raw if isinstance(raw, FramePixels) else FramePixels(np.asarray(raw), None, label=label)
        H, W = px.shape[:2]
        pmx, pmy = projection_map(rvec, tvec, self.cam.K, self.cam.dist, size=self.n_px, pitch_mm=self.pitch,
                                  plane=self.plane, planes=True)
        # black reference points (board plane) and chart points
        bp3 = self.bpts_3d
        img_pts, _ = cv2.projectPoints(bp3, rvec, tvec, self.cam.K, self.cam.dist)
        ip = img_pts.reshape(-1, 2).astype(np.float32)
        ipc = None
        if chart:
            ipc, _ = cv2.projectPoints(self.patch_3d, rvec, tvec, self.cam.K, self.cam.dist)
            ipc = ipc.reshape(-1, 2).astype(np.float32)
        # the part of the frame that is read (with the interpolation's margin)
        pts = [ip] + ([ipc] if ipc is not None else [])
        xy = np.concatenate([np.ascontiguousarray(p.T) for p in pts], axis=1)  # (2, N): fast row reductions
        clo, chi = np.array([pmx.min(), pmy.min()]), np.array([pmx.max(), pmy.max()])
        lo, hi = np.minimum(xy.min(axis=1), clo), np.maximum(xy.max(axis=1), chi)
        x0, y0 = (max(0, int(np.floor(v)) - 4) for v in lo)
        x1, y1 = min(W, int(np.ceil(hi[0])) + 5), min(H, int(np.ceil(hi[1])) + 5)
        if x1 - x0 < 2 or y1 - y0 < 2:
            raise BtfscanError(f"{label}: the sample is not in the frame")
        off = np.array([x0, y0], np.float32)
        # the crop: its own window of the frame linearised (every tap of the interpolation inside it)
        cx0, cy0 = (max(0, int(np.floor(v)) - 4) for v in clo)
        cx1, cy1 = min(W, int(np.ceil(chi[0])) + 5), min(H, int(np.ceil(chi[1])) + 5)
        if cx1 - cx0 < 2 or cy1 - cy0 < 2:
            raise BtfscanError(f"{label}: the sample is not in the frame")
        lin_crop = px.linear_region(cx0, cy0, cx1, cy1, _response_lut(self.rig.camera.response))
        crop = cv2.remap(lin_crop, pmx - np.float32(cx0), pmy - np.float32(cy0),
                         WARP_INTERPOLATION[self.settings.warp_interpolation], borderMode=cv2.BORDER_REFLECT)
        # the points: only the pixels their samples read, in a window of the frame's box
        lin, rawb = _point_pixels(px, pts, (x0, y0, x1, y1), self.rig.camera.response)
        tv, pv = view_angles(rvec, tvec, self.plane)
        C = camera_centre(rvec, tvec)
        L = light_position(spec, float(np.degrees(np.arctan2(C[1], C[0])) % 360.0),
                           distance_mm=self.rig.gantry.light_distance_mm, lights=self.lights)
        ti, pi = light_angles(L, self.plane)
        meas = np.array([ti, pi, tv, pv])
        ipl = ip - off
        vals = cv2.remap(lin, ipl[:, 0:1], ipl[:, 1:2], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(np.nan, np.nan, np.nan)).reshape(-1, 3)
        rawv = cv2.remap(rawb, ipl[:, 0:1], ipl[:, 1:2], cv2.INTER_NEAREST).reshape(-1, 3)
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
        _clip_and_scale(crop, K)  # cubic/Lanczos ring below zero at dark edges: clipped, then times K
        kscale = float(K[self.n_px // 2, self.n_px // 2])
        if not chart:
            return crop, meas, None, kscale
        # chart readings, compensated and divided by cos θi at each patch
        ipcl = ipc - off
        cv_ = cv2.remap(lin, ipcl[:, 0:1], ipcl[:, 1:2], cv2.INTER_LINEAR).reshape(len(self.centres), -1, 3)
        cr = cv2.remap(rawb, ipcl[:, 0:1], ipcl[:, 1:2], cv2.INTER_NEAREST).reshape(len(self.centres), -1, 3)
        ratio = np.asarray(compensation_factor(self.bpts[okp], vals[okp], Bref, self.centres[:, 0],
                                               self.centres[:, 1], degree=self.settings.black_degree,
                                               model_black=mb, model_target=mc), np.float64)
        cos_t = L[2] / np.linalg.norm(L[None, :] - self.centres_3d, axis=1)
        pv_ = cv_.mean(axis=1) * ratio[:, None] / cos_t[:, None]
        sat = np.any(cr >= 250, axis=(1, 2)) | np.any(cr <= 2, axis=(1, 2))
        pv_[sat] = np.nan
        return crop, meas, pv_, kscale


@numba.njit(cache=True, nogil=True)
def _clip_and_scale(crop, k):  # pragma: no cover - compiled
    """``np.maximum(crop, 0, out=crop); crop *= k[..., None]`` in one pass (the same float32
    values: NaN kept, −0 kept as ``np.maximum`` keeps it)."""
    h, w, c = crop.shape
    zero = np.float32(0.0)
    for i in range(h):
        for j in range(w):
            kk = k[i, j]
            for q in range(c):
                v = crop[i, j, q]
                if v < zero:
                    v = zero
                crop[i, j, q] = v * kk


def _point_pixels(px: FramePixels, pts: list[np.ndarray], box: tuple[int, int, int, int],
                  response: str) -> tuple[np.ndarray, np.ndarray]:
    """(linear float32, 8-bit) images (h, w, 3) of the box (x0, y0, x1, y1) of frame ``px`` in
    which the pixels that bilinear and nearest samples (:func:`cv2.remap`) at ``pts`` ((N, 2)
    float32 frame coordinates) read hold the frame's values; the others are undefined. OpenCV
    truncates a position to 1/32 pixel and reads the 2×2 pixels from (⌊x⌋, ⌊y⌋); the nearest
    pixel (rounded half to even) is one of them."""
    x0, y0, x1, y1 = box
    w = x1 - x0
    p = np.concatenate(pts)
    q = np.clip(np.nan_to_num(np.floor(p), nan=0.0, posinf=0.0, neginf=0.0), -2.0**30, 2.0**30).astype(np.int64)
    step = np.arange(2)
    xs = np.clip(q[:, 0:1] + step, x0, x1 - 1)[:, None, :]
    ys = np.clip(q[:, 1:2] + step, y0, y1 - 1)[:, :, None]
    idx = ((ys - y0) * w + (xs - x0)).ravel()
    raw, lin = _point_buffers((y1 - y0, w))
    ry, rx = idx // w + y0, idx % w + x0
    if not px.scatter(ry, rx, idx, raw.reshape(-1, 3), lin.reshape(-1, 3), _response_lut(response)):
        rgb = px.pixels(ry, rx)
        raw.reshape(-1, 3)[idx] = rgb
        lin.reshape(-1, 3)[idx] = linearize(rgb, response)
    return lin, raw


_BUFFERS = threading.local()


def _point_buffers(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Uninitialised (h, w, 3) uint8 and float32 images for :func:`_point_pixels`, the memory of
    the thread's previous ones reused (its few pixels are written where the last frame's were:
    in the cache, not on fresh pages)."""
    n = int(shape[0]) * int(shape[1]) * 3
    raw, lin = getattr(_BUFFERS, "raw", None), getattr(_BUFFERS, "lin", None)
    if raw is None or raw.size < n:
        raw, lin = np.empty(n, np.uint8), np.empty(n, np.float32)
        _BUFFERS.raw, _BUFFERS.lin = raw, lin
    return raw[:n].reshape(*shape, 3), lin[:n].reshape(*shape, 3)


@functools.lru_cache(maxsize=4)
def _response_lut(response: str) -> np.ndarray:
    """The table :func:`~btfscan.process._photometric.linearize` looks each 8-bit value up in."""
    lut = linearize(np.arange(256, dtype=np.uint8), response)
    lut.setflags(write=False)
    return lut


@dataclass(frozen=True)
class RegisteredSlice:
    """One slice's images and their record, sorted by view azimuth (what the write stage stores)."""

    selection: SliceSelection
    images: np.ndarray  # (n, h, w, 3) float16, compensated, before the colour matrix
    directions: np.ndarray  # (n, 4) θi, φi, θv, φv deg labelling the images (grid azimuths)
    measured: np.ndarray  # (n, 4) the chosen frames' measured directions
    frames: np.ndarray  # (n,) frame index of each image in the video
    chart: np.ndarray  # (n, 24, 3) chart readings / cos θi (NaN: clipped)
    kscale: np.ndarray  # (n,) exposure factor K at the crop centre
    rvec: np.ndarray  # (n, 3) poses of the chosen frames
    tvec: np.ndarray
    roles: list[str]  # each image's role in the selection ("grid", "bright", ...)
    warnings: list[str]
    rotation: dict  # the fitted rotation (RotationModel.to_dict)

    @property
    def entry(self):
        return self.selection.entry

    @property
    def index(self) -> int:
        return self.selection.index

    @property
    def path(self):
        return self.selection.path


#: sub-pixel passes per side of the border search of a frame averaged into a grid image, seeded
#: by the grid frame's corners moved by the arm's rotation (within a few pixels of the edge)
NEIGHBOUR_PASSES = 1


def _neighbour_geometry(px: FramePixels, k: int, cam: CameraModel, und: Undistorter, layout, label: str, predict,
                        near, *, response: str = "srgb") -> FrameGeometry | str:
    """:func:`~btfscan.process._select.frame_geometry` of frame ``k`` seeded by the pose ``near``
    (rvec, tvec, Δφ) of a measured frame: the border searched in its neighbourhood, of which only
    the pixels the undistortion reads are converted; the whole frame searched if it misses."""
    win = border_window(near, layout, cam, und)
    if win is not None:
        hint, x0, y0, x1, y1 = win
        try:
            try:  # first only the pixels near the hint's sides (the refinement reads no others)
                band = _band_region(px, und, hint, x0, y0, x1, y1, response=response, passes=NEIGHBOUR_PASSES)
                d = detect_border(band, layout, cam.K, label=f"{label} frame {k}", hint=hint, band_only=True,
                                  response=None, passes=NEIGHBOUR_PASSES)
            except BeyondBand:
                d = detect_border(und.region_from(px.gray_region, x0, y0, x1, y1), layout, cam.K,
                                  label=f"{label} frame {k}", hint=hint, response=response, passes=NEIGHBOUR_PASSES)
        except BtfscanError:
            d = None
        if d is not None:
            corners = d.corners + [x0, y0]
            rvec, tvec = solve_pose(corners, layout, cam.K)
            C = camera_centre(rvec, tvec)
            return FrameGeometry(int(k), corners, rvec, tvec, float(np.degrees(np.arctan2(C[1], C[0])) % 360.0))
    return frame_geometry(px.full(), k, cam, und, layout, label, predict)


#: the undistorted band's samples are remapped in rows of this many (a map of any length)
_BAND_ROW = 1024


def _band_region(px: FramePixels, und: Undistorter, hint: np.ndarray, x0: int, y0: int, x1: int,
                 y1: int, *, response: str, passes: int = 2) -> np.ndarray:
    """``linearize(und.region_from(px.gray_region, x0, y0, x1, y1), response, scale=255)`` at the
    pixels :func:`~btfscan.process._register.hint_band` lists for ``hint`` (the same float32
    values), 0 at the others: only those pixels are undistorted, and only the frame's pixels they
    read converted."""
    h, w = y1 - y0, x1 - x0
    idx = hint_band(hint, (h, w), passes=passes)
    out = np.zeros((h, w), np.float32)
    if not idx.size:
        return out
    sx0, sy0, sx1, sy1 = und.source_box(x0, y0, x1, y1)
    # the band's entries of the undistortion maps (source positions relative to the box), in
    # rows of _BAND_ROW, the last padded with (0, 0)
    n = -(-idx.size // _BAND_ROW) * _BAND_ROW
    m1s = np.zeros((n, 2), np.int16)
    m2s = np.zeros(n, und.map2.dtype)
    _band_maps(und.map1, und.map2, idx, w, x0, y0, sx0, sy0, m1s, m2s)
    src = px.gray_taps(m1s[:idx.size], sx0, sy0, sx1, sy1, relative=True)
    if src is None:
        src = px.gray_region(sx0, sy0, sx1, sy1)
    vals = cv2.remap(src, m1s.reshape(-1, _BAND_ROW, 2), m2s.reshape(-1, _BAND_ROW), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    out.reshape(-1)[idx] = linearize(vals, response, scale=255.0).reshape(-1)[:idx.size]
    return out


@numba.njit(cache=True, nogil=True)
def _band_maps(map1, map2, idx, w, x0, y0, sx0, sy0, m1s, m2s):  # pragma: no cover - compiled
    for k in range(idx.size):
        r = idx[k] // w
        y, x = y0 + r, x0 + idx[k] - r * w
        m1s[k, 0] = map1[y, x, 0] - sx0
        m1s[k, 1] = map1[y, x, 1] - sy0
        m2s[k] = map2[y, x]


def _window_members(s: SliceSelection, targets: np.ndarray, settings: ProcessSettings) -> dict[int, list]:
    """frame -> [(grid image j, weight)] of the frames averaged into each grid image."""
    members: dict[int, list[tuple[int, float]]] = {}
    ok = usable_frames(s.scan, dark=settings.dark, saturated=settings.saturated)
    for j, t in enumerate(targets):
        for f, w in zip(*grid_window(s.rotation, t, settings.grid_average_deg, n_frames=s.scan.n_frames,
                                     usable=ok, positions=s.scan.positions if s.scan.variable else None)):
            members.setdefault(int(f), []).append((j, float(w)))
    return members


def slice_stage(s: SliceSelection, progress: bool, *, inputs: CaptureInputs, plane: PlaneFit,
                registrar: FrameRegistrar, cam: CameraModel, und: Undistorter, cache: StageCache,
                settings: ProcessSettings) -> RegisteredSlice:
    """Register and compensate one slice's frames, build its grid images (cached)."""
    rig, capture, layout = inputs.rig, inputs.capture, inputs.layout
    entry, spec = s.entry, inputs.specs[s.index]
    n_px, pitch = registrar.n_px, registrar.pitch
    rkey = stage_key("slice", settings=settings.subset(SLICE_KEYS), files={"black": capture.black_brdf,
                     "chart": capture.chart}, select=s.key, plane=plane.info["plane"], board=layout.to_dict(),
                     crop=[n_px, pitch], gantry=asdict(rig.gantry), chart_placement=asdict(rig.chart),
                     response=rig.camera.response,
                     lights=None if registrar.lights is None else registrar.lights.to_dict())
    hit = cache.load(rkey)
    if hit is not None:
        return RegisteredSlice(selection=s, **hit[0], **hit[1])
    sel, rot = s.frames, s.rotation
    n = len(sel.frames)
    crops = np.empty((n, n_px, n_px, 3), np.float32)
    meas = np.empty((n, 4))
    chart_vals = np.full((n, len(registrar.centres), 3), np.nan)
    kscale = np.empty(n)
    grid = np.array([i for i, r in enumerate(sel.role) if r == "grid"])
    start = rig.gantry.start_camera_azimuth_deg
    targets = wrap_degrees(start + np.asarray(sel.target_azimuth)[grid])
    averaging = settings.resample and settings.grid_average_deg > 0  # --no-resample: measured azimuths
    members = _window_members(s, targets, settings) if averaging else {}
    acc = np.zeros((len(grid), n_px, n_px, 3), np.float32) if averaging else None
    wsum, tv_sum, dphi_sum = np.zeros(len(grid)), np.zeros(len(grid)), np.zeros(len(grid))
    index: dict[int, list[int]] = {}  # a frame may be chosen twice (e.g. bright and specular)
    for i, f in enumerate(sel.frames):
        index.setdefault(int(f), []).append(i)
    wanted = sorted(set(index) | set(members))
    # the fitted rotation's azimuth of every frame read (the scan's positions looked up once)
    az = dict(zip(wanted, rot.azimuth(s.scan.position(np.asarray(wanted, np.int64))).tolist()))
    predict = (lambda k, _rot=rot: az[k] if k in az else float(_rot.azimuth(s.scan.position(k))))
    tol = max(5.0, 3 * abs(rot.deg_per_frame))
    # the extra frames' poses are a stage of their own: a compensation setting does not re-detect them
    wkey = stage_key("window", settings=settings.subset(WINDOW_KEYS), select=s.key)
    whit = cache.load(wkey) if averaging else None
    window_pose: dict[int, tuple[np.ndarray, np.ndarray] | None] = {}
    if whit is not None:
        wa = whit[0]
        window_pose = {int(f): None for f in wa["failed"]}
        window_pose.update({int(f): (r, t) for f, r, t in zip(wa["frames"], wa["rvec"], wa["tvec"])})
    info = s.scan.info
    for k, fr in iter_frames(s.path, wanted, progress=progress, label=entry.name,
                             scan=s.scan, kept=getattr(s, "kept", None), convert=False):
        frame_label = f"slice {entry.name} frame {k}"
        img = FramePixels(fr, info.colour, rotation=info.rotation, label=f"{s.path}: frame {k}")
        if k in index:  # a chosen frame: its failures were handled by the selection
            i = index[k][0]
            reg = registrar(img, s.poses["rvec"][i], s.poses["tvec"][i], spec, frame_label)
            for i in index[k]:
                crops[i], meas[i], chart_vals[i], kscale[i] = reg
        else:  # a neighbour only averaged into grid images: skipped where it cannot be measured
            if k not in window_pose:
                gi = grid[members[k][0][0]]  # the chosen frame of the (first) window it is in
                near = (s.poses["rvec"][gi], s.poses["tvec"][gi],
                        float(circular_difference(predict(k), predict(int(sel.frames[gi])))))
                geo = _neighbour_geometry(img, k, cam, und, layout, f"slice {entry.name}", predict, near)
                bad = isinstance(geo, str) or abs(float(circular_difference(geo.phi_v_board, predict(k)))) > tol
                window_pose[k] = None if bad else (geo.rvec, geo.tvec)
            if window_pose[k] is None:
                continue
            try:
                reg = registrar(img, *window_pose[k], spec, frame_label, chart=False)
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
    distance = rig.gantry.light_distance_mm
    if averaging:
        # each grid image: the weighted mean of the frames around its azimuth, labelled with
        # the grid azimuth unless frames left out of the window moved their mean azimuth (by the
        # fitted rotation) by more than a tenth of a frame; the chosen frame stands for it where
        # none was usable
        for j, gi in enumerate(grid):
            if wsum[j] > 0:
                images[gi] = acc[j] / wsum[j]
                shift = dphi_sum[j] / wsum[j]
                pv = float(targets[j] if abs(shift) <= 0.1 * abs(rot.deg_per_frame)
                           else wrap_degrees(targets[j] + shift))
                tv = tv_sum[j] / wsum[j]
                ti, pi = light_angles(light_position(spec, arm_azimuth(tv, pv, plane.plane), distance_mm=distance,
                                                     lights=registrar.lights), plane.plane)
                directions[gi] = (ti, pi, tv, pv)
    elif settings.resample:
        # resampling onto the uniform azimuth grid (grid frames only; others keep their azimuth)
        res, lo, hi, w = resample_azimuth(crops, meas[:, 3], targets, max_gap_deg=3 * settings.step_deg)
        images[grid] = res
        tv_i = (1 - w) * meas[lo, 2] + w * meas[hi, 2]
        for j, gi in enumerate(grid):
            L = light_position(spec, arm_azimuth(tv_i[j], targets[j], plane.plane), distance_mm=distance,
                               lights=registrar.lights)
            ti, pi = light_angles(L, plane.plane)
            directions[gi] = (ti, pi, tv_i[j], targets[j])
    order = np.argsort(directions[:, 3], kind="stable")
    arrays = {"images": images[order].astype(np.float16), "directions": directions[order],
              "measured": meas[order], "frames": sel.frames[order], "chart": chart_vals[order],
              "kscale": kscale[order], "rvec": np.asarray(s.poses["rvec"])[order],
              "tvec": np.asarray(s.poses["tvec"])[order]}
    meta = {"roles": [sel.role[i] for i in order], "warnings": sel.warnings, "rotation": rot.to_dict()}
    cache.save(rkey, arrays, meta)
    return RegisteredSlice(selection=s, **arrays, **meta)

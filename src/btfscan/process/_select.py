"""Per-slice stage 1: scan the video and choose its frames with the measured rotation (paper §IV-C).

:func:`select_stage` runs, for one slice, the reduced-size scan of every frame (brightness,
sharpness, saturation; cached) and the frame choice at the nominal rotation, the border
and pose of each chosen frame, the rotation fitted to the measured azimuths and the choice
repeated with it (frames already measured are reused; cached). Its result is a
:class:`SliceSelection`.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from btfscan._errors import BtfscanError
from btfscan.geometry import circular_difference
from btfscan.process._cache import StageCache, stage_key
from btfscan.process._calib import CameraModel, Undistorter
from btfscan.process._frames import (
    INTRA_CODECS,
    FrameScan,
    FrameSelection,
    FrameStore,
    GridCandidates,
    KeptFrames,
    RotationModel,
    VideoInfo,
    fit_rotation,
    grid_window,
    iter_frames,
    plane_frame_picks,
    range_warnings,
    scan_video,
    video_info,
    select_frames,
    usable_frames,
)
from btfscan.process._register import BoardLayout, camera_centre, detect_border, solve_pose
from btfscan.process._settings import SELECT_KEYS, ProcessSettings, search_window
from btfscan.process._video import frame_rgb, rotate


@dataclass
class FrameGeometry:
    """Border corners, pose and camera azimuth (board frame) of one measured frame."""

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


def border_window(near, layout, cam, und) -> tuple[np.ndarray, int, int, int, int] | None:
    """Where to search the border of a frame whose pose is near a measured one: ``near`` (rvec, tvec,
    Δφ), the pose of a frame Δφ of azimuth away. Returns the measured frame's outer corners moved by
    the rotation (relative to the window) and the window x0, y0, x1, y1 (24 px around them), or None
    where it leaves the frame."""
    rv, tv = _rotated_pose(*near)
    hint, _ = cv2.projectPoints(layout.outer_corners(), rv, tv, cam.K, None)
    hint = hint.reshape(4, 2)
    pad = 24
    x0, y0 = (max(0, int(v) - pad) for v in hint.min(axis=0))
    x1, y1 = int(hint[:, 0].max()) + pad, int(hint[:, 1].max()) + pad
    if x1 > und.camera.width or y1 > und.camera.height:
        return None
    return hint - [x0, y0], x0, y0, x1, y1


def frame_geometry(img, k: int, cam, und, layout, label, predict=None, near=None) -> FrameGeometry | str:
    """Border, pose and camera azimuth of frame ``k`` (or the reason it failed). ``predict(frame)``,
    the azimuth expected from the arm's rotation, settles an ambiguous orientation dot. ``near``:
    (rvec, tvec, Δφ) of a measured frame Δφ of azimuth away, whose corners moved by the rotation
    seed a faster search (the full search runs if they miss)."""
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    det = None
    win = None if near is None else border_window(near, layout, cam, und)
    if win is not None:  # undistort and search only the border's neighbourhood
        hint, x0, y0, x1, y1 = win
        roi = und.region(gray, x0, y0, x1, y1)
        try:
            d = detect_border(roi, layout, cam.K, label=f"{label} frame {k}", hint=hint)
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


def _measure_frames(path, frames, cam, und, layout, label, progress, predict=None, scan=None, kept=None,
                    retain=None) -> dict[int, FrameGeometry | str]:
    """:func:`frame_geometry` of each of ``frames`` of the video at ``path`` (``scan``: its
    :class:`FrameScan`, whose colour, rotation and timestamps the decoder uses; ``kept``: frames
    the scan kept, not decoded again; ``retain``: receives the frames decoded here)."""
    return {int(k): frame_geometry(img, int(k), cam, und, layout, label, predict)
            for k, img in iter_frames(path, frames, progress=progress, label=label, scan=scan, kept=kept,
                                      retain=retain)}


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
            # grid frames: the search window; bright and specular: ±0.8° (2 frames at 900 a turn)
            reach = (search_window(settings, scan.n_frames) if sel.role[i] == "grid"
                     else max(1, int(round(2 * scan.n_frames / 900))))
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


#: the most bytes of decoded frames (YCbCr 4:2:0) a slice's scan keeps for the frame choice
KEEP_BYTES = 512 * 2**20
#: the bytes of each slice's FrameStore held in memory (the rest goes to a file in the stage cache)
STORE_MEMORY_BYTES = 16 * 2**20
#: share of the free disk space a slice's FrameStore may fill (a slice of 4K video beyond it is
#: partly decoded again instead)
STORE_DISK_SHARE = 1 / 32
#: pixels kept around the board's projection in a stored frame's region
STORE_MARGIN_PX = 32


def board_region(img, k: int, *, cam: CameraModel, und: Undistorter, layout: BoardLayout, rig,
                 label: str) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) of upright frame ``img`` (its index ``k``) that every later stage reads
    during the whole turn: the projection of the disc that holds the board (the black reference
    square, the chart and the dot, turning about the board's centre) at the pose measured in this
    frame, with :data:`STORE_MARGIN_PX` pixels around it; None if the border is not found. The
    camera circles the board's centre (``docs/conventions.md``): the disc's projection holds the
    board at every azimuth of the turn, whatever the arm's speed."""
    g = frame_geometry(img, k, cam, und, layout, label)
    if isinstance(g, str):
        return None
    b = rig.board
    # the chart's farthest patch, for a chart of up to 8 × 6 patches (the usual one has 6 × 4)
    chart = np.hypot(*rig.chart.center_mm) + np.hypot(8.0, 6.0) * (rig.chart.patch_mm + rig.chart.gap_mm) / 2
    radius = max(b.black_outer_mm * np.sqrt(2.0), chart, np.hypot(*b.dot_center_mm) + b.dot_diameter_mm) + 2.0
    a = np.radians(np.arange(0.0, 360.0, 2.0))
    ring = np.column_stack([radius * np.cos(a), radius * np.sin(a), np.zeros(a.size)])
    pts, _ = cv2.projectPoints(ring, g.rvec, g.tvec, cam.K, cam.dist)
    pts = pts.reshape(-1, 2)
    h, w = img.shape[:2]
    m = STORE_MARGIN_PX
    x0, y0 = (max(0, int(np.floor(v)) - m) for v in pts.min(axis=0))
    x1, y1 = min(w, int(np.ceil(pts[:, 0].max())) + m + 1), min(h, int(np.ceil(pts[:, 1].max())) + m + 1)
    if x1 - x0 < 16 or y1 - y0 < 16:
        return None
    return x0, y0, x1, y1


def _coded_region(rect, info: VideoInfo) -> tuple[int, int, int, int]:
    """An upright frame's region (x0, y0, x1, y1) in the coded frame (before the display rotation)."""
    r = int(info.rotation) % 360
    if r == 0:
        return rect
    wc, hc = (info.height, info.width) if r in (90, 270) else (info.width, info.height)
    x0, y0, x1, y1 = rect
    xs = rotate(np.broadcast_to(np.arange(wc, dtype=np.int32)[None, :], (hc, wc)), r)[y0:y1, x0:x1]
    ys = rotate(np.broadcast_to(np.arange(hc, dtype=np.int32)[:, None], (hc, wc)), r)[y0:y1, x0:x1]
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def _frame_store(info: VideoInfo, *, cache: StageCache, cam, und, layout, rig, label: str) -> FrameStore:
    """The :class:`FrameStore` of an inter-frame video's scan, its region found in its first frames."""
    import shutil

    def locate(frame, k):
        img = frame_rgb(frame, info.colour, rotation=info.rotation)
        rect = board_region(img, k, cam=cam, und=und, layout=layout, rig=rig, label=label)
        return None if rect is None else _coded_region(rect, info)

    free = shutil.disk_usage(cache.root).free
    return FrameStore(cache.root, memory_bytes=STORE_MEMORY_BYTES, disk_bytes=int(free * STORE_DISK_SHARE),
                      locate=locate)


def register_frames(sel: FrameSelection, rot: RotationModel, scan: FrameScan, settings: ProcessSettings,
                    start_azimuth: float, *, margin: int = 2) -> set[int]:
    """The frames the register stage reads for a slice (its chosen frames and, with the grid
    average, the frames of each grid azimuth's window; ``margin`` frames more on each side)."""
    out = {int(f) for f in sel.frames}
    if settings.resample and settings.grid_average_deg > 0:
        ok = usable_frames(scan, dark=settings.dark, saturated=settings.saturated)
        grid = [i for i, r in enumerate(sel.role) if r == "grid"]
        for t in np.mod(start_azimuth + np.asarray(sel.target_azimuth)[grid], 360.0):
            f, _ = grid_window(rot, float(t), settings.grid_average_deg, n_frames=scan.n_frames, usable=ok,
                               positions=scan.positions if scan.variable else None)
            for k in f.tolist():
                out.update(range(k - margin, k + margin + 1))
    return out

# a slice whose sample region is clipped in this share of its pixels in the median frame is overexposed
CLIPPED_WARN = 0.02


def capture_warnings(scan: FrameScan, geo: dict, label: str) -> list[str]:
    """Named warnings of a slice that processing can use but measures badly: a border lost in most
    of the measured frames, a video overexposed throughout, frames whose data is damaged
    (``docs/errors.md``, "Warnings")."""
    out = []
    bad = [] if scan.corrupt is None else [int(k) for k in scan.corrupt]
    if bad:
        shown = ", ".join(map(str, bad[:8])) + (", …" if len(bad) > 8 else "")
        out.append(f"{label}: {len(bad)} frame(s) hold damaged data (frame {shown}; the decoder would conceal "
                   "it silently); they are not used (copy the video from the camera again)")
    odd = [] if scan.outliers is None else [int(k) for k in scan.outliers]
    if odd:
        shown = ", ".join(map(str, odd[:8])) + (", …" if len(odd) > 8 else "")
        out.append(f"{label}: {len(odd)} frame(s) differ from both neighbours far more than the neighbours "
                   f"differ from each other (frame {shown}): damaged data the decoder concealed, or a flash?")
    lost = sum(isinstance(g, str) for g in geo.values())
    if geo and lost > len(geo) / 2:
        out.append(f"{label}: the border was found in only {len(geo) - lost} of {len(geo)} measured frames; "
                   "the slice's geometry rests on few frames (keep the whole board in view and in focus)")
    out += range_warnings(scan, label)
    clipped = float(np.median(scan.saturated)) if len(scan.saturated) else 0.0
    if clipped > CLIPPED_WARN:
        out.append(f"{label}: {100 * clipped:.0f} % of the sample's pixels are clipped in the median frame; "
                   "the video is overexposed throughout and its highlights are lost (lower the exposure)")
    return out


def _nominal(rig, entry, n_frames: int) -> RotationModel:
    """The rotation the frame choice starts from: one turn over the video, from the rig's start azimuth."""
    sign = 1.0 if entry.camera_rotation == "ccw" else -1.0
    return RotationModel(rig.gantry.start_camera_azimuth_deg, sign * 360.0 / n_frames)


def _dropping_rate(info: VideoInfo) -> float:
    """The mean frame rate of a video whose frames were dropped (its mean rate more than 1 % below
    its nominal one), whose frames the choice places by time; 0 for a constant rate."""
    if info.nominal_fps > 0 and info.fps > 0 and info.fps < 0.99 * info.nominal_fps:
        return float(info.fps) * (info.n_frames - 1) / max(info.n_frames, 1)
    return 0.0


def _select_slice(rig, entry, path, scan: FrameScan, cam, und, layout, settings, progress, label, kept=None,
                  retain=None):
    rot = _nominal(rig, entry, scan.n_frames)
    geo: dict[int, Any] = {}
    sel = None
    rounds = max(1, settings.rotation_rounds)
    for _round in range(rounds + 2):
        if _round < rounds:
            sel = select_frames(scan, rot, step_deg=settings.step_deg, window=search_window(settings, scan.n_frames),
                                n_bright=settings.n_bright, specular_offset_deg=settings.specular_offset_deg,
                                dark=settings.dark, saturated=settings.saturated, label=label)
        new = [int(f) for f in sel.frames if int(f) not in geo]
        predict = (lambda k, _rot=rot: float(_rot.azimuth(scan.position(k))))
        geo.update(_measure_frames(path, new, cam, und, layout, label, progress, predict, scan, kept, retain))
        for _ in range(4):
            sel, need = _replace_failed(sel, geo, scan, settings, label)
            if not need:
                break
            geo.update(_measure_frames(path, [k for k in need if k not in geo], cam, und, layout, label, progress,
                                       predict, scan, kept, retain))
        good = [g for g in geo.values() if not isinstance(g, str)]
        if len(good) < 3:
            raise BtfscanError(f"{label}: the border was found in only {len(good)} frames")
        rot = fit_rotation(scan.position([g.frame for g in good]), [g.phi_v_board for g in good])
        if rot.frames_per_turn > scan.n_frames * 1.02:
            raise BtfscanError(f"{label}: the camera turns {360 * scan.n_frames / rot.frames_per_turn:.0f}° "
                               f"during the video; expected a full turn (360°)")
        # frames whose azimuth contradicts the fitted rotation (e.g. a misread orientation dot)
        tol = max(5.0, 3 * abs(rot.deg_per_frame))
        bad = 0
        for g in good:
            if abs(float(circular_difference(g.phi_v_board, rot.azimuth(scan.position(g.frame))))) > tol:
                geo[g.frame] = (f"{label} frame {g.frame}: measured azimuth {g.phi_v_board:.1f}° contradicts the "
                                f"rotation fitted to the other frames "
                                f"({float(rot.azimuth(scan.position(g.frame))):.1f}°)")
                bad += 1
        if _round >= rounds - 1 and bad == 0:
            break
    sel, need = _replace_failed(sel, geo, scan, settings, label)
    if need:
        raise BtfscanError(f"{label}: could not measure frames {need} consistently")
    sel = replace(sel, warnings=[*sel.warnings, *capture_warnings(scan, geo, label)])
    return sel, rot, geo


@dataclass(frozen=True)
class SliceSelection:
    """One slice's scan and frame choice: the chosen frames, their poses and the fitted rotation."""

    entry: Any  # the rig's slice entry (btfscan.io.SliceEntry)
    path: Path  # its video
    index: int  # canonical slice index (2·pair + kind)
    scan: FrameScan
    frames: FrameSelection
    rotation: RotationModel
    poses: dict[str, np.ndarray]  # corners (n, 4, 2) undistorted px, rvec (n, 3), tvec (n, 3) per chosen frame
    key: str  # the selection's cache key (the later stages' keys build on it)
    # decoded frames (PyAV, by index) of an inter-frame video kept for the later stages, so that
    # they are not decoded again: the plane fit's (plane_frame_picks; dropped once the plane is
    # fitted) and the bright and specular frames (dropped once the slice is registered)
    kept: dict = field(default_factory=dict, repr=False, compare=False)


def select_stage(item: tuple[Any, Path], progress: bool, *, rig, cam: CameraModel, und: Undistorter,
                 layout: BoardLayout, cache: StageCache,
                 settings: ProcessSettings) -> tuple[SliceSelection, dict[str, float]]:
    """Scan and frame choice of one slice ``item`` = (rig slice entry, video path).

    Returns the selection and the seconds spent in each of its two parts (``scan``, ``select``).
    """
    entry, path = item
    label = f"slice {entry.name} ({path.name})"
    t0 = time.perf_counter()
    cam_rig = rig.camera
    skey = stage_key("scan", files={"video": path}, reduce=settings.scan_reduce,
                     colour=[cam_rig.range, cam_rig.matrix])
    hit = cache.load(skey)
    cands = store = None
    if hit is None:
        info = video_info(path, colour_range=cam_rig.range, colour_matrix=cam_rig.matrix)
        if info.codec not in INTRA_CODECS and info.n_frames > 2:
            # the scan decodes every frame at full size: it keeps the grid frames' candidates
            n = info.n_frames
            cands = GridCandidates.for_selection(
                _nominal(rig, entry, n), n_frames=n, step_deg=settings.step_deg, window=search_window(settings, n),
                n_bright=settings.n_bright, specular_offset_deg=settings.specular_offset_deg, dark=settings.dark,
                saturated=settings.saturated, rate=_dropping_rate(info))
            if cands.capacity * info.width * info.height * 1.5 > KEEP_BYTES:  # 4K: decode them again instead
                cands = None
            # and every frame's region around the board, for the choice's other frames and the later stages
            store = _frame_store(info, cache=cache, cam=cam, und=und, layout=layout, rig=rig, label=label)
        scan = scan_video(path, reduce=settings.scan_reduce, progress=progress, label=entry.name, info=info,
                          candidates=cands, store=store)
        cache.save(skey, scan.to_arrays(), {"info": asdict(scan.info), "scale": scan.scale,
                                            "luma_range": list(scan.luma_range)})
    else:
        a, m = hit
        scan = FrameScan(VideoInfo(**m["info"]), a["brightness"], a["sharpness"], a["saturated"], m["scale"],
                         times=a.get("times"), luma_range=tuple(m.get("luma_range", (0.0, 255.0, 1.0))),
                         pts=a.get("pts"), keyframes=a.get("keyframes"), corrupt=a.get("corrupt"),
                         outliers=a.get("outliers"))
    t_scan = time.perf_counter() - t0
    t0 = time.perf_counter()
    selkey = stage_key("select", settings=settings.subset(SELECT_KEYS), scan=skey, camera=cam.to_dict(),
                       layout=layout.to_dict(), rig=[rig.gantry.start_camera_azimuth_deg, entry.camera_rotation])
    hit = cache.load(selkey)
    kept: KeptFrames | dict = {}
    if hit is None:
        inter = scan.info.codec not in INTRA_CODECS
        retain: dict | None = {} if inter else None
        sel, rot, geo = _select_slice(rig, entry, path, scan, cam, und, layout, settings, progress, label,
                                      kept=None if cands is None and store is None else
                                      KeptFrames(None if cands is None else cands.frames, store),
                                      retain=retain)
        if inter:
            # decoded here already and kept: the plane fit's frames, and the bright and specular
            # ones, whole; and the store's regions of the frames the register stage reads
            pool = {**(cands.frames if cands is not None else {}), **retain}
            picks = [i for i, r in enumerate(sel.role) if r != "grid"]
            if settings.fit_plane:
                picks += plane_frame_picks(sel.role, settings.plane_frames_per_slice)
            if store is not None:  # the store holds them all (their regions: what the later stages read)
                store.keep_only(register_frames(sel, rot, scan, settings, rig.gantry.start_camera_azimuth_deg))
                kept = KeptFrames(None, store)
            else:
                kept = KeptFrames({int(sel.frames[i]): pool[int(sel.frames[i])] for i in picks
                                   if int(sel.frames[i]) in pool})
        elif store is not None:
            store.close()
        cands = retain = store = None
        gs = [geo[int(f)] for f in sel.frames]
        if any(isinstance(g, str) for g in gs):  # measured in round 1 only: measure now
            raise BtfscanError(next(g for g in gs if isinstance(g, str)))
        poses = {"corners": np.stack([g.corners for g in gs]), "rvec": np.stack([g.rvec for g in gs]),
                 "tvec": np.stack([g.tvec for g in gs])}
        cache.save(selkey, poses, {"selection": sel.to_dict(), "rotation": rot.to_dict()})
    else:
        poses, m = hit
        sel = FrameSelection.from_dict(m["selection"])
        rot = RotationModel(**m["rotation"])
        if store is not None:  # a scan run again beside a cached choice: its frames for the later stages
            store.keep_only(register_frames(sel, rot, scan, settings, rig.gantry.start_camera_azimuth_deg))
            kept, store = KeptFrames(None, store), None
    result = SliceSelection(entry=entry, path=path, index=rig.canonical_index(entry), scan=scan, frames=sel,
                            rotation=rot, poses=poses, key=selkey, kept=kept)
    return result, {"scan": t_scan, "select": time.perf_counter() - t0}

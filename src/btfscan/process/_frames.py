"""Stage 1: frame scan and frame selection (paper §IV-C "Frame Filtering"; docs/processing.md).

A reduced-size decode pass (FFmpeg's ``lowres`` JPEG decoding through PyAV) measures every
frame's mean brightness and an edge-based sharpness (variance of the Laplacian); a linear
model maps frame index to camera azimuth; per slice 30 frames are chosen: 24 at 15° steps,
each the sharpest within ±4 frames, the two brightest frames of the sequence and, 1° on each
side of them, four frames around the specular reflections. Only the chosen frames are then
decoded at full resolution (for intra-only codecs such as M-JPEG the other packets are not
decoded at all).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm import tqdm

from btfscan._errors import BtfscanError

#: Codecs whose every frame is a key frame: packets can be skipped without decoding.
_INTRA_CODECS = {"mjpeg", "ljpeg", "jpegls", "png", "rawvideo", "ffv1", "huffyuv", "ffvhuff", "utvideo", "prores"}
_LOWRES_CODECS = {"mjpeg"}  # FFmpeg decoders that honour the "lowres" option


@dataclass
class VideoInfo:
    path: str
    width: int
    height: int
    fps: float
    n_frames: int  # as declared by the container (0 if unknown)
    codec: str


@dataclass
class FrameScan:
    """Per-frame measurements of one video from a reduced-size decode."""

    info: VideoInfo
    brightness: NDArray[np.float64]  # mean 8-bit luma in the region of interest
    sharpness: NDArray[np.float64]  # variance of the Laplacian of the luma (edge-based blur metric)
    saturated: NDArray[np.float64]  # fraction of ROI pixels at >= 250
    scale: int = 1  # reduction factor of the scan

    @property
    def n_frames(self) -> int:
        return int(self.brightness.shape[0])

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"brightness": self.brightness, "sharpness": self.sharpness, "saturated": self.saturated}


def _open(path: str | os.PathLike):
    import av

    p = Path(path)
    if not p.is_file():
        raise BtfscanError(f"{p}: video not found")
    try:
        container = av.open(str(p))
    except Exception as exc:  # PyAV raises several error types
        raise BtfscanError(f"{p}: unreadable video ({type(exc).__name__}: {exc})") from None
    if not container.streams.video:
        container.close()
        raise BtfscanError(f"{p}: the file has no video stream")
    return container


def video_info(path: str | os.PathLike) -> VideoInfo:
    """Container metadata of a video: size, frame rate, declared frame count, codec."""
    container = _open(path)
    try:
        st = container.streams.video[0]
        cc = st.codec_context
        if cc is None or not cc.width or not cc.height:
            raise BtfscanError(f"{path}: the video stream has no decodable codec or frame size (corrupt header?)")
        rate = st.average_rate or st.base_rate or st.guessed_rate
        fps = float(rate) if rate else 0.0
        return VideoInfo(str(path), int(cc.width), int(cc.height), fps, int(st.frames or 0), str(cc.name))
    finally:
        container.close()


def scan_video(
    path: str | os.PathLike,
    *,
    roi: tuple[float, float, float, float] = (0.25, 0.25, 0.75, 0.75),
    reduce: int = 4,
    progress: bool = True,
    label: str | None = None,
) -> FrameScan:
    """Decode every frame at reduced size and measure brightness, sharpness and saturation.

    ``roi`` is (x0, y0, x1, y1) as fractions of the frame (the sample area). For M-JPEG the
    decoder itself reduces the size (``lowres``), otherwise frames are decoded and downscaled.
    A video that stops decoding part-way (truncated) raises a :class:`BtfscanError` naming the
    first frame that could not be read.
    """
    info = video_info(path)
    container = _open(path)
    st = container.streams.video[0]
    st.thread_type = "AUTO"
    lowres = {1: 0, 2: 1, 4: 2, 8: 3}.get(int(reduce), 0)
    decoder_reduces = info.codec in _LOWRES_CODECS and lowres > 0
    if decoder_reduces:
        st.codec_context.options = {"lowres": str(lowres)}
    bright: list[float] = []
    sharp: list[float] = []
    sat: list[float] = []
    bar = tqdm(total=info.n_frames or None, desc=f"scan {label or Path(path).name}", unit="frame",
               disable=None if progress else True, leave=False)
    try:
        for frame in container.decode(st):
            g = frame.to_ndarray(format="gray")
            if not decoder_reduces and reduce > 1:
                g = cv2.resize(g, (g.shape[1] // reduce, g.shape[0] // reduce), interpolation=cv2.INTER_AREA)
            h, w = g.shape
            r = g[int(roi[1] * h): max(int(roi[3] * h), int(roi[1] * h) + 3),
                  int(roi[0] * w): max(int(roi[2] * w), int(roi[0] * w) + 3)]
            bright.append(float(r.mean()))
            lap = cv2.Laplacian(r, cv2.CV_32F, ksize=3)
            sharp.append(float(lap.var()))
            sat.append(float(np.count_nonzero(r >= 250)) / r.size)
            bar.update(1)
    except BtfscanError:
        raise
    except Exception as exc:
        raise BtfscanError(
            f"{path}: video unreadable after frame {len(bright)} ({type(exc).__name__}: {exc}); "
            f"expected {info.n_frames or 'all'} frames (truncated or corrupt file?)"
        ) from None
    finally:
        bar.close()
        container.close()
    if not bright:
        raise BtfscanError(f"{path}: no frame could be decoded")
    if info.n_frames and len(bright) < info.n_frames:
        raise BtfscanError(
            f"{path}: only {len(bright)} of the {info.n_frames} declared frames decode (truncated video?)"
        )
    return FrameScan(info, np.array(bright), np.array(sharp), np.array(sat), scale=int(reduce))


# --------------------------------------------------------------------------------------------
# frame index <-> azimuth


@dataclass(frozen=True)
class RotationModel:
    """Camera azimuth of frame k: φv(k) = phi0 + deg_per_frame · k (degrees, unwrapped)."""

    phi0: float
    deg_per_frame: float

    def azimuth(self, frames: ArrayLike) -> NDArray[np.float64]:
        return np.mod(self.phi0 + self.deg_per_frame * np.asarray(frames, dtype=np.float64), 360.0)

    def frame_of(self, phi: ArrayLike, *, n_frames: int) -> NDArray[np.float64]:
        """Fractional frame index at which azimuth φ is reached during the first turn."""
        d = np.mod((np.asarray(phi, dtype=np.float64) - self.phi0) * np.sign(self.deg_per_frame), 360.0)
        return d / abs(self.deg_per_frame)

    @property
    def frames_per_turn(self) -> float:
        return 360.0 / abs(self.deg_per_frame)

    def to_dict(self) -> dict:
        return asdict(self)


def nominal_rotation(*, fps: float, deg_per_s: float, phi0: float = 0.0) -> RotationModel:
    """The rotation from the frame rate and the motor's nominal speed.

    >>> nominal_rotation(fps=30, deg_per_s=12).frame_of(15.0, n_frames=900).item()
    37.5
    """
    if fps <= 0 or deg_per_s == 0:
        raise BtfscanError(f"nominal rotation needs fps > 0 and a non-zero speed, got fps={fps}, speed={deg_per_s}")
    return RotationModel(float(phi0), float(deg_per_s) / float(fps))


def fit_rotation(frames: ArrayLike, phi: ArrayLike, *, prior: RotationModel | None = None) -> RotationModel:
    """Fit the rotation to azimuths measured at some frames (e.g. from the extrinsics).

    The measured azimuths are unwrapped along the frame order (samples closer than a
    quarter turn apart), fitted by least squares, and outliers beyond 3 robust sigmas
    (minimum 1°) are dropped once.

    >>> k = np.arange(0, 900, 50); m = fit_rotation(k, np.mod(5 + 0.4 * k, 360))
    >>> round(m.phi0, 6), round(m.deg_per_frame, 6)
    (5.0, 0.4)
    """
    k = np.asarray(frames, dtype=np.float64)
    p = np.asarray(phi, dtype=np.float64)
    order = np.argsort(k)
    k, p = k[order], p[order]
    if k.size < 2:
        raise BtfscanError("fit_rotation: need azimuths measured at two frames at least")
    un = np.degrees(np.unwrap(np.radians(p)))
    keep = np.ones(k.size, bool)
    for _ in range(2):
        A = np.column_stack([np.ones(keep.sum()), k[keep]])
        coef, *_ = np.linalg.lstsq(A, un[keep], rcond=None)
        res = un - (coef[0] + coef[1] * k)
        mad = np.median(np.abs(res[keep])) * 1.4826
        keep = np.abs(res) <= max(3 * mad, 1.0)
        if keep.sum() < 2:
            break
    phi0 = float(np.mod(coef[0], 360.0))
    return RotationModel(phi0, float(coef[1]))


# --------------------------------------------------------------------------------------------
# selection


@dataclass
class FrameSelection:
    """The chosen frames of one slice, in ascending azimuth order within each role."""

    frames: NDArray[np.int64]  # frame indices
    role: list[str]  # "grid", "bright" or "specular" per frame
    target_azimuth: NDArray[np.float64]  # nominal azimuth each frame stands for (model azimuth for non-grid)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"frames": self.frames.tolist(), "role": list(self.role),
                "target_azimuth": self.target_azimuth.tolist(), "warnings": list(self.warnings)}

    @classmethod
    def from_dict(cls, d: dict) -> "FrameSelection":
        return cls(np.asarray(d["frames"], np.int64), list(d["role"]), np.asarray(d["target_azimuth"], float),
                   list(d.get("warnings", [])))


def usable_frames(scan: FrameScan, *, dark: float = 3.0, saturated: float = 0.5) -> NDArray[np.bool_]:
    """Frames that are neither (almost) black nor mostly saturated in the region of interest."""
    return (scan.brightness >= dark) & (scan.saturated <= saturated)


def select_frames(
    scan: FrameScan,
    rotation: RotationModel,
    *,
    step_deg: float = 15.0,
    window: int = 4,
    n_bright: int = 2,
    specular_offset_deg: float = 1.0,
    min_separation_deg: float = 10.0,  # as the sparse path (simulate._sparse.BRIGHTEST_SEPARATION_DEG)
    dark: float = 3.0,
    saturated: float = 0.5,
    label: str = "slice",
) -> FrameSelection:
    """Choose the frames of one slice (paper §IV-C).

    ``360/step_deg`` grid frames (24 for 15°), each the sharpest usable frame within ±``window``
    frames of the frame nominally at that azimuth; the ``n_bright`` brightest usable frames
    (peaks at least ``min_separation_deg`` apart); and one frame ``specular_offset_deg`` on each
    side of every bright frame. Frames chosen as bright or specular are not reused as grid
    frames. Raises :class:`BtfscanError` naming the slice and frame when no usable frame is left
    for a grid azimuth; neighbours replace unusable frames where possible (listed in ``warnings``).
    """
    n = scan.n_frames
    ok = usable_frames(scan, dark=dark, saturated=saturated)
    warnings: list[str] = []
    turn = rotation.frames_per_turn
    if turn > n * 1.02:
        raise BtfscanError(
            f"{label}: the video has {n} frames but one turn takes {turn:.0f} frames at the rig's speed; "
            "the recording does not cover a full turn"
        )
    chosen: list[int] = []
    roles: list[str] = []
    targets: list[float] = []
    # --- brightest frames (non-maximum suppression over min_separation_deg)
    b = np.where(ok, scan.brightness, -np.inf)
    sep = int(np.ceil(min_separation_deg / abs(rotation.deg_per_frame)))
    bright: list[int] = []
    bb = b.copy()
    for _ in range(n_bright):
        i = int(np.argmax(bb))
        if not np.isfinite(bb[i]):
            break
        bright.append(i)
        lo, hi = max(0, i - sep), min(n, i + sep + 1)
        bb[lo:hi] = -np.inf
        # the sequence is a full circle: also suppress the wrapped neighbourhood
        if turn <= n * 1.02:
            w = int(round(turn))
            for j in (i - w, i + w):
                bb[max(0, j - sep): max(0, min(n, j + sep + 1))] = -np.inf
    bright.sort()
    off = specular_offset_deg / abs(rotation.deg_per_frame)
    spec: list[int] = []
    for i in bright:
        for s in (-1, 1):
            j = int(round(i + s * off))
            if j == i:
                j = i + s
            j = int(np.clip(j, 0, n - 1))
            spec.append(j)
    for i in bright:
        chosen.append(i), roles.append("bright"), targets.append(float(rotation.azimuth(i)))
    for j in spec:
        chosen.append(j), roles.append("specular"), targets.append(float(rotation.azimuth(j)))
    taken = set(chosen)
    # --- grid frames
    grid_phi = np.arange(0.0, 360.0 - 1e-9, step_deg)
    centre = np.rint(rotation.frame_of(grid_phi, n_frames=n)).astype(np.int64)
    for phi, c in zip(grid_phi, centre):
        c = int(min(c, n - 1))
        lo, hi = max(0, c - window), min(n, c + window + 1)
        cand = [k for k in range(lo, hi) if ok[k] and k not in taken]
        reach = window
        while not cand and reach < 2 * window + 2:  # widen to the nearest free neighbours
            reach += 1
            cand = [k for k in (c - reach, c + reach) if 0 <= k < n and ok[k] and k not in taken]
        if not cand:
            bad = [k for k in range(lo, hi) if not ok[k]]
            why = (
                f"frames {lo}..{hi - 1} are too dark (mean < {dark}) or saturated (> {saturated:.0%} of pixels)"
                if bad else f"frames {lo}..{hi - 1} are already used"
            )
            raise BtfscanError(f"{label}: no usable frame for azimuth {phi:g}° (around frame {c}): {why}")
        if not ok[c]:
            warnings.append(f"{label}: frame {c} (azimuth {phi:g}°) unusable (dark/saturated); using a neighbour")
        k = cand[int(np.argmax(scan.sharpness[cand]))]
        chosen.append(k), roles.append("grid"), targets.append(float(phi))
        taken.add(k)
    return FrameSelection(np.asarray(chosen, np.int64), roles, np.asarray(targets), warnings)


def grid_window(
    rotation: RotationModel, phi: float, half_width_deg: float, *, n_frames: int,
    usable: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Frames around the moment the camera passes azimuth ``phi`` and their weights (see
    :func:`window_weights`): the linear interpolation between the two bracketing frames for a
    half-width of one frame (the least used: a shorter video's frames are further apart), an
    average over more frames (less noise) for wider ones; the weighted mean azimuth is ``phi``
    when the whole window lies in the video.

    The video covers about one turn: the window is taken from the pass with the most frames in
    it, and completed from the other pass where the video's start or end cuts it (a window at
    the start azimuth lies partly at the end of the video); frames not ``usable`` are left out.

    >>> f, w = grid_window(RotationModel(0.0, 0.4), 15.0, 0.8, n_frames=900)
    >>> f.tolist(), np.round(w, 3).tolist()
    ([36, 37, 38, 39], [0.125, 0.875, 0.875, 0.125])
    """
    h = max(half_width_deg / abs(rotation.deg_per_frame), 1.0)
    c0 = float(rotation.frame_of(phi, n_frames=n_frames))
    passes = []
    for c in (c0, c0 - rotation.frames_per_turn, c0 + rotation.frames_per_turn):
        f = np.arange(int(np.floor(c - h)) + 1, int(np.ceil(c + h)))
        f = f[(f >= 0) & (f < n_frames)]
        if usable is not None:
            f = f[usable[f]]
        d = f - c
        keep = window_weights(d, h) > 1e-9
        passes.append((f[keep], d[keep]))
    passes.sort(key=lambda p: -p[0].size)
    frames, offsets = list(passes[0][0]), list(passes[0][1])
    for f, d in passes[1:]:  # offsets the main pass lacks (half a frame from any it has)
        for fi, di in zip(f, d):
            if not offsets or np.min(np.abs(np.asarray(offsets) - di)) > 0.5:
                frames.append(fi)
                offsets.append(di)
    order = np.argsort(offsets)
    d = np.asarray(offsets, np.float64)[order]
    return np.asarray(frames, np.int64)[order], window_weights(d, h)


def window_weights(offset: ArrayLike, half_width: float) -> NDArray[np.float64]:
    """Weights of frames ``offset`` frames from a window's centre, zero at ``half_width`` (≥ 1)
    frames: a flat top of half-width ``half_width − 1`` smoothed by a one-frame hat (the box
    convolved with the linear-interpolation kernel), so that at any phase of the frames the
    weights have the same sum and their mean offset is exactly 0 — as many frames at equal
    weight as the window holds (the least noise) without pulling the mean azimuth off the grid.
    A half-width of one frame is the linear interpolation between the bracketing frames.

    >>> window_weights([-1.5, -0.5, 0.5, 1.5], 2.0).tolist()
    [0.125, 0.875, 0.875, 0.125]
    >>> window_weights([-0.25, 0.75], 1.0).tolist()
    [0.75, 0.25]
    """
    d = np.abs(np.asarray(offset, np.float64))
    b = float(half_width) - 1.0
    if b < 1e-9:
        return np.clip(1.0 - d, 0.0, None)

    def hat_cdf(t):  # the integral of the unit hat max(0, 1 − |x|) from −1 to t
        t = np.clip(t, -1.0, 1.0)
        return np.where(t < 0, 0.5 * (1.0 + t) ** 2, 1.0 - 0.5 * (1.0 - t) ** 2)

    return (hat_cdf(d + b) - hat_cdf(d - b)) / min(1.0, 2.0 * b)


# --------------------------------------------------------------------------------------------
# full-resolution decode of chosen frames


def iter_frames(
    path: str | os.PathLike, frames: ArrayLike, *, progress: bool = True, label: str | None = None
) -> Iterator[tuple[int, NDArray[np.uint8]]]:
    """Yield ``(index, uint8 (H, W, 3) RGB)`` for the given frame indices at full resolution, in
    file order, one frame in memory at a time. For intra-only codecs (M-JPEG) only the wanted
    packets are decoded. Raises :class:`BtfscanError` naming the frames that could not be read."""
    wanted = set(int(k) for k in np.asarray(frames, dtype=np.int64).ravel())
    if not wanted:
        return
    last = max(wanted)
    container = _open(path)
    st = container.streams.video[0]
    intra = st.codec_context.name in _INTRA_CODECS
    seen: set[int] = set()
    bar = tqdm(total=len(wanted), desc=f"decode {label or Path(path).name}", unit="frame",
               disable=None if progress else True, leave=False)
    idx = 0
    try:
        source = container.demux(st) if intra else container.decode(st)
        while idx <= last:
            try:
                item = next(source)
            except StopIteration:
                break
            except Exception as exc:
                raise BtfscanError(f"{path}: frame {idx} unreadable ({type(exc).__name__}: {exc})") from None
            if intra and item.size == 0:
                continue
            if idx in wanted:
                try:
                    decoded = st.codec_context.decode(item) if intra else [item]
                    for fr in decoded:
                        arr = fr.to_ndarray(format="rgb24")
                except Exception as exc:
                    raise BtfscanError(f"{path}: frame {idx} unreadable ({type(exc).__name__}: {exc})") from None
                if decoded:
                    seen.add(idx)
                    bar.update(1)
                    yield idx, arr
            idx += 1
    finally:
        bar.close()
        container.close()
    missing = sorted(wanted - seen)
    if missing:
        raise BtfscanError(f"{path}: frames {missing[:5]} could not be decoded (the video has {idx} frames)")


def decode_frames(
    path: str | os.PathLike, frames: ArrayLike, *, progress: bool = True, label: str | None = None
) -> NDArray[np.uint8]:
    """Decode the given frame indices at full resolution: uint8 (n, H, W, 3) RGB, in the order given.

    For intra-only codecs (M-JPEG) only the wanted packets are decoded.
    """
    want = np.asarray(frames, dtype=np.int64)
    if want.size == 0:
        return np.zeros((0, 0, 0, 3), np.uint8)
    got = dict(iter_frames(path, want, progress=progress, label=label))
    shape = got[int(want[0])].shape
    odd = next((int(k) for k in want if got[int(k)].shape != shape), None)
    if odd is not None:
        raise BtfscanError(f"{path}: frame {odd} is {got[odd].shape[1]}×{got[odd].shape[0]}, frame {int(want[0])} "
                           f"is {shape[1]}×{shape[0]}; expected one frame size (corrupt video?)")
    return np.stack([got[int(k)] for k in want])

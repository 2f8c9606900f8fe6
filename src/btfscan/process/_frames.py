"""Stage 1: frame scan and frame selection (paper §IV-C "Frame Filtering"; docs/processing.md).

A reduced-size decode pass (FFmpeg's ``lowres`` JPEG decoding through PyAV) measures every
frame's mean brightness and an edge-based sharpness (variance of the Laplacian); a linear
model maps frame index to camera azimuth; per slice 30 frames are chosen: 24 at 15° steps,
each the sharpest within ±4 frames, the two brightest frames of the sequence and, 1° on each
side of them, four frames around the specular reflections. Only the chosen frames are then
decoded at full resolution (for intra-only codecs such as M-JPEG the other packets are not
decoded at all). H.264/HEVC frames are decoded once, by the scan, which keeps every frame's
region around the board (:class:`FrameStore`) for the later stages; where a frame was not kept
the decoder starts at the key frame before each wanted run.
Frames are read as cameras write them (``btfscan.process._video``: colour range and matrix,
display rotation, timestamps; ``docs/capture-format.md``); where the frame rate varies the
rotation model runs on each frame's time (:attr:`FrameScan.positions`), not its index.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, MutableMapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm import tqdm

from btfscan._errors import BtfscanError
from btfscan.process._video import (
    StoredFrame,
    VideoColour,
    frame_luma,
    frame_rgb,
    open_video,
    resolve_colour,
    rotate,
)


class DecodeCounts:
    """How often the decoder returned each frame while :func:`count_decodes` was active: a
    mapping ``(file name, kind) -> {frame timestamp: count}``, ``kind`` being ``"scan"`` (the
    measuring pass over every frame), ``"full"`` (full-resolution frames for the later stages,
    lead-in frames after a seek included) or ``"info"`` (the first frame, read by
    :func:`video_info` for its display rotation)."""

    def __init__(self):
        import threading

        self._lock = threading.Lock()
        self.counts: dict[tuple[str, str], dict[int, int]] = {}

    def add(self, path, kind: str, key: int) -> None:
        with self._lock:
            d = self.counts.setdefault((Path(path).name, kind), {})
            d[key] = d.get(key, 0) + 1

    def per_frame(self, name: str, kind: str | None = None) -> dict[int, int]:
        """Decodes of each frame (by timestamp) of the file ``name``, of one ``kind`` or all together."""
        out: dict[int, int] = {}
        for (n, k), d in self.counts.items():
            if n == name and (kind is None or k == kind):
                for k, v in d.items():
                    out[k] = out.get(k, 0) + v
        return out

    def total(self, kind: str | None = None) -> int:
        """Frames decoded, of one ``kind`` or all."""
        return sum(sum(d.values()) for (n, k), d in self.counts.items() if kind is None or k == kind)


_COUNTERS: list[DecodeCounts] = []


class count_decodes:  # noqa: N801 - used as a function: ``with count_decodes() as c:``
    """Context manager counting the frames the video decoder returns (:class:`DecodeCounts`),
    in every thread, for tests and profiles of the decode-once rule (``docs/processing.md``).

    >>> with count_decodes() as c:
    ...     pass
    >>> c.total()
    0
    """

    def __enter__(self) -> DecodeCounts:
        self.counts = DecodeCounts()
        _COUNTERS.append(self.counts)
        return self.counts

    def __exit__(self, *exc) -> None:
        _COUNTERS.remove(self.counts)


def _counted(path, kind: str, frames):
    """``frames`` (an iterator of decoded frames) passed through, each counted while a
    :func:`count_decodes` is active."""
    for fr in frames:
        if _COUNTERS:
            key = -1 if fr.pts is None else int(fr.pts)
            for c in _COUNTERS:
                c.add(path, kind, key)
        yield fr


#: Codecs whose every frame is a key frame: packets can be skipped without decoding.
INTRA_CODECS = _INTRA_CODECS = {"mjpeg", "ljpeg", "jpegls", "png", "rawvideo", "ffv1", "huffyuv", "ffvhuff",
                                "utvideo", "prores"}
_LOWRES_CODECS = {"mjpeg"}  # FFmpeg decoders that honour the "lowres" option
_SEEK_FRAMES = 8  # frames an inter-frame decoder would rather decode than seek past (a seek flushes it)


@dataclass
class VideoInfo:
    """What a video's container and first frame say: the upright frame size (after the display
    rotation), frame rate, declared frame count, codec, rotation and colour (``docs/capture-format.md``)."""

    path: str
    width: int
    height: int
    fps: float
    n_frames: int  # as declared by the container (0 if unknown)
    codec: str
    rotation: int = 0  # display rotation applied to every frame, degrees counter-clockwise
    colour_range: str = "full"  # 'limited' | 'full' (VideoColour.range)
    colour_matrix: str = "bt601"  # 'bt601' | 'bt709'
    colour_source: str = "default"  # where range/matrix came from: 'tag', 'rig' or 'default'
    container: str = ""  # the container format FFmpeg found ('avi', 'mov,mp4,...', 'mpegts')
    # the stream's base rate (FFmpeg's r_frame_rate): the camera's nominal rate where frames were
    # dropped (a variable frame rate, whose mean rate ``fps`` is lower); 0 if unknown
    nominal_fps: float = 0.0

    def runs_at(self, fps: float, *, tolerance: float = 0.01) -> bool:
        """Whether the video was recorded at ``fps`` (its mean rate or, where the rate varies, its
        nominal one, within ``tolerance``).

        >>> VideoInfo("v.mp4", 64, 48, 13.5, 54, "h264", nominal_fps=15.0).runs_at(15)
        True
        """
        return any(f > 0 and abs(f - fps) <= tolerance * fps for f in (self.fps, self.nominal_fps))

    @property
    def colour(self) -> VideoColour:
        return VideoColour(self.colour_range, self.colour_matrix, self.colour_source)


@dataclass
class FrameScan:
    """Per-frame measurements of one video from a reduced-size decode."""

    info: VideoInfo
    brightness: NDArray[np.float64]  # mean full-range 8-bit luma in the region of interest
    sharpness: NDArray[np.float64]  # variance of the Laplacian of the luma (edge-based blur metric)
    saturated: NDArray[np.float64]  # fraction of ROI pixels at >= 250
    scale: int = 1  # reduction factor of the scan
    times: NDArray[np.float64] | None = None  # presentation time of each frame from the first, s
    # stored luma: 0.1 and 99.9 percentiles, share outside 16–235, share at its ends (16–17, 234–235)
    luma_range: tuple[float, ...] = (0.0, 255.0, 1.0, 0.0)
    pts: NDArray[np.int64] | None = None  # each frame's timestamp in the stream's time base (seeking)
    keyframes: NDArray[np.bool_] | None = None  # frames a decoder can start from
    corrupt: NDArray[np.int64] | None = None  # frames whose data the decoder found damaged (not used)
    outliers: NDArray[np.int64] | None = None  # frames far from both neighbours, which agree (see outlier_frames)

    @property
    def n_frames(self) -> int:
        return int(self.brightness.shape[0])

    @property
    def variable(self) -> bool:
        """Whether the frames' timestamps step unevenly (:func:`variable_rate`)."""
        t = self.times
        return bool(t is not None and len(t) == self.n_frames and self.n_frames >= 3 and variable_rate(t))

    def position(self, frames: ArrayLike) -> NDArray[np.float64]:
        """:attr:`positions` of the given frame indices (the indices themselves at a constant rate)."""
        k = np.asarray(frames)
        return self.positions[k.astype(np.int64)] if self.variable else k.astype(np.float64)

    @property
    def positions(self) -> NDArray[np.float64]:
        """Each frame's place in the recording in frames of the mean rate: its time × the mean
        frame rate, the frame index itself for a constant rate (what the rotation model uses)."""
        n = self.n_frames
        t = self.times
        if t is None or len(t) != n or n < 3 or not variable_rate(t):
            return np.arange(n, dtype=np.float64)
        return (t - t[0]) * (n - 1) / (t[-1] - t[0])

    def frame_near(self, position: ArrayLike) -> NDArray[np.int64]:
        """The frame (index) nearest each fractional ``position`` (see :attr:`positions`)."""
        p = self.positions
        q = np.asarray(position, np.float64)
        i = np.clip(np.searchsorted(p, q), 1, len(p) - 1)
        return np.where(np.abs(p[i - 1] - q) <= np.abs(p[i] - q), i - 1, i).astype(np.int64)

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {"brightness": self.brightness, "sharpness": self.sharpness, "saturated": self.saturated}
        for name in ("times", "pts", "keyframes", "corrupt", "outliers"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out


def variable_rate(times: ArrayLike) -> bool:
    """Whether frame times (s) step unevenly: an interval more than 25 % off the median.

    >>> variable_rate(np.arange(10) / 30), variable_rate(np.r_[0, 1, 2, 4, 5, 6] / 30)
    (False, True)
    """
    d = np.diff(np.asarray(times, np.float64))
    if d.size < 2:
        return False
    med = float(np.median(d))
    return bool(med > 0 and np.max(np.abs(d - med)) > 0.25 * med)


def _open(path: str | os.PathLike):
    return open_video(path)[0]


def video_info(path: str | os.PathLike, *, colour_range: str = "auto", colour_matrix: str = "auto") -> VideoInfo:
    """Container metadata of a video and its first frame: upright size, frame rate, declared
    frame count, codec, display rotation and the colour range and matrix (the rig's
    ``colour_range`` / ``colour_matrix`` unless 'auto'; see :func:`resolve_colour`)."""
    container, st = open_video(path)
    try:
        cc = st.codec_context
        if cc is None or not cc.width or not cc.height:
            raise BtfscanError(f"{path}: the video stream has no decodable codec or frame size (corrupt header?)")
        rate = st.average_rate or st.base_rate or st.guessed_rate
        fps = float(rate) if rate else 0.0
        base = st.base_rate or st.guessed_rate
        nominal = float(base) if base and 0 < float(base) <= 1000 else 0.0
        rotation = 0
        try:
            for frame in _counted(path, "info", container.decode(st)):
                rotation = int(round(float(frame.rotation or 0) / 90.0)) * 90 % 360
                break
        except Exception as exc:
            raise BtfscanError(f"{path}: the first frame does not decode ({type(exc).__name__}: {exc})") from None
        colour = resolve_colour(st, range=colour_range, matrix=colour_matrix, label=str(path))
        w, h = int(cc.width), int(cc.height)
        if rotation in (90, 270):
            w, h = h, w
        return VideoInfo(str(path), w, h, fps, int(st.frames or 0), str(cc.name), rotation, colour.range,
                         colour.matrix, colour.source, str(container.format.name), nominal)
    finally:
        container.close()


def scan_video(
    path: str | os.PathLike,
    *,
    roi: tuple[float, float, float, float] = (0.25, 0.25, 0.75, 0.75),
    reduce: int = 4,
    progress: bool = True,
    label: str | None = None,
    info: VideoInfo | None = None,
    candidates: GridCandidates | None = None,
    store: FrameStore | None = None,
) -> FrameScan:
    """Decode every frame at reduced size and measure brightness, sharpness and saturation.

    ``roi`` is (x0, y0, x1, y1) as fractions of the upright frame (the sample area). For M-JPEG
    the decoder itself reduces the size (``lowres``), otherwise frames are decoded and downscaled.
    Brightness is full-range luma (the stream's range undone), and each frame's time comes from
    its timestamp. A video that stops decoding part-way (truncated) raises a :class:`BtfscanError`
    naming the first frame that could not be read. ``info``: the video's :func:`video_info`
    (read here if not given). ``candidates``: for inter-frame codecs, whose every frame this pass
    decodes at full size, the :class:`GridCandidates` that keep the frames the frame choice may
    take (so that they are not decoded twice); ``store``: a :class:`FrameStore` that keeps
    every frame (an inter-frame video's, decoded at full size here) for the later stages.
    """
    info = info or video_info(path)
    colour = info.colour
    container = _open(path)
    st = container.streams.video[0]
    lowres = {1: 0, 2: 1, 4: 2, 8: 3}.get(int(reduce), 0)
    decoder_reduces = info.codec in _LOWRES_CODECS and lowres > 0
    if decoder_reduces:
        st.codec_context.options = {"lowres": str(lowres)}
    bright: list[float] = []
    sharp: list[float] = []
    sat: list[float] = []
    times: list[float] = []
    pts: list[int] = []
    keys: list[bool] = []
    hist = np.zeros(256, np.int64)
    corrupt: list[int] = []
    step: list[float] = []  # mean |ROI change| from the previous frame
    skip: list[float] = []  # ... from the frame before it
    last: list[NDArray[np.float32]] = []
    bar = tqdm(total=info.n_frames or None, desc=f"scan {label or Path(path).name}", unit="frame",
               disable=None if progress else True, leave=False)
    try:
        for frame, damaged in _scan_decode(container, st, corrupt, path):
            y = frame_luma(frame)
            if not decoder_reduces and reduce > 1:
                y = cv2.resize(y, (y.shape[1] // reduce, y.shape[0] // reduce), interpolation=cv2.INTER_AREA)
            y = rotate(y, info.rotation)
            if len(bright) % 8 == 0:  # the stored luma's spread, for the range check
                hist += np.bincount(y[::2, ::2].ravel(), minlength=256)
            g = colour.luma_full(y) if colour.range == "limited" else y
            h, w = g.shape
            r = g[int(roi[1] * h): max(int(roi[3] * h), int(roi[1] * h) + 3),
                  int(roi[0] * w): max(int(roi[2] * w), int(roi[0] * w) + 3)]
            bright.append(float(r.mean()))
            rf = np.asarray(r, np.float32)
            same = bool(last) and last[-1].shape == rf.shape
            step.append(float(np.mean(np.abs(rf - last[-1]))) if same else np.nan)
            skip.append(float(np.mean(np.abs(rf - last[0]))) if same and len(last) == 2 else np.nan)
            last = [*last[-1:], rf]
            lap = cv2.Laplacian(r, cv2.CV_32F, ksize=3)
            sharp.append(float(lap.var()))
            sat.append(float(np.count_nonzero(r >= 250)) / r.size)
            t = frame.time
            times.append(float(t) if t is not None else np.nan)
            pts.append(-1 if frame.pts is None else int(frame.pts))
            keys.append(bool(frame.key_frame))
            if damaged is not None:  # the lenient decoder's frame carries no timing: the packet's
                times[-1] = float(damaged.pts * st.time_base) if damaged.pts is not None and st.time_base else np.nan
                pts[-1], keys[-1] = (-1 if damaged.pts is None else int(damaged.pts)), True
            elif not decoder_reduces:
                if candidates is not None:
                    candidates.offer(len(bright) - 1, frame, bright[-1], sharp[-1], sat[-1],
                                     time=times[-1] - times[0])
                if store is not None:
                    store.add(len(bright) - 1, frame)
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
    if len(corrupt) > len(bright) // 2:
        raise BtfscanError(f"{path}: {len(corrupt)} of {len(bright)} frames hold damaged data (first: frame "
                           f"{corrupt[0]}); the video is corrupt, copy it from the camera again")
    t = np.asarray(times)
    t = None if not np.all(np.isfinite(t)) else t - t[0]
    cdf = np.cumsum(hist) / max(int(hist.sum()), 1)
    lo, hi = float(np.searchsorted(cdf, 0.001)), float(np.searchsorted(cdf, 0.999))
    total = max(int(hist.sum()), 1)
    outside = float((hist[:16].sum() + hist[236:].sum()) / total)
    edge = float((hist[16:18].sum() + hist[234:236].sum()) / total)  # piled up at limited range's ends
    pa = np.asarray(pts, np.int64)
    seekable = bool(np.all(pa >= 0) and np.all(np.diff(pa) > 0))  # distinct increasing timestamps
    return FrameScan(info, np.array(bright), np.array(sharp), np.array(sat), scale=int(reduce), times=t,
                     luma_range=(lo, hi, outside, edge), pts=pa if seekable else None,
                     keyframes=np.asarray(keys, bool) if seekable else None,
                     corrupt=np.asarray(corrupt, np.int64),
                     outliers=np.setdiff1d(outlier_frames(step, skip), corrupt).astype(np.int64))


#: a frame is an outlier when it differs from both neighbours this many times more than they
#: differ from each other (and than the video's median frame-to-frame change) ...
OUTLIER_RATIO = 4.0
#: ... and by more than this many luma levels on average over the region of interest
OUTLIER_LEVELS = 8.0


def outlier_frames(step: ArrayLike, skip: ArrayLike) -> NDArray[np.int64]:
    """Frames that differ from both neighbours far more than the neighbours differ from each
    other: a damaged frame the decoder concealed without an error, or a flash. ``step[k]`` is
    the mean absolute change of the region of interest from frame k−1 to k, ``skip[k]`` from
    k−2 to k (NaN where undefined). A rotating sample changes smoothly from frame to frame, so
    one frame off its neighbours by :data:`OUTLIER_RATIO` × (their own difference, the median
    step) and more than :data:`OUTLIER_LEVELS` is not a measurement.

    >>> step = [np.nan, 1, 1, 30, 31, 1, 1]; skip = [np.nan, np.nan, 2, 30, 2, 31, 2]
    >>> outlier_frames(step, skip).tolist()
    [3]
    """
    a = np.asarray(step, np.float64)
    c = np.asarray(skip, np.float64)
    if a.size < 3:
        return np.zeros(0, np.int64)
    med = float(np.nanmedian(a[1:])) if np.isfinite(a[1:]).any() else 0.0
    j = np.arange(1, a.size - 1)
    off = np.minimum(a[j], a[j + 1])  # frame j against j-1 and against j+1
    base = np.fmax(c[j + 1], med)  # j+1 against j-1, and the usual step
    with np.errstate(invalid="ignore"):
        hit = (off > OUTLIER_RATIO * base) & (off > OUTLIER_LEVELS)
    return j[hit].astype(np.int64)


def _scan_decode(container, st, corrupt: list[int], path) -> Iterator[tuple[object, object | None]]:
    """``(frame, damaged packet or None)`` of every frame of the scan. An intra-only stream
    (M-JPEG) is decoded packet by packet with FFmpeg's error detection on (``err_detect=explode``):
    a frame whose data is damaged — which the decoder would otherwise conceal silently, a wrong
    image among good ones — is decoded again by a lenient decoder (the frame count and timing stay
    right), returned with its packet and its index appended to ``corrupt``. Other streams are
    decoded as they come (threads on)."""
    if st.codec_context.name not in _INTRA_CODECS:
        st.thread_type = "AUTO"
        for fr in _counted(path, "scan", container.decode(st)):
            yield fr, None
        return
    opts = dict(st.codec_context.options or {})
    st.codec_context.options = {**opts, "err_detect": "explode"}
    lenient = None
    n = 0  # frames returned so far: the index of the next one
    for pkt in container.demux(st):
        if pkt.size == 0:
            continue
        try:
            frames, damaged = st.codec_context.decode(pkt), None
        except Exception:
            if lenient is None:
                import av

                lenient = av.CodecContext.create(st.codec_context.name, "r")
                lenient.options = opts
            frames, damaged = lenient.decode(pkt), pkt
            if frames:
                corrupt.append(n)
        for fr in _counted(path, "scan", frames[:1]):
            yield fr, damaged
            n += 1


def range_warnings(scan: FrameScan, label: str) -> list[str]:
    """A warning when a video's luma contradicts its colour range (``docs/errors.md``): read as
    full range, its stored luma never leaves 16–235 yet piles up at those ends (black and
    clipped highlights where a limited-range camera puts them); read as limited range, more
    than 2 % of it lies outside 16–235 (a full-range stream's blacks and highlights).

    >>> info = VideoInfo("v.mp4", 64, 48, 30.0, 60, "h264", colour_range="full", colour_source="tag/tag")
    >>> b = np.full(60, 100.0)
    >>> range_warnings(FrameScan(info, b, b, 0 * b, luma_range=(16, 235, 0.0, 0.01)), "v")[0][:43]
    'v: the video is read as full range (tag) bu'
    """
    info = scan.info
    lo, hi, outside, edge = (tuple(scan.luma_range) + (0.0,))[:4]
    fix = "set camera.range in rig.toml if the stream's tag is wrong"
    how = info.colour_source.split("/")[0]
    if info.colour_range == "full" and scan.n_frames >= 30 and outside == 0.0 and edge >= 1e-4:
        return [f"{label}: the video is read as full range ({how}) but its luma never leaves 16–235 and "
                f"gathers at those ends ({lo:.0f}–{hi:.0f}); it looks like limited range: {fix}"]
    if info.colour_range == "limited" and outside > 0.02:
        return [f"{label}: the video is read as limited range ({how}) but {100 * outside:.0f} % of its luma "
                f"lies outside 16–235; it looks like full range: {fix}"]
    return []


class GridCandidates:
    """The full-size frames a scan keeps for the frame choice (paper §IV-C; ``docs/processing.md``).

    An inter-frame video (H.264, HEVC) is decoded at full size by the scan anyway; rather than
    decode the chosen frames a second time, the scan offers each frame here and keeps, within
    each window of ±``window`` frames around the frame nominally at a grid azimuth (``centres``),
    the ``per_window`` sharpest usable ones (brightness ≥ ``dark``, saturated share ≤
    ``saturated``, as :func:`usable_frames`): the grid frame is the sharpest usable frame of its
    window not taken as bright or specular, so with ``per_window`` above the frames those can
    take it is among them. Memory stays bounded: at most ``len(centres) × per_window`` frames.
    Frames not kept (the bright and specular ones, windows moved by the fitted rotation) are
    decoded as before.

    >>> c = GridCandidates([10], 2, per_window=2)
    >>> for k, sharp in [(7, 5.0), (8, 1.0), (9, 3.0), (10, 2.0), (12, 4.0)]:
    ...     c.offer(k, f"frame {k}", 50.0, sharp, 0.0)
    >>> sorted(c.frames)
    [9, 12]
    """

    def __init__(self, centres: ArrayLike, window: int, *, per_window: int = 4, dark: float = 3.0,
                 saturated: float = 0.5, rate: float = 0.0, slack: int = 0):
        import heapq

        self._heapq = heapq
        self.rate = float(rate)  # > 0: frames are placed by their time × rate (a variable frame rate)
        slack = int(slack) if self.rate > 0 else 0
        self.per_window = max(1, int(per_window)) + 2 * slack
        self.dark, self.saturated = float(dark), float(saturated)
        self._windows: dict[int, list[int]] = {}  # frame (or place) -> windows it lies in
        for w, c in enumerate(np.asarray(centres, np.int64).ravel().tolist()):
            for k in range(max(0, c - int(window) - slack), c + int(window) + slack + 1):
                self._windows.setdefault(k, []).append(w)
        self._heaps: list[list[tuple[float, int]]] = [[] for _ in range(int(np.size(centres)))]
        self._owners: dict[int, int] = {}
        self.frames: dict[int, object] = {}

    @classmethod
    def for_selection(cls, rotation: RotationModel, *, n_frames: int, step_deg: float, window: int, n_bright: int,
                      specular_offset_deg: float, min_separation_deg: float = 10.0, dark: float = 3.0,
                      saturated: float = 0.5, rate: float = 0.0) -> GridCandidates:
        """The candidates of :func:`select_frames`' first round with these settings at the nominal
        ``rotation``: enough per window for the bright and specular frames that can lie in it.
        ``rate`` > 0 (a video whose mean rate is below its nominal one: frames were dropped)
        places each frame by its time × ``rate`` as the choice does (:attr:`FrameScan.positions`),
        with windows wider by a frame on each side and as many more frames kept."""
        dpf = abs(rotation.deg_per_frame)
        centres = np.minimum(np.rint(rotation.frame_of(np.arange(0.0, 360.0 - 1e-9, step_deg), n_frames=n_frames)),
                             n_frames - 1).astype(np.int64)
        span = 2 * window + 1 + 2 * (int(np.ceil(specular_offset_deg / dpf)) + 1)
        sep = int(np.ceil(min_separation_deg / dpf))
        bright_in = min(int(n_bright), -(-span // (sep + 1)))
        return cls(centres, window, per_window=min(2 * window + 1, 1 + 3 * bright_in), dark=dark,
                   saturated=saturated, rate=rate, slack=1 if rate > 0 else 0)

    @property
    def capacity(self) -> int:
        """The most frames kept at once."""
        return len(self._heaps) * self.per_window

    def offer(self, k: int, frame, brightness: float, sharpness: float, saturated: float,
              time: float | None = None) -> None:
        """Frame ``k`` (decoded, full size) with its scan measurements (``time``: from the first
        frame, s): kept if it is among the sharpest usable frames of a window it lies in (ties:
        the earlier frame, as :func:`select_frames` chooses)."""
        place = int(round(time * self.rate)) if self.rate > 0 and time is not None and np.isfinite(time) else int(k)
        wins = self._windows.get(place)
        if not wins or brightness < self.dark or saturated > self.saturated:
            return
        key = (float(sharpness), -int(k))
        for w in wins:
            heap = self._heaps[w]
            self._heapq.heappush(heap, key)
            self._owners[int(k)] = self._owners.get(int(k), 0) + 1
            if len(heap) > self.per_window:
                self._release(-self._heapq.heappop(heap)[1])
        if self._owners.get(int(k), 0) > 0:
            self.frames[int(k)] = frame

    def _release(self, k: int) -> None:
        self._owners[k] -= 1
        if self._owners[k] <= 0:
            del self._owners[k]
            self.frames.pop(k, None)


class FrameStore(Mapping):
    """Every frame of an inter-frame video as its scan decoded it, for the later stages, so that
    no frame is decoded twice (``docs/processing.md``, "Decoding"): a mapping frame index ->
    :class:`~btfscan.process._video.StoredFrame`, the decoder's YCbCr 4:2:0 samples (1.5 bytes a
    pixel; converted to RGB only when a stage reads the frame) of the ``region`` (x0, y0, x1, y1 in
    the coded frame: the board and all around it that any stage reads; the whole frame while
    None). The first ``memory_bytes`` stay in memory, the rest go to an unnamed file in
    ``directory`` (the stage cache's folder; gone when the store is closed or the process ends),
    up to ``disk_bytes``: a frame beyond that is not kept (a stage that reads it decodes it).

    ``locate(frame, index)``: called on the first frames until it returns a region (at most
    ``locate_tries`` frames, one in ``locate_every``), e.g. the projection of the board found in
    the frame; frames before that are kept whole.

    >>> import av
    >>> fr = av.VideoFrame.from_ndarray(np.full((4, 6, 3), 90, np.uint8), format="rgb24").reformat(format="yuv420p")
    >>> st = FrameStore(memory_bytes=0, region=(1, 1, 5, 3))
    >>> st.add(3, fr)
    True
    >>> f = st[3]; (f.x0, f.y0, f.Y.shape), 3 in st, 4 in st
    ((0, 0, (4, 6)), True, False)
    >>> st.close()
    """

    def __init__(self, directory: str | os.PathLike | None = None, *, memory_bytes: int = 64 * 2**20,
                 disk_bytes: int | None = None, region: tuple[int, int, int, int] | None = None, locate=None,
                 locate_tries: int = 6, locate_every: int = 5):
        import threading

        self.directory = None if directory is None else Path(directory)
        self.memory_bytes, self.disk_bytes = int(memory_bytes), disk_bytes
        self.region, self.locate = region, locate
        self._tries, self._every = int(locate_tries), max(1, int(locate_every))
        self._mem: dict[int, StoredFrame] = {}
        self._disk: dict[int, tuple] = {}
        self._file = None
        self._buf: NDArray[np.uint8] | None = None
        self._end = 0  # bytes written to the file
        self.memory_used = 0
        self.skipped = 0  # frames not kept (over disk_bytes, or a pixel format it cannot hold)
        self._lock = threading.Lock()

    def add(self, k: int, frame) -> bool:
        """Keep decoded frame ``k`` (a PyAV frame); whether it was kept."""
        if self.region is None and self.locate is not None and self._tries > 0 and int(k) % self._every == 0:
            self._tries -= 1
            try:
                self.region = self.locate(frame, int(k))
            except Exception:  # a locator that fails keeps whole frames; never the scan's error
                self.region = None
            if self.region is not None or self._tries == 0:
                self.locate = None
        v = StoredFrame.views(frame, self.region)
        if v is None:
            self.skipped += 1
            return False
        Y, U, V, x0, y0, h, w, name = v
        ny, nc = Y.size, U.size
        n = ny + 2 * nc
        with self._lock:
            if self.memory_used + n <= self.memory_bytes or self.directory is None and self.disk_bytes is None:
                self._mem[int(k)] = StoredFrame(np.array(Y), np.array(U), np.array(V), x0, y0, h, w, name)
                self.memory_used += n
                return True
            if self.directory is None or (self.disk_bytes is not None and self._end + n > self.disk_bytes):
                self.skipped += 1
                return False
            if self._file is None:
                import tempfile

                self.directory.mkdir(parents=True, exist_ok=True)
                self._file = tempfile.TemporaryFile(dir=self.directory, prefix="frames-")
            if self._buf is None or self._buf.size < n:
                self._buf = np.empty(n, np.uint8)
            b = self._buf  # the planes copied once, side by side, then written
            b[:ny].reshape(Y.shape)[...] = Y
            b[ny:ny + nc].reshape(U.shape)[...] = U
            b[ny + nc:n].reshape(V.shape)[...] = V
            os.pwrite(self._file.fileno(), memoryview(b)[:n], self._end)
            self._disk[int(k)] = (self._end, Y.shape, U.shape, x0, y0, h, w, name)
            self._end += n
        return True

    @property
    def disk_used(self) -> int:
        """Bytes written to the store's file."""
        return self._end

    def __getitem__(self, k: int) -> StoredFrame:
        k = int(k)
        with self._lock:
            if k in self._mem:
                return self._mem[k]
            if k not in self._disk or self._file is None:
                raise KeyError(k)
            off, ys, cs, x0, y0, h, w, name = self._disk[k]
            ny, nc = ys[0] * ys[1], cs[0] * cs[1]
            buf = np.frombuffer(os.pread(self._file.fileno(), ny + 2 * nc, off), np.uint8)
        return StoredFrame(buf[:ny].reshape(ys), buf[ny:ny + nc].reshape(cs), buf[ny + nc:].reshape(cs), x0, y0,
                           h, w, name)

    def __contains__(self, k) -> bool:
        return int(k) in self._mem or int(k) in self._disk

    def __iter__(self):
        return iter(sorted([*self._mem, *self._disk]))

    def __len__(self) -> int:
        return len(self._mem) + len(self._disk)

    def keep_only(self, frames) -> None:
        """Forget every frame not in ``frames`` (memory freed; the file keeps its size until closed)."""
        keep = {int(k) for k in frames}
        with self._lock:
            for k in [k for k in self._mem if k not in keep]:
                self.memory_used -= self._mem.pop(k).nbytes
            for k in [k for k in self._disk if k not in keep]:
                del self._disk[k]

    def close(self) -> None:
        """Forget every frame and delete the file."""
        with self._lock:
            self._mem.clear()
            self._disk.clear()
            self.memory_used = 0
            if self._file is not None:
                self._file.close()
                self._file = None


class KeptFrames(MutableMapping):
    """The decoded frames a slice keeps for its later stages: whole PyAV frames (``full``, by
    index; the frame choice's and the plane fit's) in front of a :class:`FrameStore` (or None)
    of every frame. Deleting a frame drops its whole frame only (the store still holds its
    region and keeps giving it); :meth:`clear` closes the store too."""

    def __init__(self, full: dict | None = None, store: FrameStore | None = None):
        self.full = dict(full or {})
        self.store = store

    def __getitem__(self, k):
        k = int(k)
        if k in self.full:
            return self.full[k]
        if self.store is not None:
            return self.store[k]
        raise KeyError(k)

    def __contains__(self, k) -> bool:
        return int(k) in self.full or (self.store is not None and int(k) in self.store)

    def __setitem__(self, k, v) -> None:
        self.full[int(k)] = v

    def __delitem__(self, k) -> None:
        if int(k) not in self:
            raise KeyError(k)
        self.full.pop(int(k), None)

    def __iter__(self):
        return iter(sorted(set(self.full) | (set(self.store) if self.store is not None else set())))

    def __len__(self) -> int:
        return len(set(self.full) | (set(self.store) if self.store is not None else set()))

    def clear(self) -> None:
        self.full.clear()
        if self.store is not None:
            self.store.close()
            self.store = None


def plane_frame_picks(roles: list[str], n: int) -> list[int]:
    """Positions in a slice's frame choice (its ``roles``) of the ``n`` grid frames the sample
    plane fit reads (``ProcessSettings.plane_frames_per_slice``), spread over the turn.

    >>> plane_frame_picks(["bright", "grid", "grid", "grid", "grid"], 2)
    [1, 4]
    """
    grid = [i for i, r in enumerate(roles) if r == "grid"]
    if not grid:
        return []
    return [grid[j] for j in np.linspace(0, len(grid) - 1, n).astype(int)]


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
    """Frames that are neither (almost) black nor mostly saturated in the region of interest,
    nor damaged (:attr:`FrameScan.corrupt`)."""
    ok = (scan.brightness >= dark) & (scan.saturated <= saturated)
    if scan.corrupt is not None and len(scan.corrupt):
        ok[np.asarray(scan.corrupt, np.int64)[(scan.corrupt >= 0) & (scan.corrupt < len(ok))]] = False
    return ok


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
            j = int(scan.frame_near(scan.position(i) + s * off)) if scan.variable else int(round(i + s * off))
            if j == i:
                j = i + s
            j = int(np.clip(j, 0, n - 1))
            spec.append(j)
    for i in bright:
        chosen.append(i), roles.append("bright"), targets.append(float(rotation.azimuth(scan.position(i))))
    for j in spec:
        chosen.append(j), roles.append("specular"), targets.append(float(rotation.azimuth(scan.position(j))))
    taken = set(chosen)
    # --- grid frames
    grid_phi = np.arange(0.0, 360.0 - 1e-9, step_deg)
    if scan.variable:  # a variable frame rate: the frame nearest in time
        centre = scan.frame_near(rotation.frame_of(grid_phi, n_frames=n))
    else:
        centre = np.rint(rotation.frame_of(grid_phi, n_frames=n)).astype(np.int64)

    def free(ks) -> list[int]:
        return [k for k in ks if 0 <= k < n and ok[k] and k not in taken]

    for phi, c in zip(grid_phi, centre):
        c = int(min(c, n - 1))
        lo, hi = max(0, c - window), min(n, c + window + 1)
        # the video covers a full turn: the same azimuth one turn later (or earlier) is as good,
        # e.g. at the start azimuth when the first frames are the bright and specular ones
        twins = [c]
        for s in (1, -1):
            q = float(scan.position(c)) + s * turn
            if -window <= q <= n - 1 + window:
                twins.append(int(scan.frame_near(q)) if scan.variable else int(round(q)))
        cand: list[int] = []
        for t in twins:
            cand = cand or free(range(t - window, t + window + 1))
        reach = window
        while not cand and reach < 2 * window + 2:  # widen to the nearest free neighbours
            reach += 1
            cand = free(k for t in twins for k in (t - reach, t + reach))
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
    usable: NDArray[np.bool_] | None = None, positions: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Frames around the moment the camera passes azimuth ``phi`` and their weights (see
    :func:`window_weights`): the linear interpolation between the two bracketing frames for a
    half-width of one frame (the least used: a shorter video's frames are further apart), an
    average over more frames (less noise) for wider ones; the weighted mean azimuth is ``phi``
    when the whole window lies in the video.

    The video covers about one turn: the window is taken from the pass with the most frames in
    it, and completed from the other pass where the video's start or end cuts it (a window at
    the start azimuth lies partly at the end of the video); frames not ``usable`` are left out.
    ``positions``: each frame's place in frames of the mean rate where the frame rate varies
    (:attr:`FrameScan.positions`); the frame indices otherwise.

    >>> f, w = grid_window(RotationModel(0.0, 0.4), 15.0, 0.8, n_frames=900)
    >>> f.tolist(), np.round(w, 3).tolist()
    ([36, 37, 38, 39], [0.125, 0.875, 0.875, 0.125])
    """
    h = max(half_width_deg / abs(rotation.deg_per_frame), 1.0)
    c0 = float(rotation.frame_of(phi, n_frames=n_frames))
    passes = []
    for c in (c0, c0 - rotation.frames_per_turn, c0 + rotation.frames_per_turn):
        if positions is not None:  # a variable frame rate: frames by their place in time
            f = np.flatnonzero(np.abs(positions[:n_frames] - c) < h)
        else:
            f = np.arange(int(np.floor(c - h)) + 1, int(np.ceil(c + h)))
            f = f[(f >= 0) & (f < n_frames)]
        if usable is not None:
            f = f[usable[f]]
        d = (positions[f] if positions is not None else f) - c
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
    path: str | os.PathLike, frames: ArrayLike, *, progress: bool = True, label: str | None = None,
    info: VideoInfo | None = None, scan: FrameScan | None = None, kept: Mapping[int, object] | None = None,
    retain: MutableMapping[int, object] | None = None, convert: bool = True,
) -> Iterator[tuple[int, NDArray[np.uint8]]]:
    """Yield ``(index, uint8 (H, W, 3) RGB)`` for the given frame indices at full resolution, in
    file order, one frame in memory at a time: upright (the display rotation applied) and in
    RGB through the video's colour range and matrix (``info``, :func:`video_info`; read here if
    not given). No frame is decoded that is not needed: for intra-only codecs (M-JPEG) only the
    wanted packets are decoded; for inter-frame codecs (H.264, HEVC) with the ``scan``'s
    timestamps and key frames, the decoder starts at the key frame before each wanted frame
    (skipping the groups of pictures in between) and decodes forward, else from the start.

    ``kept``: decoded frames (PyAV frames by index) an earlier pass kept, e.g. the scan's
    candidates (:class:`GridCandidates`): those are converted, not decoded again. ``retain``:
    each wanted frame decoded here is also stored in it (by index), for a later stage.
    ``convert`` False: yield the decoded frames themselves (a PyAV frame or a kept frame), for a
    caller that converts only the pixels it reads (:func:`frame_rgb` converts the whole frame).
    Raises :class:`BtfscanError` naming the frames that could not be read."""
    want = sorted(set(int(k) for k in np.asarray(frames, dtype=np.int64).ravel()))
    if not want:
        return
    info = info or (scan.info if scan is not None else video_info(path))
    colour, rotation = info.colour, info.rotation
    have = sorted(k for k in want if kept is not None and k in kept)
    todo = [k for k in want if kept is None or k not in kept]
    seen: set[int] = set()
    bar = tqdm(total=len(want), desc=f"decode {label or Path(path).name}", unit="frame",
               disable=None if progress else True, leave=False)
    container = _open(path) if todo else None
    try:
        source: Iterator = iter(())
        if todo:
            st = container.streams.video[0]
            intra = st.codec_context.name in _INTRA_CODECS
            seek = (not intra and scan is not None and scan.pts is not None and scan.keyframes is not None
                    and len(scan.pts) == scan.n_frames)
            if not intra:
                st.thread_type = "AUTO"
            if intra:
                source = _intra_frames(container, st, todo, path)
            elif seek:
                source = _seek_frames(container, st, todo, scan, path)
            else:
                source = _sequential_frames(container, st, todo, path)
        for idx, fr in _merged(have, kept, source, retain):
            try:
                arr = frame_rgb(fr, colour, rotation=rotation) if convert else fr
            except Exception as exc:
                raise BtfscanError(f"{path}: frame {idx} unreadable ({type(exc).__name__}: {exc})") from None
            seen.add(idx)
            bar.update(1)
            yield idx, arr
    finally:
        bar.close()
        if container is not None:
            container.close()
    missing = sorted(set(want) - seen)
    if missing:
        n = scan.n_frames if scan is not None else "fewer"
        raise BtfscanError(f"{path}: frames {missing[:5]} could not be decoded (the video has {n} frames)")


def _merged(have: list[int], kept, source, retain):
    """(index, frame) of the kept frames ``have`` and of the decoded ``source``, in file order;
    decoded frames are stored in ``retain`` as they pass."""
    i = 0
    for idx, fr in source:
        while i < len(have) and have[i] < idx:
            yield have[i], kept[have[i]]
            i += 1
        if retain is not None:
            retain[idx] = fr
        yield idx, fr
    for k in have[i:]:
        yield k, kept[k]


def _decode_error(path, idx, exc) -> BtfscanError:
    return BtfscanError(f"{path}: frame {idx} unreadable ({type(exc).__name__}: {exc})")


def _next_or_none(items, path, idx):
    """The next packet or frame of ``items``, None at the stream's end; a decoding error names the
    file and the frame ``idx``."""
    try:
        return next(items)
    except StopIteration:
        return None
    except Exception as exc:
        raise _decode_error(path, idx, exc) from None


def _intra_frames(container, st, want: list[int], path):
    """(index, frame) of the wanted frames of an intra-only stream, decoding only their packets."""
    wanted, last, idx = set(want), want[-1], 0
    packets = container.demux(st)
    while idx <= last:
        pkt = _next_or_none(packets, path, idx)
        if pkt is None:
            return
        if pkt.size == 0:
            continue
        if idx in wanted:
            try:
                decoded = st.codec_context.decode(pkt)
            except Exception as exc:
                raise _decode_error(path, idx, exc) from None
            for fr in _counted(path, "full", decoded[:1]):
                yield idx, fr
        idx += 1


def _sequential_frames(container, st, want: list[int], path):
    """(index, frame) of the wanted frames, decoding from the start of the stream."""
    wanted, last, idx = set(want), want[-1], 0
    frames = _counted(path, "full", container.decode(st))
    while idx <= last:
        fr = _next_or_none(frames, path, idx)
        if fr is None:
            return
        if idx in wanted:
            yield idx, fr
        idx += 1


def _seek_frames(container, st, want: list[int], scan: FrameScan, path):
    """(index, frame) of the wanted frames of an inter-frame stream: for each wanted frame that
    lies beyond the next key frame the decoder would reach, seek to the last key frame before it
    and decode forward; frames are told apart by their timestamps (from the scan). A container
    whose seeks land late (MPEG-TS) is sought again from earlier key frames, the start last."""
    pts, keys = scan.pts, scan.keyframes
    index_of = {int(p): i for i, p in enumerate(pts)}
    key_idx = np.flatnonzero(keys)
    if key_idx.size == 0 or key_idx[0] != 0:
        key_idx = np.r_[0, key_idx]

    def frames_from(k: int):
        """A decoder positioned at or before frame k, and the first (index, frame) it returns."""
        for kf in key_idx[: np.searchsorted(key_idx, k, side="right")][::-1][:3].tolist() + [0]:
            container.seek(int(pts[kf]) if kf else 0, stream=st, backward=True, any_frame=False)
            dec = _counted(path, "full", container.decode(st))
            for fr in dec:
                i = index_of.get(-1 if fr.pts is None else int(fr.pts))
                if i is not None:
                    if i <= k or kf == 0:
                        return dec, (i, fr)
                    break
        raise BtfscanError(f"{path}: frame {k} cannot be reached by seeking or from the start")

    pos = None  # index of the next frame the decoder will return
    frames, first = None, None
    for k in want:
        kf = int(key_idx[np.searchsorted(key_idx, k, side="right") - 1])
        # a seek restarts the decoder: worth it only to skip more than a few frames
        if pos is None or pos > k or kf - pos > _SEEK_FRAMES:
            frames, first = frames_from(k)
        while True:
            if first is not None:
                (i, fr), first = first, None
            else:
                fr = _next_or_none(frames, path, k)
                if fr is None:
                    return
                i = index_of.get(-1 if fr.pts is None else int(fr.pts))
                if i is None:
                    continue  # a frame the scan did not see
            pos = i + 1
            if i == k:
                yield k, fr
                break
            if i > k:
                return


def decode_frames(
    path: str | os.PathLike, frames: ArrayLike, *, progress: bool = True, label: str | None = None,
    info: VideoInfo | None = None, scan: FrameScan | None = None, kept: Mapping[int, object] | None = None,
) -> NDArray[np.uint8]:
    """Decode the given frame indices at full resolution: uint8 (n, H, W, 3) RGB, in the order given.

    For intra-only codecs (M-JPEG) only the wanted packets are decoded; ``kept`` frames (decoded
    earlier, see :func:`iter_frames`) are not decoded again.
    """
    want = np.asarray(frames, dtype=np.int64)
    if want.size == 0:
        return np.zeros((0, 0, 0, 3), np.uint8)
    got = dict(iter_frames(path, want, progress=progress, label=label, info=info, scan=scan, kept=kept))
    shape = got[int(want[0])].shape
    odd = next((int(k) for k in want if got[int(k)].shape != shape), None)
    if odd is not None:
        raise BtfscanError(f"{path}: frame {odd} is {got[odd].shape[1]}×{got[odd].shape[0]}, frame {int(want[0])} "
                           f"is {shape[1]}×{shape[0]}; expected one frame size (corrupt video?)")
    return np.stack([got[int(k)] for k in want])

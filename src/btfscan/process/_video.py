"""Reading the videos cameras write: containers, codecs, colour range and matrix, rotation, timestamps.

Cameras and phones write M-JPEG (AVI, MOV), H.264 and HEVC (MP4, MOV, MTS) as YCbCr 4:2:0, in
limited range (luma 16–235, the video standard) or full range (0–255, JPEG), with the BT.601 or
BT.709 matrix; phones add a display matrix (rotation) and may vary the frame rate. This module
opens such a video (PyAV/FFmpeg), settles how its samples become RGB — from the stream's tags,
a rig-file override (``camera.range``, ``camera.matrix``; ``docs/capture-format.md``) or the
conventions of untagged streams — and converts decoded frames to upright 8-bit RGB with that
range and matrix exactly (the inverse of the encoder's matrix, rounded; chroma of each 2×2 block
shared by its four pixels), plus the frame's time from its timestamp (paper §IV-B records at a
fixed rate; a phone's variable rate is followed by time, not by frame count).

>>> c = VideoColour("limited", "bt709", "tag")
>>> y = np.array([[16, 235]], np.uint8)
>>> c.luma_full(y).tolist()
[[0.0, 255.0]]
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
from numpy.typing import NDArray

from btfscan._errors import BtfscanError

RANGES = ("auto", "limited", "full")
MATRICES = ("auto", "bt601", "bt709")
#: (Kr, Kb) of each matrix (ITU-R BT.601, BT.709)
_KRB = {"bt601": (0.299, 0.114), "bt709": (0.2126, 0.0722)}
# FFmpeg's AVColorSpace values of the two matrices (5 BT470BG and 6 SMPTE170M are BT.601)
_AV_MATRIX = {1: "bt709", 5: "bt601", 6: "bt601"}
# AVColorRange: 1 MPEG (limited), 2 JPEG (full)
_AV_RANGE = {1: "limited", 2: "full"}
#: pixel formats whose samples are read directly (planar 8-bit YCbCr 4:2:0 / 4:2:2 / 4:4:4)
_PLANAR = {"yuv420p": (2, 2), "yuvj420p": (2, 2), "yuv422p": (2, 1), "yuvj422p": (2, 1), "yuv444p": (1, 1),
           "yuvj444p": (1, 1)}


@dataclass(frozen=True)
class VideoColour:
    """How a video's samples become RGB: ``range`` 'limited' | 'full', ``matrix`` 'bt601' | 'bt709',
    and where each came from (``source``: 'tag', 'rig' or 'default', range first then matrix)."""

    range: str
    matrix: str
    source: str = "default"

    def luma_full(self, y: NDArray[np.uint8]) -> NDArray[np.float32]:
        """Luma samples as full-range 8-bit values (0 black, 255 white), float32."""
        y = np.asarray(y, np.float32)
        if self.range == "limited":
            return (y - 16.0) * np.float32(255.0 / 219.0)
        return y

    def coefficients(self) -> NDArray[np.float32]:
        """(y0, ys, cs, r_v, g_u, g_v, b_u): R = ys·(Y − y0) + r_v·cs·(V − 128), and so on."""
        kr, kb = _KRB[self.matrix]
        kg = 1.0 - kr - kb
        y0, ys, cs = (16.0, 255.0 / 219.0, 255.0 / 224.0) if self.range == "limited" else (0.0, 1.0, 1.0)
        return np.array([y0, ys, cs, 2 * (1 - kr), 2 * (1 - kb) * kb / kg, 2 * (1 - kr) * kr / kg, 2 * (1 - kb)],
                        np.float32)


def resolve_colour(stream, *, range: str = "auto", matrix: str = "auto", label: str = "video") -> VideoColour:
    """The colour range and matrix of ``stream`` (a PyAV video stream): the rig's ``range`` /
    ``matrix`` unless 'auto', else the stream's tags, else the conventions of untagged video
    (a 'yuvj' pixel format or an M-JPEG stream is full range, anything else limited; M-JPEG and
    streams under 720 lines use BT.601, others BT.709; ``docs/capture-format.md``)."""
    if range not in RANGES:
        raise BtfscanError(f"{label}: colour range {range!r}: expected one of {', '.join(map(repr, RANGES))}")
    if matrix not in MATRICES:
        raise BtfscanError(f"{label}: colour matrix {matrix!r}: expected one of {', '.join(map(repr, MATRICES))}")
    cc = stream.codec_context
    pix = str(cc.pix_fmt or "")
    src = []
    if range != "auto":
        r, s = range, "rig"
    elif int(cc.color_range or 0) in _AV_RANGE:
        r, s = _AV_RANGE[int(cc.color_range)], "tag"
    else:
        r, s = ("full" if pix.startswith("yuvj") or cc.name == "mjpeg" else "limited"), "default"
    src.append(s)
    if matrix != "auto":
        m, s = matrix, "rig"
    elif int(cc.colorspace or 2) in _AV_MATRIX:
        m, s = _AV_MATRIX[int(cc.colorspace)], "tag"
    else:
        m, s = ("bt601" if cc.name == "mjpeg" or int(cc.height or 0) < 720 else "bt709"), "default"
    src.append(s)
    return VideoColour(r, m, "/".join(src))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _yuv_tables(c):  # pragma: no cover - compiled
    # the terms of the YCbCr -> RGB sums for each of the 256 sample values, in float32:
    # luma ys·(Y − y0), and r_v, g_u, g_v, b_u times cs·(C − 128)
    y0, ys, cs, rv, gu, gv, bu = c[0], c[1], c[2], c[3], c[4], c[5], c[6]
    ly = np.empty(256, np.float32)
    rvv = np.empty(256, np.float32)
    guu = np.empty(256, np.float32)
    gvv = np.empty(256, np.float32)
    buu = np.empty(256, np.float32)
    for a in range(256):
        ly[a] = (np.float32(a) - y0) * ys
        t = (np.float32(a) - np.float32(128.0)) * cs
        rvv[a] = rv * t
        guu[a] = gu * t
        gvv[a] = gv * t
        buu[a] = bu * t
    return ly, rvv, guu, gvv, buu


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _yuv_to_rgb(Y, U, V, sx, sy, c, out):  # pragma: no cover - compiled
    # R = ys·(Y − y0) + r_v·cs·(V − 128) + ½ and so on, in float32, each term from a table of the
    # 256 sample values (the same products as computed per pixel), truncated into 0..255
    H, W = Y.shape
    ly, rvv, guu, gvv, buu = _yuv_tables(c)
    half, zero, top = np.float32(0.5), np.float32(0.0), np.float32(255.0)
    for i in range(H):
        ci = i // sy
        for j in range(W):
            cj = j >> 1 if sx == 2 else j // sx
            yy = ly[Y[i, j]]
            u = U[ci, cj]
            v = V[ci, cj]
            r = yy + rvv[v] + half
            g = yy - guu[u] - gvv[v] + half
            b = yy + buu[u] + half
            out[i, j, 0] = np.uint8(min(max(r, zero), top))
            out[i, j, 1] = np.uint8(min(max(g, zero), top))
            out[i, j, 2] = np.uint8(min(max(b, zero), top))


def _plane(frame, k: int, h: int, w: int) -> NDArray[np.uint8]:
    p = frame.planes[k]
    return np.frombuffer(p, np.uint8).reshape(-1, p.line_size)[:h, :w]


def frame_luma(frame) -> NDArray[np.uint8]:
    """The stored luma samples (H, W) of a decoded frame, as coded (before any range scaling or
    rotation); other pixel formats through FFmpeg's gray conversion."""
    name = frame.format.name
    if name in _PLANAR:
        return _plane(frame, 0, frame.height, frame.width)
    return frame.to_ndarray(format="gray")


def frame_rgb(frame, colour: VideoColour, *, rotation: int = 0) -> NDArray[np.uint8]:
    """A decoded frame as upright 8-bit RGB (H, W, 3): its YCbCr samples through ``colour``'s
    range and matrix, then turned by ``rotation`` degrees counter-clockwise (the stream's display
    matrix, a multiple of 90°). Pixel formats other than planar YCbCr go through FFmpeg."""
    if isinstance(frame, StoredFrame):
        return rotate(frame.rgb(colour), rotation)
    name = frame.format.name
    if name in _PLANAR:
        sx, sy = _PLANAR[name]
        h, w = frame.height, frame.width
        Y = _plane(frame, 0, h, w)
        U = _plane(frame, 1, -(-h // sy), -(-w // sx))
        V = _plane(frame, 2, -(-h // sy), -(-w // sx))
        out = np.empty((h, w, 3), np.uint8)
        _yuv_to_rgb(Y, U, V, sx, sy, colour.coefficients(), out)
    else:
        out = frame.to_ndarray(format="rgb24")
    return rotate(out, rotation)


class StoredFrame:
    """A decoded frame's YCbCr samples (as coded: before any rotation) kept after the decoder has
    moved on: the planes of the region ``x0, y0`` (even, for 4:2:0) of size ``Y.shape`` of a frame
    of ``height`` × ``width`` (``docs/processing.md``, "Decoding"). :meth:`rgb` is what
    :func:`frame_rgb` gives for the whole frame inside the region, black outside it."""

    __slots__ = ("Y", "U", "V", "x0", "y0", "height", "width", "format_name")

    def __init__(self, Y, U, V, x0: int, y0: int, height: int, width: int, format_name: str):
        self.Y, self.U, self.V = Y, U, V
        self.x0, self.y0, self.height, self.width, self.format_name = int(x0), int(y0), height, width, format_name

    @classmethod
    def from_frame(cls, frame, region: tuple[int, int, int, int] | None = None) -> "StoredFrame | None":
        """The samples of a decoded PyAV ``frame`` in ``region`` (x0, y0, x1, y1 as coded; aligned
        down/up to the chroma subsampling; the whole frame if None), copied; None for a pixel
        format that is not planar 8-bit YCbCr."""
        v = cls.views(frame, region)
        return None if v is None else cls(*(np.array(p) for p in v[:3]), *v[3:])

    @staticmethod
    def views(frame, region: tuple[int, int, int, int] | None = None):
        """(Y, U, V views into the decoded ``frame``'s planes, x0, y0, height, width, format) of
        ``region`` as :meth:`from_frame` keeps it, without copying; None for other pixel formats."""
        name = frame.format.name
        if name not in _PLANAR:
            return None
        sx, sy = _PLANAR[name]
        h, w = frame.height, frame.width
        x0, y0, x1, y1 = (0, 0, w, h) if region is None else region
        x0, y0 = max(0, int(x0) // sx * sx), max(0, int(y0) // sy * sy)
        x1, y1 = min(w, -(-int(x1) // sx) * sx), min(h, -(-int(y1) // sy) * sy)
        if x1 <= x0 or y1 <= y0:
            x0, y0, x1, y1 = 0, 0, w, h
        cs = (slice(y0 // sy, -(-y1 // sy)), slice(x0 // sx, -(-x1 // sx)))
        return (_plane(frame, 0, h, w)[y0:y1, x0:x1], _plane(frame, 1, -(-h // sy), -(-w // sx))[cs],
                _plane(frame, 2, -(-h // sy), -(-w // sx))[cs], x0, y0, h, w, name)

    @property
    def nbytes(self) -> int:
        return self.Y.nbytes + self.U.nbytes + self.V.nbytes

    def rgb(self, colour: VideoColour) -> NDArray[np.uint8]:
        """8-bit RGB (height, width, 3) as coded, through ``colour``: the region converted exactly
        as the whole frame would be, its edge pixels repeated outside it (the scene's background
        still reaches the frame's edges, as a search for the board over the whole frame expects)."""
        sx, sy = _PLANAR[self.format_name]
        hh, ww = self.Y.shape
        out = np.empty((hh, ww, 3), np.uint8)
        _yuv_to_rgb(self.Y, self.U, self.V, sx, sy, colour.coefficients(), out)
        if (hh, ww) == (self.height, self.width):
            return out
        import cv2

        return cv2.copyMakeBorder(out, self.y0, self.height - self.y0 - hh, self.x0, self.width - self.x0 - ww,
                                  cv2.BORDER_REPLICATE)


def rotate(img: np.ndarray, rotation: int) -> np.ndarray:
    """``img`` turned ``rotation`` degrees counter-clockwise as displayed (a multiple of 90°).

    >>> rotate(np.array([[1, 2], [3, 4]]), 90).tolist()
    [[2, 4], [1, 3]]
    """
    k = int(round(rotation / 90.0)) % 4
    return np.ascontiguousarray(np.rot90(img, k)) if k else img


def open_video(path: str | os.PathLike):
    """``(container, stream)`` of a video file's first video stream; :class:`BtfscanError` naming
    the file if it is missing, unreadable or has no video."""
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
    return container, container.streams.video[0]

"""A decoded frame converted to RGB only where a stage reads it (paper §IV-C; ``docs/processing.md``).

The register stage reads a frame in three places: the sample crop's window (the warp), the
pixels around the black reference points and the chart points (their samples), and, for a
frame averaged into a grid image, the border's neighbourhood (its pose). Together that is a
small part of a 720p frame; :class:`FramePixels` converts the decoder's YCbCr samples
(:func:`~btfscan.process._video.frame_rgb`'s arithmetic, pixel for pixel) of just those
pixels, so that every value read is the value of the whole converted frame.

>>> import av
>>> fr = av.VideoFrame.from_ndarray(np.arange(48 * 3, dtype=np.uint8).reshape(4, 12, 3),
...                                 format="rgb24").reformat(format="yuv420p")
>>> from btfscan.process._video import VideoColour, frame_rgb
>>> c = VideoColour("full", "bt601")
>>> px, full = FramePixels(fr, c), frame_rgb(fr, c)
>>> bool(np.array_equal(px.region(3, 1, 9, 4), full[1:4, 3:9]))
True
>>> bool(np.array_equal(px.pixels(np.array([0, 3]), np.array([11, 5])), full[[0, 3], [11, 5]]))
True
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from btfscan._errors import BtfscanError
from btfscan.process._video import _PLANAR, StoredFrame, _plane, _yuv_tables, _yuv_to_rgb, frame_rgb


class FramePixels:
    """One decoded frame (a PyAV frame, a kept :class:`~btfscan.process._video.StoredFrame` or an
    upright RGB array) read as upright 8-bit RGB through ``colour`` (a
    :class:`~btfscan.process.VideoColour`) and ``rotation``: :meth:`region` and :meth:`pixels`
    convert only what they return (a kept frame's pixels beyond its region through
    :meth:`full`); :meth:`full` the whole frame (once). ``label`` names the frame in the error
    raised when it cannot be converted."""

    __slots__ = ("frame", "colour", "rotation", "label", "shape", "_full", "_planes", "_coef")

    def __init__(self, frame, colour, *, rotation: int = 0, label: str = "frame"):
        self.frame, self.colour, self.rotation, self.label = frame, colour, int(rotation) % 360, label
        self._full: NDArray[np.uint8] | None = None
        self._planes = None
        self._coef = None
        if isinstance(frame, np.ndarray):
            self._full = frame
            self.shape = frame.shape
            return
        h, w = int(frame.height), int(frame.width)
        self.shape = (w, h, 3) if self.rotation in (90, 270) else (h, w, 3)
        if self.rotation == 0:
            if isinstance(frame, StoredFrame):
                if frame.format_name in _PLANAR:
                    sx, sy = _PLANAR[frame.format_name]
                    self._planes = (frame.Y, frame.U, frame.V, sx, sy, frame.x0, frame.y0)
            elif frame.format.name in _PLANAR:
                sx, sy = _PLANAR[frame.format.name]
                ch, cw = -(-h // sy), -(-w // sx)
                self._planes = (_plane(frame, 0, h, w), _plane(frame, 1, ch, cw), _plane(frame, 2, ch, cw), sx, sy,
                                0, 0)
        if self._planes is not None:
            self._coef = colour.coefficients()

    def full(self) -> NDArray[np.uint8]:
        """The whole frame (H, W, 3), as :func:`~btfscan.process._video.frame_rgb` gives it."""
        if self._full is None:
            try:
                self._full = frame_rgb(self.frame, self.colour, rotation=self.rotation)
            except Exception as exc:
                raise BtfscanError(f"{self.label} unreadable ({type(exc).__name__}: {exc})") from None
        return self._full

    def region(self, x0: int, y0: int, x1: int, y1: int) -> NDArray[np.uint8]:
        """``full()[y0:y1, x0:x1]`` (a box inside the frame), converting only its pixels."""
        if self._planes is None:
            return self.full()[y0:y1, x0:x1]
        Y, U, V, sx, sy, ox, oy = self._planes
        if x0 < ox or y0 < oy or x1 > ox + Y.shape[1] or y1 > oy + Y.shape[0]:
            return self.full()[y0:y1, x0:x1]  # beyond a kept frame's region: as frame_rgb fills it
        # from the chroma block that holds its first pixel: the same samples for every pixel
        ax0, ay0 = (x0 - ox) // sx * sx, (y0 - oy) // sy * sy
        bx1, by1 = x1 - ox, y1 - oy
        tmp = np.empty((max(0, by1 - ay0), max(0, bx1 - ax0), 3), np.uint8)
        cs = (slice(ay0 // sy, -(-by1 // sy)), slice(ax0 // sx, -(-bx1 // sx)))
        _yuv_to_rgb(Y[ay0:by1, ax0:bx1], U[cs], V[cs], sx, sy, self._coef, tmp)
        return tmp[y0 - oy - ay0:, x0 - ox - ax0:]

    def linear_region(self, x0: int, y0: int, x1: int, y1: int, lut: NDArray[np.float32]) -> NDArray[np.float32]:
        """``lut[region(x0, y0, x1, y1)]`` (H, W, 3) float32: each converted 8-bit value looked up
        in ``lut`` (256,), in one compiled pass without the 8-bit image."""
        if self._planes is not None:
            Y, U, V, sx, sy, ox, oy = self._planes
            if x0 >= ox and y0 >= oy and x1 <= ox + Y.shape[1] and y1 <= oy + Y.shape[0]:
                out = np.empty((max(0, y1 - y0), max(0, x1 - x0), 3), np.float32)
                _linear_samples(Y, U, V, y0 - oy, x0 - ox, sx, sy, self._coef, np.ascontiguousarray(lut, np.float32),
                                out)
                return out
        return np.ascontiguousarray(lut, np.float32)[self.region(x0, y0, x1, y1)]

    def pixels(self, ys: NDArray, xs: NDArray) -> NDArray[np.uint8]:
        """``full()[ys, xs]`` (N, 3) of integer pixel coordinates inside the frame."""
        if self._planes is None:
            return self.full()[ys, xs]
        Y, U, V, sx, sy, ox, oy = self._planes
        ys, xs = np.asarray(ys, np.int64) - oy, np.asarray(xs, np.int64) - ox
        if len(ys) and (ys.min() < 0 or xs.min() < 0 or ys.max() >= Y.shape[0] or xs.max() >= Y.shape[1]):
            return self.full()[ys + oy, xs + ox]  # beyond a kept frame's region: as frame_rgb fills it
        return _convert_samples(Y, U, V, ys, xs, sx, sy, self._coef)


    def gray_region(self, x0: int, y0: int, x1: int, y1: int) -> NDArray[np.uint8]:
        """``cv2.cvtColor(region(x0, y0, x1, y1), cv2.COLOR_RGB2GRAY)``, the gray values computed
        from the converted pixels in one compiled pass (OpenCV's fixed-point weights)."""
        if self._planes is not None:
            Y, U, V, sx, sy, ox, oy = self._planes
            if x0 >= ox and y0 >= oy and x1 <= ox + Y.shape[1] and y1 <= oy + Y.shape[0]:
                out = np.empty((max(0, y1 - y0), max(0, x1 - x0)), np.uint8)
                _gray_samples(Y, U, V, y0 - oy, x0 - ox, sx, sy, self._coef, out)
                return out
        import cv2

        return cv2.cvtColor(self.region(x0, y0, x1, y1), cv2.COLOR_RGB2GRAY)

    def gray_taps(self, taps: NDArray, x0: int, y0: int, x1: int, y1: int, *,
                  relative: bool = False) -> NDArray[np.uint8] | None:
        """:meth:`gray_region` (x0, y0, x1, y1) where a bilinear sample at the integer positions
        ``taps`` (N, 2) x, y (in the frame, or in the box with ``relative``) reads it (each
        position and the pixels right of and below it, clamped into the box as
        :func:`cv2.remap`'s ``BORDER_REPLICATE`` clamps them); the other pixels 0. None where the
        frame is not planar YCbCr or the box leaves a kept frame's region (the caller converts
        the whole box then)."""
        if self._planes is None:
            return None
        Y, U, V, sx, sy, ox, oy = self._planes
        if x0 < ox or y0 < oy or x1 > ox + Y.shape[1] or y1 > oy + Y.shape[0] or x1 <= x0 or y1 <= y0:
            return None
        out = np.zeros((y1 - y0, x1 - x0), np.uint8)
        _gray_taps(Y, U, V, np.ascontiguousarray(taps), 0 if relative else x0, 0 if relative else y0, y0 - oy,
                   x0 - ox, sx, sy, self._coef, out)
        return out

    def scatter(self, ys: NDArray, xs: NDArray, dest: NDArray, raw: NDArray, lin: NDArray,
                lut: NDArray[np.float32]) -> bool:
        """Convert the pixels (``ys``, ``xs``) (integer coordinates inside the frame) and store
        them in row ``dest`` of ``raw`` (M, 3) uint8 and ``lin`` (M, 3) float32 (``lut`` of each
        8-bit value): ``raw[dest] = pixels(ys, xs)``, ``lin[dest] = lut[raw[dest]]``, in one
        compiled pass. False (nothing stored) where the frame is not planar YCbCr or a pixel
        lies beyond a kept frame's region: the caller converts through :meth:`pixels` then."""
        if self._planes is None:
            return False
        Y, U, V, sx, sy, ox, oy = self._planes
        ys, xs = np.asarray(ys, np.int64) - oy, np.asarray(xs, np.int64) - ox
        if len(ys) and (ys.min() < 0 or xs.min() < 0 or ys.max() >= Y.shape[0] or xs.max() >= Y.shape[1]):
            return False
        _scatter_samples(Y, U, V, ys, xs, np.asarray(dest, np.int64), sx, sy, self._coef, lut, raw, lin)
        return True


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _scatter_samples(Y, U, V, ys, xs, dest, sx, sy, c, lut, raw, lin):  # pragma: no cover - compiled
    # _yuv_to_rgb's arithmetic (float32 tables of the 256 sample values) for each listed pixel
    ly, rvv, guu, gvv, buu = _yuv_tables(c)
    half, zero, top = np.float32(0.5), np.float32(0.0), np.float32(255.0)
    for k in range(ys.size):
        i, j = ys[k], xs[k]
        yy = ly[Y[i, j]]
        u = U[i // sy, j // sx]
        v = V[i // sy, j // sx]
        r = np.uint8(min(max(yy + rvv[v] + half, zero), top))
        g = np.uint8(min(max(yy - guu[u] - gvv[v] + half, zero), top))
        b = np.uint8(min(max(yy + buu[u] + half, zero), top))
        d = dest[k]
        raw[d, 0], raw[d, 1], raw[d, 2] = r, g, b
        lin[d, 0], lin[d, 1], lin[d, 2] = lut[r], lut[g], lut[b]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _gray_samples(Y, U, V, i0, j0, sx, sy, c, out):  # pragma: no cover - compiled
    # _yuv_to_rgb's arithmetic for the box from (i0, j0), then OpenCV's RGB -> gray of 8-bit
    # values: (9798·R + 19235·G + 3735·B + 2^14) >> 15
    ly, rvv, guu, gvv, buu = _yuv_tables(c)
    H, W = out.shape
    for r in range(H):
        i = i0 + r
        ci = i >> 1 if sy == 2 else i // sy
        for q in range(W):
            j = j0 + q
            cj = j >> 1 if sx == 2 else j // sx  # a shift, not a division, for 4:2:x
            out[r, q] = _gray_of(Y[i, j], U[ci, cj], V[ci, cj], ly, rvv, guu, gvv, buu)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _linear_samples(Y, U, V, i0, j0, sx, sy, c, lut, out):  # pragma: no cover - compiled
    # _yuv_to_rgb's arithmetic for the box from (i0, j0), each 8-bit value then looked up in lut
    ly, rvv, guu, gvv, buu = _yuv_tables(c)
    half, zero, top = np.float32(0.5), np.float32(0.0), np.float32(255.0)
    H, W = out.shape[:2]
    for r in range(H):
        i = i0 + r
        ci = i >> 1 if sy == 2 else i // sy
        for q in range(W):
            j = j0 + q
            cj = j >> 1 if sx == 2 else j // sx
            yy = ly[Y[i, j]]
            u = U[ci, cj]
            v = V[ci, cj]
            out[r, q, 0] = lut[np.uint8(min(max(yy + rvv[v] + half, zero), top))]
            out[r, q, 1] = lut[np.uint8(min(max(yy - guu[u] - gvv[v] + half, zero), top))]
            out[r, q, 2] = lut[np.uint8(min(max(yy + buu[u] + half, zero), top))]


@numba.njit(inline="always", nogil=True, error_model="numpy")
def _gray_of(y, u, v, ly, rvv, guu, gvv, buu):  # pragma: no cover - compiled
    half, zero, top = np.float32(0.5), np.float32(0.0), np.float32(255.0)
    yy = ly[y]
    R = np.int32(np.uint8(min(max(yy + rvv[v] + half, zero), top)))
    G = np.int32(np.uint8(min(max(yy - guu[u] - gvv[v] + half, zero), top)))
    B = np.int32(np.uint8(min(max(yy + buu[u] + half, zero), top)))
    return np.uint8((R * 9798 + G * 19235 + B * 3735 + 16384) >> 15)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _gray_taps(Y, U, V, taps, tx0, ty0, i0, j0, sx, sy, c, out):  # pragma: no cover - compiled
    # the pixels of the box (its first pixel at the planes' row i0, column j0) that a bilinear
    # tap (taps − (tx0, ty0): in the box) reads, marked; then each marked one converted
    # (_gray_samples' arithmetic)
    H, W = out.shape
    mark = np.zeros((H, W), np.bool_)
    for k in range(taps.shape[0]):
        tx, ty = np.int64(taps[k, 0]) - tx0, np.int64(taps[k, 1]) - ty0
        if 0 <= tx and tx + 1 < W and 0 <= ty and ty + 1 < H:
            mark[ty, tx] = True
            mark[ty, tx + 1] = True
            mark[ty + 1, tx] = True
            mark[ty + 1, tx + 1] = True
        else:
            a, a1 = min(max(tx, 0), W - 1), min(max(tx + 1, 0), W - 1)
            b, b1 = min(max(ty, 0), H - 1), min(max(ty + 1, 0), H - 1)
            mark[b, a] = True
            mark[b, a1] = True
            mark[b1, a] = True
            mark[b1, a1] = True
    ly, rvv, guu, gvv, buu = _yuv_tables(c)
    for r in range(H):
        i = i0 + r
        ci = i >> 1 if sy == 2 else i // sy
        for q in range(W):
            if mark[r, q]:
                j = j0 + q
                cj = j >> 1 if sx == 2 else j // sx
                out[r, q] = _gray_of(Y[i, j], U[ci, cj], V[ci, cj], ly, rvv, guu, gvv, buu)


def _convert_samples(Y, U, V, ys, xs, sx, sy, coef) -> NDArray[np.uint8]:
    cy, cx = ys // sy, xs // sx
    out = np.empty((1, len(ys), 3), np.uint8)
    _yuv_to_rgb(Y[ys, xs][None], U[cy, cx][None], V[cy, cx][None], 1, 1, coef, out)
    return out[0]

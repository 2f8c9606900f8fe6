"""Stage 3: registration (paper §IV-C "Frame Filtering and Registration"; docs/processing.md).

1. The white border's outer edge is found (Otsu threshold + the largest convex quadrilateral
   for a coarse estimate), each side is located by :func:`cv2.HoughLines` on Canny edges in a band
   around it, and refined to sub-pixel precision by fitting a line to the 50 % crossings of
   intensity profiles across the edge; adjacent lines intersect in the four corners.
2. The white dot fixes which corner is which (orientation), the corners give the camera pose
   (:func:`cv2.solvePnP`, planar IPPE) relative to the border plane.
3. The sample plane lies ``height`` mm below the border plane and is tilted by (a, b):
   z = −height + a·x + b·y. Each output texel is projected through the pose and the lens model
   into the raw frame and sampled there (one interpolation, distortion included).
4. Height and tilt are fitted by minimising the PCA residual energy of the registered stack
   (Vávra & Filip, ACCV 2012): aligned stacks compress into fewer principal components.
"""

from __future__ import annotations

import functools
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass

import cv2
import numba
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage, optimize

from btfscan._errors import BtfscanError


_DEBUG = False


@dataclass(frozen=True)
class BoardLayout:
    """Geometry of the board around the sample, in mm in the sample frame (``docs/conventions.md``).

    The sample window (inner edge of the white border) is a square of side ``window_mm``
    centred at the origin; the white border extends ``border_mm`` beyond it; the black
    reference material fills the ring of width ``black_mm`` beyond the border; the white dot
    (radius ``dot_radius_mm``) lies at ``dot_xy_mm`` (on the black material; it marks the top side).
    """

    window_mm: float = 30.0
    border_mm: float = 4.0
    black_mm: float = 10.0
    dot_xy_mm: tuple[float, float] = (0.0, 22.0)
    dot_radius_mm: float = 1.5

    @property
    def outer_half(self) -> float:
        return self.window_mm / 2 + self.border_mm

    def outer_corners(self) -> NDArray[np.float64]:
        """Border's outer corners (4, 3): top-left, top-right, bottom-right, bottom-left (z = 0)."""
        o = self.outer_half
        return np.array([[-o, o, 0.0], [o, o, 0.0], [o, -o, 0.0], [-o, -o, 0.0]])

    def to_dict(self) -> dict:
        d = asdict(self)
        d["dot_xy_mm"] = list(self.dot_xy_mm)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "BoardLayout":
        return cls(float(d["window_mm"]), float(d["border_mm"]), float(d["black_mm"]),
                   tuple(float(v) for v in d["dot_xy_mm"]), float(d["dot_radius_mm"]))


@dataclass
class BorderDetection:
    corners: NDArray[np.float64]  # (4, 2) image px of the layout's outer corners (TL, TR, BR, BL)
    lines: NDArray[np.float64]  # (4, 3) normalised lines a·x + b·y + c = 0 (top, right, bottom, left)
    rotation: int  # quarter turns applied to the clockwise corner order to match the dot
    dot_contrast: float
    # when the dot is ambiguous (allow_ambiguous=True): the corners of the runner-up orientation,
    # for the caller to decide with a prior such as the fitted rotation of the arm
    alternative: NDArray[np.float64] | None = None


def texel_grid_mm(size: int | tuple[int, int], pitch_mm: float, origin_mm=(0.0, 0.0)):
    """x, y (H, W) of texel centres: x = x0 + (c+0.5−W/2)·p, y = y0 + (H/2−r−0.5)·p (row 0 at max y)."""
    h, w = (size, size) if np.isscalar(size) else size
    c = np.arange(w)
    r = np.arange(h)
    x = origin_mm[0] + (c + 0.5 - w / 2) * pitch_mm
    y = origin_mm[1] + (h / 2 - r - 0.5) * pitch_mm
    return np.meshgrid(x, y)


def _clockwise(pts: NDArray) -> NDArray:
    """Order 4 image points clockwise on screen (y down), starting with the top-left-most."""
    c = pts.mean(axis=0)
    ang = np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0])  # screen angle, clockwise with y down
    order = np.argsort(ang)
    p = pts[order]
    start = int(np.argmin(p[:, 0] + p[:, 1]))
    return np.roll(p, -start, axis=0)


def _percentile_u8(img: NDArray[np.uint8], q: float) -> float:
    """``np.percentile(img, q)`` (linear method, the same float) of an 8-bit image from its
    histogram: ten times faster than sorting a full frame.

    >>> a = np.random.default_rng(0).integers(0, 256, (37, 41), dtype=np.uint8)
    >>> _percentile_u8(a, 99.5) == float(np.percentile(a, 99.5)), _percentile_u8(a, 10) == float(np.percentile(a, 10))
    (True, True)
    """
    c = np.cumsum(cv2.calcHist([np.ascontiguousarray(img)], [0], None, [256], [0, 256]).ravel().astype(np.int64))
    n = int(c[-1])
    pos = (np.float64(q) / 100) * (n - 1)
    i = int(np.floor(pos))
    t = float(pos - i)
    a = float(np.searchsorted(c, i, side="right"))  # the i-th and (i+1)-th smallest values
    b = float(np.searchsorted(c, min(i + 1, n - 1), side="right"))
    d = b - a
    return b - d * (1 - t) if t >= 0.5 else a + d * t  # numpy's lerp, both branches


def _coarse_quad(gray: NDArray[np.uint8]) -> NDArray[np.float64] | None:
    """The largest convex bright quadrilateral not touching the frame edge, over a few thresholds."""
    blur = cv2.GaussianBlur(gray, (5, 5), 0)
    otsu, _ = cv2.threshold(blur, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    hi = _percentile_u8(blur, 99.5)
    h, w = gray.shape
    best, best_area = None, 0.0
    min_area = 0.005 * h * w
    for level in np.unique(np.round([otsu, (otsu + hi) / 2, 0.25 * otsu + 0.75 * hi])):
        bw = (blur > level).astype(np.uint8) * 255
        bw = cv2.morphologyEx(bw, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
        contours, _ = cv2.findContours(bw, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        for cnt in contours:
            area = cv2.contourArea(cnt)
            if area < max(min_area, best_area):
                continue
            x, y, bw_, bh_ = cv2.boundingRect(cnt)
            if x <= 1 or y <= 1 or x + bw_ >= w - 1 or y + bh_ >= h - 1:
                continue
            hull = cv2.convexHull(cnt)
            approx = cv2.approxPolyDP(hull, 0.03 * cv2.arcLength(hull, True), True)
            if len(approx) != 4:
                continue
            # a filled quadrilateral: the bright region covers most of its hull
            if area < 0.8 * cv2.contourArea(hull):
                continue
            best, best_area = approx.reshape(4, 2).astype(np.float64), area
    return best


def _line_through(p: NDArray, q: NDArray) -> NDArray:
    d = q - p
    n = np.array([-d[1], d[0]]) / np.hypot(*d)
    return np.array([n[0], n[1], -n @ p])


def _intersect(l1: NDArray, l2: NDArray) -> NDArray:
    """The intersection (2,) of two lines a·x + b·y + c = 0: ``np.cross(l1, l2)`` dehomogenised,
    its products written out (the same float64 operations, without ``np.cross``'s overhead).

    >>> _intersect(np.array([1.0, 0.0, -2.0]), np.array([0.0, 1.0, -3.0])).tolist()
    [2.0, 3.0]
    """
    a0, a1, a2 = float(l1[0]), float(l1[1]), float(l1[2])
    b0, b1, b2 = float(l2[0]), float(l2[1]), float(l2[2])
    z = a0 * b1 - a1 * b0
    if z == 0.0 or not np.isfinite(z):  # parallel lines: inf/nan as numpy divides
        x = np.cross(l1, l2)
        return x[:2] / x[2]
    return np.array([(a1 * b2 - a2 * b1) / z, (a2 * b0 - a0 * b2) / z])


def _hough_side(edges: NDArray, p: NDArray, q: NDArray, band: float) -> NDArray:
    """The strongest Hough line near segment p–q (normalised line), or the segment's own line.

    The transform runs on the edge pixels of a band around the segment, cropped to the band's
    bounding box, over ±3° of the segment's normal angle.
    """
    h, w = edges.shape
    pad = int(np.ceil(band)) + 2
    x0 = max(0, int(min(p[0], q[0])) - pad)
    y0 = max(0, int(min(p[1], q[1])) - pad)
    x1 = min(w, int(max(p[0], q[0])) + pad + 1)
    y1 = min(h, int(max(p[1], q[1])) + pad + 1)
    sub = edges[y0:y1, x0:x1]
    mask = np.zeros_like(sub)
    off = np.array([x0, y0], float)
    cv2.line(mask, tuple(int(v) for v in np.rint(p - off)), tuple(int(v) for v in np.rint(q - off)), 255,
             thickness=int(2 * band + 1))
    e = cv2.bitwise_and(sub, mask)
    seg = _line_through(p, q)
    length = float(np.hypot(*(q - p)))
    theta0 = float(np.arctan2(seg[1], seg[0]))
    # HoughLines uses theta in [0, pi) with rho signed
    if theta0 < 0:
        theta0 += np.pi
    if theta0 >= np.pi:
        theta0 -= np.pi
    span = np.radians(3.0)
    lo_t, hi_t = theta0 - span, theta0 + span
    mid = (p + q) / 2
    best, best_d = seg, np.inf
    for a, b in ((max(lo_t, 0.0), min(hi_t, np.pi)), (lo_t + np.pi, np.pi) if lo_t < 0 else (None, None),
                 (0.0, hi_t - np.pi) if hi_t > np.pi else (None, None)):
        if a is None or b <= a:
            continue
        lines = cv2.HoughLines(e, 0.5, np.pi / 1440, max(8, int(0.3 * length)), min_theta=a, max_theta=b)
        if lines is None or not len(lines):
            continue
        # of the strong lines (the outer and the inner edge of the border may both be there),
        # the one nearest the coarse outline, which follows the outer edge
        for rho, theta in lines[:12, 0, :]:
            n = np.array([np.cos(theta), np.sin(theta)])
            cand = np.array([n[0], n[1], -rho - n @ off])  # back to full-frame coordinates
            d = abs(cand[:2] @ mid + cand[2])
            if d < best_d:
                best, best_d = cand, d
    if best_d > band:
        return seg
    return best


@numba.njit(cache=True, nogil=True)
def _edge_crossings(img, base, n, s, off, ok):  # pragma: no cover - compiled
    """Per profile i (the points base[i] + s[j]·n, sampled bilinearly in ``img``, border pixels
    repeated: ``ndimage.map_coordinates(order=1, mode="nearest")``, float32 values): the offset
    along n of its falling 50 % crossing (between its 10th and 90th percentiles) nearest the
    profile's centre, by linear interpolation between the samples, and whether it has one and
    a contrast over 10."""
    h, w = img.shape
    m = s.size
    prof = np.empty(m, np.float32)
    centre = m // 2
    p10, p90 = 0.1 * (m - 1), 0.9 * (m - 1)
    i10, i90 = int(np.floor(p10)), int(np.floor(p90))
    j10, j90 = min(i10 + 1, m - 1), min(i90 + 1, m - 1)
    f10, f90 = np.float32(p10 - i10), np.float32(p90 - i90)
    # the order statistics i10, j10 (of the nl smallest) and i90, j90 (of the nh largest)
    nl, nh = j10 + 1, m - i90
    low = np.empty(nl, np.float32)
    high = np.empty(nh, np.float32)
    for i in range(base.shape[0]):
        for j in range(m):
            x = base[i, 0] + s[j] * n[0]
            y = base[i, 1] + s[j] * n[1]
            x = min(max(x, 0.0), w - 1.0)
            y = min(max(y, 0.0), h - 1.0)
            fx, fy = np.floor(x), np.floor(y)
            tx, ty = x - fx, y - fy
            ix, iy = int(fx), int(fy)
            ix1, iy1 = min(ix + 1, w - 1), min(iy + 1, h - 1)
            v = 0.0
            v += img[iy, ix] * (1.0 - ty) * (1.0 - tx)
            v += img[iy, ix1] * (1.0 - ty) * tx
            v += img[iy1, ix] * ty * (1.0 - tx)
            v += img[iy1, ix1] * ty * tx
            prof[j] = np.float32(v)
        _extremes(prof, low, high)  # np.sort(prof)[:nl] and [m − nh:], without sorting the rest
        lo = low[i10] + f10 * (low[j10] - low[i10])
        hi = high[i90 - (m - nh)] + f90 * (high[j90 - (m - nh)] - high[i90 - (m - nh)])
        mid = (lo + hi) / np.float32(2)
        best, k = 10**6, -1
        for j in range(m - 1):
            if prof[j] - mid > 0 and prof[j + 1] - mid <= 0 and abs(j - centre) < best:
                best, k = abs(j - centre), j
        ok[i] = (hi - lo) > 10.0 and k >= 0
        off[i] = 0.0
        if k >= 0:
            a = prof[k] - mid
            b = prof[k + 1] - mid
            d = a - b
            frac = a / (d if d != 0 else np.float32(1))
            off[i] = s[k] + frac * np.float32(0.25)


@numba.njit(cache=True, nogil=True)
def _extremes(a, low, high):  # pragma: no cover - compiled
    """``low`` = the ``low.size`` smallest values of ``a`` ascending, ``high`` = its ``high.size``
    largest ascending (``np.sort(a)``'s first and last ones; no NaN in ``a``), by insertion into
    the two short sorted lists.

    >>> a = np.random.default_rng(0).integers(0, 9, 71).astype(np.float32)
    >>> low, high = np.empty(9, np.float32), np.empty(8, np.float32); _extremes(a, low, high)
    >>> bool(np.array_equal(low, np.sort(a)[:9]) and np.array_equal(high, np.sort(a)[-8:]))
    True
    """
    nl, nh = low.size, high.size
    kl = kh = 0
    for i in range(a.size):
        v = a[i]
        if kl < nl or v < low[nl - 1]:
            j = min(kl, nl - 1)
            while j > 0 and low[j - 1] > v:
                low[j] = low[j - 1]
                j -= 1
            low[j] = v
            kl = min(kl + 1, nl)
        # high kept descending while filling: high[0] the largest
        if kh < nh or v > high[nh - 1]:
            j = min(kh, nh - 1)
            while j > 0 and high[j - 1] < v:
                high[j] = high[j - 1]
                j -= 1
            high[j] = v
            kh = min(kh + 1, nh)
    # ascending, as np.sort gives them
    for i in range(nh // 2):
        high[i], high[nh - 1 - i] = high[nh - 1 - i], high[i]


def _subpixel_side(gray_f: NDArray, line: NDArray, p: NDArray, q: NDArray, inside: NDArray, *,
                   half: float = 6.0, n_samples: int = 120) -> NDArray:
    """Refine a line by the falling (bright inside -> dark outside) 50 % crossings of intensity
    profiles across it."""
    n = line[:2].copy()
    if n @ (np.asarray(inside) - p) > 0:
        n = -n
        line = -line
    # project segment ends onto the line
    p0 = p - (n @ p + line[2]) * n
    q0 = q - (n @ q + line[2]) * n
    t = _profile_positions(n_samples)
    base = p0[None, :] + t[:, None] * (q0 - p0)[None, :]
    s = np.arange(-half, half + 1e-9, 0.25)
    off = np.empty(len(base))
    ok = np.empty(len(base), np.bool_)
    _edge_crossings(np.ascontiguousarray(gray_f, np.float32), np.ascontiguousarray(base), n.astype(np.float64), s,
                    off, ok)
    if np.count_nonzero(ok) < 10:
        return line
    edge_pts = (base + off[:, None] * n[None, :])[ok]
    # robust TLS fit
    keep = np.ones(len(edge_pts), bool)
    for _ in range(2):
        e = edge_pts[keep]
        c = e.mean(axis=0)
        d0 = e - c
        _, vecs = np.linalg.eigh(d0.T @ d0)
        nn = vecs[:, 0]  # normal: the direction of least spread
        dist = (edge_pts - c) @ nn
        keep = np.abs(dist) < max(3 * 1.4826 * _median(np.abs(dist[keep])), 0.3)
        if np.count_nonzero(keep) < 10:
            break
    return np.array([nn[0], nn[1], -nn @ c])


@functools.lru_cache(maxsize=8)
def _profile_positions(n: int) -> NDArray[np.float64]:
    """Where along a side its profiles lie: ``np.linspace(0.12, 0.88, n)`` (read-only, made once)."""
    t = np.linspace(0.12, 0.88, n)
    t.setflags(write=False)
    return t


def _median(a: NDArray[np.float64]) -> float:
    """``np.median`` of a non-empty 1-D array of finite floats: the same value (the middle order
    statistic, or the mean of the two), without its general-purpose overhead.

    >>> a = np.random.default_rng(1).random(37); b = a[:36]
    >>> bool(_median(a) == np.median(a)), bool(_median(b) == np.median(b))
    (True, True)
    """
    k = a.size // 2
    if a.size % 2:
        return float(np.partition(a, k)[k])
    p = np.partition(a, (k - 1, k))
    return float((p[k - 1] + p[k]) / 2)


def _blurred_window(gray: NDArray[np.uint8], pts: NDArray, *, sigma: float) -> tuple[NDArray[np.float32], tuple]:
    """``cv2.GaussianBlur(gray.astype(np.float32), (0, 0), sigma)`` where bilinear samples at
    ``pts`` (N, 2) read it: its window around them, and the window's (x0, y0) (the same values
    as blurring the whole frame; the whole frame if a point is not finite)."""
    h, w = gray.shape[:2]
    if not np.all(np.isfinite(pts)):
        return cv2.GaussianBlur(gray.astype(np.float32), (0, 0), sigma), (0, 0)
    m = int(np.ceil(4 * sigma)) + 3  # the kernel's radius, and the bilinear neighbour
    x0 = int(min(max(np.floor(pts[:, 0].min()) - m, 0), w - 1))
    y0 = int(min(max(np.floor(pts[:, 1].min()) - m, 0), h - 1))
    x1 = int(min(max(np.ceil(pts[:, 0].max()) + m + 1, x0 + 1), w))
    y1 = int(min(max(np.ceil(pts[:, 1].max()) + m + 1, y0 + 1), h))
    # the window's pixels and, beyond them, the frame's: the blur sees what it sees in the frame
    ex0, ey0, ex1, ey1 = max(x0 - m, 0), max(y0 - m, 0), min(x1 + m, w), min(y1 + m, h)
    big = cv2.GaussianBlur(gray[ey0:ey1, ex0:ex1].astype(np.float32), (0, 0), sigma)
    return np.ascontiguousarray(big[y0 - ey0:y1 - ey0, x0 - ex0:x1 - ex0]), (x0, y0)


class BeyondBand(Exception):
    """:func:`detect_border` with ``band_only`` would read pixels beyond :func:`hint_band`'s."""


def _hint_band_width(quad: NDArray) -> float:
    """The half-width of the band :func:`detect_border` searches each side of ``quad`` in."""
    side = np.min(np.hypot(*(np.roll(quad, -1, axis=0) - quad).T))
    return max(3.0, 0.015 * side)


def _band_radius(band: float, passes: int = 2) -> float:
    """Pixels around a hint's side that :func:`hint_band` lists: the profiles' half-length
    (``band`` + 2), the bilinear neighbour and, for a second pass, 3.5 px for the first pass to
    move the side (on 720p frames of the full turn, 99.5 % of the sides move less)."""
    return band + 2.0 + (5.0 if passes > 1 else 1.5)


def _inside(quad: NDArray, shape: tuple[int, ...], margin: float) -> bool:
    h, w = shape[:2]
    return bool(np.all(quad >= margin) and np.all(quad[:, 0] <= w - 1 - margin)
                and np.all(quad[:, 1] <= h - 1 - margin))


def _profile_reach(line: NDArray, p: NDArray, q: NDArray, half: float) -> float:
    """How far from the segment p–q the profiles of :func:`_subpixel_side` refining ``line``
    (between p and q projected onto it) reach: the largest distance of the corners of the
    area they sample (the distance to a segment is convex: its largest value over the area's
    parallelogram is at a corner)."""
    nx, ny, c = float(line[0]), float(line[1]), float(line[2])
    px, py, qx, qy = float(p[0]), float(p[1]), float(q[0]), float(q[1])
    dp, dq = nx * px + ny * py + c, nx * qx + ny * qy + c
    p0x, p0y, q0x, q0y = px - dp * nx, py - dp * ny, qx - dq * nx, qy - dq * ny
    t = _profile_positions(120)
    dx, dy = qx - px, qy - py
    dd = max(dx * dx + dy * dy, 1e-300)
    worst = 0.0
    for tt in (float(t[0]), float(t[-1])):
        ex, ey = p0x + tt * (q0x - p0x), p0y + tt * (q0y - p0y)
        for sgn in (half, -half):
            x, y = ex + sgn * nx, ey + sgn * ny
            u = min(max(((x - px) * dx + (y - py) * dy) / dd, 0.0), 1.0)
            d = math.hypot(x - (px + u * dx), y - (py + u * dy))
            if not math.isfinite(d):
                return float("inf")
            worst = max(worst, d)
    return worst


def hint_band(hint: NDArray, shape: tuple[int, int], *, passes: int = 2) -> NDArray[np.int64]:
    """The flat indices (row-major, ascending) of the pixels of an image of ``shape`` (h, w)
    that :func:`detect_border` with this ``hint`` and ``passes`` reads (``band_only``): those
    near the hint's sides (a superset: each row's span of the strip around each side's line,
    within the side's bounding box grown by the strip's width)."""
    quad = np.asarray(hint, np.float64)
    r = _band_radius(_hint_band_width(quad), passes)
    segs = np.concatenate([quad, np.roll(quad, -1, axis=0)], axis=1)  # (4, 4): p, q
    h, w = int(shape[0]), int(shape[1])
    counts = np.zeros(h, np.int64)
    spans = np.zeros((h, 4, 2), np.int64)
    _band_spans(segs, float(r), h, w, spans, counts)
    out = np.empty(int(counts.sum()), np.int64)
    _band_fill(spans, w, out)
    return out


@numba.njit(cache=True, nogil=True)
def _band_spans(segs, r, h, w, spans, counts):  # pragma: no cover - compiled
    # per row y and side: the columns [a, b) within r of the side's line (pixel centres at
    # integers) and of its bounding box grown by r; the spans of a row merged, sorted
    for y in range(h):
        m = 0
        for s in range(segs.shape[0]):
            px, py, qx, qy = segs[s, 0], segs[s, 1], segs[s, 2], segs[s, 3]
            if y < min(py, qy) - r or y > max(py, qy) + r:
                continue
            dx, dy = qx - px, qy - py
            ln = np.sqrt(dx * dx + dy * dy)
            if ln == 0.0:
                continue
            nx, ny = -dy / ln, dx / ln  # unit normal: the distance of (x, y) is |nx·(x−px) + ny·(y−py)|
            lo, hi = min(px, qx) - r, max(px, qx) + r
            c = ny * (y - py)
            if abs(nx) > 1e-9:
                x_a = px + (-r - c) / nx
                x_b = px + (r - c) / nx
                if x_a > x_b:
                    x_a, x_b = x_b, x_a
                lo, hi = max(lo, x_a), min(hi, x_b)
            elif abs(c) > r:
                continue
            a = max(int(np.floor(lo)), 0)
            b = min(int(np.ceil(hi)) + 1, w)
            if b > a:
                spans[y, m, 0], spans[y, m, 1] = a, b
                m += 1
        # sort the row's spans by start (at most four) and merge overlapping ones
        for i in range(1, m):
            j = i
            while j > 0 and spans[y, j - 1, 0] > spans[y, j, 0]:
                t0, t1 = spans[y, j - 1, 0], spans[y, j - 1, 1]
                spans[y, j - 1, 0], spans[y, j - 1, 1] = spans[y, j, 0], spans[y, j, 1]
                spans[y, j, 0], spans[y, j, 1] = t0, t1
                j -= 1
        k = 0
        for i in range(m):
            if k > 0 and spans[y, i, 0] <= spans[y, k - 1, 1]:
                spans[y, k - 1, 1] = max(spans[y, k - 1, 1], spans[y, i, 1])
            else:
                spans[y, k, 0], spans[y, k, 1] = spans[y, i, 0], spans[y, i, 1]
                k += 1
        for i in range(k, 4):
            spans[y, i, 0], spans[y, i, 1] = 0, 0
        n = 0
        for i in range(k):
            n += spans[y, i, 1] - spans[y, i, 0]
        counts[y] = n


@numba.njit(cache=True, nogil=True)
def _band_fill(spans, w, out):  # pragma: no cover - compiled
    k = 0
    for y in range(spans.shape[0]):
        for i in range(spans.shape[1]):
            for x in range(spans[y, i, 0], spans[y, i, 1]):
                out[k] = y * w + x
                k += 1


def detect_border(
    gray: NDArray[np.uint8],
    layout: BoardLayout,
    K: NDArray[np.float64],
    *,
    label: str = "frame",
    response: str | None = "srgb",
    allow_ambiguous: bool = False,
    hint: NDArray | None = None,
    band_only: bool = False,
    passes: int = 2,
) -> BorderDetection:
    """Find the border's outer corners in an undistorted 8-bit gray frame and orient them by the dot.

    ``response`` (the camera's tone curve) linearises the intensity profiles, so the sub-pixel
    50 % crossings are unbiased for a blurred edge. ``hint``: the oriented corners (4, 2) expected
    to within a few pixels (a neighbouring frame's, moved by the arm's rotation): the coarse
    search, the Hough transform and the dot are skipped (each side of the hint is refined by two
    sub-pixel passes, the first standing for the Hough line: within 0.01 px of it on 720p frames),
    and the corners keep the hint's order; ``passes`` 1: one pass per side (a hint within the
    profiles' reach of the edge, such as a neighbouring frame's: the edge's crossings lie on it
    whatever the profiles' direction). ``band_only`` (with ``hint``): only the pixels of
    ``gray`` that :func:`hint_band` lists are defined; :class:`BeyondBand` is raised where the
    refinement would read others (the caller then gives the whole image)."""
    if hint is not None:
        quad = np.asarray(hint, np.float64)
        if band_only and not _inside(quad, gray.shape, 0.0):
            raise BeyondBand("the hint's corners leave the image")
    else:
        quad = _coarse_quad(gray)
        if quad is None:
            raise BtfscanError(f"{label}: the white border could not be found (no bright quadrilateral)")
        quad = _clockwise(quad)
    side = np.min(np.hypot(*(np.roll(quad, -1, axis=0) - quad).T))
    if side < 20:
        raise BtfscanError(f"{label}: the white border could not be found (quadrilateral of {side:.0f} px)")
    edges = None if hint is not None else cv2.Canny(cv2.GaussianBlur(gray, (3, 3), 0), 40, 120)
    band = max(3.0, 0.015 * side)
    if response:
        from btfscan.process._photometric import linearize

        g = linearize(gray, response, scale=255.0)
    else:  # the values as they are (a float32 image: not copied)
        g = gray if gray.dtype == np.float32 else gray.astype(np.float32)
    lines = []
    for i in range(4):
        p, q = quad[i], quad[(i + 1) % 4]
        if edges is not None:
            ln = _hough_side(edges, p, q, band)
        else:  # the hint's side is within a few pixels: a first sub-pixel pass stands for the Hough line
            ln = _subpixel_side(g, _line_through(p, q), p, q, quad.mean(axis=0), half=band + 2.0)
            if passes < 2:
                lines.append(ln)
                continue
            if band_only and _profile_reach(ln, p, q, band + 2.0) > _band_radius(band) - 1.5:
                raise BeyondBand("the first pass moved the side beyond the band")
        ln = _subpixel_side(g, ln, p, q, quad.mean(axis=0), half=band + 2.0)
        lines.append(ln)
    lines = np.array(lines)
    corners = np.array([_intersect(lines[i - 1], lines[i]) for i in range(4)])
    if not np.all(np.isfinite(corners)):
        raise BtfscanError(f"{label}: the border lines do not intersect in four corners")
    if hint is not None:
        if np.max(np.hypot(*(corners - quad).T)) > band:
            raise BtfscanError(f"{label}: the border is not where the neighbouring frame predicts it")
        return BorderDetection(corners, lines, 0, float("nan"), None)
    # orientation by the dot: try the four cyclic assignments
    obj = layout.outer_corners()[:, :2]
    samples = []
    for r in range(4):
        img = np.roll(corners, -r, axis=0)
        H = cv2.getPerspectiveTransform(obj.astype(np.float32), img.astype(np.float32))
        d = np.array(layout.dot_xy_mm)
        rad = layout.dot_radius_mm
        ring = np.array([[d[0] + rr * rad * np.cos(a), d[1] + rr * rad * np.sin(a)]
                         for rr in (1.6, 2.2) for a in np.linspace(0, 2 * np.pi, 16, endpoint=False)])
        cheb = np.max(np.abs(ring), axis=1)
        dcheb = float(np.max(np.abs(d)))
        ring = ring[(cheb > max(layout.outer_half + 0.4, dcheb - 0.5 * rad))
                    & (cheb < layout.outer_half + layout.black_mm - 0.4)]
        inner = np.array([[d[0] + 0.4 * rad * np.cos(a), d[1] + 0.4 * rad * np.sin(a)]
                          for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)] + [d.tolist()])
        samples.append((len(inner), cv2.perspectiveTransform(np.vstack([inner, ring])[None].astype(np.float64),
                                                             H)[0]))
    gf, off = _blurred_window(gray, np.concatenate([p for _, p in samples]), sigma=1.0)
    scores = []
    for n_inner, pts in samples:
        v = ndimage.map_coordinates(gf, [pts[:, 1] - off[1], pts[:, 0] - off[0]], order=1, mode="nearest")
        scores.append(np.nanmean(v[:n_inner]) - np.nanmean(v[n_inner:]))
    scores = np.nan_to_num(np.array(scores), nan=-1e9)
    if _DEBUG:
        print("dot scores", scores)
    r = int(np.argmax(scores))
    srt = np.sort(scores)
    if srt[-1] < 15.0:
        raise BtfscanError(f"{label}: the orientation dot was not found next to the border (contrast {srt[-1]:.0f})")
    alternative = None
    if srt[-2] > 0.5 * srt[-1] and allow_ambiguous:
        alternative = np.roll(corners, -int(np.argsort(scores)[-2]), axis=0)
    elif srt[-2] > 0.5 * srt[-1]:
        raise BtfscanError(f"{label}: the orientation is ambiguous (two sides look like the dot: "
                           f"contrast {srt[-1]:.0f} and {srt[-2]:.0f})")
    corners = np.roll(corners, -r, axis=0)
    lines = np.roll(lines, -r, axis=0)
    return BorderDetection(corners, lines, r, float(srt[-1] - srt[-2]), alternative)


# --------------------------------------------------------------------------------------------
# pose, directions


def solve_pose(corners_px: NDArray, layout: BoardLayout, K: NDArray) -> tuple[NDArray, NDArray]:
    """Camera pose (rvec, tvec) from the undistorted outer corners (planar IPPE + LM refinement)."""
    obj = layout.outer_corners().astype(np.float64)
    img = np.asarray(corners_px, np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise BtfscanError("solvePnP failed for the border corners")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
    return rvec.ravel(), tvec.ravel()


def camera_centre(rvec: NDArray, tvec: NDArray) -> NDArray:
    """Camera centre in the sample frame (mm)."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
    return -R.T @ np.asarray(tvec, np.float64)


# --------------------------------------------------------------------------------------------
# warping onto the sample plane


@dataclass(frozen=True)
class SamplePlane:
    """z = −height_mm + tilt_x·x + tilt_y·y in the sample frame (mm)."""

    height_mm: float = 0.0
    tilt_x: float = 0.0
    tilt_y: float = 0.0

    def z(self, x, y):
        return -self.height_mm + self.tilt_x * x + self.tilt_y * y

    def to_dict(self) -> dict:
        return asdict(self)


def _project(pts: NDArray, rvec, tvec, K, dist) -> NDArray:
    img, _ = cv2.projectPoints(pts.reshape(-1, 3), np.asarray(rvec, np.float64), np.asarray(tvec, np.float64), K,
                               None if dist is None else np.asarray(dist, np.float64))
    return img.reshape(pts.shape[:-1] + (2,))


#: Texel spacing of the lattice projected exactly by :func:`projection_map`; the map between its
#: nodes is bicubic (the projection is smooth: under 1e-3 px from the exact map, see its test).
PROJECTION_LATTICE = 10


def projection_map(rvec, tvec, K, dist, *, size, pitch_mm, origin_mm=(0.0, 0.0), plane=SamplePlane(),
                   exact: bool = False, planes: bool = False):
    """Raw-frame pixel coordinates (H, W, 2) float32 of each output texel on the sample plane.

    Large maps project a lattice of every :data:`PROJECTION_LATTICE`-th texel (and the last) and
    interpolate it bicubically, 30× faster than projecting every texel; ``exact`` projects all.
    ``planes``: the map as two (H, W) arrays, x and y (the same values, without interleaving
    them; :func:`cv2.remap` takes them as they are)."""
    h, w = (size, size) if np.isscalar(size) else size
    step = PROJECTION_LATTICE
    if exact or min(h, w) < 4 * step:
        x, y = texel_grid_mm(size, pitch_mm, origin_mm)
        pm = _project(np.stack([x, y, plane.z(x, y)], axis=-1), rvec, tvec, K, dist).astype(np.float32)
        return (np.ascontiguousarray(pm[..., 0]), np.ascontiguousarray(pm[..., 1])) if planes else pm
    rows, cols = lattice_nodes(h, step), lattice_nodes(w, step)
    x = origin_mm[0] + (cols + 0.5 - w / 2) * pitch_mm
    y = origin_mm[1] + (h / 2 - rows - 0.5) * pitch_mm
    xx, yy = np.meshgrid(x, y)
    node = _project(np.stack([xx, yy, plane.z(xx, yy)], axis=-1), rvec, tvec, K, dist)
    if planes:
        m = _lattice_product(node, rows, cols, (h, w))  # (H, 2, W) float64
        return m[:, 0, :].astype(np.float32), m[:, 1, :].astype(np.float32)
    return from_lattice(node, rows, cols, (h, w))


def lattice_nodes(n: int, step: int = PROJECTION_LATTICE) -> NDArray[np.int64]:
    """Every ``step``-th index of ``n`` and the last: the nodes of a smooth map's lattice (every
    index for short axes)."""
    if n < 4 * step:
        return np.arange(n)
    return np.unique(np.append(np.arange(0, n, step), n - 1))


def from_lattice(node: NDArray, rows: NDArray, cols: NDArray, shape: tuple[int, int]) -> NDArray[np.float32]:
    """A smooth map (H, W[, C]) float32 from its values (len(rows), len(cols)[, C]) at lattice
    nodes, by bicubic spline interpolation (the interpolating tensor-product spline of
    ``scipy.interpolate.RectBivariateSpline``)."""
    node = np.asarray(node, np.float64)
    if min(len(rows), len(cols)) < 2:  # a single row or column: the nodes are every texel
        return node.astype(np.float32).reshape(tuple(shape) + node.shape[2:])
    out = _lattice_product(node, rows, cols, shape)  # (H, C, W)
    if out.shape[1] == 1:
        return out.reshape(tuple(shape) + node.shape[2:]).astype(np.float32)
    return out.transpose(0, 2, 1).astype(np.float32, order="C").reshape(tuple(shape) + node.shape[2:])


def _lattice_product(node: NDArray[np.float64], rows: NDArray, cols: NDArray,
                     shape: tuple[int, int]) -> NDArray[np.float64]:
    """:func:`from_lattice`'s interpolant (H, C, W) float64, channels before columns (a lattice
    of at least two rows and columns)."""
    # the interpolant is linear in the node values and separable: two small matrix products
    # with the axes' cardinal splines (computed once per lattice), which also release the GIL
    A_r = _cardinal_splines(tuple(np.asarray(rows, np.int64).tolist()), int(shape[0]))
    A_c = _cardinal_splines(tuple(np.asarray(cols, np.int64).tolist()), int(shape[1]))
    nr, nc = node.shape[:2]
    c = int(np.prod(node.shape[2:], dtype=np.int64))
    h, w = int(shape[0]), int(shape[1])
    # rows first: (H, nc·C); then the columns of every (row, channel) in one product
    t = (A_r @ node.reshape(nr, nc * c)).reshape(h, nc, c).transpose(0, 2, 1).reshape(h * c, nc)
    return (t @ A_c.T).reshape(h, c, w)


@functools.lru_cache(maxsize=16)
def _cardinal_splines(nodes: tuple[int, ...], n: int) -> NDArray[np.float64]:
    """(n, len(nodes)): column i is the interpolating spline (cubic, not-a-knot — FITPACK's knots
    for s = 0 — or of degree len(nodes) − 1 when fewer nodes) through the unit vector e_i at
    ``nodes``, evaluated at 0 … n−1."""
    from scipy.interpolate import make_interp_spline

    x = np.asarray(nodes, np.float64)
    A = make_interp_spline(x, np.eye(len(x)), k=min(3, len(x) - 1))(np.arange(n))
    A.setflags(write=False)
    return A


def warp(image: NDArray, pmap: NDArray, *, interpolation: int = cv2.INTER_LINEAR) -> NDArray:
    """Sample ``image`` at ``pmap`` (from :func:`projection_map`)."""
    pmap = np.asarray(pmap, np.float32)
    if pmap.flags.c_contiguous:  # one two-channel map (the same samples as the two planes)
        return cv2.remap(image, pmap, None, interpolation, borderMode=cv2.BORDER_REFLECT)
    return cv2.remap(image, pmap[..., 0], pmap[..., 1], interpolation, borderMode=cv2.BORDER_REFLECT)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _project_planes(A, r3, z, dc, cam, out):  # pragma: no cover - compiled
    """OpenCV's projection (k1 k2 p1 p2 k3) of the points A[f, p] + z[p]·r3[f] (camera frame)
    of every frame f into ``out[f, p]`` (pixels): the plane fit's maps, all frames at once."""
    k1, k2, p1, p2, k3 = dc[0], dc[1], dc[2], dc[3], dc[4]
    fx, fy, cx, cy, skew = cam[0], cam[1], cam[2], cam[3], cam[4]
    for f in range(A.shape[0]):
        for p in range(A.shape[1]):
            X = A[f, p, 0] + z[p] * r3[f, 0]
            Y = A[f, p, 1] + z[p] * r3[f, 1]
            Z = A[f, p, 2] + z[p] * r3[f, 2]
            xn, yn = X / Z, Y / Z
            r2 = xn * xn + yn * yn
            rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = xn * rad + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
            yd = yn * rad + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
            out[f, p, 0] = fx * xd + skew * yd + cx
            out[f, p, 1] = fy * yd + cy


def pca_residual(stack: NDArray, k: int) -> float:
    """Fraction of the energy of the normalised stack (n, P) not captured by ``k`` components.

    >>> rng = np.random.default_rng(0); b = rng.random((2, 50))
    >>> round(pca_residual(rng.random((8, 2)) @ b, 2), 6)
    0.0
    """
    X = np.asarray(stack, np.float64)
    X = X - X.mean(axis=1, keepdims=True)
    X /= np.linalg.norm(X, axis=1, keepdims=True) + 1e-12
    G = X @ X.T
    ev = np.sort(np.linalg.eigvalsh(G))[::-1]
    ev = np.clip(ev, 0, None)
    return float(ev[k:].sum() / max(ev.sum(), 1e-12))


@dataclass
class PlaneFit:
    plane: SamplePlane
    residual: float
    residual_at_zero: float
    evaluations: int
    constrained: bool = True  # False: the stack did not constrain the height, the prior height was kept
    tilt_fitted: bool = True  # the tilt was fitted (at the prior height when not constrained)


def fit_sample_plane(
    frames: list[NDArray],
    poses: list[tuple[NDArray, NDArray]],
    K: NDArray,
    dist: NDArray | None,
    *,
    extent_mm: float,
    size: int = 96,
    k: int = 3,
    height_range: tuple[float, float] = (0.0, 1.0),
    tilt_max: float = 0.05,
    x0: SamplePlane | None = None,
    min_gain: float = 0.05,
    workers: int = 1,
) -> PlaneFit:
    """Fit height and tilt of the sample plane by the PCA-compression criterion (ACCV 2012).

    ``frames`` are gray float32 raw frames (already low-pass filtered by the caller if the fit's
    pitch ``extent_mm/size`` is much coarser than the frames' pixels); ``poses`` their (rvec, tvec).
    A grid search over the height at zero tilt is followed by Nelder–Mead over (height, tilt_x, tilt_y),
    both within ``height_range`` and ±``tilt_max``. When the best residual is not at least
    ``min_gain`` (relative) below the residual of the border plane, the stack carries no
    alignment information (an untextured sample) and the prior ``x0`` is returned instead.
    ``workers``: threads that build each evaluation's stack (parts of the frames each; the result
    does not depend on it).
    """
    pitch = extent_mm / size
    x, y = texel_grid_mm(size, pitch)
    rs = [np.asarray(r, np.float64) for r, _ in poses]
    ts = [np.asarray(t, np.float64) for _, t in poses]
    dist_arr = None if dist is None else np.asarray(dist, np.float64)

    # camera coordinates of the grid at z = 0 and the camera's z axis per frame: a plane's points
    # are A + z·r3, projected with OpenCV's model (k1 k2 p1 p2 k3) for all frames at once
    Rs = np.stack([cv2.Rodrigues(r)[0] for r in rs]) if rs else np.zeros((0, 3, 3))
    g0 = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=-1)
    A = np.einsum("fij,pj->fpi", Rs, g0) + np.stack(ts).reshape(-1, 1, 3) if rs else np.zeros((0, g0.shape[0], 3))
    r3 = Rs[:, :, 2]
    dc = np.zeros(5) if dist_arr is None else dist_arr.ravel()
    vector_ok = dc.size <= 5 or not np.any(dc[5:])
    dc = np.r_[dc, np.zeros(5)][:5]
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], 0.0  # OpenCV's projection ignores K's skew

    cam = np.array([fx, fy, cx, cy, skew], np.float64)

    def stack_part(z: NDArray, f0: int, f1: int, out: NDArray) -> None:
        """Rows f0..f1 of the stack of the plane at heights ``z`` (frames are independent: the
        parts run on threads, the compiled projection and OpenCV's remap release the GIL)."""
        if vector_ok:
            maps = np.empty((f1 - f0, A.shape[1], 2), np.float32)
            _project_planes(A[f0:f1], r3[f0:f1], np.ascontiguousarray(z.ravel(), np.float64), dc, cam, maps)
        else:
            pts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
            maps = [cv2.projectPoints(pts, r, t, K, dist_arr)[0].astype(np.float32)
                    for r, t in zip(rs[f0:f1], ts[f0:f1])]
        for i in range(f0, f1):
            m = maps[i - f0].reshape(size, size, 2)
            out[i] = cv2.remap(frames[i], m[..., 0], m[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT).ravel()

    parts = np.linspace(0, len(frames), max(1, min(int(workers), len(frames))) + 1).astype(int)
    pool = ThreadPoolExecutor(len(parts) - 1, thread_name_prefix="btfscan-plane") if len(parts) > 2 else None

    def stack_for(p: NDArray) -> NDArray:
        z = -p[0] + p[1] * x + p[2] * y
        out = np.empty((len(frames), size * size), np.float32)
        if pool is None:
            stack_part(z, 0, len(frames), out)
        else:
            for job in [pool.submit(stack_part, z, int(a), int(b), out) for a, b in zip(parts[:-1], parts[1:])]:
                job.result()
        return out

    def cost(p: NDArray) -> float:
        if abs(p[1]) > tilt_max or abs(p[2]) > tilt_max or not (height_range[0] <= p[0] <= height_range[1]):
            return 1.0 + abs(p[1]) + abs(p[2]) + abs(p[0])
        return pca_residual(stack_for(p), k)

    try:
        return _fit_plane(cost, pitch, height_range, x0, min_gain)
    finally:
        if pool is not None:
            pool.shutdown()


def _fit_plane(residual, pitch: float, height_range: tuple[float, float], x0: SamplePlane | None,
               min_gain: float) -> PlaneFit:
    """:func:`fit_sample_plane`'s search on its ``residual`` (height, tilt_x, tilt_y) -> float."""
    n_eval = [0]

    def cost(p: NDArray) -> float:
        n_eval[0] += 1
        return residual(p)

    start = x0 or SamplePlane()
    hs = np.arange(height_range[0], height_range[1] + 1e-9, max(pitch / 4, 0.01))
    costs = [cost(np.array([h, start.tilt_x, start.tilt_y])) for h in hs]
    h0 = float(hs[int(np.argmin(costs))])
    res0 = cost(np.array([0.0, 0.0, 0.0]))
    simplex = np.array([[h0, 0, 0], [h0 + pitch / 3, 0, 0], [h0, 0.004, 0], [h0, 0, 0.004]], float)
    r = optimize.minimize(cost, simplex[0], method="Nelder-Mead",
                          options={"initial_simplex": simplex, "xatol": 1e-3, "fatol": 1e-7, "maxiter": 200})
    p = r.x
    best = float(r.fun)
    if res0 - best > min_gain * max(res0, 1e-12):
        return PlaneFit(SamplePlane(float(p[0]), float(p[1]), float(p[2])), best, res0, n_eval[0])
    # the height is not constrained: the stack aligns no better anywhere than on the border plane.
    # Either the sample is untextured (the residual is flat: keep the prior) or its relief aligns
    # best there (fabric04: the visible tops, not the mean plane, which the prior height stands
    # for): then the tilt of that best alignment is still seen and kept, at the prior height
    prior = x0 or SamplePlane()
    c_prior = float(cost(np.array([prior.height_mm, prior.tilt_x, prior.tilt_y])))
    if c_prior - best > min_gain * max(c_prior, 1e-12):
        tilted = SamplePlane(prior.height_mm, float(p[1]), float(p[2]))
        return PlaneFit(tilted, float(cost(np.array([tilted.height_mm, tilted.tilt_x, tilted.tilt_y]))), res0,
                        n_eval[0], constrained=False)
    return PlaneFit(prior, c_prior, res0, n_eval[0], constrained=False, tilt_fitted=False)

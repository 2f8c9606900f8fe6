"""Seamless tiles of a BTF: one cut shared by every image (paper §IV-C).

The paper cuts "the smallest possible repetitive tiles found near the sample's
image center" so that a BTF repeated over a surface shows no seams (paper §IV-C,
"Entire BTF Space Reconstruction"; seams are one of the weaknesses it lists in
§V). Here the cut is found and made seamless once, on a compact feature stack
of the whole image set, and then applied to every image alike:

1. features (:func:`feature_stack`): one streaming pass over the images, chunk
   by chunk; each image is divided by its mean (direction-dependent gains drop
   out), and the pass keeps the mean normalised image and a few random
   projections of the deviations from it (a randomized range finder: they span
   the leading principal images of the set);
2. period (:func:`find_period`): the mean squared difference of the features
   under a shift along each axis, normalised so that an unrelated shift reads
   about 1; the first clear minimum is the period, refined to a fraction of a
   texel by a parabola;
3. origin (:func:`find_tile`): near the centre, the position of an integer
   tile of that size whose wrap-around bands differ least from the data one
   period further on;
4. seams: the tile's left band switches from the data one period to the right
   (which continues the tile's last column) to the tile's own data along the
   minimum-error path found by dynamic programming (image quilting, Efros &
   Freeman 2001), and likewise for the top band; ``method="blend"`` cross-fades
   the two instead and ``method="cut"`` keeps the plain cut. Every method is a
   map from tile texels to (weighted) source texels, shared by all images;
5. seam energy (:func:`seam_energy`): the mean squared step across the
   wrap-around edges against the same between neighbours inside the tile (1 for
   a tile that wraps like its interior), measured on every image before (plain
   cut) and after.

Texel rows and columns follow the store (``docs/conventions.md``, "Image sets");
origins and sizes are given as (row, column) and (height, width).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm import tqdm

from btfscan._errors import BtfscanError

METHODS = ("seam", "blend", "cut")
_EPS = 1e-12


# --- features -----------------------------------------------------------------------------------------------
def feature_stack(
    images: Any,
    *,
    components: int = 6,
    seed: int = 0,
    chunk: int | None = None,
    progress: bool = False,
) -> NDArray[np.float32]:
    """A compact feature stack (C, H, W) of an image set, for finding one cut shared by all images.

    ``images`` is an (N, H, W, 3) array or array-like that can be sliced along N
    (a zarr array, e.g. ``open_imageset(path).images``); it is read in chunks of
    ``chunk`` images (default: the store's chunk along N, at most about 64 MB of
    float32 at a time), so memory stays at a
    chunk plus ``3 (components + 1)`` float64 images. Each image is divided by
    its mean over texels and channels; the features are the mean normalised
    image and ``components`` Gaussian random projections of the deviations from
    it, scaled by 1/√N (paper §IV-C: one tile for the whole BTF).

    >>> rng = np.random.default_rng(1)
    >>> pattern = rng.random((6, 5, 3))
    >>> imgs = np.tile(pattern, (4, 3, 1))[None] * np.array([1.0, 2.0, 0.5])[:, None, None, None]
    >>> f = feature_stack(imgs, components=2)
    >>> f.shape, bool(np.allclose(f[:3], np.moveaxis(np.tile(pattern, (4, 3, 1)), -1, 0) / pattern.mean(), atol=1e-5))
    ((9, 24, 15), True)
    """
    shape = tuple(int(s) for s in images.shape)
    if len(shape) != 4 or shape[-1] != 3:
        raise BtfscanError(f"images: expected an (N, H, W, 3) image set, got shape {shape}")
    n, h, w, _ = shape
    if n < 1 or h < 2 or w < 2:
        raise BtfscanError(f"images: expected at least one image of at least 2×2 texels, got shape {shape}")
    k = int(components)
    if k < 0:
        raise BtfscanError(f"components must be >= 0, got {components}")
    if chunk is None:  # the store's chunk along N, at most ~64 MB of float32 a read
        chunks = getattr(images, "chunks", None)
        chunk = min(int(chunks[0]) if chunks else 81, max(1, (16 << 20) // (h * w * 3)))
    chunk = max(1, int(chunk))
    omega = np.random.default_rng(seed).standard_normal((n, k))
    total = np.zeros((h * w * 3,), np.float64)
    proj = np.zeros((k, h * w * 3), np.float64)
    for n0 in tqdm(range(0, n, chunk), desc="tile: features", unit="chunk", disable=None if progress else True):
        x = np.asarray(images[n0 : n0 + chunk], dtype=np.float32).reshape(-1, h * w * 3)
        m = x.mean(axis=1, dtype=np.float64)
        floor = max(float(np.abs(m).max()) * 1e-3, 1e-6)
        x = x / np.maximum(m, floor).astype(np.float32)[:, None]
        total += x.sum(axis=0, dtype=np.float64)
        if k:
            proj += omega[n0 : n0 + len(x)].T.astype(np.float32) @ x
    mean = total / n
    proj -= omega.sum(axis=0)[:, None] * mean[None, :]  # projections of the deviations from the mean
    feats = np.concatenate([mean[None], proj / np.sqrt(n)], axis=0).reshape(k + 1, h, w, 3)
    return np.ascontiguousarray(np.moveaxis(feats, -1, 1).reshape(3 * (k + 1), h, w)).astype(np.float32)


# --- period -------------------------------------------------------------------------------------------------
def shift_difference(features: ArrayLike, *, axis: int, max_shift: int) -> NDArray[np.float64]:
    """Normalised mean squared difference d(τ) of ``features`` (C, H, W) under a shift τ along ``axis``.

    ``axis`` is 0 for rows (a shift down) and 1 for columns (a shift right);
    ``d[τ]`` for τ = 0 .. ``max_shift``, divided by twice the features' variance
    so that a shift to unrelated content reads about 1 and an exact period 0.
    """
    f = np.asarray(features, dtype=np.float32)
    if f.ndim == 2:
        f = f[None]
    ax = {0: 1, 1: 2}.get(int(axis))
    if ax is None:
        raise BtfscanError(f"axis must be 0 (rows) or 1 (columns), got {axis}")
    length = f.shape[ax]
    max_shift = min(int(max_shift), length - 1)
    f = f - f.mean(axis=(1, 2), keepdims=True)
    var = float(np.mean(f.astype(np.float64) ** 2))
    d = np.zeros(max_shift + 1, np.float64)
    for tau in range(1, max_shift + 1):
        a = f[:, tau:] if ax == 1 else f[:, :, tau:]
        b = f[:, :-tau] if ax == 1 else f[:, :, :-tau]
        d[tau] = float(np.mean(np.square(a - b, dtype=np.float32), dtype=np.float64))
    return d / max(2.0 * var, _EPS)


def _refine(d: NDArray[np.float64], tau: int) -> float:
    """A minimum of ``d`` at integer ``tau`` refined by a parabola through its neighbours."""
    if d[tau] <= 1e-9 or tau + 1 >= len(d):
        return float(tau)
    a, b, c = d[tau - 1], d[tau], d[tau + 1]
    den = a - 2 * b + c
    off = 0.5 * (a - c) / den if den > _EPS else 0.0
    return float(tau + np.clip(off, -0.5, 0.5))


def _period_analysis(
    f: NDArray[np.float32], axis: int, min_period: int, max_period: int | None, threshold: float
) -> tuple[float | None, NDArray[np.float64], float]:
    """(fundamental period or None, shift difference d, best d) along ``axis``."""
    length = f.shape[1 + int(axis)]
    if max_period is None:
        max_period = 2 * length // 3
    max_period = min(int(max_period), length - 2)
    min_period = max(2, int(min_period))
    if max_period < min_period:
        return None, np.zeros(1), 1.0
    d = shift_difference(f, axis=axis, max_shift=max_period + 1)
    cand = np.arange(min_period, max_period + 1)
    best = float(d[cand].min())
    if not best < threshold:
        return None, d, best
    loose = best + 0.3 * (1.0 - best)
    local = [int(t) for t in cand if d[t] <= loose and d[t] <= d[t - 1] and d[t] <= d[t + 1]]
    tau0 = local[0] if local else int(cand[np.argmin(d[cand])])
    p0 = _refine(d, tau0)
    # the best multiple of the fundamental pins it down more precisely (a period of 7.25 texels
    # repeats exactly after 29)
    tau_b = int(cand[np.argmin(d[cand])])
    m = int(round(tau_b / p0))
    if m >= 1 and abs(tau_b / p0 - m) < 0.2:
        return _refine(d, tau_b) / m, d, best
    return p0, d, best


def find_period(
    features: ArrayLike,
    *,
    axis: int,
    min_period: int = 4,
    max_period: int | None = None,
    threshold: float = 0.3,
) -> float | None:
    """The smallest period (texels, fractional) of ``features`` (C, H, W) along ``axis``, or None.

    The period is the first local minimum τ ≥ ``min_period`` of the normalised
    shift difference (:func:`shift_difference`) that lies within 30 % of the
    way from the best minimum to 1 (so a slightly better multiple of the period
    does not win over the period itself), refined by a parabola through its
    neighbours and, when the best minimum is a multiple of it, by that multiple.
    None when no shift up to ``max_period`` (default: two thirds of the extent) brings
    the difference below ``threshold``: the texture does not repeat within the
    sample.

    >>> x = np.arange(60)
    >>> stripes = np.sin(2 * np.pi * x / 12.5)[None, None, :] * np.ones((1, 8, 1))
    >>> noise = np.random.default_rng(0).random((1, 40, 40))
    >>> round(find_period(stripes, axis=1), 2), find_period(noise, axis=0)
    (12.5, None)
    """
    f = np.asarray(features, dtype=np.float32)
    if f.ndim == 2:
        f = f[None]
    return _period_analysis(f, axis, min_period, max_period, threshold)[0]


def _tile_side(d: NDArray[np.float64], p: float, best: float, limit: int) -> int:
    """The smallest whole multiple of the period ``p`` whose integer rounding wraps nearly as well as the best."""
    accept = best + 0.1 * (1.0 - best)
    m = 1
    while round(m * p) <= min(limit, len(d) - 1):
        if d[int(round(m * p))] <= accept:
            return int(round(m * p))
        m += 1
    return int(round(p))


# --- the tile -----------------------------------------------------------------------------------------------
@dataclass
class TilePlan:
    """A tile cut from an image set and how its texels are gathered from the source images.

    ``terms`` is a list of (rows, cols, weight) arrays of the tile's shape: tile
    texel (i, j) is Σ weight[i, j] · source[rows[i, j], cols[i, j]] (one term of
    weight 1 for ``seam`` and ``cut``, four for ``blend``), the same for every image.
    """

    origin: tuple[int, int]  # (row, col) of the tile's first texel in the source
    size: tuple[int, int]  # (height, width)
    period: tuple[float | None, float | None]  # (rows, cols) repeat of the tile in texels, None: not periodic
    method: str
    overlap: int
    terms: list[tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float32]]] = field(repr=False)
    seam_cost: dict[str, float] = field(default_factory=dict)
    fundamental: tuple[float | None, float | None] = (None, None)  # smallest period found (texels)

    @property
    def bounds(self) -> tuple[slice, slice]:
        """The smallest source window (rows, cols) that holds every texel the tile reads."""
        r = np.concatenate([t[0].ravel() for t in self.terms])
        c = np.concatenate([t[1].ravel() for t in self.terms])
        return slice(int(r.min()), int(r.max()) + 1), slice(int(c.min()), int(c.max()) + 1)

    def apply(self, images: ArrayLike, *, offset: tuple[int, int] = (0, 0)) -> NDArray[np.float32]:
        """The tile of every image of ``images`` (N, H, W, 3) or (H, W, 3), as float32.

        ``offset`` is the source position of ``images[..., 0, 0, :]`` when only a
        window of the source is passed (e.g. :attr:`bounds`).
        """
        x = np.asarray(images, dtype=np.float32)
        single = x.ndim == 3
        if single:
            x = x[None]
        out = np.zeros((x.shape[0], *self.size, x.shape[-1]), np.float32)
        for rows, cols, wgt in self.terms:
            g = x[:, rows - offset[0], cols - offset[1], :]
            out += g if np.all(wgt == 1) else g * wgt[None, :, :, None]
        return out[0] if single else out

    def to_attrs(self) -> dict[str, Any]:
        return {
            "origin": [int(self.origin[0]), int(self.origin[1])],
            "size": [int(self.size[0]), int(self.size[1])],
            "period_texels": [None if p is None else round(float(p), 4) for p in self.period],
            "fundamental_period_texels": [None if p is None else round(float(p), 4) for p in self.fundamental],
            "seam_method": self.method,
            "seam_band": int(self.overlap),
            "seam_cost": {k: float(v) for k, v in self.seam_cost.items()},
        }


def _dp_seam(cost: NDArray[np.float64]) -> NDArray[np.int64]:
    """Minimum-cost path through ``cost`` (L, B): one index per line, moving at most 1 between lines."""
    n, b = cost.shape
    acc = cost.copy()
    back = np.zeros((n, b), np.int64)
    idx = np.arange(b)
    for i in range(1, n):
        prev = acc[i - 1]
        cand = np.stack([np.r_[np.inf, prev[:-1]], prev, np.r_[prev[1:], np.inf]])  # from j-1, j, j+1
        k = np.argmin(cand, axis=0)
        acc[i] += cand[k, idx]
        back[i] = idx + k - 1
    path = np.zeros(n, np.int64)
    path[-1] = int(np.argmin(acc[-1]))
    for i in range(n - 1, 0, -1):
        path[i - 1] = back[i, path[i]]
    return path


def _box_sums(e: NDArray[np.float64], bh: int, bw: int) -> NDArray[np.float64]:
    """Sums of ``e`` over every bh×bw window; result[r, c] is the window starting at (r, c)."""
    s = np.zeros((e.shape[0] + 1, e.shape[1] + 1))
    s[1:, 1:] = e.cumsum(0).cumsum(1)
    return s[bh:, bw:] - s[:-bh, bw:] - s[bh:, :-bw] + s[:-bh, :-bw]


def _parse_size(size: int | tuple[int, int] | None) -> tuple[int, int] | None:
    if size is None:
        return None
    if isinstance(size, (int, np.integer)):
        size = (int(size), int(size))
    h, w = (int(v) for v in size)
    if h < 2 or w < 2:
        raise BtfscanError(f"size: a tile needs at least 2×2 texels, got {h}×{w}")
    return h, w


def find_tile(
    features: ArrayLike,
    *,
    size: int | tuple[int, int] | None = None,
    method: str = "seam",
    overlap: int | None = None,
    min_period: int = 4,
    max_period: int | None = None,
    origin: tuple[int, int] | None = None,
) -> TilePlan:
    """Plan the smallest repetitive tile near the centre of ``features`` (C, H, W) (paper §IV-C).

    ``size`` (N or (height, width)) forces the tile's size; otherwise along each
    axis it is the smallest whole multiple of the period found (:func:`find_period`)
    that wraps at whole texels nearly as well as any shift (the period itself
    unless it is far from a whole number of texels), or the largest tile that
    fits when the texture does not repeat within the sample.
    ``overlap`` is the width of the wrap-around bands where the seam may run
    (default a quarter of the tile, 1–16 texels); ``method`` is ``seam``
    (minimum-error seams by dynamic programming), ``blend`` (linear cross-fade
    across the bands) or ``cut`` (the plain cut). The source must hold the tile,
    its band and one more texel each way: height ≥ tile height + overlap + 1.
    ``origin`` (row, col) forces the tile's first texel (e.g. the place that
    matches another set's tile, :func:`match_origin`) instead of the search near
    the centre.

    >>> rng = np.random.default_rng(0)
    >>> f = np.tile(rng.random((3, 9, 12)), (1, 5, 4))   # period 9 rows, 12 columns
    >>> plan = find_tile(f)
    >>> plan.size, plan.period, plan.seam_cost["after"] < 1e-12
    ((9, 12), (9.0, 12.0), True)
    """
    f = np.asarray(features, dtype=np.float32)
    if f.ndim == 2:
        f = f[None]
    if f.ndim != 3:
        raise BtfscanError(f"features: expected (C, H, W), got shape {f.shape}")
    if method not in METHODS:
        raise BtfscanError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    _, H, W = f.shape
    forced = _parse_size(size)
    period: tuple[float | None, float | None] = (None, None)
    fundamental: tuple[float | None, float | None] = (None, None)
    sides: list[int] = []
    if forced is None:
        found = [_period_analysis(f, ax, min_period, max_period, 0.3) for ax in (0, 1)]
        fundamental = (found[0][0], found[1][0])
        repeat: list[float | None] = []
        for (p, d, best), extent in zip(found, (H, W)):
            if p is None:  # no repetition within the sample: the largest tile that fits with its band
                o = overlap if overlap is not None else min(16, max(1, (extent * 4 // 5) // 4))
                sides.append(extent - o - 1)
                repeat.append(None)
            else:
                o = overlap if overlap is not None else int(np.clip(round(p) // 4, 1, 16))
                side = _tile_side(d, p, best, extent - o - 1)
                sides.append(side)
                # the repeat the tile stands for, refined to a fraction of a texel
                repeat.append(_refine(d, side) if side + 1 < len(d) else float(side))
        period = (repeat[0], repeat[1])

    th, tw = forced if forced is not None else (sides[0], sides[1])
    o = int(overlap) if overlap is not None else int(np.clip(min(th, tw) // 4, 1, 16))
    if method == "cut":
        o = max(o, 1)
    if o < 1 or o >= min(th, tw):
        raise BtfscanError(f"overlap: the seam band must be 1 .. {min(th, tw) - 1} texels for a "
                           f"{th}×{tw} tile, got {o}")
    if th + o + 1 > H or tw + o + 1 > W:
        raise BtfscanError(f"source: {H}×{W} texels cannot hold a {th}×{tw} tile with its {o}-texel seam band; "
                           f"expected at least {th + o + 1}×{tw + o + 1} (choose a smaller --size)")

    # wrap-around mismatch of every position: e_x[r, c] = |f(r, c + tw) - f(r, c)|², e_y alike
    e_x = np.sum(np.square(f[:, :, tw:] - f[:, :, :-tw], dtype=np.float32), axis=0, dtype=np.float64)
    e_y = np.sum(np.square(f[:, th:, :] - f[:, :-th, :], dtype=np.float32), axis=0, dtype=np.float64)
    # cost of origin (r, c): the column band [c, c + o] over rows [r, r + th + o], and the row band
    # [r, r + o] over columns [c, c + tw)
    nr, nc = H - th - o, W - tw - o  # valid origins 0 .. nr-1, 0 .. nc-1
    cx = _box_sums(e_x, th + o + 1, o + 1)[:nr, :nc]
    cy = _box_sums(e_y, o + 1, tw)[:nr, :nc]
    cost = cx + cy
    # near the centre: origins within one tile of the centred position
    r0c, c0c = (H - th - o) // 2, (W - tw - o) // 2
    rr, cc = np.mgrid[0:nr, 0:nc]
    near = (np.abs(rr - r0c) <= max(th // 2, 1)) & (np.abs(cc - c0c) <= max(tw // 2, 1))
    dist = np.hypot(rr - r0c, cc - c0c)
    key = np.where(near, cost + 1e-9 * float(cost.max() + 1.0) * dist, np.inf)
    r0, c0 = np.unravel_index(int(np.argmin(key)), key.shape)
    r0, c0 = int(r0), int(c0)
    if origin is not None:
        r0, c0 = (int(v) for v in origin)
        if not (0 <= r0 < nr and 0 <= c0 < nc):
            raise BtfscanError(f"origin: ({r0}, {c0}) leaves no room for the {th}×{tw} tile and its {o}-texel "
                               f"band in {H}×{W} texels; expected rows 0..{nr - 1}, columns 0..{nc - 1}")

    scale = float(f.shape[0]) * max(float(np.var(f)), _EPS)
    before = (float(e_x[r0:r0 + th, c0].sum()) + float(e_y[r0, c0:c0 + tw].sum())) / (scale * (th + tw))
    ii, jj = np.mgrid[0:th, 0:tw]
    if method == "cut":
        terms = [(r0 + ii, c0 + jj, np.ones((th, tw), np.float32))]
        return TilePlan((r0, c0), (th, tw), period, method, o, terms, {"before": before, "after": before},
                        fundamental)

    if method == "blend":
        a_c = np.clip((np.arange(tw) + 0.5) / o, 0, 1).astype(np.float32)  # weight of the tile's own data
        a_r = np.clip((np.arange(th) + 0.5) / o, 0, 1).astype(np.float32)
        terms = []
        for dr, wr in ((0, a_r), (th, 1 - a_r)):
            for dc, wc in ((0, a_c), (tw, 1 - a_c)):
                wgt = (wr[:, None] * wc[None, :]).astype(np.float32)
                if np.any(wgt > 0):  # texels of weight 0 read the tile's own data (stays in the source)
                    terms.append((r0 + ii + dr * (wgt > 0), c0 + jj + dc * (wgt > 0), wgt))
        return TilePlan((r0, c0), (th, tw), period, method, o, terms, {"before": before}, fundamental)

    # seam: columns first (rows r0 .. r0 + th + o), then rows on the column-seamed tile
    band_x = e_x[r0:r0 + th + o + 1, c0:c0 + o + 1]  # cost of switching at column p of each row
    px = _dp_seam(band_x)  # columns j < px[r] come from one period to the right
    rows1 = np.arange(th + o + 1)[:, None]
    jcol = np.arange(tw)[None, :]
    col1 = c0 + jcol + tw * (jcol < px[:, None])  # (th + o + 1, tw) source columns of each row
    # the column-seamed rows and their mismatch one period down
    t1 = f[:, r0 + rows1, col1]  # (C, th + o + 1, tw)
    e2 = np.sum(np.square(t1[:, th:th + o + 1] - t1[:, :o + 1], dtype=np.float32), axis=0, dtype=np.float64)
    qy = _dp_seam(np.ascontiguousarray(e2.T))  # per column: rows i < qy[j] come from one period down
    irow = ii + th * (ii < qy[None, :])
    rows = r0 + irow
    cols = np.take_along_axis(col1, irow, axis=0)
    after = (float(band_x[np.arange(th), px[:th]].sum()) + float(e2[qy, np.arange(tw)].sum())) / (scale * (th + tw))
    terms = [(rows.astype(np.int64), cols.astype(np.int64), np.ones((th, tw), np.float32))]
    return TilePlan((r0, c0), (th, tw), period, method, o, terms, {"before": before, "after": after}, fundamental)


def match_origin(
    features: ArrayLike, template: ArrayLike, *, margin: tuple[int, int] = (0, 0), near_centre: bool = True
) -> tuple[int, int]:
    """The (row, col) where ``template`` (C, h, w) best matches ``features`` (C, H, W).

    Both are standardised (zero mean, unit variance over all their values) and
    the position minimises the sum of squared differences, by FFT correlation.
    Use it to cut "similar tiles" from two image sets of one material (paper
    §V: the reference and the captured BTF) with the first features of both
    from :func:`feature_stack` (the mean normalised image, comparable between
    sets). ``margin`` (rows, cols) keeps that much room after the match (a
    tile's seam band: ``overlap + 1``). With ``near_centre`` the search keeps
    to positions within one template size of the centred one (a periodic
    texture matches once per period; the paper cuts tiles near the centre).

    >>> rng = np.random.default_rng(4)
    >>> f = rng.random((3, 40, 50))
    >>> match_origin(f, 2 * f[:, 11:27, 20:36] + 1)
    (11, 20)
    """
    from scipy.signal import fftconvolve

    f = np.asarray(features, np.float64)
    t = np.asarray(template, np.float64)
    if f.ndim == 2:
        f = f[None]
    if t.ndim == 2:
        t = t[None]
    if f.ndim != 3 or t.ndim != 3 or f.shape[0] != t.shape[0]:
        raise BtfscanError(f"template: expected (C, h, w) with the features' C = {f.shape[0]}, got {t.shape}")
    _, H, W = f.shape
    _, h, w = t.shape
    mr, mc = int(margin[0]), int(margin[1])
    if h + mr > H or w + mc > W:
        raise BtfscanError(f"template: {h}×{w} (+ {mr}×{mc} margin) does not fit in {H}×{W} texels")
    f = (f - f.mean()) / max(float(f.std()), _EPS)
    t = (t - t.mean()) / max(float(t.std()), _EPS)
    cross = sum(fftconvolve(f[c], t[c, ::-1, ::-1], mode="valid") for c in range(f.shape[0]))
    energy = _box_sums(np.sum(f * f, axis=0), h, w)
    ssd = energy - 2 * cross  # + Σ t² (constant)
    ssd = ssd[: H - h - mr + 1, : W - w - mc + 1]
    if near_centre:
        rr, cc = np.mgrid[0:ssd.shape[0], 0:ssd.shape[1]]
        rc, cc0 = (H - h - mr) // 2, (W - w - mc) // 2
        ssd = np.where((np.abs(rr - rc) <= h) & (np.abs(cc - cc0) <= w), ssd, np.inf)
    r, c = np.unravel_index(int(np.argmin(ssd)), ssd.shape)
    return int(r), int(c)


# --- seam energy --------------------------------------------------------------------------------------------
class SeamEnergy:
    """Accumulates the wrap-around and interior gradient energy of tile stacks (N, h, w, 3)."""

    def __init__(self) -> None:
        self._s = np.zeros(4, np.float64)  # wrap x, inside x, wrap y, inside y (sums)
        self._n = np.zeros(4, np.float64)

    def add(self, tiles: ArrayLike) -> None:
        t = np.asarray(tiles, dtype=np.float32)
        if t.ndim == 3:
            t = t[None]
        wx = t[:, :, 0] - t[:, :, -1]
        ix = t[:, :, 1:] - t[:, :, :-1]
        wy = t[:, 0] - t[:, -1]
        iy = t[:, 1:] - t[:, :-1]
        for k, d in enumerate((wx, ix, wy, iy)):
            self._s[k] += float(np.sum(np.square(d), dtype=np.float64))
            self._n[k] += d.size

    def result(self) -> dict[str, float]:
        m = self._s / np.maximum(self._n, 1)
        wrap, inside = m[0] + m[2], m[1] + m[3]
        return {
            "wrap_x": float(m[0]), "inside_x": float(m[1]), "ratio_x": float(m[0] / max(m[1], _EPS)),
            "wrap_y": float(m[2]), "inside_y": float(m[3]), "ratio_y": float(m[2] / max(m[3], _EPS)),
            "ratio": float(wrap / max(inside, _EPS)),
        }


def seam_energy(tiles: ArrayLike) -> dict[str, float]:
    """Gradient energy across a tile's wrap-around edges against the same inside it (paper §IV-C).

    ``tiles`` is (N, h, w, 3) or (h, w, 3). ``wrap_x`` is the mean squared step
    from the last column to the first (what a repeated tile shows at its
    vertical seams), ``inside_x`` the mean squared step between neighbouring
    columns inside the tile, likewise for rows; ``ratio`` is total wrap over
    total inside energy: about 1 for a tile that wraps like its interior, well
    above 1 for a visible seam.

    >>> triangle = np.abs(np.arange(16.0) - 8)          # every step ±1, the wrap too
    >>> ramp = np.arange(16.0)                           # steps 1, the wrap 15
    >>> [seam_energy(np.broadcast_to(x[None, :, None], (4, 16, 3)))["ratio_x"] for x in (triangle, ramp)]
    [1.0, 225.0]
    """
    acc = SeamEnergy()
    acc.add(tiles)
    return acc.result()


# --- the store ----------------------------------------------------------------------------------------------
def tile_btf(
    btf: str | os.PathLike,
    out: str | os.PathLike,
    *,
    size: int | tuple[int, int] | None = None,
    method: str = "seam",
    overlap: int | None = None,
    components: int = 6,
    origin: tuple[int, int] | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Cut the seamless tile of an image set and write it as a new store; returns its path (paper §IV-C).

    One tile is found for all images jointly (:func:`feature_stack`,
    :func:`find_tile`) and applied to every image; the output keeps the
    directions, sampling, kind, dtype and ``pixel_pitch_mm`` of ``btf`` and
    records the tile in its ``tile`` attribute: origin and size (texels, (row,
    column)), the period found (texels and mm), the seam method and band, and
    the seam energy (:func:`seam_energy`) before (the plain cut) and after.
    ``origin`` (row, col) forces where the tile starts (see :func:`find_tile`).
    Memory: one chunk of images plus the feature stack. An existing ``out`` is
    replaced only with ``overwrite`` (``docs/conventions.md``, "Outputs").
    """
    from btfscan.io import check_output, create_imageset, open_imageset

    check_output(out, force=overwrite, kind="imageset")
    src = open_imageset(btf)
    feats = feature_stack(src.images, components=components, progress=progress)
    plan = find_tile(feats, size=size, method=method, overlap=overlap, origin=origin)
    r0, c0 = plan.origin
    th, tw = plan.size
    br, bc = plan.bounds  # read what the tile uses and the plain cut (the "before" of the seam energy)
    rows = slice(min(br.start, r0), max(br.stop, r0 + th))
    cols = slice(min(bc.start, c0), max(bc.stop, c0 + tw))
    before, after = SeamEnergy(), SeamEnergy()
    pitch = src.pixel_pitch_mm
    n = src.n_images
    step = int(src.images.chunks[0])
    kw: dict[str, Any] = {}
    if src.kind == "slices":
        kw = {"slice_index": src.slice_index, "slices": src.slices}
    prov = {**src.provenance, "tiled_from": str(btf), "generator": "btfscan.tile.tile_btf"}
    with create_imageset(out, directions=src.directions, height=th, width=tw, kind=src.kind,
                         sampling=src.sampling, dtype=src.images.dtype, pixel_pitch_mm=pitch,
                         provenance=prov, overwrite=overwrite, **kw) as w:
        for n0 in tqdm(range(0, n, step), desc="tile: write", unit="chunk", disable=None if progress else True):
            win = np.asarray(src.images[n0:n0 + step, rows, cols, :], dtype=np.float32)
            tile = plan.apply(win, offset=(rows.start, cols.start))
            w.write(n0, tile)
            before.add(win[:, r0 - rows.start:r0 - rows.start + th, c0 - cols.start:c0 - cols.start + tw])
            after.add(tile)
        info = plan.to_attrs()
        info["period_mm"] = [None if p is None or pitch is None else round(float(p) * pitch, 5)
                             for p in plan.period]
        info["seam_energy"] = {"before": before.result(), "after": after.result()}
        info["source"] = str(btf)
        info["source_size"] = [src.height, src.width]
        w.update_attrs(tile=info)
        src_map = np.stack([plan.terms[0][0], plan.terms[0][1]], axis=-1).astype(np.int32)
        w.add_array("tile_source", src_map)
    return w.path


__all__ = ["METHODS", "SeamEnergy", "TilePlan", "feature_stack", "find_period", "find_tile", "match_origin",
           "seam_energy", "shift_difference", "tile_btf"]

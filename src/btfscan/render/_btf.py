"""What the renderer reads: any BTF-like object (``docs/rendering.md``, access protocol).

An object with ``directions`` (N, 4) rows θi, φi, θv, φv in degrees, ``shape``
(N, H, W, 3), ``pixel_pitch_mm`` and ``sample(image_index, rows, cols) -> (..., 3)``
float32 (integer index arrays of equal shape). The directions must form a full
light × view product (every light direction with every view direction), as the
UTIA 81 × 81 sampling does. An object that also has an array-like ``images``
(an :class:`btfscan.io.ImageSet`, a factorised store) is read once into a
texel-major float16 pyramid for the fused, mip-mapped kernel.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from btfscan._errors import BtfscanError
from btfscan.geometry import circular_difference
from btfscan.io import open_imageset
from btfscan.render._lookup import DirectionTable, table_for

#: float32 value of every float16 bit pattern.
_HALF_LUT = np.arange(65536, dtype=np.uint32).astype(np.uint16).view(np.float16).astype(np.float32)


def _unique_dirs(d: NDArray) -> tuple[NDArray, NDArray]:
    """Distinct (θ, φ) rows (azimuth ignored at θ = 0) and the index of each row among them."""
    key = np.round(np.column_stack([d[:, 0], np.where(d[:, 0] < 1e-6, 0.0, np.mod(d[:, 1], 360.0))]), 6)
    key[:, 1] = np.where(np.abs(key[:, 1] - 360.0) < 1e-6, 0.0, key[:, 1])
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    return uniq, inv.reshape(-1)


@dataclass
class BtfSource:
    """A BTF prepared for rendering: direction tables, the (view, light) → image index, data access."""

    name: str
    light_dirs: NDArray[np.float64]
    view_dirs: NDArray[np.float64]
    light_table: DirectionTable
    view_table: DirectionTable
    index: NDArray[np.int64]
    height: int
    width: int
    pitch_mm: float
    dense: tuple[NDArray[np.uint16], NDArray, NDArray, NDArray] | None
    obj: Any


def _level_sizes(h: int, w: int) -> list[tuple[int, int]]:
    sizes = [(h, w)]
    while sizes[-1] != (1, 1):
        a, b = sizes[-1]
        sizes.append(((a + 1) // 2, (b + 1) // 2))
    return sizes


def _pyramid(images: Any) -> tuple[NDArray[np.uint16], NDArray, NDArray, NDArray]:
    """Texel pyramid of (N, H, W, 3) images, texel-major and flattened: float16 codes (T, N, 3).

    Level 0 is the images; each next level is the 2 × 2 box average of the one before (wrapping
    at odd sizes, as the tile does). Returns the codes and, per level, its offset, height, width.
    Read in runs of whole image chunks, so memory stays at the pyramid itself.
    """
    n, h, w, _ = images.shape
    sizes = _level_sizes(h, w)
    hs = np.array([a for a, _ in sizes], np.int64)
    ws = np.array([b for _, b in sizes], np.int64)
    off = np.concatenate([[0], np.cumsum(hs * ws)[:-1]]).astype(np.int64)
    flat = np.empty((int((hs * ws).sum()), n, 3), np.float16)
    lv0 = flat[: h * w].reshape(h, w, n, 3)
    chunk = getattr(images, "chunks", (81,))[0] or 81
    for n0 in range(0, n, chunk):
        blk = np.asarray(images[n0 : n0 + chunk], dtype=np.float16)
        lv0[:, :, n0 : n0 + blk.shape[0]] = blk.transpose(1, 2, 0, 3)
    for lv in range(1, len(sizes)):
        ph, pw = sizes[lv - 1]
        prev = flat[off[lv - 1] : off[lv - 1] + ph * pw].reshape(ph, pw, n, 3)
        cur = flat[off[lv] : off[lv] + hs[lv] * ws[lv]].reshape(hs[lv], ws[lv], n, 3)
        r0, c0 = np.arange(0, ph, 2), np.arange(0, pw, 2)
        r1, c1 = (r0 + 1) % ph, (c0 + 1) % pw
        for i, (ra, rb) in enumerate(zip(r0, r1)):
            pair = prev[ra].astype(np.float32) + prev[rb].astype(np.float32)
            cur[i] = (0.25 * (pair[c0] + pair[c1])).astype(np.float16)
    return flat.view(np.uint16), off, hs, ws


#: Largest texel pyramid (bytes) that ``dense=None`` builds in memory.
DENSE_LIMIT = 4 << 30
#: Stores opened by path keep their prepared pyramid (the two most recent, each up to this size),
#: so rendering several scenes of the same store reads it once.
CACHE_LIMIT = 1 << 30
_RECENT: dict[tuple, "BtfSource"] = {}


def _cache_key(path: Any, pitch: Any, dense: Any) -> tuple | None:
    p = os.path.abspath(os.fspath(path))
    try:
        stamp = os.stat(os.path.join(p, "zarr.json")).st_mtime_ns
    except OSError:
        return None
    return (p, stamp, pitch, dense)


def as_btf(btf: Any, *, pixel_pitch_mm: float | None = None, dense: bool | None = None) -> BtfSource:
    """Wrap a path, an :class:`~btfscan.io.ImageSet` or any object following the access protocol.

    ``dense``: read the images once into an in-memory texel pyramid (float16, texel-major; the fast,
    mip-mapped path) — by default when the object has an array-like ``images`` (N, H, W, 3) and the
    pyramid fits :data:`DENSE_LIMIT`; ``False`` reads every tap through ``sample`` (no mip-mapping).
    """
    if isinstance(btf, BtfSource):
        return btf
    if isinstance(btf, (str, os.PathLike)):
        key = _cache_key(btf, pixel_pitch_mm, dense)
        if key is not None and key in _RECENT:
            return _RECENT[key]
        src = as_btf(open_imageset(btf, kind="btf"), pixel_pitch_mm=pixel_pitch_mm, dense=dense)
        if key is not None and src.dense is not None and src.dense[0].nbytes <= CACHE_LIMIT:
            while len(_RECENT) >= 2:
                _RECENT.pop(next(iter(_RECENT)))
            _RECENT[key] = src
        return src
    for attr in ("directions", "shape", "sample"):
        if not hasattr(btf, attr):
            raise BtfscanError(f"BTF: {type(btf).__name__} has no '{attr}'; expected a path, an ImageSet or an "
                               "object with directions, shape, pixel_pitch_mm and sample(image_index, rows, cols)")
    d = np.asarray(btf.directions, dtype=np.float64)
    shape = tuple(int(x) for x in btf.shape)
    if d.ndim != 2 or d.shape[1] != 4 or len(shape) != 4 or shape[0] != d.shape[0] or shape[3] != 3:
        raise BtfscanError(f"BTF: directions {d.shape} and shape {shape} do not match (N, 4) and (N, H, W, 3)")
    if np.any(d[:, 0] >= 90) or np.any(d[:, 2] >= 90):
        raise BtfscanError("BTF directions: every θi and θv must be below 90°")
    lights, li = _unique_dirs(d[:, 0:2])
    views, vi = _unique_dirs(d[:, 2:4])
    index = np.full((len(views), len(lights)), -1, np.int64)
    index[vi, li] = np.arange(d.shape[0])
    if (index < 0).any():
        raise BtfscanError(
            f"BTF directions: not a full light × view product ({len(lights)} lights × {len(views)} views, "
            f"{int((index < 0).sum())} pairs missing); the renderer interpolates on such a grid"
        )
    pitch = pixel_pitch_mm if pixel_pitch_mm is not None else getattr(btf, "pixel_pitch_mm", None)
    if pitch is None or not float(pitch) > 0:
        raise BtfscanError("BTF pixel_pitch_mm: the store has no pixel pitch; pass pixel_pitch_mm= (mm per texel)")
    images = getattr(btf, "images", None)
    has_images = images is not None and tuple(getattr(images, "shape", ())) == shape
    if dense is None:
        dense = has_images and shape[0] * shape[1] * shape[2] * 3 * 2 * 4 // 3 <= DENSE_LIMIT
    elif dense and not has_images:
        raise BtfscanError(f"BTF: {type(btf).__name__} has no images array (N, H, W, 3) to read densely")
    pyramid = _pyramid(images) if dense else None
    name = str(getattr(btf, "path", type(btf).__name__))
    return BtfSource(
        name, lights, views, table_for(lights), table_for(views), index, shape[1], shape[2], float(pitch), pyramid, btf
    )


def direction_index(src: BtfSource, theta_i: float, phi_i: float, theta_v: float, phi_v: float) -> int:
    """Image index of a sampled (light, view) pair (degrees)."""

    def find(table: NDArray, t: float, p: float) -> int:
        ok = np.abs(table[:, 0] - t) < 1e-6
        if t > 1e-6:
            ok &= np.abs(circular_difference(table[:, 1], p)) < 1e-6
        hit = np.nonzero(ok)[0]
        if hit.size == 0:
            raise BtfscanError(f"BTF: (θ={t}°, φ={p}°) is not a sampled direction")
        return int(hit[0])

    return int(src.index[find(src.view_dirs, theta_v, phi_v), find(src.light_dirs, theta_i, phi_i)])


class ArrayBTF:
    """An in-memory BTF following the access protocol: ``images`` (N, H, W, 3), ``directions`` (N, 4).

    >>> import numpy as np
    >>> from btfscan.geometry import btf_directions
    >>> b = ArrayBTF(np.ones((6561, 2, 2, 3), np.float32), btf_directions(), pixel_pitch_mm=0.1)
    >>> b.sample(np.array([0, 5]), np.array([0, 1]), np.array([1, 1])).shape
    (2, 3)
    """

    def __init__(self, images: Any, directions: Any, *, pixel_pitch_mm: float):
        self.images = np.asarray(images, dtype=np.float32)
        self.directions = np.asarray(directions, dtype=np.float64)
        if self.images.ndim != 4 or self.images.shape[-1] != 3 or self.directions.shape != (self.images.shape[0], 4):
            raise BtfscanError(f"BTF: images {self.images.shape} and directions {self.directions.shape} "
                               "must be (N, H, W, 3) and (N, 4)")
        self.pixel_pitch_mm = float(pixel_pitch_mm)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return tuple(self.images.shape)  # type: ignore[return-value]

    def sample(self, image_index: Any, rows: Any, cols: Any) -> NDArray[np.float32]:
        return self.images[image_index, rows, cols]


def lambertian_btf(*, albedo: Any = 1.0, size: int = 4, pixel_pitch_mm: float = 0.1) -> ArrayBTF:
    """A uniform Lambertian BTF on the UTIA 81 × 81 sampling: value = albedo × cos θi (``docs/conventions.md``)."""
    from btfscan.geometry import btf_directions

    d = btf_directions()
    a = np.broadcast_to(np.asarray(albedo, dtype=np.float32), (3,))
    img = (np.cos(np.radians(d[:, 0]))[:, None] * a[None, :]).astype(np.float32)
    return ArrayBTF(np.broadcast_to(img[:, None, None, :], (d.shape[0], size, size, 3)), d, pixel_pitch_mm=pixel_pitch_mm)

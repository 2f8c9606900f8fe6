"""Sparse slice sets sampled from a known material or a dense BTF (paper §III, §V).

The paper's "sparse reference" path (its Fig. 6, middle column): the eight
rig slices (``docs/conventions.md``), each with the 30 camera azimuths of paper §IV-C:

* 24 at 15° steps (0, 15, …, 345);
* the two brightest positions of the sequence: the slice is scanned at 1° steps
  of φv on the mean over texels (for a material on a coarser texel grid of the
  same area), and the two brightest positions off the 15° grid are taken, the
  second at least 10° from the first;
* four frames 1° beside the specular reflections: ±1° around each brightest
  position (moving further out, 2°, 3°, …, when that azimuth is already taken).

From a material the directions are sampled exactly (``Material.evaluate``). From
a dense BTF store (kind "btf", sampling "utia81") each direction is interpolated
over the sphere: the 81 UTIA directions are projected to the unit disk by the
azimuthal equidistant map (x, y) = (θ/90°)(cos φ, sin φ), triangulated
(Delaunay), and light and view get barycentric weights separately; their
product gives ≤ 9 of the 6561 images per sample (a sparse (S, 6561) map).
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from btfscan._errors import BtfscanError
from btfscan.geometry import (
    DEFAULT_ARM_OFFSET_DEG,
    DEFAULT_PITCH_MM,
    MEASURED_ELEVATIONS_DEG,
    SliceSpec,
    rig_slices,
    utia81,
)

GRID_STEP_DEG = 15.0
#: Minimum separation of the two brightest positions of a slice (degrees).
BRIGHTEST_SEPARATION_DEG = 10.0
#: Texel grid side used for the brightness scan of a material.
SCAN_SIZE = 16
DEFAULT_SIZE = 64


class _Evaluable(Protocol):
    def evaluate(self, directions: ArrayLike, *, size: Any, pitch_mm: float = ..., origin_mm: Any = ...) -> NDArray: ...


# --- choosing the 30 azimuths of a slice -------------------------------------------------------


def choose_azimuths(brightness: ArrayLike) -> NDArray[np.float64]:
    """The 30 camera azimuths of one slice from its brightness at φv = 0, 1, …, 359° (paper §IV-C).

    Returns them sorted: 24 grid azimuths, the two brightest off-grid
    positions (≥ 10° apart) and four frames beside them.

    >>> b = np.zeros(360); b[37] = 5.0; b[200] = 3.0
    >>> a = choose_azimuths(b)
    >>> len(a), [float(x) for x in a if x % 15]
    (30, [36.0, 37.0, 38.0, 199.0, 200.0, 201.0])
    """
    b = np.asarray(brightness, dtype=np.float64)
    if b.shape != (360,):
        raise ValueError(f"brightness must have 360 values (1° steps), got shape {b.shape}")
    deg = np.arange(360)
    taken = np.zeros(360, dtype=bool)
    taken[deg % int(GRID_STEP_DEG) == 0] = True
    score = np.where(taken, -np.inf, np.nan_to_num(b, nan=-np.inf))
    first = int(np.argmax(score))
    dist = np.abs((deg - first + 180) % 360 - 180)
    second = int(np.argmax(np.where(dist >= BRIGHTEST_SEPARATION_DEG, score, -np.inf)))
    taken[[first, second]] = True
    for peak in (first, second):
        for sign in (-1, 1):
            step = 1
            while taken[(peak + sign * step) % 360] and step < 180:
                step += 1
            taken[(peak + sign * step) % 360] = True
    return deg[taken].astype(np.float64)


# --- barycentric interpolation of a tabulated BTF ---------------------------------------------


def _disk(theta: NDArray, phi: NDArray) -> NDArray[np.float64]:
    r = np.asarray(theta, dtype=np.float64) / 90.0
    p = np.radians(phi)
    return np.stack([r * np.cos(p), r * np.sin(p)], axis=-1)


@lru_cache(maxsize=1)
def _triangulation():
    from scipy.spatial import Delaunay

    s = utia81()
    return Delaunay(_disk(s[:, 0], s[:, 1]))


def direction_weights(theta: ArrayLike, phi: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Barycentric interpolation of directions over the 81 UTIA directions.

    Returns indices (M, 3) into :func:`btfscan.geometry.utia81` and weights
    (M, 3) (non-negative, summing to one). Directions beyond the outer ring are
    moved radially onto the triangulation's boundary.

    >>> idx, w = direction_weights([30.0], [60.0])
    >>> int(idx[0][np.argmax(w[0])]), round(float(w.max()), 6)
    (9, 1.0)
    """
    tri = _triangulation()
    xy = _disk(np.atleast_1d(theta), np.atleast_1d(phi)).reshape(-1, 2)
    simplex = tri.find_simplex(xy)
    shrink = 1.0
    while np.any(simplex < 0):
        shrink *= 0.995
        bad = simplex < 0
        xy[bad] *= 0.995
        simplex[bad] = tri.find_simplex(xy[bad])
        if shrink < 0.5:  # pragma: no cover - cannot happen for θ ≤ 90°
            raise BtfscanError("direction outside the UTIA sampling")
    trans = tri.transform[simplex]
    bary2 = np.einsum("mij,mj->mi", trans[:, :2, :], xy - trans[:, 2, :])
    w = np.concatenate([bary2, 1.0 - bary2.sum(axis=1, keepdims=True)], axis=1)
    w = np.clip(w, 0.0, None)
    w /= w.sum(axis=1, keepdims=True)
    return tri.simplices[simplex].astype(np.int64), w


def btf_interpolation_map(directions: ArrayLike) -> sp.csr_matrix:
    """Sparse (M, 6561) map from a UTIA BTF's images to the directions (M, 4).

    Each row has ≤ 9 entries (3 light × 3 view barycentric weights) summing to one.
    """
    d = np.asarray(directions, dtype=np.float64)
    il, wl = direction_weights(d[:, 0], d[:, 1])
    iv, wv = direction_weights(d[:, 2], d[:, 3])
    cols = (iv[:, :, None] * 81 + il[:, None, :]).reshape(len(d), 9)
    vals = (wv[:, :, None] * wl[:, None, :]).reshape(len(d), 9)
    rows = np.repeat(np.arange(len(d)), 9)
    m = sp.csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(len(d), 6561))
    m.eliminate_zeros()
    return m


# --- sources -------------------------------------------------------------------------------------


class MaterialSource:
    """A material as a source of sparse slices: ``brightness(directions)`` is the mean value of a
    coarse crop per direction row (the brightness scan that picks the azimuths, paper §IV-A), and
    ``write(directions, writer, progress)`` evaluates the full crop into an image-set writer.
    """

    def __init__(self, material: _Evaluable, size: int, pitch_mm: float, label: str, supersample: int = 1):
        self.material, self.size, self.pitch_mm, self.label = material, size, pitch_mm, label
        self.supersample = int(supersample)

    @property
    def shape(self) -> tuple[int, int]:
        return self.size, self.size

    def brightness(self, directions: NDArray) -> NDArray[np.float64]:
        n = min(self.size, SCAN_SIZE)
        pitch = self.pitch_mm * self.size / n  # same area, fewer texels
        out = []
        for d in np.array_split(directions, max(1, len(directions) // 360)):
            img = np.asarray(self.material.evaluate(d, size=n, pitch_mm=pitch), dtype=np.float64)
            out.append(img.mean(axis=(1, 2, 3)))
        return np.concatenate(out)

    def write(self, directions: NDArray, writer, progress: bool) -> None:
        from tqdm import tqdm

        step = 30
        for s0 in tqdm(range(0, len(directions), step), desc="sparse", unit="slice", disable=None if progress else True):
            kw = {"supersample": self.supersample} if self.supersample > 1 else {}
            img = self.material.evaluate(directions[s0 : s0 + step], size=self.size, pitch_mm=self.pitch_mm, **kw)
            writer.write(s0, np.asarray(img, dtype=np.float32))


class _BtfSource:
    BLOCK = 32

    def __init__(self, path: Path, size: int | None):
        from btfscan.io import open_imageset

        self.ds = open_imageset(path, kind="btf")
        if self.ds.sampling != "utia81" or self.ds.n_images != 6561:
            raise BtfscanError(
                f"{path}: a dense BTF source must have the UTIA 81×81 sampling (6561 images), "
                f"this one has sampling {self.ds.sampling!r} and {self.ds.n_images} images"
            )
        h, w = self.ds.height, self.ds.width
        n = min(h, w) if size is None else int(size)
        if n > h or n > w:
            raise BtfscanError(f"{path}: --size {n} exceeds the BTF's {h}×{w} texels")
        self.r0, self.c0 = (h - n) // 2, (w - n) // 2  # central crop
        self.size = n
        self.label = str(path)
        self.pitch_mm = self.ds.pixel_pitch_mm

    @property
    def shape(self) -> tuple[int, int]:
        return self.size, self.size

    def _blocks(self):
        b, n = self.BLOCK, self.size
        for r in range(0, n, b):
            for c in range(0, n, b):
                yield r, min(r + b, n), c, min(c + b, n)

    def brightness(self, directions: NDArray) -> NDArray[np.float64]:
        total = np.zeros(6561)
        for r0, r1, c0, c1 in self._blocks():
            blk = self.ds.images[:, self.r0 + r0 : self.r0 + r1, self.c0 + c0 : self.c0 + c1, :]
            total += np.asarray(blk, dtype=np.float64).sum(axis=(1, 2, 3))
        mean = total / (self.size * self.size * 3)
        return btf_interpolation_map(directions) @ mean

    def write(self, directions: NDArray, writer, progress: bool) -> None:
        from tqdm import tqdm

        m = btf_interpolation_map(directions)
        used = np.unique(m.indices)
        m = m[:, used].tocsr().astype(np.float32)
        blocks = list(self._blocks())
        for r0, r1, c0, c1 in tqdm(blocks, desc="sparse", unit="block", disable=None if progress else True):
            x = np.asarray(
                self.ds.images.oindex[used, self.r0 + r0 : self.r0 + r1, self.c0 + c0 : self.c0 + c1, :],
                dtype=np.float32,
            )
            y = m @ x.reshape(len(used), -1)
            writer.write_block(slice(r0, r1), slice(c0, c1), np.asarray(y, np.float32).reshape((len(directions),) + x.shape[1:]))


def _open_source(source: Any, size: int | None, pitch_mm: float, seed: int, supersample: int = 1):
    if hasattr(source, "evaluate"):
        return MaterialSource(source, int(size or DEFAULT_SIZE), pitch_mm, getattr(source, "name", repr(source)),
                               supersample)
    if isinstance(source, (str, os.PathLike)):
        p = Path(source)
        if p.exists() or str(source).endswith(".zarr"):
            if supersample > 1:
                raise BtfscanError(f"{p}: supersample applies to material sources only (a dense BTF has fixed texels)")
            return _BtfSource(p, size)
        from btfscan.materials import get_material

        return MaterialSource(get_material(str(source), seed=seed), int(size or DEFAULT_SIZE), pitch_mm, str(source),
                               supersample)
    raise BtfscanError(f"sparse source must be a material name, a dense BTF store or a material object, got {source!r}")


def slice_directions(slices: Sequence[SliceSpec], azimuths: Sequence[NDArray]) -> tuple[NDArray, NDArray]:
    """Directions (S, 4) and slice index (S,) of the slices at the given camera azimuths."""
    dirs = np.concatenate([s.directions(a) for s, a in zip(slices, azimuths)])
    idx = np.concatenate([np.full(len(a), i) for i, a in enumerate(azimuths)])
    return dirs, idx


def sparse_slices(
    source: Any,
    out_path: str | os.PathLike,
    *,
    size: int | None = None,
    arm_offset: float = DEFAULT_ARM_OFFSET_DEG,
    elevations: tuple[float, float] = MEASURED_ELEVATIONS_DEG,
    pitch_mm: float = DEFAULT_PITCH_MM,
    seed: int = 0,
    progress: bool = True,
    dtype: str = "float32",
    supersample: int = 1,
    overwrite: bool = False,
) -> Path:
    """Write the 240-image sparse slice set of ``source`` (paper §IV-C) to ``out_path``.

    ``supersample`` s > 1 (material sources): each texel is the mean of s×s points over its
    area, like a reference written with the same ``supersample`` (``materials.write_reference``).

    ``source``: a material name (see ``btfscan materials``), a material object
    with ``evaluate``, or a path to a dense BTF store (kind "btf", sampling
    "utia81"; ``size`` then crops its centre). Returns the store's path
    (kind "slices", sampling "slices", with ``slice_index`` and ``slices``). An existing
    store at ``out_path`` is replaced only with ``overwrite`` (``docs/conventions.md``, "Outputs").
    """
    from btfscan.io import check_output, create_imageset

    check_output(out_path, force=overwrite, kind="imageset")

    if size is not None and int(size) < 1:
        raise BtfscanError(f"--size must be a positive number of texels, got {size}")
    if int(supersample) < 1:
        raise BtfscanError(f"supersample must be >= 1, got {supersample}")
    src = _open_source(source, size, pitch_mm, seed, supersample)
    slices = rig_slices(arm_offset=float(arm_offset), elevations=tuple(float(e) for e in elevations))
    scan = np.arange(360.0)
    scan_dirs = np.concatenate([s.directions(scan) for s in slices])
    bright = src.brightness(scan_dirs).reshape(len(slices), 360)
    azimuths = [choose_azimuths(b) for b in bright]
    dirs, idx = slice_directions(slices, azimuths)
    h, w = src.shape
    pitch = src.pitch_mm if src.pitch_mm is not None else pitch_mm
    provenance = {
        "source": src.label,
        "sparse": {
            "arm_offset": float(arm_offset),
            "elevations": [float(e) for e in elevations],
            "seed": int(seed),
            "sampling": "24 at 15 deg + 2 brightest + 4 at 1 deg beside them, per slice",
            "interpolation": "exact (material)" if isinstance(src, MaterialSource) else "barycentric on the UTIA directions",
        },
    }
    with create_imageset(
        out_path,
        directions=dirs,
        height=h,
        width=w,
        kind="slices",
        sampling="slices",
        dtype=dtype,
        pixel_pitch_mm=pitch,
        provenance=provenance,
        slice_index=idx,
        slices=slices,
        overwrite=overwrite,
    ) as writer:
        src.write(dirs, writer, progress)
    return writer.path

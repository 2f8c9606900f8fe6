"""A compact factorised BTF: spatial eigen-images × ABRDF eigen-vectors (paper §I; docs/formats.md).

A BTF with N direction pairs and T = H·W texels is, per colour channel, an
N × T matrix whose columns are the texels' apparent BRDFs (ABRDFs). It is
close to low rank: ``M_c ≈ A_c · E_cᵀ`` with ``A_c`` (N × K) orthonormal ABRDF
eigen-vectors and ``E_c`` (T × K) eigen-images (the texels' coefficients).

Colour space. The factorisation runs in a fixed orthonormal *opponent* space,
``o = rgb @ OPPONENTᵀ`` (an achromatic axis (R+G+B)/√3 and two chromatic axes).
The RGB channels of a BTF are strongly correlated (shading scales all three
alike), so almost all the energy lands in the achromatic channel and the two
chromatic channels, which carry the sample's colour variations, need far fewer
components for the same error; the transform is orthonormal, so squared errors
are the same in both spaces and the per-channel errors add up to the RGB error.

Algorithm. A randomized SVD (Halko, Martinsson & Tropp 2011) streamed over
blocks of texels, so the BTF is never in memory at once: pass 1 forms the range
``Y = M Ω`` block by block (Ω drawn per block from a seeded generator), each
power iteration one pass ``Y = M (Mᵀ Q)``, the last pass the projections
``Mᵀ Q`` (T × l, small) and ``M Mᵀ Q``, from which the error of the stored
factors against the full BTF follows exactly, per image (docs/formats.md).
Memory is one block of texels (N × 64² × 3 float32, and the next one read
ahead) plus the T × l projections. A float16 store is decoded from its bits
and colour-transformed in one fused pass.

Store: a Zarr v3 group with btfscan's image-set attributes (``kind = "btf"``,
``layout = "factorised-svd"``), ``directions``, and per opponent channel c
``abrdf_c`` (N, K_c) float32 and ``eigen_images_c`` (H, W, K_c) float16.
:func:`btfscan.io.open_imageset` opens it as a :class:`FactorisedImageSet`,
which reads like a dense image set.

>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> imgs = (rng.random((20, 1, 1, 3)) * rng.random((1, 6, 5, 1))).astype(np.float32)  # rank one
>>> f = factorise_btf(imgs, components=2, chroma_components=1, progress=False)
>>> f.components, f.psnr_linear_global_db > 60
((2, 1, 1), True)
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np
import zarr
from numpy.typing import ArrayLike, NDArray

from btfscan import __version__
from btfscan._errors import BtfscanError
from btfscan.io._store import StoreMetadata, cast_images

LAYOUT = "factorised-svd"
#: Orthonormal opponent colour axes (rows): achromatic, red–green, yellow–blue.
OPPONENT = np.array(
    [
        [1.0 / np.sqrt(3.0), 1.0 / np.sqrt(3.0), 1.0 / np.sqrt(3.0)],
        [1.0 / np.sqrt(2.0), -1.0 / np.sqrt(2.0), 0.0],
        [1.0 / np.sqrt(6.0), 1.0 / np.sqrt(6.0), -2.0 / np.sqrt(6.0)],
    ]
)
#: Default K of the achromatic channel: ≥ 40 dB on a reconstructed 300² BTF at ≈ 40 MB (docs/formats.md).
DEFAULT_COMPONENTS = 128


@dataclass
class BtfFactors:
    """In-memory factors: per opponent channel ``abrdf[c]`` (N, K_c) and ``eigen_images[c]`` (H, W, K_c).

    ``reconstruct(n)`` gives image(s) ``n`` as linear RGB float32.
    """

    directions: NDArray[np.float64]
    abrdf: list[NDArray[np.float32]]
    eigen_images: list[NDArray[np.float32]]
    colour_matrix: NDArray[np.float64] = field(default_factory=lambda: OPPONENT.copy())
    psnr_linear_db: float = float("nan")
    psnr_linear_global_db: float = float("nan")
    rms_error: float = float("nan")

    @property
    def components(self) -> tuple[int, int, int]:
        return tuple(int(a.shape[1]) for a in self.abrdf)  # type: ignore[return-value]

    @property
    def shape(self) -> tuple[int, int, int, int]:
        h, w = self.eigen_images[0].shape[:2]
        return (int(self.abrdf[0].shape[0]), int(h), int(w), 3)

    def reconstruct(self, n: ArrayLike | slice, rows: slice = slice(None), cols: slice = slice(None)) -> NDArray[np.float32]:
        """Images ``n`` (an index array or slice) over a block of texels: (len(n), h, w, 3) float32."""
        return _reconstruct(self.abrdf, self.eigen_images, self.colour_matrix, n, rows, cols)


def _reconstruct(abrdf, eigen, colour, n, rows, cols) -> NDArray[np.float32]:
    chans = []
    for a, e in zip(abrdf, eigen):
        ea = np.asarray(e[rows, cols], dtype=np.float32)
        chans.append(np.einsum("nk,hwk->nhw", np.asarray(a[n], dtype=np.float32), ea, optimize=True))
    opp = np.stack(chans, axis=-1)
    return (opp @ np.asarray(colour, dtype=np.float32)).astype(np.float32, copy=False)


def _as_source(source: Any) -> Any:
    """An object with ``.shape``, ``.directions`` and ``.texels(rows, cols)``."""
    if isinstance(source, (str, os.PathLike)):
        from btfscan.io._store import open_imageset

        return open_imageset(source, kind="btf")
    if hasattr(source, "texels"):
        return source
    arr = np.asarray(source)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise BtfscanError(f"BTF to factorise must be (N, H, W, 3), got shape {arr.shape}")
    return _ArraySource(arr)


class _ArraySource:
    def __init__(self, arr: NDArray):
        self.arr = arr
        self.shape = arr.shape
        self.directions = np.zeros((arr.shape[0], 4))

    def texels(self, rows: slice, cols: slice) -> NDArray[np.float32]:
        return np.asarray(self.arr[:, rows, cols, :], dtype=np.float32)


def _blocks(h: int, w: int, b: int) -> list[tuple[slice, slice]]:
    return [(slice(r, min(r + b, h)), slice(c, min(c + b, w))) for r in range(0, h, b) for c in range(0, w, b)]


@nb.njit(cache=True, parallel=True, fastmath=True)
def _opponent_channels(x, m, out, norms):
    """out[c, n, t] = Σ_j m[c, j] · x[n, t, j] for a block x (N, t, 3) float32; norms[n] = Σ x²."""
    n_img, t_len = x.shape[0], x.shape[1]
    for n in nb.prange(n_img):
        acc = 0.0
        for t in range(t_len):
            r, g, b = x[n, t, 0], x[n, t, 1], x[n, t, 2]
            acc += r * r + g * g + b * b
            for c in range(3):
                out[c, n, t] = m[c, 0] * r + m[c, 1] * g + m[c, 2] * b
        norms[n] = acc


@nb.njit(cache=True, parallel=True, fastmath=True)
def _opponent_channels_f16(bits, lut, m, out, norms):
    """As :func:`_opponent_channels` for float16 values given as their uint16 bits (``lut`` decodes them)."""
    n_img, t_len = bits.shape[0], bits.shape[1]
    for n in nb.prange(n_img):
        acc = 0.0
        for t in range(t_len):
            r, g, b = lut[bits[n, t, 0]], lut[bits[n, t, 1]], lut[bits[n, t, 2]]
            acc += r * r + g * g + b * b
            for c in range(3):
                out[c, n, t] = m[c, 0] * r + m[c, 1] * g + m[c, 2] * b
        norms[n] = acc


_F16_LUT = np.arange(65536, dtype=np.uint32).astype(np.uint16).view(np.float16).astype(np.float32)


def factorise_btf(
    source: Any,
    *,
    components: int = DEFAULT_COMPONENTS,
    chroma_components: int | None = None,
    oversample: int = 8,
    power_iterations: int = 1,
    block: int = 64,
    seed: int = 0,
    progress: bool = True,
) -> BtfFactors:
    """Factorise a BTF into ABRDF eigen-vectors × eigen-images per opponent colour channel.

    ``source`` is a BTF store path, an opened image set (anything with ``.texels(rows, cols)``,
    ``.shape`` and ``.directions``) or an (N, H, W, 3) array. ``components`` is K of the
    achromatic channel, ``chroma_components`` (default ``max(1, components // 4)``) that of each
    chromatic channel. Streams blocks of ``block``² texels (bounded memory: one block, read ahead
    by one, plus the T × (K + oversample) projections); ``2 + power_iterations`` passes over the
    BTF. The result carries the PSNR of its factors (float16 eigen-images) against the source
    (linear, peak 1: the mean over images of the per-image PSNR, and the global one), from the
    exact identity ``‖M − A Eᵀ‖² = ‖M‖² − 2⟨A, M E⟩ + ⟨A, A EᵀE⟩`` per image, accumulated in the last
    pass, plus the float16 rounding ``δ`` of E as ``A (δᵀδ) Aᵀ``. See the module docstring and
    docs/formats.md.
    """
    from concurrent.futures import ThreadPoolExecutor

    from tqdm import tqdm

    src = _as_source(source)
    where = str(source) if isinstance(source, (str, os.PathLike)) else "the BTF"
    n, h, w, _ = (int(x) for x in src.shape)
    k_a = int(components)
    k_c = max(1, k_a // 4) if chroma_components is None else int(chroma_components)
    if k_a < 1 or k_c < 1:
        raise BtfscanError(f"components must be ≥ 1, got {k_a} and chroma {k_c}")
    ks = [min(k_a, n, h * w), min(k_c, n, h * w), min(k_c, n, h * w)]
    ls = [min(k + int(oversample), n, h * w) for k in ks]
    blocks = _blocks(h, w, int(block))
    opp = np.ascontiguousarray(OPPONENT, dtype=np.float32)
    npass = 2 + int(power_iterations)
    bar = tqdm(total=npass * len(blocks), unit="block", desc="factorise", disable=None if progress else True)

    images = getattr(src, "images", None)
    raw_half = images is not None and getattr(images, "dtype", None) == np.float16 and hasattr(images, "metadata")

    def load(rc: tuple[slice, slice]) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
        if raw_half:  # a float16 store: decode and transform in one pass, no float32 copy
            x = np.ascontiguousarray(images[:, rc[0], rc[1], :])
        else:
            x = np.ascontiguousarray(src.texels(*rc), dtype=np.float32)
        if x.shape[0] != n:
            raise BtfscanError(f"texel block has {x.shape[0]} images, expected {n}")
        out = np.empty((3, n, x.shape[1] * x.shape[2]), np.float32)
        norms = np.empty(n, np.float64)
        if raw_half:
            _opponent_channels_f16(x.view(np.uint16).reshape(n, -1, 3), _F16_LUT, opp, out, norms)
        else:
            _opponent_channels(x.reshape(n, -1, 3), opp, out, norms)
        return out, norms

    def stream():
        """Opponent channels (3, N, t) of each block, the next block read while this one is used."""
        with ThreadPoolExecutor(max_workers=1) as pool:
            fut = pool.submit(load, blocks[0])
            for i in range(len(blocks)):
                m, nrm = fut.result()
                if i + 1 < len(blocks):
                    fut = pool.submit(load, blocks[i + 1])
                yield i, blocks[i], m, nrm
                bar.update(1)

    # Pass 1: range of M Ω (Ω drawn per block).
    ys = [np.zeros((n, l), np.float64) for l in ls]
    for bi, _rc, m, _nrm in stream():
        rng = np.random.default_rng([int(seed), bi])
        for c in range(3):
            ys[c] += m[c] @ rng.standard_normal((m.shape[2], ls[c]), dtype=np.float32)
    qs = [np.linalg.qr(y)[0].astype(np.float32) for y in ys]
    # Power iterations: Y = M (Mᵀ Q).
    for _ in range(int(power_iterations)):
        ys = [np.zeros((n, l), np.float64) for l in ls]
        for _bi, _rc, m, _nrm in stream():
            for c in range(3):
                ys[c] += m[c] @ (m[c].T @ qs[c])
        qs = [np.linalg.qr(y)[0].astype(np.float32) for y in ys]
    # Last pass: projections Bᵀ = Mᵀ Q (T × l), Z = M Bᵀ (N × l) and ‖M_n‖² for the errors.
    bts = [np.zeros((h, w, l), np.float32) for l in ls]
    zs = [np.zeros((n, l), np.float64) for l in ls]
    norms = np.zeros(n, np.float64)
    for _bi, (rows, cols), m, nrm in stream():
        hh, ww = rows.stop - rows.start, cols.stop - cols.start
        norms += nrm
        for c in range(3):
            bt = m[c].T @ qs[c]
            zs[c] += m[c] @ bt
            bts[c][rows, cols] = bt.reshape(hh, ww, -1)
    bar.close()
    abrdf, eigen = [], []
    sq = np.zeros(n, np.float64)
    for c in range(3):
        bt = bts[c].reshape(h * w, -1).astype(np.float64)
        bts[c] = None  # type: ignore[call-overload]
        evals, wv = np.linalg.eigh(bt.T @ bt)
        wk = wv[:, np.argsort(evals)[::-1][: ks[c]]]
        a = qs[c].astype(np.float64) @ wk
        e = bt @ wk
        e16 = cast_images(e, np.float16, f"{where}: eigen-images of opponent channel {c}",
                          hint="scale the BTF's values down before compressing it (float16 eigen-images)")
        d = e16.astype(np.float64) - e
        me = zs[c] @ wk
        sq += np.sum((a @ (e.T @ e + d.T @ d)) * a, axis=1) - 2 * np.sum(a * me, axis=1)
        abrdf.append(a.astype(np.float32))
        eigen.append(e16.reshape(h, w, -1))
    mse = np.maximum(sq + norms, 0.0) / (h * w * 3)
    return BtfFactors(
        directions=np.asarray(src.directions, dtype=np.float64),
        abrdf=abrdf,
        eigen_images=[e.astype(np.float32) for e in eigen],
        psnr_linear_db=float(np.mean(_psnr(mse))),
        psnr_linear_global_db=float(_psnr(np.mean(mse))),
        rms_error=float(np.sqrt(np.mean(mse))),
    )


def _psnr(mse: ArrayLike) -> NDArray[np.float64]:
    # Linear PSNR with peak 1, capped at 100 dB (identical images), as btfscan.evaluate reports it.
    m = np.maximum(np.asarray(mse, dtype=np.float64), 1e-10)
    return 10.0 * np.log10(1.0 / m)


def compress_btf(
    btf_path: str | os.PathLike,
    out_path: str | os.PathLike,
    *,
    components: int = DEFAULT_COMPONENTS,
    chroma_components: int | None = None,
    overwrite: bool = False,
    seed: int = 0,
    progress: bool = True,
) -> Path:
    """Factorise a BTF store (:func:`factorise_btf`) and write it as a factorised store; returns its path.

    The output (a ``.zarr`` folder) is written to ``<out>.partial`` and renamed at the end; an existing
    output is refused unless ``overwrite``.
    """
    from btfscan.io._outputs import check_output
    from btfscan.io._store import open_imageset

    out = Path(out_path)
    if not out.name.endswith(".zarr"):
        raise BtfscanError(f"{out}: a factorised BTF's name must end in '.zarr'")
    check_output(out, force=overwrite, kind="imageset")
    ds = open_imageset(btf_path, kind="btf")
    f = factorise_btf(ds, components=components, chroma_components=chroma_components, seed=seed, progress=progress)
    return write_factorised(
        out,
        f,
        sampling=ds.sampling,
        pixel_pitch_mm=ds.pixel_pitch_mm,
        provenance={"factorised_from": str(ds.path), "source_provenance": ds.provenance},
        overwrite=overwrite,
    )


def write_factorised(
    out_path: str | os.PathLike,
    factors: BtfFactors,
    *,
    sampling: str = "utia81",
    pixel_pitch_mm: float | None = None,
    provenance: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write :class:`BtfFactors` as a factorised BTF store (see the module docstring); returns its path."""
    from btfscan.io._outputs import commit_output, prepare_output
    from btfscan.io._store import FORMAT_NAME, FORMAT_VERSION

    out = Path(out_path)
    if not out.name.endswith(".zarr"):
        raise BtfscanError(f"{out}: a factorised BTF's name must end in '.zarr'")
    part = prepare_output(out, force=overwrite, kind="imageset")
    g = zarr.open_group(str(part), mode="w", zarr_format=3)
    n, h, w, _ = factors.shape
    g.attrs.update(
        {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "complete": False,
            "kind": "btf",
            "layout": LAYOUT,
            "sampling": sampling,
            "height": h,
            "width": w,
            "pixel_pitch_mm": None if pixel_pitch_mm is None else float(pixel_pitch_mm),
            "value_convention": "linear RGB (sRGB primaries, D65); white Lambertian reads cos(theta_i)",
            "colour_space": {"name": "opponent (orthonormal)", "matrix": factors.colour_matrix.tolist()},
            "components": list(factors.components),
            "psnr_linear_db": factors.psnr_linear_db,
            "psnr_linear_global_db": factors.psnr_linear_global_db,
            "rms_error": factors.rms_error,
            "provenance": {"tool": "btfscan", "tool_version": __version__, **(provenance or {})},
        }
    )
    d = g.create_array("directions", shape=factors.directions.shape, dtype=np.float64)
    d[...] = factors.directions
    for c in range(3):
        a = g.create_array(f"abrdf_{c}", shape=factors.abrdf[c].shape, dtype=np.float32)
        a[...] = factors.abrdf[c]
        e = factors.eigen_images[c]
        ea = g.create_array(
            f"eigen_images_{c}", shape=e.shape, dtype=np.float16, chunks=(min(h, 128), min(w, 128), e.shape[2])
        )
        ea[...] = e.astype(np.float16)
    g.attrs["complete"] = True
    return commit_output(part, out, force=overwrite, kind="imageset")


class FactorisedImages:
    """Array-like view (N, H, W, 3) float32 of a factorised BTF: indexing reconstructs on demand."""

    def __init__(self, owner: "FactorisedImageSet"):
        self._o = owner
        n, h, w = owner.n_images, owner.height, owner.width
        self.shape = (n, h, w, 3)
        self.dtype = np.dtype(np.float32)
        self.ndim = 4
        self.chunks = (min(n, 81), min(h, 64), min(w, 64), 3)

    def __len__(self) -> int:
        return self.shape[0]

    def __array__(self, dtype=None, copy=None):
        a = self[...]
        return a if dtype is None else a.astype(dtype)

    def __getitem__(self, key: Any) -> NDArray[np.float32]:
        if not isinstance(key, tuple):
            key = (key,)
        if any(k is Ellipsis for k in key):
            i = next(j for j, k in enumerate(key) if k is Ellipsis)
            key = key[:i] + (slice(None),) * (4 - len(key) + 1) + key[i + 1 :]
        key = key + (slice(None),) * (4 - len(key))
        kn, kr, kc, kch = key
        squeeze = []
        sel = []
        for axis, k in ((1, kr), (2, kc)):
            if isinstance(k, (int, np.integer)):
                size = self.shape[axis]
                if not -size <= k < size:
                    raise IndexError(f"index {k} out of range for axis {axis} of size {size}")
                k = int(k) % size
                sel.append(slice(k, k + 1))
                squeeze.append(axis)
            elif isinstance(k, slice):
                sel.append(k)
            else:
                raise IndexError("factorised images: rows and columns must be integers or slices")
        idx = np.arange(self.shape[0])[kn]
        scalar_n = np.ndim(idx) == 0
        out = self._o._read(np.atleast_1d(idx), sel[0], sel[1])
        if squeeze:
            out = out.squeeze(axis=tuple(squeeze))
        if scalar_n:
            out = out[0]
        return out[..., kch]


class FactorisedImageSet(StoreMetadata):
    """A factorised BTF store opened lazily, with the reading interface of :class:`btfscan.io.ImageSet`."""

    def __init__(self, path: Path, group: zarr.Group):
        self.path = path
        self._group = group
        self.attrs: dict[str, Any] = dict(group.attrs)
        self.directions: NDArray[np.float64] = np.asarray(group["directions"][...], dtype=np.float64)
        self.slice_index = None
        self.abrdf = [np.asarray(group[f"abrdf_{c}"][...], dtype=np.float32) for c in range(3)]
        self._eigen = [group[f"eigen_images_{c}"] for c in range(3)]
        self._cache: list[NDArray[np.float32]] | None = None
        self.colour_matrix = np.asarray(self.attrs["colour_space"]["matrix"], dtype=np.float64)
        self.images = FactorisedImages(self)
        if not np.isfinite(self.directions).all():
            bad = int(np.nonzero(~np.isfinite(self.directions).all(axis=1))[0][0])
            raise BtfscanError(f"{path}: 'directions' row {bad} is not finite ({self.directions[bad].tolist()})")
        for c, a in enumerate(self.abrdf):
            _check_factor(path, f"abrdf_{c}", a)

    def _check_range(self, eigen: list[NDArray[np.float32]]) -> None:
        """Refuse factors whose products could leave float32: the largest |value| any image can take,
        Σ_c |M|_c · Σ_k max_n |A_c[n, k]| · max_texel |E_c[..., k]|, must stay below float32's maximum
        (a damaged or foreign store; the stored BTF's own values are far below)."""
        per_channel = np.zeros(3)
        for c in range(3):
            _check_factor(self.path, f"eigen_images_{c}", eigen[c])
            a = np.abs(self.abrdf[c]).max(axis=0, initial=0).astype(np.float64)
            e = np.abs(eigen[c]).reshape(-1, eigen[c].shape[-1]).max(axis=0, initial=0).astype(np.float64)
            per_channel[c] = float(a @ e) if a.size else 0.0
        # the products pass through the colour matrix row by row: bound each output channel
        largest = float(np.max(np.abs(self.colour_matrix.T) @ per_channel))
        if not largest < FACTOR_RANGE:
            c = int(np.argmax(per_channel))
            raise BtfscanError(f"{self.path}: the products of 'abrdf_{c}' and 'eigen_images_{c}' reach {largest:.3g}, "
                               f"beyond float32 images (at most {FACTOR_RANGE:.3g}); the store is damaged: "
                               "write the factorised BTF again (btfscan compress)")

    @property
    def eigen_images(self) -> list[NDArray[np.float32]]:
        """Per opponent channel the eigen-images (H, W, K_c) as float32 (loaded once)."""
        if self._cache is None:
            try:
                eigen = [np.asarray(e[...], dtype=np.float32) for e in self._eigen]
            except Exception as exc:  # a damaged chunk: zarr and its codecs raise several types
                raise BtfscanError(f"{self.path}: eigen-images unreadable ({type(exc).__name__}: {exc}); "
                                   "write the factorised BTF again") from None
            self._check_range(eigen)
            self._cache = eigen
        return self._cache

    shape = property(lambda self: (int(self.directions.shape[0]), int(self.attrs["height"]), int(self.attrs["width"]), 3))
    layout = property(lambda self: LAYOUT)
    components = property(lambda self: tuple(int(a.shape[1]) for a in self.abrdf))
    slices = property(lambda self: [])

    @property
    def nbytes(self) -> int:
        """Bytes of the stored factors (float32 ABRDF vectors, float16 eigen-images)."""
        return int(sum(a.size * 4 for a in self.abrdf) + sum(int(np.prod(e.shape)) * 2 for e in self._eigen))

    def __repr__(self) -> str:
        return f"FactorisedImageSet({str(self.path)!r}, shape={self.shape}, components={self.components})"

    def _read(self, idx: NDArray[np.int64], rows: slice, cols: slice) -> NDArray[np.float32]:
        return _reconstruct(self.abrdf, self.eigen_images, self.colour_matrix, idx, rows, cols)

    def image(self, n: int) -> NDArray[np.float32]:
        """Image ``n`` as float32 (H, W, 3)."""
        if not -self.n_images <= n < self.n_images:
            raise BtfscanError(f"{self.path}: image index {n} out of range 0..{self.n_images - 1}")
        return self._read(np.array([n]), slice(None), slice(None))[0]

    def index_of(self, theta_i: float, phi_i: float, theta_v: float, phi_v: float, *, tol: float = 1e-3) -> int:
        """Index of the image with exactly these directions (degrees; azimuth ignored at θ = 0)."""
        from btfscan.io._store import ImageSet

        return ImageSet.index_of(self, theta_i, phi_i, theta_v, phi_v, tol=tol)  # type: ignore[arg-type]

    def image_at(self, theta_i: float, phi_i: float, theta_v: float, phi_v: float) -> NDArray[np.float32]:
        """The image for light (θi, φi) and view (θv, φv), in degrees."""
        return self.image(self.index_of(theta_i, phi_i, theta_v, phi_v))

    def texels(self, rows: slice, cols: slice) -> NDArray[np.float32]:
        """All images of a block of texels: float32 (N, h, w, 3)."""
        return self._read(np.arange(self.n_images), rows, cols)

    def sample(self, image_index: ArrayLike, rows: ArrayLike, cols: ArrayLike) -> NDArray[np.float32]:
        """Values at (image, row, column) triples of equal-shape integer arrays: (..., 3) float32.

        Σ_k A_c[n, k]·E_c[row, col, k] per opponent channel, then back to RGB.
        """
        n, r, c = np.broadcast_arrays(*(np.asarray(a, dtype=np.int64) for a in (image_index, rows, cols)))
        if n.size and (n.min() < 0 or n.max() >= self.n_images or r.min() < 0 or r.max() >= self.height
                       or c.min() < 0 or c.max() >= self.width):
            raise BtfscanError(f"{self.path}: sample index outside {self.shape[:3]}")
        e = self.eigen_images
        opp = np.stack(
            [np.einsum("...k,...k->...", self.abrdf[ch][n], e[ch][r, c]) for ch in range(3)], axis=-1
        )
        return (opp @ self.colour_matrix.astype(np.float32)).astype(np.float32, copy=False)

    def to_dask(self, chunks: Any = None):
        """The images as a lazy dask array (N, H, W, 3) float32, reconstructed per chunk."""
        import dask.array as da

        arr = da.from_array(self.images, chunks=self.images.chunks if chunks is None else chunks, asarray=False)
        return arr


#: The largest |value| a factorised BTF's images may reach: float32's maximum with a margin of 10³
#: for the rounding of the float32 sums.
FACTOR_RANGE = float(np.finfo(np.float32).max) / 1e3


def _check_factor(path: Path, name: str, a: NDArray) -> None:
    """A stored factor must be finite (NaN or ±inf would spread through every image of its channel)."""
    bad = ~np.isfinite(a)
    if bad.any():
        raise BtfscanError(f"{path}: '{name}' holds {int(bad.sum())} values that are not finite; expected "
                           "finite factors: the store is damaged, write the factorised BTF again (btfscan compress)")


def open_factorised(path: Path, group: zarr.Group) -> FactorisedImageSet:
    """Check and open a factorised BTF store (called by :func:`btfscan.io.open_imageset`)."""
    attrs = dict(group.attrs)
    for name in ("directions", "abrdf_0", "abrdf_1", "abrdf_2", "eigen_images_0", "eigen_images_1", "eigen_images_2"):
        if name not in group:
            raise BtfscanError(f"{path}: factorised BTF misses array '{name}'")
    for key in ("height", "width", "colour_space"):
        if key not in attrs:
            raise BtfscanError(f"{path}: factorised BTF misses attribute '{key}'")
    cs = attrs["colour_space"]
    try:
        m = np.asarray(cs["matrix"], dtype=np.float64) if isinstance(cs, dict) else None
    except (TypeError, ValueError):
        m = None
    if m is None or m.shape != (3, 3) or not np.isfinite(m).all():
        raise BtfscanError(f"{path}: attribute 'colour_space.matrix' must be a finite 3×3 matrix")
    if not isinstance(attrs["height"], int) or not isinstance(attrs["width"], int):
        raise BtfscanError(f"{path}: attributes 'height' and 'width' must be integers")
    n = group["directions"].shape[0]
    if group["directions"].shape != (n, 4):
        raise BtfscanError(f"{path}: 'directions' has shape {group['directions'].shape}, expected (N, 4)")
    for c in range(3):
        a, e = group[f"abrdf_{c}"], group[f"eigen_images_{c}"]
        if a.shape[0] != n or e.shape[:2] != (attrs["height"], attrs["width"]) or a.shape[1] != e.shape[2]:
            raise BtfscanError(
                f"{path}: abrdf_{c} {a.shape} and eigen_images_{c} {e.shape} disagree with "
                f"{n} directions of {attrs['height']}×{attrs['width']} texels"
            )
    return FactorisedImageSet(path, group)

"""The image-set store: a Zarr v3 group for slice sets and BTFs (``docs/conventions.md``, "Image sets").

Writes go to ``<name>.partial`` with the attribute ``complete = false``; only
:meth:`ImageSetWriter.close` marks the store complete and renames it into
place, so an interrupted write can never be opened as a finished dataset.
An existing store at the target name is replaced only with ``overwrite=True``
and only when btfscan wrote it (:mod:`btfscan.io._outputs`).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from numpy.typing import ArrayLike, NDArray

from btfscan import __version__
from btfscan._errors import BtfscanError
from btfscan.geometry import SliceSpec, circular_difference
from btfscan.io._outputs import PARTIAL_SUFFIX, commit_output, prepare_output

FORMAT_NAME = "btfscan-imageset"
FORMAT_VERSION = 1
KINDS = ("btf", "slices")
SAMPLINGS = ("utia81", "slices", "custom")


def _default_chunks(n: int, h: int, w: int, kind: str) -> tuple[int, int, int, int]:
    # Reconstruction reads all images of a block of texels, viewers read one
    # image: 64×64 texel tiles over a moderate run of images serve both.
    cn = min(n, 81) if kind == "btf" else min(n, 512)
    return (max(cn, 1), min(h, 64), min(w, 64), 3)


COMPRESSIONS = ("auto", "lz4", "none")


def _compressors(compression: str, kind: str) -> Any:
    from zarr.codecs import BloscCodec

    if compression not in COMPRESSIONS:
        raise BtfscanError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
    # A dense BTF is noise-like float16 where lz4 saves only ~25 % of the space
    # but adds ~40 % to the write time of a reconstruction, so "auto" stores BTFs
    # raw and the (small) slice sets compressed.
    if compression == "none" or (compression == "auto" and kind == "btf"):
        return None
    return [BloscCodec(cname="lz4", clevel=3, shuffle="shuffle")]


def cast_images(data: ArrayLike, dtype: Any, where: str, *,
                hint: str = "write float32 (--dtype float32) or lower the exposure") -> NDArray:
    """``data`` as ``dtype``; finite values that the cast turns into ±inf (float16 holds at most
    65504) raise :class:`btfscan.BtfscanError` naming ``where`` (and what to do, ``hint``) instead
    of a NumPy warning.

    >>> cast_images(np.array([1.0, 7e4]), np.float16, "x.zarr")
    Traceback (most recent call last):
    ...
    btfscan._errors.BtfscanError: x.zarr: 1 values (largest 7e+04) overflow float16 (at most 65504); write float32 (--dtype float32) or lower the exposure
    """
    arr = np.asarray(data)
    dt = np.dtype(dtype)
    if dt.kind != "f" or arr.dtype.kind != "f" or dt.itemsize >= arr.dtype.itemsize:
        return arr.astype(dt, copy=False)
    with np.errstate(over="ignore", invalid="ignore"):
        out = arr.astype(dt)
    bad = np.isinf(out)
    if bad.any():
        over = bad & np.isfinite(arr)
        if over.any():
            raise BtfscanError(f"{where}: {int(over.sum())} values (largest {float(np.abs(arr[over]).max()):.3g}) "
                               f"overflow {dt.name} (at most {float(np.finfo(dt).max):.0f}); {hint}")
    return out


def write_region(array: zarr.Array, start: Sequence[int], data: NDArray) -> None:
    """``array[start : start + data.shape] = data``, writing whole uncompressed chunks directly.

    Zarr's generic write path costs about 3× a plain file write for the
    gigabytes a reconstruction produces; for an uncompressed array on a local
    store a chunk file is just the chunk's C-order little-endian bytes, so full
    chunks inside the region are written as files (atomically, via a temporary
    name), edge chunks of the array padded to the chunk shape with the fill value as zarr stores
    them, and only chunks the region covers in part go through zarr.
    """
    data = np.asarray(data, dtype=array.dtype)
    shape, chunks = tuple(array.shape), tuple(array.metadata.chunk_grid.chunk_shape)
    fast = (
        isinstance(array.store, zarr.storage.LocalStore)
        and len(array.metadata.codecs) == 1
        and type(array.metadata.codecs[0]).__name__ == "BytesCodec"
        and (array.dtype.itemsize == 1 or str(array.metadata.codecs[0].endian.value) == "little")
    )
    lo = [int(x) for x in start]
    hi = [a + n for a, n in zip(lo, data.shape)]
    if not fast:
        array[tuple(slice(a, b) for a, b in zip(lo, hi))] = data
        return
    root = Path(array.store.root) / array.path
    ranges = [range(a // c, -(-b // c)) for a, b, c in zip(lo, hi, chunks)]
    for idx in np.ndindex(*(len(r) for r in ranges)):
        cidx = tuple(r[i] for r, i in zip(ranges, idx))
        c_lo = [ci * c for ci, c in zip(cidx, chunks)]
        c_hi = [min(a + c, n) for a, c, n in zip(c_lo, chunks, shape)]
        sel = tuple(slice(a - o, b - o) for a, b, o in zip(c_lo, c_hi, lo))
        covered = all(a >= l and b <= h for a, b, l, h in zip(c_lo, c_hi, lo, hi))
        if not covered:  # the region covers part of the chunk: let zarr merge it with what is there
            array[tuple(slice(max(a, l), min(b, h)) for a, b, l, h in zip(c_lo, c_hi, lo, hi))] = data[
                tuple(slice(max(a, l) - o, min(b, h) - o) for a, b, l, h, o in zip(c_lo, c_hi, lo, hi, lo))
            ]
            continue
        part = data[sel]
        if part.shape != chunks:  # an edge chunk, stored at the full chunk shape: pad with the fill value
            padded = np.full(chunks, array.metadata.fill_value, dtype=array.dtype)
            padded[tuple(slice(0, n) for n in part.shape)] = part
            part = padded
        key = root / array.metadata.chunk_key_encoding.encode_chunk_key(cidx)
        key.parent.mkdir(parents=True, exist_ok=True)
        tmp = key.with_name(key.name + f".tmp{os.getpid()}.{threading.get_ident()}")
        np.ascontiguousarray(part).tofile(tmp)
        os.replace(tmp, key)


class StoreMetadata:
    """What every opened image set (dense or factorised) derives from ``shape`` and its attributes."""

    attrs: dict[str, Any]
    shape: tuple[int, int, int, int]

    @property
    def n_images(self) -> int:
        return self.shape[0]

    @property
    def height(self) -> int:
        return self.shape[1]

    @property
    def width(self) -> int:
        return self.shape[2]

    @property
    def kind(self) -> str:
        return str(self.attrs["kind"])

    @property
    def sampling(self) -> str:
        return str(self.attrs["sampling"])

    @property
    def pixel_pitch_mm(self) -> float | None:
        v = self.attrs.get("pixel_pitch_mm")
        return None if v is None else float(v)

    @property
    def provenance(self) -> dict[str, Any]:
        return dict(self.attrs.get("provenance", {}))


class ImageSet(StoreMetadata):
    """A lazily opened image set. Use :func:`open_imageset` to get one."""

    def __init__(self, path: Path, group: zarr.Group):
        self.path = path
        self._group = group
        self.attrs: dict[str, Any] = dict(group.attrs)
        self.images: zarr.Array = group["images"]  # type: ignore[assignment]
        self.directions: NDArray[np.float64] = np.asarray(group["directions"][...], dtype=np.float64)
        self.slice_index: NDArray[np.int64] | None = (
            np.asarray(group["slice_index"][...], dtype=np.int64) if "slice_index" in group else None
        )

    # --- metadata -----------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int, int]:  # type: ignore[override]
        return tuple(self.images.shape)  # type: ignore[return-value]

    @property
    def slices(self) -> list[SliceSpec]:
        """Per slice (index 0–7 of ``slice_index``) its kind and nominal elevations."""
        return _parse_slices(self.path, self.attrs.get("slices", []))

    def __repr__(self) -> str:
        return f"ImageSet({str(self.path)!r}, kind={self.kind!r}, sampling={self.sampling!r}, shape={self.shape})"

    # --- reading ------------------------------------------------------------------
    def image(self, n: int) -> NDArray[np.float32]:
        """Image ``n`` as float32 (H, W, 3)."""
        if not -self.n_images <= n < self.n_images:
            raise BtfscanError(f"{self.path}: image index {n} out of range 0..{self.n_images - 1}")
        return self._read((n,))

    def _read(self, sel: tuple) -> NDArray[np.float32]:
        try:
            return np.asarray(self.images[sel], dtype=np.float32)
        except Exception as exc:  # a damaged chunk: zarr and its codecs raise several types
            raise BtfscanError(f"{self.path}: array 'images' unreadable at {sel} "
                               f"({type(exc).__name__}: {exc}); write the image set again") from None

    def index_of(self, theta_i: float, phi_i: float, theta_v: float, phi_v: float, *, tol: float = 1e-3) -> int:
        """Index of the image with exactly these directions (degrees; azimuth ignored at θ = 0)."""
        d = self.directions
        ok = (np.abs(d[:, 0] - theta_i) < tol) & (np.abs(d[:, 2] - theta_v) < tol)
        if theta_i > tol:
            ok &= np.abs(circular_difference(d[:, 1], phi_i)) < tol
        if theta_v > tol:
            ok &= np.abs(circular_difference(d[:, 3], phi_v)) < tol
        hit = np.nonzero(ok)[0]
        if hit.size == 0:
            raise BtfscanError(
                f"{self.path}: no image at θi={theta_i}°, φi={phi_i}°, θv={theta_v}°, φv={phi_v}°"
            )
        return int(hit[0])

    def image_at(self, theta_i: float, phi_i: float, theta_v: float, phi_v: float) -> NDArray[np.float32]:
        """The image for light (θi, φi) and view (θv, φv), in degrees."""
        return self.image(self.index_of(theta_i, phi_i, theta_v, phi_v))

    def texels(self, rows: slice, cols: slice) -> NDArray[np.float32]:
        """All images of a block of texels: float32 (N, h, w, 3)."""
        return self._read((slice(None), rows, cols, slice(None)))

    def sample(self, image_index: ArrayLike, rows: ArrayLike, cols: ArrayLike) -> NDArray[np.float32]:
        """Values (..., 3) float32 at integer index arrays of equal shape (image, texel row, texel column).

        The BTF access protocol of the renderer (``docs/rendering.md``); the images are read into
        memory (float16) on the first call.
        """
        dense = getattr(self, "_dense", None)
        if dense is None:
            dense = self._dense = np.asarray(self.images[...], dtype=np.float16)
        return dense[np.asarray(image_index), np.asarray(rows), np.asarray(cols)].astype(np.float32)

    def to_dask(self, chunks: Any = None):
        """The images as a lazy dask array (N, H, W, 3)."""
        import dask.array as da

        arr = da.from_zarr(self.images)
        return arr if chunks is None else arr.rechunk(chunks)


class ImageSetWriter:
    """Writes an image set to ``<path>.partial`` and renames it into place on :meth:`close`.

    Use as a context manager; an exception inside the block leaves only the
    ``.partial`` folder, which :func:`open_imageset` refuses.
    """

    def __init__(self, path: Path, group: zarr.Group, *, overwrite: bool = False):
        self.path = path
        self.partial_path = Path(str(path) + PARTIAL_SUFFIX)
        self._overwrite = bool(overwrite)
        self._group = group
        self.images: zarr.Array = group["images"]  # type: ignore[assignment]
        self.closed = False

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return tuple(self.images.shape)  # type: ignore[return-value]

    def write(self, start: int, images: ArrayLike) -> None:
        """Write images ``start .. start + len(images)``, each (H, W, 3)."""
        arr = np.asarray(images)
        n, h, w = self.shape[:3]
        if arr.ndim != 4 or arr.shape[1:] != (h, w, 3):
            raise BtfscanError(f"{self.path}: images to write must be (n, {h}, {w}, 3), got {arr.shape}")
        if start < 0 or start + arr.shape[0] > n:
            raise BtfscanError(f"{self.path}: images {start}..{start + arr.shape[0] - 1} exceed the {n} images")
        self.images[start : start + arr.shape[0]] = cast_images(
            arr, self.images.dtype, f"{self.path}: images {start}..{start + arr.shape[0] - 1}")

    def write_block(self, rows: slice, cols: slice, block: ArrayLike) -> None:
        """Write all images of a block of texels: (N, h, w, 3)."""
        r0 = rows.start or 0
        c0 = cols.start or 0
        arr = cast_images(block, self.images.dtype, f"{self.path}: texels from row {r0}, column {c0}")
        write_region(self.images, (0, r0, c0, 0), arr)

    def update_attrs(self, **attrs: Any) -> None:
        self._group.attrs.update(attrs)

    def add_array(self, name: str, data: ArrayLike) -> None:
        """Store an extra array (e.g. fitted parameter maps) in the group."""
        data = np.asarray(data)
        arr = self._group.create_array(name, shape=data.shape, dtype=data.dtype, overwrite=True)
        arr[...] = data

    def close(self) -> Path:
        """Mark complete and move into place; returns the final path."""
        if self.closed:
            return self.path
        self._group.attrs["images_chunks"] = _count_chunks(self.partial_path / "images")
        self._group.attrs["complete"] = True
        commit_output(self.partial_path, self.path, force=self._overwrite, kind="imageset")
        self.closed = True
        return self.path

    def abort(self) -> None:
        """Leave the incomplete store behind under its ``.partial`` name."""
        self.closed = True

    def __enter__(self) -> "ImageSetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _check_path(path: str | os.PathLike) -> Path:
    p = Path(path)
    if not p.name.endswith(".zarr"):
        raise BtfscanError(f"{p}: an image set's name must end in '.zarr'")
    return p


def create_imageset(
    path: str | os.PathLike,
    *,
    directions: ArrayLike,
    height: int,
    width: int,
    kind: str,
    sampling: str,
    dtype: str | np.dtype = "float16",
    pixel_pitch_mm: float | None = None,
    provenance: Mapping[str, Any] | None = None,
    slice_index: ArrayLike | None = None,
    slices: Sequence[SliceSpec] | None = None,
    chunks: tuple[int, int, int, int] | None = None,
    compression: str = "auto",
    extra_attrs: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> ImageSetWriter:
    """Start writing an image set; any stale ``.partial`` of the same name is removed.

    An existing store at ``path`` is refused unless ``overwrite`` is true, and even
    then only a btfscan image set is replaced (never a foreign folder or a file);
    see ``docs/conventions.md``, "Outputs".
    """
    p = _check_path(path)
    codecs = _compressors(compression, kind)
    if kind not in KINDS:
        raise BtfscanError(f"kind must be one of {', '.join(map(repr, KINDS))}, got {kind!r}")
    if sampling not in SAMPLINGS:
        raise BtfscanError(f"sampling must be one of {', '.join(map(repr, SAMPLINGS))}, got {sampling!r}")
    dt = np.dtype(dtype)
    if dt not in (np.float16, np.float32):
        raise BtfscanError(f"image dtype must be float16 or float32, got {dt}")
    dirs = np.asarray(directions, dtype=np.float64)
    if dirs.ndim != 2 or dirs.shape[1] != 4:
        raise BtfscanError(f"directions must be (N, 4) rows θi, φi, θv, φv, got shape {dirs.shape}")
    n = dirs.shape[0]
    if kind == "slices":
        if slice_index is None or slices is None:
            raise BtfscanError("a slice set needs slice_index (per image) and slices (per slice)")
    if slice_index is not None:
        si = np.asarray(slice_index, dtype=np.int64)
        if si.shape != (n,):
            raise BtfscanError(f"slice_index must have one entry per image ({n}), got shape {si.shape}")
        if slices is not None and (si.min(initial=0) < 0 or si.max(initial=0) >= len(slices)):
            raise BtfscanError(f"slice_index values must lie in 0..{len(slices) - 1}")
    partial = prepare_output(p, force=overwrite, kind="imageset")
    group = zarr.open_group(str(partial), mode="w", zarr_format=3)
    attrs: dict[str, Any] = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "complete": False,
        "kind": kind,
        "sampling": sampling,
        "pixel_pitch_mm": None if pixel_pitch_mm is None else float(pixel_pitch_mm),
        "value_convention": "linear RGB (sRGB primaries, D65); white Lambertian reads cos(theta_i)",
        "provenance": {"tool": "btfscan", "tool_version": __version__, **(provenance or {})},
    }
    if slices is not None:
        attrs["slices"] = [s.to_dict() for s in slices]
    attrs.update(extra_attrs or {})
    group.attrs.update(attrs)
    group.create_array(
        "images",
        shape=(n, int(height), int(width), 3),
        dtype=dt,
        chunks=chunks or _default_chunks(n, int(height), int(width), kind),
        compressors=codecs,
        fill_value=0,
    )
    d = group.create_array("directions", shape=dirs.shape, dtype=np.float64)
    d[...] = dirs
    if slice_index is not None:
        s = group.create_array("slice_index", shape=(n,), dtype=np.int8)
        s[...] = np.asarray(slice_index, dtype=np.int8)
    return ImageSetWriter(p, group, overwrite=overwrite)


def write_imageset(path: str | os.PathLike, images: ArrayLike, directions: ArrayLike, **kwargs: Any) -> Path:
    """Write a whole in-memory image set (N, H, W, 3) at once; returns its path."""
    arr = np.asarray(images)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise BtfscanError(f"images must be (N, H, W, 3), got shape {arr.shape}")
    with create_imageset(path, directions=directions, height=arr.shape[1], width=arr.shape[2], **kwargs) as w:
        if np.asarray(directions).shape[0] != arr.shape[0]:
            raise BtfscanError(f"{len(directions)} directions for {arr.shape[0]} images")
        w.write(0, arr)
    return w.path


def open_imageset(path: str | os.PathLike, *, kind: str | None = None) -> ImageSet:
    """Open an image set lazily, checking that it is complete and consistent.

    ``kind`` (``"btf"`` or ``"slices"``), if given, is required of the store.
    """
    p = Path(path)
    if not p.exists():
        partial = Path(str(p) + PARTIAL_SUFFIX)
        hint = f" (an interrupted write left {partial.name}; run the command again)" if partial.exists() else ""
        raise BtfscanError(f"{p}: no such image set{hint}")
    if not p.is_dir():
        raise BtfscanError(f"{p}: not an image set (expected a Zarr v3 folder ending in .zarr)")
    try:
        group = zarr.open_group(str(p), mode="r")
    except Exception as exc:  # zarr raises several types for non-stores
        raise BtfscanError(f"{p}: not a Zarr group ({type(exc).__name__}: {exc})") from None
    try:
        return _open_checked(p, group, kind)
    except BtfscanError:
        raise
    except Exception as exc:  # damaged metadata of an array: zarr raises several types
        raise BtfscanError(f"{p}: damaged image set ({type(exc).__name__}: {exc}); write it again") from None


def _count_chunks(folder: Path) -> int:
    """Chunk files of a Zarr v3 array folder (its ``zarr.json`` excluded)."""
    return sum(len([f for f in files if f != "zarr.json"]) for _, _, files in os.walk(folder))


def _parse_slices(path: Path, slices: Any) -> list[SliceSpec]:
    try:
        return [SliceSpec.from_dict(d) for d in slices]
    except (KeyError, TypeError, ValueError) as exc:
        raise BtfscanError(f"{path}: attribute 'slices' is malformed ({type(exc).__name__}: {exc}); expected "
                           "a list of {kind, theta_i, theta_v, arm_offset}") from None


def _open_checked(p: Path, group: zarr.Group, kind: str | None) -> ImageSet:
    attrs = dict(group.attrs)
    if attrs.get("format") != FORMAT_NAME:
        raise BtfscanError(f"{p}: not a btfscan image set (attribute 'format' is {attrs.get('format')!r})")
    if not attrs.get("complete", False):
        raise BtfscanError(f"{p}: incomplete image set (its write was interrupted); write it again")
    if attrs.get("layout") == "factorised-svd":  # a compressed BTF (btfscan.io._factorised)
        from btfscan.io._factorised import open_factorised

        if kind is not None and kind != "btf":
            raise BtfscanError(f"{p}: expected a {kind!r} image set, this one is a factorised BTF")
        return open_factorised(p, group)  # type: ignore[return-value]
    for name in ("images", "directions"):
        if name not in group:
            raise BtfscanError(f"{p}: missing array '{name}'")
    images, dirs = group["images"], group["directions"]
    if images.ndim != 4 or images.shape[-1] != 3:
        raise BtfscanError(f"{p}: 'images' must be (N, H, W, 3), got shape {images.shape}")
    if dirs.shape != (images.shape[0], 4):
        raise BtfscanError(
            f"{p}: 'directions' has shape {dirs.shape}, expected ({images.shape[0]}, 4) to match 'images'"
        )
    if "slice_index" in group and group["slice_index"].shape != (images.shape[0],):
        raise BtfscanError(
            f"{p}: 'slice_index' has shape {group['slice_index'].shape}, expected ({images.shape[0]},)"
        )
    if attrs.get("kind") not in KINDS:
        raise BtfscanError(f"{p}: attribute 'kind' is {attrs.get('kind')!r}, expected one of {KINDS}")
    if kind is not None and attrs["kind"] != kind:
        raise BtfscanError(f"{p}: expected a {kind!r} image set, this one is {attrs['kind']!r}")
    if attrs["kind"] == "slices" and ("slice_index" not in group or "slices" not in attrs):
        raise BtfscanError(f"{p}: a slice set needs 'slice_index' and the 'slices' attribute")
    if images.dtype.kind != "f":
        raise BtfscanError(f"{p}: 'images' has dtype {images.dtype}, expected float16 or float32")
    expected = attrs.get("images_chunks")
    if expected is not None and _count_chunks(p / "images") != expected:
        raise BtfscanError(f"{p}: 'images' has {_count_chunks(p / 'images')} chunk files, its write left "
                           f"{expected}: the image set was damaged after it was written; write it again")
    ds = ImageSet(p, group)
    if not np.isfinite(ds.directions).all():
        bad = int(np.nonzero(~np.isfinite(ds.directions).all(axis=1))[0][0])
        raise BtfscanError(f"{p}: 'directions' row {bad} is not finite ({ds.directions[bad].tolist()})")
    if ds.slice_index is not None and attrs["kind"] == "slices":
        n_sl = len(_parse_slices(p, attrs.get("slices", [])))
        if ds.slice_index.size and (ds.slice_index.min() < 0 or ds.slice_index.max() >= n_sl):
            raise BtfscanError(f"{p}: 'slice_index' values must lie in 0..{n_sl - 1} (the 'slices' attribute)")
    return ds

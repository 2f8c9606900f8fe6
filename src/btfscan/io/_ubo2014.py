"""Bonn University's UBO2014 ``.btf`` files: the factorised (FMF, DFMF) variants, both directions.

The Bonn BTF database (UBO2014) ships BTFs as one little-endian binary file holding
a singular-value factorisation of the BTF matrix; the PyPI reader ``btf-extractor``
and Bonn's ``btflib`` open it. btfscan writes the full-matrix-factorised variant
``FMF1`` and reads ``FMF0``, ``FMF1`` and the per-channel ``DFMF`` variant
(``docs/formats.md`` has the byte layout, the conventions and a worked example).

Layout (all integers uint32, all angles float32 radians):

1. signature ``!FMF12FCE`` (``FMF1``), ``!FMF06FC`` (``FMF0``) or ``!DFMF08FC`` (``DFMF``),
   optionally followed by ``R`` (a list of local-frame rotations follows the sizes);
2. meta block: its size, its version, three 80-byte text fields (setup, sensor,
   light source), pixels per mm (float32), an RGB scale (3 × float32); version > 1 a
   cosine flag (1: the data include cos θi), > 2 an XML string (length + bytes),
   > 3 the channel names (count, then length + bytes each);
3. the views: count, then per view (θv, φv), its light count and the lights
   (θi, φi) (every view repeats the list; readers use the first);
4. width and height in texels; with ``R`` the rotation count and 3 × 3 float32 matrices;
5. ``FMF1`` only: an extension version byte, ≥ 1 the dynamic-range-reduction flag
   (1: the factors describe ``log(value + 1e-5)``), ≥ 2 a height map (width, height, uint16 halves);
6. ``FMF0/FMF1``: K, the scalar size (2, 4 or 8 bytes: half, float, double), K again,
   rows = C·nL·nV, columns = width·height, the K singular values, U (rows × K, row-major)
   and S·V (columns × K). Value of channel c, light l, view v, texel t is
   ``Σ_k U[(v·nL + l)·C + c, k] · SxV[t, k]``.
   ``DFMF``: K, a colour model (int32), a colour mean (3 floats) and matrix (3 × 3), then
   per channel: scalar size (1 byte), K_c, rows = nL·nV, columns, singular values, U, S·V;
   the channels are a colour model's (0 RGB, 1 YUV, 3 PCA, 4 YCoCg, 9–12 logarithmic YUV
   or RGB) and are converted to RGB after the product.

Conventions (``docs/conventions.md``): btfscan's sample frame (+x right, +y up, θ from the
normal, φ counter-clockwise from +x) is the format's; texel ``t = y·width + x`` counts rows from
the *bottom* edge (``btf-extractor`` flips them so that its image row 0 is the top, as btfscan's);
channels are R, G, B (``btf-extractor`` returns them as B, G, R). The direction order, view
outer and light inner, is btfscan's image order (paper §III-A; the UTIA 81 × 81 sampling).

>>> import tempfile, os
>>> ang = np.array([[0.0, 0.0], [45.0, 90.0]])          # two lights = two views, (θ, φ) degrees
>>> u = np.ones((3 * 4, 1)); sxv = np.array([[1.0], [2.0]])  # rank one; file texel 0 = bottom row
>>> p = write_ubo2014(os.path.join(tempfile.mkdtemp(), "t.btf"), lights=ang, views=ang, width=1, height=2,
...                   planes=[(np.ones(1), u, sxv)])
>>> b = read_ubo2014(p)
>>> b.variant, b.shape, b.images([3])[0, :, 0, 0].tolist()   # row 0 (top) is the file's last texel
('FMF1', (4, 2, 1, 3), [2.0, 1.0])
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan import __version__
from btfscan._errors import BtfscanError

#: The variants' signatures (without the optional trailing ``R``).
SIGNATURES = {"FMF1": b"!FMF12FCE", "FMF0": b"!FMF06FC", "DFMF": b"!DFMF08FC"}
#: The offset ε of the logarithmic encodings, ``log(value + ε)`` (the readers' constant).
DRR_EPS = 1e-5
#: Colour models of the DFMF variant that btfscan decodes (btflib's numbering).
COLOUR_MODELS = {0: "RGB", 1: "YUV", 3: "PCA", 4: "YCoCg", 9: "Ylog-UV", 10: "Ylog-Ulog-Vlog",
                 11: "Ylog-U/Y-V/Y", 12: "log-RGB"}
_SCALARS = {2: np.dtype("<f2"), 4: np.dtype("<f4"), 8: np.dtype("<f8")}
_DTYPES = {"float16": 2, "float32": 4, "float64": 8}
_YUV2RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])
_YCOCG2RGB = np.array([[1.0, 1.0, -1.0], [1.0, 0.0, 1.0], [1.0, -1.0, -1.0]])
_META_FIXED = 4 + 4 + 3 * 80 + 4 + 12
_MAX_CHANNELS = 64
DEFAULT_COMPONENTS = 32


@dataclass
class Ubo2014Btf:
    """A UBO2014 file read into memory (:func:`read_ubo2014`): the factors and the metadata.

    ``lights`` (nL, 2) and ``views`` (nV, 2) are (θ, φ) in degrees; ``planes`` holds, per
    factorised matrix, ``(S, U, SxV)`` as float32 in the file's order (one plane for FMF, one per
    channel for DFMF). :meth:`images` decodes linear RGB images in btfscan's orientation.
    """

    path: Path
    variant: str
    width: int
    height: int
    lights: NDArray[np.float64]
    views: NDArray[np.float64]
    planes: list[tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]]
    channel_names: list[str] = field(default_factory=lambda: ["R", "G", "B"])
    meta_version: int = 1
    cosine_flag: int = 0
    xml: str = ""
    pixels_per_mm: float = 0.0
    rgb_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    text: dict[str, str] = field(default_factory=dict)
    rotations: int = 0
    dynamic_range_reduction: int = 0
    height_map: NDArray[np.float32] | None = None
    colour_model: int = 0
    colour_mean: NDArray[np.float32] = field(default_factory=lambda: np.zeros(3, np.float32))
    colour_matrix: NDArray[np.float32] = field(default_factory=lambda: np.eye(3, dtype=np.float32))
    scalar_size: int = 4
    _top_down: list[NDArray[np.float32]] | None = field(default=None, repr=False, compare=False)

    @property
    def n_images(self) -> int:
        return len(self.lights) * len(self.views)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (self.n_images, self.height, self.width, 3)

    @property
    def components(self) -> tuple[int, ...]:
        return tuple(int(p[1].shape[1]) for p in self.planes)

    @property
    def directions(self) -> NDArray[np.float64]:
        """(nV·nL, 4) rows (θi, φi, θv, φv) in degrees, view outer and light inner."""
        nl, nv = len(self.lights), len(self.views)
        return np.concatenate([np.tile(self.lights, (nv, 1)), np.repeat(self.views, nl, axis=0)], axis=1)

    @property
    def attributes(self) -> dict[str, Any]:
        """What btfscan wrote into the XML string (empty for files from elsewhere)."""
        return _parse_xml(self.xml)

    def images(self, index: ArrayLike | slice) -> NDArray[np.float32]:
        """Images ``index`` (image n = view·nL + light) as linear RGB float32 (n, H, W, 3), row 0 at the top.

        The product of the factors, then the file's dynamic-range reduction or colour model
        undone (btflib's definitions, see ``docs/formats.md``).
        """
        idx = np.arange(self.n_images)[index] if isinstance(index, slice) else np.asarray(index, np.int64).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_images):
            raise BtfscanError(f"{self.path}: image index out of range 0..{self.n_images - 1}")
        n, h, w = idx.size, self.height, self.width
        if self._top_down is None:  # S·V with btfscan's texel order (row 0 at the top), transposed
            self._top_down = [np.ascontiguousarray(sxv.reshape(h, w, -1)[::-1].reshape(h * w, -1).T)
                              for _, _, sxv in self.planes]
        with np.errstate(over="ignore", invalid="ignore"):
            if self.variant == "DFMF":
                chans = [(u[idx] @ vt) for (_, u, _), vt in zip(self.planes, self._top_down)]  # (n, T) each
                vals = np.stack(chans, axis=-1).reshape(n, h, w, 3)
            else:
                u, vt = self.planes[0][1], self._top_down[0]
                k = u.shape[1]
                ub = u.reshape(self.n_images, 3, k)[idx].reshape(n * 3, k)
                vals = (ub @ vt).reshape(n, 3, h, w).transpose(0, 2, 3, 1)
            if self.variant != "DFMF" and self.dynamic_range_reduction:
                vals = np.exp(vals) - DRR_EPS
            elif self.variant == "DFMF" and self.colour_model:
                vals = _to_rgb(vals, self.colour_model, self.colour_mean, self.colour_matrix)
        return np.ascontiguousarray(vals, dtype=np.float32)


def _to_rgb(v: NDArray, model: int, mean: NDArray, matrix: NDArray) -> NDArray:
    """Decorrelated channels (..., 3) to RGB, as btflib defines the colour models."""
    v = np.array(v, dtype=np.float32)
    if model in (9, 10, 11):
        y = np.exp(v[..., 0]) - DRR_EPS
        if model == 10:
            v[..., 1:] = np.sign(v[..., 1:]) * np.exp(np.abs(v[..., 1:]) + np.log(DRR_EPS))
        elif model == 11:
            v[..., 1:] *= (y + DRR_EPS)[..., None]
        v[..., 0] = y
    if model in (1, 9, 10, 11):
        return v @ _YUV2RGB.T.astype(np.float32)
    if model == 4:
        return v @ _YCOCG2RGB.T.astype(np.float32)
    if model == 3:
        return v @ np.asarray(matrix, np.float32) + np.asarray(mean, np.float32)
    if model == 12:
        return np.exp(v) - DRR_EPS
    return v


# --------------------------------------------------------------------------------------- reading
class _Cursor:
    """Bounded reads from a file: a clear error instead of a short read."""

    def __init__(self, fh: BinaryIO, path: Path):
        self.fh, self.path = fh, path
        fh.seek(0, os.SEEK_END)
        self.size = fh.tell()
        fh.seek(0)

    @property
    def pos(self) -> int:
        return self.fh.tell()

    def need(self, n: int, what: str) -> None:
        left = self.size - self.pos
        if n > left:
            raise BtfscanError(f"{self.path}: truncated file: {what} needs {n} bytes at offset {self.pos}, "
                               f"{left} left")

    def raw(self, n: int, what: str) -> bytes:
        self.need(n, what)
        return self.fh.read(n)

    def u8(self, what: str) -> int:
        return self.raw(1, what)[0]

    def u32(self, what: str) -> int:
        return int(np.frombuffer(self.raw(4, what), "<u4")[0])

    def i32(self, what: str) -> int:
        return int(np.frombuffer(self.raw(4, what), "<i4")[0])

    def array(self, dtype: Any, count: int, what: str) -> NDArray:
        dt = np.dtype(dtype)
        self.need(count * dt.itemsize, what)
        a = np.fromfile(self.fh, dtype=dt, count=count)
        if a.size != count:
            raise BtfscanError(f"{self.path}: truncated file: {what}")
        return a


def _text(b: bytes) -> str:
    return b.split(b"\0", 1)[0].decode("latin-1").strip()


def _angles(a: NDArray, path: Path, what: str) -> NDArray[np.float64]:
    a = np.asarray(a, np.float64).reshape(-1, 2)
    if not np.all(np.isfinite(a)):
        raise BtfscanError(f"{path}: {what}: direction angles are not finite numbers")
    deg = np.degrees(a)
    if np.any(deg[:, 0] < -0.01) or np.any(deg[:, 0] > 90.01):
        raise BtfscanError(f"{path}: {what}: an elevation θ lies outside 0..90° "
                           f"({deg[:, 0].min():.3f}..{deg[:, 0].max():.3f}°), expected directions above the sample")
    deg[:, 0] = np.clip(deg[:, 0], 0.0, 90.0)
    deg[:, 1] = np.mod(deg[:, 1], 360.0)
    return deg


def _factor(cur: _Cursor, dt: np.dtype, rows: int, k: int, what: str) -> NDArray[np.float32]:
    a = cur.array(dt, rows * k, what).reshape(rows, k).astype(np.float32)
    if not np.all(np.isfinite(a)):
        raise BtfscanError(f"{cur.path}: {what} holds values that are not finite numbers")
    return a


def read_ubo2014(path: str | os.PathLike) -> Ubo2014Btf:
    """Read a UBO2014 ``.btf`` file (variants ``FMF0``, ``FMF1``, ``DFMF``) into memory.

    Truncated or inconsistent files raise :class:`btfscan.BtfscanError` naming the file and
    the field at fault. See the module docstring and ``docs/formats.md`` for the layout.
    """
    p = Path(path)
    try:
        fh = open(p, "rb")
    except OSError as exc:
        raise BtfscanError(f"{p}: cannot open ({exc.strerror})") from None
    with fh:
        cur = _Cursor(fh, p)
        head = cur.fh.read(10)
        variant = next((v for v, s in SIGNATURES.items() if head.startswith(s)), None)
        if variant is None:
            raise BtfscanError(f"{p}: not a UBO2014 factorised BTF (signature {head[:10]!r}; expected "
                               "!FMF12FCE, !FMF06FC or !DFMF08FC)")
        sig = SIGNATURES[variant]
        cur.fh.seek(len(sig))
        rotations_flag = cur.size > len(sig) and head[len(sig):len(sig) + 1] == b"R"
        if rotations_flag:
            cur.fh.seek(len(sig) + 1)
        b = Ubo2014Btf(path=p, variant=variant, width=0, height=0, lights=np.zeros((0, 2)),
                       views=np.zeros((0, 2)), planes=[])
        _read_meta(cur, b)
        _read_sampling(cur, b)
        if rotations_flag:
            nr = cur.u32("rotation count")
            cur.need(nr * 36, "rotations")
            cur.fh.seek(nr * 36, os.SEEK_CUR)
            b.rotations = nr
        if variant == "DFMF":
            _read_dfmf(cur, b)
        else:
            _read_fmf(cur, b, extended=variant == "FMF1")
        left = cur.size - cur.pos
        if left:
            raise BtfscanError(f"{p}: {left} bytes after the factors; the header's sizes do not match the file")
    return b


def _read_meta(cur: _Cursor, b: Ubo2014Btf) -> None:
    start = cur.pos
    size = cur.u32("meta block size")
    b.meta_version = cur.u32("meta block version")
    fixed = cur.raw(_META_FIXED - 8, "meta block")
    b.text = {k: _text(fixed[i * 80:(i + 1) * 80]) for i, k in enumerate(("measurement_setup", "image_sensor",
                                                                       "light_source"))}
    floats = np.frombuffer(fixed[240:256], "<f4").astype(np.float64)
    b.pixels_per_mm = float(floats[0])
    b.rgb_scale = tuple(float(x) for x in floats[1:4])  # type: ignore[assignment]
    if b.meta_version > 1:
        b.cosine_flag = cur.u32("cosine flag")
    if b.meta_version > 2:
        n = cur.u32("XML length")
        b.xml = cur.raw(n, "XML string").decode("utf-8", errors="replace")
    if b.meta_version > 3:
        nc = cur.u32("channel count")
        if not 1 <= nc <= _MAX_CHANNELS:
            raise BtfscanError(f"{cur.path}: channel count {nc} in the meta block; expected 1..{_MAX_CHANNELS}")
        b.channel_names = [_text(cur.raw(cur.u32("channel name length"), "channel name")) for _ in range(nc)]
    if cur.pos - start != size:
        raise BtfscanError(f"{cur.path}: meta block is {cur.pos - start} bytes but its header says {size}")
    if len(b.channel_names) != 3:
        raise BtfscanError(f"{cur.path}: {len(b.channel_names)} channels {b.channel_names}; btfscan reads "
                           "three-channel (RGB or a colour model's) BTFs")


def _read_sampling(cur: _Cursor, b: Ubo2014Btf) -> None:
    nv = cur.u32("view count")
    if nv == 0:
        raise BtfscanError(f"{cur.path}: the view list is empty")
    cur.need(nv * 12, "view list")
    views = np.zeros((nv, 2), np.float32)
    lights = None
    for v in range(nv):
        views[v] = cur.array("<f4", 2, f"view {v}")
        nl = cur.u32(f"light count of view {v}")
        if lights is None:
            if nl == 0:
                raise BtfscanError(f"{cur.path}: view 0 has no lights")
            lights = cur.array("<f4", 2 * nl, "light list").reshape(nl, 2)
        elif nl != len(lights):
            raise BtfscanError(f"{cur.path}: view {v} has {nl} lights, view 0 {len(lights)}; the format "
                               "needs the same light list for every view")
        else:
            cur.need(8 * nl, f"lights of view {v}")
            cur.fh.seek(8 * nl, os.SEEK_CUR)
    b.views = _angles(views, cur.path, "view list")
    b.lights = _angles(lights, cur.path, "light list")
    b.width = cur.u32("width")
    b.height = cur.u32("height")
    if b.width == 0 or b.height == 0:
        raise BtfscanError(f"{cur.path}: texture size {b.width}×{b.height}; expected at least one texel")


def _scalar(cur: _Cursor, size: int, what: str) -> np.dtype:
    if size not in _SCALARS:
        raise BtfscanError(f"{cur.path}: {what}: scalar size {size} bytes; expected 2 (half), 4 (float) or 8 (double)")
    return _SCALARS[size]


def _read_fmf(cur: _Cursor, b: Ubo2014Btf, *, extended: bool) -> None:
    if extended:
        ext = cur.u8("extension version")
        if ext >= 1:
            b.dynamic_range_reduction = cur.u32("dynamic-range-reduction flag")
        if ext >= 2:
            hw, hh = cur.u32("height map width"), cur.u32("height map height")
            if hw and hh:
                b.height_map = cur.array("<f2", hw * hh, "height map").reshape(hh, hw).astype(np.float32)
        if ext >= 3:
            raise BtfscanError(f"{cur.path}: FMF1 extension version {ext}; known versions are 0..2")
    k0 = cur.u32("component count")
    dt = _scalar(cur, cur.u8("scalar size"), "factors")
    b.scalar_size = dt.itemsize
    k1 = cur.u32("component count (repeated)")
    if k0 != k1 or k0 == 0:
        raise BtfscanError(f"{cur.path}: component counts {k0} and {k1}; expected the same positive count twice")
    rows, cols = cur.u32("row count"), cur.u32("column count")
    if rows == 3 * b.width * b.height and cols == b.n_images and rows != cols:
        raise BtfscanError(f"{cur.path}: U is indexed by texels and S·V by directions (btflib's transposed "
                           "layout); btfscan and btf-extractor read the layout with U indexed by directions")
    if rows != 3 * b.n_images:
        raise BtfscanError(f"{cur.path}: U has {rows} rows; expected channels × lights × views = "
                           f"3 × {len(b.lights)} × {len(b.views)} = {3 * b.n_images}")
    if cols != b.width * b.height:
        raise BtfscanError(f"{cur.path}: S·V has {cols} rows; expected width × height = {b.width * b.height}")
    cur.need((k0 + (rows + cols) * k0) * dt.itemsize, "factors")
    s = cur.array(dt, k0, "singular values").astype(np.float32)
    u = _factor(cur, dt, rows, k0, "U")
    sxv = _factor(cur, dt, cols, k0, "S·V")
    b.planes = [(s, u, sxv)]


def _read_dfmf(cur: _Cursor, b: Ubo2014Btf) -> None:
    cur.u32("component count")
    b.colour_model = cur.i32("colour model")
    if b.colour_model not in COLOUR_MODELS:
        raise BtfscanError(f"{cur.path}: colour model {b.colour_model}; btfscan decodes "
                           + ", ".join(f"{k} ({v})" for k, v in COLOUR_MODELS.items()))
    b.colour_mean = cur.array("<f4", 3, "colour mean").astype(np.float32)
    b.colour_matrix = cur.array("<f4", 9, "colour matrix").reshape(3, 3).astype(np.float32)
    if not (np.all(np.isfinite(b.colour_mean)) and np.all(np.isfinite(b.colour_matrix))):
        raise BtfscanError(f"{cur.path}: colour mean or matrix holds values that are not finite numbers")
    for c in range(3):
        dt = _scalar(cur, cur.u8(f"scalar size of channel {c}"), f"channel {c}")
        if c and dt.itemsize != b.scalar_size:
            raise BtfscanError(f"{cur.path}: channel {c} has {dt.itemsize}-byte scalars, channel 0 "
                               f"{b.scalar_size}; the readers need one scalar size")
        b.scalar_size = dt.itemsize
        k = cur.u32(f"component count of channel {c}")
        rows, cols = cur.u32(f"row count of channel {c}"), cur.u32(f"column count of channel {c}")
        if k == 0:
            raise BtfscanError(f"{cur.path}: channel {c} has no components")
        if rows != b.n_images:
            raise BtfscanError(f"{cur.path}: channel {c}: U has {rows} rows; expected lights × views = "
                               f"{len(b.lights)} × {len(b.views)} = {b.n_images}")
        if cols != b.width * b.height:
            raise BtfscanError(f"{cur.path}: channel {c}: S·V has {cols} rows; expected width × height = "
                               f"{b.width * b.height}")
        cur.need((k + (rows + cols) * k) * dt.itemsize, f"factors of channel {c}")
        s = cur.array(dt, k, f"singular values of channel {c}").astype(np.float32)
        u = _factor(cur, dt, rows, k, f"U of channel {c}")
        sxv = _factor(cur, dt, cols, k, f"S·V of channel {c}")
        b.planes.append((s, u, sxv))


# --------------------------------------------------------------------------------------- writing
def _xml(attrs: dict[str, Any]) -> str:
    root = ET.Element("btfscan", version=__version__)
    ET.SubElement(root, "attributes").text = json.dumps(attrs, default=float)
    return ET.tostring(root, encoding="unicode")


def _parse_xml(text: str) -> dict[str, Any]:
    try:
        root = ET.fromstring(text)
        node = root.find("attributes") if root.tag == "btfscan" else None
        out = json.loads(node.text or "{}") if node is not None else {}
        return out if isinstance(out, dict) else {}
    except (ET.ParseError, ValueError, TypeError):
        return {}


def _fixed_text(s: str) -> bytes:
    return s.encode("latin-1", errors="replace")[:79].ljust(80, b"\0")


def write_ubo2014(
    path: str | os.PathLike,
    *,
    lights: ArrayLike,
    views: ArrayLike,
    width: int,
    height: int,
    planes: Sequence[tuple[ArrayLike, ArrayLike, ArrayLike]],
    variant: str = "FMF1",
    dtype: str = "float32",
    dynamic_range_reduction: bool = False,
    colour_model: int = 0,
    colour_mean: ArrayLike = (0.0, 0.0, 0.0),
    colour_matrix: ArrayLike | None = None,
    meta_version: int = 4,
    cosine_flag: bool = True,
    xml: str = "",
    channel_names: Sequence[str] = ("R", "G", "B"),
    pixels_per_mm: float = 0.0,
    text: dict[str, str] | None = None,
    rotations: bool = True,
    extension_version: int = 1,
    height_map: ArrayLike | None = None,
) -> Path:
    """Write factors as a UBO2014 file (the layout of the module docstring), exactly as given.

    ``lights`` (nL, 2) and ``views`` (nV, 2) are (θ, φ) in degrees; ``planes`` is ``[(S, U, SxV)]``
    for ``FMF0``/``FMF1`` (U: (3·nL·nV, K), rows ``(v·nL + l)·3 + c``; SxV: (width·height, K), texel
    ``y·width + x`` with y from the bottom edge) or three planes (U: (nL·nV, K_c)) for ``DFMF``.
    The low-level writer :func:`export_ubo2014` uses; it also builds the other variants for tests.
    The file is written in place (callers that need an atomic output write to a temporary name).
    """
    if variant not in SIGNATURES:
        raise BtfscanError(f"variant must be one of {', '.join(SIGNATURES)}, got {variant!r}")
    if dtype not in _DTYPES:
        raise BtfscanError(f"dtype must be one of {', '.join(_DTYPES)}, got {dtype!r}")
    dt = _SCALARS[_DTYPES[dtype]]
    lights = np.asarray(lights, np.float64).reshape(-1, 2)
    views = np.asarray(views, np.float64).reshape(-1, 2)
    le = np.radians(lights).astype("<f4")
    ve = np.radians(views).astype("<f4")
    meta = bytearray()
    meta += _fixed_text((text or {}).get("measurement_setup", "btfscan"))
    meta += _fixed_text((text or {}).get("image_sensor", ""))
    meta += _fixed_text((text or {}).get("light_source", ""))
    meta += np.array([pixels_per_mm, 1.0, 1.0, 1.0], "<f4").tobytes()
    if meta_version > 1:
        meta += np.uint32(1 if cosine_flag else 0).astype("<u4").tobytes()
    if meta_version > 2:
        xb = xml.encode("utf-8")
        meta += np.uint32(len(xb)).astype("<u4").tobytes() + xb
    if meta_version > 3:
        meta += np.uint32(len(channel_names)).astype("<u4").tobytes()
        for name in channel_names:
            nb = name.encode("utf-8")
            meta += np.uint32(len(nb)).astype("<u4").tobytes() + nb
    u32 = lambda x: np.uint32(x).astype("<u4").tobytes()  # noqa: E731
    out = Path(path)
    with open(out, "wb") as fh:
        fh.write(SIGNATURES[variant] + (b"R" if rotations else b""))
        fh.write(u32(len(meta) + 8) + u32(meta_version) + bytes(meta))
        fh.write(u32(len(ve)))
        lights_block = u32(len(le)) + le.tobytes()
        for v in ve:
            fh.write(v.tobytes() + lights_block)
        fh.write(u32(width) + u32(height))
        if rotations:
            fh.write(u32(0))
        if variant == "DFMF":
            k_all = max(int(np.asarray(pl[1]).shape[1]) for pl in planes)
            fh.write(u32(k_all) + np.int32(colour_model).astype("<i4").tobytes())
            fh.write(np.asarray(colour_mean, "<f4").reshape(3).tobytes())
            cm = np.eye(3) if colour_matrix is None else colour_matrix
            fh.write(np.asarray(cm, "<f4").reshape(9).tobytes())
            for s, u, sxv in planes:
                u, sxv = np.asarray(u), np.asarray(sxv)
                k = u.shape[1]
                fh.write(bytes([dt.itemsize]) + u32(k) + u32(u.shape[0]) + u32(sxv.shape[0]))
                for a in (s, u, sxv):
                    fh.write(np.ascontiguousarray(a, dtype=dt).tobytes())
        else:
            if variant == "FMF1":
                fh.write(bytes([extension_version]))
                if extension_version >= 1:
                    fh.write(u32(1 if dynamic_range_reduction else 0))
                if extension_version >= 2:
                    hm = None if height_map is None else np.asarray(height_map, "<f2")
                    fh.write(u32(0 if hm is None else hm.shape[1]) + u32(0 if hm is None else hm.shape[0]))
                    if hm is not None:
                        fh.write(hm.tobytes())
            (s, u, sxv), = planes
            u, sxv = np.asarray(u), np.asarray(sxv)
            k = u.shape[1]
            fh.write(u32(k) + bytes([dt.itemsize]) + u32(k) + u32(u.shape[0]) + u32(sxv.shape[0]))
            for a in (s, u, sxv):
                fh.write(np.ascontiguousarray(a, dtype=dt).tobytes())
    return out


def _product_sampling(d: NDArray[np.float64], where: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The light and view lists of directions that are a full product, view outer and light inner."""
    n = len(d)
    nl = int(np.argmax(np.any(np.abs(d[:, 2:] - d[0, 2:]) > 1e-6, axis=1))) or n
    lights, views = d[:nl, :2], d[::nl, 2:]
    ok = n % nl == 0 and np.allclose(np.tile(lights, (n // nl, 1)), d[:, :2], atol=1e-6) and np.allclose(
        np.repeat(views, nl, axis=0), d[:, 2:], atol=1e-6)
    if not ok:
        raise BtfscanError(f"{where}: directions are not a full light × view product (views outer, lights "
                           "inner), which the UBO2014 format stores")
    lights, views = lights.copy(), views.copy()
    lights[lights[:, 0] < 1e-9, 1] = 0.0  # θ = 0 has no azimuth: write 0
    views[views[:, 0] < 1e-9, 1] = 0.0
    return lights, views


def export_ubo2014(
    btf: str | os.PathLike | Any,
    out: str | os.PathLike,
    *,
    components: int = DEFAULT_COMPONENTS,
    chroma_components: int | None = None,
    dtype: str = "float32",
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Write a BTF store as a UBO2014 ``FMF1`` file that ``btf-extractor`` and btflib open.

    The BTF is factorised by :func:`btfscan.io.factorise_btf` (a randomized SVD streamed over texel
    blocks, ``components`` in the achromatic and ``chroma_components`` in each chromatic channel of
    an orthonormal opponent space); since that colour space is orthonormal, its three factorisations
    are one factorisation of the format's (direction·channel) × texel matrix with
    ``components + 2·chroma_components`` components, orthonormal U and S·V as the eigen-images
    (sorted by singular value). A last pass over the BTF measures the error of the file's factors
    (``dtype`` float32 or float16 scalars) against the store: RMS, largest absolute error and linear
    PSNR, written with the pitch and provenance into the file's XML string
    (``docs/formats.md``, "UBO2014"). The file is written under ``<out>.partial`` and renamed.
    """
    from tqdm import tqdm

    from btfscan.io._factorised import OPPONENT, factorise_btf
    from btfscan.io._outputs import commit_output, prepare_output
    from btfscan.io._store import open_imageset

    if dtype not in ("float32", "float16"):
        raise BtfscanError(f"dtype must be float32 or float16, got {dtype!r}")
    ds = open_imageset(btf, kind="btf") if isinstance(btf, (str, os.PathLike)) else btf
    where = str(getattr(ds, "path", btf))
    n, h, w, c = (int(x) for x in ds.shape)
    if c != 3:
        raise BtfscanError(f"{where}: {c} channels; the export writes RGB")
    lights, views = _product_sampling(np.asarray(ds.directions, np.float64), where)
    part = prepare_output(out, force=overwrite, kind="file")
    try:
        f = factorise_btf(ds, components=components, chroma_components=chroma_components, seed=seed,
                          progress=progress)
        # U[(image)·3 + c, (j, k)] = OPPONENT[j, c]·A_j[image, k]; S·V[t, (j, k)] = E_j[t, k].
        us = [np.einsum("c,nk->nck", OPPONENT[j], a.astype(np.float64)) for j, a in enumerate(f.abrdf)]
        u = np.concatenate(us, axis=2).reshape(3 * n, -1)
        e = np.concatenate([np.asarray(x, np.float64) for x in f.eigen_images], axis=2)  # (H, W, K)
        s = np.sqrt(np.sum(np.square(e), axis=(0, 1)))
        order = np.argsort(-s, kind="stable")
        sdt = np.float16 if dtype == "float16" else np.float32
        u = u[:, order].astype(sdt).astype(np.float32)
        e = e[:, :, order].astype(sdt).astype(np.float32)
        s = s[order]
        # Error of what the file holds, over all images and texels.
        sq, peak, worst = 0.0, 0.0, 0.0
        step = 64
        blocks = [(slice(r, min(r + step, h)), slice(q, min(q + step, w)))
                  for r in range(0, h, step) for q in range(0, w, step)]
        for rows, cols in tqdm(blocks, desc="error of the factors", unit="block", disable=None if progress else True):
            xb = np.asarray(ds.images[:, rows, cols, :])  # the store's own dtype: half the memory of float32
            eb = e[rows, cols].reshape(-1, e.shape[2]).T  # (K, t)
            for i in range(0, n, 729):  # 729 images at a time: ≈ 36 MB per 64² block
                x = xb[i:i + 729].reshape(-1, eb.shape[1], 3).transpose(0, 2, 1)  # (m, 3, t)
                d = (u[3 * i:3 * (i + 729)] @ eb).reshape(x.shape) - x  # one GEMM
                sq += float(np.einsum("ijk,ijk->", d, d, dtype=np.float64))
                worst = max(worst, float(np.max(np.abs(d))))
                peak = max(peak, float(np.max(np.abs(x))))
        rms = float(np.sqrt(sq / (n * h * w * 3)))
        pitch = getattr(ds, "pixel_pitch_mm", None)
        attrs = {
            "source": where,
            "pixel_pitch_mm": pitch,
            "factorisation": "randomized SVD per opponent channel (btfscan.io.factorise_btf)",
            "components": [int(k) for k in f.components],
            "scalar_dtype": dtype,
            "rms_error": rms,
            "max_abs_error": worst,
            "max_abs_value": peak,
            "psnr_linear_db": float(10 * np.log10(1.0 / max(rms * rms, 1e-20))),
            "provenance": dict(getattr(ds, "provenance", {}) or {}),
        }
        write_ubo2014(part, lights=lights, views=views, width=w, height=h,
                      planes=[(s, u, e[::-1].reshape(h * w, -1))], variant="FMF1", dtype=dtype,
                      xml=_xml(attrs), pixels_per_mm=(1.0 / pitch) if pitch else 0.0, cosine_flag=True)
    except BaseException:
        if part.exists():
            part.unlink()
        raise
    return commit_output(part, out, force=overwrite, kind="file")


def _utia_or_custom(lights: NDArray, views: NDArray) -> tuple[NDArray[np.float64], str]:
    from btfscan.geometry import btf_directions

    nl, nv = len(lights), len(views)
    d = np.concatenate([np.tile(lights, (nv, 1)), np.repeat(views, nl, axis=0)], axis=1)
    ref = np.asarray(btf_directions(), np.float64)
    if d.shape == ref.shape:
        diff = np.abs(d - ref)
        diff[:, (1, 3)] = np.abs(np.mod(d[:, (1, 3)] - ref[:, (1, 3)] + 180.0, 360.0) - 180.0)
        diff[ref[:, 0] == 0, 1] = 0.0  # no azimuth at θ = 0
        diff[ref[:, 2] == 0, 3] = 0.0
        if float(diff.max()) < 0.01:
            return ref, "utia81"
    return d, "custom"


def import_ubo2014(
    path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    dtype: str = "float16",
    pixel_pitch_mm: float | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Read a UBO2014 ``.btf`` file (FMF0, FMF1 or DFMF) into a BTF store (kind ``btf``).

    Images are decoded a view block at a time (bounded memory) in btfscan's orientation; a file on
    the UTIA 81 × 81 sampling (within 0.01°) gets its exact directions and sampling ``utia81``,
    others ``custom``. The pitch comes from ``pixel_pitch_mm``, else btfscan's XML attributes, else
    the header's pixels per mm. A file whose cosine flag is 0 (data without cos θi) is multiplied by
    cos θi to btfscan's value convention (``docs/conventions.md``).
    """
    from tqdm import tqdm

    from btfscan.io._store import cast_images, create_imageset

    b = read_ubo2014(path)
    dirs, sampling = _utia_or_custom(b.lights, b.views)
    attrs = b.attributes
    pitch = pixel_pitch_mm if pixel_pitch_mm is not None else attrs.get("pixel_pitch_mm")
    if pitch is None and b.pixels_per_mm > 0 and np.isfinite(b.pixels_per_mm):
        pitch = 1.0 / b.pixels_per_mm
    cos_i = np.cos(np.radians(dirs[:, 0])).astype(np.float32)
    provenance = {"imported_from": str(Path(path)), "format": f"ubo2014-{b.variant.lower()}",
                  "components": list(b.components), "cosine_flag": int(b.cosine_flag),
                  **({"export": {k: v for k, v in attrs.items() if k != "provenance"}} if attrs else {}),
                  **({"source_provenance": attrs["provenance"]} if isinstance(attrs.get("provenance"), dict) else {})}
    # ≈ 64 MB of float32 images per block, whole chunks of the store (81 images) where possible
    step = min(b.n_images, max(81, (1 << 24) // (b.width * b.height * 3) // 81 * 81))
    with create_imageset(out, directions=dirs, height=b.height, width=b.width, kind="btf", sampling=sampling,
                         dtype=dtype, pixel_pitch_mm=pitch, provenance=provenance, overwrite=overwrite) as wr:
        for start in tqdm(range(0, b.n_images, step), desc="import ubo2014", unit="block",
                          disable=None if progress else True):
            stop = min(start + step, b.n_images)
            imgs = b.images(slice(start, stop))
            if not b.cosine_flag:
                imgs *= cos_i[start:stop, None, None, None]
            where = f"{Path(path)}: images {start}..{stop - 1}"
            if not np.isfinite(imgs).all():
                raise BtfscanError(f"{where}: {int((~np.isfinite(imgs)).sum())} decoded values are not finite "
                                   "(the factors' product overflows); expected finite linear RGB")
            wr.write(start, cast_images(imgs, dtype, where))
    return Path(out)

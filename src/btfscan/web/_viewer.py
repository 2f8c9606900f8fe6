"""The WebGL2 BTF viewer's server side: the BTF in factorised form, meshes, environment maps, texels.

The page (``static/viewer.html``) renders one or two BTFs with WebGL2 on the renderer's shapes
(:func:`btfscan.render.make_shape`, sent as binary so the browser draws the same triangles and UVs).
The BTF goes to the GPU factorised (paper §I; ``docs/formats.md``, "factorised BTF"): per opponent
colour channel K ABRDF eigen-vectors and K eigen-images, both as half floats. A dense store is
factorised on first use with a moderate K (the page says it shows a K-term approximation) and the
factors are cached in the system's temporary folder, keyed by the store's path and modification
time; a factorised store is served as it is. The shader mirrors :func:`btfscan.render.render`:
3 × 3 barycentric taps between the sampled light and view directions (the same triangulation,
:func:`btfscan.render.table_for`), bilinear (mip-mapped) in texels, the texture at the store's
pixel pitch and wrapped as a tile (``docs/rendering.md``, ``docs/conventions.md``).

Binary responses share one container: a little-endian uint32 header length, a JSON header
(``{"arrays": [{"name", "dtype", "shape", "offset"}...], ...}``), then the arrays, each at an
offset that is a multiple of 8 from the start of the payload.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from btfscan import BtfscanError
from btfscan.colour import srgb_encode
from btfscan.geometry import angles_to_vectors, btf_directions
from btfscan.io import factorise_btf, open_imageset, write_factorised
from btfscan.render import ENV_MAPS, SHAPES, hemisphere_weights, load_environment, make_shape, prefilter, table_for

#: K of the achromatic channel when a dense store is factorised for the viewer (chroma: K / 4).
VIEWER_COMPONENTS = 16
#: Entries of the sRGB look-up table the page encodes its pixels with.
SRGB_LUT_SIZE = 4096
STATIC = Path(__file__).resolve().parent / "static"


def pack(header: dict[str, Any], arrays: dict[str, NDArray]) -> bytes:
    """The binary container of the viewer's responses (see the module docstring).

    >>> import numpy as np
    >>> blob = pack({"k": 1}, {"a": np.arange(3, dtype=np.float32)})
    >>> n = int.from_bytes(blob[:4], "little"); import json; h = json.loads(blob[4:4 + n])
    >>> h["k"], h["arrays"][0]["shape"], h["arrays"][0]["dtype"]
    (1, [3], 'float32')
    """
    entries, chunks, offset = [], [], 0
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        entries.append({"name": name, "dtype": a.dtype.name, "shape": list(a.shape), "offset": offset})
        data = a.tobytes()
        pad = (-len(data)) % 8
        chunks.append(data + b"\0" * pad)
        offset += len(data) + pad
    head = json.dumps({**header, "arrays": entries}).encode()
    head += b" " * ((-(4 + len(head))) % 8)
    return struct.pack("<I", len(head)) + head + b"".join(chunks)


def srgb_lut(size: int = SRGB_LUT_SIZE) -> NDArray[np.float32]:
    """sRGB encoding of ``size`` linear values evenly spaced over [0, 1] (``btfscan.colour``)."""
    return srgb_encode(np.linspace(0.0, 1.0, size)).astype(np.float32)


def _table_json(directions: NDArray) -> dict[str, Any]:
    t = table_for(directions)
    return {
        "points": t.points.astype(np.float32).ravel().tolist(),
        "triangles": t.triangles.astype(np.int32).ravel().tolist(),
        "cell_start": t.cell_start.astype(np.int32).tolist(),
        "cell_tris": t.cell_tris.astype(np.int32).tolist(),
        "r_max": float(t.r_max),
        "count": int(t.points.shape[0]),
    }


def _unique_rows(d: NDArray) -> tuple[NDArray, NDArray]:
    """Distinct (θ, φ) rows (azimuth ignored at θ = 0, φ modulo 360°) and each row's index among them."""
    key = np.round(np.column_stack([d[:, 0], np.where(d[:, 0] < 1e-6, 0.0, np.mod(d[:, 1], 360.0))]), 6)
    key[:, 1] = np.where(np.abs(key[:, 1] - 360.0) < 1e-6, 0.0, key[:, 1])
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    return uniq, inv.reshape(-1)


def _cache_root(cache_dir: str | os.PathLike | None) -> Path:
    if cache_dir is not None:
        return Path(cache_dir)
    return Path(os.environ.get("BTFSCAN_VIEW_CACHE", Path(tempfile.gettempdir()) / "btfscan-view-cache"))


@dataclass
class _ViewerGrid:
    """What every source the page renders shares: its texel grid and its sampled directions."""

    path: Path
    name: str
    height: int
    width: int
    pixel_pitch_mm: float
    light_dirs: NDArray[np.float64]
    view_dirs: NDArray[np.float64]
    index: NDArray[np.int64]          # (views, lights) -> image index


@dataclass
class ViewerBtf(_ViewerGrid):
    """One BTF prepared for the page: its factors laid out as textures, and how to read its texels."""

    components: tuple[int, int, int]
    colour_matrix: NDArray[np.float64]
    approximated: bool                 # factorised here from a dense store
    psnr_db: float | None
    eigen: NDArray[np.float16]         # (G, H, W, 4): all channels' components, four per layer
    abrdf: NDArray[np.float16]         # (V * G, L, 4): row v * G + g, column l
    dataset: Any = field(repr=False)
    slice_source: Path | None = None

    def describe(self) -> dict[str, Any]:
        """The JSON description the page reads (directions in degrees, sizes, the factor layout)."""
        return {
            "name": self.name,
            "path": str(self.path),
            "height": self.height,
            "width": self.width,
            "pixel_pitch_mm": self.pixel_pitch_mm,
            "light_dirs": self.light_dirs.tolist(),
            "view_dirs": self.view_dirs.tolist(),
            "light_table": _table_json(self.light_dirs),
            "view_table": _table_json(self.view_dirs),
            "components": list(self.components),
            "layers": int(self.eigen.shape[0]),
            "colour_matrix": self.colour_matrix.tolist(),
            "approximated": self.approximated,
            "psnr_db": self.psnr_db,
            "slice_source": None if self.slice_source is None else str(self.slice_source),
            "source": "factors",
        }

    def texel(self, row: int, col: int) -> dict[str, Any]:
        """The texel's ABRDF from the store (not the factors): ``values`` (views, lights, 3), and the
        slice samples it came from when the store names its slice set (``slice_samples``)."""
        if not (0 <= row < self.height and 0 <= col < self.width):
            raise BtfscanError(f"texel ({row}, {col}): outside the BTF's {self.height}×{self.width} texels")
        v = np.asarray(self.dataset.texels(slice(row, row + 1), slice(col, col + 1)), dtype=np.float32)[:, 0, 0]
        out = {"row": row, "col": col, "values": v[self.index].tolist(),
               "light_dirs": self.light_dirs.tolist(), "view_dirs": self.view_dirs.tolist()}
        out["slice_samples"] = self._slice_samples(row, col)
        return out

    def _slice_samples(self, row: int, col: int) -> dict[str, Any] | None:
        if self.slice_source is None:
            return None
        try:
            s = open_imageset(self.slice_source, kind="slices")
        except BtfscanError:
            return None
        if (s.height, s.width) != (self.height, self.width):
            return None
        vals = np.asarray(s.images[:, row, col, :], dtype=np.float32)
        return {"path": str(self.slice_source), "directions": np.asarray(s.directions).tolist(),
                "values": vals.tolist(),
                "slice_index": None if s.slice_index is None else s.slice_index.tolist()}

    def textures(self) -> bytes:
        return pack({"layers": int(self.eigen.shape[0]), "height": self.height, "width": self.width,
                     "lights": int(self.light_dirs.shape[0]), "views": int(self.view_dirs.shape[0])},
                    {"eigen": self.eigen, "abrdf": self.abrdf})


def _slice_source(provenance: dict[str, Any]) -> Path | None:
    """The slice set a store was reconstructed from, when its provenance names one that exists."""
    for p in (provenance, provenance.get("source_provenance") or {}):
        src = p.get("source") if isinstance(p, dict) else None
        if isinstance(src, str) and "slice_set" in p and Path(src).exists():
            return Path(src)
    return None


def _factors_of(path: Path, ds: Any, *, components: int, progress: bool,
                cache_dir: str | os.PathLike | None) -> tuple[Any, bool]:
    """A factorised image set for ``ds``: itself when factorised, else cached factors of it."""
    if getattr(ds, "layout", None) == "factorised-svd":
        return ds, False
    st = (path / "zarr.json").stat()
    key = hashlib.blake2b(f"{path.resolve()}|{st.st_mtime_ns}|{st.st_size}|{components}".encode(),
                          digest_size=12).hexdigest()
    cached = _cache_root(cache_dir) / f"{key}.zarr"
    if cached.exists():
        try:
            return open_imageset(cached, kind="btf"), True
        except BtfscanError:
            pass
    f = factorise_btf(ds, components=components, progress=progress)
    cached.parent.mkdir(parents=True, exist_ok=True)
    write_factorised(cached, f, sampling=ds.sampling, pixel_pitch_mm=ds.pixel_pitch_mm,
                     provenance={"factorised_from": str(path)}, overwrite=True)
    return open_imageset(cached, kind="btf"), True


def load_viewer_btf(path: str | os.PathLike, *, components: int = VIEWER_COMPONENTS,
                    progress: bool = False, cache_dir: str | os.PathLike | None = None) -> ViewerBtf:
    """Open a BTF store (dense or factorised) and lay out its factors for the viewer.

    A dense store is factorised with ``components`` achromatic (``components // 4`` chromatic)
    terms and the factors cached in ``cache_dir`` (default: ``$BTFSCAN_VIEW_CACHE``, else
    ``btfscan-view-cache`` in the system's temporary folder), keyed by the store's path and
    modification time, so the next viewer of the same store starts at once.
    """
    p = Path(path)
    ds = open_imageset(p, kind="btf")
    pitch = ds.pixel_pitch_mm
    if pitch is None or not float(pitch) > 0:
        raise BtfscanError(f"{p}: pixel_pitch_mm: the store has no pixel pitch; the viewer maps the "
                           "texture at its physical size (docs/conventions.md)")
    d = np.asarray(ds.directions, dtype=np.float64)
    if np.any(d[:, 0] >= 90) or np.any(d[:, 2] >= 90):
        raise BtfscanError(f"{p}: directions: every θi and θv must be below 90°")
    lights, li = _unique_rows(d[:, 0:2])
    views, vi = _unique_rows(d[:, 2:4])
    index = np.full((len(views), len(lights)), -1, np.int64)
    index[vi, li] = np.arange(d.shape[0])
    if (index < 0).any():
        raise BtfscanError(f"{p}: directions: not a full light × view product ({len(lights)} lights × "
                           f"{len(views)} views); the viewer interpolates on such a grid")
    fac, approximated = _factors_of(p, ds, components=components, progress=progress, cache_dir=cache_dir)
    ks = tuple(int(k) for k in fac.components)
    eig = np.concatenate([np.asarray(e, dtype=np.float32) for e in fac.eigen_images], axis=2)  # (H, W, Kt)
    abr = np.concatenate([np.asarray(a, dtype=np.float32) for a in fac.abrdf], axis=1)         # (N, Kt)
    kt = eig.shape[2]
    g = (kt + 3) // 4
    eig = np.concatenate([eig, np.zeros(eig.shape[:2] + (4 * g - kt,), np.float32)], axis=2)
    abr = np.concatenate([abr, np.zeros((abr.shape[0], 4 * g - kt), np.float32)], axis=1)
    h, w = eig.shape[:2]
    eigen = eig.reshape(h, w, g, 4).transpose(2, 0, 1, 3).astype(np.float16)
    a = abr[index].reshape(len(views), len(lights), g, 4).transpose(0, 2, 1, 3)  # (V, G, L, 4)
    abrdf = a.reshape(len(views) * g, len(lights), 4).astype(np.float16)
    prov = dict(getattr(ds, "provenance", {}) or {})
    psnr = fac.attrs.get("psnr_linear_global_db")
    return ViewerBtf(
        path=p, name=p.name, height=int(h), width=int(w), pixel_pitch_mm=float(pitch), light_dirs=lights,
        view_dirs=views, index=index, components=ks, colour_matrix=np.asarray(fac.colour_matrix, np.float64),
        approximated=approximated, psnr_db=float(psnr) if isinstance(psnr, (int, float)) and np.isfinite(psnr) else None,
        eigen=eigen, abrdf=abrdf,
        dataset=ds, slice_source=_slice_source(prov),
    )


@dataclass
class ViewerSlices(_ViewerGrid):
    """A slice set (``btfscan process`` / ``btfscan sparse`` output) prepared for rendering straight from
    its samples: the page applies the linear reconstruction (paper §III, ``docs/reconstruction.md``) in
    the shader, per direction tap, instead of reading a reconstructed BTF.

    ``matrix`` is the method's sparse map from the S slice samples to the UTIA 81 × 81 directions,
    its rows in (view, light) order; a tap's value is ``max(0, Σ_s W[n, s] · S_s(texel))``, the
    slice images bilinearly interpolated first.
    """

    method: str
    cosine: bool
    matrix: Any                        # scipy CSR (T, S), rows as the UTIA directions
    clamp: bool
    dataset: Any = field(repr=False)

    approximated = False
    components = (0, 0, 0)
    psnr_db = None

    def describe(self) -> dict[str, Any]:
        nnz = np.diff(self.matrix.indptr)
        return {
            "name": self.name, "path": str(self.path), "height": self.height, "width": self.width,
            "pixel_pitch_mm": self.pixel_pitch_mm, "light_dirs": self.light_dirs.tolist(),
            "view_dirs": self.view_dirs.tolist(), "light_table": _table_json(self.light_dirs),
            "view_table": _table_json(self.view_dirs), "components": [0, 0, 0], "layers": 0,
            "colour_matrix": np.eye(3).tolist(), "approximated": False, "psnr_db": None,
            "slice_source": str(self.path), "source": "slices", "method": self.method, "cosine": self.cosine,
            "samples": int(self.matrix.shape[1]), "weights_per_direction": float(nnz.mean()),
            "clamp": self.clamp,
        }

    def texel(self, row: int, col: int) -> dict[str, Any]:
        """The texel's ABRDF reconstructed from its slice samples (``values`` (views, lights, 3)) and
        the samples themselves (``slice_samples``)."""
        if not (0 <= row < self.height and 0 <= col < self.width):
            raise BtfscanError(f"texel ({row}, {col}): outside the slice set's {self.height}×{self.width} texels")
        samples = np.asarray(self.dataset.images[:, row, col, :], dtype=np.float64)
        v = self.matrix @ samples
        if self.clamp:
            v = np.maximum(v, 0.0)
        return {"row": row, "col": col, "values": v[self.index].astype(np.float32).tolist(),
                "light_dirs": self.light_dirs.tolist(), "view_dirs": self.view_dirs.tolist(),
                "slice_samples": {"path": str(self.path), "directions": np.asarray(self.dataset.directions).tolist(),
                                  "values": samples.astype(np.float32).tolist(),
                                  "slice_index": np.asarray(self.dataset.slice_index).tolist()}}

    def textures(self) -> bytes:
        """``slices`` (S, H, W, 4) float16 (RGB and 0), ``row_ptr`` (V·L + 1) and ``entries`` (nnz, 2)
        (sample, weight) float32 of the matrix with its rows in (view, light) order."""
        n, h, w = self.dataset.images.shape[:3]
        imgs = np.zeros((n, h, w, 4), np.float16)
        imgs[..., :3] = np.asarray(self.dataset.images[...], dtype=np.float16)
        m = self.matrix[self.index.ravel()].tocsr()
        m.sort_indices()
        entries = np.stack([m.indices.astype(np.float32), m.data.astype(np.float32)], axis=1)
        return pack({"samples": int(n), "height": h, "width": w, "lights": int(self.light_dirs.shape[0]),
                     "views": int(self.view_dirs.shape[0])},
                    {"slices": imgs, "row_ptr": m.indptr.astype(np.float32), "entries": entries})


def load_viewer_slices(path: str | os.PathLike, *, method: str = "additive", cosine: bool = False,
                       extrapolation: str = "linear") -> ViewerSlices:
    """Open a slice set for the viewer's slice mode: the linear ``method``'s map from its samples to
    the UTIA 81 × 81 directions (:func:`btfscan.reconstruct.prepare`, the same map ``btfscan
    reconstruct`` applies), so the page renders without a reconstructed BTF."""
    from btfscan.reconstruct import prepare

    p = Path(path)
    ds = open_imageset(p, kind="slices")
    pitch = ds.pixel_pitch_mm
    if pitch is None or not float(pitch) > 0:
        raise BtfscanError(f"{p}: pixel_pitch_mm: the slice set has no pixel pitch; the viewer maps the "
                           "texture at its physical size (docs/conventions.md)")
    targets = btf_directions()
    prep = prepare(method, slice_directions=ds.directions, slice_index=ds.slice_index, slices=ds.slices,
                   target_directions=targets, extrapolation=extrapolation, cosine=cosine)
    if not getattr(prep, "linear", False):
        raise BtfscanError(f"{p}: method {method!r} is not linear; slice mode applies a linear method's "
                           "map in the shader (additive, isotropic)")
    lights, li = _unique_rows(targets[:, 0:2])
    views, vi = _unique_rows(targets[:, 2:4])
    index = np.full((len(views), len(lights)), -1, np.int64)
    index[vi, li] = np.arange(targets.shape[0])
    return ViewerSlices(path=p, name=p.name, height=int(ds.height), width=int(ds.width), pixel_pitch_mm=float(pitch),
                        light_dirs=lights, view_dirs=views, index=index, method=method, cosine=bool(cosine),
                        matrix=prep.matrix.tocsr(), clamp=bool(getattr(prep, "clamp", True)), dataset=ds)


def load_viewer_source(path: str | os.PathLike, *, components: int = VIEWER_COMPONENTS, progress: bool = False,
                       cache_dir: str | os.PathLike | None = None, method: str = "additive",
                       cosine: bool = False) -> ViewerBtf | ViewerSlices:
    """A BTF store (:func:`load_viewer_btf`) or a slice set (:func:`load_viewer_slices`), by its kind."""
    kind = open_imageset(path).kind
    if kind == "slices":
        return load_viewer_slices(path, method=method, cosine=cosine)
    return load_viewer_btf(path, components=components, progress=progress, cache_dir=cache_dir)


def mesh_blob(shape: str) -> bytes:
    """The renderer's mesh of ``shape`` (:func:`btfscan.render.make_shape`) as the viewer's binary:
    ``vertices`` (V, 11) float32 rows position, normal, tangent (mm, unit, unit), uv (mm), and
    ``faces`` (F, 3) uint32, each wound counter-clockwise seen from the side its vertex normals face."""
    if shape not in SHAPES:
        raise BtfscanError(f"shape {shape!r}: expected one of {', '.join(SHAPES)}")
    m = make_shape(shape)
    v = np.concatenate([m.vertices, m.normals, m.tangents, m.uv], axis=1).astype(np.float32)
    f = np.asarray(m.faces, dtype=np.int64).copy()
    p = m.vertices
    fn = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    vn = m.normals[f[:, 0]] + m.normals[f[:, 1]] + m.normals[f[:, 2]]
    flip = np.sum(fn * vn, axis=1) < 0
    f[flip] = f[flip][:, ::-1]
    lo, hi = m.bounds
    return pack({"shape": shape, "bounds": [lo.tolist(), hi.tolist()]},
                {"vertices": v, "faces": f.astype(np.uint32)})


def _spacing_deg(light_dirs: NDArray) -> float:
    v = angles_to_vectors(light_dirs[:, 0], light_dirs[:, 1])
    c = v @ v.T
    np.fill_diagonal(c, -1)
    return float(np.degrees(np.median(np.arccos(np.clip(c.max(axis=1), -1, 1)))))


def environment_blob(name: str, light_dirs: NDArray) -> bytes:
    """An environment map (``btfscan.render.ENV_MAPS``) for the viewer, as the renderer lights with it
    (``docs/rendering.md``): the map prefiltered to the cell size of the sampled light directions
    (``prefiltered``), the map itself for the background (``background``), and the light directions'
    weights (solid angle over Σ w cos θ, ``weights``, in the order of ``light_dirs``)."""
    if name not in ENV_MAPS:
        raise BtfscanError(f"environment {name!r}: expected one of {', '.join(ENV_MAPS)}")
    base = load_environment(name)
    pre = prefilter(base, sigma_deg=0.4 * _spacing_deg(light_dirs))
    w = hemisphere_weights(light_dirs)
    lloc = angles_to_vectors(light_dirs[:, 0], light_dirs[:, 1])
    lw = w / float(np.sum(w * lloc[:, 2]))

    def rgba(m: NDArray) -> NDArray:
        return np.concatenate([m, np.ones(m.shape[:2] + (1,), m.dtype)], axis=2).astype(np.float32)

    return pack({"name": name}, {"prefiltered": rgba(pre), "background": rgba(base),
                                 "weights": lw.astype(np.float32), "light_vectors": lloc.astype(np.float32)})


class ViewerState:
    """The BTFs a viewer serves (loaded once, in order) and the environment maps it has prepared."""

    def __init__(self, paths: list[str | os.PathLike], *, components: int = VIEWER_COMPONENTS,
                 progress: bool = False, cache_dir: str | os.PathLike | None = None, method: str = "additive",
                 cosine: bool = False) -> None:
        if not 1 <= len(paths) <= 2:
            raise BtfscanError(f"BTF: the viewer shows one or two BTFs, got {len(paths)}")
        self.btfs = [load_viewer_source(p, components=components, progress=progress, cache_dir=cache_dir,
                                        method=method, cosine=cosine) for p in paths]
        self._lock = threading.Lock()
        self._blobs: dict[tuple, bytes] = {}

    def blob(self, key: tuple, make) -> bytes:
        with self._lock:
            if key not in self._blobs:
                self._blobs[key] = make()
            return self._blobs[key]

    def info(self) -> dict[str, Any]:
        return {"btfs": [b.describe() for b in self.btfs], "shapes": ["plane", "sphere", "cloth"],
                "environments": list(ENV_MAPS), "srgb_lut": srgb_lut().tolist()}


def viewer_app(btfs: list[str | os.PathLike], *, components: int = VIEWER_COMPONENTS, progress: bool = False,
               cache_dir: str | os.PathLike | None = None, method: str = "additive", cosine: bool = False,
               max_body: int = 4096):
    """The viewer's Starlette app for one or two stores (``docs/viewer.md``): BTF stores (dense or
    factorised) or slice sets, the latter rendered in slice mode with the linear ``method``
    (``cosine`` as ``btfscan reconstruct --cosine``).

    Routes: ``/`` the page, ``/static/…`` its scripts, ``/api/info`` the BTFs' description (JSON),
    ``/api/btf/{i}/textures`` the factors, ``/api/btf/{i}/texel?row=&col=`` one texel's ABRDF (JSON),
    ``/api/mesh/{shape}`` a mesh, ``/api/env/{name}?btf=i`` an environment map (binary).
    """
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import FileResponse, JSONResponse, Response
    from starlette.routing import Route

    from btfscan.web._server import BodySizeLimit, static_route

    state = ViewerState(list(btfs), components=components, progress=progress, cache_dir=cache_dir, method=method,
                        cosine=cosine)
    binary = "application/octet-stream"

    def which(request: Request) -> ViewerBtf | ViewerSlices:
        try:
            i = int(request.path_params.get("i", request.query_params.get("btf", "0")))
        except ValueError:
            i = -1
        if not 0 <= i < len(state.btfs):
            raise _NotFound
        return state.btfs[i]

    async def page(request: Request) -> Response:
        return FileResponse(STATIC / "viewer.html", headers={"Cache-Control": "no-store"})

    async def info(request: Request) -> Response:
        return Response(state.blob(("info",), lambda: json.dumps(state.info()).encode()),
                        media_type="application/json")

    async def textures(request: Request) -> Response:
        b = which(request)
        i = state.btfs.index(b)
        return Response(state.blob(("tex", i), b.textures), media_type=binary)

    async def texel(request: Request) -> Response:
        b = which(request)
        try:
            row, col = int(request.query_params["row"]), int(request.query_params["col"])
        except (KeyError, ValueError):
            return JSONResponse({"error": "row and col: expected integer query parameters"}, status_code=400)
        try:
            return JSONResponse(b.texel(row, col))
        except BtfscanError as exc:
            return JSONResponse({"error": str(exc)}, status_code=400)

    async def mesh(request: Request) -> Response:
        shape = request.path_params["shape"]
        if shape not in ("plane", "sphere", "cloth"):
            raise _NotFound
        return Response(state.blob(("mesh", shape), lambda: mesh_blob(shape)), media_type=binary)

    async def env(request: Request) -> Response:
        name = request.path_params["name"]
        b = which(request)
        if name not in ENV_MAPS:
            raise _NotFound
        i = state.btfs.index(b)
        return Response(state.blob(("env", name, i), lambda: environment_blob(name, b.light_dirs)),
                        media_type=binary)

    async def not_found(request: Request, exc: Exception) -> Response:
        return JSONResponse({"error": "not found"}, status_code=404)

    routes = [
        Route("/", page),
        Route("/favicon.ico", lambda request: Response(status_code=204)),
        static_route("/static", STATIC),
        Route("/api/info", info),
        Route("/api/btf/{i:int}/textures", textures),
        Route("/api/btf/{i:int}/texel", texel),
        Route("/api/mesh/{shape}", mesh),
        Route("/api/env/{name}", env),
    ]
    # what the page asks for first is ready before the server accepts its first request
    state.blob(("info",), lambda: json.dumps(state.info()).encode())
    for i, b in enumerate(state.btfs):
        state.blob(("tex", i), b.textures)
    state.blob(("mesh", "sphere"), lambda: mesh_blob("sphere"))
    app = Starlette(routes=routes, exception_handlers={_NotFound: not_found})
    app.state.viewer = state
    return BodySizeLimit(app, max_body=max_body)


class _NotFound(Exception):
    pass

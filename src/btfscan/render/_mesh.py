"""Shapes as triangle meshes with per-vertex normals, tangents and UVs in millimetres.

Scene units are millimetres; ``uv`` is the physical position on the surface
(mm), so a BTF is mapped at its own scale (the store's ``pixel_pitch_mm``, see
``docs/conventions.md``) and wraps as a tile. ``tangents`` point along +u (the
texture's +x); the bitangent N × T points along +v (the texture's +y, towards
image row 0). World +z is up.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from btfscan._errors import BtfscanError


@dataclass(frozen=True)
class Mesh:
    """Triangle mesh: ``vertices``, ``normals``, ``tangents`` (V, 3), ``uv`` (V, 2) in mm, ``faces`` (F, 3)."""

    vertices: NDArray[np.float64]
    normals: NDArray[np.float64]
    tangents: NDArray[np.float64]
    uv: NDArray[np.float64]
    faces: NDArray[np.int64]

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices)
        nv = v.shape[0] if v.ndim == 2 else -1
        for name, width in (("vertices", 3), ("normals", 3), ("tangents", 3), ("uv", 2)):
            a = np.asarray(getattr(self, name))
            if a.ndim != 2 or a.shape != (nv, width):
                raise BtfscanError(f"mesh {name}: expected shape ({nv}, {width}), got {a.shape}")
        f = np.asarray(self.faces)
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise BtfscanError(f"mesh faces: expected a non-empty (F, 3) array, got {f.shape}")
        if f.min() < 0 or f.max() >= nv:
            raise BtfscanError(f"mesh faces: vertex indices must lie in 0..{nv - 1}")

    @property
    def bounds(self) -> NDArray[np.float64]:
        """(2, 3) lower and upper corner."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])


def _unit(a: NDArray, fallback: NDArray | None = None) -> NDArray[np.float64]:
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    out = a / np.maximum(n, 1e-300)
    if fallback is not None:
        bad = n[..., 0] < 1e-12
        out[bad] = fallback[bad] if np.ndim(fallback) > 1 else fallback
    return out


def _grid_faces(nu: int, nv: int, *, wrap_u: bool = False) -> NDArray[np.int64]:
    """Two triangles per cell of an (nv, nu) vertex grid, counter-clockwise seen from +normal."""
    cols = nu if wrap_u else nu - 1
    j, i = np.meshgrid(np.arange(nv - 1), np.arange(cols), indexing="ij")
    a = j * nu + i
    b = j * nu + (i + 1) % nu
    c = (j + 1) * nu + (i + 1) % nu
    d = (j + 1) * nu + i
    return np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])


def _from_grid(p: NDArray, uv: NDArray, *, wrap_u: bool = False, normals: NDArray | None = None) -> Mesh:
    """Mesh of a (nv, nu) grid of points ``p`` with uv; normals and tangents from the grid."""
    nv, nu = p.shape[:2]
    # tangent along +u from the grid (central differences)
    if wrap_u:
        dpu = np.roll(p, -1, axis=1) - np.roll(p, 1, axis=1)
    else:
        dpu = np.gradient(p, axis=1)
    dpv = np.gradient(p, axis=0)
    if normals is None:
        normals = _unit(np.cross(dpu, dpv))
    t = dpu - np.sum(dpu * normals, axis=-1, keepdims=True) * normals
    t = _unit(t, fallback=np.broadcast_to(np.array([1.0, 0.0, 0.0]), t.shape).copy())
    return Mesh(
        vertices=p.reshape(-1, 3).astype(np.float64),
        normals=normals.reshape(-1, 3).astype(np.float64),
        tangents=t.reshape(-1, 3).astype(np.float64),
        uv=uv.reshape(-1, 2).astype(np.float64),
        faces=_grid_faces(nu, nv, wrap_u=wrap_u),
    )


def plane(*, size_mm: float = 60.0, segments: int = 2) -> Mesh:
    """A square plane of side ``size_mm`` at z = 0 facing +z, centred on the origin; uv = (x, y).

    >>> m = plane(size_mm=10.0)
    >>> m.vertices.shape, m.faces.shape, m.normals[0].tolist()
    ((9, 3), (8, 3), [0.0, 0.0, 1.0])
    """
    if not size_mm > 0 or segments < 1:
        raise BtfscanError(f"plane: size_mm must be > 0 and segments >= 1, got {size_mm}, {segments}")
    s = np.linspace(-size_mm / 2, size_mm / 2, segments + 1)
    x, y = np.meshgrid(s, s)
    p = np.stack([x, y, np.zeros_like(x)], -1)
    n = np.broadcast_to(np.array([0.0, 0.0, 1.0]), p.shape).copy()
    return _from_grid(p, np.stack([x, y], -1), normals=n)


def sphere(*, radius_mm: float = 25.0, segments: int = 96) -> Mesh:
    """A UV sphere centred on the origin; u = arc length along the equator, v = along the meridian (mm).

    >>> m = sphere(radius_mm=1.0, segments=8)
    >>> bool(np.allclose(np.linalg.norm(m.vertices, axis=1), 1.0))
    True
    """
    if not radius_mm > 0 or segments < 4:
        raise BtfscanError(f"sphere: radius_mm must be > 0 and segments >= 4, got {radius_mm}, {segments}")
    nu, nv = 2 * segments, segments + 1
    lon = np.linspace(0.0, 2 * np.pi, nu + 1)  # duplicated seam column keeps uv continuous
    lat = np.linspace(-np.pi / 2, np.pi / 2, nv)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    n = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], -1)
    t = np.stack([-np.sin(lo), np.cos(lo), np.zeros_like(lo)], -1)
    p = radius_mm * n
    uv = np.stack([radius_mm * lo, radius_mm * la], -1)
    return Mesh(p.reshape(-1, 3), n.reshape(-1, 3), t.reshape(-1, 3), uv.reshape(-1, 2), _grid_faces(nu + 1, nv))


def cylinder(*, radius_mm: float = 20.0, height_mm: float = 50.0, segments: int = 96) -> Mesh:
    """An open cylinder about the z axis, base at z = −height/2; u = arc length around, v = z (mm)."""
    if not radius_mm > 0 or not height_mm > 0 or segments < 3:
        raise BtfscanError("cylinder: radius_mm and height_mm must be > 0 and segments >= 3")
    lon = np.linspace(0.0, 2 * np.pi, segments + 1)
    z = np.linspace(-height_mm / 2, height_mm / 2, max(2, segments // 4))
    zz, lo = np.meshgrid(z, lon, indexing="ij")
    n = np.stack([np.cos(lo), np.sin(lo), np.zeros_like(lo)], -1)
    t = np.stack([-np.sin(lo), np.cos(lo), np.zeros_like(lo)], -1)
    p = np.stack([radius_mm * np.cos(lo), radius_mm * np.sin(lo), zz], -1)
    uv = np.stack([radius_mm * lo, zz], -1)
    return Mesh(p.reshape(-1, 3), n.reshape(-1, 3), t.reshape(-1, 3), uv.reshape(-1, 2), _grid_faces(segments + 1, z.size))


def cloth(*, size_mm: float = 80.0, segments: int = 128, fold_mm: float = 6.0, drape_mm: float = 14.0) -> Mesh:
    """A draped cloth: a height field with folds over a dome (non-zero Gaussian curvature).

    z = drape·exp(−r²/(0.35·size)²) + fold·sin(2π·3x/size)·(0.6 + 0.4·cos(πy/size)); uv follow the
    surface (cumulative arc length along x and along y), so the texture is not stretched on slopes.
    """
    if not size_mm > 0 or segments < 4:
        raise BtfscanError(f"cloth: size_mm must be > 0 and segments >= 4, got {size_mm}, {segments}")
    s = np.linspace(-size_mm / 2, size_mm / 2, segments + 1)
    x, y = np.meshgrid(s, s)
    r2 = x**2 + y**2
    z = drape_mm * np.exp(-r2 / (0.35 * size_mm) ** 2) + fold_mm * np.sin(2 * np.pi * 3 * x / size_mm) * (
        0.6 + 0.4 * np.cos(np.pi * y / size_mm)
    )
    p = np.stack([x, y, z], -1)
    dx = np.linalg.norm(np.diff(p, axis=1), axis=-1)
    dy = np.linalg.norm(np.diff(p, axis=0), axis=-1)
    u = np.concatenate([np.zeros((p.shape[0], 1)), np.cumsum(dx, axis=1)], axis=1)
    v = np.concatenate([np.zeros((1, p.shape[1])), np.cumsum(dy, axis=0)], axis=0)
    u -= u[:, segments // 2 : segments // 2 + 1]
    v -= v[segments // 2 : segments // 2 + 1, :]
    return _from_grid(p, np.stack([u, v], -1))


def load_mesh(path: str | os.PathLike, *, uv_scale_mm: float | None = None) -> Mesh:
    """An OBJ/PLY (anything trimesh reads) with UVs; uv × ``uv_scale_mm`` gives mm.

    The default scale is √(surface area), i.e. the unit UV square spans the surface once.
    Tangents are the per-triangle dP/du, area-weighted onto the vertices.
    """
    import trimesh

    p = os.fspath(path)
    if not os.path.exists(p):
        raise BtfscanError(f"{p}: no such mesh file")
    try:
        tm = trimesh.load(p, force="mesh", process=False)
    except Exception as exc:
        raise BtfscanError(f"{p}: cannot read the mesh ({type(exc).__name__}: {exc})") from None
    uv = getattr(getattr(tm, "visual", None), "uv", None)
    if uv is None or len(uv) != len(tm.vertices):
        raise BtfscanError(f"{p}: the mesh has no per-vertex texture coordinates (UVs); a BTF needs them")
    v = np.asarray(tm.vertices, dtype=np.float64)
    f = np.asarray(tm.faces, dtype=np.int64)
    if f.size == 0:
        raise BtfscanError(f"{p}: the mesh has no faces")
    scale = float(uv_scale_mm) if uv_scale_mm is not None else float(np.sqrt(max(tm.area, 1e-12)))
    uvm = np.asarray(uv, dtype=np.float64) * scale
    n = np.asarray(tm.vertex_normals, dtype=np.float64)
    # per-face tangent dP/du
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    t0, t1, t2 = uvm[f[:, 0]], uvm[f[:, 1]], uvm[f[:, 2]]
    e1, e2 = p1 - p0, p2 - p0
    d1, d2 = t1 - t0, t2 - t0
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    det = np.where(np.abs(det) < 1e-20, 1e-20, det)
    tf = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / det[:, None]
    tv = np.zeros_like(v)
    for k in range(3):
        np.add.at(tv, f[:, k], tf * np.abs(det)[:, None])
    tv -= np.sum(tv * n, axis=1, keepdims=True) * n
    any_perp = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    fb = np.cross(n, any_perp)
    tv = _unit(tv, fallback=_unit(fb))
    return Mesh(v, _unit(n), tv, uvm, f)


SHAPES = ("plane", "sphere", "cylinder", "cloth")


def make_shape(name: str, **kwargs) -> Mesh:
    """A built-in shape by name (one of :data:`SHAPES`) or a mesh file path (OBJ/PLY)."""
    makers = {"plane": plane, "sphere": sphere, "cylinder": cylinder, "cloth": cloth}
    if name in makers:
        return makers[name](**kwargs)
    if os.path.splitext(name)[1].lower() in (".obj", ".ply", ".off", ".stl", ".glb", ".gltf"):
        return load_mesh(name, **kwargs)
    raise BtfscanError(f"shape: {name!r} is neither one of {', '.join(SHAPES)} nor a mesh file (.obj/.ply)")

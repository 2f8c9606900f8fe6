"""Interpolation between a BTF's sampled directions (paper §V: renderings of the BTF).

The 81 directions of the UTIA sampling (``docs/conventions.md``) are projected to
the unit disc by the azimuthal equidistant map ``(θ/90°)·(cos φ, sin φ)`` and
triangulated once (Delaunay). A direction between samples is interpolated with
the barycentric weights of the triangle that holds its projection: three taps
per direction, so a light × view lookup has at most 3 × 3 taps. At a sampled
direction the weights are exactly (1, 0, 0). Directions beyond the outermost
ring (θ = 75°) are moved radially onto it (constant extrapolation towards the
horizon). A lookup grid over the disc lists the triangles that may hold each
cell, so a query costs a few barycentric tests.

The same weights integrate over the hemisphere: :func:`hemisphere_weights`
gives every sampled direction the solid angle of its barycentric hat function,
which is what an environment light needs.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np
from numpy.typing import NDArray

from btfscan._errors import BtfscanError

#: Cells per side of the lookup grid over [-1, 1]².
GRID = 64


@dataclass(frozen=True)
class DirectionTable:
    """Triangulation of a set of hemisphere directions with its lookup grid.

    ``points`` (n, 2) disc coordinates, ``triangles`` (t, 3) vertex indices,
    ``cell_start`` / ``cell_tris`` a CSR list of candidate triangles per grid
    cell, ``r_max`` the disc radius beyond which queries are clamped.
    """

    points: NDArray[np.float64]
    triangles: NDArray[np.int64]
    cell_start: NDArray[np.int64]
    cell_tris: NDArray[np.int64]
    r_max: float


def disc_coordinates(theta_deg: NDArray, phi_deg: NDArray) -> NDArray[np.float64]:
    """Azimuthal equidistant projection of (θ, φ) in degrees to the unit disc, shape (..., 2).

    >>> disc_coordinates(np.array([0.0, 90.0]), np.array([0.0, 90.0])).round(12).tolist()
    [[0.0, 0.0], [0.0, 1.0]]
    """
    r = np.asarray(theta_deg, dtype=np.float64) / 90.0
    p = np.radians(np.asarray(phi_deg, dtype=np.float64))
    return np.stack([r * np.cos(p), r * np.sin(p)], axis=-1)


def build_table(theta_deg: NDArray, phi_deg: NDArray) -> DirectionTable:
    """Triangulate directions (θ, φ) in degrees (all with θ < 90°)."""
    from scipy.spatial import Delaunay

    pts = disc_coordinates(theta_deg, phi_deg)
    if pts.shape[0] < 3:
        raise BtfscanError(f"directions: need at least 3 distinct directions to interpolate, got {pts.shape[0]}")
    try:
        tri = Delaunay(pts)
    except Exception as exc:  # qhull raises for degenerate sets
        raise BtfscanError(f"directions: cannot triangulate the sampled directions ({exc})") from None
    tris = np.asarray(tri.simplices, dtype=np.int64)
    r_max = float(np.max(np.hypot(pts[:, 0], pts[:, 1])))
    # candidate triangles per cell: those whose bounding box meets the cell
    lo = pts[tris].min(axis=1)
    hi = pts[tris].max(axis=1)
    edges = np.linspace(-1.0, 1.0, GRID + 1)
    starts = [0]
    cells: list[int] = []
    eps = 1e-9
    centroid = pts[tris].mean(axis=1)
    for iy in range(GRID):
        for ix in range(GRID):
            x0, x1, y0, y1 = edges[ix], edges[ix + 1], edges[iy], edges[iy + 1]
            hit = np.nonzero((lo[:, 0] <= x1 + eps) & (hi[:, 0] >= x0 - eps) & (lo[:, 1] <= y1 + eps) & (hi[:, 1] >= y0 - eps))[0]
            if hit.size == 0:  # outside the hull: nearest triangles (queries are clamped first)
                c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
                hit = np.argsort(np.hypot(*(centroid - c).T))[:4]
            cells.extend(hit.tolist())
            starts.append(len(cells))
    return DirectionTable(pts, tris, np.asarray(starts, np.int64), np.asarray(cells, np.int64), r_max)


@lru_cache(maxsize=8)
def _cached_table(key: bytes, n: int) -> DirectionTable:
    d = np.frombuffer(key, dtype=np.float64).reshape(n, 2)
    return build_table(d[:, 0], d[:, 1])


def table_for(directions: NDArray) -> DirectionTable:
    """The (cached) table of the distinct directions (θ, φ) rows of ``directions`` (n, 2)."""
    d = np.ascontiguousarray(directions, dtype=np.float64)
    return _cached_table(d.tobytes(), d.shape[0])


@numba.njit(cache=True, inline="always")
def _bary(px, py, ax, ay, bx, by, cx, cy):
    det = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
    if det == 0.0:
        return -1e30, -1e30, -1e30
    l0 = ((by - cy) * (px - cx) + (cx - bx) * (py - cy)) / det
    l1 = ((cy - ay) * (px - cx) + (ax - cx) * (py - cy)) / det
    return l0, l1, 1.0 - l0 - l1


@numba.njit(cache=True)
def lookup_local(x, y, z, points, triangles, cell_start, cell_tris, r_max, fade, out_idx, out_w):
    """Barycentric taps of the local direction (x, y, z) (need not be unit): 3 indices and weights.

    Returns False (weights zero) when z <= 0 (below the horizon). Beyond the outermost ring the
    value is held constant, or with ``fade`` falls linearly in θ to 0 at the horizon (for light
    directions: a BTF value includes the cosine of the light's elevation).
    """
    if z <= 0.0:
        out_idx[0] = 0
        out_idx[1] = 0
        out_idx[2] = 0
        out_w[0] = 0.0
        out_w[1] = 0.0
        out_w[2] = 0.0
        return False
    rxy = np.sqrt(x * x + y * y)
    theta = np.arctan2(rxy, z)  # radians, in [0, pi/2)
    r = theta / (0.5 * np.pi)
    scale = 1.0
    if r > r_max:
        if fade:
            scale = (1.0 - r) / (1.0 - r_max)
        r = r_max
    if rxy > 0.0:
        px = r * x / rxy
        py = r * y / rxy
    else:
        px = 0.0
        py = 0.0
    g = cell_start.shape[0] - 1
    n = int(np.sqrt(g) + 0.5)
    ix = int((px + 1.0) * 0.5 * n)
    iy = int((py + 1.0) * 0.5 * n)
    ix = min(max(ix, 0), n - 1)
    iy = min(max(iy, 0), n - 1)
    c = iy * n + ix
    best = -1e30
    bt = -1
    b0 = 0.0
    b1 = 0.0
    b2 = 0.0
    for k in range(cell_start[c], cell_start[c + 1]):
        t = cell_tris[k]
        i0 = triangles[t, 0]
        i1 = triangles[t, 1]
        i2 = triangles[t, 2]
        l0, l1, l2 = _bary(px, py, points[i0, 0], points[i0, 1], points[i1, 0], points[i1, 1], points[i2, 0], points[i2, 1])
        m = min(l0, min(l1, l2))
        if m > best:
            best = m
            bt = t
            b0 = l0
            b1 = l1
            b2 = l2
            if m >= 0.0:
                break
    # clamp (only outside the hull or by round-off) and snap near-vertex weights
    b0 = max(b0, 0.0)
    b1 = max(b1, 0.0)
    b2 = max(b2, 0.0)
    s = b0 + b1 + b2
    b0 /= s
    b1 /= s
    b2 /= s
    if b0 > 1.0 - 1e-9:
        b0, b1, b2 = 1.0, 0.0, 0.0
    elif b1 > 1.0 - 1e-9:
        b0, b1, b2 = 0.0, 1.0, 0.0
    elif b2 > 1.0 - 1e-9:
        b0, b1, b2 = 0.0, 0.0, 1.0
    out_idx[0] = triangles[bt, 0]
    out_idx[1] = triangles[bt, 1]
    out_idx[2] = triangles[bt, 2]
    out_w[0] = b0 * scale
    out_w[1] = b1 * scale
    out_w[2] = b2 * scale
    return True


@numba.njit(cache=True)
def _lookup_many(v, points, triangles, cell_start, cell_tris, r_max, fade):
    n = v.shape[0]
    idx = np.zeros((n, 3), np.int64)
    w = np.zeros((n, 3), np.float64)
    for i in range(n):
        lookup_local(v[i, 0], v[i, 1], v[i, 2], points, triangles, cell_start, cell_tris, r_max, fade, idx[i], w[i])
    return idx, w


def barycentric_taps(
    table: DirectionTable, local: NDArray, *, fade: bool = False
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Indices (..., 3) and weights (..., 3) of local directions (..., 3); zero weights below the horizon.

    ``fade``: beyond the outermost ring the weights fall linearly in θ to 0 at 90° (light directions).

    >>> from btfscan.geometry import utia81, angles_to_vectors
    >>> t = table_for(utia81())
    >>> i, w = barycentric_taps(t, angles_to_vectors(30.0, 60.0))
    >>> int(i[w.argmax()]), float(w.max())
    (9, 1.0)
    """
    v = np.asarray(local, dtype=np.float64)
    flat = np.ascontiguousarray(v.reshape(-1, 3))
    idx, w = _lookup_many(flat, table.points, table.triangles, table.cell_start, table.cell_tris, table.r_max, fade)
    return idx.reshape(v.shape[:-1] + (3,)), w.reshape(v.shape[:-1] + (3,))


@lru_cache(maxsize=8)
def _hemisphere_weights(key: bytes, n: int, steps: int) -> NDArray[np.float64]:
    d = np.frombuffer(key, dtype=np.float64).reshape(n, 2)
    table = table_for(d)
    # midpoint rule on (θ, φ) with sin θ dθ dφ
    dt = 0.5 * np.pi / steps
    t = (np.arange(steps) + 0.5) * dt
    p = (np.arange(4 * steps) + 0.5) * (2 * np.pi / (4 * steps))
    tt, pp = np.meshgrid(t, p, indexing="ij")
    v = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], axis=-1)
    idx, w = barycentric_taps(table, v, fade=True)
    dw = (np.sin(tt) * dt * (2 * np.pi / (4 * steps)))[..., None] * w
    out = np.bincount(idx.ravel(), weights=dw.ravel(), minlength=n)
    out.setflags(write=False)
    return out


def hemisphere_weights(directions: NDArray, *, steps: int = 180) -> NDArray[np.float64]:
    """Solid angle (sr) of each light direction's barycentric hat function over the hemisphere.

    ``Σ_k w_k f(ω_k)`` is the hemisphere integral of ``f`` interpolated as a light direction is
    (fading to 0 at the horizon beyond the outermost ring), so the weights sum to less than 2π.

    >>> from btfscan.geometry import utia81
    >>> d = utia81()
    >>> w = hemisphere_weights(d)
    >>> round(float(w @ np.cos(np.radians(d[:, 0])) / np.pi), 2), bool((w > 0).all())  # ∫ cos θ dω = π
    (0.99, True)
    """
    d = np.ascontiguousarray(directions, dtype=np.float64)
    return _hemisphere_weights(d.tobytes(), d.shape[0], int(steps)).copy()

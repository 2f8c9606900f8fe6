"""Perspective camera with orbit parameters and a z-buffer rasteriser (numba).

The rasteriser writes, per pixel, the covering triangle and its perspective-
correct barycentric coordinates; :func:`gbuffer` turns them into position,
shading normal, tangent frame and uv (mm) by interpolating the mesh's vertex
attributes. World +z is up; scene units are mm (``docs/rendering.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from btfscan._errors import BtfscanError
from btfscan.render._mesh import Mesh


@dataclass(frozen=True)
class Camera:
    """Perspective camera looking at ``target`` from an orbit position.

    ``azimuth_deg`` counter-clockwise about +z from +x, ``elevation_deg`` above the
    xy plane, ``distance_mm`` from the target, ``fov_deg`` the vertical field of view.
    """

    azimuth_deg: float = -90.0
    elevation_deg: float = 35.0
    distance_mm: float = 160.0
    fov_deg: float = 30.0
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not 0 < self.fov_deg < 180:
            raise BtfscanError(f"camera fov_deg: must lie in (0, 180), got {self.fov_deg}")
        if not self.distance_mm > 0:
            raise BtfscanError(f"camera distance_mm: must be > 0, got {self.distance_mm}")
        if abs(self.elevation_deg) >= 90:
            raise BtfscanError(f"camera elevation_deg: must lie in (-90, 90), got {self.elevation_deg}")

    @property
    def position(self) -> NDArray[np.float64]:
        a, e = np.radians(self.azimuth_deg), np.radians(self.elevation_deg)
        d = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        return np.asarray(self.target, dtype=np.float64) + self.distance_mm * d

    def basis(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Camera right, up and forward unit vectors (world)."""
        fwd = np.asarray(self.target, dtype=np.float64) - self.position
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        return right, up, fwd

    def rays(self, width: int, height: int) -> NDArray[np.float64]:
        """Unit world directions (height, width, 3) through the pixel centres."""
        right, up, fwd = self.basis()
        f = 0.5 * height / np.tan(np.radians(self.fov_deg) / 2)
        x = np.arange(width) + 0.5 - width / 2
        y = height / 2 - (np.arange(height) + 0.5)
        d = fwd * f + right * x[None, :, None] + up * y[:, None, None]
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def project(self, points: NDArray, width: int, height: int) -> tuple[NDArray, NDArray]:
        """Pixel coordinates (n, 2) (x right, y down, pixel centres at +0.5) and depth (n,)."""
        right, up, fwd = self.basis()
        rel = np.asarray(points, dtype=np.float64) - self.position
        z = rel @ fwd
        f = 0.5 * height / np.tan(np.radians(self.fov_deg) / 2)
        zs = np.where(z > 1e-9, z, 1e-9)
        sx = width / 2 + f * (rel @ right) / zs
        sy = height / 2 - f * (rel @ up) / zs
        return np.stack([sx, sy], -1), z


@numba.njit(cache=True)
def _rasterise(xy, z, faces, width, height, near):
    face_id = np.full((height, width), -1, np.int32)
    bary = np.zeros((height, width, 3), np.float32)
    depth = np.full((height, width), np.inf, np.float64)
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        z0, z1, z2 = z[i0], z[i1], z[i2]
        if z0 < near or z1 < near or z2 < near:
            continue
        x0, y0 = xy[i0, 0], xy[i0, 1]
        x1, y1 = xy[i1, 0], xy[i1, 1]
        x2, y2 = xy[i2, 0], xy[i2, 1]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area == 0.0:
            continue
        xmin = max(int(np.floor(min(x0, min(x1, x2)))), 0)
        xmax = min(int(np.ceil(max(x0, max(x1, x2)))), width - 1)
        ymin = max(int(np.floor(min(y0, min(y1, y2)))), 0)
        ymax = min(int(np.ceil(max(y0, max(y1, y2)))), height - 1)
        inv = 1.0 / area
        for py in range(ymin, ymax + 1):
            cy = py + 0.5
            for px in range(xmin, xmax + 1):
                cx = px + 0.5
                w0 = ((x1 - cx) * (y2 - cy) - (x2 - cx) * (y1 - cy)) * inv
                w1 = ((x2 - cx) * (y0 - cy) - (x0 - cx) * (y2 - cy)) * inv
                w2 = 1.0 - w0 - w1
                # a small tolerance: a pixel centre exactly on a shared edge or vertex is not lost
                if w0 < -1e-9 or w1 < -1e-9 or w2 < -1e-9:
                    continue
                w0 = max(w0, 0.0)
                w1 = max(w1, 0.0)
                w2 = max(w2, 0.0)
                # perspective-correct: 1/z is linear in screen space
                q0, q1, q2 = w0 / z0, w1 / z1, w2 / z2
                s = q0 + q1 + q2
                d = 1.0 / s
                if d < depth[py, px]:
                    depth[py, px] = d
                    face_id[py, px] = f
                    bary[py, px, 0] = q0 / s
                    bary[py, px, 1] = q1 / s
                    bary[py, px, 2] = q2 / s
    return face_id, bary


@dataclass(frozen=True)
class GBuffer:
    """Per covered pixel (``mask`` (H, W) true): position, normal, tangent, bitangent (P, 3), uv (P, 2) mm."""

    mask: NDArray[np.bool_]
    position: NDArray[np.float64]
    normal: NDArray[np.float64]
    tangent: NDArray[np.float64]
    bitangent: NDArray[np.float64]
    uv: NDArray[np.float64]


def gbuffer(mesh: Mesh, camera: Camera, width: int, height: int, *, uv_rotation_deg: float = 0.0) -> GBuffer:
    """Rasterise ``mesh`` and interpolate its attributes; the frame faces the camera (two-sided).

    ``uv_rotation_deg`` turns the material on the surface (tangent frame and uv together).
    """
    if width < 1 or height < 1:
        raise BtfscanError(f"image size: width and height must be >= 1, got {width}×{height}")
    xy, z = camera.project(mesh.vertices, width, height)
    face_id, bary = _rasterise(xy, z, np.ascontiguousarray(mesh.faces), int(width), int(height), 1e-6)
    mask = face_id >= 0
    f = mesh.faces[face_id[mask]]
    b = bary[mask].astype(np.float64)

    def interp(a: NDArray) -> NDArray:
        return a[f[:, 0]] * b[:, 0:1] + a[f[:, 1]] * b[:, 1:2] + a[f[:, 2]] * b[:, 2:3]

    pos = interp(mesh.vertices)
    n = interp(mesh.normals)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    t = interp(mesh.tangents)
    t -= np.sum(t * n, axis=1, keepdims=True) * n
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    bt = np.cross(n, t)
    uv = interp(mesh.uv)
    # view from the back side (decided by the triangle, oriented like its vertex normals, not by the
    # interpolated normal, which may face away at a silhouette): mirror the frame to face the camera
    v0, v1, v2 = mesh.vertices[f[:, 0]], mesh.vertices[f[:, 1]], mesh.vertices[f[:, 2]]
    fn = np.cross(v1 - v0, v2 - v0)
    vn = mesh.normals[f[:, 0]] + mesh.normals[f[:, 1]] + mesh.normals[f[:, 2]]
    fn *= np.where(np.sum(fn * vn, axis=1) < 0, -1.0, 1.0)[:, None]
    view = camera.position - pos
    back = np.sum(view * fn, axis=1) < 0
    n[back] *= -1
    bt[back] *= -1
    if uv_rotation_deg:
        a = np.radians(uv_rotation_deg)
        c, s = np.cos(a), np.sin(a)
        t, bt = c * t + s * bt, -s * t + c * bt
        uv = np.stack([c * uv[:, 0] + s * uv[:, 1], -s * uv[:, 0] + c * uv[:, 1]], -1)
    return GBuffer(mask, pos, n, t, bt, uv)

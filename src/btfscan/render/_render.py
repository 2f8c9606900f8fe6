"""Rendering a BTF on a shape (paper §V, Fig. 6: the evaluation is a set of renderings).

A pixel's value is in the BTF's own unit (``docs/conventions.md``): a BTF value is
what the camera reads under a directional light of unit irradiance at normal
incidence, so under a directional light of irradiance E the pixel is E × BTF(ωi,
ωv, uv); a point light of intensity I at distance d gives E = I / d² (mm);
an environment map M (π × radiance, :mod:`btfscan.render._envmap`) gives
Σ_k ŵ_k M(ω_k) BTF(ω_k, ωv, uv) over the BTF's sampled light directions ω_k, with
ŵ_k the solid angle of direction k's barycentric cell divided by Σ_j w_j cos θ_j
(so a white Lambertian surface under a uniform map renders exactly to its albedo).
No shadows or inter-reflections. See ``docs/rendering.md``.
"""

from __future__ import annotations

import hashlib

import json
import os
import tomllib
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from btfscan._errors import BtfscanError
from btfscan.geometry import angles_to_vectors
from btfscan.render import _shade
from btfscan.render._btf import _HALF_LUT, BtfSource, as_btf
from btfscan.render._envmap import load_environment, prefilter
from btfscan.render._lookup import hemisphere_weights
from btfscan.render._mesh import Mesh, make_shape
from btfscan.render._raster import Camera, gbuffer


def _rgb(v: Any, name: str) -> tuple[float, float, float]:
    a = np.broadcast_to(np.asarray(v, dtype=np.float64), (3,))
    if not np.isfinite(a).all() or (a < 0).any():
        raise BtfscanError(f"{name}: expected a non-negative number or RGB triple, got {v!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


def _orbit(azimuth_deg: float, elevation_deg: float) -> NDArray[np.float64]:
    return angles_to_vectors(90.0 - elevation_deg, azimuth_deg)


@dataclass(frozen=True)
class DirectionalLight:
    """A distant light towards world ``direction`` with ``irradiance`` (RGB) at normal incidence."""

    direction: tuple[float, float, float] = (0.0, -0.5, 1.0)
    irradiance: Any = 1.0

    @classmethod
    def orbit(cls, azimuth_deg: float, elevation_deg: float, *, irradiance: Any = 1.0) -> "DirectionalLight":
        return cls(tuple(_orbit(azimuth_deg, elevation_deg)), irradiance)


@dataclass(frozen=True)
class PointLight:
    """An isotropic point light at ``position`` (mm); irradiance intensity / d² (d in mm), RGB."""

    position: tuple[float, float, float] = (0.0, -100.0, 150.0)
    intensity: Any = 32500.0

    @classmethod
    def orbit(cls, azimuth_deg: float, elevation_deg: float, distance_mm: float, *, irradiance: Any = 1.0,
              target: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> "PointLight":
        """A point light on an orbit about ``target`` delivering ``irradiance`` there."""
        p = np.asarray(target, dtype=np.float64) + distance_mm * _orbit(azimuth_deg, elevation_deg)
        return cls(tuple(p), tuple(np.asarray(_rgb(irradiance, "irradiance")) * distance_mm**2))


@dataclass(frozen=True)
class EnvironmentLight:
    """A lat-long environment map (a name in ``ENV_MAPS``, an EXR/HDR path or an array).

    ``rotation_deg`` turns it counter-clockwise about +z (seen from above), ``scale`` multiplies it,
    ``background`` shows it behind the shape.
    """

    map: Any = "studio"
    rotation_deg: float = 0.0
    scale: float = 1.0
    background: bool = True


@dataclass(frozen=True)
class Scene:
    """Shape (a :class:`Mesh`, a built-in name or a mesh path), camera, light and image size."""

    shape: Any = "sphere"
    shape_options: dict = field(default_factory=dict)
    camera: Camera = field(default_factory=Camera)
    light: Any = field(default_factory=lambda: PointLight.orbit(-45.0, 50.0, 200.0))
    width: int = 512
    height: int = 512
    uv_rotation_deg: float = 0.0
    uv_offset_mm: tuple[float, float] = (0.0, 0.0)
    background: Any = 0.0
    supersample: int = 1
    mipmap: bool = True


def _mesh_of(scene: Scene) -> Mesh:
    if isinstance(scene.shape, Mesh):
        return scene.shape
    return make_shape(str(scene.shape), **dict(scene.shape_options))


def _light_arrays(light: Any, src: BtfSource):
    empty_map = np.zeros((2, 2, 3), np.float32)
    no_dirs = np.zeros((1, 3))
    no_w = np.zeros(1)
    if isinstance(light, DirectionalLight):
        d = np.asarray(light.direction, dtype=np.float64)
        if not np.linalg.norm(d) > 0:
            raise BtfscanError("directional light: direction must be a non-zero vector")
        return _shade.LIGHT_DIRECTIONAL, d / np.linalg.norm(d), np.asarray(_rgb(light.irradiance, "irradiance")), empty_map, no_dirs, no_w
    if isinstance(light, PointLight):
        return _shade.LIGHT_POINT, np.asarray(light.position, np.float64), np.asarray(_rgb(light.intensity, "intensity")), empty_map, no_dirs, no_w
    if isinstance(light, EnvironmentLight):
        env = _env_for_dirs(light, src.light_dirs)
        lloc = angles_to_vectors(src.light_dirs[:, 0], src.light_dirs[:, 1])
        w = hemisphere_weights(src.light_dirs)
        lw = w / float(np.sum(w * lloc[:, 2]))
        return _shade.LIGHT_ENV, np.zeros(3), np.zeros(3), env, lloc, lw
    raise BtfscanError(f"light: expected a DirectionalLight, PointLight or EnvironmentLight, got {type(light).__name__}")


def _rotate_map(m: NDArray, deg: float) -> NDArray:
    if not deg:
        return m
    shift = int(round(deg / 360.0 * m.shape[1]))  # what was at azimuth a is now at a + deg
    return np.roll(m, shift, axis=1)


def _spacing_deg(light_dirs: NDArray) -> float:
    v = angles_to_vectors(light_dirs[:, 0], light_dirs[:, 1])
    c = v @ v.T
    np.fill_diagonal(c, -1)
    return float(np.degrees(np.median(np.arccos(np.clip(c.max(axis=1), -1, 1)))))


_ENV_CACHE: dict[tuple, NDArray] = {}


def _array_digest(a: NDArray) -> tuple:
    a = np.ascontiguousarray(a)
    return (a.shape, a.dtype.str, hashlib.blake2b(a.data, digest_size=16).hexdigest())


def _env_for_dirs(light: EnvironmentLight, light_dirs: NDArray) -> NDArray:
    """The light's map prefiltered to the cell size of the sampled light directions (θ, φ) rows."""
    base = load_environment(light.map)
    sigma = 0.4 * _spacing_deg(light_dirs)
    # Arrays are keyed by content: an id() is reused once the array is freed.
    src_key = _array_digest(base) if isinstance(light.map, np.ndarray) else str(light.map)
    key = (src_key, round(sigma, 3), light.rotation_deg)
    if key not in _ENV_CACHE:
        _ENV_CACHE.clear() if len(_ENV_CACHE) > 8 else None
        _ENV_CACHE[key] = prefilter(_rotate_map(base, light.rotation_deg), sigma_deg=sigma)
    return _ENV_CACHE[key] * np.float32(light.scale)


def _background(scene: Scene, mask: NDArray, h: int, w: int) -> NDArray[np.float32]:
    img = np.zeros((h, w, 3), np.float32)
    light = scene.light
    if isinstance(light, EnvironmentLight) and light.background:
        m = _rotate_map(load_environment(light.map), light.rotation_deg) * np.float32(light.scale)
        rays = scene.camera.rays(w, h)[~mask]
        el = np.arcsin(np.clip(rays[:, 2], -1, 1))
        az = np.mod(np.arctan2(rays[:, 1], rays[:, 0]), 2 * np.pi)
        r = np.clip(((0.5 - el / np.pi) * m.shape[0]).astype(int), 0, m.shape[0] - 1)
        c = np.clip((az / (2 * np.pi) * m.shape[1]).astype(int), 0, m.shape[1] - 1)
        img[~mask] = m[r, c]
    else:
        img[~mask] = _rgb(scene.background, "background")
    return img


def _texel_level(gb: Any, w: int, h: int, pitch: float) -> NDArray[np.float64]:
    """Pyramid level per covered pixel: log2 of its footprint in texels (the smaller of the one-sided
    differences to its neighbours along each image axis, so a uv seam does not blur its pixels)."""
    uv = np.full((h, w, 2), np.nan)
    uv[gb.mask] = gb.uv
    def step(axis: int) -> NDArray:
        d = np.linalg.norm(np.diff(uv, axis=axis), axis=-1)
        pad = [(0, 0), (0, 0)]
        pad[axis] = (1, 0)
        fwd = np.pad(d, pad, constant_values=np.nan)
        pad[axis] = (0, 1)
        bwd = np.pad(d, pad, constant_values=np.nan)
        return np.fmin(fwd, bwd)
    fp = np.fmax(step(0), step(1))[gb.mask] / pitch
    fp = np.where(np.isfinite(fp), fp, 1.0)
    return np.log2(np.maximum(fp, 1.0))


def render(btf: Any, scene: Scene | str | None = None, *, pixel_pitch_mm: float | None = None,
           progress: bool = False) -> NDArray[np.float32]:
    """Render ``btf`` (a path, an ImageSet or any BTF-like object) in ``scene``; linear RGB (H, W, 3) float32.

    ``scene`` is a :class:`Scene`, a preset name (:data:`SCENE_PRESETS`) or a TOML/JSON scene file.

    >>> import numpy as np
    >>> from btfscan.render import lambertian_btf, render, Scene, DirectionalLight, Camera
    >>> btf = lambertian_btf(albedo=0.5)
    >>> img = render(btf, Scene(shape="plane", width=16, height=16, camera=Camera(elevation_deg=89.0),
    ...              light=DirectionalLight((0.0, 0.0, 1.0))))
    >>> round(float(img[8, 8, 0]), 4)
    0.5
    """
    sc = load_scene(scene) if not isinstance(scene, Scene) else scene
    src = as_btf(btf, pixel_pitch_mm=pixel_pitch_mm)
    ss = max(1, int(sc.supersample))
    w, h = int(sc.width) * ss, int(sc.height) * ss
    mesh = _mesh_of(sc)
    gb = gbuffer(mesh, sc.camera, w, h, uv_rotation_deg=sc.uv_rotation_deg)
    kind, lvec, lrgb, env, lloc, lw = _light_arrays(sc.light, src)
    uv = gb.uv + np.asarray(sc.uv_offset_mm, dtype=np.float64)
    cam = sc.camera.position
    lt, vt = src.light_table, src.view_table
    args_l = (lt.points, lt.triangles, lt.cell_start, lt.cell_tris, lt.r_max)
    args_v = (vt.points, vt.triangles, vt.cell_start, vt.cell_tris, vt.r_max)
    npx = gb.position.shape[0]
    out = np.zeros((npx, 3), np.float64)
    geo = [np.ascontiguousarray(a) for a in (gb.tangent, gb.bitangent, gb.normal, gb.position, uv)]
    if src.dense is not None:
        level = _texel_level(gb, w, h, src.pitch_mm) if sc.mipmap else np.zeros(npx)
        _shade.shade_dense(*geo, level, cam, src.pitch_mm, kind, lvec, lrgb, env, lloc, lw, *args_l, *args_v,
                           src.index, *src.dense, _HALF_LUT, out)
    else:
        ntap = 9 if kind != _shade.LIGHT_ENV else 3 * lloc.shape[0]
        block = max(64, (1 << 21) // (4 * ntap))
        for s in tqdm(range(0, npx, block), disable=None if progress else True, desc="render", unit="block"):
            e = min(npx, s + block)
            n = e - s
            imgs = np.zeros((n, ntap), np.int64)
            wts = np.zeros((n, ntap, 3), np.float64)
            rows = np.zeros((n, 4), np.int64)
            cols = np.zeros((n, 4), np.int64)
            tw = np.zeros((n, 4), np.float64)
            part = [a[s:e] for a in geo]
            _shade.list_taps(*part, cam, src.pitch_mm, src.height, src.width, kind, lvec, lrgb, env, lloc, lw,
                             *args_l, *args_v, src.index, imgs, wts, rows, cols, tw)
            ii = np.broadcast_to(imgs[:, :, None], (n, ntap, 4))
            rr = np.broadcast_to(rows[:, None, :], (n, ntap, 4))
            cc = np.broadcast_to(cols[:, None, :], (n, ntap, 4))
            vals = np.asarray(src.obj.sample(ii, rr, cc), dtype=np.float64)  # (n, T, 4, 3)
            out[s:e] = np.einsum("ntqc,ntc,nq->nc", vals, wts, tw)
    img = _background(sc, gb.mask, h, w)
    img[gb.mask] = out.astype(np.float32)
    if ss > 1:
        img = img.reshape(sc.height, ss, sc.width, ss, 3).mean(axis=(1, 3))
    return img


# --- scenes: presets and files -------------------------------------------------------------------

def _preset(shape: str, light: Any, **kw: Any) -> Scene:
    return Scene(shape=shape, light=light, **kw)


SCENE_PRESETS: dict[str, Any] = {
    "sphere-point": lambda: _preset("sphere", PointLight.orbit(-45.0, 50.0, 200.0)),
    "sphere-directional": lambda: _preset("sphere", DirectionalLight.orbit(-45.0, 50.0)),
    "sphere-studio": lambda: _preset("sphere", EnvironmentLight("studio")),
    "sphere-sky": lambda: _preset("sphere", EnvironmentLight("sky")),
    "plane-point": lambda: _preset("plane", PointLight.orbit(-60.0, 45.0, 200.0), camera=Camera(elevation_deg=50.0, distance_mm=150.0)),
    "cylinder-point": lambda: _preset("cylinder", PointLight.orbit(-45.0, 40.0, 200.0), camera=Camera(elevation_deg=20.0, distance_mm=170.0)),
    "cloth-studio": lambda: _preset("cloth", EnvironmentLight("studio"), camera=Camera(elevation_deg=40.0, distance_mm=200.0)),
    "cloth-point": lambda: _preset("cloth", PointLight.orbit(-40.0, 45.0, 220.0), camera=Camera(elevation_deg=40.0, distance_mm=200.0)),
}


def _light_from_dict(d: dict) -> Any:
    d = dict(d)
    kind = d.pop("type", "point")
    try:
        if kind == "directional":
            if "direction" in d:
                return DirectionalLight(tuple(d["direction"]), d.get("irradiance", 1.0))
            return DirectionalLight.orbit(d.get("azimuth_deg", -45.0), d.get("elevation_deg", 50.0), irradiance=d.get("irradiance", 1.0))
        if kind == "point":
            if "position" in d:
                return PointLight(tuple(d["position"]), d.get("intensity", 1.0))
            return PointLight.orbit(d.get("azimuth_deg", -45.0), d.get("elevation_deg", 50.0), d.get("distance_mm", 200.0),
                                    irradiance=d.get("irradiance", 1.0))
        if kind in ("environment", "env"):
            return EnvironmentLight(d.get("map", "studio"), float(d.get("rotation_deg", 0.0)), float(d.get("scale", 1.0)),
                                    bool(d.get("background", True)))
    except (TypeError, ValueError) as exc:
        raise BtfscanError(f"scene light: {exc}") from None
    raise BtfscanError(f"scene light type: {kind!r}; expected 'directional', 'point' or 'environment'")


def scene_from_dict(d: dict, *, base: Scene | None = None) -> Scene:
    """A :class:`Scene` from a mapping (the contents of a scene file; see ``docs/rendering.md``)."""
    d = dict(d)
    sc = base or Scene()
    if "preset" in d:
        sc = load_scene(d.pop("preset"))
    kw: dict[str, Any] = {}
    known = {"shape", "shape_options", "camera", "light", "width", "height", "uv_rotation_deg", "uv_offset_mm",
             "background", "supersample", "mipmap"}
    bad = set(d) - known
    if bad:
        raise BtfscanError(f"scene: unknown keys {sorted(bad)}; expected some of {sorted(known | {'preset'})}")
    for k in ("shape", "shape_options", "width", "height", "uv_rotation_deg", "background", "supersample", "mipmap"):
        if k in d:
            kw[k] = d[k]
    if "uv_offset_mm" in d:
        kw["uv_offset_mm"] = tuple(d["uv_offset_mm"])
    if "camera" in d:
        c = dict(d["camera"])
        if "target" in c:
            c["target"] = tuple(c["target"])
        try:
            kw["camera"] = replace(sc.camera, **c)
        except TypeError as exc:
            raise BtfscanError(f"scene camera: {exc}") from None
    if "light" in d:
        kw["light"] = _light_from_dict(d["light"])
    return replace(sc, **kw)


def load_scene(scene: Scene | str | os.PathLike | None) -> Scene:
    """A preset name, a TOML/JSON scene file, a Scene, or None (the default ``sphere-point``)."""
    if scene is None:
        return SCENE_PRESETS["sphere-point"]()
    if isinstance(scene, Scene):
        return scene
    s = str(scene)
    if s in SCENE_PRESETS:
        return SCENE_PRESETS[s]()
    if not os.path.exists(s):
        raise BtfscanError(f"scene: {s!r} is neither a preset ({', '.join(SCENE_PRESETS)}) nor a scene file")
    try:
        with open(s, "rb") as f:
            data = tomllib.load(f) if s.lower().endswith(".toml") else json.load(f)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BtfscanError(f"{s}: not a valid scene file ({exc})") from None
    return scene_from_dict(data)

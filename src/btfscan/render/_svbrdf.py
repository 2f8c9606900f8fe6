"""Rendering the ``model`` method's SVBRDF maps, side by side with the BTF, and comparing renderings.

The SVBRDF (per-texel maps ``normal``, ``albedo``, ``specular``, ``roughness``,
``anisotropy``, ``fresnel_f0``, ``retro``, ``retro_width``; ``docs/model.md``) is
evaluated at each pixel's exact light and view directions (no interpolation
between sampled directions), with the same value unit as a BTF
(``docs/rendering.md``). An environment light is integrated over the BTF
sampling's light directions with the same weights as for a BTF.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from numpy.typing import NDArray

from btfscan._errors import BtfscanError
from btfscan.geometry import angles_to_vectors, utia81, vectors_to_angles
from btfscan.reconstruct import evaluate_model_pairs, maps_to_params
from btfscan.render import _shade
from btfscan.render._lookup import hemisphere_weights
from btfscan.render._raster import gbuffer
from btfscan.render._render import (
    DirectionalLight,
    EnvironmentLight,
    PointLight,
    Scene,
    _background,
    _env_for_dirs,
    _mesh_of,
    _rgb,
    _texel_level,
    load_scene,
    render,
)

MAP_NAMES = ("normal", "albedo", "specular", "roughness", "anisotropy", "fresnel_f0", "retro", "retro_width")


def load_svbrdf(source: Any) -> tuple[NDArray[np.float64], int, int, float | None]:
    """Parameters (h·w, 16), h, w and the pixel pitch of a model-method store (path) or a dict of maps."""
    pitch = None
    if isinstance(source, (str, os.PathLike)):
        import zarr

        from btfscan.io import open_imageset

        ds = open_imageset(source, kind="btf")
        pitch = ds.pixel_pitch_mm
        group = zarr.open_group(str(source), mode="r")
        missing = [k for k in MAP_NAMES if k not in group]
        if missing:
            raise BtfscanError(f"{source}: no SVBRDF maps ({', '.join(missing)} missing); reconstruct it with "
                               "--method model")
        maps = {k: np.asarray(group[k][...]) for k in MAP_NAMES}
    elif isinstance(source, dict):
        maps = source
        pitch = source.get("pixel_pitch_mm")
    else:
        raise BtfscanError(f"SVBRDF: expected a model-method store path or a dict of maps, got {type(source).__name__}")
    try:
        params = maps_to_params(maps)
    except ValueError as exc:
        raise BtfscanError(f"SVBRDF maps: {exc}") from None
    h, w = np.asarray(maps["normal"]).shape[:2]
    return params, int(h), int(w), pitch


def _param_pyramid(params: NDArray, h: int, w: int) -> tuple[NDArray, list[tuple[int, int, int]]]:
    """Parameter maps box-averaged 2 × 2 per level (wrapping), stacked: (T, 16) and (offset, h, w) per level.

    Averaging parameters only approximates averaging the reflectance they describe; it keeps
    minified textures from aliasing.
    """
    from btfscan.render._btf import _level_sizes

    levels, info, off = [params.reshape(h, w, -1)], [(0, h, w)], h * w
    for a, b in _level_sizes(h, w)[1:]:
        p = levels[-1]
        ph, pw = p.shape[:2]
        r0, c0 = np.arange(0, ph, 2), np.arange(0, pw, 2)
        r1, c1 = (r0 + 1) % ph, (c0 + 1) % pw
        q = 0.25 * (p[r0][:, c0] + p[r0][:, c1] + p[r1][:, c0] + p[r1][:, c1])
        levels.append(q)
        info.append((off, a, b))
        off += a * b
    return np.concatenate([lv.reshape(-1, params.shape[1]) for lv in levels]), info


def _texel_index(uv: NDArray, pitch_x: float, pitch_y: float, h: int, w: int, off: int = 0) -> tuple[NDArray, NDArray]:
    x = uv[:, 0] / pitch_x - 0.5
    y = -uv[:, 1] / pitch_y - 0.5
    c0, r0 = np.floor(x), np.floor(y)
    fx, fy = x - c0, y - r0
    c0 = c0.astype(np.int64) % w
    r0 = r0.astype(np.int64) % h
    c1, r1 = (c0 + 1) % w, (r0 + 1) % h
    idx = off + np.stack([r0 * w + c0, r0 * w + c1, r1 * w + c0, r1 * w + c1], -1)
    wt = np.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], -1)
    return idx, wt


def render_svbrdf(source: Any, scene: Scene | str | None = None, *, pixel_pitch_mm: float | None = None,
                  block: int = 1 << 16) -> NDArray[np.float32]:
    """Render SVBRDF maps (a model-method store or a dict of maps) in ``scene``; linear RGB (H, W, 3)."""
    sc = load_scene(scene)
    params, h, w, pitch = load_svbrdf(source)
    pitch = pixel_pitch_mm if pixel_pitch_mm is not None else pitch
    if pitch is None or not pitch > 0:
        raise BtfscanError("SVBRDF pixel_pitch_mm: the store has none; pass pixel_pitch_mm=")
    ss = max(1, int(sc.supersample))
    W, H = int(sc.width) * ss, int(sc.height) * ss
    gb = gbuffer(_mesh_of(sc), sc.camera, W, H, uv_rotation_deg=sc.uv_rotation_deg)
    uv = gb.uv + np.asarray(sc.uv_offset_mm, dtype=np.float64)
    frame = np.stack([gb.tangent, gb.bitangent, gb.normal], axis=1)  # (P, 3, 3) rows T, B, N
    view = sc.camera.position - gb.position
    lv = np.einsum("pij,pj->pi", frame, view)
    lv[:, 2] = np.maximum(lv[:, 2], 1e-3 * np.linalg.norm(lv, axis=1))
    tv, pv = vectors_to_angles(lv)
    tv = np.minimum(tv, 89.9)
    if sc.mipmap:
        params, info = _param_pyramid(params, h, w)
        level = np.clip(_texel_level(gb, W, H, float(pitch)), 0, len(info) - 1)
        l0 = np.floor(level).astype(np.int64)
        fl = level - l0
        idx = np.zeros((l0.size, 8), np.int64)
        wt = np.zeros((l0.size, 8))
        for lv, (o, lh, lw) in enumerate(info):
            for dl, frac in ((0, 1 - fl), (1, fl)):
                sel = l0 + dl == lv
                if sel.any():
                    i4, w4 = _texel_index(uv[sel], float(pitch) * w / lw, float(pitch) * h / lh, lh, lw, o)
                    idx[sel, 4 * dl : 4 * dl + 4] = i4
                    wt[sel, 4 * dl : 4 * dl + 4] = w4 * frac[sel, None]
    else:
        idx, wt = _texel_index(uv, float(pitch), float(pitch), h, w)
    ntex = idx.shape[1]
    out = np.zeros((gb.position.shape[0], 3))
    light = sc.light
    if isinstance(light, (DirectionalLight, PointLight)):
        if isinstance(light, DirectionalLight):
            ld = np.broadcast_to(np.asarray(light.direction, np.float64), gb.position.shape)
            e = np.broadcast_to(np.asarray(_rgb(light.irradiance, "irradiance")), gb.position.shape)
        else:
            ld = np.asarray(light.position, np.float64) - gb.position
            e = np.asarray(_rgb(light.intensity, "intensity"))[None, :] / np.sum(ld * ld, axis=1, keepdims=True)
        ll = np.einsum("pij,pj->pi", frame, ld)
        up = ll[:, 2] > 0
        ti, pi = vectors_to_angles(ll)
        dirs = np.column_stack([ti, pi, tv, pv])
        for s in range(0, dirs.shape[0], block):
            sl = slice(s, s + block)
            n = dirs[sl].shape[0]
            vals = evaluate_model_pairs(np.repeat(dirs[sl], ntex, axis=0), params[idx[sl].ravel()]).reshape(n, ntex, 3)
            out[sl] = np.einsum("nqc,nq->nc", vals, wt[sl]) * e[sl]
        out[~up] = 0.0
    elif isinstance(light, EnvironmentLight):
        ldirs = utia81()
        lloc = angles_to_vectors(ldirs[:, 0], ldirs[:, 1])
        wk = hemisphere_weights(ldirs)
        wk = wk / float(np.sum(wk * lloc[:, 2]))
        env = _env_for_dirs(light, ldirs)
        # one texel per pixel (the nearest, on the nearer pyramid level): 81 evaluations a pixel
        if ntex == 8:
            coarse = wt[:, 4:].sum(axis=1) > 0.5
            wsel = np.where(coarse[:, None], wt[:, 4:], wt[:, :4])
            isel = np.where(coarse[:, None], idx[:, 4:], idx[:, :4])
        else:
            wsel, isel = wt, idx
        nearest = isel[np.arange(isel.shape[0]), np.argmax(wsel, axis=1)]
        for k in range(ldirs.shape[0]):
            world = np.einsum("pij,i->pj", frame, lloc[k])
            m = _shade.env_many(env, np.ascontiguousarray(world))
            dirs = np.column_stack([np.full(tv.shape, ldirs[k, 0]), np.full(tv.shape, ldirs[k, 1]), tv, pv])
            out += wk[k] * m * evaluate_model_pairs(dirs, params[nearest])
    else:
        raise BtfscanError(f"light: unsupported {type(light).__name__}")
    img = _background(sc, gb.mask, H, W)
    img[gb.mask] = out.astype(np.float32)
    if ss > 1:
        img = img.reshape(sc.height, ss, sc.width, ss, 3).mean(axis=(1, 3))
    return img


def side_by_side(btf: Any, scene: Scene | str | None = None, *, svbrdf: Any = None,
                 pixel_pitch_mm: float | None = None, gap: int = 8) -> NDArray[np.float32]:
    """The BTF's rendering (left) and its SVBRDF maps' (right) in one image, ``gap`` px apart.

    ``svbrdf`` defaults to ``btf`` itself (a model-method store holds both).
    """
    a = render(btf, scene, pixel_pitch_mm=pixel_pitch_mm)
    b = render_svbrdf(btf if svbrdf is None else svbrdf, scene, pixel_pitch_mm=pixel_pitch_mm)
    sep = np.ones((a.shape[0], gap, 3), np.float32)
    return np.concatenate([a, sep, b], axis=1)


def compare_renderings(btf_a: Any, btf_b: Any, scene: Scene | str | None = None, *, exposure: float = 1.0,
                       pixel_pitch_mm: float | None = None) -> dict[str, Any]:
    """Render two BTFs in the same scene and compare them: PSNR (sRGB and linear), SSIM and FLIP.

    ``btf_a`` is the reference. Returns the metrics of :func:`btfscan.evaluate.rendering_metrics`
    and the two images (``reference``, ``test``) — FLIP standing in for the paper's VDP2 (§V).
    """
    from btfscan.evaluate import rendering_metrics

    sc = load_scene(scene)
    ref = render(btf_a, sc, pixel_pitch_mm=pixel_pitch_mm)
    test = render(btf_b, sc, pixel_pitch_mm=pixel_pitch_mm)
    out: dict[str, Any] = dict(rendering_metrics(ref, test, exposure=exposure))
    out["reference"] = ref
    out["test"] = test
    return out

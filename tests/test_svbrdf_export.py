"""SVBRDF export: Mitsuba 3 renders the exported scene like btfscan's own evaluation of the maps,
the glTF file re-reads (pygltflib) with textures equal to the maps, and a BTF without maps is refused.

Tolerance of the Mitsuba comparison (uniform maps, directions with θ ≤ 45°):
- diffuse: 0.5 % — Mitsuba's principled diffuse is Disney's, which differs from Lambert by the
  factors 1 + (F_D90 − 1)(1 − cos θ)^5, at most ≈ 0.3 % for θ ≤ 45°; 16-bit sRGB texture
  quantisation adds < 1e-4.
- specular: the lobes are the same GGX with Smith shadowing (Mitsuba's separable G differs from
  btfscan's height-correlated G by < 0.1 % at these angles), but the Fresnel terms differ by design
  (btfscan: Schlick divided by F0; Mitsuba: the dielectric Fresnel of the ior that its ``specular``
  sets). Raw agreement is within 12 % (docs/formats.md tabulates it); with the specular part of
  btfscan's evaluation multiplied by the ratio of the two Fresnel terms the renders agree within 1 %.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.geometry import angles_to_vectors, btf_directions
from btfscan.io import write_imageset
from btfscan.reconstruct import (
    evaluate_model_pairs,
    export_svbrdf,
    maps_to_params,
    parameter_maps,
    target_maps,
    write_svbrdf,
)

DIRS = np.array([[0, 0, 0, 0], [30, 0, 30, 180], [45, 90, 20, 270], [40, 30, 40, 200], [45, 0, 45, 180],
                 [35, 210, 25, 300]], float)


def _uniform(kd, ks, ax, ay, f0, h=6, w=6):
    p = np.zeros(16)
    p[3:7] = [np.log(ax), np.log(ay), f0, np.log(0.3)]
    p[7:10], p[10:13] = kd, ks
    return parameter_maps(np.tile(p, (h * w, 1)), (h, w))


def _random_maps(h=5, w=7, seed=0):
    rng = np.random.default_rng(seed)
    p = np.zeros((h * w, 16))
    p[:, 0:2] = rng.uniform(-0.5, 0.5, (h * w, 2))
    p[:, 2] = rng.uniform(0, np.pi, h * w)
    p[:, 3:5] = np.log(rng.uniform(0.05, 1.0, (h * w, 2)))
    p[:, 5] = rng.uniform(0.02, 1.0, h * w)
    p[:, 6] = np.log(rng.uniform(0.02, 2.0, h * w))
    p[:, 7:16] = rng.uniform(0.0, 0.9, (h * w, 9))
    return parameter_maps(p, (h, w))


def _fresnel_dielectric(cos_i, eta):
    # unpolarised Fresnel reflectance of a dielectric interface (outside -> inside)
    sin_t2 = (1 - cos_i**2) / eta**2
    cos_t = np.sqrt(1 - sin_t2)
    rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    return 0.5 * (rs**2 + rp**2)


def _render(folder, d, res=4, view_scale=0.2, spp=1):
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    l, v = angles_to_vectors(d[0], d[1]), angles_to_vectors(d[2], d[3])
    up = (-np.sin(np.radians(d[3])), np.cos(np.radians(d[3])), 0.0)
    kw = dict(dx=-l[0], dy=-l[1], dz=-l[2], vx=10 * v[0], vy=10 * v[1], vz=10 * v[2], ux=up[0], uy=up[1], uz=up[2])
    scene = mi.load_file(str(folder / "sample.xml"), res=str(res), spp=str(spp), view_scale=repr(view_scale),
                         **{k: repr(float(x)) for k, x in kw.items()})
    return np.array(mi.render(scene)).reshape(-1, 3)


def test_mitsuba_texture_orientation(tmp_path):
    """Texel (row, col) lands where btfscan puts it: row 0 at the top edge (+y), column 0 at -x.

    Red is bright in the top half of the rows, green in the left half of the columns; a 2×2 render
    (one pixel per quadrant, seen from above) must show the same quadrants (a flipped or transposed
    texture swaps them: errors of ≈ 0.35 against a bound of 0.1 that covers the bilinear blending
    across the quadrant borders).
    """
    h = w = 8
    maps = _uniform([0.5, 0.5, 0.5], [0, 0, 0], 0.3, 0.3, 1.0, h=h, w=w)
    rr, cc = np.mgrid[0:h, 0:w]
    maps["albedo"] = np.stack([np.where(rr < h // 2, 0.8, 0.1), np.where(cc < w // 2, 0.8, 0.1),
                               np.full((h, w), 0.3)], axis=-1).astype(np.float32)
    out = write_svbrdf(maps, tmp_path / "sv", pixel_pitch_mm=1.0)
    d = np.array([30.0, 200.0, 0.0, 0.0])
    img = _render(out, d, res=2, view_scale=w / 2, spp=64).reshape(2, 2, 3)
    ours = evaluate_model_pairs(np.tile(d, (h * w, 1)), maps_to_params(maps)).reshape(2, h // 2, 2, w // 2, 3)
    np.testing.assert_allclose(img, ours.mean(axis=(1, 3)), atol=0.1)


@pytest.mark.parametrize("case", ["diffuse", "specular", "anisotropic"])
def test_mitsuba_renders_like_btfscan(tmp_path, case):
    maps = {
        "diffuse": _uniform([0.6, 0.4, 0.2], [0, 0, 0], 0.3, 0.3, 1.0),
        "specular": _uniform([0.3, 0.25, 0.2], [0.2, 0.2, 0.2], 0.3, 0.3, 0.04),
        "anisotropic": _uniform([0.3, 0.3, 0.3], [0.15, 0.15, 0.15], 0.4, 0.12, 0.04),
    }[case]
    out = write_svbrdf(maps, tmp_path / "sv", pixel_pitch_mm=1.0)
    p = maps_to_params(maps)[:1]
    ours = evaluate_model_pairs(DIRS, np.tile(p, (len(DIRS), 1))).astype(np.float64)
    ps = p.copy()
    ps[0, 7:10] = 0.0
    spec = evaluate_model_pairs(DIRS, np.tile(ps, (len(DIRS), 1))).astype(np.float64)
    f0_m = float(np.mean(maps["specular"])) / np.pi  # Mitsuba's F0 (docs/formats.md)
    meta = json.loads((out / "btfscan-svbrdf.json").read_text())
    assert meta["mitsuba_specular"] * 0.08 == pytest.approx(f0_m, rel=1e-5)
    for d, want, s in zip(DIRS, ours, spec):
        img = _render(out, d)
        assert img.std(axis=0).max() < 1e-4  # uniform maps: every pixel alike
        got = img.mean(axis=0)
        if case == "diffuse":
            np.testing.assert_allclose(got, want, rtol=5e-3)
            continue
        np.testing.assert_allclose(got, want, rtol=0.12)
        l, v = angles_to_vectors(d[0], d[1]), angles_to_vectors(d[2], d[3])
        h = (l + v) / np.linalg.norm(l + v)
        c = float(l @ h)
        eta = (1 + np.sqrt(f0_m)) / (1 - np.sqrt(f0_m))
        f0 = float(maps["fresnel_f0"][0, 0, 0])
        ratio = (_fresnel_dielectric(c, eta) / f0_m) / (1 + (1 / f0 - 1) * (1 - c) ** 5)
        np.testing.assert_allclose(got, want - s + s * ratio, rtol=1e-2)


def test_gltf_rereads_and_textures_equal_maps(tmp_path):
    import cv2
    import pygltflib
    from PIL import Image

    from btfscan.colour import srgb_decode

    maps = _random_maps()
    out = write_svbrdf(maps, tmp_path / "sv", pixel_pitch_mm=0.5)
    doc = pygltflib.GLTF2().load(str(out / "sample.gltf"))
    assert doc.asset.version == "2.0"
    assert set(doc.extensionsUsed) == {"KHR_materials_specular", "KHR_materials_anisotropy"}
    mat = doc.materials[0]
    assert mat.pbrMetallicRoughness.metallicFactor == 1.0 and mat.normalTexture.index is not None
    assert "anisotropyTexture" in mat.extensions["KHR_materials_anisotropy"]
    acc = doc.accessors[doc.meshes[0].primitives[0].attributes.POSITION]
    assert acc.count == 4 and acc.max[0] - acc.min[0] == pytest.approx(7 * 0.5e-3)
    assert (out / doc.buffers[0].uri).stat().st_size == doc.buffers[0].byteLength
    uris = {doc.images[doc.textures[i].source].uri for i in range(len(doc.textures))}
    assert all((out / u).exists() for u in uris)

    def png(name):
        v = cv2.imread(str(out / name), cv2.IMREAD_UNCHANGED)
        assert v.dtype == np.uint16
        return v[..., ::-1].astype(np.float64) / 65535.0

    q = 1.0 / 65535.0
    with Image.open(out / "albedo.png") as im:
        assert im.info.get("srgb") == 0 and im.size == (7, 5)
    np.testing.assert_allclose(srgb_decode(png("albedo.png")), maps["albedo"], atol=2e-4)
    t = target_maps(maps)
    np.testing.assert_allclose(srgb_decode(png("specular.png")), np.clip(maps["specular"] / np.pi, 0, 1), atol=2e-4)
    n = png("normal.png") * 2 - 1  # glTF tangent space: x right, y up (row 0 = the sample's top edge)
    np.testing.assert_allclose(n, maps["normal"], atol=2 * q)
    mr = png("metallic_roughness.png")
    alpha_min = np.minimum(maps["roughness"][..., 0], maps["roughness"][..., 1])
    np.testing.assert_allclose(mr[..., 1] ** 2, alpha_min, atol=4 * q)
    np.testing.assert_array_equal(mr[..., 2], 0.0)
    an = png("anisotropy.png")
    s = an[..., 2]
    alpha_t = alpha_min + s**2 * (1 - alpha_min)
    np.testing.assert_allclose(alpha_t, np.maximum(maps["roughness"][..., 0], maps["roughness"][..., 1]), atol=1e-3)
    ang = np.degrees(np.arctan2(an[..., 1] * 2 - 1, an[..., 0] * 2 - 1))
    want = maps["anisotropy"][..., 0] + np.where(maps["roughness"][..., 0] >= maps["roughness"][..., 1], 0, 90)
    diff = np.mod(ang - want + 90, 180) - 90  # a direction, not an orientation sign
    assert np.abs(diff).max() < 0.05
    np.testing.assert_allclose(t["mitsuba_roughness"][..., 0] ** 4, np.prod(maps["roughness"], axis=-1), rtol=1e-5)
    # raw parameters: exact float32 EXR
    import OpenEXR

    for k, m in maps.items():
        with OpenEXR.File(str(out / "params" / f"{k}.exr"), separate_channels=True) as f:
            ch = f.channels()
            names = "RGB" if m.shape[2] == 3 else ("RG" if m.shape[2] == 2 else "Y")
            got = np.stack([np.asarray(ch[c].pixels) for c in names], axis=-1)
        np.testing.assert_array_equal(got, m)


def test_refuses_btf_without_maps_and_existing_output(tmp_path, run_cli):
    main = run_cli

    src = write_imageset(tmp_path / "a.zarr", np.zeros((3, 2, 2, 3), np.float32), btf_directions()[:3],
                         kind="btf", sampling="custom")
    with pytest.raises(BtfscanError, match="method model"):
        export_svbrdf(src, tmp_path / "out")
    assert main(["export", str(src), "--format", "svbrdf", "--out", str(tmp_path / "o2")]) != 0
    out = write_svbrdf(_random_maps(), tmp_path / "sv")
    with pytest.raises(BtfscanError, match="exists"):
        write_svbrdf(_random_maps(), out)
    write_svbrdf(_random_maps(seed=1), out, overwrite=True)
    bad = dict(_random_maps())
    del bad["retro"]
    with pytest.raises(BtfscanError, match="retro"):
        write_svbrdf(bad, tmp_path / "sv3")

"""SVBRDF export of the ``model`` method's maps: textures, a glTF 2.0 file and a Mitsuba 3 scene (docs/formats.md).

A BTF reconstructed with ``--method model`` stores per-texel maps (normal, albedo,
specular, roughness, anisotropy, fresnel_f0, retro, retro_width) of the lobe of
:mod:`btfscan.reconstruct._reflectance` (paper §IV-C extended by a per-texel fit).
In btfscan's value convention (``docs/conventions.md``: a white Lambertian reads
cos θi) the lobe is, as a BRDF,

    f_r = kd/π + (ks/π) · D G (F/F0) / (4 (l·n)(v·n)) + (retro term)

so the diffuse albedo is kd and the specular colour at normal incidence is ks/π.
The targets get:

- ``albedo.png``: kd, 16-bit sRGB (glTF baseColor, Mitsuba base_color);
- ``specular.png``: ks/π, 16-bit sRGB (glTF KHR_materials_specular specularColor, times
  1/0.04 with the default ior 1.5); Mitsuba's principled BSDF takes one achromatic value
  (``specular`` = mean(ks/π) / 0.08);
- ``normal.png``: the normal in glTF's tangent space (+x right = tangent, +y up =
  bitangent, (n + 1)/2, 16-bit linear; image row 0 is the sample's top edge);
- ``metallic_roughness.png``: glTF's G = √α_min (perceptual roughness), B = 0 (metallic);
- ``anisotropy.png``: KHR_materials_anisotropy, RG = direction of the rougher tangent
  ((cos, sin) + 1)/2, B = strength s with α_t = α_min + s²(1 − α_min);
- ``roughness_mitsuba.exr`` / ``anisotropic_mitsuba.exr``: Mitsuba principled roughness
  (α_u α_v)^¼ and anisotropic (1 − α_min/α_max)/0.9 (its tangent is the plane's +x);
- ``params/<map>.exr``: every map, raw, as linear float32 EXR.

Lost in the targets (measured in docs/formats.md): the retro-reflective term, the
Fresnel shape 1/F0 (glTF's Schlick reaches 1 at grazing, Mitsuba uses a dielectric
Fresnel of the ior), the specular colour in Mitsuba, and in Mitsuba the orientation ψ
of the anisotropy.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from numpy.typing import NDArray

from btfscan._errors import BtfscanError
from btfscan.colour import srgb_encode
from btfscan.reconstruct._reflectance import MAP_CHANNELS

SIDECAR = "btfscan-svbrdf.json"
#: Dielectric reflectance at normal incidence of glTF's default ior 1.5.
GLTF_F0 = 0.04
#: Mitsuba principled: F0 = 0.08 · specular.
MITSUBA_F0_PER_SPECULAR = 0.08


def read_model_maps(btf_path: str | os.PathLike) -> tuple[dict[str, NDArray[np.float32]], dict[str, Any]]:
    """The model maps of a BTF store (``reconstruct --method model``) and its attributes."""
    from btfscan.io import open_imageset

    ds = open_imageset(btf_path, kind="btf")
    g = zarr.open_group(str(ds.path), mode="r")
    missing = [k for k in MAP_CHANNELS if k not in g]
    if missing:
        raise BtfscanError(
            f"{ds.path}: no model maps ({', '.join(missing)} missing); the SVBRDF export needs a BTF "
            "reconstructed with '--method model'"
        )
    maps = {k: np.asarray(g[k][...], dtype=np.float32) for k in MAP_CHANNELS}
    for k, m in maps.items():
        if m.ndim != 3 or m.shape[2] != MAP_CHANNELS[k] or m.shape[:2] != maps["normal"].shape[:2]:
            raise BtfscanError(f"{ds.path}: map {k!r} has shape {m.shape}, expected (H, W, {MAP_CHANNELS[k]})")
    return maps, {"pixel_pitch_mm": ds.pixel_pitch_mm, "provenance": ds.provenance, "source": str(ds.path)}


def target_maps(maps: dict[str, NDArray[np.float32]]) -> dict[str, NDArray[np.float32]]:
    """The targets' parameter maps (h, w, k) float32 derived from btfscan's model maps (module docstring).

    >>> m = {"roughness": np.array([[[0.4, 0.1]]]), "anisotropy": np.array([[[30.0]]]),
    ...      "specular": np.array([[[np.pi * 0.04] * 3]]), "normal": np.array([[[0.0, 0.0, 1.0]]])}
    >>> t = target_maps(m)
    >>> round(float(t["gltf_roughness"][0, 0, 0]) ** 2, 6), round(float(t["mitsuba_anisotropic"][0, 0, 0]), 4)
    (0.1, 0.8333)
    >>> a_t = 0.1 + float(t["gltf_anisotropy_strength"][0, 0, 0]) ** 2 * 0.9; round(a_t, 6)
    0.4
    """
    ax = np.asarray(maps["roughness"][..., 0], dtype=np.float64)
    ay = np.asarray(maps["roughness"][..., 1], dtype=np.float64)
    amin, amax = np.minimum(ax, ay), np.maximum(ax, ay)
    psi = np.radians(np.asarray(maps["anisotropy"][..., 0], dtype=np.float64)) + np.where(ax >= ay, 0.0, np.pi / 2)
    strength = np.sqrt(np.clip((amax - amin) / np.maximum(1.0 - amin, 1e-9), 0.0, 1.0))
    n = np.asarray(maps["normal"], dtype=np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    out = {
        "gltf_roughness": np.sqrt(amin),
        "gltf_anisotropy_direction": np.stack([np.cos(psi), np.sin(psi)], axis=-1),
        "gltf_anisotropy_strength": strength,
        "specular_colour": np.asarray(maps["specular"], dtype=np.float64) / np.pi,
        "tangent_normal": n,
        "mitsuba_roughness": (ax * ay) ** 0.25,
        "mitsuba_anisotropic": np.clip((1.0 - amin / amax) / 0.9, 0.0, 1.0),
    }
    return {k: (v[..., None] if v.ndim == 2 else v).astype(np.float32) for k, v in out.items()}


def _write_png16(path: Path, rgb: NDArray, *, srgb: bool) -> None:
    import cv2

    from btfscan.io import png_with_srgb_chunk

    v = srgb_encode(rgb) if srgb else np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0)
    q = np.rint(np.asarray(v, dtype=np.float64) * 65535.0).astype(np.uint16)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(q[..., ::-1]))
    if not ok:
        raise BtfscanError(f"{path}: could not write PNG")
    data = buf.tobytes()
    path.write_bytes(png_with_srgb_chunk(data) if srgb else data)


def _write_exr(path: Path, m: NDArray) -> None:
    import OpenEXR

    m = np.asarray(m, dtype=np.float32)
    names = "RGB" if m.shape[2] == 3 else ("RG" if m.shape[2] == 2 else "Y")
    if m.shape[2] == 3:
        channels = {"RGB": np.ascontiguousarray(m)}
    else:
        channels = {c: np.ascontiguousarray(m[..., i]) for i, c in enumerate(names)}
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(hdr, channels) as f:
        f.write(str(path))


def _gltf(out: Path, size_m: tuple[float, float], *, spec_factor: float) -> None:
    import pygltflib as gl

    w, h = size_m
    pos = np.array([[-w / 2, h / 2, 0], [w / 2, h / 2, 0], [w / 2, -h / 2, 0], [-w / 2, -h / 2, 0]], np.float32)
    nrm = np.tile(np.array([0, 0, 1], np.float32), (4, 1))
    tan = np.tile(np.array([1, 0, 0, 1], np.float32), (4, 1))
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)  # glTF UV origin: top-left of the image
    idx = np.array([0, 3, 2, 0, 2, 1], np.uint16)  # counter-clockwise seen from +z
    blobs = [pos, nrm, tan, uv, idx]
    data = b"".join(b.tobytes() for b in blobs)
    views, accs, off = [], [], 0
    types = ["VEC3", "VEC3", "VEC4", "VEC2", "SCALAR"]
    for i, b in enumerate(blobs):
        views.append(gl.BufferView(buffer=0, byteOffset=off, byteLength=b.nbytes,
                                   target=gl.ELEMENT_ARRAY_BUFFER if i == 4 else gl.ARRAY_BUFFER))
        acc = gl.Accessor(bufferView=i, componentType=gl.UNSIGNED_SHORT if i == 4 else gl.FLOAT,
                          count=len(b), type=types[i])
        if i == 0:
            acc.min, acc.max = pos.min(0).tolist(), pos.max(0).tolist()
        accs.append(acc)
        off += b.nbytes
    images = ["albedo.png", "metallic_roughness.png", "normal.png", "specular.png", "anisotropy.png"]
    mat = gl.Material(
        name="btfscan-model",
        pbrMetallicRoughness=gl.PbrMetallicRoughness(
            baseColorTexture=gl.TextureInfo(index=0), metallicFactor=1.0, roughnessFactor=1.0,
            metallicRoughnessTexture=gl.TextureInfo(index=1),
        ),
        normalTexture=gl.NormalMaterialTexture(index=2),
        extensions={
            "KHR_materials_specular": {"specularFactor": 1.0, "specularColorFactor": [spec_factor] * 3,
                                       "specularColorTexture": {"index": 3}},
            "KHR_materials_anisotropy": {"anisotropyStrength": 1.0, "anisotropyRotation": 0.0,
                                         "anisotropyTexture": {"index": 4}},
        },
    )
    doc = gl.GLTF2(
        asset=gl.Asset(version="2.0", generator="btfscan"),
        extensionsUsed=["KHR_materials_specular", "KHR_materials_anisotropy"],
        scene=0, scenes=[gl.Scene(nodes=[0])], nodes=[gl.Node(mesh=0, name="sample")],
        meshes=[gl.Mesh(name="sample", primitives=[gl.Primitive(
            attributes=gl.Attributes(POSITION=0, NORMAL=1, TANGENT=2, TEXCOORD_0=3), indices=4, material=0)])],
        materials=[mat],
        samplers=[gl.Sampler(magFilter=gl.LINEAR, minFilter=gl.LINEAR, wrapS=gl.CLAMP_TO_EDGE, wrapT=gl.CLAMP_TO_EDGE)],
        textures=[gl.Texture(source=i, sampler=0) for i in range(len(images))],
        images=[gl.Image(uri=u, mimeType="image/png") for u in images],
        buffers=[gl.Buffer(byteLength=len(data), uri="sample.bin")],
        bufferViews=views, accessors=accs,
    )
    (out / "sample.bin").write_bytes(data)
    doc.save(str(out / "sample.gltf"))


_MITSUBA = """<?xml version="1.0" encoding="utf-8"?>
<!-- btfscan SVBRDF export: the sample as a textured rectangle in its principled BSDF (docs/formats.md).
     Lengths in mm; a directional light of irradiance pi renders btfscan's value convention.
     Texture row 0 is the sample's top edge (+y): to_uv flips Mitsuba's v, which starts at -y. -->
<scene version="3.0.0">
    <default name="spp" value="4"/>
    <default name="res" value="256"/>
    <!-- dx, dy, dz: the direction the light travels (minus the direction towards the light);
         vx, vy, vz: the camera position (it looks at the origin); ux, uy, uz: its up vector. -->
    <default name="dx" value="0"/> <default name="dy" value="0"/> <default name="dz" value="-1"/>
    <default name="vx" value="0"/> <default name="vy" value="0"/> <default name="vz" value="1"/>
    <default name="ux" value="0"/> <default name="uy" value="1"/> <default name="uz" value="0"/>
    <default name="view_scale" value="{half_w}"/>
    <integrator type="direct"/>
    <sensor type="orthographic">
        <transform name="to_world">
            <scale x="$view_scale" y="$view_scale"/>
            <lookat origin="$vx, $vy, $vz" target="0, 0, 0" up="$ux, $uy, $uz"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/> <integer name="height" value="$res"/>
            <rfilter type="box"/>
            <string name="pixel_format" value="rgb"/>
        </film>
    </sensor>
    <emitter type="directional">
        <vector name="direction" x="$dx" y="$dy" z="$dz"/>
        <rgb name="irradiance" value="3.14159265358979"/>
    </emitter>
    <bsdf type="normalmap" id="sample_material">
        <texture name="normalmap" type="bitmap">
            <string name="filename" value="normal.png"/>
            <transform name="to_uv"><scale y="-1"/><translate y="1"/></transform>
            <boolean name="raw" value="true"/>
        </texture>
        <bsdf type="principled">
            <texture name="base_color" type="bitmap">
                <string name="filename" value="albedo.png"/>
                <transform name="to_uv"><scale y="-1"/><translate y="1"/></transform>
            </texture>
            <float name="metallic" value="0"/>
            <float name="specular" value="{specular}"/>
            <float name="spec_tint" value="0"/>
            <texture name="roughness" type="bitmap">
                <string name="filename" value="roughness_mitsuba.exr"/>
                <transform name="to_uv"><scale y="-1"/><translate y="1"/></transform>
                <boolean name="raw" value="true"/>
            </texture>
            <texture name="anisotropic" type="bitmap">
                <string name="filename" value="anisotropic_mitsuba.exr"/>
                <transform name="to_uv"><scale y="-1"/><translate y="1"/></transform>
                <boolean name="raw" value="true"/>
            </texture>
        </bsdf>
    </bsdf>
    <shape type="rectangle">
        <transform name="to_world"><scale x="{half_w}" y="{half_h}"/></transform>
        <ref id="sample_material"/>
    </shape>
</scene>
"""


def write_svbrdf(
    maps: dict[str, NDArray[np.float32]],
    out_dir: str | os.PathLike,
    *,
    pixel_pitch_mm: float | None = None,
    overwrite: bool = False,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write model ``maps`` (h, w, k) as textures, ``sample.gltf`` and ``sample.xml`` (module docstring).

    Written into ``<out>.partial`` and renamed at the end; returns the folder.
    """
    from btfscan.io import commit_output, prepare_output

    missing = [k for k in MAP_CHANNELS if k not in maps]
    if missing:
        raise BtfscanError(f"maps: missing {', '.join(missing)}; expected {', '.join(MAP_CHANNELS)}")
    out = Path(out_dir)
    part = prepare_output(out, force=overwrite, kind="export")
    t = target_maps(maps)
    h, w = maps["normal"].shape[:2]
    z = np.zeros((h, w, 1), np.float32)
    _write_png16(part / "albedo.png", maps["albedo"], srgb=True)
    _write_png16(part / "specular.png", np.clip(t["specular_colour"] / 1.0, 0, 1), srgb=True)
    _write_png16(part / "normal.png", (t["tangent_normal"] + 1.0) / 2.0, srgb=False)
    _write_png16(part / "metallic_roughness.png", np.concatenate([z, t["gltf_roughness"], z], axis=-1), srgb=False)
    _write_png16(part / "anisotropy.png", np.concatenate(
        [(t["gltf_anisotropy_direction"] + 1.0) / 2.0, t["gltf_anisotropy_strength"]], axis=-1), srgb=False)
    _write_exr(part / "roughness_mitsuba.exr", t["mitsuba_roughness"])
    _write_exr(part / "anisotropic_mitsuba.exr", t["mitsuba_anisotropic"])
    (part / "params").mkdir()
    for k in MAP_CHANNELS:
        _write_exr(part / "params" / f"{k}.exr", maps[k])
    pitch = float(pixel_pitch_mm) if pixel_pitch_mm else 1.0
    spec_f0 = float(np.mean(t["specular_colour"]))
    _gltf(part, (w * pitch / 1000.0, h * pitch / 1000.0), spec_factor=1.0 / GLTF_F0)
    (part / "sample.xml").write_text(
        _MITSUBA.format(half_w=w * pitch / 2.0, half_h=h * pitch / 2.0,
                        specular=f"{spec_f0 / MITSUBA_F0_PER_SPECULAR:.6g}"), encoding="utf-8")
    info = {"format": "btfscan-svbrdf", "width": w, "height": h, "pixel_pitch_mm": pixel_pitch_mm,
            "mitsuba_specular": spec_f0 / MITSUBA_F0_PER_SPECULAR, **(meta or {})}
    (part / SIDECAR).write_text(json.dumps(info, indent=2, default=str) + "\n", encoding="utf-8")
    return commit_output(part, out, force=overwrite, kind="export")


def export_svbrdf(btf_path: str | os.PathLike, out_dir: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """``btfscan export BTF --format svbrdf``: the model maps of a BTF store as an SVBRDF folder.

    Refuses a store without the maps of ``reconstruct --method model``. See :func:`write_svbrdf`.
    """
    from btfscan.io import check_output

    check_output(out_dir, force=overwrite, kind="export")
    maps, meta = read_model_maps(btf_path)
    return write_svbrdf(maps, out_dir, pixel_pitch_mm=meta["pixel_pitch_mm"], overwrite=overwrite,
                        meta={"source": meta["source"]})

"""The BTF renderer (btfscan.render) and the metrics between renderings (btfscan.evaluate)."""

from __future__ import annotations

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.evaluate import flip_error, rendering_metrics
from btfscan.geometry import angles_to_vectors, btf_directions, utia81
from btfscan.io import open_imageset
from btfscan.render import (
    ArrayBTF,
    Camera,
    DirectionalLight,
    EnvironmentLight,
    PointLight,
    Scene,
    as_btf,
    barycentric_taps,
    compare_renderings,
    gbuffer,
    load_environment,
    load_mesh,
    load_scene,
    make_shape,
    read_image,
    render,
    render_svbrdf,
    save_image,
    side_by_side,
    table_for,
)

DIRS = btf_directions()
COS_I = np.cos(np.radians(DIRS[:, 0]))
PITCH = 0.5


def _uniform(values: np.ndarray, size: int = 8) -> np.ndarray:
    """(6561, size, size, 3) images, the same value (6561, 3) at every texel."""
    v = np.asarray(values, np.float32).reshape(-1, 1, 1, 3)
    return np.ascontiguousarray(np.broadcast_to(v, (v.shape[0], size, size, 3)))


def _isotropic(anisotropic: bool = False) -> np.ndarray:
    """A diffuse + glossy BTF; the glossy lobe depends on φi − φv only, or (anisotropic) on φi too."""
    li = angles_to_vectors(DIRS[:, 0], DIRS[:, 1])
    lv = angles_to_vectors(DIRS[:, 2], DIRS[:, 3])
    hv = li + lv
    hv /= np.linalg.norm(hv, axis=1, keepdims=True)
    spec = np.exp(-(1 - hv[:, 2]) / 0.02)
    if anisotropic:
        spec = spec * (0.2 + 0.8 * np.cos(np.radians(DIRS[:, 1])) ** 2)
    v = COS_I * (0.3 + 0.5 * spec)
    return np.stack([v, 0.8 * v, 0.6 * v], -1)


@pytest.fixture(scope="module")
def lambert_store(tmp_path_factory, write_btf):
    p = tmp_path_factory.mktemp("render") / "lambert.zarr"
    return write_btf(p, _uniform(np.repeat(COS_I[:, None], 3, 1)), pixel_pitch_mm=PITCH)


def test_white_lambertian_sphere_matches_cosine(lambert_store):
    scene = Scene(shape="sphere", width=48, height=48, light=DirectionalLight((0.3, -0.4, 0.8)))
    img = render(lambert_store, scene)
    assert img.shape == (48, 48, 3) and img.dtype == np.float32
    gb = gbuffer(make_shape("sphere"), scene.camera, 48, 48)
    light = np.array([0.3, -0.4, 0.8]) / np.linalg.norm([0.3, -0.4, 0.8])
    cos = np.clip(gb.normal @ light, 0, None)
    got = img[gb.mask]
    assert gb.mask.sum() > 500
    assert np.abs(got[:, 0] - cos).max() < 0.02  # piecewise-linear interpolation between 15° rings
    assert np.abs(got[:, 0] - cos).mean() < 0.01
    assert np.array_equal(got[:, 0], got[:, 2])
    assert (img[~gb.mask] == 0).all()


def test_lookup_at_sampled_direction_is_exact(tmp_path, write_btf):
    rng = np.random.default_rng(3)
    imgs = rng.random((6561, 8, 8, 3)).astype(np.float32)
    path = write_btf(tmp_path / "rand.zarr", imgs, pixel_pitch_mm=PITCH, dtype="float16")
    stored = open_imageset(path)
    # every sampled direction interpolates to itself with weight 1
    table = table_for(utia81())
    idx, w = barycentric_taps(table, angles_to_vectors(utia81()[:, 0], utia81()[:, 1]))
    assert np.array_equal(idx[np.arange(81), w.argmax(axis=1)], np.arange(81)) and (w.max(axis=1) == 1.0).all()
    # a rendered pixel seen and lit from sampled directions, at a texel centre, is that sample
    for (ti, pi, tv, pv), (r, c) in (((60.0, 90.0, 45.0, 40.0), (0, 0)), ((30.0, 210.0, 15.0, 300.0), (5, 2))):
        scene = Scene(shape="plane", width=33, height=33,
                      camera=Camera(azimuth_deg=pv, elevation_deg=90.0 - tv, distance_mm=100.0),
                      light=DirectionalLight(tuple(angles_to_vectors(ti, pi))),
                      uv_offset_mm=((c + 0.5) * PITCH, -(r + 0.5) * PITCH), mipmap=False)
        generic = as_btf(ArrayBTF(stored.images[...], DIRS, pixel_pitch_mm=PITCH), dense=False)
        assert generic.dense is None
        for btf in (path, stored, generic):
            got = render(btf, scene)[16, 16]
            want = stored.image_at(ti, pi, tv, pv)[r, c]
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("light", [PointLight.orbit(-30.0, 40.0, 150.0), EnvironmentLight("sky")])
def test_dense_and_sample_paths_agree(tmp_path, write_btf, light):
    rng = np.random.default_rng(5)
    path = write_btf(tmp_path / "r.zarr", rng.random((6561, 8, 8, 3)).astype(np.float32), pixel_pitch_mm=PITCH,
                     dtype="float16")
    stored = open_imageset(path)
    scene = Scene(shape="sphere", width=24, height=24, light=light, mipmap=False)
    a = render(stored, scene)
    b = render(as_btf(stored, dense=False), scene)  # through ImageSet.sample
    assert a.max() > 0.05
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_isotropic_btf_ignores_uv_rotation(tmp_path, write_btf):
    iso = write_btf(tmp_path / "iso.zarr", _uniform(_isotropic()), pixel_pitch_mm=PITCH)
    aniso = write_btf(tmp_path / "aniso.zarr", _uniform(_isotropic(anisotropic=True)), pixel_pitch_mm=PITCH)
    base = Scene(shape="sphere", width=40, height=40, light=PointLight.orbit(-30.0, 40.0, 200.0))
    diffs = {}
    for name, p in (("iso", iso), ("aniso", aniso)):
        a = render(p, base)
        b = render(p, Scene(**{**base.__dict__, "uv_rotation_deg": 90.0}))
        assert a.max() > 0.2
        diffs[name] = np.abs(a - b).max() / a.max()
    assert diffs["iso"] < 0.03  # interpolation between sampled azimuths only
    assert diffs["aniso"] > 4 * diffs["iso"]


@pytest.mark.parametrize("shape", ["plane", "sphere"])
def test_constant_environment_renders_albedo(tmp_path, write_btf, shape):
    albedo = np.array([0.6, 0.4, 0.2])
    path = write_btf(tmp_path / "lam.zarr", _uniform(COS_I[:, None] * albedo), pixel_pitch_mm=PITCH)
    env = np.full((16, 32, 3), 0.75, np.float32)
    scene = Scene(shape=shape, width=32, height=32, light=EnvironmentLight(env, background=False))
    img = render(path, scene)
    gb = gbuffer(make_shape(shape), scene.camera, 32, 32)
    np.testing.assert_allclose(img[gb.mask], np.broadcast_to(0.75 * albedo, (gb.mask.sum(), 3)), rtol=2e-3)
    # the map's units: a uniform map of value c equals a directional light of irradiance c at normal incidence
    flat = Scene(shape="plane", width=9, height=9, light=DirectionalLight((0.0, 0.0, 1.0), 0.75))
    np.testing.assert_allclose(render(path, flat)[4, 4], 0.75 * albedo, rtol=2e-3)


def test_environment_light_comes_from_its_direction(lambert_store):
    env = np.zeros((32, 64, 3), np.float32)
    env[8:16, 60:64] = env[8:16, 0:4] = 50.0  # a bright patch at azimuth 0° (+x), elevation 22–45°
    sides = []
    for rot in (0.0, 180.0):
        scene = Scene(shape="sphere", width=40, height=40, light=EnvironmentLight(env, rotation_deg=rot, background=False))
        img = render(lambert_store, scene)
        gb = gbuffer(make_shape("sphere"), scene.camera, 40, 40)
        v = img[gb.mask][:, 0]
        sides.append((v[gb.normal[:, 0] > 0.5].mean(), v[gb.normal[:, 0] < -0.5].mean()))
    assert sides[0][0] > 5 * sides[0][1] and sides[1][1] > 5 * sides[1][0]
    np.testing.assert_allclose(sides[0], sides[1][::-1], rtol=0.05)  # mirror image


def test_no_discontinuity_at_tile_edges(tmp_path, write_btf):
    n = 8
    x = (np.arange(n) + 0.5) / n
    albedo = 0.5 + 0.3 * np.cos(2 * np.pi * x)  # periodic across the tile's columns
    imgs = COS_I[:, None, None, None] * albedo[None, None, :, None] * np.ones((1, n, 1, 3))
    path = write_btf(tmp_path / "wave.zarr", imgs.astype(np.float32), pixel_pitch_mm=PITCH)
    scene = Scene(shape="plane", shape_options={"size_mm": 3 * n * PITCH}, width=96, height=96,
                  camera=Camera(elevation_deg=89.0, distance_mm=60.0, fov_deg=12.0),
                  light=DirectionalLight((0.0, 0.0, 1.0)), mipmap=False)
    img = render(path, scene)
    gb = gbuffer(make_shape("plane", size_mm=3 * n * PITCH), scene.camera, 96, 96)
    u = gb.uv[:, 0] / (n * PITCH)  # in tiles
    want = 0.5 + 0.3 * np.cos(2 * np.pi * u)
    err = np.abs(img[gb.mask][:, 0] - want)
    near_edge = np.abs(u - np.round(u)) < 0.5 / n
    assert near_edge.sum() > 50
    # bilinear texels of a cosine: same small error at the wrap-around edge as inside
    assert err.max() < 0.03 and err[near_edge].max() < 0.03
    # neighbouring pixels never jump more than the texture's slope allows
    row = img[48][gb.mask[48]][:, 0]
    assert np.abs(np.diff(row)).max() < 0.1


def test_flip_of_identical_is_zero_and_grows_with_blur(lambert_store):
    from scipy.ndimage import gaussian_filter

    btf = _uniform(_isotropic())
    btf = btf * (0.6 + 0.4 * (np.indices((8, 8)).sum(0) % 2))[None, :, :, None]  # a checker texture
    src = as_btf(ArrayBTF(btf, DIRS, pixel_pitch_mm=2.0), dense=False)
    img = render(src, Scene(shape="sphere", width=64, height=64, light=PointLight.orbit(-40.0, 45.0, 200.0)))
    assert flip_error(img, img) == 0.0
    errs = [flip_error(img, gaussian_filter(img, (s, s, 0))) for s in (0.7, 1.5, 3.0)]
    assert 0 < errs[0] < errs[1] < errs[2]
    m = rendering_metrics(img, img)
    assert m["flip"] == 0.0 and m["ssim"] == 1.0 and m["psnr_db"] >= 99
    with pytest.raises(BtfscanError, match="equal shape"):
        flip_error(img, img[:10])


def test_compare_renderings(lambert_store, tmp_path, write_btf):
    darker = write_btf(tmp_path / "dark.zarr", _uniform(0.9 * np.repeat(COS_I[:, None], 3, 1)), pixel_pitch_mm=PITCH)
    scene = Scene(shape="sphere", width=32, height=32)
    same = compare_renderings(lambert_store, lambert_store, scene)
    other = compare_renderings(lambert_store, darker, scene)
    assert same["flip"] == 0.0 and other["flip"] > 0
    assert other["psnr_linear_db"] < same["psnr_linear_db"]
    np.testing.assert_allclose(other["test"], 0.9 * other["reference"], rtol=2e-3, atol=1e-6)


def test_mesh_from_obj_renders_like_the_plane(tmp_path, lambert_store):
    obj = tmp_path / "quad.obj"
    obj.write_text("v -10 -10 0\nv 10 -10 0\nv 10 10 0\nv -10 10 0\n"
                   "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\n"
                   "f 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n")
    mesh = load_mesh(obj, uv_scale_mm=20.0)
    assert mesh.vertices.shape == (4, 3) and mesh.faces.shape == (2, 3)
    np.testing.assert_allclose(mesh.tangents, np.tile([1.0, 0.0, 0.0], (4, 1)), atol=1e-12)
    np.testing.assert_allclose(mesh.uv.max(axis=0) - mesh.uv.min(axis=0), [20.0, 20.0])
    scene = Scene(shape=str(obj), shape_options={"uv_scale_mm": 20.0}, width=24, height=24,
                  light=PointLight.orbit(-30.0, 50.0, 150.0), camera=Camera(distance_mm=100.0))
    a = render(lambert_store, scene)
    b = render(lambert_store, Scene(**{**scene.__dict__, "shape": "plane", "shape_options": {"size_mm": 20.0}}))
    assert (a > 0).sum() > 100
    np.testing.assert_allclose(a, b, atol=1e-4)
    bad = tmp_path / "nouv.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(BtfscanError, match="texture coordinates"):
        load_mesh(bad)


@pytest.mark.parametrize("shape", ["cylinder", "cloth"])
def test_other_shapes_have_unit_frames(shape, lambert_store):
    m = make_shape(shape)
    for a in (m.normals, m.tangents):
        np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-9)
    assert np.abs(np.sum(m.normals * m.tangents, axis=1)).max() < 1e-9
    light = np.array([0.0, -1.0, 0.6]) / np.linalg.norm([0.0, -1.0, 0.6])
    scene = Scene(shape=shape, width=32, height=32, light=DirectionalLight(tuple(light)))
    img = render(lambert_store, scene)
    assert img.shape == (32, 32, 3) and np.isfinite(img).all() and img.max() > 0.5
    gb = gbuffer(m, scene.camera, 32, 32)
    assert np.abs(img[gb.mask][:, 0] - np.clip(gb.normal @ light, 0, None)).max() < 0.02


def test_svbrdf_of_white_lambertian_matches_btf(lambert_store):
    h = w = 4
    maps = {
        "normal": np.tile([0.0, 0.0, 1.0], (h, w, 1)), "albedo": np.ones((h, w, 3)),
        "specular": np.zeros((h, w, 3)), "roughness": np.full((h, w, 2), 0.2), "anisotropy": np.zeros((h, w, 1)),
        "fresnel_f0": np.ones((h, w, 1)), "retro": np.zeros((h, w, 3)), "retro_width": np.full((h, w, 1), 0.2),
        "pixel_pitch_mm": PITCH,
    }
    scene = Scene(shape="sphere", width=32, height=32, light=DirectionalLight((0.2, -0.5, 0.8)))
    a = render_svbrdf(maps, scene)
    b = render(lambert_store, scene)
    gb = gbuffer(make_shape("sphere"), scene.camera, 32, 32)
    cos = np.clip(gb.normal @ (np.array([0.2, -0.5, 0.8]) / np.linalg.norm([0.2, -0.5, 0.8])), 0, None)
    np.testing.assert_allclose(a[gb.mask][:, 1], cos, atol=1e-5)  # exact directions: analytic
    assert np.abs(a - b).max() < 0.02
    both = side_by_side(lambert_store, scene, svbrdf=maps, gap=4)
    assert both.shape == (32, 68, 3)
    np.testing.assert_array_equal(both[:, :32], b)
    np.testing.assert_array_equal(both[:, 36:], a)
    with pytest.raises(BtfscanError, match="SVBRDF maps"):
        render_svbrdf({k: v for k, v in maps.items() if k != "albedo"}, scene)


def test_image_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    img = (rng.random((6, 7, 3)) * 4).astype(np.float32)
    p = save_image(tmp_path / "a.exr", img)
    np.testing.assert_allclose(read_image(p), img, rtol=1e-3)
    q = save_image(tmp_path / "a.png", img / 4, exposure=1.0)
    np.testing.assert_allclose(read_image(q), img / 4, atol=0.02)
    with pytest.raises(BtfscanError, match="expected .png or .exr"):
        save_image(tmp_path / "a.jpg", img)
    with pytest.raises(BtfscanError, match=r"\(H, W, 3\)"):
        save_image(tmp_path / "b.png", img[..., 0])
    import cv2

    hdr = tmp_path / "env.hdr"
    lat = (rng.random((8, 16, 3)) * 10).astype(np.float32)
    assert cv2.imwrite(str(hdr), lat[..., ::-1])  # Radiance RGBE: 8 bits below a shared exponent
    err = np.abs(load_environment(hdr) - lat)
    assert (err <= lat.max(axis=-1, keepdims=True) / 64).all()
    save_image(tmp_path / "env.exr", lat)
    np.testing.assert_allclose(load_environment(tmp_path / "env.exr"), lat, rtol=1e-3)
    with pytest.raises(BtfscanError, match="non-negative"):
        load_environment(-lat)
    for name in ("sky", "studio"):
        env = load_environment(name)
        assert env.shape == (256, 512, 3) and env.min() >= 0 and env[:128].mean() > env[128:].mean()


def test_errors(tmp_path, write_btf, lambert_store):
    with pytest.raises(BtfscanError, match="neither a preset"):
        load_scene("no-such-scene")
    with pytest.raises(BtfscanError, match="pixel_pitch_mm"):
        render(write_btf(tmp_path / "nopitch.zarr", _uniform(np.ones((6561, 3)), 2)), "sphere-point")
    with pytest.raises(BtfscanError, match="light × view product"):
        as_btf(ArrayBTF(np.ones((6560, 2, 2, 3)), DIRS[:-1], pixel_pitch_mm=1.0))
    with pytest.raises(BtfscanError, match="no 'directions'"):
        as_btf(object())
    with pytest.raises(BtfscanError, match="neither one of"):
        make_shape("teapot")
    with pytest.raises(BtfscanError, match="fov_deg"):
        Camera(fov_deg=0.0)
    scene_file = tmp_path / "s.toml"
    scene_file.write_text('shape = "plane"\nwidth = 16\nheight = 12\n[light]\ntype = "directional"\n'
                          'direction = [0, 0, 1]\n[camera]\nelevation_deg = 60\n')
    sc = load_scene(scene_file)
    assert (sc.width, sc.height, sc.camera.elevation_deg) == (16, 12, 60)
    assert render(lambert_store, sc).shape == (12, 16, 3)
    scene_file.write_text('shape = "plane"\ncolour = 3\n')
    with pytest.raises(BtfscanError, match="unknown keys"):
        load_scene(scene_file)


def test_cli_render(tmp_path, lambert_store, capsys, run_cli):
    out = tmp_path / "img.png"
    args = ["render", str(lambert_store), "--out", str(out), "--size", "24", "--quiet"]
    assert run_cli(args) == 0
    assert capsys.readouterr().out.strip() == str(out)
    from PIL import Image

    assert Image.open(out).size == (24, 24)
    with pytest.raises(SystemExit) as exc:  # an existing output needs --force
        run_cli(args)
    assert exc.value.code == 2
    assert run_cli(args + ["--force", "--light", "studio"]) == 0
    exr = tmp_path / "img.exr"
    assert run_cli(["render", str(lambert_store), "--out", str(exr), "--size", "16", "--scene", "plane-point", "--quiet"]) == 0
    assert read_image(exr).shape == (16, 16, 3)
    assert run_cli(["render", str(tmp_path / "missing.zarr"), "--out", str(tmp_path / "m.png"), "--quiet"]) == 1
    assert run_cli(["evaluate", str(lambert_store), str(lambert_store), "--render", "sphere-point"]) == 0
    assert "FLIP 0.0000" in capsys.readouterr().out


def test_environment_array_edited_in_place_renders_anew(lambert_store):
    env = np.full((16, 32, 3), 0.5, np.float32)
    scene = Scene(shape="plane", width=9, height=9, light=EnvironmentLight(env, background=False))
    before = render(lambert_store, scene)[4, 4, 0]
    env *= 2.0  # same array object, new content: the prefiltered map must not be reused
    after = render(lambert_store, scene)[4, 4, 0]
    np.testing.assert_allclose([before, after], [0.5, 1.0], rtol=2e-3)

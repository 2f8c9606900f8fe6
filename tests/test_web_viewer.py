"""The web pages' server pieces and the WebGL2 BTF viewer (``docs/viewer.md``), in headless chromium."""

from __future__ import annotations

import http.client
import json
import socket
import urllib.error
import urllib.request
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse
from starlette.routing import Route

from btfscan import BtfscanError
from btfscan.colour import srgb_encode
from btfscan.geometry import angles_to_vectors, btf_directions
from btfscan.io import open_imageset
from btfscan.render import Camera, DirectionalLight, EnvironmentLight, PointLight, Scene, gbuffer, make_shape, render
from btfscan.web import BodySizeLimit, load_viewer_btf, running, static_route, viewer_app


def _raw_get(url: str, target: str) -> int:
    """Status of a GET of ``target`` sent verbatim (no client-side normalisation of ``..``)."""
    parts = urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=10)
    try:
        conn.putrequest("GET", target, skip_accept_encoding=True)
        conn.endheaders()
        resp = conn.getresponse()
        resp.read()
        return resp.status
    finally:
        conn.close()


@pytest.fixture
def static_site(tmp_path: Path):
    root = tmp_path / "site"
    (root / "sub").mkdir(parents=True)
    (root / "a.txt").write_text("inside")
    (root / "sub" / "b.txt").write_text("nested")
    (root / ".hidden").write_text("hidden")
    (tmp_path / "secret.txt").write_text("outside")
    (root / "link.txt").symlink_to(tmp_path / "secret.txt")  # a link leading out of the root
    return root


def test_static_route_serves_only_files_under_its_root(static_site):
    app = Starlette(routes=[static_route("/s", static_site)])
    with running(app) as url:
        assert urllib.request.urlopen(url + "s/a.txt").read() == b"inside"
        assert urllib.request.urlopen(url + "s/sub/b.txt").read() == b"nested"
        for target in ["/s/../secret.txt", "/s/..%2Fsecret.txt", "/s/%2e%2e/secret.txt", "/s/sub/../../secret.txt",
                       "/s/link.txt", "/s/", "/s/sub", "/s/sub/", "/s/.hidden", "/s/missing", "/s//etc/passwd",
                       "/s/%00", "/s/..%5Csecret.txt", "/s/" + str(static_site.parent / "secret.txt")]:
            assert _raw_get(url, target) == 404, target


def test_body_size_limit_refuses_oversized_requests_with_413():
    async def echo(request: Request) -> JSONResponse:
        return JSONResponse({"n": len(await request.body())})

    app = BodySizeLimit(Starlette(routes=[Route("/echo", echo, methods=["POST"])]), max_body=1000)
    with running(app) as url:
        ok = urllib.request.urlopen(urllib.request.Request(url + "echo", data=b"x" * 1000)).read()
        assert ok == b'{"n":1000}'
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(urllib.request.Request(url + "echo", data=b"x" * 1001))
        assert err.value.code == 413
        # a chunked body (no Content-Length) is counted as it arrives
        parts = urlsplit(url)
        with socket.create_connection((parts.hostname, parts.port), timeout=10) as s:
            chunk = b"x" * 800
            s.sendall(b"POST /echo HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n"
                      + (b"%x\r\n" % len(chunk) + chunk + b"\r\n") * 2 + b"0\r\n\r\n")
            assert s.recv(100).split(b"\r\n")[0].split()[1] == b"413"


def test_serve_prints_the_url_and_runs_its_shutdown_hooks_on_ctrl_c(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    code = (
        "from starlette.applications import Starlette\n"
        "from starlette.responses import PlainTextResponse\n"
        "from starlette.routing import Route\n"
        "from btfscan.web import serve\n"
        "app = Starlette(routes=[Route('/', lambda r: PlainTextResponse('up'))])\n"
        "try:\n"
        "    serve(app, on_shutdown=[lambda: print('closed', flush=True)])\n"
        "except KeyboardInterrupt:\n"
        "    print('interrupted', flush=True)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:") and url.endswith("/")
        deadline = time.monotonic() + 30
        while True:
            try:
                assert urllib.request.urlopen(url, timeout=5).read() == b"up"
                break
            except urllib.error.URLError:
                assert time.monotonic() < deadline
                time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert out.split() == ["closed", "interrupted"]  # the hooks ran, then Ctrl-C reached the caller


# --- the viewer --------------------------------------------------------------------------------------

SIZE = 16  # texels a side
PITCH = 2.0  # mm a texel: a 32-mm tile, magnified on screen (both renderers read mip level 0)


def _analytic(seed: int, gloss: float) -> np.ndarray:
    """cos θi · (a(x) + s(x) · lobe(ωi, ωv)): a textured diffuse term and a mirror lobe, rank 2 per
    colour channel, so a 16-term factorisation holds it up to float16 rounding."""
    d = btf_directions()
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.15, 0.8, (SIZE, SIZE, 3))
    sp = rng.uniform(0.0, gloss, (SIZE, SIZE, 1)) * np.array([1.0, 0.9, 0.8])
    li = angles_to_vectors(d[:, 0], d[:, 1])
    lv = angles_to_vectors(d[:, 2], d[:, 3])
    mirror = li * np.array([-1.0, -1.0, 1.0])
    lobe = np.clip(np.sum(mirror * lv, axis=1), 0, 1) ** 6
    cos_i = np.cos(np.radians(d[:, 0]))
    img = cos_i[:, None, None, None] * (a[None] + sp[None] * lobe[:, None, None, None])
    return img.astype(np.float32)


@pytest.fixture(scope="module")
def btfs(tmp_path_factory, write_btf):
    root = tmp_path_factory.mktemp("viewer")
    one = write_btf(root / "one.zarr", _analytic(0, 0.6), pixel_pitch_mm=PITCH)
    two = write_btf(root / "two.zarr", _analytic(1, 0.0), pixel_pitch_mm=PITCH)
    return one, two, root / "cache"


@pytest.fixture(scope="module")
def viewer_url(btfs):
    one, _, cache = btfs
    with running(viewer_app([one], cache_dir=cache)) as url:
        yield url


@pytest.fixture(scope="module")
def pair_url(btfs):
    one, two, cache = btfs
    with running(viewer_app([one, two], cache_dir=cache)) as url:
        yield url


def _open(page, url: str, query: str = "size=128x128") -> None:
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{url}?{query}")
    page.wait_for_function("window.viewer && (window.viewer.ready || window.viewer.error)", timeout=60_000)
    assert page.evaluate("viewer.error") is None and not errors, (page.evaluate("viewer.error"), errors)


def _set(page, state: dict) -> None:
    page.evaluate("s => viewer.set(s)", state)


def _pixels(page) -> np.ndarray:
    px = page.evaluate("viewer.pixels()")
    return np.array(px["rgba"], np.uint8).reshape(px["height"], px["width"], 4)[..., :3]


def _linear(page) -> np.ndarray | None:
    px = page.evaluate("viewer.linear()")
    if px is None:
        return None
    return np.array(px["rgba"], np.float32).reshape(px["height"], px["width"], 4)[..., :3]


def _to8(img: np.ndarray) -> np.ndarray:
    return np.round(255 * srgb_encode(np.clip(img, 0, 1))).astype(np.uint8)


# the page's state and the CPU renderer's scene for the same view (btfscan.render's conventions)
VIEWS = {
    "sphere-point": ({"shape": "sphere", "light": {"kind": "point", "azimuth": -45, "elevation": 50, "distance": 200},
                      "camera": {"azimuth": -90, "elevation": 35, "distance": 160}},
                     Scene(shape="sphere", light=PointLight.orbit(-45, 50, 200),
                           camera=Camera(azimuth_deg=-90, elevation_deg=35, distance_mm=160))),
    "plane-directional": ({"shape": "plane", "light": {"kind": "directional", "azimuth": 30, "elevation": 40},
                           "camera": {"azimuth": -60, "elevation": 50, "distance": 90}},
                          Scene(shape="plane", light=DirectionalLight.orbit(30, 40),
                                camera=Camera(azimuth_deg=-60, elevation_deg=50, distance_mm=90))),
    "cloth-studio": ({"shape": "cloth", "light": {"kind": "environment", "env": "studio"},
                      "camera": {"azimuth": -90, "elevation": 40, "distance": 200}},
                     Scene(shape="cloth", light=EnvironmentLight("studio"),
                           camera=Camera(azimuth_deg=-90, elevation_deg=40, distance_mm=200))),
}


def _compare(gpu8: np.ndarray, gpu_lin: np.ndarray | None, cpu: np.ndarray, *, shaded_only: bool,
             p99: int = 4) -> None:
    """The WebGL picture against btfscan.render's for the same scene.

    Tolerances: the page reconstructs from 16-term float16 factors (exact for this rank-2 BTF up to
    float16 rounding, ≈ 1e-3 relative) in float32, with the hardware's bilinear weights (8-bit
    fractions on many GPUs) and its own mip-level choice, and a pixel on the silhouette may be
    covered by one rasteriser and not the other. So: coverage differs in < 1 % of the covered
    pixels; on the pixels both cover, the mean absolute error is < 1 % of the mean value (linear)
    and < 1 code of 255 (sRGB), and 99 % of those pixels are within ``p99`` codes: 4 where the
    texture is magnified; 8 where it is minified (the sphere's pole), since the GPU takes a pixel's
    footprint from the one-sided difference of its 2 × 2 quad and the CPU renderer from the
    smaller of the two one-sided differences, so their mip levels differ there.
    """
    cov_cpu = cpu.sum(-1) > 0
    cov_gpu = gpu8.sum(-1) > 0
    if shaded_only:
        assert np.sum(cov_cpu ^ cov_gpu) < 0.01 * cov_cpu.sum()
    both = cov_cpu & cov_gpu if shaded_only else np.ones(cov_cpu.shape, bool)
    assert both.sum() > 0.1 * both.size
    d8 = np.abs(gpu8.astype(int) - _to8(cpu).astype(int))[both]
    assert d8.mean() < 1.0, d8.mean()
    assert np.percentile(d8, 99) <= p99, np.percentile(d8, 99)
    if gpu_lin is not None:
        err = np.abs(gpu_lin - cpu)[both]
        assert err.mean() < 0.01 * cpu[both].mean(), (err.mean(), cpu[both].mean())


@pytest.mark.parametrize(("view", "p99"), [("sphere-point", 8), ("plane-directional", 4)])
def test_viewer_agrees_with_cpu_renderer(page, viewer_url, btfs, view, p99):
    state, scene = VIEWS[view]
    _open(page, viewer_url, f"size=128x128&shape={state['shape']}")
    _set(page, state)
    gpu8, lin = _pixels(page), _linear(page)
    cpu = render(btfs[0], Scene(**{**scene.__dict__, "width": 128, "height": 128}))
    _compare(gpu8, lin, cpu, shaded_only=True, p99=p99)


def test_viewer_environment_light_agrees_with_cpu_renderer(page, viewer_url, btfs):
    state, scene = VIEWS["cloth-studio"]
    _open(page, viewer_url, "size=64x64&shape=cloth&light=environment")
    _set(page, state)
    gpu8 = _pixels(page)
    cpu = render(btfs[0], Scene(**{**scene.__dict__, "width": 64, "height": 64}))
    _compare(gpu8, None, cpu, shaded_only=False, p99=8)  # the background: the map itself, drawn by both


def test_viewer_loads_and_dragging_moves_the_light(page, viewer_url):
    _open(page, viewer_url)
    info = page.evaluate("viewer.info")
    assert info["btfs"][0]["height"] == SIZE and info["btfs"][0]["approximated"] is True
    assert "16-term approximation" in page.inner_text("#approx")
    before = _pixels(page)
    assert (before.sum(-1) > 0).mean() > 0.1 and before.std() > 5  # not blank: a lit, textured shape
    box = page.locator("#view").bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 60, y + 20, steps=4)
    page.mouse.up()
    page.wait_for_function("viewer.state.light.azimuth !== -45")
    page.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
    after = _pixels(page)
    light = page.evaluate("viewer.state.light")
    assert light["azimuth"] < -45 and light["elevation"] < 50
    assert np.abs(after.astype(int) - before.astype(int)).mean() > 1.0
    cam = page.evaluate("viewer.state.camera")
    assert (cam["azimuth"], cam["elevation"]) == (-90, 35)  # the light moved, not the camera
    # shift-drag orbits the camera; the wheel zooms towards the surface but never into the sphere
    page.keyboard.down("Shift")
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 50, y, steps=3)
    page.mouse.up()
    page.keyboard.up("Shift")
    for _ in range(30):
        page.mouse.wheel(0, -400)
    page.wait_for_function("viewer.state.camera.distance < 30")
    cam = page.evaluate("viewer.state.camera")
    assert cam["azimuth"] < -90 and 25 < cam["distance"] < 30  # the sphere's radius is 25 mm


def test_two_btfs_side_by_side_share_light_and_camera(page, pair_url, btfs):
    state, scene = VIEWS["plane-directional"]
    _open(page, pair_url, "size=192x96&shape=plane")
    _set(page, {**state, "light": {**state["light"], "azimuth": 10}})
    img = _pixels(page)
    for i, half in enumerate((img[:, :96], img[:, 96:])):
        cpu = render(btfs[i], Scene(**{**scene.__dict__, "width": 96, "height": 96,
                                       "light": DirectionalLight.orbit(10, 40)}))
        _compare(half, None, cpu, shaded_only=True)
    assert np.abs(img[:, :96].astype(int) - img[:, 96:].astype(int)).mean() > 2  # two different BTFs


def test_texel_click_gives_the_stores_abrdf(page, viewer_url, btfs):
    state = {"shape": "plane", "light": {"kind": "directional", "azimuth": 0, "elevation": 60},
             "camera": {"azimuth": -90, "elevation": 60, "distance": 70}}
    _open(page, viewer_url, "size=128x128&shape=plane")
    _set(page, state)
    gb = gbuffer(make_shape("plane"), Camera(azimuth_deg=-90, elevation_deg=60, distance_mm=70), 128, 128)
    uv = np.full((128, 128, 2), np.nan)
    uv[gb.mask] = gb.uv
    ds = open_imageset(btfs[0])
    frac = np.stack([uv[..., 0] / PITCH % 1, -uv[..., 1] / PITCH % 1], -1)
    inside = np.all((frac > 0.25) & (frac < 0.75), axis=-1)  # away from texel edges: an unambiguous pick
    for px, py in [(64, 64), (30, 90), (100, 40)]:
        ys, xs = np.nonzero(inside[py - 6:py + 6, px - 6:px + 6])
        px, py = px - 6 + int(xs[0]), py - 6 + int(ys[0])
        u, v = uv[py, px]
        col, row = int(np.floor(u / PITCH)) % SIZE, int(np.floor(-v / PITCH)) % SIZE
        box = page.locator("#view").bounding_box()
        page.mouse.click(box["x"] + px + 0.5, box["y"] + py + 0.5)
        page.wait_for_function(f"viewer.texel && viewer.texel.row === {row} && viewer.texel.col === {col}")
        got = np.array(page.evaluate("viewer.texel.values"), np.float32)  # (views, lights, 3)
        want = np.asarray(ds.images[:, row, col, :]).reshape(81, 81, 3)  # view outer, light inner
        np.testing.assert_allclose(got, want, rtol=1e-6)
    abrdf = page.evaluate("(() => { const c = document.getElementById('abrdf');"
                          " return Array.from(c.getContext('2d').getImageData(0, 0, 81, 81).data); })()")
    shown = np.array(abrdf, np.uint8).reshape(81, 81, 4)[..., :3]
    np.testing.assert_allclose(shown.astype(int), _to8(want).astype(int), atol=1)  # Fig. 1-b, sRGB


@pytest.fixture(scope="module")
def slice_set(tmp_path_factory):
    """A synthetic slice set on the rig's 8 slices (30 samples each, the analytic BTF's values) and its
    ``additive`` reconstruction (float32), whose provenance names the slice set."""
    from btfscan.geometry import rig_slices
    from btfscan.io import write_imageset
    from btfscan.reconstruct import reconstruct

    root = tmp_path_factory.mktemp("slices")
    rig = rig_slices()
    dirs = np.concatenate([sl.directions(np.arange(0.0, 360.0, 12.0)) for sl in rig])  # 8 × 30 samples
    index = np.repeat(np.arange(len(rig)), 30)
    rng = np.random.default_rng(3)
    li, lv = angles_to_vectors(dirs[:, 0], dirs[:, 1]), angles_to_vectors(dirs[:, 2], dirs[:, 3])
    lobe = np.clip(np.sum(li * np.array([-1.0, -1.0, 1.0]) * lv, axis=1), 0, 1) ** 6
    a, sp = rng.uniform(0.15, 0.8, (1, SIZE, SIZE, 3)), rng.uniform(0, 0.6, (1, SIZE, SIZE, 1))
    vals = np.cos(np.radians(dirs[:, 0]))[:, None, None, None] * (a + sp * lobe[:, None, None, None])
    slices = write_imageset(root / "s.zarr", vals.astype(np.float32), dirs, kind="slices", sampling="slices",
                            pixel_pitch_mm=PITCH, slice_index=index, slices=rig, dtype="float32")
    btf = reconstruct(slices, root / "b.zarr", method="additive", progress=False, dtype="float32")
    return slices, btf, root / "cache"


def test_texel_endpoint_returns_slice_samples_of_a_reconstruction(slice_set):
    slices, btf, cache = slice_set
    vb = load_viewer_btf(btf, components=4, cache_dir=cache)
    t = vb.texel(3, 5)
    s = open_imageset(slices)
    np.testing.assert_allclose(np.array(t["slice_samples"]["values"]), np.asarray(s.images[:, 3, 5, :]), rtol=1e-6)
    np.testing.assert_allclose(np.array(t["slice_samples"]["directions"]), s.directions)
    assert len(t["slice_samples"]["values"]) == 240 and len(t["values"]) == 81


def test_slice_mode_renders_the_reconstruction_from_the_slice_samples(page, slice_set):
    """Slice mode applies the additive map in the shader: its picture agrees with the CPU renderer's
    of the BTF ``btfscan reconstruct`` makes of the same slice set, and a texel's ABRDF with it."""
    slices, btf, cache = slice_set
    state, scene = VIEWS["plane-directional"]
    with running(viewer_app([slices], cache_dir=cache)) as url:
        _open(page, url, "size=128x128&shape=plane")
        assert "slice mode" in page.inner_text("#approx")
        _set(page, state)
        gpu8, lin = _pixels(page), _linear(page)
        t = json.loads(urllib.request.urlopen(f"{url}api/btf/0/texel?row=2&col=7").read())
    cpu = render(btf, Scene(**{**scene.__dict__, "width": 128, "height": 128}))
    _compare(gpu8, lin, cpu, shaded_only=True)
    want = np.asarray(open_imageset(btf).images[:, 2, 7, :]).reshape(81, 81, 3)
    np.testing.assert_allclose(np.array(t["values"]), want, rtol=1e-4, atol=1e-6)
    assert len(t["slice_samples"]["values"]) == 240


def test_viewer_api_refuses_what_it_does_not_serve(viewer_url):
    for target in ["/api/btf/1/textures", "/api/mesh/teapot", "/api/env/nowhere", "/static/../_viewer.py",
                   "/static/%2e%2e/_viewer.py", "/static/", "/api/btf/0/texel/../../../etc/passwd"]:
        assert _raw_get(viewer_url, target) == 404, target
    for query in ["row=99&col=0", "row=a&col=0", "col=1"]:
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"{viewer_url}api/btf/0/texel?{query}")
        assert err.value.code == 400
        assert "error" in json.loads(err.value.read())
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(urllib.request.Request(viewer_url + "api/info", data=b"x" * 10_000))
    assert err.value.code == 413


def test_factorised_store_is_served_as_it_is(btfs, tmp_path):
    from btfscan.io import compress_btf

    fac = compress_btf(btfs[1], tmp_path / "f.zarr", components=8, progress=False)
    vb = load_viewer_btf(fac, cache_dir=tmp_path / "cache")
    assert vb.approximated is False and vb.components == (8, 2, 2)
    assert not (tmp_path / "cache").exists()  # nothing factorised again
    assert vb.eigen.shape == (3, SIZE, SIZE, 4) and vb.abrdf.shape == (81 * 3, 81, 4)


def test_viewer_errors_name_the_store(tmp_path, write_btf):
    p = write_btf(tmp_path / "nopitch.zarr", np.ones((6561, 2, 2, 3), np.float32))
    with pytest.raises(BtfscanError, match=r"nopitch\.zarr: pixel_pitch_mm"):
        load_viewer_btf(p, cache_dir=tmp_path / "cache")
    q = write_btf(tmp_path / "partial.zarr", np.ones((6560, 2, 2, 3), np.float32),
                  directions=btf_directions()[1:], pixel_pitch_mm=0.1)
    with pytest.raises(BtfscanError, match=r"partial\.zarr: directions: not a full light × view product"):
        load_viewer_btf(q, cache_dir=tmp_path / "cache")

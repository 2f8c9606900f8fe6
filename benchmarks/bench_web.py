"""The BTF viewer (``btfscan view``, docs/viewer.md): time from opening the page to its first frame.

Goal: a 128 × 128-texel BTF on screen within 1.5 s of opening the page,
measured in the browser (``performance.now()`` when the page has drawn and finished its first frame,
from the navigation's start). Headless chromium draws with SwiftShader (WebGL2 on the CPU), so this
machine's load weighs on it: the limit beside it is the same browser opening a page that only
creates a WebGL2 context and clears it once, in the same run. The BTF is a factorised store (16 + 4 +
4 terms, served as it is); a dense store is factorised once on the server and cached, before any
page opens. Two rows: the browser's very first open (its shader cache empty: SwiftShader compiles
the shaders on the CPU) and the best of three later opens, each in a fresh browser context.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np

from benchmarks.limits import Measurement, row
from btfscan.geometry import btf_directions
from btfscan.io import BtfFactors, write_factorised
from btfscan.web import running, static_route, viewer_app

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--no-first-run", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--disable-quic", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
BLANK = """<!DOCTYPE html><html><body><canvas id="c" width="1024" height="640"></canvas><script type="module">
const gl = document.getElementById("c").getContext("webgl2", {preserveDrawingBuffer: true});
gl.clearColor(0.2, 0.2, 0.2, 1); gl.clear(gl.COLOR_BUFFER_BIT); gl.finish();
window.viewer = {ready: true, firstFrameAt: performance.now()};
</script></body></html>"""


def _factors(size: int, components: tuple[int, int, int], seed: int = 0) -> BtfFactors:
    d = btf_directions()
    rng = np.random.default_rng(seed)
    cos_i = np.cos(np.radians(d[:, 0]))
    abrdf, eigen = [], []
    for k in components:
        a = np.linalg.qr(rng.standard_normal((d.shape[0], k)) + cos_i[:, None] * 4)[0]
        abrdf.append(a.astype(np.float32))
        eigen.append((rng.random((size, size, k)) * 10).astype(np.float32))
    return BtfFactors(directions=d, abrdf=abrdf, eigen_images=eigen)


def _first_frame(browser, url: str, repeat: int) -> Measurement:
    times, marks = [], []
    for _ in range(repeat):
        ctx = browser.new_context(viewport={"width": 1400, "height": 800})
        page = ctx.new_page()
        page.goto(url)
        page.wait_for_function("window.viewer && (window.viewer.ready || window.viewer.error)", timeout=120_000)
        err = page.evaluate("window.viewer.error || null")
        if err:
            raise RuntimeError(err)
        times.append(page.evaluate("window.viewer.firstFrameAt") / 1000.0)
        marks.append(page.evaluate("window.viewer.timings || null"))
        ctx.close()
    best = int(np.argmin(times))
    return Measurement(seconds=times[best], extra={"all_s": [round(t, 3) for t in times], "timings_ms": marks[best]})


def run(out_dir: Path) -> dict:
    if not os.path.exists(CHROMIUM):
        return {"skipped": f"no {CHROMIUM}: `make browser` installs Debian's chromium"}
    from playwright.sync_api import sync_playwright

    work = Path(out_dir)
    store = work / "btf128-factorised.zarr"
    if store.exists():
        shutil.rmtree(store)
    write_factorised(store, _factors(128, (16, 4, 4)), pixel_pitch_mm=0.0747)
    site = work / "blank"
    site.mkdir(exist_ok=True)
    (site / "index.html").write_text(BLANK)
    from starlette.applications import Starlette

    t = time.perf_counter()
    app = viewer_app([store], cache_dir=work / "cache")
    prepare_s = time.perf_counter() - t
    with running(app) as url, running(Starlette(routes=[static_route("/b", site)])) as blank_url, \
            sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            cold = _first_frame(browser, url, 1)  # the browser's first: its shader cache is empty
            limit = _first_frame(browser, blank_url + "b/index.html", 3)
            viewer = _first_frame(browser, url, 3)
        finally:
            browser.close()
    return {
        "btf": "128×128 texels, factorised 16 + 4 + 4 terms, canvas 1024×640, sphere under a point light",
        "server_prepare_s": round(prepare_s, 3),
        "first_frame_s": round(viewer.seconds, 3),
        "first_frame_cold_s": round(cold.seconds, 3),
        "page_timings_ms": viewer.extra["timings_ms"],
        "page_timings_cold_ms": cold.extra["timings_ms"],
        "first_frame_all_s": viewer.extra["all_s"],
        "blank_webgl_page_s": round(limit.seconds, 3),
        "load_average": [round(v, 2) for v in os.getloadavg()],
        "rows": [row("viewer: page open to first frame, 128² BTF", work=viewer, limit=limit,
                     limit_name="blank WebGL2 page, first clear", goal_s=1.5,
                     note="best of 3, in the browser (performance.now), SwiftShader"),
                 row("viewer: the browser's first page open (shaders compiled)", work=cold, limit=limit,
                     limit_name="blank WebGL2 page, first clear", goal_s=1.5,
                     note="once, SwiftShader compiles the shaders on the CPU")],
    }

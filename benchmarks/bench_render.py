"""Rendering speed: a 512×512 image of a 96×96-texel BTF (6561 images, float16 store) on a sphere.

Reports the wall time (and CPU time of both threads) of one rendering under a point light, a
directional light and an environment map (goals: ≤ 2 s point light, ≤ 5 s environment map on
the 2-core machine),
the one-off load of the store into the renderer, and peak resident memory above the
start. Kernels are compiled (and cached) before timing. Timings on the shared machine are noisy.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

SIZE = 96
IMAGE = 512


def _write_btf(work: Path) -> Path:
    import numpy as np

    from btfscan.geometry import angles_to_vectors, btf_directions
    from btfscan.io import create_imageset

    p = work / f"bench_render_{SIZE}.zarr"
    if p.exists():
        return p
    d = btf_directions()
    li = angles_to_vectors(d[:, 0], d[:, 1])
    lv = angles_to_vectors(d[:, 2], d[:, 3])
    h = li + lv
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    lobe = (np.cos(np.radians(d[:, 0])) * (0.4 + 2.0 * np.exp(-(1 - h[:, 2]) / 0.02))).astype(np.float32)
    yy, xx = np.mgrid[0:SIZE, 0:SIZE] / SIZE
    tex = 0.5 + 0.4 * np.sin(2 * np.pi * 4 * xx) * np.cos(2 * np.pi * 4 * yy)
    tex = (tex[..., None] * np.array([1.0, 0.8, 0.6])).astype(np.float32)
    with create_imageset(p, directions=d, height=SIZE, width=SIZE, kind="btf", sampling="utia81",
                         pixel_pitch_mm=0.1) as w:
        for s in range(0, 6561, 243):
            w.write(s, lobe[s : s + 243, None, None, None] * tex[None])
    return p


class _PeakRss:
    def __init__(self) -> None:
        import psutil

        self.proc = psutil.Process()
        self.base = self.proc.memory_info().rss
        self.peak = self.base
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop:
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(0.01)

    def __enter__(self) -> "_PeakRss":
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop = True
        self._t.join()


def run(out_dir: Path) -> dict:
    from btfscan.io import open_imageset
    from btfscan.render import DirectionalLight, EnvironmentLight, PointLight, Scene, as_btf, lambertian_btf, render

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = _write_btf(out_dir)
    scenes = {
        "point": Scene(shape="sphere", width=IMAGE, height=IMAGE, light=PointLight.orbit(-45.0, 50.0, 200.0)),
        "directional": Scene(shape="sphere", width=IMAGE, height=IMAGE, light=DirectionalLight.orbit(-45.0, 50.0)),
        "environment": Scene(shape="sphere", width=IMAGE, height=IMAGE, light=EnvironmentLight("studio")),
    }
    with _PeakRss() as mem:
        t0 = time.perf_counter()
        src = as_btf(open_imageset(path))
        t_load = time.perf_counter() - t0
        # compile and cache the kernels, prefilter the map
        for sc in scenes.values():
            render(src, Scene(**{**sc.__dict__, "width": 16, "height": 16}))
        times, cpu = {}, {}
        for name, sc in scenes.items():
            best = best_cpu = float("inf")
            for _ in range(2):
                t0, c0 = time.perf_counter(), time.process_time()
                render(src, sc)
                best = min(best, time.perf_counter() - t0)
                best_cpu = min(best_cpu, time.process_time() - c0)
            times[name] = round(best, 3)
            cpu[name] = round(best_cpu, 3)
        # the generic access path (any object with sample()), on a small in-memory BTF
        small = lambertian_btf(size=8)
        t0 = time.perf_counter()
        render(small, Scene(shape="sphere", width=256, height=256, light=PointLight.orbit(-45.0, 50.0, 200.0)))
        t_generic = time.perf_counter() - t0
    return {
        "btf_texels": SIZE,
        "image_px": IMAGE,
        "load_s": round(t_load, 3),
        "render_point_s": times["point"],
        "render_directional_s": times["directional"],
        "render_environment_s": times["environment"],
        "render_generic_sample_256px_point_s": round(t_generic, 3),
        "cpu_point_s": cpu["point"],
        "cpu_environment_s": cpu["environment"],
        "goal_point_s": 2.0,
        "goal_environment_s": 5.0,
        "peak_rss_growth_mb": round((mem.peak - mem.base) / 2**20, 1),
    }

"""Seamless tiles (``btfscan tile``): wall time and peak memory on a slice set and a BTF.

Goals (paper §IV-C, "Timings": image tiling took 5 minutes): a processed capture's
240 images of 300×300 texels tiled in a few seconds, a 6561-image BTF of 64×64 texels
likewise, with memory bounded by one chunk of images plus the feature stack.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import psutil

from btfscan.geometry import btf_directions
from btfscan.io import open_imageset, write_imageset
from btfscan.tile import tile_btf


def _periodic(n: int, size: int, period: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size]
    tex = sum(rng.random() * np.cos(2 * np.pi * (k * x + m * y) / period + rng.uniform(0, 6))
              for k in (1, 2) for m in (0, 1, 2))
    tex = 0.5 + 0.08 * tex
    gains = 0.05 + rng.random((n, 1, 1, 3))
    return (tex[None, :, :, None] * gains).astype(np.float16)


def _timed(fn):
    proc = psutil.Process()
    base = proc.memory_info().rss
    peak, done = [base], threading.Event()

    def poll():
        while not done.is_set():
            peak[0] = max(peak[0], proc.memory_info().rss)
            done.wait(0.02)

    threading.Thread(target=poll, daemon=True).start()
    t = time.perf_counter()
    out = fn()
    wall = time.perf_counter() - t
    done.set()
    return out, wall, (peak[0] - base) / 1e6


def run(out_dir: Path) -> dict:
    res = {}
    cases = {
        "slices_240x300": (_periodic(240, 300, 16.064), np.zeros((240, 4)), "custom"),
        "btf_6561x64": (_periodic(6561, 64, 16.064), btf_directions(), "utia81"),
    }
    for name, (imgs, dirs, sampling) in cases.items():
        src = write_imageset(out_dir / f"{name}.zarr", imgs, dirs, kind="btf", sampling=sampling,
                             dtype="float16", pixel_pitch_mm=0.0747, overwrite=True)
        del imgs
        path, wall, mem = _timed(lambda: tile_btf(src, out_dir / f"{name}-tile.zarr", progress=False,
                                                  overwrite=True))
        info = open_imageset(path).attrs["tile"]
        res[name] = {"wall_s": round(wall, 2), "peak_extra_rss_mb": round(mem, 1), "size": info["size"],
                     "period_texels": info["period_texels"],
                     "seam_ratio_before": round(info["seam_energy"]["before"]["ratio"], 3),
                     "seam_ratio_after": round(info["seam_energy"]["after"]["ratio"], 3)}
    return res

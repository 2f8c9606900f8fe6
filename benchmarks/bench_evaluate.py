"""Evaluation speed: `btfscan evaluate` on two 128×128 BTFs (6561 images each, float16 stores).

Reports wall time of the whole evaluation (store reads + sRGB + MSE + SSIM of every image),
images and texel-images per second, peak resident memory growth, and the kernel alone on
in-memory arrays. Timings on the shared 2-core machine are noisy.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path


def _write_pair(work: Path, size: int) -> tuple[Path, Path]:
    import numpy as np

    from btfscan.geometry import btf_directions
    from btfscan.io import create_imageset

    d = btf_directions()
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:size, 0:size] / size
    tex = (0.5 + 0.4 * np.sin(2 * np.pi * 5 * xx)[..., None] * np.cos(2 * np.pi * 3 * yy)[..., None]).astype(np.float32)
    tex = np.repeat(tex, 3, axis=2) * np.array([1.0, 0.8, 0.6], np.float32)
    paths = []
    for name, noise in (("ref", 0.0), ("test", 0.02)):
        p = work / f"{name}_{size}.zarr"
        if not p.exists():
            with create_imageset(p, directions=d, height=size, width=size, kind="btf", sampling="utia81") as w:
                for s in range(0, 6561, 81):
                    scale = np.cos(np.radians(d[s : s + 81, 0]))[:, None, None, None].astype(np.float32)
                    block = scale * tex[None]
                    if noise:
                        block = block + rng.normal(0, noise, block.shape).astype(np.float32)
                    w.write(s, block)
        paths.append(p)
    return paths[0], paths[1]


def run(out_dir: Path) -> dict:
    import numpy as np
    import psutil

    from btfscan.evaluate import evaluate, image_errors

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    size = 128
    ref, test = _write_pair(out_dir, size)
    proc = psutil.Process()
    # Warm the numba kernels (compiled once and cached on disk).
    a = np.random.default_rng(1).random((2, 16, 16, 3), np.float32)
    image_errors(a, a)
    rss0 = proc.memory_info().rss
    peak = rss0
    t0, c0 = time.perf_counter(), time.process_time()
    res = evaluate(ref, test, progress=False)
    t_eval, c_eval = time.perf_counter() - t0, time.process_time() - c0
    peak = max(peak, proc.memory_info().rss)
    # The kernel alone on 810 in-memory images (float16 look-up path and float32 path).
    from btfscan.io import open_imageset

    ra, ta = open_imageset(ref), open_imageset(test)
    x = np.asarray(ra.images[:810])
    y = np.asarray(ta.images[:810])
    t0 = time.perf_counter()
    image_errors(x, y)
    t_kernel = (time.perf_counter() - t0) * 6561 / 810
    x, y = x.astype(np.float32), y.astype(np.float32)
    t0 = time.perf_counter()
    image_errors(x, y)
    t_kernel32 = (time.perf_counter() - t0) * 6561 / 810
    result = {
        "size": size,
        "images": 6561,
        "evaluate_s": round(t_eval, 3),
        "images_per_s": round(6561 / t_eval, 1),
        "texel_images_per_s": round(6561 * size * size / t_eval, 0),
        "evaluate_cpu_s": round(c_eval, 3),
        "load_average_1min": round(__import__("os").getloadavg()[0], 2),
        "kernel_only_float16_s_for_6561": round(t_kernel, 3),
        "kernel_only_float32_s_for_6561": round(t_kernel32, 3),
        "goal": "well under 60 s for SSIM over 6561 images of 128^2 on 2 cores",
        "psnr_db": round(res["psnr_db"], 3),
        "ssim": round(res["ssim"], 5),
        "rss_growth_mb_after": round((peak - rss0) / 2**20, 1),
        "store_mb_each": round(sum(f.stat().st_size for f in Path(ref).rglob("*") if f.is_file()) / 2**20, 1),
    }
    (out_dir / "bench_evaluate.json").write_text(json.dumps(result, indent=2))
    shutil.rmtree(ref, ignore_errors=True)
    shutil.rmtree(test, ignore_errors=True)
    return result


if __name__ == "__main__":
    import sys

    print(json.dumps(run(Path(sys.argv[1] if len(sys.argv) > 1 else "bench-results/work-evaluate")), indent=2))

"""Benchmarks of the procedural materials (docs/materials.md).

- ``btfscan reference`` of a 128×128 patch (goal ≤ 60 s on 2 cores);
- one ``shade`` frame of a 400×400 patch with per-texel light and view
  directions (point light, perspective camera: the virtual gantry's path;
  goal ≲ 15 ms per frame per core): wall time with numba's threads, and CPU
  time on one thread of the fast kernel and of the exact reference kernel
  (timed alternately: their ratio is robust to the load of a shared machine);
- peak memory (tracemalloc peak of traced allocations, and process RSS).
"""

from __future__ import annotations

import json
import pathlib
import shutil
import tempfile
import time
import tracemalloc

import numpy as np


def _frame_dirs(m, size):
    X, Y = m.texel_centres(size)
    P = np.concatenate([np.stack(np.meshgrid(X, Y), -1), np.zeros((size, size, 1))], -1)
    lamp = np.array([180.0, 60.0, 260.0])  # ≈ 37° from the normal, a few hundred mm away
    cam = np.array([-120.0, -40.0, 250.0])
    wi = lamp - P
    wo = cam - P
    wi /= np.linalg.norm(wi, axis=-1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=-1, keepdims=True)
    return X, Y, wi, wo


def run(out_dir: pathlib.Path) -> dict:
    import psutil

    from btfscan.materials import REFERENCE_MATERIALS, get_material, write_reference

    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    proc = psutil.Process()
    res: dict = {"cpu_count": psutil.cpu_count(), "load_avg_start": list(psutil.getloadavg())}

    # warm-up: compile (or load cached) kernels outside the timings
    t = time.perf_counter()
    get_material("lambert-white").evaluate(np.array([[30.0, 0, 30, 180]]), size=4)
    res["warmup_s"] = time.perf_counter() - t

    # material build times
    res["build_s"] = {}
    for name in REFERENCE_MATERIALS:
        t = time.perf_counter()
        get_material(name)
        res["build_s"][name] = round(time.perf_counter() - t, 3)

    # shade: one 400×400 frame, per-texel directions
    res["shade_400_ms"] = {}
    for name in REFERENCE_MATERIALS:
        m = get_material(name)
        X, Y, wi, wo = _frame_dirs(m, 400)
        buf = np.empty((400, 400, 3), np.float32)
        m.shade_frame(wi, wo, X=X, Y=Y, out=buf)
        ts = []
        for _ in range(7):
            t = time.perf_counter()
            m.shade_frame(wi, wo, X=X, Y=Y, out=buf)
            ts.append(time.perf_counter() - t)
        res["shade_400_ms"][name] = {"median": round(1e3 * float(np.median(ts)), 2),
                                      "min": round(1e3 * float(np.min(ts)), 2)}
    # CPU time of one frame on one thread: less sensitive to other users of the machine.
    # The fast kernel and the exact reference kernel are timed alternately, so that
    # their ratio holds under a changing load.
    import numba

    nthreads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        for name in REFERENCE_MATERIALS:
            m = get_material(name)
            X, Y, wi, wo = _frame_dirs(m, 400)
            buf = np.empty((400, 400, 3), np.float32)
            m._shade_frame_exact(wi, wo, X=X, Y=Y)
            fast, exact = [], []
            for _ in range(5):
                t = time.process_time()
                m.shade_frame(wi, wo, X=X, Y=Y, out=buf)
                fast.append(time.process_time() - t)
                t = time.process_time()
                ref = m._shade_frame_exact(wi, wo, X=X, Y=Y)
                exact.append(time.process_time() - t)
            r = res["shade_400_ms"][name]
            r["cpu_1thread"] = round(1e3 * float(np.min(fast)), 2)
            r["cpu_1thread_exact_kernel"] = round(1e3 * float(np.min(exact)), 2)
            r["speedup_vs_exact"] = round(float(np.min(exact) / np.min(fast)), 2)
            r["mean_abs_diff_rel"] = float(np.mean(np.abs(buf - ref)) / max(float(np.mean(ref)), 1e-12))
    finally:
        numba.set_num_threads(nthreads)
    cpu = [v["cpu_1thread"] for v in res["shade_400_ms"].values()]
    res["shade_400_cpu_1thread_ms_mean"] = round(float(np.mean(cpu)), 2)
    res["gantry_7200_frames_cpu_s_estimate"] = round(7200 * float(np.mean(cpu)) / 1e3, 1)
    med = [v["median"] for v in res["shade_400_ms"].values()]
    res["shade_400_ms_mean_of_medians"] = round(float(np.mean(med)), 2)
    res["gantry_7200_frames_s_estimate"] = round(7200 * float(np.mean(med)) / 1e3, 1)

    # reference: 128×128 patch, dense 81×81 BTF written to a store
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench_materials_"))
    res["reference_128_s"] = {}
    try:
        rss0 = proc.memory_info().rss
        tracemalloc.start()
        for name in ("fabric04", "sandpaper01"):
            t = time.perf_counter()
            write_reference(name, tmp / f"{name}.zarr", size=128, progress=False)
            res["reference_128_s"][name] = round(time.perf_counter() - t, 2)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        res["reference_128_peak_traced_MB"] = round(peak / 2**20, 1)
        res["rss_MB"] = round(proc.memory_info().rss / 2**20, 1)
        res["rss_growth_MB"] = round((proc.memory_info().rss - rss0) / 2**20, 1)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res["goals"] = {"reference_128_s": 60.0, "shade_400_ms": 15.0}
    res["load_avg_end"] = list(psutil.getloadavg())
    (out_dir / "materials.json").write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":  # pragma: no cover
    import sys

    print(json.dumps(run(pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "bench-results")), indent=2))

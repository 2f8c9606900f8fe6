"""Reconstruction speed and memory (goals: 128² tile ≤ 2 s, 300² crop ≤ 15 s and ≤ 2 GB), each
beside its limit measured in the same run (``benchmarks/limits.py``): the in-memory 128² case
beside one memory write of its float32 output (the sparse product is memory-bound), the store
to store cases beside a plain write (``np.tofile`` + ``fsync``) of the same number of bytes to the
same disk.

Synthetic slice stores (Lambert + a Phong lobe with a per-texel random albedo
and gloss) keep this independent of the materials' speed. Each store-to-store
case runs in a fresh subprocess so that its peak RSS (``ru_maxrss``) is its own.
The paper's rate is 0.2 s per texel (5 texels/s) on one core.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

PAPER_TEXELS_PER_S = 5.0
#: sizes run (``BTFSCAN_BENCH_RECONSTRUCT_SIZES=128`` for a quick run; the goals need both)
SIZES = tuple(int(v) for v in os.environ.get("BTFSCAN_BENCH_RECONSTRUCT_SIZES", "128,300").split(","))


def synthetic_slices(path: pathlib.Path, n: int, *, seed: int = 0) -> pathlib.Path:
    from btfscan.geometry import DEFAULT_PITCH_MM, angles_to_vectors, rig_slices
    from btfscan.io import create_imageset
    from btfscan.simulate import slice_directions

    slices = rig_slices()
    az = [np.sort(np.concatenate([np.arange(0.0, 360.0, 15.0), [7.0, 8.0, 9.0, 187.0, 188.0, 189.0]]))] * 8
    dirs, idx = slice_directions(slices, az)
    wi = angles_to_vectors(dirs[:, 0], dirs[:, 1])
    wo = angles_to_vectors(dirs[:, 2], dirs[:, 3])
    c = np.clip(np.sum(wi * np.array([-1.0, -1.0, 1.0]) * wo, axis=-1), 0.0, 1.0)
    rng = np.random.default_rng(seed)
    with create_imageset(path, directions=dirs, height=n, width=n, kind="slices", sampling="slices",
                         dtype="float32", slice_index=idx, slices=slices, pixel_pitch_mm=DEFAULT_PITCH_MM) as w:
        for r0 in range(0, n, 64):
            h = min(64, n - r0)
            albedo = rng.uniform(0.05, 0.8, (1, h, n, 3)).astype(np.float32)
            gloss = rng.uniform(0.0, 0.5, (1, h, n, 1)).astype(np.float32)
            lobe = (c[:, None, None, None] ** 10).astype(np.float32)
            blk = wi[:, 2, None, None, None].astype(np.float32) * (albedo + gloss * lobe)
            w.images[:, r0:r0 + h] = blk
    return path


# ru_maxrss is inherited from the parent across fork/exec on Linux, so the child polls its own RSS.
_CHILD = r"""
import json, sys, threading, time
import psutil
from btfscan.reconstruct import reconstruct
src, out, method, block = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
proc = psutil.Process()
peak, done = [proc.memory_info().rss], threading.Event()
def poll():
    while not done.is_set():
        peak[0] = max(peak[0], proc.memory_info().rss)
        done.wait(0.02)
threading.Thread(target=poll, daemon=True).start()
c0, t0 = proc.cpu_times(), time.perf_counter()
reconstruct(src, out, method=method, block=block, progress=False)
dt, c1 = time.perf_counter() - t0, proc.cpu_times()
done.set()
peak[0] = max(peak[0], proc.memory_info().rss)
cpu = (c1.user - c0.user) + (c1.system - c0.system)
print(json.dumps({"seconds": dt, "cpu_seconds": cpu, "peak_rss_mb": peak[0] / 2**20}))
"""


def _store_case(src: pathlib.Path, out: pathlib.Path, method: str, block: int) -> dict:
    res = subprocess.run([sys.executable, "-c", _CHILD, str(src), str(out), method, str(block)],
                         capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _array_case(src: pathlib.Path, method: str, repeat: int = 2) -> dict:
    """The in-memory call a user makes: ``reconstruct_array`` from the samples to the full
    (6561, n, n, 3) float32 array, a fresh output each time (its page faults included), its
    map's preparation included; the preparation alone is reported beside it."""
    from btfscan.io import open_imageset
    from btfscan.reconstruct import prepare, reconstruct_array

    ds = open_imageset(src)
    x = np.asarray(ds.images[...], np.float32)
    geo = dict(directions=ds.directions, slice_index=ds.slice_index, slices=ds.slices)
    t0 = time.perf_counter()
    prepare(method, slice_directions=ds.directions, slice_index=ds.slice_index, slices=ds.slices)
    t_prep = time.perf_counter() - t0
    reconstruct_array(x[:, :4, :4], method=method, **geo)  # kernels compiled or loaded from the cache
    best, cpu = np.inf, np.inf
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        y = reconstruct_array(x, method=method, **geo)
        best, cpu = min(best, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
        del y
    return {"prepare_s": t_prep, "seconds": best, "cpu_seconds": cpu}


def _memory_write(nbytes: int):
    """One write of ``nbytes`` of fresh memory (page faults included): the output of an in-memory case."""
    from benchmarks.limits import measure

    def touch():
        a = np.empty(nbytes // 4, dtype=np.float32)
        a.fill(1.0)
        return a.size

    return measure(touch, repeat=2)[1]


def run(out_dir: pathlib.Path) -> dict:
    """Times reconstruct_array (128², additive and multiplicative) and reconstruct() store to store
    (128² and 300², additive, float16 output, block 64); writes bench_reconstruct.json."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    results: dict = {"paper_texels_per_s": PAPER_TEXELS_PER_S, "cpu_count": os.cpu_count(),
                     "load_average_at_start": list(os.getloadavg()), "cases": {}}
    from benchmarks.limits import Measurement, plain_write, row

    rows: list[dict] = []
    with tempfile.TemporaryDirectory(dir=out_dir) as tmp:
        tmp = pathlib.Path(tmp)
        for n in SIZES:
            src = synthetic_slices(tmp / f"slices{n}.zarr", n)
            cases = {}
            out_bytes = 6561 * n * n * 3
            if n == 128:
                cases["array_additive"] = _array_case(src, "additive", repeat=2)
                cases["array_multiplicative"] = _array_case(src, "multiplicative", repeat=1)
                lim = _memory_write(out_bytes * 4)
                rows.append(row("reconstruct (linear) 128² in memory", work=Measurement(
                    cases["array_additive"]["seconds"], cases["array_additive"]["cpu_seconds"]), limit=lim,
                    limit_name=f"memory write {out_bytes * 4 / 1e9:.2f} GB", goal_s=0.3, must_s=0.5))
            lim = plain_write(out_bytes * 2, tmp)
            cases["store_additive"] = _store_case(src, tmp / f"btf{n}.zarr", "additive", 64)
            c = cases["store_additive"]
            rows.append(row(f"reconstruct (linear) {n}² store to store", work=Measurement(
                c["seconds"], c["cpu_seconds"], c["peak_rss_mb"]), limit=lim,
                limit_name=f"plain write {out_bytes * 2 / 1e9:.2f} GB", goal_ratio=1.2, must_ratio=1.5))
            for name, c in cases.items():
                # the machine is shared: CPU seconds over the cores is the wall time it would take idle
                c["idle_estimate_s"] = c["cpu_seconds"] / (os.cpu_count() or 1)
                c["texels"] = n * n
                c["texels_per_s"] = n * n / c["seconds"]
                c["ratio_to_paper"] = c["texels_per_s"] / PAPER_TEXELS_PER_S
                results["cases"][f"{n}x{n}_{name}"] = c
            import shutil

            shutil.rmtree(tmp / f"btf{n}.zarr", ignore_errors=True)
    r = results["cases"]
    results["rows"] = rows
    goals = {"128x128_store_le_2s": ("128x128_store_additive", 2.0), "128x128_array_le_2s": ("128x128_array_additive", 2.0),
             "300x300_store_le_15s": ("300x300_store_additive", 15.0)}
    results["goals_idle_estimate"] = {k: r[c]["idle_estimate_s"] <= v for k, (c, v) in goals.items() if c in r}
    results["goals"] = {k: r[c]["seconds"] <= v for k, (c, v) in goals.items() if c in r}
    if "300x300_store_additive" in r:
        results["goals"]["300x300_peak_rss_le_2GB"] = r["300x300_store_additive"]["peak_rss_mb"] <= 2048.0
    (out_dir / "bench_reconstruct.json").write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(run(pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "bench-results")), indent=2))

"""Factorised BTF of a 300² crop (targets: build ≤ 60 s, peak memory ≤ 3 GB, PSNR ≥ 40 dB linear at the default K).

The dense BTF is fabric38's sparse slices (``btfscan sparse``) reconstructed with the
additive method (fast); the factorisation runs in a fresh subprocess so its peak RSS
is its own. Reports build time (wall, and the CPU seconds of all threads: on a shared machine the wall
time is the CPU time over the cores it got), peak RSS, PSNR against the full BTF and the sizes.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys
import time

SIZE = 300
MATERIAL = "fabric38"

_CHILD = r"""
import json, sys, threading, time
import psutil
from btfscan.io import compress_btf, open_imageset
src, out, k = sys.argv[1], sys.argv[2], int(sys.argv[3])
proc = psutil.Process()
peak, done = [proc.memory_info().rss], threading.Event()
def poll():
    while not done.is_set():
        peak[0] = max(peak[0], proc.memory_info().rss)
        done.wait(0.02)
threading.Thread(target=poll, daemon=True).start()
t, cpu = time.perf_counter(), time.process_time()
p = compress_btf(src, out, components=k, overwrite=True, progress=False)
wall, cpu = time.perf_counter() - t, time.process_time() - cpu
done.set()
f = open_imageset(p)
print(json.dumps({"build_s": round(wall, 2), "cpu_s": round(cpu, 1), "peak_rss_gb": round(peak[0] / 1e9, 3), "components": f.components,
                  "size_mb": round(f.nbytes / 1e6, 2), "psnr_linear_db": round(f.attrs["psnr_linear_db"], 2),
                  "psnr_linear_global_db": round(f.attrs["psnr_linear_global_db"], 2)}))
"""


def _dense(work: pathlib.Path) -> tuple[pathlib.Path, float]:
    from btfscan.reconstruct import reconstruct
    from btfscan.simulate import sparse_slices

    slices, dense = work / f"{MATERIAL}-{SIZE}-slices.zarr", work / f"{MATERIAL}-{SIZE}-btf.zarr"
    t = time.perf_counter()
    if not dense.exists():
        if not slices.exists():
            sparse_slices(MATERIAL, slices, size=SIZE, progress=False)
        reconstruct(slices, dense, method="additive", progress=False)
    return dense, time.perf_counter() - t


def run(out_dir: pathlib.Path) -> dict:
    from btfscan.io import open_imageset
    from btfscan.io import DEFAULT_COMPONENTS

    dense, setup_s = _dense(out_dir)
    ds = open_imageset(dense)
    result: dict = {"material": MATERIAL, "size": SIZE, "dense_float16_gb": round(ds.images.nbytes / 1e9, 3),
                    "setup_s": round(setup_s, 1), "runs": []}
    for k in (DEFAULT_COMPONENTS, 32):
        r = subprocess.run([sys.executable, "-c", _CHILD, str(dense), str(out_dir / f"k{k}.fact.zarr"), str(k)],
                           capture_output=True, text=True, check=True)
        row = json.loads(r.stdout.strip().splitlines()[-1])
        row["ratio"] = round(ds.images.nbytes / 1e6 / row["size_mb"], 1)
        result["runs"].append(row)
    d = result["runs"][0]
    result["targets"] = {"build_s<=60": d["build_s"] <= 60, "peak_rss_gb<=3": d["peak_rss_gb"] <= 3,
                         "psnr_linear_db>=40": d["psnr_linear_db"] >= 40}
    return result

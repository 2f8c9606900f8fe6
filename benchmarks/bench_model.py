"""The ``model`` reconstruction method: speed, memory and quality.

* speed: fit + reconstruct a 300×300 crop (goal: ≤ 8 s on the 2-core machine, must reach ≤ 15 s;
  a per-texel fit is arithmetic, so the row has no measured limit: it reports the CPU milliseconds
  per texel beside the time, which a loaded machine inflates less than the wall time),
  in memory block by block (64×64, each block's outputs written into one reused buffer and
  discarded: the method's own cost) and
  store to store through ``btfscan.reconstruct.reconstruct`` (includes writing the
  6561-image float16 BTF), each in a fresh subprocess that polls its peak RSS.
  The input is realistic: the sparse samples of ``fabric38`` on a 30×30 grid,
  tiled to 300×300, with 1 % multiplicative noise so no two texels are equal.
* quality: linear PSNR (mean over the 6561 outputs of per-image PSNR, peak 1, and the
  global PSNR of the total MSE over all outputs and texels) of
  isotropic / additive / model against the exact reference for the seven
  textured reference materials on a 12×12 crop, the default α (targets:
  model ≥ additive + 3 dB on average, never worse than additive by > 0.5 dB), and the
  same per family of the analytic population (200 texels per family).
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys
import time

import numpy as np

SIZE = 300
TILE = 30

_CHILD = r"""
import json, sys, threading, time
import numpy as np, psutil
mode, src = sys.argv[1], sys.argv[2]
proc = psutil.Process()
peak, done = [proc.memory_info().rss], threading.Event()
def poll():
    while not done.is_set():
        peak[0] = max(peak[0], proc.memory_info().rss)
        done.wait(0.02)
from btfscan.io import open_imageset
from btfscan.reconstruct import prepare, reconstruct
ds = open_imageset(src)
# warm-up: numba compilation (cached on disk after the first run) is not the method's cost
p = prepare("model", slice_directions=ds.directions, slice_index=ds.slice_index, slices=ds.slices)
p.apply(np.asarray(ds.images[:, :2, :2], dtype=np.float32))
threading.Thread(target=poll, daemon=True).start()
c0, t0 = proc.cpu_times(), time.perf_counter()
fit_s = fit_cpu = 0.0
if mode == "array":
    x = np.asarray(ds.images[:], dtype=np.float32)
    n = x.shape[1]
    # one output buffer for every block, as a streaming consumer keeps it (no first touch of a fresh
    # 322 MB array per block)
    buf = np.empty(p.n_targets * 64 * 64 * 3, dtype=np.float32)
    for r0 in range(0, n, 64):
        for c0_ in range(0, n, 64):
            blk = np.ascontiguousarray(x[:, r0:r0 + 64, c0_:c0_ + 64])
            f0, fc0 = time.perf_counter(), proc.cpu_times()
            p.fit(blk)
            fit_s += time.perf_counter() - f0
            fc1 = proc.cpu_times()
            fit_cpu += (fc1.user - fc0.user) + (fc1.system - fc0.system)
            shape = (p.n_targets,) + blk.shape[1:]
            y = p.apply(blk, out=buf[:int(np.prod(shape))].reshape(shape))
            del y
else:
    reconstruct(src, sys.argv[3], method="model", block=64, progress=False, overwrite=True)
dt, c1 = time.perf_counter() - t0, proc.cpu_times()
done.set()
peak[0] = max(peak[0], proc.memory_info().rss)
cpu = (c1.user - c0.user) + (c1.system - c0.system)
print(json.dumps({"seconds": dt, "fit_seconds": fit_s, "fit_cpu_seconds": fit_cpu, "cpu_seconds": cpu,
                  "parallelism": cpu / dt, "peak_rss_mb": peak[0] / 2**20}))
"""


def _input_store(path: pathlib.Path) -> pathlib.Path:
    from btfscan.geometry import DEFAULT_PITCH_MM
    from btfscan.io import create_imageset
    from btfscan.materials import get_material
    from btfscan.studies import material_samples

    tile, dirs, idx, slices, _ = material_samples(get_material("fabric38"), size=TILE, reference=False)
    x = np.tile(tile, (1, SIZE // TILE, SIZE // TILE, 1))
    x *= (1 + 0.01 * np.random.default_rng(0).standard_normal(x.shape)).astype(np.float32)
    np.maximum(x, 0, out=x)
    with create_imageset(path, directions=dirs, height=SIZE, width=SIZE, kind="slices", sampling="slices",
                         dtype="float32", slice_index=idx, slices=slices, pixel_pitch_mm=DEFAULT_PITCH_MM, overwrite=True) as w:
        w.images[:] = x
    return path


def _child(mode: str, src: pathlib.Path, out: pathlib.Path | None = None) -> dict:
    args = [sys.executable, "-c", _CHILD, mode, str(src)] + ([str(out)] if out else [])
    res = subprocess.run(args, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _quality() -> dict:
    from btfscan.studies import compare_materials

    methods = (("isotropic", "isotropic", {}), ("additive", "additive", {}), ("model", "model", {}))
    t0 = time.perf_counter()
    res = compare_materials(size=12, methods=methods)
    table = {m: {k: round(v["psnr_linear_db"], 3) for k, v in rows.items()} for m, rows in res.items()}
    glob = {m: {k: round(v["psnr_linear_global_db"], 3) for k, v in rows.items()} for m, rows in res.items()}
    gain = np.array([table[m]["model"] - table[m]["additive"] for m in table])
    gain_g = np.array([glob[m]["model"] - glob[m]["additive"] for m in glob])
    return {
        "psnr_linear_db": table,
        "psnr_linear_global_db": glob,
        "mean_psnr_linear_global_db": {k: round(float(np.mean([glob[m][k] for m in glob])), 3) for k, _, _ in methods},
        "model_gain_over_additive_global_db": {"mean": round(float(gain_g.mean()), 3),
                                               "worst": round(float(gain_g.min()), 3)},
        "groups": {m: {k: {g: round(v[g], 2) for g in v if g.startswith("psnr_linear_") and g != "psnr_linear_db"}
                       for k, v in rows.items()} for m, rows in res.items()},
        "mean_psnr_linear_db": {k: round(float(np.mean([table[m][k] for m in table])), 3) for k, _, _ in methods},
        "model_gain_over_additive_db": {"mean": round(float(gain.mean()), 3), "worst": round(float(gain.min()), 3)},
        "targets_met": bool(gain.mean() >= 3.0 and gain.min() >= -0.5),
        "seconds": round(time.perf_counter() - t0, 1),
    }


def _population_quality(count_per_kind: int = 200) -> dict:
    """Per family of the analytic population and over all of it: global linear PSNR (of the total MSE)
    and the mean over images, additive and model (targets: model ≥ additive + 3 dB global over all,
    no family worse than additive by > 0.5 dB global)."""
    from btfscan.studies import compare_population

    t0 = time.perf_counter()
    res = compare_population(count_per_kind=count_per_kind)
    table = {f: {lab: {"global": round(v["psnr_linear_global_db"], 3), "mean": round(v["psnr_linear_db"], 3)}
                 for lab, v in rows.items()} for f, rows in res.items()}
    gain = {f: round(t["model"]["global"] - t["additive"]["global"], 3) for f, t in table.items()}
    fam = [g for f, g in gain.items() if f != "all"]
    return {"count_per_kind": count_per_kind, "psnr_linear_db": table, "model_gain_over_additive_global_db": gain,
            "targets_met": bool(gain["all"] >= 3.0 and min(fam) >= -0.5), "seconds": round(time.perf_counter() - t0, 1)}


def run(out_dir: pathlib.Path) -> dict:
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    src = _input_store(out_dir / "model-input-300.zarr")
    texels = SIZE * SIZE
    result: dict = {"texels": texels}
    arr = _child("array", src)
    arr["texels_per_s"] = texels / arr["seconds"]
    arr["fit_texels_per_s"] = texels / max(arr["fit_seconds"], 1e-9)
    result["array_300"] = arr
    dst = out_dir / "model-out-300.zarr"
    store = _child("store", src, dst)
    store["texels_per_s"] = texels / store["seconds"]
    result["store_300"] = store
    arr["cpu_ms_per_texel"] = round(1000.0 * arr["cpu_seconds"] / texels, 4)
    store["cpu_ms_per_texel"] = round(1000.0 * store["cpu_seconds"] / texels, 4)
    from benchmarks.limits import Measurement, row

    result["rows"] = [row(f"reconstruct --method model {SIZE}² fit + reconstruct in memory",
                          work=Measurement(arr["seconds"], arr["cpu_seconds"], arr["peak_rss_mb"],
                                           {"cpu_ms_per_texel": arr["cpu_ms_per_texel"],
                                            "fit_seconds": round(arr["fit_seconds"], 3),
                                            "fit_cpu_seconds": round(arr["fit_cpu_seconds"], 3),
                                            "parallelism": round(arr["parallelism"], 2)}),
                          goal_s=8.0, must_s=15.0,
                          note=f"no limit (per-texel arithmetic): {arr['cpu_ms_per_texel']:.3f} CPU-ms per texel")]
    import shutil

    shutil.rmtree(dst, ignore_errors=True)
    shutil.rmtree(src, ignore_errors=True)
    result["quality_12px_default_alpha"] = _quality()
    result["quality_population"] = _population_quality()
    (out_dir / "bench_model.json").write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    print(json.dumps(run(pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "bench-results/work-model")), indent=2))

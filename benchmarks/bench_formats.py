"""Interchange formats: Bonn UBO2014 export and import of a 128² BTF (targets: export ≤ 20 s, import ≤ 10 s,
btf-extractor reads the same values within the factorisation's stated error).

The BTF is fabric38's sparse slices reconstructed with the additive method (as in bench_compress).
Export and import run in this process with a peak-RSS poller; btf-extractor (``make ubo-venv``) then
reads the export at every one of the 6561 direction pairs at a few texels, and its values are compared
with the store's and with the error the file states.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import threading
import time

import numpy as np

SIZE = 128
MATERIAL = "fabric38"
ROOT = pathlib.Path(__file__).resolve().parents[1]
UBO_PYTHON = ROOT / ".venv-ubo" / "bin" / "python"
READER = ROOT / "tests" / "helpers" / "btf_extractor_read.py"
TEXELS = [(0, 0), (17, 100), (64, 64), (127, 3), (90, 127)]


class _PeakRss:
    def __enter__(self):
        import psutil

        self.proc, self.peak, self.done = psutil.Process(), 0, threading.Event()

        def poll():
            while not self.done.is_set():
                self.peak = max(self.peak, self.proc.memory_info().rss)
                self.done.wait(0.02)

        self.thread = threading.Thread(target=poll, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.done.set()
        self.thread.join()


def _dense(work: pathlib.Path) -> pathlib.Path:
    from btfscan.reconstruct import reconstruct
    from btfscan.simulate import sparse_slices

    slices, dense = work / f"{MATERIAL}-{SIZE}-slices.zarr", work / f"{MATERIAL}-{SIZE}-btf.zarr"
    if not dense.exists():
        if not slices.exists():
            sparse_slices(MATERIAL, slices, size=SIZE, progress=False)
        reconstruct(slices, dense, method="additive", progress=False)
    return dense


def run(out_dir: pathlib.Path) -> dict:
    from btfscan.io import export_ubo2014, import_ubo2014, open_imageset, read_ubo2014

    dense = _dense(out_dir)
    ds = open_imageset(dense)
    btf, back = out_dir / "export.btf", out_dir / "import.zarr"
    with _PeakRss() as m_exp:
        t, c = time.perf_counter(), time.process_time()
        export_ubo2014(dense, btf, overwrite=True, progress=False)
        export_s, export_cpu = time.perf_counter() - t, time.process_time() - c
    with _PeakRss() as m_imp:
        t, c = time.perf_counter(), time.process_time()
        import_ubo2014(btf, back, overwrite=True, progress=False)
        import_s, import_cpu = time.perf_counter() - t, time.process_time() - c
    attrs = read_ubo2014(btf).attributes
    result = {
        "btf": f"{MATERIAL} {SIZE}x{SIZE} (sparse slices + additive reconstruction)",
        "ubo2014_export_s": round(export_s, 2), "ubo2014_export_peak_rss_gb": round(m_exp.peak / 1e9, 3),
        "ubo2014_import_s": round(import_s, 2), "ubo2014_import_peak_rss_gb": round(m_imp.peak / 1e9, 3),
        # CPU seconds of all threads: on a shared machine the wall time mostly measures the others' load
        "ubo2014_export_cpu_s": round(export_cpu, 2), "ubo2014_import_cpu_s": round(import_cpu, 2),
        "load_average_1min": round(os.getloadavg()[0], 1),
        "targets_s": {"export": 20, "import": 10},
        "file_mb": round(btf.stat().st_size / 1e6, 2),
        "dense_float16_mb": round(6561 * SIZE * SIZE * 3 * 2 / 1e6, 1),
        "components": attrs["components"],
        "stated_rms_error": attrs["rms_error"], "stated_max_abs_error": attrs["max_abs_error"],
        "stated_psnr_linear_db": round(attrs["psnr_linear_db"], 2),
        "cpus": os.cpu_count(),
    }
    if not UBO_PYTHON.exists():
        result["btf_extractor"] = f"not run: {UBO_PYTHON} missing (make ubo-venv)"
        return result
    np.save(out_dir / "dirs.npy", ds.directions)
    job = {"path": str(btf), "directions": str(out_dir / "dirs.npy"), "texels": TEXELS,
           "out": str(out_dir / "ext.npy")}
    (out_dir / "jobs.json").write_text(json.dumps([job]))
    t = time.perf_counter()
    r = subprocess.run([str(UBO_PYTHON), str(READER), str(out_dir / "jobs.json")], capture_output=True, text=True)
    if r.returncode:
        raise RuntimeError(r.stderr[-2000:])
    ext = np.load(out_dir / "ext.npy").astype(np.float64)
    rows, cols = np.array(TEXELS).T
    truth = np.stack([np.asarray(ds.images[:, r, c, :], np.float64) for r, c in TEXELS], axis=1)  # (N, T, 3)
    ours = read_ubo2014(btf).images(slice(None))[:, rows, cols, :]
    err = np.abs(ext - truth)
    result["btf_extractor"] = {
        "read_s": round(time.perf_counter() - t, 2),
        "directions": int(ext.shape[0]), "texels": len(TEXELS),
        "max_abs_vs_store": float(err.max()), "rms_vs_store": float(np.sqrt(np.mean(err ** 2))),
        "within_stated_max_abs_error": bool(err.max() <= attrs["max_abs_error"] * (1 + 1e-4) + 1e-6),
        "max_abs_vs_btfscan_decoder": float(np.max(np.abs(ext - ours))),
    }
    return result

"""Benchmark of the virtual gantry: a full default capture and the 6-s capture.

Goals: full default capture (8 × 900 frames at 1280×720) in ≤ 90 s (must reach ≤ 120 s) with
peak memory ≤ 4 GB; ``--seconds-per-slice 6`` in ≤ 40 s. Beside the full capture, in the same run,
its limit (``benchmarks/limits.py``): M-JPEG encoding of the same number of frames at the same size
and quality, re-encoding the capture's own videos' frames (encode only), and the ratio of the two. The dense 300² reference BTF of truth/ is not part of
the timed capture (truth_size=0 here; per-frame truth is written): it is the materials package's
``write_reference`` and is timed by its own benchmark.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

import psutil

MATERIAL = os.environ.get("BTFSCAN_BENCH_MATERIAL", "fabric38")


class _PeakRSS:
    """Polls the resident memory of this process and its children (the render workers)."""

    def __init__(self, interval: float = 0.2):
        self.interval = interval
        self.peak = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        me = psutil.Process()
        while not self._stop.is_set():
            try:
                rss = me.memory_info().rss + sum(c.memory_info().rss for c in me.children(recursive=True))
            except psutil.Error:
                rss = 0
            self.peak = max(self.peak, rss)
            time.sleep(self.interval)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def _cpu() -> float:
    """CPU seconds of this process and its reaped children (the render workers)."""
    t = psutil.Process().cpu_times()
    return t.user + t.system + t.children_user + t.children_system


def _one(seconds: float, work: Path, *, limit: bool = False) -> dict:
    from btfscan.simulate import GantrySettings, simulate

    s = GantrySettings(seconds_per_slice=seconds, truth_size=0)
    out = work / f"capture_{seconds:g}s"
    t0, c0 = time.perf_counter(), _cpu()
    with _PeakRSS() as mem:
        simulate(MATERIAL, out, settings=s, progress=False)
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    from btfscan.simulate import build_scene, make_rig

    frames = sum(sl.n_frames for sl in build_scene(s, make_rig(s)).slices)  # ≥ 8 × seconds × fps: full turns
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    res = {"seconds_per_slice": seconds, "frames": frames, "wall_s": round(wall, 2),
           "frames_per_s": round(frames / wall, 2), "peak_rss_gb": round(mem.peak / 1e9, 3),
           "capture_mb": round(size / 1e6, 1), "cpu_s": round(cpu, 2)}
    if limit:
        from benchmarks.limits import Measurement, encode_frames, row

        videos = sorted(p for p in out.rglob("*") if p.suffix in (".avi", ".mp4", ".mov", ".mts"))
        W, H = s.resolution
        lim = encode_frames(frames, work, width=W, height=H, fps=s.fps, qscale=s.jpeg_qscale,
                            videos=max(1, len(videos)), sources=videos or None)
        res["limit_encode_s"] = round(lim.seconds, 2)
        res["row"] = row(f"simulate, full capture ({frames} frames {W}×{H})",
                         work=Measurement(wall, cpu, mem.peak / 2**20), limit=lim,
                         limit_name=f"M-JPEG encode of {frames} frames", goal_s=90.0, must_s=120.0)
    shutil.rmtree(out, ignore_errors=True)
    return res


def run(out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir) as tmp:
        small = _one(6.0, Path(tmp))
        full = _one(30.0, Path(tmp), limit=True)
    res = {
        "benchmark": "simulate",
        "material": MATERIAL,
        "cpu_count": os.cpu_count(),
        "load_avg_1min_at_end": os.getloadavg()[0],
        "capture_6s": {**small, "goal_wall_s": 40},
        "capture_default": {**{k: v for k, v in full.items() if k != "row"}, "goal_wall_s": 90,
                            "must_wall_s": 120, "goal_peak_rss_gb": 4.0},
        "rows": [full["row"]],
    }
    (out_dir / "bench_simulate.json").write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":  # pragma: no cover
    import sys

    print(json.dumps(run(Path(sys.argv[1] if len(sys.argv) > 1 else "bench-results")), indent=2))

"""Benchmark of the virtual gantry: a full default capture and the 6-s capture.

Goals: full default capture (8 × 900 frames at 1280×720) in ≤ 4 min with peak memory
≤ 4 GB; ``--seconds-per-slice 6`` in ≤ 40 s. The dense 300² reference BTF of truth/ is not part of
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


def _one(seconds: float, work: Path) -> dict:
    from btfscan.simulate import GantrySettings, simulate

    s = GantrySettings(seconds_per_slice=seconds, truth_size=0)
    out = work / f"capture_{seconds:g}s"
    t0 = time.perf_counter()
    with _PeakRSS() as mem:
        simulate(MATERIAL, out, settings=s, progress=False)
    wall = time.perf_counter() - t0
    from btfscan.simulate import build_scene, make_rig

    frames = sum(sl.n_frames for sl in build_scene(s, make_rig(s)).slices)  # ≥ 8 × seconds × fps: full turns
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    shutil.rmtree(out, ignore_errors=True)
    return {"seconds_per_slice": seconds, "frames": frames, "wall_s": round(wall, 2),
            "frames_per_s": round(frames / wall, 2), "peak_rss_gb": round(mem.peak / 1e9, 3),
            "capture_mb": round(size / 1e6, 1)}


def run(out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir) as tmp:
        small = _one(6.0, Path(tmp))
        full = _one(30.0, Path(tmp))
    res = {
        "benchmark": "simulate",
        "material": MATERIAL,
        "cpu_count": os.cpu_count(),
        "load_avg_1min_at_end": os.getloadavg()[0],
        "capture_6s": {**small, "goal_wall_s": 40},
        "capture_default": {**full, "goal_wall_s": 240, "goal_peak_rss_gb": 4.0},
    }
    (out_dir / "bench_simulate.json").write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":  # pragma: no cover
    import sys

    print(json.dumps(run(Path(sys.argv[1] if len(sys.argv) > 1 else "bench-results")), indent=2))

"""Benchmark of ``btfscan process``: a full-length capture (8 × 900 frames, 1280×720) processed,
time per stage and peak memory (goal: ≤ 90 s on 2 cores, ≤ 3 GB).

The capture comes from the virtual gantry (``btfscan simulate``) when it is available, else
from the process stage's own small renderer (``tests/helpers/synth.py``; the frames are
rendered at 72 poses per turn and repeated to 900 frames). It is made once under
``out_dir/capture`` and reused. ``BTFSCAN_BENCH_PROCESS_SECONDS`` (default 30) shortens the slices.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path


def _make_capture(root: Path, seconds: float) -> str:
    if (root / "rig.toml").exists():
        return "cached"
    try:
        from btfscan.simulate import GantrySettings, simulate

        simulate("fabric38", root, settings=GantrySettings(seconds_per_slice=seconds, fps=30.0,
                                                           resolution=(1280, 720), truth_size=16, workers=2),
                 progress=False)
        return "btfscan simulate fabric38"
    except ImportError:
        pass
    from tests.helpers.synth import write_synthetic_capture

    write_synthetic_capture(root, width=1280, height=720, focal_px=3200.0, frames_per_slice=int(seconds * 30),
                            crop_px=300)
    return "tests.helpers.synth"


def run(out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seconds = float(os.environ.get("BTFSCAN_BENCH_PROCESS_SECONDS", "30"))
    cap = out_dir / f"process-capture-{seconds:g}s"
    t0 = time.perf_counter()
    source = _make_capture(cap, seconds)
    t_make = time.perf_counter() - t0
    out = out_dir / "process-slices.zarr"
    for p in (out, Path(str(out) + ".work")):
        if p.exists():
            shutil.rmtree(p)
    # run in a child process so that its peak memory is measured alone
    code = (
        "import json, resource, sys, time\n"
        "from btfscan.process import process_capture\n"
        "from btfscan.io import open_imageset\n"
        "t = time.perf_counter()\n"
        f"p = process_capture({str(cap)!r}, {str(out)!r}, progress=False, overwrite=True)\n"
        "wall = time.perf_counter() - t\n"
        "ds = open_imageset(p)\n"
        "print(json.dumps({'wall_s': wall, 'stage_times_s': ds.provenance['stage_times_s'],\n"
        "  'peak_rss_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,\n"
        "  'images': ds.n_images, 'plane': ds.provenance['plane']['plane'],\n"
        "  'delta_e2000_mean': ds.provenance['delta_e2000_mean']}))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"process failed: {r.stderr[-2000:]}")
    res = json.loads(r.stdout.strip().splitlines()[-1])
    # a second run: everything comes from the stage cache
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    res["cached_rerun_s"] = time.perf_counter() - t
    result = {
        "benchmark": "process",
        "capture_source": source,
        "capture_seconds_per_slice": seconds,
        "capture_make_s": t_make,
        **res,
        "goal": {"wall_s": 90.0, "peak_rss_mb": 3072.0},
        "meets_goal": bool(res["wall_s"] <= 90.0 and res["peak_rss_mb"] <= 3072.0),
        "cpu_count": os.cpu_count(),
    }
    (out_dir / "bench_process.json").write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(run(Path(sys.argv[1] if len(sys.argv) > 1 else "bench-results")), indent=1))

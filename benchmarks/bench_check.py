"""Benchmark of ``btfscan check``: a full-length capture (8 × 900 frames, 1280×720 M-JPEG) checked,
beside the limit of decoding its eight videos once (goal: ≤ 0.25× that decode, and ≤ 10 s).

The capture is the process benchmark's (``work-process/``; made here when that benchmark has not
made it yet), ``BTFSCAN_BENCH_PROCESS_SECONDS`` (default 30) seconds a slice.
The check runs as ``btfscan check`` in a child process (its own start-up and peak memory included;
``check_s`` is the check's own time, without the interpreter's start and the imports).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from benchmarks.limits import decode_videos, measure_command, row


def _capture(out_dir: Path, seconds: float) -> Path:
    """The process benchmark's capture (``work-process/process-capture-<s>s``), made here with its
    settings when that benchmark has not run yet (``make bench`` runs this one first), so that the
    two benchmarks share one simulation."""
    cap = out_dir.parent / "work-process" / f"process-capture-{seconds:g}s"
    if not (cap / "rig.toml").exists():
        from btfscan.simulate import GantrySettings, simulate

        simulate("fabric38", cap, settings=GantrySettings(seconds_per_slice=seconds, fps=30.0, resolution=(1280, 720),
                                                          truth_size=16, workers=2), progress=False)
    return cap


def run(out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seconds = float(os.environ.get("BTFSCAN_BENCH_PROCESS_SECONDS", "30"))
    cap = _capture(out_dir, seconds)
    report = out_dir / "check.json"
    work = measure_command([sys.executable, "-m", "btfscan", "check", str(cap), "--quiet", "--force",
                            "--json", str(report)], repeat=2)
    result = json.loads(report.read_text())
    from btfscan.io import load_capture

    limit = decode_videos(load_capture(cap).videos, processes=2)
    frames = sum(v["frames"] for v in result["videos"])
    return {
        "capture": str(cap), "ok": result["ok"], "frames": frames, "check_s": result["seconds"],
        "load_average": [round(v, 2) for v in os.getloadavg()],
        "rows": [row(f"btfscan check, {frames} frames of 8 videos", work=work, limit=limit,
                     limit_name="decode every frame once", goal_ratio=0.25, goal_s=10.0, must_s=30.0)],
    }

"""Benchmark of ``btfscan process``: a full-length capture (8 × 900 frames, 1280×720) processed,
time per stage and peak memory, beside its limit measured in the same run: every frame of the
same videos decoded once at full size (PyAV, two processes; ``benchmarks/limits.py``). The CPU
time includes the register stage's worker processes; their peak memory (the larger worker's) is
``peak_rss_workers_mb``, beside the main process's ``peak_rss_mb``.

Two captures of fabric38 from the virtual gantry: M-JPEG in AVI (the paper's camera) and H.264 in
MP4 (limited range, a key frame a second: what most cameras write). Each is made once under
``out_dir`` and reused. Targets: ≤ 45 s must, ≤ 3× the decode (≈ 25 s) goal, for both.
``BTFSCAN_BENCH_PROCESS_SECONDS`` (default 30) shortens the slices; ``BTFSCAN_BENCH_PROCESS_CODECS``
(default ``mjpeg,h264``) picks the captures; ``BTFSCAN_BENCH_PROCESS_DECODE_PROFILE=1`` also times
the inter-frame videos' decode without the RGB conversion, and without the decoder's threads.
Each run records how often the most decoded frame was decoded (the scan, the later stages, and
both together: 1 when every frame is decoded once).

The small covering set of codecs, containers and ranges (hevc/mov/full, mjpeg/avi/limited,
h264/mts/full, h264/mov/limited) is processed too at 4 s a slice, 480×270, and checked against the
simulator's truth (``BTFSCAN_BENCH_PROCESS_FORMATS=0`` skips it).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.limits import Measurement, decode_videos, row

CONTAINER = {"mjpeg": "avi", "h264": "mp4"}
FORMATS = [("hevc", "mov", "full"), ("mjpeg", "avi", "limited"), ("h264", "mts", "full"), ("h264", "mov", "limited")]


def _make_capture(root: Path, seconds: float, *, codec: str = "mjpeg", container: str = "avi", rng: str = "auto",
                  size=(1280, 720), fps: float = 30.0, truth_size: int = 16, seed: int = 0) -> str:
    if (root / "rig.toml").exists():
        return "cached"
    from btfscan.simulate import GantrySettings, simulate

    simulate("fabric38", root, settings=GantrySettings(seconds_per_slice=seconds, fps=fps, resolution=size,
                                                       truth_size=truth_size, workers=2, codec=codec,
                                                       container=container, video_range=rng, seed=seed),
             progress=False)
    return f"btfscan simulate fabric38 --codec {codec} --container {container} --range {rng}"


CODE = (
    "import json, resource, sys, time\n"
    "from btfscan.process import count_decodes, process_capture, ProcessSettings\n"
    "from btfscan.io import open_imageset\n"
    "cap, out, small = sys.argv[1], sys.argv[2], sys.argv[3] == '1'\n"
    "s = ProcessSettings(plane_frames_per_slice=4, plane_fit_size=48) if small else ProcessSettings()\n"
    "t = time.perf_counter()\n"
    "with count_decodes() as dc:\n"
    "    p = process_capture(cap, out, progress=False, overwrite=True, settings=s)\n"
    "wall = time.perf_counter() - t\n"
    "ds = open_imageset(p)\n"
    "ru, rc = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)\n"
    "both = {}\n"
    "for (n, k), d in dc.counts.items():\n"
    "    if k in ('scan', 'full'):\n"
    "        for f, v in d.items():\n"
    "            both[n, f] = both.get((n, f), 0) + v\n"
    "print(json.dumps({'wall_s': wall, 'cpu_s': ru.ru_utime + ru.ru_stime + rc.ru_utime + rc.ru_stime,\n"
    "  'peak_rss_workers_mb': rc.ru_maxrss / 1024,\n"
    "  'stage_times_s': ds.provenance['stage_times_s'],\n"
    "  'peak_rss_mb': ru.ru_maxrss / 1024, 'images': ds.n_images, 'plane': ds.provenance['plane']['plane'],\n"
    "  'delta_e2000_mean': ds.provenance['delta_e2000_mean'],\n"
    "  'decodes': {k: dc.total(k) for k in ('scan', 'full', 'info')},\n"
    "  'most_decodes_of_a_frame': {k: max([max(d.values()) for (n, kk), d in dc.counts.items() if kk == k] or [0])\n"
    "                              for k in ('scan', 'full')},\n"
    "  'most_decodes_of_a_frame_in_the_run': max(both.values() or [0])}))\n"
)


def _process(cap: Path, out: Path, *, small: bool = False) -> dict:
    for p in (out, Path(str(out) + ".work")):
        if p.exists():
            shutil.rmtree(p)
    # in a child process so that its peak memory is measured alone
    r = subprocess.run([sys.executable, "-c", CODE, str(cap), str(out), "1" if small else "0"], capture_output=True,
                       text=True)
    if r.returncode != 0:
        raise RuntimeError(f"process failed: {r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def run(out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seconds = float(os.environ.get("BTFSCAN_BENCH_PROCESS_SECONDS", "30"))
    codecs = [c for c in os.environ.get("BTFSCAN_BENCH_PROCESS_CODECS", "mjpeg,h264").split(",") if c]
    result: dict = {"benchmark": "process", "capture_seconds_per_slice": seconds, "cpu_count": os.cpu_count(),
                    "load_average_at_start": [round(v, 2) for v in os.getloadavg()], "captures": {}, "rows": []}
    for codec in codecs:
        box = CONTAINER[codec]
        cap = out_dir / f"process-capture-{codec}-{seconds:g}s"
        t0 = time.perf_counter()
        source = _make_capture(cap, seconds, codec=codec, container=box)
        t_make = time.perf_counter() - t0
        videos = sorted((cap / "videos").iterdir())
        limit = decode_videos(videos, processes=2)  # the same videos decoded once, in this run
        profile = {}
        if codec != "mjpeg" and os.environ.get("BTFSCAN_BENCH_PROCESS_DECODE_PROFILE", "0") == "1":
            # where the decode's time goes: the decoder alone, and without its frame threads
            profile = {"decode_only_no_rgb": decode_videos(videos, processes=2, rgb=False).to_dict(),
                       "decode_only_no_rgb_no_threads": decode_videos(videos, processes=2, rgb=False,
                                                                      threads=False).to_dict()}
        res = _process(cap, out_dir / f"process-slices-{codec}.zarr")
        work = Measurement(res["wall_s"], res.get("cpu_s"), res["peak_rss_mb"])
        t = time.perf_counter()  # a second run: everything comes from the stage cache
        subprocess.run([sys.executable, "-c", CODE, str(cap), str(out_dir / f"process-slices-{codec}.zarr"), "0"],
                       capture_output=True, text=True, check=True)
        res["cached_rerun_s"] = time.perf_counter() - t
        result["captures"][codec] = {"source": source, "make_s": t_make, "container": box,
                                     "decode_only": limit.to_dict(), "ratio_to_decode": work.seconds / limit.seconds,
                                     **profile, **res}
        result["rows"].append(row(f"process, {len(videos)} × {seconds:g} s 720p, {codec}/{box}", work=work,
                                  limit=limit, limit_name="decode all frames once (PyAV, 2 processes)",
                                  goal_ratio=3.0, must_s=45.0 * seconds / 30.0))
    if os.environ.get("BTFSCAN_BENCH_PROCESS_FORMATS", "1") != "0":
        from btfscan.studies import process_accuracy

        acc = {}
        for codec, box, rng in FORMATS:
            cap = out_dir / f"formats-{codec}-{box}-{rng}"
            _make_capture(cap, 4.0, codec=codec, container=box, rng=rng, size=(480, 270), fps=15.0, truth_size=8,
                          seed=5)
            out = out_dir / f"formats-{codec}-{box}-{rng}.zarr"
            res = _process(cap, out, small=True)
            r = process_accuracy(cap, out)
            keys = ("theta_v_rms_deg", "phi_v_rms_deg", "corner_rms_px", "exposure_residual_pct", "delta_e2000_mean",
                    "height_error_mm")
            acc[f"{codec}/{box}/{rng}"] = {"wall_s": res["wall_s"], **{k: r[k] for k in keys}}
            acc[f"{codec}/{box}/{rng}"]["within_targets"] = bool(
                r["theta_v_rms_deg"] < 0.5 and r["phi_v_rms_deg"] < 0.5 and r["corner_rms_px"] < 0.5
                and r["exposure_residual_pct"] < 2.0 and r["delta_e2000_mean"] < 2.0 and r["height_error_mm"] < 0.1)
        result["formats"] = acc
    result["load_average_at_end"] = [round(v, 2) for v in os.getloadavg()]
    (out_dir / "bench_process.json").write_text(json.dumps(result, indent=1, default=float))
    return result


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(run(Path(sys.argv[1] if len(sys.argv) > 1 else "bench-results")), indent=1, default=float))

"""The realism study's server (``btfscan study serve``, docs/study.md): how fast an answer is stored and acknowledged.

Serves a 16-trial study (8-pixel stimuli: the renderer is not what is measured) in a background
thread and posts every answer of 16 participants one after the other over HTTP (urllib), then a
burst of 64 participants at once (threads, each registering and answering one trial). The limit, in
the same run and on the same disk, is the bare work every answer needs: one INSERT and COMMIT in an
SQLite database in WAL mode with ``synchronous=FULL`` (fsync per commit). Reported: acknowledged
answers per second, the median and 99th-percentile latency, the burst's wall time and its failures
(must be 0), and the per-answer ratio to the bare commit.
"""

from __future__ import annotations

import json
import sqlite3
import statistics
import threading
import time
import urllib.request
from pathlib import Path

PARTICIPANTS = 16
BURST = 64
TRIALS = 16


def _post(url: str, body: dict) -> int:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), headers={"content-type": "application/json"})
    with urllib.request.urlopen(req, timeout=60) as r:
        r.read()
        return r.status


def _bare_commits(path: Path, n: int) -> float:
    """Seconds for ``n`` single-row INSERT + COMMIT transactions, WAL and synchronous=FULL."""
    path.unlink(missing_ok=True)
    con = sqlite3.connect(path, isolation_level=None)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("PRAGMA synchronous=FULL")
    con.execute("CREATE TABLE a (p TEXT, t TEXT, c TEXT, PRIMARY KEY (p, t))")
    t0 = time.perf_counter()
    for i in range(n):
        con.execute("BEGIN IMMEDIATE")
        con.execute("INSERT INTO a VALUES (?, ?, 'left')", (f"p{i}", "t"))
        con.execute("COMMIT")
    s = time.perf_counter() - t0
    con.close()
    return s


def run(out_dir: Path) -> dict:
    import numpy as np

    from benchmarks.limits import Measurement, row
    from btfscan.geometry import btf_directions
    from btfscan.io import write_imageset
    from btfscan.render import DirectionalLight, Scene
    from btfscan.web import create_study, load_study, running, study_app

    d = btf_directions()
    cos = np.cos(np.radians(d[:, 0])).astype(np.float32)[:, None, None, None]
    ref = write_imageset(out_dir / "ref.zarr", np.broadcast_to(cos * 0.5, (6561, 2, 2, 3)).copy(), d, kind="btf",
                         sampling="utia81", pixel_pitch_mm=1.0, overwrite=True)
    test = write_imageset(out_dir / "test.zarr", np.broadcast_to(cos * 0.4, (6561, 2, 2, 3)).copy(), d, kind="btf",
                          sampling="utia81", pixel_pitch_mm=1.0, overwrite=True)
    scenes = []
    for k in range(TRIALS // 2):
        f = out_dir / f"scene{k}.json"
        f.write_text(json.dumps({"shape": "sphere", "width": 8, "height": 8,
                                 "light": {"type": "directional", "azimuth_deg": 20.0 * k, "elevation_deg": 50}}))
        scenes.append(f)
    study = load_study(create_study([(ref, test, "a"), (ref, test, "b")], out_dir / "study", scenes=scenes, size=8,
                                    overwrite=True))
    for f in out_dir.glob("study/answers.sqlite*"):
        f.unlink()
    n_seq = PARTICIPANTS * len(study.trials)
    bare = _bare_commits(out_dir / "bare.sqlite", n_seq)

    lat: list[float] = []
    with running(study_app(study)) as url:
        t0 = time.perf_counter()
        for i in range(PARTICIPANTS):
            p = f"s{i:02d}"
            req = urllib.request.Request(url + "api/participants", data=json.dumps({"participant": p}).encode(),
                                         headers={"content-type": "application/json"})
            plan = json.loads(urllib.request.urlopen(req, timeout=60).read())
            for t in plan["trials"]:
                a = time.perf_counter()
                assert _post(url + "api/answers", {"participant": p, "trial": t["trial"], "choice": "left"}) == 200
                lat.append(time.perf_counter() - a)
        seq_s = time.perf_counter() - t0

        failures: list[object] = []
        barrier = threading.Barrier(BURST)

        def one(i: int) -> None:
            try:
                barrier.wait(60)
                p = f"b{i:02d}"
                req = urllib.request.Request(url + "api/participants", data=json.dumps({"participant": p}).encode(),
                                             headers={"content-type": "application/json"})
                plan = json.loads(urllib.request.urlopen(req, timeout=60).read())
                if _post(url + "api/answers", {"participant": p, "trial": plan["trials"][0]["trial"],
                                               "choice": "right"}) != 200:
                    failures.append(i)
            except Exception as exc:  # noqa: BLE001 - counted
                failures.append(repr(exc))

        threads = [threading.Thread(target=one, args=(i,)) for i in range(BURST)]
        b0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        burst_s = time.perf_counter() - b0
    con = sqlite3.connect(study.answers_path)
    stored = con.execute("SELECT count(*) FROM answers").fetchone()[0]
    con.close()
    lat_ms = sorted(x * 1000 for x in lat)
    per_answer = Measurement(seconds=sum(lat) / len(lat))
    per_commit = Measurement(seconds=bare / n_seq)
    return {
        "answers_sequential": n_seq,
        "answers_per_s": round(n_seq / seq_s, 1),
        "latency_ms_median": round(statistics.median(lat_ms), 2),
        "latency_ms_p99": round(lat_ms[int(0.99 * (len(lat_ms) - 1))], 2),
        "bare_commit_ms": round(1000 * bare / n_seq, 3),
        "burst_requests": 2 * BURST,
        "burst_wall_s": round(burst_s, 3),
        "burst_failures": len(failures),
        "answers_stored": stored,
        "answers_expected": n_seq + BURST,
        "rows": [row("study: one answer posted, committed (WAL, fsync) and acknowledged over HTTP", work=per_answer,
                     limit=per_commit, limit_name="bare SQLite INSERT+COMMIT (WAL, synchronous=FULL)",
                     goal_s=0.05, must_s=0.25,
                     note=f"burst of {BURST} participants at once: {len(failures)} failures")],
    }

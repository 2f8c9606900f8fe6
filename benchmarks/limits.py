"""Each benchmark row beside its limit, measured in the same run.

A shared machine's load inflates every timing; a figure divided by the cost of the same
unavoidable work measured a moment earlier (decoding the same videos once, writing the same
number of bytes once to the same disk, encoding the same frames once, starting a bare
interpreter) is what a noisy machine can neither flatter nor hide.

How a benchmark uses it (``run(out_dir)`` returns a dict; ``benchmarks/run.py`` collects the
``"rows"`` list of every result into ``summary.json`` and prints one table of all of them)::

    from benchmarks.limits import measure, measure_command, plain_write, row

    limit = plain_write(nbytes, out_dir)                      # the limit, in this run
    work = measure_command([sys.executable, "-c", CODE])      # the work, in a child (its own peak RSS)
    result["rows"] = [row("reconstruct 300² store to store", work=work, limit=limit,
                          goal_ratio=1.2, must_ratio=1.5)]

* :func:`measure` times a callable in this process (wall, CPU, peak RSS of this process and its
  children, polled); :func:`measure_command` times a command in a child process (best of
  ``repeat``), with the child tree's peak RSS. A child can also time itself and print JSON: build a
  :class:`Measurement` from it (``Measurement(seconds=..., cpu_seconds=..., peak_rss_mb=...)``).
* limits: :func:`plain_write` (``np.tofile`` + ``fsync`` of the same bytes in the same folder),
  :func:`decode_videos` (every frame of the videos decoded once at full size, PyAV, ``processes``
  workers), :func:`encode_frames` (M-JPEG encoding of the same number of frames at the same size,
  the simulator's codec settings), :func:`interpreter_start` (``python -c pass``).
* :func:`row` makes one table row: work and limit seconds, their ratio, the goal and the "must
  reach" (each a ratio to the limit, ``goal_ratio``/``must_ratio``, or seconds, ``goal_s``/``must_s``)
  and whether each holds; :func:`format_rows` prints rows as a table.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import psutil


@dataclasses.dataclass
class Measurement:
    """Wall seconds, CPU seconds (user + system, children included when known) and peak RSS (MiB)."""

    seconds: float
    cpu_seconds: float | None = None
    peak_rss_mb: float | None = None
    extra: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        d = {"seconds": round(self.seconds, 4)}
        if self.cpu_seconds is not None:
            d["cpu_seconds"] = round(self.cpu_seconds, 3)
        if self.peak_rss_mb is not None:
            d["peak_rss_mb"] = round(self.peak_rss_mb, 1)
        d.update(self.extra)
        return d


class PeakRSS:
    """Polls the resident memory of a process and its children; ``.peak_mb`` after the block."""

    def __init__(self, pid: int | None = None, *, interval: float = 0.02):
        self.proc = psutil.Process(pid)
        self.interval = interval
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def sample(self) -> None:
        try:
            rss = self.proc.memory_info().rss
            for c in self.proc.children(recursive=True):
                try:
                    rss += c.memory_info().rss
                except psutil.Error:
                    pass
        except psutil.Error:
            return
        self.peak = max(self.peak, rss)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.interval)

    def __enter__(self) -> PeakRSS:
        self.sample()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    @property
    def peak_mb(self) -> float:
        return self.peak / 2**20


def _cpu(proc: psutil.Process) -> float:
    t = proc.cpu_times()
    return t.user + t.system + getattr(t, "children_user", 0.0) + getattr(t, "children_system", 0.0)


def measure(fn: Callable[..., Any], *args, repeat: int = 1, **kwargs) -> tuple[Any, Measurement]:
    """Run ``fn(*args, **kwargs)`` ``repeat`` times in this process; (last result, best Measurement).

    Peak RSS is this process's (and its children's) over the runs, a resident baseline included.
    """
    proc = psutil.Process()
    best: Measurement | None = None
    result = None
    with PeakRSS() as mem:
        for _ in range(max(1, repeat)):
            c0, t0 = _cpu(proc), time.perf_counter()
            result = fn(*args, **kwargs)
            m = Measurement(time.perf_counter() - t0, _cpu(proc) - c0)
            if best is None or m.seconds < best.seconds:
                best = m
    best.peak_rss_mb = mem.peak_mb
    return result, best


def measure_command(argv: Sequence[str], *, repeat: int = 1, env: dict | None = None,
                    cwd: str | os.PathLike | None = None, json_stdout: bool = False) -> Measurement:
    """Run a command ``repeat`` times; the best wall time, with its CPU time and the child tree's peak RSS.

    ``json_stdout``: the command prints a JSON object on its last stdout line; it goes to ``extra``.
    A failing command raises ``RuntimeError`` with the end of its stderr.
    """
    best: Measurement | None = None
    for _ in range(max(1, repeat)):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        p = psutil.Popen(list(argv), stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=cwd)
        mem = PeakRSS(p.pid, interval=0.01)
        with mem:
            out, err = p.communicate()
        dt = time.perf_counter() - t0
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(map(str, argv))[:200]} failed ({p.returncode}): "
                               f"{err.decode(errors='replace')[-2000:]}")
        # the child is reaped: its CPU time (and its children's) is in our RUSAGE_CHILDREN totals
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
        extra = json.loads(out.decode().strip().splitlines()[-1]) if json_stdout else {}
        m = Measurement(dt, cpu, mem.peak_mb, extra)
        if best is None or m.seconds < best.seconds:
            best = m
    return best


# --------------------------------------------------------------------------------------------
# limits
# --------------------------------------------------------------------------------------------
def plain_write(nbytes: int, directory: str | os.PathLike, *, chunk_mb: int = 64, repeat: int = 1) -> Measurement:
    """Write ``nbytes`` to one file in ``directory`` with ``np.tofile`` in chunks, then ``fsync``; removed after.

    The disk's pace for the same number of bytes an output store holds (best of ``repeat``).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    chunk = np.random.default_rng(0).integers(0, 255, size=min(int(nbytes), chunk_mb * 2**20), dtype=np.uint8)
    path = directory / f".plain-write-{os.getpid()}.bin"

    def write() -> None:
        left = int(nbytes)
        with open(path, "wb") as f:
            while left > 0:
                n = min(left, chunk.size)
                chunk[:n].tofile(f)
                left -= n
            f.flush()
            os.fsync(f.fileno())

    try:
        _, m = measure(write, repeat=repeat)
    finally:
        path.unlink(missing_ok=True)
    m.extra["bytes"] = int(nbytes)
    m.extra["mb_per_s"] = round(nbytes / 1e6 / m.seconds, 1)
    return m


def _decode_one(args) -> tuple[int, float]:
    import av

    path, rgb, threads = args
    n = 0
    t0 = time.process_time()
    with av.open(path) as c:
        st = c.streams.video[0]
        if threads:
            st.thread_type = "AUTO"
        for frame in c.decode(st):
            if rgb:
                frame.to_ndarray(format="rgb24")
            n += 1
    return n, time.process_time() - t0


def decode_videos(paths: Sequence[str | os.PathLike], *, processes: int = 2, rgb: bool = True,
                  threads: bool = True) -> Measurement:
    """Decode every frame of ``paths`` once at full size (PyAV), ``processes`` videos at a time:
    to RGB (``rgb``; else the decoder's own YCbCr frames only), with the decoder's frame threads
    (``threads``, FFmpeg's ``thread_type = AUTO``) or one decoding thread per video. Its CPU
    seconds are the workers' (decoder threads included)."""
    paths = [str(p) for p in paths]
    t0 = time.perf_counter()
    with PeakRSS() as mem, ProcessPoolExecutor(max_workers=processes) as pool:
        done = list(pool.map(_decode_one, [(p, rgb, threads) for p in paths]))
    m = Measurement(time.perf_counter() - t0, sum(c for _, c in done), mem.peak_mb,
                    {"frames": sum(n for n, _ in done), "videos": len(paths), "processes": processes,
                     "rgb": rgb, "decoder_threads": threads})
    return m


def _encode_one(args: tuple) -> float:
    import av
    from fractions import Fraction

    path, n_frames, width, height, fps, qscale, seed, source = args
    if source:  # frames of a real video (the same frames the work encoded), cycled
        planes = []
        with av.open(source) as c:
            for k, f in enumerate(c.decode(c.streams.video[0])):
                planes.append(f.reformat(width=width, height=height, format="yuvj420p").to_ndarray())
                if k >= 7:
                    break
    else:  # smooth texture + mild noise, like a rendered sample, cycled
        rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[0:height, 0:width]
        base = (127 + 60 * np.sin(xx / 23.0) * np.cos(yy / 31.0))[..., None]
        planes = [av.VideoFrame.from_ndarray(np.clip(base + rng.normal(0, 2.0, (height, width, 3)), 0, 255)
                                             .astype(np.uint8), format="rgb24").reformat(format="yuvj420p")
                  .to_ndarray() for _ in range(4)]
    t0 = time.perf_counter()
    with av.open(path, mode="w", format="avi") as c:
        st = c.add_stream("mjpeg", rate=Fraction(fps).limit_denominator(1001))
        st.width, st.height = width, height
        st.pix_fmt = "yuvj420p"
        cc = st.codec_context
        cc.flags |= av.codec.context.Flags.qscale if hasattr(av.codec.context, "Flags") else 0
        cc.qmin = cc.qmax = int(qscale)
        for i in range(n_frames):
            vf = av.VideoFrame.from_ndarray(planes[i % len(planes)], format="yuvj420p")
            for pkt in st.encode(vf):
                c.mux(pkt)
        for pkt in st.encode(None):
            c.mux(pkt)
    dt = time.perf_counter() - t0
    os.unlink(path)
    return dt


def encode_frames(n_frames: int, directory: str | os.PathLike, *, width: int = 1280, height: int = 720,
                  fps: float = 30.0, qscale: int = 3, videos: int = 8, processes: int = 2,
                  sources: Sequence[str | os.PathLike] | None = None) -> Measurement:
    """M-JPEG encoding (AVI, ``yuvj420p``, fixed ``qscale``: the simulator's codec) of ``n_frames``
    frames of ``width``×``height`` split over ``videos`` files, ``processes`` at a time, written
    to ``directory`` and removed. Only the encoding and muxing are timed, not making the frames.
    ``sources``: videos (one per output, e.g. the capture the work wrote) whose first frames are
    re-encoded, so that the limit encodes the same content; else a smooth synthetic texture.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    per = [n_frames // videos + (1 if i < n_frames % videos else 0) for i in range(videos)]
    src = [str(p) for p in sources] if sources else [""] * videos
    jobs = [(str(directory / f".encode-{os.getpid()}-{i}.avi"), n, width, height, fps, qscale, i, src[i % len(src)])
            for i, n in enumerate(per)]
    t0 = time.perf_counter()
    with PeakRSS() as mem, ProcessPoolExecutor(max_workers=processes) as pool:
        enc = list(pool.map(_encode_one, jobs))
    wall = time.perf_counter() - t0
    # the workers' frame set-up is not encoding: the limit is the encode time of the busiest worker share
    seconds = sum(enc) / processes
    return Measurement(seconds, sum(enc), mem.peak_mb, {"frames": int(n_frames), "videos": videos,
                                                        "processes": processes, "wall_with_setup_s": round(wall, 2)})


def interpreter_start(*, repeat: int = 7) -> Measurement:
    """A bare interpreter start and exit (``python -c pass``), best of ``repeat``."""
    return measure_command([sys.executable, "-c", "pass"], repeat=repeat)


# --------------------------------------------------------------------------------------------
# rows
# --------------------------------------------------------------------------------------------
def row(name: str, *, work: Measurement, limit: Measurement | None = None, limit_name: str = "",
        goal_ratio: float | None = None, must_ratio: float | None = None,
        goal_s: float | None = None, must_s: float | None = None, note: str = "") -> dict:
    """One row of the table: work, limit, ratio, goal, "must reach" and whether each holds.

    A goal or must given as a ratio is checked against ``work / limit``; one given in seconds
    against the work's wall seconds; both may be given (both must hold).
    """
    ratio = work.seconds / limit.seconds if limit is not None and limit.seconds > 0 else None

    def holds(r: float | None, s: float | None) -> bool | None:
        checks = []
        if r is not None:
            checks.append(ratio is not None and ratio <= r)
        if s is not None:
            checks.append(work.seconds <= s)
        return all(checks) if checks else None

    def text(r: float | None, s: float | None) -> str:
        parts = ([f"≤ {r:g}×"] if r is not None else []) + ([f"≤ {s:g} s"] if s is not None else [])
        return ", ".join(parts) or "—"

    return {
        "name": name,
        "work": work.to_dict(),
        "limit_name": limit_name,
        "limit": limit.to_dict() if limit is not None else None,
        "ratio": round(ratio, 3) if ratio is not None else None,
        "peak_rss_mb": round(work.peak_rss_mb, 1) if work.peak_rss_mb is not None else None,
        "goal": text(goal_ratio, goal_s),
        "must_reach": text(must_ratio, must_s),
        "goal_met": holds(goal_ratio, goal_s),
        "must_met": holds(must_ratio, must_s),
        "note": note,
        "load_average": [round(v, 2) for v in os.getloadavg()],
    }


def format_rows(rows: Sequence[dict]) -> str:
    """The rows as a plain-text table (work s, limit s, ratio, peak RSS, goal, must reach, pass/fail)."""
    def yn(v):
        return "—" if v is None else ("pass" if v else "FAIL")

    head = ("work", "s", "limit", "limit s", "ratio", "peak MB", "goal", "", "must reach", "")
    lines = []
    for r in rows:
        lim = r.get("limit") or {}
        lines.append((r["name"], f"{r['work']['seconds']:.3f}", r.get("limit_name") or "—",
                      f"{lim['seconds']:.3f}" if lim else "—",
                      f"{r['ratio']:.2f}×" if r.get("ratio") is not None else "—",
                      f"{r['peak_rss_mb']:.0f}" if r.get("peak_rss_mb") is not None else "—",
                      r["goal"], yn(r["goal_met"]), r["must_reach"], yn(r["must_met"])))
    widths = [max(len(str(x[i])) for x in [head, *lines]) for i in range(len(head))]
    fmt = "  ".join(f"{{:{'<' if i in (0, 2, 6, 8) else '>'}{w}}}" for i, w in enumerate(widths))
    return "\n".join(fmt.format(*x) for x in [head, *lines])

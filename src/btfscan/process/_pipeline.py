"""The processing pipeline: capture folder -> slice set (paper §IV-B, §IV-C; ``docs/processing.md``).

:func:`process_capture` runs one function per stage (:mod:`btfscan.process._stages`,
:mod:`btfscan.process._select`, :mod:`btfscan.process._slice`); the cached ones are stored in
``<out>.work/`` under a key of their inputs and settings (:func:`btfscan.process.stage_key`):

  calibrate   checkerboard stills/video -> camera intrinsics and distortion
  scan        per slice: reduced-size decode -> brightness, sharpness, saturation per frame
  select      per slice: frame choice (nominal rotation), full-resolution decode of the chosen
              frames, border detection and pose; the rotation is then fitted to the measured
              azimuths and the choice repeated with it (frames already measured are reused)
  plane       height and tilt of the sample plane (PCA-compression criterion) over a subset
  slice       per slice: registration onto the sample plane, directions, black-reference
              compensation (Eq. 1–2), chart readings, azimuth resampling
  colour      3×3 matrix from the chart readings, ΔE2000
  flatten     each image's large-scale trend across the crop (per-texel directions), removed
  write       the slice set (atomic), and the report
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import fields
from functools import partial
from pathlib import Path

import numpy as np
from tqdm import tqdm

from btfscan import __version__
from btfscan._errors import BtfscanError
from btfscan.process._cache import StageCache
from btfscan.process._calib import CameraModel, Undistorter
from btfscan.process._lights import light_stage
from btfscan.process._select import select_stage
from btfscan.process._settings import WARP_INTERPOLATION, ProcessSettings, search_window
from btfscan.process._slice import FrameRegistrar, RegisteredSlice, slice_stage
from btfscan.process._stages import (
    CaptureInputs,
    ColourFit,
    FlatFields,
    PlaneFit,
    calibrate_stage,
    colour_stage,
    corrected_images,
    flatten_stage,
    load_inputs,
    plane_stage,
)

__all__ = ["WARP_INTERPOLATION", "ProcessSettings", "process_capture", "search_window"]


class _Timer:
    """Wall time per stage (seconds), for the provenance and the report."""

    def __init__(self):
        self.times: dict[str, float] = {}

    def add(self, name: str, dt: float) -> None:
        self.times[name] = self.times.get(name, 0.0) + dt

    @contextmanager
    def stage(self, name: str):
        """Add the wall time of the ``with`` block to ``name``."""
        t0 = time.perf_counter()
        yield
        self.add(name, time.perf_counter() - t0)


def _per_slice(fn, items: list, *, workers: int, desc: str, progress: bool, timer: _Timer,
               stage: str | None = None, processes: bool = False) -> list:
    """``fn(item, inner_progress)`` -> (result, times or None) for every slice; the results in
    order. ``workers`` > 1 runs slices on a thread pool (PyAV decoding, OpenCV and most of numpy
    release the GIL), with one bar over the slices; with ``processes`` (where the system forks),
    on as many forked worker processes instead, which inherit ``fn`` and the items (nothing is
    pickled but the results: numpy glue between the compiled calls holds the GIL, and a thread
    pool of the register stage spends much of its time waiting for it).

    A result's ``times`` (stage -> seconds of that slice) are summed into ``timer`` as wall
    time: split between the stages in proportion to their summed per-slice times when slices ran
    in parallel. Without them the whole wall time goes to ``stage``.
    """
    import cv2
    from threadpoolctl import threadpool_limits

    t0 = time.perf_counter()
    n = max(1, min(int(workers), len(items)))
    # one BLAS thread: the per-frame products are small, and idle BLAS threads spinning beside
    # the decoder and the slice threads cost more than they give; the same for OpenCV's own
    # threads while slices run side by side (each call is small: a crop, a band, a frame)
    cv_threads = cv2.getNumThreads()
    try:
        if n > 1:
            cv2.setNumThreads(1)
        with threadpool_limits(limits=1, user_api="blas"):
            out = (_run_forked(fn, items, n, desc, progress) if processes and n > 1 and _can_fork()
                   else _run_slices(fn, items, n, desc, progress))
    finally:
        cv2.setNumThreads(cv_threads)
    wall = time.perf_counter() - t0
    per: dict[str, float] = {}
    for _, times in out:
        for k, v in (times or {}).items():
            per[k] = per.get(k, 0.0) + v
    if not per:
        timer.add(stage or desc, wall)
    else:
        total = sum(per.values()) or 1.0
        for k, v in per.items():
            timer.add(k, wall * v / total)
    return [r for r, _ in out]


def _run_slices(fn, items: list, workers: int, desc: str, progress: bool) -> list:
    bar = dict(desc=desc, disable=None if progress else True)
    if workers == 1:
        return [fn(it, progress) for it in tqdm(items, **bar)]
    with ThreadPoolExecutor(workers, thread_name_prefix="btfscan-slice") as pool:
        futures = [pool.submit(fn, it, False) for it in items]
        for f in tqdm(as_completed(futures), total=len(futures), **bar):
            if f.exception() is not None:  # stop early: slices not started are not run
                for g in futures:
                    g.cancel()
                break
    failed = [f for f in futures if not f.cancelled() and f.exception() is not None]
    if failed:
        raise failed[0].exception()  # the first failing slice in slice order
    return [f.result() for f in futures]


def _can_fork() -> bool:
    import multiprocessing

    return "fork" in multiprocessing.get_all_start_methods()


#: (fn, items) of the slices the forked workers run (set before they fork: they inherit it)
_FORKED: tuple | None = None


def _forked_slice(i: int):
    """In a forked worker: slice ``i`` of :data:`_FORKED` and the frames its decoder returned
    while a :func:`~btfscan.process.count_decodes` of the parent was active (the parent adds
    them to its own)."""
    import threading

    from btfscan.process import _frames

    counters = list(_frames._COUNTERS)
    for c in counters:  # this worker's own counts (and a lock no parent thread holds)
        c.counts, c._lock = {}, threading.Lock()
    fn, items = _FORKED
    return fn(items[i], False), [c.counts for c in counters]


def _run_forked(fn, items: list, workers: int, desc: str, progress: bool) -> list:
    """:func:`_run_slices` on ``workers`` forked processes; ``fn``'s result must pickle."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from btfscan.process import _frames

    global _FORKED
    bar = dict(desc=desc, disable=None if progress else True)
    counters = list(_frames._COUNTERS)
    _FORKED = (fn, items)
    try:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
            futures = [pool.submit(_forked_slice, i) for i in range(len(items))]
            for f in tqdm(as_completed(futures), total=len(futures), **bar):
                if f.exception() is not None:  # stop early: slices not started are not run
                    for g in futures:
                        g.cancel()
                    break
    finally:
        _FORKED = None
    failed = [f for f in futures if not f.cancelled() and f.exception() is not None]
    if failed:
        raise failed[0].exception()  # the first failing slice in slice order
    out = []
    for f in futures:
        result, counts = f.result()
        for c, d in zip(counters, counts):
            with c._lock:
                for key, per in d.items():
                    mine = c.counts.setdefault(key, {})
                    for frame, v in per.items():
                        mine[frame] = mine.get(frame, 0) + v
        out.append(result)
    return out


# --------------------------------------------------------------------------------------------
# write


def write_stage(out: Path, inputs: CaptureInputs, slices: list[RegisteredSlice], *, cam: CameraModel,
                plane: PlaneFit, colour: ColourFit, flat: FlatFields, n_px: int, pitch_mm: float,
                settings: ProcessSettings, timer: _Timer, t_all: float, overwrite: bool, lights=None,
                light_warnings: list[str] = ()) -> Path:
    """Write the slice set (atomic): the colour-corrected, flattened images, their directions and
    the per-image record (frame index, measured directions, exposure factor, poses, flat field)."""
    from btfscan.io import cast_images, create_imageset

    t0 = time.perf_counter()
    dirs = np.concatenate([r.directions for r in slices])
    sidx = np.concatenate([np.full(len(r.directions), r.index) for r in slices])
    span = flat.span_pct
    prov = {"capture": str(inputs.capture.root), "process_settings": settings.to_dict(),
            "camera": cam.to_dict(), "plane": plane.info, "colour_matrix": colour.matrix.tolist(),
            "delta_e2000_mean": float(np.mean(colour.delta_e_after)),
            "delta_e2000_before_mean": float(np.mean(colour.delta_e_before)),
            "flat_field_span_pct": None if span is None else {"median": float(np.median(span)),
                                                               "max": float(span.max())},
            "rotation": {r.entry.name: r.rotation for r in slices},
            "lights": lights.to_dict() if lights is not None else None,
            "warnings": list(light_warnings) + [w for r in slices for w in r.warnings] + colour.warnings,
            "stage_times_s": timer.times}
    with create_imageset(out, directions=dirs, height=n_px, width=n_px, kind="slices", sampling="slices",
                         dtype=settings.dtype, pixel_pitch_mm=pitch_mm, provenance=prov, slice_index=sidx,
                         slices=inputs.specs, overwrite=overwrite) as w:
        starts = np.cumsum([0] + [len(r.images) for r in slices])
        # the images as written, all of them, written at once: a slice set's chunk holds all its
        # images (up to 512) of a block of 64 × 64 texels, so that each chunk is compressed once
        # (written slice by slice, each chunk would be read, decompressed and compressed again)
        out_images = np.empty((int(starts[-1]), n_px, n_px, 3), np.dtype(settings.dtype))

        def finished(i: int) -> None:  # slice i's images as written, into out_images
            img = corrected_images(slices[i], colour)
            if flat.coefficients is not None:
                img *= flat.field(starts[i], starts[i + 1])
            out_images[starts[i]:starts[i + 1]] = cast_images(img, out_images.dtype,
                                                              f"{w.path}: images {starts[i]}..{starts[i + 1] - 1}")

        # slices side by side (the products, the fields and the cast release the GIL), one BLAS
        # thread each
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"), \
                ThreadPoolExecutor(2, thread_name_prefix="btfscan-write") as pool:
            for job in [pool.submit(finished, i) for i in range(len(slices))]:
                job.result()
        if len(out_images):
            w.write(0, out_images)
        del out_images
        if flat.coefficients is not None:  # log-surface coefficients (flat_field): a user can undo or inspect them
            w.add_array("flat_field", flat.coefficients.astype(np.float32))
        w.add_array("frame_index", np.concatenate([r.frames for r in slices]).astype(np.int32))
        w.add_array("measured_directions", np.concatenate([r.measured for r in slices]))
        w.add_array("exposure_factor", np.concatenate([r.kscale for r in slices]))
        w.add_array("rvec", np.concatenate([r.rvec for r in slices]))
        w.add_array("tvec", np.concatenate([r.tvec for r in slices]))
        timer.add("write", time.perf_counter() - t0)
        timer.times["total"] = time.perf_counter() - t_all
        w.update_attrs(provenance={**prov, "tool": "btfscan", "tool_version": __version__,
                                   "stage_times_s": timer.times})
    return w.path


# --------------------------------------------------------------------------------------------
# main entry


#: what a worker returns of a RegisteredSlice (all but its selection)
_SLICE_FIELDS = [f.name for f in fields(RegisteredSlice) if f.name != "selection"]


def _lights_beside_scan(inputs: CaptureInputs, cam: CameraModel, cache: StageCache):
    """:func:`light_stage`, then the import the colour stage's ΔE2000 needs (≈ 1 s)."""
    out = light_stage(inputs, cam, cache)
    import colour  # noqa: F401

    return out


def _default_workers() -> int:
    """The cores this process may use (a container's share, not the host's), at most 8."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return min(8, cores or 1)


def process_capture(
    capture_dir: str | os.PathLike,
    out: str | os.PathLike,
    *,
    report: str | os.PathLike | None = None,
    settings: ProcessSettings = ProcessSettings(),
    progress: bool = True,
    workers: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Process a capture folder into a slice set at ``out`` (``.zarr``); see the module docstring.

    An existing store at ``out`` or report folder at ``report`` is replaced only with
    ``overwrite``, and only when btfscan wrote it (``docs/conventions.md``, "Outputs").

    ``workers``: slices processed at once in the scan/select stage (threads) and the register
    stage (forked processes where the system forks, else threads); default: one per core, at
    most 8. The result does not depend on it.
    """
    from btfscan.io import check_output

    t_all = time.perf_counter()
    timer = _Timer()
    workers = int(_default_workers() if workers is None else workers)
    if workers < 1:
        raise BtfscanError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    if not out.name.endswith(".zarr"):
        raise BtfscanError(f"{out}: the output slice set's name must end in '.zarr'")
    check_output(out, force=overwrite, kind="imageset")
    if report is not None:
        check_output(report, force=overwrite, kind="report")
    per_slice = partial(_per_slice, workers=workers, progress=progress, timer=timer)

    with timer.stage("load"):
        inputs = load_inputs(capture_dir)
        cache = StageCache(Path(str(out) + ".work"))
    with timer.stage("calibrate"):
        cam = calibrate_stage(inputs, cache, progress=progress)
        und = Undistorter(cam)
    # The LEDs' directions from the light calibration recording (docs/lights.md) on a thread beside
    # the scan + select, which needs neither them nor the colour stage's colour-science import
    # (both mostly single-threaded: the slices' decoding leaves room for them).
    with ThreadPoolExecutor(1, thread_name_prefix="btfscan-lights") as side:
        lights_job = side.submit(_lights_beside_scan, inputs, cam, cache)
        # scan + select per slice (slices in parallel: decoding and OpenCV release the GIL)
        selections = per_slice(partial(select_stage, rig=inputs.rig, cam=cam, und=und, layout=inputs.layout,
                                       cache=cache, settings=settings), inputs.entries, desc="slices: scan+select")
        with timer.stage("lights"):  # what the light stage adds after the scan
            lights, light_warnings = lights_job.result()
    # the plane fit's stacks on threads, one BLAS thread (the product of each stack with itself is
    # small: idle BLAS threads spinning beside the stack's threads cost more than they give)
    from threadpoolctl import threadpool_limits

    with timer.stage("plane"), threadpool_limits(limits=1, user_api="blas"):
        plane = plane_stage(inputs, selections, cam, cache, settings, workers=workers)
    for s in selections:  # the frames kept for the plane fit; the bright and specular ones stay
        grid = {int(f) for f, r in zip(s.frames.frames, s.frames.role) if r == "grid"}
        for k in [k for k in s.kept if k in grid]:
            del s.kept[k]
    registrar = FrameRegistrar(inputs.rig, inputs.chart, inputs.black, cam, plane.plane, settings, lights=lights)
    stage = partial(slice_stage, inputs=inputs, plane=plane, registrar=registrar, cam=cam, und=und, cache=cache,
                    settings=settings)

    def register(s, p):  # in a worker process: the slice's arrays and record (the selection stays here)
        r = stage(s, p)
        s.kept.clear()  # the slice's frames kept from the scan and the frame choice (a worker's copy)
        return {k: getattr(r, k) for k in _SLICE_FIELDS}, None

    parts = per_slice(register, selections, desc="slices: register+compensate", stage="register+compensate",
                      processes=True)
    slices = [RegisteredSlice(selection=s, **p) for s, p in zip(selections, parts)]
    for s in selections:  # and this process's, after forked workers
        s.kept.clear()
    with timer.stage("colour"):
        colour = colour_stage(inputs, slices, settings)
    with timer.stage("flatten"):
        flat = flatten_stage(slices, colour, n_px=registrar.n_px, pitch_mm=registrar.pitch, settings=settings)
    path = write_stage(out, inputs, slices, cam=cam, plane=plane, colour=colour, flat=flat, n_px=registrar.n_px,
                       pitch_mm=registrar.pitch, settings=settings, timer=timer, t_all=t_all, overwrite=overwrite,
                       lights=lights, light_warnings=light_warnings)
    if report is not None:
        from btfscan.process._report import write_report

        with timer.stage("report"):
            write_report(report, capture=inputs.capture, results=slices, camera=cam, plane_fit=plane.info,
                         colour_matrix=colour.matrix, chart_measured=colour.measured,
                         chart_reference=colour.reference, delta_e_before=colour.delta_e_before,
                         delta_e_after=colour.delta_e_after, times=timer.times, layout=inputs.layout,
                         undistorter=und, flat_span_pct=flat.span_pct, lights=lights,
                         light_warnings=light_warnings, overwrite=overwrite)
    return path

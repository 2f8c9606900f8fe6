"""Streaming reconstruction of a slice-set store into a BTF store (paper §III; docs/reconstruction.md).

The method is prepared once from the directions; the texels are cut into
``block`` × ``block`` tiles whose output chunks (81 images × the tile) no two
tiles share. A linear method on this machine runs texel-major in one pipeline:
a reader thread fetches the next tile of all S sample images while the sparse
product maps the current one to 729 targets at a time on every core, and a
writer thread casts each finished group to the output dtype and writes its
chunks while the next group is computed (compute overlapped with I/O, at most
a few groups in flight). Other methods, and any method on a dask.distributed
cluster, run one task per tile (read, map, write); tasks return the method's
per-texel maps, if any, which are assembled and stored as extra arrays at the
end. Memory is bounded by the block size, not by the number of texels.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from btfscan._errors import BtfscanError
from btfscan.geometry import btf_directions
from btfscan.io import cast_images, check_output, create_imageset, open_imageset, write_region
from btfscan.reconstruct._registry import LinearPrepared, Prepared, prepare

#: Output chunk length along the image axis (one view direction's 81 lights).
IMAGE_CHUNK = 81
#: Targets per row group of a linear method's product (9 image chunks).
ROW_GROUP = 729


def to_float16(y: np.ndarray) -> np.ndarray:
    """float32 -> float16 (round to nearest even, as numpy), via OpenCV's SIMD conversion
    (about 4× faster than ``astype`` here); falls back to numpy."""
    try:
        import cv2

        flat = np.ascontiguousarray(y, dtype=np.float32).reshape(y.shape[0], -1)
        if flat.shape[1] >= 2**31 // 4:
            raise ValueError("row too long for OpenCV")
        out = cv2.multiply(flat, 1.0, dtype=cv2.CV_16F)
        return np.asarray(out).view(np.float16).reshape(y.shape)
    except Exception:  # pragma: no cover - OpenCV missing or too old
        return y.astype(np.float16)


#: What to do when a reconstructed value does not fit the output's float16.
OVERFLOW_HINT = "reconstruct with --dtype float32 (dtype='float32'), or scale the slice set's values down"


def _cast(y: np.ndarray, dtype: np.dtype, where: str) -> np.ndarray:
    """``y`` as the output's ``dtype``; a finite value beyond float16's range raises the store's
    :func:`~btfscan.io.cast_images` error naming ``where`` (the output) instead of writing ±inf."""
    if dtype != np.float16:
        return cast_images(y, dtype, where, hint=OVERFLOW_HINT)
    out = to_float16(y)
    if _beyond_float16(y):  # rare: the store's cast names the values that became ±inf (none: a near miss)
        return cast_images(y, dtype, where, hint=OVERFLOW_HINT)
    return out


def _beyond_float16(y: np.ndarray) -> bool:
    """Whether a value of ``y`` lies beyond ±65504 (±inf included; NaN ignored), via OpenCV's SIMD
    min/max (a tenth of the cast's time); falls back to numpy."""
    if y.size == 0:
        return False  # (OpenCV would fail on an empty matrix)
    try:
        import cv2

        flat = np.ascontiguousarray(y, dtype=np.float32).reshape(y.shape[0], -1)
        lo, hi, _, _ = cv2.minMaxLoc(flat)
        return not (-_F16_MAX <= lo and hi <= _F16_MAX)
    except Exception:  # pragma: no cover - OpenCV missing, or a row too long for it
        with np.errstate(invalid="ignore"):
            return bool(np.any(np.abs(y) > _F16_MAX))


_F16_MAX = float(np.finfo(np.float16).max)


def _run_block(
    src_images: str, dst_images: str, r0: int, r1: int, c0: int, c1: int, prepared: Prepared, where: str,
    buffers: Any = None,
) -> tuple[int, int, dict[str, np.ndarray]]:
    """One tile: read, map, write. ``buffers`` (a queue shared by one run's tasks, or None): flat float32
    output buffers that a method taking ``apply(block, out=...)`` fills in turn, so that each tile does
    not first touch a fresh T·h·w·3 array."""
    import queue

    import zarr

    where = f"{where}: texels from row {r0}, column {c0}"

    src = zarr.open_array(src_images, mode="r")
    x = np.ascontiguousarray(src[:, r0:r1, c0:c1, :], dtype=np.float32)
    dst = zarr.open_array(dst_images, mode="r+")
    if isinstance(prepared, LinearPrepared):
        buf = np.empty((min(ROW_GROUP, prepared.n_targets),) + x.shape[1:], dtype=np.float32)
        for t0 in range(0, prepared.n_targets, ROW_GROUP):
            t1 = min(t0 + ROW_GROUP, prepared.n_targets)
            y = prepared.apply_rows(x, t0, t1, out=buf[: t1 - t0])
            write_region(dst, (t0, r0, c0, 0), _cast(y, dst.dtype, where))
    else:
        shape = (prepared.n_targets,) + x.shape[1:]
        flat = None
        if buffers is not None and getattr(prepared, "apply_into", False):
            size = int(np.prod(shape))
            try:
                flat = buffers.get_nowait()
            except queue.Empty:  # none free yet
                flat = None
            if flat is None or flat.size < size:
                flat = np.empty(size, dtype=np.float32)
            y = prepared.apply(x, out=flat[:size].reshape(shape))
        else:
            y = prepared.apply(x)
        if y.shape != shape:
            raise BtfscanError(f"method returned a block of shape {y.shape}, expected {shape}")
        write_region(dst, (0, r0, c0, 0), _cast(y, dst.dtype, where))
        if flat is not None:
            buffers.put(flat)
    maps = {k: np.asarray(v, dtype=np.float32) for k, v in (prepared.maps(x) or {}).items()}
    return r0, c0, maps


def _run_linear_local(args_list, prepared: LinearPrepared, progress: bool, workers: int | None, where: str) -> list:
    """The linear pipeline: read tile i+1 | compute tile i's row groups | cast and write the previous group."""
    import queue
    import threading
    from concurrent.futures import ThreadPoolExecutor

    import zarr
    from threadpoolctl import threadpool_limits

    if not args_list:
        return []
    src = zarr.open_array(args_list[0][0], mode="r")
    dst = zarr.open_array(args_list[0][1], mode="r+")
    n_t = prepared.n_targets
    groups = [(t0, min(t0 + ROW_GROUP, n_t)) for t0 in range(0, n_t, ROW_GROUP)]
    threads = workers or os.cpu_count() or 1
    # finished groups wait here for the writer; a full queue holds the compute back (bounded memory)
    pending: queue.Queue = queue.Queue(maxsize=2)
    free: queue.Queue = queue.Queue()
    failure: list[BaseException] = []

    def writer() -> None:
        while True:
            item = pending.get()
            if item is None:
                return
            buf, t0, t1, r0, c0 = item
            try:
                if not failure:
                    write_region(dst, (t0, r0, c0, 0),
                                 _cast(buf[: t1 - t0], dst.dtype, f"{where}: texels from row {r0}, column {c0}"))
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
                failure.append(exc)
            finally:
                free.put(buf)

    def read(a) -> np.ndarray:
        _, _, r0, r1, c0, c1 = a
        return np.ascontiguousarray(src[:, r0:r1, c0:c1, :], dtype=np.float32)

    out = threading.Thread(target=writer, name="btfscan-reconstruct-writer", daemon=True)
    out.start()
    results = []
    try:
        with ThreadPoolExecutor(max_workers=1) as reader, _bar(len(args_list), progress) as bar, \
                threadpool_limits(limits=1):
            nxt = reader.submit(read, args_list[0])
            for i, a in enumerate(args_list):
                x = nxt.result()
                if i + 1 < len(args_list):
                    nxt = reader.submit(read, args_list[i + 1])
                _, _, r0, r1, c0, c1 = a
                shape = (ROW_GROUP, r1 - r0, c1 - c0, 3)
                for t0, t1 in groups:
                    if failure:
                        raise failure[0]
                    try:
                        buf = free.get_nowait()
                        if buf.shape != shape:
                            raise queue.Empty
                    except queue.Empty:
                        buf = np.empty(shape, dtype=np.float32)
                    prepared.apply_rows(x, t0, t1, out=buf[: t1 - t0], threads=threads)
                    pending.put((buf, t0, t1, r0, c0))
                results.append((r0, c0, {}))
                bar.update(1)
    finally:
        pending.put(None)
        out.join()
    if failure:
        raise failure[0]
    return results


def _tiles(h: int, w: int, b: int) -> list[tuple[int, int, int, int]]:
    return [(r0, min(r0 + b, h), c0, min(c0 + b, w)) for r0 in range(0, h, b) for c0 in range(0, w, b)]


def _bar(total: int, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc="reconstruct", unit="block", disable=None if progress else True)


def _execute_local(args_list, prepared, progress: bool, scheduler: str, workers: int | None, where: str) -> list:
    import queue

    import dask
    from dask.callbacks import Callback
    from threadpoolctl import threadpool_limits

    prefix = f"btfblock-{uuid.uuid4().hex[:8]}"
    p = dask.delayed(prepared, name=f"prepared-{prefix}")
    buffers = queue.SimpleQueue()  # output buffers the tasks of this run share (at most one per worker)
    tasks = [
        dask.delayed(_run_block, pure=False)(*a, p, where, buffers, dask_key_name=f"{prefix}-{i}")
        for i, a in enumerate(args_list)
    ]
    n_workers = 1 if scheduler == "synchronous" else (workers or os.cpu_count() or 1)
    with _bar(len(tasks), progress) as bar:

        class _Progress(Callback):
            def _posttask(self, key, result, dsk, state, id):
                if isinstance(key, str) and key.startswith(prefix):
                    bar.update(1)

        # one BLAS thread per task: the tasks themselves run in parallel
        with threadpool_limits(limits=1 if n_workers > 1 else None), _Progress():
            return list(dask.compute(*tasks, scheduler=scheduler, num_workers=n_workers))


def _execute_distributed(args_list, prepared, progress: bool, scheduler: Any, where: str) -> list:
    from distributed import Client, as_completed

    own = not isinstance(scheduler, Client)
    try:
        client = Client(scheduler, set_as_default=False) if own else scheduler
    except OSError as exc:
        raise BtfscanError(f"cannot connect to the dask scheduler at {scheduler!r}: {exc}") from None
    try:
        pf = client.scatter(prepared, broadcast=True)
        futures = [client.submit(_run_block, *a, pf, where, pure=False) for a in args_list]
        with client.as_current(), _bar(len(futures), progress) as bar:
            for _ in as_completed(futures):
                bar.update(1)
        return client.gather(futures)
    finally:
        if own:
            client.close()


@contextlib.contextmanager
def _discard_on_data_error(writer):
    """The writer's context; a :class:`BtfscanError` (values the output cannot hold: running again
    cannot help) also removes the ``.partial`` store, so that nothing half-written stays. Any
    other exception (an interrupt) leaves it for the next run to clean (``docs/conventions.md``)."""
    try:
        with writer:
            yield writer
    except BtfscanError:
        shutil.rmtree(writer.partial_path, ignore_errors=True)
        raise


def reconstruct(
    slice_set_path: str | os.PathLike,
    out_path: str | os.PathLike,
    *,
    method: str = "additive",
    extrapolation: str = "linear",
    cosine: bool = False,
    scheduler: Any = None,
    block: int = 64,
    progress: bool = True,
    dtype: str = "float16",
    workers: int | None = None,
    overwrite: bool = False,
    **options: Any,
) -> Path:
    """Reconstruct the 81×81 BTF of a slice-set store into ``out_path`` (kind "btf", sampling "utia81").

    ``scheduler``: None or "threads" (local threads, ``workers`` of them, default
    one per core), "synchronous", a dask.distributed scheduler address (e.g.
    ``tcp://host:8786``) or a ``distributed.Client``; the workers must see both
    paths. ``block``: texels per tile side (and the output chunk size).
    ``options`` go to the method (e.g. ``passes="mean"``). An existing store at ``out_path``
    is replaced only with ``overwrite`` (``docs/conventions.md``, "Outputs"). A value that
    ``dtype`` float16 cannot hold (beyond 65504) stops the run with a :class:`BtfscanError`
    naming the output and the texels (docs/errors.md, ``reconstruct-values-overflow``), and
    nothing stays at ``out_path`` or its ``.partial``.
    """
    src = open_imageset(slice_set_path, kind="slices")
    check_output(out_path, force=overwrite, kind="imageset")
    b = int(block)
    if b < 1:
        raise BtfscanError(f"block must be a positive number of texels, got {block}")
    targets = btf_directions()
    prepared = prepare(
        method,
        slice_directions=src.directions,
        slice_index=src.slice_index,
        slices=src.slices,
        target_directions=targets,
        extrapolation=extrapolation,
        cosine=cosine,
        **options,
    )
    h, w = src.height, src.width
    provenance = {
        "source": str(src.path),
        "method": method,
        "extrapolation": extrapolation,
        "cosine": bool(cosine),
        "options": {k: v if isinstance(v, (int, float, str, bool)) else repr(v) for k, v in options.items()},
        "slice_set": src.provenance,
    }
    writer = create_imageset(
        out_path,
        directions=targets,
        height=h,
        width=w,
        kind="btf",
        sampling="utia81",
        dtype=dtype,
        pixel_pitch_mm=src.pixel_pitch_mm,
        provenance=provenance,
        chunks=(IMAGE_CHUNK, min(b, h), min(b, w), 3),
        overwrite=overwrite,
    )
    where = str(writer.path)
    with _discard_on_data_error(writer):
        args_list = [
            (str(src.path / "images"), str(writer.partial_path / "images"), r0, r1, c0, c1)
            for r0, r1, c0, c1 in _tiles(h, w, b)
        ]
        if isinstance(prepared, LinearPrepared) and scheduler in (None, "threads"):
            results = _run_linear_local(args_list, prepared, progress, workers, where)
        elif scheduler is None or scheduler in ("threads", "synchronous"):
            results = _execute_local(args_list, prepared, progress, scheduler or "threads", workers, where)
        else:
            results = _execute_distributed(args_list, prepared, progress, scheduler, where)
        full: dict[str, np.ndarray] = {}
        for r0, c0, maps in results:
            for name, m in maps.items():
                if name not in full:
                    full[name] = np.zeros((h, w) + m.shape[2:], dtype=np.float32)
                full[name][r0 : r0 + m.shape[0], c0 : c0 + m.shape[1]] = m
        for name, m in full.items():
            writer.add_array(name, m)
        if full:
            writer.update_attrs(maps=sorted(full))
    return writer.path

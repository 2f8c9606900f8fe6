"""Many captures on a Dask cluster: process and reconstruct each (paper §IV-B, IV-C, §III;
docs/processing.md, docs/reconstruction.md).

Each capture gets a folder ``<out>/<capture folder's name>/`` with ``slices.zarr`` (``btfscan
process``), ``btf.zarr`` (``btfscan reconstruct``) and ``batch.json``, the record of what was
asked (the capture's files, the processing settings, the method) and what is finished. Per
capture two tasks run on the cluster, processing and then reconstruction; the client reports
each as it finishes.

Resuming: a capture whose record matches the request and whose stores are both complete is
skipped; one whose processing finished is only reconstructed; anything else is redone, and
processing then resumes from its stage cache (``slices.zarr.work``). The stores are the ones
the single commands write with the same settings (``docs/conventions.md``, "Outputs": written
as ``.partial`` and renamed when complete), so a batch gives the same images as running the
captures one by one.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from btfscan import __version__
from btfscan._errors import BtfscanError
from btfscan.io import check_output, commit_output, open_imageset, prepare_output
from btfscan.process import ProcessSettings, file_fingerprint, process_capture
from btfscan.reconstruct import reconstruct

RECORD = "batch.json"
SLICES = "slices.zarr"
BTF = "btf.zarr"


@dataclasses.dataclass
class BatchResult:
    """What the batch did for one capture: ``status`` per step is "done", "skipped" or "failed"."""

    capture: Path
    folder: Path
    process: str = "pending"
    reconstruct: str = "pending"
    process_s: float = 0.0
    reconstruct_s: float = 0.0
    error: str | None = None

    @property
    def slices(self) -> Path:
        return self.folder / SLICES

    @property
    def btf(self) -> Path:
        return self.folder / BTF


def capture_fingerprint(capture: str | os.PathLike) -> list[dict]:
    """Every file of a capture folder (relative path, size, modification time), sorted."""
    root = Path(capture)
    if not (root / "rig.toml").is_file():
        raise BtfscanError(f"{root}: not a capture folder (no rig.toml; see docs/capture-format.md)")
    out = []
    for p in sorted(root.rglob("*")):
        if p.is_file():
            fp = file_fingerprint(p)
            out.append({"file": p.relative_to(root).as_posix(), "size": fp["size"], "mtime_ns": fp["mtime_ns"]})
    return out


def _request(capture: Path, settings: ProcessSettings, method: str, options: dict) -> dict:
    """What a capture's record must match to be skipped (as JSON reads it back: lists, not tuples)."""
    return json.loads(json.dumps(_request_dict(capture, settings, method, options)))


def _request_dict(capture: Path, settings: ProcessSettings, method: str, options: dict) -> dict:
    return {"capture": str(capture.resolve()), "files": capture_fingerprint(capture),
            "settings": dataclasses.asdict(settings), "method": method,
            "options": {k: v if isinstance(v, (int, float, str, bool)) else repr(v) for k, v in options.items()},
            "btfscan": __version__}


def _read_record(folder: Path) -> dict | None:
    try:
        return json.loads((folder / RECORD).read_text())
    except (OSError, ValueError):
        return None


def _write_record(folder: Path, record: dict) -> None:
    path = folder / RECORD
    part = prepare_output(path, force=True, kind="file")
    Path(part).write_text(json.dumps(record, indent=1))
    commit_output(part, path, force=True, kind="file")


def _complete(path: Path, kind: str) -> bool:
    try:
        open_imageset(path, kind=kind)
    except BtfscanError:
        return False
    return True


def _process_task(capture: str, folder: str, request: dict, settings: dict, workers: int) -> dict:
    """On a worker: process one capture into ``folder/slices.zarr`` unless its record says it is done."""
    f = Path(folder)
    rec = _read_record(f) or {}
    if rec.get("request") == request and rec.get("slices") and _complete(f / SLICES, "slices"):
        return {"status": "skipped", "seconds": 0.0}
    f.mkdir(parents=True, exist_ok=True)
    _write_record(f, {"request": request, "slices": False, "btf": False})
    t0 = time.perf_counter()
    process_capture(capture, f / SLICES, settings=ProcessSettings(**settings), progress=False, workers=workers,
                    overwrite=True)
    _write_record(f, {"request": request, "slices": True, "btf": False})
    return {"status": "done", "seconds": time.perf_counter() - t0}


def _reconstruct_task(processed: dict, folder: str, request: dict, method: str, options: dict,
                      workers: int) -> dict:
    """On a worker, after processing: reconstruct ``slices.zarr`` into ``btf.zarr`` unless done."""
    f = Path(folder)
    rec = _read_record(f) or {}
    if processed["status"] == "skipped" and rec.get("btf") and _complete(f / BTF, "btf"):
        return {"status": "skipped", "seconds": 0.0}
    t0 = time.perf_counter()
    reconstruct(f / SLICES, f / BTF, method=method, progress=False, workers=workers, overwrite=True, **options)
    _write_record(f, {"request": request, "slices": True, "btf": True})
    return {"status": "done", "seconds": time.perf_counter() - t0}


def _check_folder(folder: Path, request: dict, overwrite: bool) -> None:
    """Refuse a capture folder that holds outputs of another request (or not btfscan's) without ``overwrite``."""
    if not folder.exists():
        return
    if not folder.is_dir():
        raise BtfscanError(f"{folder}: exists and is not a folder (use another --out)")
    rec = _read_record(folder)
    if rec is not None and rec.get("request") == request:
        return
    if overwrite:
        for name in (SLICES, BTF):
            check_output(folder / name, force=True, kind="imageset")
        return
    what = "another capture, settings or method" if rec is not None else "outputs that no batch recorded"
    for name in (SLICES, BTF):
        if (folder / name).exists():
            raise BtfscanError(f"{folder / name}: exists and holds {what} (use --force to replace it)")


def run_batch(
    captures: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    scheduler: Any = None,
    method: str = "additive",
    settings: ProcessSettings | None = None,
    workers: int = 2,
    threads_per_worker: int = 1,
    progress: bool = True,
    overwrite: bool = False,
    report: Callable[[BatchResult, str], None] | None = None,
    **options: Any,
) -> list[BatchResult]:
    """Process and reconstruct every capture of ``captures`` into ``out_dir/<name>/`` on a Dask cluster.

    ``scheduler``: None starts a ``distributed.LocalCluster`` of ``workers`` processes with
    ``threads_per_worker`` threads each (closed at the end); an address (``tcp://host:8786``) or
    a ``distributed.Client`` uses that cluster, whose workers must see the capture folders and
    ``out_dir`` at the same paths. ``method`` and ``options`` go to :func:`btfscan.reconstruct.reconstruct`
    (``docs/reconstruction.md``), ``settings`` to :func:`btfscan.process.process_capture`.
    ``report(result, step)`` is called on the client as each step of a capture finishes (step
    "process" or "reconstruct"). Captures that are complete are skipped (see the module
    docstring); outputs of another request are replaced only with ``overwrite``. A capture that
    fails does not stop the others: its result has ``error`` and the call raises a
    :class:`btfscan.BtfscanError` naming every failed capture after all have run.
    """
    from tqdm import tqdm

    from btfscan.reconstruct import get_method

    settings = settings or ProcessSettings()
    get_method(method)  # an unknown method fails here, before any work
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise BtfscanError(f"{out}: exists and is not a folder (--out must be a folder)")
    caps = [Path(c) for c in captures]
    if not caps:
        raise BtfscanError("no capture folders given")
    names: dict[str, Path] = {}
    for c in caps:
        if not c.is_dir():
            raise BtfscanError(f"{c}: capture folder not found")
        if c.name in names:
            raise BtfscanError(f"{c} and {names[c.name]}: two capture folders named {c.name!r} would share "
                               f"{out / c.name}; rename one")
        names[c.name] = c
    results = [BatchResult(c, out / c.name) for c in caps]
    requests = [_request(c, settings, method, options) for c in caps]
    for r, req in zip(results, requests):
        _check_folder(r.folder, req, overwrite)
    out.mkdir(parents=True, exist_ok=True)

    from distributed import Client, LocalCluster, as_completed

    cluster = client = None
    if isinstance(scheduler, Client):
        client = scheduler
    else:
        try:
            if scheduler is None:
                cluster = LocalCluster(n_workers=int(workers), threads_per_worker=int(threads_per_worker),
                                       processes=True, dashboard_address=None, silence_logs=40)
                client = Client(cluster, set_as_default=False)
            else:
                client = Client(scheduler, set_as_default=False, timeout="10s")
        except (OSError, ValueError) as exc:  # refused, timed out, or not an address
            if cluster is not None:
                cluster.close()
            raise BtfscanError(f"cannot connect to the dask scheduler at {scheduler!r}: {exc}") from None
    sdict = dataclasses.asdict(settings)
    try:
        futures = {}
        for i, (r, req) in enumerate(zip(results, requests)):
            fp = client.submit(_process_task, str(r.capture), str(r.folder), req, sdict, int(threads_per_worker),
                               key=f"btfscan-process-{i}-{r.capture.name}", pure=False)
            fr = client.submit(_reconstruct_task, fp, str(r.folder), req, method, options, int(threads_per_worker),
                               key=f"btfscan-reconstruct-{i}-{r.capture.name}", pure=False)
            futures[fp.key] = (r, "process", fp)
            futures[fr.key] = (r, "reconstruct", fr)
        with client.as_current(), tqdm(total=len(futures), desc="batch", unit="step",
                                       disable=None if progress else True) as bar:
            for fut in as_completed([f for _, _, f in futures.values()]):
                r, step, _ = futures[fut.key]
                try:
                    res = fut.result()
                    setattr(r, step, res["status"])
                    setattr(r, f"{step}_s", float(res["seconds"]))
                except Exception as exc:  # noqa: BLE001 - reported per capture, raised below
                    setattr(r, step, "failed")
                    if r.error is None:
                        r.error = f"{type(exc).__name__}: {exc}" if not isinstance(exc, BtfscanError) else str(exc)
                bar.update(1)
                if report is not None:
                    report(r, step)
    finally:
        if cluster is not None:
            client.close()
            cluster.close()
        elif client is not None and not isinstance(scheduler, Client):
            client.close()
    failed = [r for r in results if r.error]
    if failed:
        raise BtfscanError("; ".join(f"{r.capture}: {r.error}" for r in failed))
    return results

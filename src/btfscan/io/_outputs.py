"""Safe outputs: btfscan never replaces what it did not write.

Every output (an image set, an export folder, a capture folder, a report
folder, a single file) is written under ``<name>.partial`` and renamed into
place when complete (see ``docs/conventions.md``, "Outputs"). Before a command
starts, :func:`prepare_output` decides whether the target name may be used:

- nothing there, or an empty folder: yes;
- something there and ``force`` not given: refused;
- ``force`` given: replaced only when btfscan wrote it (an image set with
  btfscan's ``format`` attribute, an export folder with its ``btfscan-*.json``
  sidecar (``btfscan-utia.json`` of the UTIA export), a
  capture folder with its rig file, a report folder with btfscan's report page,
  a plain file for a file output); anything else is refused, naming it.

A ``<name>.partial`` left by a killed run is removed and never counts as an
existing output. :func:`commit_output` moves the finished ``.partial`` into
place; an old output is first renamed aside, so at no moment does a half-deleted
output stand at the target name.

>>> import tempfile, os
>>> d = tempfile.mkdtemp()
>>> target = os.path.join(d, "notes")
>>> os.mkdir(target); open(os.path.join(target, "mine.txt"), "w").close()
>>> prepare_output(target, force=True, kind="export")
Traceback (most recent call last):
...
btfscan._errors.BtfscanError: ...notes: exists and was not written by btfscan (no btfscan-utia.json ...); refusing ...
>>> os.path.exists(os.path.join(target, "mine.txt"))
True
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from btfscan._errors import BtfscanError

#: Suffix of an output being written (renamed to the final name when complete).
PARTIAL_SUFFIX = ".partial"
#: Suffix under which a replaced output waits for its removal.
REPLACED_SUFFIX = ".replaced"
#: The kinds of output :func:`prepare_output` knows, with what marks them as btfscan's.
OUTPUT_KINDS = ("imageset", "export", "capture", "report", "file")

IMAGESET_FORMAT = "btfscan-imageset"
EXPORT_SIDECAR = "btfscan-utia.json"
CAPTURE_RIG_FILE = "rig.toml"
REPORT_PAGE = "index.html"
REPORT_TITLE = "<title>btfscan process report</title>"

_MARK = {
    "imageset": "no zarr.json with format 'btfscan-imageset'",
    "export": f"no {EXPORT_SIDECAR} or other btfscan-*.json sidecar",
    "capture": f"no {CAPTURE_RIG_FILE}",
    "report": f"no btfscan {REPORT_PAGE}",
    "file": "a folder, not a file",
}


def partial_path(path: str | os.PathLike) -> Path:
    """The name an output is written under until it is complete: ``<path>.partial``."""
    return Path(str(path) + PARTIAL_SUFFIX)


def _read_json(path: Path) -> object:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return None


def is_btfscan_output(path: str | os.PathLike, *, kind: str) -> bool:
    """Whether ``path`` holds an output of ``kind`` that btfscan wrote (see the module docstring)."""
    p = Path(path)
    if kind not in OUTPUT_KINDS:
        raise BtfscanError(f"output kind must be one of {', '.join(OUTPUT_KINDS)}, got {kind!r}")
    if kind == "file":
        return p.is_file()
    if not p.is_dir():
        return False
    if kind == "imageset":
        meta = _read_json(p / "zarr.json")
        return isinstance(meta, dict) and isinstance(meta.get("attributes"), dict) and (
            meta["attributes"].get("format") == IMAGESET_FORMAT)
    if kind == "export":  # the UTIA export's sidecar, or another export's btfscan-*.json sidecar
        for side in sorted(p.glob("btfscan-*.json")):
            meta = _read_json(side)
            fmt = meta.get("format") if isinstance(meta, dict) else None
            if isinstance(fmt, str) and (fmt == "utia-btf" or fmt.startswith("btfscan-")):
                return True
        return False
    if kind == "capture":
        return (p / CAPTURE_RIG_FILE).is_file()
    try:
        with open(p / REPORT_PAGE, encoding="utf-8") as fh:
            return REPORT_TITLE in fh.read(4096)
    except (OSError, UnicodeDecodeError):
        return False


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


def _is_empty_dir(p: Path) -> bool:
    return p.is_dir() and not p.is_symlink() and not any(p.iterdir())


def check_output(path: str | os.PathLike, *, force: bool, kind: str) -> Path:
    """Refuse ``path`` as an output of ``kind`` unless it is free or (with ``force``) btfscan's own.

    Changes nothing on disk; returns ``path`` as a :class:`~pathlib.Path`. Raises
    :class:`btfscan.BtfscanError` naming the path when it may not be written.
    """
    p = Path(path)
    if kind not in OUTPUT_KINDS:
        raise BtfscanError(f"output kind must be one of {', '.join(OUTPUT_KINDS)}, got {kind!r}")
    if not (p.exists() or p.is_symlink()) or _is_empty_dir(p):
        return p
    if not force:
        raise BtfscanError(f"{p}: exists (use --force to replace it)")
    if p.is_symlink() or not is_btfscan_output(p, kind=kind):
        raise BtfscanError(f"{p}: exists and was not written by btfscan ({_MARK[kind]}); "
                           "refusing to replace it, choose another output name")
    return p


def prepare_output(path: str | os.PathLike, *, force: bool, kind: str) -> Path:
    """Check ``path`` (:func:`check_output`), clear what a killed run left, and return the ``.partial`` name.

    The caller writes its output under the returned name (created here when ``kind``
    is a folder kind) and finishes with :func:`commit_output`.
    """
    p = check_output(path, force=force, kind=kind)
    part = partial_path(p)
    for stale in (part, Path(str(p) + REPLACED_SUFFIX)):
        if stale.exists() or stale.is_symlink():
            _remove(stale)
    part.parent.mkdir(parents=True, exist_ok=True)
    if kind != "file":
        part.mkdir()
    return part


def commit_output(partial: str | os.PathLike, path: str | os.PathLike, *, force: bool, kind: str) -> Path:
    """Move the finished ``partial`` to ``path``, replacing an old output only as :func:`check_output` allows.

    The old output is renamed aside first and removed after the rename, so an
    interruption leaves either the old or the new output at ``path``, never a mix.
    """
    part, p = Path(partial), Path(path)
    check_output(p, force=force, kind=kind)
    old = None
    if p.exists() or p.is_symlink():
        old = Path(str(p) + REPLACED_SUFFIX)
        if old.exists() or old.is_symlink():
            _remove(old)
        os.replace(p, old)
    os.replace(part, p)
    if old is not None:
        _remove(old)
    return p


__all__ = [
    "OUTPUT_KINDS",
    "PARTIAL_SUFFIX",
    "check_output",
    "commit_output",
    "is_btfscan_output",
    "partial_path",
    "prepare_output",
]

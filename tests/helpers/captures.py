"""Test-only capture folders."""

from __future__ import annotations

from pathlib import Path


def linked_capture(src: Path, dst: Path) -> Path:
    """Another capture folder of the same recording: ``dst`` with a symbolic link per file of ``src``
    (the stage cache, keyed by the resolved files, holds its stages as it holds the original's;
    replace a link by a copy before editing that file)."""
    for p in sorted(src.rglob("*")):
        q = dst / p.relative_to(src)
        if p.is_dir():
            q.mkdir(parents=True, exist_ok=True)
        else:
            q.parent.mkdir(parents=True, exist_ok=True)
            q.symlink_to(p)
    return dst

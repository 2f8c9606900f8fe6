"""Stage cache: each stage's result is stored under the output's working area, keyed by a hash
of its inputs and settings, so an interrupted run resumes and a changed setting reruns only the
stages that depend on it (``docs/processing.md``).

A key is the SHA-256 of a canonical JSON of the stage name, its settings, fingerprints of the
input files (path, size, modification time) and the keys of the upstream stages it uses.

>>> import tempfile
>>> c = StageCache(tempfile.mkdtemp())
>>> k = c.key("demo", {"a": 1})
>>> c.load(k) is None
True
>>> c.save(k, {"x": np.arange(3)}, {"note": "hi"})
>>> arrays, meta = c.load(k); arrays["x"].tolist(), meta["note"]
([0, 1, 2], 'hi')
>>> c.key("demo", {"a": 1}) == k, c.key("demo", {"a": 2}) == k
(True, False)
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from btfscan import __version__


def _default(o: Any):
    if isinstance(o, np.ndarray):
        return {"__nd__": hashlib.sha256(np.ascontiguousarray(o).tobytes()).hexdigest(), "shape": o.shape,
                "dtype": str(o.dtype)}
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "to_dict"):
        return o.to_dict()
    raise TypeError(f"cannot hash {type(o).__name__}")


def file_fingerprint(path: str | os.PathLike) -> dict:
    """Identity of an input file for cache keys: resolved path, size and mtime (ns)."""
    p = Path(path)
    st = p.stat()
    return {"path": str(p.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def stage_key(stage: str, *, files: dict[str, Any] | None = None, settings: dict | None = None,
              **inputs: Any) -> str:
    """The cache key of one pipeline stage, the one way every stage makes its key.

    ``files``: name -> input file (or list of files), entered by :func:`file_fingerprint`;
    ``settings``: the stage's part of the settings (``ProcessSettings.subset``); ``inputs``:
    everything else the result depends on (upstream stage keys, calibration, rig values).

    >>> stage_key("demo", settings={"a": 1}, upstream="x") == stage_key("demo", upstream="x", settings={"a": 1})
    True
    >>> stage_key("demo", settings={"a": 1}) == stage_key("demo", settings={"a": 2})
    False
    """
    d = dict(inputs)
    for name, f in (files or {}).items():
        d[name] = [file_fingerprint(p) for p in f] if isinstance(f, (list, tuple)) else file_fingerprint(f)
    if settings is not None:
        d["settings"] = settings
    return StageCache.key(stage, d)


class StageCache:
    """Results of pipeline stages, one folder per key: ``arrays.npz`` and ``meta.json``."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.hits: list[str] = []
        self.misses: list[str] = []

    @staticmethod
    def key(stage: str, inputs: dict, *, version: str = __version__) -> str:
        """The key of a stage's result: ``stage-<hash>`` of the stage, the btfscan ``version`` that
        computes it (a result of another version is not reused: the code may have changed) and
        ``inputs``."""
        blob = json.dumps({"stage": stage, "btfscan": version, **inputs}, sort_keys=True, default=_default)
        return f"{stage}-{hashlib.sha256(blob.encode()).hexdigest()[:24]}"

    def _dir(self, key: str) -> Path:
        return self.root / key

    def load(self, key: str) -> tuple[dict[str, np.ndarray], dict] | None:
        d = self._dir(key)
        if not (d / "done").exists():
            self.misses.append(key)
            return None
        with np.load(d / "arrays.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads((d / "meta.json").read_text())
        self.hits.append(key)
        return arrays, meta

    def save(self, key: str, arrays: dict[str, np.ndarray], meta: dict | None = None) -> None:
        """Write atomically: a temporary folder renamed into place, marked by a ``done`` file."""
        d = self._dir(key)
        tmp = d.with_name(d.name + ".tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        np.savez(tmp / "arrays.npz", **{k: np.asarray(v) for k, v in arrays.items()})
        (tmp / "meta.json").write_text(json.dumps(meta or {}, default=_default))
        (tmp / "done").write_text("")
        if d.exists():
            shutil.rmtree(d)
        os.replace(tmp, d)

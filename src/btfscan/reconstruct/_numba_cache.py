"""Keep numba's on-disk kernel cache (``cache=True``) right for kernels that span modules.

numba keys a cached kernel by the timestamp of the file that defines it, but a kernel
compiles in the kernels it calls, which may live in other files: after an edit of one of
those, the cached machine code would be stale. :func:`flush_if_changed` records the
timestamps of a module's dependencies next to its cache and empties the module's cache
when one of them changed, so the next call compiles afresh.
"""

from __future__ import annotations

import json
import os
import sys

from numba.core.registry import CPUDispatcher


def _stamp(module_names: tuple[str, ...]) -> str:
    files = [sys.modules[m].__file__ for m in module_names]
    return json.dumps([[os.path.basename(f), os.stat(f).st_mtime_ns, os.stat(f).st_size] for f in files])


def flush_if_changed(module_name: str, depends_on: tuple[str, ...]) -> None:
    """Empty the cache of every cached numba kernel of ``module_name`` if a module in
    ``depends_on`` (already imported) changed since the kernels were cached. Never raises:
    at worst the cache is left as numba keeps it."""
    try:
        module = sys.modules[module_name]
        kernels = [v for v in vars(module).values()
                   if isinstance(v, CPUDispatcher) and getattr(v, "_cache", None) is not None
                   and v.__module__ == module_name]
        if not kernels:
            return
        stamp = _stamp(depends_on)
        record = os.path.join(kernels[0]._cache.cache_path, f"{module_name.rsplit('.', 1)[-1]}.deps.json")
        try:
            with open(record) as fh:
                if fh.read() == stamp:
                    return
        except OSError:
            pass
        for k in kernels:
            k._cache.flush()
        tmp = f"{record}.{os.getpid()}.tmp"
        with open(tmp, "w") as fh:
            fh.write(stamp)
        os.replace(tmp, record)
    except Exception:  # noqa: BLE001 - a cache helper must never break an import
        return

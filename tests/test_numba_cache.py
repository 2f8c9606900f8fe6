"""numba's kernel cache stays right when a kernel calls kernels of another module."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap


def _run(root, module: str) -> str:
    env = dict(os.environ, PYTHONPATH=str(root))
    env.pop("NUMBA_CACHE_DIR", None)
    code = f"import {module} as m; print(m.g(1))"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True).stdout.strip()


def test_a_changed_callee_module_recompiles_the_caller(tmp_path):
    pkg = tmp_path / "nbpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    a = pkg / "a.py"
    a.write_text("import numba\n\n@numba.njit(cache=True)\ndef f(x):\n    return x + 1\n")
    body = textwrap.dedent("""\
        import numba
        from nbpkg.a import f
        from btfscan.reconstruct import flush_if_changed

        @numba.njit(cache=True)
        def g(x):
            return f(x) * 2
        """)
    (pkg / "b.py").write_text(body + '\nflush_if_changed(__name__, ("nbpkg.a",))\n')
    (pkg / "c.py").write_text(body)  # the same kernel without the check
    assert _run(tmp_path, "nbpkg.b") == "4" and _run(tmp_path, "nbpkg.c") == "4"
    a.write_text(a.read_text().replace("x + 1", "x + 2"))
    st = a.stat()
    os.utime(a, ns=(st.st_atime_ns, st.st_mtime_ns + 2 * 10**9))
    assert _run(tmp_path, "nbpkg.c") == "4"  # numba alone keeps the stale kernel
    assert _run(tmp_path, "nbpkg.b") == "6"  # flushed and recompiled

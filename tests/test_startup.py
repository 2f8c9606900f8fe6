"""Starting the command line imports no stage's dependencies: ``btfscan --help`` and ``--version``
load argparse and the standard library only (the commands import what they need when they run)."""

from __future__ import annotations

import subprocess
import sys

import pytest

HEAVY = ("numpy", "scipy", "zarr", "numba", "cv2", "av", "dask", "distributed", "PIL", "tqdm", "trimesh")


def _imported(*args: str) -> tuple[set[str], str]:
    """Top-level names of every module ``python -X importtime -m btfscan ARGS`` imported, and its stdout."""
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "btfscan", *args], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    names = {line.split("|")[-1].strip().split(".")[0] for line in r.stderr.splitlines()
             if line.startswith("import time:") and "|" in line}
    assert "btfscan" in names  # the listing is real
    return names, r.stdout


@pytest.mark.parametrize("args", [("--help",), ("--version",)])
def test_start_up_imports_no_stage_dependencies(args):
    names, out = _imported(*args)
    assert not names & set(HEAVY), sorted(names & set(HEAVY))
    assert ("usage: btfscan" in out) if args == ("--help",) else out.startswith("btfscan ")


def test_help_lists_every_command():
    _, out = _imported("--help")
    for cmd in ("simulate", "process", "reconstruct", "batch", "evaluate", "render", "export", "demo"):
        assert f"    {cmd} " in out or f"    {cmd}\n" in out, cmd

"""Readers that never crash: a short fuzz profile of every reader (``make fuzz`` runs the long one,
``tests/fuzz.py``), damaged stores that must be refused, and one kill of a running command."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from btfscan import BtfscanError
from tests import fuzz

# cases per target in `make test` (FUZZ_CASES=... for more)
CASES = int(os.environ.get("FUZZ_CASES", "12"))


@pytest.fixture(scope="module")
def templates(tmp_path_factory) -> fuzz.Templates:
    return fuzz.Templates(tmp_path_factory.mktemp("fuzz"))


@pytest.mark.parametrize("target", sorted(fuzz.TARGETS))
def test_reader_never_crashes(target, templates):
    r = fuzz.run_target(target, CASES, templates=templates)
    assert r.crashes == [] and r.slow == 0
    assert r.cases >= CASES // 2  # the cases really ran
    assert r.rejected > 0  # and the mutations reach the readers' checks


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_store_whose_complete_flag_lies_is_refused(templates, tmp_path):
    from btfscan.io import open_imageset

    p = _copy(templates.store(), tmp_path / "s.zarr")
    assert open_imageset(p).image(0).shape == (4, 5, 3)
    chunk = next(f for f in sorted((p / "images").rglob("*")) if f.is_file() and f.name != "zarr.json")
    chunk.unlink()  # "complete" still says true: without the check zarr reads zeros there
    with pytest.raises(BtfscanError, match=r"s\.zarr.*'images'.*chunk"):
        open_imageset(p)


def test_store_with_nan_directions_is_refused(templates, tmp_path):
    import zarr

    from btfscan.io import open_imageset

    p = _copy(templates.store(), tmp_path / "s.zarr")
    g = zarr.open_group(str(p), mode="a")
    d = g["directions"][...]
    d[3, 1] = np.nan
    g["directions"][...] = d
    with pytest.raises(BtfscanError, match=r"'directions' row 3 is not finite"):
        open_imageset(p)


def test_corrupt_chunk_names_the_array(templates, tmp_path):
    from btfscan.io import open_imageset

    p = _copy(templates.store(), tmp_path / "s.zarr")
    chunk = next(f for f in sorted((p / "images").rglob("*")) if f.is_file() and f.name != "zarr.json")
    chunk.write_bytes(b"\x00garbage" * 4)
    ds = open_imageset(p)
    with pytest.raises(BtfscanError, match=r"s\.zarr: array 'images' unreadable"):
        ds.texels(slice(0, 4), slice(0, 5))


def test_brdf_with_nan_is_refused(templates, tmp_path):
    from btfscan.io import read_utia_brdf

    b = bytearray(templates.brdf())
    b[8 * 100: 8 * 101] = np.float64(np.nan).tobytes()
    (tmp_path / "x.brdf").write_bytes(bytes(b))
    with pytest.raises(BtfscanError, match=r"x\.brdf: 1 values are negative, NaN or infinite"):
        read_utia_brdf(tmp_path / "x.brdf")


def test_a_png_bomb_in_a_utia_folder_is_refused_from_its_header(templates, tmp_path):
    """A PNG whose header declares 9000×9000 pixels: OpenCV decodes such a file (a few hundred kB
    of zeros when complete) for ≈ 12 s into 243 MB; the reader refuses it from the header."""
    from btfscan.io import import_utia

    src = _copy(templates.utia_folder(), tmp_path / "u")
    bomb = fuzz.png_bomb(sorted(src.rglob("*.png"))[1], 9000)
    with pytest.raises(BtfscanError, match=rf"{bomb.name}: the PNG header says 9000×9000 pixels"):
        import_utia(src, tmp_path / "o.zarr", progress=False, workers=1)
    assert not (tmp_path / "o.zarr").exists()


def test_slow_cases_are_read_again(templates, tmp_path):
    """A case over the limit is timed again on the same input (kept for profiling): slow when the
    rerun is over the limit too, a stall of the machine when it is not."""
    slow_before = fuzz.SLOW_S
    try:
        fuzz.SLOW_S = 0.0  # every case is "over the limit", and so is every rerun
        r = fuzz.run_target("chart-file", 3, templates=templates, keep=tmp_path)
    finally:
        fuzz.SLOW_S = slow_before
    assert r.cases == 3 and r.slow == 3 and r.stalls == 0 and len(r.slowest) == 3
    kept = [Path(k[3]) for k in r.slowest]
    assert all((k / "chart.toml").is_file() for k in kept)  # the input of each case, to profile


def test_a_killed_reconstruct_leaves_nothing_that_looks_complete(tmp_path, run_cli):
    """One SIGKILL of `btfscan reconstruct` mid-write: only a .partial stays; the rerun succeeds and
    equals a clean run (``make fuzz`` kills every writing command many times)."""
    from btfscan.io import open_imageset
    from btfscan.reconstruct import reconstruct

    slices = fuzz.tiny_slices(tmp_path / "s.zarr")
    out = tmp_path / "b.zarr"
    argv = ["reconstruct", str(slices), "--method", "additive", "--quiet", "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "btfscan", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    partial = Path(str(out) + ".partial")
    t0 = time.monotonic()
    while not partial.exists() and proc.poll() is None and time.monotonic() - t0 < 60:
        time.sleep(0.002)
    proc.kill()
    proc.wait()
    killed_while_writing = partial.exists() and not out.exists()
    if killed_while_writing:
        with pytest.raises(BtfscanError, match="interrupted"):
            open_imageset(out)
    assert run_cli(argv + (["--force"] if out.exists() else [])) == 0
    reconstruct(slices, tmp_path / "clean.zarr", method="additive", progress=False)
    assert fuzz.same_output(out, tmp_path / "clean.zarr")
    assert killed_while_writing or proc.returncode == 0

"""Shared fixtures: a writer of small BTF stores, the command line, and a small simulated capture
processed once per test session."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from btfscan.geometry import btf_directions
from btfscan.io import write_imageset


def _write_btf(path, images, directions=None, **kw) -> Path:
    """An image set of kind ``btf``: on the UTIA 81×81 directions by default (sampling ``utia81``
    when there are 6561 of them, else ``custom``), float32 unless ``dtype`` says otherwise."""
    d = btf_directions() if directions is None else np.asarray(directions)
    kw.setdefault("kind", "btf")
    kw.setdefault("sampling", "utia81" if len(d) == 6561 else "custom")
    kw.setdefault("dtype", "float32")
    return write_imageset(path, images, d, **kw)


@pytest.fixture(scope="session")
def write_btf() -> Callable[..., Path]:
    """``write_btf(path, images, directions=None, **write_imageset_options) -> path``."""
    return _write_btf


@pytest.fixture(scope="session")
def run_cli() -> Callable[[list[str]], int]:
    """The ``btfscan`` command line in process, for the tests of a command: ``run_cli(argv) -> exit status``."""
    from btfscan.cli import main

    return main


@pytest.fixture(scope="session")
def processed_capture(tmp_path_factory) -> tuple[Path, Path]:
    """(capture folder, slice set): fabric38 on the virtual gantry, 60 frames a turn at 480×270 (every
    frame-selection rule applies, quickly) with an 8×8 truth reference, and ``btfscan process`` of it
    (with ``--report``, written next to the slice set as ``report/``)."""
    from btfscan.process import ProcessSettings, process_capture
    from btfscan.simulate import GantrySettings, simulate

    root = tmp_path_factory.mktemp("processed-capture")
    cap = root / "cap"
    simulate("fabric38", cap, settings=GantrySettings(seconds_per_slice=4, fps=15, resolution=(480, 270),
                                                      truth_size=8, seed=5, workers=2), progress=False)
    # with its HTML report (root / "report"), which the demo's test shows
    out = process_capture(cap, root / "s.zarr", report=root / "report",
                          settings=ProcessSettings(plane_frames_per_slice=4, plane_fit_size=48), progress=False)
    return cap, out


#: Debian's chromium (installed by ``make browser``); Playwright drives it, it cannot download its own.
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox", "--no-first-run", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--disable-quic", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
]


@pytest.fixture(scope="session")
def chromium():
    """A headless chromium (WebGL2 through SwiftShader) shared by the session's browser tests."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@pytest.fixture
def page(chromium):
    """A fresh browser page (its own context: no shared cookies or storage between tests)."""
    context = chromium.new_context(viewport={"width": 1024, "height": 768})
    pg = context.new_page()
    yield pg
    context.close()

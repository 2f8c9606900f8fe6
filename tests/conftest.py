"""Shared fixtures: a writer of small BTF stores, the command line, and a small simulated capture
processed once per test session."""

from __future__ import annotations

import dataclasses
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


#: the processing settings of the session's tiny captures (``tiny_capture``)
TINY_SETTINGS = {"plane_frames_per_slice": 4, "plane_fit_size": 48}
#: their registered crop (rig.toml ``board.crop_px``): 8 crop pixels per truth texel
TINY_CROP_PX = 64


def _tiny_capture(root: Path, codec: str, container: str, video_range: str, **gantry) -> tuple[Path, Path]:
    from btfscan.io import load_rig, save_rig
    from btfscan.process import ProcessSettings, process_capture
    from btfscan.simulate import GantrySettings, simulate

    cap = simulate("fabric38", root / "cap", settings=GantrySettings(
        seconds_per_slice=4, fps=15, resolution=(320, 180), truth_size=8, seed=5, workers=1, codec=codec,
        container=container, video_range=video_range, light_stills=0, **gantry), progress=False)
    # the owner of the rig chooses the crop's sampling: 64 px over the 22.4-mm crop keeps every
    # stage and the reconstruction small
    rig = load_rig(cap / "rig.toml")
    (cap / "rig.toml").unlink()
    save_rig(dataclasses.replace(rig, board=dataclasses.replace(rig.board, crop_px=TINY_CROP_PX)), cap / "rig.toml")
    out = process_capture(cap, root / "s.zarr", settings=ProcessSettings(**TINY_SETTINGS), progress=False, workers=1)
    return cap, out


@pytest.fixture(scope="session")
def tiny_capture(tmp_path_factory) -> Callable[..., tuple[Path, Path]]:
    """``tiny_capture(codec, container, video_range, **gantry_settings) -> (capture folder, slice
    set)``: fabric38 on the virtual gantry in that video format (and those ``GantrySettings``),
    60 frames a turn at 320×180 without light stills, an 8×8 truth reference and a 64-px crop,
    processed; each simulated and processed once a session (per worker: tests sharing a capture
    share an ``xdist_group``)."""
    made: dict[tuple, tuple[Path, Path]] = {}

    def get(codec: str, container: str, video_range: str, **gantry) -> tuple[Path, Path]:
        key = (codec, container, video_range, *sorted(gantry.items()))
        if key not in made:
            made[key] = _tiny_capture(tmp_path_factory.mktemp(f"tiny-{codec}-{container}-{video_range}"),
                                      codec, container, video_range, **gantry)
        return made[key]

    return get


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

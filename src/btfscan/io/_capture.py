"""The capture folder: what a user of the rig brings home (paper §IV-A, §IV-B; ``docs/capture-format.md``).

A capture folder holds a rig file ``rig.toml`` (what the owner of the rig knows and writes by
hand; its schema is :mod:`btfscan.io._rig`), the eight slice videos, a camera-calibration
recording, ``targets/`` (the black reference material's BRDF in the UTIA BRDF layout and the
colour chart's values) and, for simulated captures only, ``truth/`` (:mod:`btfscan.io._truth`).

Board frame (mm): origin on the rotation axis in the plane of the white border, +z up (towards
the arms), +y towards the orientation dot ("top"), +x to the right seen from above. The sample
lies (slightly tilted) a little below this plane; its own frame is the sample frame of
``docs/conventions.md``.

>>> c = load_chart()
>>> (c.rows, c.cols), c.names[0]
((4, 6), 'dark skin')
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from btfscan._errors import BtfscanError
from btfscan.io._rig import Chart, Rig, load_rig
from btfscan.io._schema import MISSING, TableReader

CHART_FORMAT = "btfscan-chart"


# --------------------------------------------------------------------------------------------
# chart data


@dataclass(frozen=True)
class ChartData:
    """Reference values of the colour chart: ``rgb`` (rows·cols, 3) linear sRGB albedos."""

    name: str
    rows: int
    cols: int
    names: tuple[str, ...]
    rgb: np.ndarray

    def patch_centers_mm(self, chart: Chart) -> np.ndarray:
        """(rows·cols, 2) board-frame centres of the patches for placement ``chart`` (row 0 at max y)."""
        pitch = chart.patch_mm + chart.gap_mm
        r, c = np.divmod(np.arange(self.rows * self.cols), self.cols)
        x = chart.center_mm[0] + (c - (self.cols - 1) / 2) * pitch
        y = chart.center_mm[1] + ((self.rows - 1) / 2 - r) * pitch
        return np.column_stack([x, y])


def default_chart_path() -> Path:
    """The chart shipped with btfscan (``btfscan/data/chart.toml``)."""
    return Path(__file__).resolve().parent.parent / "data" / "chart.toml"


def load_chart(path: str | os.PathLike | None = None) -> ChartData:
    """Read a chart file (default: the shipped chart)."""
    path = Path(path) if path is not None else default_chart_path()
    try:
        with open(path, "rb") as fh:
            d = tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise BtfscanError(f"{path}: cannot read chart file: {exc}") from None
    t = TableReader(d, "", str(path))
    if t.string("format") != CHART_FORMAT:
        raise t.err("format", repr(CHART_FORMAT), d.get("format"))
    rows = t.number("rows", lo=1, hi=100, integer=True)
    cols = t.number("cols", lo=1, hi=100, integer=True)
    patches = t.raw("patches", MISSING, "an array of [[patches]] tables")
    if not isinstance(patches, list) or len(patches) != rows * cols:
        raise t.err("patches", f"{rows * cols} [[patches]] tables", len(patches) if isinstance(patches, list) else patches)
    rgb = np.zeros((rows * cols, 3))
    names = [""] * (rows * cols)
    for k, pd in enumerate(patches):
        p = TableReader(pd, f"patches[{k}]", str(path))
        r = p.number("row", lo=0, hi=rows - 1, integer=True)
        c = p.number("col", lo=0, hi=cols - 1, integer=True)
        names[r * cols + c] = p.string("name")
        rgb[r * cols + c] = p.vector("rgb", 3, lo=0, hi=1)
    return ChartData(name=str(d.get("name", path.stem)), rows=rows, cols=cols, names=tuple(names), rgb=rgb)


# --------------------------------------------------------------------------------------------
# capture folder


@dataclass(frozen=True)
class Capture:
    """A capture folder with every path resolved and checked to exist."""

    root: Path
    rig: Rig
    videos: tuple[Path, ...]  # one per rig.slices entry, recording order
    calibration: tuple[Path, ...]  # PNG stills (kind "stills") or the one video (kind "video")
    black_brdf: Path
    chart: Path
    truth: Path | None  # truth/ folder if present (simulated captures)

    def video_of(self, name: str) -> Path:
        for s, p in zip(self.rig.slices, self.videos):
            if s.name == name:
                return p
        raise BtfscanError(f"{self.root}: no slice named {name!r}; slices: {[s.name for s in self.rig.slices]}")

    def load_chart(self) -> ChartData:
        return load_chart(self.chart)

    def load_black_brdf(self):
        from btfscan.io._utia_brdf import read_utia_brdf

        return read_utia_brdf(self.black_brdf)


def load_capture(path: str | os.PathLike) -> Capture:
    """Open a capture folder: read ``rig.toml`` and resolve and check every file it names."""
    root = Path(path)
    if not root.is_dir():
        raise BtfscanError(f"{root}: capture folder not found")
    rig = load_rig(root / "rig.toml")

    def need(rel: str, field_name: str) -> Path:
        p = (root / rel).resolve()
        if not p.exists():
            raise BtfscanError(f"{root / 'rig.toml'}: field '{field_name}': file {rel!r} does not exist in the capture folder")
        return p

    videos = tuple(need(s.video, f"slices[{k}].video") for k, s in enumerate(rig.slices))
    cal = need(rig.calibration.path, "calibration.path")
    if rig.calibration.kind == "stills":
        if not cal.is_dir():
            raise BtfscanError(f"{root / 'rig.toml'}: field 'calibration.path': expected a folder of stills, got a file")
        stills = tuple(sorted(p for p in cal.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif", ".tiff")))
        if not stills:
            raise BtfscanError(f"{root / 'rig.toml'}: field 'calibration.path': folder {rig.calibration.path!r} has no images")
    else:
        stills = (cal,)
    truth = root / "truth"
    return Capture(root=root.resolve(), rig=rig, videos=videos, calibration=stills,
                   black_brdf=need(rig.black.brdf, "black.brdf"), chart=need(rig.chart.file, "chart.file"),
                   truth=truth.resolve() if truth.is_dir() else None)

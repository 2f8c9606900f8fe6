"""The capture folder: what a user of the rig brings home (SPEC §1, §3; docs/capture-format.md).

A capture folder holds a rig file ``rig.toml`` (what the owner of the rig knows and writes by
hand), the eight slice videos, a camera-calibration recording, ``targets/`` (the black reference
material's BRDF in the UTIA BRDF layout and the colour chart's values) and, for simulated
captures only, ``truth/``.

Board frame (mm): origin on the rotation axis in the plane of the white border, +z up (towards
the arms), +y towards the orientation dot ("top"), +x to the right seen from above. The sample
lies (slightly tilted) a little below this plane; its own frame is the SPEC §2 sample frame.

>>> import tempfile, os
>>> rig = default_rig()
>>> d = tempfile.mkdtemp()
>>> p = save_rig(rig, os.path.join(d, "rig.toml"))
>>> load_rig(p) == rig
True
>>> [s.name for s in rig.slices][:3]
['axial_30_30', 'axial_65_30', 'diagonal_65_30']
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from btfscan.geometry._rig import DEFAULT_ARM_OFFSET_DEG
import tomli_w

from btfscan._errors import BtfscanError
from btfscan.geometry import SliceKind, SliceSpec

RIG_FORMAT = "btfscan-rig"
RIG_VERSION = 1
CHART_FORMAT = "btfscan-chart"
RESPONSES = ("srgb", "gamma2.2", "linear")
ROTATIONS = ("ccw", "cw")
CALIBRATION_KINDS = ("stills", "video")
_MISSING = object()


# --------------------------------------------------------------------------------------------
# dataclasses
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Gantry:
    """Arms and LEDs (SPEC §3). Distances are from the board-frame origin, in mm."""

    light_elevations_deg: tuple[float, float] = (30.0, 65.0)  # L1, L2
    camera_elevations_deg: tuple[float, float] = (30.0, 65.0)  # C1, C2
    arm_offset_deg: float = DEFAULT_ARM_OFFSET_DEG  # α: light azimuth when the camera is at φv = 0
    light_distance_mm: float = 250.0  # LED to board origin
    camera_distance_mm: float = 250.0  # camera centre to board origin
    start_camera_azimuth_deg: float = 0.0  # camera azimuth at the start of every slice
    led_beam_deg: float = 20.0  # full beam angle of the LED optics (frosted)


@dataclass(frozen=True)
class Camera:
    """The camera's fixed settings. ``resolution`` is (width, height) in pixels."""

    model: str = "compact camera (Panasonic Lumix DMC-FT3 class)"
    resolution: tuple[int, int] = (1280, 720)
    fps: float = 30.0
    codec: str = "mjpeg"
    response: str = "srgb"  # assumed tone curve of the 8-bit video: srgb | gamma2.2 | linear
    exposure_compensation_ev: float = -0.667
    auto_exposure: bool = True
    fixed_white_balance: bool = True


@dataclass(frozen=True)
class Board:
    """The board around the sample, in board-frame mm (SPEC §3).

    The sample is the square |x|, |y| ≤ sample_size/2 (the opening of the white border); the white
    border is the square ring out to sample_size/2 + border_width; the black reference material
    is the ring from there out to sample_size/2 + border_width + black_width; beyond that is the
    (grey) base plate. The white orientation dot (a disc) lies on the black ring and marks +y.
    The registered crop is the centred square of crop_size_mm sampled with crop_px pixels.
    """

    sample_size_mm: float = 30.0
    border_width_mm: float = 3.0
    black_width_mm: float = 12.0
    dot_center_mm: tuple[float, float] = (0.0, 21.5)
    dot_diameter_mm: float = 3.0
    crop_px: int = 300
    crop_size_mm: float = 22.41  # 300 px at 340 DPI (0.0747 mm)

    @property
    def border_outer_mm(self) -> float:
        return self.sample_size_mm / 2 + self.border_width_mm

    @property
    def black_outer_mm(self) -> float:
        return self.border_outer_mm + self.black_width_mm

    @property
    def crop_pitch_mm(self) -> float:
        return self.crop_size_mm / self.crop_px

    def sample_corners_mm(self) -> np.ndarray:
        """(4, 3) corners of the border's inner edge on the border plane: TL, TR, BR, BL."""
        h = self.sample_size_mm / 2
        return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class Chart:
    """Placement of the colour chart on the board (its values are in ``file``)."""

    file: str = "targets/chart.toml"
    center_mm: tuple[float, float] = (0.0, -24.0)
    patch_mm: float = 1.8  # side of one square patch
    gap_mm: float = 0.25  # black gap between patches


@dataclass(frozen=True)
class BlackReference:
    """The black reference material beyond the white border; its BRDF (UTIA BRDF binary)."""

    brdf: str = "targets/black.brdf"


@dataclass(frozen=True)
class Calibration:
    """The calibration recording: a planar checkerboard seen from several poses."""

    kind: str = "stills"  # stills: a folder of PNG images; video: one video file
    path: str = "calibration"
    inner_corners: tuple[int, int] = (9, 6)  # (columns, rows) of inner corners
    square_mm: float = 5.0


@dataclass(frozen=True)
class SliceEntry:
    """One recorded slice, in recording order."""

    name: str
    kind: str  # axial | diagonal
    light_elevation_deg: float
    camera_elevation_deg: float
    video: str
    camera_rotation: str = "ccw"  # direction of the camera arm seen from above (ccw: φv increases)

    def spec(self, arm_offset_deg: float) -> SliceSpec:
        return SliceSpec(SliceKind(self.kind), self.light_elevation_deg, self.camera_elevation_deg, arm_offset_deg)

    @property
    def light_rotation(self) -> str:
        """The light arm's direction: the camera's for axial slices, the opposite for diagonal ones."""
        if self.kind == "axial":
            return self.camera_rotation
        return "cw" if self.camera_rotation == "ccw" else "ccw"


@dataclass(frozen=True)
class Rig:
    """Everything in ``rig.toml``. Build with :func:`default_rig`, read with :func:`load_rig`."""

    gantry: Gantry = field(default_factory=Gantry)
    camera: Camera = field(default_factory=Camera)
    board: Board = field(default_factory=Board)
    chart: Chart = field(default_factory=Chart)
    black: BlackReference = field(default_factory=BlackReference)
    calibration: Calibration = field(default_factory=Calibration)
    slices: tuple[SliceEntry, ...] = ()
    name: str = "btfscan portable gantry"
    notes: str = ""

    def slice_specs(self) -> list[SliceSpec]:
        """SliceSpec of every slice, in recording order."""
        return [s.spec(self.gantry.arm_offset_deg) for s in self.slices]

    def canonical_index(self, entry: SliceEntry) -> int:
        """Index 0–7 of a slice in :func:`btfscan.geometry.rig_slices` order (2·pair + kind)."""
        lo, hi = self.gantry.light_elevations_deg
        clo, chi = self.gantry.camera_elevations_deg
        ti = 0 if math.isclose(entry.light_elevation_deg, lo) else 1
        tv = 0 if math.isclose(entry.camera_elevation_deg, clo) else 1
        return 2 * (2 * ti + tv) + (0 if entry.kind == "axial" else 1)


def recording_order(*, gantry: Gantry | None = None, video_dir: str = "videos") -> tuple[SliceEntry, ...]:
    """The paper's recording order: 4 LED switches, 2 gear changes, 1 camera move (paper §IV-B).

    Camera low elevation C1 first: axial L1, axial L2, (gears) diagonal L2, diagonal L1; then the
    camera moves to C2: diagonal L1, diagonal L2, (gears) axial L2, axial L1.
    """
    g = gantry or Gantry()
    l1, l2 = g.light_elevations_deg
    c1, c2 = g.camera_elevations_deg
    seq = [("axial", l1, c1), ("axial", l2, c1), ("diagonal", l2, c1), ("diagonal", l1, c1),
           ("diagonal", l1, c2), ("diagonal", l2, c2), ("axial", l2, c2), ("axial", l1, c2)]
    out = []
    for kind, ti, tv in seq:
        name = f"{kind}_{ti:g}_{tv:g}"
        out.append(SliceEntry(name, kind, float(ti), float(tv), f"{video_dir}/{name}.avi"))
    return tuple(out)


def default_rig(**overrides: Any) -> Rig:
    """The nominal rig of SPEC §3 with the default recording order; keyword overrides of Rig fields."""
    rig = Rig(slices=recording_order())
    return dataclasses.replace(rig, **overrides) if overrides else rig


# --------------------------------------------------------------------------------------------
# TOML (de)serialisation with field-naming validation
# --------------------------------------------------------------------------------------------
def _to_toml(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_toml(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_to_toml(v) for v in obj]
    return obj


def rig_to_dict(rig: Rig) -> dict[str, Any]:
    d = {"format": RIG_FORMAT, "version": RIG_VERSION}
    body = _to_toml(rig)
    d["name"] = body.pop("name")
    d["notes"] = body.pop("notes")
    d.update(body)
    return d


def save_rig(rig: Rig, path: str | os.PathLike) -> Path:
    """Write ``rig`` as TOML to ``path`` (via a temporary name); returns the path."""
    validate_rig(rig)
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    header = ("# btfscan rig file: what the owner of the rig knows (docs/capture-format.md).\n"
              "# Lengths in mm, angles in degrees, board frame: origin on the rotation axis in the\n"
              "# border plane, +z up, +y towards the orientation dot.\n")
    with open(tmp, "wb") as fh:
        fh.write(header.encode())
        tomli_w.dump(rig_to_dict(rig), fh)
    os.replace(tmp, path)
    return path


class _Reader:
    """Typed access to a TOML table that names the offending field in every error."""

    def __init__(self, table: Any, where: str, source: str):
        if not isinstance(table, dict):
            raise BtfscanError(f"{source}: {where}: expected a table, got {type(table).__name__}")
        self.t, self.where, self.source = table, where, source
        self.used: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def err(self, key: str, expected: str, got: Any = _MISSING) -> BtfscanError:
        tail = "missing" if got is _MISSING else f"got {got!r}"
        return BtfscanError(f"{self.source}: field '{self._name(key)}': expected {expected}, {tail}")

    def raw(self, key: str, default: Any, expected: str) -> Any:
        self.used.add(key)
        if key not in self.t:
            if default is _MISSING:
                raise self.err(key, expected)
            return default
        return self.t[key]

    def number(self, key: str, default: Any = _MISSING, *, lo: float = -math.inf, hi: float = math.inf,
               lo_open: bool = False, integer: bool = False) -> float:
        kind = "an integer" if integer else "a number"
        rng = f" in {'(' if lo_open else '['}{lo:g}, {hi:g}]" if (lo > -math.inf or hi < math.inf) else ""
        v = self.raw(key, default, kind + rng)
        ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok_type or (not integer and not math.isfinite(v)):
            raise self.err(key, kind + rng, v)
        if v < lo or v > hi or (lo_open and v == lo):
            raise self.err(key, kind + rng, v)
        return int(v) if integer else float(v)

    def string(self, key: str, default: Any = _MISSING, *, choices: tuple[str, ...] | None = None) -> str:
        expected = f"one of {', '.join(repr(c) for c in choices)}" if choices else "a string"
        v = self.raw(key, default, expected)
        if not isinstance(v, str) or (choices and v not in choices) or (not choices and not v and default is _MISSING):
            raise self.err(key, expected, v)
        return v

    def boolean(self, key: str, default: Any = _MISSING) -> bool:
        v = self.raw(key, default, "true or false")
        if not isinstance(v, bool):
            raise self.err(key, "true or false", v)
        return v

    def vector(self, key: str, n: int, default: Any = _MISSING, *, integer: bool = False,
               lo: float = -math.inf, hi: float = math.inf) -> tuple:
        kind = "integers" if integer else "numbers"
        rng = f" in [{lo:g}, {hi:g}]" if (lo > -math.inf or hi < math.inf) else ""
        expected = f"a list of {n} {kind}{rng}"
        v = self.raw(key, default, expected)
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise self.err(key, expected, v)
        out = []
        for x in v:
            good = isinstance(x, int) if integer else isinstance(x, (int, float))
            if isinstance(x, bool) or not good or not (lo <= x <= hi) or (not integer and not math.isfinite(x)):
                raise self.err(key, expected, v)
            out.append(int(x) if integer else float(x))
        return tuple(out)

    def table(self, key: str, required: bool = False) -> "_Reader":
        self.used.add(key)
        if key not in self.t:
            if required:
                raise self.err(key, "a table")
            return _Reader({}, self._name(key), self.source)
        return _Reader(self.t[key], self._name(key), self.source)

    def finish(self) -> None:
        extra = sorted(set(self.t) - self.used)
        if extra:
            raise BtfscanError(f"{self.source}: field '{self._name(extra[0])}': unknown field "
                               f"(expected one of {', '.join(sorted(self.used))})")


def rig_from_dict(d: dict[str, Any], *, source: str = "rig.toml") -> Rig:
    """Validate a parsed rig table and build a :class:`Rig`; BtfscanError names the bad field."""
    top = _Reader(d, "", source)
    fmt = top.string("format", RIG_FORMAT)
    if fmt != RIG_FORMAT:
        raise top.err("format", repr(RIG_FORMAT), fmt)
    top.number("version", RIG_VERSION, lo=1, hi=RIG_VERSION, integer=True)
    dg, dc, db, dch, dcal = Gantry(), Camera(), Board(), Chart(), Calibration()

    g = top.table("gantry")
    gantry = Gantry(
        light_elevations_deg=g.vector("light_elevations_deg", 2, dg.light_elevations_deg, lo=0, hi=89),
        camera_elevations_deg=g.vector("camera_elevations_deg", 2, dg.camera_elevations_deg, lo=0, hi=89),
        arm_offset_deg=g.number("arm_offset_deg", dg.arm_offset_deg, lo=-360, hi=360),
        light_distance_mm=g.number("light_distance_mm", dg.light_distance_mm, lo=20, hi=5000),
        camera_distance_mm=g.number("camera_distance_mm", dg.camera_distance_mm, lo=20, hi=5000),
        start_camera_azimuth_deg=g.number("start_camera_azimuth_deg", dg.start_camera_azimuth_deg, lo=-360, hi=360),
        led_beam_deg=g.number("led_beam_deg", dg.led_beam_deg, lo=1, hi=180),
    )
    g.finish()
    if gantry.light_elevations_deg[0] >= gantry.light_elevations_deg[1]:
        raise g.err("light_elevations_deg", "two increasing elevations [L1, L2]", list(gantry.light_elevations_deg))
    if gantry.camera_elevations_deg[0] >= gantry.camera_elevations_deg[1]:
        raise g.err("camera_elevations_deg", "two increasing elevations [C1, C2]", list(gantry.camera_elevations_deg))

    c = top.table("camera")
    camera = Camera(
        model=c.string("model", dc.model),
        resolution=c.vector("resolution", 2, dc.resolution, integer=True, lo=16, hi=16384),
        fps=c.number("fps", dc.fps, lo=0, hi=1000, lo_open=True),
        codec=c.string("codec", dc.codec, choices=("mjpeg",)),
        response=c.string("response", dc.response, choices=RESPONSES),
        exposure_compensation_ev=c.number("exposure_compensation_ev", dc.exposure_compensation_ev, lo=-5, hi=5),
        auto_exposure=c.boolean("auto_exposure", dc.auto_exposure),
        fixed_white_balance=c.boolean("fixed_white_balance", dc.fixed_white_balance),
    )
    c.finish()

    b = top.table("board")
    board = Board(
        sample_size_mm=b.number("sample_size_mm", db.sample_size_mm, lo=1, hi=500),
        border_width_mm=b.number("border_width_mm", db.border_width_mm, lo=0.1, hi=100),
        black_width_mm=b.number("black_width_mm", db.black_width_mm, lo=0.1, hi=200),
        dot_center_mm=b.vector("dot_center_mm", 2, db.dot_center_mm),
        dot_diameter_mm=b.number("dot_diameter_mm", db.dot_diameter_mm, lo=0.1, hi=50),
        crop_px=b.number("crop_px", db.crop_px, lo=8, hi=8192, integer=True),
        crop_size_mm=b.number("crop_size_mm", db.crop_size_mm, lo=0.1, hi=500),
    )
    b.finish()
    if board.crop_size_mm > board.sample_size_mm:
        raise b.err("crop_size_mm", f"at most sample_size_mm ({board.sample_size_mm:g})", board.crop_size_mm)
    r = math.hypot(*board.dot_center_mm)
    if not (board.border_outer_mm <= max(map(abs, board.dot_center_mm)) - board.dot_diameter_mm / 2
            and r <= board.black_outer_mm * math.sqrt(2)):
        raise b.err("dot_center_mm", "a position on the black ring beyond the white border", list(board.dot_center_mm))

    ch = top.table("chart")
    chart = Chart(
        file=ch.string("file", dch.file),
        center_mm=ch.vector("center_mm", 2, dch.center_mm),
        patch_mm=ch.number("patch_mm", dch.patch_mm, lo=0.05, hi=100),
        gap_mm=ch.number("gap_mm", dch.gap_mm, lo=0, hi=100),
    )
    ch.finish()

    bk = top.table("black")
    black = BlackReference(brdf=bk.string("brdf", BlackReference().brdf))
    bk.finish()

    ca = top.table("calibration")
    calibration = Calibration(
        kind=ca.string("kind", dcal.kind, choices=CALIBRATION_KINDS),
        path=ca.string("path", dcal.path),
        inner_corners=ca.vector("inner_corners", 2, dcal.inner_corners, integer=True, lo=2, hi=100),
        square_mm=ca.number("square_mm", dcal.square_mm, lo=0.1, hi=1000),
    )
    ca.finish()

    raw_slices = top.raw("slices", _MISSING, "an array of [[slices]] tables")
    if not isinstance(raw_slices, list) or not raw_slices:
        raise top.err("slices", "a non-empty array of [[slices]] tables", raw_slices)
    slices = []
    names = set()
    for k, sd in enumerate(raw_slices):
        s = _Reader(sd, f"slices[{k}]", source)
        entry = SliceEntry(
            name=s.string("name"),
            kind=s.string("kind", choices=("axial", "diagonal")),
            light_elevation_deg=s.number("light_elevation_deg", lo=0, hi=89),
            camera_elevation_deg=s.number("camera_elevation_deg", lo=0, hi=89),
            video=s.string("video"),
            camera_rotation=s.string("camera_rotation", "ccw", choices=ROTATIONS),
        )
        s.finish()
        if not any(math.isclose(entry.light_elevation_deg, e) for e in gantry.light_elevations_deg):
            raise s.err("light_elevation_deg", f"one of gantry.light_elevations_deg {list(gantry.light_elevations_deg)}",
                        entry.light_elevation_deg)
        if not any(math.isclose(entry.camera_elevation_deg, e) for e in gantry.camera_elevations_deg):
            raise s.err("camera_elevation_deg",
                        f"one of gantry.camera_elevations_deg {list(gantry.camera_elevations_deg)}",
                        entry.camera_elevation_deg)
        if entry.name in names:
            raise s.err("name", "a name not used by another slice", entry.name)
        names.add(entry.name)
        slices.append(entry)
    keys = {(s.kind, s.light_elevation_deg, s.camera_elevation_deg) for s in slices}
    if len(keys) != len(slices):
        raise top.err("slices", "each (kind, light elevation, camera elevation) at most once", "duplicates")

    rig = Rig(gantry=gantry, camera=camera, board=board, chart=chart, black=black, calibration=calibration,
              slices=tuple(slices), name=top.string("name", Rig().name), notes=top.string("notes", ""))
    top.finish()
    return rig


def validate_rig(rig: Rig) -> None:
    """Re-check a Rig built in code the same way a file is checked."""
    rig_from_dict(rig_to_dict(rig), source="rig")


def load_rig(path: str | os.PathLike) -> Rig:
    """Read and validate a rig file (TOML). Raises BtfscanError naming the faulty field."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            d = tomllib.load(fh)
    except FileNotFoundError:
        raise BtfscanError(f"{path}: rig file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise BtfscanError(f"{path}: not valid TOML: {exc}") from None
    return rig_from_dict(d, source=str(path))


# --------------------------------------------------------------------------------------------
# chart data
# --------------------------------------------------------------------------------------------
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
    except (FileNotFoundError, tomllib.TOMLDecodeError) as exc:
        raise BtfscanError(f"{path}: cannot read chart file: {exc}") from None
    t = _Reader(d, "", str(path))
    if t.string("format") != CHART_FORMAT:
        raise t.err("format", repr(CHART_FORMAT), d.get("format"))
    rows = t.number("rows", lo=1, hi=100, integer=True)
    cols = t.number("cols", lo=1, hi=100, integer=True)
    patches = t.raw("patches", _MISSING, "an array of [[patches]] tables")
    if not isinstance(patches, list) or len(patches) != rows * cols:
        raise t.err("patches", f"{rows * cols} [[patches]] tables", len(patches) if isinstance(patches, list) else patches)
    rgb = np.zeros((rows * cols, 3))
    names = [""] * (rows * cols)
    for k, pd in enumerate(patches):
        p = _Reader(pd, f"patches[{k}]", str(path))
        r = p.number("row", lo=0, hi=rows - 1, integer=True)
        c = p.number("col", lo=0, hi=cols - 1, integer=True)
        names[r * cols + c] = p.string("name")
        rgb[r * cols + c] = p.vector("rgb", 3, lo=0, hi=1)
    return ChartData(name=str(d.get("name", path.stem)), rows=rows, cols=cols, names=tuple(names), rgb=rgb)


# --------------------------------------------------------------------------------------------
# capture folder
# --------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------
# truth (simulated captures only)
# --------------------------------------------------------------------------------------------
TRUTH_FRAME_COLUMNS = (
    "slice", "frame", "time_s", "exposure", "shutter_s",
    "rvec_x", "rvec_y", "rvec_z", "tvec_x", "tvec_y", "tvec_z",
    "camera_x", "camera_y", "camera_z", "light_x", "light_y", "light_z",
    "theta_i", "phi_i", "theta_v", "phi_v", "nominal_phi_v", "nominal_phi_i", "irradiance",
)


def write_truth_frames(path: str | os.PathLike, rows: dict[str, np.ndarray], slice_names: list[str]) -> Path:
    """Write ``truth/frames.csv``; ``rows`` maps each TRUTH_FRAME_COLUMNS name to a column."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    n = len(rows["frame"])
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TRUTH_FRAME_COLUMNS)
        for k in range(n):
            out = []
            for c in TRUTH_FRAME_COLUMNS:
                v = rows[c][k]
                if c == "slice":
                    out.append(slice_names[int(v)])
                elif c == "frame":
                    out.append(int(v))
                else:
                    out.append(repr(float(v)))
            w.writerow(out)
    os.replace(tmp, path)
    return path


def load_truth(capture_or_path: Capture | str | os.PathLike) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read a simulated capture's truth: (``truth.toml`` as a dict, ``frames.csv`` as columns).

    Column ``slice`` holds slice names; every other column is a float64 (``frame`` int64) array.
    Camera pose: OpenCV convention X_cam = R(rvec)·X_board + tvec, board frame in mm. Directions
    (θi, φi, θv, φv) are the exact ones at the sample centre in the sample's own (tilted) frame.
    """
    if isinstance(capture_or_path, Capture):
        if capture_or_path.truth is None:
            raise BtfscanError(f"{capture_or_path.root}: capture has no truth/ folder")
        tdir = capture_or_path.truth
    else:
        p = Path(capture_or_path)
        tdir = p / "truth" if (p / "truth").is_dir() else p
    try:
        with open(tdir / "truth.toml", "rb") as fh:
            meta = tomllib.load(fh)
        with open(tdir / "frames.csv", newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader)
            data = list(reader)
    except FileNotFoundError as exc:
        raise BtfscanError(f"{tdir}: truth incomplete: {exc}") from None
    cols: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        vals = [r[j] for r in data]
        if name == "slice":
            cols[name] = np.array(vals)
        elif name == "frame":
            cols[name] = np.array(vals, dtype=np.int64)
        else:
            cols[name] = np.array(vals, dtype=np.float64)
    return meta, cols

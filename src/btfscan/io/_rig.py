"""The rig file ``rig.toml``: its schema, and reading and writing it (``docs/capture-format.md``).

The rig file holds what the owner of the rig knows and writes by hand (paper §IV-A): the
gantry's arms and LEDs, the camera, the board around the sample, the colour chart's place,
the black reference, the calibration recording and the recorded slices. Each table is a
frozen dataclass below; its fields' types, ranges and choices are the schema that
:func:`load_rig` checks (:mod:`btfscan.io._schema`), naming the file and the field of every
error. Lengths in mm, angles in degrees; the board frame is described in
:mod:`btfscan.io._capture`.

>>> import tempfile, os
>>> rig = default_rig()
>>> d = tempfile.mkdtemp()
>>> p = save_rig(rig, os.path.join(d, "rig.toml"))
>>> load_rig(p) == rig
True
>>> [s.name for s in rig.slices][:3]
['axial_30_30', 'axial_65_30', 'diagonal_65_30']
>>> rig_from_dict({**rig_to_dict(rig), "camera": {"codec": "vp9"}})
Traceback (most recent call last):
...
btfscan._errors.BtfscanError: rig.toml: field 'camera.codec': expected one of 'mjpeg', 'h264', 'hevc', got 'vp9'
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from btfscan._errors import BtfscanError
from btfscan.geometry import DEFAULT_ARM_OFFSET_DEG, MEASURED_ELEVATIONS_DEG, SliceKind, SliceSpec
from btfscan.io._schema import TableReader, read_dataclass, setting, to_toml

RIG_FORMAT = "btfscan-rig"
RIG_VERSION = 1
RESPONSES = ("srgb", "gamma2.2", "linear")
ROTATIONS = ("ccw", "cw")
CALIBRATION_KINDS = ("stills", "video")
CODECS = ("mjpeg", "h264", "hevc")
COLOUR_RANGES = ("auto", "limited", "full")
COLOUR_MATRICES = ("auto", "bt601", "bt709")
SLICE_KINDS = ("axial", "diagonal")


@dataclass(frozen=True)
class Gantry:
    """Arms and LEDs (paper §IV-A). Distances are from the board-frame origin, in mm."""

    light_elevations_deg: tuple[float, float] = setting(MEASURED_ELEVATIONS_DEG, lo=0, hi=89)  # L1, L2
    camera_elevations_deg: tuple[float, float] = setting(MEASURED_ELEVATIONS_DEG, lo=0, hi=89)  # C1, C2
    arm_offset_deg: float = setting(DEFAULT_ARM_OFFSET_DEG, lo=-360, hi=360)  # α: light azimuth when the camera is at φv = 0
    light_distance_mm: float = setting(250.0, lo=20, hi=5000)  # LED to board origin
    camera_distance_mm: float = setting(250.0, lo=20, hi=5000)  # camera centre to board origin
    start_camera_azimuth_deg: float = setting(0.0, lo=-360, hi=360)  # camera azimuth at the start of every slice
    led_beam_deg: float = setting(20.0, lo=1, hi=180)  # full beam angle of the LED optics (frosted)
    #: nominal speed of the arms (deg/s): one turn takes 360/speed s (paper §IV-B: 30 s a slice);
    #: the motor's true speed is measured from the frames, this says how long a video must be
    speed_deg_s: float = setting(12.0, lo=0.01, hi=3600)

    def _validate(self, fail) -> None:
        if self.light_elevations_deg[0] >= self.light_elevations_deg[1]:
            fail("light_elevations_deg", "two increasing elevations [L1, L2]", list(self.light_elevations_deg))
        if self.camera_elevations_deg[0] >= self.camera_elevations_deg[1]:
            fail("camera_elevations_deg", "two increasing elevations [C1, C2]", list(self.camera_elevations_deg))


@dataclass(frozen=True)
class Camera:
    """The camera's fixed settings. ``resolution`` is (width, height) in pixels."""

    model: str = "compact camera (Panasonic Lumix DMC-FT3 class)"
    resolution: tuple[int, int] = setting((1280, 720), lo=16, hi=16384)
    fps: float = setting(30.0, lo=0, hi=1000, lo_open=True)
    codec: str = setting("mjpeg", choices=CODECS)  # the videos' codec as FFmpeg names it
    # how the videos' YCbCr samples become RGB: auto takes the stream's tags (untagged: M-JPEG full
    # range BT.601, other codecs limited range, BT.709 from 720 lines up); set them for a stream that lies
    range: str = setting("auto", choices=COLOUR_RANGES)  # auto | limited (16-235) | full (0-255)
    matrix: str = setting("auto", choices=COLOUR_MATRICES)  # auto | bt601 | bt709
    response: str = setting("srgb", choices=RESPONSES)  # assumed tone curve of the 8-bit video: srgb | gamma2.2 | linear
    exposure_compensation_ev: float = setting(-0.667, lo=-5, hi=5)
    auto_exposure: bool = True
    fixed_white_balance: bool = True


@dataclass(frozen=True)
class Board:
    """The board around the sample, in board-frame mm (paper §IV-A).

    The sample is the square |x|, |y| ≤ sample_size/2 (the opening of the white border); the white
    border is the square ring out to sample_size/2 + border_width; the black reference material
    is the ring from there out to sample_size/2 + border_width + black_width; beyond that is the
    (grey) base plate. The white orientation dot (a disc) lies on the black ring and marks +y.
    The registered crop is the centred square of crop_size_mm sampled with crop_px pixels.
    """

    sample_size_mm: float = setting(30.0, lo=1, hi=500)
    border_width_mm: float = setting(3.0, lo=0.1, hi=100)
    black_width_mm: float = setting(12.0, lo=0.1, hi=200)
    dot_center_mm: tuple[float, float] = (0.0, 21.5)
    dot_diameter_mm: float = setting(3.0, lo=0.1, hi=50)
    crop_px: int = setting(300, lo=8, hi=8192)
    crop_size_mm: float = setting(22.41, lo=0.1, hi=500)  # 300 px at 340 DPI (0.0747 mm)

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

    def _validate(self, fail) -> None:
        if self.crop_size_mm > self.sample_size_mm:
            fail("crop_size_mm", f"at most sample_size_mm ({self.sample_size_mm:g})", self.crop_size_mm)
        r = math.hypot(*self.dot_center_mm)
        if not (self.border_outer_mm <= max(map(abs, self.dot_center_mm)) - self.dot_diameter_mm / 2
                and r <= self.black_outer_mm * math.sqrt(2)):
            fail("dot_center_mm", "a position on the black ring beyond the white border", list(self.dot_center_mm))


@dataclass(frozen=True)
class Chart:
    """Placement of the colour chart on the board (its values are in ``file``)."""

    file: str = "targets/chart.toml"
    center_mm: tuple[float, float] = (0.0, -24.0)
    patch_mm: float = setting(1.8, lo=0.05, hi=100)  # side of one square patch
    gap_mm: float = setting(0.25, lo=0, hi=100)  # black gap between patches


@dataclass(frozen=True)
class BlackReference:
    """The black reference material beyond the white border; its BRDF (UTIA BRDF binary)."""

    brdf: str = "targets/black.brdf"


@dataclass(frozen=True)
class Calibration:
    """The calibration recording: a planar checkerboard seen from several poses."""

    kind: str = setting("stills", choices=CALIBRATION_KINDS)  # stills: a folder of PNG images; video: one video file
    path: str = "calibration"
    inner_corners: tuple[int, int] = setting((9, 6), lo=2, hi=100)  # (columns, rows) of inner corners
    square_mm: float = setting(5.0, lo=0.1, hi=1000)


@dataclass(frozen=True)
class LightCalibration:
    """The light calibration recording: stills of a chrome ball on the board, one LED lit
    (``docs/lights.md``). Files ``L1_*.png`` show the lower LED lit, ``L2_*.png`` the upper one,
    taken at several arm positions with the gears in ``kind`` coupling; the ball lies near the
    centre of the opening, clear of the white border in every still."""

    path: str = "calibration/lights"  # folder of the stills; missing: the nominal LED directions are used
    ball_diameter_mm: float = setting(15.0, lo=1, hi=100)
    kind: str = setting("diagonal", choices=SLICE_KINDS)  # arm coupling during the recording


@dataclass(frozen=True)
class SliceEntry:
    """One recorded slice, in recording order."""

    name: str
    kind: str = setting(choices=SLICE_KINDS)
    light_elevation_deg: float = setting(lo=0, hi=89)
    camera_elevation_deg: float = setting(lo=0, hi=89)
    video: str
    camera_rotation: str = setting("ccw", choices=ROTATIONS)  # direction of the camera arm seen from above (ccw: φv increases)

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
    lights: LightCalibration = field(default_factory=LightCalibration)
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

    def _validate(self, fail) -> None:
        lights, cameras = self.gantry.light_elevations_deg, self.gantry.camera_elevations_deg
        names = set()
        for k, entry in enumerate(self.slices):
            if not any(math.isclose(entry.light_elevation_deg, e) for e in lights):
                fail(f"slices[{k}].light_elevation_deg", f"one of gantry.light_elevations_deg {list(lights)}",
                     entry.light_elevation_deg)
            if not any(math.isclose(entry.camera_elevation_deg, e) for e in cameras):
                fail(f"slices[{k}].camera_elevation_deg", f"one of gantry.camera_elevations_deg {list(cameras)}",
                     entry.camera_elevation_deg)
            if entry.name in names:
                fail(f"slices[{k}].name", "a name not used by another slice", entry.name)
            names.add(entry.name)
        keys = {(s.kind, s.light_elevation_deg, s.camera_elevation_deg) for s in self.slices}
        if len(keys) != len(self.slices):
            fail("slices", "each (kind, light elevation, camera elevation) at most once", "duplicates")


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
    """The nominal rig (paper §IV-A) with the default recording order; keyword overrides of Rig fields."""
    rig = Rig(slices=recording_order())
    return dataclasses.replace(rig, **overrides) if overrides else rig


# --------------------------------------------------------------------------------------------
# TOML


def rig_to_dict(rig: Rig) -> dict[str, Any]:
    """The rig as the TOML tables of ``rig.toml`` (format and version first)."""
    d = {"format": RIG_FORMAT, "version": RIG_VERSION}
    body = to_toml(rig)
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


def rig_from_dict(d: dict[str, Any], *, source: str = "rig.toml") -> Rig:
    """Validate a parsed rig table and build a :class:`Rig`; BtfscanError names the bad field."""
    top = TableReader(d, "", source)
    fmt = top.string("format", RIG_FORMAT)
    if fmt != RIG_FORMAT:
        raise top.err("format", repr(RIG_FORMAT), fmt)
    top.number("version", RIG_VERSION, lo=1, hi=RIG_VERSION, integer=True)
    return read_dataclass(Rig, d, source=source, reader=top)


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
    except IsADirectoryError:
        raise BtfscanError(f"{path}: is a folder, expected the rig file (TOML)") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise BtfscanError(f"{path}: not valid TOML: {exc}") from None
    return rig_from_dict(d, source=str(path))

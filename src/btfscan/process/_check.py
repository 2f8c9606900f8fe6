"""``btfscan check``: is a capture folder complete and consistent, before it is processed
(paper §IV-B, §IV-C; ``docs/capture-guide.md``, ``docs/capture-format.md``).

:func:`check_capture` reads what can be read in seconds (the rig file, the videos' container
metadata and packets, each video's first and last frame, the calibration recording, the
targets) and lists every problem with the file at fault and what to fix, without the full decode
that processing starts with:

- the rig file parses and holds the eight slices once each (paper §IV-B);
- every video it names exists, opens and decodes at its first and its last frame; the file
  holds every frame its header declares (a copy cut short is found here);
- each video is as long as a full turn at the rig's nominal speed ``gantry.speed_deg_s``
  (duration × speed ≥ 360° less the 2 % that processing tolerates), and not much longer;
- its frame size, frame rate and codec are the rig file's ``camera`` values; no video in the
  videos' folder is missing from the slice list, no two slices name one video, and no slice
  names a video called after another slice;
- the calibration recording is there and readable, at the camera's resolution (the checkerboard
  of ``calibration.inner_corners`` is looked for in the first, middle and last still); the light
  calibration's ball stills (``lights.path``: ``L1_*``, ``L2_*``) likewise, or a warning
  that the nominal LED directions will be used; the chart file and the black reference's BRDF
  read.

A *problem* stops processing (or makes it wrong); a *warning* is a capture that processing takes
but that is worth a second look.

>>> import tempfile
>>> c = check_capture(tempfile.mkdtemp() + "/none")
>>> c.ok, c.problems[0].message
(False, 'capture folder not found')
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from btfscan._errors import BtfscanError
from btfscan.process._calib import find_checkerboard
from btfscan.process._frames import video_info
from btfscan.process._video import open_video

#: Processing accepts a video up to this share short of one turn of the arm (``docs/processing.md``).
TURN_SHORTFALL = 0.02
#: A video longer than this many turns at the rig's speed suggests a wrong ``gantry.speed_deg_s``.
MANY_TURNS = 1.5
#: The camera calibration needs the checkerboard in this many views at least (paper §IV-C) ...
MIN_CALIBRATION_VIEWS = 5
#: ... and is better conditioned from this many.
GOOD_CALIBRATION_VIEWS = 10
_VIDEO_SUFFIXES = (".avi", ".mov", ".mp4", ".mkv", ".mts", ".m2ts", ".m4v")
_STILL_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


@dataclass(frozen=True)
class Problem:
    """One finding: the file or folder at fault, what is wrong and what to do; ``severity`` is
    ``"problem"`` (processing would stop or go wrong) or ``"warning"``; ``code`` names its entry
    in ``docs/errors.md``."""

    path: str
    message: str
    severity: str = "problem"
    code: str = ""  # its entry in docs/errors.md ("btfscan check")

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


@dataclass(frozen=True)
class VideoCheck:
    """What the check read of one slice's video (frames counted from its packets)."""

    slice: str
    path: str
    codec: str = ""
    width: int = 0
    height: int = 0
    fps: float = 0.0
    frames: int = 0  # frames present in the file
    declared_frames: int = 0  # frames its header declares (0: not declared)
    duration_s: float = 0.0
    turn_deg: float = 0.0  # arm rotation during the video at the rig's nominal speed
    first_frame: bool = False  # the first frame decodes
    last_frame: bool = False  # the last frame decodes
    rotation: int = 0  # display rotation the container asks for (degrees)
    colour: str = ""  # colour range, matrix and where they came from (tag, rig, default)


@dataclass
class CaptureCheck:
    """The result of :func:`check_capture`: findings, and a record of what was read."""

    root: str
    problems: list[Problem] = field(default_factory=list)
    videos: list[VideoCheck] = field(default_factory=list)
    calibration: dict = field(default_factory=dict)
    chart: dict = field(default_factory=dict)
    black: dict = field(default_factory=dict)
    lights: dict = field(default_factory=dict)
    speed_deg_s: float = 0.0
    seconds: float = 0.0

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "problem"]

    @property
    def warnings(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "warning"]

    @property
    def ok(self) -> bool:
        """True when nothing stops processing (warnings allowed)."""
        return not self.errors

    def add(self, code: str, path: object, message: str, *, warning: bool = False) -> None:
        self.problems.append(Problem(str(path), message, "warning" if warning else "problem", code))

    def add_error(self, code: str, exc: BtfscanError, path: object, *, hint: str = "") -> None:
        """A reader's error (its message already starts with the file it names), and what to do."""
        text = str(exc)
        p = str(path)
        if text.startswith(p + ": "):
            text = text[len(p) + 2:]
        elif ": " in text and not text.startswith(p):
            head, rest = text.split(": ", 1)
            p, text = head, rest
        self.add(code, p, f"{text}; {hint}" if hint else text)

    def summary(self) -> str:
        """One line: what the capture holds, and whether it is ready for ``btfscan process``."""
        parts = []
        faulty = {p.path for p in self.errors}
        good = [v for v in self.videos if v.first_frame and v.last_frame and v.path not in faulty]
        if self.videos:
            fr = [v.frames for v in good] or [0]
            tr = [v.turn_deg for v in good] or [0.0]
            v0 = good[0] if good else self.videos[0]
            parts.append(f"{len(good)}/{len(self.videos)} videos in order ({v0.codec} {v0.width}×{v0.height} at "
                         f"{v0.fps:g} fps, {min(fr)}–{max(fr)} frames, {min(tr):.0f}–{max(tr):.0f}° "
                         f"at {self.speed_deg_s:g}°/s)")
        if self.calibration:
            parts.append(f"calibration: {self.calibration.get('views', 0)} {self.calibration.get('kind', '')}")
        if self.lights.get("stills"):
            parts.append(f"light calibration: {self.lights['stills']} stills")
        if self.chart:
            parts.append(f"chart: {self.chart.get('patches', 0)} patches")
        if self.black:
            parts.append("black reference read")
        verdict = ("ready to process" if self.ok else
                   f"{len(self.errors)} problem{'s' if len(self.errors) != 1 else ''} to fix before processing")
        if self.warnings:
            verdict += f", {len(self.warnings)} warning{'s' if len(self.warnings) != 1 else ''}"
        return f"{self.root}: {verdict}" + (f" ({'; '.join(parts)})" if parts else "") + f" [{self.seconds:.1f} s]"

    def format(self) -> str:
        """The report: one line per finding (``problem: FILE: …``, ``warning: FILE: …``), then the summary."""
        lines = [f"{p.severity}: {p}" for p in self.errors + self.warnings]
        return "\n".join([*lines, self.summary()])

    def write_json(self, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Write :meth:`to_dict` as JSON to ``path`` via ``path.partial``; an existing file is
        replaced only with ``overwrite`` (``docs/conventions.md``, "Outputs")."""
        import json

        from btfscan.io import commit_output, prepare_output

        part = prepare_output(path, force=overwrite, kind="file")
        part.write_text(json.dumps(self.to_dict(), indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
        return commit_output(part, path, force=overwrite, kind="file")

    def to_dict(self) -> dict:
        return {"root": self.root, "ok": self.ok, "seconds": self.seconds, "speed_deg_s": self.speed_deg_s,
                "problems": [asdict(p) for p in self.problems], "videos": [asdict(v) for v in self.videos],
                "calibration": self.calibration, "lights": self.lights, "chart": self.chart, "black": self.black,
                "summary": self.summary()}


# --------------------------------------------------------------------------------------------
# one video: container metadata (video_info), its packets, its first and last frames


@dataclass
class _Probe:
    frames: int = 0
    duration_s: float = 0.0
    first: np.ndarray | None = None
    last: np.ndarray | None = None
    failure: str = ""  # why the packets or a frame could not be read


def _probe_video(path: Path, fps: float) -> _Probe:
    """Count the packets of the video stream (no decode), decode the first frame and the last one
    (from the last key frame on); the duration from the timestamps (from the count at ``fps``)."""
    out = _Probe()
    try:
        container, st = open_video(path)
    except BtfscanError as exc:
        out.failure = str(exc).removeprefix(f"{path}: ")
        return out
    try:
        cc = st.codec_context
        tail: list = []  # the packets since the last key frame
        pts: list[int] = []
        pending = 0  # packets given to the decoder before the first frame came out
        try:
            for pkt in container.demux(st):
                if pkt.size == 0:
                    continue
                out.frames += 1
                if pkt.pts is not None:
                    pts.append(int(pkt.pts))
                if out.first is None and pending < 64:
                    pending += 1
                    try:
                        got = cc.decode(pkt)
                    except Exception as exc:
                        out.failure = f"the first frame does not decode ({type(exc).__name__}: {exc})"
                        return out
                    if got:
                        out.first = got[0].to_ndarray(format="rgb24")
                if pkt.is_keyframe:
                    tail = [pkt]
                else:
                    tail.append(pkt)
        except Exception as exc:
            out.failure = f"the file ends in a broken packet after frame {out.frames} ({type(exc).__name__}: {exc})"
        tb = float(st.time_base) if st.time_base else 0.0
        span = (max(pts) - min(pts)) * tb if pts and len(pts) == out.frames and tb > 0 else 0.0
        step = 1.0 / fps if fps > 0 else 0.0
        out.duration_s = span + step if span > 0 else out.frames * step
        if out.failure:
            return out
        if out.frames == 0:
            out.failure = "the video stream holds no frame"
            return out
        if out.first is None:
            out.failure = "the first frame does not decode"
            return out
        last = None
        try:
            for pkt in tail:
                for fr in cc.decode(pkt):
                    last = fr
            for fr in cc.decode(None):
                last = fr
        except Exception as exc:
            out.failure = f"the last frame ({out.frames - 1}) does not decode ({type(exc).__name__}: {exc})"
            return out
        if last is None:
            out.failure = f"the last frame ({out.frames - 1}) does not decode"
            return out
        out.last = last.to_ndarray(format="rgb24")
        if out.last.shape != out.first.shape:
            out.failure = (f"the last frame is {out.last.shape[1]}×{out.last.shape[0]}, the first "
                           f"{out.first.shape[1]}×{out.first.shape[0]} (corrupt video?)")
    finally:
        container.close()
    return out


def _colour_options(cam) -> dict:
    """The rig file's colour range and matrix overrides, where its camera table has them."""
    out = {}
    for key, field_name in (("colour_range", "range"), ("colour_matrix", "matrix")):
        v = getattr(cam, field_name, None)
        if isinstance(v, str) and v:
            out[key] = v
    return out


def _check_video(c: CaptureCheck, rig, k: int, entry, path: Path) -> VideoCheck:
    cam = rig.camera
    rel = entry.video
    if not path.is_file():
        c.add("check-video-missing", path,
              f"the video of slice {entry.name} (rig.toml slices[{k}].video = {rel!r}) does not exist; "
              "copy it from the camera or correct the path")
        return VideoCheck(entry.name, str(path))
    try:
        info = video_info(path, **_colour_options(cam))
    except BtfscanError as exc:
        c.add_error("check-video-unreadable", exc, path,
                    hint="copy the video from the camera again (an MP4 or MOV cut short loses the index at "
                         "its end and does not open at all)")
        return VideoCheck(entry.name, str(path))
    probe = _probe_video(path, info.fps)
    speed = rig.gantry.speed_deg_s
    turn = probe.duration_s * speed
    v = VideoCheck(entry.name, str(path), codec=info.codec, width=info.width, height=info.height, fps=info.fps,
                   frames=probe.frames, declared_frames=info.n_frames, duration_s=round(probe.duration_s, 4),
                   turn_deg=round(turn, 2), first_frame=probe.first is not None, last_frame=probe.last is not None,
                   rotation=int(getattr(info, "rotation", 0) or 0),
                   colour=" ".join(str(getattr(info, a)) for a in ("colour_range", "colour_matrix", "colour_source")
                                   if getattr(info, a, None)))
    if info.n_frames and probe.frames < info.n_frames:
        broken = f", and {probe.failure}" if probe.failure else ""
        c.add("check-video-truncated", path,
              f"slice {entry.name}: truncated: only {probe.frames} of the {info.n_frames} frames its header "
              f"declares are in the file, {turn:.0f}° of the turn{broken} (a copy cut short?); "
              "copy the video from the camera again")
        return v
    if probe.failure:
        c.add("check-video-unreadable", path,
              f"slice {entry.name}: {probe.failure}; copy the video from the camera again")
        return v
    W, H = cam.resolution
    if (info.width, info.height) != (W, H):
        c.add("check-video-size", path,
              f"slice {entry.name}: the video is {info.width}×{info.height}, rig.toml camera.resolution "
              f"says {W}×{H}; record every slice at one resolution and write it in camera.resolution")
    if not info.runs_at(cam.fps):
        c.add("check-video-frame-rate", path,
              f"slice {entry.name}: the video runs at {info.fps:g} fps, rig.toml camera.fps says "
              f"{cam.fps:g}; record every slice at one frame rate and write it in camera.fps")
    codec = str(getattr(cam, "codec", "") or "")
    if codec and codec != "auto" and info.codec != codec:
        c.add("check-video-codec", path,
              f"slice {entry.name}: the video's codec is {info.codec!r}, rig.toml camera.codec says "
              f"{codec!r}")
    need = 360.0 * (1.0 - TURN_SHORTFALL)
    if turn < need:
        c.add("check-video-short", path,
              f"slice {entry.name}: {probe.frames} frames = {probe.duration_s:.2f} s, {turn:.0f}° of arm "
              f"rotation at rig.toml gantry.speed_deg_s = {speed:g}; a slice needs a full turn (360°, "
              f"{360.0 / speed:.2f} s): record it again for a whole turn, or correct gantry.speed_deg_s")
    elif turn < 360.0:
        c.add("check-video-almost-a-turn", path,
              f"slice {entry.name}: {turn:.1f}° of arm rotation at {speed:g}°/s, a little short of a "
              "full turn; processing accepts it, but record a second or two past the turn",
              warning=True)
    elif turn > 360.0 * MANY_TURNS:
        c.add("check-video-many-turns", path,
              f"slice {entry.name}: {turn:.0f}° of arm rotation at {speed:g}°/s, {turn / 360:.1f} "
              "turns; processing uses the first turn (is rig.toml gantry.speed_deg_s right?)",
              warning=True)
    return v


# --------------------------------------------------------------------------------------------
# the slice list against the videos


def _check_slice_list(c: CaptureCheck, rig, root: Path, rig_path: Path) -> None:
    have = {rig.canonical_index(e) for e in rig.slices}
    missing = [i for i in range(8) if i not in have]
    if missing:
        lights, cameras = rig.gantry.light_elevations_deg, rig.gantry.camera_elevations_deg
        names = ", ".join(f"{('axial', 'diagonal')[i % 2]} {lights[i // 4]:g}/{cameras[(i // 2) % 2]:g}"
                          for i in missing)
        c.add("check-slices-incomplete", rig_path,
              f"[[slices]]: {len(rig.slices)} slices listed, missing {names} (θi/θv); "
              "the rig file lists the 8 slices (axial and diagonal at each elevation pair, paper §IV-B) "
              "in recording order")
    by_video: dict[Path, str] = {}
    names = {e.name for e in rig.slices}
    for k, e in enumerate(rig.slices):
        p = (root / e.video).resolve()
        if p in by_video:
            c.add("check-video-shared", rig_path,
                  f"slices[{k}].video: slice {e.name} names {e.video!r}, the video of slice "
                  f"{by_video[p]}; each slice has its own video")
            continue
        by_video[p] = e.name
        stem = Path(e.video).stem
        if stem != e.name and stem in names:
            c.add("check-video-swapped", rig_path,
                  f"slices[{k}].video: slice {e.name} names {e.video!r}, a video called after slice "
                  f"{stem}; are two entries swapped? check each video against the slice recorded")
    for folder in sorted({(root / e.video).parent for e in rig.slices}):
        if not folder.is_dir():
            continue
        for f in sorted(folder.iterdir()):
            if f.suffix.lower() in _VIDEO_SUFFIXES and f.resolve() not in by_video:
                c.add("check-video-not-listed", f,
                      "video not listed in rig.toml [[slices]]; add its slice or remove it (processing "
                      "refuses a folder with videos the slice list does not name)")


# --------------------------------------------------------------------------------------------
# calibration and targets


def _check_calibration(c: CaptureCheck, rig, root: Path, rig_path: Path) -> None:
    import cv2

    cal = rig.calibration
    path = root / cal.path
    W, H = rig.camera.resolution
    if not path.exists():
        c.add("check-calibration-missing", path,
              f"the calibration recording (rig.toml calibration.path = {cal.path!r}) does not exist; "
              f"record the {cal.inner_corners[0]}×{cal.inner_corners[1]} checkerboard "
              f"({'a folder of stills' if cal.kind == 'stills' else 'one video'}, docs/capture-guide.md)")
        return
    if cal.kind == "video":
        if not path.is_file():
            c.add("check-calibration-kind", path,
                  "calibration.kind is 'video' but calibration.path is a folder; name the video file")
            return
        try:
            info = video_info(path)
        except BtfscanError as exc:
            c.add_error("check-calibration-unreadable", exc, path)
            return
        probe = _probe_video(path, info.fps)
        c.calibration = {"kind": "video", "path": str(path), "views": probe.frames}
        if probe.failure:
            c.add("check-calibration-unreadable", path,
                  f"calibration video: {probe.failure}; copy it from the camera again")
        elif (info.width, info.height) != (W, H):
            c.add("check-calibration-size", path,
                  f"the calibration video is {info.width}×{info.height}, rig.toml camera.resolution says "
                  f"{W}×{H}; calibrate at the resolution (and zoom) of the slices")
        return
    if not path.is_dir():
        c.add("check-calibration-kind", path,
              "calibration.kind is 'stills' but calibration.path is a file; name the folder of stills "
              "(or set calibration.kind = 'video')")
        return
    stills = sorted(p for p in path.iterdir() if p.suffix.lower() in _STILL_SUFFIXES)
    c.calibration = {"kind": "stills", "path": str(path), "views": len(stills)}
    if not stills:
        c.add("check-calibration-few", path,
              f"the calibration folder has no images ({', '.join(_STILL_SUFFIXES)}); take "
              f"{GOOD_CALIBRATION_VIEWS} or more stills of the checkerboard")
        return
    bad, sized = [], []
    for p in stills:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            bad.append(p)
        elif (img.shape[1], img.shape[0]) != (W, H):
            sized.append((p, img.shape[1], img.shape[0]))
    for p in bad:
        c.add("check-calibration-unreadable", p,
              "calibration image unreadable (not an image, or a copy cut short); take it again or remove it")
    for p, w, h in sized[:3]:
        c.add("check-calibration-size", p, f"calibration image is {w}×{h}, rig.toml camera.resolution says {W}×{H}; "
                 "calibrate at the resolution (and zoom) of the slices")
    if len(sized) > 3:
        c.add("check-calibration-size", path,
              f"{len(sized) - 3} more calibration images have a size other than {W}×{H}")
    good = [p for p in stills if p not in bad]
    if 0 < len(good) < MIN_CALIBRATION_VIEWS:
        c.add("check-calibration-few", path,
              f"{len(good)} calibration images; the camera calibration needs {MIN_CALIBRATION_VIEWS} at "
              f"least ({GOOD_CALIBRATION_VIEWS} or more from different angles is better)")
    elif len(good) < GOOD_CALIBRATION_VIEWS:
        c.add("check-calibration-few", path,
              f"{len(good)} calibration images; {GOOD_CALIBRATION_VIEWS} or more from different angles "
              "calibrate the camera better", warning=True)
    # the checkerboard in a few of them: a wrong calibration.inner_corners shows here
    pattern = tuple(int(v) for v in cal.inner_corners)
    sample = [good[i] for i in sorted({0, len(good) // 2, len(good) - 1})] if good else []
    found = 0
    for p in sample:
        g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        found += g is not None and find_checkerboard(g, pattern) is not None
    c.calibration["checkerboard_found"] = f"{found} of {len(sample)}"
    if sample and not found:
        c.add("check-calibration-no-board", path,
              f"no checkerboard of {pattern[0]}×{pattern[1]} inner corners in {len(sample)} of the stills "
              f"({', '.join(p.name for p in sample)}); count the inner corners (columns × rows) for "
              "rig.toml calibration.inner_corners, and keep the whole board in view and in focus")


def _check_light_calibration(c: CaptureCheck, rig, root: Path) -> None:
    """The ball stills of the light calibration (``L1_*``, ``L2_*``), where the rig file
    has that table; without them processing takes the nominal LED directions."""
    import cv2

    lights = getattr(rig, "lights", None)
    if lights is None or not getattr(lights, "path", ""):
        return
    path = root / lights.path
    W, H = rig.camera.resolution
    if not path.is_dir():
        c.add("check-lights-missing", path,
              f"no light calibration recording (rig.toml lights.path = {lights.path!r}); processing "
              "takes the nominal LED directions, which a home-built gantry misses by a degree or so "
              "(record the ball stills, docs/lights.md)", warning=True)
        c.lights = {"path": str(path), "stills": 0}
        return
    from btfscan.process._lights import MIN_STILLS

    stills = sorted(p for p in path.iterdir() if p.suffix.lower() in _STILL_SUFFIXES)
    readable = []
    for p in stills:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            c.add("check-lights-unreadable", p,
                  "light calibration still unreadable (not an image, or a copy cut short); take it again")
            continue
        readable.append(p)
        if (img.shape[1], img.shape[0]) != (W, H):
            c.add("check-lights-size", p,
                  f"light calibration still is {img.shape[1]}×{img.shape[0]}, rig.toml camera.resolution says "
                  f"{W}×{H}; take it with the camera settings of the slices")
    per_led = {led: [p for p in readable if p.name.upper().startswith(led + "_")] for led in ("L1", "L2")}
    c.lights = {"path": str(path), "stills": len(stills), **{led: len(v) for led, v in per_led.items()}}
    for led, files in per_led.items():
        if len(files) < MIN_STILLS:
            c.add("check-lights-led", path,
                  f"{len(files)} readable stills of the ball with LED {led} lit ({led}_*.png); the light "
                  f"calibration needs {MIN_STILLS} at least (8–12 at arm positions around the turn), or remove "
                  "the folder to use the nominal LED directions")


def _check_targets(c: CaptureCheck, rig, root: Path) -> None:
    from btfscan.io import load_chart, read_utia_brdf

    chart = root / rig.chart.file
    if not chart.is_file():
        c.add("check-chart-missing", chart,
              f"the chart file (rig.toml chart.file = {rig.chart.file!r}) does not exist; copy the "
              "values of your colour chart there (the shipped one: btfscan/data/chart.toml)")
    else:
        try:
            data = load_chart(chart)
            c.chart = {"path": str(chart), "name": data.name, "patches": int(data.rows * data.cols)}
        except BtfscanError as exc:
            c.add_error("check-chart-unreadable", exc, chart)
    black = root / rig.black.brdf
    if not black.is_file():
        c.add("check-black-missing", black,
              f"the black reference's BRDF (rig.toml black.brdf = {rig.black.brdf!r}) does not exist; "
              "copy it into the capture folder (UTIA BRDF binary, docs/capture-format.md)")
    else:
        try:
            read_utia_brdf(black)
            c.black = {"path": str(black)}
        except BtfscanError as exc:
            c.add_error("check-black-unreadable", exc, black)


# --------------------------------------------------------------------------------------------


def check_capture(path: str | os.PathLike, *, progress: bool = False) -> CaptureCheck:
    """Check a capture folder before processing (``docs/capture-guide.md``, "Checking a capture").

    Returns a :class:`CaptureCheck` listing every problem (what stops or spoils processing) and
    warning with the file at fault and what to fix; ``.ok`` is True when there is no problem.
    Reads container metadata, packets and two frames of each video, not the whole video. Never
    raises :class:`btfscan.BtfscanError` for bad input: every finding is in the result.
    """
    from tqdm import tqdm

    from btfscan.io import load_rig

    t0 = time.perf_counter()
    root = Path(path)
    c = CaptureCheck(root=str(root))
    try:
        if not root.is_dir():
            c.add("check-capture-missing", root, "capture folder not found")
            return c
        rig_path = root / "rig.toml"
        try:
            rig = load_rig(rig_path)
        except BtfscanError as exc:
            c.add_error("check-rig", exc, rig_path)
            return c
        c.speed_deg_s = float(rig.gantry.speed_deg_s)
        _check_slice_list(c, rig, root, rig_path)
        bar = tqdm(total=len(rig.slices), desc="check videos", unit="video", disable=None if progress else True,
                   leave=False)
        try:
            for k, e in enumerate(rig.slices):
                c.videos.append(_check_video(c, rig, k, e, root / e.video))
                bar.update(1)
        finally:
            bar.close()
        _check_calibration(c, rig, root, rig_path)
        _check_light_calibration(c, rig, root)
        _check_targets(c, rig, root)
        return c
    finally:
        c.seconds = round(time.perf_counter() - t0, 3)

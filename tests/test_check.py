"""``btfscan check``: a capture folder checked before processing (docs/capture-guide.md).

One tiny simulated capture (module fixture) passes; copies of it with one fault each are
caught, each finding naming the file at fault and its entry in docs/errors.md."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from btfscan.io import load_rig, load_truth, save_rig
from btfscan.process import CaptureCheck, check_capture

DOC = Path(__file__).resolve().parents[1] / "docs" / "errors.md"
# one worker builds the module's capture once
pytestmark = pytest.mark.xdist_group("check-capture")


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    """A complete capture: 2 s a turn at 10 fps, 320×180 (the checkerboard is still found)."""
    from btfscan.simulate import GantrySettings, simulate

    cap = tmp_path_factory.mktemp("check") / "cap"
    simulate("iso-glossy", cap, settings=GantrySettings(seconds_per_slice=2, fps=10, resolution=(320, 180),
                                                        truth_size=0, seed=2, workers=1, light_stills=3,
                                                        shade_step_deg=36.0),
             progress=False)
    return cap


@pytest.fixture
def copy(capture, tmp_path) -> Path:
    return Path(shutil.copytree(capture, tmp_path / "cap"))


def _edit_rig(cap: Path, **tables) -> None:
    """Replace fields of the rig file's tables: ``_edit_rig(cap, gantry={"speed_deg_s": 90.0})``."""
    rig = load_rig(cap / "rig.toml")
    changes = {}
    for table, values in tables.items():
        changes[table] = values if table == "slices" else dataclasses.replace(getattr(rig, table), **values)
    save_rig(dataclasses.replace(rig, **changes), cap / "rig.toml")


def _codes(c: CaptureCheck) -> dict[str, list]:
    out: dict[str, list] = {}
    for p in c.problems:
        out.setdefault(p.code, []).append(p)
    return out


def test_clean_capture_passes(capture):
    """Nothing to fix; each video's frames as the simulator wrote them, and a full turn at the rig's speed."""
    c = check_capture(capture)
    assert c.ok and c.errors == [], c.format()
    _, frames_csv = load_truth(capture)
    names, counts = np.unique(np.asarray(frames_csv["slice"]), return_counts=True)
    frames = dict(zip(names.tolist(), counts.tolist()))
    rig = load_rig(capture / "rig.toml")
    assert [v.slice for v in c.videos] == [s.name for s in rig.slices]
    for v in c.videos:
        assert v.first_frame and v.last_frame
        assert v.frames == v.declared_frames == frames[v.slice]
        assert (v.width, v.height, v.fps, v.codec) == (320, 180, 10.0, "mjpeg")
        assert v.duration_s == pytest.approx(v.frames / 10.0)
        assert v.turn_deg == pytest.approx(v.duration_s * 180.0, abs=0.01) and v.turn_deg >= 360.0
    assert c.calibration["views"] == 14 and c.chart["patches"] == 24 and c.black
    d = c.to_dict()
    assert d["ok"] is True and len(d["videos"]) == 8 and "ready to process" in d["summary"]


def _cut(path: Path, keep: float) -> None:
    b = path.read_bytes()
    path.write_bytes(b[: int(len(b) * keep)])


def _drop_slice(cap):
    rig = load_rig(cap / "rig.toml")
    _edit_rig(cap, slices=tuple(s for s in rig.slices if s.name != "axial_30_65"))


def _swap_videos(cap):
    rig = load_rig(cap / "rig.toml")
    s = list(rig.slices)
    s[0], s[1] = dataclasses.replace(s[0], video=s[1].video), dataclasses.replace(s[1], video=s[0].video)
    _edit_rig(cap, slices=tuple(s))


def _share_video(cap):
    rig = load_rig(cap / "rig.toml")
    s = list(rig.slices)
    s[1] = dataclasses.replace(s[1], video=s[0].video)
    _edit_rig(cap, slices=tuple(s))


def _bad_lights(cap):
    d = cap / "calibration" / "lights"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    shutil.copy(sorted((cap / "calibration").glob("*.png"))[0], d / "L1_00.png")
    (d / "L1_01.png").write_bytes(b"\x89PNG broken")
    cv2.imwrite(str(d / "L1_02.png"), np.zeros((10, 12, 3), np.uint8))


def _few_stills(cap):
    for p in sorted((cap / "calibration").glob("*.png"))[3:]:
        p.unlink()


#: (fault, what it does to the capture, {code: the file (its end) each finding of that code names})
FAULTS: list[tuple[str, Callable[[Path], None], dict[str, str]]] = [
    ("missing video", lambda cap: (cap / "videos" / "axial_65_30.avi").unlink(),
     {"check-video-missing": "videos/axial_65_30.avi"}),
    ("truncated video", lambda cap: _cut(cap / "videos" / "diagonal_65_30.avi", 0.5),
     {"check-video-truncated": "videos/diagonal_65_30.avi"}),
    ("not a video", lambda cap: (cap / "videos" / "diagonal_30_30.avi").write_bytes(b"RIFF" + bytes(200)),
     {"check-video-unreadable": "videos/diagonal_30_30.avi"}),
    ("slice list lacks a slice", _drop_slice,
     {"check-slices-incomplete": "rig.toml", "check-video-not-listed": "videos/axial_30_65.avi"}),
    ("two slices' videos swapped", _swap_videos, {"check-video-swapped": "rig.toml"}),
    ("two slices name one video", _share_video,
     {"check-video-shared": "rig.toml", "check-video-not-listed": "videos/axial_65_30.avi"}),
    ("videos shorter than a turn at the rig's speed", lambda cap: _edit_rig(cap, gantry={"speed_deg_s": 90.0}),
     {"check-video-short": ".avi"}),
    ("resolution", lambda cap: _edit_rig(cap, camera={"resolution": (640, 360)}),
     {"check-video-size": ".avi", "check-calibration-size": "calibration"}),
    ("frame rate", lambda cap: _edit_rig(cap, camera={"fps": 12.0}), {"check-video-frame-rate": ".avi"}),
    ("codec", lambda cap: _edit_rig(cap, camera={"codec": "h264"}), {"check-video-codec": ".avi"}),
    ("missing calibration recording", lambda cap: shutil.rmtree(cap / "calibration"),
     {"check-calibration-missing": "calibration"}),
    ("calibration kind", lambda cap: _edit_rig(cap, calibration={"kind": "video"}),
     {"check-calibration-kind": "calibration"}),
    ("unreadable calibration still", lambda cap: (cap / "calibration" / "calib_03.png").write_bytes(b"PNG?"),
     {"check-calibration-unreadable": "calibration/calib_03.png"}),
    ("too few calibration stills", _few_stills, {"check-calibration-few": "calibration"}),
    ("wrong checkerboard size", lambda cap: _edit_rig(cap, calibration={"inner_corners": (11, 8)}),
     {"check-calibration-no-board": "calibration"}),
    ("light calibration stills", _bad_lights,
     {"check-lights-led": "calibration/lights", "check-lights-unreadable": "lights/L1_01.png",
      "check-lights-size": "lights/L1_02.png"}),
    ("unreadable chart file",
     lambda cap: (cap / "targets" / "chart.toml").write_text("format = \"btfscan-chart\"\nrows = ["),
     {"check-chart-unreadable": "targets/chart.toml"}),
    ("chart file of another format", lambda cap: shutil.copy(cap / "rig.toml", cap / "targets" / "chart.toml"),
     {"check-chart-unreadable": "targets/chart.toml"}),
    ("missing chart file", lambda cap: (cap / "targets" / "chart.toml").unlink(),
     {"check-chart-missing": "targets/chart.toml"}),
    ("black reference cut short", lambda cap: _cut(cap / "targets" / "black.brdf", 0.1),
     {"check-black-unreadable": "targets/black.brdf"}),
    ("missing black reference", lambda cap: (cap / "targets" / "black.brdf").unlink(),
     {"check-black-missing": "targets/black.brdf"}),
    ("rig file not TOML", lambda cap: (cap / "rig.toml").write_text("[camera\nfps = 3"), {"check-rig": "rig.toml"}),
    ("rig file missing", lambda cap: (cap / "rig.toml").unlink(), {"check-rig": "rig.toml"}),
]


@pytest.mark.parametrize("fault", FAULTS, ids=[f[0] for f in FAULTS])
def test_each_fault_is_named_with_its_file(fault, copy):
    _, damage, expected = fault
    damage(copy)
    c = check_capture(copy)
    assert not c.ok
    found = _codes(c)
    for code, tail in expected.items():
        assert code in found, c.format()
        for p in found[code]:
            assert p.path.startswith(str(copy)) and tail in p.path[len(str(copy)):], (code, p.path)
            assert p.message and str(p) == f"{p.path}: {p.message}"
    # the fault is all that is found: nothing else is reported as a problem (a rig of another
    # resolution also finds light-calibration stills of the old one, where the capture has them)
    also = {"check-lights-size"} if "check-calibration-size" in expected else set()
    assert {p.code for p in c.errors} <= set(expected) | also, c.format()


def test_warnings_leave_the_capture_ready(capture, copy):
    """A video a little short of a turn, or much longer: warned about, not refused; the same for a
    capture without the light calibration (processing takes the nominal LED directions)."""
    clean = check_capture(capture)
    shortest = min(clean.videos, key=lambda v: v.duration_s)
    _edit_rig(copy, gantry={"speed_deg_s": 357.0 / shortest.duration_s})
    shutil.rmtree(copy / "calibration" / "lights", ignore_errors=True)
    c = check_capture(copy)
    assert c.ok, c.format()
    codes = _codes(c)
    assert shortest.path.replace(str(capture), str(copy)) in [p.path for p in codes["check-video-almost-a-turn"]]
    assert "check-lights-missing" in codes and all(p.severity == "warning" for p in c.problems)
    _edit_rig(copy, gantry={"speed_deg_s": 400.0})
    c = check_capture(copy)
    assert c.ok and len(_codes(c)["check-video-many-turns"]) == 8


def test_missing_folder():
    c = check_capture("/nonexistent/capture")
    assert not c.ok and c.problems[0].code == "check-capture-missing" and c.problems[0].path == "/nonexistent/capture"


def test_every_code_is_in_the_catalogue():
    """Each finding's code (those the cases above produce and every one the module can give) has its
    entry in docs/errors.md."""
    import inspect

    import btfscan.process as process

    headings = set(re.findall(r"^### `([a-z0-9-]+)`", DOC.read_text(encoding="utf-8"), flags=re.M))
    produced = {code for _, _, e in FAULTS for code in e}
    produced |= {"check-video-almost-a-turn", "check-video-many-turns", "check-lights-missing",
                 "check-capture-missing"}
    assert produced <= headings, sorted(produced - headings)
    source = inspect.getsource(inspect.getmodule(process.check_capture))
    assert set(re.findall(r'"(check-[a-z-]+)"', source)) <= headings


def test_command_line(capture, copy, tmp_path, run_cli, capsys):
    """Exit 0 and the summary on stdout when ready; 1 with one line per problem naming the file;
    ``--json FILE`` (refused over an existing file without --force) and ``--json -``."""
    assert run_cli(["check", str(capture), "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert "ready to process" in out.splitlines()[-1] and err == ""
    (copy / "videos" / "axial_65_30.avi").unlink()
    _cut(copy / "videos" / "diagonal_65_30.avi", 0.5)
    assert run_cli(["check", str(copy), "--json", str(tmp_path / "c.json")]) == 1
    out, _ = capsys.readouterr()
    problems = [ln for ln in out.splitlines() if ln.startswith("problem: ")]
    assert len(problems) == 2
    assert any("axial_65_30.avi" in ln for ln in problems) and any("diagonal_65_30.avi" in ln for ln in problems)
    assert out.splitlines()[-1] == str(tmp_path / "c.json")
    d = json.loads((tmp_path / "c.json").read_text())
    assert d["ok"] is False and {p["code"] for p in d["problems"] if p["severity"] == "problem"} == {
        "check-video-missing", "check-video-truncated"}
    assert run_cli(["check", str(copy), "--json", str(tmp_path / "c.json")]) == 1
    assert "--force" in capsys.readouterr().err
    assert run_cli(["check", str(capture), "--json", str(tmp_path / "c.json"), "--force", "--quiet"]) == 0
    assert json.loads((tmp_path / "c.json").read_text())["ok"] is True
    capsys.readouterr()
    assert run_cli(["check", str(capture), "--json", "-"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True


def test_the_guides_worked_example_is_a_valid_rig_file(tmp_path):
    """The rig.toml of docs/capture-guide.md reads, with every field as its comments say."""
    guide = (Path(__file__).resolve().parents[1] / "docs" / "capture-guide.md").read_text(encoding="utf-8")
    (block,) = re.findall(r"```toml\n(.*?)```", guide, flags=re.S)
    (tmp_path / "rig.toml").write_text(block, encoding="utf-8")
    rig = load_rig(tmp_path / "rig.toml")
    assert sorted(rig.canonical_index(s) for s in rig.slices) == list(range(8))
    assert [s.name for s in rig.slices] == [s.name for s in load_rig(_default_rig_file(tmp_path)).slices]
    assert rig.gantry.speed_deg_s == pytest.approx(1080 / 93, abs=0.05)
    assert rig.gantry.light_elevations_deg == (30.6, 64.5) and rig.camera.resolution == (1920, 1080)
    assert rig.camera.codec == "h264" and rig.calibration.inner_corners == (9, 6)


def _default_rig_file(tmp_path: Path) -> Path:
    from btfscan.io import default_rig

    return save_rig(default_rig(), tmp_path / "default.toml")


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_damaged_files_never_raise(capture, tmp_path_factory, data):
    """Random damage to any file of the capture (bytes changed or cut, a file emptied, removed or
    replaced by a folder): the check reports, it never raises, and every finding names a path in
    the capture and its entry of docs/errors.md."""
    from tests import fuzz

    cap = Path(shutil.copytree(capture, tmp_path_factory.mktemp("fuzz") / "cap"))
    files = sorted(p.relative_to(cap) for p in cap.rglob("*") if p.is_file() and p.parts[-2:-1] != ("truth",))
    for _ in range(data.draw(st.integers(1, 2), label="edits")):
        f = cap / data.draw(st.sampled_from(files), label="file")
        if not f.is_file():
            continue
        op = data.draw(st.sampled_from(["mutate", "empty", "delete", "folder"]), label="op")
        if op == "mutate":
            f.write_bytes(fuzz.mutate_bytes(data, f.read_bytes()))
        elif op == "empty":
            f.write_bytes(b"")
        else:
            f.unlink()
            if op == "folder":
                f.mkdir()
    c = check_capture(cap)
    headings = set(re.findall(r"^### `([a-z0-9-]+)`", DOC.read_text(encoding="utf-8"), flags=re.M))
    for p in c.problems:
        assert p.path.startswith(str(cap)) and p.code in headings, p
    json.dumps(c.to_dict())

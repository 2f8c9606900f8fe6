"""Capture folder: the rig file round-trips; malformed ones are refused naming the field."""

import dataclasses
import shutil

import numpy as np
import pytest
import tomli_w

from btfscan import BtfscanError
from btfscan.geometry import rig_slices
from btfscan.io import default_rig, load_capture, load_chart, load_rig, save_rig
from btfscan.io import rig_to_dict


def test_rig_round_trip(tmp_path):
    rig = default_rig()
    rig = dataclasses.replace(rig, gantry=dataclasses.replace(rig.gantry, arm_offset_deg=97.5),
                              notes="bench rig, new gears")
    p = save_rig(rig, tmp_path / "rig.toml")
    back = load_rig(p)
    assert back == rig
    assert save_rig(back, tmp_path / "again.toml").read_text() == p.read_text()


def test_default_rig_covers_the_eight_slices():
    rig = default_rig()
    idx = sorted(rig.canonical_index(s) for s in rig.slices)
    assert idx == list(range(8))
    canon = rig_slices(arm_offset=rig.gantry.arm_offset_deg)
    for s, spec in zip(rig.slices, rig.slice_specs()):
        assert canon[rig.canonical_index(s)] == spec


def _write(tmp_path, d):
    p = tmp_path / "rig.toml"
    with open(p, "wb") as fh:
        tomli_w.dump(d, fh)
    return p


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d["camera"].update(fps="thirty"), "camera.fps"),
        (lambda d: d["camera"].update(resolution=[1280]), "camera.resolution"),
        (lambda d: d["camera"].update(response="filmic"), "camera.response"),
        (lambda d: d["gantry"].update(arm_offset_deg=1000.0), "gantry.arm_offset_deg"),
        (lambda d: d["gantry"].update(light_elevations_deg=[65.0, 30.0]), "gantry.light_elevations_deg"),
        (lambda d: d["board"].update(crop_size_mm=40.0), "board.crop_size_mm"),
        (lambda d: d["board"].update(dot_center_mm=[0.0, 0.0]), "board.dot_center_mm"),
        (lambda d: d["board"].update(colour="white"), "board.colour"),
        (lambda d: d["slices"][2].update(kind="sideways"), "slices[2].kind"),
        (lambda d: d["slices"][3].pop("video"), "slices[3].video"),
        (lambda d: d["slices"][1].update(light_elevation_deg=45.0), "slices[1].light_elevation_deg"),
        (lambda d: d["slices"][0].update(camera_rotation="left"), "slices[0].camera_rotation"),
        (lambda d: d.update(slices=[]), "slices"),
        (lambda d: d["calibration"].update(inner_corners=[9, 1]), "calibration.inner_corners"),
    ],
)
def test_malformed_rig_names_the_field(tmp_path, mutate, field):
    d = rig_to_dict(default_rig())
    mutate(d)
    with pytest.raises(BtfscanError) as exc:
        load_rig(_write(tmp_path, d))
    assert f"'{field}'" in str(exc.value)
    assert "expected" in str(exc.value)


def test_not_toml_refused(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text("[gantry\narm = 3")
    with pytest.raises(BtfscanError, match="TOML"):
        load_rig(p)


def test_shipped_chart():
    c = load_chart()
    assert (c.rows, c.cols) == (4, 6) and c.rgb.shape == (24, 3)
    assert np.all((c.rgb >= 0) & (c.rgb <= 1))
    # the neutral row is grey and ordered white -> black
    neutral = c.rgb[18:]
    assert np.all(np.ptp(neutral, axis=1) < 0.06) and np.all(np.diff(neutral.mean(1)) < 0)
    centers = c.patch_centers_mm(default_rig().chart)
    assert centers[0, 1] > centers[6, 1] and centers[1, 0] > centers[0, 0]  # row 0 at max y


def test_load_capture_resolves_and_checks_paths(tmp_path):
    rig = default_rig()
    save_rig(rig, tmp_path / "rig.toml")
    with pytest.raises(BtfscanError, match=r"slices\[0\]\.video"):
        load_capture(tmp_path)
    for s in rig.slices:
        (tmp_path / s.video).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / s.video).write_bytes(b"")
    (tmp_path / "calibration").mkdir()
    with pytest.raises(BtfscanError, match="calibration.path"):
        load_capture(tmp_path)
    (tmp_path / "calibration" / "calib_00.png").write_bytes(b"")
    (tmp_path / "targets").mkdir()
    (tmp_path / "targets" / "black.brdf").write_bytes(b"")
    shutil.copy(load_chart.__globals__["default_chart_path"](), tmp_path / "targets" / "chart.toml")
    cap = load_capture(tmp_path)
    assert cap.videos[0] == (tmp_path / rig.slices[0].video).resolve()
    assert cap.truth is None and cap.load_chart().rows == 4

"""`btfscan process` on a small capture of the virtual gantry, checked against the simulator's
truth (`btfscan process-accuracy`), and the error budget's decomposition on images whose error
is known by construction."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import zarr

from btfscan.cli import main
from btfscan.process import ProcessSettings, process_capture
from btfscan.process._accuracy import accuracy, error_budget, model_images
from btfscan.simulate._gantry import GantrySettings, simulate

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    root = tmp_path_factory.mktemp("acc")
    cap = root / "cap"
    # 60 frames a turn (6° per frame) at 480×270: every selection rule applies, quickly
    simulate("fabric38", cap, settings=GantrySettings(seconds_per_slice=4, fps=15, resolution=(480, 270),
                                                      truth_size=0, seed=5, workers=2), progress=False)
    out = process_capture(cap, root / "s.zarr", settings=ProcessSettings(plane_frames_per_slice=4,
                                                                         plane_fit_size=48), progress=False)
    return cap, out


def test_processing_meets_the_direction_exposure_and_colour_targets(processed):
    cap, out = processed
    r = accuracy(cap, out)
    assert r["images"] == 240
    assert r["theta_v_rms_deg"] < 0.5 and r["phi_v_rms_deg"] < 0.5
    assert r["exposure_residual_pct"] < 2.0
    assert r["delta_e2000_mean"] < 2.0
    assert r["height_error_mm"] < 0.1  # a 480-px camera: one pixel is 0.2 mm on the sample


def test_process_accuracy_cli_prints_the_metrics_and_the_budget(processed, capsys):
    cap, out = processed
    assert main(["process-accuracy", str(cap), "--slices", str(out), "--budget"]) == 0
    text = capsys.readouterr().out
    r = json.loads(text[: text.rindex("}") + 1])
    assert set(r["error_budget"]) >= {"total", "geometry", "camera", "noise", "blur_sigma_px_median"}


def test_error_budget_is_zero_for_the_rig_model_and_sees_the_camera(processed, tmp_path):
    cap, out = processed
    real = error_budget(cap, out)["rms"]
    # the simulated camera blurs and adds noise: it must show up, over the rig's own geometry error
    assert real["camera"] > 0.02 and real["noise"] > 0.005 and real["blur_sigma_px_median"] > 0.0
    assert real["total"] > real["geometry"]
    # images replaced by the ideal rig view: no camera error left, the total is the geometry
    fake = tmp_path / "ideal.zarr"
    shutil.copytree(out, fake)
    g = zarr.open_group(str(fake), mode="r+")
    ks = []
    for k, _, _, _, rig_area in model_images(cap, out):
        g["images"][k] = rig_area.astype(g["images"].dtype)
        ks.append(k)
    ideal = error_budget(cap, fake, images=ks)["rms"]
    assert ideal["camera"] < 0.003 and ideal["noise"] < 0.003 and ideal["blur_sigma_px_median"] == 0.0
    assert ideal["geometry"] == pytest.approx(real["geometry"], rel=1e-6)
    assert ideal["total"] > 0.5 * ideal["geometry"]  # the rig's geometry stays, camera or not

"""`btfscan process` on a small capture of the virtual gantry, checked against the simulator's
truth (`btfscan process-accuracy`), and the error budget's decomposition on images whose error
is known by construction."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import zarr

from btfscan.studies import error_budget, model_images
from btfscan.studies import process_accuracy as accuracy

# one worker builds the session's processed capture for every test that uses it (make test: --dist loadgroup)
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("processed-capture")]


def test_processing_meets_the_direction_exposure_and_colour_targets(processed_capture):
    cap, out = processed_capture
    r = accuracy(cap, out)
    assert r["images"] == 240
    assert r["theta_v_rms_deg"] < 0.5 and r["phi_v_rms_deg"] < 0.5
    assert r["exposure_residual_pct"] < 2.0
    assert r["delta_e2000_mean"] < 2.0
    assert r["height_error_mm"] < 0.1  # a 480-px camera: one pixel is 0.2 mm on the sample


def test_process_accuracy_cli_prints_the_metrics_and_the_budget(processed_capture, capsys, run_cli):
    cap, out = processed_capture
    assert run_cli(["process-accuracy", str(cap), "--slices", str(out), "--budget"]) == 0
    text = capsys.readouterr().out
    r = json.loads(text[: text.rindex("}") + 1])
    assert set(r["error_budget"]) >= {"total", "geometry", "camera", "noise", "blur_sigma_px_median"}
    assert r["frames_per_slice"] == 60  # 4 s at 15 fps


def test_error_budget_is_zero_for_the_rig_model_and_sees_the_camera(processed_capture, tmp_path):
    cap, out = processed_capture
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


def test_area_resample_is_the_mean_over_each_reference_texel(tmp_path):
    from btfscan.io import write_imageset
    from btfscan.studies import area_resample

    rng = np.random.default_rng(0)
    img = rng.random((2, 30, 30, 3)).astype(np.float32)
    d = np.zeros((2, 4))
    ds = write_imageset(tmp_path / "s.zarr", img, d, kind="btf", sampling="custom", pixel_pitch_mm=0.1,
                        dtype="float32")
    from btfscan.io import open_imageset

    ds = open_imageset(ds)
    out = area_resample(ds, 5, 0.6)  # 6×6 pixels per texel
    np.testing.assert_allclose(out, img.reshape(2, 5, 6, 5, 6, 3).mean(axis=(2, 4)), rtol=1e-5)
    out = area_resample(ds, 4, 0.5)  # the centre 20×20 pixels, 5×5 per texel
    np.testing.assert_allclose(out, img[:, 5:25, 5:25].reshape(2, 4, 5, 4, 5, 3).mean(axis=(2, 4)), rtol=1e-5)
    with pytest.raises(Exception, match="whole crop pixels"):
        area_resample(ds, 4, 0.525)  # 21 pixels: the window starts mid-pixel
    with pytest.raises(Exception, match="larger than the processed crop"):
        area_resample(ds, 4, 1.0)


def test_end_to_end_compares_both_reconstructions_with_the_reference(processed_capture, tmp_path, monkeypatch):
    from btfscan.io import open_imageset, write_imageset
    from btfscan.materials import get_material
    from btfscan.studies import end_to_end

    cap, out = processed_capture
    r = end_to_end(cap, out, tmp_path / "area")
    p = end_to_end(cap, out, tmp_path / "point", texels="point")
    for x in (r, p):
        assert np.isfinite(x["psnr_process_db"]) and np.isfinite(x["psnr_sparse_db"])
        assert x["psnr_gap_db"] == pytest.approx(x["psnr_sparse_db"] - x["psnr_process_db"])
    assert r["texels"] == "area" and p["texels"] == "point"
    ref = open_imageset(tmp_path / "area" / "reference-area.zarr", kind="btf")
    assert ref.provenance["texel"].startswith("area mean of 8x8")  # 2.8-mm texels: capped at 8² points
    # the slice set replaced by the material itself at the processed directions (a perfect camera
    # without the rig's geometry) scores better against the same reference; the sparse side is the same
    ds = open_imageset(out, kind="slices")
    # over the same crop at 64 px: 8×8 points per reference texel, as the area reference itself
    pitch = ds.pixel_pitch_mm * ds.width / 64
    ideal = get_material("fabric38").evaluate(ds.directions, size=64, pitch_mm=pitch)
    path = write_imageset(tmp_path / "ideal.zarr", ideal, ds.directions, kind="slices", sampling="slices",
                          slice_index=ds.slice_index, slices=ds.slices, pixel_pitch_mm=pitch, dtype="float32")
    # (in the same work folder: the area reference, the same for every slice set of the capture, is reused)
    i = end_to_end(cap, path, tmp_path / "area")
    assert i["psnr_sparse_db"] == pytest.approx(r["psnr_sparse_db"], abs=1e-6)
    assert i["psnr_process_db"] > r["psnr_process_db"] + 0.3, (i, r)
    with pytest.raises(Exception, match="texels"):
        end_to_end(cap, out, tmp_path / "x", texels="pixels")
    # a folder named like the material in the working directory is not taken for the material
    monkeypatch.chdir(tmp_path)
    (tmp_path / "fabric38").mkdir()
    again = end_to_end(cap, out, tmp_path / "area")
    assert again["psnr_sparse_db"] == pytest.approx(r["psnr_sparse_db"], abs=1e-6)

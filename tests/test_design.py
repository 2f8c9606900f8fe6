"""Rig design study and method comparison: fast, tiny sizes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.geometry import rig_slices
from btfscan.materials import get_material
from btfscan.simulate import MaterialSource, choose_azimuths, slice_directions
from btfscan.studies import (
    comparison_markdown,
    design_study,
    material_sample_sets,
    numba_threads,
    run_comparison,
)
from btfscan.studies import write_comparison_markdown as update_markdown

SIZE = 7  # the SSIM window


def test_batched_samples_match_single_alpha_path():
    """One batched scan for several α gives exactly the samples of the one-α `btfscan sparse` path."""
    m = get_material("iso-glossy")
    sets = material_sample_sets(m, size=SIZE, arm_offsets=[75.0, 150.0])
    for alpha, (x, d, k, sl) in zip((75.0, 150.0), sets):
        slices = rig_slices(arm_offset=alpha)
        src = MaterialSource(m, SIZE, 0.0747, "x")
        with numba_threads(1):  # thousands of tiny kernel calls: threads only cost here
            b = src.brightness(np.concatenate([s.directions(np.arange(360.0)) for s in slices])).reshape(8, 360)
        d0, k0 = slice_directions(slices, [choose_azimuths(r) for r in b])
        np.testing.assert_array_equal(d, d0)
        np.testing.assert_array_equal(k, k0)
        np.testing.assert_allclose(x, m.evaluate(d0, size=SIZE), rtol=0, atol=1e-7)
        assert [s.arm_offset for s in sl] == [alpha] * 8


def test_sweep_rows_finite_and_lambert_exact():
    res = design_study([90.0, 150.0, 180.0], materials=["lambert-white", "iso-glossy"], methods=["additive"],
                       cosine=True, size=SIZE)
    rows = res["rows"]
    assert [r["alpha"] for r in rows] == [90.0, 150.0, 180.0]
    for r in rows:
        for q in ("psnr_linear_db", "psnr_db", "ssim", "psnr_linear_interpolated_db", "psnr_linear_extrapolated_db"):
            assert np.isfinite(r[q])
        # a white Lambertian reconstructs exactly with cosine handling (PSNR at its 100 dB cap)
        assert r["per_material"]["lambert-white"]["psnr_linear_db"] == pytest.approx(100.0)
        assert r["per_material"]["iso-glossy"]["psnr_linear_db"] < 99.0
        assert r["psnr_linear_db"] == pytest.approx(np.mean([v["psnr_linear_db"] for v in r["per_material"].values()]))
    best = max(rows, key=lambda r: r["psnr_linear_db"])
    rec = res["recommended"]
    assert rec["best_alpha"] == best["alpha"]
    near = [r["alpha"] for r in rows if r["psnr_linear_db"] >= best["psnr_linear_db"] - rec["tolerance_db"]]
    assert rec["alpha"] == max(near) and rec["margin_db"] <= 0 <= rec["margin_db"] + rec["tolerance_db"]


def test_elevation_pairs_and_groups():
    res = design_study([120.0], elevation_pairs=[(30.0, 65.0), (30.0, 60.0)], materials=["iso-glossy"],
                       methods=["isotropic"], size=SIZE)
    assert [tuple(r["elevations"]) for r in res["rows"]] == [(30.0, 65.0), (30.0, 60.0)]
    a, b = res["rows"]
    # with 30/60 the UTIA elevations 30 and 60 are both measured: more measured images, better there
    assert np.isfinite(b["psnr_linear_measured_db"])
    assert a["psnr_linear_db"] != b["psnr_linear_db"]
    assert "best_elevations" in res["recommended"]


def test_cli_writes_table_json_plot(tmp_path, run_cli):
    out = tmp_path / "ds"
    rc = run_cli(["design-study", "--arm-offsets", "90", "180", "--materials", "lambert-white", "--size", str(SIZE),
               "--method", "additive", "--out", str(out), "--quiet"])
    assert rc == 0
    data = json.loads((out / "design-study.json").read_text())
    assert len(data["rows"]) == 2 and data["command"].startswith("btfscan design-study")
    md = (out / "design-study.md").read_text()
    assert "Recommended α" in md and "| 30/65 | additive+cos | 90 |" in md
    assert (out / "design-study.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "kw",
    [
        {"materials": ["no-such-material"]},
        {"methods": ["no-such-method"]},
        {"alphas": [360.0]},
        {"alphas": [-1.0]},
        {"alphas": [float("nan")]},
        {"elevation_pairs": [(65.0, 30.0)]},
        {"size": 3},
    ],
)
def test_bad_arguments_raise(kw):
    args = {"alphas": [90.0], "materials": ["lambert-white"], "methods": ["additive"], "size": SIZE} | kw
    with pytest.raises(BtfscanError):
        design_study(args.pop("alphas"), **args)


@pytest.mark.parametrize(
    "argv",
    [
        ["design-study", "--materials", "no-such-material"],
        ["design-study", "--method", "no-such-method"],
        ["design-study", "--arm-offsets", "360"],
        ["design-study", "--arm-offsets", "-5"],
        ["compare-methods", "--materials", "no-such-material"],
        ["compare-methods", "--arm-offsets", "400"],
    ],
)
def test_bad_arguments_exit_nonzero(argv, tmp_path, capsys, run_cli):
    rc = run_cli([*argv, "--size", str(SIZE), "--quiet"] + (["--out", str(tmp_path)] if argv[0] == "design-study" else []))
    assert rc != 0
    assert "error" in capsys.readouterr().err
    assert not (tmp_path / "design-study.json").exists()


def test_comparison_tuned_held_out_and_doc_block(tmp_path):
    res = run_comparison(["lambert-white", "fabric03"], size=SIZE, alphas=[120.0], population=False,
                         methods=[("isotropic", "isotropic", {}), ("additive", "additive", {})])
    st = res["settings"]
    assert st["tuned"] == ["fabric03"] and st["held_out"] == ["lambert-white"]
    per = res["results"]["alpha_120"]
    assert set(per["fabric03"]) == {"isotropic", "isotropic+cos", "additive", "additive+cos"}
    assert per["lambert-white"]["additive+cos"]["psnr_linear_db"] == pytest.approx(100.0)
    assert per["lambert-white"]["additive"]["psnr_linear_db"] < 100.0
    md = comparison_markdown(res)
    assert "held-out lin" in md and "fabric03*" in md
    doc = tmp_path / "doc.md"
    doc.write_text("# Doc\n\ntext\n")
    update_markdown(doc, md, command="btfscan compare-methods ...")
    update_markdown(doc, md, command="btfscan compare-methods ...")  # replaces, does not duplicate
    t = doc.read_text()
    assert t.startswith("# Doc\n\ntext\n") and t.count("<!-- compare-methods:begin") == 1 and t.count("<!-- compare-methods:end -->") == 1

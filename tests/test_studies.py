"""The studies package: the quality table through the real stages, the generated Markdown blocks, the
recorded command lines."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.cli import command_line
from btfscan.io import read_markdown_block, write_markdown_block
from btfscan.studies import quality_table, write_accuracy_table, write_comparison_markdown, write_quality_markdown


def test_quality_table_real_stages_lambertian_exact_and_cached(tmp_path):
    """A white Lambertian with cosine handling and constant extrapolation is reconstructed exactly by
    every linear method (PSNR at its cap); references and slices are cached and reused."""
    work = tmp_path / "work"
    kw = dict(materials=["lambert-white"], size=4, extrapolation="constant", cosine=(True, False), work_dir=work,
              progress=False, log=lambda s: None)
    res = quality_table(methods=["additive", "isotropic"], **kw)
    assert [(r["method"], r["cosine"]) for r in res["rows"]] == [
        ("additive", True), ("additive", False), ("isotropic", True), ("isotropic", False)]
    for r in res["rows"]:
        if r["cosine"]:
            assert r["psnr_linear_db"] > 60 and r["ssim"] > 0.999
        else:  # without cosine handling the θ extrapolation of cos θi is not exact
            assert r["psnr_linear_db"] < 60
    cached = sorted(work.glob("*.zarr"))
    assert [p.name.split("_")[0] for p in cached] == ["ref", "slices"]  # reconstructions removed once scored
    stamps = [p.stat().st_mtime_ns for p in cached]
    again = quality_table(methods=["additive"], **kw)
    assert [p.stat().st_mtime_ns for p in sorted(work.glob("*.zarr"))] == stamps
    assert again["rows"][0]["psnr_linear_db"] == res["rows"][0]["psnr_linear_db"]
    with pytest.raises(BtfscanError, match="unknown method 'nope'"):
        quality_table(methods=["nope"], **kw)
    with pytest.raises(BtfscanError, match="unknown material 'wool'"):
        quality_table(**{**kw, "materials": ["wool"]})


def test_quality_markdown_page_and_block_update(tmp_path):
    rows = [{"material": m, "method": "additive", "cosine": False, "psnr_db": 30.0 + i, "ssim": 0.9,
             "psnr_linear_db": 35.0, "psnr_measured_db": 40.0, "psnr_interpolated_db": 33.0,
             "psnr_extrapolated_db": None} for i, m in enumerate(("a", "b"))]
    res = {"settings": {"size": 8, "seed": 0, "pitch_mm": 0.0747, "source": "material", "extrapolation": "linear",
                        "exposure": 1.0, "methods": ["additive"], "arm_offset": None}, "rows": rows}
    md = tmp_path / "docs" / "quality.md"
    write_quality_markdown(res, md, command="btfscan quality-table --size 8")
    text = md.read_text()
    assert "`btfscan quality-table --size 8`" in text and "| b | additive | no | 31.00 | 0.9000 |" in text
    assert "| additive | no | 30.50 |" in text  # the mean over the two materials
    assert "## Metrics" in text and "| – |" in text  # a missing group is a dash
    md.write_text(text.replace("## Metrics", "## Metrics\n\nhand-written note"))
    write_quality_markdown({**res, "rows": rows[:1]}, md, command="btfscan quality-table --size 9")
    text = md.read_text()
    assert "hand-written note" in text and "--size 9" in text and "--size 8" not in text
    assert "| b | additive |" not in text
    assert not list(md.parent.glob("*.partial"))


def test_markdown_block_append_replace_and_read(tmp_path):
    p = tmp_path / "page.md"
    s, e = "<!-- x:start -->", "<!-- x:end -->"
    assert read_markdown_block(p, start=s, end=e) is None
    write_markdown_block(p, "one", start=s, end=e, heading="## X")
    assert p.read_text() == f"\n\n## X\n\n{s}\none\n{e}\n"
    p.write_text("intro\n\n" + p.read_text().lstrip("\n") + "\noutro\n")
    write_markdown_block(p, "two\nlines", start=s, end=e, heading="## X")
    assert p.read_text() == f"intro\n\n## X\n\n{s}\ntwo\nlines\n{e}\n\noutro\n"
    assert read_markdown_block(p, start=s, end=e) == "two\nlines"
    q = tmp_path / "new.md"
    write_markdown_block(q, "b", start=s, end=e, page="# Title\n\n{block}\n")
    assert q.read_text() == f"# Title\n\n{s}\nb\n{e}\n"


def test_comparison_and_accuracy_blocks_keep_the_page(tmp_path):
    p = tmp_path / "model.md"
    p.write_text("# Model\n\ntext\n")
    write_comparison_markdown(p, "| table |\n", command="btfscan compare-methods --size 7")
    write_comparison_markdown(p, "| table 2 |\n", command="btfscan compare-methods --size 8")
    text = p.read_text()
    assert text.startswith("# Model\n\ntext\n\n### Generated comparison") and text.count("compare-methods:begin") == 1
    assert "    btfscan compare-methods --size 8\n\n| table 2 |\n\n<!-- compare-methods:end -->" in text
    r = {"theta_v_rms_deg": 0.1, "phi_v_rms_deg": 0.2, "corner_rms_px": 0.3, "height_error_mm": 0.01,
         "exposure_residual_pct": 0.5, "delta_e2000_mean": 1.0, "theta_i_rms_deg": 0.4, "stage_times_s": {"total": 9.0}}
    d = tmp_path / "processing.md"
    d.write_text("# Processing\n")
    write_accuracy_table(d, "cap-a", r, command="btfscan process-accuracy CAPTURE")
    write_accuracy_table(d, "cap-b", {**r, "corner_rms_px": 0.25}, command="btfscan process-accuracy CAPTURE")
    write_accuracy_table(d, "cap-a", {**r, "corner_rms_px": 0.45}, command="btfscan process-accuracy CAPTURE")
    rows = [ln for ln in d.read_text().splitlines() if ln.startswith("| cap-")]
    assert [ln.split("|")[1].strip() for ln in rows] == ["cap-a", "cap-b"]
    assert "| 0.45 |" in rows[0] and "| 0.25 |" in rows[1]


def test_command_line_records_the_parsed_options():
    p = argparse.ArgumentParser(prog="btfscan study")
    p.add_argument("capture")
    p.add_argument("--size", type=int, default=12)
    p.add_argument("--alphas", type=float, nargs="+", default=[90.0, 120.0])
    p.add_argument("--no-cosine", action="store_true")
    p.add_argument("--keep-cosine", dest="cosine", action="store_false")
    p.add_argument("--out", default=None)
    p.add_argument("--json", default=None)
    args = p.parse_args(["my capture", "--alphas", "75", "180", "--json", "x.json", "--keep-cosine"])
    assert command_line(p, args, omit=("json",)) == "btfscan study 'my capture' --size 12 --alphas 75 180 --keep-cosine"
    args = p.parse_args(["c", "--no-cosine", "--out", "d"])
    assert command_line(p, args) == "btfscan study c --size 12 --alphas 90 120 --no-cosine --out d"
    # the recorded line parses back to the same options
    again = p.parse_args(command_line(p, args).split()[2:])
    assert vars(again) == vars(args)


@pytest.mark.slow
def test_quality_table_cli_end_to_end_lambertian(tmp_path, capsys, run_cli):
    """The command: every method reconstructs a Lambertian texel exactly with cosine handling and
    constant extrapolation, the θ extrapolation errs without; the output path on stdout."""
    md, js = tmp_path / "q.md", tmp_path / "q.json"
    argv = ["quality-table", "--materials", "lambert-white", "--methods", "additive", "--size", "8",
            "--extrapolation", "constant", "--cosine", "both", "--work", str(tmp_path / "w"),
            "--out", str(md), "--json", str(js), "--quiet"]
    assert run_cli(argv) == 0
    assert capsys.readouterr().out.strip() == str(md)
    data = json.loads(js.read_text())
    by_cos = {r["cosine"]: r for r in data["rows"]}
    assert set(by_cos) == {False, True}
    assert by_cos[True]["psnr_linear_db"] > 60 and by_cos[True]["ssim"] > 0.999
    assert by_cos[False]["psnr_linear_db"] < by_cos[True]["psnr_linear_db"] - 10
    text = md.read_text()
    assert "| lambert-white | additive | yes |" in text and "--cosine both" in text
    assert data["command"].startswith("btfscan quality-table --materials lambert-white --methods additive --size 8")
    assert "--json" not in data["command"] and "--quiet" not in data["command"]
    assert not list((tmp_path / "w").glob("rec_*"))  # reconstructions removed once evaluated
    assert np.isfinite(by_cos[False]["psnr_db"])

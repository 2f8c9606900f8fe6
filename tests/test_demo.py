"""``btfscan demo``: end to end on a short capture and a small crop, and its self-contained report."""

from __future__ import annotations

import base64
import io
import json
from html.parser import HTMLParser

import numpy as np
import pytest
from PIL import Image

from btfscan import BtfscanError
from btfscan.demo import MARKER, SECTIONS, DemoSettings, mean_abrdf, run_demo


class _Report(HTMLParser):
    """Sections (data-section) and the images inside each of them."""

    def __init__(self) -> None:
        super().__init__()
        self.sections: dict[str, list[str]] = {}
        self._current: str | None = None
        self.images: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self._current = a.get("data-section")
            self.sections.setdefault(self._current, [])
        elif tag == "img":
            self.images.append(a["src"])
            if self._current is not None:
                self.sections[self._current].append(a["src"])

    def handle_endtag(self, tag):
        if tag == "section":
            self._current = None


# with the processing-accuracy tests on one worker: the session's processed capture is built once
pytestmark = pytest.mark.xdist_group("processed-capture")


def _decode(src: str) -> Image.Image:
    assert src.startswith("data:image/png;base64,"), src[:40]
    img = Image.open(io.BytesIO(base64.b64decode(src.split(",", 1)[1])))
    img.load()
    return img


@pytest.fixture(scope="module")
def demo(tmp_path_factory, processed_capture):

    # the session's short simulated capture (conftest: fabric38, 60 frames a slice at 480×270, seed 5)
    # and its processed slice set and report: the demo tiles, reconstructs, renders and evaluates
    capture, slices = processed_capture
    settings = DemoSettings(
        seconds_per_slice=4, size=24, render_size=64, seed=5, capture=str(capture),
        processed=(str(slices), str(slices.parent / "report")),
    )
    out = tmp_path_factory.mktemp("demo") / "demo-output"
    return out, run_demo(out, settings=settings, quiet=True)


@pytest.mark.slow
def test_demo_report_holds_every_section_with_pictures_that_decode(demo):
    out, report = demo
    assert report == out / "report.html" and not (out.parent / "demo-output.partial").exists()
    text = report.read_text(encoding="utf-8")
    parser = _Report()
    parser.feed(text)
    assert set(SECTIONS) <= set(parser.sections)
    for key in ("fig6", "abrdf", "captured", "processing", "tiles"):
        assert parser.sections[key], f"section {key} has no picture"
    assert len(parser.sections["fig6"]) == 6  # reference, sparse, capture × (additive, model)
    assert len(parser.sections["abrdf"]) == 5  # reference and the four reconstructions
    for src in parser.images:
        img = _decode(src)
        assert img.width > 0 and img.height > 0 and img.mode in ("RGB", "RGBA")
    abrdf = _decode(parser.sections["abrdf"][0])
    assert abrdf.size == (81 * 4, 81 * 4)
    assert "src='http" not in text and "src='/" not in text  # self-contained
    for words in ("additive", "model", "PSNR", "SSIM", "FLIP", "0.2", "theta_v_rms_deg", "seam energy"):
        assert words in text


@pytest.mark.slow
def test_demo_results_against_the_truth(demo):
    out, _ = demo
    summary = json.loads((out / MARKER).read_text())
    (r,) = summary["materials"]
    assert r["material"] == "fabric38"
    for name in ("sparse-additive", "captured-additive", "sparse-model", "captured-model"):
        m = r["rendering_metrics"][name]
        assert np.isfinite(m["psnr_db"]) and 0 <= m["flip"] <= 1 and -1 <= m["ssim"] <= 1
    # the sparse path is close to the reference: only the reconstruction's error
    assert r["rendering_metrics"]["sparse-additive"]["psnr_db"] > 20
    assert r["tiles"]["reference"]["size"] == [16, 16]  # fabric38's period, 1.2 mm at 0.0747 mm
    assert r["tiles"]["captured"]["size"] == [16, 16]
    for stage in ("tile", "render", "evaluate"):  # processing was the fixture's
        assert r["stage_times_s"][stage] > 0
    assert "process" not in r["stage_times_s"] and "simulate" not in r["stage_times_s"]
    assert r["reconstruction_s_per_texel"] > 0
    assert "theta_v_rms_deg" in r["accuracy"]
    # every path in the summary names the final folder, and the stores are there
    assert str(out) in r["paths"]["reference"] and ".partial" not in json.dumps(r["paths"])
    ab = mean_abrdf(r["paths"]["reference"])
    assert ab.shape == (81, 81, 3) and ab.min() >= 0


def test_demo_refuses_existing_outputs(tmp_path, demo):
    out, _ = demo
    with pytest.raises(BtfscanError, match="exists"):
        run_demo(out, quiet=True)
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "mine.txt").write_text("keep")
    with pytest.raises(BtfscanError, match="not written by btfscan demo"):
        run_demo(foreign, quiet=True, overwrite=True)
    assert (foreign / "mine.txt").read_text() == "keep"


def test_demo_cli_usage_errors(run_cli, tmp_path, capsys):
    assert run_cli(["demo", "--out", str(tmp_path / "d"), "--seconds-per-slice", "0"]) == 2
    assert "--seconds-per-slice" in capsys.readouterr().err
    assert run_cli(["demo", "--out", str(tmp_path / "d"), "--material", "nope"]) == 2
    assert "fabric38" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()

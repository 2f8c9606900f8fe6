"""Bad colour charts end to end: a tiny capture on the virtual gantry whose chart is covered, or
overexposed in every frame, processed by ``process_capture``: an error or a warning that names the
chart file (and the patches), never a silently wrong colour correction (docs/errors.md, "Warnings
of btfscan process")."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from btfscan import BtfscanError


def _capture(tmp: Path, **gantry) -> Path:
    """fabric38 at 320×180, 30 frames a turn, no light stills: the smallest capture processing
    takes; its rig file asks for a 48-pixel crop (the sample spans about 80 pixels of the frame)."""
    from btfscan.io import load_rig, save_rig
    from btfscan.simulate import GantrySettings, simulate

    s = GantrySettings(seconds_per_slice=2, fps=15, resolution=(320, 180), truth_size=0, seed=5, workers=1,
                       light_stills=0, shade_step_deg=36.0, **gantry)
    cap = simulate("fabric38", tmp / "cap", settings=s, progress=False)
    rig = load_rig(cap / "rig.toml")
    save_rig(dataclasses.replace(rig, board=dataclasses.replace(rig.board, crop_px=48)), cap / "rig.toml")
    return cap


def _process(cap: Path, out: Path):
    from btfscan.process import ProcessSettings, process_capture

    # 12 azimuths a slice (30 frames a turn hold them), the sample plane left flat: the chart is what counts
    s = ProcessSettings(step_deg=30.0, fit_plane=False)
    return process_capture(cap, out, settings=s, progress=False, workers=1)


def test_covered_chart_is_refused(tmp_path):
    """A chart covered by a matte black card (``chart_gain=0``): its patches read, but no 3×3 colour
    matrix maps them onto the chart's values; processing stops naming the chart file and the field
    instead of correcting every image with a wild matrix (before this check it fitted entries of ±300)."""
    cap = _capture(tmp_path, chart_gain=0.0)
    out = tmp_path / "s.zarr"
    with pytest.raises(BtfscanError) as err:
        _process(cap, out)
    msg = str(err.value)
    assert msg.startswith(f"{cap / 'targets' / 'chart.toml'}: the colour chart's readings do not match its values"), msg
    assert "rig.toml chart.center_mm" in msg
    de = float(re.search(r"mean ΔE2000 ([\d.]+) after the best 3×3 colour matrix", msg).group(1))
    assert de > 10.0  # a visible chart reads 0.5-1.5 here
    assert not out.exists() and not Path(str(out) + ".partial").exists()


def test_overexposed_chart_is_named(tmp_path):
    """A capture overexposed by 2 EV: the chart's light patches sit at or over the clipping level in
    (nearly) every frame. They are left out of the colour fit and named in a warning that names the
    chart file; the matrix is fitted on the other patches, well (a median over the few frames where a
    light patch is just short of clipping would pull the fit to ΔE2000 ≈ 11), next to the slices'
    clipping warnings."""
    from btfscan.io import open_imageset
    from btfscan.process import CHART_MIN_READABLE

    cap = _capture(tmp_path, exposure_compensation_ev=1.333)
    prov = open_imageset(_process(cap, tmp_path / "s.zarr")).provenance
    chart = [w for w in prov["warnings"] if w.startswith(f"{cap / 'targets' / 'chart.toml'}: ")]
    assert len(chart) == 1, prov["warnings"]
    m = re.search(r": patches (.+) saturated or unreadable in more than (\d+)% of the grid frames; "
                  r"colour matrix fitted on the other (\d+) \(", chart[0])
    assert m, chart[0]
    named = m.group(1).split(", ")
    assert {"white 9.5 (.05 D)", "yellow"} <= set(named) and int(m.group(3)) == 24 - len(named)
    assert int(m.group(2)) == round(100 * (1 - CHART_MIN_READABLE))
    assert "lower the exposure" in chart[0]
    assert prov["delta_e2000_mean"] < 5.0  # the fit on the readable patches: no "fits poorly" warning
    clipped = [w for w in prov["warnings"] if "the video is overexposed throughout" in w]
    assert len(clipped) >= 4, prov["warnings"]


@pytest.mark.parametrize("gain", [-1.0, float("nan"), float("inf")])
def test_chart_gain_is_checked(tmp_path, gain):
    """A chart gain that no chart has is refused before anything is written."""
    from btfscan.simulate import GantrySettings, simulate

    with pytest.raises(BtfscanError, match=r"chart_gain must be a finite number >= 0, got "):
        simulate("fabric38", tmp_path / "cap", settings=GantrySettings(chart_gain=gain), progress=False)
    assert not any(tmp_path.iterdir())

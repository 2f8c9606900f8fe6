"""`btfscan process` end to end on a small synthetic capture in the documented format, the stage
cache (resume, partial rerun), the report, and every bad-input case a capture can have."""

from __future__ import annotations

import re
import shutil
import tomllib
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
import tomli_w
import zarr

from btfscan import BtfscanError
from btfscan.geometry import circular_difference
from btfscan.io import open_imageset
from btfscan.process import FrameRegistrar, ProcessSettings, process_capture
from tests.helpers.synth import write_synthetic_capture

FRAMES = 60  # 6° per frame
SETTINGS = ProcessSettings(window=1, plane_fit_size=48, plane_frames_per_slice=4)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    root = tmp_path_factory.mktemp("capture") / "cap"
    root, truth = write_synthetic_capture(root, frames_per_slice=FRAMES, crop_px=32, calib_views=10, seed=1)
    return root, truth


@pytest.fixture(scope="module")
def processed(capture, tmp_path_factory):
    root, truth = capture
    out = tmp_path_factory.mktemp("out") / "slices.zarr"
    rep = out.parent / "report"
    path = process_capture(root, out, report=rep, settings=SETTINGS, progress=False, workers=2)
    return path, rep, truth


def test_end_to_end_accuracy(processed):
    path, rep, truth = processed
    ds = open_imageset(path, kind="slices")
    assert ds.shape == (240, 32, 32, 3) and ds.sampling == "slices"
    assert sorted(np.bincount(ds.slice_index).tolist()) == [30] * 8
    g = zarr.open_group(str(path), mode="r")
    frames = g["frame_index"][...]
    meas = g["measured_directions"][...]
    specs = ds.slices
    # view directions against the truth (camera at 7.5°·k, nominal elevation; sample 0.3 mm deep)
    tv_true = np.array([specs[i].theta_v for i in ds.slice_index])
    pv_true = frames * 360.0 / FRAMES
    assert np.sqrt(np.mean((meas[:, 2] - tv_true) ** 2)) < 0.5
    assert np.sqrt(np.mean(circular_difference(meas[:, 3], pv_true) ** 2)) < 0.5
    # arm coupling: φi from φv and α for every image
    for k in range(240):
        s = specs[ds.slice_index[k]]
        assert abs(circular_difference(ds.directions[k, 1], s.light_azimuth(ds.directions[k, 3]))) < 0.2
    # height of the sample plane below the border
    plane = ds.provenance["plane"]["plane"]
    assert plane["height_mm"] == pytest.approx(0.3, abs=0.05)
    # exposure compensation: the Lambertian sample reads the same in every frame of a slice,
    # although the simulated auto exposure varies by ±20 %
    img = ds.images[...].astype(np.float32)
    for sl in range(8):
        m = img[ds.slice_index == sl].mean(axis=(1, 2, 3))
        assert m.std() / m.mean() < 0.02
    # value convention: reflectance · cos θi (texture mean ≈ 0.4 → 0.4·cos θi within 15 %)
    for sl in range(8):
        m = img[ds.slice_index == sl].mean()
        assert m == pytest.approx(0.4 * np.cos(np.radians(specs[sl].theta_i)), rel=0.15)
    assert ds.provenance["delta_e2000_mean"] < ds.provenance["delta_e2000_before_mean"]
    # the report
    html = (rep / "index.html").read_text()
    for src in re.findall(r"src='([^']+)'", html):
        assert (rep / src).is_file()
    assert "Stage times" in html and "Colour chart" in html and "Flat fields" in html


def _stage_results(out: Path) -> dict[str, tuple[int, int]]:
    """{result folder in the stage cache ``<out>.work`` (``<stage>-<key>``): identity of its ``done``
    mark}; a stage computed again writes its result anew (docs/processing.md)."""
    marks = sorted(Path(str(out) + ".work").glob("*/done"))
    return {m.parent.name: (m.stat().st_ino, m.stat().st_mtime_ns) for m in marks}


def test_cache_resumes_and_reruns_only_what_changed(processed, capture):
    path, _, _ = processed
    root, _ = capture
    before = open_imageset(path).images[...]
    cached = _stage_results(path)
    assert {k.split("-")[0] for k in cached} >= {"calibrate", "scan", "select", "plane", "slice"}
    # same settings: every stage from the cache (none computed again, none new), same result
    process_capture(root, path, settings=SETTINGS, progress=False, overwrite=True)
    assert _stage_results(path) == cached
    assert np.array_equal(open_imageset(path).images[...], before)
    # a compensation setting: only the per-slice stage reruns (scan, selection, plane stay cached)
    import dataclasses

    process_capture(root, path, settings=dataclasses.replace(SETTINGS, black_degree=0), progress=False,
                    overwrite=True)
    after = _stage_results(path)
    assert {k: after[k] for k in cached} == cached
    new = set(after) - set(cached)
    assert len(new) == 8 and {k.split("-")[0] for k in new} == {"slice"}
    assert not np.array_equal(open_imageset(path).images[...], before)


def test_slices_processed_in_parallel_give_the_same_slice_set(capture, tmp_path):
    root, _ = capture
    one = process_capture(root, tmp_path / "one.zarr", settings=SETTINGS, progress=False, workers=1)
    two = process_capture(root, tmp_path / "two.zarr", settings=SETTINGS, progress=False, workers=3)
    a, b = open_imageset(one), open_imageset(two)
    assert np.array_equal(a.images[...], b.images[...])
    assert np.array_equal(a.directions, b.directions) and np.array_equal(a.slice_index, b.slice_index)
    times = b.provenance["stage_times_s"]
    assert {"scan", "select", "register+compensate"} <= set(times) and all(v >= 0 for v in times.values())
    with pytest.raises(BtfscanError, match="workers must be >= 1"):
        process_capture(root, tmp_path / "x.zarr", settings=SETTINGS, progress=False, workers=0)


def test_flat_fields_are_stored_and_only_the_write_stage_reruns(processed, capture, tmp_path):
    import dataclasses

    from btfscan.process import flat_field
    from btfscan.process import texel_grid_mm

    path, _, _ = processed
    root, _ = capture
    on, off = tmp_path / "on.zarr", tmp_path / "off.zarr"
    for p in (on, off):  # the fixture's stage cache (other tests may rewrite its slice set)
        shutil.copytree(Path(str(path) + ".work"), Path(str(p) + ".work"))

    cached = {p: _stage_results(p) for p in (on, off)}
    process_capture(root, on, settings=SETTINGS, progress=False)
    process_capture(root, off, settings=dataclasses.replace(SETTINGS, flatten=False, dtype="float32"), progress=False)
    assert {p: _stage_results(p) for p in (on, off)} == cached  # every cached stage reused, none computed
    a, b = open_imageset(on), open_imageset(off)
    g_on, g_off = zarr.open_group(str(on), mode="r"), zarr.open_group(str(off), mode="r")
    assert "flat_field" not in g_off and b.provenance["flat_field_span_pct"] is None
    coef = g_on["flat_field"][...]
    assert coef.shape == (240, 6, 3) and np.all(coef[:, 0] == 0)
    x, y = texel_grid_mm(a.width, a.pixel_pitch_mm)
    scale = a.width * a.pixel_pitch_mm / 2
    imgs_off = b.images[...]
    for k in range(0, 240, 7):  # flattened = unflattened × the stored field (float16 rounding)
        want = imgs_off[k] * flat_field(coef[k], x, y, scale=scale)
        assert np.allclose(a.images[k].astype(np.float32), want, rtol=2e-3, atol=1e-4)
    span = a.provenance["flat_field_span_pct"]
    assert 0 < span["median"] <= span["max"] < 50


# --------------------------------------------------------------------------------------------
# bad input: a clear error, a non-zero exit, no output that looks complete


def _copy(capture, tmp_path) -> Path:
    root, _ = capture
    dst = tmp_path / "cap"
    shutil.copytree(root, dst)
    return dst


@pytest.fixture
def run_fails(run_cli, capsys):
    """``run_fails(cap, tmp_path, pattern)``: ``btfscan process`` of ``cap`` fails with a message
    matching ``pattern`` and leaves no output."""

    def run(cap: Path, tmp_path, pattern: str) -> None:
        out = tmp_path / "o.zarr"
        rc = run_cli(["process", str(cap), "--out", str(out), "--quiet", "--window", "1"])
        err = capsys.readouterr().err
        assert rc != 0
        assert re.search(pattern, err), err
        assert not out.exists()

    return run


def _edit_rig(cap: Path, f) -> None:
    d = tomllib.loads((cap / "rig.toml").read_text())
    f(d)
    (cap / "rig.toml").write_text(tomli_w.dumps(d))


def _write_video(path: Path, frames, fps=30):
    c = av.open(str(path), "w")
    st = c.add_stream("mjpeg", rate=fps)
    st.width, st.height, st.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuvj420p"
    for f in frames:
        for p in st.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
            c.mux(p)
    for p in st.encode():
        c.mux(p)
    c.close()


def test_missing_video(capture, tmp_path, run_fails):
    cap = _copy(capture, tmp_path)
    (cap / "videos" / "axial_65_30.avi").unlink()
    run_fails(cap, tmp_path, r"slices\[1\]\.video.*axial_65_30\.avi.*does not exist")


def test_extra_video(capture, tmp_path, run_fails):
    cap = _copy(capture, tmp_path)
    shutil.copy(cap / "videos" / "axial_30_30.avi", cap / "videos" / "axial_30_30_retake.avi")
    run_fails(cap, tmp_path, r"axial_30_30_retake\.avi: video not listed in rig\.toml")


def test_unreadable_video(capture, tmp_path, run_fails):
    cap = _copy(capture, tmp_path)
    (cap / "videos" / "diagonal_30_65.avi").write_bytes(b"\x00garbage" * 1000)
    run_fails(cap, tmp_path, r"diagonal_30_65\.avi: unreadable video")


def test_truncated_video(capture, tmp_path, run_fails):
    cap = _copy(capture, tmp_path)
    v = cap / "videos" / "diagonal_65_65.avi"
    data = v.read_bytes()
    v.write_bytes(data[: int(len(data) * 0.6)])
    run_fails(cap, tmp_path, r"diagonal_65_65\.avi: .*(truncated|unreadable)")


def test_wrong_resolution_and_frame_rate(capture, tmp_path, run_fails):
    cap = _copy(capture, tmp_path)

    def res(d):
        d["camera"]["resolution"] = [1280, 720]

    _edit_rig(cap, res)
    run_fails(cap, tmp_path, r"\.avi: slice \w+: video is 480×270, rig\.toml camera\.resolution says 1280×720")
    cap2 = tmp_path / "cap2"
    shutil.copytree(capture[0], cap2)

    def fps(d):
        d["camera"]["fps"] = 25.0

    _edit_rig(cap2, fps)
    run_fails(cap2, tmp_path, r"video runs at 30 fps, rig\.toml camera\.fps says 25")


def test_rig_contradicting_the_videos(capture, tmp_path, run_fails):
    cap = _copy(capture, tmp_path)

    def drop(d):
        d["slices"] = d["slices"][:7]

    _edit_rig(cap, drop)
    # the eighth video is now an extra file, and a canonical slice is missing
    run_fails(cap, tmp_path, r"(video not listed in rig\.toml|missing canonical slice)")


def test_missing_targets(capture, tmp_path, run_fails):
    cap = _copy(capture, tmp_path)
    (cap / "targets" / "black.brdf").unlink()
    run_fails(cap, tmp_path, r"field 'black\.brdf'.*targets/black\.brdf.*does not exist")
    cap2 = tmp_path / "cap2"
    shutil.copytree(capture[0], cap2)
    (cap2 / "targets" / "black.brdf").write_bytes(b"\0" * 100)
    run_fails(cap2, tmp_path, r"black\.brdf: expected a UTIA BRDF binary")


def test_frames_without_border(capture, tmp_path, run_fails):
    cap = _copy(capture, tmp_path)
    grey = [np.full((270, 480, 3), 90 + 2 * (k in (20, 50)), np.uint8) for k in range(FRAMES)]
    _write_video(cap / "videos" / "axial_30_65.avi", grey)
    run_fails(cap, tmp_path, r"slice axial_30_65 .*frame \d+: the white border could not be found")


def test_a_frame_without_border_is_replaced_by_a_neighbour(processed, capture, tmp_path, capsys, run_cli):
    path0, _, _ = processed
    ds0 = open_imageset(path0)
    sl = [i for i, s in enumerate(ds0.slices) if s.name == "axial_30_65"][0]
    chosen = zarr.open_group(str(path0), mode="r")["frame_index"][...][ds0.slice_index == sl]
    grid = np.abs(((ds0.directions[ds0.slice_index == sl, 3] + 7.5) % 15) - 7.5) < 1e-6
    target = int(chosen[grid][4])  # a grid frame the first run chose
    cap = _copy(capture, tmp_path)
    path = cap / "videos" / "axial_30_65.avi"
    with av.open(str(path)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    f = np.ascontiguousarray(frames[target])
    h, w = f.shape[:2]
    for a in np.radians([0, 45, 90, 135]):  # dark cuts through the white border: no quadrilateral left
        d = np.array([np.cos(a), np.sin(a)]) * w
        cv2.line(f, tuple(int(v) for v in (w / 2 - d[0], h / 2 - d[1])),
                 tuple(int(v) for v in (w / 2 + d[0], h / 2 + d[1])), (0, 0, 0), 9)
    frames[target] = f
    _write_video(path, frames)
    out = tmp_path / "o.zarr"
    rc = run_cli(["process", str(cap), "--out", str(out), "--quiet", "--window", "1"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert re.search(rf"warning: .*axial_30_65.*frame {target}\b.*using a neighbouring frame", err), err
    ds = open_imageset(out)
    fr = zarr.open_group(str(out), mode="r")["frame_index"][...][ds.slice_index == sl].tolist()
    assert target not in fr and (target - 1 in fr or target + 1 in fr)


def test_frames_too_dark(capture, tmp_path, run_fails):
    cap = _copy(capture, tmp_path)
    dark = [np.full((270, 480, 3), 1, np.uint8) for k in range(FRAMES)]
    _write_video(cap / "videos" / "diagonal_30_30.avi", dark)
    run_fails(cap, tmp_path, r"slice diagonal_30_30 .*no usable frame for azimuth .*too dark")


def test_interrupted_output_is_not_complete(processed, capture, tmp_path, monkeypatch):
    path, _, _ = processed
    root, _ = capture
    out = tmp_path / "x.zarr"
    shutil.copytree(str(path) + ".work", str(out) + ".work")  # every stage cached: fail while writing

    def fail(*a, **k):
        raise BtfscanError("simulated failure while writing")

    from btfscan.io import ImageSetWriter

    monkeypatch.setattr(ImageSetWriter, "add_array", fail)
    with pytest.raises(BtfscanError, match="simulated failure"):
        process_capture(root, out, settings=SETTINGS, progress=False)
    assert not out.exists()
    with pytest.raises(BtfscanError, match="interrupted write"):
        open_imageset(out)


def test_grid_images_are_the_weighted_mean_of_the_frames_around_their_azimuth(capture, tmp_path, monkeypatch):
    import dataclasses

    from btfscan.process import RotationModel

    root, _ = capture
    orig = FrameRegistrar.__call__

    def numbered(self, raw, rvec, tvec, spec, label, **kw):  # every frame's crop holds its index
        crop, *rest = orig(self, raw, rvec, tvec, spec, label, **kw)
        return (np.full_like(crop, float(label.rsplit(" ", 1)[1])), *rest)

    monkeypatch.setattr(FrameRegistrar, "__call__", numbered)
    # ±12° at 6° per frame: the 3–4 frames within 2 frames of each grid azimuth
    out = process_capture(root, tmp_path / "s.zarr", progress=False,
                          settings=dataclasses.replace(SETTINGS, grid_average_deg=12.0, colour=False, dtype="float32"))
    ds = open_imageset(out, kind="slices")
    start = 0.0  # the synthetic rig's start azimuth
    checked = 0
    for sl, spec in enumerate(ds.slices):
        rot = RotationModel(**ds.provenance["rotation"][spec.name])
        m = np.flatnonzero(ds.slice_index == sl)
        d = ds.directions[m]
        grid = m[np.abs(((d[:, 3] - start + 7.5) % 15) - 7.5) < 1e-9]
        assert len(grid) == 24
        for k in grid:
            c = float(rot.frame_of(ds.directions[k, 3], n_frames=FRAMES))
            if 2 < c < FRAMES - 3:  # the window does not wrap: the mean frame index is the grid's frame
                # (the per-slice stage keeps float16: a relative precision of 5e-4)
                assert float(ds.images[k].mean()) == pytest.approx(c, rel=1e-3)
                checked += 1
    assert checked > 150

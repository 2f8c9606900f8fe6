"""The register stage's reads of a frame: only the pixels it reads converted (``FramePixels``), the
undistorted border window made from its source pixels only, the black reference's compiled
look-up; each the same values as the whole-frame path it replaces."""

from __future__ import annotations

import av
import numpy as np
import pytest

from btfscan.io import black_reference_brdf
from btfscan.process import CameraModel, FramePixels, StoredFrame, Undistorter, VideoColour, frame_rgb


def _frame(h=37, w=54, fmt="yuv420p", seed=0):
    rgb = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    return av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format=fmt)


@pytest.mark.parametrize("fmt", ["yuv420p", "yuv422p", "yuv444p"])
@pytest.mark.parametrize("colour", [VideoColour("full", "bt601"), VideoColour("limited", "bt709")])
def test_regions_and_pixels_are_the_whole_frames_values(fmt, colour):
    fr = _frame(fmt=fmt)
    full = frame_rgb(fr, colour)
    px = FramePixels(fr, colour)
    assert px.shape == full.shape
    for box in [(0, 0, 54, 37), (3, 1, 9, 4), (1, 2, 2, 3), (17, 11, 54, 37), (0, 36, 5, 37)]:
        x0, y0, x1, y1 = box
        np.testing.assert_array_equal(px.region(*box), full[y0:y1, x0:x1])  # odd starts share their chroma
    ys, xs = np.array([0, 36, 5, 36, 0]), np.array([0, 53, 7, 0, 53])
    np.testing.assert_array_equal(px.pixels(ys, xs), full[ys, xs])


def test_a_kept_frames_pixels_are_what_frame_rgb_makes_of_it_inside_and_outside_its_region():
    fr, c = _frame(), VideoColour("full", "bt601")
    sf = StoredFrame.from_frame(fr, (9, 5, 31, 20))
    full = frame_rgb(sf, c)  # the region's values (and what frame_rgb puts outside it)
    px = FramePixels(sf, c)
    for box in [(0, 0, 54, 37), (10, 6, 30, 19), (25, 15, 50, 30), (40, 25, 50, 30)]:
        x0, y0, x1, y1 = box
        np.testing.assert_array_equal(px.region(*box), full[y0:y1, x0:x1])
    ys, xs = np.array([6, 0, 19, 30]), np.array([10, 0, 30, 12])
    np.testing.assert_array_equal(px.pixels(ys, xs), full[ys, xs])


def test_a_rotated_frame_and_an_array_read_through_the_whole_frame():
    fr, c = _frame(), VideoColour("full", "bt601")
    full = frame_rgb(fr, c, rotation=90)
    px = FramePixels(fr, c, rotation=90)
    assert px.shape == (54, 37, 3)
    np.testing.assert_array_equal(px.region(2, 3, 20, 40), full[3:40, 2:20])
    arr = FramePixels(full, None)
    np.testing.assert_array_equal(arr.pixels(np.array([1, 50]), np.array([36, 0])), full[[1, 50], [36, 0]])


def test_an_unreadable_frame_is_an_error_naming_it():
    from btfscan import BtfscanError

    class Broken:
        height, width = 4, 6

        class format:  # noqa: N801 - PyAV's attribute
            name = "gray"

        def to_ndarray(self, **kw):
            raise ValueError("truncated")

    with pytest.raises(BtfscanError, match=r"^v\.avi: frame 3 unreadable \(ValueError: truncated\)"):
        FramePixels(Broken(), VideoColour("full", "bt601"), label="v.avi: frame 3").full()


@pytest.mark.parametrize("dist", [[-0.25, 0.12, 0.001, -0.002, 0.0], [0.0] * 5])
def test_the_undistorted_window_from_its_source_pixels_is_the_whole_frames(dist):
    K = np.array([[900.0, 0, 321.3], [0, 905.0, 178.8], [0, 0, 1]])
    und = Undistorter(CameraModel(K, np.array(dist), 640, 360, 0.1, 10))
    gray = np.random.default_rng(2).integers(0, 256, (360, 640), dtype=np.uint8)
    read = []

    def source(a, b, c, d):
        read.append((c - a) * (d - b))
        return gray[b:d, a:c]

    for box in [(100, 60, 420, 300), (0, 0, 640, 360), (0, 0, 37, 25), (600, 330, 640, 360), (300, 170, 301, 171)]:
        np.testing.assert_array_equal(und.region_from(source, *box), und.region(gray, *box))
    assert read[0] < 0.5 * 640 * 360  # only the window's neighbourhood is made


def test_the_compiled_black_reference_look_up_is_the_array_sums():
    b = black_reference_brdf()
    rng = np.random.default_rng(4)
    n = 300  # above the compiled path's threshold; 30 points at a time take the array path
    args = [rng.uniform(-5, 85, n), rng.uniform(-400, 400, n), rng.uniform(0, 80, n), rng.uniform(-30, 720, n)]
    whole = b.evaluate(*args)
    parts = np.concatenate([b.evaluate(*[a[i:i + 30] for a in args]) for i in range(0, n, 30)])
    np.testing.assert_array_equal(whole, parts)
    assert whole.shape == (n, 3) and np.all(whole > 0)


@pytest.mark.xdist_group("processed-capture")
def test_the_registrar_reading_only_what_it_needs_gives_the_whole_frames_result(processed_capture):
    import zarr

    from btfscan.io import open_imageset
    from btfscan.process import FrameRegistrar, ProcessSettings, SamplePlane, iter_frames, load_inputs, video_info

    cap, out = processed_capture
    ds = open_imageset(out)
    g = zarr.open_group(str(out), mode="r")
    inputs = load_inputs(cap)
    cam = CameraModel.from_dict(ds.provenance["camera"])
    reg = FrameRegistrar(inputs.rig, inputs.chart, inputs.black, cam, SamplePlane(**ds.provenance["plane"]["plane"]),
                         ProcessSettings())
    (entry, path), spec = inputs.entries[1], inputs.specs[1]
    i = int(np.flatnonzero(np.asarray(ds.slice_index) == 1)[3])
    k, rv, tv = int(g["frame_index"][i]), np.asarray(g["rvec"][i]), np.asarray(g["tvec"][i])
    info = video_info(path)
    (_, fr), = iter_frames(path, [k], progress=False, info=info, convert=False)
    full = frame_rgb(fr, info.colour, rotation=info.rotation)
    for chart in (True, False):
        a = reg(FramePixels(fr, info.colour, rotation=info.rotation), rv, tv, spec, "f", chart=chart)
        b = reg(full, rv, tv, spec, "f", chart=chart)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[2], b[2]) if chart else None
        assert a[3] == b[3] and (a[2] is None) == (not chart)


@pytest.mark.parametrize("fmt", ["yuv420p", "yuv422p", "yuv444p"])
@pytest.mark.parametrize("colour", [VideoColour("full", "bt601"), VideoColour("limited", "bt709")])
def test_gray_regions_and_scattered_samples_are_the_whole_frames_values(fmt, colour):
    import cv2

    from btfscan.process import linearize

    fr = _frame(fmt=fmt, seed=3)
    full = frame_rgb(fr, colour)
    gray = cv2.cvtColor(full, cv2.COLOR_RGB2GRAY)
    px = FramePixels(fr, colour)
    for x0, y0, x1, y1 in [(0, 0, 54, 37), (3, 1, 9, 4), (1, 2, 2, 3), (17, 11, 54, 37), (53, 36, 54, 37)]:
        np.testing.assert_array_equal(px.gray_region(x0, y0, x1, y1), gray[y0:y1, x0:x1])
    # a kept frame's region: inside it the same values, beyond it what its region() gives
    kept = FramePixels(StoredFrame.from_frame(fr, (10, 6, 40, 30)), colour)
    np.testing.assert_array_equal(kept.gray_region(11, 7, 39, 29), gray[7:29, 11:39])
    np.testing.assert_array_equal(kept.gray_region(0, 0, 20, 20),
                                  cv2.cvtColor(kept.region(0, 0, 20, 20), cv2.COLOR_RGB2GRAY))
    rng = np.random.default_rng(1)
    ys, xs = rng.integers(0, 37, 300), rng.integers(0, 54, 300)
    dest = rng.permutation(400)[:300]
    raw, lin = np.zeros((400, 3), np.uint8), np.zeros((400, 3), np.float32)
    lut = linearize(np.arange(256, dtype=np.uint8), "srgb")
    assert px.scatter(ys, xs, dest, raw, lin, lut)
    np.testing.assert_array_equal(raw[dest], full[ys, xs])
    np.testing.assert_array_equal(lin[dest], linearize(full[ys, xs], "srgb"))
    assert not kept.scatter(np.array([0]), np.array([0]), np.array([0]), raw, lin, lut)  # beyond its region
    assert not FramePixels(full, colour).scatter(ys, xs, dest, raw, lin, lut)  # an RGB frame: not planar


@pytest.mark.parametrize("fmt", ["yuv420p", "yuv422p", "yuv444p"])
def test_gray_at_bilinear_taps_is_the_whole_frames_gray_there_and_zero_elsewhere(fmt):
    import cv2

    colour = VideoColour("limited", "bt709")
    fr = _frame(fmt=fmt, seed=5)
    gray = cv2.cvtColor(frame_rgb(fr, colour), cv2.COLOR_RGB2GRAY)
    px = FramePixels(fr, colour)
    x0, y0, x1, y1 = 5, 3, 50, 33
    rng = np.random.default_rng(3)
    taps = np.column_stack([rng.integers(x0 - 2, x1 + 1, 60), rng.integers(y0 - 2, y1 + 1, 60)]).astype(np.int16)
    want = np.zeros((y1 - y0, x1 - x0), bool)
    for tx, ty in taps.astype(int):  # the 2 × 2 pixels from each tap, clamped into the box
        for dy in (0, 1):
            for dx in (0, 1):
                want[min(max(ty + dy - y0, 0), y1 - y0 - 1), min(max(tx + dx - x0, 0), x1 - x0 - 1)] = True
    got = px.gray_taps(taps, x0, y0, x1, y1)
    np.testing.assert_array_equal(got[want], gray[y0:y1, x0:x1][want])
    assert not got[~want].any() and want.sum() < want.size
    np.testing.assert_array_equal(px.gray_taps(taps - np.array([x0, y0], np.int16), x0, y0, x1, y1, relative=True),
                                  got)
    assert FramePixels(frame_rgb(fr, colour), colour).gray_taps(taps, x0, y0, x1, y1) is None  # not planar
    kept = FramePixels(StoredFrame.from_frame(fr, (10, 6, 40, 30)), colour)
    assert kept.gray_taps(taps, x0, y0, x1, y1) is None  # the box leaves its region
    inner = kept.gray_taps(taps, 12, 8, 38, 28)  # inside it: the whole frame's values at the taps
    sub = np.zeros((20, 26), bool)
    for tx, ty in taps.astype(int):
        for dy in (0, 1):
            for dx in (0, 1):
                sub[min(max(ty + dy - 8, 0), 19), min(max(tx + dx - 12, 0), 25)] = True
    np.testing.assert_array_equal(inner[sub], gray[8:28, 12:38][sub])


@pytest.mark.parametrize("fmt", ["yuv420p", "yuv444p"])
def test_a_linearised_region_is_the_table_look_up_of_the_converted_region(fmt):
    from btfscan.process import linearize

    colour = VideoColour("limited", "bt709")
    fr = _frame(fmt=fmt, seed=6)
    lut = linearize(np.arange(256, dtype=np.uint8), "srgb")
    for px in (FramePixels(fr, colour), FramePixels(StoredFrame.from_frame(fr, (10, 6, 40, 30)), colour),
               FramePixels(frame_rgb(fr, colour), colour)):
        for box in [(0, 0, 54, 37), (11, 7, 39, 29), (3, 1, 9, 4)]:  # inside and beyond a kept region
            got = px.linear_region(*box, lut)
            assert got.dtype == np.float32
            np.testing.assert_array_equal(got, linearize(px.region(*box), "srgb"))

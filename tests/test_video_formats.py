"""The videos real cameras write: H.264, HEVC and M-JPEG in MP4, MOV, AVI and MTS, limited and
full range, BT.601 and BT.709, rotation metadata, variable frame rates (docs/capture-format.md).

Decode-level tests write small videos with PyAV from known RGB frames (their YCbCr computed here,
independently of btfscan) and check what btfscan decodes; tiny captures of the virtual gantry in
H.264/MP4 and MTS (limited range), HEVC/MOV (full range) and M-JPEG/AVI (limited range) go through
simulate -> process -> accuracy against the truth, and one whose video lies about its range is
warned about and overridden by the rig file.
"""

from __future__ import annotations

import dataclasses
import tomllib
from fractions import Fraction

import av
import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.io import default_rig, open_imageset, rig_from_dict, rig_to_dict
from btfscan.process import (
    FrameScan,
    VideoInfo,
    decode_frames,
    iter_frames,
    range_warnings,
    scan_video,
    variable_rate,
    video_info,
)
from tests.helpers.captures import linked_capture

W, H = 64, 48
KRB = {"bt601": (0.299, 0.114), "bt709": (0.2126, 0.0722)}
FORMAT = {"avi": "avi", "mp4": "mp4", "mov": "mov", "mts": "mpegts"}
ENCODER = {"mjpeg": "mjpeg", "h264": "libx264", "hevc": "libx265"}


def _frames(n: int, seed: int = 0) -> np.ndarray:
    """n RGB frames of 8×8 blocks (chroma 4:2:0 is exact on them), with black and white blocks."""
    rng = np.random.default_rng(seed)
    f = rng.integers(20, 236, (n, H // 8, W // 8, 3)).astype(np.uint8)
    f[:, 0, 0] = 0
    f[:, 0, 1] = 255
    f[:, 1, 0] = (np.arange(n) * 7 % 200 + 20)[:, None]  # a block that tells the frames apart
    return f.repeat(8, 1).repeat(8, 2)


def _yuv420(rgb: np.ndarray, matrix: str, rng: str) -> np.ndarray:
    """The YCbCr 4:2:0 planes (stacked, as PyAV takes them) of an RGB frame."""
    kr, kb = KRB[matrix]
    f = rgb.astype(np.float64) / 255
    y = kr * f[..., 0] + (1 - kr - kb) * f[..., 1] + kb * f[..., 2]
    u, v = (f[..., 2] - y) / (2 * (1 - kb)), (f[..., 0] - y) / (2 * (1 - kr))
    Y, U, V = (255 * y, 128 + 255 * u, 128 + 255 * v) if rng == "full" else (16 + 219 * y, 128 + 224 * u, 128 + 224 * v)
    h, w = y.shape
    U, V = (c.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3)) for c in (U, V))
    return np.concatenate([np.clip(np.rint(c), 0, 255).astype(np.uint8).ravel() for c in (Y, U, V)]).reshape(-1, w)


def _write(path, frames, *, codec="h264", matrix="bt709", rng="limited", tag_range=None, rotation=0, gop=30,
           pts=None, time_base=None):
    """Write ``frames`` (RGB) as ``codec`` in the container of ``path``'s suffix, tagged with
    ``tag_range`` (default: the true range), stored turned by −``rotation`` with a display matrix."""
    from av.video.reformatter import ColorRange, Colorspace

    c = av.open(str(path), "w", format=FORMAT[path.suffix[1:]])
    st = c.add_stream(ENCODER[codec], rate=30)
    stored = [np.rot90(f, -rotation // 90) if rotation else f for f in frames]
    st.height, st.width = stored[0].shape[:2]
    tag = tag_range or rng
    st.pix_fmt = "yuvj420p" if codec == "mjpeg" and rng == "full" else "yuv420p"
    cc = st.codec_context
    cc.color_range = ColorRange.JPEG if tag == "full" else ColorRange.MPEG
    cc.colorspace = Colorspace.ITU709 if matrix == "bt709" else Colorspace.ITU601
    if time_base is not None:
        st.time_base = cc.time_base = time_base
    if codec == "mjpeg":
        cc.qmin = cc.qmax = 2
        if st.pix_fmt == "yuv420p":
            cc.options = {"strict": "-1"}
    elif codec == "h264":
        st.options = {"qp": "0", "g": str(gop), "preset": "ultrafast"}  # lossless: the planes come back exactly
    else:
        st.options = {"x265-params": f"lossless=1:log-level=error:keyint={gop}"}
    if rotation:
        st.set_display_rotation(rotation)
    for i, f in enumerate(stored):
        vf = av.VideoFrame.from_ndarray(_yuv420(np.ascontiguousarray(f), matrix, rng), format=st.pix_fmt)
        vf.pts = i if pts is None else int(pts[i])
        if time_base is not None:
            vf.time_base = time_base
        vf.color_range, vf.colorspace = cc.color_range, cc.colorspace
        for p in st.encode(vf):
            c.mux(p)
    for p in st.encode():
        c.mux(p)
    c.close()
    return path


# each codec, container, range and matrix in at least one combination (HEVC cannot go in AVI,
# M-JPEG not in MPEG-TS; JPEG is BT.601 by definition)
COMBOS = [("mjpeg", "avi", "full", "bt601"), ("mjpeg", "mov", "limited", "bt601"), ("mjpeg", "mp4", "full", "bt601"),
          ("h264", "mp4", "limited", "bt709"), ("h264", "mov", "full", "bt709"), ("h264", "avi", "limited", "bt601"),
          ("h264", "mts", "limited", "bt709"), ("hevc", "mp4", "limited", "bt709"), ("hevc", "mov", "full", "bt601"),
          ("hevc", "mts", "full", "bt709")]


@pytest.mark.parametrize("codec,box,rng,matrix", COMBOS, ids=["-".join(c) for c in COMBOS])
def test_decoded_frames_are_the_written_frames(tmp_path, codec, box, rng, matrix):
    frames = _frames(6, seed=len(codec) + len(box))
    p = _write(tmp_path / f"v.{box}", frames, codec=codec, matrix=matrix, rng=rng)
    info = video_info(p)
    assert (info.width, info.height, info.codec) == (W, H, codec)
    assert (info.colour_range, info.colour_matrix, info.colour_source) == (rng, matrix, "tag/tag")
    got = decode_frames(p, [0, 2, 5], progress=False, info=info)
    assert got.shape == (3, H, W, 3) and got.dtype == np.uint8
    err = got.astype(float) - frames[[0, 2, 5]]
    inner = err[:, 8:-8, 8:-8]  # away from the frame's edge (M-JPEG rings at its blocks there)
    noise = 4.0 if codec == "mjpeg" else 1.5  # the 8-bit YCbCr rounding (and JPEG's quantisation of sharp edges)
    assert abs(err.mean()) < 0.3 and np.abs(inner).mean() < noise / 2
    assert np.abs(err[:, :8, :16]).max() <= 2 * noise  # black stays black, white white


def test_a_stream_that_lies_about_its_range_is_warned_about_and_overridden(tmp_path):
    frames = _frames(36)
    # limited-range samples tagged full range: black at 16, white at 235, where a camera clips them
    p = _write(tmp_path / "lie.mp4", frames, codec="h264", rng="limited", tag_range="full")
    scan = scan_video(p, reduce=1, progress=False)
    assert scan.info.colour_range == "full"
    (w,) = range_warnings(scan, "slice a (lie.mp4)")
    assert w.startswith("slice a (lie.mp4): the video is read as full range (tag)") and "camera.range" in w
    wrong = decode_frames(p, [3], progress=False, info=scan.info)[0].astype(float)
    assert abs(wrong[:8, :8].mean() - 16) < 2 and abs(wrong[:8, 8:16].mean() - 235) < 2  # grey blacks and whites
    info = video_info(p, colour_range="limited")
    assert (info.colour_range, info.colour_source) == ("limited", "rig/tag")
    right = decode_frames(p, [3], progress=False, info=info)[0].astype(float)
    assert np.abs(right - frames[3]).mean() < 0.75
    assert range_warnings(scan_video(p, reduce=1, progress=False, info=info), "slice a") == []
    # and the other way round: full-range samples read as limited
    p2 = _write(tmp_path / "lie2.mp4", frames, codec="h264", rng="full", tag_range="limited")
    (w2,) = range_warnings(scan_video(p2, reduce=1, progress=False), "slice b")
    assert "read as limited range (tag)" in w2 and "outside 16–235" in w2


def test_honest_streams_raise_no_range_warning(tmp_path):
    frames = _frames(36)
    for rng in ("limited", "full"):
        p = _write(tmp_path / f"{rng}.mov", frames, codec="h264", rng=rng)
        assert range_warnings(scan_video(p, reduce=1, progress=False), rng) == []


@pytest.mark.parametrize("rotation", [90, 180, 270])
def test_rotation_metadata_is_honoured(tmp_path, rotation):
    frames = _frames(4)
    p = _write(tmp_path / "r.mp4", frames, codec="h264", rotation=rotation)
    info = video_info(p)
    assert (info.rotation, info.width, info.height) == (rotation, W, H)  # the upright size
    got = decode_frames(p, [1, 3], progress=False, info=info).astype(float)
    assert np.abs(got - frames[[1, 3]]).mean() < 0.75
    scan = scan_video(p, reduce=1, progress=False, info=info, roi=(0.0, 0.0, 1.0, 1.0))
    luma = 0.2126 * frames[..., 0] + 0.7152 * frames[..., 1] + 0.0722 * frames[..., 2]
    assert np.allclose(scan.brightness, luma.mean(axis=(1, 2)), atol=0.6)


def test_variable_frame_rate_uses_the_timestamps(tmp_path):
    frames = _frames(40)
    t_ms = np.cumsum(np.r_[0, np.where(np.arange(39) % 3 == 0, 50, 25)])  # 20 and 40 fps mixed
    p = _write(tmp_path / "vfr.mp4", frames, codec="h264", pts=t_ms, time_base=Fraction(1, 1000))
    scan = scan_video(p, reduce=1, progress=False)
    assert scan.n_frames == 40
    assert np.allclose(scan.times, t_ms / 1000.0, atol=1e-6) and variable_rate(scan.times)
    # positions: time × the mean rate, so that the rotation (linear in time) is linear in them
    assert np.allclose(scan.positions, t_ms / t_ms[-1] * 39)
    assert scan.frame_near([0.0, 39.0]).tolist() == [0, 39]
    cfr = scan_video(_write(tmp_path / "cfr.mp4", frames[:10], codec="h264"), reduce=1, progress=False)
    assert not variable_rate(cfr.times) and np.array_equal(cfr.positions, np.arange(10.0))


@pytest.mark.parametrize("codec,box", [("h264", "mp4"), ("hevc", "mts"), ("h264", "avi")])
def test_seeking_decodes_the_same_frames_as_decoding_from_the_start(tmp_path, codec, box):
    frames = _frames(40)
    p = _write(tmp_path / f"g.{box}", frames, codec=codec, gop=6)
    scan = scan_video(p, reduce=1, progress=False)
    assert scan.keyframes is not None and 5 <= scan.keyframes.sum() <= 8
    want = [3, 17, 18, 33, 39]
    seek = dict(iter_frames(p, want, progress=False, scan=scan))
    plain = dict(iter_frames(p, want, progress=False))  # without the scan: decoded from the start
    assert sorted(seek) == want
    for k in want:
        assert np.array_equal(seek[k], plain[k])
        assert abs(float(seek[k][8:16, :8].mean()) - frames[k, 8:16, :8].mean()) < 1.5  # frame k, not a neighbour
    with pytest.raises(BtfscanError, match=r"g\.\w+: frames \[40\] could not be decoded"):
        list(iter_frames(p, [39, 40], progress=False, scan=scan))


def test_rig_accepts_camera_codecs_and_colour_overrides():
    d = rig_to_dict(default_rig())
    d["camera"].update(codec="hevc", range="limited", matrix="bt709")
    cam = rig_from_dict(d).camera
    assert (cam.codec, cam.range, cam.matrix) == ("hevc", "limited", "bt709")
    assert (default_rig().camera.range, default_rig().camera.matrix) == ("auto", "auto")
    d["camera"]["range"] = "tv"
    with pytest.raises(BtfscanError, match=r"rig.toml: field 'camera.range': expected one of 'auto', 'limited', "
                                           r"'full', got 'tv'"):
        rig_from_dict(d, source="rig.toml")


def test_range_warning_names_the_slice():
    info = VideoInfo("v.mp4", W, H, 30.0, 60, "h264", colour_range="limited", colour_source="rig/tag")
    b = np.full(60, 90.0)
    (w,) = range_warnings(FrameScan(info, b, b, 0 * b, luma_range=(0, 255, 0.3, 0.0)), "slice x (v.mp4)")
    assert w.startswith("slice x (v.mp4): the video is read as limited range (rig)") and "30 %" in w


# end to end: each codec, container and colour range in one tiny capture of the virtual gantry
# (tests/conftest.py ``tiny_capture``: 320×180, 60 frames a turn, a 64-px crop), simulated,
# processed and checked against the simulator's truth, each processed once a session
E2E = [("h264", "mp4", "limited"), ("hevc", "mov", "full"), ("mjpeg", "avi", "limited"), ("h264", "mts", "limited")]
SUFFIX = {"mp4": ".mp4", "mov": ".mov", "avi": ".avi", "mts": ".mts"}
#: the H.264/MP4 camera exposes 1.17 EV brighter than the simulator's default: its highlights clip
#: at 235, where a limited-range camera puts white (the capture the range test below retags)
BRIGHT = {"exposure_compensation_ev": 0.5}
GANTRY = {("h264", "mp4", "limited"): BRIGHT}


def _group(fmt) -> str:
    return "tiny-" + "-".join(fmt) + ("-bright" if GANTRY.get(fmt) == BRIGHT else "")


def _assert_within_targets(r: dict) -> None:
    """The processing-accuracy targets of tests/test_process_accuracy.py (docs/processing.md)."""
    assert r["images"] == 240
    assert r["theta_v_rms_deg"] < 0.5 and r["phi_v_rms_deg"] < 0.5 and r["corner_rms_px"] < 0.5, r
    assert r["exposure_residual_pct"] < 2.0 and r["delta_e2000_mean"] < 2.0 and r["height_error_mm"] < 0.1, r


@pytest.mark.slow
@pytest.mark.parametrize("codec,box,rng", [pytest.param(*f, marks=pytest.mark.xdist_group(_group(f))) for f in E2E],
                         ids=["-".join(f) for f in E2E])
def test_capture_in_each_format_is_processed_within_the_targets(tiny_capture, codec, box, rng):
    from btfscan.studies import process_accuracy

    cap, out = tiny_capture(codec, box, rng, **GANTRY.get((codec, box, rng), {}))
    assert sorted(p.suffix for p in (cap / "videos").iterdir()) == [SUFFIX[box]] * 8
    with open(cap / "truth" / "truth.toml", "rb") as fh:  # the truth records the camera's format
        truth = tomllib.load(fh)["settings"]
    assert (truth["codec"], truth["container"], truth["video_range"]) == (codec, box, rng)
    info = video_info(next((cap / "videos").iterdir()))
    matrix = "bt601" if codec == "mjpeg" else "bt709"  # the simulator's camera: the codec's usual matrix
    assert (info.codec, info.colour_range, info.colour_matrix, info.colour_source) == (codec, rng, matrix, "tag/tag")
    r = process_accuracy(cap, out)
    _assert_within_targets(r)
    assert not [w for w in open_imageset(out).provenance["warnings"] if "is read as" in w]


def _linked_variant(cap0, out0, tmp):
    """(capture, output) of a copy of a processed capture: every file a link to the original's
    (so the stage cache, keyed by the resolved files, holds the slices left as they were), the
    output starting from a copy of the original run's stage cache."""
    import shutil

    cap = linked_capture(cap0, tmp / "cap")
    out = tmp / "s.zarr"
    shutil.copytree(str(out0) + ".work", str(out) + ".work")
    return cap, out


def _retag(path, tag_range: str):
    """Replace the video at ``path`` (a link) by the same YCbCr samples, losslessly re-encoded as
    H.264 and tagged ``tag_range``: a camera that writes one range and tags the other."""
    from av.video.reformatter import ColorRange

    src = path.resolve()
    path.unlink()
    with av.open(str(src)) as c, av.open(str(path), "w", format="mp4") as o:
        st = c.streams.video[0]
        ost = o.add_stream("libx264", rate=st.average_rate)
        ost.width, ost.height, ost.pix_fmt = st.width, st.height, "yuv420p"
        ost.options = {"qp": "0", "preset": "ultrafast"}  # lossless: the samples stay the camera's
        ost.codec_context.color_range = ColorRange.JPEG if tag_range == "full" else ColorRange.MPEG
        ost.codec_context.colorspace = st.codec_context.colorspace
        for i, f in enumerate(c.decode(st)):
            assert f.format.name == "yuv420p"
            vf = av.VideoFrame.from_ndarray(f.to_ndarray(), format="yuv420p")
            vf.pts, vf.color_range, vf.colorspace = i, ost.codec_context.color_range, f.colorspace
            for pkt in ost.encode(vf):
                o.mux(pkt)
        for pkt in ost.encode():
            o.mux(pkt)
    return path


@pytest.mark.slow
@pytest.mark.xdist_group(_group(("h264", "mp4", "limited")))
def test_a_capture_whose_video_lies_about_its_range_is_warned_about_and_overridden(tiny_capture, tmp_path):
    """End to end: one slice's limited-range video tagged full range is processed with a warning
    that names the slice and the rig-file field; with ``camera.range = "limited"`` in rig.toml the
    same capture is processed without it and gives the honest capture's slice set.

    The capture is the bright H.264/MP4 one (``BRIGHT``): highlights clipped at 235 are the one
    thing that tells such a stream from a full-range one (a video whose luma stays well inside
    16–235 reads plausibly either way)."""
    from btfscan.io import load_rig, save_rig
    from btfscan.process import ProcessSettings, process_capture

    cap0, out0 = tiny_capture("h264", "mp4", "limited", **BRIGHT)
    honest = open_imageset(out0)
    assert not [w for w in honest.provenance["warnings"] if "is read as" in w]
    cap, out = _linked_variant(cap0, out0, tmp_path)
    lying = "diagonal_30_30"
    _retag(cap / "videos" / f"{lying}.mp4", "full")
    assert video_info(cap / "videos" / f"{lying}.mp4").colour_range == "full"
    settings = ProcessSettings(plane_frames_per_slice=4, plane_fit_size=48)  # as tiny_capture's
    got = open_imageset(process_capture(cap, out, settings=settings, progress=False, workers=1))
    (w,) = [w for w in got.provenance["warnings"] if "is read as" in w]
    assert w.startswith(f"slice {lying} ({lying}.mp4): the video is read as full range (tag)") and "camera.range" in w
    want = np.asarray(honest.images[...], np.float32)
    k = [s.name for s in honest.slices].index(lying)
    grey = np.abs(np.asarray(got.images[...], np.float32) - want)
    assert grey[got.slice_index == k].mean() > 0.005  # read as full range, its images are not the honest ones
    # the rig file overrides the tag: no warning, the honest capture's slice set
    rig = load_rig(cap / "rig.toml")
    (cap / "rig.toml").unlink()
    save_rig(dataclasses.replace(rig, camera=dataclasses.replace(rig.camera, range="limited")), cap / "rig.toml")
    fixed = open_imageset(process_capture(cap, tmp_path / "fixed.zarr", settings=settings, progress=False, workers=1))
    assert not [w for w in fixed.provenance["warnings"] if "is read as" in w]
    diff = np.abs(np.asarray(fixed.images[...], np.float32) - want)
    assert diff.max() < 1e-3, diff.max()


def test_plane_fit_projects_as_opencv_does():
    # the plane fit projects all frames at once with OpenCV's lens model; with eight distortion
    # coefficients it calls cv2.projectPoints per frame: both must see the same stacks
    import cv2

    from btfscan.process import fit_sample_plane

    rng = np.random.default_rng(0)
    K = np.array([[800.0, 0.5, 160], [0, 790, 120], [0, 0, 1]])
    dist = np.array([-0.2, 0.3, 0.001, -0.0008, 0.01])
    tex = cv2.GaussianBlur(rng.random((240, 320)).astype(np.float32), (0, 0), 3)
    poses = [(np.array([np.pi * 0.85 + 0.05 * i, 0.1 * i, 0.02]), np.array([0.5, -0.3, 250.0])) for i in range(4)]
    frames = [np.roll(tex, 3 * i, axis=1) for i in range(4)]
    a = fit_sample_plane(frames, poses, K, dist, extent_mm=20, size=24, k=2, min_gain=0.0)
    b = fit_sample_plane(frames, poses, K, np.r_[dist, 0.0, 0.0, 1e-30], extent_mm=20, size=24, k=2, min_gain=0.0)
    assert a.evaluations == b.evaluations and a.residual == pytest.approx(b.residual, rel=1e-6)
    assert a.plane.height_mm == pytest.approx(b.plane.height_mm, abs=1e-6)

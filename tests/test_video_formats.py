"""The videos real cameras write: H.264, HEVC and M-JPEG in MP4, MOV, AVI and MTS, limited and
full range, BT.601 and BT.709, rotation metadata, variable frame rates (docs/capture-format.md).

Decode-level tests write small videos with PyAV from known RGB frames (their YCbCr computed here,
independently of btfscan) and check what btfscan decodes; one tiny capture of the virtual gantry
in H.264/MP4 (limited range) goes through simulate -> process -> accuracy against the truth.
"""

from __future__ import annotations

import tomllib
from fractions import Fraction

import av
import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.io import default_rig, rig_from_dict, rig_to_dict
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


@pytest.mark.slow
def test_h264_capture_is_processed_within_the_targets(tmp_path):
    from btfscan.process import ProcessSettings, process_capture
    from btfscan.simulate import GantrySettings, simulate
    from btfscan.studies import process_accuracy

    cap = simulate("fabric38", tmp_path / "cap", settings=GantrySettings(
        seconds_per_slice=4, fps=15, resolution=(480, 270), truth_size=8, seed=5, workers=1, codec="h264",
        container="mp4", light_stills=0), progress=False)  # one process, no light stills: the least CPU
    assert sorted(p.suffix for p in (cap / "videos").iterdir()) == [".mp4"] * 8
    with open(cap / "truth" / "truth.toml", "rb") as fh:  # the truth records the camera's format
        truth = tomllib.load(fh)["settings"]
    assert (truth["codec"], truth["container"], truth["video_range"]) == ("h264", "mp4", "auto")
    info = video_info(cap / "videos" / "axial_30_30.mp4")
    assert (info.codec, info.colour_range, info.colour_matrix, info.colour_source) == ("h264", "limited", "bt709",
                                                                                       "tag/tag")
    out = process_capture(cap, tmp_path / "s.zarr", settings=ProcessSettings(plane_frames_per_slice=4,
                                                                            plane_fit_size=48), progress=False)
    r = process_accuracy(cap, out)
    assert r["images"] == 240
    assert r["theta_v_rms_deg"] < 0.5 and r["phi_v_rms_deg"] < 0.5 and r["corner_rms_px"] < 0.5
    assert r["exposure_residual_pct"] < 2.0 and r["delta_e2000_mean"] < 2.0 and r["height_error_mm"] < 0.1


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

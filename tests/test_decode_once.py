"""Each frame of a video decoded once per pass (docs/processing.md, "Decoding"): the scan of an
inter-frame video (H.264, HEVC) keeps the frames the frame choice may take (GridCandidates),
kept frames are never decoded again, one pass over many frames decodes each frame at most once;
and a phone-like capture (H.264, a display rotation, a variable frame rate from dropped frames)
goes through simulate -> process -> accuracy against the truth, each of its frames decoded once
in the whole run (by the scan, whose FrameStore the later stages read).
"""

from __future__ import annotations

from fractions import Fraction

import av
import cv2
import numpy as np
import pytest

from btfscan.process import (
    FrameStore,
    GridCandidates,
    KeptFrames,
    StoredFrame,
    count_decodes,
    decode_frames,
    iter_frames,
    nominal_rotation,
    plane_frame_picks,
    scan_video,
    select_frames,
    variable_rate,
    video_info,
)

N, W, H = 360, 96, 64  # one turn at 1° a frame


def _content(n: int, seed: int = 0) -> np.ndarray:
    """n RGB frames of a random texture blurred by a random amount (sharpness varies from frame
    to frame, with ties none), two brightness peaks and a frame counter block."""
    rng = np.random.default_rng(seed)
    base = rng.integers(40, 200, (H, W)).astype(np.float32)
    out = np.empty((n, H, W, 3), np.uint8)
    sigma = rng.uniform(0.3, 2.5, n)
    k = np.arange(n)
    gain = 1.0 + 0.3 * np.exp(-0.5 * ((k - 80) / 6.0) ** 2) + 0.2 * np.exp(-0.5 * ((k - 250) / 6.0) ** 2)
    for i in range(n):
        g = cv2.GaussianBlur(base, (0, 0), float(sigma[i])) * gain[i]
        f = np.repeat(np.clip(g, 0, 255)[..., None], 3, axis=2)
        f[:8, :8] = (i * 7) % 200 + 20
        out[i] = f.astype(np.uint8)
    return out


def _write(path, frames, *, pts=None, gop: int = 30, rotation: int = 0):
    with av.open(str(path), mode="w") as c:
        st = c.add_stream("libx264", rate=Fraction(30))
        st.width, st.height = frames.shape[2], frames.shape[1]
        st.pix_fmt = "yuv420p"
        st.options = {"crf": "12", "preset": "veryfast", "g": str(gop)}
        if pts is not None:
            st.codec_context.time_base = Fraction(1, 30)
        if rotation:
            st.set_display_rotation(rotation)
        for i, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts = i if pts is None else int(pts[i])
            for pkt in st.encode(vf):
                c.mux(pkt)
        for pkt in st.encode():
            c.mux(pkt)
    return path


@pytest.fixture(scope="module")
def h264(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("decode-once") / "turn.mp4", _content(N))


@pytest.mark.parametrize("n_bright", [0, 2])
def test_scan_keeps_the_frames_the_choice_takes(h264, n_bright):
    rot = nominal_rotation(fps=N, deg_per_s=360.0)  # one turn over the video, from 0°
    opts = dict(step_deg=15.0, window=4, n_bright=n_bright, specular_offset_deg=1.0)
    cands = GridCandidates.for_selection(rot, n_frames=N, **opts)
    with count_decodes() as c:
        scan = scan_video(h264, progress=False, candidates=cands)
    per = c.per_frame(h264.name, "scan")
    assert c.total("scan") == N and len(per) == N and max(per.values()) == 1  # one pass over every frame
    sel = select_frames(scan, rot, **opts)
    grid = {int(f) for f, r in zip(sel.frames, sel.role) if r == "grid"}
    assert len(grid) == 24 and grid <= set(cands.frames)  # every grid frame was kept
    # bounded: without bright frames only the sharpest frame of each window, with them at most 7 of 9
    assert len(cands.frames) <= 24 * (1 if n_bright == 0 else 7)
    if n_bright == 0:
        assert set(cands.frames) == grid
    else:  # the bright frames found the two brightness peaks
        bright = sorted(int(f) for f, r in zip(sel.frames, sel.role) if r == "bright")
        assert abs(bright[0] - 80) <= 3 and abs(bright[1] - 250) <= 3


def test_kept_frames_are_the_decoded_frames_and_not_decoded_again(h264):
    rot = nominal_rotation(fps=N, deg_per_s=360.0)
    cands = GridCandidates.for_selection(rot, n_frames=N, step_deg=15.0, window=4, n_bright=0,
                                         specular_offset_deg=1.0)
    scan = scan_video(h264, progress=False, candidates=cands)
    want = sorted(cands.frames)[:6] + [101, 102]  # six kept, two not
    plain = decode_frames(h264, want, progress=False)
    with count_decodes() as c:
        got = decode_frames(h264, want, progress=False, scan=scan, kept=cands.frames)
    np.testing.assert_array_equal(got, plain)
    # only the group of pictures of frames 101 and 102 was decoded, from its key frame on, once
    kf = int(np.flatnonzero(scan.keyframes[:102])[-1])
    assert c.per_frame(h264.name, "full") == {int(p): 1 for p in scan.pts[kf:103]}
    assert kf > max(want[:6]) or kf == 0


def test_one_pass_over_many_windows_decodes_each_frame_at_most_once(h264):
    scan = scan_video(h264, progress=False)
    want = [*range(10, 25), *range(40, 50), 95, *range(200, 215), 359]  # windows, a lone frame, the last
    with count_decodes() as c:
        got = dict(iter_frames(h264, want, progress=False, scan=scan))
    per = c.per_frame(h264.name, "full")
    assert sorted(got) == want and max(per.values()) == 1
    # key frames every 30: the groups of pictures between the windows are skipped
    assert c.total("full") < 0.7 * N
    ref = decode_frames(h264, want, progress=False)  # from the start, no seeking
    for i, k in enumerate(want):
        np.testing.assert_array_equal(got[k], ref[i])


def test_stored_frames_convert_as_the_decoded_frames_in_their_region(h264, tmp_path):
    """A FrameStore filled by the scan gives, for every frame, the RGB of the decoded frame inside
    its region (its edge repeated outside), from memory and from its file alike, and never decodes."""
    info = video_info(h264)
    region = (13, 7, 71, 50)  # odd corners: aligned outwards to the 2×2 chroma blocks
    store = FrameStore(tmp_path, memory_bytes=20 * 64 * 96, region=region)
    scan_video(h264, progress=False, store=store)
    assert len(store) == N and store.memory_used <= 20 * 64 * 96 and store.disk_used > 0  # most in the file
    assert list(tmp_path.iterdir()) == []  # an unnamed file: nothing left behind
    want = [0, 5, 17, 18, 200, 359]
    ref = decode_frames(h264, want, progress=False)
    with count_decodes() as c:
        got = decode_frames(h264, want, progress=False, scan=None, kept=store, info=info)
    assert c.total() == 0
    x0, y0, x1, y1 = 12, 6, 72, 50
    np.testing.assert_array_equal(got[:, y0:y1, x0:x1], ref[:, y0:y1, x0:x1])
    # outside it, its edge repeated
    np.testing.assert_array_equal(got[:, :y0, x0:x1], np.broadcast_to(ref[:, y0:y0 + 1, x0:x1], got[:, :y0, x0:x1].shape))
    np.testing.assert_array_equal(got[:, y0:y1, x1:], np.broadcast_to(ref[:, y0:y1, x1 - 1:x1], got[:, y0:y1, x1:].shape))
    f = store[200]
    assert isinstance(f, StoredFrame) and (f.x0, f.y0, f.Y.shape, f.U.shape) == (12, 6, (44, 60), (22, 30))
    store.keep_only([5, 200])
    assert sorted(store) == [5, 200] and 17 not in store
    kept = KeptFrames({7: "whole frame"}, store)
    assert 7 in kept and 5 in kept and 17 not in kept and kept[7] == "whole frame"
    del kept[7]  # a whole frame dropped; the store's frames stay
    assert 7 not in kept and 200 in kept
    kept.clear()  # and closed with the slice
    assert len(kept) == 0 and len(store) == 0


@pytest.mark.parametrize("fmt,rng,matrix", [("yuv420p", "limited", "bt709"), ("yuv422p", "full", "bt601"),
                                              ("yuv444p", "limited", "bt601")])
def test_stored_samples_become_rgb_by_the_colour_matrix(fmt, rng, matrix):
    """Every sample value through the range and matrix in float32, R = ys·(Y − y0) + r_v·cs·(V − 128),
    rounded and clipped (numpy as the reference), and edges repeated around the region."""
    from btfscan.process import VideoColour

    sx, sy = {"yuv420p": (2, 2), "yuv422p": (2, 1), "yuv444p": (1, 1)}[fmt]
    g = np.random.default_rng(1)
    Y = g.integers(0, 256, (16, 24), dtype=np.uint8)
    U, V = (g.integers(0, 256, (16 // sy, 24 // sx), dtype=np.uint8) for _ in range(2))
    colour = VideoColour(rng, matrix)
    y0, ys, cs, rv, gu, gv, bu = colour.coefficients()
    yy = (Y.astype(np.float32) - y0) * ys
    u, v = ((np.repeat(np.repeat(c, sy, 0), sx, 1).astype(np.float32) - np.float32(128)) * cs for c in (U, V))
    half = np.float32(0.5)
    ref = np.stack([yy + rv * v + half, yy - gu * u - gv * v + half, yy + bu * u + half], -1)
    ref = np.clip(ref, 0, 255).astype(np.uint8)
    got = StoredFrame(Y, U, V, 4, 2, 20, 30, fmt).rgb(colour)  # a 24×16 region of a 30×20 frame
    assert got.shape == (20, 30, 3)
    np.testing.assert_array_equal(got[2:18, 4:28], ref)
    np.testing.assert_array_equal(got[0], got[2]) and np.testing.assert_array_equal(got[:, 29], got[:, 27])


def test_a_store_over_its_disk_share_keeps_what_fits(h264, tmp_path):
    one = 64 * 96 * 3 // 2
    store = FrameStore(tmp_path, memory_bytes=2 * one, disk_bytes=3 * one)
    scan_video(h264, progress=False, store=store)
    assert len(store) == 5 and store.skipped == N - 5 and store.disk_used == 3 * one
    assert sorted(store) == [0, 1, 2, 3, 4]  # the first frames; a stage decodes the others
    store.close()


def test_plane_frame_picks_spread_over_the_grid():
    roles = ["bright", "bright", "specular", *["grid"] * 24]
    picks = plane_frame_picks(roles, 4)
    assert picks == [3, 10, 18, 26] and all(roles[i] == "grid" for i in picks)
    assert plane_frame_picks(["bright"], 3) == []


@pytest.mark.slow
@pytest.mark.xdist_group("phone-capture")
def test_phone_capture_is_processed_within_the_targets_decoding_each_frame_once(tmp_path):
    """H.264/MP4 stored on its side with a 90° display matrix, 10 % of the frames dropped (the
    others keep their capture times: a variable frame rate): processed against the truth."""
    from btfscan.process import ProcessSettings, process_capture
    from btfscan.simulate import GantrySettings, simulate
    from btfscan.studies import process_accuracy

    cap = simulate("fabric38", tmp_path / "cap", settings=GantrySettings(
        seconds_per_slice=4, fps=15, resolution=(480, 270), truth_size=8, seed=5, workers=1, codec="h264",
        container="mp4", light_stills=0, display_rotation_deg=90, dropped_frames=0.1, shade_step_deg=18.0),
        progress=False)
    video = cap / "videos" / "axial_30_30.mp4"
    info = video_info(video)
    assert (info.rotation, info.width, info.height) == (90, 480, 270)  # stored 270×480, shown upright
    with count_decodes() as c:
        out = process_capture(cap, tmp_path / "s.zarr", settings=ProcessSettings(plane_frames_per_slice=4,
                                                                                plane_fit_size=48),
                              progress=False, workers=1)
    scans = {name: per for (name, kind), per in c.counts.items() if kind == "scan"}
    assert len(scans) == 8 and all(set(per.values()) == {1} for per in scans.values())  # one scan pass
    # and nothing after it: the choice, the plane fit and the register stage read the frames the
    # scan stored (rotated, dropped frames and all)
    assert c.total("full") == 0
    scan = scan_video(video, progress=False)
    assert scan.variable and variable_rate(scan.times) and scan.n_frames < 60  # frames were dropped
    r = process_accuracy(cap, out)
    assert r["images"] == 240
    assert r["theta_v_rms_deg"] < 0.5 and r["phi_v_rms_deg"] < 0.5 and r["corner_rms_px"] < 0.5
    assert r["exposure_residual_pct"] < 2.0 and r["delta_e2000_mean"] < 2.0 and r["height_error_mm"] < 0.1


@pytest.mark.slow
@pytest.mark.xdist_group("tiny-h264-mp4-limited-bright")
def test_a_small_h264_capture_is_processed_decoding_each_frame_once(tiny_capture, tmp_path):
    """The whole of ``process_capture`` on a small H.264 capture: each frame decoded once (by the
    scan; the frame choice, the plane fit and the register stage read the scan's FrameStore),
    the same slice set as the session's run of it, nothing left in the work folder but the cache."""
    from btfscan.io import open_imageset
    from btfscan.process import ProcessSettings, process_capture

    cap, ref = tiny_capture("h264", "mp4", "limited", exposure_compensation_ev=0.5)
    with count_decodes() as c:
        out = process_capture(cap, tmp_path / "s.zarr", settings=ProcessSettings(plane_frames_per_slice=4,
                                                                                plane_fit_size=48),
                              progress=False, workers=2)
    passes = {}
    for (name, kind), per in c.counts.items():
        if kind != "info":  # the first frame's display rotation, read from the container's header pass
            for k, v in per.items():
                passes[name, k] = passes.get((name, k), 0) + v
    assert len({n for n, _ in passes}) == 8 and set(passes.values()) == {1} and c.total("full") == 0
    a, b = open_imageset(out), open_imageset(ref)
    np.testing.assert_array_equal(a.images[:], b.images[:])
    np.testing.assert_array_equal(a.directions, b.directions)
    work = tmp_path / "s.zarr.work"
    assert all((p / "done").exists() for p in work.iterdir())  # stage results only: the stores are gone

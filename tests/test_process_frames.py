"""Stage 1 (frame scan and selection) on tiny synthetic videos made here with PyAV."""

from __future__ import annotations

import av
import cv2
import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.process import (
    RotationModel,
    decode_frames,
    fit_rotation,
    nominal_rotation,
    scan_video,
    select_frames,
    video_info,
)

W, H, N = 320, 180, 60


def _frame(k: int, *, blur: float, gain: float) -> np.ndarray:
    rng = np.random.default_rng(7)
    base = (rng.random((H // 4, W // 4)) > 0.5).astype(np.float32)
    img = cv2.resize(base, (W, H), interpolation=cv2.INTER_NEAREST)
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    img = np.clip(20 + gain * 180 * img, 0, 255).astype(np.uint8)
    # frame index as a 6-bit code in the top-left corner
    for b in range(6):
        img[0:8, 8 * b: 8 * b + 8] = 255 if (k >> b) & 1 else 0
    return np.repeat(img[..., None], 3, axis=2)


def _write(path, frames, fps=30):
    c = av.open(str(path), "w")
    st = c.add_stream("mjpeg", rate=fps)
    st.width, st.height, st.pix_fmt = W, H, "yuvj420p"
    for f in frames:
        for p in st.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
            c.mux(p)
    for p in st.encode():
        c.mux(p)
    c.close()


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """60 frames; blur varies (sharp at multiples of 5), brightness peaks at frames 12 and 43."""
    blur = np.where(np.arange(N) % 5 == 0, 0.0, 2.5)
    gain = 0.5 + 0.4 * np.exp(-0.5 * ((np.arange(N) - 12) / 1.5) ** 2) + 0.35 * np.exp(
        -0.5 * ((np.arange(N) - 43) / 1.5) ** 2)
    path = tmp_path_factory.mktemp("frames") / "v.avi"
    _write(path, [_frame(k, blur=blur[k], gain=gain[k]) for k in range(N)])
    return path, blur, gain


def test_scan_measures_brightness_and_sharpness(video):
    path, blur, gain = video
    info = video_info(path)
    assert (info.width, info.height, info.n_frames, info.codec) == (W, H, N, "mjpeg")
    assert info.fps == pytest.approx(30)
    scan = scan_video(path, roi=(0.0, 0.1, 1.0, 1.0), progress=False)
    assert scan.n_frames == N
    # brightness follows the gain (rank correlation), sharpness separates sharp from blurred frames
    assert np.corrcoef(scan.brightness, gain)[0, 1] > 0.99
    assert int(np.argmax(scan.brightness)) == 12
    sharp = blur == 0
    # normalised by the squared gain, every sharp frame beats every blurred one
    s = scan.sharpness / gain**2
    assert s[sharp].min() > 2 * s[~sharp].max()


def test_selection_rules(video):
    path, blur, gain = video
    scan = scan_video(path, roi=(0.0, 0.1, 1.0, 1.0), progress=False)
    rot = RotationModel(0.0, 6.0)  # 60 frames per turn: frame k at 6k degrees
    sel = select_frames(scan, rot, step_deg=30.0, window=2, specular_offset_deg=6.0, min_separation_deg=60)
    roles = np.array(sel.role)
    bright = sorted(sel.frames[roles == "bright"].tolist())
    assert bright == [12, 43]
    assert sorted(sel.frames[roles == "specular"].tolist()) == [11, 13, 42, 44]
    grid = sel.frames[roles == "grid"]
    assert len(grid) == 12 and len(set(sel.frames.tolist())) == len(sel.frames)
    # each grid frame lies within ±2 frames of its nominal frame and is a sharp one when one is free
    nominal = np.rint(sel.target_azimuth[roles == "grid"] / 6.0).astype(int)
    assert np.all(np.abs(grid - nominal) <= 2)
    assert np.all(blur[grid] == 0)


def test_decode_returns_the_requested_frames(video):
    path, *_ = video
    want = [41, 3, 17, 59]
    imgs = decode_frames(path, want, progress=False)
    assert imgs.shape == (4, H, W, 3)
    codes = [sum(int(im[4, 8 * b + 4, 0] > 127) << b for b in range(6)) for im in imgs]
    assert codes == want


def test_rotation_fit_and_nominal():
    k = np.arange(0, 900, 37)
    phi = np.mod(12.0 + 0.41 * k, 360) + np.random.default_rng(0).normal(0, 0.05, k.size)
    phi[5] += 90  # one misread frame
    m = fit_rotation(k, phi)
    assert m.phi0 == pytest.approx(12.0, abs=0.1) and m.deg_per_frame == pytest.approx(0.41, rel=1e-3)
    assert m.frame_of(12.0 + 0.41 * 100, n_frames=900) == pytest.approx(100, abs=0.5)
    r = nominal_rotation(fps=30, deg_per_s=-12)
    assert r.azimuth(30).item() == pytest.approx(348.0)
    assert r.frame_of(348.0, n_frames=900) == pytest.approx(30.0)


def test_start_azimuth_taken_by_bright_frames_wraps_to_the_turns_end(video):
    """The first frames are the bright frame and its specular neighbours and the next two are dark: the
    grid frame for the start azimuth comes from the end of the turn, the same azimuth (6° early)."""
    import dataclasses

    path, *_ = video
    scan = scan_video(path, roi=(0.0, 0.1, 1.0, 1.0), progress=False)
    b = scan.brightness.copy()
    b[1], b[3], b[4] = 10 * b.max(), 0.0, 0.0
    scan = dataclasses.replace(scan, brightness=b)
    rot = RotationModel(0.0, 6.0)  # 60 frames per turn
    sel = select_frames(scan, rot, step_deg=30.0, window=1, n_bright=1, specular_offset_deg=6.0)
    roles = np.array(sel.role)
    assert sel.frames[roles == "bright"].tolist() == [1]
    assert sorted(sel.frames[roles == "specular"].tolist()) == [0, 2]
    grid = dict(zip(sel.target_azimuth[roles == "grid"].tolist(), sel.frames[roles == "grid"].tolist()))
    assert grid[0.0] == N - 1  # 354°, the nearest free usable frame to 0° around the circle
    assert len(set(sel.frames.tolist())) == len(sel.frames) and not {3, 4} & set(sel.frames.tolist())


def test_dark_frames_are_skipped_or_reported(tmp_path):
    frames = [_frame(k, blur=0, gain=0.5) for k in range(30)]
    for k in range(6, 19):
        frames[k] = np.zeros_like(frames[k])
    path = tmp_path / "dark.avi"
    _write(path, frames)
    scan = scan_video(path, progress=False)
    rot = RotationModel(0.0, 12.0)
    # a short dark run: neighbours replace the unusable frames, with a warning naming the frame
    sel = select_frames(scan, rot, step_deg=48.0, window=3, n_bright=0, label="slice X")
    assert not np.any((sel.frames >= 6) & (sel.frames <= 18))
    assert any("slice X: frame 12" in w for w in sel.warnings)
    # a long one: a clear error naming the slice, azimuth and frames
    with pytest.raises(BtfscanError, match=r"slice X: no usable frame for azimuth 144° \(around frame 12\).*too dark"):
        select_frames(scan, rot, step_deg=48.0, window=1, n_bright=0, label="slice X")


def test_unreadable_and_truncated_videos(tmp_path):
    bad = tmp_path / "garbage.avi"
    bad.write_bytes(b"not a video at all" * 100)
    with pytest.raises(BtfscanError, match="garbage.avi: unreadable video"):
        scan_video(bad, progress=False)
    with pytest.raises(BtfscanError, match="missing.avi: video not found"):
        scan_video(tmp_path / "missing.avi", progress=False)
    good = tmp_path / "good.avi"
    _write(good, [_frame(k, blur=0, gain=0.5) for k in range(20)])
    data = good.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(BtfscanError, match=r"cut.avi: .*(truncated|unreadable)"):
        scan_video(cut, progress=False)


def test_window_weights_are_flat_with_an_exact_mean_at_any_phase():
    from btfscan.process import window_weights

    for h in (1.0, 1.3, 2.0, 4.0, 8.0):
        for phase in (0.0, 0.13, 0.5, 0.77):
            d = np.arange(-12, 13) + phase
            w = window_weights(d, h)
            assert np.all(w >= 0) and np.all(w[np.abs(d) >= h] == 0)
            assert np.sum(w * d) / np.sum(w) == pytest.approx(0.0, abs=1e-12)
            if h >= 1.5:  # the same total weight at every phase; the interior at full weight
                assert np.sum(w) == pytest.approx(2 * (h - 1) / min(1.0, 2 * (h - 1)))
                assert np.all(w[np.abs(d) <= h - 2] == 1.0)
    np.testing.assert_allclose(window_weights([-0.25, 0.75], 1.0), [0.75, 0.25])  # linear interpolation


def test_grid_window_is_centred_on_the_target_azimuth():
    from btfscan.process import grid_window

    rot = RotationModel(3.0, 0.4)
    for phi in (15.0, 100.1, 359.0):
        f, w = grid_window(rot, phi, 1.6, n_frames=920)
        c = float(rot.frame_of(phi, n_frames=920))
        assert len(f) in (7, 8) and np.all(np.abs(f - c) < 4)  # ±1.6° = ±4 frames
        # weights: the box of half-width 3 frames convolved with a one-frame hat (numerically)
        x = np.linspace(-3, 3, 60001)
        conv = [np.trapezoid(np.clip(1 - np.abs(d - x), 0, None), x) for d in f - c]
        np.testing.assert_allclose(w, conv, atol=1e-6)
        assert np.sum(w * f) / np.sum(w) == pytest.approx(c, abs=1e-9)  # mean azimuth = target
    # one frame's half-width: linear interpolation between the two bracketing frames
    f, w = grid_window(rot, 3.0 + 0.4 * 10.25, 0.4, n_frames=920)
    assert f.tolist() == [10, 11] and np.allclose(w, [0.75, 0.25])
    # a narrower window than a frame still interpolates (short videos)
    f, w = grid_window(RotationModel(0.0, 6.0), 9.0, 1.6, n_frames=60)
    assert f.tolist() == [1, 2] and np.allclose(w, [0.5, 0.5])


def test_grid_window_wraps_into_the_second_pass_and_skips_unusable_frames():
    from btfscan.process import grid_window

    rot = RotationModel(0.0, 0.4)  # 900 frames a turn, the video runs a little longer
    f, w = grid_window(rot, 0.2, 1.6, n_frames=910)  # at the start only half the window exists
    assert f.min() > 890 and len(f) == 8 and np.sum(w * f) / np.sum(w) == pytest.approx(900.5)
    ok = np.ones(910, bool)
    ok[902] = False
    f2, w2 = grid_window(rot, 0.2, 1.6, n_frames=910, usable=ok)
    # the unusable frame's azimuth is taken from the first turn instead (frame 2 = frame 902 − 900)
    assert 902 not in f2.tolist() and 2 in f2.tolist() and len(f2) == 8
    # a video of exactly one turn: the window at its start azimuth joins both ends
    f4, w4 = grid_window(rot, 0.2, 1.6, n_frames=900)
    assert sorted(f4.tolist()) == [0, 1, 2, 3, 4, 897, 898, 899]
    # a ccw/cw sign does not change the window's centre
    f3, _ = grid_window(RotationModel(10.0, -0.4), 5.0, 0.8, n_frames=900)
    assert f3.tolist() == [11, 12, 13, 14]

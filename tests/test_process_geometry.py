"""Stages 2–4 against exact synthetic ground truth: calibration, border detection and
orientation, pose and view angles, and the height/tilt fit by the PCA criterion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.process import (
    BoardLayout,
    SamplePlane,
    Undistorter,
    calibrate_camera,
    find_checkerboard,
    detect_border,
    fit_sample_plane,
    pca_residual,
    projection_map,
    solve_pose,
    view_angles,
)
from btfscan.process import light_angles, light_position, sample_frame_rotation
from tests.helpers.synth import checkerboard_view, look_at_pose, noise_texture, render_board, to_srgb8
from btfscan.geometry import SliceKind, SliceSpec

K = np.array([[1500.0, 0, 400], [0, 1500.0, 225], [0, 0, 1]])
DIST = np.array([-0.12, 0.08, 0.0, 0.0, 0.0])
W, H = 800, 450
LAYOUT = BoardLayout(window_mm=30, border_mm=3, black_mm=12, dot_xy_mm=(0, 21.5), dot_radius_mm=1.5)


def test_calibration_recovers_intrinsics():
    rng = np.random.default_rng(3)
    views = []
    for _ in range(10):
        rv, tv = look_at_pose(rng.uniform(10, 35), rng.uniform(0, 360), 210.0, roll_deg=rng.uniform(-30, 30),
                              target=(20 + rng.uniform(-2, 2), 12.5 + rng.uniform(-2, 2), 0))
        views.append(checkerboard_view(K, DIST, rv, tv, width=W, height=H, pattern=(9, 6), square_mm=5.0))
    cam = calibrate_camera(views, pattern=(9, 6), square_mm=5.0, progress=False)
    assert cam.rms < 0.3
    assert cam.K[0, 0] == pytest.approx(1500, rel=0.01) and cam.K[1, 1] == pytest.approx(1500, rel=0.01)
    assert cam.K[0, 2] == pytest.approx(400, abs=6) and cam.K[1, 2] == pytest.approx(225, abs=6)
    # where the pattern was seen, the undistortion maps points where the true model says
    pts = np.concatenate([find_checkerboard(v, (9, 6)) for v in views]).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(pts, K, DIST, P=K).reshape(-1, 2)
    est = cv2.undistortPoints(pts, cam.K, cam.dist, P=cam.K).reshape(-1, 2)
    assert np.sqrt(np.mean(np.sum((ideal - est) ** 2, axis=1))) < 0.5
    assert Undistorter(cam)(views[0]).shape == views[0].shape


def test_calibration_without_pattern_is_an_error():
    blank = [np.full((H, W), 128, np.uint8)] * 6
    with pytest.raises(BtfscanError, match=r"calib: the 9×6 checkerboard was found in 0 of 6 frames"):
        calibrate_camera(blank, pattern=(9, 6), square_mm=5.0, label="calib", progress=False)


def _view(theta_v, phi_v, *, plane=SamplePlane(), roll=0.0, dist=None, tex=None):
    rv, tv = look_at_pose(theta_v, phi_v, 250.0, roll_deg=roll)
    img = render_board(K, dist, rv, tv, width=W, height=H, layout=LAYOUT, sample=tex, plane=plane)
    return rv, tv, to_srgb8(img)


@pytest.mark.parametrize("theta_v,phi_v,roll", [(30, 0, 0), (65, 123, 0), (30, 250, 10), (65, 300, -5)])
def test_border_corners_orientation_and_view_angles(theta_v, phi_v, roll):
    rv, tv, img = _view(theta_v, phi_v, roll=roll)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    det = detect_border(gray, LAYOUT, K)
    truth, _ = cv2.projectPoints(LAYOUT.outer_corners(), rv, tv, K, None)
    err = np.linalg.norm(det.corners - truth.reshape(4, 2), axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.3  # corners TL, TR, BR, BL in the right order, sub-pixel
    r, t = solve_pose(det.corners, LAYOUT, K)
    tvm, pvm = view_angles(r, t)
    assert tvm == pytest.approx(theta_v, abs=0.1)
    assert abs((pvm - phi_v + 180) % 360 - 180) < 0.1


def test_no_border_is_an_error_naming_the_frame():
    gray = np.full((H, W), 90, np.uint8)
    with pytest.raises(BtfscanError, match="slice s frame 7: the white border could not be found"):
        detect_border(gray, LAYOUT, K, label="slice s frame 7")


def test_pca_residual_prefers_aligned_stacks():
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.random((64, 64)).astype(np.float32), (0, 0), 1.5)
    aligned = np.stack([base * g for g in (0.5, 1.0, 1.5, 2.0)]).reshape(4, -1)
    shifted = np.stack([np.roll(base, s, axis=1) * g for s, g in zip((0, 1, 2, 3), (0.5, 1.0, 1.5, 2.0))]).reshape(4, -1)
    assert pca_residual(aligned, 1) < 1e-10
    assert pca_residual(shifted, 1) > 0.05


def _plane_stack(truth, tex):
    frames, poses = [], []
    for tv_, pv_ in [(30, 0), (30, 90), (30, 180), (30, 270), (65, 45), (65, 135), (65, 225), (65, 315)]:
        rv, tv, img = _view(tv_, pv_, plane=truth, tex=tex)
        g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
        det = detect_border(g.astype(np.uint8), LAYOUT, K)
        frames.append(cv2.GaussianBlur(g, (0, 0), 1.0))
        poses.append(solve_pose(det.corners, LAYOUT, K))
    return frames, poses


def test_height_and_tilt_fit_recovers_the_sample_plane():
    truth = SamplePlane(0.35, 0.004, -0.003)
    frames, poses = _plane_stack(truth, noise_texture(5, cells=160, smooth=1.0))
    fit = fit_sample_plane(frames, poses, K, None, extent_mm=20.0, size=48, k=1, height_range=(0.0, 0.8))
    assert fit.plane.height_mm == pytest.approx(0.35, abs=0.05)
    assert fit.residual < fit.residual_at_zero
    # the stacks built on threads (the frames split between them): the same fit, bit for bit
    assert fit_sample_plane(frames, poses, K, None, extent_mm=20.0, size=48, k=1, height_range=(0.0, 0.8),
                            workers=3) == fit
    # registering with the fitted plane puts a sample point where the truth puts it (≤ 0.5 px)
    rv, tv = poses[5]
    true_px, _ = cv2.projectPoints(np.array([[5.0, -4.0, truth.z(5.0, -4.0)]]), rv, tv, K, None)
    pm = projection_map(rv, tv, K, None, size=2, pitch_mm=1.0, origin_mm=(5.0, -4.0), plane=fit.plane)
    centre = pm.reshape(-1, 2).mean(axis=0)
    assert np.linalg.norm(centre - true_px.reshape(2)) < 0.5


def test_unconstrained_height_keeps_the_prior_and_still_fits_the_tilt():
    # texture on the border plane itself (as a high-relief sample's tops): the height criterion
    # has its minimum at h = 0, so no gain over the border plane; the tilt is still visible
    prior = SamplePlane(0.2)
    truth = SamplePlane(0.0, 0.0012, -0.0008)
    frames, poses = _plane_stack(truth, noise_texture(5, cells=160, smooth=1.0))
    fit = fit_sample_plane(frames, poses, K, None, extent_mm=20.0, size=48, k=1, height_range=(0.0, 0.8), x0=prior)
    assert not fit.constrained and fit.tilt_fitted
    assert fit.plane.height_mm == prior.height_mm
    assert fit.plane.tilt_x == pytest.approx(truth.tilt_x, abs=0.0004)
    assert fit.plane.tilt_y == pytest.approx(truth.tilt_y, abs=0.0004)
    # an untextured sample constrains neither: the prior is kept as it is
    def flat(x, y):
        return np.full(np.shape(x) + (3,), 0.5)

    frames, poses = _plane_stack(SamplePlane(0.3, 0.004, 0.0), flat)
    fit = fit_sample_plane(frames, poses, K, None, extent_mm=20.0, size=48, k=1, height_range=(0.0, 0.8), x0=prior)
    assert not fit.constrained and not fit.tilt_fitted and fit.plane == prior


def test_light_and_view_angles_in_the_tilted_sample_frame():
    plane = SamplePlane(0.2, 0.01, 0.0)
    R = sample_frame_rotation(plane)
    n = R.T @ np.array([0, 0, 1.0])
    assert np.allclose(n, np.array([-0.01, 0, 1]) / np.hypot(0.01, 1))
    spec = SliceSpec(SliceKind.DIAGONAL, 30.0, 65.0, 120.0)
    L = light_position(spec, 40.0, distance_mm=250.0)
    ti, pi = light_angles(L, SamplePlane())
    assert ti == pytest.approx(30.0) and pi == pytest.approx(80.0)  # 360 + α − φv
    ti2, _ = light_angles(L, plane)
    v = L - np.array([0, 0, -0.2])
    assert ti2 == pytest.approx(np.degrees(np.arccos(n @ v / np.linalg.norm(v))), abs=1e-9)
    assert abs(ti2 - ti) > 0.01


def test_cubic_warp_keeps_detail_that_bilinear_blurs():
    """Resampling a band-limited texture at random sub-pixel positions: bicubic stays close to
    the analytic values, bilinear low-passes them (the reason for the cubic default)."""
    from btfscan.process import ProcessSettings
    from btfscan.process import warp

    yy, xx = np.mgrid[0:128, 0:128].astype(np.float64)
    f = lambda x, y: np.sin(0.9 * x) * np.cos(0.7 * y) + 0.5 * np.sin(0.4 * x + 0.5 * y)  # noqa: E731
    img = np.repeat(f(xx, yy)[..., None], 3, axis=2).astype(np.float32)
    rng = np.random.default_rng(3)
    pm = np.stack([xx[8:-8, 8:-8] + rng.random((112, 112)), yy[8:-8, 8:-8] + rng.random((112, 112))], -1)
    pm = pm.astype(np.float32)
    truth = f(pm[..., 0], pm[..., 1])
    err = {i: np.sqrt(np.mean((warp(img, pm, interpolation=i)[..., 1] - truth) ** 2))
           for i in (cv2.INTER_LINEAR, cv2.INTER_CUBIC)}
    assert err[cv2.INTER_CUBIC] < 0.5 * err[cv2.INTER_LINEAR]
    assert ProcessSettings().warp_interpolation == "cubic"
    with pytest.raises(BtfscanError, match="warp_interpolation"):
        ProcessSettings(warp_interpolation="nearest")
    with pytest.raises(BtfscanError, match="--grid-average"):
        ProcessSettings(grid_average_deg=-1.0)


def test_projection_map_lattice_matches_the_exact_projection():
    K = np.array([[3200.0, 0, 646], [0, 3200.0, 356], [0, 0, 1]])
    dist = np.array([-0.2, 0.3, 0.001, -0.0008, 0.0])
    plane = SamplePlane(0.3, 0.01, -0.02)
    for tv, pv in ((0.0, 0.0), (30.0, 37.0), (65.0, 140.0), (75.0, 300.0)):
        rv, t = look_at_pose(tv, pv, 250.0, roll_deg=3.0)
        exact = projection_map(rv, t, K, dist, size=300, pitch_mm=0.0747, plane=plane, exact=True)
        fast = projection_map(rv, t, K, dist, size=300, pitch_mm=0.0747, plane=plane)
        assert fast.shape == exact.shape == (300, 300, 2) and fast.dtype == np.float32
        assert np.abs(fast - exact).max() < 1e-3
    # any smooth map (here the LED's irradiance over the crop) from its lattice
    from btfscan.process import from_lattice, lattice_nodes, led_irradiance, texel_grid_mm

    x, y = texel_grid_mm(300, 0.0747)
    e = led_irradiance(np.stack([x, y, np.full_like(x, -0.2)], -1), np.array([0.0, 226.6, 105.6]), beam_deg=20.0)
    r = lattice_nodes(300)
    assert r[0] == 0 and r[-1] == 299 and np.all(np.diff(r) <= 10)
    np.testing.assert_allclose(from_lattice(e[np.ix_(r, r)], r, r, (300, 300)), e, rtol=1e-6)
    # the same interpolant as scipy's RectBivariateSpline, per channel, on rough (random) node values
    from scipy.interpolate import RectBivariateSpline

    c = lattice_nodes(120)
    v = np.random.default_rng(3).random((len(r), len(c), 2)) * 100
    ref = np.stack([RectBivariateSpline(r, c, v[..., j])(np.arange(300), np.arange(120)) for j in range(2)], -1)
    np.testing.assert_allclose(from_lattice(v, r, c, (300, 120)), ref, atol=2e-5)
    assert lattice_nodes(12).tolist() == list(range(12))
    # small maps are projected exactly
    small = projection_map(rv, t, K, dist, size=(12, 20), pitch_mm=0.5, plane=plane)
    np.testing.assert_array_equal(small, projection_map(rv, t, K, dist, size=(12, 20), pitch_mm=0.5, plane=plane,
                                                        exact=True))

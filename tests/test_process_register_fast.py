"""The registration's fast paths against the full search and exact references: the border search
seeded by a neighbouring frame's corners (no Hough transform), the one-look-up linearisation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.process import BoardLayout, detect_border, linearize
from tests.helpers.synth import look_at_pose, noise_texture, render_board, to_srgb8

K = np.array([[1500.0, 0, 400], [0, 1500.0, 225], [0, 0, 1]])
W, H = 800, 450
LAYOUT = BoardLayout(window_mm=30, border_mm=3, black_mm=12, dot_xy_mm=(0, 21.5), dot_radius_mm=1.5)


def _view(theta_v, phi_v):
    rv, tv = look_at_pose(theta_v, phi_v, 250.0)
    img = render_board(K, None, rv, tv, width=W, height=H, layout=LAYOUT, sample=noise_texture(seed=3))
    truth, _ = cv2.projectPoints(LAYOUT.outer_corners(), rv, tv, K, None)
    return cv2.cvtColor(to_srgb8(img), cv2.COLOR_RGB2GRAY), truth.reshape(4, 2)


@pytest.mark.parametrize("theta_v,phi_v", [(30, 40), (65, 200)])
def test_a_hint_a_few_pixels_off_gives_the_full_search_corners(theta_v, phi_v):
    gray, truth = _view(theta_v, phi_v)
    full = detect_border(gray, LAYOUT, K)
    rng = np.random.default_rng(1)
    for shift in (0.0, 1.0, 2.5):  # a neighbouring frame's corners moved by the arm's rotation
        hint = truth + shift * rng.normal(size=(4, 2)) / np.sqrt(2)
        det = detect_border(gray, LAYOUT, K, hint=hint)
        assert np.sqrt(np.mean(np.sum((det.corners - truth) ** 2, axis=1))) < 0.3
        assert np.abs(det.corners - full.corners).max() < 0.05  # the same edges as the Hough-seeded search
        np.testing.assert_array_equal(det.lines.shape, (4, 3))


def test_a_hint_far_from_the_border_is_an_error_naming_the_frame():
    gray, truth = _view(30, 40)
    with pytest.raises(BtfscanError, match=r"^slice s frame 9: the border is not where the neighbouring frame"):
        detect_border(gray, LAYOUT, K, hint=truth + [25.0, -20.0], label="slice s frame 9")


@pytest.mark.parametrize("response", ["srgb", "gamma2.2", "linear"])
def test_linearize_with_a_scale_is_the_scaled_linearisation(response):
    a = np.arange(256, dtype=np.uint8).reshape(16, 16)
    for scale in (255.0, 3.7):
        np.testing.assert_array_equal(linearize(a, response, scale=scale), linearize(a, response) * scale)
    rgb = np.stack([a, a[::-1], a.T], axis=-1)
    np.testing.assert_array_equal(linearize(rgb, response, scale=255.0)[..., 1], linearize(a[::-1], response) * 255.0)


def _band_only(img, idx):
    out = np.zeros_like(img)
    out.reshape(-1)[idx] = img.reshape(-1)[idx]
    return out


@pytest.mark.parametrize("theta_v,phi_v", [(30, 40), (65, 200)])
def test_the_seeded_search_on_the_hints_band_alone_is_the_same_as_on_the_whole_image(theta_v, phi_v):
    from btfscan.process import BeyondBand, hint_band

    gray, truth = _view(theta_v, phi_v)
    rng = np.random.default_rng(2)
    for shift in (0.0, 1.0, 2.5):
        hint = truth + shift * rng.normal(size=(4, 2)) / np.sqrt(2)
        idx = hint_band(hint, gray.shape)
        assert np.all(np.diff(idx) > 0) and 0.02 < idx.size / gray.size < 0.5  # sorted, a thin band
        whole = detect_border(gray, LAYOUT, K, hint=hint)
        band = detect_border(_band_only(gray, idx), LAYOUT, K, hint=hint, band_only=True)
        np.testing.assert_array_equal(band.corners, whole.corners)  # bit for bit
        np.testing.assert_array_equal(band.lines, whole.lines)
    # the first pass moving a side further than the band allows: the caller is told to give it all
    moved = truth + np.array([0.0, 4.5])
    with pytest.raises(BeyondBand):
        detect_border(_band_only(gray, hint_band(moved, gray.shape)), LAYOUT, K, hint=moved, band_only=True)
    with pytest.raises(BeyondBand):  # a hint corner outside the image
        detect_border(gray, LAYOUT, K, hint=truth - truth[0] + [-3.0, 10.0], band_only=True)


def test_the_hints_band_lists_every_pixel_near_its_sides():
    from btfscan.process import hint_band

    hint = np.array([[40.3, 30.2], [150.7, 42.9], [139.1, 151.4], [31.8, 140.6]])
    shape = (190, 200)
    idx = hint_band(hint, shape)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    pts = np.column_stack([xx.ravel(), yy.ravel()]).astype(float)
    near = np.zeros(pts.shape[0], bool)
    side = np.min(np.hypot(*(np.roll(hint, -1, axis=0) - hint).T))
    r = max(3.0, 0.015 * side) + 7.0  # the profiles' reach, the bilinear taps and the allowed move
    for p, q in zip(hint, np.roll(hint, -1, axis=0)):
        t = np.clip((pts - p) @ (q - p) / ((q - p) @ (q - p)), 0, 1)
        near |= np.hypot(*(pts - (p + t[:, None] * (q - p))).T) <= r
    assert set(np.flatnonzero(near)) <= set(idx.tolist())
    assert idx.size < 2.2 * near.sum()  # and not much more
    assert hint_band(hint, (5, 5)).size == 0  # far from a small image: none


def test_the_projection_map_as_two_planes_is_the_same_map():
    from btfscan.process import SamplePlane, projection_map

    rv, tv = look_at_pose(40, 120, 250.0)
    dist = np.array([-0.2, 0.1, 0.001, -0.001, 0.0])
    for size, exact in [(300, False), (24, False), (64, True)]:
        kw = dict(size=size, pitch_mm=0.1, plane=SamplePlane(0.3, 0.01, -0.02), exact=exact)
        pm = projection_map(rv, tv, K, dist, **kw)
        x, y = projection_map(rv, tv, K, dist, planes=True, **kw)
        np.testing.assert_array_equal(x, pm[..., 0])
        np.testing.assert_array_equal(y, pm[..., 1])
        assert x.flags.c_contiguous and x.dtype == np.float32
        img = np.random.default_rng(0).random((H, W, 3)).astype(np.float32)
        np.testing.assert_array_equal(cv2.remap(img, x, y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT),
                                      cv2.remap(img, pm, None, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT))

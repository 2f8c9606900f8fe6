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

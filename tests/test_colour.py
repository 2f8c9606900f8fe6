"""The one sRGB transfer function (btfscan.colour) against colour-science, and its users."""

from __future__ import annotations

import colour
import numpy as np
import pytest

from btfscan.colour import SRGB_ENCODED_BREAK, SRGB_LINEAR_BREAK, srgb_decode, srgb_encode

_X = np.concatenate([np.linspace(0.0, 1.0, 2001), [SRGB_LINEAR_BREAK, 1e-6, 0.5, 0.999999]])


def test_encode_matches_colour_science():
    ref = colour.cctf_encoding(_X, function="sRGB")
    np.testing.assert_allclose(srgb_encode(_X, dtype=np.float64), ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(srgb_encode(_X), ref, rtol=0, atol=1e-7)  # float32 by default
    assert srgb_encode(_X).dtype == np.float32 and srgb_encode(_X).shape == _X.shape


def test_decode_matches_colour_science():
    v = np.concatenate([np.linspace(0.0, 1.0, 2001), [SRGB_ENCODED_BREAK]])
    ref = colour.cctf_decoding(v, function="sRGB")
    ours = srgb_decode(v, dtype=np.float64)
    at_break = v == SRGB_ENCODED_BREAK  # IEC 61966-2-1's two segments differ there by 2e-9
    np.testing.assert_allclose(ours[~at_break], ref[~at_break], rtol=0, atol=1e-12)
    np.testing.assert_allclose(ours[at_break], ref[at_break], rtol=0, atol=3e-9)


def test_round_trip_and_clipping():
    np.testing.assert_allclose(srgb_decode(srgb_encode(_X, dtype=np.float64), dtype=np.float64), _X, atol=1e-12)
    # exposure multiplies before the clip; out-of-range values clip to [0, 1]
    np.testing.assert_array_equal(srgb_encode([-1.0, 2.0, 0.25], exposure=4.0), [0.0, 1.0, 1.0])
    assert srgb_encode(0.1, exposure=2.0) == pytest.approx(colour.cctf_encoding(0.2, function="sRGB"), abs=1e-7)
    # continuous at the breakpoint up to the standard's own 3e-8 step
    lo, hi = srgb_encode([SRGB_LINEAR_BREAK * (1 - 1e-9), SRGB_LINEAR_BREAK * (1 + 1e-9)], dtype=np.float64)
    assert abs(hi - lo) < 3e-8


def test_users_share_the_curve():
    """The camera's tone curve, the metrics' look-up table and the linearisation all follow colour-science."""
    from btfscan.evaluate import image_errors
    from btfscan.process import linearize
    from btfscan.simulate import decode_response, encode_response

    np.testing.assert_allclose(encode_response(_X, "srgb"), colour.cctf_encoding(_X, function="sRGB"), atol=1e-12)
    np.testing.assert_allclose(decode_response(_X, "srgb"), colour.cctf_decoding(_X, function="sRGB"), atol=1e-12)
    codes = np.arange(256, dtype=np.uint8).reshape(16, 16)
    np.testing.assert_allclose(linearize(codes, "srgb"), colour.cctf_decoding(codes / 255.0, function="sRGB"),
                               atol=1e-7)
    half = np.arange(0, 15360, 7, dtype=np.uint16).view(np.float16)  # every 7th half float in [0, 1)
    # float16 stacks go through the metrics' table: one single-pixel grey image per value against black,
    # so each image's sRGB MSE is the square of that value's encoding
    imgs = np.repeat(half[:, None, None, None], 3, axis=-1)
    mse_srgb, _, _ = image_errors(np.zeros_like(imgs), imgs, ssim=False)
    np.testing.assert_allclose(np.sqrt(mse_srgb), colour.cctf_encoding(half.astype(np.float64), function="sRGB"),
                               atol=1e-12)

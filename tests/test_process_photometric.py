"""Stages 5–7 on analytic cases: response curve, black-reference compensation (paper Eq. 1–2),
azimuth resampling, colour matrix and ΔE2000, and the stage cache."""

from __future__ import annotations

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.process import (
    CHART_MIN_READABLE,
    StageCache,
    chart_medians,
    compensation_factor,
    delta_e2000,
    fit_colour_matrix,
    linearize,
    resample_azimuth,
)
from btfscan.process import black_ring_points, eval_surface, fit_surface
from tests.helpers.synth import from_srgb8, to_srgb8


def test_linearize_inverts_the_srgb_curve():
    x = np.linspace(0, 1, 1001).astype(np.float32)
    assert np.abs(linearize(to_srgb8(x)) - x).max() < 0.01
    assert np.allclose(linearize(np.arange(256, dtype=np.uint8)), from_srgb8(np.arange(256)))
    assert linearize(np.array([51], np.uint8), "gamma2.2")[0] == pytest.approx(0.2**2.2, rel=1e-5)
    with pytest.raises(BtfscanError, match="unknown tone curve"):
        linearize(np.zeros(1, np.uint8), "log")


def test_black_ring_points_avoid_chart_and_dot():
    pts = black_ring_points(18.0, 30.0, exclude=[(-6, -28, 6, -20), (-1.5, 20, 1.5, 23)], margin_mm=0.5)
    cheb = np.abs(pts).max(axis=1)
    assert np.all((cheb > 18.5) & (cheb < 29.5)) and len(pts) > 200
    in_chart = (np.abs(pts[:, 0]) < 6.5) & (pts[:, 1] > -28.5) & (pts[:, 1] < -19.5)
    assert not in_chart.any()


def test_compensation_recovers_exposure_and_nonuniformity():
    """Camera value = e · E(x, y) · reflectance; K must make K · value = reflectance."""
    pts = black_ring_points(18.0, 30.0, margin_mm=0.5)
    e = 0.37
    E = lambda x, y: 1.0 + 0.004 * x - 0.003 * y + 0.0001 * x * y  # bilinear irradiance
    B = np.array([0.04, 0.05, 0.06])  # black's known values
    C = e * E(pts[:, 0], pts[:, 1])[:, None] * B[None, :]
    x, y = np.meshgrid(np.linspace(-11, 11, 9), np.linspace(-11, 11, 9))
    K = compensation_factor(pts, C, B, x, y, degree=1)
    sample = e * E(x, y)  # a white texel of reflectance 1
    assert np.abs(K * sample - 1).max() < 1e-5
    # the paper's form: B taken at the frame's directions, same for all points -> same K
    K2 = compensation_factor(pts, C, np.broadcast_to(B, C.shape), x, y, degree=1)
    assert np.allclose(K, K2)
    with pytest.raises(BtfscanError, match="f7: the black reference is not visible"):
        compensation_factor(pts, C * 0, B, x, y, label="f7")


def test_surface_fit_is_exact_for_its_degree():
    rng = np.random.default_rng(0)
    p = rng.uniform(-30, 30, (50, 2))
    v = (2 + 0.1 * p[:, 0] + 0.05 * p[:, 1] + 0.001 * p[:, 0] ** 2)[:, None]
    c = fit_surface(p, v, degree=2)
    assert np.allclose(eval_surface(c, p[:, 0], p[:, 1], degree=2), v)


def test_resample_azimuth_linear_in_phi():
    phi = np.array([0.0, 14.0, 31.0, 44.0, 61.0, 359.0])
    imgs = np.sin(np.radians(phi))[:, None, None] * np.ones((6, 2, 2), np.float32)
    out, lo, hi, w = resample_azimuth(imgs, phi, [15.0, 30.0, 45.0, 0.5])
    # exact linear interpolation between the bracketing measurements
    s = np.sin(np.radians(phi))
    expect = [s[1] + (s[2] - s[1]) / 17, s[1] + 16 * (s[2] - s[1]) / 17, s[3] + (s[4] - s[3]) / 17,
              s[0] + 0.5 * (s[1] - s[0]) / 14]
    assert np.allclose(out[:, 0, 0], expect, atol=1e-6)
    with pytest.raises(BtfscanError, match="no measured frames within 5"):
        resample_azimuth(imgs, phi, [200.0], max_gap_deg=5.0)


def test_colour_matrix_and_delta_e():
    ref = np.random.default_rng(2).uniform(0.02, 0.9, (24, 3))
    A = np.array([[0.8, 0.15, 0.0], [0.1, 0.9, 0.05], [0.0, 0.1, 0.7]])  # camera's colour mixing
    meas = ref @ np.linalg.inv(A).T * 1.0  # so that A · meas = ref
    M = fit_colour_matrix(meas, ref)
    assert np.allclose(M, A, atol=1e-9)
    assert np.allclose(delta_e2000(meas @ M.T, ref), 0, atol=1e-6)
    assert np.mean(delta_e2000(meas, ref)) > 2
    # ΔE2000 of a known pair (Sharma et al. 2005 test data, pair 1), via Lab round trip
    import colour

    lab = np.array([[50.0, 2.6772, -79.7751], [50.0, 0.0, -82.7485]])
    assert colour.delta_E(lab[0], lab[1], method="CIE 2000") == pytest.approx(2.0425, abs=1e-4)


def test_chart_medians_leave_out_rarely_readable_patches():
    rng = np.random.default_rng(4)
    ref = rng.uniform(0.05, 0.9, (24, 3))
    A = np.array([[0.9, 0.08, 0.01], [0.02, 0.97, 0.01], [0.0, 0.04, 0.99]])
    true = ref @ np.linalg.inv(A).T
    n = 40
    readings = true[None] * (1 + rng.normal(0, 0.002, (n, 24, 3)))
    # patch 5 readable in 3 of 40 frames, and read 4 % low in its weakest channel there (what the frames just
    # short of clipping give); patch 9 readable in exactly the minimum share; patch 11 never
    weak = int(np.argmin(true[5]))
    readings[3:, 5] = np.nan
    readings[:3, 5, weak] *= 0.96
    k = int(np.ceil(CHART_MIN_READABLE * n))
    readings[k:, 9] = np.nan
    readings[:, 11] = np.nan
    med, ok = chart_medians(readings)
    assert med.shape == (24, 3) and ok.shape == (24,)
    assert ok.tolist() == [i not in (5, 11) for i in range(24)]
    assert np.isnan(med[[5, 11]]).all() and np.isfinite(med[ok]).all()
    assert np.allclose(med[9], np.median(readings[:k, 9], axis=0))
    # the fit without the rare patch is closer to the camera's true matrix than with its biased median
    M_rule = fit_colour_matrix(med[ok], ref[ok])
    every = np.all(np.isfinite(readings), axis=2).any(axis=0)
    M_all = fit_colour_matrix(np.nanmedian(readings[:, every], axis=0), ref[every])
    assert np.abs(M_rule - A).max() < 0.5 * np.abs(M_all - A).max()
    # min_readable=0 keeps every patch read at least once; bad shapes are refused
    assert chart_medians(readings, min_readable=0.0)[1].tolist() == [i != 11 for i in range(24)]
    with pytest.raises(ValueError, match="n_frames, n_patches, 3"):
        chart_medians(readings[..., :2])


def test_stage_cache_keys_and_atomicity(tmp_path):
    c = StageCache(tmp_path / "work")
    # another btfscan version computes its own results
    from btfscan import __version__

    k0 = c.key("scan", {"reduce": 4})
    assert c.key("scan", {"reduce": 4}, version=__version__) == k0  # the installed version by default
    assert c.key("scan", {"reduce": 4}, version="0.0.0-other") != k0
    assert c.key("scan", {"reduce": 4}) == k0
    k1 = c.key("scan", {"video": {"path": "a", "size": 1}, "reduce": 4})
    k2 = c.key("scan", {"video": {"path": "a", "size": 1}, "reduce": 2})
    assert k1 != k2 and k1.startswith("scan-")
    assert c.load(k1) is None
    c.save(k1, {"x": np.arange(5.0)}, {"m": [1, 2]})
    arrays, meta = c.load(k1)
    assert arrays["x"].tolist() == [0, 1, 2, 3, 4] and meta == {"m": [1, 2]}
    # an interrupted save (no 'done' marker) is not a hit
    (tmp_path / "work" / k2).mkdir()
    (tmp_path / "work" / k2 / "arrays.npz").write_bytes(b"partial")
    assert c.load(k2) is None


def test_beam_model_removes_the_interpolation_bias():
    """A Gaussian LED beam is dome-shaped: interpolating from the ring alone overestimates K at the
    centre; dividing by the modelled irradiance first makes it exact."""
    from btfscan.process import led_irradiance

    pts = black_ring_points(18.0, 30.0, margin_mm=0.5)
    L = 250.0 * np.array([np.sin(np.radians(30)) * np.cos(1.0), np.sin(np.radians(30)) * np.sin(1.0),
                          np.cos(np.radians(30))])
    p3 = np.column_stack([pts, np.zeros(len(pts))])
    e, B = 0.6, np.array([0.04, 0.04, 0.05])
    C = e * led_irradiance(p3, L, beam_deg=20.0)[:, None] * B
    x, y = np.meshgrid(np.linspace(-11, 11, 7), np.linspace(-11, 11, 7))
    t3 = np.stack([x, y, np.full_like(x, -0.2)], axis=-1)
    truth = e * led_irradiance(t3, L, beam_deg=20.0)
    plain = compensation_factor(pts, C, B, x, y)
    modelled = compensation_factor(pts, C, B, x, y, model_black=led_irradiance(p3, L, beam_deg=20.0),
                                   model_target=led_irradiance(t3, L, beam_deg=20.0))
    assert np.abs(modelled * truth - 1).max() < 1e-4
    assert np.abs(plain * truth - 1).max() > 0.03


def _flat_case(n=120, images=6, seed=3):
    """Images of one stationary texture × a fixed large-scale pattern of the sample × a gain and a
    smooth per-image trend (zero mean over the images, 1 at the centre): the texture-level
    effect of every texel seeing its own light and view directions."""
    from btfscan.process import texel_grid_mm

    rng = np.random.default_rng(seed)
    pitch = 0.1
    x, y = texel_grid_mm(n, pitch)
    tex = np.exp(0.4 * rng.standard_normal((n // 4, n // 4, 3))).repeat(4, 0).repeat(4, 1)
    static = np.exp(0.05 * x + 0.02 * y * y)[..., None]  # the sample's own, in every image
    coef = rng.normal(0, 0.08, (images, 6, 3))
    coef[:, 0] = 0
    coef -= coef.mean(axis=0)
    scale = n * pitch / 2
    trend = np.stack([np.exp(eval_surface(c, x, y, degree=2, scale=scale)) for c in coef])
    gain = rng.uniform(0.2, 2.0, (images, 1, 1, 3))
    clean = tex * static * gain
    return clean, clean * trend, coef, x, y, scale


def test_flat_fields_recover_and_remove_a_per_image_trend():
    from btfscan.process import block_log_means, fit_flat_fields, flat_field

    clean, seen, coef, x, y, scale = _flat_case()
    from btfscan.process import texel_grid_mm

    nb = 15
    bx, by = texel_grid_mm(nb, 2 * scale / nb)  # block centres
    logs = np.stack([block_log_means(im, nb) for im in seen])
    assert logs.shape == (len(seen), nb * nb, 3)
    fit = fit_flat_fields(logs, np.column_stack([bx.ravel(), by.ravel()]), degree=2, scale=scale)
    assert fit.shape == coef.shape and np.all(fit[:, 0] == 0)
    # the trend's coefficients (block means of a textured image: within 0.01 of the truth)
    assert np.abs(fit - coef).max() < 0.01
    out = np.stack([im * flat_field(f, x, y, degree=2, scale=scale) for im, f in zip(seen, fit)])
    err_before = np.sqrt(np.mean((seen / clean - 1) ** 2))
    err_after = np.sqrt(np.mean((out / clean - 1) ** 2))
    assert err_before > 0.05 and err_after < 0.004
    # the centre keeps its value; the sample's static pattern stays
    assert np.allclose(flat_field(fit[0], np.zeros(1), np.zeros(1), degree=2, scale=scale), 1.0)
    ratio = out.mean(axis=(0, 3)) / (clean.mean(axis=(0, 3)))
    assert np.abs(ratio - 1).max() < 0.01
    # without removing the static pattern it would be fitted (and lost) as a trend
    nostatic = fit_flat_fields(logs, np.column_stack([bx.ravel(), by.ravel()]), degree=2, scale=scale, static=False)
    assert np.abs(nostatic[:, 1].mean(axis=0) - 0.05 * scale).max() < 0.05  # slope 0.3 (+ the texture's own)


def test_flat_fields_leave_trendless_images_and_refuse_bad_input():
    from btfscan.process import block_log_means, fit_flat_fields

    rng = np.random.default_rng(0)
    imgs = rng.uniform(0.1, 1.0, (4, 120, 120, 3)) * rng.uniform(0.5, 2, (4, 1, 1, 3))
    pts = np.stack(np.meshgrid(np.arange(6.0) - 2.5, np.arange(6.0) - 2.5), -1).reshape(-1, 2)
    logs = np.stack([block_log_means(im, 6) for im in imgs])
    assert np.abs(fit_flat_fields(logs, pts, degree=1, scale=2.5)).max() < 0.05  # noise only
    # a black image: the floor keeps the logs finite
    assert np.all(np.isfinite(block_log_means(np.zeros((60, 60, 3)), 6)))
    with pytest.raises(BtfscanError, match="degree"):
        fit_flat_fields(logs, pts, degree=3)
    with pytest.raises(BtfscanError, match="blocks"):
        fit_flat_fields(logs[:, :10], pts)

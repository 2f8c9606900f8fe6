"""The ``model`` reconstruction method: fit, robustness, residual step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.geometry import btf_directions, rig_slices
from btfscan.reconstruct import METHODS, prepare, reconstruct_array
from btfscan.reconstruct import PARAM_NAMES, evaluate_model, fit_model
from btfscan.studies import (
    KINDS,
    evaluate_population,
    model_params_of,
    population,
    random_texel,
    rig_sample_directions,
)

ALPHA = 120.0
DIRS, SLICE_INDEX = rig_sample_directions(arm_offset=ALPHA)
SLICES = rig_slices(arm_offset=ALPHA)
TARGETS = btf_directions()


def _psnr_linear(ref: np.ndarray, rec: np.ndarray) -> float:
    """PSNR over all outputs with the reference's peak (per texel: ref, rec (T, 3))."""
    mse = float(np.mean((ref.astype(np.float64) - rec) ** 2))
    return 10 * math.log10(float(ref.max()) ** 2 / max(mse, 1e-30))


def _known_params() -> np.ndarray:
    """Four texels of the model's own family with known, well-exposed parameters."""
    p = np.zeros((4, 16))
    p[:, 0:2] = [[0.15, -0.1], [-0.2, 0.05], [0.0, 0.0], [0.1, 0.25]]
    p[:, 2] = [0.4, -1.0, 1.2, 0.0]
    p[:, 3] = np.log([0.3, 0.25, 0.12, 0.4])
    p[:, 4] = np.log([0.1, 0.25, 0.08, 0.2])
    p[:, 5] = [0.3, 0.9, 0.05, 0.6]
    p[:, 6] = np.log([0.2, 0.1, 0.3, 0.15])
    p[:, 7:10] = [[0.4, 0.3, 0.2], [0.1, 0.2, 0.5], [0.5, 0.5, 0.5], [0.3, 0.1, 0.1]]
    p[:, 10:13] = [[0.3, 0.3, 0.25], [0.5, 0.4, 0.2], [0.05, 0.05, 0.05], [0.2, 0.3, 0.4]]
    p[:, 13:16] = [[0.1, 0.1, 0.1], [0.0, 0.0, 0.0], [0.2, 0.15, 0.1], [0.05, 0.05, 0.05]]
    return p


def test_sample_directions_are_the_rigs():
    assert DIRS.shape == (240, 4) and SLICE_INDEX.shape == (240,)
    assert np.bincount(SLICE_INDEX).tolist() == [30] * 8
    for i, sl in enumerate(SLICES):
        rows = DIRS[SLICE_INDEX == i]
        np.testing.assert_allclose(rows, sl.directions(rows[:, 3]))


def test_white_lambertian_reads_cosine():
    p = np.zeros((1, 16))
    p[0, 3:5] = math.log(0.3)
    p[0, 5] = 1.0
    p[0, 7:10] = 1.0
    v = evaluate_model(TARGETS, p)[:, 0]
    np.testing.assert_allclose(v, np.cos(np.radians(TARGETS[:, 0:1])).repeat(3, 1), atol=1e-6)


def test_specular_lobe_energy_is_physical():
    # the GGX lobe with Smith G and F0 = 1 reflects at most all the energy (white furnace bound)
    p = np.zeros((1, 16))
    p[0, 3:5] = math.log(0.3)
    p[0, 5] = 1.0
    p[0, 10:13] = 1.0
    rng = np.random.default_rng(0)
    n = 200_000
    u = rng.uniform(size=(n, 2))
    tv = np.degrees(np.arccos(np.sqrt(u[:, 0])))  # cosine-weighted views: value × π / cos θv / cos θi
    pv = u[:, 1] * 360
    d = np.column_stack([np.full(n, 30.0), np.zeros(n), tv, pv])
    v = evaluate_model(d, p)[:, 0, 0].astype(np.float64)
    albedo = np.mean(v / np.cos(np.radians(tv))) * math.pi * np.mean(np.cos(np.radians(tv))) / math.cos(math.radians(30))
    assert 0.7 < albedo <= 1.02


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_recovers_known_parameters(noise):
    truth = _known_params()
    samples = evaluate_model(DIRS, truth).astype(np.float64)
    if noise:
        samples = samples * (1 + noise * np.random.default_rng(1).standard_normal(samples.shape))
    est, cost = fit_model(samples, DIRS)
    assert np.all(np.isfinite(est)) and np.all(np.isfinite(cost))
    # canonical form of the truth: αx ≥ αy, ψ in [−π/2, π/2)
    t = truth.copy()
    sw = t[:, 4] > t[:, 3]
    t[sw, 3], t[sw, 4] = truth[sw, 4], truth[sw, 3]
    t[sw, 2] += math.pi / 2
    t[:, 2] = t[:, 2] - math.pi * np.floor(t[:, 2] / math.pi + 0.5)
    tol_slope, tol_log_alpha, tol_lin = (1e-3, 1e-3, 1e-3) if noise == 0 else (0.03, 0.08, 0.03)
    np.testing.assert_allclose(est[:, 0:2], t[:, 0:2], atol=tol_slope)
    np.testing.assert_allclose(est[:, 3:5], t[:, 3:5], atol=tol_log_alpha)
    aniso = np.abs(t[:, 3] - t[:, 4]) > 0.3  # orientation is defined only for anisotropic lobes
    dpsi = np.abs((est[:, 2] - t[:, 2] + math.pi / 2) % math.pi - math.pi / 2)
    assert np.all(dpsi[aniso] < (1e-3 if noise == 0 else math.radians(4))), dpsi
    np.testing.assert_allclose(est[:, 7:13], t[:, 7:13], atol=tol_lin)  # diffuse and specular colours
    # reconstruction over the 6561 outputs
    ref = evaluate_model(TARGETS, truth)
    rec = evaluate_model(TARGETS, est)
    for j in range(len(truth)):
        assert _psnr_linear(ref[:, j], rec[:, j]) >= 40.0, (noise, j, PARAM_NAMES)


def test_population_ggx_is_in_the_family():
    rng = np.random.default_rng(5)
    texels = [random_texel("ggx", rng) for _ in range(6)]
    params = np.array([model_params_of(t) for t in texels])
    np.testing.assert_allclose(evaluate_population(texels, TARGETS), evaluate_model(TARGETS, params), rtol=1e-4, atol=1e-6)
    est, _ = fit_model(evaluate_population(texels, DIRS), DIRS)
    rec = evaluate_model(TARGETS, est)
    ref = evaluate_population(texels, TARGETS)
    for j in range(len(texels)):
        assert _psnr_linear(ref[:, j], rec[:, j]) >= 40.0


def _assert_sane(values, params=None):
    assert np.all(np.isfinite(values)) and values.min() >= 0.0
    if params is not None:
        assert np.all(np.isfinite(params)) and params[:, 7:].min() >= 0.0


@pytest.mark.parametrize("case", ["random", "dark", "zero", "saturated", "noisy", "negative-noise", "nan"])
def test_never_nan_or_negative(case):
    rng = np.random.default_rng(hash(case) % 2**32)
    n = 48
    if case == "random":
        x = rng.uniform(0, 3, (240, n, 3))
    elif case == "dark":
        x = rng.uniform(0, 1e-6, (240, n, 3))
    elif case == "zero":
        x = np.zeros((240, n, 3))
    elif case == "saturated":
        x = np.minimum(rng.uniform(0, 4, (240, n, 3)), 1.0)
    elif case == "noisy":
        x = evaluate_population(population(8, seed=2), DIRS)[:, :n] * rng.uniform(0.5, 1.5, (240, n, 3))
    elif case == "negative-noise":
        x = evaluate_population(population(8, seed=3), DIRS)[:, :n] + rng.normal(0, 0.05, (240, n, 3))
    else:
        x = rng.uniform(0, 1, (240, n, 3))
        x[rng.uniform(size=x.shape) < 0.1] = np.nan
    est, cost = fit_model(x, DIRS, saturation=0.99 if case == "saturated" else None)
    _assert_sane(evaluate_model(TARGETS, est), est)
    assert np.all(np.isfinite(cost))
    block = x.reshape(240, 6, 8, 3).astype(np.float32)
    out = reconstruct_array(block, directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, method="model")
    _assert_sane(out)
    if case in ("zero", "dark"):
        assert out.max() < 1e-5


def test_saturated_samples_are_lower_bounds():
    # a glossy texel whose highlight is clipped at 1 (8-bit): treated as lower bounds the
    # fit keeps the highlight above 1 where the clipped samples are, and fits the rest
    p = _known_params()[:1].copy()
    p[0, 10:13] = 1.0
    p[0, 3:5] = math.log(0.08)
    true = evaluate_model(DIRS, p).astype(np.float64)
    clipped = np.minimum(true, 1.0)
    assert (true > 1.0).sum() >= 3
    est, _ = fit_model(clipped, DIRS, saturation=0.99)
    fit = evaluate_model(DIRS, est).astype(np.float64)
    sat = clipped >= 0.99
    assert np.all(fit[sat] >= 0.98)
    np.testing.assert_allclose(fit[~sat], clipped[~sat], atol=0.02)


def test_residual_step_reproduces_the_samples():
    # any texel (here outside the model's family, plus noise) is reproduced at its own
    # sample directions: model + linear(residual), where the linear map reproduces samples
    texels = population(2, seed=7)
    clean = evaluate_population(texels, DIRS)
    # noise per distinct direction (slices that cross share their samples)
    _, inv = np.unique(np.round(DIRS, 6), axis=0, return_inverse=True)
    noise = np.random.default_rng(3).normal(0, 0.01, (inv.max() + 1,) + clean.shape[1:])[inv.ravel()]
    x = np.maximum(clean + noise, 0).astype(np.float32).reshape(240, 3, -1, 3)
    add = prepare("additive", slice_directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, target_directions=DIRS,
                  extrapolation="constant")
    assert np.abs(add.apply(x) - x).max() < 1e-5  # the linear map reproduces consistent samples
    for shrink in ("r2", "none"):
        p = prepare("model", slice_directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, target_directions=DIRS,
                    shrink=shrink)
        y = p.apply(x)
        np.testing.assert_allclose(y, x, atol=2e-5)
    p = prepare("model", slice_directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, target_directions=DIRS,
                residual=False)
    assert np.abs(p.apply(x) - x).max() > 1e-3  # without the residual the model alone does not


def test_cosine_option_and_lambertian():
    # a tilted-free white Lambertian reconstructs exactly, with and without cosine handling
    p = np.zeros((1, 16))
    p[0, 3:5] = math.log(0.3)
    p[0, 5] = 1.0
    p[0, 7:10] = [0.8, 0.6, 0.4]
    x = evaluate_model(DIRS, p).reshape(240, 1, 1, 3)
    ref = evaluate_model(TARGETS, p).reshape(-1, 1, 1, 3)
    for cosine in (False, True):
        out = reconstruct_array(x, directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, method="model", cosine=cosine)
        np.testing.assert_allclose(out, ref, atol=1e-4)


def test_maps_are_the_fitted_parameters():
    truth = _known_params()
    x = evaluate_model(DIRS, truth).reshape(240, 2, 2, 3)
    p = prepare("model", slice_directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES)
    out = p.apply(x)
    maps = p.maps(x)
    assert out.shape == (6561, 2, 2, 3)
    assert set(maps) >= {"normal", "albedo", "specular", "roughness", "anisotropy", "fresnel_f0", "retro", "fit_rms", "fit_r2"}
    assert all(m.dtype == np.float32 and m.shape[:2] == (2, 2) for m in maps.values())
    n = np.column_stack([truth[:, 0], truth[:, 1], np.ones(4)])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_allclose(maps["normal"].reshape(4, 3), n, atol=1e-3)
    np.testing.assert_allclose(maps["albedo"].reshape(4, 3), truth[:, 7:10], atol=1e-3)
    rough = np.sort(np.exp(truth[:, 3:5]), axis=1)[:, ::-1]
    np.testing.assert_allclose(maps["roughness"].reshape(4, 2), rough, rtol=1e-3)
    assert np.all(maps["fit_r2"] > 0.999)


def test_model_beats_linear_on_the_population():
    # the analytic population (Lambert, Ward, GGX, fibre, retro, shadowed): model ≥ additive + 3 dB
    texels = population(3, seed=11)
    x = evaluate_population(texels, DIRS).reshape(240, 1, -1, 3)
    ref = evaluate_population(texels, TARGETS).reshape(6561, 1, -1, 3)
    res = {}
    for name in ("additive", "model"):
        out = reconstruct_array(x, directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, method=name)
        mse = np.mean((out.astype(np.float64) - ref) ** 2, axis=(1, 3))  # (6561, texels)
        res[name] = np.mean(10 * np.log10(1.0 / np.maximum(mse, 1e-10)), axis=0)  # per texel, peak 1
    gain = res["model"] - res["additive"]
    assert gain.mean() >= 3.0
    per_kind = gain.reshape(len(KINDS), -1).mean(axis=1)
    assert per_kind.min() > -0.5, dict(zip(KINDS, per_kind.round(2)))


def test_registered_and_options_checked():
    assert "model" in METHODS and not METHODS["model"].linear
    with pytest.raises(BtfscanError):
        prepare("model", slice_directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, residual_method="nope")
    with pytest.raises(BtfscanError):
        prepare("model", slice_directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, shrink="sometimes")


@pytest.mark.parametrize("shrink", ["r2", "none"])
def test_output_is_model_plus_interpolated_residual(shrink):
    # the one-pass output against its definition written out in numpy: κ·model + L·(x − κ·model at
    # the samples), ≥ 0, κ the fit's R² per texel; 37 texels (not a multiple of the kernel's block)
    texels = population(5, seed=2, kinds=("ggx", "fibre", "retro", "shadowed", "ward", "lambert", "facet", "glint"))[:37]
    rng = np.random.default_rng(3)
    x = (evaluate_population(texels, DIRS) * rng.uniform(0.9, 1.1, (len(DIRS), len(texels), 3))).astype(np.float32)
    x = x.reshape(len(DIRS), 1, -1, 3)
    p = prepare("model", slice_directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, bound=False, shrink=shrink)
    lin = prepare("additive", slice_directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, extrapolation="constant")
    params, _ = p.fit(x)
    m_t = evaluate_model(TARGETS, params).astype(np.float64)
    m_s = evaluate_model(DIRS, params).astype(np.float64)
    xs = x.reshape(len(DIRS), -1, 3).astype(np.float64)
    if shrink == "r2":
        ss_res = np.sum((xs - m_s) ** 2, axis=(0, 2))
        ss_tot = np.sum((xs - xs.mean(axis=0)) ** 2, axis=(0, 2))
        kappa = np.clip(1.0 - ss_res / ss_tot, 0.0, 1.0)[None, :, None]
    else:
        kappa = 1.0
    res = (xs - kappa * m_s).reshape(len(DIRS), -1)
    ref = np.maximum(kappa * m_t + (lin.matrix @ res).reshape(m_t.shape), 0.0)
    out = p.apply(x).reshape(ref.shape)
    assert out.shape == (len(TARGETS), len(texels), 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=2e-5)
    # without the residual: the model itself
    alone = prepare("model", slice_directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, bound=False,
                    residual=False).apply(x).reshape(ref.shape)
    np.testing.assert_allclose(alone, m_t, rtol=1e-5, atol=1e-6)


def test_store_to_store_matches_in_memory(tmp_path):
    # `reconstruct` maps the store tile by tile (a 2×2 tile and a 2×1 edge tile), the tiles filling the
    # output buffers of one run in turn: the values of reconstruct_array on the whole crop
    from btfscan.geometry import DEFAULT_PITCH_MM
    from btfscan.io import create_imageset, open_imageset
    from btfscan.reconstruct import reconstruct

    texels = population(1, seed=7, kinds=("ggx", "retro", "glint", "lambert", "fibre", "ward"))
    x = evaluate_population(texels, DIRS).reshape(len(DIRS), 2, 3, 3).astype(np.float32)
    src = tmp_path / "s.zarr"
    with create_imageset(src, directions=DIRS, height=2, width=3, kind="slices", sampling="slices", dtype="float32",
                         slice_index=SLICE_INDEX, slices=SLICES, pixel_pitch_mm=DEFAULT_PITCH_MM) as w:
        w.images[:] = x
    out = reconstruct(src, tmp_path / "b.zarr", method="model", block=2, dtype="float32", progress=False, saturation=None)
    got = np.asarray(open_imageset(out).images[:])
    ref = reconstruct_array(x, directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, method="model", saturation=None)
    assert got.shape == (len(TARGETS), 2, 3, 3) and np.isfinite(got).all() and got.min() >= 0.0
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-7)

"""The ``model`` method's bounded extrapolation (docs/model.md, "Bounded extrapolation")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.geometry import btf_directions, rig_slices
from btfscan.reconstruct import prepare, reconstruct_array
from btfscan.studies import Texel, evaluate_population, population, rig_sample_directions

ALPHA = 90.0
DIRS, SLICE_INDEX = rig_sample_directions(arm_offset=ALPHA)
SLICES = rig_slices(arm_offset=ALPHA)
TARGETS = btf_directions()
#: targets whose light or view elevation lies outside the measured 30°–65°
EXTRAP = (TARGETS[:, 0] < 29.99) | (TARGETS[:, 0] > 65.01) | (TARGETS[:, 2] < 29.99) | (TARGETS[:, 2] > 65.01)
#: targets with both elevations measured (30° or 65°): never bounded
MEASURED = np.isin(TARGETS[:, 0], (30.0, 65.0)) & np.isin(TARGETS[:, 2], (30.0, 65.0))


def _prepared(**opts):
    return prepare("model", slice_directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, **opts)


def _provoking() -> list[Texel]:
    """Shadowed tilted facets, glints seen by one sample, lobes peaking between the measured elevations."""
    return population(4, seed=5, kinds=("facet", "glint", "midpeak"))


def _samples(texels):
    return evaluate_population(texels, DIRS).reshape(len(DIRS), 1, -1, 3)


def _truth(texels):
    return evaluate_population(texels, TARGETS).reshape(len(TARGETS), 1, -1, 3)


def test_bound_shape_and_options():
    x = _samples(_provoking())
    u = _prepared(bound=True).extrapolation_bound(x)
    assert u.shape == (6561,) + x.shape[1:] and u.dtype == np.float32
    assert np.all(np.isinf(u[MEASURED]))  # at the measured elevations nothing is bounded
    assert np.any(np.isfinite(u[~MEASURED])) and np.all(u >= 0) and not np.any(np.isnan(u))
    with pytest.raises(BtfscanError, match="bound=True"):
        _prepared(bound=False).extrapolation_bound(x)
    for bad in (0.0, -5.0, 120.0, "wide"):
        with pytest.raises(BtfscanError, match="bound_cone_deg"):
            _prepared(bound=True, bound_cone_deg=bad)


def test_outputs_never_negative_nan_or_above_the_bound():
    texels = _provoking()
    x = _samples(texels)
    p = _prepared(bound=True)
    out = p.apply(x)
    u = p.extrapolation_bound(x)
    assert np.all(np.isfinite(out)) and out.min() >= 0.0
    assert np.all(out <= u * (1 + 1e-5) + 1e-6), float(np.max(out - u))
    # the bound acts only at unmeasured targets: elsewhere the output is the unbounded model's
    free = _prepared(bound=False).apply(x)
    np.testing.assert_array_equal(_prepared().apply(x), out)  # bounded by default
    np.testing.assert_array_equal(out[MEASURED], free[MEASURED])
    assert np.all(out <= free + 1e-6)
    # and it acts on these texels: some extrapolated values are lowered
    assert np.any(out[EXTRAP] < free[EXTRAP] - 1e-3)


def test_bounded_output_is_the_free_output_held_to_the_bound():
    # the one pass (model, residual and bound together, targets visited by half-vector neighbourhood)
    # against the two quantities computed on their own: out = min(unbounded output, U)
    texels = population(3, seed=7, kinds=("facet", "glint", "midpeak", "ggx", "lambert"))
    x = (_samples(texels) * np.random.default_rng(1).uniform(0.95, 1.05, (len(DIRS), 1, len(texels), 3))).astype(np.float32)
    p = _prepared(bound=True)
    out = p.apply(x)
    u = p.extrapolation_bound(x)
    free = _prepared(bound=False).apply(x)
    np.testing.assert_allclose(out, np.minimum(free, u), rtol=1e-6, atol=1e-7)
    assert np.any(out < free - 1e-3)  # the bound acts on these texels


def test_texels_are_independent_of_their_block():
    # 140 texels: blocks of the kernel plus a tail; each texel's outputs are those it has alone
    texels = population(20, seed=4, kinds=("facet", "glint", "ggx", "retro", "fibre", "ward", "midpeak"))
    x = (_samples(texels) * np.random.default_rng(2).uniform(0.95, 1.05, (len(DIRS), 1, len(texels), 3))).astype(np.float32)
    assert x.shape[2] == 140
    p = _prepared(bound=True)
    out = p.apply(x)
    for i in (0, 63, 127, 128, 139):
        np.testing.assert_allclose(p.apply(x[:, :, i:i + 1]), out[:, :, i:i + 1], rtol=1e-6, atol=1e-7)


def test_bound_holds_with_noise_clipping_and_cosine():
    texels = _provoking()
    rng = np.random.default_rng(1)
    x = _samples(texels) * rng.uniform(0.8, 1.2, (len(DIRS), 1, len(texels), 3)).astype(np.float32)
    x[5, 0, 0] = np.nan  # a lost sample carries no information
    for opts in ({}, {"cosine": True}, {"shrink": "none"}, {"residual": False}, {"saturation": 0.5}):
        p = _prepared(bound=True, **opts)
        out, u = p.apply(x), p.extrapolation_bound(x)
        assert np.all(np.isfinite(out)) and out.min() >= 0.0, opts
        assert np.all(out <= u * (1 + 1e-5) + 1e-6), (opts, float(np.max(out - u)))


def _global_mse(ref, rec):
    return float(np.mean((ref.astype(np.float64) - rec) ** 2))


@pytest.mark.parametrize("kind", ["facet", "glint"])
def test_bound_brings_extrapolation_closer_to_the_truth(kind):
    # the families built to provoke invented highlights: bounded no worse in total squared error
    texels = population(6, seed=8, kinds=(kind,))
    x, ref = _samples(texels), _truth(texels)
    free = reconstruct_array(x, directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, method="model",
                             bound=False)
    bounded = reconstruct_array(x, directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, method="model")
    assert _global_mse(ref[EXTRAP], bounded[EXTRAP]) <= _global_mse(ref[EXTRAP], free[EXTRAP])
    # the largest overshoot over the truth shrinks or stays
    assert float(np.max(bounded - ref)) <= float(np.max(free - ref)) + 1e-6


def test_well_sampled_lobe_still_reproduced():
    # the model's own family (GGX on a tilted normal) fitted from its samples: the bound trusts a lobe
    # the samples near each half-vector confirm, so the analytic lobe is still reproduced
    texels = population(6, seed=4, kinds=("ggx",))
    x, ref = _samples(texels), _truth(texels)
    out = reconstruct_array(x, directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, method="model", bound=True)
    psnr = 10 * math.log10(float(ref.max()) ** 2 / max(_global_mse(ref, out), 1e-30))
    assert psnr >= 40.0, psnr


def test_lambertian_untouched():
    # a white Lambertian: the bound (diffuse term + linear fallback) is never below what it reads
    tx = [Texel("lambert", {"normal": np.array([0.0, 0.0, 1.0]), "albedo": np.full(3, 0.8)})]
    x, ref = _samples(tx), _truth(tx)
    out = reconstruct_array(x, directions=DIRS, slice_index=SLICE_INDEX, slices=SLICES, method="model", bound=True)
    np.testing.assert_allclose(out, ref, atol=2e-3)


def test_bound_only_outside_the_measured_range():
    # bound_where="extrapolated" leaves the targets between the measured elevations (45°, 60°) alone
    texels = _provoking()
    x = _samples(texels)
    p = _prepared(bound_where="extrapolated")
    out, u = p.apply(x), p.extrapolation_bound(x)
    assert np.all(np.isinf(u[~EXTRAP]))
    assert np.all(np.isfinite(out)) and out.min() >= 0.0
    assert np.all(out <= u * (1 + 1e-5) + 1e-6)
    np.testing.assert_array_equal(out[~EXTRAP], _prepared(bound=False).apply(x)[~EXTRAP])
    with pytest.raises(BtfscanError, match="bound_where"):
        _prepared(bound_where="everywhere")


def test_fit_confirmed_only_by_the_lobe_tail_is_bounded():
    # a sharp GGX lobe (roughness 0.05) on a normal tilted by 34.5°: at the unmeasured targets near its
    # peak, the samples within the half-vector cone lie on the lobe's tail and agree with the fit; they
    # see almost none of the lobe there, so they do not exempt the fit from the bound
    tilt, az = math.radians(34.5), math.radians(30.0)
    normal = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
    tx = [Texel("ggx", {"normal": normal, "albedo": np.full(3, 0.2), "psi": 0.0, "alpha": (0.05, 0.05),
                        "ks": np.full(3, 0.3), "f0": 0.05})]
    x, ref = _samples(tx), _truth(tx)
    free = _prepared(bound=False).apply(x)
    # the fit is that sharp lobe: unbounded, it puts a highlight 10× above every sample
    assert float(ref.max()) > 5 * float(x.max()) and float(free[~MEASURED].max()) >= 0.9 * float(ref.max())
    p = _prepared(bound=True)
    out, u = p.apply(x), p.extrapolation_bound(x)
    assert np.all(np.isfinite(u[~MEASURED])) and np.all(np.isinf(u[MEASURED]))
    assert np.all(np.isfinite(out)) and out.min() >= 0.0
    assert np.all(out <= u * (1 + 1e-5) + 1e-6)
    assert float(out[~MEASURED].max()) < 0.9 * float(free[~MEASURED].max())
    np.testing.assert_array_equal(out[MEASURED], free[MEASURED])


def test_apply_into_a_reused_buffer():
    # a caller streaming blocks passes one buffer: filled in place (whatever it held), the same values
    # as a fresh output, bounded and unbounded; a buffer of another shape is refused, naming `out`
    texels = population(3, seed=6, kinds=("glint", "ggx", "retro"))
    x = _samples(texels).astype(np.float32)
    for bound in (True, False):
        p = _prepared(bound=bound)
        ref = p.apply(x)
        buf = np.full(ref.shape, np.nan, dtype=np.float32)
        got = p.apply(x, out=buf)
        assert got is buf
        np.testing.assert_array_equal(buf, ref)
        flat = np.full(ref.size + 7, -1.0, dtype=np.float32)  # a view into a larger buffer
        view = flat[:ref.size].reshape(ref.shape)
        assert p.apply(x, out=view) is view
        np.testing.assert_array_equal(view, ref)
        assert np.all(flat[ref.size:] == -1.0)
        strided = np.zeros(ref.shape[:-1] + (6,), dtype=np.float32)[..., ::2]  # not contiguous: copied in
        np.testing.assert_array_equal(p.apply(x, out=strided), ref)
    with pytest.raises(BtfscanError, match=r"^method 'model': out must have shape \(6561, 1, 9, 3\), got \(6561, 1, 8, 3\)$"):
        p.apply(x, out=np.empty((6561, 1, 8, 3), np.float32))
    from pathlib import Path

    assert "### `model-apply-out`" in (Path(__file__).resolve().parents[1] / "docs" / "errors.md").read_text(encoding="utf-8")

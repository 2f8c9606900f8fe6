"""The reflectance model's per-pair evaluation and the parameter maps' inverse."""

from __future__ import annotations

import math

import numpy as np
import pytest

from btfscan.geometry import btf_directions
from btfscan.reconstruct import (
    MAP_CHANNELS,
    N_PARAMS,
    evaluate_model,
    evaluate_model_pairs,
    maps_to_params,
    parameter_maps,
)


def _random_params(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = np.zeros((n, N_PARAMS))
    p[:, 0:2] = rng.uniform(-0.6, 0.6, (n, 2))
    p[:, 2] = rng.uniform(-math.pi / 2, math.pi / 2, n)
    p[:, 3:5] = np.log(rng.uniform(0.05, 1.0, (n, 2)))
    p[:, 5] = rng.uniform(0.02, 1.0, n)
    p[:, 6] = np.log(rng.uniform(0.02, 2.0, n))
    p[:, 7:] = rng.uniform(0.0, 0.6, (n, 9))
    p[rng.random(n) < 0.2, 10:13] = 0.0  # some texels without a lobe
    p[rng.random(n) < 0.2, 13:16] = 0.0  # some without the retro term
    return p


def test_pairs_are_the_diagonal_of_evaluate_model():
    dirs = btf_directions()[::41]  # 161 direction pairs
    p = _random_params(len(dirs))
    full = evaluate_model(dirs, p)
    pairs = evaluate_model_pairs(dirs, p)
    assert pairs.shape == (len(dirs), 3) and pairs.dtype == np.float32
    np.testing.assert_array_equal(pairs, full[np.arange(len(dirs)), np.arange(len(dirs))])
    assert (pairs >= 0).all() and pairs.max() > 0


def test_pairs_analytic_lambertian():
    # a white Lambertian texel with normal n reads max(l·n, 0) for any view
    p = np.zeros((3, N_PARAMS))
    p[:, 3:5] = math.log(0.3)
    p[:, 5] = 1.0
    p[:, 7:10] = 1.0
    p[1, 0] = 0.5  # tilted towards +x
    dirs = np.array([[60.0, 0.0, 10.0, 40.0], [60.0, 0.0, 30.0, 200.0], [95.0, 0.0, 0.0, 0.0]])
    n = np.array([0.5, 0.0, 1.0]) / math.hypot(0.5, 1.0)
    l60 = np.array([math.sin(math.radians(60)), 0.0, math.cos(math.radians(60))])
    expect = [0.5, float(l60 @ n), 0.0]
    np.testing.assert_allclose(evaluate_model_pairs(dirs, p), np.repeat(np.array(expect)[:, None], 3, 1), atol=1e-6)


def test_pairs_shape_errors():
    with pytest.raises(ValueError, match="direction pairs"):
        evaluate_model_pairs(np.zeros((3, 4)), np.zeros((2, N_PARAMS)))
    assert evaluate_model_pairs(np.zeros((0, 4)), np.zeros((0, N_PARAMS))).shape == (0, 3)


def test_maps_round_trip():
    h, w = 4, 5
    p = _random_params(h * w, seed=1)
    maps = parameter_maps(p, (h, w))
    assert {k: v.shape[2] for k, v in maps.items()} == MAP_CHANNELS
    back = maps_to_params(maps)
    assert back.shape == (h * w, N_PARAMS)
    # ψ is periodic in π: compare the lobe orientation modulo π
    dpsi = np.angle(np.exp(2j * (back[:, 2] - p[:, 2]))) / 2
    np.testing.assert_allclose(dpsi, 0.0, atol=1e-5)
    keep = np.r_[0:2, 3:16]
    np.testing.assert_allclose(back[:, keep], p[:, keep], rtol=1e-5, atol=1e-6)
    # maps -> params -> maps is the identity (float32 maps)
    again = parameter_maps(back, (h, w))
    for k in MAP_CHANNELS:
        np.testing.assert_allclose(again[k], maps[k], rtol=1e-6, atol=1e-5)
    # and the same appearance
    dirs = btf_directions()[::97]
    np.testing.assert_allclose(evaluate_model(dirs, back), evaluate_model(dirs, p), rtol=1e-4, atol=1e-5)


def test_maps_to_params_errors():
    maps = parameter_maps(_random_params(4), (2, 2))
    extra = dict(maps, fit_rms=np.zeros((2, 2, 1), np.float32))
    assert maps_to_params(extra).shape == (4, N_PARAMS)
    with pytest.raises(ValueError, match="missing roughness"):
        maps_to_params({k: v for k, v in maps.items() if k != "roughness"})
    with pytest.raises(ValueError, match="'albedo' has shape"):
        maps_to_params(dict(maps, albedo=np.zeros((2, 2, 2))))

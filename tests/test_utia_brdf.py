"""UTIA BRDF binary: round trips and the multilinear evaluator against analytic cases."""

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.io import UtiaBrdf, black_reference_brdf, read_utia_brdf, write_utia_brdf
from btfscan.io import UTIA_BRDF_BYTES as N_BYTES
from btfscan.io import UTIA_BRDF_SHAPE as SHAPE


def _random_table(seed=0):
    return np.random.default_rng(seed).random(SHAPE)


def test_binary_round_trip_and_layout(tmp_path):
    t = _random_table()
    p = write_utia_brdf(UtiaBrdf(t), tmp_path / "b.brdf")
    assert p.stat().st_size == N_BYTES
    assert np.array_equal(read_utia_brdf(p).table, t)
    # layout [plane][θi][φi][θv][φv], C order, little-endian float64
    raw = np.fromfile(p, dtype="<f8")
    idx = np.ravel_multi_index((2, 3, 17, 1, 40), SHAPE)
    assert raw[idx] == t[2, 3, 17, 1, 40]


def test_evaluator_hits_grid_values_exactly():
    t = _random_table(1)
    b = UtiaBrdf(t)
    rng = np.random.default_rng(2)
    a, bb, c, d = (rng.integers(0, n, 50) for n in (6, 48, 6, 48))
    got = b.evaluate(a * 15.0, bb * 7.5, c * 15.0, d * 7.5)
    assert np.allclose(got, np.moveaxis(t[:, a, bb, c, d], 0, -1))


def test_evaluator_is_multilinear_wraps_and_clamps():
    # a table that is an affine function of the grid indices in θ and a cosine-free ramp in φ:
    # multilinear interpolation reproduces functions linear in each coordinate exactly
    ti, pi, tv, pv = np.meshgrid(np.arange(6), np.arange(48), np.arange(6), np.arange(48), indexing="ij")
    f = 1.0 + 0.1 * ti + 0.01 * pi + 0.2 * tv + 0.003 * pv
    b = UtiaBrdf(np.stack([f, 2 * f, 3 * f]))
    v = b.evaluate(22.5, 10.0, 40.0, 100.0)  # inside the grid
    expect = 1.0 + 0.1 * 1.5 + 0.01 * (10 / 7.5) + 0.2 * (40 / 15) + 0.003 * (100 / 7.5)
    assert np.allclose(v, [expect, 2 * expect, 3 * expect])
    # θ beyond 75 is clamped to 75
    assert np.allclose(b.evaluate(80.0, 0, 0, 0), b.evaluate(75.0, 0, 0, 0))
    # azimuth wrap-around: between 352.5 and 360 = 0 the value blends index 47 and index 0
    w = b.evaluate(0.0, 356.25, 0.0, 0.0)[0]
    assert np.isclose(w, 0.5 * (f[0, 47, 0, 0] + f[0, 0, 0, 0]))
    assert np.allclose(b.evaluate(15, -7.5, 30, 725), b.evaluate(15, 352.5, 30, 5))


def test_black_reference_is_dark_and_reciprocal():
    b = black_reference_brdf()
    img = b.image_value(30.0, 0.0, 30.0, 180.0)  # specular configuration
    diffuse = b.image_value(30.0, 0.0, 30.0, 0.0)  # retro
    assert np.all(img > diffuse) and np.all(img < 0.2) and np.all(diffuse > 0.02)
    assert np.allclose(b.evaluate(15, 30, 60, 200), b.evaluate(60, 200, 15, 30))


def test_wrong_size_refused(tmp_path):
    p = tmp_path / "bad.brdf"
    np.zeros(10).tofile(p)
    with pytest.raises(BtfscanError, match="bytes"):
        read_utia_brdf(p)
    with pytest.raises(BtfscanError, match="shape"):
        UtiaBrdf(np.zeros((3, 6, 48, 6)))

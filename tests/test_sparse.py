"""Sparse slice sets (`btfscan sparse`)."""

from __future__ import annotations

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.geometry import btf_directions, rig_slices, utia81
from btfscan.io import open_imageset, write_imageset
from btfscan.simulate import btf_interpolation_map, choose_azimuths, direction_weights, sparse_slices


class PeakMaterial:
    """Analytic test material: Lambert + a narrow bump in camera azimuth at ``peak`` (degrees),
    with a texel-dependent tint; evaluate() follows the Material API."""

    name = "peak-test"

    def __init__(self, peak=37.0, second=200.0):
        self.peak, self.second = peak, second
        self.calls = []

    def evaluate(self, directions, *, size, pitch_mm=0.0747, origin_mm=(0.0, 0.0)):
        d = np.asarray(directions, np.float64)
        self.calls.append((len(d), size, pitch_mm))
        n = size
        c = np.arange(n)
        x = (c + 0.5 - n / 2) * pitch_mm
        tint = 0.5 + 0.4 * np.sin(x)[None, :, None] * np.ones((n, 1, 3))
        dist1 = np.abs((d[:, 3] - self.peak + 180) % 360 - 180)
        dist2 = np.abs((d[:, 3] - self.second + 180) % 360 - 180)
        v = np.cos(np.radians(d[:, 0])) * (1 + 3 * np.exp(-(dist1 / 2) ** 2) + 2 * np.exp(-(dist2 / 2) ** 2))
        return (v[:, None, None, None] * tint[None]).astype(np.float32)


def test_choose_azimuths_rules():
    rng = np.random.default_rng(0)
    for _ in range(50):
        b = rng.random(360)
        a = choose_azimuths(b)
        assert len(a) == 30 and len(np.unique(a)) == 30 and np.all(np.diff(a) > 0)
        grid = a[a % 15 == 0]
        assert len(grid) == 24
        off = np.setdiff1d(np.arange(360), np.arange(0, 360, 15))
        b1 = off[np.argmax(b[off])]
        assert b1 in a
        far = off[np.abs((off - b1 + 180) % 360 - 180) >= 10]
        b2 = far[np.argmax(b[far])]
        assert b2 in a


def test_choose_azimuths_avoids_duplicates_near_grid():
    b = np.zeros(360)
    b[16] = 2.0  # 15 is on the grid: the frames beside it are 14 and 17
    b[17] = 1.5  # too close for the second brightest (< 10° from 16)
    b[100] = 1.0
    a = choose_azimuths(b).tolist()
    assert 16 in a and 100 in a and 17 in a and 14 in a and 99 in a and 101 in a
    assert len(a) == 30


def test_sparse_from_material_exact(tmp_path):
    mat = PeakMaterial()
    out = sparse_slices(mat, tmp_path / "s.zarr", size=6, pitch_mm=0.2, progress=False, arm_offset=90.0)
    ds = open_imageset(out, kind="slices")
    assert ds.shape == (240, 6, 6, 3) and ds.sampling == "slices"
    assert [s.arm_offset for s in ds.slices] == [90.0] * 8
    assert np.bincount(ds.slice_index).tolist() == [30] * 8
    for k, spec in enumerate(ds.slices):
        d = ds.directions[ds.slice_index == k]
        pv = d[:, 3]
        assert len(np.unique(pv)) == 30
        assert {37.0, 36.0, 38.0, 200.0, 199.0, 201.0} <= set(pv.tolist())
        np.testing.assert_allclose(d[:, 1], spec.light_azimuth(pv))
        assert np.all(d[:, 0] == spec.theta_i) and np.all(d[:, 2] == spec.theta_v)
    np.testing.assert_array_equal(ds.images[...], mat.evaluate(ds.directions, size=6, pitch_mm=0.2))
    # the brightness scan ran on the coarse grid of the same area (here the patch itself is small)
    assert mat.calls[0][1] == 6


def test_direction_weights_exact_at_vertices_and_linear_in_disk():
    s = utia81()
    idx, w = direction_weights(s[:, 0], s[:, 1])
    np.testing.assert_array_equal(idx[np.arange(81), np.argmax(w, axis=1)], np.arange(81))
    np.testing.assert_allclose(w.max(axis=1), 1.0)
    rng = np.random.default_rng(1)
    th, ph = rng.uniform(0, 74, 500), rng.uniform(0, 360, 500)
    idx, w = direction_weights(th, ph)
    assert np.all(w >= 0) and np.allclose(w.sum(axis=1), 1.0)
    # barycentric weights reproduce affine functions of the disk coordinates (θ/90)(cos φ, sin φ)
    def affine(t, p):
        r = np.asarray(t) / 90.0
        return 0.3 + 1.7 * r * np.cos(np.radians(p)) - 0.6 * r * np.sin(np.radians(p))

    f = affine(s[:, 0], s[:, 1])
    np.testing.assert_allclose((w * f[idx]).sum(axis=1), affine(th, ph), atol=1e-12)


def test_btf_interpolation_map_rows_and_separable():
    d = np.array([[30.0, 10.0, 65.0, 200.0], [15.0, 60.0, 30.0, 30.0], [0.0, 0.0, 75.0, 345.0]])
    m = btf_interpolation_map(d)
    assert m.shape == (3, 6561) and np.all(np.diff(m.indptr) <= 9)
    np.testing.assert_allclose(np.asarray(m.sum(axis=1)).ravel(), 1.0)
    # an image exactly at a UTIA pair is taken as is
    t = btf_directions()
    k = int(np.nonzero((t[:, 0] == 15) & (t[:, 1] == 60) & (t[:, 2] == 30) & (t[:, 3] == 30))[0][0])
    assert m[1, k] == pytest.approx(1.0)
    # product of a light-only and a view-only affine function is reproduced
    def g(th, ph):
        r = th / 90.0
        return 1.0 + r * np.cos(np.radians(ph)) + 0.5 * r * np.sin(np.radians(ph))

    f = g(t[:, 0], t[:, 1]) * g(t[:, 2], t[:, 3])
    np.testing.assert_allclose(m @ f, g(d[:, 0], d[:, 1]) * g(d[:, 2], d[:, 3]), atol=1e-12)


def test_sparse_from_btf_store(tmp_path):
    t = btf_directions()
    r = np.arange(10)[:, None, None] * 0.05 + np.arange(12)[None, :, None] * 0.01 + np.array([0.1, 0.2, 0.3])
    # affine in the disk coordinates of light and of view: reproduced exactly by the barycentric map
    def g(th, ph):
        rr = th / 90.0
        return 1.0 + 0.8 * rr * np.cos(np.radians(ph))

    f = g(t[:, 0], t[:, 1]) * g(t[:, 2], t[:, 3])
    dense = (f[:, None, None, None] * r[None]).astype(np.float32)
    src = write_imageset(tmp_path / "ref.zarr", dense, t, kind="btf", sampling="utia81", pixel_pitch_mm=0.05,
                         dtype="float32")
    out = sparse_slices(src, tmp_path / "s.zarr", size=8, progress=False)
    ds = open_imageset(out, kind="slices")
    assert ds.shape == (240, 8, 8, 3) and ds.pixel_pitch_mm == 0.05
    d = ds.directions
    want = (g(d[:, 0], d[:, 1]) * g(d[:, 2], d[:, 3]))[:, None, None, None] * r[None, 1:9, 2:10]
    np.testing.assert_allclose(ds.images[...], want, rtol=1e-5)


def test_sparse_from_material_name(tmp_path):
    out = sparse_slices("lambert-white", tmp_path / "s.zarr", size=4, progress=False)
    ds = open_imageset(out, kind="slices")
    np.testing.assert_allclose(ds.images[...], np.cos(np.radians(ds.directions[:, 0]))[:, None, None, None]
                               * np.ones((1, 4, 4, 3)), rtol=1e-5)


def test_sparse_bad_inputs(tmp_path, capsys, run_cli):
    assert run_cli(["sparse", "no-such-material", "--out", str(tmp_path / "s.zarr"), "--size", "4"]) == 1
    assert "unknown material" in capsys.readouterr().err
    bad = write_imageset(tmp_path / "s0.zarr", np.ones((2, 4, 4, 3), np.float32), np.zeros((2, 4)), kind="slices",
                         sampling="slices", slice_index=[0, 1], slices=rig_slices()[:2])
    with pytest.raises(BtfscanError, match="expected a 'btf' image set"):
        sparse_slices(bad, tmp_path / "s.zarr", progress=False)
    custom = write_imageset(tmp_path / "c.zarr", np.ones((2, 4, 4, 3), np.float32), np.zeros((2, 4)), kind="btf",
                            sampling="custom")
    assert run_cli(["sparse", str(custom), "--out", str(tmp_path / "s.zarr")]) == 1
    assert "UTIA 81×81" in capsys.readouterr().err
    assert run_cli(["sparse", str(tmp_path / "missing.zarr"), "--out", str(tmp_path / "s.zarr")]) == 1
    assert not (tmp_path / "s.zarr").exists()


def test_sparse_supersample_averages_texel_areas(tmp_path):
    from btfscan.materials import get_material

    mat = get_material("fabric38")
    ds = open_imageset(sparse_slices(mat, tmp_path / "s.zarr", size=4, pitch_mm=0.2, supersample=2, progress=False),
                       kind="slices")
    np.testing.assert_allclose(ds.images[...], mat.evaluate(ds.directions, size=4, pitch_mm=0.2, supersample=2),
                               rtol=1e-6)
    btf = write_imageset(tmp_path / "b.zarr", np.zeros((6561, 2, 2, 3), np.float32), btf_directions(), kind="btf",
                         sampling="utia81")
    with pytest.raises(BtfscanError, match="material sources only"):
        sparse_slices(btf, tmp_path / "t.zarr", supersample=2, progress=False)
    with pytest.raises(BtfscanError, match="supersample"):
        sparse_slices(mat, tmp_path / "u.zarr", size=4, supersample=0, progress=False)

"""Seamless tiles (paper §IV-C): period finding, seams, the tiled store, the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from btfscan import BtfscanError
from btfscan.io import open_imageset, write_imageset
from btfscan.tile import (
    feature_stack,
    find_period,
    find_tile,
    match_origin,
    seam_energy,
    shift_difference,
    tile_btf,
)

PERIOD = (9, 13)  # rows, columns of the synthetic texture


def _pattern(rng: np.random.Generator, period: tuple[int, int]) -> np.ndarray:
    """A smooth random pattern of one period (wrap-around filtered), positive, (h, w, 3)."""
    p = rng.random((*period, 3))
    p = ndimage.gaussian_filter(p, sigma=(1.0, 1.0, 0), mode="wrap")
    return 0.2 + p


def _periodic_btf(tmp_path, *, n: int = 24, size=(60, 70), noise: float = 0.0, seed: int = 0):
    """A BTF whose images are one periodic pattern times direction-dependent RGB gains."""
    rng = np.random.default_rng(seed)
    pat = _pattern(rng, PERIOD)
    reps = (-(-size[0] // PERIOD[0]), -(-size[1] // PERIOD[1]), 1)
    tex = np.tile(pat, reps)[: size[0], : size[1]]
    gains = 0.05 + rng.random((n, 1, 1, 3)) * 2
    imgs = (tex[None] * gains).astype(np.float32)
    if noise:
        imgs += noise * rng.standard_normal(imgs.shape).astype(np.float32)
    dirs = np.column_stack([rng.uniform(0, 75, n), rng.uniform(0, 360, n), rng.uniform(0, 75, n),
                            rng.uniform(0, 360, n)])
    path = write_imageset(tmp_path / "periodic.zarr", imgs, dirs, kind="btf", sampling="custom",
                          dtype="float32", pixel_pitch_mm=0.1)
    return path, imgs, tex


# --- period --------------------------------------------------------------------------------------------------
def test_finds_the_known_period_of_a_periodic_btf(tmp_path):
    path, imgs, _ = _periodic_btf(tmp_path, noise=0.002)
    out = tile_btf(path, tmp_path / "tile.zarr", progress=False)
    info = open_imageset(out).attrs["tile"]
    assert info["size"] == list(PERIOD)
    assert info["period_texels"] == pytest.approx(list(PERIOD), abs=0.1)
    assert info["period_mm"] == pytest.approx([0.9, 1.3], abs=0.01)


@pytest.mark.parametrize("period", [7.25, 11.5, 16.064])
def test_fractional_period_of_a_smooth_texture(period):
    # a band-limited texture sampled at a non-integer period (like a material period in texels)
    x = np.arange(96)
    rng = np.random.default_rng(3)
    tex = sum(a * np.cos(2 * np.pi * k * x / period + ph)
              for k, a, ph in zip((1, 2, 3), rng.random(3) + 0.2, rng.uniform(0, 6, 3)))
    f = np.broadcast_to(tex[None, None, :], (2, 20, 96)) + 0.0
    assert find_period(f, axis=1) == pytest.approx(period, abs=0.1)
    assert find_period(np.swapaxes(f, 1, 2), axis=0) == pytest.approx(period, abs=0.1)


def test_noise_has_no_period_and_a_multiple_does_not_win():
    rng = np.random.default_rng(0)
    assert find_period(rng.random((3, 50, 50)), axis=1) is None
    f = np.tile(rng.random((2, 8, 6)), (1, 4, 8))  # exact period 6 columns: 12, 18, ... are as good
    assert find_period(f, axis=1) == 6.0
    d = shift_difference(f, axis=1, max_shift=20)
    assert d.shape == (21,) and d[6] == d[12] == 0 and 0.5 < d[3] < 1.5


def test_features_drop_direction_gains():
    rng = np.random.default_rng(1)
    pat = _pattern(rng, (12, 12))
    gains = rng.random((30, 1, 1, 1)) + 0.1
    f1 = feature_stack(pat[None], components=3)
    f30 = feature_stack(pat[None] * gains, components=3, chunk=7)
    assert f30.shape == (12, 12, 12)
    np.testing.assert_allclose(f30[:3], f1[:3], rtol=1e-5)
    assert np.abs(f30[3:]).max() < 1e-4 * np.abs(f30[:3]).max()  # no deviation from the mean image


# --- the tile ------------------------------------------------------------------------------------------------
def test_tile_of_a_periodic_texture_wraps_exactly(tmp_path):
    path, imgs, tex = _periodic_btf(tmp_path)
    out = tile_btf(path, tmp_path / "tile.zarr", progress=False)
    t = open_imageset(out)
    info = t.attrs["tile"]
    (r0, c0), (h, w) = info["origin"], info["size"]
    tiles = np.asarray(t.images[...], np.float32)
    # the tile repeated reproduces the whole source image, every image
    reps = np.tile(tiles, (1, 60 // h + 2, 70 // w + 2, 1))
    H, W = imgs.shape[1:3]
    np.testing.assert_array_equal(np.roll(reps, (r0, c0), axis=(1, 2))[:, :H, :W], imgs)
    e = info["seam_energy"]["after"]
    assert e["wrap_x"] > 0 and 0.3 < e["ratio"] < 3  # wraps like the interior (a random texture's steps)
    assert info["seam_energy"]["after"] == info["seam_energy"]["before"]


def test_tiled_store_keeps_format_directions_and_pitch(tmp_path):
    path, imgs, _ = _periodic_btf(tmp_path, n=10)
    src = open_imageset(path)
    out = tile_btf(path, tmp_path / "t.zarr", size=(12, 20), method="blend", progress=False)
    t = open_imageset(out, kind="btf")
    assert t.shape == (10, 12, 20, 3) and t.images.dtype == src.images.dtype
    np.testing.assert_array_equal(t.directions, src.directions)
    assert t.pixel_pitch_mm == src.pixel_pitch_mm and t.sampling == "custom"
    info = t.attrs["tile"]
    assert info["size"] == [12, 20] and info["period_texels"] == [None, None]
    assert info["seam_method"] == "blend" and set(info["seam_energy"]) == {"before", "after"}
    assert t.provenance["tiled_from"] == str(path)
    with pytest.raises(BtfscanError, match="exists"):
        tile_btf(path, tmp_path / "t.zarr", progress=False)
    tile_btf(path, tmp_path / "t.zarr", size=8, progress=False, overwrite=True)
    assert open_imageset(tmp_path / "t.zarr").shape == (10, 8, 8, 3)


def test_blend_weights_are_a_partition_of_unity_and_seam_reads_the_source():
    rng = np.random.default_rng(2)
    f = rng.random((3, 40, 40))
    blend = find_tile(f, size=15, method="blend", overlap=5)
    total = sum(wgt for _, _, wgt in blend.terms)
    np.testing.assert_allclose(total, 1.0, atol=1e-6)
    assert len(blend.terms) == 4
    seam = find_tile(f, size=15, overlap=5)
    (rows, cols, wgt), = seam.terms
    assert rows.shape == cols.shape == (15, 15) and np.all(wgt == 1)
    r0, c0 = seam.origin
    # every texel comes from its own place or one tile further on (right, down or both)
    dr, dc = rows - r0 - np.arange(15)[:, None], cols - c0 - np.arange(15)[None, :]
    assert set(np.unique(dr)) <= {0, 15} and set(np.unique(dc)) <= {0, 15}
    assert seam.seam_cost["after"] <= seam.seam_cost["before"]


def test_errors(tmp_path):
    path, _, _ = _periodic_btf(tmp_path, n=4, size=(30, 30))
    with pytest.raises(BtfscanError, match="cannot hold a 28×28 tile"):
        tile_btf(path, tmp_path / "a.zarr", size=28, progress=False)
    with pytest.raises(BtfscanError, match="method"):
        find_tile(np.zeros((1, 30, 30)), size=8, method="quilt")
    with pytest.raises(BtfscanError, match="overlap"):
        find_tile(np.zeros((1, 30, 30)), size=8, overlap=8)
    with pytest.raises(BtfscanError, match="at least 2×2"):
        find_tile(np.zeros((1, 30, 30)), size=1)
    with pytest.raises(BtfscanError, match="no such image set"):
        tile_btf(tmp_path / "missing.zarr", tmp_path / "b.zarr", progress=False)
    with pytest.raises(BtfscanError, match=r"\(N, H, W, 3\)"):
        feature_stack(np.zeros((4, 5, 5)))


def test_forced_origin_and_matching_another_sets_tile(tmp_path):
    path, imgs, _ = _periodic_btf(tmp_path, n=8)
    out = tile_btf(path, tmp_path / "o.zarr", origin=(5, 7), progress=False)
    info = open_imageset(out).attrs["tile"]
    assert info["origin"] == [5, 7] and info["size"] == list(PERIOD)
    np.testing.assert_array_equal(open_imageset(out).images[...], imgs[:, 5:14, 7:20])
    with pytest.raises(BtfscanError, match="origin"):
        tile_btf(path, tmp_path / "p.zarr", origin=(55, 0), progress=False)
    # a second set of the same texture, shifted and differently lit: its tile is found at the same phase
    rng = np.random.default_rng(9)
    tex2 = np.roll(imgs[0], (3, -4), axis=(0, 1)) * np.float32([0.5, 0.7, 0.9]) + 0.1
    f1 = feature_stack(imgs)[:3, 5:14, 7:20]
    f2 = feature_stack(tex2[None] * (1 + 0.01 * rng.standard_normal((1, 60, 70, 3))))[:3]
    r, c = match_origin(f2, f1, margin=(4, 4))
    assert (r - 8) % 9 == 0 and (c - 3) % 13 == 0


# --- a reference material ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fabric38(tmp_path_factory):
    from btfscan.materials import write_reference

    return write_reference("fabric38", tmp_path_factory.mktemp("f38") / "ref.zarr", size=40, progress=False)


def test_reference_material_period_and_seams(fabric38, tmp_path):
    from btfscan.materials import DEFAULT_PITCH_MM, get_material

    true = get_material("fabric38").period_mm[0] / DEFAULT_PITCH_MM  # 16.06 texels
    info = open_imageset(tile_btf(fabric38, tmp_path / "auto.zarr", progress=False)).attrs["tile"]
    assert info["size"] == [16, 16]
    assert info["period_texels"] == pytest.approx([true, true], abs=0.15)
    assert info["seam_energy"]["after"]["ratio"] < 1.5
    # an off-period size: the plain cut shows seams, the optimal seams and the blend lower them
    for method in ("seam", "blend"):
        e = open_imageset(tile_btf(fabric38, tmp_path / f"{method}.zarr", size=24, method=method,
                                   progress=False)).attrs["tile"]["seam_energy"]
        assert e["before"]["ratio"] > 2.0
        assert e["after"]["ratio"] < 0.5 * e["before"]["ratio"]
        assert e["after"]["wrap_x"] < e["before"]["wrap_x"] and e["after"]["wrap_y"] < e["before"]["wrap_y"]


def test_seam_energy_reference_values():
    ramp = np.broadcast_to(np.arange(10.0)[None, :, None], (10, 10, 3))
    e = seam_energy(ramp)
    assert e["wrap_x"] == 81.0 and e["inside_x"] == 1.0 and e["ratio_x"] == 81.0
    assert e["wrap_y"] == 0.0 and e["inside_y"] == 0.0
    assert e["ratio"] == pytest.approx(81.0)


# --- CLI -----------------------------------------------------------------------------------------------------
def test_cli(tmp_path, capsys, run_cli):
    main = run_cli
    path, _, _ = _periodic_btf(tmp_path, n=6)
    out = tmp_path / "cli.zarr"
    assert main(["tile", str(path), "--out", str(out), "--quiet"]) == 0
    cap = capsys.readouterr()
    assert cap.out.strip() == str(out) and cap.err == ""
    assert main(["tile", str(path), "--out", str(out)]) != 0  # exists, no --force
    assert "--force" in capsys.readouterr().err
    assert main(["tile", str(path), "--out", str(out), "--force", "--size", "10x12"]) == 0
    cap = capsys.readouterr()
    assert "seam energy" in cap.err and cap.out.strip() == str(out)
    assert open_imageset(out).shape[1:3] == (10, 12)
    assert main(["tile", str(path), "--out", str(out), "--size", "1"]) == 2
    assert "--size" in capsys.readouterr().err
    assert main(["tile", str(path), "--out", str(tmp_path / "o.zarr"), "--overlap", "0"]) == 2
    assert "--overlap" in capsys.readouterr().err

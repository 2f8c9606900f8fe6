"""UTIA BTF database layout: export/import round trips (PNG within 8-bit, EXR within float16) and errors."""

from __future__ import annotations

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.evaluate import srgb_encode
from btfscan.geometry import btf_directions
from btfscan.io import export_utia, import_utia, open_imageset, utia_names, write_imageset


def _images(n, h=5, w=4, seed=0, hi=1.0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.0, hi, size=(n, h, w, 3)).astype(np.float32)


def test_utia_names():
    d = btf_directions()
    names = utia_names(d)
    assert names[0] == ("tv000_pv000", "tl000_pl000_tv000_pv000")
    assert names[81 * 3 + 80] == ("tv015_pv120", "tl075_pl345_tv015_pv120")
    assert len(set(names)) == 6561 and len({f for f, _ in names}) == 81
    with pytest.raises(BtfscanError, match="whole degrees"):
        utia_names(np.array([[30.0, 7.5, 30.0, 0.0]]))


def test_full_utia_folder_roundtrip_png(tmp_path):
    d = btf_directions()
    imgs = _images(6561, 3, 2)
    src = write_imageset(tmp_path / "a.zarr", imgs, d, kind="btf", sampling="utia81", dtype="float32",
                         pixel_pitch_mm=0.0747)
    out = export_utia(src, tmp_path / "utia", format="png", progress=False)
    assert (out / "tv075_pv345" / "tl030_pl330_tv075_pv345.png").exists()
    assert len(list(out.glob("*/*.png"))) == 6561 and len([p for p in out.iterdir() if p.is_dir()]) == 81
    back = open_imageset(import_utia(out, tmp_path / "b.zarr", dtype="float32", progress=False))
    assert back.sampling == "utia81" and back.kind == "btf" and back.pixel_pitch_mm == pytest.approx(0.0747)
    np.testing.assert_array_equal(back.directions, d)
    err = np.abs(srgb_encode(back.images[...]) - srgb_encode(imgs))
    assert err.max() <= 0.5 / 255 + 1e-6 and err.mean() > 1e-4  # quantised, but within half a step


def test_exr_roundtrip_within_float16(tmp_path):
    d = btf_directions()[5::40]
    imgs = _images(len(d), 6, 5, hi=40.0)  # HDR values survive EXR
    imgs[0, 0, 0] = [1e-5, 0.0, 65000.0]
    src = write_imageset(tmp_path / "a.zarr", imgs, d, kind="btf", sampling="custom", dtype="float32")
    out = export_utia(src, tmp_path / "utia", format="exr", progress=False)
    back = open_imageset(import_utia(out, tmp_path / "b.zarr", dtype="float32", progress=False))
    order = [back.index_of(*row) for row in d]
    np.testing.assert_array_equal(back.images[...][order], imgs.astype(np.float16).astype(np.float32))


@pytest.mark.parametrize("exposure", [1.0, 2.5])
def test_png_roundtrip_within_8bit(tmp_path, exposure):
    # A custom subset of directions, in a scrambled order: import orders them by view, then light.
    d = btf_directions()[::97][::-1]
    imgs = _images(len(d), hi=1.0 / exposure)  # no clipping at this exposure
    src = write_imageset(tmp_path / "a.zarr", imgs, d, kind="btf", sampling="custom", dtype="float32")
    out = export_utia(src, tmp_path / "utia", format="png", exposure=exposure, progress=False)
    back = open_imageset(import_utia(out, tmp_path / "b.zarr", dtype="float32", progress=False))
    assert back.sampling == "custom" and back.n_images == len(d)
    for n in range(len(d)):
        j = back.index_of(*d[n])
        got = srgb_encode(back.image(j), exposure=exposure)
        want = srgb_encode(imgs[n], exposure=exposure)
        assert np.max(np.abs(got - want)) <= 0.5 / 255 + 1e-6  # 8-bit quantisation of the sRGB values
    # Importing with another exposure scales the linear values.
    half = open_imageset(import_utia(out, tmp_path / "c.zarr", exposure=2 * exposure, dtype="float32", progress=False))
    np.testing.assert_allclose(half.images[...], back.images[...] / 2, rtol=1e-6, atol=1e-7)


def test_png_clips_and_errors(tmp_path):
    d = btf_directions()[:3]
    imgs = np.full((3, 2, 2, 3), 5.0, np.float32)
    src = write_imageset(tmp_path / "a.zarr", imgs, d, kind="btf", sampling="custom")
    out = export_utia(src, tmp_path / "utia", format="png", progress=False)
    back = open_imageset(import_utia(out, tmp_path / "b.zarr", progress=False))
    np.testing.assert_allclose(back.images[...].astype(np.float32), 1.0, atol=1e-3)  # clipped to white
    with pytest.raises(BtfscanError, match="exists"):
        export_utia(src, out, format="png", progress=False)
    export_utia(src, out, format="exr", overwrite=True, progress=False)
    assert not list(out.glob("*/*.png")) and len(list(out.glob("*/*.exr"))) == 3
    with pytest.raises(BtfscanError, match="format must be"):
        export_utia(src, tmp_path / "x", format="bmp", progress=False)
    bad = write_imageset(tmp_path / "c.zarr", imgs, d + 0.5, kind="btf", sampling="custom")
    with pytest.raises(BtfscanError, match="whole degrees"):
        export_utia(bad, tmp_path / "y", format="png", progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(BtfscanError, match="no files named"):
        import_utia(tmp_path / "empty", tmp_path / "e.zarr", progress=False)
    (out / "tv015_pv000").mkdir()
    f = next(out.glob("tv000_pv000/*.exr"))
    f.rename(out / "tv015_pv000" / f.name)
    with pytest.raises(BtfscanError, match="differs from its folder"):
        import_utia(out, tmp_path / "f.zarr", progress=False)


def test_cli_export_import(tmp_path, run_cli):
    d = btf_directions()[:10]
    imgs = _images(10)
    src = write_imageset(tmp_path / "a.zarr", imgs, d, kind="btf", sampling="custom")
    assert run_cli(["export", str(src), "--format", "utia-exr", "--out", str(tmp_path / "u")]) == 0
    assert run_cli(["import", str(tmp_path / "u"), "--out", str(tmp_path / "b.zarr")]) == 0
    np.testing.assert_allclose(open_imageset(tmp_path / "b.zarr").images[...], open_imageset(src).images[...])
    assert run_cli(["import", str(tmp_path / "nope"), "--out", str(tmp_path / "c.zarr")]) == 1
    assert run_cli(["export", str(tmp_path / "nope.zarr"), "--format", "utia-png", "--out", str(tmp_path / "v")]) == 1

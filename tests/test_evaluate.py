"""Evaluation: PSNR/SSIM against analytic values and skimage, breakdowns, errors, the contact sheet."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from skimage.metrics import structural_similarity

from btfscan import BtfscanError
from btfscan.evaluate import (
    PSNR_CAP_DB,
    elevation_group,
    evaluate,
    image_errors,
    psnr_from_mse,
    srgb_decode,
    srgb_encode,
)
from btfscan.geometry import btf_directions
from btfscan.io import open_imageset

DIRS = btf_directions()


@pytest.fixture(scope="module")
def ref_images():
    rng = np.random.default_rng(1)
    # Smooth-ish random images in linear values well inside (0, 1): no clipping at exposure 1.
    base = rng.uniform(0.05, 0.7, size=(6561, 1, 1, 3)).astype(np.float32)
    tex = rng.uniform(0.8, 1.2, size=(1, 8, 8, 3)).astype(np.float32)
    return base * tex


def test_srgb_roundtrip_and_known_values():
    x = np.linspace(0, 1, 1001, dtype=np.float32)
    np.testing.assert_allclose(srgb_decode(srgb_encode(x)), x, atol=2e-6)
    # Exactly the IEC 61966-2-1 formula at a few points.
    assert srgb_encode(0.5)[()] == pytest.approx(1.055 * 0.5 ** (1 / 2.4) - 0.055, rel=1e-6)
    assert srgb_encode(0.001)[()] == pytest.approx(0.01292, rel=1e-5)
    assert srgb_encode(0.25, exposure=8.0)[()] == 1.0  # clipped


@pytest.mark.parametrize("exposure", [1.0, 3.0])
def test_batched_ssim_equals_skimage(exposure):
    from skimage import data

    ast = data.astronaut().astype(np.float32) / 255.0  # 512×512×3
    rng = np.random.default_rng(5)
    a = np.stack([srgb_decode(ast[0:40, 100:137]), srgb_decode(ast[200:240, 300:337]), rng.random((40, 37, 3), np.float32)])
    b = np.clip(a + rng.normal(0, 0.05, a.shape).astype(np.float32), 0, None) * np.float32(0.9)
    m_s, m_l, s = image_errors(a, b, exposure=exposure)
    for i in range(3):
        x = srgb_encode(a[i], exposure=exposure).astype(np.float64)
        y = srgb_encode(b[i], exposure=exposure).astype(np.float64)
        assert s[i] == pytest.approx(structural_similarity(x, y, channel_axis=-1, data_range=1), abs=1e-6)
        assert m_s[i] == pytest.approx(np.mean((x - y) ** 2), rel=1e-5)
        assert m_l[i] == pytest.approx(np.mean((a[i].astype(np.float64) - b[i]) ** 2), rel=1e-5)
    assert 0 < s.min() < 0.99  # the case is not trivial


@pytest.mark.parametrize("exposure", [1.0, 0.7])
def test_float16_lookup_path_equals_float32_path(exposure):
    rng = np.random.default_rng(3)
    a = rng.uniform(-0.1, 1.5, (4, 9, 10, 3)).astype(np.float16)
    b = (a.astype(np.float32) * rng.uniform(0.8, 1.2, a.shape)).astype(np.float16)
    r16 = image_errors(a, b, exposure=exposure)
    r32 = image_errors(a.astype(np.float32), b.astype(np.float32), exposure=exposure)
    for u, v in zip(r16, r32):
        np.testing.assert_allclose(u, v, rtol=1e-9, atol=1e-12)


def test_ssim_small_images_use_smaller_window():
    a = np.random.default_rng(0).random((2, 5, 6, 3), np.float32)
    _, _, s = image_errors(a, a * np.float32(0.8))
    x = srgb_encode(a[0]).astype(np.float64)
    y = srgb_encode(a[0] * np.float32(0.8)).astype(np.float64)
    assert s[0] == pytest.approx(structural_similarity(x, y, channel_axis=-1, data_range=1, win_size=5), abs=1e-6)


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_identical_sets(tmp_path, ref_images, dtype, write_btf):
    p = write_btf(tmp_path / "a.zarr", ref_images, dtype=dtype)
    res = evaluate(p, p, progress=False)
    assert res["psnr_db"] == PSNR_CAP_DB and res["psnr_global_db"] == PSNR_CAP_DB
    assert res["psnr_linear_db"] == PSNR_CAP_DB
    assert res["ssim"] == pytest.approx(1.0, abs=1e-12)


def test_known_noise_level(tmp_path, ref_images, write_btf):
    # ±δ checkerboard in sRGB values (no clipping): per-image sRGB MSE = δ², PSNR = -20 log10 δ.
    delta = 0.02
    s_ref = srgb_encode(ref_images)
    sign = np.where((np.indices((8, 8)).sum(0) % 2)[None, :, :, None] == 0, 1.0, -1.0).astype(np.float32)
    s_test = s_ref + np.float32(delta) * sign
    assert s_test.min() > 0 and s_test.max() < 1
    pa = write_btf(tmp_path / "a.zarr", ref_images)
    pb = write_btf(tmp_path / "b.zarr", srgb_decode(s_test))
    res = evaluate(pa, pb, progress=False)
    assert res["psnr_db"] == pytest.approx(-20 * math.log10(delta), abs=0.01)
    assert res["psnr_global_db"] == pytest.approx(-20 * math.log10(delta), abs=0.01)
    # Linear offset: a constant +ε on every value gives linear PSNR = -20 log10 ε exactly.
    eps = 0.01
    pc = write_btf(tmp_path / "c.zarr", ref_images + np.float32(eps))
    res = evaluate(pa, pc, progress=False)
    assert res["psnr_linear_db"] == pytest.approx(40.0, abs=1e-3)
    assert res["psnr_linear_global_db"] == pytest.approx(40.0, abs=1e-3)
    assert res["ssim"] < 1.0


def test_breakdowns_add_up_and_worst_named(tmp_path, ref_images, write_btf):
    rng = np.random.default_rng(2)
    test = ref_images * rng.uniform(0.9, 1.1, size=(6561, 1, 1, 1)).astype(np.float32)
    bad = 4321
    test[bad] = 0.0  # by far the worst image
    pa, pb = write_btf(tmp_path / "a.zarr", ref_images), write_btf(tmp_path / "b.zarr", test)
    res = evaluate(pa, pb, progress=False, worst=5, chunk_mb=0.2)  # tiny chunks: many streamed runs
    n = 6561
    rows = res["by_elevation"]
    assert len(rows) == 36 and sum(r["n_images"] for r in rows) == n
    for key in ("mse_srgb_sum", "mse_linear_sum", "ssim_sum"):
        assert sum(r[key] for r in rows) == pytest.approx(res[key], rel=1e-9)
        assert sum(g[key] for g in res["by_group"].values()) == pytest.approx(res[key], rel=1e-9)
    assert res["psnr_global_db"] == pytest.approx(float(psnr_from_mse(res["mse_srgb_sum"] / n)), abs=1e-9)
    assert res["ssim"] == pytest.approx(res["ssim_sum"] / n, rel=1e-12)
    # Mean of per-image PSNR over groups, weighted by counts, is the top-level mean.
    g = res["by_group"]
    assert sum(v["psnr_db"] * v["n_images"] for v in g.values()) / n == pytest.approx(res["psnr_db"], rel=1e-9)
    assert [g[k]["n_images"] for k in ("measured", "interpolated", "extrapolated")] == [144, 2356, 4061]
    w = res["worst"]
    assert len(w) == 5 and w[0]["index"] == bad
    assert [w[0][k] for k in ("theta_i", "phi_i", "theta_v", "phi_v")] == DIRS[bad].tolist()
    assert all(w[i]["psnr_db"] <= w[i + 1]["psnr_db"] for i in range(4))
    # Streaming in different chunk sizes gives the same numbers.
    res2 = evaluate(pa, pb, progress=False, worst=5)
    assert res2["psnr_db"] == pytest.approx(res["psnr_db"], rel=1e-12)
    assert res2["ssim"] == pytest.approx(res["ssim"], rel=1e-12)


def test_elevation_groups():
    ti = np.array([30.0, 65.0, 45.0, 60.0, 30.0, 0.0, 75.0, 65.0])
    tv = np.array([65.0, 65.0, 30.0, 45.0, 15.0, 45.0, 30.0, 70.0])
    assert elevation_group(ti, tv).tolist() == [0, 0, 1, 1, 2, 2, 2, 2]


def test_mismatches_are_errors(tmp_path, ref_images, write_btf):
    pa = write_btf(tmp_path / "a.zarr", ref_images, pixel_pitch_mm=0.1)
    d2 = DIRS.copy()
    d2[100, 1] += 5.0
    pb = write_btf(tmp_path / "b.zarr", ref_images, d2, sampling="custom", pixel_pitch_mm=0.1)
    with pytest.raises(BtfscanError, match="directions differ.*image 100"):
        evaluate(pa, pb, progress=False)
    pc = write_btf(tmp_path / "c.zarr", ref_images[:, :7], pixel_pitch_mm=0.1)
    with pytest.raises(BtfscanError, match="texel grid 7×8"):
        evaluate(pa, pc, progress=False)
    pd = write_btf(tmp_path / "d.zarr", ref_images, pixel_pitch_mm=0.2)
    with pytest.raises(BtfscanError, match="pixel pitch"):
        evaluate(pa, pd, progress=False)
    pe = write_btf(tmp_path / "e.zarr", ref_images[:81], DIRS[:81])
    with pytest.raises(BtfscanError, match="81 images"):
        evaluate(pa, pe, progress=False)
    with pytest.raises(BtfscanError, match="no such image set"):
        evaluate(pa, tmp_path / "missing.zarr", progress=False)


def test_cli_json_png_and_errors(tmp_path, ref_images, capsys, write_btf, run_cli):
    pa = write_btf(tmp_path / "a.zarr", ref_images)
    pb = write_btf(tmp_path / "b.zarr", ref_images * np.float32(0.8))
    js, png = tmp_path / "r.json", tmp_path / "r.png"
    rc = run_cli(["evaluate", str(pa), str(pb), "--json", str(js), "--png", str(png), "--exposure", "1.5", "--worst", "3"])
    assert rc == 0
    outs = capsys.readouterr().out
    assert "by elevation" in outs and "worst images" in outs
    res = json.loads(js.read_text())
    for key in ("psnr_db", "ssim", "psnr_linear_db", "psnr_global_db", "by_elevation", "by_group", "worst"):
        assert key in res
    assert res["exposure"] == 1.5 and len(res["worst"]) == 3
    assert 0 < res["ssim"] < 1 and 10 < res["psnr_db"] < 60
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
    from btfscan.evaluate import save_comparison_png

    png2 = save_comparison_png(pa, pb, tmp_path / "s.png", indices=[0, 1])
    sheet = cv2.imread(str(png2))
    assert sheet is not None and sheet.shape[0] < img.shape[0]  # two rows instead of four + three worst
    pc = write_btf(tmp_path / "c.zarr", ref_images[:, :, :7])
    assert run_cli(["evaluate", str(pa), str(pc)]) == 1  # bad input data
    assert run_cli(["evaluate", str(pa), str(tmp_path / "nope.zarr")]) == 1


def test_streaming_reads_bounded_runs(tmp_path, ref_images, write_btf):
    """Images are read in runs of whole store chunks within the memory budget, never all at once."""
    from btfscan.evaluate import image_metrics

    class Recording:
        def __init__(self, ds):
            self._ds, self.reads = ds, []

        def __getattr__(self, name):
            return getattr(self._ds, name)

        @property
        def images(self):
            outer = self

            class Arr:
                chunks, dtype, shape = self._ds.images.chunks, self._ds.images.dtype, self._ds.images.shape

                def __getitem__(self, key):
                    outer.reads.append((key.start, key.stop))
                    return outer._ds.images[key]

            return Arr()

    pa = write_btf(tmp_path / "a.zarr", ref_images)
    pb = write_btf(tmp_path / "b.zarr", ref_images * np.float32(0.5))
    ra, rb = Recording(open_imageset(pa)), Recording(open_imageset(pb))
    per_image_mb = 8 * 8 * 3 * 4 / 2**20
    got = image_metrics(ra, rb, chunk_mb=200 * per_image_mb, progress=False)
    sizes = [e - s for s, e in ra.reads]
    assert ra.reads == rb.reads and sum(sizes) == 6561 and ra.reads[0][0] == 0
    assert max(sizes) == 162 and all(s % 81 == 0 for s in sizes)  # 200 images' budget -> 2 store chunks
    assert all(a[1] == b[0] for a, b in zip(ra.reads, ra.reads[1:]))  # contiguous, each once
    whole = image_errors(ref_images, ref_images * np.float32(0.5))
    np.testing.assert_allclose(got["ssim"], whole[2], rtol=1e-12)

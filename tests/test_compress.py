"""Factorised BTF: optimality against an exact SVD, exact low-rank round trips, the ImageSet interface
(evaluate and export accept it), errors and the CLI; PNG exports (sRGB chunk, 16 bits) read back by Pillow."""

from __future__ import annotations

import numpy as np
import pytest
import zarr
from PIL import Image

from btfscan import BtfscanError
from btfscan.geometry import btf_directions
from btfscan.io import (
    FactorisedImageSet,
    compress_btf,
    export_utia,
    factorise_btf,
    import_utia,
    open_imageset,
    write_imageset,
)
from btfscan.io import OPPONENT

N, H, W = 60, 11, 13


def _dirs(n=N):
    return btf_directions()[:: 6561 // n][:n]


def _btf(rank=(3, 2, 1), noise=0.0, seed=0):
    """A BTF whose opponent channels have exactly the given ranks (plus optional noise)."""
    rng = np.random.default_rng(seed)
    opp = []
    for r in rank:
        a = rng.random((N, r))
        e = rng.random((H * W, r))
        opp.append((a @ e.T).reshape(N, H, W) / r)
    o = np.stack(opp, axis=-1) * 0.3
    rgb = o @ OPPONENT  # back to RGB (OPPONENT is orthonormal)
    if noise:
        rgb = rgb + noise * rng.standard_normal(rgb.shape)
    return rgb.astype(np.float32)


def test_exact_low_rank_roundtrip_across_blocks():
    imgs = _btf()
    f = factorise_btf(imgs, components=3, chroma_components=2, block=4, progress=False)  # 3×4 blocks, ragged edges
    assert f.components == (3, 2, 2) and f.shape == (N, H, W, 3)
    rec = f.reconstruct(slice(None))
    assert rec.shape == imgs.shape and rec.dtype == np.float32
    # float16 eigen-images: relative error ~ 2^-11 of the values
    np.testing.assert_allclose(rec, imgs, atol=2e-3 * float(np.abs(imgs).max()))
    assert f.psnr_linear_db > 55.0


def test_randomized_svd_close_to_eckart_young_optimum():
    imgs = _btf(rank=(12, 6, 6), noise=0.01, seed=1)
    k = 5
    f = factorise_btf(imgs, components=k, chroma_components=2, block=5, progress=False)
    err = np.sum((f.reconstruct(slice(None)) - imgs) ** 2)
    o = imgs.reshape(N, -1, 3) @ OPPONENT.T
    best = 0.0
    for c, kc in enumerate((k, 2, 2)):
        s = np.linalg.svd(o[:, :, c].astype(np.float64), compute_uv=False)
        best += float(np.sum(s[kc:] ** 2))
    assert best <= err <= 1.02 * best  # within 2 % of the optimal rank-(5, 2, 2) squared error
    mse = err / imgs.size
    assert f.psnr_linear_global_db == pytest.approx(10 * np.log10(1 / mse), abs=0.05)


def test_store_interface_evaluate_and_export(tmp_path):
    from btfscan.evaluate import evaluate

    imgs = _btf(rank=(4, 2, 2), noise=0.002)
    src = write_imageset(tmp_path / "a.zarr", imgs, _dirs(), kind="btf", sampling="custom", dtype="float32",
                         pixel_pitch_mm=0.1)
    out = compress_btf(src, tmp_path / "a.fact.zarr", components=4, chroma_components=2, progress=False)
    ds = open_imageset(out, kind="btf")
    assert isinstance(ds, FactorisedImageSet)
    assert ds.shape == (N, H, W, 3) and ds.pixel_pitch_mm == pytest.approx(0.1) and ds.kind == "btf"
    np.testing.assert_array_equal(ds.directions, _dirs())
    full = ds.images[...]
    assert full.shape == (N, H, W, 3) and full.dtype == np.float32
    np.testing.assert_allclose(ds.image(7), full[7], atol=1e-6)
    np.testing.assert_allclose(ds.images[3:9, 2:5, 4], full[3:9, 2:5, 4], atol=1e-6)
    np.testing.assert_allclose(ds.images[[1, 5], 0, :, 2], full[[1, 5], 0, :, 2], atol=1e-6)
    np.testing.assert_allclose(ds.texels(slice(1, 4), slice(2, 9)), full[:, 1:4, 2:9], atol=1e-6)
    np.testing.assert_allclose(ds.to_dask()[10:20].compute(), full[10:20], atol=1e-6)
    d = ds.directions[17]
    np.testing.assert_allclose(ds.image_at(*d), full[17], atol=1e-6)
    n, r, c = np.array([[0, 5], [59, 7]]), np.array([[0, 10], [3, 4]]), np.array([[12, 1], [0, 6]])
    s = ds.sample(n, r, c)
    assert s.shape == (2, 2, 3)
    np.testing.assert_allclose(s, full[n, r, c], rtol=1e-5, atol=1e-6)
    with pytest.raises(BtfscanError, match="outside"):
        ds.sample([N], [0], [0])
    # the stored PSNR is what btfscan.evaluate measures
    ev = evaluate(src, out, progress=False)
    assert ev["psnr_linear_db"] == pytest.approx(ds.attrs["psnr_linear_db"], abs=0.05)
    assert ev["psnr_linear_db"] > 45
    # export (UTIA EXR) reads it like a dense BTF
    e = export_utia(out, tmp_path / "exr", format="exr", progress=False)
    back = open_imageset(import_utia(e, tmp_path / "b.zarr", dtype="float32", progress=False))
    np.testing.assert_allclose(back.images[...], full, atol=1e-3)
    # size: the factors are smaller than the dense float16 BTF
    assert ds.nbytes < N * H * W * 3 * 2


def test_errors(tmp_path):
    with pytest.raises(BtfscanError, match="components"):
        factorise_btf(_btf(), components=0, progress=False)
    with pytest.raises(BtfscanError, match=r"\(N, H, W, 3\)"):
        factorise_btf(np.zeros((4, 5, 6)), progress=False)
    src = write_imageset(tmp_path / "a.zarr", _btf(), _dirs(), kind="btf", sampling="custom")
    out = compress_btf(src, tmp_path / "f.zarr", components=2, progress=False)
    with pytest.raises(BtfscanError, match="exists"):
        compress_btf(src, tmp_path / "f.zarr", components=2, progress=False)
    with pytest.raises(BtfscanError, match="factorised BTF"):
        open_imageset(out, kind="slices")
    g = zarr.open_group(str(out), mode="r+")
    del g["abrdf_1"]
    with pytest.raises(BtfscanError, match="abrdf_1"):
        open_imageset(out)


def test_cli_compress(tmp_path, capsys, run_cli):
    src = write_imageset(tmp_path / "a.zarr", _btf(), _dirs(), kind="btf", sampling="custom")
    out = tmp_path / "a.fact.zarr"
    assert run_cli(["compress", str(src), "--out", str(out), "--components", "3", "--quiet"]) == 0
    cap = capsys.readouterr()
    assert cap.out.strip() == str(out) and cap.err == ""
    assert open_imageset(out).components == (3, 1, 1)
    assert run_cli(["compress", str(src), "--out", str(out), "--components", "3", "--quiet"]) != 0
    assert "exists" in capsys.readouterr().err
    assert run_cli(["compress", str(src), "--out", str(out), "--components", "3", "--chroma-components", "2",
                 "--force"]) == 0
    cap = capsys.readouterr()
    assert "PSNR" in cap.err and open_imageset(out).components == (3, 2, 2)
    assert run_cli(["compress", str(src), "--out", str(out), "--components", "0", "--force"]) == 2


@pytest.mark.parametrize("bits", [8, 16])
def test_png_export_srgb_chunk_and_bit_depth(tmp_path, bits, run_cli):
    from btfscan.colour import srgb_encode

    rng = np.random.default_rng(3)
    imgs = rng.uniform(0, 1, (4, 5, 6, 3)).astype(np.float32)
    dirs = btf_directions()[:4]
    src = write_imageset(tmp_path / "a.zarr", imgs, dirs, kind="btf", sampling="custom", dtype="float32")
    assert run_cli(["export", str(src), "--format", "utia-png", "--out", str(tmp_path / "png"),
                 "--bit-depth", str(bits)]) == 0
    files = sorted((tmp_path / "png").glob("*/*.png"))
    assert len(files) == 4
    with Image.open(files[0]) as im:
        assert im.info.get("srgb") == 0  # sRGB chunk, perceptual intent
        im.load()
    raw = files[0].read_bytes()
    assert raw[24] == bits  # IHDR bit depth
    # values: an independent decoder (OpenCV) reads what we wrote, within quantisation
    import cv2

    v = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float64) / (2**bits - 1)
    stem = files[0].stem
    i = [k for k, d in enumerate(dirs) if f"tl{int(d[0]):03d}_pl{int(d[1]):03d}_tv{int(d[2]):03d}_pv{int(d[3]):03d}" == stem][0]
    assert np.abs(v - srgb_encode(imgs[i])).max() <= 0.5 / (2**bits - 1) + 1e-6
    back = open_imageset(import_utia(tmp_path / "png", tmp_path / "b.zarr", dtype="float32", progress=False))
    tol = 2e-3 if bits == 8 else 2e-5
    err = np.abs(srgb_encode(back.images[...]) - srgb_encode(imgs))
    assert err.max() <= 0.5 / (2**bits - 1) + tol * 0.1


def test_renderer_reads_factorised_btf(tmp_path):
    from btfscan.render import DirectionalLight, Scene, render

    d = btf_directions()
    rng = np.random.default_rng(5)
    albedo = rng.uniform(0.1, 0.8, (1, 8, 8, 3))
    gloss = rng.uniform(0.0, 0.3, (1, 8, 8, 1))
    ci = np.cos(np.radians(d[:, 0]))[:, None, None, None]
    lobe = (np.cos(np.radians(d[:, 0] - d[:, 2])) ** 8)[:, None, None, None]
    imgs = (ci * albedo + ci * gloss * lobe).astype(np.float32)  # rank 2 per channel
    src = write_imageset(tmp_path / "a.zarr", imgs, d, kind="btf", sampling="utia81", dtype="float32",
                         pixel_pitch_mm=0.5)
    out = compress_btf(src, tmp_path / "a.fact.zarr", components=4, chroma_components=4, progress=False)
    scene = Scene(shape="plane", width=24, height=24, light=DirectionalLight((0.3, 0.2, 1.0)))
    ref = render(str(src), scene)
    got = render(str(out), scene)
    assert ref.shape == got.shape == (24, 24, 3) and float(ref.max()) > 0.05
    np.testing.assert_allclose(got, ref, atol=2e-3 * float(ref.max()))


def test_float16_store_path_matches_array_path(tmp_path):
    imgs = _btf(rank=(4, 2, 2), noise=0.003)
    src = write_imageset(tmp_path / "h.zarr", imgs, _dirs(), kind="btf", sampling="custom", dtype="float16")
    half = open_imageset(src).images[...].astype(np.float32)
    a = factorise_btf(src, components=3, block=4, progress=False)  # reads the float16 bits directly
    b = factorise_btf(half, components=3, block=4, progress=False)
    np.testing.assert_allclose(a.reconstruct(slice(None)), b.reconstruct(slice(None)), atol=1e-5)
    assert a.psnr_linear_db == pytest.approx(b.psnr_linear_db, abs=1e-3)
    mse = np.mean((a.reconstruct(slice(None)) - half) ** 2, axis=(1, 2, 3))
    assert a.psnr_linear_db == pytest.approx(float(np.mean(10 * np.log10(1 / mse))), abs=0.02)

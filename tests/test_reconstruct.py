"""Reconstruction methods, the registry front, streaming and the CLI."""

from __future__ import annotations

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.geometry import angles_to_vectors, btf_directions, rig_slices
from btfscan.io import open_imageset, write_imageset
from btfscan.reconstruct import METHODS, get_method, prepare, reconstruct, reconstruct_array
from btfscan.simulate import slice_directions

SLICES = rig_slices()
PAIRS = [(30.0, 30.0), (30.0, 65.0), (65.0, 30.0), (65.0, 65.0)]
MY_METHODS = ("additive", "multiplicative", "isotropic")


# --- analytic texels -------------------------------------------------------------------------
def iso_texels(d: np.ndarray, n: float = 6.0) -> np.ndarray:
    """2×2 texels, 3 channels: Lambert + Phong lobes about the mirror direction (isotropic)."""
    wi = angles_to_vectors(d[:, 0], d[:, 1])
    wo = angles_to_vectors(d[:, 2], d[:, 3])
    c = np.clip(np.sum(wi * np.array([-1.0, -1.0, 1.0]) * wo, axis=-1), 0.0, 1.0)
    cos_i = wi[:, 2]
    kd = np.array([[[0.2, 0.3, 0.5], [0.6, 0.1, 0.3]], [[0.4, 0.4, 0.4], [0.3, 0.3, 0.2]]])
    ks = np.array([[[0.5, 0.2, 0.0], [0.1, 0.6, 0.3]], [[0.3, 0.3, 0.3], [0.5, 0.4, 0.2]]])
    ex = np.array([[n, n / 2], [n / 3, n]])[..., None]
    lobe = c[:, None, None, None] ** ex[None]
    return (cos_i[:, None, None, None] * (kd[None] + ks[None] * lobe)).astype(np.float32)


def aniso_texels(d: np.ndarray) -> np.ndarray:
    """1×2 texels: Lambert on a tilted normal (not symmetric under a 180° turn, like a real texel)
    + an anisotropic Ward-like lobe (its orientation differs per texel)."""
    wi = angles_to_vectors(d[:, 0], d[:, 1])
    wo = angles_to_vectors(d[:, 2], d[:, 3])
    h = wi + wo
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    n = np.array([0.3, 0.1, 1.0]) / np.linalg.norm([0.3, 0.1, 1.0])
    diffuse = np.clip(wi @ n, 0.0, None)
    out = []
    for psi in (0.0, 50.0):
        t = np.radians(psi)
        hx = h[:, 0] * np.cos(t) + h[:, 1] * np.sin(t)
        hy = -h[:, 0] * np.sin(t) + h[:, 1] * np.cos(t)
        tan2 = (hx / 0.15) ** 2 + (hy / 0.5) ** 2
        spec = np.exp(-tan2 / np.maximum(h[:, 2], 1e-3) ** 2)
        out.append(0.3 * diffuse + 0.7 * wi[:, 2] * spec)
    v = np.stack(out, axis=1)[:, None, :, None]
    return np.repeat(v, 3, axis=-1).astype(np.float32)


def rig_samples(fn, n_per_slice: int = 30):
    az = [np.arange(0.0, 360.0, 360.0 / n_per_slice) for _ in SLICES]
    dirs, idx = slice_directions(SLICES, az)
    return dirs, idx, fn(dirs)


def measured_subspace_targets() -> np.ndarray:
    az = np.arange(0.0, 360.0, 15.0)
    pi, pv = np.meshgrid(az, az, indexing="ij")
    return np.concatenate(
        [np.column_stack([np.full(pi.size, ti), pi.ravel(), np.full(pi.size, tv), pv.ravel()]) for ti, tv in PAIRS]
    )


# --- stage (a) and the maps --------------------------------------------------------------------
@pytest.mark.parametrize("method", MY_METHODS)
def test_stage_a_reproduces_isotropic_subspaces(method):
    dirs, idx, x = rig_samples(iso_texels, 360)  # densely sampled slices
    targets = measured_subspace_targets()
    truth = iso_texels(targets)
    y = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, method=method,
                          target_directions=targets)
    rel = np.abs(y - truth) / truth
    assert rel.max() < 1e-3, f"{method}: max relative error {rel.max():.2e}"


@pytest.mark.parametrize("method", ["additive", "isotropic"])
@pytest.mark.parametrize("extrapolation", ["linear", "constant"])
@pytest.mark.parametrize("passes", ["cosine", "mean", "nearest"])
def test_linear_map_rows_sum_to_one(method, extrapolation, passes):
    dirs, idx, _ = rig_samples(iso_texels)
    p = prepare(method, slice_directions=dirs, slice_index=idx, slices=SLICES,
                extrapolation=extrapolation, passes=passes)
    assert p.linear and get_method(method).linear
    assert p.matrix.shape == (6561, 240)
    np.testing.assert_allclose(np.asarray(p.matrix.sum(axis=1)).ravel(), 1.0, atol=1e-9)
    if method == "isotropic" and extrapolation == "constant":
        assert p.matrix.data.min() >= -1e-12  # a convex interpolation


def test_stage_b_is_bilinear_in_elevation():
    """A texel whose value is linear in θi and θv (no azimuth dependence) is reproduced at all
    6561 targets by linear extrapolation; constant extrapolation holds it at the measured range."""
    def lin(d):
        v = 1.0 + 0.02 * d[:, 0] + 0.01 * d[:, 2]
        return np.repeat(v[:, None, None, None], 3, axis=-1).astype(np.float32)

    dirs, idx, x = rig_samples(lin)
    t = btf_directions()
    for method in MY_METHODS:
        y = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, method=method)
        np.testing.assert_allclose(y[:, 0, 0, 0], lin(t)[:, 0, 0, 0], rtol=1e-4)  # float32 GEMM
        yc = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, method=method,
                               extrapolation="constant")
        tc = t.copy()
        tc[:, 0] = np.clip(tc[:, 0], 30, 65)
        tc[:, 2] = np.clip(tc[:, 2], 30, 65)
        np.testing.assert_allclose(yc[:, 0, 0, 0], lin(tc)[:, 0, 0, 0], rtol=1e-5)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_lambertian_exact_with_cosine_and_constant(method):
    albedo = np.array([0.8, 0.5, 0.2], np.float32)

    def lam(d):
        c = np.cos(np.radians(d[:, 0]))
        return (c[:, None, None, None] * albedo).repeat(2, 1).repeat(3, 2).astype(np.float32)

    dirs, idx, x = rig_samples(lam)
    dirs = dirs + np.random.default_rng(1).normal(0, 0.5, dirs.shape)  # measured, not nominal
    x = lam(dirs)
    y = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, method=method,
                          cosine=True, extrapolation="constant")
    np.testing.assert_allclose(y, lam(btf_directions()), rtol=2e-5, atol=1e-6)
    if method == "additive":  # without the cosine handling it is not exact
        y0 = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, method=method,
                               extrapolation="constant")
        assert np.abs(y0 - lam(btf_directions())).max() > 0.05


def test_slice_methods_interpolate_the_measured_samples():
    """On the measured directions themselves, additive returns both slices and isotropic the
    diagonal one, for an anisotropic texel (stage (a) is interpolating)."""
    dirs, idx, x = rig_samples(aniso_texels)
    for method, keep in (("additive", np.ones(len(idx), bool)), ("isotropic", idx % 2 == 1)):
        y = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, method=method,
                              target_directions=dirs[keep])
        np.testing.assert_allclose(y, x[keep], rtol=1e-5, atol=1e-6)


def test_anisotropic_reconstruction_is_sane():
    dirs, idx, x = rig_samples(aniso_texels)
    truth = aniso_texels(btf_directions())
    err = {}
    for method in MY_METHODS:
        y = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, method=method)
        assert np.all(np.isfinite(y)) and y.min() >= 0.0
        yc = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, method=method,
                               extrapolation="constant")
        assert yc.max() <= 2.0 * truth.max()  # no wild overshoot without extrapolation
        measured = np.isin(btf_directions()[:, 0], (30.0,)) & np.isin(btf_directions()[:, 2], (30.0,))
        err[method] = float(np.sqrt(np.mean((y[measured] - truth[measured]) ** 2)))
    # on a measured subspace, with a lobe the diagonal slice alone cannot see, using both slices helps
    assert err["additive"] < err["isotropic"]
    assert err["additive"] < 0.2 * truth.max()


def test_multiplicative_nonnegative_finite_on_hard_inputs():
    dirs, idx, x = rig_samples(iso_texels)
    rng = np.random.default_rng(0)
    x = x.copy()
    x[:, 0, 0] = 0.0  # an all-black texel: f_X = 0 everywhere
    x[:, 0, 1] = rng.normal(0.0, 0.05, x[:, 0, 1].shape)  # noise around 0, negative values
    x[::7, 1, 0] *= 50.0  # isolated outliers
    y = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, method="multiplicative")
    assert np.all(np.isfinite(y)) and y.min() >= 0.0
    assert y[:, 0, 0].max() == 0.0


def test_pass_rules_differ_off_slice_only():
    dirs, idx, x = rig_samples(aniso_texels)
    ys = {p: reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, passes=p)
          for p in ("cosine", "mean", "nearest")}
    assert np.abs(ys["cosine"] - ys["mean"]).max() > 1e-3
    on = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, passes="nearest",
                           target_directions=dirs)
    np.testing.assert_allclose(on, x, rtol=1e-5, atol=1e-6)


def test_bad_inputs():
    dirs, idx, x = rig_samples(iso_texels)
    with pytest.raises(BtfscanError, match="known methods: .*additive"):
        reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, method="nope")
    with pytest.raises(BtfscanError, match="extrapolation"):
        reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, extrapolation="cubic")
    with pytest.raises(BtfscanError, match="pass rule"):
        reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, passes="best")
    keep = idx != 3  # a missing diagonal slice
    with pytest.raises(BtfscanError, match="diagonal"):
        reconstruct_array(x[keep], directions=dirs[keep], slice_index=idx[keep], slices=SLICES)
    with pytest.raises(BtfscanError, match="sample images"):
        reconstruct_array(x[:10], directions=dirs, slice_index=idx, slices=SLICES)


# --- stores, Dask, CLI --------------------------------------------------------------------------
def _slice_store(tmp_path, h=20, w=13):
    dirs, idx, _ = rig_samples(iso_texels)
    rng = np.random.default_rng(3)
    base = iso_texels(dirs)  # (S, 2, 2, 3)
    gain = rng.uniform(0.5, 1.5, (1, h, w, 3)).astype(np.float32)
    x = np.tile(base, (1, (h + 1) // 2, (w + 1) // 2, 1))[:, :h, :w] * gain
    path = write_imageset(tmp_path / "slices.zarr", x, dirs, kind="slices", sampling="slices",
                          slice_index=idx, slices=SLICES, dtype="float32", pixel_pitch_mm=0.1)
    return path, x, dirs, idx


@pytest.mark.parametrize("method", MY_METHODS)
def test_reconstruct_store_matches_array(tmp_path, method):
    path, x, dirs, idx = _slice_store(tmp_path)
    out = reconstruct(path, tmp_path / "btf.zarr", method=method, block=8, dtype="float32", progress=False,
                      cosine=True)
    ds = open_imageset(out, kind="btf")
    assert ds.sampling == "utia81" and ds.shape == (6561, 20, 13, 3)
    assert ds.pixel_pitch_mm == 0.1 and ds.provenance["method"] == method
    np.testing.assert_array_equal(ds.directions, btf_directions())
    ref = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES, method=method, cosine=True)
    # float32 products over 8-texel blocks against one product over the whole tile: BLAS may block the
    # sums differently, a few tens of ulps
    np.testing.assert_allclose(ds.images[...], ref, rtol=1e-5, atol=1e-6)


def test_reconstruct_float16_default(tmp_path):
    path, x, dirs, idx = _slice_store(tmp_path, 9, 9)
    out = reconstruct(path, tmp_path / "btf.zarr", block=5, progress=False, scheduler="synchronous")
    ds = open_imageset(out)
    assert ds.images.dtype == np.float16
    ref = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES)
    np.testing.assert_allclose(ds.images[...].astype(np.float32), ref, rtol=2e-3, atol=1e-4)


def test_reconstruct_on_local_cluster(tmp_path):
    import distributed

    path, x, dirs, idx = _slice_store(tmp_path, 16, 16)
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as c:
        out = reconstruct(path, tmp_path / "btf.zarr", block=8, dtype="float32", progress=False,
                          scheduler=c.scheduler_address)
    ref = reconstruct_array(x, directions=dirs, slice_index=idx, slices=SLICES)
    np.testing.assert_allclose(open_imageset(out).images[...], ref, rtol=1e-5, atol=1e-6)


def test_reconstruct_wrong_kind_of_store(tmp_path, run_cli):
    imgs = np.ones((2, 4, 4, 3), np.float32)
    bad = write_imageset(tmp_path / "btf.zarr", imgs, np.zeros((2, 4)), kind="btf", sampling="custom")
    with pytest.raises(BtfscanError, match="expected a 'slices' image set"):
        reconstruct(bad, tmp_path / "out.zarr", progress=False)
    assert run_cli(["reconstruct", str(bad), "--out", str(tmp_path / "out.zarr"), "--quiet"]) == 1
    assert not (tmp_path / "out.zarr").exists()


def test_cli_unknown_method(tmp_path, capsys, run_cli):
    path, *_ = _slice_store(tmp_path, 4, 4)
    assert run_cli(["reconstruct", str(path), "--out", str(tmp_path / "o.zarr"), "--method", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown reconstruction method 'nope'" in err and "additive" in err


def test_cli_end_to_end_16x16(tmp_path, run_cli):
    """btfscan sparse (from a dense BTF store) -> btfscan reconstruct, on a 16×16 patch."""
    rng = np.random.default_rng(5)
    albedo = rng.uniform(0.1, 0.9, (1, 16, 16, 3)).astype(np.float32)
    t = btf_directions()
    dense = np.broadcast_to(albedo, (6561, 16, 16, 3))  # a texture that does not depend on direction
    ref = write_imageset(tmp_path / "ref.zarr", dense, t, kind="btf", sampling="utia81", pixel_pitch_mm=0.0747)
    s = tmp_path / "s.zarr"
    assert run_cli(["sparse", str(ref), "--out", str(s), "--quiet"]) == 0
    assert open_imageset(s, kind="slices").shape == (240, 16, 16, 3)
    b = tmp_path / "b.zarr"
    assert run_cli(["reconstruct", str(s), "--out", str(b), "--block", "8", "--quiet"]) == 0
    ds = open_imageset(b, kind="btf")
    assert ds.shape == (6561, 16, 16, 3) and ds.images.dtype == np.float16
    # both stages reproduce a constant exactly (rows sum to one); float16 storage remains
    np.testing.assert_allclose(ds.images[...].astype(np.float32), dense, rtol=1e-3, atol=1e-4)


def test_float16_conversion_matches_numpy():
    from btfscan.reconstruct import to_float16

    rng = np.random.default_rng(2)
    a = np.concatenate([rng.normal(0, 50, (40, 333)), np.full((1, 333), 7e4), np.full((1, 333), 3e-8)]).astype(np.float32)
    with np.errstate(over="ignore"):
        want = a.astype(np.float16)
    got = to_float16(a.reshape(42, 9, 37, 1))
    assert got.dtype == np.float16 and got.shape == (42, 9, 37, 1)
    np.testing.assert_array_equal(got.reshape(42, 333), want)


def test_reconstruct_stores_method_maps(tmp_path):
    """A plug-in method's per-texel maps come back from every block and are stored whole."""
    from btfscan.reconstruct import Prepared, register_method
    from btfscan.reconstruct import METHODS as registry

    class MeanPrepared(Prepared):
        def __init__(self, s, t):
            self.n_samples, self.n_targets = s, t

        def apply(self, block):
            return np.broadcast_to(block.mean(axis=0), (self.n_targets,) + block.shape[1:]).copy()

        def maps(self, block):
            return {"sample_mean": block.mean(axis=0), "sample_max": block.max(axis=0)[..., :1]}

    @register_method("test-mean", linear=False, description="test only")
    class MeanMethod:
        def prepare(self, *, slice_directions, target_directions, **_):
            return MeanPrepared(len(slice_directions), len(target_directions))

    try:
        path, x, *_ = _slice_store(tmp_path)
        out = reconstruct(path, tmp_path / "btf.zarr", method="test-mean", block=8, dtype="float32",
                          progress=False)
        import zarr

        g = zarr.open_group(str(out), mode="r")
        assert sorted(g.attrs["maps"]) == ["sample_max", "sample_mean"]
        np.testing.assert_allclose(g["sample_mean"][...], x.mean(axis=0), rtol=1e-6)
        np.testing.assert_array_equal(g["sample_max"][...], x.max(axis=0)[..., :1])
        np.testing.assert_allclose(open_imageset(out).images[100], x.mean(axis=0), rtol=1e-6)
    finally:
        registry.pop("test-mean", None)


# --- the sparse product of a linear method ----------------------------------------------------
@pytest.mark.parametrize("h, w", [(5, 29), (1, 1), (2, 64)])
def test_linear_product_matches_float64_and_is_thread_independent(h, w):
    """Column counts with partial runs of columns (435 = 6 × 64 + 51), a single column and few
    columns: the float32 product equals a float64 sparse product within float32 rounding, is
    bit-identical for 1 and 2 threads and for row ranges, and clamps only when asked."""
    import scipy.sparse as sp

    from btfscan.reconstruct import LinearPrepared

    rng = np.random.default_rng(3)
    t, s = 300, 240
    m = sp.random(t, s, density=40 / s, random_state=4, format="csr", data_rvs=lambda n: rng.normal(0, 1, n))
    x = rng.uniform(0.0, 1.0, (s, h, w, 3)).astype(np.float32)
    ref = (m @ x.reshape(s, -1).astype(np.float64)).reshape((t, h, w, 3))
    p = LinearPrepared(m, clamp=False)
    y1 = p.apply_rows(x, 0, t, threads=1)
    y2 = p.apply_rows(x, 0, t, threads=2)
    assert y1.shape == (t, h, w, 3) and y1.dtype == np.float32
    assert np.array_equal(y1, y2)
    scale = abs(m) @ np.abs(x.reshape(s, -1).astype(np.float64))
    assert np.all(np.abs(y1 - ref).reshape(t, -1) <= 4e-7 * scale + 1e-7)
    assert np.array_equal(p.apply_rows(x, 17, 123, threads=2), y1[17:123])
    clamped = LinearPrepared(m, clamp=True).apply(x)
    assert np.array_equal(clamped, np.maximum(y1, 0.0)) and (y1 < 0).any()

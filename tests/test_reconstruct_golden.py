"""The linear methods' outputs against golden values recorded from the plain dense product
(float32 GEMM of the (T, S) map) on a small slice set: the store path and the in-memory path must
agree with them within float32 rounding, and the float16 store within one float16 step."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from btfscan.geometry import DEFAULT_PITCH_MM, rig_slices
from btfscan.io import create_imageset, open_imageset
from btfscan.reconstruct import prepare, reconstruct, reconstruct_array
from btfscan.simulate import slice_directions

GOLDEN = Path(__file__).parent / "data" / "linear_golden.npz"
H, W = 2, 3
TARGET_STEP = 9  # the golden file keeps every 9th of the 6561 targets
CASES = {
    "additive": dict(method="additive"),
    "isotropic": dict(method="isotropic"),
    "additive_cosine_constant": dict(method="additive", cosine=True, extrapolation="constant"),
    "isotropic_mean": dict(method="isotropic", passes="mean"),
}


def golden_inputs():
    """Irregular measured azimuths on the rig's 8 slices and smooth + stepped values (no RNG)."""
    slices = rig_slices()
    az = [np.sort(np.mod(np.arange(0.0, 360.0, 12.0) + 3.7 * np.sin(1.3 * np.arange(30) + k) + 5.0 * k, 360.0))
          for k in range(8)]
    dirs, idx = slice_directions(slices, az)
    n = np.arange(dirs.shape[0], dtype=np.float64)[:, None, None, None]
    r = np.arange(H)[None, :, None, None]
    c = np.arange(W)[None, None, :, None]
    ch = np.arange(3)[None, None, None, :]
    x = 0.4 + 0.3 * np.sin(0.37 * n + 1.1 * r + 0.7 * c + 2.0 * ch) * np.cos(np.radians(dirs[:, 0]))[:, None, None, None]
    x = x + 0.2 * (np.cos(0.11 * n * (1 + r + c)) > 0.6)
    return x.astype(np.float32), dirs, idx, slices


@pytest.fixture(scope="module")
def golden_store(tmp_path_factory):
    x, dirs, idx, slices = golden_inputs()
    path = tmp_path_factory.mktemp("golden") / "s.zarr"
    with create_imageset(path, directions=dirs, height=H, width=W, kind="slices", sampling="slices",
                         dtype="float32", slice_index=idx, slices=slices, pixel_pitch_mm=DEFAULT_PITCH_MM) as w:
        w.images[:] = x
    return path


def _within_f16_rounding(a: np.ndarray, b: np.ndarray) -> bool:
    """Each value within one float16 step of the other (or within float32 rounding of the sum
    near 0, where float16 steps are finer than that)."""
    a32, b32 = a.astype(np.float32), b.astype(np.float32)
    step = np.spacing(np.maximum(np.abs(a), np.abs(b)).astype(np.float16)).astype(np.float32)
    return bool(np.all(np.abs(a32 - b32) <= np.maximum(step, 2e-6)))


def test_array_matches_golden_and_float64_product():
    x, dirs, idx, slices = golden_inputs()
    gold = np.load(GOLDEN)["additive_array"]
    y = reconstruct_array(x, directions=dirs, slice_index=idx, slices=slices, method="additive")
    assert y.shape == (6561, H, W, 3) and y.dtype == np.float32
    np.testing.assert_allclose(y[::TARGET_STEP], gold, rtol=1e-5, atol=2e-6)
    # an independent float64 product of the public sparse map, clamped at 0
    m = prepare("additive", slice_directions=dirs, slice_index=idx, slices=slices).matrix
    ref = np.maximum(m @ x.reshape(x.shape[0], -1).astype(np.float64), 0).reshape(y.shape)
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=2e-6)


@pytest.mark.parametrize("name", sorted(CASES))
def test_store_matches_golden(tmp_path, golden_store, name):
    gold = np.load(GOLDEN)[f"{name}_store_float16"]
    out = reconstruct(golden_store, tmp_path / "b.zarr", block=2, progress=False, **CASES[name])
    y = np.asarray(open_imageset(out).images[...])
    assert y.dtype == np.float16 and y.shape == (6561, H, W, 3)
    assert _within_f16_rounding(y[::TARGET_STEP], gold)
    assert np.mean(y[::TARGET_STEP] == gold) > 0.99  # almost all bitwise identical

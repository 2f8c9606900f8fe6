"""What the method comparison and the design study share: the rig's sparse samples of a
material exactly as ``btfscan sparse`` takes them (paper §IV-A: 24 azimuths at 15° plus the two
brightest and four beside them, per slice), the scores of ``btfscan evaluate`` in memory, the
validation of the studies' settings and a numba thread limit.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from btfscan._errors import BtfscanError
from btfscan.evaluate import GROUPS, elevation_group, image_errors, psnr_from_mse
from btfscan.geometry import (
    DEFAULT_ARM_OFFSET_DEG,
    DEFAULT_PITCH_MM,
    MEASURED_ELEVATIONS_DEG,
    btf_directions,
    rig_slices,
)
from btfscan.materials import get_material, list_materials
from btfscan.reconstruct import get_method
from btfscan.simulate import MaterialSource, choose_azimuths, slice_directions


@contextlib.contextmanager
def numba_threads(n: int | None = 1):
    """Run numba's parallel kernels on ``n`` threads inside the block (None: leave as is).

    The comparison and the design study make thousands of tiny kernel calls (one per view
    direction of the brightness scan, a few dozen texels each): there, thread start-up and
    spinning cost far more than they gain, worst on a loaded machine (measured ≈ 80× slower
    with 2 threads than with 1 under load)."""
    if n is None:
        yield
        return
    import numba

    old = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(old)


def material_samples(
    material: Any,
    *,
    size: int,
    arm_offset: float = DEFAULT_ARM_OFFSET_DEG,
    reference: bool = True,
    elevations: tuple[float, float] = MEASURED_ELEVATIONS_DEG,
) -> tuple:
    """Sparse samples (S, size, size, 3), directions, slice index, slices and the dense reference
    (6561, size, size, 3), or None without ``reference``."""
    (s, d, k, sl), = material_sample_sets(material, size=size, arm_offsets=[arm_offset], elevations=elevations)
    ref = np.asarray(material.evaluate(btf_directions(), size=int(size)), dtype=np.float32) if reference else None
    return s, d, k, sl, ref


def material_sample_sets(
    material: Any,
    *,
    size: int,
    arm_offsets: Sequence[float],
    elevations: tuple[float, float] = MEASURED_ELEVATIONS_DEG,
) -> list[tuple]:
    """[(samples, directions, slice_index, slices)] for several arm offsets at once, exactly as
    ``btfscan sparse`` takes them from a material, with one batched brightness scan.

    The camera (view) directions of a slice do not depend on α, and a material shades all
    lights of one view together, so scanning every α in one call costs little more than one α.
    """
    alphas = [float(a) for a in arm_offsets]
    el = (float(elevations[0]), float(elevations[1]))
    per = [rig_slices(arm_offset=a, elevations=el) for a in alphas]
    src = MaterialSource(material, int(size), DEFAULT_PITCH_MM, getattr(material, "name", "material"))
    scan = np.arange(360.0)
    # (slice, φv, α, 4), view-major so that each evaluation chunk shares its views across α
    d = np.stack([np.stack([s.directions(scan) for s in sl], axis=0) for sl in per], axis=2)
    n_s, n_a = d.shape[0], d.shape[2]
    with numba_threads(1):
        bright = src.brightness(d.reshape(-1, 4)).reshape(n_s, 360, n_a)
    geo = []
    for j, sl in enumerate(per):
        dirs, idx = slice_directions(sl, [choose_azimuths(bright[i, :, j]) for i in range(n_s)])
        geo.append((dirs, idx, sl))
    allx = np.asarray(material.evaluate(np.concatenate([g[0] for g in geo]), size=int(size)), dtype=np.float32)
    out, o = [], 0
    for dirs, idx, sl in geo:
        out.append((allx[o : o + len(dirs)], dirs, idx, sl))
        o += len(dirs)
    return out


def groups_of(targets: NDArray, elevations: tuple[float, float] = MEASURED_ELEVATIONS_DEG) -> NDArray:
    """Elevation group per target (0 measured, 1 interpolated, 2 extrapolated) as ``btfscan evaluate``
    defines them, for the rig's measured ``elevations`` (the evaluator's own rule at the default)."""
    el = (float(elevations[0]), float(elevations[1]))
    if np.allclose(sorted(el), sorted(MEASURED_ELEVATIONS_DEG)):
        return elevation_group(targets[:, 0], targets[:, 2])
    lo, hi, tol = min(el), max(el), 1e-3
    ti, tv = targets[:, 0], targets[:, 2]
    meas = lambda t: np.any(np.abs(t[:, None] - np.asarray(el)[None, :]) < tol, axis=1)  # noqa: E731
    inside = (ti >= lo - tol) & (ti <= hi + tol) & (tv >= lo - tol) & (tv <= hi + tol)
    g = np.full(ti.shape, 2, dtype=np.int64)
    g[inside] = 1
    g[meas(ti) & meas(tv)] = 0
    return g


def score(
    ref: NDArray,
    rec: NDArray,
    targets: NDArray | None = None,
    *,
    elevations: tuple[float, float] = MEASURED_ELEVATIONS_DEG,
    ssim: bool = True,
) -> dict[str, float]:
    """PSNR (linear and sRGB: mean over images of per-image PSNR, peak 1) and SSIM, overall and
    per elevation group, as ``btfscan evaluate`` defines them; ``psnr_linear_global_db`` and
    ``psnr_global_db`` (overall and per group) are the PSNR of the total MSE over all images and
    texels, which a few badly wrong texels pull down where the mean over images hides them."""
    t = btf_directions() if targets is None else targets
    mse_s, mse_l, ss = image_errors(np.asarray(ref, np.float32), np.asarray(rec, np.float32), ssim=ssim)
    p_l = psnr_from_mse(mse_l)
    p_s = psnr_from_mse(mse_s)
    out = {"psnr_linear_db": float(np.mean(p_l)), "psnr_db": float(np.mean(p_s)),
           "psnr_linear_global_db": float(psnr_from_mse(np.mean(mse_l))),
           "psnr_global_db": float(psnr_from_mse(np.mean(mse_s))),
           "ssim": float(np.mean(ss)) if ssim else float("nan")}
    g = groups_of(t, elevations)
    for k, name in enumerate(GROUPS):
        sel = g == k
        out[f"psnr_linear_{name}_db"] = float(np.mean(p_l[sel])) if np.any(sel) else float("nan")
        out[f"psnr_{name}_db"] = float(np.mean(p_s[sel])) if np.any(sel) else float("nan")
        out[f"psnr_linear_global_{name}_db"] = float(psnr_from_mse(np.mean(mse_l[sel]))) if np.any(sel) else float("nan")
    return out


def check_settings(alphas, elevation_pairs, materials, methods, size) -> tuple[list[float], list, list[str], list[str]]:
    al = []
    for a in alphas:
        try:
            v = float(a)
        except (TypeError, ValueError):
            raise BtfscanError(f"arm offset α must be a number, got {a!r}") from None
        if not (math.isfinite(v) and 0.0 <= v < 360.0):
            raise BtfscanError(f"arm offset α must lie in [0, 360) degrees, got {a!r}")
        al.append(v)
    if not al:
        raise BtfscanError("give at least one arm offset α")
    if len(set(al)) != len(al):
        raise BtfscanError(f"arm offsets repeat: {al}")
    pairs = []
    for p in elevation_pairs:
        try:
            lo, hi = (float(x) for x in p)
        except (TypeError, ValueError):
            raise BtfscanError(f"an elevation pair needs two numbers, got {p!r}") from None
        if not (0.0 < lo < hi < 90.0):
            raise BtfscanError(f"elevations must satisfy 0 < low < high < 90 degrees, got {p!r}")
        pairs.append((lo, hi))
    if not pairs:
        raise BtfscanError("give at least one elevation pair")
    names = list(materials) if materials else [n for n, d in list_materials() if not d.startswith("analytic")]
    for n in names:
        get_material(n)  # BtfscanError listing the known names
    meths = list(methods) if methods else ["model"]
    for m in meths:
        get_method(m)
    if int(size) < 7:
        raise BtfscanError(f"size must be at least 7 texels (the SSIM window), got {size}")
    return al, pairs, names, meths

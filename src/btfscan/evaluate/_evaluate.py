"""Comparing two BTFs: PSNR and SSIM over all images (paper §V, Fig. 6).

What is compared
    Both image sets must have the same directions (row by row, degrees, within
    1e-3°, azimuth ignored at θ = 0), the same texel grid (H × W) and, where
    both record one, the same pixel pitch.

sRGB values (``psnr_db``, ``ssim``, ``psnr_global_db``)
    Each linear value is multiplied by ``exposure``, clipped to [0, 1] and
    encoded with the sRGB OETF (IEC 61966-2-1), as an 8-bit display or a PNG
    export at that exposure would show it. PSNR has peak 1. SSIM is
    skimage's ``structural_similarity(x, y, channel_axis=-1, data_range=1)``
    (7×7 uniform window) computed per image.

Linear values (``psnr_linear_db``)
    PSNR of the raw stored values (no exposure, no clipping), peak 1: what the
    method comparison (``btfscan compare-methods``, docs/model.md) uses.

Averages
    The top-level ``psnr_db`` and ``psnr_linear_db`` are the **mean over images
    of per-image PSNR**; ``psnr_global_db`` / ``psnr_linear_global_db`` are the
    PSNR of the MSE over all images together (dominated by the worst images).
    ``ssim`` is the mean of per-image SSIM. Per-image PSNR is capped at 100 dB
    (MSE < 1e-10: indistinguishable, e.g. two identical or both saturated images).

Breakdowns
    ``by_elevation``: one row per (θi, θv) pair; ``by_group``: ``measured``
    (θi and θv both one of the rig's elevations 30°/65°), ``interpolated`` (both
    within [30°, 65°], not measured) and ``extrapolated`` (either outside);
    ``worst``: the N images with the lowest sRGB PSNR, named by their directions.
    Every breakdown row carries its image count and its summed MSE, so rows add
    up to the totals.

The images are streamed in runs of whole store chunks (bounded memory: about
``chunk_mb`` per set in flight, independent of the BTF size).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from btfscan._errors import BtfscanError
from btfscan.evaluate._metrics import PSNR_CAP_DB, image_errors, psnr_from_mse, ssim_window
from btfscan.geometry import MEASURED_ELEVATIONS_DEG, circular_difference

DIRECTION_TOL_DEG = 1e-3
GROUPS = ("measured", "interpolated", "extrapolated")


def check_compatible(ref: Any, test: Any) -> None:
    """Raise :class:`BtfscanError` unless two image sets have the same sampling and texel grid."""
    if ref.shape[1:] != test.shape[1:]:
        raise BtfscanError(
            f"{test.path}: texel grid {test.height}×{test.width} differs from the reference "
            f"{ref.path} ({ref.height}×{ref.width}); compare BTFs of the same patch size"
        )
    if ref.n_images != test.n_images:
        raise BtfscanError(
            f"{test.path}: {test.n_images} images but the reference {ref.path} has {ref.n_images}; "
            "both must be on the same sampling"
        )
    d0, d1 = ref.directions, test.directions
    dth = np.maximum(np.abs(d0[:, 0] - d1[:, 0]), np.abs(d0[:, 2] - d1[:, 2]))
    dpi = np.where(d0[:, 0] > DIRECTION_TOL_DEG, np.abs(circular_difference(d0[:, 1], d1[:, 1])), 0.0)
    dpv = np.where(d0[:, 2] > DIRECTION_TOL_DEG, np.abs(circular_difference(d0[:, 3], d1[:, 3])), 0.0)
    bad = np.nonzero((dth > DIRECTION_TOL_DEG) | (dpi > DIRECTION_TOL_DEG) | (dpv > DIRECTION_TOL_DEG))[0]
    if bad.size:
        i = int(bad[0])
        raise BtfscanError(
            f"{test.path}: directions differ from the reference {ref.path} at {bad.size} images, first at "
            f"image {i}: {_fmt_dir(d1[i])} vs {_fmt_dir(d0[i])}; both must be on the same sampling"
        )
    p0, p1 = ref.pixel_pitch_mm, test.pixel_pitch_mm
    if p0 is not None and p1 is not None and abs(p0 - p1) > 1e-6 * max(abs(p0), 1e-12):
        raise BtfscanError(
            f"{test.path}: pixel pitch {p1} mm differs from the reference's {p0} mm ({ref.path})"
        )


def _fmt_dir(d: NDArray[np.float64]) -> str:
    return f"(θi={d[0]:g}°, φi={d[1]:g}°, θv={d[2]:g}°, φv={d[3]:g}°)"


def elevation_group(theta_i: NDArray[np.float64], theta_v: NDArray[np.float64]) -> NDArray[np.int64]:
    """0 measured, 1 interpolated, 2 extrapolated (see module docstring), per image.

    >>> elevation_group(np.array([30.0, 45.0, 30.0, 75.0]), np.array([30.0, 30.0, 15.0, 60.0])).tolist()
    [0, 1, 2, 2]
    """
    lo, hi = min(MEASURED_ELEVATIONS_DEG), max(MEASURED_ELEVATIONS_DEG)
    meas = np.asarray(MEASURED_ELEVATIONS_DEG)

    def is_meas(t: NDArray[np.float64]) -> NDArray[np.bool_]:
        return np.any(np.abs(t[:, None] - meas[None, :]) < DIRECTION_TOL_DEG, axis=1)

    inside_i = (theta_i >= lo - DIRECTION_TOL_DEG) & (theta_i <= hi + DIRECTION_TOL_DEG)
    inside_v = (theta_v >= lo - DIRECTION_TOL_DEG) & (theta_v <= hi + DIRECTION_TOL_DEG)
    g = np.full(theta_i.shape, 2, dtype=np.int64)
    g[inside_i & inside_v] = 1
    g[is_meas(theta_i) & is_meas(theta_v)] = 0
    return g


def _chunk_images(ds: Any, chunk_mb: float, itemsize: int = 4) -> int:
    """Images per streamed run: about ``chunk_mb`` per set, in whole store chunks where that fits in 4×."""
    per_image = ds.height * ds.width * 3 * itemsize
    k = max(1, int(chunk_mb * 2**20 // per_image))
    store_chunk = int(ds.images.chunks[0])
    if k >= store_chunk:
        k -= k % store_chunk  # whole store chunks: each is decoded once
    elif store_chunk * per_image <= 4 * chunk_mb * 2**20:
        k = store_chunk
    return min(k, ds.n_images)


def image_metrics(
    reference: Any,
    test: Any,
    *,
    exposure: float = 1.0,
    chunk_mb: float = 64.0,
    progress: bool = True,
) -> dict[str, NDArray[np.float64]]:
    """Per-image ``mse_srgb``, ``mse_linear``, ``ssim`` (float64 (N,)) of two opened image sets, streamed."""
    from tqdm import tqdm

    n = reference.n_images
    # Two float16 stores stay float16 (half the memory; the kernel encodes them by table look-up).
    both_half = reference.images.dtype == np.float16 and test.images.dtype == np.float16
    dt = np.float16 if both_half else np.float32
    k = _chunk_images(reference, chunk_mb, np.dtype(dt).itemsize)
    out = {name: np.empty(n) for name in ("mse_srgb", "mse_linear", "ssim")}

    def load(start: int) -> tuple[NDArray[Any], NDArray[Any]]:
        stop = min(start + k, n)
        a = np.asarray(reference.images[start:stop], dtype=dt)
        b = np.asarray(test.images[start:stop], dtype=dt)
        return a, b

    starts = list(range(0, n, k))
    with ThreadPoolExecutor(max_workers=1) as pool, tqdm(
        total=n, unit="img", desc="evaluate", disable=None if progress else True
    ) as bar:
        pending = pool.submit(load, starts[0]) if starts else None
        for j, start in enumerate(starts):
            a, b = pending.result()  # type: ignore[union-attr]
            pending = pool.submit(load, starts[j + 1]) if j + 1 < len(starts) else None
            m_s, m_l, s = image_errors(a, b, exposure=exposure)
            stop = start + a.shape[0]
            out["mse_srgb"][start:stop] = m_s
            out["mse_linear"][start:stop] = m_l
            out["ssim"][start:stop] = s
            bar.update(a.shape[0])
    return out


def _summary(mse_s: NDArray, mse_l: NDArray, ssim: NDArray) -> dict[str, Any]:
    n = int(mse_s.size)
    if n == 0:
        keys = ("psnr_db", "psnr_global_db", "ssim", "psnr_linear_db", "psnr_linear_global_db")
        return {"n_images": 0, **dict.fromkeys(keys), "mse_srgb_sum": 0.0, "mse_linear_sum": 0.0, "ssim_sum": 0.0}
    return {
        "n_images": n,
        "psnr_db": float(np.mean(psnr_from_mse(mse_s))),
        "psnr_global_db": float(psnr_from_mse(np.mean(mse_s))),
        "ssim": float(np.mean(ssim)),
        "psnr_linear_db": float(np.mean(psnr_from_mse(mse_l))),
        "psnr_linear_global_db": float(psnr_from_mse(np.mean(mse_l))),
        "mse_srgb_sum": float(np.sum(mse_s)),
        "mse_linear_sum": float(np.sum(mse_l)),
        "ssim_sum": float(np.sum(ssim)),
    }


def summarize(
    directions: NDArray[np.float64], per_image: dict[str, NDArray[np.float64]], *, worst: int = 10
) -> dict[str, Any]:
    """The result dictionary of :func:`evaluate` from per-image errors (see the module docstring)."""
    mse_s, mse_l, ssim = per_image["mse_srgb"], per_image["mse_linear"], per_image["ssim"]
    res: dict[str, Any] = _summary(mse_s, mse_l, ssim)
    ti = np.round(directions[:, 0], 3)
    tv = np.round(directions[:, 2], 3)
    rows = []
    for a in np.unique(ti):
        for b in np.unique(tv):
            sel = (ti == a) & (tv == b)
            if sel.any():
                rows.append({"theta_i": float(a), "theta_v": float(b), **_summary(mse_s[sel], mse_l[sel], ssim[sel])})
    res["by_elevation"] = rows
    g = elevation_group(directions[:, 0], directions[:, 2])
    res["by_group"] = {name: _summary(mse_s[g == k], mse_l[g == k], ssim[g == k]) for k, name in enumerate(GROUPS)}
    psnr_img = psnr_from_mse(mse_s)
    order = np.argsort(psnr_img, kind="stable")[: max(int(worst), 0)]
    res["worst"] = [
        {
            "index": int(i),
            "theta_i": float(directions[i, 0]),
            "phi_i": float(directions[i, 1]),
            "theta_v": float(directions[i, 2]),
            "phi_v": float(directions[i, 3]),
            "psnr_db": float(psnr_img[i]),
            "ssim": float(ssim[i]),
            "psnr_linear_db": float(psnr_from_mse(mse_l[i])),
        }
        for i in order
    ]
    return res


def evaluate(
    reference_path: str | os.PathLike,
    test_path: str | os.PathLike,
    *,
    exposure: float = 1.0,
    worst: int = 10,
    chunk_mb: float = 64.0,
    progress: bool = True,
) -> dict[str, Any]:
    """PSNR and SSIM of the BTF (or any image set) at ``test_path`` against ``reference_path``.

    Values are compared as sRGB-encoded ``clip(value × exposure, 0, 1)``
    (``psnr_db``, ``ssim``: means over images of per-image values) and as raw
    linear values (``psnr_linear_db``); see :mod:`btfscan.evaluate._evaluate`
    for every key. Raises :class:`BtfscanError` when the two sets differ in
    directions, texel grid or pixel pitch. Memory is bounded by ``chunk_mb``.
    """
    from btfscan.io import open_imageset

    if not (exposure > 0 and math.isfinite(exposure)):
        raise BtfscanError(f"exposure must be a positive number, got {exposure}")
    ref = open_imageset(reference_path)
    test = open_imageset(test_path)
    check_compatible(ref, test)
    per_image = image_metrics(ref, test, exposure=exposure, chunk_mb=chunk_mb, progress=progress)
    res = summarize(ref.directions, per_image, worst=worst)
    return {
        "reference": str(ref.path),
        "test": str(test.path),
        "exposure": float(exposure),
        "encoding": "sRGB OETF of clip(value*exposure, 0, 1); psnr_linear_* on raw linear values; peak 1",
        "psnr_definition": "psnr_db = mean over images of per-image PSNR; psnr_global_db = PSNR of the global MSE",
        "psnr_cap_db": PSNR_CAP_DB,
        "ssim_window": ssim_window(ref.height, ref.width),
        "shape": list(ref.shape),
        **res,
    }


def format_report(res: dict[str, Any], *, out: Callable[[str], None] = print) -> None:
    """Print the readable tables of an :func:`evaluate` result."""
    out(f"reference {res.get('reference', '?')}\ntest      {res.get('test', '?')}")
    out(
        f"{res['n_images']} images, exposure {res.get('exposure', 1.0):g}, sRGB values "
        f"(psnr = mean of per-image PSNR; global = PSNR of the total MSE)"
    )
    out(
        f"PSNR {res['psnr_db']:.2f} dB   global {res['psnr_global_db']:.2f} dB   SSIM {res['ssim']:.4f}   "
        f"linear PSNR {res['psnr_linear_db']:.2f} dB (global {res['psnr_linear_global_db']:.2f} dB)"
    )
    out("")
    out("by group        images   PSNR dB  global dB   SSIM    lin PSNR dB")
    for name, r in res["by_group"].items():
        if r["n_images"]:
            out(
                f"{name:<14}{r['n_images']:>7}  {r['psnr_db']:8.2f}  {r['psnr_global_db']:8.2f}  "
                f"{r['ssim']:7.4f}  {r['psnr_linear_db']:8.2f}"
            )
        else:
            out(f"{name:<14}{0:>7}  (none)")
    out("")
    out("by elevation: PSNR dB (sRGB, mean of per-image) / SSIM; rows θi, columns θv")
    ti = sorted({r["theta_i"] for r in res["by_elevation"]})
    tv = sorted({r["theta_v"] for r in res["by_elevation"]})
    cell = {(r["theta_i"], r["theta_v"]): r for r in res["by_elevation"]}
    out("θi\\θv " + "".join(f"{b:>14g}" for b in tv))
    for a in ti:
        line = f"{a:>5g} "
        for b in tv:
            r = cell.get((a, b))
            line += f"{r['psnr_db']:>7.2f}/{r['ssim']:.3f}" if r else " " * 14
        out(line)
    if res.get("worst"):
        out("")
        out("worst images    θi     φi     θv     φv   PSNR dB   SSIM  lin PSNR dB")
        for w in res["worst"]:
            out(
                f"  #{w['index']:<8}{w['theta_i']:6g} {w['phi_i']:6g} {w['theta_v']:6g} {w['phi_v']:6g}  "
                f"{w['psnr_db']:7.2f}  {w['ssim']:6.4f}  {w['psnr_linear_db']:7.2f}"
            )


def write_json(res: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write a result as JSON (non-finite numbers as null), via a temporary name."""
    import json

    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(clean(res), indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    os.replace(tmp, p)
    return p

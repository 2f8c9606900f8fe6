"""In-memory comparison of reconstruction methods against a dense reference (issue 5, item 3 core).

For a reference material (``btfscan.materials``) or the analytic population of
:mod:`btfscan.reconstruct._model_population`, the 240 sparse slice samples are
taken exactly as ``btfscan sparse`` takes them (SPEC §4 step 1: 24 azimuths at
15° + the two brightest + four beside them, per slice), every method
reconstructs the 6561 UTIA outputs, and each is scored against the exact
reference values: PSNR on linear values, the mean over images of per-image
PSNR with peak 1, capped at 100 dB (the ``psnr_linear_db`` of
``btfscan evaluate``), overall and by elevation group (measured, interpolated,
extrapolated).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from btfscan.evaluate._evaluate import GROUPS, elevation_group
from btfscan.evaluate._metrics import psnr_from_mse
from btfscan.geometry import DEFAULT_ARM_OFFSET_DEG, btf_directions, rig_slices
from btfscan.reconstruct._registry import prepare

#: (label, method, options) rows of the default comparison.
DEFAULT_METHODS: tuple[tuple[str, str, dict], ...] = (
    ("isotropic", "isotropic", {}),
    ("additive", "additive", {}),
    ("model", "model", {}),
    ("model-noresidual", "model", {"residual": False}),
)


def material_samples(
    material: Any, *, size: int, arm_offset: float = DEFAULT_ARM_OFFSET_DEG, reference: bool = True
) -> tuple:
    """Sparse samples (S, size, size, 3), directions, slice index, slices and the dense reference
    (6561, size, size, 3), or None without ``reference``."""
    from btfscan.simulate._sparse import _MaterialSource, choose_azimuths, slice_directions

    slices = rig_slices(arm_offset=float(arm_offset))
    src = _MaterialSource(material, int(size), 0.0747, getattr(material, "name", "material"))
    scan = np.arange(360.0)
    bright = src.brightness(np.concatenate([s.directions(scan) for s in slices])).reshape(len(slices), 360)
    dirs, idx = slice_directions(slices, [choose_azimuths(b) for b in bright])
    samples = np.asarray(material.evaluate(dirs, size=int(size)), dtype=np.float32)
    ref = np.asarray(material.evaluate(btf_directions(), size=int(size)), dtype=np.float32) if reference else None
    return samples, dirs, idx, slices, ref


def score(ref: NDArray, rec: NDArray, targets: NDArray | None = None) -> dict[str, float]:
    """Linear PSNR (mean over images of per-image PSNR, peak 1) overall and per elevation group."""
    t = btf_directions() if targets is None else targets
    mse = np.mean((np.asarray(rec, np.float64) - np.asarray(ref, np.float64)) ** 2, axis=(1, 2, 3))
    p = psnr_from_mse(mse)
    out = {"psnr_linear_db": float(np.mean(p))}
    g = elevation_group(t[:, 0], t[:, 2])
    for k, name in enumerate(GROUPS):
        out[f"psnr_linear_{name}_db"] = float(np.mean(p[g == k])) if np.any(g == k) else float("nan")
    return out


def compare_methods(
    samples: NDArray,
    ref: NDArray,
    *,
    directions: NDArray,
    slice_index: NDArray,
    slices: Sequence,
    methods: Sequence[tuple[str, str, dict]] = DEFAULT_METHODS,
    cosine: bool = False,
) -> dict[str, dict[str, float]]:
    """Score every (label, method, options) row; adds ``seconds`` (process CPU time) per row."""
    res = {}
    for label, name, opts in methods:
        p = prepare(name, slice_directions=directions, slice_index=slice_index, slices=slices, cosine=cosine, **opts)
        t0 = time.process_time()
        rec = p.apply(samples)
        row = score(ref, rec)
        row["cpu_seconds"] = time.process_time() - t0
        res[label] = row
    return res


def compare_materials(
    names: Sequence[str] | None = None,
    *,
    size: int = 16,
    arm_offset: float = DEFAULT_ARM_OFFSET_DEG,
    methods: Sequence[tuple[str, str, dict]] = DEFAULT_METHODS,
    cosine: bool = False,
    seed: int = 0,
) -> dict[str, dict[str, dict[str, float]]]:
    """{material: {label: scores}} for reference materials (default: the seven textured ones)."""
    from btfscan.materials import get_material, list_materials

    if names is None:
        names = [n for n, d in list_materials() if not d.startswith("analytic")]
    out = {}
    for n in names:
        m = get_material(n, seed=seed)
        samples, dirs, idx, slices, ref = material_samples(m, size=size, arm_offset=arm_offset)
        out[n] = compare_methods(samples, ref, directions=dirs, slice_index=idx, slices=slices, methods=methods,
                                 cosine=cosine)
    return out

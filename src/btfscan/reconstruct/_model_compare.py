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
from btfscan.evaluate._metrics import image_errors, psnr_from_mse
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
    """PSNR (linear and sRGB: mean over images of per-image PSNR, peak 1) and SSIM, overall and
    per elevation group, as ``btfscan evaluate`` defines them."""
    t = btf_directions() if targets is None else targets
    mse_s, mse_l, ssim = image_errors(np.asarray(ref, np.float32), np.asarray(rec, np.float32), ssim=True)
    p_l = psnr_from_mse(mse_l)
    p_s = psnr_from_mse(mse_s)
    out = {"psnr_linear_db": float(np.mean(p_l)), "psnr_db": float(np.mean(p_s)), "ssim": float(np.mean(ssim))}
    g = elevation_group(t[:, 0], t[:, 2])
    for k, name in enumerate(GROUPS):
        sel = g == k
        out[f"psnr_linear_{name}_db"] = float(np.mean(p_l[sel])) if np.any(sel) else float("nan")
        out[f"psnr_{name}_db"] = float(np.mean(p_s[sel])) if np.any(sel) else float("nan")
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


def population_samples(*, count_per_kind: int = 8, seed: int = 3, arm_offset: float = DEFAULT_ARM_OFFSET_DEG):
    """The analytic population as a (S, kinds, count, 3) "image" set, its geometry and reference."""
    from btfscan.reconstruct._model_population import KINDS, evaluate_population, population, rig_sample_directions

    dirs, idx = rig_sample_directions(arm_offset=arm_offset)
    pop = population(count_per_kind, seed=seed)
    x = evaluate_population(pop, dirs).reshape(len(dirs), len(KINDS), count_per_kind, 3)
    ref = evaluate_population(pop, btf_directions()).reshape(-1, len(KINDS), count_per_kind, 3)
    return x, dirs, idx, rig_slices(arm_offset=arm_offset), ref


COMPARE_METHODS: tuple[tuple[str, str, dict], ...] = (
    ("isotropic", "isotropic", {}),
    ("additive", "additive", {}),
    ("multiplicative", "multiplicative", {}),
    ("model", "model", {}),
)


def main(argv: list[str] | None = None) -> int:
    """Rerunnable comparison (issue 5 item 3): ``python -m btfscan.reconstruct._model_compare``."""
    import argparse
    import json

    ap = argparse.ArgumentParser(description="Compare reconstruction methods against exact references.")
    ap.add_argument("--size", type=int, default=12, help="texel crop side of each material (default 12)")
    ap.add_argument("--alpha", type=float, nargs="+", default=[90.0, 120.0, 180.0], help="arm offsets α (degrees)")
    ap.add_argument("--materials", nargs="*", default=None, help="material names (default: the seven textured ones)")
    ap.add_argument("--no-population", action="store_true", help="skip the analytic population")
    ap.add_argument("--out", default=None, help="write the full results as JSON here")
    args = ap.parse_args(argv)
    from btfscan.materials import get_material, list_materials

    names = args.materials or [n for n, d in list_materials() if not d.startswith("analytic")]
    methods = [(f"{lab}{'+cos' if cos else ''}", m, o, cos) for lab, m, o in COMPARE_METHODS for cos in (False, True)]
    results: dict = {}
    for alpha in args.alpha:
        sets = {}
        for n in names:
            s, d, k, sl, ref = material_samples(get_material(n), size=args.size, arm_offset=alpha)
            sets[n] = (s, d, k, sl, ref)
        if not args.no_population:
            sets["population"] = population_samples(arm_offset=alpha)
        for n, (s, d, k, sl, ref) in sets.items():
            row = {}
            for lab, m, o, cos in methods:
                row[lab] = compare_methods(s, ref, directions=d, slice_index=k, slices=sl, methods=[(lab, m, o)],
                                           cosine=cos)[lab]
            results.setdefault(f"alpha_{alpha:g}", {})[n] = row
            print(f"α={alpha:g} {n:12s} " + " ".join(f"{lab}:{v['psnr_linear_db']:.2f}" for lab, v in row.items()),
                  flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)
    # markdown summary: linear PSNR / sRGB PSNR / SSIM, mean over the materials, per α and method
    print("\n| α | method | PSNR lin | PSNR sRGB | SSIM | lin measured | lin interpolated | lin extrapolated |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for akey, per in results.items():
        mats = [n for n in per if n != "population"]
        for lab, *_ in methods:
            vals = {q: float(np.mean([per[n][lab][q] for n in mats])) for q in per[mats[0]][lab] if q != "cpu_seconds"}
            print(f"| {akey[6:]} | {lab} | {vals['psnr_linear_db']:.2f} | {vals['psnr_db']:.2f} | {vals['ssim']:.3f} | "
                  f"{vals['psnr_linear_measured_db']:.2f} | {vals['psnr_linear_interpolated_db']:.2f} | "
                  f"{vals['psnr_linear_extrapolated_db']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

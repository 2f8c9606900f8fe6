"""In-memory comparison of reconstruction methods against a dense reference (docs/model.md).

For a reference material (``btfscan.materials``) or the analytic population of
the analytic population (``btfscan.studies``), the 240 sparse slice samples are
taken exactly as ``btfscan sparse`` takes them (paper §IV-C: 24 azimuths at
15° + the two brightest + four beside them, per slice), every method
reconstructs the 6561 UTIA outputs, and each is scored against the exact
reference values: PSNR on linear values, the mean over images of per-image
PSNR with peak 1, capped at 100 dB (the ``psnr_linear_db`` of
``btfscan evaluate``), overall and by elevation group (measured, interpolated,
extrapolated).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from btfscan.geometry import DEFAULT_ARM_OFFSET_DEG, MEASURED_ELEVATIONS_DEG, btf_directions, rig_slices
from btfscan.io import write_markdown_block
from btfscan.materials import get_material, list_materials
from btfscan.reconstruct import prepare
from btfscan.studies._population import KINDS, evaluate_population, population, rig_sample_directions
from btfscan.studies._samples import (
    check_settings,
    material_sample_sets,
    material_samples,
    numba_threads,
    score,
)

#: (label, method, options) rows of the default comparison.
DEFAULT_METHODS: tuple[tuple[str, str, dict], ...] = (
    ("isotropic", "isotropic", {}),
    ("additive", "additive", {}),
    ("model", "model", {}),
    ("model-noresidual", "model", {"residual": False}),
)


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
    dirs, idx = rig_sample_directions(arm_offset=arm_offset)
    pop = population(count_per_kind, seed=seed)
    x = evaluate_population(pop, dirs).reshape(len(dirs), len(KINDS), count_per_kind, 3)
    ref = evaluate_population(pop, btf_directions()).reshape(-1, len(KINDS), count_per_kind, 3)
    return x, dirs, idx, rig_slices(arm_offset=arm_offset), ref


def compare_population(
    *,
    count_per_kind: int = 200,
    seed: int = 3,
    arm_offset: float = DEFAULT_ARM_OFFSET_DEG,
    methods: Sequence[tuple[str, str, dict]] = (("additive", "additive", {}), ("model", "model", {})),
    threads: int | None = 1,
) -> dict[str, dict[str, dict[str, float]]]:
    """{family or "all": {label: scores}} of every method on the analytic population, per family of
    :data:`KINDS` and over all texels: :func:`score` without SSIM (the texels are not an image), so
    ``psnr_linear_global_db`` is the PSNR of the total MSE over the family's texels and all 6561 images.
    """
    x, d, k, sl, ref = population_samples(count_per_kind=count_per_kind, seed=seed, arm_offset=arm_offset)
    out: dict[str, dict[str, dict[str, float]]] = {kind: {} for kind in (*KINDS, "all")}
    with numba_threads(threads):
        for label, name, opts in methods:
            rec = prepare(name, slice_directions=d, slice_index=k, slices=sl, **opts).apply(x)
            for j, kind in enumerate(KINDS):
                out[kind][label] = score(ref[:, j : j + 1], rec[:, j : j + 1], ssim=False)
            out["all"][label] = score(ref, rec, ssim=False)
    return out


COMPARE_METHODS: tuple[tuple[str, str, dict], ...] = (
    ("isotropic", "isotropic", {}),
    ("additive", "additive", {}),
    ("multiplicative", "multiplicative", {}),
    ("model", "model", {}),
)


#: Materials the ``model`` method's settings were tuned on (residual extrapolation, R² blend, roughness
#: bound, robust scale; docs/model.md). The other reference materials are reported as held out.
TUNED_MATERIALS: tuple[str, ...] = ("fabric03", "fabric38", "leather01")

#: Markers delimiting the generated comparison in a Markdown file (``--out docs/model.md``).
BEGIN_MARK = "<!-- compare-methods:begin (generated by btfscan compare-methods) -->"
END_MARK = "<!-- compare-methods:end -->"


def run_comparison(
    materials: Sequence[str] | None = None,
    *,
    size: int = 12,
    alphas: Sequence[float] = (90.0, 120.0, 180.0),
    population: bool = True,
    methods: Sequence[tuple[str, str, dict]] = COMPARE_METHODS,
    cosine: Sequence[bool] = (False, True),
    seed: int = 0,
    log=None,
    threads: int | None = 1,
) -> dict[str, Any]:
    """Every method (with and without cosine handling) on every material and the analytic population at
    every α, scored against the exact reference: {"settings", "results": {"alpha_A": {set: {label: scores}}}}.
    """
    names = list(materials) if materials else [n for n, d in list_materials() if not d.startswith("analytic")]
    al, _, names, _ = check_settings(alphas, [MEASURED_ELEVATIONS_DEG], names, [m for _, m, _ in methods], size)
    rows = [(f"{lab}{'+cos' if c else ''}", m, o, c) for lab, m, o in methods for c in cosine]
    results: dict[str, dict] = {f"alpha_{a:g}": {} for a in al}
    t0 = time.perf_counter()

    def run_set(akey, n, s, d, k, sl, ref):
        row = {}
        for lab, m, o, c in rows:
            row[lab] = compare_methods(s, ref, directions=d, slice_index=k, slices=sl, methods=[(lab, m, o)],
                                       cosine=c)[lab]
        results[akey][n] = row
        if log:
            log(f"α={akey[6:]} {n:12s} " + " ".join(f"{lb}:{v['psnr_linear_db']:.2f}" for lb, v in row.items())
                + f"  ({time.perf_counter() - t0:.0f} s)")

    with numba_threads(threads):
        for n in names:
            mat = get_material(n, seed=seed)
            ref = np.asarray(mat.evaluate(btf_directions(), size=int(size)), dtype=np.float32)
            for a, (s, d, k, sl) in zip(al, material_sample_sets(mat, size=int(size), arm_offsets=al)):
                run_set(f"alpha_{a:g}", n, s, d, k, sl, ref)
        if population:
            for a in al:
                run_set(f"alpha_{a:g}", "population", *population_samples(arm_offset=a))
    return {"settings": {"materials": names, "tuned": [n for n in names if n in TUNED_MATERIALS],
                         "held_out": [n for n in names if n not in TUNED_MATERIALS], "size": int(size),
                         "alphas": al, "population": bool(population), "labels": [r[0] for r in rows],
                         "seed": int(seed)},
            "results": results, "seconds": time.perf_counter() - t0}


def _mean(per: dict, names: Sequence[str], lab: str, q: str) -> float:
    v = [per[n][lab][q] for n in names if n in per]
    return float(np.mean(v)) if v else float("nan")


def comparison_markdown(res: dict[str, Any]) -> str:
    """Summary table (tuned / held-out / population), and the cases where ``model`` loses."""
    st, results = res["settings"], res["results"]
    tuned, held = st["tuned"], st["held_out"]
    f = lambda v, n=2: "–" if not math.isfinite(v) else f"{v:.{n}f}"  # noqa: E731
    out = [f"Materials tuned on: {', '.join(tuned) or '(none)'}; held out: {', '.join(held) or '(none)'}. "
           f"{st['size']}×{st['size']} texels; means over materials of the mean-over-images PSNR "
           "(\"global\": of the PSNR of the total MSE over all images and texels of each set); "
           "SSIM on sRGB; groups of `btfscan evaluate` (measured, interpolated, extrapolated).", "",
           "| α | method | tuned lin | held-out lin | held-out sRGB | held-out SSIM | held-out lin meas. | "
           f"held-out lin interp. | held-out lin extrap. | all {len(st['materials'])} lin | "
           f"all {len(st['materials'])} lin global | all {len(st['materials'])} sRGB | population lin | "
           "population lin global |",
           "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for akey, per in results.items():
        for lab in st["labels"]:
            pop = per.get("population", {}).get(lab, {}).get("psnr_linear_db", float("nan"))
            popg = per.get("population", {}).get(lab, {}).get("psnr_linear_global_db", float("nan"))
            out.append(
                f"| {akey[6:]} | {lab} | {f(_mean(per, tuned, lab, 'psnr_linear_db'))} | "
                f"{f(_mean(per, held, lab, 'psnr_linear_db'))} | {f(_mean(per, held, lab, 'psnr_db'))} | "
                f"{f(_mean(per, held, lab, 'ssim'), 3)} | {f(_mean(per, held, lab, 'psnr_linear_measured_db'))} | "
                f"{f(_mean(per, held, lab, 'psnr_linear_interpolated_db'))} | "
                f"{f(_mean(per, held, lab, 'psnr_linear_extrapolated_db'))} | "
                f"{f(_mean(per, st['materials'], lab, 'psnr_linear_db'))} | "
                f"{f(_mean(per, st['materials'], lab, 'psnr_linear_global_db'))} | "
                f"{f(_mean(per, st['materials'], lab, 'psnr_db'))} | {f(pop)} | {f(popg)} |")
    # per-material linear PSNR
    sets = list(st["materials"]) + (["population"] if st["population"] else [])
    out += ["", "Linear PSNR per material (* = tuned on):", "",
            "| α | method | " + " | ".join(n + ("*" if n in tuned else "") for n in sets) + " |",
            "|---|---|" + "---:|" * len(sets)]
    for akey, per in results.items():
        for lab in st["labels"]:
            out.append(f"| {akey[6:]} | {lab} | " + " | ".join(f(per[n][lab]["psnr_linear_db"]) for n in sets) + " |")
    out += ["", "Global linear PSNR (of the total MSE) per material:", "",
            "| α | method | " + " | ".join(n + ("*" if n in tuned else "") for n in sets) + " |",
            "|---|---|" + "---:|" * len(sets)]
    for akey, per in results.items():
        for lab in st["labels"]:
            out.append(f"| {akey[6:]} | {lab} | "
                       + " | ".join(f(per[n][lab].get("psnr_linear_global_db", float("nan"))) for n in sets) + " |")
    # where model loses
    worse = []
    for akey, per in results.items():
        for c in ("", "+cos"):
            mlab = f"model{c}"
            if mlab not in st["labels"]:
                continue
            linear = [lb for lb in st["labels"] if lb.endswith(c) and not lb.startswith("model")
                      and (c or "+cos" not in lb)]
            for n in sets:
                bits = []
                for q, qn in (("psnr_linear_db", "linear"), ("psnr_db", "sRGB"), ("ssim", "SSIM")):
                    mv = per[n][mlab][q]
                    best = max(linear, key=lambda lb: per[n][lb][q], default=None)
                    nd = 3 if q == "ssim" else 2
                    if best is not None and per[n][best][q] > mv + (0.005 if q == "ssim" else 0.05):
                        bits.append(f"{qn} {f(mv, nd)} vs {best} {f(per[n][best][q], nd)} "
                                    f"(−{f(per[n][best][q] - mv, nd)})")
                if bits:
                    worse.append(f"- α = {akey[6:]}°, {n}{' (held out)' if n in held else ''}, {mlab}: "
                                 + "; ".join(bits))
    out += ["", "Where `model` is worse than the best linear method with the same cosine setting "
            "(by > 0.05 dB or > 0.005 SSIM):", ""] + (worse or ["- nowhere"])
    return "\n".join(out) + "\n"


def update_markdown(path, body: str, *, heading: str = "### Generated comparison (`btfscan compare-methods`)",
                    command: str | None = None) -> None:
    """Replace the generated block between :data:`BEGIN_MARK` and :data:`END_MARK` in ``path`` (append a
    new section with ``heading`` when the markers are absent)."""
    text = "\n" + (f"    {command}\n\n" if command else "") + body
    write_markdown_block(path, text, start=BEGIN_MARK, end=END_MARK, heading=heading)

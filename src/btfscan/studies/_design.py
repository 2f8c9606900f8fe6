"""Rig design study (docs/model.md): reconstruction quality against the arm offset α.

For each reference material the sparse slice samples are taken exactly as
``btfscan sparse`` takes them (:func:`btfscan.studies.material_sample_sets`,
one batched brightness scan for all α), reconstructed in memory by the chosen
method(s) and scored against the exact dense reference (computed once per
material: it does not depend on the rig). Optionally the two measured
elevations are swept too (pairs such as 30/65, 25/60, 35/70).

The recommended α is, for the first method at the first elevation pair, the
**largest α whose mean linear PSNR (over the materials) is within ``tolerance_db``
(default 0.2 dB) of the best**: differences that small are below what a 12-texel
crop resolves, and a larger offset keeps the light arm further from the camera
arm (clearance, no light occluded by the camera, no near-retro-reflective
configurations a real rig cannot build). The α with the highest mean (``best_alpha``),
the sRGB PSNR and the margin are reported beside it.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from btfscan._errors import BtfscanError
from btfscan.geometry import MEASURED_ELEVATIONS_DEG, btf_directions
from btfscan.materials import get_material
from btfscan.reconstruct import prepare
from btfscan.studies._samples import check_settings, material_sample_sets, numba_threads, score

#: α values swept by default (degrees).
DEFAULT_ALPHAS: tuple[float, ...] = tuple(float(a) for a in range(60, 181, 15))
#: Elevation pairs swept by ``--elevations``.
DEFAULT_ELEVATION_PAIRS: tuple[tuple[float, float], ...] = (MEASURED_ELEVATIONS_DEG, (25.0, 60.0), (35.0, 70.0), (30.0, 60.0))
METRICS = ("psnr_linear_db", "psnr_db", "ssim")


def design_study(
    alphas: Sequence[float] = DEFAULT_ALPHAS,
    *,
    elevation_pairs: Sequence[tuple[float, float]] = (MEASURED_ELEVATIONS_DEG,),
    materials: Sequence[str] | None = None,
    methods: Sequence[str] = ("model",),
    cosine: bool = True,
    size: int = 12,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
    threads: int | None = 1,
    tolerance_db: float = 0.2,
) -> dict[str, Any]:
    """Sweep α (and elevation pairs) over reference materials; one row per (elevations, method, α).

    Each row: ``alpha``, ``elevations``, ``method``, ``cosine``, ``per_material`` {name: scores}
    and the means over materials of ``psnr_linear_db``, ``psnr_db``, ``ssim`` and of the per-group
    linear PSNRs (numba on ``threads`` threads: 1 is fastest for these small
    crops). The result also holds ``recommended`` (see the module docstring) and the settings.
    """
    al, pairs, names, meths = check_settings(alphas, elevation_pairs, materials, methods, size)
    t0 = time.perf_counter()
    per: dict[tuple, dict[str, dict]] = {}
    with numba_threads(threads):
        for name in names:
            mat = get_material(name, seed=seed)
            ref = np.asarray(mat.evaluate(btf_directions(), size=int(size)), dtype=np.float32)
            for el in pairs:
                sets = material_sample_sets(mat, size=int(size), arm_offsets=al, elevations=el)
                for a, (x, d, k, sl) in zip(al, sets):
                    for m in meths:
                        p = prepare(m, slice_directions=d, slice_index=k, slices=sl, cosine=bool(cosine))
                        per.setdefault((el, m, a), {})[name] = score(ref, p.apply(x), elevations=el)
            if log:
                log(f"{name}: done ({time.perf_counter() - t0:.0f} s)")
    rows = []
    for el in pairs:
        for m in meths:
            for a in al:
                pm = per[(el, m, a)]
                keys = next(iter(pm.values())).keys()
                mean = {q: float(np.mean([pm[n][q] for n in names])) for q in keys}
                rows.append({"alpha": a, "elevations": list(el), "method": m, "cosine": bool(cosine),
                             **mean, "per_material": pm})
    first = [r for r in rows if r["method"] == meths[0] and tuple(r["elevations"]) == pairs[0]]
    top = max(first, key=lambda r: r["psnr_linear_db"])
    tol = float(tolerance_db)
    if not (math.isfinite(tol) and tol >= 0):
        raise BtfscanError(f"tolerance must be a finite number ≥ 0 dB, got {tolerance_db!r}")
    pick = max((r for r in first if r["psnr_linear_db"] >= top["psnr_linear_db"] - tol), key=lambda r: r["alpha"])
    rec = {"alpha": pick["alpha"], "elevations": pick["elevations"], "method": meths[0],
           "psnr_linear_db": pick["psnr_linear_db"], "psnr_db": pick["psnr_db"], "ssim": pick["ssim"],
           "tolerance_db": tol, "best_alpha": top["alpha"], "best_psnr_linear_db": top["psnr_linear_db"],
           "margin_db": pick["psnr_linear_db"] - top["psnr_linear_db"],
           "best_srgb_alpha": max(first, key=lambda r: r["psnr_db"])["alpha"]}
    if len(pairs) > 1:
        allm = [r for r in rows if r["method"] == meths[0]]
        b2 = max(allm, key=lambda r: r["psnr_linear_db"])
        rec["best_elevations"] = {"alpha": b2["alpha"], "elevations": b2["elevations"],
                                  "psnr_linear_db": b2["psnr_linear_db"], "psnr_db": b2["psnr_db"]}
    return {"settings": {"alphas": al, "elevation_pairs": [list(p) for p in pairs], "materials": names,
                         "methods": meths, "cosine": bool(cosine), "size": int(size), "seed": int(seed)},
            "rows": rows, "recommended": rec, "seconds": time.perf_counter() - t0}


def design_markdown(result: dict[str, Any]) -> str:
    """The study as a Markdown table (means over materials) plus per-material linear PSNR and the choice."""
    st, rows, rec = result["settings"], result["rows"], result["recommended"]
    cos = "+cos" if st["cosine"] else ""
    lines = ["| elevations | method | α | PSNR lin | PSNR lin global | PSNR sRGB | SSIM | lin measured | "
             "lin interpolated | lin extrapolated |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    f = lambda v, n=2: "–" if v is None or not math.isfinite(v) else f"{v:.{n}f}"  # noqa: E731
    for r in rows:
        lines.append(f"| {r['elevations'][0]:g}/{r['elevations'][1]:g} | {r['method']}{cos} | {r['alpha']:g} | "
                     f"{f(r['psnr_linear_db'])} | {f(r.get('psnr_linear_global_db', float('nan')))} | "
                     f"{f(r['psnr_db'])} | {f(r['ssim'], 3)} | "
                     f"{f(r['psnr_linear_measured_db'])} | {f(r['psnr_linear_interpolated_db'])} | "
                     f"{f(r['psnr_linear_extrapolated_db'])} |")
    names = st["materials"]
    lines += ["", "Linear PSNR per material:", "",
              "| elevations | method | α | " + " | ".join(names) + " |",
              "|---|---|---:|" + "---:|" * len(names)]
    for r in rows:
        lines.append(f"| {r['elevations'][0]:g}/{r['elevations'][1]:g} | {r['method']}{cos} | {r['alpha']:g} | "
                     + " | ".join(f(r["per_material"][n]["psnr_linear_db"]) for n in names) + " |")
    lines += ["", f"Recommended α = {rec['alpha']:g}° ({rec['method']}{cos}, elevations "
              f"{rec['elevations'][0]:g}/{rec['elevations'][1]:g}: mean PSNR {rec['psnr_linear_db']:.2f} dB linear, "
              f"{rec['psnr_db']:.2f} dB sRGB, SSIM {rec['ssim']:.3f}): the largest α within "
              f"{rec['tolerance_db']:g} dB of the best mean linear PSNR ({rec['best_psnr_linear_db']:.2f} dB at "
              f"α = {rec['best_alpha']:g}°; {rec['margin_db']:+.2f} dB); best sRGB PSNR at "
              f"α = {rec['best_srgb_alpha']:g}°."]
    if "best_elevations" in rec:
        b = rec["best_elevations"]
        lines.append(f"Best over all elevation pairs: {b['elevations'][0]:g}/{b['elevations'][1]:g} at "
                     f"α = {b['alpha']:g}° ({b['psnr_linear_db']:.2f} dB linear, {b['psnr_db']:.2f} dB sRGB).")
    return "\n".join(lines) + "\n"


def design_plot(result: dict[str, Any], path: Path) -> Path:
    """Mean PSNR (linear, solid; sRGB, dashed) against α, one line pair per (elevations, method)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st, rows, rec = result["settings"], result["rows"], result["recommended"]
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    cos = "+cos" if st["cosine"] else ""
    for k, (el, m) in enumerate((tuple(p), m) for p in st["elevation_pairs"] for m in st["methods"]):
        rr = [r for r in rows if tuple(r["elevations"]) == el and r["method"] == m]
        a = [r["alpha"] for r in rr]
        c = f"C{k % 10}"
        lab = f"{m}{cos}, {el[0]:g}/{el[1]:g}°"
        ax.plot(a, [r["psnr_linear_db"] for r in rr], "o-", color=c, label=f"{lab} linear")
        ax.plot(a, [r["psnr_db"] for r in rr], "s--", color=c, alpha=0.7, label=f"{lab} sRGB")
    ax.axvline(rec["alpha"], color="k", lw=0.8, ls=":")
    ax.set_xlabel("arm offset α (degrees)")
    ax.set_ylabel(f"mean PSNR over {len(st['materials'])} materials (dB)")
    ax.set_title(f"Rig design study ({st['size']}×{st['size']} texels; chosen α = {rec['alpha']:g}°)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def write_design(result: dict[str, Any], out_dir: Path, *, plot: Path | None = None,
                 command: str | None = None) -> dict[str, Path]:
    """Write ``design-study.md``, ``design-study.json`` and the plot (default ``design-study.png``) into
    ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = design_markdown(result)
    if command:
        md = f"    {command}\n\n" + md
    paths = {"markdown": out / "design-study.md", "json": out / "design-study.json",
             "plot": Path(plot) if plot else out / "design-study.png"}
    paths["markdown"].write_text(md)
    data = dict(result, command=command)
    paths["json"].write_text(json.dumps(data, indent=1))
    design_plot(result, paths["plot"])
    return paths

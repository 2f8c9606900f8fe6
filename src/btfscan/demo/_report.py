"""The demo's report: one self-contained HTML page with the paper's figures (images inlined as PNG).

Sections per material: the paper's Fig. 6 (renderings of the reference, of the
reconstruction from the sparse reference slices and of the one from the capture,
with PSNR / SSIM / FLIP), the mean ABRDF unwrapped as in Fig. 1-b, the captured
images as in Fig. 5, the processing report's key pictures, the accuracy against
the simulator's truth, the tiles and the stage times next to the paper's
(paper §IV-C "Timings", §V).
"""

from __future__ import annotations

import base64
import html
import io
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from btfscan.colour import srgb_encode

SECTIONS = ("fig6", "abrdf", "captured", "processing", "accuracy", "tiles", "times")
_TITLES = {
    "fig6": "Renderings: reference, sparse reference, capture (paper Fig. 6)",
    "abrdf": "Mean ABRDF, 81 views × 81 lights (paper Fig. 1-b)",
    "captured": "Captured images (paper Fig. 5)",
    "processing": "Processing report: key pictures",
    "accuracy": "Processing accuracy against the simulator's truth",
    "tiles": "Seamless tiles (paper §IV-C)",
    "times": "Time of every stage, next to the paper's",
}


def png_data(image: NDArray, *, exposure: float = 1.0, scale: int = 1, linear: bool = True) -> str:
    """A ``data:`` URI of an 8-bit PNG of ``image`` (H, W, 3): sRGB of linear values × ``exposure``."""
    x = np.asarray(image, np.float32)
    x = srgb_encode(x, exposure=exposure) if linear else np.clip(x, 0, 1)
    img = Image.fromarray(np.round(x * 255).astype(np.uint8))
    if scale > 1:
        img = img.resize((img.width * scale, img.height * scale), Image.NEAREST)
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def file_data(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode("ascii")


def mean_abrdf(path: str | os.PathLike) -> NDArray[np.float32]:
    """The mean over texels of each image of a UTIA-sampled BTF, as an (81, 81, 3) image.

    Rows are the view directions and columns the light directions, both in the
    order of the UTIA sampling (paper Fig. 1-b; ``docs/conventions.md``, "The UTIA
    81 sampling and the 81×81 BTF order").
    """
    from btfscan.io import open_imageset

    s = open_imageset(path)
    if s.n_images != 81 * 81:
        raise ValueError(f"{path}: expected 6561 images on the UTIA sampling, got {s.n_images}")
    step = int(s.images.chunks[0])
    means = np.concatenate([np.asarray(s.images[n:n + step], np.float32).mean(axis=(1, 2))
                            for n in range(0, s.n_images, step)])
    return means.reshape(81, 81, 3)


def captured_grid(path: str | os.PathLike, *, per_slice: int = 6, crop: int = 96, gap: int = 4) -> NDArray:
    """Images of a slice set, one row per slice, ``per_slice`` evenly spread frames (paper Fig. 5)."""
    from btfscan.io import open_imageset

    s = open_imageset(path)
    H, W = s.height, s.width
    c = min(crop, H, W)
    r0, c0 = (H - c) // 2, (W - c) // 2
    rows = []
    for k in range(int(s.slice_index.max()) + 1):
        idx = np.nonzero(s.slice_index == k)[0]
        pick = idx[np.linspace(0, len(idx) - 1, per_slice).round().astype(int)]
        ims = [np.asarray(s.images[int(i), r0:r0 + c, c0:c0 + c], np.float32) for i in pick]
        row = np.concatenate([np.pad(im, ((0, 0), (0, gap), (0, 0)), constant_values=1.0) for im in ims], axis=1)
        rows.append(np.pad(row, ((0, gap), (0, 0), (0, 0)), constant_values=1.0))
    return np.concatenate(rows, axis=0)


def _auto_exposure(*images: NDArray, white: float = 0.95) -> float:
    """The exposure that maps the 99.5th percentile of ``images`` to ``white`` (within ×0.25 to ×8)."""
    v = np.concatenate([np.asarray(im, np.float32).ravel() for im in images])
    hi = float(np.percentile(v, 99.5)) if v.size else 1.0
    return 1.0 if hi <= 0 else min(8.0, max(0.25, white / hi))


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "–"
    if isinstance(v, (float, np.floating)):
        return f"{v:.{nd}f}"
    return html.escape(str(v))


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], nd: int = 2) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c, nd)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _figure(src: str, caption: str, width: int | None = None) -> str:
    w = f" width='{width}'" if width else ""
    return (f"<figure><img src='{src}'{w} alt='{html.escape(caption)}'>"
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


_LABELS = {"reference": "reference (dense 81×81)", "sparse": "sparse reference (240 slice images)",
           "captured": "capture (8 simulated videos, processed)"}


def _label(name: str) -> str:
    path, _, method = name.partition("-")
    return _LABELS.get(path, path) + (f", {method}" if method else "")


def _section(key: str, mat: str, body: str) -> str:
    return f"<section id='{key}-{mat}' data-section='{key}'><h2>{html.escape(mat)}: {_TITLES[key]}</h2>{body}</section>"


def material_sections(r: dict[str, Any]) -> str:
    """The HTML sections of one material's results (see :func:`btfscan.demo.run_material`)."""
    mat = r["material"]
    renders = r["renders"]
    out = []
    # --- Fig. 6 -----------------------------------------------------------------------------------------
    # renderings a little below white: the sRGB curve flattens the texture's contrast near 1
    exp = _auto_exposure(renders["reference"], white=0.75)
    methods = r["settings"]["methods"]
    zoom = max(1, 256 // max(renders["reference"].shape[:2]))
    figs = []
    for m in methods:
        row = [_figure(png_data(renders["reference"], exposure=exp, scale=zoom), _label("reference"))]
        for p in ("sparse", "captured"):
            name = f"{p}-{m}"
            mt = r["rendering_metrics"][name]
            row.append(_figure(png_data(renders[name], exposure=exp, scale=zoom),
                               f"{_label(name)}: PSNR {mt['psnr_db']:.2f} dB, SSIM {mt['ssim']:.3f}, "
                               f"FLIP {mt['flip']:.3f}"))
        figs.append(f"<h3>{html.escape(m)}</h3><div class='row'>{''.join(row)}</div>")
    rows = []
    for name, mt in r["rendering_metrics"].items():
        b = r["btf_metrics"].get(name, {})
        rows.append([_label(name), mt["psnr_db"], mt["psnr_linear_db"], mt["ssim"], mt["flip"],
                     b.get("psnr_db"), b.get("ssim")])
    table = _table(["against the reference", "rendering PSNR sRGB (dB)", "PSNR linear (dB)", "SSIM", "FLIP",
                    "BTF PSNR sRGB (dB)", "BTF SSIM"], rows, nd=3)
    out.append(_section("fig6", mat, "".join(figs) + "<p>Same shape, light and camera "
                        f"({html.escape(r['settings']['scene'])}), exposure ×{exp:.2f}; FLIP stands in for the "
                        "paper's VDP2 (0 = identical). BTF metrics: every image of the tile against the reference "
                        "tile.</p>" + table))
    # --- Fig. 1-b ---------------------------------------------------------------------------------------
    ab = {name: mean_abrdf(path) for name, path in r["paths"].items()
          if name == "reference" or name.startswith(("sparse-", "captured-"))}
    exp_ab = _auto_exposure(ab["reference"])
    figs = "".join(_figure(png_data(a, exposure=exp_ab, scale=4), _label(n)) for n, a in ab.items())
    out.append(_section("abrdf", mat, f"<div class='row'>{figs}</div><p>Each pixel is the mean over the tile's "
                        "texels of one image: rows are the 81 view directions, columns the 81 light directions, "
                        "in the order of the UTIA sampling (θ rings 0°, 15°, …, 75°); "
                        f"exposure ×{exp_ab:.2f}.</p>"))
    # --- Fig. 5 -----------------------------------------------------------------------------------------
    grid = captured_grid(r["paths"]["captured"])
    out.append(_section("captured", mat, _figure(png_data(grid, exposure=_auto_exposure(grid)),
                        "registered, calibrated images of the processed capture: one row per slice "
                        "(axial and diagonal, θ 30° and 65°), six frames each, the centre of the crop")))
    # --- processing report -------------------------------------------------------------------------------
    rep = Path(r["paths"]["report"])
    first = sorted(rep.glob("*_overlay.png"))
    picks = [(p, c) for p, c in [
        (first[0] if first else None, "a registered frame with the detected border (first slice)"),
        (Path(str(first[0]).replace("_overlay", "_angles")) if first else None, "directions of the slice's images"),
        (Path(str(first[0]).replace("_overlay", "_exposure")) if first else None, "exposure compensation"),
        (rep / "flat_fields.png", "flat fields"),
        (rep / "chart.png", "colour chart"),
    ] if p is not None and p.is_file()]
    figs = "".join(_figure(file_data(p), c, width=420) for p, c in picks)
    out.append(_section("processing", mat, f"<div class='row'>{figs}</div><p>The whole report: "
                        f"<code>{html.escape(str(rep))}/index.html</code>.</p>"))
    # --- accuracy ---------------------------------------------------------------------------------------
    acc, tgt = r["accuracy"], r["accuracy_targets"]
    keys = [k for k in ("theta_v_rms_deg", "phi_v_rms_deg", "theta_i_rms_deg", "phi_i_rms_deg", "corner_rms_px",
                        "height_error_mm", "exposure_residual_pct", "delta_e2000_mean") if k in acc]
    rows = [[k, acc[k], tgt.get(k), ("yes" if acc[k] <= tgt[k] else "NO") if k in tgt else "–"] for k in keys]
    note = ""
    if r.get("frames_per_slice", 900) < 900:
        note = (f"<p>This capture has {r['frames_per_slice']} frames a slice; the targets are meant for "
                "full-length captures (900 frames a slice).</p>")
    out.append(_section("accuracy", mat, _table(["metric", "value", "target", "within"], rows, nd=3) + note))
    # --- tiles ------------------------------------------------------------------------------------------
    rows = []
    for name, t in r["tiles"].items():
        b, a = t["seam_energy"]["before"], t["seam_energy"]["after"]
        per = " × ".join("none" if p is None else f"{p:.2f}" for p in t["period_texels"])
        rows.append([_label(name), f"{t['size'][0]}×{t['size'][1]}", f"({t['origin'][0]}, {t['origin'][1]})",
                     per, t["seam_method"], b["ratio"], a["ratio"]])
    tile_img = np.tile(np.asarray(renders_tile(r["paths"]["reference"]), np.float32), (3, 3, 1))
    out.append(_section("tiles", mat, _table(["set", "tile (texels)", "origin (row, col)", "period found (texels)",
                                               "seams", "seam energy, plain cut", "seam energy, after"], rows)
                        + "<p>Seam energy: mean squared step across the wrap-around edges over the same inside "
                          "the tile, on every image (1 = wraps like its interior).</p>"
                        + _figure(png_data(tile_img, exposure=_auto_exposure(tile_img), scale=4),
                                  "the reference tile repeated 3 × 3 (one image: light and view at 0°)")))
    # --- times ------------------------------------------------------------------------------------------
    st, pst = r["stage_times_s"], r["process_stage_times_s"]
    from btfscan.demo._run import PAPER_RECONSTRUCTION_S_PER_TEXEL, PAPER_TIMES_S as paper

    rows = [
        ["capture (virtual gantry)", st.get("simulate"), "≈ 6 min of videos", "simulated here"],
        ["decode (video scan)", pst.get("scan"), paper["decode"], "frames scanned at reduced size"],
        ["sharp frames", pst.get("select"), paper["sharp frames"], "frame selection"],
        ["registration and plane alignment", (pst.get("plane") or 0) + (pst.get("register+compensate") or 0),
         paper["registration"], "plane fit + registration, compensation"],
        ["colour, flat fields, write", sum(pst.get(k, 0.0) for k in ("colour", "flatten", "write")), None,
         "not timed in the paper"],
        ["tiling (captured slices)", st.get("tiling (capture)"), paper["tiling"], "features, period, seams, write"],
        ["reconstruction, s per texel", r["reconstruction_s_per_texel"], PAPER_RECONSTRUCTION_S_PER_TEXEL,
         "every method on the capture tile"],
        ["processing in all", pst.get("total"), 36 * 60.0, "paper: 36 min"],
    ]
    rows += [[f"demo: {k}", v, None, ""] for k, v in st.items() if k not in ("simulate", "tiling (capture)")]
    out.append(_section("times", mat, _table(["stage", "this run (s)", "paper (s)", "note"], rows, nd=2)))
    return "\n".join(out)


def renders_tile(path: str) -> NDArray[np.float32]:
    """The image at light and view (0°, 0°) of a BTF tile."""
    from btfscan.io import open_imageset

    s = open_imageset(path)
    return s.image(s.index_of(0.0, 0.0, 0.0, 0.0))


_STYLE = """
body{font-family:sans-serif;max-width:1400px;margin:1em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}
th{background:#eee}td:first-child{text-align:left}.row{display:flex;flex-wrap:wrap;gap:12px}
figure{margin:0}figcaption{font-size:85%;max-width:420px}img{image-rendering:pixelated}
section{border-top:2px solid #ccc;margin-top:1.5em}
"""


def summary_table(results: Sequence[dict[str, Any]]) -> str:
    """One row per material: the rendering metrics of each path and method against the reference."""
    names = [n for n in results[0]["rendering_metrics"]]
    header = ["material"] + [f"{_label(n)}: PSNR dB / SSIM / FLIP" for n in names] + ["time (s)"]
    rows = []
    for r in results:
        m = r["rendering_metrics"]
        rows.append([r["material"]] + [f"{m[n]['psnr_db']:.2f} / {m[n]['ssim']:.3f} / {m[n]['flip']:.3f}"
                                       for n in names] + [sum(r["stage_times_s"].values())])
    return _table(header, rows, nd=0)


def write_report(path: str | os.PathLike, results: Sequence[dict[str, Any]], *, total_s: float,
                 root: str | os.PathLike | None = None) -> Path:
    """Write the self-contained ``report.html`` of the demo's ``results`` (one per material).

    ``root`` is the demo folder; paths under it are shown relative to it.
    """
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>btfscan demo report</title>"
             f"<style>{_STYLE}</style></head><body><h1>btfscan demo</h1>"
             f"<p>Materials: {', '.join(html.escape(r['material']) for r in results)}; the whole demo took "
             f"{total_s:.0f} s. Every picture is linear RGB shown as sRGB.</p>"]
    if len(results) > 1:
        parts.append("<section id='summary' data-section='summary'><h2>Summary: renderings against the "
                     "reference (paper Fig. 6, the evaluation set)</h2>" + summary_table(results) + "</section>")
    for r in results:
        parts.append(material_sections(r))
    parts.append("</body></html>")
    text = "\n".join(parts)
    if root is not None:
        text = text.replace(str(Path(root)) + os.sep, "")
    p = Path(path)
    tmp = p.with_name(p.name + ".partial")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, p)
    return p

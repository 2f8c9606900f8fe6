"""Stage 8: the HTML processing report (``btfscan process --report DIR``)."""

from __future__ import annotations

import html
from pathlib import Path

import cv2
import numpy as np

from btfscan.colour import srgb_encode
from btfscan.geometry import circular_difference


def _png(path: Path, rgb_float_or_u8: np.ndarray, *, width: int | None = None) -> str:
    a = np.asarray(rgb_float_or_u8)
    if a.dtype != np.uint8:
        a = np.rint(srgb_encode(a) * 255).astype(np.uint8)
    if width is not None and a.shape[1] != width:
        h = int(round(a.shape[0] * width / a.shape[1]))
        a = cv2.resize(a, (width, h), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(path), a[..., ::-1] if a.ndim == 3 else a)
    return path.name


def write_report(out_dir, *, capture, results, camera, plane_fit, colour_matrix, chart_measured, chart_reference,
                 delta_e_before, delta_e_after, times, layout, undistorter, flat_span_pct=None,
                 lights=None, light_warnings=(), overwrite: bool = False) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from btfscan.process._frames import decode_frames

    from btfscan.io import commit_output, prepare_output

    final = Path(out_dir)
    out = prepare_output(final, force=overwrite, kind="report")  # written here, renamed at the end
    parts = ["<!doctype html><meta charset='utf-8'><title>btfscan process report</title>",
             "<style>body{font-family:sans-serif;max-width:1200px}img{margin:1px}td,th{padding:2px 8px}</style>",
             f"<h1>Processing report</h1><p>Capture: {html.escape(str(capture.root))}</p>"]
    # times
    parts.append("<h2>Stage times</h2><table><tr><th>stage</th><th>s</th></tr>")
    for k, v in times.items():
        parts.append(f"<tr><td>{html.escape(k)}</td><td>{v:.2f}</td></tr>")
    parts.append("</table>")
    # calibration and plane
    parts.append(f"<h2>Camera and sample plane</h2><p>K = {np.round(camera.K, 2).tolist()}, "
                 f"dist = {np.round(camera.dist, 4).tolist()}, RMS reprojection {camera.rms:.3f} px "
                 f"({camera.n_views} views)</p><p>Sample plane: {html.escape(str(plane_fit))}</p>")
    # the LEDs' directions (docs/lights.md)
    parts.append(_lights_html(capture, lights, light_warnings))
    # per slice: angles plot, thumbnails, overlay
    for r in results:
        name = r.entry.name
        parts.append(f"<h2>Slice {html.escape(name)}</h2>")
        for w in r.warnings:
            parts.append(f"<p style='color:#a40'>{html.escape(w)}</p>")
        m = np.asarray(r.measured)
        spec_dirs = np.asarray(r.directions)
        fig, ax = plt.subplots(1, 2, figsize=(9, 3))
        nominal_tv = r.entry.camera_elevation_deg
        ax[0].plot(m[:, 3], m[:, 2], "o", ms=3, label="θv measured")
        ax[0].axhline(nominal_tv, color="k", lw=0.8, label="θv nominal")
        ax[0].plot(m[:, 3], m[:, 0], "s", ms=3, label="θi (rig)")
        ax[0].set_xlabel("φv (deg)"), ax[0].set_ylabel("elevation (deg)"), ax[0].legend(fontsize=7)
        ax[1].plot(m[:, 3], circular_difference(spec_dirs[:, 3], m[:, 3]), "o", ms=3)
        ax[1].set_xlabel("φv measured (deg)"), ax[1].set_ylabel("grid − measured φv (deg)")
        fig.tight_layout()
        fig.savefig(out / f"{name}_angles.png", dpi=80)
        plt.close(fig)
        parts.append(f"<img src='{name}_angles.png'>")
        thumbs = []
        for k, img in enumerate(np.asarray(r.images, np.float32)):
            fn = _png(out / f"{name}_{k:02d}.png", img, width=96)
            thumbs.append(f"<img src='{fn}' title='frame {int(r.frames[k])} {r.roles[k]}'>")
        parts.append("<div>" + "".join(thumbs) + "</div>")
        # registration overlay on the first raw frame
        f0 = int(r.frames[0])
        raw = undistorter(decode_frames(r.path, [f0], progress=False)[0])
        sel_frames = list(np.asarray(r.selection.frames.frames))
        i0 = sel_frames.index(f0)
        c = np.asarray(r.selection.poses["corners"][i0])
        ov = raw.copy()
        cv2.polylines(ov, [np.rint(c).astype(np.int32)], True, (255, 0, 0), 1, cv2.LINE_AA)
        for p in c:
            cv2.circle(ov, tuple(int(v) for v in np.rint(p)), 4, (0, 255, 0), 1, cv2.LINE_AA)
        parts.append(f"<p>Registration overlay (frame {f0}): <br><img src='{_png(out / f'{name}_overlay.png', ov, width=640)}'></p>")
        # exposure curve
        fig, ax = plt.subplots(figsize=(4.5, 2.5))
        ax.plot(m[:, 3], r.kscale, "o", ms=3)
        ax.set_xlabel("φv (deg)"), ax.set_ylabel("K at centre")
        fig.tight_layout()
        fig.savefig(out / f"{name}_exposure.png", dpi=80)
        plt.close(fig)
        parts.append(f"<img src='{name}_exposure.png'>")
    # flat fields
    if flat_span_pct is not None:
        fig, ax = plt.subplots(figsize=(6, 3))
        start = 0
        for r in results:
            d = np.asarray(r.directions)
            ax.plot(d[:, 3], flat_span_pct[start:start + len(d)], "o", ms=3, label=r.entry.name)
            start += len(d)
        ax.set_yscale("log")  # a few per cent on most images, up to ×3 on specular ones
        ax.set_xlabel("φv (deg)"), ax.set_ylabel("trend removed, max/min − 1 (%)")
        ax.legend(fontsize=6, ncol=2, loc="upper left")
        fig.tight_layout()
        fig.savefig(out / "flat_fields.png", dpi=80)
        plt.close(fig)
        parts.append("<h2>Flat fields</h2><p>Each image's large-scale brightness trend across the crop, removed "
                     "because texels off the centre see the LED and the camera from their own directions "
                     f"(median span {np.median(flat_span_pct):.1f} %, largest {np.max(flat_span_pct):.1f} %)."
                     "</p><img src='flat_fields.png'>")
    # chart
    parts.append(f"<h2>Colour chart</h2><p>mean ΔE2000 before {np.mean(delta_e_before):.2f}, after "
                 f"{np.mean(delta_e_after):.2f}; matrix {np.round(colour_matrix, 4).tolist()}</p>")
    ok = np.all(np.isfinite(chart_measured), axis=1)
    sw = np.zeros((3, len(chart_reference), 3), np.float32)
    sw[0] = chart_reference
    meas = np.where(ok[:, None], chart_measured, 0)
    sw[1] = meas
    sw[2] = meas @ np.asarray(colour_matrix).T
    big = np.repeat(np.repeat(sw, 24, axis=0), 24, axis=1)
    parts.append(f"<p>rows: reference, measured, calibrated<br><img src='{_png(out / 'chart.png', big)}'></p>")
    (out / "index.html").write_text("\n".join(parts), encoding="utf-8")
    return commit_output(out, final, force=overwrite, kind="report") / "index.html"


def _lights_html(capture, lights, warnings) -> str:
    """The light calibration's estimate against the rig file's nominal LEDs (docs/lights.md)."""
    g = capture.rig.gantry
    out = ["<h2>Light directions</h2>"]
    for w in warnings:
        out.append(f"<p style='color:#a40'>{html.escape(w)}</p>")
    if lights is None:
        out.append(f"<p>Nominal: LED elevations {list(g.light_elevations_deg)}°, arm offset α = "
                   f"{g.arm_offset_deg:g}°.</p>")
        return "".join(out)
    out.append(f"<p>Measured from {lights.stills[0]} + {lights.stills[1]} stills of the light calibration recording "
               f"({html.escape(lights.source)}); ± one standard error. Ball centre "
               f"{np.round(lights.ball_centre_mm, 3).tolist()} mm (± {lights.ball_centre_se_mm:.3f}).</p>"
               "<table><tr><th>LED</th><th>nominal elevation °</th><th>measured °</th><th>azimuth at φv = 0 °"
               "</th><th>δ on the arm °</th><th>highlight residual px</th></tr>")
    for k in (0, 1):
        out.append(f"<tr><td>L{k + 1}</td><td>{g.light_elevations_deg[k]:g}</td>"
                   f"<td>{lights.elevations_deg[k]:.3f} ± {lights.elevation_se_deg[k]:.3f}</td>"
                   f"<td>{lights.azimuth_offsets_deg[k]:.3f} ± {lights.azimuth_se_deg[k]:.3f}</td>"
                   f"<td>{lights.led_azimuth_offsets_deg[k]:+.3f}</td><td>{lights.residual_rms_px[k]:.3f}</td></tr>")
    out.append(f"</table><p>Arm offset α = {lights.arm_offset_deg:.3f} ± {lights.arm_offset_se_deg:.3f}° "
               f"(rig file: {g.arm_offset_deg:g}°).</p>")
    return "".join(out)

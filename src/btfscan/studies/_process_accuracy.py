"""Accuracy of ``btfscan process`` against a simulated capture's truth (docs/processing.md).

``btfscan process-accuracy CAPTURE --slices SLICES.zarr [--docs docs/processing.md]`` compares
the slice set with ``CAPTURE/truth/`` and, with ``--docs``, writes the table between the markers
``<!-- accuracy:start -->`` and ``<!-- accuracy:end -->`` of the docs file.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from btfscan._errors import BtfscanError
from btfscan.evaluate import evaluate
from btfscan.geometry import SliceKind, circular_difference, wrap_degrees
from btfscan.io import (
    load_capture,
    load_truth,
    open_imageset,
    read_markdown_block,
    write_imageset,
    write_markdown_block,
)
from btfscan.materials import get_material, write_reference
from btfscan.process import SamplePlane, projection_map
from btfscan.reconstruct import reconstruct
from btfscan.simulate import sparse_slices

TARGETS = {
    "theta_v_rms_deg": 0.5,
    "phi_v_rms_deg": 0.5,
    "corner_rms_px": 0.5,
    "height_error_mm": 0.05,
    "exposure_residual_pct": 2.0,
    "delta_e2000_mean": 2.0,
    "psnr_gap_db": 1.5,
}


def _tilt_rotation(tilt_deg) -> np.ndarray:
    ax, ay = np.radians(tilt_deg[0]), np.radians(tilt_deg[1])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    return ry @ rx


def _with_truth(capture_dir: str | os.PathLike, slices_path: str | os.PathLike):
    """The capture, its truth (meta, columns), the slice set and its zarr group, and the row of
    truth/frames.csv of every image of the slice set (by slice name and frame index)."""
    import zarr

    cap = load_capture(capture_dir)
    if cap.truth is None:
        raise BtfscanError(f"{cap.root}: no truth/ folder (only simulated captures can be checked)")
    meta, cols = load_truth(cap)
    ds = open_imageset(slices_path, kind="slices")
    g = zarr.open_group(str(ds.path), mode="r")
    frames = np.asarray(g["frame_index"][...])
    order = sorted(cap.rig.slices, key=cap.rig.canonical_index)
    names = [order[i].name for i in ds.slice_index]
    key = {(s, int(f)): i for i, (s, f) in enumerate(zip(cols["slice"], cols["frame"]))}
    try:
        rows = np.array([key[(n, int(f))] for n, f in zip(names, frames)])
    except KeyError as exc:
        raise BtfscanError(f"{cap.root}/truth/frames.csv: no row for slice/frame {exc}") from None
    return cap, meta, cols, ds, g, frames, rows


def accuracy(capture_dir: str | os.PathLike, slices_path: str | os.PathLike) -> dict:
    """Metrics of a processed slice set against the capture's truth (see :data:`TARGETS`)."""
    cap, meta, cols, ds, g, frames, rows = _with_truth(capture_dir, slices_path)
    meas = np.asarray(g["measured_directions"][...])
    kscale = np.asarray(g["exposure_factor"][...])
    prov = ds.provenance
    d_tv = meas[:, 2] - cols["theta_v"][rows]
    d_pv = circular_difference(meas[:, 3], cols["phi_v"][rows])
    d_ti = meas[:, 0] - cols["theta_i"][rows]
    d_pi = circular_difference(meas[:, 1], cols["phi_i"][rows])
    # exposure: K at the centre × true exposure is constant when compensation is exact
    prod = kscale * cols["exposure"][rows]
    expo_res = []
    for sl in np.unique(ds.slice_index):
        p = prod[ds.slice_index == sl]
        expo_res.append(p / np.median(p) - 1)
    expo_res = np.concatenate(expo_res)
    # registration: where our maps sample the crop's corners versus where the truth puts them
    depth = float(meta.get("sample_depth_mm", np.nan))
    tilt = meta.get("sample_tilt_deg", [0.0, 0.0])
    plane = SamplePlane(**prov["plane"]["plane"])
    cam = prov["camera"]
    K_est, dist_est = np.asarray(cam["K"]), np.asarray(cam["dist"])
    K_true = np.asarray(meta["camera_matrix"], float)
    dist_true = np.asarray(meta["dist_coeffs"], float)
    board = cap.rig.board
    half = board.crop_size_mm / 2 - board.crop_pitch_mm / 2
    corners_mm = np.array([[-half, half], [half, half], [half, -half], [-half, -half]])
    R_t = _tilt_rotation(tilt)
    pts_true = (R_t @ np.column_stack([corners_mm, np.zeros(4)]).T).T + np.array([0, 0, -depth])
    errs = []
    rv_est = np.asarray(g["rvec"][...]) if "rvec" in g else None
    tv_est = np.asarray(g["tvec"][...]) if "tvec" in g else None
    if rv_est is not None:
        for k in range(len(frames)):
            r = rows[k]
            rv_t = np.array([cols["rvec_x"][r], cols["rvec_y"][r], cols["rvec_z"][r]])
            tv_t = np.array([cols["tvec_x"][r], cols["tvec_y"][r], cols["tvec_z"][r]])
            p_true, _ = cv2.projectPoints(pts_true, rv_t, tv_t, K_true, dist_true)
            p_est = []
            for (x, y) in corners_mm:
                pm = projection_map(rv_est[k], tv_est[k], K_est, dist_est, size=1, pitch_mm=1.0, origin_mm=(x, y),
                                    plane=plane)
                p_est.append(pm.reshape(2))
            raw_err = np.linalg.norm(p_true.reshape(4, 2) - np.array(p_est), axis=1)
            # in registered pixels: raw px -> mm on the sample (local scale) -> crop pixels
            px_per_mm = np.linalg.norm(p_true.reshape(4, 2)[1] - p_true.reshape(4, 2)[0]) / (2 * half)
            errs.append(raw_err / px_per_mm / board.crop_pitch_mm)
    errs = np.concatenate(errs) if errs else np.array([np.nan])
    return {
        "images": int(len(frames)),
        "theta_v_rms_deg": float(np.sqrt(np.mean(d_tv**2))),
        "phi_v_rms_deg": float(np.sqrt(np.mean(d_pv**2))),
        "theta_i_rms_deg": float(np.sqrt(np.mean(d_ti**2))),
        "phi_i_rms_deg": float(np.sqrt(np.mean(d_pi**2))),
        "corner_rms_px": float(np.sqrt(np.mean(errs**2))),
        "height_mm": float(plane.height_mm),
        "height_true_mm": depth,
        "height_error_mm": float(abs(plane.height_mm - depth)),
        "exposure_residual_pct": float(100 * np.sqrt(np.mean(expo_res**2))),
        "delta_e2000_mean": float(prov.get("delta_e2000_mean", np.nan)),
        "stage_times_s": prov.get("stage_times_s", {}),
        "frames_per_slice": int(min(np.unique(np.asarray(cols["slice"]), return_counts=True)[1])),
        **_light_accuracy(meas, cols, rows, meta, prov),
    }


def _light_accuracy(meas, cols, rows, meta, prov) -> dict:
    """The light directions' angular RMS error, and the light calibration's estimate of each LED
    against the truth (docs/lights.md), where the slice set and the truth have them."""
    t1, p1 = np.radians(meas[:, 0]), np.radians(meas[:, 1])
    t2, p2 = np.radians(cols["theta_i"][rows]), np.radians(cols["phi_i"][rows])
    c = np.sin(t1) * np.sin(t2) * np.cos(p1 - p2) + np.cos(t1) * np.cos(t2)
    out = {"light_angle_rms_deg": float(np.sqrt(np.mean(np.degrees(np.arccos(np.clip(c, -1, 1))) ** 2))),
           "light_calibration": prov.get("lights") is not None}
    est, truth = prov.get("lights"), meta.get("lights")
    if est and truth:
        out["led_elevation_errors_deg"] = [float(est["elevations_deg"][k] - truth["leds"][k]["elevation_deg"])
                                           for k in (0, 1)]
        out["led_azimuth_errors_deg"] = [float(circular_difference(est["azimuth_offsets_deg"][k],
                                                                   truth["leds"][k]["azimuth_offset_deg"]))
                                         for k in (0, 1)]
    return out


#: Markers of the generated accuracy table in a docs page.
START, END = "<!-- accuracy:start -->", "<!-- accuracy:end -->"

FULL_LENGTH_FRAMES = 900  # the accuracy targets are for full-length captures (8 × 900 frames)


def target_summary(r: dict) -> str | None:
    """One line naming the metrics of ``r`` above :data:`TARGETS` (None if none), with a word on
    short captures, for which the targets are not meant.

    >>> line = target_summary({"psnr_gap_db": 1.8, "corner_rms_px": 0.2, "frames_per_slice": 180})
    >>> line[:37], "full-length captures (900 frames a slice), this one has 180" in line
    ('above target: psnr_gap_db (1.8 > 1.5)', True)
    >>> target_summary({"psnr_gap_db": 1.8, "frames_per_slice": 900})
    'above target: psnr_gap_db (1.8 > 1.5)'
    >>> target_summary({"psnr_gap_db": 0.7, "frames_per_slice": 900}) is None
    True
    """
    failed = [k for k, lim in TARGETS.items() if k in r and not (r[k] <= lim)]
    if not failed:
        return None
    line = "above target: " + ", ".join(f"{k} ({r[k]:.3g} > {TARGETS[k]:g})" for k in failed)
    n = r.get("frames_per_slice")
    if n is not None and n < FULL_LENGTH_FRAMES:
        line += (f"; the targets are for full-length captures ({FULL_LENGTH_FRAMES} frames a slice), this one "
                 f"has {n}: fewer frames a turn miss narrow highlights and average less (docs/processing.md)")
    return line


_HEADER = ["| capture | θv RMS ° | φv RMS ° | corners RMS px | height err mm | exposure resid. % | ΔE2000 | "
           "θi RMS ° (rig) | PSNR gap dB, area texels (sparse vs process) | gap dB, point texels | process s |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
_TARGET = "| target | ≤ 0.5 | ≤ 0.5 | ≤ 0.5 | ≤ 0.05 | ≤ 2 | ≤ 2 | – | ≤ 1.5 | – | ≤ 90 (full size) |"


def format_row(name: str, r: dict) -> str:
    gap = (f"{r['psnr_gap_db']:.2f} ({r['psnr_sparse_db']:.1f} vs {r['psnr_process_db']:.1f})"
           if "psnr_gap_db" in r else "–")
    point = f"{r['psnr_gap_db_point']:.2f}" if "psnr_gap_db_point" in r else "–"
    return (f"| {name} | {r['theta_v_rms_deg']:.3f} | {r['phi_v_rms_deg']:.3f} | {r['corner_rms_px']:.2f} | "
            f"{r['height_error_mm']:.3f} | {r['exposure_residual_pct']:.2f} | {r['delta_e2000_mean']:.2f} | "
            f"{r['theta_i_rms_deg']:.2f} | {gap} | {point} | {r['stage_times_s'].get('total', float('nan')):.1f} |")


def format_table(results: dict[str, dict], *, command: str) -> str:
    return "\n".join([f"Rows written by `{command}` (one row per capture).", "", *_HEADER,
                      *(format_row(n, r) for n, r in results.items()), _TARGET])


def write_docs_table(docs: str | os.PathLike, name: str, result: dict, *, command: str) -> Path:
    """Add or replace the row ``name`` of the accuracy table in ``docs`` (between the markers)."""
    rows: dict[str, str] = {}
    for line in (read_markdown_block(docs, start=START, end=END) or "").splitlines():
        if line.startswith("| ") and not line.startswith("| capture") and not line.startswith("| target"):
            rows[line.split("|")[1].strip()] = line
    rows[name] = format_row(name, result)
    body = "\n".join([f"Rows written by `{command}` (one row per capture; see the commands above).", "",
                      *_HEADER, *rows.values(), _TARGET])
    return write_markdown_block(docs, body, start=START, end=END, heading="## Accuracy against the simulator's truth")


def end_to_end(capture_dir: str | os.PathLike, slices_path: str | os.PathLike, work_dir: str | os.PathLike, *,
               method: str = "additive", methods: tuple[str, ...] = (), texels: str = "area",
               progress: bool = False) -> dict:
    """PSNR of the BTF reconstructed from ``process(simulate(M))`` and from ``sparse(M)``, both
    against M's reference BTF at the capture's reference size (target: within 1.5 dB).

    ``texels="area"`` (default): every texel of the reference and of the sparse path is the mean
    over its area (about one point per crop pixel, at most 8×8 per texel; written into ``work_dir``), and the
    processed images are area-averaged onto the same grid: what a finer measurement downsampled
    to the reference's pitch records (the paper's references are downsampled to the rig's 340 DPI).
    ``texels="point"``: the capture's own ``truth/reference.zarr`` and the sparse path are the
    material at the texel centres, and the processed images are sampled bicubically there; this
    also counts texture detail finer than the camera resolves (0.40 camera pixels per crop pixel
    across the tilt at θv = 65° for the simulator's camera), which no camera on this rig records.

    Two sparse paths (docs/lights.md, "Processed captures, end to end"):

    * ``psnr_sparse_db``: the nominal rig's 240 sparse samples (``simulate.sparse_slices``, paper
      §IV-C), the same for every capture of the material; ``psnr_gap_db`` is against it, so it also
      counts what this rig's own directions change in the reconstruction (LEDs off their nominal
      elevations, its own frames);
    * ``psnr_sparse_rig_db``: this rig's ideal samples, the material at the true directions of the
      slice set's own images (:func:`true_image_directions`), labelled with them, the same texels;
      ``psnr_gap_rig_db`` is against it: what the processing loses (registration, blur, noise,
      compensation, the direction labels' errors), the rig's own directions being equal on both
      sides; ``psnr_rig_loss_db`` = ``psnr_sparse_db`` − ``psnr_sparse_rig_db``; ``image_rel_rms_rig``
      is the processed texels' RMS difference from this rig's ideal ones relative to their mean
      (before the reconstruction, which with the slice methods amplifies it more the closer the
      measured elevations lie together; ``docs/lights.md``). Only for a slice set that records its frames (``frame_index``, as ``btfscan
      process`` writes).

    ``methods``: further reconstruction methods (``btfscan.reconstruct``) run on the same three
    inputs (processed texels, both sparse paths); their scores are under ``by_method[m]`` with
    the same keys (``psnr_*_db``, ``psnr_gap_db``, ``psnr_gap_rig_db``, ``psnr_rig_loss_db``),
    ``method``'s among them. The slice methods extrapolate each texel beyond the measured
    elevations along a straight line, ``model`` with a fitted reflectance model
    (``docs/reconstruction.md``), so the two weigh the rig's elevations differently
    (``docs/lights.md``).
    """
    import tomllib


    if texels not in ("area", "point"):
        raise BtfscanError(f"texels must be 'area' or 'point', got {texels!r}")
    cap = load_capture(capture_dir)
    if cap.truth is None or not (cap.truth / "reference.zarr").exists():
        raise BtfscanError(f"{cap.root}: no truth/reference.zarr to compare with")
    with open(cap.truth / "truth.toml", "rb") as fh:
        meta = tomllib.load(fh)
    ref_path = cap.truth / "reference.zarr"
    ref = open_imageset(ref_path, kind="btf")
    n, pitch = ref.width, ref.pixel_pitch_mm
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    ds = open_imageset(slices_path, kind="slices")
    seed = int(meta.get("material_seed", 0))
    # the material object, not its name: a folder of that name in the working directory would
    # otherwise be read as a dense BTF by sparse_slices
    material = get_material(meta["material"], seed=seed)
    ss = 1
    if texels == "area":
        ss = min(8, max(1, int(round(pitch / ds.pixel_pitch_mm))))  # ≈ one point per crop pixel, ≤ 8²
        ref_path = work / "reference-area.zarr"
        if not ref_path.exists():  # the same for every slice set of this capture
            tmp = work / "reference-area.partial.zarr"
            shutil.rmtree(tmp, ignore_errors=True)
            write_reference(material, tmp, size=n, pitch_mm=pitch, seed=seed, supersample=ss, progress=progress)
            tmp.rename(ref_path)
        imgs = area_resample(ds, n, pitch)
    else:
        c = (np.arange(n) + 0.5 - n / 2) * pitch  # reference texel centres (mm)
        u = c / ds.pixel_pitch_mm + ds.width / 2 - 0.5
        v = c / ds.pixel_pitch_mm + ds.height / 2 - 0.5  # row r at y = −c_r (row 0 at max y)
        mx, my = np.meshgrid(u.astype(np.float32), v.astype(np.float32))
        # bicubic: the point reference and sparse path are point samples at these centres; bilinear
        # interpolation would low-pass the processed path alone (variance 1/6 crop px² per axis)
        imgs = np.stack([cv2.remap(np.asarray(ds.image(k), np.float32), mx, my, cv2.INTER_CUBIC)
                         for k in range(ds.n_images)])
    imgs = np.clip(imgs, 0.0, None)
    small = write_imageset(work / "processed-small.zarr", imgs, ds.directions, kind="slices", sampling="slices",
                           slice_index=ds.slice_index, slices=ds.slices, pixel_pitch_mm=pitch, dtype="float32",
                           overwrite=True)
    alpha = ds.slices[0].arm_offset
    sp = sparse_slices(material, work / "sparse.zarr", size=n, arm_offset=alpha, pitch_mm=pitch, seed=seed,
                       supersample=ss, progress=progress, overwrite=True)
    paths = {"process": small, "sparse": sp}
    ideal = true_image_directions(capture_dir, slices_path)
    if ideal is not None:
        rig_imgs = np.concatenate([material.evaluate(ideal[k:k + 32], size=n, pitch_mm=pitch, supersample=ss)
                                   for k in range(0, len(ideal), 32)])  # bounded memory
        paths["sparse_rig"] = write_imageset(work / "sparse-rig.zarr", rig_imgs, ideal, kind="slices",
                                             sampling="slices", slice_index=ds.slice_index, slices=ds.slices,
                                             pixel_pitch_mm=pitch, dtype="float32", overwrite=True)
    by_method = {}
    for m in dict.fromkeys((method, *methods)):
        sc = {}
        for name, src in paths.items():
            btf = reconstruct(src, work / f"btf-{name}.zarr", method=m, progress=progress, overwrite=True)
            sc[f"psnr_{name}_db"] = float(evaluate(ref_path, btf, progress=progress)["psnr_db"])
        sc["psnr_gap_db"] = sc["psnr_sparse_db"] - sc["psnr_process_db"]
        if ideal is not None:
            sc["psnr_gap_rig_db"] = sc["psnr_sparse_rig_db"] - sc["psnr_process_db"]
            sc["psnr_rig_loss_db"] = sc["psnr_sparse_db"] - sc["psnr_sparse_rig_db"]
        by_method[m] = sc
    out = dict(by_method[method])
    if methods:
        out["by_method"] = by_method
    if ideal is not None:
        # the same comparison before any reconstruction: the processed texels against the ideal ones
        diff = np.asarray(imgs, np.float64) - np.asarray(rig_imgs, np.float64)
        out["image_rel_rms_rig"] = float(np.sqrt(np.mean(diff ** 2)) / np.mean(rig_imgs))
    out["method"] = method
    out["texels"] = texels
    return out


def true_image_directions(capture_dir: str | os.PathLike, slices_path: str | os.PathLike) -> np.ndarray | None:
    """The true directions (N, 4) of a processed slice set's images, from the capture's truth
    (``truth/frames.csv``): the light and view directions of each image's frame at the sample
    centre, moved along its slice to the image's labelled camera azimuth φv (a grid image's label,
    the mean of the frames around it; the coupling keeps φi − φv on an axial slice, φi + φv on a
    diagonal one, paper §IV-C; ``docs/conventions.md``). What a processing without any error labels the
    image with. None for a slice set without ``frame_index`` (one not written by ``btfscan process``).
    """
    import zarr

    g = zarr.open_group(str(Path(slices_path)), mode="r")
    if "frame_index" not in g:
        return None
    _, _, cols, ds, _, _, rows = _with_truth(capture_dir, slices_path)
    label = np.asarray(ds.directions, np.float64)
    shift = circular_difference(label[:, 3], np.asarray(cols["phi_v"], np.float64)[rows])
    sign = np.array([1.0 if ds.slices[i].kind is SliceKind.AXIAL else -1.0 for i in ds.slice_index])
    return np.column_stack([np.asarray(cols["theta_i"], np.float64)[rows],
                            wrap_degrees(np.asarray(cols["phi_i"], np.float64)[rows] + sign * shift),
                            np.asarray(cols["theta_v"], np.float64)[rows], wrap_degrees(label[:, 3])])


def area_resample(ds, n: int, pitch: float) -> np.ndarray:
    """The slice set's images averaged over the area of each of the n² texels of pitch ``pitch``
    centred on the crop: (N, n, n, 3) float32."""
    extent = n * pitch
    crop_extent = ds.width * ds.pixel_pitch_mm
    if extent > crop_extent * (1 + 1e-6):
        raise BtfscanError(f"the reference ({extent:.2f} mm) is larger than the processed crop ({crop_extent:.2f} mm)")
    px = extent / ds.pixel_pitch_mm  # crop pixels covered by the reference
    lo = (ds.width - px) / 2
    # the covered window as an affine map onto n² texels; INTER_AREA averages each texel's footprint
    # (an exact box filter when the window is whole pixels, as for the simulator's crop)
    i0, i1 = int(round(lo)), int(round(lo + px))
    if abs(i0 - lo) > 1e-3 or abs(i1 - (lo + px)) > 1e-3:
        raise BtfscanError(f"the reference grid ({n}² × {pitch:g} mm) does not cover whole crop pixels "
                           f"({px:.3f} of {ds.pixel_pitch_mm:g} mm)")
    return np.stack([cv2.resize(np.asarray(ds.image(k), np.float32)[i0:i1, i0:i1], (n, n), interpolation=cv2.INTER_AREA)
                     for k in range(ds.n_images)])


def _rig_view(mat, size: int, pitch: float, R_t: np.ndarray, depth: float, cam: np.ndarray,
              led: np.ndarray) -> np.ndarray:
    """The material at ``size``² texel centres of the tilted, lowered sample plane, each texel lit
    and seen along its own vectors to the LED at ``led`` and the camera centre ``cam`` (board mm)."""
    X, Y = mat.texel_centres(size, pitch)
    XX, YY = np.meshgrid(X, Y)
    pts = np.stack([XX, YY, np.zeros_like(XX)], -1) @ R_t.T + np.array([0.0, 0.0, -depth])
    wi, wo = led - pts, cam - pts
    wi = (wi / np.linalg.norm(wi, axis=-1, keepdims=True)) @ R_t  # board → sample frame
    wo = (wo / np.linalg.norm(wo, axis=-1, keepdims=True)) @ R_t
    return mat.shade(wi[None], wo[None], size=size, pitch_mm=pitch)[0].astype(np.float64)


def model_images(capture_dir: str | os.PathLike, slices_path: str | os.PathLike,
                 images: list[int] | None = None, *, supersample: int = 4):
    """The material model for images of a processed slice set of a simulated capture.

    Yields ``(k, P, directional, rig, rig_area)`` per image ``k`` (default: the image nearest
    φv = 0° of every slice): the processed crop P, and the model at the crop's texel centres, once for
    the image's labelled directions (as the reference BTF and the sparse path see it) and once
    with every texel's own light and view vector from the truth's LED and camera positions and
    sample plane (what an ideal camera on this rig sees); ``rig_area`` is the latter averaged
    over each texel's area (``supersample``² points), what an ideal sensor of the crop's pitch
    integrates. All (H, W, 3) float64.
    """
    cap, meta, cols, ds, _, _, rows = _with_truth(capture_dir, slices_path)
    if images is None:
        # the image nearest φv = 0° of each slice (a grid image: on the grid unless the frames
        # around it could not all be measured)
        images = []
        for sl in np.unique(ds.slice_index):
            m = np.flatnonzero(ds.slice_index == sl)
            images.append(int(m[np.argmin(np.abs(circular_difference(ds.directions[m, 3], 0.0)))]))
    mat = get_material(meta["material"], seed=int(meta.get("material_seed", 0)))
    n, pitch = ds.width, ds.pixel_pitch_mm
    R_t = _tilt_rotation(meta.get("sample_tilt_deg", [0.0, 0.0]))
    depth = float(meta["sample_depth_mm"])
    for k in images:
        r = rows[k]
        cam = np.array([cols[f"camera_{c}"][r] for c in "xyz"])
        led = np.array([cols[f"light_{c}"][r] for c in "xyz"])
        P = np.asarray(ds.image(k), np.float64)
        A = mat.evaluate(np.asarray(ds.directions[k])[None], size=n, pitch_mm=pitch)[0].astype(np.float64)
        B = _rig_view(mat, n, pitch, R_t, depth, cam, led)
        fine = _rig_view(mat, n * supersample, pitch / supersample, R_t, depth, cam, led)
        B_area = fine.reshape(n, supersample, n, supersample, 3).mean(axis=(1, 3))
        yield int(k), P, A, B, B_area


def error_budget(capture_dir: str | os.PathLike, slices_path: str | os.PathLike, *,
                 images: list[int] | None = None, blur_sigmas_px=(0.0, 0.4, 0.6, 0.8, 1.0, 1.2)) -> dict:
    """Where the per-image error of a processed slice set comes from, at full crop resolution.

    For each image (default: the φv = 0° grid image of every slice; see :func:`model_images`):

    * ``total``: rel. RMS of P − directional (the error the reference comparison sees: the
      reference BTF and the sparse path are point samples at the texel centres);
    * ``geometry``: rig − directional, the finite arm distances (light and view vary across the
      sample), which the paper does not undo; the flat fields (``ProcessSettings.flatten``)
      remove its large-scale part, so the budget compares like with like on a slice set
      processed without them (``--no-flatten``), as in docs/processing.md;
    * ``sub_texel``: rig − rig_area, texture detail finer than the crop's pitch, which point
      samples alias and no sensor of this pitch can record;
    * ``camera``: P − rig_area, split into ``camera_blur`` (the part that the best-fitting
      Gaussian blur of rig_area, ``blur_sigma_px``, explains: optics, motion blur, interpolation)
      and what remains, itself split into its smooth part ``compensation_low_freq`` (a Gaussian of
      8 px: exposure/light compensation error) and ``noise`` (sensor noise, JPEG, and any fine
      structure the blur model does not explain).

    Values are RMS differences relative to the mean of the directional model, per image and as
    the root-mean-square over the images; the parts add in quadrature only approximately.
    """
    def rel(a, b, ref):
        return float(np.sqrt(np.mean((a - b) ** 2)) / ref)

    def blur(x, s):
        return cv2.GaussianBlur(x, (0, 0), s) if s > 0 else x

    per = []
    for k, P, A, B, Ba in model_images(capture_dir, slices_path, images):
        ref = float(A.mean())
        fits = {s: rel(P, blur(Ba, s), ref) for s in blur_sigmas_px}
        sigma = min(fits, key=fits.get)
        cam_err = rel(P, Ba, ref)
        resid = P - blur(Ba, sigma)
        low = cv2.GaussianBlur(resid, (0, 0), 8.0)  # smooth over ~0.6 mm: shading, not texture or noise
        per.append({"image": k, "total": rel(P, A, ref), "geometry": rel(B, A, ref), "sub_texel": rel(B, Ba, ref),
                    "camera": cam_err, "blur_sigma_px": float(sigma),
                    "camera_blur": float(np.sqrt(max(cam_err**2 - fits[sigma] ** 2, 0.0))),
                    "compensation_low_freq": rel(low, 0.0, ref), "noise": rel(resid, low, ref)})
    keys = ("total", "geometry", "sub_texel", "camera", "camera_blur", "compensation_low_freq", "noise")
    summary = {k: float(np.sqrt(np.mean([p[k] ** 2 for p in per]))) for k in keys}
    summary["blur_sigma_px_median"] = float(np.median([p["blur_sigma_px"] for p in per]))
    return {"images": per, "rms": summary}

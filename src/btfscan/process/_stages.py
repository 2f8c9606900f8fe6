"""The whole-capture stages of the processing pipeline (paper §IV-C; ``docs/processing.md``).

Each stage is one function with typed inputs and outputs; the cached ones take the
:class:`~btfscan.process.StageCache` and key their result with
:func:`~btfscan.process.stage_key`:

- :func:`load_inputs`: the capture folder, its targets and its videos, checked against the rig
- :func:`calibrate_stage`: camera intrinsics and distortion (cached)
- :func:`plane_stage`: height and tilt of the sample plane, PCA-compression criterion (cached)
- :func:`colour_stage`: the 3×3 colour matrix from the chart readings, ΔE2000
- :func:`flatten_stage`: each image's large-scale trend across the crop (not in the paper)

The per-slice stages are in :mod:`btfscan.process._select` (scan and frame choice) and
:mod:`btfscan.process._slice` (registration and compensation).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from btfscan._errors import BtfscanError
from btfscan.geometry import SliceKind, SliceSpec
from btfscan.process._cache import StageCache, stage_key
from btfscan.process._calib import CameraModel, calibrate_camera
from btfscan.process._frames import VideoInfo, decode_frames, plane_frame_picks, video_info
from btfscan.process._photometric import (
    CHART_MIN_READABLE,
    block_log_means,
    chart_medians,
    delta_e2000,
    fit_colour_matrix,
    fit_flat_fields,
    flat_field,
    linearize,
)
from btfscan.process._register import BoardLayout, SamplePlane, fit_sample_plane, texel_grid_mm
from btfscan.process._settings import PLANE_KEYS, ProcessSettings


# --------------------------------------------------------------------------------------------
# load: the capture and its checks against the rig


@dataclass(frozen=True)
class CaptureInputs:
    """What every stage reads: the capture, its targets, and the slices in canonical order."""

    capture: Any  # btfscan.io.Capture
    chart: Any  # btfscan.io.ChartData
    black: Any  # the black reference's BRDF (btfscan.io.read_utia_brdf)
    layout: BoardLayout
    specs: list[SliceSpec]  # the 8 canonical slices (index = 2·pair + kind)
    entries: list[tuple[Any, Path]]  # (rig slice entry, video), sorted by canonical index

    @property
    def rig(self):
        return self.capture.rig


def _layout(board) -> BoardLayout:
    return BoardLayout(window_mm=board.sample_size_mm, border_mm=board.border_width_mm,
                       black_mm=board.black_width_mm, dot_xy_mm=tuple(board.dot_center_mm),
                       dot_radius_mm=board.dot_diameter_mm / 2)


def _check_videos(capture, infos: list[VideoInfo]) -> None:
    rig = capture.rig
    W, H = rig.camera.resolution
    for entry, path, info in zip(rig.slices, capture.videos, infos):
        if (info.width, info.height) != (W, H):
            raise BtfscanError(f"{path}: slice {entry.name}: video is {info.width}×{info.height}, "
                               f"rig.toml camera.resolution says {W}×{H}")
        if not info.runs_at(rig.camera.fps):
            raise BtfscanError(f"{path}: slice {entry.name}: video runs at {info.fps:g} fps, "
                               f"rig.toml camera.fps says {rig.camera.fps:g}")
        if rig.camera.codec and info.codec != rig.camera.codec:
            raise BtfscanError(f"{path}: slice {entry.name}: video codec is {info.codec!r}, "
                               f"rig.toml camera.codec says {rig.camera.codec!r}")
    # extra videos in the videos folder(s) the rig does not name
    named = {p.resolve() for p in capture.videos}
    # the capture's own folders (a video may be a link to a file elsewhere)
    for folder in {(capture.root / e.video).parent for e in rig.slices}:
        for f in sorted(folder.iterdir()):
            if f.suffix.lower() in (".avi", ".mov", ".mp4", ".mkv", ".mts", ".m2ts") and f.resolve() not in named:
                raise BtfscanError(f"{f}: video not listed in rig.toml [[slices]] (expected only "
                                   f"{', '.join(sorted(p.name for p in capture.videos))}); remove it or add its slice")
    canon = sorted(rig.canonical_index(e) for e in rig.slices)
    if canon != list(range(8)):
        have = {rig.canonical_index(e) for e in rig.slices}
        missing = [i for i in range(8) if i not in have]
        raise BtfscanError(f"{capture.root / 'rig.toml'}: [[slices]]: expected the 8 slices "
                           f"(axial and diagonal × θi/θv pairs), missing canonical slice(s) {missing}")


def _canonical_specs(rig) -> list[SliceSpec]:
    lo, hi = rig.gantry.light_elevations_deg
    clo, chi = rig.gantry.camera_elevations_deg
    a = rig.gantry.arm_offset_deg
    pairs = [(lo, clo), (lo, chi), (hi, clo), (hi, chi)]
    return [SliceSpec(k, ti, tv, a) for ti, tv in pairs for k in (SliceKind.AXIAL, SliceKind.DIAGONAL)]


def load_inputs(capture_dir) -> CaptureInputs:
    """Open the capture folder, its chart and black reference, and check its videos against the rig."""
    from btfscan.io import load_capture

    capture = load_capture(capture_dir)
    rig = capture.rig
    chart = capture.load_chart()
    black = capture.load_black_brdf()
    infos = [video_info(p) for p in capture.videos]
    _check_videos(capture, infos)
    entries = sorted(zip(rig.slices, capture.videos), key=lambda ev: rig.canonical_index(ev[0]))
    return CaptureInputs(capture=capture, chart=chart, black=black, layout=_layout(rig.board),
                         specs=_canonical_specs(rig), entries=entries)


# --------------------------------------------------------------------------------------------
# calibrate


def calibration_frames(capture) -> Iterator[np.ndarray]:
    """The grey calibration images of a capture (``btfscan.io.Capture``): each still, or 25 frames
    spread over the calibration video (``docs/capture-format.md``); an unreadable file is a
    :class:`btfscan.BtfscanError` naming it."""
    rig = capture.rig
    if rig.calibration.kind == "stills":
        for p in capture.calibration:
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise BtfscanError(f"{p}: calibration image unreadable")
            yield img
    else:
        info = video_info(capture.calibration[0])
        n = info.n_frames or 300
        idx = np.unique(np.linspace(0, n - 1, min(n, 25)).astype(int))
        for f in decode_frames(capture.calibration[0], idx, progress=False):
            yield cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)


def calibrate_stage(inputs: CaptureInputs, cache: StageCache, *, progress: bool) -> CameraModel:
    """Camera intrinsics and distortion from the checkerboard stills or video (cached)."""
    capture, rig = inputs.capture, inputs.rig
    key = stage_key("calibrate", files={"files": list(capture.calibration)},
                    pattern=list(rig.calibration.inner_corners), square=rig.calibration.square_mm)
    hit = cache.load(key)
    if hit is not None:
        return CameraModel.from_dict(hit[1]["camera"])
    cam = calibrate_camera(calibration_frames(capture), pattern=tuple(rig.calibration.inner_corners),
                           square_mm=rig.calibration.square_mm,
                           label=str(capture.root / rig.calibration.path), progress=progress)
    W, H = rig.camera.resolution
    if (cam.width, cam.height) != (W, H):
        raise BtfscanError(f"{capture.root / rig.calibration.path}: calibration images are {cam.width}×{cam.height}, "
                           f"rig.toml camera.resolution says {W}×{H}")
    cache.save(key, {}, {"camera": cam.to_dict()})
    return cam


# --------------------------------------------------------------------------------------------
# plane


@dataclass(frozen=True)
class PlaneFit:
    """The sample plane and the fit's record (``info``: plane, residuals, evaluations; provenance)."""

    plane: SamplePlane
    info: dict


def plane_stage(inputs: CaptureInputs, selections: list, cam: CameraModel, cache: StageCache,
                settings: ProcessSettings, *, workers: int = 1) -> PlaneFit:
    """Height and tilt of the sample plane over a subset of the chosen frames (cached).

    ``selections``: the :class:`~btfscan.process._select.SliceSelection` of every slice.
    ``workers``: threads that build the fit's stacks; the result does not depend on it.
    """
    rig, layout = inputs.rig, inputs.layout
    key = stage_key("plane", settings=settings.subset(PLANE_KEYS), select=[s.key for s in selections],
                    response=rig.camera.response, crop_mm=rig.board.crop_size_mm)
    hit = cache.load(key)
    if not settings.fit_plane:
        info = {"plane": SamplePlane().to_dict(), "residual": None, "residual_at_zero": None}
    elif hit is not None:
        info = hit[1]
    else:
        frames, poses = [], []
        for s in selections:
            pick = plane_frame_picks(s.frames.role, settings.plane_frames_per_slice)
            imgs = decode_frames(s.path, s.frames.frames[pick], progress=False, scan=s.scan,
                                 kept=getattr(s, "kept", None))
            for i, img in zip(pick, imgs):
                g = linearize(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), rig.camera.response)
                c = s.poses["corners"][i]
                px_per_mm = np.mean(np.hypot(*(np.roll(c, -1, 0) - c).T)) / (2 * layout.outer_half)
                sigma = 0.5 * (rig.board.crop_size_mm / settings.plane_fit_size) * px_per_mm
                if sigma > 0.7:
                    g = cv2.GaussianBlur(g, (0, 0), sigma)
                frames.append(g)
                poses.append((s.poses["rvec"][i], s.poses["tvec"][i]))
        fit = fit_sample_plane(frames, poses, cam.K, cam.dist, extent_mm=rig.board.crop_size_mm,
                               size=settings.plane_fit_size, k=settings.plane_pca_k,
                               height_range=settings.plane_height_range_mm,
                               x0=SamplePlane(settings.plane_prior_height_mm), min_gain=settings.plane_min_gain,
                               workers=workers)
        info = {"plane": fit.plane.to_dict(), "residual": fit.residual,
                "residual_at_zero": fit.residual_at_zero, "evaluations": fit.evaluations,
                "constrained": fit.constrained, "tilt_fitted": fit.tilt_fitted}
        cache.save(key, {}, info)
    return PlaneFit(SamplePlane(**info["plane"]), info)


# --------------------------------------------------------------------------------------------
# colour


@dataclass(frozen=True)
class ColourFit:
    """The colour matrix M (calibrated = M @ measured) and the chart before and after it."""

    matrix: np.ndarray  # (3, 3)
    measured: np.ndarray  # (24, 3) median chart reading over the grid frames (NaN: unreadable)
    reference: np.ndarray  # (24, 3) the chart's values
    delta_e_before: np.ndarray
    delta_e_after: np.ndarray
    warnings: list[str]


#: Mean ΔE2000 between the chart's values and its readings after the best 3×3 colour matrix:
#: above the first the chart is not what the camera saw (covered or out of the picture: ≈ 25 on the
#: virtual gantry), an error; above the second a warning (a well exposed chart reads 0.5-1.5 there,
#: a real camera's a few units; overexposed by 2 EV, with its light patches near clipping, ≈ 11).
CHART_MISMATCH_DE2000 = 20.0
CHART_POOR_DE2000 = 5.0


def colour_stage(inputs: CaptureInputs, slices: list, settings: ProcessSettings) -> ColourFit:
    """3×3 colour matrix from the chart readings of the grid frames of all ``slices``
    (:class:`~btfscan.process._slice.RegisteredSlice`), and ΔE2000 before and after it."""
    chart, capture = inputs.chart, inputs.capture
    M = np.eye(3)
    ref = chart.rgb
    allv = np.concatenate([r.chart[[i for i, ro in enumerate(r.roles) if ro == "grid"]] for r in slices])
    mean_meas, okc = chart_medians(allv)  # (24, 3); patches clipped in most grid frames left out
    warnings = []
    if not okc.all():
        missing = ", ".join(chart.names[i] for i in np.flatnonzero(~okc))
        warnings.append(f"{capture.chart}: patches {missing} saturated or unreadable in more than "
                        f"{1 - CHART_MIN_READABLE:.0%} of the grid frames; colour matrix fitted on the other "
                        f"{int(okc.sum())} (a light patch clipped: lower the exposure; hidden: uncover the "
                        "chart; a saturated colour whose weak channel reads zero is left out at any exposure)")
    if okc.sum() < 6:
        raise BtfscanError(f"{capture.chart}: the colour chart could not be read (only {int(okc.sum())} of "
                           f"{len(okc)} patches unsaturated in the grid frames): the chart is clipped (lower the "
                           "exposure) or not visible; expected it on the black ring at rig.toml chart.center_mm")
    best = fit_colour_matrix(mean_meas[okc], ref[okc])
    fit_de = float(np.mean(delta_e2000(mean_meas[okc] @ best.T, ref[okc])))
    if not fit_de <= CHART_MISMATCH_DE2000:  # no 3×3 matrix maps the readings onto the chart: not the chart
        what = (f"{capture.chart}: the colour chart's readings do not match its values (mean ΔE2000 {fit_de:.1f} "
                f"after the best 3×3 colour matrix; a visible chart reads below {CHART_POOR_DE2000:g}): the "
                "chart is covered, out of the picture or not at rig.toml chart.center_mm, or chart.file holds "
                "another chart's values")
        if settings.colour:
            raise BtfscanError(what)
        warnings.append(what)
    elif fit_de > CHART_POOR_DE2000:
        warnings.append(f"{capture.chart}: the colour chart fits poorly (mean ΔE2000 {fit_de:.1f} after the best "
                        f"3×3 colour matrix; a well exposed chart reads below {CHART_POOR_DE2000:g}): its patches "
                        "are partly clipped, shadowed or covered; the colours are off by about as much (lower "
                        "the exposure, uncover the chart)")
    if settings.colour:
        M = best
    de_before = delta_e2000(mean_meas[okc], ref[okc])
    de_after = delta_e2000(mean_meas[okc] @ M.T, ref[okc])
    return ColourFit(M, mean_meas, ref, de_before, de_after, warnings)


def corrected_images(r, colour: ColourFit) -> np.ndarray:
    """The colour-corrected images (n, h, w, 3) float32 of one registered slice."""
    return np.clip(np.asarray(r.images, np.float32) @ colour.matrix.T.astype(np.float32), 0, None)


# --------------------------------------------------------------------------------------------
# flatten


@dataclass(frozen=True)
class FlatFields:
    """Each image's log-surface trend across the crop (``coefficients`` None: not removed)."""

    coefficients: np.ndarray | None  # (N, k, 3), see flat_field
    span_pct: np.ndarray | None  # (N,) max/min − 1 of each trend over the crop, per cent
    surface: dict  # degree and scale of the surface (flat_field's keyword arguments)
    x_mm: np.ndarray  # (n, n) texel grid the trend is evaluated on
    y_mm: np.ndarray

    def field(self, start: int, stop: int) -> np.ndarray:
        """The trend (stop − start, n, n, 3) of images start..stop, to multiply them by."""
        return flat_field(self.coefficients[start:stop], self.x_mm, self.y_mm, **self.surface)


def flatten_stage(slices: list, colour: ColourFit, *, n_px: int, pitch_mm: float,
                  settings: ProcessSettings) -> FlatFields:
    """Fit each colour-corrected image's large-scale trend (``settings.flatten``), over all ``slices``."""
    x_mm, y_mm = texel_grid_mm(n_px, pitch_mm)
    surface = {"degree": settings.flatten_degree, "scale": n_px * pitch_mm / 2}
    flat = span = None
    if settings.flatten:
        nb = settings.flatten_blocks
        bx, by = texel_grid_mm(nb, n_px * pitch_mm / nb)  # block centres, laid out as the texels
        logs = np.concatenate([[block_log_means(im, nb) for im in corrected_images(r, colour)] for r in slices])
        flat = fit_flat_fields(logs, np.column_stack([bx.ravel(), by.ravel()]), **surface)
        # how much each image's trend spans over the crop (the report plots it)
        fields = flat_field(flat, x_mm[::10, ::10], y_mm[::10, ::10], **surface).mean(axis=-1)
        span = 100 * (fields.max(axis=(1, 2)) / fields.min(axis=(1, 2)) - 1)
    return FlatFields(flat, span, surface, x_mm, y_mm)

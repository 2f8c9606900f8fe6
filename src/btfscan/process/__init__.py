"""Capture processing: a capture folder -> a registered, calibrated slice set
(paper §IV-B, IV-C; SPEC §4; issue 4). ``btfscan process CAPTURE --out slices.zarr``.

Stages, each a pure function usable on its own:

- frames: :func:`scan_video`, :func:`select_frames`, :func:`decode_frames`, :func:`fit_rotation`
- calibration: :func:`calibrate_camera`, :class:`Undistorter`
- registration: :func:`detect_border`, :func:`solve_pose`, :func:`projection_map`,
  :func:`fit_sample_plane` (PCA-compression criterion)
- directions: :func:`view_angles`, :func:`light_position`, :func:`light_angles`
- photometry: :func:`linearize`, :func:`compensation_factor` (Eq. 1–2), :func:`resample_azimuth`,
  :func:`fit_colour_matrix`, :func:`delta_e2000`; the per-image trend across the crop from the
  texels' own directions: :func:`block_log_means`, :func:`fit_flat_fields`, :func:`flat_field`
- the whole pipeline: :func:`process_capture` with :class:`ProcessSettings`
"""

from btfscan.process._calib import CameraModel, Undistorter, calibrate_camera, find_checkerboard
from btfscan.process._cache import StageCache
from btfscan.process._directions import light_angles, light_position, view_angles
from btfscan.process._frames import (
    FrameScan,
    FrameSelection,
    RotationModel,
    decode_frames,
    fit_rotation,
    nominal_rotation,
    scan_video,
    select_frames,
    video_info,
)
from btfscan.process._photometric import (
    block_log_means,
    compensation_factor,
    delta_e2000,
    fit_colour_matrix,
    fit_flat_fields,
    flat_field,
    linearize,
    resample_azimuth,
)
from btfscan.process._pipeline import ProcessSettings, process_capture
from btfscan.process._register import (
    BoardLayout,
    SamplePlane,
    detect_border,
    fit_sample_plane,
    pca_residual,
    projection_map,
    solve_pose,
)

__all__ = [
    "BoardLayout", "CameraModel", "FrameScan", "FrameSelection", "ProcessSettings", "RotationModel",
    "SamplePlane", "StageCache", "Undistorter", "block_log_means", "calibrate_camera", "compensation_factor",
    "decode_frames", "delta_e2000", "detect_border", "find_checkerboard", "fit_colour_matrix",
    "fit_flat_fields", "flat_field", "fit_rotation", "fit_sample_plane", "light_angles", "light_position",
    "linearize", "nominal_rotation", "pca_residual", "process_capture", "projection_map", "resample_azimuth",
    "scan_video", "select_frames", "solve_pose", "video_info", "view_angles",
]

"""Capture processing: a capture folder -> a registered, calibrated slice set
(paper §IV-B, IV-C; docs/processing.md). ``btfscan process CAPTURE --out slices.zarr``.

Stages, each a pure function usable on its own:

- frames: :func:`scan_video`, :func:`select_frames`, :func:`decode_frames`, :func:`fit_rotation`;
  the videos cameras write (H.264, HEVC, M-JPEG; colour range and matrix, rotation, timestamps):
  :func:`video_info`, :func:`iter_frames`, :func:`range_warnings`, :class:`VideoColour`; each
  frame decoded once: :class:`GridCandidates` (frames an inter-frame video's scan keeps),
  :class:`FrameStore` (every frame's region around the board, as decoded; :class:`StoredFrame`,
  :class:`KeptFrames`),
  :func:`plane_frame_picks`, :func:`count_decodes` (how often each frame was decoded)
  and :class:`FramePixels` (a decoded frame converted to RGB only where it is read)
- calibration: :func:`calibrate_camera`, :class:`Undistorter`
- registration: :func:`detect_border` (seeded by a neighbouring frame's corners: only the
  pixels :func:`hint_band` lists are read; :class:`BeyondBand`), :func:`solve_pose`,
  :func:`projection_map`, :func:`fit_sample_plane` (PCA-compression criterion)
- directions: :func:`view_angles`, :func:`light_position`, :func:`light_angles`; the LEDs'
  directions measured from the light calibration recording: :func:`estimate_lights`
  (:class:`LightEstimate`; docs/lights.md)
- photometry: :func:`linearize`, :func:`compensation_factor` (Eq. 1–2), :func:`resample_azimuth`,
  :func:`fit_colour_matrix`, :func:`delta_e2000`; the per-image trend across the crop from the
  texels' own directions: :func:`block_log_means`, :func:`fit_flat_fields`, :func:`flat_field`
- before processing: :func:`check_capture` (``btfscan check``: is the capture folder complete
  and consistent, in seconds; :class:`CaptureCheck`)
- the whole pipeline: :func:`process_capture` with :class:`ProcessSettings`; its pieces:
  :func:`load_inputs` (:class:`CaptureInputs`), :func:`calibration_frames`,
  :func:`capture_warnings`, :class:`FrameRegistrar` (one frame onto the texel grid) and the
  stage cache (:class:`StageCache`, :func:`stage_key`, :func:`file_fingerprint`)
"""

from btfscan.process._calib import CameraModel, Undistorter, calibrate_camera, find_checkerboard
from btfscan.process._cache import StageCache, file_fingerprint, stage_key
from btfscan.process._check import CaptureCheck, Problem, VideoCheck, check_capture
from btfscan.process._directions import arm_azimuth, light_angles, light_position, sample_frame_rotation, view_angles
from btfscan.process._lights import (
    LightEstimate,
    estimate_lights,
    fit_lights,
    light_stage,
    light_stills,
    limb_direction,
    mirror_points,
    nearest_point,
)
from btfscan.process._frames import (
    DecodeCounts,
    FrameScan,
    FrameSelection,
    FrameStore,
    GridCandidates,
    KeptFrames,
    RotationModel,
    VideoInfo,
    count_decodes,
    decode_frames,
    fit_rotation,
    grid_window,
    iter_frames,
    nominal_rotation,
    outlier_frames,
    plane_frame_picks,
    range_warnings,
    scan_video,
    select_frames,
    variable_rate,
    video_info,
    window_weights,
)
from btfscan.process._video import StoredFrame, VideoColour, frame_rgb, resolve_colour
from btfscan.process._pixels import FramePixels
from btfscan.process._photometric import (
    CHART_MIN_READABLE,
    black_ring_points,
    block_log_means,
    chart_medians,
    compensation_factor,
    delta_e2000,
    eval_surface,
    fit_colour_matrix,
    fit_flat_fields,
    fit_surface,
    flat_field,
    led_irradiance,
    linearize,
    resample_azimuth,
)
from btfscan.process._pipeline import ProcessSettings, process_capture
from btfscan.process._select import CLIPPED_WARN, capture_warnings
from btfscan.process._slice import FrameRegistrar
from btfscan.process._stages import CaptureInputs, calibration_frames, load_inputs
from btfscan.process._register import (
    BeyondBand,
    BoardLayout,
    SamplePlane,
    detect_border,
    fit_sample_plane,
    from_lattice,
    hint_band,
    lattice_nodes,
    pca_residual,
    projection_map,
    solve_pose,
    texel_grid_mm,
    warp,
)

__all__ = [
    "LightEstimate", "arm_azimuth", "estimate_lights", "fit_lights", "light_stage", "light_stills", "limb_direction",
    "mirror_points", "nearest_point",
    "CaptureCheck", "Problem", "VideoCheck", "check_capture",
    "CLIPPED_WARN", "CaptureInputs", "FrameRegistrar", "VideoInfo", "calibration_frames", "capture_warnings",
    "file_fingerprint", "load_inputs", "stage_key",
    "BeyondBand", "BoardLayout", "CameraModel", "FrameScan", "FrameSelection", "ProcessSettings", "RotationModel",
    "SamplePlane", "StageCache", "Undistorter", "black_ring_points", "block_log_means", "calibrate_camera",
    "compensation_factor", "decode_frames", "delta_e2000", "detect_border", "eval_surface", "find_checkerboard",
    "chart_medians", "CHART_MIN_READABLE", "fit_colour_matrix", "fit_flat_fields", "fit_rotation", "fit_sample_plane", "fit_surface", "flat_field",
    "from_lattice", "grid_window", "hint_band", "lattice_nodes", "led_irradiance", "light_angles", "light_position",
    "linearize", "nominal_rotation", "pca_residual", "process_capture", "projection_map", "resample_azimuth",
    "sample_frame_rotation", "scan_video", "select_frames", "solve_pose", "texel_grid_mm", "video_info",
    "view_angles", "warp", "window_weights",
    "FramePixels", "VideoColour", "frame_rgb", "iter_frames", "range_warnings", "resolve_colour", "variable_rate",
    "outlier_frames", "DecodeCounts", "GridCandidates", "count_decodes", "plane_frame_picks",
    "FrameStore", "KeptFrames", "StoredFrame",
]

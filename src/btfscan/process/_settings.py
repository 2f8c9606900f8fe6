"""Settings of the processing pipeline and the parts of them each stage depends on.

:class:`ProcessSettings` holds every setting of ``btfscan process`` (paper §IV-B, §IV-C;
``docs/processing.md``); it checks itself when made, so a command line or a script that
builds one gets the same errors. Each stage's cache key holds only its own part of the
settings (:meth:`ProcessSettings.subset`), so a changed setting reruns only the stages that
depend on it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2

from btfscan._errors import BtfscanError


#: ``ProcessSettings.warp_interpolation`` names and their OpenCV flags
WARP_INTERPOLATION = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC, "lanczos": cv2.INTER_LANCZOS4}


@dataclass(frozen=True)
class ProcessSettings:
    """Every setting of the pipeline (all part of the stage cache keys)."""

    scan_reduce: int = 4
    step_deg: float = 15.0
    window: int | None = None  # ± frames for the sharpest; None: 4 per 900 frames a turn (paper), scaled
    n_bright: int = 2
    specular_offset_deg: float = 1.0
    dark: float = 3.0
    saturated: float = 0.5
    rotation_rounds: int = 2
    fit_plane: bool = True
    plane_frames_per_slice: int = 12  # frames per slice the plane fit reads (fewer bias deep relief)
    plane_fit_size: int = 96
    plane_pca_k: int = 6  # components kept: fewer leave a rough sample's lighting variation in the residual
    plane_height_range_mm: tuple[float, float] = (0.0, 1.0)
    plane_prior_height_mm: float = 0.2  # kept when the sample has no texture to align (the rig's samples are ≥ 0.1 mm thick)
    plane_min_gain: float = 0.05
    black_degree: int = 1
    black_per_point_brdf: bool = True
    black_beam_model: bool = True  # divide by the LED's modelled irradiance before interpolating
    resample: bool = True
    # > 0: each grid image is the flat-top weighted mean (``window_weights``; half-width in
    # degrees of azimuth, 1.6° being the paper's ±4-frame search window) of the registered frames
    # around its azimuth, instead of the sharpest frame resampled (docs/processing.md); it replaces
    # the resampling, so it applies only with ``resample``
    grid_average_deg: float = 3.2
    # interpolation of the raw frame at the registered texels: bicubic keeps the frame's resolution
    # (bilinear at random sub-pixel offsets is a low-pass of variance 1/6 px² per axis, which cost
    # 0.3 dB of per-image PSNR against the truth; see docs/processing.md, accuracy)
    warp_interpolation: str = "cubic"
    colour: bool = True
    # remove each image's large-scale brightness trend across the crop (``fit_flat_fields``): every
    # texel sees the LED and the camera from its own directions, not the centre's that label the
    # image (docs/processing.md). Not in the paper.
    flatten: bool = True
    flatten_degree: int = 2  # of the fitted log surface: 0 plane, 1 bilinear, 2 quadratic
    flatten_blocks: int = 15  # the fit reads the mean of flatten_blocks² equal areas of the crop
    dtype: str = "float16"

    def __post_init__(self):
        if not self.grid_average_deg >= 0:
            raise BtfscanError(f"grid_average_deg (--grid-average) must be >= 0 degrees, got {self.grid_average_deg}")
        if self.flatten_degree not in (0, 1, 2):
            raise BtfscanError(f"flatten_degree (--flatten-degree) must be 0, 1 or 2, got {self.flatten_degree}")
        if not 3 <= self.flatten_blocks <= 100:
            raise BtfscanError(f"flatten_blocks must be 3 to 100, got {self.flatten_blocks}")
        if self.warp_interpolation not in WARP_INTERPOLATION:
            raise BtfscanError(f"warp_interpolation must be one of {', '.join(WARP_INTERPOLATION)}, "
                               f"got {self.warp_interpolation!r}")
        if self.dtype not in ("float16", "float32"):
            raise BtfscanError(f"dtype must be 'float16' or 'float32', got {self.dtype!r}")
        if self.black_degree not in (0, 1, 2):
            raise BtfscanError(f"black_degree (--black-degree) must be 0, 1 or 2, got {self.black_degree}")
        if self.window is not None and not self.window >= 0:
            raise BtfscanError(f"window (--window) must be >= 0 frames or None, got {self.window}")
        at_least = {"scan_reduce": 1, "n_bright": 0, "rotation_rounds": 0, "plane_frames_per_slice": 1,
                    "plane_fit_size": 8, "plane_pca_k": 1}
        for name, lo in at_least.items():
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= lo):
                raise BtfscanError(f"{name} must be an integer >= {lo}, got {value!r}")
        if not 0 < self.step_deg <= 90:
            raise BtfscanError(f"step_deg must be in (0, 90] degrees, got {self.step_deg}")
        lo, hi = self.plane_height_range_mm
        if not lo < hi:
            raise BtfscanError(f"plane_height_range_mm must be (low, high) with low < high, got {(lo, hi)}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["plane_height_range_mm"] = list(self.plane_height_range_mm)
        return d

    def subset(self, prefix_or_names) -> dict:
        """The settings one stage depends on (its part of the cache key)."""
        d = self.to_dict()
        return {k: d[k] for k in d if any(k.startswith(n) for n in prefix_or_names)}


def search_window(settings: ProcessSettings, n_frames: int) -> int:
    """± frames searched for the sharpest frame: the paper's ±4 at 900 frames a turn, scaled
    to the video's length (so short test captures keep the same angular window)."""
    if settings.window is not None:
        return int(settings.window)
    return max(1, int(round(4 * n_frames / 900)))


#: the settings each cached stage depends on (prefixes of setting names)
SELECT_KEYS = ("step_deg", "window", "n_bright", "specular_offset_deg", "dark", "saturated", "rotation_rounds")
PLANE_KEYS = ("fit_plane", "plane_")
SLICE_KEYS = ("black_", "resample", "warp_", "grid_", "dark", "saturated")
#: the settings of the poses of the frames averaged into grid images
WINDOW_KEYS = ("grid_", "dark", "saturated")

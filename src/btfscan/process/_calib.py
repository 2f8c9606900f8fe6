"""Stage 2: camera calibration from a checkerboard recording and removal of lens distortion
(paper §IV-C, Bouguet's method = OpenCV's calibrateCamera; docs/processing.md)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from btfscan._errors import BtfscanError


@dataclass
class CameraModel:
    """Pinhole intrinsics ``K`` (3×3, pixels) and OpenCV distortion ``dist`` (k1 k2 p1 p2 k3)."""

    K: NDArray[np.float64]
    dist: NDArray[np.float64]
    width: int
    height: int
    rms: float = 0.0
    n_views: int = 0

    def to_dict(self) -> dict:
        return {"K": np.asarray(self.K).tolist(), "dist": np.asarray(self.dist).ravel().tolist(),
                "width": self.width, "height": self.height, "rms": self.rms, "n_views": self.n_views}

    @classmethod
    def from_dict(cls, d: dict) -> "CameraModel":
        return cls(np.asarray(d["K"], float), np.asarray(d["dist"], float), int(d["width"]), int(d["height"]),
                   float(d.get("rms", 0.0)), int(d.get("n_views", 0)))


def find_checkerboard(gray: NDArray[np.uint8], pattern: tuple[int, int], *, detect_width: int = 640):
    """Inner corners (n, 2) of a checkerboard of ``pattern`` = (columns, rows) inner corners, or None.

    Detection runs on a copy downscaled to ``detect_width``; corners are refined at full size
    with :func:`cv2.cornerSubPix`.
    """
    h, w = gray.shape[:2]
    s = min(1.0, detect_width / w)
    small = cv2.resize(gray, (int(round(w * s)), int(round(h * s))), interpolation=cv2.INTER_AREA) if s < 1 else gray
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(small, pattern, flags=flags)
    if not found:
        return None
    corners = corners.reshape(-1, 2) / s
    # refine window: a third of the smallest square spacing, at least 3 px
    d = np.linalg.norm(np.diff(corners.reshape(pattern[1], pattern[0], 2), axis=1), axis=-1).min()
    win = int(max(3, min(11, d / 3)))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    c = cv2.cornerSubPix(gray, corners.astype(np.float32).reshape(-1, 1, 2), (win, win), (-1, -1), crit)
    return c.reshape(-1, 2).astype(np.float64)


def calibrate_camera(
    frames,
    *,
    pattern: tuple[int, int],
    square_mm: float,
    min_views: int = 5,
    label: str = "calibration",
    progress: bool = True,
) -> CameraModel:
    """Calibrate from an iterable of frames (uint8 gray or RGB) showing the checkerboard.

    ``pattern`` is (columns, rows) of inner corners. Raises :class:`BtfscanError` naming
    ``label`` when fewer than ``min_views`` frames show the whole pattern.
    """
    obj = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0: pattern[0], 0: pattern[1]].T.reshape(-1, 2) * float(square_mm)
    obj_pts, img_pts = [], []
    size = None
    n_seen = 0
    for f in tqdm(frames, desc="calibrate", unit="frame", disable=None if progress else True, leave=False):
        g = f if f.ndim == 2 else cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)
        size = (g.shape[1], g.shape[0])
        n_seen += 1
        c = find_checkerboard(g, pattern)
        if c is not None:
            obj_pts.append(obj)
            img_pts.append(c.astype(np.float32))
    if len(img_pts) < min_views:
        raise BtfscanError(
            f"{label}: the {pattern[0]}×{pattern[1]} checkerboard was found in {len(img_pts)} of {n_seen} frames; "
            f"expected at least {min_views}"
        )
    rms, K, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, size, None, None,
                                             flags=cv2.CALIB_FIX_K3)
    return CameraModel(np.asarray(K, float), np.asarray(dist, float).ravel(), size[0], size[1], float(rms),
                       len(img_pts))


class Undistorter:
    """Removes lens distortion with precomputed maps; the output keeps the camera matrix ``K``
    (so poses are solved with zero distortion afterwards)."""

    def __init__(self, camera: CameraModel):
        self.camera = camera
        self.map1, self.map2 = cv2.initUndistortRectifyMap(
            camera.K, camera.dist, None, camera.K, (camera.width, camera.height), cv2.CV_16SC2
        )
        self._monotone: bool | None = None

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if image.shape[1] != self.camera.width or image.shape[0] != self.camera.height:
            raise BtfscanError(
                f"frame of {image.shape[1]}×{image.shape[0]} px, but the camera was calibrated at "
                f"{self.camera.width}×{self.camera.height}"
            )
        return cv2.remap(image, self.map1, self.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def region(self, image: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """The undistorted frame's pixels [y0:y1, x0:x1] only (``__call__(image)[y0:y1, x0:x1]``)."""
        return cv2.remap(image, self.map1[y0:y1, x0:x1], self.map2[y0:y1, x0:x1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)

    def region_from(self, read, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """:meth:`region` of a frame of which only the pixels it reads are made: ``read(sx0, sy0,
        sx1, sy1)`` returns the distorted frame's box [sy0:sy1, sx0:sx1] (the same values)."""
        sx0, sy0, sx1, sy1 = self.source_box(x0, y0, x1, y1)
        src = read(sx0, sy0, sx1, sy1)
        m1 = self.map1[y0:y1, x0:x1]
        h, w = m1.shape[:2]
        shifted = (m1.reshape(h, 2 * w) - np.tile(np.array([sx0, sy0], np.int16), w)).reshape(h, w, 2)  # rows at once
        return cv2.remap(src, shifted, self.map2[y0:y1, x0:x1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def source_box(self, x0: int, y0: int, x1: int, y1: int) -> tuple[int, int, int, int]:
        """The distorted frame's box (sx0, sy0, sx1, sy1) that :meth:`region_from` reads for the
        undistorted box [y0:y1, x0:x1]: its bilinear taps, clipped to the frame."""
        m1 = self.map1[y0:y1, x0:x1]
        if self._monotone is None:  # source x grows along rows, y down columns: a sane lens
            mx, my = self.map1[..., 0].astype(np.int32), self.map1[..., 1].astype(np.int32)
            self._monotone = bool(np.all(np.diff(mx, axis=1) >= 0) and np.all(np.diff(my, axis=0) >= 0))
        if self._monotone and m1.size:  # the extremes are on the box's edges
            lo = (int(m1[:, 0, 0].min()), int(m1[0, :, 1].min()))
            hi = (int(m1[:, -1, 0].max()), int(m1[-1, :, 1].max()))
        else:
            lo, hi = (int(m1[..., 0].min()), int(m1[..., 1].min())), (int(m1[..., 0].max()), int(m1[..., 1].max()))
        # the bilinear taps (and, at the frame's edge, the pixels the border repeats)
        sx0, sy0 = max(0, int(lo[0])), max(0, int(lo[1]))
        sx1 = max(min(self.camera.width, int(hi[0]) + 2), sx0 + 1)
        sy1 = max(min(self.camera.height, int(hi[1]) + 2), sy0 + 1)
        sx0, sy0 = min(sx0, sx1 - 1), min(sy0, sy1 - 1)
        return sx0, sy0, sx1, sy1

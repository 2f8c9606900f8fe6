"""Stage 4: directions (paper §IV-C "Obtaining View and Illumination Directions"; docs/conventions.md).

θv, φv come from the camera's extrinsics (pose from the registered border corners and the
intrinsics), expressed at the sample centre in the sample's own frame (the board frame moved
down by the fitted height and tilted by the fitted tilt). φi follows from the arm coupling
(axial φi = φv + α, diagonal φi = 360° + α − φv); θi from the LED's position on the rig: its
elevation and azimuth offset as measured from the light calibration recording where the capture
has one (``docs/lights.md``), else the rig file's nominal values.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from btfscan.geometry import SliceSpec, vectors_to_angles
from btfscan.process._register import SamplePlane, camera_centre


def sample_frame_rotation(plane: SamplePlane) -> NDArray[np.float64]:
    """Rotation R (3×3) taking board-frame vectors into the tilted sample frame (minimal
    rotation of +z onto the plane normal; identity for an untilted plane)."""
    n = np.array([-plane.tilt_x, -plane.tilt_y, 1.0])
    n /= np.linalg.norm(n)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(n, z)  # rotation axis taking n to z
    s, c = np.linalg.norm(v), float(n @ z)
    if s < 1e-12:
        return np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * ((1 - c) / s**2)


def sample_centre(plane: SamplePlane) -> NDArray[np.float64]:
    return np.array([0.0, 0.0, -plane.height_mm])


def view_angles(rvec, tvec, plane: SamplePlane = SamplePlane(), point=None) -> tuple[float, float]:
    """(θv, φv) in degrees of the camera seen from ``point`` (default the sample centre), sample frame."""
    C = camera_centre(rvec, tvec)
    p = sample_centre(plane) if point is None else np.asarray(point, float)
    v = sample_frame_rotation(plane) @ (C - p)
    t, ph = vectors_to_angles(v)
    return float(t), float(ph)


def arm_azimuth(theta_v: float, phi_v: float, plane: SamplePlane = SamplePlane()) -> float:
    """Azimuth (degrees) of the camera arm about the rotation axis (the board frame's z) for a
    camera seen from the sample centre at (θv, φv) in the tilted sample frame: the angle the arm
    coupling turns the light arm by (paper §IV-C). On a tilted sample the two azimuths differ by up
    to the tilt × cot θv (0.33° for a 0.19° tilt at θv = 30°).

    >>> round(arm_azimuth(30.0, 123.0), 9), round(arm_azimuth(30.0, 90.0, SamplePlane(tilt_x=0.19 * np.pi / 180)), 3)
    (123.0, 90.329)
    """
    t, p = np.radians(theta_v), np.radians(phi_v)
    v = np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])
    b = sample_frame_rotation(plane).T @ v
    return float(np.degrees(np.arctan2(b[1], b[0])) % 360.0)


def light_position(spec: SliceSpec, phi_v: float, *, distance_mm: float, lights=None) -> NDArray[np.float64]:
    """LED position in the board frame (mm) for camera-arm azimuth φv (board frame, see
    :func:`arm_azimuth`): elevation θi of the slice's LED and φi from the arm coupling, at
    ``distance_mm`` from the board origin. Nominal unless
    ``lights`` (a :class:`~btfscan.process.LightEstimate` from the light calibration recording,
    ``docs/lights.md``) gives the LED's measured elevation and azimuth offset.

    >>> from btfscan.geometry import SliceKind
    >>> np.round(light_position(SliceSpec(SliceKind.AXIAL, 30, 30, 90), 0.0, distance_mm=200), 6).tolist()
    [0.0, 100.0, 173.205081]
    """
    if lights is not None:
        spec = lights.spec(spec)
    phi_i = float(spec.light_azimuth(phi_v))
    t, p = np.radians(spec.theta_i), np.radians(phi_i)
    return distance_mm * np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def light_angles(light_pos, plane: SamplePlane = SamplePlane(), point=None) -> tuple[float, float]:
    """(θi, φi) in degrees of an LED at ``light_pos`` seen from ``point`` (default sample centre)."""
    p = sample_centre(plane) if point is None else np.asarray(point, float)
    v = sample_frame_rotation(plane) @ (np.asarray(light_pos, float) - p)
    t, ph = vectors_to_angles(v)
    return float(t), float(ph)


def point_directions(points_mm: NDArray, camera_pos: NDArray, light_pos: NDArray) -> NDArray[np.float64]:
    """(P, 4) θi, φi, θv, φv at board-plane points (P, 3) for a point light and a pinhole camera
    (board frame, untilted) — used for the black reference's per-point BRDF values."""
    pts = np.asarray(points_mm, float)
    ti, pi = vectors_to_angles(np.asarray(light_pos, float)[None, :] - pts)
    tv, pv = vectors_to_angles(np.asarray(camera_pos, float)[None, :] - pts)
    return np.column_stack([ti, pi, tv, pv])


def irradiance_factor(points_mm: NDArray, light_pos: NDArray) -> NDArray[np.float64]:
    """Relative irradiance of a point light at ``points`` versus the board origin (inverse square)."""
    L = np.asarray(light_pos, float)
    d2 = np.sum((L[None, :] - np.asarray(points_mm, float)) ** 2, axis=1)
    return float(L @ L) / d2

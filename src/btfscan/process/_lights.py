"""Light directions measured from the light calibration recording (``docs/lights.md``).

The paper takes the light directions from the rig's construction (paper §IV-C, "Obtaining View
and Illumination Directions"): the LED's elevation and the arm coupling. A home-built gantry is
never exactly nominal, so the capture may hold stills of a chrome ball on the board
(``rig.toml`` ``[lights]``: ``L1_*.png`` with the lower LED lit, ``L2_*.png`` with the upper one,
at several arm positions). For each still:

1. the camera pose from the white border, as for every frame of a slice (paper §IV-C);
2. the ball's limb: edge points along rays from its expected place, a circle of the expected
   radius found among them (RANSAC), refined to sub-pixel; the limb of a sphere is a circular
   cone about the direction of its centre, so a plane fitted to the limb's unit rays gives that
   direction (:func:`limb_direction`);
3. the highlight: the centroid of the LED's saturated reflection.

The limb's centre rays of all stills (both LEDs: the ball stays put) meet near the ball's
centre, a start for the fit (:func:`nearest_point`); the limb alone is not accurate enough, since
at grazing angles any ball reflects what lies behind it and its outline blurs by a pixel on the
lit side. The fit (:func:`fit_lights`) then takes both LEDs' elevations θk, their azimuths at
camera azimuth φv = 0 (α + δk: the arm offset and the LED's own azimuth offset on its arm; only
their sum acts) and the ball's centre B, and minimises the distance between each still's
highlight and where the model puts it: the mirror point on the sphere (B, r) of the LED at
``gantry.light_distance_mm`` from the board origin and azimuth φ = 360° + α + δk − φv (the
diagonal coupling; axial: φv + α + δk), seen by that still's camera (:func:`mirror_points`).
In the diagonal coupling the LED turns against the camera, so the highlight crosses the ball
during the turn and the ball's height is not confounded with the LEDs' elevations, as it would
be in the axial coupling (a fixed LED seen from a fixed camera in the arm's frame). Standard
errors come from the fit's Jacobian and residuals. The arm offset α is reported as the mean of
the two LEDs' azimuth offsets, each δk relative to it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from btfscan._errors import BtfscanError
from btfscan.geometry import SliceKind, SliceSpec, circular_difference, wrap_degrees
from btfscan.process._photometric import linearize

STILL_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
MIN_STILLS = 3  # per LED
NO_RECORDING_WARNING = ("no light calibration recording ({path}): the light directions follow the nominal rig "
                        "(gantry.light_elevations_deg, gantry.arm_offset_deg); docs/lights.md")


@dataclass(frozen=True)
class LightEstimate:
    """The LEDs' directions measured from the light calibration recording (degrees, board frame).

    ``elevations_deg``: L1, L2 seen from the board origin; ``azimuth_offsets_deg``: each LED's
    azimuth when the camera arm is at φv = 0 (α + δk); ``arm_offset_deg`` their mean (α) and
    ``led_azimuth_offsets_deg`` each δk; ``*_se_deg``: standard errors of the fit (1σ);
    ``residual_rms_px``: RMS distance of each LED's highlights from the fitted model's (pixels)."""

    nominal_elevations_deg: tuple[float, float]
    elevations_deg: tuple[float, float]
    elevation_se_deg: tuple[float, float]
    azimuth_offsets_deg: tuple[float, float]
    azimuth_se_deg: tuple[float, float]
    arm_offset_deg: float
    arm_offset_se_deg: float
    led_azimuth_offsets_deg: tuple[float, float]
    ball_centre_mm: tuple[float, float, float]
    ball_centre_se_mm: float
    residual_rms_px: tuple[float, float]
    stills: tuple[int, int]
    source: str = ""

    def led_of(self, theta_i: float) -> int:
        """0 for L1, 1 for L2: the LED whose nominal elevation is nearest ``theta_i``."""
        lo, hi = self.nominal_elevations_deg
        return 0 if abs(theta_i - lo) <= abs(theta_i - hi) else 1

    def spec(self, spec: SliceSpec) -> SliceSpec:
        """``spec`` with its LED's measured elevation and azimuth offset (for the light only)."""
        k = self.led_of(spec.theta_i)
        return SliceSpec(spec.kind, self.elevations_deg[k], spec.theta_v, self.azimuth_offsets_deg[k])

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "LightEstimate":
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


def light_stills(root, rig) -> dict[int, list[Path]]:
    """The stills of the light calibration recording of the capture folder ``root`` per LED
    (0: ``L1_*``, 1: ``L2_*``); empty when it has none (``rig.lights.path`` missing or without
    such stills)."""
    folder = Path(root) / rig.lights.path
    if not folder.is_dir():
        return {}
    out: dict[int, list[Path]] = {}
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() in STILL_SUFFIXES:
            for k in (0, 1):
                if p.name.upper().startswith(f"L{k + 1}_"):
                    out.setdefault(k, []).append(p)
    return out


# --------------------------------------------------------------------------------------------
# per-still geometry


def limb_direction(rays: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Axis c (unit), cos of the half-angle and residuals (rad) of the circular cone through unit rays
    (n, 3): the limb of a sphere seen by a pinhole camera; c is the direction of its centre.

    >>> c = np.array([0.1, -0.05, 1.0]); c /= np.linalg.norm(c)
    >>> e1 = np.cross(c, [1.0, 0, 0]); e1 /= np.linalg.norm(e1); e2 = np.cross(c, e1)
    >>> t = np.linspace(0, 6, 40)[:, None]; rho = 0.03
    >>> u = np.cos(rho) * c + np.sin(rho) * (np.cos(t) * e1 + np.sin(t) * e2)
    >>> axis, k, res = limb_direction(u)
    >>> bool(np.allclose(axis, c)), round(float(np.arccos(k)), 6), float(np.abs(res).max()) < 1e-9
    (True, 0.03, True)
    """
    u = np.asarray(rays, np.float64)
    m = u.mean(axis=0)
    w, v = np.linalg.eigh((u - m).T @ (u - m))
    c = v[:, 0]
    if c @ m < 0:
        c = -c
    k = float(c @ m)
    return c, k, u @ c - k


def _luminance(rgb_lin: np.ndarray) -> np.ndarray:
    return (0.2126 * rgb_lin[..., 0] + 0.7152 * rgb_lin[..., 1] + 0.0722 * rgb_lin[..., 2]).astype(np.float32)


def _highlight(lum: np.ndarray, centre: np.ndarray, radius_px: float, label: str) -> np.ndarray:
    """Sub-pixel centroid (x, y) of the LED's reflection on the ball (undistorted image)."""
    H, W = lum.shape
    x0, y0 = (max(0, int(v - 1.3 * radius_px)) for v in centre)
    x1, y1 = min(W, int(centre[0] + 1.3 * radius_px) + 1), min(H, int(centre[1] + 1.3 * radius_px) + 1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        raise BtfscanError(f"{label}: the ball is not in the still (expected near the board centre)")
    roi = lum[y0:y1, x0:x1]
    j = int(np.argmax(roi))
    py, px = divmod(j, roi.shape[1])
    peak = float(roi[py, px])
    background = float(np.percentile(roi, 90))
    if peak < 0.9 or peak < 4 * background:
        raise BtfscanError(f"{label}: no LED highlight on a chrome ball found (brightest {peak:.2f} against "
                           f"{background:.2f} around it; expected a saturated reflection of the lit LED)")
    h = 6
    a0, a1 = max(0, py - h), min(roi.shape[0], py + h + 1)
    b0, b1 = max(0, px - h), min(roi.shape[1], px + h + 1)
    win = roi[a0:a1, b0:b1].astype(np.float64)
    w = np.clip(win - 0.5 * peak, 0, None)
    yy, xx = np.mgrid[a0:a1, b0:b1]
    return np.array([x0 + (w * xx).sum() / w.sum(), y0 + (w * yy).sum() / w.sum()])


def _limb_points(lum: np.ndarray, centre: np.ndarray, radius_px: float, *, lo: float, hi: float,
                 n_rays: int = 360) -> tuple[np.ndarray, np.ndarray]:
    """Per ray from ``centre``: sub-pixel radii of the local maxima of the log-luminance gradient
    along the ray between lo·R and hi·R; returns (ray index, radius) of every candidate."""
    g = cv2.GaussianBlur(np.log(np.maximum(lum, 1e-3)), (0, 0), 1.0)
    step = 0.5
    rad = np.arange(lo * radius_px, hi * radius_px, step)
    ang = np.linspace(0, 2 * np.pi, n_rays, endpoint=False)
    mx = (centre[0] + np.cos(ang)[:, None] * rad[None, :]).astype(np.float32)
    my = (centre[1] + np.sin(ang)[:, None] * rad[None, :]).astype(np.float32)
    prof = cv2.remap(g, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    d = np.abs(np.gradient(prof, step, axis=1))
    peak = (d[:, 1:-1] > d[:, :-2]) & (d[:, 1:-1] >= d[:, 2:]) & (d[:, 1:-1] > 0.02)
    ri, ci = np.nonzero(peak)
    ci = ci + 1
    y0, y1, y2 = d[ri, ci - 1], d[ri, ci], d[ri, ci + 1]
    den = y0 - 2 * y1 + y2
    off = np.where(np.abs(den) > 1e-12, 0.5 * (y0 - y2) / np.where(np.abs(den) > 1e-12, den, 1), 0.0)
    return ri, rad[ci] + np.clip(off, -0.5, 0.5) * step, d[ri, ci]


def _fit_circle(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    A = np.column_stack([x, y, np.ones_like(x)])
    sol, *_ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
    cx, cy = sol[0] / 2, sol[1] / 2
    return cx, cy, math.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0))


def _limb(lum: np.ndarray, centre: np.ndarray, radius_px: float, label: str, rng) -> tuple[np.ndarray, float]:
    """Limb of the ball: RANSAC circle of about the expected radius among edge candidates, then
    edges re-measured around it; returns the sub-pixel limb points (n, 2) and their circle radius."""
    ang = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    ri, r, _ = _limb_points(lum, centre, radius_px, lo=0.6, hi=1.5)
    if len(r) < 20:
        raise BtfscanError(f"{label}: no chrome ball found near the board centre (expected its outline of "
                           f"≈ {radius_px:.0f} px radius)")
    px = centre[0] + np.cos(ang[ri]) * r
    py = centre[1] + np.sin(ang[ri]) * r
    best, best_n = None, 0
    for _ in range(300):
        i = rng.choice(len(px), 3, replace=False)
        try:
            cx, cy, cr = _fit_circle(px[i], py[i])
        except np.linalg.LinAlgError:
            continue
        if not (0.96 * radius_px < cr < 1.04 * radius_px):
            continue
        inl = np.abs(np.hypot(px - cx, py - cy) - cr) < 1.5
        n = len(np.unique(ri[inl]))
        if n > best_n:
            best, best_n = (cx, cy, cr), n
    if best is None or best_n < 90:
        raise BtfscanError(f"{label}: no chrome ball outline found near the board centre ({best_n} of 360 "
                           f"directions fit a circle of ≈ {radius_px:.0f} px radius)")
    # re-measure from the fitted centre, within ±4 px of its radius: the strongest edge per ray
    for _ in range(2):
        c = np.array(best[:2])
        ri, r, s = _limb_points(lum, c, best[2], lo=1 - 4 / best[2], hi=1 + 4 / best[2])
        keep = {}
        for a, rr, ss in zip(ri, r, s):
            if a not in keep or ss > keep[a][1]:
                keep[a] = (rr, ss)
        a = np.array(sorted(keep))
        rr = np.array([keep[k][0] for k in a])
        pts = np.column_stack([c[0] + np.cos(ang[a]) * rr, c[1] + np.sin(ang[a]) * rr])
        res = np.hypot(pts[:, 0] - best[0], pts[:, 1] - best[1]) - best[2]
        mad = 1.4826 * np.median(np.abs(res - np.median(res))) + 0.05
        ok = np.abs(res - np.median(res)) < 3 * mad
        pts = pts[ok]
        best = _fit_circle(pts[:, 0], pts[:, 1])
    return pts, float(best[2])


@dataclass
class _Still:
    path: Path
    led: int
    C: np.ndarray  # camera centre, board frame
    R: np.ndarray  # board -> camera
    phi_arm: float  # camera azimuth (board frame)
    t: np.ndarray  # board -> camera translation
    K: np.ndarray  # camera matrix of the undistorted still
    centre_ray: np.ndarray  # board frame unit vector towards the ball's centre (from its limb)
    highlight_px: np.ndarray  # the highlight's centroid in the undistorted still


def _measure_still(path: Path, led: int, *, rig, cam, und, layout, rng) -> _Still | str:
    from btfscan.process._register import camera_centre
    from btfscan.process._select import frame_geometry

    raw = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if raw is None:
        raise BtfscanError(f"{path}: light calibration still unreadable")
    raw = raw[..., ::-1]
    if raw.shape[1] != cam.width or raw.shape[0] != cam.height:
        raise BtfscanError(f"{path}: still is {raw.shape[1]}×{raw.shape[0]}, the camera was calibrated at "
                           f"{cam.width}×{cam.height}")
    label = str(path)
    geo = frame_geometry(raw, 0, cam, und, layout, label)
    if isinstance(geo, str):
        return geo
    R = cv2.Rodrigues(np.asarray(geo.rvec, np.float64))[0]
    tvec = np.asarray(geo.tvec, np.float64).ravel()
    C = camera_centre(geo.rvec, geo.tvec)
    K = np.asarray(cam.K, np.float64)
    lum = _luminance(linearize(und(np.ascontiguousarray(raw)), rig.camera.response))
    radius = rig.lights.ball_diameter_mm / 2
    guess = np.array([0.0, 0.0, radius])
    pc = K @ (R @ guess + tvec)
    centre = pc[:2] / pc[2]
    radius_px = K[0, 0] * radius / np.linalg.norm(R @ guess + tvec)
    pts, _ = _limb(lum, centre, radius_px, label, rng)
    Kinv = np.linalg.inv(K)
    rays = np.column_stack([pts, np.ones(len(pts))]) @ Kinv.T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    c, _, _ = limb_direction(rays)
    hl = _highlight(lum, centre, radius_px, label)
    return _Still(path=path, led=led, C=C, R=R, phi_arm=float(np.degrees(np.arctan2(C[1], C[0])) % 360.0),
                  t=tvec, K=K, centre_ray=R.T @ c, highlight_px=hl)


def nearest_point(origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The point nearest to the lines origin + t·direction (least squares) and each line's distance.

    >>> o = np.array([[0.0, -100, 100], [100, 0, 100], [-100, 0, 100]]); p = np.array([1.0, 2, 3])
    >>> d = (p - o) / np.linalg.norm(p - o, axis=1, keepdims=True)
    >>> q, dist = nearest_point(o, d); np.round(q, 9).tolist(), float(dist.max()) < 1e-9
    ([1.0, 2.0, 3.0], True)
    """
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, d in zip(origins, directions):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    q = np.linalg.solve(A, b)
    dist = np.array([np.linalg.norm((np.eye(3) - np.outer(d, d)) @ (q - o)) for o, d in zip(origins, directions)])
    return q, dist


def estimate_lights(root, rig, camera, *, warnings: list[str] | None = None) -> LightEstimate | None:
    """The LED directions from the light calibration recording of the capture folder ``root``
    with rig file ``rig`` (a :class:`btfscan.io.Rig`), seen by ``camera`` (a calibrated
    :class:`~btfscan.process.CameraModel`); see the module docstring. None, with a warning
    appended to ``warnings``, when the capture has no recording.

    Raises :class:`btfscan.BtfscanError` naming the still when a still shows no ball or no
    highlight, and naming the folder when fewer than 3 stills of an LED can be measured."""
    from btfscan.process._calib import Undistorter
    from btfscan.process._stages import _layout

    stills = light_stills(root, rig)
    if not stills:
        if warnings is not None:
            warnings.append(NO_RECORDING_WARNING.format(path=Path(root) / rig.lights.path))
        return None
    cam, und, layout = camera, Undistorter(camera), _layout(rig.board)
    folder = Path(root) / rig.lights.path
    for k in (0, 1):
        if len(stills.get(k, [])) < MIN_STILLS:
            raise BtfscanError(f"{folder}: {len(stills.get(k, []))} stills L{k + 1}_*.png of the light calibration "
                               f"recording, expected at least {MIN_STILLS} for each LED (docs/lights.md)")
    rng = np.random.default_rng(0)
    measured: list[_Still] = []
    for k in (0, 1):
        for p in stills[k]:
            m = _measure_still(p, k, rig=rig, cam=cam, und=und, layout=layout, rng=rng)
            if isinstance(m, str):
                if warnings is not None:
                    warnings.append(f"{m}; still left out of the light calibration")
                continue
            measured.append(m)
    for k in (0, 1):
        n = sum(m.led == k for m in measured)
        if n < MIN_STILLS:
            raise BtfscanError(f"{folder}: the border was found in only {n} stills L{k + 1}_*.png, expected at "
                               f"least {MIN_STILLS} for each LED")
    radius = rig.lights.ball_diameter_mm / 2
    origins = np.array([m.C for m in measured])
    try:  # the limb's centre rays: a start for the ball's centre (their bias is the fit's to remove)
        B0, _ = nearest_point(origins, np.array([m.centre_ray for m in measured]))
    except np.linalg.LinAlgError:
        B0 = np.array([0.0, 0.0, radius])
    fit = fit_lights(measured, B0, radius=radius, distance_mm=rig.gantry.light_distance_mm,
                     nominal=rig.gantry.light_elevations_deg, arm_offset_deg=rig.gantry.arm_offset_deg,
                     diagonal=rig.lights.kind == SliceKind.DIAGONAL.value)
    return LightEstimate(nominal_elevations_deg=tuple(float(v) for v in rig.gantry.light_elevations_deg),
                         source=str(folder), **fit)


def mirror_points(B: np.ndarray, radius: float, C: np.ndarray, P: np.ndarray, *, iterations: int = 12) -> np.ndarray:
    """Points S (m, 3) on the sphere (B, radius) where a camera at C (m, 3) sees the reflection
    of a point light at P (m, 3): the normal bisects the directions to C and to P (fixed point).

    >>> S = mirror_points(np.zeros(3), 5.0, np.array([[0.0, -200, 150]]), np.array([[0.0, 200, 150]]))
    >>> np.round(S, 9).tolist()
    [[0.0, 0.0, 5.0]]
    """
    def unit(v):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    n = unit(unit(P - B) + unit(C - B))
    for _ in range(iterations):
        S = B + radius * n
        n = unit(unit(P - S) + unit(C - S))
    return B + radius * n


def _led_positions(theta, offset, phi_arm, led, distance, diagonal):
    th = np.radians(np.asarray(theta)[led])
    phi = np.radians((360.0 + np.asarray(offset)[led] - phi_arm) if diagonal else (phi_arm + np.asarray(offset)[led]))
    return distance * np.column_stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)])


def fit_lights(stills: list, B0: np.ndarray, *, radius: float, distance_mm: float, nominal, arm_offset_deg: float,
               diagonal: bool) -> dict:
    """Least-squares fit of both LEDs' elevations and azimuth offsets and the ball's centre to the
    highlights of every still (their image positions against the mirror points of the model),
    with standard errors from the Jacobian and the residuals (robust: soft-L1 past 0.5 px)."""
    from scipy.optimize import least_squares

    led = np.array([m.led for m in stills])
    phi = np.array([m.phi_arm for m in stills])
    C = np.array([m.C for m in stills])
    R = np.array([m.R for m in stills])
    t = np.array([m.t for m in stills])
    K = stills[0].K
    hl = np.array([m.highlight_px for m in stills])

    def residual(x):
        P = _led_positions(x[0:2], x[2:4], phi, led, distance_mm, diagonal)
        S = mirror_points(x[4:7], radius, C, P)
        q = np.einsum("mij,mj->mi", R, S) + t
        q = q @ K.T
        return (q[:, :2] / q[:, 2:3] - hl).ravel()

    x0 = np.concatenate([np.asarray(nominal, float), [arm_offset_deg, arm_offset_deg], B0])
    res = least_squares(residual, x0, loss="soft_l1", f_scale=0.5, x_scale=[1, 1, 1, 1, 0.1, 0.1, 0.1])
    r = res.fun.reshape(-1, 2)
    m, p = r.size, len(x0)
    J = res.jac
    s2 = float(np.sum(r ** 2) / max(m - p, 1))
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.nan)
    se = np.sqrt(np.clip(np.diag(cov), 0, None))
    x = res.x
    a1, a2 = float(wrap_degrees(x[2])), float(wrap_degrees(x[3]))
    alpha = float(wrap_degrees(a1 + 0.5 * float(circular_difference(a2, a1))))
    rms = tuple(float(np.sqrt(np.mean(np.sum(r[led == k] ** 2, axis=1)))) for k in (0, 1))
    return dict(elevations_deg=(float(x[0]), float(x[1])), elevation_se_deg=(float(se[0]), float(se[1])),
                azimuth_offsets_deg=(a1, a2), azimuth_se_deg=(float(se[2]), float(se[3])), arm_offset_deg=alpha,
                arm_offset_se_deg=float(0.5 * math.sqrt(cov[2, 2] + cov[3, 3] + 2 * cov[2, 3]))
                if np.all(np.isfinite(cov[2:4, 2:4])) else math.nan,
                led_azimuth_offsets_deg=(float(circular_difference(a1, alpha)), float(circular_difference(a2, alpha))),
                ball_centre_mm=tuple(float(v) for v in x[4:7]), ball_centre_se_mm=float(np.max(se[4:7])),
                residual_rms_px=rms, stills=(int(np.sum(led == 0)), int(np.sum(led == 1))))


def light_stage(inputs, cam, cache) -> tuple[LightEstimate | None, list[str]]:
    """The pipeline's light stage: :func:`estimate_lights` of the capture (cached by the stills,
    the camera and the rig's gantry, board and ``[lights]``), and its warnings."""
    from btfscan.process._cache import stage_key

    capture, rig = inputs.capture, inputs.rig
    stills = light_stills(capture.root, rig)
    key = stage_key("lights", files={"stills": [p for k in sorted(stills) for p in stills[k]]},
                    camera=cam.to_dict(), gantry=asdict(rig.gantry), board=asdict(rig.board),
                    lights=asdict(rig.lights), response=rig.camera.response)
    hit = cache.load(key)
    if hit is not None:
        meta = hit[1]
        est = meta.get("estimate")
        return (LightEstimate.from_dict(est) if est else None), list(meta.get("warnings", []))
    warnings: list[str] = []
    est = estimate_lights(capture.root, rig, cam, warnings=warnings)
    cache.save(key, {}, {"estimate": est.to_dict() if est is not None else None, "warnings": warnings})
    return est, warnings

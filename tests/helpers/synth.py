"""Small synthetic renderer of the board and the sample seen by a pinhole camera with lens
distortion, for the process stage's own tests and benchmarks (ray casting, vectorised).

It is independent of the virtual gantry (``btfscan simulate``): a flat, view-independent scene
with an optional shading factor, enough to give the geometric stages exact ground truth.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from btfscan.colour import srgb_decode, srgb_encode
from btfscan.process import BoardLayout, SamplePlane


def look_at_pose(theta_v: float, phi_v: float, distance_mm: float, *, roll_deg: float = 0.0,
                 target=(0.0, 0.0, 0.0)) -> tuple[NDArray, NDArray]:
    """(rvec, tvec) of a camera at (θv, φv, distance) from ``target``, looking at it; the image's
    up direction is the projection of +z (of +y at θv ≈ 0), then rolled by ``roll_deg``."""
    t, p = np.radians(theta_v), np.radians(phi_v)
    C = np.asarray(target, float) + distance_mm * np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])
    zc = np.asarray(target, float) - C
    zc /= np.linalg.norm(zc)
    hint = np.array([0.0, 0.0, 1.0]) if theta_v > 1.0 else np.array([0.0, 1.0, 0.0])
    yc = -(hint - (hint @ zc) * zc)
    yc /= np.linalg.norm(yc)
    xc = np.cross(yc, zc)
    a = np.radians(roll_deg)
    xc, yc = np.cos(a) * xc + np.sin(a) * yc, -np.sin(a) * xc + np.cos(a) * yc
    R = np.stack([xc, yc, zc])  # rows: camera axes in world coordinates
    rvec, _ = cv2.Rodrigues(R)
    return rvec.ravel(), -R @ C


_RAY_CACHE: dict = {}


def _camera_rays(K: NDArray, dist: NDArray | None, width: int, height: int, ss: int) -> NDArray:
    key = (tuple(np.asarray(K, float).ravel()), None if dist is None else tuple(np.asarray(dist, float).ravel()),
           width, height, ss)
    if key not in _RAY_CACHE:
        u = (np.arange(width * ss) + 0.5) / ss - 0.5
        v = (np.arange(height * ss) + 0.5) / ss - 0.5
        uu, vv = np.meshgrid(u, v)
        pts = np.stack([uu, vv], -1).reshape(-1, 1, 2).astype(np.float64)
        if dist is not None and np.any(np.asarray(dist) != 0):
            n = cv2.undistortPoints(pts, K, np.asarray(dist, float),
                                    criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)).reshape(-1, 2)
        else:
            n = cv2.undistortPoints(pts, K, None).reshape(-1, 2)
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = np.column_stack([n, np.ones(len(n))])
    return _RAY_CACHE[key]


def pixel_rays(K: NDArray, dist: NDArray | None, width: int, height: int, rvec, tvec, *, ss: int = 1):
    """Camera centre C (3,) and unit world ray directions (height*ss, width*ss, 3)."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, float))
    d = _camera_rays(K, dist, width, height, ss) @ R  # = (R^T d_cam)^T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    C = -R.T @ np.asarray(tvec, float)
    return C, d.reshape(height * ss, width * ss, 3)


def render_board(
    K: NDArray,
    dist: NDArray | None,
    rvec,
    tvec,
    *,
    width: int,
    height: int,
    layout: BoardLayout = BoardLayout(),
    sample=None,
    plane: SamplePlane = SamplePlane(),
    border_value=(0.85, 0.85, 0.85),
    black_value=(0.03, 0.03, 0.03),
    background=(0.2, 0.2, 0.2),
    black=None,
    overlay=None,
    border=None,
    ss: int = 2,
) -> NDArray[np.float32]:
    """Linear RGB float32 (height, width, 3): board plane z = 0 (border, black ring, dot) with the
    sample on ``plane`` inside the window. ``sample(x, y) -> (..., 3)`` gives the sample's values,
    ``black(x, y) -> (..., 3)`` optionally the black material's (default ``black_value``)."""
    C, d = pixel_rays(K, dist, width, height, rvec, tvec, ss=ss)
    t0 = -C[2] / d[..., 2]
    X = C[0] + t0 * d[..., 0]
    Y = C[1] + t0 * d[..., 1]
    img = np.empty(d.shape[:2] + (3,), np.float32)
    img[...] = background
    o = layout.outer_half
    w2 = layout.window_mm / 2
    b2 = o + layout.black_mm
    ax, ay = np.abs(X), np.abs(Y)
    in_black = (ax <= b2) & (ay <= b2)
    if black is None:
        img[in_black] = black_value
    else:
        img[in_black] = black(X[in_black], Y[in_black])
    if overlay is not None:
        ov = overlay(X[in_black], Y[in_black])
        sub = img[in_black]
        okv = np.all(np.isfinite(ov), axis=-1)
        sub[okv] = ov[okv]
        img[in_black] = sub
    dot = (X - layout.dot_xy_mm[0]) ** 2 + (Y - layout.dot_xy_mm[1]) ** 2 <= layout.dot_radius_mm ** 2
    in_border = (ax <= o) & (ay <= o)
    if border is None:
        img[dot] = border_value
        img[in_border] = border_value
    else:
        img[dot] = border(X[dot], Y[dot])
        img[in_border] = border(X[in_border], Y[in_border])
    # sample: intersect the rays with its plane
    a, b, h = plane.tilt_x, plane.tilt_y, plane.height_mm
    ts = (-h + a * C[0] + b * C[1] - C[2]) / (d[..., 2] - a * d[..., 0] - b * d[..., 1])
    Xs = C[0] + ts * d[..., 0]
    Ys = C[1] + ts * d[..., 1]
    in_win = (ax < w2) & (ay < w2)
    if sample is not None:
        img[in_win] = sample(Xs[in_win], Ys[in_win])
    else:
        img[in_win] = 0.4
    if ss > 1:
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return img


def noise_texture(seed: int = 0, *, cells: int = 64, extent_mm: float = 30.0, smooth: float = 1.0):
    """A smooth random colour texture ``f(x, y) -> (..., 3)`` over ±extent/2 (bilinear on a grid)."""
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    grid = ndimage.gaussian_filter(rng.random((cells, cells, 3)), (smooth, smooth, 0))
    grid = (grid - grid.min()) / (grid.max() - grid.min())
    grid = 0.1 + 0.6 * grid

    def f(x, y):
        cx = (np.asarray(x) / extent_mm + 0.5) * (cells - 1)
        cy = (0.5 - np.asarray(y) / extent_mm) * (cells - 1)
        out = np.stack([ndimage.map_coordinates(grid[..., j], [cy, cx], order=1, mode="nearest") for j in range(3)],
                       axis=-1)
        return out.astype(np.float32)

    return f


def to_srgb8(linear: NDArray) -> NDArray[np.uint8]:
    """Linear values, clipped to [0, 1], as 8-bit sRGB."""
    return np.rint(srgb_encode(linear, dtype=np.float64) * 255).astype(np.uint8)


def from_srgb8(img: NDArray) -> NDArray[np.float32]:
    """8-bit sRGB-encoded values to linear float32."""
    return srgb_decode(np.asarray(img, np.float32) / 255.0, dtype=np.float32)


def checkerboard_view(K, dist, rvec, tvec, *, width, height, pattern=(9, 6), square_mm=10.0, ss=2) -> NDArray[np.uint8]:
    """8-bit gray image of a checkerboard with ``pattern`` inner corners (origin at the first inner corner)."""
    C, d = pixel_rays(K, dist, width, height, rvec, tvec, ss=ss)
    t0 = -C[2] / d[..., 2]
    X = C[0] + t0 * d[..., 0]
    Y = C[1] + t0 * d[..., 1]
    i = np.floor(X / square_mm)
    j = np.floor(Y / square_mm)
    inside = (i >= -1) & (i <= pattern[0] - 1) & (j >= -1) & (j <= pattern[1] - 1) & (t0 > 0)
    v = np.where(inside, np.where((i + j) % 2 == 0, 0.1, 0.9), 0.9)
    # white margin around the board
    v = v.astype(np.float32)
    if ss > 1:
        v = cv2.resize(v, (width, height), interpolation=cv2.INTER_AREA)
    return np.rint(v * 255).astype(np.uint8)


def write_synthetic_capture(
    root,
    *,
    width: int = 480,
    height: int = 270,
    focal_px: float = 1000.0,
    dist=(-0.08, 0.03, 0.0, 0.0, 0.0),
    frames_per_slice: int = 72,
    depth_mm: float = 0.3,
    tilt=(0.0, 0.0),
    speed_factor: float = 1.0,
    exposure_jitter: float = 0.2,
    crop_px: int = 64,
    seed: int = 0,
    noise: float = 0.0,
    calib_views: int = 8,
    texture_cells: int = 48,
):
    """Write a small capture folder in the documented format (docs/capture-format.md), rendered
    with :func:`render_board` (Lambertian sample, board, chart, point LED, auto exposure).

    Returns (capture path, truth dict with per-slice frame arrays of the true directions).
    """
    import dataclasses
    import shutil
    from pathlib import Path

    import av

    from btfscan.io import Board, Camera, UtiaBrdf, default_chart_path, default_rig, load_chart, save_rig
    from btfscan.io import write_utia_brdf
    from btfscan.process import led_irradiance

    root = Path(root)
    (root / "videos").mkdir(parents=True, exist_ok=True)
    (root / "calibration").mkdir(exist_ok=True)
    (root / "targets").mkdir(exist_ok=True)
    rig = default_rig(camera=Camera(resolution=(width, height), fps=30.0),
                      board=dataclasses.replace(Board(), crop_px=crop_px))
    save_rig(rig, root / "rig.toml")
    black_rho = np.array([0.04, 0.04, 0.045])
    write_utia_brdf(UtiaBrdf.from_function(lambda ti, pi, tv, pv: np.ones(ti.shape + (3,)) * black_rho / np.pi),
                    root / "targets" / "black.brdf")
    shutil.copy(default_chart_path(), root / "targets" / "chart.toml")
    chart = load_chart(root / "targets" / "chart.toml")
    centres = chart.patch_centers_mm(rig.chart)
    half = rig.chart.patch_mm / 2
    K = np.array([[focal_px, 0, width / 2], [0, focal_px, height / 2], [0, 0, 1.0]])
    dist = np.asarray(dist, float)
    # calibration stills
    rng = np.random.default_rng(seed)
    pat = rig.calibration.inner_corners
    sq = rig.calibration.square_mm
    for k in range(calib_views):
        tv_ = rng.uniform(5, 30)
        pv_ = rng.uniform(0, 360)
        target = ((pat[0] - 1) * sq / 2 + rng.uniform(-1, 1), (pat[1] - 1) * sq / 2 + rng.uniform(-1, 1), 0.0)
        dcam = focal_px * max((pat[0] + 2) * sq / (0.75 * width), (pat[1] + 2) * sq / (0.75 * height))
        rv, tv = look_at_pose(tv_, pv_, dcam, roll_deg=rng.uniform(-20, 20), target=target)
        img = checkerboard_view(K, dist, rv, tv, width=width, height=height, pattern=pat, square_mm=sq)
        cv2.imwrite(str(root / "calibration" / f"calib_{k:02d}.png"), img)
    layout = BoardLayout(window_mm=rig.board.sample_size_mm, border_mm=rig.board.border_width_mm,
                         black_mm=rig.board.black_width_mm, dot_xy_mm=tuple(rig.board.dot_center_mm),
                         dot_radius_mm=rig.board.dot_diameter_mm / 2)
    plane = SamplePlane(depth_mm, tilt[0], tilt[1])
    tex = noise_texture(seed + 1, cells=texture_cells, extent_mm=rig.board.sample_size_mm)
    g = rig.gantry
    truth = {"K": K, "dist": dist, "plane": plane, "slices": {}}
    for entry in rig.slices:
        spec = entry.spec(g.arm_offset_deg)
        n = frames_per_slice
        phis = g.start_camera_azimuth_deg + speed_factor * 360.0 * np.arange(n) / n
        c = av.open(str(root / entry.video), "w")
        st = c.add_stream("mjpeg", rate=30)
        st.width, st.height, st.pix_fmt = width, height, "yuvj420p"
        st.options = {"qscale": "2"}
        recs = []
        for k, pv in enumerate(phis):
            rv, tv = look_at_pose(entry.camera_elevation_deg, pv, g.camera_distance_mm)
            pi = float(spec.light_azimuth(pv))
            ti_ = np.radians(entry.light_elevation_deg)
            L = g.light_distance_mm * np.array([np.sin(ti_) * np.cos(np.radians(pi)),
                                                np.sin(ti_) * np.sin(np.radians(pi)), np.cos(ti_)])
            expo = 1.6 * (1 + exposure_jitter * (rng.random() - 0.5) * 2)

            def shade(x, y, rho, z=None):
                z = np.zeros_like(x) if z is None else z
                P = np.stack([x, y, z], axis=-1)
                v = L[None, :] - P
                d2 = np.sum(v * v, axis=-1)
                cos_t = np.clip(v[:, 2] / np.sqrt(d2), 0, 1)
                E = led_irradiance(P, L, beam_deg=g.led_beam_deg)  # inverse square × Gaussian beam
                return (expo * E * cos_t)[:, None] * rho

            def sample_fn(x, y):
                return shade(x, y, tex(x, y), plane.z(x, y))

            def black_fn(x, y):
                return shade(x, y, black_rho[None, :])

            def border_fn(x, y):
                return shade(x, y, np.full((1, 3), 0.8))

            def chart_fn(x, y):
                out = np.full((len(x), 3), np.nan)
                pitch = rig.chart.patch_mm + rig.chart.gap_mm
                c = np.rint((x - rig.chart.center_mm[0]) / pitch + (chart.cols - 1) / 2).astype(int)
                r = np.rint((chart.rows - 1) / 2 - (y - rig.chart.center_mm[1]) / pitch).astype(int)
                inside = (c >= 0) & (c < chart.cols) & (r >= 0) & (r < chart.rows)
                ci = np.where(inside, r * chart.cols + c, 0)
                m = inside & (np.abs(x - centres[ci, 0]) <= half) & (np.abs(y - centres[ci, 1]) <= half)
                if m.any():
                    out[m] = shade(x[m], y[m], chart.rgb[ci[m]])
                return out

            img = render_board(K, dist, rv, tv, width=width, height=height, layout=layout, sample=sample_fn,
                               plane=plane, black=black_fn, overlay=chart_fn, border=border_fn, ss=1)
            if noise:
                img = img + rng.normal(0, noise, img.shape).astype(np.float32)
            frame = av.VideoFrame.from_ndarray(to_srgb8(img), format="rgb24")
            for pkt in st.encode(frame):
                c.mux(pkt)
            C = -cv2.Rodrigues(rv)[0].T @ tv
            recs.append((k, rv, tv, C, L, expo))
        for pkt in st.encode():
            c.mux(pkt)
        c.close()
        truth["slices"][entry.name] = recs
    return root, truth

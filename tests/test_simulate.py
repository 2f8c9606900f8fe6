"""The virtual gantry: videos, truth vs pixels, and the imperfections measured back."""

from __future__ import annotations

import math
import subprocess
import sys

import av
import cv2
import numpy as np
import pytest

from btfscan.geometry import circular_difference
from btfscan.io import load_capture, load_truth, read_utia_brdf, black_reference_brdf
from btfscan.materials import get_material
from btfscan.simulate import (
    GantrySettings,
    SliceRenderer,
    build_scene,
    camera_pose,
    decode_response,
    irradiance,
    light_position,
    make_rig,
    render_slice,
    simulate,
)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("cap") / "capture"
    s = GantrySettings(seconds_per_slice=2, fps=10, resolution=(320, 180), truth_size=6, seed=3, workers=2)
    simulate("iso-glossy", out, settings=s, progress=False)
    return out, s


def _renderer(res=(640, 360), material="iso-glossy", **kw):
    s = GantrySettings(seconds_per_slice=kw.pop("seconds_per_slice", 30), fps=30, resolution=res, seed=kw.pop("seed", 1),
                       **kw)
    scene = build_scene(s, make_rig(s))
    mat = get_material(material)
    return scene, SliceRenderer(scene, mat, black_reference_brdf()), mat


# --------------------------------------------------------------------------------------------
def test_videos_decode_with_stated_format(capture):
    out, s = capture
    cap = load_capture(out)
    assert len(cap.videos) == 8 and cap.truth is not None
    for entry, path in zip(cap.rig.slices, cap.videos):
        with av.open(str(path)) as c:
            st = c.streams.video[0]
            assert st.codec_context.name == "mjpeg"
            assert (st.codec_context.width, st.codec_context.height) == s.resolution
            assert float(st.average_rate) == pytest.approx(s.fps)
            frames = [f.to_ndarray(format="rgb24") for f in c.decode(st)]
        # at least seconds × fps, and a full turn of the arm at its (randomly off) true speed
        sl = next(x for x in build_scene(s, make_rig(s)).slices if x.entry.name == entry.name)
        assert len(frames) == sl.n_frames >= s.frames_per_slice
        assert 360.0 <= abs(sl.speed_deg_s) * len(frames) / s.fps < 360.0 + abs(sl.speed_deg_s) / s.fps + 1e-6 \
            or len(frames) == s.frames_per_slice
        assert frames[0].shape == (s.resolution[1], s.resolution[0], 3)
        assert path.name == f"{entry.name}.avi"
    assert len(cap.calibration) == s.calibration_views
    assert np.allclose(cap.load_black_brdf().table, black_reference_brdf().table)
    assert cap.load_chart().rgb.shape == (24, 3)


def test_truth_directions_follow_the_arm_coupling(capture):
    out, s = capture
    cap = load_capture(out)
    meta, cols = load_truth(cap)
    assert len(cols["frame"]) == sum(sl.n_frames for sl in build_scene(s, make_rig(s)).slices)
    assert 0.1 <= meta["sample_depth_mm"] <= 0.5
    alpha = cap.rig.gantry.arm_offset_deg
    for e in cap.rig.slices:
        m = cols["slice"] == e.name
        ti, pi, tv, pv = (cols[c][m] for c in ("theta_i", "phi_i", "theta_v", "phi_v"))
        # nominal elevations up to the rig errors, tilt and the sample's depth
        assert np.all(np.abs(ti - e.light_elevation_deg) < 1.5) and np.all(np.abs(tv - e.camera_elevation_deg) < 1.5)
        if e.kind == "axial":  # u = φi − φv = α
            dev = circular_difference(pi - pv, alpha)
        else:  # w = φi + φv = α
            dev = circular_difference(pi + pv, alpha)
        assert np.all(np.abs(dev) < 2.5)
        # the camera makes (about) one full turn: speed within the motor tolerance
        step = circular_difference(pv[1:], pv[:-1])
        assert np.all(np.abs(np.abs(step) * s.fps - 360 / s.seconds_per_slice) < 0.05 * 360 / s.seconds_per_slice)


def _edge_corner(grey, corner, n1, n2):
    """Corner measured from pixels: the two border edges leaving ``corner`` towards the
    (approximate) neighbouring corners are located by the steepest gradient across them, fitted
    by lines and intersected."""
    from scipy.ndimage import map_coordinates, spline_filter

    coef = spline_filter(grey, order=3)
    lines = []
    u1, u2 = ((n - corner) / np.linalg.norm(n - corner) for n in (n1, n2))
    sin = abs(u1[0] * u2[1] - u1[1] * u2[0])
    s0 = max(5.0, 6.0 / sin)  # keep the profiles clear of the other edge at acute corners
    for n in (n1, n2):
        d = (n - corner) / np.linalg.norm(n - corner)
        nrm = np.array([-d[1], d[0]])
        pts = []
        offs = np.arange(-4, 4.01, 0.25)
        for s_ in np.arange(s0, s0 + 30, 1.0):
            p = corner + s_ * d
            q = p[None, :] + offs[:, None] * nrm[None, :]
            prof = map_coordinates(coef, [q[:, 1], q[:, 0]], order=3, prefilter=False)
            g = np.abs(np.gradient(prof))
            k = int(np.clip(np.argmax(g), 1, len(g) - 2))
            den = g[k - 1] - 2 * g[k] + g[k + 1]
            sub = 0.5 * (g[k - 1] - g[k + 1]) / den if den != 0 else 0.0
            pts.append(p + (offs[k] + sub * 0.25) * nrm)
        pts = np.array(pts)
        c = pts.mean(0)
        _, _, vt = np.linalg.svd(pts - c)
        lines.append((c, vt[0]))
    (c1, d1), (c2, d2) = lines
    ab = np.linalg.solve(np.column_stack([d1, -d2]), c2 - c1)
    return c1 + ab[0] * d1


def test_rendered_corners_match_projected_truth():
    """The sample's corners (the border's inner corners) projected with the true pose and
    distortion land on the corners measured in the rendered 8-bit frames within 0.5 px."""
    scene, r, _ = _renderer(shutter_s=0.0)
    b = scene.rig.board
    errs = []
    for sl in (scene.slices[0], scene.slices[4], scene.slices[6]):
        for frame in (0, 211, 577):
            R, t, C, L = r.pose(sl, frame)
            tex = r.sample_texture(C, L)
            lin = r.render_lin(sl, frame, tex, shutter=0.0)
            exposure = 0.8 / np.percentile(lin, 99.9)  # as an auto exposure would: no clipping
            img, _ = r.render(sl, frame, tex, exposure=exposure, shutter=0.0, noise=True)
            grey = decode_response(img / 255.0, "srgb").mean(-1)  # edges are located in linear values
            proj, _ = cv2.projectPoints(b.sample_corners_mm(), cv2.Rodrigues(R)[0], t, scene.K, scene.dist)
            proj = proj.reshape(-1, 2)
            for k in range(4):
                n1, n2 = proj[(k + 1) % 4], proj[(k + 3) % 4]
                u1, u2 = (n1 - proj[k]) / np.linalg.norm(n1 - proj[k]), (n2 - proj[k]) / np.linalg.norm(n2 - proj[k])
                angle = np.degrees(np.arccos(np.clip(u1 @ u2, -1, 1)))
                if 50 < angle < 130:  # acute image corners make the line intersection ill-conditioned
                    found = _edge_corner(grey, proj[k], n1, n2)
                    errs.append(np.hypot(*(found - proj[k])))
    errs = np.array(errs)
    assert len(errs) >= 12
    assert errs.max() < 0.5, errs


def test_clean_frame_matches_material_at_truth_directions():
    scene, r, mat = _renderer(shutter_s=0.0, shade_step_deg=0.0, jitter_rot_deg=0.02)
    for sl, frame in ((scene.slices[1], 40), (scene.slices[5], 500), (scene.slices[7], 810)):
        truth = render_slice(scene, sl, r, None, frames=range(frame, frame + 1))
        tex = r.sample_texture(*r.pose(sl, frame)[2:])
        lin = r.render_lin(sl, frame, tex, shutter=0.0).copy()
        rvec = np.array([truth[f"rvec_{a}"][0] for a in "xyz"])
        tvec = np.array([truth[f"tvec_{a}"][0] for a in "xyz"])
        p, _ = cv2.projectPoints(scene.origin_s.reshape(1, 3), rvec, tvec, scene.K, scene.dist)
        px, py = p.ravel()
        got = cv2.getRectSubPix(lin, (1, 1), (float(px), float(py))).ravel()
        d = [[truth[c][0] for c in ("theta_i", "phi_i", "theta_v", "phi_v")]]
        model = mat.evaluate(d, size=1)[0, 0, 0].astype(np.float64)
        expect = scene.colour @ (model * truth["irradiance"][0])
        assert np.allclose(got, expect, rtol=0.01), (got, expect)


def test_exposure_measured_back_from_video(capture):
    """Linearised video values of the white border over its known radiance give the truth exposure."""
    out, s = capture
    cap = load_capture(out)
    meta, cols = load_truth(cap)
    scene = build_scene(s, cap.rig)
    K, dist = np.array(meta["camera_matrix"]), np.array(meta["dist_coeffs"])
    colour = np.array(meta["colour_matrix"])
    half = cap.rig.board.sample_size_mm / 2 + cap.rig.board.border_width_mm / 2
    pts = np.array([[0, half, 0], [half, 0, 0], [0, -half, 0], [-half, 0, 0]], float)
    est, true = [], []
    for e, path in zip(cap.rig.slices[::3], cap.videos[::3]):
        m = np.nonzero(cols["slice"] == e.name)[0]
        with av.open(str(path)) as c:
            frames = [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]
        for k in (2, 9, 17):
            i = m[k]
            rvec = np.array([cols[f"rvec_{a}"][i] for a in "xyz"])
            tvec = np.array([cols[f"tvec_{a}"][i] for a in "xyz"])
            L = np.array([cols[f"light_{a}"][i] for a in "xyz"])
            proj, _ = cv2.projectPoints(pts, rvec, tvec, K, dist)
            lin = decode_response(frames[k] / 255.0, "srgb")
            for P, q in zip(pts, proj.reshape(-1, 2)):
                x, y = np.round(q).astype(int)
                v = lin[y - 1 : y + 2, x - 1 : x + 2].reshape(-1, 3).mean(0)
                wi = (L - P) / np.linalg.norm(L - P)
                radiance = s.white_albedo * irradiance(scene, L, P) * wi[2]
                pred = colour @ np.full(3, radiance)
                if np.all(v < 0.9):  # not clipped
                    est.append(np.mean(v / pred))
                    true.append(cols["exposure"][i])
    est, true = np.array(est), np.array(true)
    assert len(est) > 20
    assert np.median(np.abs(est / true - 1)) < 0.04
    # the exposure does vary with the scene (auto exposure), by more than the estimation error
    assert true.max() / true.min() > 1.3


def test_motion_blur_follows_shutter():
    """The dot's tangential variance grows by L²/12, L its path length during the exposure."""
    scene, r, _ = _renderer(seconds_per_slice=4, shutter_s=1 / 30, jitter_rot_deg=0.0, jitter_trans_mm=0.0)
    b = scene.rig.board
    sl, frame = scene.slices[0], 13
    R, t, C, L = r.pose(sl, frame)
    tex = r.sample_texture(C, L)
    moments = []
    for shutter in (0.0, 1 / 30):
        lin = r.render_lin(sl, frame, tex, shutter=shutter).mean(-1).copy()
        moments.append(lin)
    dot = np.array([[b.dot_center_mm[0], b.dot_center_mm[1], 0.0]])
    tm = frame / 30
    ends = []
    for tj in (tm - 1 / 60, tm + 1 / 60):
        Rj, tvj, _ = camera_pose(scene, sl, tj, frame)
        p, _ = cv2.projectPoints(dot, cv2.Rodrigues(Rj)[0], tvj, scene.K, scene.dist)
        ends.append(p.ravel())
    Lpx = np.hypot(*(ends[1] - ends[0]))
    tang = (ends[1] - ends[0]) / Lpx
    c = (ends[0] + ends[1]) / 2
    var = []
    for img in moments:
        x0, y0 = np.round(c).astype(int)
        win = img[y0 - 25 : y0 + 26, x0 - 25 : x0 + 26]
        bg = np.median(win)
        yy, xx = np.mgrid[y0 - 25 : y0 + 26, x0 - 25 : x0 + 26]
        near = np.hypot(xx - c[0], yy - c[1]) < 15  # the dot and its blur, not the white border
        w = np.clip(win - bg, 0, None) * near
        s_ = ((xx - c[0]) * tang[0] + (yy - c[1]) * tang[1])
        mu = (w * s_).sum() / w.sum()
        var.append((w * (s_ - mu) ** 2).sum() / w.sum())
    assert Lpx > 5
    assert var[1] - var[0] == pytest.approx(Lpx**2 / 12, rel=0.15)


def test_jitter_shift_measured_back():
    scene, r, _ = _renderer(jitter_rot_deg=0.05, jitter_trans_mm=0.0, shutter_s=0.0)
    calm, rc, _ = _renderer(jitter_rot_deg=0.0, jitter_trans_mm=0.0, shutter_s=0.0)
    sl, slc = scene.slices[2], calm.slices[2]
    measured, predicted = [], []
    origin = scene.origin_s.reshape(1, 3)
    for frame in range(0, 900, 90):
        R, t, C, L = r.pose(sl, frame)
        tex = r.sample_texture(C, L)
        a = r.render_lin(sl, frame, tex, shutter=0.0).mean(-1).copy()
        b = rc.render_lin(slc, frame, tex, shutter=0.0).mean(-1).copy()
        win = np.hanning(a.shape[0])[:, None] * np.hanning(a.shape[1])[None, :]
        (dx, dy), _ = cv2.phaseCorrelate(b.astype(np.float64), a.astype(np.float64), win)
        R0, t0, _ = camera_pose(calm, slc, frame / 30, None)
        p1, _ = cv2.projectPoints(origin, cv2.Rodrigues(R)[0], t, scene.K, scene.dist)
        p0, _ = cv2.projectPoints(origin, cv2.Rodrigues(R0)[0], t0, scene.K, scene.dist)
        measured.append((dx, dy))
        predicted.append((p1 - p0).ravel())
    measured, predicted = np.array(measured), np.array(predicted)
    assert np.abs(measured - predicted).max() < 0.35
    rms = np.sqrt(np.mean(np.sum(predicted**2, 1)))
    expect = scene.settings.focal_px * math.radians(0.05) * math.sqrt(2)  # two axes move the image
    assert 0.4 * expect < rms < 2.0 * expect


def test_noise_measured_back():
    scene, r, _ = _renderer(shutter_s=0.0, noise_shot=4e-4, noise_read=0.004)
    sl, frame = scene.slices[0], 100
    R, t, C, L = r.pose(sl, frame)
    tex = r.sample_texture(C, L)
    a = r.render(sl, frame, tex, exposure=1.0, shutter=0.0, noise_offset=(0, 0))[0].copy()
    b = r.render(sl, frame, tex, exposure=1.0, shutter=0.0, noise_offset=(17, 31))[0].copy()
    clean = r.render(sl, frame, tex, exposure=1.0, shutter=0.0, noise=False)[0].copy()
    la, lb = decode_response(a / 255.0, "srgb"), decode_response(b / 255.0, "srgb")
    lc = decode_response(clean / 255.0, "srgb")
    # flat, unclipped regions: the white border and the black ring, per level
    s = scene.settings
    for lo, hi in ((0.03, 0.08), (0.4, 0.8)):
        m = (lc > lo) & (lc < hi)
        assert m.sum() > 2000
        v = lc[m].mean()
        var = np.var((la - lb)[m]) / 2
        # 8-bit quantisation adds (1 LSB)²/12 in code values, i.e. (slope/255)²/12 in linear
        code = 255 * (1.055 * v ** (1 / 2.4) - 0.055)
        slope = 2.4 / 1.055 * ((code / 255 + 0.055) / 1.055) ** 1.4 / 255
        expect = s.noise_shot * v + s.noise_read**2 + slope**2 / 12
        assert var == pytest.approx(expect, rel=0.2), (lo, var, expect)
    assert np.array_equal(r.render(sl, frame, tex, exposure=1.0, shutter=0.0, noise=False)[0], clean)


def test_cli_refuses_bad_arguments(tmp_path):
    res = subprocess.run([sys.executable, "-m", "btfscan", "simulate", "iso-glossy", "--out", str(tmp_path / "c"),
                          "--resolution", "1280by720"], capture_output=True, text=True)
    assert res.returncode == 2 and "WIDTHxHEIGHT" in res.stderr
    res = subprocess.run([sys.executable, "-m", "btfscan", "simulate", "no-such-material", "--out",
                          str(tmp_path / "c"), "--quiet"], capture_output=True, text=True)
    assert res.returncode == 1 and "no-such-material" in res.stderr
    assert not (tmp_path / "c").exists() and not (tmp_path / "c.partial").exists()


def test_yuv_planes_match_ffmpeg_conversion():
    """The JFIF YCbCr 4:2:0 planes handed to the encoder equal FFmpeg's own rgb24 -> yuvj420p
    conversion (luma to rounding; chroma on a smooth image, where its filter does not matter)."""
    from btfscan.simulate import rgb_to_yuvj420

    rng = np.random.default_rng(5)
    img = cv2.GaussianBlur(rng.integers(0, 256, (72, 128, 3), dtype=np.uint8), (0, 0), 4)
    buf = np.empty((108, 128), np.uint8)
    flat = buf.reshape(-1)
    rgb_to_yuvj420(img, flat[:9216].reshape(72, 128), flat[9216:11520].reshape(36, 64), flat[11520:].reshape(36, 64))
    ref = av.VideoFrame.from_ndarray(img, format="rgb24").reformat(format="yuvj420p").to_ndarray()
    d = np.abs(ref.astype(int) - buf)
    assert d[:72].max() <= 1 and d[72:].max() <= 1
    with pytest.raises(Exception):
        rgb_to_yuvj420(img[:, :, :2].copy(), flat[:9216].reshape(72, 128), flat[9216:11520].reshape(36, 64),
                       flat[11520:].reshape(36, 64))


def test_key_frames_follow_the_shading_step():
    """Key frames are at most ``shade_step_deg`` of arm rotation apart (0: every frame)."""
    assert GantrySettings(seconds_per_slice=30).shade_every == 15
    assert GantrySettings(seconds_per_slice=30, shade_step_deg=4).shade_every == 10
    assert GantrySettings(seconds_per_slice=6, shade_step_deg=4).shade_every == 2
    assert GantrySettings(seconds_per_slice=4, shade_step_deg=4).shade_every == 1
    assert GantrySettings(shade_step_deg=0).shade_every == 1


def test_supersampling_integrates_sub_pixel_texture():
    """fabric38's 0.02 mm fibres alias when each texel is one point sample; the mean of N×N
    point samples converges to the texel's area average (the sensor's pixel integration)."""
    imgs = {}
    for ss in (1, 2, 4):
        scene, r, _ = _renderer(res=(320, 180), material="fabric38", render_supersample=ss, render_pitch_mm=0.1)
        _, _, C, L = r.pose(scene.slices[0], 10)
        imgs[ss] = r.sample_texture(C, L)
        assert imgs[ss].shape == imgs[1].shape  # same texel grid, only more samples per texel
    ref = imgs[4]

    def err(ss):
        return np.sqrt(np.mean((imgs[ss] - ref) ** 2)) / ref.mean()

    assert err(1) > 0.1  # one point sample per 0.1 mm texel misses most of the fibres' average
    assert err(2) < 0.5 * err(1)
    # the texel mean is unbiased either way: supersampling changes detail, not brightness
    assert abs(imgs[1].mean() / ref.mean() - 1) < 0.03

"""Light directions measured from the light calibration recording (docs/lights.md)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.geometry import SliceKind, SliceSpec, circular_difference
from btfscan.io import black_reference_brdf, load_truth, open_imageset
from btfscan.process import (
    CameraModel,
    LightEstimate,
    estimate_lights,
    light_position,
    light_stills,
    limb_direction,
    mirror_points,
    nearest_point,
)
from btfscan.simulate import GantrySettings, build_scene, make_rig, render_light_stills

RES = (640, 360)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ---------------------------------------------------------------------------------------------
# reference values of the geometry


def test_mirror_points_obey_the_reflection_law():
    rng = np.random.default_rng(3)
    B = np.array([0.4, -0.7, 7.0])
    C = rng.normal(size=(20, 3)) * 30 + [0, 0, 220]
    P = rng.normal(size=(20, 3)) * 60 + [0, 0, 180]
    S = mirror_points(B, 7.5, C, P)
    n = (S - B) / 7.5
    assert np.allclose(np.linalg.norm(S - B, axis=1), 7.5)
    # the normal bisects the directions to the camera and to the light, in one plane with them
    v, l = _unit(C - S), _unit(P - S)
    assert np.allclose(np.sum(n * v, axis=1), np.sum(n * l, axis=1), atol=1e-9)
    assert np.allclose(np.einsum("ij,ij->i", np.cross(v, l), n), 0, atol=1e-9)


def test_limb_direction_and_nearest_point_reference_values():
    # a sphere of radius 7.5 mm at B seen from three cameras: the cone axes meet at B
    B = np.array([0.3, -0.2, 7.2])
    cams = np.array([[200.0, 0, 150], [0, -180, 160], [-150, 150, 170]])
    axes = []
    for C in cams:
        d = B - C
        dist = np.linalg.norm(d)
        c = d / dist
        e1 = _unit(np.cross(c, [0.0, 0, 1]))
        e2 = np.cross(c, e1)
        rho = np.arcsin(7.5 / dist)
        t = np.linspace(0, 2 * np.pi, 90, endpoint=False)[:, None]
        rays = np.cos(rho) * c + np.sin(rho) * (np.cos(t) * e1 + np.sin(t) * e2)
        axis, k, res = limb_direction(rays[:60])  # two thirds of the outline
        assert np.allclose(axis, c, atol=1e-12) and np.isclose(k, np.cos(rho)) and np.abs(res).max() < 1e-12
        axes.append(axis)
    q, dist = nearest_point(cams, np.array(axes))
    assert np.allclose(q, B, atol=1e-9) and dist.max() < 1e-9


def test_light_position_uses_the_estimate_of_the_slices_led():
    est = LightEstimate(nominal_elevations_deg=(30.0, 65.0), elevations_deg=(31.0, 64.0), elevation_se_deg=(0.1, 0.1),
                        azimuth_offsets_deg=(90.5, 89.5), azimuth_se_deg=(0.1, 0.1), arm_offset_deg=90.0,
                        arm_offset_se_deg=0.07, led_azimuth_offsets_deg=(0.5, -0.5), ball_centre_mm=(0.0, 0.0, 7.5),
                        ball_centre_se_mm=0.01, residual_rms_px=(0.1, 0.1), stills=(12, 12))
    assert LightEstimate.from_dict(est.to_dict()) == est
    spec = SliceSpec(SliceKind.DIAGONAL, 65.0, 30.0, 90.0)
    L = light_position(spec, 40.0, distance_mm=250.0, lights=est)
    ref = light_position(SliceSpec(SliceKind.DIAGONAL, 64.0, 30.0, 89.5), 40.0, distance_mm=250.0)
    assert np.allclose(L, ref)
    assert np.allclose(light_position(spec, 40.0, distance_mm=250.0, lights=None),
                       250 * np.array([np.sin(np.radians(65)) * np.cos(np.radians(50.0)),
                                       np.sin(np.radians(65)) * np.sin(np.radians(50.0)), np.cos(np.radians(65))]))


# ---------------------------------------------------------------------------------------------
# the simulator's ball stills


def _stills(tmp_path, n=8, **kw):
    s = GantrySettings(resolution=RES, light_stills=n, **kw)
    rig = make_rig(s)
    scene = build_scene(s, rig)
    truth = render_light_stills(scene, black_reference_brdf(), tmp_path / rig.lights.path)
    cam = CameraModel(scene.K, scene.dist, *RES)
    return rig, cam, truth


@pytest.fixture(scope="module")
def perturbed(tmp_path_factory):
    root = tmp_path_factory.mktemp("light-stills")
    rig, cam, truth = _stills(root, led_elevation_offset_deg=(1.0, -1.0), led_azimuth_offset_deg=(0.5, -0.5),
                              arm_offset_error_deg=0.3, seed=2)
    return root, rig, cam, truth


def test_estimate_recovers_known_led_errors(perturbed):
    root, rig, cam, truth = perturbed
    assert sorted(len(v) for v in light_stills(root, rig).values()) == [8, 8]
    est = estimate_lights(root, rig, cam)
    assert est.stills == (8, 8)
    assert np.allclose(est.ball_centre_mm, truth["ball_centre_mm"], atol=0.03)
    for k, led in enumerate(truth["leds"]):
        d_el = est.elevations_deg[k] - led["elevation_deg"]
        d_az = float(circular_difference(est.azimuth_offsets_deg[k], led["azimuth_offset_deg"]))
        angle = np.hypot(d_el, d_az * np.sin(np.radians(led["elevation_deg"])))
        assert angle <= 0.3, (k, d_el, d_az)  # the target, on what the nominal rig misses by > 1°
        # the standard errors describe the error
        assert abs(d_el) <= 4 * est.elevation_se_deg[k] + 0.05 and abs(d_az) <= 4 * est.azimuth_se_deg[k] + 0.05
        assert est.residual_rms_px[k] < 0.5
    assert abs(float(circular_difference(est.arm_offset_deg, truth["arm_offset_deg"]))) < 0.2
    assert np.allclose(est.led_azimuth_offsets_deg, (0.5, -0.5), atol=0.25)


def test_no_ball_is_an_error_naming_the_still(tmp_path, perturbed):
    _, rig, cam, _ = perturbed
    _stills(tmp_path, n=3, ball_diameter_mm=1.5)  # the rig file says 15 mm: no such ball in view
    with pytest.raises(BtfscanError, match=r"L1_00\.png: no (chrome ball|LED highlight)"):
        estimate_lights(tmp_path, rig, cam)


def test_too_few_stills_and_missing_recording(tmp_path, perturbed):
    root, rig, cam, _ = perturbed
    folder = tmp_path / rig.lights.path
    folder.mkdir(parents=True)
    for p in sorted((root / rig.lights.path).glob("L1_0[01].png")) + sorted((root / rig.lights.path).glob("L2_*")):
        shutil.copy(p, folder / p.name)
    with pytest.raises(BtfscanError, match=r"lights: 2 stills L1_\*\.png .* expected at least 3"):
        estimate_lights(tmp_path, rig, cam)
    shutil.rmtree(folder)
    warnings = []
    assert estimate_lights(tmp_path, rig, cam, warnings=warnings) is None
    assert len(warnings) == 1 and "no light calibration recording" in warnings[0] and str(folder) in warnings[0]


# ---------------------------------------------------------------------------------------------
# the pipeline: the processed capture of the session


@pytest.mark.xdist_group("processed-capture")
def test_processed_capture_records_and_uses_the_estimate(processed_capture):
    import zarr

    cap, out = processed_capture
    ds = open_imageset(out)
    lights = ds.provenance["lights"]
    est = LightEstimate.from_dict(lights)
    meta, cols = load_truth(cap)
    for k, led in enumerate(meta["lights"]["leds"]):
        assert abs(est.elevations_deg[k] - led["elevation_deg"]) < 0.3
        assert abs(float(circular_difference(est.azimuth_offsets_deg[k], led["azimuth_offset_deg"]))) < 0.6
        assert 0 < est.elevation_se_deg[k] < 0.3
    # every image's light direction is the estimated LED's, seen from the sample centre
    g = zarr.open_group(str(ds.path), mode="r")
    meas = np.asarray(g["measured_directions"][...])
    frames = np.asarray(g["frame_index"][...])
    order = sorted(load_capture_rig(cap).slices, key=load_capture_rig(cap).canonical_index)
    key = {(s, int(f)): i for i, (s, f) in enumerate(zip(cols["slice"], cols["frame"]))}
    rows = np.array([key[(order[i].name, int(f))] for i, f in zip(ds.slice_index, frames)])
    d_ti = meas[:, 0] - cols["theta_i"][rows]
    # the simulator's per-slice elevation play (±0.3° uniform) is left: ≈ 0.17° RMS
    assert np.sqrt(np.mean(d_ti ** 2)) < 0.3
    # and the report shows the estimate against the nominal LEDs
    html = (out.parent / "report" / "index.html").read_text(encoding="utf-8")
    assert "Light directions" in html and f"{est.elevations_deg[0]:.3f}" in html


def load_capture_rig(cap):
    from btfscan.io import load_capture

    return load_capture(cap).rig


# ---------------------------------------------------------------------------------------------
# the reconstruction of images at off-nominal light elevations (docs/lights.md, "end to end")

#: The rig of docs/lights.md: L1 +1°, L2 −1° in elevation, +0.5°/−0.5° in azimuth on the arm.
_LED_ERR = {30.0: (1.0, 0.5), 65.0: (-1.0, -0.5)}


def _off_nominal_rig(step=15.0):
    """(true, nominal) direction rows and slice indices of the 8 rig slices at 360/step azimuths
    each, the true ones with the LED errors of docs/lights.md."""
    from btfscan.geometry import rig_slices

    slices = rig_slices()
    pv = np.arange(0.0, 360.0, step)
    nominal = np.concatenate([s.directions(pv) for s in slices])
    idx = np.repeat(np.arange(len(slices)), pv.size)
    true = nominal.copy()
    for k, s in enumerate(slices):
        d_el, d_az = _LED_ERR[s.theta_i]
        true[idx == k, 0] += d_el
        true[idx == k, 1] = (true[idx == k, 1] + d_az) % 360.0
    return true, nominal, idx, slices


def test_stage_b_interpolates_at_the_recorded_light_elevations():
    """A value linear in θi and θv, sampled where the LEDs really are (31°/64°), is reproduced at
    all 6561 targets from its true labels by every slice method (the elevation nodes are the
    samples' recorded elevations, not the slices' nominal ones); labelled with the nominal 30°/65°
    it is not."""
    from btfscan.geometry import btf_directions
    from btfscan.reconstruct import reconstruct_array

    def lin(d):
        return np.repeat((1.0 + 0.02 * d[:, 0] + 0.01 * d[:, 2])[:, None, None, None], 3, axis=-1).astype(np.float32)

    true, nominal, idx, slices = _off_nominal_rig()
    t = btf_directions()
    x = lin(true)
    for method in ("additive", "isotropic", "multiplicative"):
        y = reconstruct_array(x, directions=true, slice_index=idx, slices=slices, method=method)
        np.testing.assert_allclose(y[:, 0, 0, 0], lin(t)[:, 0, 0, 0], rtol=1e-4)
        y_nom = reconstruct_array(x, directions=nominal, slice_index=idx, slices=slices, method=method)
        assert np.abs(y_nom[:, 0, 0, 0] / lin(t)[:, 0, 0, 0] - 1).max() > 0.02


@pytest.mark.parametrize("name", ["lambert-white", "iso-glossy"])
def test_analytic_brdf_off_nominal_is_better_with_the_true_labels(name):
    """An analytic material sampled at the rig's true (off-nominal) light directions reconstructs
    better from its true labels than from the nominal ones (by more than 3 dB, with the cosine
    handling of docs/reconstruction.md, which takes each sample's own θi; the `model` method takes
    the directions as they are), and close to the nominal rig's own score."""
    from btfscan.evaluate import image_errors, psnr_from_mse
    from btfscan.geometry import btf_directions
    from btfscan.materials import get_material
    from btfscan.reconstruct import reconstruct_array

    true, nominal, idx, slices = _off_nominal_rig()
    mat, t = get_material(name), btf_directions()
    ref = mat.evaluate(t, size=4)
    x = mat.evaluate(true, size=4)
    x_nominal_rig = mat.evaluate(nominal, size=4)

    def psnr(samples, labels, method, **kw):
        y = reconstruct_array(samples, directions=labels, slice_index=idx, slices=slices, method=method, **kw)
        return float(np.mean(psnr_from_mse(image_errors(ref, y, ssim=False)[0])))

    for method, kw in (("additive", {"cosine": True}), ("isotropic", {"cosine": True}), ("model", {})):
        p_true, p_nom = psnr(x, true, method, **kw), psnr(x, nominal, method, **kw)
        assert p_true > p_nom + 3.0, (method, p_true, p_nom)
        assert p_true > psnr(x_nominal_rig, nominal, method, **kw) - 1.0, method


@pytest.mark.xdist_group("processed-capture")
def test_end_to_end_gap_against_the_rigs_own_sparse_path(processed_capture, tmp_path):
    """``end_to_end`` compares the processed capture with two sparse paths: the nominal rig's and
    this rig's own (the material at the true directions of the slice set's images, labelled with
    them). A slice set that is that ideal path itself, recording the same frames, loses nothing
    against this rig's path (its gap there is ≈ 0), while its gap
    against the nominal rig's path is what the rig's own directions cost (a nominal rig in the
    fixture: its per-slice play and its own frames); the processed capture's labels agree with
    the true directions."""
    import zarr

    from btfscan.io import create_imageset
    from btfscan.materials import get_material
    from btfscan.studies import end_to_end, true_image_directions

    cap, out = processed_capture
    ds = open_imageset(out, kind="slices")
    true = true_image_directions(cap, out)
    assert true.shape == (ds.n_images, 4)
    # the labels of the processing against the true directions: the light calibration's target
    t1, p1, t2, p2 = (np.radians(a) for a in (ds.directions[:, 0], ds.directions[:, 1], true[:, 0], true[:, 1]))
    ang = np.degrees(np.arccos(np.clip(np.sin(t1) * np.sin(t2) * np.cos(p1 - p2) + np.cos(t1) * np.cos(t2), -1, 1)))
    assert np.sqrt(np.mean(ang ** 2)) < 0.3 and np.abs(ds.directions[:, 2] - true[:, 2]).max() < 0.2
    # the ideal processing: this rig's texels at the true directions (each texel the mean of ss² points,
    # as the reference), each spread over the crop pixels whose centres it covers, which the area
    # texels average back (exactly but for the pixels that straddle two texels)
    ref = open_imageset(cap / "truth" / "reference.zarr", kind="btf")
    n, pitch = ref.width, ref.pixel_pitch_mm
    ss = min(8, max(1, round(pitch / ds.pixel_pitch_mm)))
    px = round(n * pitch / ds.pixel_pitch_mm)  # crop pixels under the reference
    mat = get_material("fabric38", seed=int(load_truth(cap)[0]["material_seed"]))
    texels = mat.evaluate(true, size=n, pitch_mm=pitch, supersample=ss)
    cover = ((np.arange(px) + 0.5) * n / px).astype(int)
    ideal = np.zeros((ds.n_images, ds.height, ds.width, 3), np.float32)
    i0 = round((ds.width - px) / 2)
    ideal[:, i0:i0 + px, i0:i0 + px] = texels[:, cover][:, :, cover]
    with create_imageset(tmp_path / "ideal.zarr", directions=true, height=ds.height, width=ds.width, kind="slices",
                         sampling="slices", slice_index=ds.slice_index, slices=ds.slices,
                         pixel_pitch_mm=ds.pixel_pitch_mm, dtype="float32") as w:
        w.write(0, ideal)
        w.add_array("frame_index", np.asarray(zarr.open_group(str(ds.path), mode="r")["frame_index"][...]))
    i = end_to_end(cap, tmp_path / "ideal.zarr", tmp_path / "e2e", methods=("isotropic",))
    assert abs(i["psnr_gap_rig_db"]) < 0.05, i
    assert i["psnr_gap_db"] == pytest.approx(i["psnr_rig_loss_db"] + i["psnr_gap_rig_db"])
    assert i["image_rel_rms_rig"] < 0.01
    # a further method scores the same three inputs: its own sparse paths, and the ideal loses nothing there
    assert set(i["by_method"]) == {"additive", "isotropic"}
    assert all(i["by_method"]["additive"][k] == i[k] for k in ("psnr_process_db", "psnr_sparse_rig_db", "psnr_gap_db"))
    iso = i["by_method"]["isotropic"]
    assert abs(iso["psnr_gap_rig_db"]) < 0.05 and iso["psnr_sparse_db"] != i["psnr_sparse_db"], iso
    # (the processed slice set itself scores below its ideal: tests/test_process_accuracy.py)

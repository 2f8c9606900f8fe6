"""Reference materials: analytic cases, consistency of the
evaluation paths, the BTF effects (shadowing, non-reciprocity), tiling, CLI."""

from __future__ import annotations

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.geometry import angles_to_vectors, btf_directions
from btfscan.materials import (
    ANALYTIC_MATERIALS,
    REFERENCE_MATERIALS,
    get_material,
    list_materials,
)

UTIA = btf_directions()


def _dirs(*rows):
    return np.array(rows, np.float64)


def test_list_marks_the_seven_reference_materials():
    names = [n for n, _ in list_materials()]
    assert set(REFERENCE_MATERIALS) == {
        "fabric03", "fabric04", "fabric38", "fabric78", "leather01", "wood01", "sandpaper01"}
    assert names == list(REFERENCE_MATERIALS) + list(ANALYTIC_MATERIALS)
    assert all(d and "\n" not in d for _, d in list_materials())
    assert all(get_material(n).reference for n in REFERENCE_MATERIALS)
    assert not any(get_material(n).reference for n in ANALYTIC_MATERIALS)


def test_unknown_material_lists_the_known_ones():
    with pytest.raises(BtfscanError) as e:
        get_material("fabric99")
    msg = str(e.value)
    assert "fabric99" in msg
    for n, _ in list_materials():
        assert n in msg


def test_lambert_white_reads_exactly_cos_theta_i():
    m = get_material("lambert-white")
    rows = UTIA[::37]
    img = m.evaluate(rows, size=(3, 5))
    expect = np.cos(np.radians(rows[:, 0]))[:, None, None, None]
    np.testing.assert_allclose(img, np.broadcast_to(expect, img.shape), rtol=0, atol=2e-6)
    # a light below the horizon gives nothing
    assert np.all(m.evaluate(_dirs([95.0, 0, 0, 0]), size=2) == 0)


def test_iso_glossy_matches_the_analytic_microfacet_brdf():
    m = get_material("iso-glossy")
    rows = _dirs([30, 0, 30, 180], [45, 10, 60, 200], [60, 90, 15, 300], [0, 0, 75, 45])
    img = m.evaluate(rows, size=2)
    alb, ks, a = np.array([0.5, 0.45, 0.4]), 0.08, 0.2
    for k, (ti, pi, tv, pv) in enumerate(rows):
        l = angles_to_vectors(ti, pi)
        v = angles_to_vectors(tv, pv)
        h = (l + v) / np.linalg.norm(l + v)
        D = a**2 / (np.pi * (h[2] ** 2 * (a**2 - 1) + 1) ** 2)
        lam = lambda w: 0.5 * (-1 + np.sqrt(1 + a**2 * (1 - w[2] ** 2) / w[2] ** 2))
        G = 1 / (1 + lam(l) + lam(v))
        expect = alb * l[2] + np.pi * ks * D * G / (4 * v[2])
        np.testing.assert_allclose(img[k, 0, 0], expect, rtol=2e-5)


def test_iso_glossy_is_reciprocal_but_micro_geometry_is_not():
    # value / cos θi is the BRDF: reciprocal for a flat microfacet surface ...
    rows = _dirs([60.0, 20.0, 30.0, 170.0], [30.0, 170.0, 60.0, 20.0])
    g = get_material("iso-glossy").evaluate(rows, size=4)
    cos = np.cos(np.radians(rows[:, 0]))[:, None, None, None]
    np.testing.assert_allclose(g[0] / cos[0], g[1] / cos[1], rtol=1e-5)
    # ... but not for the micro-geometry (shadowing ≠ masking, scattering, parallax)
    for name in ("fabric04", "fabric78"):
        f = get_material(name).evaluate(rows, size=32) / cos
        rel = np.mean(np.abs(f[0] - f[1])) / np.mean(f)
        assert rel > 0.05, (name, rel)


def test_shapes_dtypes_and_bad_inputs():
    m = get_material("fabric38")
    out = m.evaluate(UTIA[:3], size=(5, 7))
    assert out.shape == (3, 5, 7, 3) and out.dtype == np.float32
    assert m.evaluate([30.0, 0.0, 0.0, 0.0], size=4).shape == (1, 4, 4, 3)
    wi = angles_to_vectors([30.0, 60.0], [0.0, 90.0])
    assert m.shade(wi, wi, size=(2, 3)).shape == (2, 2, 3, 3)
    per = np.broadcast_to(wi[:, None, None, :], (2, 2, 3, 3))
    s = m.shade(per, wi, size=(2, 3))
    assert s.shape == (2, 2, 3, 3) and s.dtype == np.float32
    with pytest.raises(BtfscanError):
        m.evaluate(np.zeros((3, 3)), size=4)
    with pytest.raises(BtfscanError):
        m.shade(per, wi, size=(3, 3))  # per-texel arrays of the wrong size
    with pytest.raises(BtfscanError):
        m.evaluate(UTIA[:1], size=0)


def test_texel_grid_convention():
    m = get_material("lambert-white")
    X, Y = m.texel_centres((2, 4), pitch_mm=0.5, origin_mm=(1.0, -2.0))
    np.testing.assert_allclose(X, [0.25, 0.75, 1.25, 1.75])
    np.testing.assert_allclose(Y, [-1.75, -2.25])  # row 0 at max y


@pytest.mark.parametrize("name", REFERENCE_MATERIALS)
def test_finite_nonnegative_and_tileable(name):
    m = get_material(name)
    rng = np.random.default_rng(1)
    rows = np.column_stack([rng.uniform(0, 89, 6), rng.uniform(0, 360, 6), rng.uniform(0, 89, 6),
                            rng.uniform(0, 360, 6)])
    rows = np.vstack([rows, UTIA[[0, 80, 6560, 3321]]])
    a = m.evaluate(rows, size=(12, 10), pitch_mm=0.0747, origin_mm=(0.3, -0.2))
    assert np.all(np.isfinite(a)) and np.all(a >= 0)
    assert a.max() > 0.01
    px, py = m.period_mm
    b = m.evaluate(rows, size=(12, 10), pitch_mm=0.0747, origin_mm=(0.3 + px, -0.2 - 2 * py))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-4 * max(1.0, float(a.max())))
    # and the texture really varies within a period (not a constant)
    assert np.std(a[0]) > 1e-3


def test_albedos_are_realistic():
    for name in REFERENCE_MATERIALS:
        alb = get_material(name)._tab[..., :3]
        assert alb.min() >= 0.02 - 1e-6 and alb.max() <= 0.8 + 1e-6, name


@pytest.mark.parametrize("name", ["fabric04", "fabric78", "fabric38"])
def test_shadowing_darkens_valleys_at_grazing_light(name):
    m = get_material(name)
    flat = m.svbrdf()  # same normals/albedo/lobes, cosine-shaded, no shadows
    size = 64
    pitch = max(m.period_mm) / 48  # more than one period, well resolved
    # lights across the structures (corduroy wales run along y)
    rows = _dirs([75.0, 0.0, 0.0, 0.0], [75.0, 225.0, 0.0, 0.0])
    real = m.evaluate(rows, size=size, pitch_mm=pitch).mean(axis=-1)
    ref = flat.evaluate(rows, size=size, pitch_mm=pitch).mean(axis=-1)
    h = m.height_at(size, pitch_mm=pitch)
    for k in range(len(rows)):
        # valley texels that face the light (where the SVBRDF is lit, shadowing can darken)
        lit = ref[k] > 0.5 * np.median(ref[k])
        valley = (h < np.quantile(h, 0.15)) & lit
        peak = (h > np.quantile(h, 0.9)) & lit
        assert valley.sum() > 20 and peak.sum() > 20
        ratio_valley = real[k][valley].mean() / ref[k][valley].mean()
        assert ratio_valley < 0.85, (name, k, ratio_valley)
        # the peaks see the light: much less darkening there than in the valleys
        ratio_peak = real[k][peak].mean() / ref[k][peak].mean()
        assert ratio_peak > ratio_valley + 0.1, (name, k, ratio_peak, ratio_valley)
    valley = h < np.quantile(h, 0.25)
    # with the light overhead nothing is shadowed: no darkening beyond the scattering blur
    top = _dirs([0.0, 0.0, 0.0, 0.0])
    r0 = m.evaluate(top, size=size, pitch_mm=pitch).mean(axis=-1)[0][valley].mean()
    f0 = flat.evaluate(top, size=size, pitch_mm=pitch).mean(axis=-1)[0][valley].mean()
    assert r0 / f0 > 0.85


def test_parallax_shifts_the_texture_towards_the_view():
    # at an oblique view the visible surface points lie nearer the camera for raised
    # points: the image differs from the straight-down one, and the flattened model
    # (no parallax) does not depend on the view for a Lambertian-only lookup.
    m = get_material("fabric78")
    rows = _dirs([0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 60.0, 0.0])
    a = m.evaluate(rows, size=32)
    assert np.mean(np.abs(a[0] - a[1])) > 0.01
    lw = get_material("lambert-white").evaluate(rows, size=4)
    np.testing.assert_allclose(lw[0], lw[1], atol=1e-6)


@pytest.mark.parametrize("name", ["fabric04", "sandpaper01", "wood01"])
def test_evaluate_and_shade_agree_for_directional_input(name):
    m = get_material(name)
    rows = UTIA[[0, 100, 2000, 4100, 6560, 5000]]
    ev = m.evaluate(rows, size=(9, 11))
    wi = angles_to_vectors(rows[:, 0], rows[:, 1])
    wo = angles_to_vectors(rows[:, 2], rows[:, 3])
    np.testing.assert_array_equal(m.shade(wi, wo, size=(9, 11)), ev)
    # the fused per-texel path (point lights / perspective cameras) gives the same
    per_i = np.broadcast_to(wi[:, None, None, :], (len(rows), 9, 11, 3))
    per_o = np.broadcast_to(wo[:, None, None, :], (len(rows), 9, 11, 3))
    sh = m.shade(per_i, per_o, size=(9, 11))
    np.testing.assert_allclose(sh, ev, rtol=1e-4, atol=1e-5)


def test_point_light_matches_directional_where_directions_agree():
    # a per-texel light whose direction equals the directional one at every texel
    # gives the same image; a genuinely varying one changes it smoothly
    m = get_material("fabric38")
    X, Y = m.texel_centres(16)
    P = np.concatenate([np.stack(np.meshgrid(X, Y), -1), np.zeros((16, 16, 1))], -1)
    lamp = np.array([0.0, 0.0, 300.0])
    wi = (lamp - P) / np.linalg.norm(lamp - P, axis=-1, keepdims=True)
    wo = np.array([0.0, 0.0, 1.0])
    frame = m.shade_frame(wi, wo[None, None], X=X, Y=Y)
    ref = m.evaluate(_dirs([0.0, 0.0, 0.0, 0.0]), size=16)[0]
    # the lamp is 300 mm above a 1.2 mm patch: directions within 0.12°
    np.testing.assert_allclose(frame, ref, rtol=2e-2, atol=2e-3)


def test_seed_changes_texture_but_not_statistics():
    a = get_material("leather01", seed=0).evaluate(UTIA[[1000]], size=32)
    b = get_material("leather01", seed=1).evaluate(UTIA[[1000]], size=32)
    assert np.mean(np.abs(a - b)) > 1e-3
    assert abs(a.mean() - b.mean()) < 0.25 * a.mean()


def test_write_reference_and_cli_end_to_end(tmp_path, capsys, run_cli):
    from btfscan.io import open_imageset

    assert run_cli(["materials"]) == 0
    listed = capsys.readouterr().out
    for n in REFERENCE_MATERIALS:
        assert f"* {n}" in listed
    assert "lambert-white" in listed

    out = tmp_path / "ref.zarr"
    rc = run_cli(["reference", "fabric38", "--size", "16", "--out", str(out), "--quiet", "--pitch-mm", "0.05"])
    assert rc == 0
    ds = open_imageset(out, kind="btf")
    assert ds.shape == (6561, 16, 16, 3) and ds.images.dtype == np.float16
    assert ds.sampling == "utia81" and ds.pixel_pitch_mm == pytest.approx(0.05)
    np.testing.assert_array_equal(ds.directions, UTIA)
    assert ds.provenance["material"] == "fabric38"
    m = get_material("fabric38")
    for n in (0, 81 * 17 + 5, 6560):
        ev = m.evaluate(UTIA[[n]], size=16, pitch_mm=0.05)[0]
        np.testing.assert_allclose(ds.image(n), ev, rtol=2e-3, atol=2e-4)

    assert run_cli(["reference", "nosuch", "--size", "4", "--out", str(tmp_path / "x.zarr")]) == 1
    err = capsys.readouterr().err
    assert "unknown material" in err and "fabric03" in err
    assert not (tmp_path / "x.zarr").exists()


def test_write_reference_in_bands_matches_evaluate(tmp_path):
    from btfscan import BtfscanError
    from btfscan.io import open_imageset
    from btfscan.materials import write_reference

    m = get_material("sandpaper01")
    path = write_reference(m, tmp_path / "b.zarr", size=(10, 8), pitch_mm=0.03, progress=False,
                           band_rows=3)  # bands of 3 rows, the last one partial
    ds = open_imageset(path)
    assert ds.shape == (6561, 10, 8, 3)
    idx = [0, 7, 81 * 40 + 33, 6560]
    np.testing.assert_allclose(np.stack([ds.image(n) for n in idx]),
                               m.evaluate(UTIA[idx], size=(10, 8), pitch_mm=0.03), rtol=2e-3, atol=2e-4)
    with pytest.raises(BtfscanError, match="band_rows"):
        write_reference(m, tmp_path / "c.zarr", size=(10, 8), band_rows=0, progress=False)


def _point_frames(m, size, pitch):
    """Per-texel light/view directions of a few point lights / perspective cameras:
    oblique, steep, near-grazing, and one lamp low enough that part of the patch is
    lit from below the horizon (those texels must read 0)."""
    X, Y = m.texel_centres(size, pitch_mm=pitch, origin_mm=(0.37, -0.21))
    P = np.concatenate([np.stack(np.meshgrid(X, Y), -1), np.zeros((size, size, 1))], -1)
    rigs = [((180.0, 60.0, 260.0), (-120.0, -40.0, 250.0)),
            ((-20.0, 250.0, 120.0), (30.0, 10.0, 300.0)),
            ((300.0, -40.0, 40.0), (-200.0, 150.0, 90.0)),
            ((0.0, 1.0, 0.5), (0.0, -200.0, 60.0))]
    for lamp, cam in rigs:
        wi = np.asarray(lamp) - P
        wo = np.asarray(cam) - P
        yield X, Y, wi / np.linalg.norm(wi, axis=-1, keepdims=True), wo / np.linalg.norm(wo, axis=-1, keepdims=True)
    # not normalised, and a camera almost in the plane: its elevation crosses the
    # march's clamp (v_z = 0.02) and the horizon across the patch
    wo = np.array([-200.0, 0.0, 0.0]) - P
    wo[..., 2] = np.linspace(-0.5, 6.0, size)[None, :]
    yield X, Y, np.array([100.0, 50.0, 80.0]) - P, wo


@pytest.mark.parametrize("name", REFERENCE_MATERIALS + ANALYTIC_MATERIALS)
def test_fast_frame_kernel_matches_the_exact_kernel(name):
    # the optimised per-frame kernel (the gantry's path) against the straightforward
    # reference kernel: same model, so differences are float rounding only
    m = get_material(name)
    pitch = max(m.period_mm) / 40  # a period and more, finely resolved
    for X, Y, wi, wo in _point_frames(m, 40, pitch):
        fast = m.shade_frame(wi, wo, X=X, Y=Y)
        exact = m._shade_frame_exact(wi, wo, X=X, Y=Y)
        assert fast.dtype == np.float32 and fast.shape == exact.shape
        assert np.all(np.isfinite(fast))
        d = np.abs(fast.astype(np.float64) - exact)
        assert d.mean() <= 1e-3 * max(exact.mean(), 1e-6), (name, d.mean(), exact.mean())
        assert np.quantile(d, 0.999) <= 1e-3 * max(exact.max(), 1e-6), name
        below = (wi[..., 2] <= 0) | (wo[..., 2] <= 0)
        assert np.all(fast[below] == 0)
    # the out= buffer is filled in place and returned
    buf = np.full(fast.shape, np.nan, np.float32)
    assert m.shade_frame(wi, wo, X=X, Y=Y, out=buf) is buf
    np.testing.assert_array_equal(buf, fast)


def test_fast_kernel_sees_edited_tables():
    # derived tables of the fast kernel follow the material (svbrdf copy: no march)
    m = get_material("fabric78")
    flat = m.svbrdf()
    X, Y, wi, wo = next(_point_frames(m, 24, 0.05))
    np.testing.assert_allclose(flat.shade_frame(wi, wo, X=X, Y=Y), flat._shade_frame_exact(wi, wo, X=X, Y=Y),
                               rtol=1e-4, atol=1e-6)
    assert np.mean(np.abs(flat.shade_frame(wi, wo, X=X, Y=Y) - m.shade_frame(wi, wo, X=X, Y=Y))) > 1e-3


def test_polynomial_atan2_of_the_fast_kernel():
    from btfscan.materials import fast_atan2

    ang = np.linspace(-np.pi, np.pi, 2001)
    for r in (1e-3, 1.0, 7.0):
        y, x = r * np.sin(ang), r * np.cos(ang)
        got = np.array([fast_atan2(a, b) for a, b in zip(y, x)])
        err = np.angle(np.exp(1j * (got - np.arctan2(y, x))))  # modulo 2π (±π are the same)
        assert np.abs(err).max() < 2e-5
    assert fast_atan2(0.0, 0.0) == 0.0


def test_supersampled_texels_are_the_mean_over_their_area(tmp_path):
    from btfscan.io import open_imageset
    from btfscan.materials import write_reference

    mat = get_material("fabric38")
    d = np.array([[30.0, 90.0, 30.0, 0.0], [65.0, 135.0, 65.0, 315.0]])
    fine = mat.evaluate(d, size=(12, 18), pitch_mm=0.05)
    area = mat.evaluate(d, size=(4, 6), pitch_mm=0.15, supersample=3)
    assert area.shape == (2, 4, 6, 3) and area.dtype == np.float32
    np.testing.assert_allclose(area, fine.reshape(2, 4, 3, 6, 3, 3).mean(axis=(2, 4)), rtol=1e-5, atol=1e-7)
    # fine texture: the area mean differs from the centre value, and is smoother
    centre = mat.evaluate(d, size=(4, 6), pitch_mm=0.15)
    assert np.abs(area - centre).max() > 1e-3
    with pytest.raises(BtfscanError, match="supersample"):
        mat.evaluate(d, size=4, supersample=0)
    # the dense reference with the same texels
    ref = open_imageset(write_reference(mat, tmp_path / "r.zarr", size=5, pitch_mm=0.2, supersample=3,
                                        progress=False), kind="btf")
    assert ref.provenance["texel"] == "area mean of 3x3 points"
    for k in (0, 1000, 6560):
        want = mat.evaluate(ref.directions[k][None], size=5, pitch_mm=0.2, supersample=3)[0]
        np.testing.assert_allclose(np.asarray(ref.image(k), np.float32), want, rtol=2e-3, atol=1e-4)

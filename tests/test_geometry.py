"""Angles, the UTIA sampling and the rig slice geometry (docs/conventions.md)."""

import numpy as np
import pytest

from btfscan.geometry import (
    SliceKind,
    SliceSpec,
    angles_to_vectors,
    btf_directions,
    circular_difference,
    rig_slices,
    subspace_coordinates,
    utia81,
    utia_index,
    nearest_utia_index,
    vectors_to_angles,
    wrap_degrees,
)


def test_utia81_has_81_directions_in_documented_order():
    d = utia81()
    assert d.shape == (81, 2)
    expected = [(0.0, 1), (15.0, 6), (30.0, 12), (45.0, 18), (60.0, 20), (75.0, 24)]
    start = 0
    for theta, n in expected:
        ring = d[start : start + n]
        np.testing.assert_array_equal(ring[:, 0], theta)
        np.testing.assert_allclose(ring[:, 1], np.arange(n) * 360.0 / n)
        start += n
    assert start == 81


def test_btf_directions_views_outer_lights_inner():
    d = btf_directions()
    s = utia81()
    assert d.shape == (6561, 4)
    for view in (0, 7, 80):
        for light in (0, 33, 80):
            n = view * 81 + light
            np.testing.assert_array_equal(d[n, :2], s[light])
            np.testing.assert_array_equal(d[n, 2:], s[view])


def test_angle_vector_round_trip():
    rng = np.random.default_rng(1)
    theta = rng.uniform(0.5, 89.5, 500)
    phi = rng.uniform(0, 360, 500)
    v = angles_to_vectors(theta, phi)
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0, atol=1e-12)
    t2, p2 = vectors_to_angles(v * 3.7)  # not normalised on purpose
    np.testing.assert_allclose(t2, theta, atol=1e-9)
    np.testing.assert_allclose(circular_difference(p2, phi), 0.0, atol=1e-9)


def test_vectors_to_angles_rejects_wrong_shape():
    with pytest.raises(ValueError, match="length 3"):
        vectors_to_angles(np.zeros((4, 2)))


def test_reference_vectors():
    np.testing.assert_allclose(angles_to_vectors(0.0, 123.0), [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(angles_to_vectors(90.0, 0.0), [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(angles_to_vectors(90.0, 90.0), [0, 1, 0], atol=1e-15)


def test_wrap_and_difference():
    np.testing.assert_allclose(wrap_degrees([-1e-14, 359.999, 720.5]), [0.0, 359.999, 0.5], atol=1e-9)
    assert np.all(wrap_degrees(np.linspace(-1000, 1000, 999)) < 360)
    np.testing.assert_allclose(circular_difference([0, 180, 10], [180, 0, 350]), [180, 180, 20])


def test_subspace_coordinates_specular_plane():
    # mirror configuration: light opposite the view in azimuth
    u, w = subspace_coordinates(wrap_degrees(np.arange(0, 360, 15) + 180), np.arange(0, 360, 15))
    np.testing.assert_allclose(u, 180.0)
    np.testing.assert_allclose(w, wrap_degrees(2 * np.arange(0, 360, 15) + 180))


@pytest.mark.parametrize("alpha", [0.0, 90.0, 120.0, 180.0, 271.5])
def test_slice_coupling_keeps_u_or_w(alpha):
    pv = np.linspace(0, 359, 77)
    a, d = SliceSpec(SliceKind.AXIAL, 30, 65, alpha), SliceSpec(SliceKind.DIAGONAL, 30, 65, alpha)
    u_a, _ = subspace_coordinates(a.light_azimuth(pv), pv)
    _, w_d = subspace_coordinates(d.light_azimuth(pv), pv)
    np.testing.assert_allclose(circular_difference(u_a, alpha), 0, atol=1e-9)
    np.testing.assert_allclose(circular_difference(w_d, alpha), 0, atol=1e-9)
    # start pose: camera at φv = 0, light at α
    assert a.light_azimuth(0.0) == pytest.approx(alpha % 360)
    assert d.light_azimuth(0.0) == pytest.approx(alpha % 360)


def test_rig_slices_order_and_round_trip():
    s = rig_slices(arm_offset=100.0)
    assert len(s) == 8
    assert [(x.kind.value, x.theta_i, x.theta_v) for x in s[:4]] == [
        ("axial", 30, 30), ("diagonal", 30, 30), ("axial", 30, 65), ("diagonal", 30, 65)]
    assert all(x.arm_offset == 100.0 for x in s)
    assert [SliceSpec.from_dict(x.to_dict()) for x in s] == s
    dirs = s[3].directions([0, 90])
    np.testing.assert_allclose(dirs, [[30, 100, 65, 0], [30, 10, 65, 90]])


def test_utia_index_lookup():
    d = utia81()
    for k in range(81):
        assert utia_index(*d[k]) == k
    with pytest.raises(KeyError):
        utia_index(30.0, 7.0)
    np.testing.assert_array_equal(nearest_utia_index(d[:, 0] + 0.3, d[:, 1] + 0.2), np.arange(81))

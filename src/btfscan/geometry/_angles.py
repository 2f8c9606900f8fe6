"""Conversions between spherical angles (degrees) and unit vectors."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def wrap_degrees(phi: ArrayLike) -> NDArray[np.float64]:
    """Wrap azimuths to [0, 360).

    >>> wrap_degrees([-15.0, 360.0, 725.0]).tolist()
    [345.0, 0.0, 5.0]
    """
    out = np.mod(np.asarray(phi, dtype=np.float64), 360.0)
    # np.mod can return 360.0 for tiny negative inputs; fold it back
    return np.where(out >= 360.0, 0.0, out)


def circular_difference(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Signed difference a − b of azimuths, in (−180, 180].

    >>> circular_difference(10.0, 350.0).item()
    20.0
    """
    d = np.mod(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64) + 180.0, 360.0) - 180.0
    return np.where(d <= -180.0, d + 360.0, d)


def angles_to_vectors(theta: ArrayLike, phi: ArrayLike) -> NDArray[np.float64]:
    """Unit vectors (..., 3) for elevation ``theta`` and azimuth ``phi`` in degrees.

    >>> angles_to_vectors(90.0, 90.0).round(12).tolist()
    [0.0, 1.0, 0.0]
    """
    t = np.radians(np.asarray(theta, dtype=np.float64))
    p = np.radians(np.asarray(phi, dtype=np.float64))
    t, p = np.broadcast_arrays(t, p)
    st = np.sin(t)
    return np.stack([st * np.cos(p), st * np.sin(p), np.cos(t)], axis=-1)


def vectors_to_angles(v: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(θ, φ) in degrees of vectors (..., 3); they need not be normalised.

    φ is in [0, 360); for vectors along ±z, φ is 0.

    >>> t, p = vectors_to_angles([0.0, -1.0, 1.0])
    >>> round(float(t), 6), round(float(p), 6)
    (45.0, 270.0)
    """
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1] != 3:
        raise ValueError(f"expected vectors with a last axis of length 3, got shape {v.shape}")
    r_xy = np.hypot(v[..., 0], v[..., 1])
    theta = np.degrees(np.arctan2(r_xy, v[..., 2]))
    phi = np.where(r_xy > 1e-12, np.degrees(np.arctan2(v[..., 1], v[..., 0])), 0.0)
    return theta, wrap_degrees(phi)


def subspace_coordinates(phi_i: ArrayLike, phi_v: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Subspace coordinates u = φi − φv and w = φi + φv, both mod 360 (paper §III, Fig. 1-b).

    u = 180° is the plane of specular reflection.

    >>> u, w = subspace_coordinates(200.0, 20.0)
    >>> float(u), float(w)
    (180.0, 220.0)
    """
    pi = np.asarray(phi_i, dtype=np.float64)
    pv = np.asarray(phi_v, dtype=np.float64)
    return wrap_degrees(pi - pv), wrap_degrees(pi + pv)

"""The UTIA/Bonn 81-direction hemisphere sampling (``docs/conventions.md``)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan.geometry._angles import angles_to_vectors, circular_difference

#: (θ in degrees, number of azimuths) of each ring, in file order.
UTIA_RINGS: tuple[tuple[float, int], ...] = ((0.0, 1), (15.0, 6), (30.0, 12), (45.0, 18), (60.0, 20), (75.0, 24))


@lru_cache(maxsize=1)
def _utia81() -> NDArray[np.float64]:
    rows = [(theta, k * 360.0 / n) for theta, n in UTIA_RINGS for k in range(n)]
    out = np.array(rows, dtype=np.float64)
    out.setflags(write=False)
    return out


def utia81() -> NDArray[np.float64]:
    """The 81 directions as an (81, 2) array of (θ, φ) degrees, ring by ring, φ ascending.

    >>> d = utia81()
    >>> d.shape, d[0].tolist(), d[1].tolist(), d[-1].tolist()
    ((81, 2), [0.0, 0.0], [15.0, 0.0], [75.0, 345.0])
    """
    return _utia81().copy()


def btf_directions() -> NDArray[np.float64]:
    """(6561, 4) directions θi, φi, θv, φv of a BTF on the UTIA sampling.

    Image ``n = view_index * 81 + light_index`` (views outer, lights inner).

    >>> d = btf_directions()
    >>> d.shape, d[1].tolist(), d[81].tolist()
    ((6561, 4), [15.0, 0.0, 0.0, 0.0], [0.0, 0.0, 15.0, 0.0])
    """
    s = _utia81()
    view = np.repeat(s, 81, axis=0)
    light = np.tile(s, (81, 1))
    return np.column_stack([light, view])


def utia_index(theta: float, phi: float, *, tol: float = 1e-6) -> int:
    """Index (0–80) of the UTIA direction (θ, φ); raises ``KeyError`` if it is not one.

    >>> utia_index(30.0, 60.0)
    9
    """
    s = _utia81()
    if abs(theta) < tol:
        return 0
    hit = np.nonzero((np.abs(s[:, 0] - theta) < tol) & (np.abs(circular_difference(s[:, 1], phi)) < tol))[0]
    if hit.size == 0:
        raise KeyError(f"(θ={theta}°, φ={phi}°) is not a direction of the UTIA 81-direction sampling")
    return int(hit[0])


def nearest_utia_index(theta: ArrayLike, phi: ArrayLike) -> NDArray[np.int64]:
    """Index of the UTIA direction nearest (by angle on the sphere) to each (θ, φ)."""
    v = angles_to_vectors(theta, phi)
    ref = angles_to_vectors(_utia81()[:, 0], _utia81()[:, 1])
    return np.argmax(v @ ref.T, axis=-1)

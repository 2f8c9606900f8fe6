"""The bound on what the ``model`` method may extrapolate (docs/model.md, "Bounded extrapolation").

The rig measures two elevations (paper §IV-A: 30° and 65°); at a target direction whose light or
view elevation is not a measured one (outside the measured range, or between the two: ``where``
"unmeasured"; only outside: "extrapolated"), the fitted lobe is an extrapolation from the slices.
There the output may not exceed

    U_t = max( B_t , (L·x)_t ),
    B_t = d_t + max_{s ∈ N(t)} [x_s − d_s]₊ · g_t / g_s ,      g = G(l, v) · F(h·l) / (F0 · (v·n))

where ``x`` are the texel's samples, ``L`` the linear method's map (its own value at t), ``d`` the
fitted diffuse and retro-reflective terms, N(t) the samples whose half-vector lies within
``cone_deg`` of the target's, and g the lobe's factors other than the microfacet distribution D,
with the fitted normal, roughness and F0 (Smith height-correlated G, Schlick F). The reason:
a microfacet lobe at one half-vector h has one facet density D(h) whatever l and v; between a
measured direction pair and an extrapolated one with (nearly) the same h, the lobe can only gain
what shadowing-masking, Fresnel and foreshortening give it. A lobe peak between the measured
half-vectors is not bracketed by any sample and may not be invented; where no sample lies near
the target's half-vector (N(t) empty) the lobe is unconstrained and the output falls back to the
linear method (paper §III) plus the fitted diffuse.

Where every sample of N(t) agrees with the fit (to ``agreement``), the lobe may exceed B_t by at
most 1/κ (κ = ``CONFIRM_FRACTION``): U_t = max( d_t + max_s [x_s − d_s]₊ · g_t / (κ g_s) , (L·x)_t ).
Agreement alone does not show that a sample sees the lobe at the target: samples on a sharp lobe's
tail agree with the fit while their facet density q_s = [x_s − d_s]₊ / g_s is orders of magnitude
below the fit's D at the target's half-vector; a confirmation counts only as far as the confirming
samples' q_s reach κ of the facet density the output implies.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan.reconstruct._reflectance import direction_geometry

#: Half-angle (degrees) of the cone of half-vectors around a target's in which samples bound its lobe.
DEFAULT_CONE_DEG = 15.0
#: Relative disagreement (|samples − model| / max of the two, over RGB) under which a sample confirms the fit.
DEFAULT_AGREEMENT = 0.1
#: κ: a fit that every half-vector neighbour confirms may exceed the lobe bound B_t by at most 1/κ
#: (the confirming samples' facet densities must reach κ of the fit's at the target).
CONFIRM_FRACTION = 0.25
#: Foreshortening floor: v·n below it counts as this (the lobe's 1/(v·n) would otherwise diverge).
_VN_FLOOR = 0.05


def extrapolated_targets(slice_directions: ArrayLike, target_directions: ArrayLike, *, tol: float = 1e-3) -> NDArray:
    """Boolean mask (T,): targets whose light or view elevation lies outside the samples' elevation range.

    >>> d = np.array([[30.0, 0, 30, 180], [65, 0, 65, 180]])
    >>> extrapolated_targets(d, [[45.0, 0, 45, 0], [75, 0, 30, 0], [30, 0, 15, 0]]).tolist()
    [False, True, True]
    """
    s = np.asarray(slice_directions, dtype=np.float64).reshape(-1, 4)
    t = np.asarray(target_directions, dtype=np.float64).reshape(-1, 4)
    lo = float(min(s[:, 0].min(), s[:, 2].min())) - tol
    hi = float(max(s[:, 0].max(), s[:, 2].max())) + tol
    inside = (t[:, 0] >= lo) & (t[:, 0] <= hi) & (t[:, 2] >= lo) & (t[:, 2] <= hi)
    return ~inside


def unmeasured_targets(slice_directions: ArrayLike, target_directions: ArrayLike, *, tol: float = 1e-3) -> NDArray:
    """Boolean mask (T,): targets whose light or view elevation is not one of the samples' elevations
    (the extrapolated targets and those between the measured elevations).

    >>> d = np.array([[30.0, 0, 30, 180], [65, 0, 65, 180]])
    >>> unmeasured_targets(d, [[45.0, 0, 45, 0], [65, 0, 30, 0], [30, 0, 15, 0]]).tolist()
    [True, False, True]
    """
    s = np.asarray(slice_directions, dtype=np.float64).reshape(-1, 4)
    t = np.asarray(target_directions, dtype=np.float64).reshape(-1, 4)
    el = np.unique(np.round(np.concatenate([s[:, 0], s[:, 2]]), 6))
    meas = lambda th: np.any(np.abs(th[:, None] - el[None, :]) <= tol, axis=1)  # noqa: E731
    return ~(meas(t[:, 0]) & meas(t[:, 2]))


def half_vector_neighbours(slice_directions: ArrayLike, target_directions: ArrayLike, *,
                           cone_deg: float = DEFAULT_CONE_DEG) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """CSR (indptr (T + 1,), indices) of the samples whose half-vector lies within ``cone_deg`` of each target's."""
    hs = direction_geometry(slice_directions)[:, 6:9]
    ht = direction_geometry(target_directions)[:, 6:9]
    near = ht @ hs.T >= math.cos(math.radians(float(cone_deg)))
    indptr = np.concatenate([[0], np.cumsum(near.sum(axis=1))]).astype(np.int64)
    return indptr, np.nonzero(near)[1].astype(np.int64)


class ExtrapolationBound:
    """The bound U of the module docstring for one geometry and one linear map ``matrix`` (T, S).

    The ``model`` method applies it in its one pass over the targets (``_model._apply_fused``, from
    ``bsel``, the half-vector neighbours ``nb_*``, their sets ``nb_set``, the target ``order`` and the
    map's rows ``m_*``).
    """

    def __init__(self, slice_directions: ArrayLike, target_directions: ArrayLike, matrix, *,
                 cone_deg: float = DEFAULT_CONE_DEG, agreement: float = DEFAULT_AGREEMENT,
                 where: str = "unmeasured"):
        self.agreement = float(agreement)
        self.where = where
        sd = np.asarray(slice_directions, dtype=np.float64).reshape(-1, 4)
        td = np.asarray(target_directions, dtype=np.float64).reshape(-1, 4)
        self.cone_deg = float(cone_deg)
        self.mask = extrapolated_targets(sd, td) if where == "extrapolated" else unmeasured_targets(sd, td)
        self.tsel = np.nonzero(self.mask)[0].astype(np.int64)
        ptr, idx = half_vector_neighbours(sd, td[self.tsel], cone_deg=self.cone_deg)
        self.nb_ptr, self.nb_idx = ptr, idx
        #: per row j: which distinct neighbour set it has (targets sharing a set share its maxima), and
        #: an order of all targets that visits each set's targets one after another (bound rows by set)
        keys = {}
        self.nb_set = np.array([keys.setdefault(idx[ptr[j]:ptr[j + 1]].tobytes(), len(keys))
                                for j in range(len(self.tsel))], dtype=np.int64)
        rank = np.full(len(td), -1, dtype=np.int64)
        rank[self.tsel] = self.nb_set
        self.order = np.argsort(rank, kind="stable").astype(np.int64)
        full = matrix.tocsr()
        #: the linear map's rows (CSR, all targets) and, per target, its row j of the bound (−1: none)
        self.m_ptr = full.indptr.astype(np.int64)
        self.m_idx = full.indices.astype(np.int64)
        self.m_dat = full.data.astype(np.float32)
        self.bsel = np.full(len(td), -1, dtype=np.int64)
        self.bsel[self.tsel] = np.arange(len(self.tsel))

"""Slice geometry of the gantry (paper §IV-A, IV-C; ``docs/conventions.md``).

An axial slice s_A turns both arms together: φi = φv + α (u = α constant).
A diagonal slice s_D turns them in opposite directions: φi = 360° + α − φv
(w = α constant). Both start at φv = 0 and make one full turn.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan.geometry._angles import wrap_degrees

#: Arm offset α (light azimuth at the start pose φv = 0). The paper does not
#: give it; the rig design study (``btfscan design-study``, docs/model.md "Rig design
#: study") measures its effect: 90° (quality plateau 30–90°, falling beyond 105°).
DEFAULT_ARM_OFFSET_DEG: float = 90.0

#: Nominal light (L1, L2) and camera (C1, C2) elevations of the rig (paper §IV-A).
MEASURED_ELEVATIONS_DEG: tuple[float, float] = (30.0, 65.0)

#: Texel pitch of the rectified sample crop: 340 DPI, 0.0747 mm (paper §IV-C).
DEFAULT_PITCH_MM: float = 0.0747


class SliceKind(str, enum.Enum):
    AXIAL = "axial"
    DIAGONAL = "diagonal"


@dataclass(frozen=True)
class SliceSpec:
    """One recorded slice: its kind, nominal elevations and the arm offset α (degrees)."""

    kind: SliceKind
    theta_i: float
    theta_v: float
    arm_offset: float = DEFAULT_ARM_OFFSET_DEG

    @property
    def name(self) -> str:
        """File-friendly name, e.g. ``axial_30_65`` (θi then θv)."""
        return f"{self.kind.value}_{self.theta_i:g}_{self.theta_v:g}"

    def light_azimuth(self, phi_v: ArrayLike) -> NDArray[np.float64]:
        """φi for camera azimuth(s) φv, from the arm coupling (paper §IV-C).

        >>> SliceSpec(SliceKind.DIAGONAL, 30, 30, 90).light_azimuth([0, 45]).tolist()
        [90.0, 45.0]
        """
        pv = np.asarray(phi_v, dtype=np.float64)
        if self.kind is SliceKind.AXIAL:
            return wrap_degrees(pv + self.arm_offset)
        return wrap_degrees(360.0 + self.arm_offset - pv)

    def directions(self, phi_v: ArrayLike) -> NDArray[np.float64]:
        """(n, 4) rows θi, φi, θv, φv at the nominal elevations for camera azimuths φv."""
        pv = wrap_degrees(np.atleast_1d(phi_v))
        return np.column_stack(
            [np.full_like(pv, self.theta_i), self.light_azimuth(pv), np.full_like(pv, self.theta_v), pv]
        )

    def to_dict(self) -> dict:
        return {"kind": self.kind.value, "theta_i": self.theta_i, "theta_v": self.theta_v, "arm_offset": self.arm_offset}

    @classmethod
    def from_dict(cls, d: dict) -> "SliceSpec":
        return cls(SliceKind(d["kind"]), float(d["theta_i"]), float(d["theta_v"]), float(d["arm_offset"]))


def rig_slices(
    *, arm_offset: float = DEFAULT_ARM_OFFSET_DEG, elevations: tuple[float, float] = MEASURED_ELEVATIONS_DEG
) -> list[SliceSpec]:
    """The eight slices of the rig in their canonical order (slice index 0–7).

    Order: elevation pairs θi/θv = 30/30, 30/65, 65/30, 65/65, and within each
    pair the axial slice before the diagonal one, so slice ``2·p + k`` has pair
    ``p`` and kind ``k`` (0 axial, 1 diagonal).

    >>> [s.name for s in rig_slices()][:3]
    ['axial_30_30', 'diagonal_30_30', 'axial_30_65']
    """
    lo, hi = elevations
    pairs = [(lo, lo), (lo, hi), (hi, lo), (hi, hi)]
    return [SliceSpec(kind, ti, tv, arm_offset) for ti, tv in pairs for kind in (SliceKind.AXIAL, SliceKind.DIAGONAL)]

"""Angles, samplings and rig geometry shared by every stage (``docs/conventions.md``).

Conventions: θ is the elevation from the surface normal +z, φ the azimuth
counter-clockwise from +x; both light and view directions point away from the
surface. Public functions take and return degrees.
"""

from btfscan.geometry._angles import (
    angles_to_vectors,
    vectors_to_angles,
    subspace_coordinates,
    wrap_degrees,
    circular_difference,
)
from btfscan.geometry._sampling import (
    UTIA_RINGS,
    utia81,
    btf_directions,
    utia_index,
    nearest_utia_index,
)
from btfscan.geometry._rig import (
    SliceKind,
    SliceSpec,
    rig_slices,
    DEFAULT_ARM_OFFSET_DEG,
    DEFAULT_PITCH_MM,
    MEASURED_ELEVATIONS_DEG,
)

__all__ = [
    "angles_to_vectors",
    "vectors_to_angles",
    "subspace_coordinates",
    "wrap_degrees",
    "circular_difference",
    "UTIA_RINGS",
    "utia81",
    "btf_directions",
    "utia_index",
    "nearest_utia_index",
    "SliceKind",
    "SliceSpec",
    "rig_slices",
    "DEFAULT_ARM_OFFSET_DEG",
    "DEFAULT_PITCH_MM",
    "MEASURED_ELEVATIONS_DEG",
]

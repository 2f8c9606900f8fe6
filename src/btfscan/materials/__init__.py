"""Procedural reference materials: micro-geometry models (docs/materials.md).

Look-alikes of the paper's seven UTIA samples (paper §V, Fig. 5) built from
periodic height fields with per-point materials; shading includes masking,
parallax, self-shadowing and a scattering term, so their BTFs show the
non-local, non-reciprocal effects of real samples. See ``docs/materials.md``.

>>> from btfscan.materials import get_material
>>> m = get_material("lambert-white")
>>> img = m.evaluate([[60.0, 0.0, 0.0, 0.0]], size=2)
>>> img.shape, round(float(img[0, 0, 0, 0]), 6)
((1, 2, 2, 3), 0.5)
"""

from btfscan.materials._fast import fast_atan2
from btfscan.materials._library import (
    ANALYTIC_MATERIALS,
    REFERENCE_MATERIALS,
    get_material,
    list_materials,
)
from btfscan.materials._model import DEFAULT_PITCH_MM, Material
from btfscan.materials._reference import write_reference

__all__ = [
    "ANALYTIC_MATERIALS",
    "REFERENCE_MATERIALS",
    "DEFAULT_PITCH_MM",
    "Material",
    "fast_atan2",
    "get_material",
    "list_materials",
    "write_reference",
]

"""btfscan: approximate BTF acquisition with a portable gantry.

Implements Filip, Vávra & Krupička, "A Portable Setup for Fast Material
Appearance Acquisition", UTIA research report 2342 (2014).

Subpackages follow the data through the pipeline (conventions: ``docs/conventions.md``):

- :mod:`btfscan.geometry`    angles, the UTIA sampling, rig slice geometry
- :mod:`btfscan.materials`   procedural reference materials (micro-geometry)
- :mod:`btfscan.simulate`    sparse slice sampling and the virtual gantry
- :mod:`btfscan.process`     capture processing (videos -> slice set)
- :mod:`btfscan.reconstruct` slice set -> 81x81 BTF
- :mod:`btfscan.io`          the image-set store and interchange formats
- :mod:`btfscan.evaluate`    quality metrics and reports
"""

from btfscan._errors import BtfscanError, UsageError

__version__ = "0.1.0"
__all__ = ["BtfscanError", "UsageError", "__version__"]

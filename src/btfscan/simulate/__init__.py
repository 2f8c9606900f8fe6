"""Sparse slice sampling (``btfscan sparse``) and the virtual gantry (``btfscan simulate``).

:func:`sparse_slices` writes the rig's eight slices (240 images) of a material
or of a dense BTF store: the paper's "sparse reference" path (Fig. 6, middle
column), which isolates the reconstruction error from the acquisition error.
"""

from btfscan.simulate._sparse import (
    btf_interpolation_map,
    choose_azimuths,
    direction_weights,
    slice_directions,
    sparse_slices,
)

__all__ = ["btf_interpolation_map", "choose_azimuths", "direction_weights", "slice_directions", "sparse_slices"]

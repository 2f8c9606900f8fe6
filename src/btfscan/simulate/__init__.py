"""Sparse slice sampling (``btfscan sparse``) and the virtual gantry (``btfscan simulate``).

:func:`sparse_slices` writes the rig's eight slices (240 images) of a material
or of a dense BTF store: the paper's "sparse reference" path (Fig. 6, middle
column), which isolates the reconstruction error from the acquisition error.
"""

from btfscan.simulate._sparse import (
    MaterialSource,
    btf_interpolation_map,
    choose_azimuths,
    direction_weights,
    slice_directions,
    sparse_slices,
)

__all__ = ["MaterialSource", "btf_interpolation_map", "choose_azimuths", "direction_weights", "slice_directions", "sparse_slices"]

# The virtual gantry: a material on the rotating rig, recorded as eight slice videos (a capture folder).
from btfscan.simulate._gantry import make_rig, render_slice, simulate  # noqa: E402
from btfscan.simulate._ball import render_light_stills  # noqa: E402
from btfscan.simulate._gantry_render import SliceRenderer, decode_response, encode_response, rgb_to_yuvj420  # noqa: E402
from btfscan.simulate._gantry_scene import (  # noqa: E402
    GantrySettings,
    Scene,
    SliceTruth,
    build_scene,
    camera_pose,
    irradiance,
    light_position,
)

__all__ += [
    "GantrySettings", "Scene", "SliceRenderer", "SliceTruth", "build_scene", "camera_pose", "decode_response",
    "encode_response", "irradiance", "light_position", "make_rig", "render_light_stills", "render_slice", "rgb_to_yuvj420", "simulate",
]

"""Slice set -> 81×81 BTF (paper §III, §IV-C; docs/reconstruction.md).

Methods live in a registry (:data:`METHODS`); :func:`reconstruct_array` works
in memory, :func:`reconstruct` streams a slice-set store into a BTF store
block by block through Dask (local threads or a dask.distributed cluster).

>>> {"additive", "isotropic", "multiplicative"} <= set(METHODS)
True
"""

from btfscan.reconstruct._registry import (
    EXTRAPOLATIONS,
    METHODS,
    CosinePrepared,
    LinearPrepared,
    Prepared,
    get_method,
    list_methods,
    prepare,
    reconstruct_array,
    register_method,
)
from btfscan.reconstruct import _linear  # noqa: F401  (registers additive, multiplicative, isotropic)
from btfscan.reconstruct._linear import PASS_RULES, build_geometry, elevation_pairs, stage_a_stack
from btfscan.reconstruct._run import reconstruct, to_float16

from btfscan.reconstruct import _model  # noqa: F401  (registers "model")
from btfscan.reconstruct._fit import fit_model
from btfscan.reconstruct._numba_cache import flush_if_changed
from btfscan.reconstruct._reflectance import (
    MAP_CHANNELS,
    N_PARAMS,
    PARAM_NAMES,
    direction_geometry,
    evaluate_model,
    evaluate_model_pairs,
    maps_to_params,
    parameter_maps,
)

__all__ = [
    "flush_if_changed",
    "EXTRAPOLATIONS",
    "MAP_CHANNELS",
    "METHODS",
    "N_PARAMS",
    "PARAM_NAMES",
    "PASS_RULES",
    "CosinePrepared",
    "LinearPrepared",
    "Prepared",
    "build_geometry",
    "direction_geometry",
    "elevation_pairs",
    "evaluate_model",
    "evaluate_model_pairs",
    "fit_model",
    "get_method",
    "list_methods",
    "maps_to_params",
    "parameter_maps",
    "prepare",
    "reconstruct",
    "reconstruct_array",
    "register_method",
    "stage_a_stack",
    "to_float16",
]

from btfscan.reconstruct._svbrdf_export import export_svbrdf, read_model_maps, target_maps, write_svbrdf  # noqa: E402

__all__ += ["export_svbrdf", "read_model_maps", "target_maps", "write_svbrdf"]

"""Slice set -> 81×81 BTF (SPEC §5; paper §III, §IV-C; issue 2 part 6).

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
from btfscan.reconstruct._linear import PASS_RULES, build_geometry, elevation_pairs
from btfscan.reconstruct._run import reconstruct
from btfscan.reconstruct._design import design_study

from btfscan.reconstruct import _model  # noqa: F401  (registers "model")

__all__ = [
    "EXTRAPOLATIONS",
    "METHODS",
    "PASS_RULES",
    "CosinePrepared",
    "LinearPrepared",
    "Prepared",
    "build_geometry",
    "design_study",
    "elevation_pairs",
    "get_method",
    "list_methods",
    "prepare",
    "reconstruct",
    "reconstruct_array",
    "register_method",
]

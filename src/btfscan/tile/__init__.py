"""Seamless tiles of a BTF: the smallest repetitive tile near the sample's centre (paper §IV-C).

``btfscan tile BTF --out TILE`` finds one cut for all images jointly (a feature
stack of the whole image set, its period along each axis, the origin near the
centre whose wrap-around differs least), makes the wrap-around edges seamless
(minimum-error seams by dynamic programming, or a cross-fade) and writes the
tile as a new store of the same format with the tile recorded in its ``tile``
attribute (``docs/conventions.md``, "Image sets").

>>> import numpy as np
>>> from btfscan.tile import find_tile, seam_energy
>>> rng = np.random.default_rng(0)
>>> texture = np.tile(rng.random((10, 7, 3)), (5, 6, 1))       # period 10 rows, 7 columns
>>> plan = find_tile(np.moveaxis(texture, -1, 0))
>>> plan.size, round(seam_energy(plan.apply(texture))["ratio"], 6) < 1.5
((10, 7), True)
"""

from btfscan.tile._tile import (
    METHODS,
    SeamEnergy,
    TilePlan,
    feature_stack,
    find_period,
    find_tile,
    match_origin,
    seam_energy,
    shift_difference,
    tile_btf,
)

__all__ = [
    "METHODS",
    "SeamEnergy",
    "TilePlan",
    "feature_stack",
    "find_period",
    "find_tile",
    "match_origin",
    "seam_energy",
    "shift_difference",
    "tile_btf",
]

"""Colour encodings shared by every stage: the sRGB transfer functions.

btfscan stores linear RGB (see ``docs/conventions.md``, "Values"); pictures, PNG
files, the simulated camera's tone curve and perceptual metrics use the sRGB
encoding of IEC 61966-2-1. This module is the one place that writes the curve
down; everything else imports it (a numba kernel that inlines the scalar curve
takes its constants from here).

>>> [round(float(v), 4) for v in srgb_encode([0.0, 0.0031308, 0.18, 1.0, 2.0])]
[0.0, 0.0404, 0.4614, 1.0, 1.0]
>>> abs(float(srgb_decode(srgb_encode(0.3))) - 0.3) < 1e-6
True
>>> srgb_encode(0.5, dtype=np.float64).dtype.name
'float64'
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, DTypeLike, NDArray

#: Breakpoint of the piecewise sRGB curve on the linear side (IEC 61966-2-1).
SRGB_LINEAR_BREAK = 0.0031308
#: Breakpoint of the piecewise sRGB curve on the encoded side.
SRGB_ENCODED_BREAK = 0.04045
#: Slope of the linear segment near black.
SRGB_SLOPE = 12.92
#: Exponent of the power segment (encoding raises to ``1 / SRGB_GAMMA``).
SRGB_GAMMA = 2.4
#: Scale and offset of the power segment: ``SRGB_SCALE · x^(1/γ) − SRGB_OFFSET``.
SRGB_SCALE = 1.055
SRGB_OFFSET = 0.055


def srgb_encode(linear: ArrayLike, *, exposure: float = 1.0, dtype: DTypeLike = np.float32) -> NDArray:
    """sRGB encoding (IEC 61966-2-1) of ``linear × exposure`` clipped to [0, 1].

    Computed in float64 and returned as ``dtype`` (float32 by default). NaN maps to NaN.
    """
    x = np.clip(np.asarray(linear, dtype=np.float64) * float(exposure), 0.0, 1.0)
    v = np.where(x <= SRGB_LINEAR_BREAK, SRGB_SLOPE * x,
                 SRGB_SCALE * np.power(x, 1.0 / SRGB_GAMMA) - SRGB_OFFSET)
    return np.clip(v, 0.0, 1.0).astype(dtype, copy=False)


def srgb_decode(encoded: ArrayLike, *, dtype: DTypeLike = np.float32) -> NDArray:
    """Inverse of :func:`srgb_encode` for encoded values in [0, 1] (not clipped), as ``dtype``."""
    v = np.asarray(encoded, dtype=np.float64)
    out = np.where(v <= SRGB_ENCODED_BREAK, v / SRGB_SLOPE, np.power((v + SRGB_OFFSET) / SRGB_SCALE, SRGB_GAMMA))
    return out.astype(dtype, copy=False)


__all__ = [
    "SRGB_ENCODED_BREAK",
    "SRGB_GAMMA",
    "SRGB_LINEAR_BREAK",
    "SRGB_OFFSET",
    "SRGB_SCALE",
    "SRGB_SLOPE",
    "srgb_decode",
    "srgb_encode",
]

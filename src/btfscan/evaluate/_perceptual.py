"""Image metrics between two renderings: PSNR, SSIM and FLIP (paper §V; FLIP stands in for VDP2).

Images are linear RGB (H, W, 3) in the BTF value unit (``docs/conventions.md``);
like the per-image metrics, PSNR and SSIM compare the sRGB encodings of
``clip(value × exposure, 0, 1)``, and FLIP (the ``flip_evaluator`` package, LDR
mode) the same encoded images. ``psnr_linear_db`` compares the linear values.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan._errors import BtfscanError
from btfscan.colour import srgb_encode
from btfscan.evaluate._metrics import image_errors, psnr_from_mse


def _pair(reference: ArrayLike, test: ArrayLike) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    a = np.asarray(reference, dtype=np.float32)
    b = np.asarray(test, dtype=np.float32)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape != b.shape:
        raise BtfscanError(f"images: expected two (H, W, 3) images of equal shape, got {a.shape} and {b.shape}")
    return a, b


def flip_error(reference: ArrayLike, test: ArrayLike, *, exposure: float = 1.0,
               pixels_per_degree: float = 67.0) -> float:
    """Mean FLIP error (0 = identical, 1 = maximal) of the sRGB encodings of two linear images.

    >>> import numpy as np
    >>> a = np.full((16, 16, 3), 0.2, np.float32)
    >>> flip_error(a, a)
    0.0
    """
    return float(flip_map(reference, test, exposure=exposure, pixels_per_degree=pixels_per_degree).mean())


def flip_map(reference: ArrayLike, test: ArrayLike, *, exposure: float = 1.0,
             pixels_per_degree: float = 67.0) -> NDArray[np.float32]:
    """Per-pixel FLIP error (H, W) of the sRGB encodings of two linear images."""
    import flip_evaluator

    a, b = _pair(reference, test)
    ea = np.ascontiguousarray(srgb_encode(a, exposure=exposure))
    eb = np.ascontiguousarray(srgb_encode(b, exposure=exposure))
    err, _, _ = flip_evaluator.evaluate(ea, eb, "LDR", inputsRGB=True, applyMagma=False,
                                        computeMeanError=False, parameters={"ppd": float(pixels_per_degree)})
    err = np.asarray(err, dtype=np.float32)
    return err[..., 0] if err.ndim == 3 else err


def rendering_metrics(reference: ArrayLike, test: ArrayLike, *, exposure: float = 1.0) -> dict[str, Any]:
    """PSNR (sRGB and linear, dB), SSIM and mean FLIP of ``test`` against ``reference``.

    >>> import numpy as np
    >>> a = np.full((16, 16, 3), 0.25, np.float32)
    >>> m = rendering_metrics(a, a + np.float32(0.01))
    >>> round(m["psnr_linear_db"], 3), m["ssim"] > 0.99, m["flip"] > 0
    (40.0, True, True)
    """
    a, b = _pair(reference, test)
    mse_srgb, mse_lin, ssim = image_errors(a[None], b[None], exposure=exposure)
    return {
        "psnr_db": float(psnr_from_mse(float(mse_srgb[0]))),
        "psnr_linear_db": float(psnr_from_mse(float(mse_lin[0]))),
        "ssim": float(ssim[0]),
        "flip": flip_error(a, b, exposure=exposure),
    }

"""Quality metrics and reports: PSNR/SSIM between BTFs, contact sheets (the quality table over all
materials and methods is a study: :func:`btfscan.studies.quality_table`).

After the paper's §V (Fig. 6: PSNR, SSIM of a reconstruction from 240 sparse
reference images against the full reference). Comparisons are on sRGB-encoded values of
``clip(value × exposure, 0, 1)``; ``psnr_linear_db`` is on raw linear values. See
:mod:`btfscan.evaluate._evaluate` and ``docs/quality.md``.

>>> import numpy as np
>>> from btfscan.evaluate import image_errors, psnr_from_mse
>>> a = np.full((1, 8, 8, 3), 0.25, np.float32)
>>> m_srgb, m_lin, s = image_errors(a, a + np.float32(0.01))
>>> round(float(psnr_from_mse(m_lin[0])), 3), bool(s[0] > 0.99)
(40.0, True)
"""

from btfscan.evaluate._evaluate import (
    GROUPS,
    check_compatible,
    elevation_group,
    evaluate,
    format_report,
    image_metrics,
    summarize,
    write_json,
)
from btfscan.evaluate._metrics import PSNR_CAP_DB, image_errors, psnr_from_mse, srgb_decode, srgb_encode
from btfscan.evaluate._render import contact_sheet, save_comparison_png
from btfscan.evaluate._perceptual import flip_error, flip_map, rendering_metrics

__all__ = [
    "flip_error",
    "flip_map",
    "rendering_metrics",
    "GROUPS",
    "PSNR_CAP_DB",
    "check_compatible",
    "contact_sheet",
    "elevation_group",
    "evaluate",
    "format_report",
    "image_errors",
    "image_metrics",
    "psnr_from_mse",
    "save_comparison_png",
    "srgb_decode",
    "srgb_encode",
    "summarize",
    "write_json",
]

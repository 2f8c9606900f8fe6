"""Quality metrics and reports: PSNR/SSIM between BTFs, the quality table, contact sheets.

Issue 2 part 7 and the paper's §V (Fig. 6: PSNR, SSIM of a reconstruction from 240 sparse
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
    summarize,
    write_json,
)
from btfscan.evaluate._metrics import PSNR_CAP_DB, image_errors, psnr_from_mse, srgb_decode, srgb_encode
from btfscan.evaluate._quality import markdown_table, quality_table, write_markdown
from btfscan.evaluate._render import contact_sheet, save_comparison_png

__all__ = [
    "GROUPS",
    "PSNR_CAP_DB",
    "check_compatible",
    "contact_sheet",
    "elevation_group",
    "evaluate",
    "format_report",
    "image_errors",
    "markdown_table",
    "psnr_from_mse",
    "quality_table",
    "save_comparison_png",
    "srgb_decode",
    "srgb_encode",
    "summarize",
    "write_json",
    "write_markdown",
]

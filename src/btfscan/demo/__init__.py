"""``btfscan demo`` (what ``make demo`` runs): the whole pipeline on a built-in material, and its report.

For each material: simulate a full-length capture on the virtual gantry, process
it, sample the rig's slices from the material itself (the paper's "sparse
reference"), cut seamless tiles (paper §IV-C), reconstruct them with
``additive`` and ``model``, render every BTF on the same shape under the same
light, and compare with the dense reference (PSNR / SSIM / FLIP; paper §V,
Fig. 6). ``report.html`` holds the paper's figures (Fig. 6, the mean ABRDF as in
Fig. 1-b, the captured images as in Fig. 5), the processing report's key
pictures, the accuracy against the simulator's truth and the time of every stage
next to the paper's (paper §IV-C, "Timings"). See ``README.md``.
"""

from btfscan.demo._report import SECTIONS, captured_grid, mean_abrdf, write_report
from btfscan.demo._run import (
    MARKER,
    PAPER_RECONSTRUCTION_S_PER_TEXEL,
    PAPER_TIMES_S,
    REPORT,
    DemoSettings,
    run_demo,
    run_material,
)

__all__ = [
    "MARKER",
    "PAPER_RECONSTRUCTION_S_PER_TEXEL",
    "PAPER_TIMES_S",
    "REPORT",
    "SECTIONS",
    "DemoSettings",
    "captured_grid",
    "mean_abrdf",
    "run_demo",
    "run_material",
    "write_report",
]

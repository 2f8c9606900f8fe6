"""Contact sheets: reference vs test vs |difference| for chosen directions.

Images are shown as the evaluation sees them: sRGB of ``clip(value × exposure, 0, 1)``.
The difference column is ``|sRGB(ref) − sRGB(test)| × diff_gain`` (clipped to 1).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from btfscan._errors import BtfscanError
from btfscan.colour import srgb_encode

#: Directions shown when none are chosen (if the sampling has them), besides the worst images.
DEFAULT_DIRECTIONS: tuple[tuple[float, float, float, float], ...] = (
    (0.0, 0.0, 0.0, 0.0),
    (30.0, 0.0, 30.0, 180.0),  # specular, measured elevations
    (45.0, 0.0, 45.0, 180.0),  # specular, interpolated
    (75.0, 0.0, 0.0, 0.0),  # grazing light, extrapolated
)


def default_indices(ds: Any, worst: Sequence[int] = ()) -> list[int]:
    """Indices of :data:`DEFAULT_DIRECTIONS` present in ``ds``, then ``worst`` (no repeats)."""
    out: list[int] = []
    for d in DEFAULT_DIRECTIONS:
        try:
            out.append(ds.index_of(*d))
        except BtfscanError:
            pass
    for i in worst:
        if int(i) not in out:
            out.append(int(i))
    return out


def contact_sheet(
    reference: Any,
    test: Any,
    out_png: str | os.PathLike,
    *,
    indices: Sequence[int],
    exposure: float = 1.0,
    diff_gain: float = 4.0,
    labels: Sequence[str] = ("reference", "test"),
) -> Path:
    """Write a PNG: one row per image index, columns reference, test, |difference| × ``diff_gain``.

    ``reference`` and ``test`` are opened image sets (:func:`btfscan.io.open_imageset`).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = [int(i) for i in indices]
    if not idx:
        raise BtfscanError("contact sheet: no images chosen")
    n = len(idx)
    aspect = reference.width / max(reference.height, 1)
    fig, axes = plt.subplots(n, 3, figsize=(3 * 2.4 * aspect + 0.6, 2.4 * n + 0.4), squeeze=False)
    for r, i in enumerate(idx):
        a = srgb_encode(reference.image(i), exposure=exposure)
        b = srgb_encode(test.image(i), exposure=exposure)
        d = np.clip(np.abs(a - b) * diff_gain, 0.0, 1.0)
        mse = float(np.mean((a - b) ** 2))
        psnr = 100.0 if mse <= 1e-10 else 10 * np.log10(1.0 / mse)
        th = reference.directions[i]
        for c, (img, title) in enumerate(
            ((a, labels[0]), (b, labels[1]), (d, f"|diff| ×{diff_gain:g}, {psnr:.1f} dB"))
        ):
            ax = axes[r, c]
            ax.imshow(img, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(title, fontsize=8)
        axes[r, 0].set_ylabel(
            f"#{i}\nθi {th[0]:g} φi {th[1]:g}\nθv {th[2]:g} φv {th[3]:g}", fontsize=7
        )
    fig.suptitle(f"sRGB at exposure {exposure:g}", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    p = Path(out_png)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, p)
    return p


def save_comparison_png(
    reference: Any,
    test: Any,
    out_png: str | os.PathLike,
    *,
    indices: Sequence[int] | None = None,
    result: dict | None = None,
    exposure: float = 1.0,
    diff_gain: float = 4.0,
) -> Path:
    """Contact sheet of two image sets given as paths or opened sets.

    Without ``indices``: the :data:`DEFAULT_DIRECTIONS` present, plus the four worst images of
    ``result`` (an :func:`btfscan.evaluate.evaluate` result) when given.
    """
    from btfscan.io import open_imageset

    ref = reference if hasattr(reference, "images") else open_imageset(reference)
    tst = test if hasattr(test, "images") else open_imageset(test)
    if indices is None:
        worst = [w["index"] for w in (result or {}).get("worst", [])[:4]]
        indices = default_indices(ref, worst) or [0]
    return contact_sheet(ref, tst, out_png, indices=indices, exposure=exposure, diff_gain=diff_gain)

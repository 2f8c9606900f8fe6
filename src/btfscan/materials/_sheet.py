"""Contact sheet of the materials (docs/img/materials.png):
``python -m btfscan.materials._sheet docs/img/materials.png``."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from btfscan.colour import srgb_encode
from btfscan.geometry import DEFAULT_PITCH_MM

#: (label, θi, φi, θv, φv) of the sheet's columns
COLUMNS = (
    ("l 0/0, v 0/0", 0.0, 0.0, 0.0, 0.0),
    ("l 45/0, v 0/0", 45.0, 0.0, 0.0, 0.0),
    ("l 75/90, v 0/0", 75.0, 90.0, 0.0, 0.0),
    ("l 30/0, v 30/180", 30.0, 0.0, 30.0, 180.0),
    ("l 65/180, v 65/0", 65.0, 180.0, 65.0, 0.0),
    ("l 60/270, v 60/90", 60.0, 270.0, 60.0, 90.0),
    ("l 75/0, v 45/90", 75.0, 0.0, 45.0, 90.0),
)


def _srgb(x):
    return srgb_encode(x, dtype=np.float64)


def contact_sheet(path: str | Path, *, size: int = 96, names=None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from btfscan.materials import list_materials, get_material

    names = names or [n for n, _ in list_materials()]
    dirs = np.array([c[1:] for c in COLUMNS])
    fig, axes = plt.subplots(len(names), len(COLUMNS), figsize=(1.6 * len(COLUMNS), 1.7 * len(names)))
    for r, n in enumerate(names):
        imgs = get_material(n).evaluate(dirs, size=size)
        for c in range(len(COLUMNS)):
            ax = axes[r, c]
            ax.imshow(_srgb(0.7 * imgs[c]), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(COLUMNS[c][0], fontsize=7)
            if c == 0:
                ax.set_ylabel(n, fontsize=8)
    fig.suptitle(f"btfscan materials: {size}x{size} texels at {DEFAULT_PITCH_MM} mm (sRGB, exposure 0.7); columns θ/φ in degrees",
                 fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    try:  # a 256-colour palette keeps the file small
        from PIL import Image

        Image.open(path).convert("RGB").quantize(256).save(path, optimize=True)
    except ImportError:  # pragma: no cover
        pass
    return path


if __name__ == "__main__":  # pragma: no cover
    print(contact_sheet(sys.argv[1] if len(sys.argv) > 1 else "docs/img/materials.png"))

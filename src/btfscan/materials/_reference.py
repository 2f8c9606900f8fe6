"""Dense 81×81 reference BTFs of the procedural materials (docs/materials.md)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from btfscan._errors import BtfscanError
from btfscan.geometry import angles_to_vectors, btf_directions, utia81
from btfscan.materials import _kernels as K
from btfscan.materials._library import get_material
from btfscan.materials._model import DEFAULT_PITCH_MM, Material, _size, texel_means


_BAND_TEXELS = 256 * 256  # larger patches are computed in bands of rows ...
_BAND_ROWS = 64  # ... a multiple of the store's chunk height


def write_reference(
    name_or_material: str | Material,
    out_path: str | os.PathLike,
    *,
    size: int | Sequence[int],
    pitch_mm: float = DEFAULT_PITCH_MM,
    origin_mm: Sequence[float] = (0.0, 0.0),
    seed: int = 0,
    supersample: int = 1,
    band_rows: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Write the dense BTF (kind ``btf``, sampling ``utia81``, float16) of an
    H×W texel patch centred on ``origin_mm`` (``docs/conventions.md``).

    Texels are the material at their centres, or with ``supersample`` s > 1 the mean of s×s
    points over each texel's area (a finer reference downsampled to this pitch, as the paper's
    UTIA references are to the rig's 340 DPI; paper §V).

    Images are computed one view at a time (81 lights per view, the store's
    chunking), so memory stays at a few view blocks whatever the patch size; a
    patch of more than 256² texels is computed in bands of rows (multiples of
    the store's 64-row chunks), or in bands of ``band_rows`` rows when given
    (fewer rows, less memory).
    An existing store at ``out_path`` is replaced only with ``overwrite`` (``docs/conventions.md``, "Outputs").
    """
    from btfscan.io import check_output, create_imageset

    check_output(out_path, force=overwrite, kind="imageset")

    mat = name_or_material if isinstance(name_or_material, Material) else get_material(name_or_material, seed=seed)
    H, W = _size(size)
    dirs = btf_directions()
    s = utia81()
    vecs = angles_to_vectors(s[:, 0], s[:, 1])
    ss = int(supersample)
    if ss < 1:
        raise BtfscanError(f"supersample must be >= 1, got {supersample}")
    X, Y = mat.texel_centres((H * ss, W * ss), pitch_mm / ss, origin_mm)
    prov = {
        "source": "material",
        "material": mat.name,
        "seed": int(mat.seed),
        "origin_mm": [float(origin_mm[0]), float(origin_mm[1])],
        "period_mm": list(mat.period_mm),
        "generator": "btfscan.materials.write_reference",
        "texel": "centre" if ss == 1 else f"area mean of {ss}x{ss} points",
    }
    # bounded memory: one view (81 images = one store chunk along N) at a time, in
    # bands of rows (multiples of the store's 64-row chunks) for large patches
    if band_rows is not None:
        if int(band_rows) != band_rows or band_rows < 1:
            raise BtfscanError(f"band_rows must be a whole number >= 1, got {band_rows}")
        band = int(band_rows)
    else:
        band = H if H * W * ss * ss <= _BAND_TEXELS else max(_BAND_ROWS, (_BAND_TEXELS // W) // _BAND_ROWS * _BAND_ROWS)
        if ss > 1 and band * W * ss * ss > 4 * _BAND_TEXELS:  # keep the fine band's memory bounded
            band = max(1, (4 * _BAND_TEXELS) // (W * ss * ss))
    buf = np.empty((81, min(band, H) * ss, W * ss, 3), np.float32)
    L = np.ascontiguousarray(vecs)
    with create_imageset(out_path, directions=dirs, height=H, width=W, kind="btf", sampling="utia81",
                         dtype="float16", pixel_pitch_mm=pitch_mm, provenance=prov, overwrite=overwrite) as w:
        with tqdm(total=81 * 81, desc=f"reference {mat.name}", unit="img", disable=None if progress else True) as bar:
            for vi in range(81):
                for r0 in range(0, H, band):
                    r1 = min(H, r0 + band)
                    out = buf if (r1 - r0) * ss == buf.shape[1] else np.empty((81, (r1 - r0) * ss, W * ss, 3),
                                                                               np.float32)
                    G, Hg = mat._view_attributes(vecs[vi], X, Y[r0 * ss:r1 * ss])
                    K.shade_lights(G, Hg, L, np.ascontiguousarray(vecs[vi]), mat._prm, out)
                    if ss > 1:
                        out = texel_means(out, ss)
                    if r0 == 0 and r1 == H:
                        w.write(vi * 81, out)
                    else:
                        w.images[vi * 81 : vi * 81 + 81, r0:r1] = out.astype(np.float16)
                bar.update(81)
    return w.path

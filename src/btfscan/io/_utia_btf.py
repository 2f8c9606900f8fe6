"""The UTIA BTF database layout: export and import (docs/formats.md).

Layout: one folder per view ``tvTTT_pvPPP/`` holding one file per light
``tlTTT_plPPP_tvTTT_pvPPP.png`` (8- or 16-bit sRGB) or ``.exr`` (half float, linear),
angles as three-digit integer degrees (θ = 0 is written with azimuth 000).

- PNG: ``round(P · sRGB(clip(value × exposure, 0, 1)))`` with P = 255 (8 bits, the default) or
  65535 (16 bits), RGB, with an ``sRGB`` chunk so that viewers and image libraries know the
  encoding; importing divides by the exposure again, so a round trip is exact up to the
  quantisation of the sRGB values (and loses what the clip removed).
- EXR: the linear values as half floats (channels R, G, B, ZIP compression); a round trip is exact
  up to float16 rounding.

Export writes a sidecar ``btfscan-utia.json`` (format, exposure, texel pitch, provenance) that import
reads back when present; folders from elsewhere import with exposure 1 unless told otherwise.
Export writes into ``<out>.partial`` and renames it into place at the end.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from btfscan._errors import BtfscanError
from btfscan.colour import srgb_decode, srgb_encode
from btfscan.io._outputs import EXPORT_SIDECAR, check_output, commit_output, prepare_output

FORMATS = ("png", "exr")
SIDECAR = EXPORT_SIDECAR
_NAME = re.compile(r"^tl(\d{3})_pl(\d{3})_tv(\d{3})_pv(\d{3})\.(png|exr)$", re.IGNORECASE)
_FOLDER = re.compile(r"^tv(\d{3})_pv(\d{3})$", re.IGNORECASE)


def _srgb_encode(x: NDArray[np.float32], exposure: float) -> NDArray[np.float32]:
    return srgb_encode(x, exposure=exposure)


def _srgb_decode(v: NDArray[np.float32]) -> NDArray[np.float32]:
    return srgb_decode(v)


def utia_names(directions: NDArray[np.float64]) -> list[tuple[str, str]]:
    """(folder, file stem) of each direction row (θi, φi, θv, φv); they must be integer degrees.

    >>> utia_names(np.array([[30.0, 60.0, 0.0, 0.0], [75.0, 345.0, 15.0, 300.0]]))
    [('tv000_pv000', 'tl030_pl060_tv000_pv000'), ('tv015_pv300', 'tl075_pl345_tv015_pv300')]
    """
    d = np.asarray(directions, dtype=np.float64).copy()
    d[:, (1, 3)] = np.mod(d[:, (1, 3)], 360.0)
    d[d[:, 0] < 1e-6, 1] = 0.0  # θ = 0 has no azimuth
    d[d[:, 2] < 1e-6, 3] = 0.0
    r = np.round(d)
    r[:, (1, 3)] = np.mod(r[:, (1, 3)], 360.0)
    bad = np.nonzero(np.any(np.abs(np.mod(d - r + 180.0, 360.0) - 180.0) > 1e-6, axis=1))[0]
    if bad.size:
        i = int(bad[0])
        raise BtfscanError(
            f"image {i}: direction {d[i].tolist()} is not whole degrees; the UTIA layout names files by "
            "three-digit integer degrees"
        )
    if np.any((r[:, (0, 2)] < 0) | (r[:, (0, 2)] > 90)):
        raise BtfscanError("elevations must lie in 0..90° for the UTIA layout")
    ri = r.astype(np.int64)
    out = [
        (f"tv{tv:03d}_pv{pv:03d}", f"tl{ti:03d}_pl{pi:03d}_tv{tv:03d}_pv{pv:03d}")
        for ti, pi, tv, pv in ri.tolist()
    ]
    if len(set(out)) != len(out):
        raise BtfscanError("two images map to the same UTIA file name (repeated directions)")
    return out


def png_with_srgb_chunk(data: bytes) -> bytes:
    r"""Insert an ``sRGB`` chunk (rendering intent 0, perceptual) after a PNG's IHDR chunk.

    >>> import zlib
    >>> ihdr = b"IHDR" + bytes(13)
    >>> png = b"\x89PNG\r\n\x1a\n" + (13).to_bytes(4, "big") + ihdr + zlib.crc32(ihdr).to_bytes(4, "big")
    >>> png_with_srgb_chunk(png)[33:46]
    b'\x00\x00\x00\x01sRGB\x00\xae\xce\x1c\xe9'
    """
    import zlib

    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        raise BtfscanError("not a PNG stream (no signature and IHDR chunk)")
    end = 8 + 8 + int.from_bytes(data[8:12], "big") + 4
    body = b"sRGB\x00"
    chunk = (1).to_bytes(4, "big") + body + zlib.crc32(body).to_bytes(4, "big")
    return data[:end] + chunk + data[end:]


def _write_png(path: Path, img: NDArray[np.float32], exposure: float, bit_depth: int = 8) -> None:
    import cv2

    peak, dt = (255.0, np.uint8) if bit_depth == 8 else (65535.0, np.uint16)
    v = np.rint(_srgb_encode(img, exposure) * peak).astype(dt)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(v[..., ::-1]))
    if not ok:
        raise BtfscanError(f"{path}: could not write PNG")
    path.write_bytes(png_with_srgb_chunk(buf.tobytes()))


def _write_exr(path: Path, img: NDArray[np.float32]) -> None:
    import OpenEXR

    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(hdr, {"RGB": np.ascontiguousarray(img.astype(np.float16))}) as f:
        f.write(str(path))


#: the most pixels an image of a BTF folder may have (a UTIA BTF image is at most a few megapixels)
MAX_IMAGE_PIXELS = 1 << 26


def _png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk, None when the file does not start like a PNG."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def _read_png(path: Path) -> NDArray[np.float32]:
    import cv2

    size = _png_size(path) if path.is_file() else None
    if size is not None and size[0] * size[1] > MAX_IMAGE_PIXELS:
        raise BtfscanError(f"{path}: the PNG header says {size[0]}×{size[1]} pixels, more than the "
                           f"{MAX_IMAGE_PIXELS} an image of a BTF may have (a damaged header?)")
    v = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if v is None:
        raise BtfscanError(f"{path}: not a readable PNG")
    if v.ndim == 2:
        v = np.repeat(v[..., None], 3, axis=2)
    if v.shape[2] == 4:
        v = v[..., :3]
    if v.dtype == np.uint8:
        scale = 255.0
    elif v.dtype == np.uint16:
        scale = 65535.0
    else:
        raise BtfscanError(f"{path}: expected an 8- or 16-bit PNG, got {v.dtype}")
    return _srgb_decode(v[..., ::-1].astype(np.float32) / np.float32(scale))


def _read_exr(path: Path) -> NDArray[np.float32]:
    import OpenEXR

    try:
        with OpenEXR.File(str(path), header_only=True) as f:
            (x0, y0), (x1, y1) = (tuple(int(v) for v in c) for c in f.header()["dataWindow"])
        if (x1 - x0 + 1) * (y1 - y0 + 1) > MAX_IMAGE_PIXELS:
            raise BtfscanError(f"{path}: the EXR header says {x1 - x0 + 1}×{y1 - y0 + 1} pixels, more than the "
                               f"{MAX_IMAGE_PIXELS} an image of a BTF may have (a damaged header?)")
        with OpenEXR.File(str(path), separate_channels=True) as f:
            ch = f.channels()
            if not all(k in ch for k in "RGB"):
                raise BtfscanError(f"{path}: EXR needs channels R, G, B, has {sorted(ch)}")
            return np.stack([np.asarray(ch[k].pixels, dtype=np.float32) for k in "RGB"], axis=-1)
    except BtfscanError:
        raise
    except Exception as exc:
        raise BtfscanError(f"{path}: not a readable EXR ({exc})") from None


def _chunks(n: int, k: int) -> Iterator[tuple[int, int]]:
    for s in range(0, n, k):
        yield s, min(s + k, n)


def export_utia(
    btf_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    format: str = "png",
    exposure: float = 1.0,
    overwrite: bool = False,
    workers: int = 2,
    progress: bool = True,
    bit_depth: int = 8,
) -> Path:
    """Write an image set as a UTIA BTF database folder (see the module docstring); returns the folder.

    ``format`` is ``"png"`` (sRGB of ``clip(value × exposure)``, 8 or 16 bits per channel by
    ``bit_depth``, with an ``sRGB`` chunk) or ``"exr"`` (linear half float).
    """
    from tqdm import tqdm

    from btfscan.io._store import open_imageset

    if format not in FORMATS:
        raise BtfscanError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    if not exposure > 0:
        raise BtfscanError(f"exposure must be positive, got {exposure}")
    if bit_depth not in (8, 16):
        raise BtfscanError(f"bit_depth must be 8 or 16, got {bit_depth}")
    ds = open_imageset(btf_path)
    names = utia_names(ds.directions)
    out = Path(out_dir)
    part = prepare_output(out, force=overwrite, kind="export")
    for folder in sorted({f for f, _ in names}):
        (part / folder).mkdir(parents=True, exist_ok=True)
    ext = "." + format
    k = max(1, min(int(ds.images.chunks[0]), ds.n_images))

    def write_one(i: int, img: NDArray[np.float32]) -> None:
        folder, stem = names[i]
        p = part / folder / (stem + ext)
        if format == "png":
            _write_png(p, img, exposure, bit_depth)
        else:
            _write_exr(p, img)

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool, tqdm(
        total=ds.n_images, unit="img", desc="export", disable=None if progress else True
    ) as bar:
        for s, e in _chunks(ds.n_images, k):
            block = np.asarray(ds.images[s:e], dtype=np.float32)
            list(pool.map(lambda j: write_one(s + j, block[j]), range(e - s)))
            bar.update(e - s)
    meta = {
        "format": "utia-btf",
        "file_format": format,
        "encoding": f"{bit_depth}-bit sRGB of clip(value*exposure, 0, 1)" if format == "png" else "linear half float",
        "bit_depth": int(bit_depth) if format == "png" else 16,
        "exposure": float(exposure),
        "n_images": ds.n_images,
        "height": ds.height,
        "width": ds.width,
        "sampling": ds.sampling,
        "pixel_pitch_mm": ds.pixel_pitch_mm,
        "provenance": ds.provenance,
        "source": str(ds.path),
    }
    (part / SIDECAR).write_text(json.dumps(meta, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    return commit_output(part, out, force=overwrite, kind="export")


def scan_utia(in_dir: str | os.PathLike) -> tuple[NDArray[np.float64], list[Path], str]:
    """Directions (N, 4), files and format ("png"/"exr") of a UTIA folder, in UTIA BTF order when complete."""
    from btfscan.geometry import btf_directions

    root = Path(in_dir)
    if not root.is_dir():
        raise BtfscanError(f"{root}: no such folder (expected a UTIA BTF folder of tvTTT_pvPPP/ subfolders)")
    found: dict[tuple[int, int, int, int], Path] = {}
    exts = set()
    for p in list(root.glob("*.*")) + list(root.glob("*/*.*")):
        m = _NAME.match(p.name)
        if not m:
            continue
        ti, pi, tv, pv = (int(m.group(j)) for j in range(1, 5))
        if p.parent != root:
            fm = _FOLDER.match(p.parent.name)
            if fm and (int(fm.group(1)), int(fm.group(2))) != (tv, pv):
                raise BtfscanError(f"{p}: file's view tv{tv:03d}_pv{pv:03d} differs from its folder {p.parent.name}")
        key = (ti, pi, tv, pv)
        if key in found:
            raise BtfscanError(f"{p}: duplicate of {found[key]}")
        found[key] = p
        exts.add(m.group(5).lower())
    if not found:
        raise BtfscanError(f"{root}: no files named tlTTT_plPPP_tvTTT_pvPPP.png/.exr found")
    if len(exts) > 1:
        raise BtfscanError(f"{root}: mixes .png and .exr files; keep one format per folder")
    keys = list(found)
    full = btf_directions()
    full_keys = [tuple(int(round(x)) for x in row) for row in full]
    if set(keys) == set(full_keys):
        keys = full_keys
        dirs = full.copy()
    else:
        keys.sort(key=lambda t: (t[2], t[3], t[0], t[1]))
        dirs = np.array(keys, dtype=np.float64)
    return dirs, [found[k] for k in keys], exts.pop()


def import_utia(
    in_dir: str | os.PathLike,
    out_path: str | os.PathLike,
    *,
    exposure: float | None = None,
    dtype: str = "float16",
    pixel_pitch_mm: float | None = None,
    workers: int = 2,
    progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Read a UTIA BTF folder into an image set of kind ``"btf"`` (sampling ``utia81`` when all 6561 are there).

    PNG values are sRGB-decoded and divided by ``exposure`` (default: the sidecar's, else 1).
    An existing store at ``out_path`` is replaced only with ``overwrite`` (``docs/conventions.md``, "Outputs").
    """
    from tqdm import tqdm

    from btfscan.io._store import cast_images, create_imageset

    root = Path(in_dir)
    check_output(out_path, force=overwrite, kind="imageset")
    dirs, files, fmt = scan_utia(root)
    meta: dict[str, Any] = {}
    if (root / SIDECAR).exists():
        try:
            meta = json.loads((root / SIDECAR).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise BtfscanError(f"{root / SIDECAR}: not valid JSON ({exc})") from None
        if not isinstance(meta, dict):
            raise BtfscanError(f"{root / SIDECAR}: expected a JSON object, got {type(meta).__name__}")
    try:
        exp = float(exposure if exposure is not None else meta.get("exposure", 1.0))
    except (TypeError, ValueError):
        raise BtfscanError(f"{root / SIDECAR}: field 'exposure' must be a number, got {meta.get('exposure')!r}") from None
    if not (exp > 0 and math.isfinite(exp)):
        raise BtfscanError(f"exposure must be positive, got {exp}")
    read = _read_png if fmt == "png" else _read_exr
    first = read(files[0])
    h, w = first.shape[:2]
    n = len(files)
    utia = n == 6561 and dirs.shape == (6561, 4)
    pitch = pixel_pitch_mm if pixel_pitch_mm is not None else meta.get("pixel_pitch_mm")
    if pixel_pitch_mm is None and pitch is not None and not (isinstance(pitch, (int, float)) and math.isfinite(pitch) and pitch > 0):
        raise BtfscanError(f"{root / SIDECAR}: field 'pixel_pitch_mm' must be a positive number, got {pitch!r}")
    prov = {"imported_from": str(root), "import_format": f"utia-{fmt}", "source_provenance": meta.get("provenance")}
    k = 81

    def load(i: int) -> NDArray[np.float32]:
        img = read(files[i])
        if img.shape != (h, w, 3):
            raise BtfscanError(f"{files[i]}: image is {img.shape[1]}×{img.shape[0]}, expected {w}×{h} like {files[0].name}")
        if fmt == "png":
            with np.errstate(over="ignore"):
                img = img / np.float32(exp)
        if not np.isfinite(img).all():
            what = f"divided by the exposure {exp:g}" if fmt == "png" else "in the file"
            raise BtfscanError(f"{files[i]}: {int((~np.isfinite(img)).sum())} values are not finite ({what}); "
                               "expected finite linear RGB (check the exposure or the file)")
        return cast_images(img, dtype, str(files[i]))

    with create_imageset(
        out_path,
        directions=dirs,
        height=h,
        width=w,
        kind="btf",
        sampling="utia81" if utia else "custom",
        dtype=dtype,
        pixel_pitch_mm=pitch,
        provenance=prov,
        overwrite=overwrite,
    ) as wr, ThreadPoolExecutor(max_workers=max(1, workers)) as pool, tqdm(
        total=n, unit="img", desc="import", disable=None if progress else True
    ) as bar:
        for s, e in _chunks(n, k):
            wr.write(s, np.stack(list(pool.map(load, range(s, e)))))
            bar.update(e - s)
    return wr.path

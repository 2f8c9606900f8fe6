"""Reading and writing renderings: linear EXR (OpenEXR) and sRGB PNG with exposure."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan._errors import BtfscanError
from btfscan.colour import srgb_encode


def _tmp(p: Path) -> Path:
    return p.with_name(f".{p.stem}.partial{os.getpid()}{p.suffix}")


def save_image(path: str | os.PathLike, image: ArrayLike, *, exposure: float = 1.0) -> Path:
    """Write a linear RGB image (H, W, 3): ``.exr`` as linear half float (× exposure), ``.png`` as 8-bit sRGB.

    Written to a temporary name and renamed into place.
    """
    p = Path(path)
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise BtfscanError(f"{p}: an image must be (H, W, 3), got {img.shape}")
    ext = p.suffix.lower()
    if ext not in (".png", ".exr"):
        raise BtfscanError(f"{p}: unknown image type {ext!r}; expected .png or .exr")
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(p)
    if ext == ".png":
        from PIL import Image

        enc = np.round(srgb_encode(img, exposure=exposure) * 255.0).astype(np.uint8)
        Image.fromarray(enc, "RGB").save(tmp, format="PNG")
    else:
        import OpenEXR

        data = np.ascontiguousarray(np.nan_to_num(img * np.float32(exposure)).astype(np.float16))
        hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(hdr, {"RGB": data}) as f:
            f.write(str(tmp))
    os.replace(tmp, p)
    return p


def read_image(path: str | os.PathLike) -> NDArray[np.float32]:
    """Read a linear RGB image (H, W, 3) float32: EXR (OpenEXR), Radiance HDR (OpenCV) or PNG (sRGB decoded)."""
    p = Path(path)
    if not p.exists():
        raise BtfscanError(f"{p}: no such image")
    ext = p.suffix.lower()
    try:
        if ext == ".exr":
            import OpenEXR

            with OpenEXR.File(str(p)) as f:
                ch = f.channels()
                if "RGB" in ch:
                    arr = np.asarray(ch["RGB"].pixels, dtype=np.float32)
                elif all(c in ch for c in "RGB"):
                    arr = np.stack([np.asarray(ch[c].pixels, dtype=np.float32) for c in "RGB"], -1)
                else:
                    raise BtfscanError(f"{p}: no R, G, B channels (has {', '.join(ch)})")
        elif ext == ".hdr":
            import cv2

            bgr = cv2.imread(str(p), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_COLOR)
            if bgr is None:
                raise BtfscanError(f"{p}: not a readable Radiance HDR file")
            arr = bgr[..., ::-1].astype(np.float32)
        elif ext == ".png":
            from PIL import Image

            from btfscan.colour import srgb_decode

            arr = srgb_decode(np.asarray(Image.open(p).convert("RGB"), dtype=np.float32) / 255.0)
        else:
            raise BtfscanError(f"{p}: unknown image type {ext!r}; expected .exr, .hdr or .png")
    except BtfscanError:
        raise
    except Exception as exc:
        raise BtfscanError(f"{p}: cannot read the image ({type(exc).__name__}: {exc})") from None
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise BtfscanError(f"{p}: expected an RGB image, got shape {arr.shape}")
    return np.ascontiguousarray(arr)

"""Per-image error kernels: sRGB encoding, MSE and a batched SSIM (paper §V).

The SSIM here is the one of :func:`skimage.metrics.structural_similarity` with
its defaults (7×7 uniform window, sample covariance, K1 = 0.01, K2 = 0.03,
``data_range=1``, ``channel_axis=-1``: the mean over channels of the mean SSIM
map cropped by the window radius). Because skimage crops exactly the border
strip its filter pads, the cropped map only uses whole windows inside the
image, so it can be computed with sliding box sums ("valid" windows) and no
boundary handling at all. The numba kernel below does that for a whole stack of
images in parallel, fused with the exposure, clipping, sRGB encoding and the
squared errors, so each image is read once.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan.colour import (  # noqa: F401  (srgb_decode/srgb_encode re-exported by btfscan.evaluate)
    SRGB_GAMMA,
    SRGB_LINEAR_BREAK,
    SRGB_OFFSET,
    SRGB_SCALE,
    SRGB_SLOPE,
    srgb_decode,
    srgb_encode,
)

#: skimage's default window for uniform weights.
SSIM_WIN = 7
SSIM_K1 = 0.01
SSIM_K2 = 0.03


@numba.njit(cache=True, inline="always")
def _srgb1(v: float, exposure: float) -> float:
    x = v * exposure
    if x <= 0.0:  # NaN fails every test and stays NaN
        return 0.0
    if x >= 1.0:
        return 1.0
    # the curve of btfscan.colour, inlined for the fused kernel (its constants are compile-time globals)
    if x <= SRGB_LINEAR_BREAK:
        return SRGB_SLOPE * x
    return SRGB_SCALE * x ** (1.0 / SRGB_GAMMA) - SRGB_OFFSET


@numba.njit(cache=True)
def _ssim_channel(x: np.ndarray, y: np.ndarray, win: int) -> float:
    """Mean SSIM over all whole win×win windows of two 2-D float64 images."""
    h, w = x.shape
    oh = h - win + 1
    ow = w - win + 1
    # Column sums over `win` rows (sliding down the rows).
    cs = np.zeros((5, oh, w))
    for c in range(w):
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s3 = 0.0
        s4 = 0.0
        for r in range(win):
            a = x[r, c]
            b = y[r, c]
            s0 += a
            s1 += b
            s2 += a * a
            s3 += b * b
            s4 += a * b
        cs[0, 0, c] = s0
        cs[1, 0, c] = s1
        cs[2, 0, c] = s2
        cs[3, 0, c] = s3
        cs[4, 0, c] = s4
        for r in range(1, oh):
            a0 = x[r - 1, c]
            b0 = y[r - 1, c]
            a1 = x[r + win - 1, c]
            b1 = y[r + win - 1, c]
            s0 += a1 - a0
            s1 += b1 - b0
            s2 += a1 * a1 - a0 * a0
            s3 += b1 * b1 - b0 * b0
            s4 += a1 * b1 - a0 * b0
            cs[0, r, c] = s0
            cs[1, r, c] = s1
            cs[2, r, c] = s2
            cs[3, r, c] = s3
            cs[4, r, c] = s4
    npx = float(win * win)
    cov_norm = npx / (npx - 1.0)
    c1 = SSIM_K1 * SSIM_K1
    c2 = SSIM_K2 * SSIM_K2
    total = 0.0
    acc = np.zeros(5)
    for r in range(oh):
        for k in range(5):
            t = 0.0
            for c in range(win):
                t += cs[k, r, c]
            acc[k] = t
        for c in range(ow):
            if c > 0:
                for k in range(5):
                    acc[k] += cs[k, r, c + win - 1] - cs[k, r, c - 1]
            ux = acc[0] / npx
            uy = acc[1] / npx
            vx = cov_norm * (acc[2] / npx - ux * ux)
            vy = cov_norm * (acc[3] / npx - uy * uy)
            vxy = cov_norm * (acc[4] / npx - ux * uy)
            total += ((2.0 * ux * uy + c1) * (2.0 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
    return total / (oh * ow)


@numba.njit(cache=True, parallel=True)
def _image_errors(ref: np.ndarray, test: np.ndarray, exposure: float, win: int, want_ssim: bool):
    """float32 inputs: the sRGB encoding is computed."""
    n, h, w, nc = ref.shape
    mse_srgb = np.zeros(n)
    mse_lin = np.zeros(n)
    ssim = np.full(n, np.nan)
    for i in numba.prange(n):
        x = np.empty((h, w))
        y = np.empty((h, w))
        e_s = 0.0
        e_l = 0.0
        s_acc = 0.0
        for ch in range(nc):
            for r in range(h):
                for c in range(w):
                    a = np.float64(ref[i, r, c, ch])
                    b = np.float64(test[i, r, c, ch])
                    d = a - b
                    e_l += d * d
                    xa = _srgb1(a, exposure)
                    yb = _srgb1(b, exposure)
                    x[r, c] = xa
                    y[r, c] = yb
                    d = xa - yb
                    e_s += d * d
            if want_ssim:
                s_acc += _ssim_channel(x, y, win)
        m = float(h * w * nc)
        mse_srgb[i] = e_s / m
        mse_lin[i] = e_l / m
        if want_ssim:
            ssim[i] = s_acc / nc
    return mse_srgb, mse_lin, ssim


@numba.njit(cache=True, parallel=True)
def _image_errors_lut(ref: np.ndarray, test: np.ndarray, lin: np.ndarray, enc: np.ndarray, win: int, want_ssim: bool):
    """float16 inputs as their uint16 bit patterns: linear and sRGB values by table look-up (exact)."""
    n, h, w, nc = ref.shape
    mse_srgb = np.zeros(n)
    mse_lin = np.zeros(n)
    ssim = np.full(n, np.nan)
    for i in numba.prange(n):
        x = np.empty((h, w))
        y = np.empty((h, w))
        e_s = 0.0
        e_l = 0.0
        s_acc = 0.0
        for ch in range(nc):
            for r in range(h):
                for c in range(w):
                    ua = ref[i, r, c, ch]
                    ub = test[i, r, c, ch]
                    d = lin[ua] - lin[ub]
                    e_l += d * d
                    xa = enc[ua]
                    yb = enc[ub]
                    x[r, c] = xa
                    y[r, c] = yb
                    d = xa - yb
                    e_s += d * d
            if want_ssim:
                s_acc += _ssim_channel(x, y, win)
        m = float(h * w * nc)
        mse_srgb[i] = e_s / m
        mse_lin[i] = e_l / m
        if want_ssim:
            ssim[i] = s_acc / nc
    return mse_srgb, mse_lin, ssim


_HALF_LIN = np.arange(65536, dtype=np.uint16).view(np.float16).astype(np.float64)
_LUT_CACHE: dict[float, np.ndarray] = {}


def _half_lut(exposure: float) -> np.ndarray:
    """sRGB(clip(v × exposure)) for every float16 bit pattern, computed as the kernel does (float64)."""
    lut = _LUT_CACHE.get(exposure)
    if lut is None:
        with np.errstate(over="ignore", invalid="ignore"):
            v = np.where(np.isnan(_HALF_LIN), 0.0, _HALF_LIN)
            lut = srgb_encode(v, exposure=exposure, dtype=np.float64)
            lut[v * exposure >= 1.0] = 1.0  # as the float32 kernel
        lut[np.isnan(_HALF_LIN)] = np.nan
        if len(_LUT_CACHE) > 8:
            _LUT_CACHE.clear()
        _LUT_CACHE[exposure] = lut
    return lut


def ssim_window(height: int, width: int) -> int:
    """The SSIM window: skimage's 7, or the largest odd size that fits a smaller image."""
    win = min(SSIM_WIN, height, width)
    if win % 2 == 0:
        win -= 1
    return max(win, 1)


def image_errors(
    reference: ArrayLike, test: ArrayLike, *, exposure: float = 1.0, ssim: bool = True
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per-image errors of two stacks (N, H, W, 3) of linear values.

    float16 stacks are encoded by an exact table look-up over the 65536 half-float values,
    anything else is converted to float32 and encoded directly.

    Returns ``(mse_srgb, mse_linear, ssim)``, each float64 (N,):
    ``mse_srgb`` and ``ssim`` on sRGB-encoded ``clip(value × exposure, 0, 1)``,
    ``mse_linear`` on the raw linear values. SSIM equals
    ``skimage.metrics.structural_similarity(x, y, channel_axis=-1, data_range=1)``
    on the encoded images (NaN when ``ssim=False``, and for images narrower than 3 pixels, where no
    window with a sample variance fits).

    >>> a = np.full((2, 8, 8, 3), 0.5, np.float32)
    >>> m_s, m_l, s = image_errors(a, a)
    >>> m_s.tolist(), m_l.tolist(), s.tolist()
    ([0.0, 0.0], [0.0, 0.0], [1.0, 1.0])
    """
    a = np.asarray(reference)
    b = np.asarray(test)
    if a.shape != b.shape or a.ndim != 4:
        raise ValueError(f"image stacks must be equal (N, H, W, C), got {a.shape} and {b.shape}")
    win = ssim_window(a.shape[1], a.shape[2])
    ssim = bool(ssim) and win >= 3  # a 1-pixel window has no sample variance
    if a.dtype == np.float16 and b.dtype == np.float16:
        ua = np.ascontiguousarray(a).view(np.uint16)
        ub = np.ascontiguousarray(b).view(np.uint16)
        return _image_errors_lut(ua, ub, _HALF_LIN, _half_lut(float(exposure)), win, bool(ssim))
    a = np.ascontiguousarray(a, dtype=np.float32)
    b = np.ascontiguousarray(b, dtype=np.float32)
    return _image_errors(a, b, float(exposure), win, bool(ssim))


#: Per-image PSNR is capped here (an MSE below 1e-10, i.e. indistinguishable images).
PSNR_CAP_DB = 100.0


def psnr_from_mse(mse: ArrayLike, *, peak: float = 1.0) -> NDArray[np.float64] | float:
    """PSNR in dB, ``10 log10(peak² / mse)``, capped at :data:`PSNR_CAP_DB` (identical images).

    >>> float(psnr_from_mse(0.01)), float(psnr_from_mse(0.0))
    (20.0, 100.0)
    """
    m = np.asarray(mse, dtype=np.float64)
    floor = peak * peak * 10.0 ** (-PSNR_CAP_DB / 10.0)
    out = 10.0 * np.log10(peak * peak / np.maximum(m, floor))
    return float(out) if out.ndim == 0 else out

"""Stages 5–7: azimuth resampling, exposure / light non-uniformity compensation (paper Eq. 1–2)
and colour calibration (paper §IV-C; docs/processing.md).

Compensation: the black material's intensity C_i(p, j) is read at points p of the black ring
beyond the white border (away from the dot and the chart), divided by its known value
B(ξ_i(p), j) (UTIA BRDF, in the value convention of ``docs/conventions.md``), and the ratio — exposure × irradiance — is fitted by
a low-order polynomial surface per channel and evaluated in the sample area ("interpolated
linearly", degree 1 = bilinear). K_i(x, y) = (1/3) Σ_j 1 / S_ij(x, y), which is the paper's
K_i = (1/3) Σ_j B(ξ(i), j) / C_i(x, y, j) when B is taken at the frame's central directions;
I_C = I_G · K (Eq. 2).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan._errors import BtfscanError
from btfscan.colour import srgb_decode
from btfscan.geometry import circular_difference


# --------------------------------------------------------------------------------------------
# camera response


def linearize(img: NDArray, response: str = "srgb", *, scale: float = 1.0) -> NDArray[np.float32]:
    """8-bit video values to linear float32 by the rig's assumed tone curve, times ``scale``
    (one table look-up: the same float32 values as ``linearize(img) * scale``).

    >>> float(linearize(np.array([255], np.uint8))[0]), round(float(linearize(np.array([128], np.uint8))[0]), 4)
    (1.0, 0.2159)
    >>> a = np.arange(256, dtype=np.uint8)
    >>> bool(np.array_equal(linearize(a, scale=255.0), linearize(a) * 255.0))
    True
    """
    lut = _lut(response)
    if scale != 1.0:
        key = f"{response}*{float(scale)!r}"
        if key not in _LUTS:
            _LUTS[key] = lut * np.float32(scale)
        lut = _LUTS[key]
    a = np.ascontiguousarray(np.asarray(img, dtype=np.uint8))
    if a.ndim in (2, 3) and a.size and (a.ndim == 2 or a.shape[-1] <= 4):
        return cv2.LUT(a, lut)  # multithreaded table look-up, float32 out
    return lut[a]


_LUTS: dict[str, NDArray] = {}


def _lut(response: str) -> NDArray[np.float32]:
    if response not in _LUTS:
        s = np.arange(256, dtype=np.float64) / 255.0
        if response == "srgb":
            v = srgb_decode(s, dtype=np.float64)
        elif response == "gamma2.2":
            v = s**2.2
        elif response == "linear":
            v = s
        else:
            raise BtfscanError(f"camera.response: unknown tone curve {response!r} (expected srgb, gamma2.2, linear)")
        _LUTS[response] = v.astype(np.float32)
    return _LUTS[response]


# --------------------------------------------------------------------------------------------
# black reference points


def black_ring_points(
    inner_mm: float,
    outer_mm: float,
    *,
    exclude: list[tuple[float, float, float, float]] = (),
    margin_mm: float = 1.0,
    step_mm: float = 1.5,
) -> NDArray[np.float64]:
    """(P, 2) board points on the black ring inner < max(|x|,|y|) < outer, keeping ``margin_mm``
    from its edges and outside every (x0, y0, x1, y1) box in ``exclude``."""
    g = np.arange(-outer_mm + margin_mm, outer_mm - margin_mm + 1e-9, step_mm)
    x, y = np.meshgrid(g, g)
    x, y = x.ravel(), y.ravel()
    cheb = np.maximum(np.abs(x), np.abs(y))
    ok = (cheb > inner_mm + margin_mm) & (cheb < outer_mm - margin_mm)
    for x0, y0, x1, y1 in exclude:
        ok &= ~((x > x0 - margin_mm) & (x < x1 + margin_mm) & (y > y0 - margin_mm) & (y < y1 + margin_mm))
    return np.column_stack([x[ok], y[ok]])


def led_irradiance(points: NDArray, light_pos: NDArray, *, beam_deg: float | None) -> NDArray[np.float64]:
    """Relative irradiance (1 at the board origin) of an LED at ``light_pos`` aimed at the origin,
    at points (..., 3): inverse square × a Gaussian beam whose full width at half maximum is
    ``beam_deg`` (None: no beam profile)."""
    L = np.asarray(light_pos, np.float64)
    d = np.asarray(points, np.float64) - L
    r2 = np.sum(d * d, axis=-1)
    e = float(L @ L) / r2
    if beam_deg:
        axis = -L / np.linalg.norm(L)
        psi = np.degrees(np.arccos(np.clip(np.sum(d * axis, axis=-1) / np.sqrt(r2), -1, 1)))
        e = e * np.exp(-np.log(2) * (psi / (beam_deg / 2)) ** 2)
    return e


def _design(x: NDArray, y: NDArray, degree: int, scale: float) -> NDArray:
    x, y = np.asarray(x) / scale, np.asarray(y) / scale
    cols = [np.ones_like(x), x, y]
    if degree >= 1:
        cols.append(x * y)
    if degree >= 2:
        cols += [x * x, y * y]
    return np.stack(cols, axis=-1)


def fit_surface(points_mm: NDArray, values: NDArray, *, degree: int = 1, scale: float = 30.0) -> NDArray:
    """Least-squares surface per channel: coefficients (k, C) for values (P, C) at points (P, 2).

    degree 0: plane a + bx + cy; 1: bilinear (+xy); 2: + x², y²."""
    A = _design(points_mm[:, 0], points_mm[:, 1], degree, scale)
    coef, *_ = np.linalg.lstsq(A, np.asarray(values, np.float64), rcond=None)
    return coef


def eval_surface(coef: NDArray, x: NDArray, y: NDArray, *, degree: int = 1, scale: float = 30.0) -> NDArray:
    return _design(x, y, degree, scale) @ coef


def compensation_factor(
    black_points_mm: NDArray,
    black_values: NDArray,
    black_reference: NDArray,
    x_mm: NDArray,
    y_mm: NDArray,
    *,
    degree: int = 1,
    label: str = "frame",
    model_black: NDArray | None = None,
    model_target: NDArray | None = None,
) -> NDArray[np.float32]:
    """K(x, y) of paper Eq. 1 on the texel grid (x_mm, y_mm).

    ``black_values`` (P, 3) are the linear camera values C at the black points,
    ``black_reference`` (P, 3) or (3,) the black material's known values B there.
    ``model_black`` (P,) and ``model_target`` (shape of x_mm) optionally give a model of the
    relative irradiance (e.g. the LED's beam and distance, :func:`led_irradiance`): the
    surface is then fitted to the ratio divided by the model, and multiplied back, so the
    interpolation only has to carry what the model misses (exposure, small errors).
    """
    C = np.asarray(black_values, np.float64)
    B = np.broadcast_to(np.asarray(black_reference, np.float64), C.shape)
    if np.median(C) <= 1e-4:
        raise BtfscanError(f"{label}: the black reference is not visible (too dark) — frame underexposed?")
    ratio = C / np.maximum(B, 1e-9)  # exposure × irradiance per channel
    if model_black is not None:
        ratio = ratio / np.asarray(model_black, np.float64)[:, None]
    coef = fit_surface(black_points_mm, ratio, degree=degree)
    S = eval_surface(coef, np.asarray(x_mm), np.asarray(y_mm), degree=degree)
    if model_target is not None:
        S = S * np.asarray(model_target, np.float64)[..., None]
    S = np.maximum(S, 1e-6)
    return (np.mean(1.0 / S, axis=-1)).astype(np.float32)


# --------------------------------------------------------------------------------------------
# azimuth resampling


def resample_azimuth(
    images: NDArray,
    phi: ArrayLike,
    targets: ArrayLike,
    *,
    max_gap_deg: float = 20.0,
) -> tuple[NDArray[np.float32], NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """Resample images at measured azimuths ``phi`` (n,) onto ``targets`` (m,) by linear
    interpolation on the circle between the two nearest bracketing measurements.

    Returns (resampled (m, ...), lower index, upper index, weight of the upper) so callers can
    apply the same interpolation to other per-frame data.

    >>> imgs = np.arange(4, dtype=np.float32)[:, None] * np.ones((4, 2), np.float32)
    >>> out, *_ = resample_azimuth(imgs, [0, 90, 180, 270], [45, 315], max_gap_deg=90)
    >>> out[:, 0].tolist()
    [0.5, 1.5]
    """
    phi = np.mod(np.asarray(phi, np.float64), 360.0)
    t = np.mod(np.asarray(targets, np.float64), 360.0)
    d = circular_difference(t[:, None], phi[None, :])  # target − measured
    lo_d = np.where(d >= 0, d, np.inf)
    hi_d = np.where(d <= 0, -d, np.inf)
    lo = np.argmin(lo_d, axis=1)
    hi = np.argmin(hi_d, axis=1)
    a = lo_d[np.arange(len(t)), lo]
    b = hi_d[np.arange(len(t)), hi]
    if np.any(~np.isfinite(a + b)) or np.any(a + b > max_gap_deg):
        bad = int(np.argmax(np.where(np.isfinite(a + b), a + b, np.inf)))
        raise BtfscanError(f"azimuth resampling: no measured frames within {max_gap_deg}° around {t[bad]:g}°")
    w = np.where(a + b > 0, a / np.where(a + b > 0, a + b, 1), 0.0)
    imgs = np.asarray(images, np.float32)
    shape = (-1,) + (1,) * (imgs.ndim - 1)
    out = (1 - w).reshape(shape).astype(np.float32) * imgs[lo] + w.reshape(shape).astype(np.float32) * imgs[hi]
    return out.astype(np.float32), lo, hi, w


# --------------------------------------------------------------------------------------------
# flat fields: the light and view directions vary across the sample


def block_log_means(img: NDArray, blocks: int) -> NDArray[np.float64]:
    """log of the mean of each of ``blocks``² equal areas of the (H, W, C) image: (blocks², C).

    The floor added before the log (10⁻³ of the image's mean) keeps dark blocks from dominating
    a fit in the log domain.
    """
    a = np.asarray(img, np.float32)
    m = cv2.resize(a, (blocks, blocks), interpolation=cv2.INTER_AREA).reshape(blocks * blocks, -1)
    floor = 1e-3 * max(float(a.mean()), 1e-9)
    return np.log(np.maximum(m.astype(np.float64), 0.0) + floor)


def fit_flat_fields(
    block_logs: NDArray, points_mm: NDArray, *, degree: int = 2, scale: float = 10.0, static: bool = True
) -> NDArray[np.float64]:
    """Smooth log-brightness field of each image relative to its value at the crop centre.

    ``block_logs`` (N, P, C) are :func:`block_log_means` of N images of one sample, taken at
    block centres ``points_mm`` (P, 2) (origin at the crop centre, whose directions label the
    image). A BTF image shows the texture under one light and one view direction, so apart from
    the texture's own pattern it has no large-scale trend; on the rig it does, because every
    texel sees the LED and the camera from its own directions (up to 3.4° from the centre's
    with 250-mm arms), which brightens one side of a glossy sample. The trend is fitted per
    image and channel as a low-order surface (``degree`` as :func:`fit_surface`) to the block
    logs, less (``static``) their mean over the N images: the texture's fixed large-scale
    pattern, which belongs to the sample and is kept. Returns coefficients (N, k, C) with the
    constant term 0, so that :func:`flat_field` is 1 at the centre.

    >>> xy = np.stack(np.meshgrid(np.linspace(-9, 9, 7), np.linspace(-9, 9, 7)), -1).reshape(-1, 2)
    >>> pattern = np.sin(xy[:, :1])                       # the texture's own, in every image
    >>> logs = np.stack([pattern + 0.01 * k * xy[:, :1] + 0.2 * k for k in range(3)])
    >>> c = fit_flat_fields(logs, xy, degree=0)
    >>> (np.round(c[:, 1:, 0], 3) + 0.0).tolist()    # slope 0.01·(k − 1) per mm × scale 10 mm
    [[-0.1, 0.0], [0.0, 0.0], [0.1, 0.0]]
    """
    L = np.asarray(block_logs, np.float64)
    if L.ndim != 3 or L.shape[1] != len(points_mm):
        raise BtfscanError(f"block_logs must be (images, {len(points_mm)} blocks, channels), got {L.shape}")
    if degree not in (0, 1, 2):
        raise BtfscanError(f"flat-field degree must be 0 (plane), 1 (bilinear) or 2 (quadratic), got {degree}")
    if static:
        L = L - L.mean(axis=0)
    A = _design(points_mm[:, 0], points_mm[:, 1], degree, scale)
    n, p, c = L.shape
    coef, *_ = np.linalg.lstsq(A, L.transpose(1, 0, 2).reshape(p, n * c), rcond=None)
    coef = coef.reshape(-1, n, c).transpose(1, 0, 2).copy()
    coef[:, 0] = 0.0  # the centre keeps its value
    return coef


def flat_field(
    coef: NDArray, x_mm: NDArray, y_mm: NDArray, *, degree: int = 2, scale: float = 10.0
) -> NDArray[np.float32]:
    """The factor (..., H, W, C) that removes the fitted trends (:func:`fit_flat_fields`) of
    coefficients (..., k, C): one image's, or a stack's from one design matrix."""
    c = np.asarray(coef, np.float64)
    log_trend = np.tensordot(c, _design(x_mm, y_mm, degree, scale), axes=([-2], [-1]))  # (..., C, *xy)
    return np.exp(-np.moveaxis(log_trend, c.ndim - 2, -1)).astype(np.float32)


# --------------------------------------------------------------------------------------------
# colour


def fit_colour_matrix(measured: NDArray, reference: NDArray, *, weights: NDArray | None = None) -> NDArray:
    """3×3 M minimising Σ w‖M·m − r‖² over rows m of ``measured`` (n, 3) and r of ``reference``.

    Apply as ``rgb @ M.T``.

    >>> M0 = np.array([[0.9, 0.1, 0], [0.05, 1.1, 0], [0, 0.2, 0.8]])
    >>> m = np.random.default_rng(1).random((24, 3))
    >>> np.allclose(fit_colour_matrix(m, m @ M0.T), M0)
    True
    """
    m = np.asarray(measured, np.float64)
    r = np.asarray(reference, np.float64)
    if weights is not None:
        sw = np.sqrt(np.asarray(weights, np.float64))[:, None]
        m, r = m * sw, r * sw
    X, *_ = np.linalg.lstsq(m, r, rcond=None)
    return X.T


#: a chart patch enters the colour fit only if it is readable (unclipped) in at least this share
#: of the grid frames
CHART_MIN_READABLE = 0.25


def chart_medians(readings: NDArray, *, min_readable: float = CHART_MIN_READABLE
                  ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Each patch's median reading over the frames, from per-frame readings (n_frames, n_patches, 3),
    NaN where a frame's patch was clipped; and which patches are readable in at least
    ``min_readable`` of the frames (the others' medians are NaN).

    A patch clipped in most frames is read only in the frames where it is just short of clipping,
    with its weak channels a few 8-bit codes above zero; a median of those few is biased, and
    whether a capture has two such frames or none moves the 3×3 colour matrix (paper §IV-D,
    the chart's colour correction) by more than all the other patches' noise.

    >>> r = np.full((8, 2, 3), 0.5); r[1:, 1] = np.nan   # the second patch readable in 1 of 8
    >>> med, ok = chart_medians(r)
    >>> ok.tolist(), bool(np.isnan(med[1]).all())
    ([True, False], True)
    """
    r = np.asarray(readings, np.float64)
    if r.ndim != 3 or r.shape[2] != 3:
        raise ValueError(f"chart readings must be (n_frames, n_patches, 3), got shape {r.shape}")
    readable = np.all(np.isfinite(r), axis=2)  # (n_frames, n_patches)
    ok = readable.any(axis=0) & (readable.mean(axis=0) >= min_readable)
    med = np.full(r.shape[1:], np.nan)
    med[ok] = np.nanmedian(r[:, ok], axis=0)
    return med, ok


def delta_e2000(rgb_a: NDArray, rgb_b: NDArray) -> NDArray[np.float64]:
    """CIEDE2000 between linear sRGB (D65) albedos, per row."""
    import colour

    cs = colour.RGB_COLOURSPACES["sRGB"]

    def lab(x):
        xyz = colour.RGB_to_XYZ(np.clip(np.asarray(x, np.float64), 0, None), cs, apply_cctf_decoding=False)
        return colour.XYZ_to_Lab(xyz, cs.whitepoint)

    return np.asarray(colour.delta_E(lab(rgb_a), lab(rgb_b), method="CIE 2000"), np.float64)

"""Periodic texture helpers for the material recipes (build time only).

Every helper works on one period sampled on an (Ny, Nx) grid, cell (j, i) at
(x, y) = (i·dx, j·dy), and returns fields that wrap around seamlessly.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree


def grid(shape: tuple[int, int], period: tuple[float, float]) -> tuple[NDArray, NDArray]:
    """Cell coordinates x, y (Ny, Nx) mm of one period (Px, Py)."""
    ny, nx = shape
    x = np.arange(nx) * (period[0] / nx)
    y = np.arange(ny) * (period[1] / ny)
    return np.meshgrid(x, y)


def noise(shape, period, corr_mm, rng: np.random.Generator) -> NDArray:
    """Periodic Gaussian noise, zero mean, unit std; corr_mm scalar or (cx, cy)."""
    ny, nx = shape
    cx, cy = (corr_mm, corr_mm) if np.isscalar(corr_mm) else corr_mm
    w = rng.standard_normal((ny, nx))
    f = ndimage.gaussian_filter(w, (cy / (period[1] / ny), cx / (period[0] / nx)), mode="wrap")
    f -= f.mean()
    return f / (f.std() + 1e-12)


def smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def wrap_delta(d, p):
    """Offsets folded into (−p/2, p/2]."""
    return d - p * np.round(d / p)


def worley(shape, period, n_points, rng) -> tuple[NDArray, NDArray, NDArray]:
    """Periodic Worley (cellular) distances F1, F2 (mm) and the nearest point's index."""
    x, y = grid(shape, period)
    pts = rng.random((n_points, 2)) * np.array(period)
    tree = cKDTree(pts, boxsize=period)
    d, idx = tree.query(np.column_stack([x.ravel(), y.ravel()]), k=2)
    return d[:, 0].reshape(shape), d[:, 1].reshape(shape), idx[:, 0].reshape(shape)


@lru_cache(maxsize=4)
def _skimage_periodic(name: str) -> NDArray:
    import skimage.data

    u = getattr(skimage.data, name)().astype(np.float64) / 255.0
    return periodic_component(u)


def periodic_component(u: NDArray) -> NDArray:
    """Moisan's periodic + smooth decomposition: the periodic part of an image
    (seamless when tiled, same details)."""
    M, N = u.shape
    v = np.zeros_like(u)
    v[0, :] += u[-1, :] - u[0, :]
    v[-1, :] += u[0, :] - u[-1, :]
    v[:, 0] += u[:, -1] - u[:, 0]
    v[:, -1] += u[:, 0] - u[:, -1]
    q = np.arange(M)[:, None]
    r = np.arange(N)[None, :]
    den = 2 * np.cos(2 * np.pi * q / M) + 2 * np.cos(2 * np.pi * r / N) - 4
    den[0, 0] = 1.0
    s_hat = np.fft.fft2(v) / den
    s_hat[0, 0] = 0.0
    return u - np.real(np.fft.ifft2(s_hat))


def photo(name: str, shape, rng, *, crop: float = 0.5) -> NDArray:
    """A seamless (periodic) crop-free rendition of scikit-image's ``name``
    photograph (brick, grass, gravel) resampled to ``shape``, zero mean and unit
    std; the seed picks a cyclic shift."""
    p = _skimage_periodic(name)
    p = np.roll(p, (int(rng.integers(p.shape[0])), int(rng.integers(p.shape[1]))), axis=(0, 1))
    ny, nx = shape
    zy, zx = ny / p.shape[0], nx / p.shape[1]
    if zy < 1:
        p = ndimage.gaussian_filter(p, (0.5 / zy, 0.5 / zx), mode="wrap")
    out = ndimage.zoom(p, (zy, zx), order=1, mode="grid-wrap", grid_mode=True)[:ny, :nx]
    out -= out.mean()
    return out / (out.std() + 1e-12)


def fibres(shape, period, n, rng, *, length=(0.8, 2.5), radius=(0.03, 0.05), layers=0.25, angle_sd=None,
           angle_mean=0.0) -> tuple[NDArray, NDArray, NDArray]:
    """A periodic felt of straight round fibres stacked at random depths.

    Returns height (mm, max over fibres of base + round profile; 0 where none),
    the top fibre's azimuth ψ (radians) and its index (−1 where none)."""
    x, y = grid(shape, period)
    px, py = period
    h = np.full(shape, -np.inf)
    psi = np.zeros(shape)
    top = np.full(shape, -1)
    ang = rng.uniform(0, np.pi, n) if angle_sd is None else angle_mean + angle_sd * rng.standard_normal(n)
    cx, cy = rng.random(n) * px, rng.random(n) * py
    ln = rng.uniform(*length, n)
    rad = rng.uniform(*radius, n)
    base = rng.random(n) * layers
    for k in range(n):
        dxk = wrap_delta(x - cx[k], px)
        dyk = wrap_delta(y - cy[k], py)
        ca, sa = np.cos(ang[k]), np.sin(ang[k])
        along = dxk * ca + dyk * sa
        across = -dxk * sa + dyk * ca
        taper = np.clip(1 - (2 * np.abs(along) / ln[k]) ** 8, 0, 1)
        prof2 = rad[k] ** 2 - across**2
        inside = (prof2 > 0) & (taper > 0)
        val = np.where(inside, base[k] + np.sqrt(np.maximum(prof2, 0)) * taper, -np.inf)
        better = val > h
        h = np.where(better, val, h)
        psi = np.where(better, ang[k], psi)
        top = np.where(better, k, top)
    h = np.where(np.isfinite(h), h, 0.0)
    return h, psi, top

"""The UTIA BRDF database binary (docs/capture-format.md): the black reference material B of paper Eq. (1).

Layout: raw little-endian float64, no header, 3 colour planes (R, G, B) × 6 light elevations
θi ∈ {0, 15, …, 75} × 48 light azimuths φi ∈ {0, 7.5, …, 352.5} × 6 view elevations × 48 view
azimuths, C order ``[plane][θi][φi][θv][φv]`` (1 990 656 bytes). Values are BRDF values in 1/sr.
In the value convention of ``docs/conventions.md`` (a white Lambertian reads cos θi) a material with BRDF f reads
π·f·cos θi: :meth:`UtiaBrdf.image_value` gives that.

The evaluator is multilinear in (θi, φi, θv, φv), with azimuth wrap-around and θ clamped to
[0, 75°].

>>> import numpy as np
>>> b = UtiaBrdf.from_function(lambda ti, pi, tv, pv: np.full(ti.shape + (3,), 0.1))
>>> float(b.evaluate(10.0, 3.0, 80.0, 359.0)[0])
0.1
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan._errors import BtfscanError

N_THETA = 6
N_PHI = 48
THETA_STEP = 15.0
PHI_STEP = 7.5
THETAS_DEG = np.arange(N_THETA) * THETA_STEP
PHIS_DEG = np.arange(N_PHI) * PHI_STEP
SHAPE = (3, N_THETA, N_PHI, N_THETA, N_PHI)
N_BYTES = int(np.prod(SHAPE)) * 8


class UtiaBrdf:
    """A tabulated BRDF on the UTIA grid; ``table`` has shape (3, 6, 48, 6, 48), float64, 1/sr."""

    def __init__(self, table: ArrayLike):
        t = np.asarray(table, dtype=np.float64)
        if t.shape != SHAPE:
            raise BtfscanError(f"UTIA BRDF table: expected shape {SHAPE}, got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise BtfscanError("UTIA BRDF table: contains non-finite values")
        self.table = t
        # (θi·φi·θv·φv, 3) copy with channels last for fast gathers
        self._t = np.ascontiguousarray(np.moveaxis(t, 0, -1)).reshape(-1, 3)

    @classmethod
    def from_function(cls, f: Callable[..., NDArray], ) -> "UtiaBrdf":
        """Tabulate ``f(θi, φi, θv, φv)`` (degree arrays, broadcast) -> (..., 3) BRDF values."""
        ti, pi, tv, pv = np.meshgrid(THETAS_DEG, PHIS_DEG, THETAS_DEG, PHIS_DEG, indexing="ij")
        vals = np.asarray(f(ti, pi, tv, pv), dtype=np.float64)
        return cls(np.moveaxis(vals, -1, 0))

    def evaluate(self, theta_i: ArrayLike, phi_i: ArrayLike, theta_v: ArrayLike, phi_v: ArrayLike) -> NDArray[np.float64]:
        """BRDF (1/sr), shape broadcast(inputs) + (3,), multilinear with azimuth wrap, θ clamped to 75°."""
        ti, pi, tv, pv = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (theta_i, phi_i, theta_v, phi_v)))
        shape = ti.shape

        def theta_idx(t):
            x = np.clip(t.ravel(), 0.0, THETAS_DEG[-1]) / THETA_STEP
            i0 = np.minimum(np.floor(x).astype(np.int64), N_THETA - 2)
            return i0, x - i0

        def phi_idx(p):
            x = np.mod(p.ravel(), 360.0) / PHI_STEP
            i0 = np.floor(x).astype(np.int64)
            f = x - i0
            i0 = np.mod(i0, N_PHI)
            return i0, f

        a0, fa = theta_idx(ti)
        b0, fb = phi_idx(pi)
        c0, fc = theta_idx(tv)
        d0, fd = phi_idx(pv)
        if a0.size >= 64:  # the same sums, one pass over the points (compiled, without the GIL)
            out = np.empty((a0.size, 3))
            _multilinear_kernel()(self._t, a0, fa, b0, fb, c0, fc, d0, fd, out)
            return out.reshape(shape + (3,))
        out = np.zeros((a0.size, 3))
        for da in (0, 1):
            wa = fa if da else 1 - fa
            ia = (a0 + da) * N_PHI
            for db in (0, 1):
                wab = wa * (fb if db else 1 - fb)
                iab = (ia + np.mod(b0 + db, N_PHI)) * N_THETA
                for dc in (0, 1):
                    wabc = wab * (fc if dc else 1 - fc)
                    iabc = (iab + c0 + dc) * N_PHI
                    for dd in (0, 1):
                        w = wabc * (fd if dd else 1 - fd)
                        out += w[:, None] * self._t[iabc + np.mod(d0 + dd, N_PHI)]
        return out.reshape(shape + (3,))

    __call__ = evaluate

    def image_value(self, theta_i: ArrayLike, phi_i: ArrayLike, theta_v: ArrayLike, phi_v: ArrayLike) -> NDArray[np.float64]:
        """What the material reads in the value convention of ``docs/conventions.md``: π·f·cos θi (unit irradiance at normal incidence)."""
        f = self.evaluate(theta_i, phi_i, theta_v, phi_v)
        return np.pi * f * np.cos(np.radians(np.asarray(theta_i, dtype=np.float64)))[..., None]


@functools.cache
def _multilinear_kernel():
    """The compiled gather of :meth:`UtiaBrdf.evaluate`: for each point, the 16 corners' values
    weighted and summed in the order the array version sums them (the same float64 results)."""
    import numba

    @numba.njit(cache=True, nogil=True)
    def kernel(t, a0, fa, b0, fb, c0, fc, d0, fd, out):  # pragma: no cover - compiled
        for k in range(a0.size):
            o0 = o1 = o2 = 0.0
            for da in range(2):
                wa = fa[k] if da else 1.0 - fa[k]
                ia = (a0[k] + da) * N_PHI
                for db in range(2):
                    wab = wa * (fb[k] if db else 1.0 - fb[k])
                    iab = (ia + (b0[k] + db) % N_PHI) * N_THETA
                    for dc in range(2):
                        wabc = wab * (fc[k] if dc else 1.0 - fc[k])
                        iabc = (iab + c0[k] + dc) * N_PHI
                        for dd in range(2):
                            w = wabc * (fd[k] if dd else 1.0 - fd[k])
                            j = iabc + (d0[k] + dd) % N_PHI
                            o0 += w * t[j, 0]
                            o1 += w * t[j, 1]
                            o2 += w * t[j, 2]
            out[k, 0], out[k, 1], out[k, 2] = o0, o1, o2

    return kernel


def write_utia_brdf(brdf: UtiaBrdf | ArrayLike, path: str | os.PathLike) -> Path:
    """Write the raw float64 binary (via a temporary name); returns the path."""
    table = brdf.table if isinstance(brdf, UtiaBrdf) else UtiaBrdf(brdf).table
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    table.astype("<f8").tofile(tmp)
    os.replace(tmp, path)
    return path


def read_utia_brdf(path: str | os.PathLike) -> UtiaBrdf:
    """Read a UTIA BRDF binary; BtfscanError if it is missing or has the wrong size."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise BtfscanError(f"{path}: UTIA BRDF file not found") from None
    if size != N_BYTES:
        raise BtfscanError(f"{path}: expected a UTIA BRDF binary of {N_BYTES} bytes "
                           f"(3×6×48×6×48 float64), got {size} bytes")
    if not path.is_file():
        raise BtfscanError(f"{path}: expected a UTIA BRDF binary, got a folder")
    table = np.fromfile(path, dtype="<f8").reshape(SHAPE)
    bad = ~(np.isfinite(table) & (table >= 0))
    if bad.any():
        c, ti, pi, tv, pv = (int(x[0]) for x in np.nonzero(bad))
        raise BtfscanError(f"{path}: {int(bad.sum())} values are negative, NaN or infinite (first: channel {c}, "
                           f"θi index {ti}, φi index {pi}, θv index {tv}, φv index {pv}); expected a BRDF ≥ 0")
    return UtiaBrdf(table)


def black_reference_brdf(*, albedo: tuple[float, float, float] = (0.035, 0.036, 0.040),
                         gloss: float = 0.025, exponent: float = 6.0) -> UtiaBrdf:
    """The black reference material used by ``btfscan simulate``: a dark diffuse base plus a broad,
    weak Blinn–Phong sheen (broad enough for the 15°/7.5° table to represent it)."""
    from btfscan.geometry import angles_to_vectors

    rho = np.asarray(albedo, dtype=np.float64)

    def f(ti, pi, tv, pv):
        wi = angles_to_vectors(ti, pi)
        wv = angles_to_vectors(tv, pv)
        h = wi + wv
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        spec = gloss * (exponent + 2) / (2 * np.pi) * np.clip(h[..., 2], 0, 1) ** exponent
        return rho / np.pi + spec[..., None] * np.ones(3)

    return UtiaBrdf.from_function(f)

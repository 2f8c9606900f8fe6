"""The reflectance model of the ``model`` reconstruction method.

The ``model`` method extends the sparse interpolation of paper §III with a per-texel fit.

A compact, physically based per-texel reflectance model: its parameters, their
bounds, the per-direction geometry and its evaluation. Values follow the value
convention of ``docs/conventions.md``: a texel reads what a linear camera records
under a directional light of unit irradiance at normal incidence, so every term
includes the cosine of the light with the (tilted) texel normal and a white
Lambertian texel reads cos θi.

Model (per texel, per channel c)::

    f_c(l, v) = kd_c · (l·n)                                   diffuse (Lambert)
              + ks_c · D(h) G(l, v) F(h·l) / (F0 · 4 (v·n))    anisotropic GGX lobe
              + kr_c · (l·n) / (1 + (1 − l·v) / w)²             retro-reflection

* ``n``: texel normal from the two slopes (sx, sy): n ∝ (sx, sy, 1); it tilts the
  diffuse term and the lobe alike (a normal map).
* D: anisotropic GGX (Trowbridge–Reitz) with roughnesses αx, αy along the tangents
  rotated by ψ about n; G: Smith height-correlated shadowing-masking, exact for
  GGX: G = 1 / (1 + Λ(l) + Λ(v)); F: Schlick, F = F0 + (1 − F0)(1 − h·l)^5,
  divided by F0 so that ks_c is the specular reflectance at normal incidence and
  F0 only sets how much the lobe brightens towards grazing angles.
* The retro-reflective term (width w) covers back-scattering (dusty, fibrous and
  retro-reflective samples) that a forward lobe cannot.

GGX rather than Ward: GGX's long tails match measured materials better than Ward's
Gaussian-like falloff, it has an exact Smith shadowing-masking term (Ward has
none, and its normalisation is off at grazing angles), and it stays finite and
smooth for rough lobes, which keeps the fit well conditioned.


Parameter vector (``PARAM_NAMES``, 16 per texel): 7 nonlinear (sx, sy, ψ [rad],
ln αx, ln αy, F0, ln w) and 9 linear (kd RGB, ks RGB, kr RGB). The fit is in
:mod:`btfscan.reconstruct._fit`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray

from btfscan.geometry import angles_to_vectors

#: Names of the 16 per-texel parameters, in order.
PARAM_NAMES: tuple[str, ...] = (
    "slope_x", "slope_y", "psi", "log_alpha_x", "log_alpha_y", "f0", "log_retro_width",
    "kd_r", "kd_g", "kd_b", "ks_r", "ks_g", "ks_b", "kr_r", "kr_g", "kr_b",
)
N_NONLINEAR = 7
N_PARAMS = 16

#: Bounds of the nonlinear parameters (ψ is periodic and unbounded). Roughness ≥ 0.05: the
#: rig samples azimuth in 15° steps, a narrower lobe is not resolved and fitting one to a
#: glint extrapolates it as a spurious highlight (sandpaper01 at α = 180°: +2.5 dB).
LOWER = np.array([-0.8, -0.8, -1e9, math.log(0.05), math.log(0.05), 0.02, math.log(0.02)])
UPPER = np.array([0.8, 0.8, 1e9, math.log(1.0), math.log(1.0), 1.0, math.log(2.0)])

_INV_PI = 1.0 / math.pi


def direction_geometry(directions: ArrayLike) -> NDArray[np.float64]:
    """Per-direction constants (S, 11): l (3), v (3), h (3), l·v, (1 − h·l)^5.

    ``directions`` rows are (θi, φi, θv, φv) in degrees (``docs/conventions.md``).
    """
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 4)
    l = angles_to_vectors(d[:, 0], d[:, 1])
    v = angles_to_vectors(d[:, 2], d[:, 3])
    h = l + v
    hn = np.linalg.norm(h, axis=1, keepdims=True)
    h = np.where(hn > 1e-12, h / np.maximum(hn, 1e-12), np.array([0.0, 0.0, 1.0]))
    lv = np.sum(l * v, axis=1)
    hl = np.clip(np.sum(h * l, axis=1), 0.0, 1.0)
    return np.ascontiguousarray(np.column_stack([l, v, h, lv, (1.0 - hl) ** 5]))


# --------------------------------------------------------------------------- numba kernels
# The kernels of the fit, the evaluation and the bound use error_model="numpy": a division by zero
# gives ±inf/NaN (the operands are kept away from zero where it matters) instead of a check that
# raises ZeroDivisionError at every division, which kept the loops from vectorising.


@nb.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _normal_tangent(th):
    """n = p/|p| with p = (sx, sy, 1), 1/|p|, the tangent t = a/|a| with a = e_x − nx·n, and 1/|a|
    (nz ≥ 0.78, so e_x is never along n)."""
    sx = th[0]
    sy = th[1]
    inv = 1.0 / math.sqrt(1.0 + sx * sx + sy * sy)
    nx = sx * inv
    ny = sy * inv
    nz = inv
    ax = 1.0 - nx * nx
    ay = -nx * ny
    az = -nx * nz
    tn = 1.0 / math.sqrt(ax * ax + ay * ay + az * az)
    return nx, ny, nz, inv, ax * tn, ay * tn, az * tn, tn


@nb.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _frame(th):
    """Normal n and rotated tangents u, w (each 3 floats) of nonlinear parameters ``th``."""
    nx, ny, nz, _, tx, ty, tz, _ = _normal_tangent(th)
    # b = n × t
    bx = ny * tz - nz * ty
    by = nz * tx - nx * tz
    bz = nx * ty - ny * tx
    c = math.cos(th[2])
    s = math.sin(th[2])
    return (nx, ny, nz, c * tx + s * bx, c * ty + s * by, c * tz + s * bz,
            -s * tx + c * bx, -s * ty + c * by, -s * tz + c * bz)


@nb.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _frame_slope(th, e):
    """Derivatives of the frame of :func:`_frame` with respect to the slope ``e`` (0: sx, 1: sy):
    dn, du, dw (9 floats). n = p/|p| with p = (sx, sy, 1); t = a/|a| with a = e_x − nx·n; b = n × t;
    u, w = t, b turned by ψ about n."""
    nx, ny, nz, inv, tx, ty, tz, tn = _normal_tangent(th)
    # dn = (e_slope − n_slope · n) / |p|
    ex = 1.0 if e == 0 else 0.0
    ey = 1.0 - ex
    ne = nx if e == 0 else ny
    dnx = (ex - ne * nx) * inv
    dny = (ey - ne * ny) * inv
    dnz = (0.0 - ne * nz) * inv
    # da = −(dnx n + nx dn); dt = (da − t (t·da)) / |a|
    dax = -(dnx * nx + nx * dnx)
    day = -(dnx * ny + nx * dny)
    daz = -(dnx * nz + nx * dnz)
    td = tx * dax + ty * day + tz * daz
    dtx = (dax - tx * td) * tn
    dty = (day - ty * td) * tn
    dtz = (daz - tz * td) * tn
    # db = dn × t + n × dt
    dbx = (dny * tz - dnz * ty) + (ny * dtz - nz * dty)
    dby = (dnz * tx - dnx * tz) + (nz * dtx - nx * dtz)
    dbz = (dnx * ty - dny * tx) + (nx * dty - ny * dtx)
    c = math.cos(th[2])
    s = math.sin(th[2])
    return (dnx, dny, dnz, c * dtx + s * dbx, c * dty + s * dby, c * dtz + s * dbz,
            -s * dtx + c * dbx, -s * dty + c * dby, -s * dtz + c * dbz)


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _basis(th, geo, B):
    """Fill B (3, S) with the diffuse, specular and retro basis functions at ``th``.

    ``geo`` is the transposed direction geometry (11, S). Branch-free, so it vectorises.
    """
    nx, ny, nz, ux, uy, uz, wx, wy, wz = _frame(th)
    ax = math.exp(th[3])
    ay = math.exp(th[4])
    ax2 = ax * ax
    ay2 = ay * ay
    iax2 = 1.0 / ax2
    iay2 = 1.0 / ay2
    dnorm = 0.25 * _INV_PI / (ax * ay)
    kf = 1.0 / th[5] - 1.0
    iw = 1.0 / math.exp(th[6])
    S = geo.shape[1]
    gl0 = geo[0]
    gl1 = geo[1]
    gl2 = geo[2]
    gv0 = geo[3]
    gv1 = geo[4]
    gv2 = geo[5]
    gh0 = geo[6]
    gh1 = geo[7]
    gh2 = geo[8]
    glv = geo[9]
    gf5 = geo[10]
    B0 = B[0]
    B1 = B[1]
    B2 = B[2]
    for s in range(S):
        lx = gl0[s]
        ly = gl1[s]
        lz = gl2[s]
        vx = gv0[s]
        vy = gv1[s]
        vz = gv2[s]
        hx = gh0[s]
        hy = gh1[s]
        hz = gh2[s]
        ln = lx * nx + ly * ny + lz * nz
        vn = vx * nx + vy * ny + vz * nz
        hn = hx * nx + hy * ny + hz * nz
        lnc = max(ln, 0.0)
        z = 1.0 + (1.0 - glv[s]) * iw
        lns = max(ln, 1e-6)
        vns = max(vn, 1e-4)
        hu = hx * ux + hy * uy + hz * uz
        hw = hx * wx + hy * wy + hz * wz
        q = hu * hu * iax2 + hw * hw * iay2 + hn * hn
        lu = lx * ux + ly * uy + lz * uz
        lw = lx * wx + ly * wy + lz * wz
        vu = vx * ux + vy * uy + vz * uz
        vw = vx * wx + vy * wy + vz * wz
        # G/(4 v·n) with G = 2 / (√(1 + a²(l)) + √(1 + a²(v))), a²(l) = (…)/(l·n)²: written with
        # sl = (l·n)·√(1 + a²(l)), sv = (v·n)·√(1 + a²(v)), one division instead of three
        sl = math.sqrt(lns * lns + (lu * lu * ax2 + lw * lw * ay2))
        sv = math.sqrt(vns * vns + (vu * vu * ax2 + vw * vw * ay2))
        spec = 2.0 * dnorm * (1.0 + kf * gf5[s]) * lns / (q * q * (vns * sl + lns * sv))
        ok = (ln > 0.0) & (vn > 1e-4) & (hn > 0.0)  # not `and`: no branches, the loop vectorises
        B0[s] = lnc
        B1[s] = spec if ok else 0.0
        B2[s] = lnc / (z * z)


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _texel_constants(params, F):
    """Per-texel constants F (T, 25) of :func:`_evaluate_all` (frame, roughness, colours)."""
    for t in range(params.shape[0]):
        p = params[t]
        nx, ny, nz, ux, uy, uz, wx, wy, wz = _frame(p[:7])
        ax = math.exp(p[3])
        ay = math.exp(p[4])
        F[t, 0] = nx
        F[t, 1] = ny
        F[t, 2] = nz
        F[t, 3] = ux
        F[t, 4] = uy
        F[t, 5] = uz
        F[t, 6] = wx
        F[t, 7] = wy
        F[t, 8] = wz
        F[t, 9] = ax * ax
        F[t, 10] = ay * ay
        F[t, 11] = _INV_PI / (ax * ay)
        F[t, 12] = 1.0 / p[5] - 1.0
        F[t, 13] = 1.0 / math.exp(p[6])
        F[t, 14] = 1.0 if (p[10] > 0.0 or p[11] > 0.0 or p[12] > 0.0) else 0.0
        F[t, 15] = 1.0 if (p[13] > 0.0 or p[14] > 0.0 or p[15] > 0.0) else 0.0
        for k in range(9):
            F[t, 16 + k] = p[7 + k]


@nb.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _lobe_rgb(f, lx, ly, lz, vx, vy, vz, hx, hy, hz, lv1, f5):
    """Model RGB (never negative) of one texel's constants ``f`` (25,) at one direction pair.

    (lx, ly, lz), (vx, vy, vz), (hx, hy, hz): light, view and half vectors; ``lv1`` = l·v − 1;
    ``f5`` = (1 − h·l)^5 (the columns of :func:`direction_geometry`).
    """
    ln = lx * f[0] + ly * f[1] + lz * f[2]
    if ln <= 0.0:
        return 0.0, 0.0, 0.0
    b2 = 0.0
    if f[15] > 0.0:
        z = 1.0 - lv1 * f[13]
        b2 = ln / (z * z)
    b1 = 0.0
    if f[14] > 0.0:
        vn = vx * f[0] + vy * f[1] + vz * f[2]
        hn = hx * f[0] + hy * f[1] + hz * f[2]
        if vn > 1e-4 and hn > 0.0:
            ax2 = f[9]
            ay2 = f[10]
            hu = hx * f[3] + hy * f[4] + hz * f[5]
            hw = hx * f[6] + hy * f[7] + hz * f[8]
            q = hu * hu / ax2 + hw * hw / ay2 + hn * hn
            lu = lx * f[3] + ly * f[4] + lz * f[5]
            lw = lx * f[6] + ly * f[7] + lz * f[8]
            vu = vx * f[3] + vy * f[4] + vz * f[5]
            vw = vx * f[6] + vy * f[7] + vz * f[8]
            a2l = (lu * lu * ax2 + lw * lw * ay2) / (ln * ln)
            a2v = (vu * vu * ax2 + vw * vw * ay2) / (vn * vn)
            G = 2.0 / (math.sqrt(1.0 + a2l) + math.sqrt(1.0 + a2v))
            b1 = f[11] / (q * q) * G * (1.0 + f[12] * f5) / (4.0 * vn)
    r = f[16] * ln + f[19] * b1 + f[22] * b2
    g = f[17] * ln + f[20] * b1 + f[23] * b2
    b = f[18] * ln + f[21] * b1 + f[24] * b2
    return (r if r > 0.0 else 0.0), (g if g > 0.0 else 0.0), (b if b > 0.0 else 0.0)


@nb.njit(cache=True, parallel=True, fastmath=True, error_model="numpy")
def _evaluate_all(params, geo, out):
    """out (S, T, 3) float32 = model(params (T, 16)) at geo (S, 11), never negative.

    Parallel over directions; each direction's row of texels is written contiguously.
    """
    T = params.shape[0]
    S = geo.shape[0]
    F = np.empty((T, 25))
    _texel_constants(params, F)
    for s in nb.prange(S):
        g = geo[s]
        for t in range(T):
            r, gg, b = _lobe_rgb(F[t], g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9] - 1.0, g[10])
            out[s, t, 0] = r
            out[s, t, 1] = gg
            out[s, t, 2] = b


@nb.njit(cache=True, parallel=True, fastmath=True, error_model="numpy")
def _evaluate_pairs(params, geo, out):
    """out (P, 3) float32 = model(params[p]) at geo[p] for every p; parallel over P."""
    P = params.shape[0]
    F = np.empty((P, 25))
    _texel_constants(params, F)
    for p in nb.prange(P):
        g = geo[p]
        r, gg, b = _lobe_rgb(F[p], g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9] - 1.0, g[10])
        out[p, 0] = r
        out[p, 1] = gg
        out[p, 2] = b


def _params(params: ArrayLike) -> NDArray[np.float64]:
    return np.ascontiguousarray(np.asarray(params, dtype=np.float64).reshape(-1, N_PARAMS))


def evaluate_model(directions: ArrayLike, params: ArrayLike) -> NDArray[np.float32]:
    """Model values (S, T, 3) float32 at ``directions`` (S, 4) deg for ``params`` (T, 16).

    Every direction for every texel. Values follow ``docs/conventions.md`` (they
    include the cosine of the light); never negative.

    >>> p = np.zeros((1, 16)); p[0, 3:5] = np.log(0.2); p[0, 5] = 1.0; p[0, 6] = 0.0
    >>> p[0, 7:10] = 1.0            # white Lambertian, flat
    >>> evaluate_model([[60.0, 0.0, 10.0, 40.0]], p)[0, 0].round(6).tolist()
    [0.5, 0.5, 0.5]
    """
    geo = direction_geometry(directions)
    p = _params(params)
    out = np.empty((geo.shape[0], p.shape[0], 3), dtype=np.float32)
    if p.shape[0] and geo.shape[0]:
        _evaluate_all(p, geo, out)
    return out


def evaluate_model_pairs(directions: ArrayLike, params: ArrayLike) -> NDArray[np.float32]:
    """Model values (P, 3) float32 of texel p at its own direction pair p.

    ``directions`` (P, 4) deg, rows (θi, φi, θv, φv); ``params`` (P, 16). The same
    lobe as :func:`evaluate_model` (whose diagonal this is) for one light/view pair
    per texel, as a renderer needs; never negative.

    >>> p = np.zeros((2, 16)); p[:, 3:5] = np.log(0.2); p[:, 5] = 1.0
    >>> p[:, 7:10] = 1.0            # white Lambertian, flat
    >>> evaluate_model_pairs([[60.0, 0.0, 10.0, 40.0], [0.0, 0.0, 45.0, 90.0]], p).round(6).tolist()
    [[0.5, 0.5, 0.5], [1.0, 1.0, 1.0]]
    """
    geo = direction_geometry(directions)
    p = _params(params)
    if geo.shape[0] != p.shape[0]:
        raise ValueError(f"{geo.shape[0]} direction pairs for {p.shape[0]} parameter rows")
    out = np.empty((p.shape[0], 3), dtype=np.float32)
    if p.shape[0]:
        _evaluate_pairs(p, geo, out)
    return out


#: Number of channels of each map of :func:`parameter_maps`.
MAP_CHANNELS: dict[str, int] = {
    "normal": 3, "albedo": 3, "specular": 3, "roughness": 2,
    "anisotropy": 1, "fresnel_f0": 1, "retro": 3, "retro_width": 1,
}


def parameter_maps(params: ArrayLike, shape: tuple[int, int]) -> dict[str, NDArray[np.float32]]:
    """Named per-texel maps (h, w, k) float32 of fitted ``params`` (h·w, 16).

    ``normal`` (3, unit, sample frame), ``albedo`` (3, diffuse kd), ``specular``
    (3, ks: reflectance at normal incidence), ``roughness`` (2, αx, αy),
    ``anisotropy`` (1, orientation ψ of the αx tangent, degrees in [0, 180)),
    ``fresnel_f0`` (1), ``retro`` (3, kr), ``retro_width`` (1, w).
    :func:`maps_to_params` is the inverse.
    """
    p = np.asarray(params, dtype=np.float64).reshape(-1, N_PARAMS)
    h, w = shape
    n = np.column_stack([p[:, 0], p[:, 1], np.ones(len(p))])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    maps = {
        "normal": n,
        "albedo": p[:, 7:10],
        "specular": p[:, 10:13],
        "roughness": np.exp(p[:, 3:5]),
        "anisotropy": np.mod(np.degrees(p[:, 2:3]), 180.0),
        "fresnel_f0": p[:, 5:6],
        "retro": p[:, 13:16],
        "retro_width": np.exp(p[:, 6:7]),
    }
    return {k: np.ascontiguousarray(v.reshape(h, w, -1), dtype=np.float32) for k, v in maps.items()}


def maps_to_params(maps: Mapping[str, ArrayLike]) -> NDArray[np.float64]:
    """Parameters (h·w, 16) float64 of per-texel ``maps`` (h, w, k), the inverse of :func:`parameter_maps`.

    Needs the eight maps of :data:`MAP_CHANNELS` (others, such as ``fit_rms``, are
    ignored); ψ comes back in [0, π), which describes the same lobe as any ψ + kπ.

    >>> p = np.zeros((1, 16)); p[0, :7] = [0.1, -0.2, 0.3, np.log(0.3), np.log(0.1), 0.5, np.log(0.2)]
    >>> p[0, 7:] = 0.25
    >>> np.allclose(maps_to_params(parameter_maps(p, (1, 1))), p, atol=1e-6)
    True
    """
    missing = [k for k in MAP_CHANNELS if k not in maps]
    if missing:
        raise ValueError(f"maps: missing {', '.join(missing)}; expected {', '.join(MAP_CHANNELS)}")
    arrays = {k: np.asarray(maps[k], dtype=np.float64) for k in MAP_CHANNELS}
    shape = arrays["normal"].shape[:2]
    for k, a in arrays.items():
        if a.ndim != 3 or a.shape[:2] != shape or a.shape[2] != MAP_CHANNELS[k]:
            raise ValueError(f"maps: {k!r} has shape {a.shape}, expected {(*shape, MAP_CHANNELS[k])}")
    flat = {k: a.reshape(-1, a.shape[2]) for k, a in arrays.items()}
    n = flat["normal"]
    nz = np.maximum(n[:, 2], 1e-12)
    p = np.empty((n.shape[0], N_PARAMS), dtype=np.float64)
    p[:, 0] = n[:, 0] / nz
    p[:, 1] = n[:, 1] / nz
    p[:, 2] = np.radians(flat["anisotropy"][:, 0])
    p[:, 3:5] = np.log(flat["roughness"])
    p[:, 5] = flat["fresnel_f0"][:, 0]
    p[:, 6] = np.log(flat["retro_width"][:, 0])
    p[:, 7:10] = flat["albedo"]
    p[:, 10:13] = flat["specular"]
    p[:, 13:16] = flat["retro"]
    return p

"""The material recipes: procedural look-alikes of the paper's seven samples
(paper §V, Fig. 5) and a few analytic materials for tests."""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import numpy as np

from btfscan._errors import BtfscanError
from btfscan.materials import _textures as tx
from btfscan.materials._model import Fields, Material

#: The seven look-alikes of the paper's UTIA samples, in the paper's order.
REFERENCE_MATERIALS: tuple[str, ...] = (
    "fabric03", "fabric04", "fabric38", "fabric78", "leather01", "wood01", "sandpaper01",
)
#: Flat analytic materials (exact expectations for tests).
ANALYTIC_MATERIALS: tuple[str, ...] = ("lambert-white", "iso-glossy")

_RECIPES: dict[str, tuple[str, Callable[[int], Material]]] = {}


def _recipe(name: str, description: str):
    def deco(fn):
        _RECIPES[name] = (description, fn)
        return fn

    return deco


def _rgb(*c):
    return np.array(c, np.float64)


def _mix(a, b, t):
    t = np.asarray(t)[..., None]
    return a * (1 - t) + b * t


@_recipe("fabric03", "non-woven fabric: felt of random translucent fibres, fibre sheen, deep pores")
def _fabric03(seed: int) -> Material:
    rng = np.random.default_rng([3, seed])
    shape, period = (128, 128), (4.0, 4.0)
    h, psi, top = tx.fibres(shape, period, 320, rng, length=(0.8, 2.6), radius=(0.03, 0.05), layers=0.12)
    h += 0.01 * tx.noise(shape, period, 0.05, rng)
    tint = rng.random(321)[top + 1]
    alb = _mix(_rgb(0.55, 0.57, 0.62), _rgb(0.72, 0.70, 0.66), tint)
    alb = _mix(_rgb(0.35, 0.35, 0.38), alb, np.where(top >= 0, 1.0, 0.0))
    alb *= (1 + 0.08 * tx.photo("grass", shape, rng))[..., None]
    f = Fields(height=h, albedo=np.clip(alb, 0.02, 0.8), psi=psi, ks1=0.05, alpha_t=0.1, alpha_b=0.5,
               ks2=0.01, alpha2=0.4)
    return Material("fabric03", _RECIPES["fabric03"][0], f, period_mm=period, scatter=0.45, scatter_mm=0.12,
                    seed=seed)


@_recipe("fabric04", "upholstery with a height profile: quilted pads, chenille ribs, white dots")
def _fabric04(seed: int) -> Material:
    rng = np.random.default_rng([4, seed])
    shape, period = (128, 128), (6.0, 6.0)
    x, y = tx.grid(shape, period)
    P = period[0]
    pad = np.tanh(2.5 * (np.cos(2 * np.pi * (x + y) / P) + np.cos(2 * np.pi * (x - y) / P)) / 2)
    ribs = np.abs(np.sin(np.pi * y / 0.5))  # 12 ribs per period, along x
    h = 0.28 * pad + 0.05 * np.sqrt(ribs) + 0.012 * tx.noise(shape, period, (0.15, 0.03), rng)
    # white dots at the pad centres: (0,0) and (P/2, P/2) in every period
    d0 = np.hypot(tx.wrap_delta(x, P), tx.wrap_delta(y, P))
    d1 = np.hypot(tx.wrap_delta(x - P / 2, P), tx.wrap_delta(y - P / 2, P))
    dots = 1 - tx.smoothstep(0.22, 0.32, np.minimum(d0, d1))
    base = _rgb(0.32, 0.07, 0.06) * (1 + 0.12 * tx.photo("brick", shape, rng))[..., None]
    base *= (0.75 + 0.25 * ribs)[..., None]
    alb = _mix(base, _rgb(0.78, 0.76, 0.72), dots)
    f = Fields(height=h, albedo=np.clip(alb, 0.02, 0.8), psi=0.0, ks1=0.04, alpha_t=0.15, alpha_b=0.5,
               ks2=0.0)
    return Material("fabric04", _RECIPES["fabric04"][0], f, period_mm=period, scatter=0.3, scatter_mm=0.1,
                    seed=seed)


@_recipe("fabric38", "woven fabric: plain weave of indigo warp and ecru weft threads, thread sheen")
def _fabric38(seed: int) -> Material:
    rng = np.random.default_rng([38, seed])
    s = 0.6  # thread spacing (mm); period = two threads each way
    shape, period = (64, 64), (2 * s, 2 * s)
    x, y = tx.grid(shape, period)
    a, A, half = 0.07, 0.045, 0.47 * s
    k = np.floor(x / s)  # warp column
    m = np.floor(y / s)  # weft row
    ex = (x - (k + 0.5) * s) / half
    ey = (y - (m + 0.5) * s) / half
    warp = a * np.sqrt(np.clip(1 - ex**2, 0, 1)) + A * np.cos(np.pi * (y - s / 2) / s + np.pi * k) - a
    weft = a * np.sqrt(np.clip(1 - ey**2, 0, 1)) + A * np.cos(np.pi * (x - s / 2) / s + np.pi * m + np.pi) - a
    fib_w = tx.noise(shape, period, (0.015, 0.12), rng)
    fib_f = tx.noise(shape, period, (0.12, 0.015), rng)
    warp += 0.006 * fib_w
    weft += 0.006 * fib_f
    on_warp = warp >= weft
    h = np.maximum(np.maximum(warp, weft), -2 * a)
    alb = np.where(on_warp[..., None], _rgb(0.06, 0.1, 0.3) * (1 + 0.15 * fib_w)[..., None],
                   _rgb(0.62, 0.58, 0.5) * (1 + 0.1 * fib_f)[..., None])
    psi = np.where(on_warp, np.pi / 2, 0.0)
    f = Fields(height=h, albedo=np.clip(alb, 0.02, 0.8), psi=psi, ks1=0.07, alpha_t=0.1, alpha_b=0.45)
    return Material("fabric38", _RECIPES["fabric38"][0], f, period_mm=period, scatter=0.3, scatter_mm=0.06,
                    seed=seed)


@_recipe("fabric78", "corduroy-like upholstery: rounded pile wales along y, velvety sheen, dark grooves")
def _fabric78(seed: int) -> Material:
    rng = np.random.default_rng([78, seed])
    shape, period = (128, 128), (2.4, 2.4)
    x, y = tx.grid(shape, period)
    w = 1.2  # wale pitch
    u = (tx.wrap_delta(x - w / 2, w)) / (0.46 * w)
    ridge = np.clip(1 - u**2, 0, 1) ** 0.6
    pile = tx.noise(shape, period, 0.03, rng)
    h = 0.4 * ridge + 0.015 * pile
    shade = tx.smoothstep(0.0, 0.5, ridge)
    alb = _mix(_rgb(0.08, 0.05, 0.03), _rgb(0.36, 0.22, 0.11), shade) * (1 + 0.1 * pile)[..., None]
    f = Fields(height=h, albedo=np.clip(alb, 0.02, 0.8), psi=np.pi / 2, ks1=0.06, alpha_t=0.3, alpha_b=0.7)
    return Material("fabric78", _RECIPES["fabric78"][0], f, period_mm=period, scatter=0.35, scatter_mm=0.12,
                    seed=seed)


@_recipe("leather01", "artificial leather: cellular pebble grain with creases, glossy isotropic coating")
def _leather01(seed: int) -> Material:
    rng = np.random.default_rng([101, seed])
    shape, period = (128, 128), (6.0, 6.0)
    f1, f2, idx = tx.worley(shape, period, 80, rng)
    edge = f2 - f1  # 0 on cell boundaries
    pebble = tx.smoothstep(0.0, 0.25, edge)
    pores = tx.noise(shape, period, 0.04, rng)
    h = 0.06 * pebble + 0.004 * pores
    tone = rng.random(80)[idx]
    alb = _mix(_rgb(0.10, 0.055, 0.035), _rgb(0.14, 0.08, 0.05), tone) * (0.6 + 0.4 * pebble)[..., None]
    f = Fields(height=h, albedo=np.clip(alb, 0.02, 0.8), ks1=0.0, ks2=0.06 * (0.5 + 0.5 * pebble), alpha2=0.25)
    return Material("leather01", _RECIPES["leather01"][0], f, period_mm=period, scatter=0.1, scatter_mm=0.08,
                    seed=seed)


@_recipe("wood01", "raw wood: warped growth rings, eroded earlywood, pores along the grain, grain sheen")
def _wood01(seed: int) -> Material:
    rng = np.random.default_rng([1, seed])
    shape, period = (256, 128), (12.0, 12.0)  # (Ny, Nx): finer across the grain
    x, y = tx.grid(shape, period)
    warp = 0.5 * tx.noise(shape, period, (3.0, 1.5), rng)
    r = y + warp  # rings are level sets of r, 8 per period
    phase = np.mod(r / 1.5, 1.0)
    late = tx.smoothstep(0.55, 0.75, phase) * (1 - tx.smoothstep(0.92, 1.0, phase))
    pores = tx.noise(shape, period, (0.4, 0.03), rng)
    poremask = tx.smoothstep(1.6, 2.4, pores) * (1 - late)
    h = 0.02 * late - 0.03 * poremask + 0.003 * tx.noise(shape, period, 0.05, rng)
    alb = _mix(_rgb(0.55, 0.38, 0.22), _rgb(0.30, 0.17, 0.08), late)
    alb = _mix(alb, _rgb(0.18, 0.1, 0.05), poremask)
    alb *= (1 + 0.06 * tx.noise(shape, period, (0.6, 0.08), rng))[..., None]
    gy, gx = np.gradient(r, period[1] / shape[0], period[0] / shape[1])
    psi = np.arctan2(-gx, gy)  # along the ring lines
    f = Fields(height=h, albedo=np.clip(alb, 0.02, 0.8), psi=psi, ks1=0.02, alpha_t=0.12, alpha_b=0.4)
    return Material("wood01", _RECIPES["wood01"][0], f, period_mm=period, scatter=0.25, scatter_mm=0.2, seed=seed)


@_recipe("sandpaper01", "rough sandpaper: dense sharp grit grains on binder, glints, colour variation")
def _sandpaper01(seed: int) -> Material:
    rng = np.random.default_rng([7, seed])
    shape, period = (128, 128), (3.0, 3.0)
    x, y = tx.grid(shape, period)
    n = 260
    cx, cy = rng.random(n) * period[0], rng.random(n) * period[1]
    rad = rng.uniform(0.05, 0.11, n)
    zc = rng.uniform(-0.04, 0.03, n)
    h = np.zeros(shape) + 0.004 * tx.noise(shape, period, 0.04, rng)
    gid = np.full(shape, -1)
    for k in range(n):
        d2 = tx.wrap_delta(x - cx[k], period[0]) ** 2 + tx.wrap_delta(y - cy[k], period[1]) ** 2
        cap = zc[k] + 1.3 * np.sqrt(np.maximum(rad[k] ** 2 - d2, 0)) - 0.2 * rad[k]
        cap = np.where(d2 < rad[k] ** 2, cap, -np.inf)
        better = cap > h
        h = np.where(better, cap, h)
        gid = np.where(better, k, gid)
    grain = gid >= 0
    tone = rng.random(n + 1)[gid + 1]
    gravel = tx.photo("gravel", shape, rng)
    alb = np.where(grain[..., None], _mix(_rgb(0.09, 0.07, 0.07), _rgb(0.2, 0.12, 0.1), tone)[...],
                   _rgb(0.25, 0.16, 0.08))
    alb = alb * (1 + 0.15 * gravel)[..., None]
    # glints: random facets on grains
    sparkle = grain & (rng.random(shape) < 0.08)
    th = np.radians(rng.uniform(0, 40, shape))
    ph = rng.uniform(0, 2 * np.pi, shape)
    gn = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1)
    f = Fields(height=h, albedo=np.clip(alb, 0.02, 0.8), ks2=np.where(grain, 0.04, 0.01), alpha2=0.35,
               glint=np.where(sparkle, 0.03, 0.0), glint_normal=gn)
    return Material("sandpaper01", _RECIPES["sandpaper01"][0], f, period_mm=period, scatter=0.05,
                    scatter_mm=0.05, glint_alpha=0.06, seed=seed)


@_recipe("lambert-white", "analytic: flat white Lambertian (albedo 1), reads exactly cos θi")
def _lambert_white(seed: int) -> Material:
    f = Fields(height=np.zeros((4, 4)), albedo=np.ones((4, 4, 3)))
    return Material("lambert-white", _RECIPES["lambert-white"][0], f, period_mm=(1.0, 1.0), reference=False,
                    seed=seed)


@_recipe("iso-glossy", "analytic: flat, untextured Lambert (albedo 0.5/0.45/0.4) + isotropic GGX (ks 0.08, α 0.2)")
def _iso_glossy(seed: int) -> Material:
    f = Fields(height=np.zeros((4, 4)), albedo=np.broadcast_to(_rgb(0.5, 0.45, 0.4), (4, 4, 3)), ks2=0.08,
               alpha2=0.2)
    return Material("iso-glossy", _RECIPES["iso-glossy"][0], f, period_mm=(1.0, 1.0), reference=False, seed=seed)


def list_materials() -> list[tuple[str, str]]:
    """(name, one-line description) of every material: the seven reference
    materials (:data:`REFERENCE_MATERIALS`) first, then the analytic ones.

    >>> [n for n, _ in list_materials()][:2]
    ['fabric03', 'fabric04']
    """
    return [(n, _RECIPES[n][0]) for n in REFERENCE_MATERIALS + ANALYTIC_MATERIALS]


@lru_cache(maxsize=16)
def _build(name: str, seed: int) -> Material:
    return _RECIPES[name][1](seed)


def get_material(name: str, *, seed: int = 0) -> Material:
    """The material ``name`` (see :func:`list_materials`); ``seed`` varies its
    random texture. Materials are cached (building one takes up to ~1 s)."""
    if not isinstance(name, str) or name not in _RECIPES:
        known = ", ".join(n for n, _ in list_materials())
        raise BtfscanError(f"unknown material {name!r}; known materials: {known}")
    return _build(name, int(seed))

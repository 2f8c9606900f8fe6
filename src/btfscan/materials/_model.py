"""The micro-geometry material model shared by all reference materials.

A material is one period (Px × Py mm) of a continuous, periodic height field
with per-point material parameters, tabulated on a fine grid and looked up
bilinearly with wrap-around (so any texel grid, pitch and origin works and the
material tiles exactly). Shading of a texel (docs/materials.md):

1. masking and parallax: the view ray through the texel's point on the
   reference plane z = 0 (the mean height) is marched down the height field;
   the first hit is the visible surface point (kernels ``_march``);
2. self-shadowing: the light is compared with the horizon of that point along
   the light azimuth (precomputed horizon map, soft penumbra);
3. reflectance: (1 − σ)·albedo·max(n·l, 0)·S (Lambert), one anisotropic GGX
   lobe along the fibre/grain tangent, one isotropic GGX lobe, glints (narrow
   GGX lobe around a per-point facet normal), all times the shadow S;
4. scattering: σ·blur(albedo)·max(blur(n)·l, 0)·S_blur — light that entered
   the surface nearby and exits here (subsurface), lit by a blurred horizon, so
   shadow edges glow and the BTF is not reciprocal;
5. inter-reflection: albedo·ρ̄·(1 − V)·cos θi — a cavity that sees only a
   fraction V of the sky gets light back from its lit walls (ρ̄ the mean albedo).

Values follow ``docs/conventions.md`` ("Values"): unit irradiance at normal incidence along the light;
a flat white Lambertian reads cos θi.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from btfscan._errors import BtfscanError
from btfscan.geometry import DEFAULT_PITCH_MM
from btfscan.materials import _fast as F
from btfscan.materials import _kernels as K

N_AZIMUTH_BINS = 16
MAX_MARCH_STEPS = 48


@dataclass
class Fields:
    """Per-cell fields of one period, as the material recipes produce them."""

    height: NDArray  # (Ny, Nx) mm
    albedo: NDArray  # (Ny, Nx, 3)
    psi: NDArray | float = 0.0  # tangent azimuth (radians) of fibres / grain
    ks1: NDArray | float = 0.0
    alpha_t: NDArray | float = 0.2
    alpha_b: NDArray | float = 0.2
    ks2: NDArray | float = 0.0
    alpha2: NDArray | float = 0.3
    glint: NDArray | float = 0.0
    glint_normal: NDArray | None = None  # (Ny, Nx, 3)
    extra: dict = field(default_factory=dict)


def texel_means(images: NDArray, s: int) -> NDArray[np.float32]:
    """Mean over each s×s block of the (..., H·s, W·s, C) ``images``: (..., H, W, C) float32."""
    *lead, hs, ws, c = images.shape
    return images.reshape(*lead, hs // s, s, ws // s, s, c).mean(axis=(-4, -2), dtype=np.float64).astype(np.float32)


class Material:
    """A procedural micro-geometry material (see the module docstring).

    Build one with :func:`btfscan.materials.get_material`.
    """

    def __init__(
        self,
        name: str,
        description: str,
        fields: Fields,
        *,
        period_mm: tuple[float, float],
        scatter: float = 0.0,
        scatter_mm: float = 0.1,
        shadow_softness: float = 0.04,
        glint_alpha: float = 0.06,
        reference: bool = True,
        seed: int = 0,
    ):
        self.name = name
        self.description = description
        self.reference = reference
        self.seed = seed
        #: (Px, Py): the material repeats exactly after Px mm in x and Py mm in y.
        self.period_mm = (float(period_mm[0]), float(period_mm[1]))
        h = np.asarray(fields.height, np.float64)
        ny, nx = h.shape
        if ny & (ny - 1) or nx & (nx - 1):
            raise ValueError(f"material {name}: table sizes must be powers of two, got {h.shape}")
        self.table_shape = (ny, nx)
        self._dx = self.period_mm[0] / nx
        self._dy = self.period_mm[1] / ny
        h = h - h.mean()
        self.height_mm = h.astype(np.float32)  # zero mean; reference plane z = 0
        self._hmin = float(self.height_mm.min())
        self._hmax = float(self.height_mm.max())
        self.scatter = float(scatter)
        self._prm = np.array(
            [scatter, shadow_softness, max(3 * shadow_softness, 0.1), glint_alpha], np.float64
        )
        self._tab = self._build_table(h, fields, scatter_mm)
        self._hor, sharp = self._build_horizons(scatter_mm)
        # cavity inter-reflection: occluded sky fraction from the sharp horizons
        vis = np.mean(1.0 / (1.0 + sharp**2), axis=-1)
        rho = float(np.mean(self._tab[..., K.T_ALB : K.T_ALB + 3]))
        self._tab[..., K.T_CAV] = (rho * (1.0 - vis)).astype(np.float32)

    # --- construction ---------------------------------------------------------------
    def _build_table(self, h: NDArray, f: Fields, scatter_mm: float) -> NDArray[np.float32]:
        ny, nx = h.shape
        tab = np.zeros((ny, nx, K.KT), np.float64)
        alb = np.broadcast_to(np.asarray(f.albedo, np.float64), (ny, nx, 3))
        tab[..., K.T_ALB : K.T_ALB + 3] = alb
        n = self.normals_from_height(h)
        tab[..., K.T_N : K.T_N + 3] = n
        psi = np.broadcast_to(np.asarray(f.psi, np.float64), (ny, nx))
        tab[..., K.T_PSI2] = np.cos(2 * psi)
        tab[..., K.T_PSI2 + 1] = np.sin(2 * psi)
        for ch, v in ((K.T_KS1, f.ks1), (K.T_AT, f.alpha_t), (K.T_AB, f.alpha_b), (K.T_KS2, f.ks2),
                      (K.T_A2, f.alpha2), (K.T_GS, f.glint)):
            tab[..., ch] = np.broadcast_to(np.asarray(v, np.float64), (ny, nx))
        tab[..., K.T_GN : K.T_GN + 3] = n if f.glint_normal is None else f.glint_normal
        sig = (scatter_mm / self._dy, scatter_mm / self._dx)
        for k in range(3):
            tab[..., K.T_ABL + k] = ndimage.gaussian_filter(alb[..., k], sig, mode="wrap")
            tab[..., K.T_NBL + k] = ndimage.gaussian_filter(n[..., k], sig, mode="wrap")
        if not np.all(np.isfinite(tab)):
            raise BtfscanError(f"material {self.name}: non-finite table values")
        return np.ascontiguousarray(tab, dtype=np.float32)

    def normals_from_height(self, h: NDArray) -> NDArray[np.float64]:
        """Unit normals (Ny, Nx, 3) of a periodic height table (central differences)."""
        gx = (np.roll(h, -1, axis=1) - np.roll(h, 1, axis=1)) / (2 * self._dx)
        gy = (np.roll(h, -1, axis=0) - np.roll(h, 1, axis=0)) / (2 * self._dy)
        n = np.stack([-gx, -gy, np.ones_like(h)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def _build_horizons(self, scatter_mm: float) -> tuple[NDArray[np.uint16], NDArray[np.float64]]:
        """Horizon codes (Ny, Nx, NA, 2) uint16 and the sharp tangents (float)."""
        ny, nx = self.table_shape
        tan = np.zeros((ny, nx, N_AZIMUTH_BINS, 2), np.float64)
        if self._hmax - self._hmin > 1e-9:
            # far enough for shadows of lights up to ~80° (tan 80° ≈ 5.7)
            dmax = min(max(self.period_mm), 3.0, 6.0 * (self._hmax - self._hmin))
            sharp = K.horizon_map(self.height_mm, self._dx, self._dy, N_AZIMUTH_BINS, dmax).astype(np.float64)
            tan[..., 0] = sharp
            sig = (scatter_mm / self._dy, scatter_mm / self._dx, 0)
            tan[..., 1] = ndimage.gaussian_filter(sharp, sig, mode="wrap")
        code = np.round(65535.0 * tan / (1.0 + tan))
        return np.ascontiguousarray(code.astype(np.uint16)), tan[..., 0]

    # --- public API -------------------------------------------------------------------
    def svbrdf(self) -> "Material":
        """The same material without its non-local effects: no masking/parallax,
        no self-shadowing, no scattering or inter-reflection — a plain SVBRDF
        with the same per-point normals, albedo and lobes, cosine-shaded. For
        tests and comparisons: a BTF is "darker in the valleys than a
        cosine-shaded SVBRDF would")."""
        import copy

        m = copy.copy(self)
        m.__dict__.pop("_fast", None)
        m.name = self.name + ":svbrdf"
        m._hmin = m._hmax = 0.0  # no march: visible point = reference point
        m._hor = np.zeros_like(self._hor)
        m._tab = self._tab.copy()
        m._tab[..., K.T_CAV] = 0.0
        m._prm = self._prm.copy()
        m._prm[0] = 0.0
        m.scatter = 0.0
        return m

    def __repr__(self) -> str:
        return f"Material({self.name!r}, period_mm={self.period_mm}, table={self.table_shape})"

    @staticmethod
    def texel_centres(size: int | Sequence[int], pitch_mm: float = DEFAULT_PITCH_MM,
                      origin_mm: Sequence[float] = (0.0, 0.0)) -> tuple[NDArray, NDArray]:
        """x (W,) and y (H,) of the texel centres (mm): row 0 at max y (``docs/conventions.md``)."""
        H, W = _size(size)
        if not pitch_mm > 0:
            raise BtfscanError(f"pitch_mm must be > 0, got {pitch_mm}")
        x0, y0 = float(origin_mm[0]), float(origin_mm[1])
        X = x0 + (np.arange(W) + 0.5 - W / 2) * pitch_mm
        Y = y0 + (H / 2 - np.arange(H) - 0.5) * pitch_mm
        return X.astype(np.float64), Y.astype(np.float64)

    def height_at(self, size, *, pitch_mm: float = DEFAULT_PITCH_MM, origin_mm=(0.0, 0.0)) -> NDArray[np.float32]:
        """Height (mm, relative to the mean plane) at the texel centres: (H, W)."""
        X, Y = self.texel_centres(size, pitch_mm, origin_mm)
        ny, nx = self.table_shape
        ci = np.mod(X / self._dx, nx)[None, :] * np.ones((Y.size, 1))
        cj = np.mod(Y / self._dy, ny)[:, None] * np.ones((1, X.size))
        return ndimage.map_coordinates(self.height_mm, [cj, ci], order=1, mode="grid-wrap").astype(np.float32)

    def evaluate(self, directions: ArrayLike, *, size: int | Sequence[int], pitch_mm: float = DEFAULT_PITCH_MM,
                 origin_mm: Sequence[float] = (0.0, 0.0), supersample: int = 1) -> NDArray[np.float32]:
        """Images (M, H, W, 3) float32 for directional light and view (M, 4) rows
        θi, φi, θv, φv in degrees (``docs/conventions.md``): the value at each texel centre, or with
        ``supersample`` s > 1 the mean of s×s points spread over the texel (its area average, as
        a sensor of that pitch or a downsampled finer measurement records it)."""
        from btfscan.geometry import angles_to_vectors

        s = int(supersample)
        if s < 1:
            raise BtfscanError(f"supersample must be >= 1, got {supersample}")
        if s > 1:
            H, W = _size(size)
            fine = self.evaluate(directions, size=(H * s, W * s), pitch_mm=pitch_mm / s, origin_mm=origin_mm)
            return texel_means(fine, s)

        d = np.asarray(directions, np.float64)
        if d.ndim == 1 and d.shape == (4,):
            d = d[None]
        if d.ndim != 2 or d.shape[1] != 4:
            raise BtfscanError(f"directions must be (M, 4) rows θi, φi, θv, φv in degrees, got shape {d.shape}")
        if not np.all(np.isfinite(d)):
            raise BtfscanError("directions must be finite")
        wi = angles_to_vectors(d[:, 0], d[:, 1])
        wo = angles_to_vectors(d[:, 2], d[:, 3])
        return self._shade_directional(wi, wo, size, pitch_mm, origin_mm)

    def shade(self, wi: ArrayLike, wo: ArrayLike, *, size: int | Sequence[int], pitch_mm: float = DEFAULT_PITCH_MM,
              origin_mm: Sequence[float] = (0.0, 0.0)) -> NDArray[np.float32]:
        """Images (M, H, W, 3) float32 for unit light/view vectors wi, wo pointing
        away from the surface: (M, 3) directional, or (M, H, W, 3) per texel
        (point light, perspective camera). Either may be (M, 3) while the other is
        per texel. Unit irradiance at normal incidence along wi (includes cos θi)."""
        H, W = _size(size)
        wi = np.asarray(wi, np.float64)
        wo = np.asarray(wo, np.float64)
        for nm, a in (("wi", wi), ("wo", wo)):
            if a.ndim not in (2, 4) or a.shape[-1] != 3 or (a.ndim == 4 and a.shape[1:3] != (H, W)):
                raise BtfscanError(f"{nm} must be (M, 3) or (M, {H}, {W}, 3) unit vectors, got shape {a.shape}")
            if not np.all(np.isfinite(a)):
                raise BtfscanError(f"{nm} must be finite")
        if wi.shape[0] != wo.shape[0]:
            raise BtfscanError(f"wi and wo must have the same M, got {wi.shape[0]} and {wo.shape[0]}")
        if wi.ndim == 2 and wo.ndim == 2:
            return self._shade_directional(_unit(wi), _unit(wo), (H, W), pitch_mm, origin_mm)
        M = wi.shape[0]
        X, Y = self.texel_centres((H, W), pitch_mm, origin_mm)
        out = np.empty((M, H, W, 3), np.float32)
        for m in range(M):
            out[m] = self.shade_frame(wi[m] if wi.ndim == 4 else wi[m][None, None, :],
                                      wo[m] if wo.ndim == 4 else wo[m][None, None, :], X=X, Y=Y)
        return out

    def shade_frame(self, wi: NDArray, wo: NDArray, *, X: NDArray, Y: NDArray, out: NDArray | None = None) -> NDArray:
        """Fast path of :meth:`shade` for one frame: wi, wo (H, W, 3) or (1, 1, 3)
        (broadcast), texel centres X (W,), Y (H,) in mm from :meth:`texel_centres`.
        ``out`` (H, W, 3) float32 may be given to avoid an allocation."""
        H, W = Y.shape[0], X.shape[0]
        WI = np.ascontiguousarray(np.broadcast_to(wi, (H, W, 3)), dtype=np.float64)
        WO = np.ascontiguousarray(np.broadcast_to(wo, (H, W, 3)), dtype=np.float64)
        if out is None:
            out = np.empty((H, W, 3), np.float32)
        ft = self._fast_tables()
        F.shade_frame_fast(ft["quad"], self._tab, ft["hor"], ft["flags"], self._dx, self._dy, self._hmin,
                           self._hmax, np.ascontiguousarray(X, np.float64), np.ascontiguousarray(Y, np.float64),
                           WI, WO, self._prm, MAX_MARCH_STEPS, out)
        return out

    def _shade_frame_exact(self, wi: NDArray, wo: NDArray, *, X: NDArray, Y: NDArray) -> NDArray:
        """The reference (unoptimised) per-frame kernel, for tests of the fast path."""
        H, W = Y.shape[0], X.shape[0]
        WI = np.ascontiguousarray(np.broadcast_to(wi, (H, W, 3)), dtype=np.float64)
        WO = np.ascontiguousarray(np.broadcast_to(wo, (H, W, 3)), dtype=np.float64)
        out = np.empty((H, W, 3), np.float32)
        K.shade_frame(self.height_mm, self._tab, self._hor, self._dx, self._dy, self._hmin, self._hmax,
                      np.ascontiguousarray(X, np.float64), np.ascontiguousarray(Y, np.float64),
                      WI, WO, self._prm, MAX_MARCH_STEPS, out)
        return out

    def _fast_tables(self) -> dict:
        # derived from _tab/_hor/height/_prm; keyed on their identity so that copies
        # (svbrdf) and edited tables get their own
        key = (id(self._tab), id(self.height_mm), id(self._hor))
        ft = self.__dict__.get("_fast")
        if ft is None or ft[0] != key:
            ft = (key, F.build_fast_tables(self._tab, self.height_mm, self._hor))
            self._fast = ft
        return ft[1]

    def _view_attributes(self, v: NDArray, X: NDArray, Y: NDArray) -> tuple[NDArray, NDArray]:
        H, W = Y.size, X.size
        G = np.empty((H, W, K.KG), np.float32)
        Hg = np.empty((H, W, N_AZIMUTH_BINS, 2), np.float32)
        K.view_gather(self.height_mm, self._tab, self._hor, self._dx, self._dy, self._hmin, self._hmax,
                      X, Y, float(v[0]), float(v[1]), float(v[2]), MAX_MARCH_STEPS, G, Hg)
        return G, Hg

    def _shade_directional(self, wi: NDArray, wo: NDArray, size, pitch_mm, origin_mm) -> NDArray[np.float32]:
        H, W = _size(size)
        X, Y = self.texel_centres((H, W), pitch_mm, origin_mm)
        M = wi.shape[0]
        out = np.empty((M, H, W, 3), np.float32)
        # group by distinct view: masking/parallax and attribute lookups once per view
        keys = np.round(wo, 12)
        _, inverse = np.unique(keys, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        for g in range(inverse.max(initial=-1) + 1):
            rows = np.nonzero(inverse == g)[0]
            v = wo[rows[0]]
            if v[2] <= 0:
                out[rows] = 0.0
                continue
            G, Hg = self._view_attributes(v, X, Y)
            L = np.ascontiguousarray(wi[rows], np.float64)
            if rows.size == rows[-1] - rows[0] + 1 and np.all(np.diff(rows) == 1):
                K.shade_lights(G, Hg, L, np.ascontiguousarray(v), self._prm, out[rows[0] : rows[-1] + 1])
            else:
                tmp = np.empty((rows.size, H, W, 3), np.float32)
                K.shade_lights(G, Hg, L, np.ascontiguousarray(v), self._prm, tmp)
                out[rows] = tmp
        return out


def _unit(a: NDArray) -> NDArray:
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise BtfscanError("direction vectors must be non-zero")
    return a / n


def _size(size) -> tuple[int, int]:
    if isinstance(size, (int, np.integer)):
        H = W = int(size)
    else:
        try:
            H, W = (int(s) for s in size)
        except (TypeError, ValueError):
            raise BtfscanError(f"size must be an int or (H, W), got {size!r}") from None
    if H < 1 or W < 1:
        raise BtfscanError(f"size must be positive, got {(H, W)}")
    return H, W

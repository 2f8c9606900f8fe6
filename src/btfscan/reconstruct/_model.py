"""The ``model`` reconstruction method (docs/model.md).

Per texel: fit the compact physically based model of
:mod:`btfscan.reconstruct._reflectance` (Lambert + anisotropic GGX lobe with its
own normal, Smith shadowing-masking, Schlick Fresnel + a retro-reflective term)
to the slice samples, evaluate it at the targets, and add the residual
(samples − model at the sample directions) reconstructed by a linear method
("additive" by default), so the measured samples are reproduced (the
two-stage linear methods of paper §III handle what the model cannot). The fitted parameters
are returned as per-texel maps (an SVBRDF): ``normal``, ``albedo``,
``specular``, ``roughness``, ``anisotropy``, ``fresnel_f0``, ``retro``,
``retro_width``, ``fit_rms``.

>>> from btfscan.reconstruct import METHODS
>>> METHODS["model"].linear
False
"""

from __future__ import annotations

import hashlib
from typing import Any

import numba as nb
import numpy as np
from numpy.typing import NDArray

from btfscan._errors import BtfscanError
from btfscan.reconstruct._bound import DEFAULT_CONE_DEG, ExtrapolationBound
from btfscan.reconstruct._fit import fit_model
from btfscan.reconstruct._reflectance import evaluate_model, parameter_maps
from btfscan.reconstruct._registry import METHODS, LinearPrepared, Prepared, prepare, register_method

#: 8-bit clipping level (a consumer camera, paper §IV-A) for ``saturation="auto"``.
CLIP_LEVEL = 0.99


@nb.njit(cache=True, parallel=True, fastmath=True, error_model="numpy")
def _csr_scale_add(indptr, indices, data, X, kappa_out, out):
    """out[t] = kappa_out · out[t] + Σ_j data[j] · X[indices[j]] over CSR row t (float32, in place).

    X (S, N), out (T, N), kappa_out (N,); parallel over target rows t.
    """
    T = out.shape[0]
    N = out.shape[1]
    for t in nb.prange(T):
        row = out[t]
        for n in range(N):
            row[n] *= kappa_out[n]
        for j in range(indptr[t], indptr[t + 1]):
            a = np.float32(data[j])
            xr = X[indices[j]]
            for n in range(N):
                row[n] += a * xr[n]


def csr_scale_add(matrix, X: NDArray[np.float32], out: NDArray[np.float32], scale: NDArray | None = None) -> None:
    """In place: out = scale · out + matrix @ X for a sparse (T, S) ``matrix``, X (S, N), out (T, N).

    ``scale`` (N,) multiplies each column of ``out`` first (1 if None). Memory-bound and
    parallel: far cheaper than a dense GEMM for the ~30 nonzeros per row of a linear method.
    """
    m = matrix.tocsr()
    n = out.shape[1]
    k = np.ones(n, dtype=np.float32) if scale is None else np.ascontiguousarray(scale, dtype=np.float32).reshape(n)
    _csr_scale_add(m.indptr.astype(np.int64), m.indices.astype(np.int64), m.data.astype(np.float64),
                   np.ascontiguousarray(X, dtype=np.float32), k, out)


def explained_variance(samples: NDArray, model: NDArray) -> NDArray[np.float32]:
    """Per-texel R² (h, w) in [0, 1] of ``model`` for ``samples``, both (S, h, w, 3).

    R² = 1 − Σ(samples − model)² / Σ(samples − mean over S)², over samples and channels.
    """
    x = np.asarray(samples, dtype=np.float64)
    ss_res = np.sum((x - model) ** 2, axis=(0, 3))
    ss_tot = np.sum((x - x.mean(axis=0, keepdims=True)) ** 2, axis=(0, 3))
    r2 = np.where(ss_tot > 1e-20, 1.0 - ss_res / np.maximum(ss_tot, 1e-20), np.where(ss_res <= 1e-20, 1.0, 0.0))
    return np.clip(r2, 0.0, 1.0).astype(np.float32)


class ModelPrepared(Prepared):
    """The ``model`` method prepared for one geometry (see the module docstring)."""

    linear = False

    def __init__(
        self,
        *,
        slice_directions: NDArray,
        target_directions: NDArray,
        residual: LinearPrepared | Prepared | None,
        saturation: float | str | None,
        robust_scale: float,
        max_iter: int,
        n_starts: int,
        tol: float = 1e-3,
        shrink: str = "r2",
        bound: ExtrapolationBound | None = None,
    ):
        self.bound = bound
        self.tol = float(tol)
        self.shrink = shrink
        self.slice_directions = np.asarray(slice_directions, dtype=np.float64)
        self.target_directions = np.asarray(target_directions, dtype=np.float64)
        self.n_samples = len(self.slice_directions)
        self.n_targets = len(self.target_directions)
        self.residual = residual
        self.saturation = saturation
        self.robust_scale = float(robust_scale)
        self.max_iter = int(max_iter)
        self.n_starts = int(n_starts)
        self._cache: tuple[bytes, NDArray, NDArray] | None = None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_cache"] = None
        return state

    # -- fitting ------------------------------------------------------------------------------

    def _check(self, block: Any) -> NDArray[np.float32]:
        x = np.ascontiguousarray(block, dtype=np.float32)
        if x.ndim != 4 or x.shape[0] != self.n_samples or x.shape[-1] != 3:
            raise BtfscanError(f"a texel block must be ({self.n_samples}, h, w, 3), got {x.shape}")
        return x

    def _saturation_level(self, x: NDArray) -> float | None:
        if self.saturation is None:
            return None
        if self.saturation == "auto":
            # an 8-bit-range capture (nothing above 1) has its top values clipped;
            # HDR data (a dense reference, the simulator without clipping) are left alone
            finite = x[np.isfinite(x)]
            return CLIP_LEVEL if finite.size and float(finite.max()) <= 1.0 + 1e-6 else None
        return float(self.saturation)

    def fit(self, block: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Parameters (h·w, 16) and robust cost (h·w,) of a block (S, h, w, 3); cached per block."""
        x = self._check(block)
        key = hashlib.blake2b(x.tobytes(), digest_size=16).digest() + repr(x.shape).encode()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1], self._cache[2]
        s, h, w, _ = x.shape
        params, cost = fit_model(
            x.reshape(s, h * w, 3),
            self.slice_directions,
            saturation=self._saturation_level(x),
            robust_scale=self.robust_scale,
            max_iter=self.max_iter,
            n_starts=self.n_starts,
            tol=self.tol,
        )
        self._cache = (key, params, cost)
        return params, cost

    # -- Prepared API -----------------------------------------------------------------------

    def apply(self, block: Any) -> NDArray[np.float32]:
        x = self._check(block)
        s, h, w, _ = x.shape
        params, _ = self.fit(x)
        out = evaluate_model(self.target_directions, params).reshape(self.n_targets, h, w, 3)
        if self.residual is not None:
            m_s = evaluate_model(self.slice_directions, params).reshape(x.shape)
            xf = np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
            kappa = None
            if self.shrink == "r2":
                # trust in the model per texel: out = κ·(model + L·residual) + (1 − κ)·L·samples
                kappa = explained_variance(xf, m_s)
                m_s *= kappa[None, :, :, None]
            res = xf - m_s
            o = out.reshape(self.n_targets, -1)
            if isinstance(self.residual, LinearPrepared):
                # out = κ·model + L·(samples − κ·model_at_samples), sparse and in place
                scale = None if kappa is None else np.repeat(kappa.reshape(-1), 3)
                csr_scale_add(self.residual.matrix, res.reshape(s, -1), o, scale)
            else:
                if kappa is not None:
                    out *= kappa[None, :, :, None]
                out += self.residual.apply(res)
            np.maximum(out, 0.0, out=out)
        if self.bound is not None:
            self.bound.clamp(params, np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0),
                             evaluate_model(self.slice_directions, params), out)
        return out  # finite by construction (sanitised inputs, bounded parameters)

    def extrapolation_bound(self, block: Any) -> NDArray[np.float32]:
        """The bound U (T, h, w, 3) that ``bound=True`` holds the outputs to: +inf where it does not
        apply (both elevations measured, or a fit its half-vector neighbours confirm), elsewhere the
        larger of the lobe bound and the linear method's value (docs/model.md, "Bounded
        extrapolation"). Needs ``bound=True``."""
        if self.bound is None:
            raise BtfscanError("method 'model': extrapolation_bound needs the option bound=True")
        x = self._check(block)
        params, _ = self.fit(x)
        return self.bound.values(params, np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0),
                                 evaluate_model(self.slice_directions, params))

    def maps(self, block: Any) -> dict[str, NDArray[np.float32]]:
        x = self._check(block)
        s, h, w, _ = x.shape
        params, cost = self.fit(x)
        maps = parameter_maps(params, (h, w))
        # RMS of the model residual over the samples (all channels), a per-texel quality map
        res = x - evaluate_model(self.slice_directions, params).reshape(x.shape)
        maps["fit_rms"] = np.sqrt(np.mean(np.nan_to_num(res) ** 2, axis=(0, 3)))[..., None].astype(np.float32)
        maps["fit_r2"] = explained_variance(np.nan_to_num(x), x - res)[..., None]
        return maps


@register_method(
    "model",
    linear=False,
    description="per-texel fit of Lambert + anisotropic GGX + retro model, plus the linearly interpolated residual",
)
class ModelMethod:
    """Options: ``residual`` (bool, default True: add the interpolated residual),
    ``residual_method`` (a linear method, default "additive"), ``saturation``
    ("auto", a level, or None: samples at or above it are lower bounds),
    ``robust_scale`` (soft-L1 scale relative to each texel's brightest sample),
    ``max_iter``, ``tol`` (relative cost decrease that stops LM), ``n_starts`` (LM starts per texel), ``shrink`` ("r2": blend
    per texel, out = κ·(model + L·residual) + (1 − κ)·L·samples with κ the fit's
    R² over the samples; "none": κ = 1), ``residual_extrapolation`` ("constant"
    by default; None follows ``extrapolation``), and any option of the residual
    method (passed on). Either way the samples are reproduced wherever L
    reproduces them. ``bound`` (default True): at targets whose light or view elevation is not
    a measured one (``bound_where="unmeasured"``; ``"extrapolated"``: only those outside the measured
    range) the output may not exceed the larger of the linear method's value and what the lobe measured near
    the same half-vector (within ``bound_cone_deg``, default 15°) gains from shadowing-masking,
    Fresnel and foreshortening alone (docs/model.md, "Bounded extrapolation"; the linear methods
    are those of paper §III).
    """

    #: the model fits values with their cosine; the residual method gets ``cosine``
    handles_cosine = True

    def __init__(
        self,
        *,
        residual: bool = True,
        residual_method: str = "additive",
        saturation: float | str | None = "auto",
        robust_scale: float = 0.1,
        max_iter: int = 15,
        n_starts: int = 1,
        tol: float = 1e-3,
        shrink: str = "r2",
        residual_extrapolation: str | None = "constant",
        bound: bool = True,
        bound_cone_deg: float = DEFAULT_CONE_DEG,
        bound_where: str = "unmeasured",
        **residual_options: Any,
    ):
        if bound_where not in ("extrapolated", "unmeasured"):
            raise BtfscanError(f"method 'model': bound_where must be 'extrapolated' or 'unmeasured', got {bound_where!r}")
        self.bound_where = bound_where
        if not (isinstance(bound_cone_deg, (int, float)) and 0.0 < float(bound_cone_deg) <= 90.0):
            raise BtfscanError(f"method 'model': bound_cone_deg must lie in (0, 90] degrees, got {bound_cone_deg!r}")
        self.bound = bool(bound)
        self.bound_cone_deg = float(bound_cone_deg)
        if shrink not in ("r2", "none"):
            raise BtfscanError(f"method 'model': shrink must be 'r2' or 'none', got {shrink!r}")
        if residual_extrapolation not in (None, "linear", "constant"):
            raise BtfscanError(
                f"method 'model': residual_extrapolation must be 'linear', 'constant' or None, got {residual_extrapolation!r}"
            )
        self.shrink = shrink
        self.residual_extrapolation = residual_extrapolation
        if residual_method == "model":
            raise BtfscanError("method 'model': residual_method must be a linear method, not 'model'")
        if residual_method not in METHODS:
            known = ", ".join(sorted(k for k in METHODS if k != "model"))
            raise BtfscanError(f"method 'model': unknown residual_method {residual_method!r}; known: {known}")
        if isinstance(saturation, str) and saturation != "auto":
            raise BtfscanError(f"method 'model': saturation must be 'auto', a number or None, got {saturation!r}")
        if not robust_scale > 0:
            raise BtfscanError(f"method 'model': robust_scale must be > 0, got {robust_scale!r}")
        self.residual = bool(residual)
        self.residual_method = residual_method
        self.saturation = saturation
        self.robust_scale = float(robust_scale)
        self.max_iter = int(max_iter)
        self.n_starts = int(n_starts)
        self.tol = float(tol)
        self.residual_options = residual_options

    def prepare(
        self,
        *,
        slice_directions: NDArray,
        slice_index: NDArray,
        slices: list,
        target_directions: NDArray,
        extrapolation: str = "linear",
        cosine: bool = False,
    ) -> ModelPrepared:
        inner: Prepared | None = None
        linear: Prepared | None = None
        if self.residual or self.bound:
            linear = prepare(
                self.residual_method,
                slice_directions=slice_directions,
                slice_index=slice_index,
                slices=slices,
                target_directions=target_directions,
                extrapolation=self.residual_extrapolation or extrapolation,
                cosine=cosine,
                **self.residual_options,
            )
            inner = linear
            if isinstance(inner, LinearPrepared):
                inner = LinearPrepared(inner.matrix, clamp=False)  # residuals are signed
        if not self.residual:
            inner = None
        bound = None
        if self.bound:
            if not isinstance(linear, LinearPrepared):
                raise BtfscanError(f"method 'model': bound=True needs a linear residual_method, got {self.residual_method!r}")
            bound = ExtrapolationBound(slice_directions, target_directions, linear.matrix, cone_deg=self.bound_cone_deg,
                                         where=self.bound_where)
        return ModelPrepared(
            slice_directions=slice_directions,
            target_directions=target_directions,
            residual=inner,
            saturation=self.saturation,
            robust_scale=self.robust_scale,
            max_iter=self.max_iter,
            n_starts=self.n_starts,
            tol=self.tol,
            shrink=self.shrink,
            bound=bound,
        )

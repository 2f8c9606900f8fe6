"""The two-stage slice reconstruction (paper §III, Fig. 2-B; [8]; docs/reconstruction.md).

Stage (a), per measured elevation pair p (θi/θv ∈ {30, 65}², axial slice u = α_A,
diagonal slice w = α_D, u = φi − φv, w = φi + φv): a query (φi, φv) is projected

* onto the diagonal slice keeping u:  φv* = (α_D − u)/2 mod 180   → f_D,
* onto the axial slice keeping w:     φv* = (w − α_A)/2 mod 180   → f_A,

each with two solutions φv* and φv* + 180 (the two passes of the slice),
blended by cos²(Δ/2), sin²(Δ/2) with Δ the circular shift from the query's φv
to φv* (option ``passes``: "cosine", "mean" or "nearest"). Along a slice the
values are circular-linear in the samples' measured φv. f_X is the value where
the slices cross (φv = (α_D − α_A)/2 mod 180, two crossings), the mean of both
slices there, passes blended the same way. Methods: additive f_D + f_A − f_X,
multiplicative f_D·f_A/f_X, isotropic f_D; all exact for isotropic materials.

Stage (b): bilinear in (θi, θv) between the pairs' measured mean elevations,
extrapolated linearly (result clipped at 0) or held constant; a target with
θ = 0 has no azimuth and averages the value over φ = 0, 15, …, 345.

Both stages are sparse linear maps built once from the directions: stage (a)
as (4U, S) for the U distinct query azimuth pairs, stage (b) as (T, 4U); a linear
method's whole map is their product (T, S).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from btfscan._errors import BtfscanError
from btfscan.geometry import SliceKind, SliceSpec, circular_difference, wrap_degrees
from btfscan.reconstruct._registry import LinearPrepared, Prepared, register_method

PASS_RULES = ("cosine", "mean", "nearest")
#: Azimuths averaged for a θ = 0 target (it has none of its own).
ZERO_AZIMUTHS = np.arange(0.0, 360.0, 15.0)
_THETA_ZERO = 1e-6


@dataclass(frozen=True)
class SliceSamples:
    """One slice's samples sorted by measured φv: their columns in S, φv, and α."""

    columns: NDArray[np.int64]
    phi_v: NDArray[np.float64]
    alpha: float

    def interpolate(self, phi: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Circular-linear interpolation at φv = ``phi``: columns (Q, 2) and weights (Q, 2)."""
        q = wrap_degrees(phi)
        n = self.phi_v.size
        j = (np.searchsorted(self.phi_v, q, side="right") - 1) % n
        k = (j + 1) % n
        gap = wrap_degrees(self.phi_v[k] - self.phi_v[j])
        off = wrap_degrees(q - self.phi_v[j])
        t = np.clip(np.divide(off, gap, out=np.zeros_like(off), where=gap > 1e-9), 0.0, 1.0)
        return np.stack([self.columns[j], self.columns[k]], axis=1), np.stack([1.0 - t, t], axis=1)


def _circular_mean(deg: NDArray[np.float64]) -> float:
    r = np.radians(deg)
    return float(wrap_degrees(np.degrees(np.arctan2(np.sin(r).mean(), np.cos(r).mean()))))


@dataclass(frozen=True)
class ElevationPair:
    axial: SliceSamples
    diagonal: SliceSamples
    theta_i: float  # measured mean elevations of the pair's samples
    theta_v: float
    grid: tuple[int, int]  # (light level, view level), each 0 (low) or 1 (high)


def elevation_pairs(
    directions: NDArray[np.float64], slice_index: NDArray[np.int64], slices: Sequence[SliceSpec]
) -> list[ElevationPair]:
    """Group the samples into the four measured elevation pairs (a 2×2 grid of nominal θi × θv).

    α of each slice is estimated from its samples (circular mean of u or w); it
    equals the SliceSpec's arm offset for nominal directions.
    """
    lights = sorted({s.theta_i for s in slices})
    views = sorted({s.theta_v for s in slices})
    if len(lights) != 2 or len(views) != 2:
        raise BtfscanError(
            f"reconstruction needs slices at two light and two view elevations, got light {lights}, view {views}"
        )
    found: dict[tuple[int, int], dict[SliceKind, SliceSamples]] = {}
    for idx, spec in enumerate(slices):
        sel = np.nonzero(slice_index == idx)[0]
        if sel.size == 0:
            continue
        if sel.size < 2:
            raise BtfscanError(f"slice {idx} ({spec.name}) has {sel.size} sample; at least 2 are needed")
        d = directions[sel]
        order = np.argsort(wrap_degrees(d[:, 3]), kind="stable")
        phi_v = wrap_degrees(d[order, 3])
        if spec.kind is SliceKind.AXIAL:
            alpha = _circular_mean(d[:, 1] - d[:, 3])
        else:
            alpha = _circular_mean(d[:, 1] + d[:, 3])
        key = (lights.index(spec.theta_i), views.index(spec.theta_v))
        if spec.kind in found.setdefault(key, {}):
            raise BtfscanError(f"two {spec.kind.value} slices at θi/θv = {spec.theta_i:g}/{spec.theta_v:g}")
        found[key][spec.kind] = SliceSamples(sel[order].astype(np.int64), phi_v, alpha)
    pairs = []
    for li in range(2):
        for vi in range(2):
            kinds = found.get((li, vi), {})
            missing = [k.value for k in SliceKind if k not in kinds]
            if missing:
                raise BtfscanError(
                    f"no {' and '.join(missing)} slice samples at θi/θv = {lights[li]:g}/{views[vi]:g}; "
                    "reconstruction needs an axial and a diagonal slice for each of the four elevation pairs"
                )
            cols = np.concatenate([kinds[SliceKind.AXIAL].columns, kinds[SliceKind.DIAGONAL].columns])
            pairs.append(
                ElevationPair(
                    kinds[SliceKind.AXIAL],
                    kinds[SliceKind.DIAGONAL],
                    float(directions[cols, 0].mean()),
                    float(directions[cols, 2].mean()),
                    (li, vi),
                )
            )
    return pairs


def pass_weights(delta: NDArray[np.float64], rule: str) -> NDArray[np.float64]:
    """Weight of the first pass for a shift ``delta`` (deg) to it; the second gets 1 − that."""
    if rule == "cosine":
        return np.cos(np.radians(delta) / 2.0) ** 2
    if rule == "mean":
        return np.full_like(delta, 0.5)
    if rule == "nearest":
        a = np.abs(circular_difference(delta, 0.0))
        return np.where(a < 90.0 - 1e-9, 1.0, np.where(a > 90.0 + 1e-9, 0.0, 0.5))
    raise BtfscanError(f"pass rule must be one of {', '.join(PASS_RULES)}, got {rule!r}")


def _two_pass(
    sl: SliceSamples, first: NDArray, w1: NDArray, scale: float = 1.0
) -> tuple[NDArray, NDArray, NDArray]:
    """Entries (rows, cols, vals) of w1·slice(first) + (1 − w1)·slice(first + 180), times scale."""
    q = first.size
    c1, v1 = sl.interpolate(first)
    c2, v2 = sl.interpolate(first + 180.0)
    rows = np.repeat(np.arange(q), 4)
    cols = np.concatenate([c1, c2], axis=1).ravel()
    vals = (np.concatenate([v1 * w1[:, None], v2 * (1.0 - w1)[:, None]], axis=1) * scale).ravel()
    return rows, cols, vals


def stage_a_components(
    pair: ElevationPair, phi_i: NDArray, phi_v: NDArray, n_samples: int, rule: str
) -> dict[str, sp.csr_matrix]:
    """The maps f_D, f_A, f_X (each (Q, S)) of one pair at the queries (φi, φv)."""
    u = wrap_degrees(phi_i - phi_v)
    w = wrap_degrees(phi_i + phi_v)
    a_axial, a_diag = pair.axial.alpha, pair.diagonal.alpha
    q = u.size
    shape = (q, n_samples)
    out = {}
    first = np.mod((a_diag - u) / 2.0, 180.0)  # onto s_D keeping u
    r, c, v = _two_pass(pair.diagonal, first, pass_weights(circular_difference(phi_v, first), rule))
    out["D"] = sp.csr_matrix((v, (r, c)), shape=shape)
    first = np.mod((w - a_axial) / 2.0, 180.0)  # onto s_A keeping w
    r, c, v = _two_pass(pair.axial, first, pass_weights(circular_difference(phi_v, first), rule))
    out["A"] = sp.csr_matrix((v, (r, c)), shape=shape)
    cross = np.full(q, np.mod((a_diag - a_axial) / 2.0, 180.0))
    wx = pass_weights(circular_difference(phi_v, cross), rule)
    ra, ca, va = _two_pass(pair.axial, cross, wx, 0.5)
    rd, cd, vd = _two_pass(pair.diagonal, cross, wx, 0.5)
    out["X"] = sp.csr_matrix(
        (np.concatenate([va, vd]), (np.concatenate([ra, rd]), np.concatenate([ca, cd]))), shape=shape
    )
    return out


@dataclass
class Geometry:
    """Stage (a) queries and the stage-(b) map of a slice set for given targets."""

    pairs: list[ElevationPair]
    phi_i: NDArray[np.float64]  # (U,) distinct query azimuth pairs
    phi_v: NDArray[np.float64]
    stage_b: sp.csr_matrix  # (T, 4U): column p·U + q is pair p at query q


def stage_b_weights(theta: NDArray, lo: float, hi: float, extrapolation: str) -> NDArray[np.float64]:
    """Interpolation parameter t (0 at ``lo``, 1 at ``hi``), clipped for constant extrapolation."""
    if abs(hi - lo) < 1e-9:
        raise BtfscanError(f"the two measured elevations coincide ({lo:g}° and {hi:g}°)")
    t = (theta - lo) / (hi - lo)
    return np.clip(t, 0.0, 1.0) if extrapolation == "constant" else t


def build_geometry(
    directions: NDArray, slice_index: NDArray, slices: Sequence[SliceSpec], targets: NDArray, extrapolation: str
) -> Geometry:
    pairs = elevation_pairs(directions, slice_index, slices)
    n_t = targets.shape[0]
    # expand θ = 0 targets over the azimuths they lack (weights 1/count)
    zi = targets[:, 0] < _THETA_ZERO
    zv = targets[:, 2] < _THETA_ZERO
    nz = ZERO_AZIMUTHS.size
    nl = np.where(zi, nz, 1)
    nv = np.where(zv, nz, 1)
    cnt = nl * nv
    tgt = np.repeat(np.arange(n_t), cnt)
    k = np.arange(tgt.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    nv_e = nv[tgt]
    li, vi = k // nv_e, k % nv_e
    phi_i = np.where(zi[tgt], ZERO_AZIMUTHS[li % nz], targets[tgt, 1])
    phi_v = np.where(zv[tgt], ZERO_AZIMUTHS[vi % nz], targets[tgt, 3])
    weight = 1.0 / cnt[tgt]
    key = np.round(np.stack([wrap_degrees(phi_i), wrap_degrees(phi_v)], axis=1) * 1e6).astype(np.int64)
    key[key == 360_000_000] = 0
    uniq, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    n_u = uniq.shape[0]
    # stage (b): bilinear weights over the 2×2 grid of measured elevation pairs
    th_i = {g: np.mean([p.theta_i for p in pairs if p.grid[0] == g]) for g in (0, 1)}
    th_v = {g: np.mean([p.theta_v for p in pairs if p.grid[1] == g]) for g in (0, 1)}
    ti = stage_b_weights(targets[:, 0], th_i[0], th_i[1], extrapolation)
    tv = stage_b_weights(targets[:, 2], th_v[0], th_v[1], extrapolation)
    rows, cols, vals = [], [], []
    for p_idx, p in enumerate(pairs):
        wi = ti if p.grid[0] == 1 else 1.0 - ti
        wv = tv if p.grid[1] == 1 else 1.0 - tv
        rows.append(tgt)
        cols.append(p_idx * n_u + inverse)
        vals.append(weight * (wi * wv)[tgt])
    stage_b = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_t, len(pairs) * n_u)
    )
    return Geometry(pairs, uniq[:, 0] / 1e6, uniq[:, 1] / 1e6, stage_b)


def stage_a_stack(geom: Geometry, n_samples: int, rule: str) -> dict[str, sp.csr_matrix]:
    """f_D, f_A, f_X over all pairs, stacked: each (4U, S) with row p·U + q."""
    comps = [stage_a_components(p, geom.phi_i, geom.phi_v, n_samples, rule) for p in geom.pairs]
    return {name: sp.vstack([c[name] for c in comps], format="csr") for name in ("D", "A", "X")}


class _SliceMethod:
    """Shared options of the slice methods: ``passes`` is the two-pass rule."""

    handles_cosine = False
    combine: str = "additive"

    def __init__(self, *, passes: str = "cosine"):
        if passes not in PASS_RULES:
            raise BtfscanError(f"pass rule must be one of {', '.join(PASS_RULES)}, got {passes!r}")
        self.passes = passes

    def prepare(
        self,
        *,
        slice_directions: NDArray,
        slice_index: NDArray,
        slices: Sequence[SliceSpec],
        target_directions: NDArray,
        extrapolation: str = "linear",
        cosine: bool = False,
    ) -> Prepared:
        s = slice_directions.shape[0]
        geom = build_geometry(slice_directions, slice_index, slices, target_directions, extrapolation)
        stack = stage_a_stack(geom, s, self.passes)
        if self.combine == "additive":
            a = stack["D"] + stack["A"] - stack["X"]
        elif self.combine == "isotropic":
            a = stack["D"]
        else:
            return MultiplicativePrepared(stack["D"], stack["A"], stack["X"], geom.stage_b)
        m = (geom.stage_b @ a).tocsr()
        m.eliminate_zeros()
        return LinearPrepared(m, clamp=True)


@register_method(
    "additive", linear=True, description="Coons-type blend f_D + f_A - f_X of both slices, bilinear in elevation (default)"
)
class AdditiveMethod(_SliceMethod):
    combine = "additive"


@register_method(
    "multiplicative", linear=False, description="f_D * f_A / f_X of both slices (guarded), bilinear in elevation"
)
class MultiplicativeMethod(_SliceMethod):
    combine = "multiplicative"


@register_method("isotropic", linear=True, description="diagonal slice only, f = f_D (the isotropic baseline)")
class IsotropicMethod(_SliceMethod):
    combine = "isotropic"


class MultiplicativePrepared(Prepared):
    """f = f_D·f_A / f_X per pair (guarded), then the stage-(b) map; processed in column chunks.

    Guard: with e = 1e-6 + rel_floor × (mean of the texel-channel's samples), the
    ratio is (f_A + e)/(f_X + e), capped at ``max_gain``, on values clipped at 0:
    finite, non-negative, and still exact where f_A = f_X (isotropic texels).
    """

    linear = False

    def __init__(self, d, a, x, stage_b, *, chunk: int = 1024, rel_floor: float = 0.02, max_gain: float = 8.0):
        self.d, self.a, self.x = (m.astype(np.float32).tocsr() for m in (d, a, x))
        self.b = stage_b.astype(np.float32).tocsr()
        self.n_targets = self.b.shape[0]
        self.n_samples = self.d.shape[1]
        self.chunk, self.rel_floor, self.max_gain = int(chunk), float(rel_floor), float(max_gain)

    def apply(self, block) -> NDArray[np.float32]:
        x = np.ascontiguousarray(block, dtype=np.float32)
        if x.ndim != 4 or x.shape[0] != self.n_samples:
            raise BtfscanError(f"a texel block must be ({self.n_samples}, h, w, 3), got {x.shape}")
        flat = np.maximum(x.reshape(x.shape[0], -1), 0.0)
        out = np.empty((self.n_targets, flat.shape[1]), dtype=np.float32)
        for c0 in range(0, flat.shape[1], self.chunk):
            xs = flat[:, c0 : c0 + self.chunk]
            floor = 1e-6 + self.rel_floor * xs.mean(axis=0)
            fd = self.d @ xs
            fa = self.a @ xs
            fx = np.maximum(self.x @ xs, 0.0) + floor
            f = np.maximum(fd, 0.0) * np.minimum((np.maximum(fa, 0.0) + floor) / fx, self.max_gain)
            out[:, c0 : c0 + self.chunk] = self.b @ f
        np.maximum(out, 0.0, out=out)
        return out.reshape((self.n_targets,) + x.shape[1:])

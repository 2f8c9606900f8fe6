"""The reconstruction method registry and its front function (paper §III; docs/reconstruction.md).

A method is a class registered under a name::

    @register_method("name", linear=True, description="one line")
    class MyMethod:
        def __init__(self, **options): ...
        def prepare(self, *, slice_directions, slice_index, slices, target_directions,
                    extrapolation="linear", cosine=False) -> Prepared: ...

``prepare`` sees only the geometry (directions, slice membership), never pixel
values; the returned :class:`Prepared` then maps a whole texel block of the
S slice samples, float32 (S, h, w, 3), to the T targets, float32 (T, h, w, 3).
Linear methods return a :class:`LinearPrepared`, whose ``matrix`` is the sparse
(T, S) map and whose ``apply`` is one float32 sparse product on ``block.reshape(S, -1)``.

Cosine handling (docs/reconstruction.md, "Cosine handling") is done here, in the front, for every method:
samples are divided by cos θi of their own light direction before the method
sees them and the outputs multiplied by cos θi of the target light direction
after. For a linear method this folds into the matrix (it stays one map). A
method class that wants to handle the cosine itself sets the class attribute
``handles_cosine = True`` and then receives ``cosine=True`` in ``prepare``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from btfscan._errors import BtfscanError
from btfscan.geometry import SliceSpec, btf_directions

#: Registered methods by name, in registration order.
METHODS: dict[str, type] = {}

EXTRAPOLATIONS = ("linear", "constant")

#: Smallest cosine used when dividing by cos θi (guards grazing directions).
MIN_COSINE = 1e-3


def register_method(name: str, *, linear: bool, description: str) -> Callable[[type], type]:
    """Class decorator: register a reconstruction method under ``name``.

    The class gets the attributes ``method_name``, ``linear`` and ``description``.
    """

    def decorate(cls: type) -> type:
        old = METHODS.get(name)
        if old is not None and old.__qualname__ != cls.__qualname__:
            raise ValueError(f"reconstruction method {name!r} is already registered by {old.__qualname__}")
        cls.method_name = name
        cls.linear = bool(linear)
        cls.description = str(description)
        METHODS[name] = cls
        return cls

    return decorate


def list_methods() -> list[tuple[str, str]]:
    """(name, one-line description) of every registered method."""
    return [(name, getattr(cls, "description", "")) for name, cls in METHODS.items()]


def get_method(name: str) -> type:
    """The method class registered as ``name`` (BtfscanError listing the known ones)."""
    try:
        return METHODS[name]
    except KeyError:
        known = ", ".join(sorted(METHODS)) or "(none)"
        raise BtfscanError(f"unknown reconstruction method {name!r}; known methods: {known}") from None


class Prepared:
    """A method prepared for one geometry: maps texel blocks of samples to targets."""

    linear: bool = False
    #: number of targets T
    n_targets: int = 0
    #: number of samples S
    n_samples: int = 0

    def apply(self, block: NDArray[np.float32]) -> NDArray[np.float32]:  # pragma: no cover - interface
        """float32 (S, h, w, 3) -> float32 (T, h, w, 3)."""
        raise NotImplementedError

    def maps(self, block: NDArray[np.float32]) -> dict[str, NDArray[np.float32]]:
        """Optional extra per-texel maps, name -> float32 (h, w, k); none by default."""
        return {}


def _as_block(block: ArrayLike, n_samples: int) -> NDArray[np.float32]:
    x = np.ascontiguousarray(block, dtype=np.float32)
    if x.ndim != 4 or x.shape[0] != n_samples or x.shape[-1] != 3:
        raise BtfscanError(f"a texel block must be ({n_samples}, h, w, 3), got {x.shape}")
    return x


class LinearPrepared(Prepared):
    """A linear method: one sparse (T, S) matrix, applied to a block by a float32 sparse product
    over its non-zeros only (about 40 of the 240 samples per target), on every core.

    ``clamp`` clips the outputs at 0 (linear extrapolation can overshoot below 0).
    """

    linear = True

    def __init__(self, matrix: sp.spmatrix, *, clamp: bool = True):
        self.matrix = sp.csr_matrix(matrix, dtype=np.float64)
        self.n_targets, self.n_samples = self.matrix.shape
        self.clamp = bool(clamp)
        self._dense: NDArray[np.float32] | None = None
        self._csr32: tuple[NDArray, NDArray, NDArray] | None = None

    @property
    def dense(self) -> NDArray[np.float32]:
        """The matrix as a C-contiguous float32 array (T, S), built on first use."""
        if self._dense is None:
            self._dense = np.ascontiguousarray(self.matrix.toarray(), dtype=np.float32)
        return self._dense

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_dense"] = None  # rebuilt on the worker: the CSR is smaller
        state["_csr32"] = None
        return state

    def apply_rows(self, block: ArrayLike, start: int, stop: int, out: NDArray | None = None, *,
                   threads: int | None = None) -> NDArray[np.float32]:
        """Targets ``start:stop`` only: float32 (stop - start, h, w, 3); ``threads`` (default one per
        core) share the rows."""
        from btfscan.reconstruct._spmm import sparse_rows_product

        x = _as_block(block, self.n_samples)
        s = x.shape[0]
        if not 0 <= start <= stop <= self.n_targets:
            raise BtfscanError(f"target rows {start}..{stop} outside 0..{self.n_targets}")
        shape = (stop - start,) + x.shape[1:]
        direct = out is not None and out.dtype == np.float32 and out.flags.c_contiguous and out.shape == shape
        y = out if direct else np.empty(shape, dtype=np.float32)
        if self._csr32 is None:
            m = self.matrix
            self._csr32 = (m.indptr.astype(np.int64), m.indices.astype(np.int64), m.data.astype(np.float32))
        sparse_rows_product(*self._csr32, x.reshape(s, -1), y.reshape(stop - start, -1), row0=start, clamp=self.clamp,
                            threads=threads)
        if out is not None and not direct:
            out[...] = y
            return out
        return y

    def apply(self, block: ArrayLike) -> NDArray[np.float32]:
        return self.apply_rows(block, 0, self.n_targets)


class CosinePrepared(Prepared):
    """Wraps a non-linear Prepared: divide samples by cos θi, multiply outputs by cos θi."""

    def __init__(self, inner: Prepared, cos_in: NDArray, cos_out: NDArray):
        self.inner = inner
        self.linear = False
        self.n_samples = len(cos_in)
        self.n_targets = len(cos_out)
        self._inv_in = (1.0 / cos_in).astype(np.float32)[:, None, None, None]
        self._out = cos_out.astype(np.float32)[:, None, None, None]

    def _divide(self, block: ArrayLike) -> NDArray[np.float32]:
        return _as_block(block, self.n_samples) * self._inv_in

    def apply(self, block: ArrayLike) -> NDArray[np.float32]:
        y = self.inner.apply(self._divide(block))
        y *= self._out
        return y

    def maps(self, block: ArrayLike) -> dict[str, NDArray[np.float32]]:
        return self.inner.maps(self._divide(block))


def _cosines(theta_deg: NDArray) -> NDArray[np.float64]:
    return np.maximum(np.cos(np.radians(theta_deg)), MIN_COSINE)


def cosine_wrap(prepared: Prepared, slice_directions: NDArray, target_directions: NDArray) -> Prepared:
    """Cosine handling around any Prepared (folded into the matrix of a linear one)."""
    cos_in = _cosines(slice_directions[:, 0])
    cos_out = _cosines(target_directions[:, 0])
    if isinstance(prepared, LinearPrepared):
        m = sp.diags(cos_out) @ prepared.matrix @ sp.diags(1.0 / cos_in)
        return LinearPrepared(m, clamp=prepared.clamp)
    return CosinePrepared(prepared, cos_in, cos_out)


def check_geometry(
    slice_directions: ArrayLike, slice_index: ArrayLike, slices: Sequence[SliceSpec]
) -> tuple[NDArray[np.float64], NDArray[np.int64], list[SliceSpec]]:
    """Validate the slice-set geometry; returns it as arrays."""
    d = np.asarray(slice_directions, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 4:
        raise BtfscanError(f"slice directions must be (S, 4) rows θi, φi, θv, φv, got shape {d.shape}")
    si = np.asarray(slice_index, dtype=np.int64)
    if si.shape != (d.shape[0],):
        raise BtfscanError(f"slice_index must have one entry per sample ({d.shape[0]}), got shape {si.shape}")
    sl = [s if isinstance(s, SliceSpec) else SliceSpec.from_dict(s) for s in slices]
    if si.size and (si.min() < 0 or si.max() >= len(sl)):
        raise BtfscanError(f"slice_index values must lie in 0..{len(sl) - 1}, got {si.min()}..{si.max()}")
    if not np.all(np.isfinite(d)):
        raise BtfscanError("slice directions contain non-finite values")
    return d, si, sl


def prepare(
    method: str = "additive",
    *,
    slice_directions: ArrayLike,
    slice_index: ArrayLike,
    slices: Sequence[SliceSpec],
    target_directions: ArrayLike | None = None,
    extrapolation: str = "linear",
    cosine: bool = False,
    **options: Any,
) -> Prepared:
    """Build the Prepared map of ``method`` for a slice-set geometry (targets default: the 6561 UTIA pairs)."""
    cls = get_method(method)
    if extrapolation not in EXTRAPOLATIONS:
        raise BtfscanError(f"extrapolation must be one of {', '.join(EXTRAPOLATIONS)}, got {extrapolation!r}")
    d, si, sl = check_geometry(slice_directions, slice_index, slices)
    t = btf_directions() if target_directions is None else np.asarray(target_directions, dtype=np.float64)
    if t.ndim != 2 or t.shape[1] != 4:
        raise BtfscanError(f"target directions must be (T, 4), got shape {t.shape}")
    try:
        instance = cls(**options)
    except TypeError as exc:
        raise BtfscanError(f"method {method!r}: bad options {sorted(options)}: {exc}") from None
    own_cosine = bool(getattr(cls, "handles_cosine", False))
    prepared = instance.prepare(
        slice_directions=d,
        slice_index=si,
        slices=sl,
        target_directions=t,
        extrapolation=extrapolation,
        cosine=bool(cosine) if own_cosine else False,
    )
    if cosine and not own_cosine:
        prepared = cosine_wrap(prepared, d, t)
    return prepared


def reconstruct_array(
    samples: ArrayLike,
    *,
    directions: ArrayLike,
    slice_index: ArrayLike,
    slices: Sequence[SliceSpec],
    method: str = "additive",
    extrapolation: str = "linear",
    cosine: bool = False,
    target_directions: ArrayLike | None = None,
    block: int = 64,
    **options: Any,
) -> NDArray[np.float32]:
    """Reconstruct in memory: samples (S, H, W, 3) -> float32 (T, H, W, 3), T = 6561 by default.

    Linear methods run as one sparse product over all texels; others block by block
    (``block`` × ``block`` texels).
    """
    x = np.asarray(samples)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise BtfscanError(f"samples must be (S, H, W, 3), got shape {x.shape}")
    p = prepare(
        method,
        slice_directions=directions,
        slice_index=slice_index,
        slices=slices,
        target_directions=target_directions,
        extrapolation=extrapolation,
        cosine=cosine,
        **options,
    )
    if x.shape[0] != p.n_samples:
        raise BtfscanError(f"{x.shape[0]} sample images for {p.n_samples} directions")
    s, h, w, _ = x.shape
    out = np.empty((p.n_targets, h, w, 3), dtype=np.float32)
    if isinstance(p, LinearPrepared):
        p.apply_rows(x, 0, p.n_targets, out=out)
        return out
    b = max(int(block), 1)
    for r0 in range(0, h, b):
        for c0 in range(0, w, b):
            out[:, r0 : r0 + b, c0 : c0 + b] = p.apply(x[:, r0 : r0 + b, c0 : c0 + b])
    return out

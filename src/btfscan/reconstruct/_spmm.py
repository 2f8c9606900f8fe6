"""Sparse (T, S) map × dense (S, N) samples: the whole cost of a linear method (paper §III;
docs/reconstruction.md).

A linear method's map has about 40 non-zeros in each target row of the S = 240 samples (the two
slices' interpolation and pass weights at the four elevation pairs; θ = 0 targets average more),
so the dense GEMM it replaces does six times the arithmetic. Here each output row is summed from
its non-zeros only, 64 columns (texel-channels) at a time in 64 float32 accumulators that the
compiler keeps in vector registers: per non-zero one broadcast and eight 8-wide multiply-adds from
a run of 64 columns of the samples, packed contiguously first, that stays in cache while every row
is done. The runs of columns are shared among one thread per core (the rows, when there are few
columns; the kernel releases the GIL). Sums run over the non-zeros in column order, so that the
result does not depend on the number of threads.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numba as nb
import numpy as np
from numba.core import config as _numba_config
from numpy.typing import NDArray

#: Columns summed at once (the accumulators below), and the columns of the samples packed and
#: kept in cache while every row is done (240 samples × 64 columns × 4 bytes = 60 KiB).
WIDTH = 64


@nb.njit(cache=True, nogil=True, boundscheck=False, fastmath={"contract"})
def _spmm(indptr, indices, data, x, n_cols, y, row0, n_rows, col0, col1, lo, p):  # pragma: no cover - numba
    # x: the samples (S, n_cols) flattened; y: the output rows (n_rows, n_cols) flattened, of which
    # columns col0..col1 are written (col0 a multiple of WIDTH); values below ``lo`` are raised to
    # it (0 clamps, -inf keeps them); p: scratch of S * WIDTH floats. Each run of WIDTH columns of
    # the samples is packed contiguously into p first (S × WIDTH, 60 KiB: it stays in the first
    # cache levels while every row is summed): read in place, the samples' rows lie n_cols × 4
    # bytes apart, often a multiple of the cache's set stride, and the ~40 rows a target needs
    # evict each other. Unsigned indices: no negative-index wrap-around, so the loads vectorise.
    z = np.float32(0.0)
    ncu = np.uint64(n_cols)
    wu = np.uint64(WIDTH)
    n_s = x.size // n_cols
    for j0 in range(col0, col1, WIDTH):
        w = min(WIDTH, col1 - j0)
        for s in range(n_s):
            src = np.uint64(s) * ncu + np.uint64(j0)
            dst = np.uint64(s) * wu
            for t in range(w):
                p[dst + np.uint64(t)] = x[src + np.uint64(t)]
        if w < WIDTH:  # the last, partial run
            for r in range(n_rows):
                for t in range(w):
                    a = z
                    for k in range(indptr[row0 + r], indptr[row0 + r + 1]):
                        a += data[k] * p[np.uint64(indices[k]) * wu + np.uint64(t)]
                    y[np.uint64(r) * ncu + np.uint64(j0 + t)] = max(a, lo)
            continue
        for r in range(n_rows):
            a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = a8 = a9 = a10 = a11 = a12 = a13 = a14 = a15 = z
            a16 = a17 = a18 = a19 = a20 = a21 = a22 = a23 = a24 = a25 = a26 = a27 = a28 = a29 = a30 = a31 = z
            a32 = a33 = a34 = a35 = a36 = a37 = a38 = a39 = a40 = a41 = a42 = a43 = a44 = a45 = a46 = a47 = z
            a48 = a49 = a50 = a51 = a52 = a53 = a54 = a55 = a56 = a57 = a58 = a59 = a60 = a61 = a62 = a63 = z
            for k in range(indptr[row0 + r], indptr[row0 + r + 1]):
                v = data[k]
                c = np.uint64(indices[k]) * wu
                a0 += v * p[c + np.uint64(0)]; a1 += v * p[c + np.uint64(1)]; a2 += v * p[c + np.uint64(2)]; a3 += v * p[c + np.uint64(3)]
                a4 += v * p[c + np.uint64(4)]; a5 += v * p[c + np.uint64(5)]; a6 += v * p[c + np.uint64(6)]; a7 += v * p[c + np.uint64(7)]
                a8 += v * p[c + np.uint64(8)]; a9 += v * p[c + np.uint64(9)]; a10 += v * p[c + np.uint64(10)]; a11 += v * p[c + np.uint64(11)]
                a12 += v * p[c + np.uint64(12)]; a13 += v * p[c + np.uint64(13)]; a14 += v * p[c + np.uint64(14)]; a15 += v * p[c + np.uint64(15)]
                a16 += v * p[c + np.uint64(16)]; a17 += v * p[c + np.uint64(17)]; a18 += v * p[c + np.uint64(18)]; a19 += v * p[c + np.uint64(19)]
                a20 += v * p[c + np.uint64(20)]; a21 += v * p[c + np.uint64(21)]; a22 += v * p[c + np.uint64(22)]; a23 += v * p[c + np.uint64(23)]
                a24 += v * p[c + np.uint64(24)]; a25 += v * p[c + np.uint64(25)]; a26 += v * p[c + np.uint64(26)]; a27 += v * p[c + np.uint64(27)]
                a28 += v * p[c + np.uint64(28)]; a29 += v * p[c + np.uint64(29)]; a30 += v * p[c + np.uint64(30)]; a31 += v * p[c + np.uint64(31)]
                a32 += v * p[c + np.uint64(32)]; a33 += v * p[c + np.uint64(33)]; a34 += v * p[c + np.uint64(34)]; a35 += v * p[c + np.uint64(35)]
                a36 += v * p[c + np.uint64(36)]; a37 += v * p[c + np.uint64(37)]; a38 += v * p[c + np.uint64(38)]; a39 += v * p[c + np.uint64(39)]
                a40 += v * p[c + np.uint64(40)]; a41 += v * p[c + np.uint64(41)]; a42 += v * p[c + np.uint64(42)]; a43 += v * p[c + np.uint64(43)]
                a44 += v * p[c + np.uint64(44)]; a45 += v * p[c + np.uint64(45)]; a46 += v * p[c + np.uint64(46)]; a47 += v * p[c + np.uint64(47)]
                a48 += v * p[c + np.uint64(48)]; a49 += v * p[c + np.uint64(49)]; a50 += v * p[c + np.uint64(50)]; a51 += v * p[c + np.uint64(51)]
                a52 += v * p[c + np.uint64(52)]; a53 += v * p[c + np.uint64(53)]; a54 += v * p[c + np.uint64(54)]; a55 += v * p[c + np.uint64(55)]
                a56 += v * p[c + np.uint64(56)]; a57 += v * p[c + np.uint64(57)]; a58 += v * p[c + np.uint64(58)]; a59 += v * p[c + np.uint64(59)]
                a60 += v * p[c + np.uint64(60)]; a61 += v * p[c + np.uint64(61)]; a62 += v * p[c + np.uint64(62)]; a63 += v * p[c + np.uint64(63)]
            o = np.uint64(r) * ncu + np.uint64(j0)
            y[o + np.uint64(0)] = max(a0, lo); y[o + np.uint64(1)] = max(a1, lo); y[o + np.uint64(2)] = max(a2, lo); y[o + np.uint64(3)] = max(a3, lo)
            y[o + np.uint64(4)] = max(a4, lo); y[o + np.uint64(5)] = max(a5, lo); y[o + np.uint64(6)] = max(a6, lo); y[o + np.uint64(7)] = max(a7, lo)
            y[o + np.uint64(8)] = max(a8, lo); y[o + np.uint64(9)] = max(a9, lo); y[o + np.uint64(10)] = max(a10, lo); y[o + np.uint64(11)] = max(a11, lo)
            y[o + np.uint64(12)] = max(a12, lo); y[o + np.uint64(13)] = max(a13, lo); y[o + np.uint64(14)] = max(a14, lo); y[o + np.uint64(15)] = max(a15, lo)
            y[o + np.uint64(16)] = max(a16, lo); y[o + np.uint64(17)] = max(a17, lo); y[o + np.uint64(18)] = max(a18, lo); y[o + np.uint64(19)] = max(a19, lo)
            y[o + np.uint64(20)] = max(a20, lo); y[o + np.uint64(21)] = max(a21, lo); y[o + np.uint64(22)] = max(a22, lo); y[o + np.uint64(23)] = max(a23, lo)
            y[o + np.uint64(24)] = max(a24, lo); y[o + np.uint64(25)] = max(a25, lo); y[o + np.uint64(26)] = max(a26, lo); y[o + np.uint64(27)] = max(a27, lo)
            y[o + np.uint64(28)] = max(a28, lo); y[o + np.uint64(29)] = max(a29, lo); y[o + np.uint64(30)] = max(a30, lo); y[o + np.uint64(31)] = max(a31, lo)
            y[o + np.uint64(32)] = max(a32, lo); y[o + np.uint64(33)] = max(a33, lo); y[o + np.uint64(34)] = max(a34, lo); y[o + np.uint64(35)] = max(a35, lo)
            y[o + np.uint64(36)] = max(a36, lo); y[o + np.uint64(37)] = max(a37, lo); y[o + np.uint64(38)] = max(a38, lo); y[o + np.uint64(39)] = max(a39, lo)
            y[o + np.uint64(40)] = max(a40, lo); y[o + np.uint64(41)] = max(a41, lo); y[o + np.uint64(42)] = max(a42, lo); y[o + np.uint64(43)] = max(a43, lo)
            y[o + np.uint64(44)] = max(a44, lo); y[o + np.uint64(45)] = max(a45, lo); y[o + np.uint64(46)] = max(a46, lo); y[o + np.uint64(47)] = max(a47, lo)
            y[o + np.uint64(48)] = max(a48, lo); y[o + np.uint64(49)] = max(a49, lo); y[o + np.uint64(50)] = max(a50, lo); y[o + np.uint64(51)] = max(a51, lo)
            y[o + np.uint64(52)] = max(a52, lo); y[o + np.uint64(53)] = max(a53, lo); y[o + np.uint64(54)] = max(a54, lo); y[o + np.uint64(55)] = max(a55, lo)
            y[o + np.uint64(56)] = max(a56, lo); y[o + np.uint64(57)] = max(a57, lo); y[o + np.uint64(58)] = max(a58, lo); y[o + np.uint64(59)] = max(a59, lo)
            y[o + np.uint64(60)] = max(a60, lo); y[o + np.uint64(61)] = max(a61, lo); y[o + np.uint64(62)] = max(a62, lo); y[o + np.uint64(63)] = max(a63, lo)


_COMPILE_LOCK = threading.Lock()
_CALL_LOCK = threading.Lock()
_SIGNATURE = (
    "void(int64[::1], int64[::1], float32[::1], float32[::1], int64, float32[::1], int64, int64, int64, int64, float32,"
    " float32[::1])"
)
_compiled = False


def _kernel():
    """The kernel, compiled (or loaded from numba's cache) on first use with LLVM's SLP
    vectoriser on, which turns the accumulators into vector registers (numba leaves it off)."""
    global _compiled
    if not _compiled:
        with _COMPILE_LOCK:
            if not _compiled:
                old = _numba_config.SLP_VECTORIZE
                _numba_config.SLP_VECTORIZE = 1
                try:
                    _spmm.compile(_SIGNATURE)
                finally:
                    _numba_config.SLP_VECTORIZE = old
                _compiled = True
    return _spmm


def sparse_rows_product(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int64],
    data: NDArray[np.float32],
    x: NDArray[np.float32],
    out: NDArray[np.float32],
    *,
    row0: int = 0,
    clamp: bool = True,
    threads: int | None = None,
) -> NDArray[np.float32]:
    """``out = max(M[row0 : row0 + len(out)] @ x, 0)`` for a CSR matrix ``M`` (``indptr``, ``indices``, ``data``).

    ``x`` is float32 (S, N) and ``out`` float32 (R, N), both C-contiguous; without ``clamp``
    negative values are kept. ``threads`` (default: one per core) share the rows; calls from
    several threads run one at a time.

    >>> import scipy.sparse as sp
    >>> m = sp.csr_matrix(np.array([[0.5, 0.0, 0.5], [0.0, -1.0, 0.0]], dtype=np.float32))
    >>> x = np.arange(6, dtype=np.float32).reshape(3, 2)
    >>> r = sparse_rows_product(m.indptr.astype(np.int64), m.indices.astype(np.int64), m.data, x,
    ...                         np.empty((2, 2), np.float32))
    >>> r.tolist() == [[2.0, 3.0], [0.0, 0.0]]  # the second row is clamped at zero
    True
    """
    if not (x.flags.c_contiguous and out.flags.c_contiguous and x.dtype == np.float32 and out.dtype == np.float32):
        raise ValueError("x and out must be C-contiguous float32")
    n_rows, n_cols = out.shape[0], x.shape[1]
    if out.ndim != 2 or out.shape[1] != n_cols or row0 < 0 or row0 + n_rows > indptr.size - 1:
        raise ValueError(f"out {out.shape} does not match x {x.shape} and rows {row0}..{row0 + n_rows}")
    kernel = _kernel()
    lo = np.float32(0.0 if clamp else -np.inf)
    xf, yf = x.reshape(-1), out.reshape(-1)
    if n_rows == 0 or n_cols == 0:
        return out
    n = max(1, int(threads or os.cpu_count() or 1))
    if n_cols >= n * WIDTH:  # each thread its own runs of columns (and its own packed samples), all rows
        runs = -(-n_cols // WIDTH)
        cuts = [min(n_cols, WIDTH * (runs * i // n)) for i in range(n + 1)]
        parts = [(0, n_rows, cuts[i], cuts[i + 1]) for i in range(n)]
    else:  # few columns: each thread its own rows
        n = max(1, min(n, n_rows // 64 or 1))
        parts = [(n_rows * i // n, n_rows * (i + 1) // n, 0, n_cols) for i in range(n)]
    n_s = x.shape[0]

    def part(i: int) -> None:
        a, b, c0, c1 = parts[i]
        scratch = np.empty(n_s * WIDTH, dtype=np.float32)
        kernel(indptr, indices, data, xf, n_cols, yf[a * n_cols : b * n_cols], int(row0 + a), b - a, c0, c1, lo,
               scratch)

    with _CALL_LOCK:
        if n == 1:
            part(0)
        else:  # the kernel releases the GIL: one thread per core
            with ThreadPoolExecutor(max_workers=n) as pool:
                list(pool.map(part, range(n)))
    return out

"""Grünwald-Letnikov fractional derivative with a short memory, for three joints at once.

    D^alpha e(t_k) ~ T^(-alpha) * sum_{j=0..N} w_j e(t_k - j T),
    w_0 = 1,  w_j = w_(j-1) * (1 - (alpha + 1) / j)      (= (-1)^j C(alpha, j))

N is the memory length in samples (short-memory principle: samples older than N T are forgotten).

Implementation: a ring buffer of length 2 (N + 1) per joint, each sample written twice (at i and at
i + N + 1) while the write index i runs *down*. The N + 1 most recent samples, newest first, are then
always the contiguous slice buf[:, i : i + N + 1], and one tick is one matrix-vector product of that
(3, N + 1) slice with the weights (pre-scaled by T^-alpha). No allocation per tick.

The push and the product are one numba-compiled function, `fractional_push`, over the arrays of
`FractionalDerivative.kernel_state` (FO-ASTSMC calls it from its own compiled update). The product is
BLAS's dgemv on the strided slice, the very call numpy's matmul made on it before (one order for every
signal; with one order per signal, ddot per row as numpy's dot did), reached through numba's own BLAS
wrapper (scipy's OpenBLAS, numba's route to BLAS): the same summation order, so the same floats to the
last bit. A plain loop would sum in another order (about 1e-15 apart).

Start-up: `reset(e0)` pre-fills the whole history with e0, as if the error had been constant before
t = 0. Without it the first sample alone would contribute e0 T^-alpha (about 500 e0 for alpha = 0.9,
T = 1 ms). With it, a constant still gives the short-memory truncation error
T^-alpha * sum_{j<=N} w_j = T^-alpha Gamma(N+1-alpha) / (Gamma(1-alpha) Gamma(N+1)), i.e. about
0.105 per unit of e0 for alpha = 0.9, T = 1 ms, N = 1000 (the exact value would be 0).
`reset(e0, prefill=False)` keeps a zero history instead (the Riemann-Liouville convention, used by the
known-answer tests).
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic
from numba.np.linalg import check_blas_return, ensure_blas, make_constant_slot

from exhil_lib.jit_cache import forget_unloadable_caches

forget_unloadable_caches(__file__)     # a cache written before a class it names moved

# slots of the index array (int64)
FD_START = 0      # i: buf[:, i : i + N + 1] is the history, newest first
FD_UNIFORM = 1    # 1: one order for every signal (one dgemv), 0: one order per signal (one ddot each)


def gl_weights(alpha: float, memory: int) -> np.ndarray:
    """The N + 1 Grünwald-Letnikov weights w_0 .. w_N (unscaled), (-1)^j binomial(alpha, j)."""
    w = np.empty(memory + 1)
    w[0] = 1.0
    for j in range(1, memory + 1):
        w[j] = w[j - 1] * (1.0 - (alpha + 1.0) / j)
    return w


def truncation_residual(alpha: float, memory: int, period: float) -> float:
    """D^alpha of a unit constant with a pre-filled history: the short-memory error (exact is 0)."""
    return period ** (-alpha) * math.exp(math.lgamma(memory + 1 - alpha) - math.lgamma(1 - alpha)
                                         - math.lgamma(memory + 1))


class FractionalDerivative:
    """D^alpha of n signals (default 3: boom, arm, bucket) sampled every `period` seconds.

    alpha: order, 0 < alpha < 1, a scalar or one per signal (-); memory: N, samples (int).
    Units: the output is [signal unit] / s^alpha.
    `kernel_state` = (buf (n, 2 (N + 1)), weights (n, N + 1), index (FD_* slots), value (n,)).
    """

    def __init__(self, alpha, memory: int, period: float, n: int = 3):
        if memory < 1:
            raise ValueError("memory must be at least 1 sample")
        if period <= 0.0:
            raise ValueError("period must be positive")
        a = np.broadcast_to(np.asarray(alpha, dtype=float), (n,)).copy()
        if np.any(a <= 0.0) or np.any(a >= 1.0):
            raise ValueError(f"fractional order must be in (0, 1), got {a}")
        self.alpha = a
        self.memory = int(memory)
        self.period = float(period)
        self.n = n
        m = self.memory + 1
        uniform = bool(np.all(a == a[0]))
        # one row of weights per signal (equal rows for one order), pre-scaled by T^-alpha
        self.weights = np.stack([gl_weights(x, self.memory) * period ** (-x) for x in a])     # (n, N+1)
        self._buf = np.zeros((n, 2 * m))
        self._index = np.array([0, 1 if uniform else 0], dtype=np.int64)
        self.value = np.zeros(n)  # last D^alpha, overwritten in place
        self.kernel_state = (self._buf, self.weights, self._index, self.value)

    def reset(self, e0=0.0, prefill: bool = True) -> None:
        """Start afresh: history = e0 (broadcast to n) if prefill, else zero."""
        e0 = np.broadcast_to(np.asarray(e0, dtype=float), (self.n,))
        fractional_restart(self._buf, self._index, self.value, np.ascontiguousarray(e0), prefill)

    def update(self, e) -> np.ndarray:
        """Push one sample (n floats: a list or an array) and return D^alpha at this sample.

        The result is the array `self.value`, overwritten by the next call.
        """
        if e.__class__ is not np.ndarray or e.dtype is not _FLOAT64 or not e.flags.c_contiguous:
            e = np.ascontiguousarray(e, dtype=np.float64)
        fractional_push(self._buf, self.weights, self._index, self.value, e)
        return self.value


_FLOAT64 = np.dtype(np.float64)


@njit(cache=True, nogil=True)
def fractional_push(buf, weights, index, value, e):
    """Push the sample e (n,) into the history and write D^alpha e into value (n,)."""
    m = weights.shape[1]
    i = index[FD_START] - 1
    if i < 0:
        i = m - 1
    index[FD_START] = i
    for r in range(buf.shape[0]):
        x = e[r]
        buf[r, i] = x
        buf[r, i + m] = x
    if index[FD_UNIFORM] != 0:
        _gemv_rows(buf, i, m, weights[0], value)          # value = buf[:, i:i+m] @ w
    else:
        for r in range(buf.shape[0]):
            value[r] = _dot_row(buf[r], i, m, weights[r])   # buf[r, i:i+m] . w_r


@njit(cache=True, nogil=True)
def fractional_restart(buf, index, value, e0, prefill):
    """reset(e0, prefill): the history e0 (as if constant before t = 0) or zero, D^alpha zero."""
    for r in range(buf.shape[0]):
        x = e0[r] if prefill else 0.0
        for j in range(buf.shape[1]):
            buf[r, j] = x
        value[r] = 0.0
    index[FD_START] = 0


# BLAS without a copy: numba's np.dot copies a strided matrix into a fresh contiguous one (an allocation
# each call); these call numba's wrappers of BLAS (numba_xxgemv, numba_xxdot) on the slice in place, with
# its leading dimension, as numpy's matmul and dot called cblas on it.
_LL_CHAR = ir.IntType(8)
_LL_VOID_P = _LL_CHAR.as_pointer()


@intrinsic
def _gemv_rows(typingctx, a, start, m, x, y):
    """y[r] = sum_j a[r, start + j] x[j], j < m, for every row r of the C-contiguous 2-D float64 a (dgemv)."""
    if not (isinstance(a, types.Array) and a.ndim == 2 and a.layout == "C" and a.dtype == types.float64):
        return None
    sig = types.void(a, types.intp, types.intp, x, y)

    def codegen(context, builder, sig, args):
        ensure_blas()
        arr = context.make_array(sig.args[0])(context, builder, args[0])
        xv = context.make_array(sig.args[3])(context, builder, args[3])
        yv = context.make_array(sig.args[4])(context, builder, args[4])
        rows = cgutils.unpack_tuple(builder, arr.shape)[0]
        lda = cgutils.unpack_tuple(builder, arr.shape)[1]          # C-contiguous: the row length
        data = builder.gep(arr.data, [args[1]])                    # &a[0, start]
        fnty = ir.FunctionType(ir.IntType(32), [_LL_CHAR, _LL_CHAR, cgutils.intp_t, cgutils.intp_t,
                                                _LL_VOID_P, _LL_VOID_P, cgutils.intp_t,
                                                _LL_VOID_P, _LL_VOID_P, _LL_VOID_P])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "numba_xxgemv")
        alpha = make_constant_slot(context, builder, types.float64, 1.0)
        beta = make_constant_slot(context, builder, types.float64, 0.0)
        # column-major view: a (m x rows) matrix with leading dimension lda, transposed: y = A^T x
        res = builder.call(fn, (ir.Constant(_LL_CHAR, ord("d")), ir.Constant(_LL_CHAR, ord("t")), args[2], rows,
                                builder.bitcast(alpha, _LL_VOID_P), builder.bitcast(data, _LL_VOID_P), lda,
                                builder.bitcast(xv.data, _LL_VOID_P), builder.bitcast(beta, _LL_VOID_P),
                                builder.bitcast(yv.data, _LL_VOID_P)))
        check_blas_return(context, builder, res)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _dot_row(typingctx, a, start, m, x):
    """sum_j a[start + j] x[j], j < m, for the contiguous 1-D float64 a and x (ddot)."""
    if not (isinstance(a, types.Array) and a.ndim == 1 and a.layout == "C" and a.dtype == types.float64):
        return None
    sig = types.float64(a, types.intp, types.intp, x)

    def codegen(context, builder, sig, args):
        ensure_blas()
        arr = context.make_array(sig.args[0])(context, builder, args[0])
        xv = context.make_array(sig.args[3])(context, builder, args[3])
        out = cgutils.alloca_once(builder, context.get_value_type(types.float64))
        fnty = ir.FunctionType(ir.IntType(32), [_LL_CHAR, _LL_CHAR, cgutils.intp_t,
                                                _LL_VOID_P, _LL_VOID_P, _LL_VOID_P])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "numba_xxdot")
        res = builder.call(fn, (ir.Constant(_LL_CHAR, ord("d")), ir.Constant(_LL_CHAR, 0), args[2],
                                builder.bitcast(builder.gep(arr.data, [args[1]]), _LL_VOID_P),
                                builder.bitcast(xv.data, _LL_VOID_P), builder.bitcast(out, _LL_VOID_P)))
        check_blas_return(context, builder, res)
        return builder.load(out)

    return sig, codegen

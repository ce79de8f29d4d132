"""Arrays handed to a compiled kernel as one int64 table of their addresses (numba.carray), for a node's
call from Python on its tick.

numba unboxes every array argument of a call from Python (a memory-info record made and freed, the array
object read: some 75 ns an array hot, several times that right after a real-time wait). A kernel over many
arrays is cheaper called with one table of their addresses and shapes, made once before the loop
(`address_table`); inside, `view_f` / `view_F` / `view_i` view the same memory. The arrays must live and
stay where they are while the table is used (their owner keeps them and writes them in place, and makes a
new table when it replaces one). The same technique as gateway/tick.py's.

    table = address_table(arrays)           # before the loop; layout(arrays) says whether they fit
    kernel(table, ...)                      # @njit: a = view_f(table, 0); m = view_F(table, 1); ...
"""

from __future__ import annotations

import numpy as np
from numba import carray, njit, types
from numba.core import cgutils
from numba.extending import intrinsic

# an array's kind in a layout: f8 1-D, f8 2-D, i8 1-D
_KINDS = {("f", 1): "f", ("f", 2): "F", ("i", 1): "i"}


def layout(arrays) -> str | None:
    """The kinds of `arrays` (f, F, i), or None when one is not a C-contiguous, aligned, writeable float64
    or int64 array of one or two dimensions."""
    out = []
    for a in arrays:
        if not isinstance(a, np.ndarray) or a.dtype.kind not in "fi" or a.dtype.itemsize != 8 or \
                not (a.flags.c_contiguous and a.flags.aligned and a.flags.writeable) or a.dtype.byteorder not in "=|<":
            return None
        kind = _KINDS.get((a.dtype.kind, a.ndim))
        if kind is None:
            return None
        out.append(kind)
    return "".join(out)


def address_table(arrays) -> np.ndarray:
    """(n, 3) int64: each array's address, rows and columns (0 for one dimension)."""
    return np.array([[a.ctypes.data, a.shape[0], a.shape[1] if a.ndim == 2 else 0] for a in arrays], dtype=np.int64)


@intrinsic
def _pointer(typingctx, address):
    """The integer `address` as a pointer (for numba.carray)."""
    if not isinstance(address, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)
    return types.voidptr(address), codegen


@njit(nogil=True, inline="always")
def view_f(table, r):
    """Row r of `table` as a float64 array of one dimension."""
    return carray(_pointer(table[r, 0]), (table[r, 1],), np.float64)


@njit(nogil=True, inline="always")
def view_F(table, r):
    """Row r of `table` as a float64 array of two dimensions."""
    return carray(_pointer(table[r, 0]), (table[r, 1], table[r, 2]), np.float64)


@njit(nogil=True, inline="always")
def view_i(table, r):
    """Row r of `table` as an int64 array of one dimension."""
    return carray(_pointer(table[r, 0]), (table[r, 1],), np.int64)

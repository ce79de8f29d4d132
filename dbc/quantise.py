"""What a signal's value becomes on the bus, as one compiled function: the same float operations as
cantools' encode and decode (raw = round((v - offset) / scale); v' = raw * scale + offset), clamped to
the signal's range, with the profile's [scaling] factor f around them. `BusContract.quantiser(role)`
(dbc/codec.py) gives it for one role; the bus-free simulation's compiled loop calls it with the same
parameters (`BusContract.quantiser_params`)."""

from __future__ import annotations

import numpy as np
from numba import njit

# the parameters of one role's quantisation (BusContract.quantiser_params)
Q_KIND, Q_LO, Q_HI, Q_SCALE, Q_OFFSET, Q_FACTOR = range(6)
KIND_LINEAR, KIND_FLOAT = 0, 1


def quantiser_params(kind: int, lo: float, hi: float, scale: float, offset: float, factor) -> np.ndarray:
    """factor None: no [scaling] (the value is the signal's own)."""
    return np.array([kind, lo, hi, scale, offset, np.nan if factor is None else factor], dtype=np.float64)


@njit(cache=True, nogil=True)
def quantise(q, v):
    """The value `v` as the receiver decodes it (q: quantiser_params)."""
    f = q[Q_FACTOR]
    scaled = f == f                      # not NaN: the profile scales this role
    if scaled:
        v = v * f
    lo, hi = q[Q_LO], q[Q_HI]
    v = lo if v < lo else (hi if v > hi else v)
    if q[Q_KIND] == KIND_LINEAR:
        scale, offset = q[Q_SCALE], q[Q_OFFSET]
        v = np.rint((v - offset) / scale) * scale + offset     # Python's round: half to even, as rint
    return v / f if scaled else v

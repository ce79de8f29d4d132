"""The fast path's decoder (dbc/fastpath.py) as data, for compiled code: a message's layout for two roles in
one float64 array, and a numba function that decodes a payload with it.

    plan = decode_plan(codec, [position_role, status_role])   # set-up; None: not covered (keep the fast path)
    code, counter, v0, v1 = decode_pair(plan, data)           # inside a kernel: code 0, BAD_LENGTH or BAD_CRC

Why: a node reads a few frames a tick, and each frame through the Python decoder and then a compiled check
is two calls with their overheads (the gateway's position frame: 2 µs); decoded inside the check's own
kernel it is one call over the payload's bytes. The arithmetic is the fast path's, operation for
operation (the length, AUTOSAR profile 2's CRC or the J1939 checksum, the counter, each signal's bits,
raw * scale + offset, the role's factor), so the values are cantools' own: hil_tests/test_frame_kernel.py
holds `decode_pair` equal to the fast path's decoder for every message of every shipped DBC, on random
payloads, good and bad. A message the fast path does not cover (dbc/fastpath.py `_covered`) has no plan.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from dbc.e2e import _CRC8H2F_TABLE, Scheme
from dbc.fastpath import BAD_CRC, BAD_LENGTH, _covered
from exhil_lib.jit_cache import forget_unloadable_caches

forget_unloadable_caches(__file__)     # a cache this interpreter cannot read is compiled afresh

# the plan's slots: the message, then each role's signal (ROLE_SLOTS each, from P_ROLES)
P_LENGTH, P_SCHEME, P_DATA_ID, P_CHECK_BYTE, P_FRAME_ID, P_COUNTER_START, P_COUNTER_BITS, P_ROLE_COUNT = range(8)
P_ROLES = 8
R_START, R_BITS, R_SIGNED, R_SCALE, R_OFFSET, R_FACTOR = range(6)
ROLE_SLOTS = 6
MAX_ROLES = 2
PLAN_SIZE = P_ROLES + ROLE_SLOTS * MAX_ROLES
SCHEME_NONE, SCHEME_P2, SCHEME_J1939 = 0.0, 1.0, 2.0
NO_COUNTER = -1          # decode_pair's counter of a message that carries none

CRC_TABLE = np.array(_CRC8H2F_TABLE, dtype=np.int64)


def decode_plan(codec, roles: list[str]) -> np.ndarray | None:
    """The plan of `codec`'s message for one or two of its roles (the second may be None: read as 0), or
    None where the fast path does not cover the message."""
    if not _covered(codec) or not 1 <= len(roles) <= MAX_ROLES:
        return None
    m, e2e = codec.message, codec.e2e
    sigs = {s.name: s for s in m.signals}
    plan = np.zeros(PLAN_SIZE)
    plan[P_LENGTH], plan[P_FRAME_ID] = m.length, m.frame_id
    plan[P_SCHEME] = {Scheme.AUTOSAR_P2: SCHEME_P2, Scheme.J1939: SCHEME_J1939}.get(e2e.scheme, SCHEME_NONE)
    plan[P_DATA_ID] = e2e.data_id or 0
    plan[P_CHECK_BYTE] = e2e.checksum_byte if e2e.scheme is Scheme.J1939 else 0
    if e2e.counter_signal:
        cs = sigs[e2e.counter_signal]
        plan[P_COUNTER_START], plan[P_COUNTER_BITS] = cs.start, cs.length
    plan[P_ROLE_COUNT] = sum(r is not None for r in roles)
    for k, role in enumerate(roles):
        if role is None:
            continue
        if role not in codec.roles:
            raise KeyError(f"{codec.name} carries no role {role!r}")
        s = sigs[codec.roles[role]]
        at = P_ROLES + ROLE_SLOTS * k
        plan[at + R_START], plan[at + R_BITS], plan[at + R_SIGNED] = s.start, s.length, s.is_signed
        plan[at + R_SCALE], plan[at + R_OFFSET] = s.scale, s.offset
        plan[at + R_FACTOR] = codec.scales.get(role, 0.0)     # 0: none (the role is the signal's value)
    return plan


@njit(nogil=True, inline="always")
def _field(w, plan, at):
    bits = int(plan[at + R_BITS])
    mask = -1 if bits == 64 else (1 << bits) - 1
    raw = (w >> int(plan[at + R_START])) & mask
    if plan[at + R_SIGNED] != 0.0:
        sb = 1 << (bits - 1)
        raw = (raw ^ sb) - sb
    v = raw * plan[at + R_SCALE] + plan[at + R_OFFSET]
    f = plan[at + R_FACTOR]
    return v / f if f != 0.0 else v


@njit(nogil=True, inline="always")
def decode_pair(plan, data):
    """(code, counter, value of the first role, of the second): code 0, or BAD_LENGTH (the values then 0),
    or BAD_CRC; counter NO_COUNTER where the message carries none; a role the plan has not: 0."""
    n = len(data)
    if n != int(plan[P_LENGTH]):
        return BAD_LENGTH, NO_COUNTER, 0.0, 0.0
    scheme = plan[P_SCHEME]
    if scheme == SCHEME_P2:              # CRC8H2F over bytes 1.. and the data ID, in byte 0
        crc = CRC_TABLE[255 ^ data[1]] if n > 1 else 255
        for b in range(2, n):
            crc = CRC_TABLE[crc ^ data[b]]
        if data[0] != CRC_TABLE[crc ^ (int(plan[P_DATA_ID]) & 255)] ^ 255:
            return BAD_CRC, NO_COUNTER, 0.0, 0.0
    elif scheme == SCHEME_J1939:         # dbc/e2e.py j1939_checksum, in the checksum byte's high nibble
        cb = int(plan[P_CHECK_BYTE])
        total = 0
        for b in range(n):
            total += (data[b] & 15) if b == cb else data[b]
        fid = int(plan[P_FRAME_ID])
        total += (fid & 255) + ((fid >> 8) & 255) + ((fid >> 16) & 255) + ((fid >> 24) & 255)
        if (data[cb] >> 4) != ((((total >> 6) & 3) + (total >> 3) + total) & 7):
            return BAD_CRC, NO_COUNTER, 0.0, 0.0
    w = 0
    for b in range(n):
        w |= np.int64(data[b]) << (8 * b)
    counter = NO_COUNTER
    cbits = int(plan[P_COUNTER_BITS])
    if cbits > 0:
        counter = (w >> int(plan[P_COUNTER_START])) & ((1 << cbits) - 1)
    v0 = _field(w, plan, P_ROLES)
    v1 = _field(w, plan, P_ROLES + ROLE_SLOTS) if plan[P_ROLE_COUNT] > 1.0 else 0.0
    return 0, counter, v0, v1

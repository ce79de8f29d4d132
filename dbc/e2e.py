"""End-to-end protection: CRC and rolling counter, applied and checked in one place.

Schemes (named in the profile's [e2e] table, per message):

- ``autosar-p2``: AUTOSAR E2E profile 2. CRC8H2F (poly 0x2F, init 0xFF, xor-out 0xFF) over payload
  bytes 1..n-1 followed by the data ID, stored in byte 0; 4-bit counter in the low nibble of byte 1.
  One data ID per message (the DBC attribute ``E2EDataId``), i.e. a 16-entry data-ID list with all
  entries equal. This is exactly ``cantools.autosar.end_to_end.compute_profile2_crc(payload, data_id)``;
  we compute it with a 256-entry table because cantools' CRC (via crccheck) costs ~9 us per frame and
  a 1 kHz node handles several frames a tick. hil_tests check the two agree on random payloads.
- ``j1939-checksum``: the J1939-71 message checksum of TSC1 (SPN 4207, "Message Checksum") with its
  rolling counter (SPN 4206, "Message Counter") in one byte: counter in the low nibble (bits 1-4),
  checksum in the high nibble (bits 5-8), byte 8 in TSC1 (the profile's ``checksum_byte``; default the
  last byte). J1939-71 defines it as
      Checksum = Byte1 + ... + Byte7 + (counter & 0x0F) + the four bytes of the 29-bit identifier
      Message Checksum = (((Checksum >> 6) & 0x03) + (Checksum >> 3) + Checksum) & 0x07
  i.e. a 3-bit value (0..7) in the 4-bit field. For frames shorter or longer than TSC1's 8 bytes, the
  sum runs over every data byte but the checksum byte (as proprietary messages that reuse SPN 4207 do).
  Deviation from TSC1: the counter runs 0..15 (TSC1 counts 0..7 and reserves 8..14), so that every
  scheme shares the receivers' 4-bit `SequenceChecker`.
- ``none``: no protection (for frames of foreign hardware that have none).

Receiver side: `SequenceChecker` classifies each new counter as in AUTOSAR (OK, REPEATED, OK with some
lost frames, WRONG_SEQUENCE).
"""

from __future__ import annotations

import enum
import math

import numpy as np
from numba import njit

from exhil_lib.jit_cache import forget_unloadable_caches

forget_unloadable_caches(__file__)     # a cache this interpreter cannot read is compiled afresh

CRC8H2F_POLY = 0x2F


def _make_crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8H2F_TABLE = _make_crc8_table(CRC8H2F_POLY)


def crc8h2f(data: bytes | bytearray, initial: int = 0xFF) -> int:
    """CRC-8 with polynomial 0x2F (AUTOSAR CRC8H2F): init 0xFF, no reflection, xor-out 0xFF."""
    crc = initial
    table = _CRC8H2F_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ 0xFF


def profile2_crc(payload: bytes | bytearray, data_id: int) -> int:
    """CRC of an AUTOSAR profile 2 frame: over bytes 1.. of the payload, then the data ID."""
    crc = 0xFF
    table = _CRC8H2F_TABLE
    for i in range(1, len(payload)):
        crc = table[crc ^ payload[i]]
    crc = table[crc ^ (data_id & 0xFF)]
    return crc ^ 0xFF


def j1939_checksum(payload: bytes | bytearray, frame_id: int, checksum_byte: int) -> int:
    """J1939-71 message checksum (SPN 4207, as in TSC1), 0..7: the data bytes other than the checksum
    byte, plus the counter (the low nibble of the checksum byte), plus the four bytes of the identifier;
    folded as (((sum >> 6) & 0x03) + (sum >> 3) + sum) & 0x07."""
    total = 0
    for i, b in enumerate(payload):
        total += (b & 0x0F) if i == checksum_byte else b
    total += (frame_id & 0xFF) + ((frame_id >> 8) & 0xFF) + ((frame_id >> 16) & 0xFF) + ((frame_id >> 24) & 0xFF)
    return (((total >> 6) & 0x03) + (total >> 3) + total) & 0x07


class Scheme(str, enum.Enum):
    AUTOSAR_P2 = "autosar-p2"
    J1939 = "j1939-checksum"
    NONE = "none"


class SequenceStatus(enum.IntEnum):
    """Receiver's verdict on a frame's counter (AUTOSAR E2E_P02 check status, simplified)."""

    INITIAL = 0          # first frame seen (or the first after a silence): a new sequence starts
    OK = 1               # counter advanced by one
    OK_SOME_LOST = 2     # advanced by 2 .. max_delta: some frames were lost, within tolerance
    REPEATED = 3         # same counter again: no new data
    WRONG_SEQUENCE = 4   # jumped further than max_delta (or went backwards)


# SequenceChecker.kernel_state = (ints, floats), written in place by sequence_check:
#   ints   int64 [Q_LAST, Q_HAS_LAST, Q_MODULO, Q_MAX_DELTA]: the last counter (if Q_HAS_LAST), the constants
#   floats float64 [Q_LAST_TIME, Q_RESYNC_AFTER]: when the last frame came; the silence that starts a new
#          sequence (+inf: never, resync_after None)
Q_LAST, Q_HAS_LAST, Q_MODULO, Q_MAX_DELTA = range(4)
Q_LAST_TIME, Q_RESYNC_AFTER = range(2)


@njit(cache=True, nogil=True)
def sequence_check(state, counter: int, now: float) -> int:
    """The SequenceStatus (as an int) of a frame's counter after the last one; `now` NaN: without time (no
    resync after a silence)."""
    q, t = state
    had, last = q[Q_HAS_LAST], q[Q_LAST]
    q[Q_LAST] = counter
    q[Q_HAS_LAST] = 1
    if not math.isnan(now):
        gap = now - t[Q_LAST_TIME]
        t[Q_LAST_TIME] = now
        if gap > t[Q_RESYNC_AFTER]:
            return INITIAL
    if had == 0:
        return INITIAL
    m = q[Q_MODULO]
    delta = (counter - last) % m
    if delta == 0:
        return REPEATED
    if delta == 1:
        return OK
    if delta <= q[Q_MAX_DELTA]:
        return OK_SOME_LOST
    return WRONG_SEQUENCE


INITIAL, OK, OK_SOME_LOST = int(SequenceStatus.INITIAL), int(SequenceStatus.OK), int(SequenceStatus.OK_SOME_LOST)
REPEATED, WRONG_SEQUENCE = int(SequenceStatus.REPEATED), int(SequenceStatus.WRONG_SEQUENCE)
_STATUS = tuple(SequenceStatus)


class SequenceChecker:
    """Tracks the last counter of one message on the receiving side (sequence_check on `kernel_state`).

    `resync_after` (s): a frame that comes after a silence longer than this starts a new sequence
    (INITIAL), as E2E's receiver state machine starts again after NODATA: a sender that restarted (a
    new process, a rebooted sensor, a second operator terminal) begins at any counter, and a receiver
    that has already timed out on it has nothing to compare with. Frames closer together are checked.
    Without `now` (or with resync_after None) every frame is compared with the last one."""

    __slots__ = ("kernel_state", "_q", "_t")

    def __init__(self, modulo: int = 16, max_delta: int = 1, resync_after: float | None = None):
        self._q = np.zeros(4, dtype=np.int64)
        self._t = np.array([-math.inf, math.inf])
        self._q[Q_MODULO], self._q[Q_MAX_DELTA] = modulo, max_delta
        self.resync_after = resync_after
        self.kernel_state = (self._q, self._t)
        # the first call loads (or compiles) the kernel: here, on a copy, not at the first frame
        sequence_check((self._q.copy(), self._t.copy()), 0, 0.0)

    modulo = property(lambda self: int(self._q[Q_MODULO]))
    max_delta = property(lambda self: int(self._q[Q_MAX_DELTA]))

    @property
    def last(self) -> int | None:
        return int(self._q[Q_LAST]) if self._q[Q_HAS_LAST] else None

    @last.setter
    def last(self, value: int | None) -> None:
        self._q[Q_HAS_LAST], self._q[Q_LAST] = (0, 0) if value is None else (1, value)

    @property
    def last_time(self) -> float:
        return float(self._t[Q_LAST_TIME])

    @last_time.setter
    def last_time(self, value: float) -> None:
        self._t[Q_LAST_TIME] = value

    @property
    def resync_after(self) -> float | None:
        r = float(self._t[Q_RESYNC_AFTER])
        return None if r == math.inf else r

    @resync_after.setter
    def resync_after(self, value: float | None) -> None:
        self._t[Q_RESYNC_AFTER] = math.inf if value is None else value

    def check(self, counter: int, now: float | None = None) -> SequenceStatus:
        return _STATUS[sequence_check(self.kernel_state, counter, math.nan if now is None else now)]

    def reset(self) -> None:
        self._q[Q_HAS_LAST] = 0
        self._t[Q_LAST_TIME] = -math.inf

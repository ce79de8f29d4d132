"""Shared memory between a loop's process and its helper process (telemetry publisher, frame-log writer).

One segment per node sink (or frame log), created by the loop's process with
`multiprocessing.shared_memory`, mapped by the helper by name, then unlinked by the creator as soon as
the helper has it mapped (the memory lives on while either process maps it; nothing is left in
/dev/shm whichever of them dies, and how). Layout:

    [0, 512)      64 int64 slots: the segment's counters and mailbox (SLOT_* below)
    [512, 768)    32 float64 slots (F_* below)
    [768, ...)    the rings (ring.py), one after another, each described by `Ring.describe`

Every slot has one writer: the loop's process or the helper, never both (see the names).
"""

from __future__ import annotations

import mmap
import os

INTS = 64
FLOATS = 32
RINGS_AT = INTS * 8 + FLOATS * 8

# int64 slots. Written by the loop's process:
OFFER_ERRORS = 0        # offers that failed (never raised into the loop)
CLOCK_KIND = 1          # 0 not known yet, 1 real time, 2 lockstep
ANSWER_SEQ = 4          # ECU mailbox: the request carried out last (== REQUEST_SEQ: the mailbox is free)
ANSWER_OK = 5           # ... 1 accepted, 0 refused
ANSWER_MODE = 6         # ... the ECU's mode after it (ecu.mode value)
WAITS = 7               # times the producer waited for room in its ring (lockstep)
FRAMES_IN = 8           # the node's frame and error counters, sampled every few ticks (loop statistics)
FRAMES_OUT = 9
SEND_ERRORS = 10
NEUTRAL_TICKS = 11
ANSWER_RESULT = 12      # ECU mailbox: what it did (index in sinks.REQUEST_RESULTS)
# ... by the helper:
REQUEST_SEQ = 16        # ECU mailbox: +1 per request posted
REQUEST_ACTION = 17     # ... its action (index in ECU_ACTIONS), written before REQUEST_SEQ
BATCHES = 20
ROWS = 21               # rows published (handed to Zenoh)
UNWATCHED = 22          # rows taken while no subscriber matched (nothing built)
PUT_ERRORS = 23
ERRORS = 24             # exceptions in the helper's work for this sink
NOTES_DROPPED = 25
HELPER_CPU_NS = 26      # the helper process's CPU time so far (all its sinks)
HELPER_WAKES = 27       # the helper's wake-ups so far
# float64 slots, written by the loop's process
F_PERIOD = 0            # the node's clock: period (s)
F_T0 = 1                # ... real time: the monotonic time of its deadline 0


def create(size: int):
    """A new segment (the loop's process): (SharedMemory, memoryview of the whole segment).

    multiprocessing.shared_memory creates and names it (and its resource tracker unlinks it if this
    process dies before `unlink`); the views are on a mapping of our own, so that the SharedMemory's
    finaliser never meets views still exported from its buffer (it would complain at exit)."""
    from multiprocessing import shared_memory
    shm = shared_memory.SharedMemory(create=True, size=max(size, RINGS_AT))
    try:
        _, mem = attach(shm.name)
    finally:
        shm.close()                 # its own mapping: ours stays
    return shm, mem


def attach(name: str):
    """Map an existing segment by name (the helper process): (mmap, memoryview). Mapped directly, not
    through multiprocessing.shared_memory, whose resource tracker would unlink it when the helper ends."""
    fd = os.open(f"/dev/shm/{name.lstrip('/')}", os.O_RDWR)
    try:
        mm = mmap.mmap(fd, os.fstat(fd).st_size)
    finally:
        os.close(fd)
    return mm, memoryview(mm)


def views(mem):
    """(int64 slots, float64 slots) of a segment's memoryview."""
    return mem[:INTS * 8].cast("q"), mem[INTS * 8:RINGS_AT].cast("d")

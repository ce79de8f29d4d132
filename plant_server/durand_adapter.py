"""durand, adapted: the one module that imports durand, the CANopen responder stack of the emulated devices
(plant_server/emulated_devices.py). It gives them what they use of durand and adapts it explicitly, by
subclasses and calls, nothing patched:

    install_scheduler()              # durand's timers on the device set's time (the device set calls it)
    with running(scheduler): ...     # the durand code of this block runs on `scheduler` (a TickScheduler)
    link = Link(owner, node_id)      # one node's view of the bus: subscriptions, sends into its owner
    node = make_node(link, node_id, eds)    # a durand Node with the CiA 301 PDOs below, from the EDS

Where durand 0.5 deviates from CiA 301, the devices' PDOs are subclasses of its TPDO and RPDO:
- SYNC divider: a TPDO of transmission type n > 1 goes out on every n-th SYNC (durand: every SYNC from
  the n-th on);
- the COB-ID a master configured stands across NMT start (durand: reset to the pre-defined connection set);
- an SDO write to a PDO parameter is checked as CiA 301 asks of a device (durand: stored as written):
  a reserved or unsupported transmission type, a COB-ID change while the PDO exists (bit 31 = 0), a
  mapping changed while the PDO exists or (an entry) while its sub-index 0 is not 0, an object that does
  not exist or cannot be mapped, a mapping over 64 bits: each is refused with an SDO abort.
"""

from __future__ import annotations

import heapq
import itertools
import threading
from contextlib import contextmanager

import durand
import durand.services.pdo.rpdo as _durand_rpdo
import durand.services.pdo.tpdo as _durand_tpdo
from durand.datatypes import DatatypeEnum as DT
from durand.node import Node, NodeCapabilities
from durand.object_dictionary import Array, Record, Variable
from durand.scheduler import AbstractScheduler
from durand.services.nmt import StateEnum
from durand.services.sdo.server import SDODomainAbort

# an EDS's access type as durand's object dictionary knows it
EDS_ACCESS = {"ro": "ro", "wo": "wo", "rw": "rw", "rwr": "rw", "rww": "rw", "const": "const"}

PDO_INVALID = 1 << 31                   # COB-ID bit 31: the PDO does not exist
_COB_FRAME_29_BIT = 1 << 29
_COB_FIXED_WHILE_VALID = 0x3FFFFFFF     # bits 0-29 (CAN-ID and frame format) stay while the PDO exists
ABORT_NO_OBJECT = 0x06020000            # object does not exist in the object dictionary
ABORT_NOT_MAPPABLE = 0x06040041         # object cannot be mapped to the PDO
ABORT_PDO_LENGTH = 0x06040042           # number and length of the mapped objects would exceed the PDO length
ABORT_INVALID_VALUE = 0x06090030        # invalid value for parameter (download only)
MAX_PDO_BITS = 64                       # a classical CAN frame's 8 bytes
# 0-240 synchronous, 254/255 event-driven; 241-251 are reserved, 252/253 (RTR only) are not offered (no RTR)
_PDO_TRANSMISSION_TYPES = frozenset(range(241)) | {254, 255}
LSS_COB_ID = 0x7E5

_EPS = 1e-9


# ---------------------------------------------------------------------------------- the PDOs
class _SyncDivider(_durand_tpdo.SyncHandler):
    """durand 0.5's SyncHandler never resets its counter: a TPDO of transmission type n > 1 would go out on
    every SYNC from the n-th on, instead of on every n-th (CiA 301 7.5.2.2)."""

    def _on_sync(self):
        if self._divider:
            self._counter += 1
            if self._counter >= self._divider:
                self._counter = 0
                self._tpdo.transmit()
        else:
            if self._counter:
                self._tpdo.transmit()
            self._counter = 0


class _Cia301Pdo:
    """What both kinds of PDO of an emulated device add to durand's (a mixin before TPDO / RPDO)."""

    COMM_INDEX = 0
    MAPPABLE_ACCESS: frozenset = frozenset()     # the EDS access an object needs to be mapped
    DUMMIES = False                              # CiA 301 dummy entries (0001h-0007h), where [DummyUsage] allows

    def _conform(self, eds) -> None:
        """Install the checks of SDO writes to this PDO's parameters (`eds`: canopen's reading of the EDS)."""
        self._eds = eds
        od = self._node.object_dictionary
        self._comm = self.COMM_INDEX + self._index
        self._mapping = self.MAPPING_ARRAY_INDEX + self._index
        od.validate_callbacks[(self._comm, 1)].add(self._check_cob_id)
        od.validate_callbacks[(self._comm, 2)].add(self._check_transmission_type)
        od.validate_callbacks[(self._mapping, 0)].add(self._check_mapping_count)
        for sub in range(1, od[self._mapping].length + 1):
            od.validate_callbacks[(self._mapping, sub)].add(lambda value, sub=sub: self._check_mapping_entry(sub, value))

    def _update_nmt_state(self, state):
        """durand 0.5 sets PDOs 1-4 back to the pre-defined connection set's COB-ID on every NMT start, losing
        one a master configured (CiA 301: the configured 1400h/1800h:01 stands; e.g. an RPDO several valves
        share). Node ids do not change here (no LSS), so there is nothing to recompute."""
        if state == StateEnum.OPERATIONAL:
            self._activate_mapping()
        else:
            self._deactivate_mapping()

    @property
    def exists(self) -> bool:
        """CiA 301: the PDO exists (is valid) while its COB-ID's bit 31 is 0."""
        return not self._node.object_dictionary.read(self._comm, 1) & PDO_INVALID

    def _refuse(self, code: int, sub: int, index: int | None = None):
        raise SDODomainAbort(code, (self._comm if index is None else index, sub))

    def _check_cob_id(self, value: int) -> None:
        old = self._node.object_dictionary.read(self._comm, 1)
        if not old & PDO_INVALID and (value ^ old) & _COB_FIXED_WHILE_VALID:
            self._refuse(ABORT_INVALID_VALUE, 1)      # invalidate first (bit 31 = 1), then change it
        if value & _COB_FRAME_29_BIT or value & 0x1FFFF800:
            self._refuse(ABORT_INVALID_VALUE, 1)      # 11-bit CAN-IDs only (no 29-bit frames here)

    def _check_transmission_type(self, value: int) -> None:
        if value not in _PDO_TRANSMISSION_TYPES:
            self._refuse(ABORT_INVALID_VALUE, 2)

    def _check_mapping_count(self, n: int) -> None:
        od = self._node.object_dictionary
        if self.exists:
            self._refuse(ABORT_INVALID_VALUE, 0, self._mapping)
        if n > od[self._mapping].length:
            self._refuse(ABORT_PDO_LENGTH, 0, self._mapping)
        bits = sum(self._entry_bits(od.read(self._mapping, sub), sub) for sub in range(1, n + 1))
        if bits > MAX_PDO_BITS:
            self._refuse(ABORT_PDO_LENGTH, 0, self._mapping)

    def _check_mapping_entry(self, sub: int, value: int) -> None:
        if self.exists or self._node.object_dictionary.read(self._mapping, 0):
            self._refuse(ABORT_INVALID_VALUE, sub, self._mapping)     # CiA 301: invalidate, sub 0 = 0, then entries
        if value:
            self._entry_bits(value, sub)

    def _entry_bits(self, value: int, sub: int) -> int:
        """The length of a mapping entry's object, in bits, if this PDO may map it; else the SDO abort."""
        index, obj_sub, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
        eds = self._eds
        if 0x0001 <= index <= 0x0007:                  # a dummy entry: an RPDO's gap, if the EDS allows it
            if obj_sub or not self.DUMMIES or index not in eds:
                self._refuse(ABORT_NOT_MAPPABLE, sub, self._mapping)
        else:
            obj = eds[index] if index in eds else None
            if obj is not None and not hasattr(obj, "data_type"):
                obj = obj[obj_sub] if obj_sub in obj else None
            elif obj is not None and obj_sub:
                obj = None
            if obj is None:
                self._refuse(ABORT_NO_OBJECT, sub, self._mapping)
            if not obj.pdo_mappable or EDS_ACCESS[obj.access_type] not in self.MAPPABLE_ACCESS:
                self._refuse(ABORT_NOT_MAPPABLE, sub, self._mapping)
        size = self._node.object_dictionary.lookup(index, obj_sub).size
        if size is None or bits != 8 * size:          # whole objects only (the EDS's Granularity is 8)
            self._refuse(ABORT_NOT_MAPPABLE, sub, self._mapping)
        return bits


class Tpdo(_Cia301Pdo, _durand_tpdo.TPDO):
    COMM_INDEX = 0x1800
    MAPPABLE_ACCESS = frozenset({"ro", "rw", "const"})      # readable

    def __init__(self, node: Node, index: int, eds):
        _durand_tpdo.TPDO.__init__(self, node, index)
        self._conform(eds)
        node.object_dictionary.validate_callbacks[(self._comm, 3)].add(self._check_inhibit_time)

    @property
    def active(self) -> bool:
        """durand sends it: mapped, a valid COB-ID, NMT operational."""
        return self._cache is not None

    def _check_inhibit_time(self, value: int) -> None:
        if self.exists and value != self._node.object_dictionary.read(self._comm, 3):
            self._refuse(ABORT_INVALID_VALUE, 3)      # CiA 301: not while the PDO exists

    def _set_transmission_type(self, value: int):
        # durand's, with the fixed SYNC divider
        if self._sync_handler:
            self._sync_handler.cancel()
            self._sync_handler = None
        if value <= 240:
            self._sync_handler = _SyncDivider(self, value)
        self._transmission_type = value
        self._node.object_dictionary.write(0x1800 + self._index, 2, value)


class Rpdo(_Cia301Pdo, _durand_rpdo.RPDO):
    COMM_INDEX = 0x1400
    MAPPABLE_ACCESS = frozenset({"rw", "wo"})               # writable
    DUMMIES = True

    def __init__(self, node: Node, index: int, eds):
        _durand_rpdo.RPDO.__init__(self, node, index)
        self._conform(eds)

    def receives(self, callback) -> bool:
        """`callback` (a Link subscription) is this RPDO's frame handler."""
        return callback == self._handle_msg


def make_node(link: "Link", node_id: int, eds) -> Node:
    """durand's Node without its own PDOs, then as many of the adapted ones as the EDS declares."""
    node = Node(link, node_id, capabilities=NodeCapabilities(sdo_servers=1, rpdos=0, tpdos=0))
    info = eds.device_information
    node.tpdo = [Tpdo(node, k, eds) for k in range(int(info.nr_of_TXPDO or 0))]
    node.rpdo = [Rpdo(node, k, eds) for k in range(int(info.nr_of_RXPDO or 0))]
    return node


def remove_object(od, index: int) -> None:
    """Take one of durand's own objects out of a node's object dictionary (e.g. its "store EDS" 1021h)."""
    od._variables.pop(index, None)


# ---------------------------------------------------------------------------------- the scheduler
class TickScheduler:
    """durand's timers on the time the device set is given (no thread, no wall clock): an entry is due at
    its absolute time, runs when the set is ticked past it, and reschedules relative to its due time."""

    def __init__(self):
        self.time = 0.0
        self._heap: list = []
        self._seq = itertools.count()
        self._cancelled: set[int] = set()

    def add(self, delay, callback, args=(), kwargs=None) -> int:
        n = next(self._seq)
        heapq.heappush(self._heap, (self.time + float(delay), n, callback, args, kwargs or {}))
        return n

    def cancel(self, entry: int) -> None:
        self._cancelled.add(entry)

    def shift(self, dt: float) -> None:
        self.time += dt
        self._heap = [(due + dt, *rest) for due, *rest in self._heap]
        heapq.heapify(self._heap)

    def run_until(self, t: float) -> None:
        heap = self._heap
        while heap and heap[0][0] <= t + _EPS:
            due, n, cb, args, kwargs = heapq.heappop(heap)
            if n in self._cancelled:
                self._cancelled.discard(n)
                continue
            self.time = due
            cb(*args, **kwargs)
        self.time = max(self.time, t)


class _Router(AbstractScheduler):
    """durand keeps one scheduler per process; this one hands each call to the device set that is running
    durand code on this thread (several device sets may live in one process, e.g. in tests)."""

    _local = threading.local()
    _lock = threading.Lock()

    def add(self, delay, callback, args=(), kwargs=None):
        sched = getattr(self._local, "current", None)
        if sched is None:
            raise RuntimeError("durand timer used outside a CanopenDevices call")
        return sched, sched.add(delay, callback, args, kwargs)

    def cancel(self, entry):
        sched, n = entry
        sched.cancel(n)

    @property
    def lock(self):
        return self._lock


_ROUTER = _Router()


def install_scheduler() -> None:
    """Make durand's one scheduler of the process the router to each device set's TickScheduler (durand 0.5
    has no scheduler per node). Called by whoever builds devices, before it does; again is harmless."""
    if durand.get_scheduler() is not _ROUTER:
        durand.set_scheduler(_ROUTER)


@contextmanager
def running(scheduler: TickScheduler):
    """The durand code run on this thread inside the block schedules its timers on `scheduler`."""
    prev = getattr(_Router._local, "current", None)
    _Router._local.current = scheduler
    try:
        yield
    finally:
        _Router._local.current = prev


# ---------------------------------------------------------------------------------- the link
class Link(durand.network.NetworkABC):
    """One durand node's view of the bus: its subscriptions, and its sends into its owner (the device set:
    `owner.listen(cob_id)`, `owner.unlisten(cob_id)`, `owner.post(node_id, cob_id, data)`)."""

    def __init__(self, owner, node_id: int):
        self.owner = owner
        self.node_id = node_id
        self.subs: dict[int, object] = {}
        self.muted: set[int] = set()         # fault injection: frames this node no longer sends
        self.silent = False

    def add_subscription(self, cob_id: int, callback):
        if cob_id == LSS_COB_ID:             # LSS: not offered (the EDS says LSS_Supported=0)
            return
        self.subs[cob_id] = callback
        self.owner.listen(cob_id)

    def remove_subscription(self, cob_id: int, callback=None):
        if self.subs.pop(cob_id, None) is not None:
            self.owner.unlisten(cob_id)

    def send(self, cob_id: int, msg: bytes):
        if self.silent or cob_id in self.muted:
            return
        self.owner.post(self.node_id, cob_id, msg)


__all__ = ["Array", "DT", "EDS_ACCESS", "Link", "PDO_INVALID", "Record", "Rpdo", "SDODomainAbort", "StateEnum",
           "TickScheduler", "Tpdo", "Variable", "install_scheduler", "make_node", "remove_object", "running"]

"""The CANopen devices of a CANopen machine, emulated on the plant side: per cylinder one CiA 408
proportional valve and one CiA 406 position sensor, each built from its EDS file (dbc/eds/).

The CANopen responder stack is `durand` (CiA 301 responder nodes on python-can): NMT slave, SDO server,
heartbeat producer, EMCY producer, SYNC consumer, TPDO (synchronous, or on change) and RPDO, with PDO
mapping configured over SDO. `canopen`'s LocalNode was the other candidate; it is not used because it
sends its heartbeat through python-can periodic tasks (threads: no lockstep), has no SYNC-driven TPDO,
and does not apply a received RPDO or a remapping to its own object dictionary. This module adds only
what the devices need beyond durand: building durand's object dictionary from the EDS (so the EDS is
the one description of each device), the CiA 301 objects durand lacks (1003h pre-defined error field,
the TPDO event timer 1800h:05, the RPDO deadline 1400h:05, reset-communication defaults), the CiA 301
checks of SDO writes to the PDO parameters and the fixes of two durand deviations (section "durand,
adapted": subclasses of its PDO classes, nothing patched), the CiA 408 device state machine and the
CiA 406 sensor value, and fault injection.

Two ways to drive it, the same objects either way:
- lockstep, no threads: the plant hands every received frame to `receive(msg)` and once a tick calls
  `frames = tick(now, positions, spool_feedback)`; it sends `frames` and applies `spool_commands`;
- a background thread: `start_thread(bus, state)` (real time, or while the gateway brings the devices up
  and nothing else drives them), `stop_thread()`.
Timers (heartbeats, event timers, inhibit times, deadlines) run on the time the caller gives: simulated
time in lockstep, the monotonic clock in the thread. `set_clock(now)` moves to another clock without a
jump in the devices' own time.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from contextlib import contextmanager

import can
import durand
import durand.services.pdo.rpdo as _durand_rpdo
import durand.services.pdo.tpdo as _durand_tpdo
from durand.datatypes import DatatypeEnum as DT
from durand.node import Node, NodeCapabilities
from durand.object_dictionary import Array, Record, Variable
from durand.scheduler import AbstractScheduler
from durand.services.nmt import StateEnum
from durand.services.sdo.server import SDODomainAbort

from dbc.canopen_map import (HEARTBEAT_BASE, NMT_ID, CanopenConfig, NodeSpec, dsm_state_name,
                             measuring_step, spool_step)
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS

log = logging.getLogger("exhil.plant.canopen")

EMCY_RPDO_TIMEOUT = 0x8250          # CiA 301: RPDO timeout
EMCY_RESET = 0x0000                 # CiA 301: error reset or no error
EMCY_DEVICE = 0x5000                # CiA 301: device hardware (the default code of an injected device fault)
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_COMMUNICATION = 1 << 4       # CiA 301 1001h bit 4

_EPS = 1e-9


# ---------------------------------------------------------------------------------- durand, adapted
# durand 0.5 is the responder stack; where it deviates from CiA 301, the devices' PDOs are these subclasses
# of its TPDO and RPDO (EmulatedDevice builds its node's PDOs from them; nothing of durand is patched):
# - SYNC divider: a TPDO of transmission type n > 1 goes out on every n-th SYNC (durand: every SYNC from
#   the n-th on);
# - the COB-ID a master configured stands across NMT start (durand: reset to the pre-defined connection set);
# - an SDO write to a PDO parameter is checked as CiA 301 asks of a device (durand: stored as written):
#   a reserved or unsupported transmission type, a COB-ID change while the PDO exists (bit 31 = 0), a
#   mapping changed while the PDO exists or (an entry) while its sub-index 0 is not 0, an object that does
#   not exist or cannot be mapped, a mapping over 64 bits: each is refused with an SDO abort.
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
            if not obj.pdo_mappable or _ACCESS[obj.access_type] not in self.MAPPABLE_ACCESS:
                self._refuse(ABORT_NOT_MAPPABLE, sub, self._mapping)
        size = self._node.object_dictionary.lookup(index, obj_sub).size
        if size is None or bits != 8 * size:          # whole objects only (the EDS's Granularity is 8)
            self._refuse(ABORT_NOT_MAPPABLE, sub, self._mapping)
        return bits


class _Tpdo(_Cia301Pdo, _durand_tpdo.TPDO):
    COMM_INDEX = 0x1800
    MAPPABLE_ACCESS = frozenset({"ro", "rw", "const"})      # readable

    def __init__(self, node: Node, index: int, eds):
        _durand_tpdo.TPDO.__init__(self, node, index)
        self._conform(eds)
        node.object_dictionary.validate_callbacks[(self._comm, 3)].add(self._check_inhibit_time)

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


class _Rpdo(_Cia301Pdo, _durand_rpdo.RPDO):
    COMM_INDEX = 0x1400
    MAPPABLE_ACCESS = frozenset({"rw", "wo"})               # writable
    DUMMIES = True

    def __init__(self, node: Node, index: int, eds):
        _durand_rpdo.RPDO.__init__(self, node, index)
        self._conform(eds)


# ---------------------------------------------------------------------------------- durand plumbing
class _TickScheduler:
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
durand.set_scheduler(_ROUTER)


class _Link(durand.network.NetworkABC):
    """One durand node's view of the bus: its subscriptions, and its sends into the device set's outbox."""

    def __init__(self, devices: "CanopenDevices", node_id: int):
        self.devices = devices
        self.node_id = node_id
        self.subs: dict[int, object] = {}
        self.muted: set[int] = set()         # fault injection: frames this node no longer sends
        self.silent = False

    def add_subscription(self, cob_id: int, callback):
        if cob_id == 0x7E5:                  # LSS: not offered (the EDS says LSS_Supported=0)
            return
        self.subs[cob_id] = callback
        self.devices._wanted[cob_id] = self.devices._wanted.get(cob_id, 0) + 1

    def remove_subscription(self, cob_id: int, callback=None):
        if self.subs.pop(cob_id, None) is not None:
            left = self.devices._wanted.get(cob_id, 1) - 1
            if left:
                self.devices._wanted[cob_id] = left
            else:
                self.devices._wanted.pop(cob_id, None)

    def send(self, cob_id: int, msg: bytes):
        if self.silent or cob_id in self.muted:
            return
        if len(msg) > 8:                     # never a classical frame over 8 bytes (the mapping checks prevent it)
            self.devices.oversized += 1
            log.error("node 0x%02X: a %d-byte frame for 0x%03X not sent (a classical CAN frame has 8 at most)",
                      self.node_id, len(msg), cob_id)
            return
        self.devices._outbox.append(CanFrame.build(cob_id, bytearray(msg), cob_id > 0x7FF))


# ---------------------------------------------------------------------------------- the devices
_COMM_BUILT_BY_DURAND = {0x1000, 0x1001, 0x1005, 0x1008, 0x1009, 0x100A, 0x1014, 0x1015, 0x1017, 0x1018, 0x1200}
_ACCESS = {"ro": "ro", "wo": "wo", "rw": "rw", "rwr": "rw", "rww": "rw", "const": "const"}


def _is_pdo_object(index: int) -> bool:
    return 0x1400 <= index <= 0x1BFF


class EmulatedDevice:
    """One CANopen node: a durand Node whose object dictionary is its EDS's."""

    kind = "device"

    def __init__(self, devices: "CanopenDevices", spec: NodeSpec):
        self.devices = devices
        self.spec = spec
        self.name = spec.name
        self.node_id = spec.node_id
        self.eds = spec.od                   # canopen's reading of the EDS
        self.link = _Link(devices, spec.node_id)
        # durand's node without its PDOs, then the adapted ones (see "durand, adapted")
        self.node = Node(self.link, spec.node_id, capabilities=NodeCapabilities(sdo_servers=1, rpdos=0, tpdos=0))
        info = self.eds.device_information
        self.node.tpdo = [_Tpdo(self.node, k, self.eds) for k in range(int(info.nr_of_TXPDO or 0))]
        self.node.rpdo = [_Rpdo(self.node, k, self.eds) for k in range(int(info.nr_of_RXPDO or 0))]
        self.od = self.node.object_dictionary
        self._internal = False
        self._aborts: dict[tuple[int, int], int] = {}
        self._tpdo_due = [None] * len(self.node.tpdo)
        self._now = 0.0
        self._identity_override: dict[int, int] = {}
        self._build_od()
        self.node.nmt.state_callbacks.add(self._on_nmt_state)
        self.apply_defaults()

    # ---------------------------------------------------------- the object dictionary from the EDS
    def _build_od(self) -> None:
        od, eds = self.od, self.eds
        for obj in (0x1021, 0x1022):          # durand's own "store EDS": the EDS in dbc/eds/ is the description
            od._variables.pop(obj, None)
        for obj in eds.values():
            index = obj.index
            if index in _COMM_BUILT_BY_DURAND or (_is_pdo_object(index) and index in od):
                self._align_access(obj)
                continue
            if index == 0x1003:
                self._build_error_field(obj)
                continue
            if hasattr(obj, "data_type"):
                od[index] = Variable(DT(obj.data_type), _ACCESS[obj.access_type], name=obj.name)
            elif type(obj).__name__ == "ODArray":
                subs = [s for s in obj.values() if s.subindex > 0]
                od[index] = Array(Variable(DT(subs[0].data_type), _ACCESS[subs[0].access_type], name=subs[0].name),
                                  length=len(subs), mutable=_ACCESS[obj[0].access_type] == "rw", name=obj.name)
            else:
                rec = Record(name=obj.name)
                for s in obj.values():
                    if s.subindex:
                        rec[s.subindex] = Variable(DT(s.data_type), _ACCESS[s.access_type], name=s.name)
                od[index] = rec
        for k in range(len(self.node.tpdo)):      # CiA 301 event timer (durand has sub-indices 1-3 only)
            od[0x1800 + k][5] = Variable(DT.UNSIGNED16, "rw", 0, name="Event timer")
            od.update_callbacks[(0x1800 + k, 5)].add(lambda v, k=k: self._restart_event_timer(k))
        for k in range(len(self.node.rpdo)):      # CiA 301 deadline monitoring of an RPDO
            od[0x1400 + k][5] = Variable(DT.UNSIGNED16, "rw", 0, name="Event timer (deadline monitoring)")

    def _align_access(self, obj) -> None:
        """durand's own objects take the access the EDS gives them (e.g. 1008h const, not ro)."""
        subs = [(0, obj)] if hasattr(obj, "data_type") else [(s.subindex, s) for s in obj.values() if s.subindex]
        for sub, s in subs:
            try:
                var = self.od.lookup(obj.index, sub)
            except KeyError:
                continue
            if isinstance(self.od[obj.index], Array):
                continue                        # one shared Variable for all entries: durand's rw is the EDS's
            var.access = _ACCESS[s.access_type]

    def _build_error_field(self, obj) -> None:
        n = len([s for s in obj.values() if s.subindex > 0])
        self.od[0x1003] = Array(Variable(DT.UNSIGNED32, "ro", 0, name="Standard error field"), length=n,
                                mutable=True, name=obj.name)
        self._error_field: list[int] = []

        def only_zero(value):
            if value != 0 and not self._internal:
                raise SDODomainAbort(0x06090030, (0x1003, 0))     # value range: only 0 clears the history

        def cleared(value):
            if not self._internal:
                self._error_field.clear()
                self._write_error_field()
        self.od.validate_callbacks[(0x1003, 0)].add(only_zero)
        self.od.update_callbacks[(0x1003, 0)].add(cleared)

    def _write_error_field(self) -> None:
        with self.internal():
            n = self.od[0x1003].length
            for k in range(n):
                self.od.write(0x1003, k + 1, self._error_field[k] if k < len(self._error_field) else 0)
            self.od.write(0x1003, 0, len(self._error_field))

    @contextmanager
    def internal(self):
        """Writes by the device itself (not over SDO): no injected abort applies to them."""
        old, self._internal = self._internal, True
        try:
            yield
        finally:
            self._internal = old

    def apply_defaults(self) -> None:
        """Every object to its EDS default value, in the order a master would write them (PDOs disabled,
        mapping cleared, entries, count, COB-ID): power-on, and the communication area on a reset."""
        self._apply(self._comm_objects())
        self._apply(self._application_objects())

    def _values(self, indices):
        for obj in self.eds.values():
            if obj.index not in indices:
                continue
            subs = [obj] if hasattr(obj, "data_type") else [s for s in obj.values()]
            for s in subs:
                if s.default is None or (type(obj).__name__ == "ODRecord" and s.subindex == 0
                                         and _ACCESS[s.access_type] in ("ro", "const")):
                    continue                    # a record's highest sub-index: durand's, from its structure
                yield obj.index, (0 if hasattr(obj, "data_type") else s.subindex), s.default

    def _comm_objects(self):
        return {o.index for o in self.eds.values() if o.index < 0x2000}

    def _application_objects(self):
        return {o.index for o in self.eds.values() if o.index >= 0x2000}

    def _apply(self, indices) -> None:
        od = self.od
        values = list(self._values(indices))
        pdo_values = [v for v in values if _is_pdo_object(v[0])]
        with self.internal():
            for index, sub, value in values:
                if _is_pdo_object(index) or index == 0x1018 or index == 0x1003:
                    continue
                if isinstance(value, str):
                    value = value.encode()
                od.write(index, sub, value, downloaded=index < 0x2000)
            for index, sub, value in self._identity():
                od.write(index, sub, value)
            # PDOs: disable, mapping count 0, entries, count, then the COB-ID (valid bit as the EDS says)
            comm = {(i, s): v for i, s, v in pdo_values if i < 0x1600 or 0x1800 <= i < 0x1A00}
            maps = {(i, s): v for i, s, v in pdo_values if (i, s) not in comm}
            for (i, s), v in comm.items():
                if s == 1:                      # CiA 301: invalidate with the COB-ID it has, then change it
                    od.write(i, 1, od.read(i, 1) | PDO_INVALID, downloaded=True)
                    od.write(i, 1, int(v) | PDO_INVALID, downloaded=True)
            for (i, s), v in comm.items():
                if s != 1:
                    od.write(i, s, int(v), downloaded=True)
            for (i, s), v in maps.items():
                if s == 0:
                    od.write(i, 0, 0, downloaded=True)
            for (i, s), v in maps.items():
                if s != 0:
                    od.write(i, s, int(v), downloaded=True)
            for (i, s), v in maps.items():
                if s == 0:
                    od.write(i, 0, int(v), downloaded=True)
            for (i, s), v in comm.items():
                if s == 1:
                    od.write(i, 1, int(v), downloaded=True)
        if 0x1003 in indices and 0x1003 in od:
            self._error_field = []
            self._write_error_field()

    def _identity(self):
        rec = self.eds[0x1018]
        for sub in (1, 2, 3, 4):
            value = self.spec.serial if sub == 4 else int(rec[sub].default or 0)
            yield 0x1018, sub, self._identity_override.get(sub, value)

    # ---------------------------------------------------------- NMT
    @property
    def nmt_state(self) -> int:
        return int(self.node.nmt.state)

    def _on_nmt_state(self, state) -> None:
        if state == StateEnum.INITIALISATION:
            self._reset_pending = True
        elif self.od.read(0x1017, 0):
            # a heartbeat at once on a change of state (as CANopenNode does; CiA 301 only asks for the
            # periodic one): the master sees the new state without waiting a heartbeat period
            self.link.send(HEARTBEAT_BASE + self.node_id, bytes((int(state),)))

    _reset_pending = False

    def on_nmt_command(self, data: bytes) -> None:
        """After durand handled an NMT frame: a reset restores the communication area (both resets) and
        the application (reset node) to their EDS defaults, as CiA 301 7.3.2.2.1 asks."""
        if not self._reset_pending:
            return
        self._reset_pending = False
        if len(data) >= 1 and data[0] == 0x81:
            self.apply_defaults()
            self.reset_application()
        else:
            self._apply(self._comm_objects())

    def reset_application(self) -> None:
        pass

    # ---------------------------------------------------------- per tick
    def update_inputs(self, now: float, value) -> None:
        pass

    def on_frame(self, cob_id: int, data: bytes, now: float) -> None:
        pass

    def on_tick(self, now: float) -> None:
        self._now = now
        for k, tpdo in enumerate(self.node.tpdo):
            self._event_timer(k, tpdo, now)

    def _tpdo_active(self, tpdo) -> bool:
        return tpdo._cache is not None          # durand: mapped, valid COB-ID, NMT operational

    def _restart_event_timer(self, k: int) -> None:
        self._tpdo_due[k] = None

    def _event_timer(self, k: int, tpdo, now: float) -> None:
        if tpdo.transmission_type < 254 or not self._tpdo_active(tpdo):
            self._tpdo_due[k] = None
            return
        ms = self.od.read(0x1800 + k, 5)
        if not ms:
            return
        due = self._tpdo_due[k]
        if due is None or now >= due - _EPS:
            tpdo.transmit()
            period = ms / 1000.0
            # on a grid from the first transmission; a stalled caller skips, never bursts
            self._tpdo_due[k] = now + period if due is None or now > due + period else due + period

    def transmit_tpdo_now(self, k: int = 0) -> None:
        """The device's own event (CiA 301 transmission type 254/255): send TPDO k+1 now, inhibit time permitting."""
        tpdo = self.node.tpdo[k]
        if tpdo.transmission_type >= 254 and self._tpdo_active(tpdo):
            tpdo.transmit()

    # ---------------------------------------------------------- EMCY
    def emcy(self, code: int, register: int = ERROR_REGISTER_GENERIC, data: bytes = b"") -> None:
        if code != EMCY_RESET and hasattr(self, "_error_field"):
            self._error_field.insert(0, int(code) | (int.from_bytes(data[:2].ljust(2, b"\0"), "little") << 16))
            del self._error_field[self.od[0x1003].length:]
            self._write_error_field()
        with self.internal():
            self.node.emcy.set(int(code), int(register), bytes(data[:5]))

    # ---------------------------------------------------------- fault injection
    def abort_sdo(self, index: int, sub: int = 0, code: int = 0x08000020) -> None:
        """Every later SDO download (write) to index:sub is aborted with `code` (default 0800 0020h: data
        cannot be transferred or stored)."""
        key = (index, sub)
        if key not in self._aborts:
            def refuse(value, key=key):
                if not self._internal and key in self._aborts:
                    raise SDODomainAbort(self._aborts[key], key)
            self.od.validate_callbacks[key].add(refuse)
        self._aborts[key] = int(code)

    def clear_sdo_aborts(self) -> None:
        self._aborts.clear()

    def wrong_identity(self, vendor: int | None = None, product: int | None = None,
                       revision: int | None = None) -> None:
        for sub, v in ((1, vendor), (2, product), (3, revision)):
            if v is not None:
                self._identity_override[sub] = int(v)
        with self.internal():
            for index, sub, value in self._identity():
                self.od.write(index, sub, value)

    def stop_heartbeat(self) -> None:
        self.link.muted.add(HEARTBEAT_BASE + self.node_id)

    def resume_heartbeat(self) -> None:
        self.link.muted.discard(HEARTBEAT_BASE + self.node_id)

    def go_silent(self, silent: bool = True) -> None:
        """The node sends nothing at all any more (power lost, cable cut)."""
        self.link.silent = silent

    def enter_pre_operational(self) -> None:
        """The device drops to pre-operational by itself (CiA 301 error behaviour, object 1029h)."""
        self.node.nmt.set_state(StateEnum.PRE_OPERATIONAL)

    def describe(self) -> dict:
        return {"node": self.name, "id": self.node_id, "kind": self.kind,
                "nmt_state": {0: "BOOTUP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE_OPERATIONAL"}.get(self.nmt_state)}


class EmulatedSensor(EmulatedDevice):
    """CiA 406 linear absolute encoder: position value 6004h in steps of 6005h:01 nm; 6200h cyclic timer is
    TPDO1's event timer (as Temposonics and TR-Electronic document it)."""

    kind = "sensor"

    def __init__(self, devices, spec):
        self.step = measuring_step(spec)      # m per count: the DBC's scale, the same float
        self.raw = None
        super().__init__(devices, spec)
        self.od.update_callbacks[(0x6200, 0)].add(self._cyclic_timer)

    def reset_application(self) -> None:
        # 6004h is the measurement, not a parameter: after a reset node it reads the position again at once
        # (the EDS default 0 would stand until the cylinder moved)
        if self.raw is not None:
            with self.internal():
                self.od.write(0x6004, 0, self.raw)

    def _cyclic_timer(self, ms: int) -> None:
        if not self._internal and len(self.node.tpdo):
            with self.internal():
                self.od.write(0x1800, 5, int(ms))

    def update_inputs(self, now: float, position) -> None:
        if position is None:
            return
        raw = round(position / self.step)       # cantools' rounding for the same scale (round half even)
        raw = -(1 << 31) if raw < -(1 << 31) else ((1 << 31) - 1 if raw > (1 << 31) - 1 else raw)
        if raw != self.raw:                     # a write is a change event for a TPDO of type 255
            self.raw = raw
            with self.internal():
                self.od.write(0x6004, 0, raw)


# CiA 408 device state machine (Moog ACV manual B99224-DV018-D-211, 5.2): status word low nibble RMHD
_SW = {"INIT": 0b1000, "DISABLED": 0b1001, "HOLD": 0b1011, "ACTIVE": 0b1111,
       "FAULT_DISABLED": 0b0001, "FAULT_HOLD": 0b0011}
_FAULT_STATES = ("FAULT_DISABLED", "FAULT_HOLD")


def _target(cw: int) -> str:
    """The state the control word's D, H and M bits ask for: each needs the ones below it."""
    if not cw & 0b001:
        return "INIT"
    if not cw & 0b010:
        return "DISABLED"
    if not cw & 0b100:
        return "HOLD"
    return "ACTIVE"


class EmulatedValve(EmulatedDevice):
    """CiA 408 proportional valve: control word 6040h drives the device state machine, status word 6041h
    reports it; the spool follows the set point 6300h:01 (1/6311h:01 of full travel) only in ACTIVE, with
    device mode 6042h = 1 (set point from the bus) and NMT OPERATIONAL; otherwise it is neutral (HOLD has
    no hold set point here: 0). A fault (RPDO deadline missed, or injected) sends an EMCY and goes to
    FAULT_DISABLED until a rising edge of the control word's reset bit (3)."""

    kind = "valve"

    def __init__(self, devices, spec):
        self.state = "INIT"
        self.step = spool_step(spec)
        self._last_cw = 0
        self._raw_feedback = None
        self._rpdo_last = None               # time of the last RPDO; None: deadline monitoring not armed
        self.events: list[tuple[float, str]] = []
        super().__init__(devices, spec)
        self.od.update_callbacks[(0x6040, 0)].add(self._on_control_word)
        self._write_status()

    def reset_application(self) -> None:
        self.state, self._last_cw, self._rpdo_last = "INIT", 0, None
        self._write_status()
        if self._raw_feedback is not None:     # 6301h:01 is the spool's measurement, as the sensor's 6004h
            with self.internal():
                self.od.write(0x6301, 1, self._raw_feedback)

    def _on_control_word(self, cw: int) -> None:
        rising_reset = bool(cw & 0b1000) and not self._last_cw & 0b1000
        self._last_cw = int(cw)
        if self.state in _FAULT_STATES:
            if not rising_reset:
                return
            self.emcy(EMCY_RESET, 0)          # the error is gone
        self._set_state(_target(cw))

    def _set_state(self, state: str) -> None:
        if state != self.state:
            self.state = state
            self.events.append((self._now, state))
            self._write_status()
            self.transmit_tpdo_now(0)        # a change of the status word is the device's TPDO event

    def _write_status(self) -> None:
        with self.internal():
            self.od.write(0x6041, 0, _SW[self.state])

    @property
    def status_word(self) -> int:
        return int(self.od.read(0x6041, 0))

    def fault(self, code: int = EMCY_DEVICE, register: int = ERROR_REGISTER_GENERIC) -> None:
        self.emcy(code, register)
        self._set_state("FAULT_DISABLED")

    def leave_active(self, to: str = "DISABLED", emcy_code: int | None = None) -> None:
        """Fault injection: the valve leaves DEVICE_MODE_ACTIVE by itself (its enable input dropped: to
        DISABLED or HOLD), or with a device fault (to a FAULT state, with an EMCY)."""
        if to in _FAULT_STATES:
            self.emcy(emcy_code if emcy_code is not None else EMCY_DEVICE)
        self._set_state(to)

    @property
    def spool_command(self) -> float:
        if self.state != "ACTIVE" or self.nmt_state != StateEnum.OPERATIONAL or self.od.read(0x6042, 0) != 1:
            return 0.0
        return self.od.read(0x6300, 1) * self.step

    def update_inputs(self, now: float, feedback) -> None:
        if feedback is None:
            return
        raw = round(feedback / self.step)
        raw = -32768 if raw < -32768 else (32767 if raw > 32767 else raw)
        if raw != self._raw_feedback:
            self._raw_feedback = raw
            with self.internal():
                self.od.write(0x6301, 1, raw)

    def on_frame(self, cob_id: int, data: bytes, now: float) -> None:
        for rpdo in self.node.rpdo:
            if self.link.subs.get(cob_id) == rpdo._handle_msg:
                self._rpdo_last = now          # CiA 301: deadline monitoring starts with the first RPDO

    def on_tick(self, now: float) -> None:
        super().on_tick(now)
        if self._rpdo_last is None or not len(self.node.rpdo):
            return
        if self.nmt_state != StateEnum.OPERATIONAL:
            self._rpdo_last = None
            return
        ms = self.od.read(0x1400, 5)
        if ms and now - self._rpdo_last > ms / 1000.0 + _EPS:
            self._rpdo_last = None
            if self.state not in _FAULT_STATES:
                log.info("%s: no set point for %d ms (RPDO deadline): EMCY %04Xh, FAULT_DISABLED", self.name, ms,
                         EMCY_RPDO_TIMEOUT)
                self.fault(EMCY_RPDO_TIMEOUT, ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION)

    def describe(self) -> dict:
        return super().describe() | {"dsm_state": self.state, "status_word": self.status_word,
                                     "dsm": dsm_state_name(self.status_word)}


# ---------------------------------------------------------------------------------- the device set
class CanopenDevices:
    """All devices of a CANopen profile, behind one receive / tick interface (see the module doc)."""

    def __init__(self, cfg: CanopenConfig):
        self.cfg = cfg
        self._outbox: list[can.Message] = []
        self._wanted: dict[int, int] = {}
        self._queue: list[can.Message] = []
        self._sched = _TickScheduler()
        self._offset = 0.0                      # device time = caller's time + offset
        self._last = 0.0
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.frames_in = 0
        self.frames_out = 0
        self.oversized = 0                      # frames over 8 bytes a device would have sent (none: see _Link.send)
        with self._context():
            self.devices: dict[str, EmulatedDevice] = {}
            for spec in cfg.nodes:
                cls = EmulatedValve if spec.device == "valve" else EmulatedSensor
                self.devices[spec.name] = cls(self, spec)
        self.valves = [self.devices[cfg.for_joint(j, "valve").name] for j in JOINTS]
        self.sensors = [self.devices[cfg.for_joint(j, "sensor").name] for j in JOINTS]
        self._by_id = {d.node_id: d for d in self.devices.values()}

    @contextmanager
    def _context(self):
        with self._lock:
            prev = getattr(_Router._local, "current", None)
            _Router._local.current = self._sched
            try:
                yield
            finally:
                _Router._local.current = prev

    def __getitem__(self, name: str) -> EmulatedDevice:
        return self.devices[name]

    # ---------------------------------------------------------- time
    def set_clock(self, now: float) -> None:
        """From now on the caller's time is `now`: the devices' own time goes on without a jump."""
        with self._lock:
            self._offset = self._last - now

    def _device_time(self, now: float) -> float:
        t = now + self._offset
        if t < self._last - 1e-6:              # the caller's clock was replaced without set_clock
            self._offset += self._last - t
            t = self._last
        return t

    # ---------------------------------------------------------- lockstep interface
    def wants(self, msg: can.Message) -> bool:
        return (not msg.is_error_frame and not msg.is_remote_frame and not msg.is_extended_id
                and msg.arbitration_id in self._wanted)

    def receive(self, msg: can.Message) -> bool:
        """Queue a frame for the devices (handled at the next tick); False if no device listens to its ID."""
        if not self.wants(msg):
            return False
        with self._lock:
            self._queue.append(msg)
        return True

    def tick(self, now: float, positions=None, spool_feedback=None) -> list[can.Message]:
        """Handle the queued frames and the timers at `now`, with the cylinder positions (m) and the spool
        positions (normalised) of this instant; returns the frames the devices send."""
        with self._context():
            t = self._device_time(now)
            self._last = t
            for i, d in enumerate(self.sensors):
                d.update_inputs(t, None if positions is None else float(positions[i]))
            for i, d in enumerate(self.valves):
                d.update_inputs(t, None if spool_feedback is None else float(spool_feedback[i]))
            queue, self._queue = self._queue, []
            for msg in queue:
                self._dispatch(msg, t)
            self._sched.run_until(t)
            for d in self.devices.values():
                d.on_tick(t)
            out, self._outbox = self._outbox, []
        self.frames_out += len(out)
        return out

    def _dispatch(self, msg: can.Message, t: float) -> None:
        cob, data = msg.arbitration_id, bytes(msg.data)
        self.frames_in += 1
        for d in self.devices.values():
            d._now = t
            cb = d.link.subs.get(cob)
            if cb is None:
                continue
            d.on_frame(cob, data, t)
            try:
                cb(cob, data)
            except Exception:                   # noqa: BLE001 - a bad frame must not stop the machine
                log.exception("%s: frame 0x%03X %s", d.name, cob, data.hex())
            if cob == NMT_ID:
                d.on_nmt_command(data)

    @property
    def spool_commands(self) -> list[float]:
        """What each valve's spool is commanded to, boom, arm, bucket (normalised; 0 = neutral)."""
        with self._lock:
            return [v.spool_command for v in self.valves]

    # ---------------------------------------------------------- thread interface
    def serve(self, bus: can.BusABC, state=None, *, until=None, period: float = 0.001, other=None) -> None:
        """Run the devices on `bus` in this thread until `until()` or `stop_thread()`: answer each frame
        at once, tick the timers every `period`. `state()` gives (positions, spool feedback); `other(msg)`
        gets every frame no device listens to."""
        t0 = time.monotonic()
        self.set_clock(0.0)
        next_tick = t0
        while not self._stop.is_set() and (until is None or not until()):
            msg = bus.recv(max(0.0, min(next_tick - time.monotonic(), 0.05)))
            mine = False
            while msg is not None:
                if self.receive(msg):
                    mine = True
                elif other is not None:
                    other(msg)
                msg = bus.recv(0.0)
            now = time.monotonic()
            if mine or now >= next_tick:
                pos, fb = state() if state is not None else (None, None)
                for frame in self.tick(now - t0, pos, fb):
                    try:
                        bus.send(frame, timeout=0.01)
                    except (can.CanError, OSError) as exc:
                        log.warning("canopen devices: could not send 0x%03X: %s", frame.arbitration_id, exc)
                if now >= next_tick:
                    next_tick = next_tick + period if now - next_tick < period else now + period

    def start_thread(self, bus: can.BusABC, state=None, *, period: float = 0.001, other=None) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self.serve, args=(bus, state), daemon=True,
                                        kwargs={"period": period, "other": other}, name="exhil-canopen-devices")
        self._thread.start()

    def stop_thread(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._thread = None
        self._stop.clear()

    # ---------------------------------------------------------- fault injection (any thread)
    def inject(self, node: str, action: str, **kw) -> None:
        """Fault injection by name (the fault matrix): stop_heartbeat, resume_heartbeat, emcy (code=),
        enter_pre_operational, leave_active (to=), abort_sdo (index=, sub=, code=), wrong_identity
        (vendor=, product=, revision=), go_silent."""
        with self._context():
            getattr(self.devices[node], action)(**kw)

    def describe(self) -> list[dict]:
        with self._lock:
            return [d.describe() for d in self.devices.values()]


__all__ = ["CanopenDevices", "EmulatedDevice", "EmulatedSensor", "EmulatedValve"]

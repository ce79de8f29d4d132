"""The CANopen devices a CANopen machine's plant emulates, each built from its EDS file (dbc/eds/): a CiA 406
linear position sensor and a CiA 408 proportional valve per cylinder, on durand's responder nodes
(plant_server/durand_adapter.py, the one module that imports durand). A device's object dictionary is its
EDS's (the EDS is the one description of each device), with the CiA 301 objects durand lacks (1003h
pre-defined error field, the TPDO event timer 1800h:05, the RPDO deadline 1400h:05, reset-communication
defaults); then the CiA 408 device state machine, the CiA 406 sensor value, and fault injection.

The device set (plant_server/canopen_devices.py) builds them, hands them their frames and ticks them.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager

from dbc.canopen_map import HEARTBEAT_BASE, NodeSpec, dsm_state_name, measuring_step, spool_step
from plant_server.durand_adapter import (DT, EDS_ACCESS, PDO_INVALID, Array, Link, Record, SDODomainAbort,
                                         StateEnum, Variable, make_node, remove_object)

log = logging.getLogger("exhil.plant.canopen")

EMCY_RPDO_TIMEOUT = 0x8250          # CiA 301: RPDO timeout
EMCY_RESET = 0x0000                 # CiA 301: error reset or no error
EMCY_DEVICE = 0x5000                # CiA 301: device hardware (the default code of an injected device fault)
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_COMMUNICATION = 1 << 4       # CiA 301 1001h bit 4

_EPS = 1e-9

# ---------------------------------------------------------------------------------- one device
_COMM_BUILT_BY_DURAND = {0x1000, 0x1001, 0x1005, 0x1008, 0x1009, 0x100A, 0x1014, 0x1015, 0x1017, 0x1018, 0x1200}


def _is_pdo_object(index: int) -> bool:
    return 0x1400 <= index <= 0x1BFF


class EmulatedDevice:
    """One CANopen node: a durand Node whose object dictionary is its EDS's."""

    kind = "device"

    def __init__(self, devices, spec: NodeSpec):
        self.devices = devices               # the device set (canopen_devices.CanopenDevices): its link's owner
        self.spec = spec
        self.name = spec.name
        self.node_id = spec.node_id
        self.eds = spec.od                   # canopen's reading of the EDS
        self.link = Link(devices, spec.node_id)
        self.node = make_node(self.link, spec.node_id, self.eds)      # with the adapted PDOs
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
            remove_object(od, obj)
        for obj in eds.values():
            index = obj.index
            if index in _COMM_BUILT_BY_DURAND or (_is_pdo_object(index) and index in od):
                self._align_access(obj)
                continue
            if index == 0x1003:
                self._build_error_field(obj)
                continue
            if hasattr(obj, "data_type"):
                od[index] = Variable(DT(obj.data_type), EDS_ACCESS[obj.access_type], name=obj.name)
            elif type(obj).__name__ == "ODArray":
                subs = [s for s in obj.values() if s.subindex > 0]
                od[index] = Array(Variable(DT(subs[0].data_type), EDS_ACCESS[subs[0].access_type], name=subs[0].name),
                                  length=len(subs), mutable=EDS_ACCESS[obj[0].access_type] == "rw", name=obj.name)
            else:
                rec = Record(name=obj.name)
                for s in obj.values():
                    if s.subindex:
                        rec[s.subindex] = Variable(DT(s.data_type), EDS_ACCESS[s.access_type], name=s.name)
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
            var.access = EDS_ACCESS[s.access_type]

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
                                         and EDS_ACCESS[s.access_type] in ("ro", "const")):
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

    def _restart_event_timer(self, k: int) -> None:
        self._tpdo_due[k] = None

    def _event_timer(self, k: int, tpdo, now: float) -> None:
        if tpdo.transmission_type < 254 or not tpdo.active:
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
        if tpdo.transmission_type >= 254 and tpdo.active:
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
            if rpdo.receives(self.link.subs.get(cob_id)):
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


__all__ = ["EmulatedDevice", "EmulatedSensor", "EmulatedValve"]

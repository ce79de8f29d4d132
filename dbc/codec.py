"""The bus contract: encode and decode frames *by role*, through a DBC, with E2E protection.

Nodes never name a frame ID, a scale or a byte layout: they name roles ("boom.position",
"valves.enable", ...). A profile maps each role to a DBC message and signal, and says how each message
is protected (dbc/e2e.py). Pointing a node at other hardware is a new DBC and a new mapping, not new code.

    contract = BusContract.from_profile(profile)
    frames = contract.encode_roles({"boom.valve_command": 0.2, ...})  # one Frame per DBC message
    msgs = contract.encode_roles({...}, frame=CanFrame.build)        # ... or the sender's own frame type
    decoded = contract.decode(msg)     # DecodedFrame, or None for an ID the contract does not know

The contract is bytes in, bytes out, as cantools is: an encoder gives each frame's ID, payload and format
as plain data (a dbc.frame.Frame, or what the `frame` callable it is given makes of them: a node passes
its bus's message type, exhil_lib/frames.py), and decode reads a received frame's ID, flags and payload
(a can.Message, or a Frame). It imports no bus library.

`decode` never raises: a frame of the wrong length or with a bad CRC comes back with `length_ok` /
`crc_ok` False and no values, for the receiver's supervisor to act on.

Encoding clamps a physical value to its signal's [minimum, maximum] first (a sensor saturates at the
end of its range, a spool command at full travel): a value outside the range would otherwise wrap
around in the raw bits (-0.1 mm read back as +1.31 m).

Units: nodes speak the project's units (SI, normalised valve commands -1..1). A foreign DBC may carry
a role in other units (a valve set point in %, a time in ms). The profile's optional [scaling] table
gives, per role, the factor from the role's unit to the signal's physical unit:
    signal value = factor * role value         (e.g. "boom.valve_command" = 100.0 for a set point in %)
encode multiplies before clamping to the signal's range, decode divides; a role without an entry has
factor 1 (the bench needs none). Position sensors are not scaled here: their offset, scale and sign
are the profile's [calibration], applied by the nodes.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import math

import cantools
import numpy as np

from dbc.e2e import Scheme, j1939_checksum, profile2_crc
from dbc.frame import Frame
from dbc.quantise import KIND_FLOAT, KIND_LINEAR, quantise, quantiser_params

DBC_DIR = Path(__file__).resolve().parent


class IntelLayout:
    """The bit layout of a DBC message whose signals are all little-endian integers (both shipped DBCs),
    packed into and out of one int: ~4x faster than cantools' generic encode and decode, which pack through
    two bitstruct formats and dicts. Scaling and rounding stay cantools' own (each signal's conversion
    object), so the bytes are cantools' bytes; hil_tests/test_dbc.py checks that bit for bit on random
    values (test_fast_layout_packs_and_unpacks_exactly_as_cantools). Other messages (Motorola byte order, floats, multiplexing) keep cantools' path."""

    def __init__(self, message: cantools.database.Message):
        self.length = message.length
        self.fields = tuple(
            (s.name, s.start, (1 << s.length) - 1, s.length, s.is_signed,
             -(1 << (s.length - 1)) if s.is_signed else 0,
             (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1,
             s.conversion.numeric_scaled_to_raw, s.conversion.raw_to_scaled)
            for s in message.signals)

    @staticmethod
    def suits(message: cantools.database.Message) -> bool:
        return (not message.is_multiplexed() and not message.is_container and bool(message.signals)
                and all(s.byte_order == "little_endian" and not s.is_float and s.start + s.length <= 8 * message.length
                        for s in message.signals))

    def pack(self, values: dict) -> bytearray | None:
        """The payload, or None where a raw value does not fit its bits (cantools then raises its error)."""
        word = 0
        for name, start, mask, _, _, lo, hi, to_raw, _ in self.fields:
            raw = to_raw(values[name])
            if raw < lo or raw > hi:
                return None
            word |= (raw & mask) << start
        return bytearray(word.to_bytes(self.length, "little"))

    def unpack(self, data) -> dict:
        word = int.from_bytes(data, "little")
        out = {}
        for name, start, mask, bits, signed, _, _, _, to_scaled in self.fields:
            raw = (word >> start) & mask
            if signed and raw >> (bits - 1):
                raw -= 1 << bits
            out[name] = to_scaled(raw, False)
        return out


@dataclass(frozen=True)
class E2ESpec:
    scheme: Scheme
    counter_signal: str | None = None
    crc_signal: str | None = None
    data_id: int = 0
    # byte holding the J1939 checksum nibble (high nibble) and counter (low nibble)
    checksum_byte: int = 7


@dataclass(slots=True)
class DecodedFrame:
    message: str
    values: dict[str, float]          # role -> physical value (only the roles mapped on this message)
    counter: int | None
    crc_ok: bool
    length_ok: bool
    timestamp: float
    frame_id: int

    @property
    def valid(self) -> bool:
        return self.crc_ok and self.length_ok


@dataclass
class FrameCodec:
    """One DBC message: its signals, the roles mapped onto them, its E2E scheme and tx counter."""

    message: cantools.database.Message
    roles: dict[str, str]                     # role -> signal name
    e2e: E2ESpec
    tx_counter: int = 0
    _template: dict[str, float] = field(default_factory=dict)
    scales: dict[str, float] = field(default_factory=dict)   # role -> factor (signal = factor * role), != 1 only

    def __post_init__(self) -> None:
        # every signal needs a value when encoding: start from the DBC's initial values (or 0)
        self._template = {s.name: _initial_value(s) for s in self.message.signals}
        sigs = {s.name: s for s in self.message.signals}
        self._length = self.message.length
        self._frame_id = self.message.frame_id
        self._extended = self.message.is_extended_frame
        self._role_items = tuple(self.roles.items())
        self._limits = {role: (_bound(sigs[sig].minimum, -math.inf), _bound(sigs[sig].maximum, math.inf))
                        for role, sig in self.roles.items()}
        self.scales = {role: float(f) for role, f in self.scales.items() if role in self.roles and float(f) != 1.0}
        self._scaled_items = tuple(self.scales.items())
        self._layout = IntelLayout(self.message) if IntelLayout.suits(self.message) else None

    @property
    def name(self) -> str:
        return self.message.name

    @property
    def frame_id(self) -> int:
        return self.message.frame_id

    def encode(self, values_by_role: dict[str, float], frame=Frame):
        """frame(arbitration_id, payload, is_extended_id) of this message with these role values."""
        data = dict(self._template)
        roles = self.roles
        limits = self._limits
        scales = self.scales
        for role, value in values_by_role.items():
            sig = roles.get(role)
            if sig is not None:
                if scales:
                    f = scales.get(role)
                    if f is not None:
                        value = value * f
                lo, hi = limits[role]
                data[sig] = lo if value < lo else (hi if value > hi else value)
        counter = self.tx_counter
        self.tx_counter = (counter + 1) & 0x0F
        e2e = self.e2e
        if e2e.counter_signal:
            data[e2e.counter_signal] = counter
        payload = self._layout.pack(data) if self._layout is not None else None
        if payload is None:
            payload = bytearray(self.message.encode(data, scaling=True, padding=False, strict=False))
        if e2e.scheme is Scheme.AUTOSAR_P2:
            payload[0] = profile2_crc(payload, e2e.data_id)
        elif e2e.scheme is Scheme.J1939:
            b = e2e.checksum_byte
            payload[b] = (payload[b] & 0x0F)
            payload[b] |= j1939_checksum(payload, self.message.frame_id, b) << 4
        return frame(self._frame_id, payload, self._extended)

    def encoder(self, roles: list[str], frame=Frame):
        """The 1 kHz path: a function (values of `roles`, in order) -> frame, equal to encode()
        (dbc/fastpath.py)."""
        from dbc.fastpath import encoder
        return encoder(self, list(roles), frame)

    def decoder(self, roles: list[str]):
        """The 1 kHz path: a function payload -> (counter, values of `roles`), or BAD_LENGTH / BAD_CRC
        (dbc/fastpath.py)."""
        from dbc.fastpath import decoder
        return decoder(self, list(roles))

    def decode(self, msg) -> DecodedFrame:
        data = msg.data
        if len(data) != self._length:
            return DecodedFrame(self.name, {}, None, False, False, msg.timestamp, msg.arbitration_id)
        e2e = self.e2e
        scheme = e2e.scheme
        if scheme is Scheme.AUTOSAR_P2:
            crc_ok = data[0] == profile2_crc(data, e2e.data_id)
        elif scheme is Scheme.J1939:
            b = e2e.checksum_byte
            crc_ok = (data[b] >> 4) == j1939_checksum(data, self._frame_id, b)
        else:
            crc_ok = True
        if not crc_ok:
            return DecodedFrame(self.name, {}, None, False, True, msg.timestamp, msg.arbitration_id)
        try:
            if self._layout is not None:
                signals = self._layout.unpack(data)
            else:
                signals = self.message.decode_simple(data, decode_choices=False, scaling=True)
        except Exception:  # noqa: BLE001 - a payload cantools cannot parse is just an invalid frame
            return DecodedFrame(self.name, {}, None, False, True, msg.timestamp, msg.arbitration_id)
        counter = int(signals[e2e.counter_signal]) if e2e.counter_signal else None
        values = {role: signals[sig] for role, sig in self._role_items}
        for role, f in self._scaled_items:
            values[role] = values[role] / f
        return DecodedFrame(self.name, values, counter, True, True, msg.timestamp, msg.arbitration_id)


def _bound(value, default: float) -> float:
    return default if value is None else float(value)


def _initial_value(signal) -> float:
    if signal.raw_initial is not None:
        # the DBC's GenSigStartValue is a raw value: as a physical value through the signal's scaling
        # (e.g. J1939 reserved bits sent as 1s, a set point's neutral)
        return signal.conversion.raw_to_scaled(signal.raw_initial, decode_choices=False)
    lo = signal.minimum if signal.minimum is not None else 0.0
    hi = signal.maximum if signal.maximum is not None else 0.0
    return 0.0 if lo <= 0.0 <= hi else lo


def load_dbc(path: str | Path) -> cantools.database.Database:
    """A DBC file, parsed once per process (every node's contract reads the same file; parsing takes
    ~45 ms). The database is only read: each contract keeps its own codecs and counters."""
    p = Path(path).resolve()
    return _load_dbc(str(p), p.stat().st_mtime_ns)


@functools.lru_cache(maxsize=16)
def _load_dbc(path: str, mtime_ns: int) -> cantools.database.Database:
    return cantools.database.load_file(path, strict=True)


class ContractError(ValueError):
    """The profile's mapping and the DBC do not fit together."""


class BusContract:
    """A DBC plus the profile's role mapping and E2E settings."""

    def __init__(self, db: cantools.database.Database, signals: dict[str, str],
                 e2e: dict[str, dict], source: str = "?", scaling: dict[str, float] | None = None):
        self.db = db
        self.source = source
        scaling = dict(scaling or {})
        for role, factor in scaling.items():
            if role not in signals:
                raise ContractError(f"[scaling] {role!r}: the profile maps no signal to this role")
            if isinstance(factor, bool) or not isinstance(factor, (int, float)) \
                    or not math.isfinite(factor) or factor == 0:
                raise ContractError(f"[scaling] {role!r}: factor {factor!r} is not a finite non-zero number")
        self.scaling = scaling
        by_message: dict[str, dict[str, str]] = {}
        for role, ref in signals.items():
            try:
                msg_name, sig_name = ref.split(".", 1)
            except ValueError:
                raise ContractError(f"role {role!r}: {ref!r} is not MESSAGE.Signal") from None
            try:
                message = db.get_message_by_name(msg_name)
            except KeyError:
                raise ContractError(f"role {role!r}: no message {msg_name!r} in {source}") from None
            if sig_name not in {s.name for s in message.signals}:
                raise ContractError(f"role {role!r}: message {msg_name} has no signal {sig_name!r}")
            by_message.setdefault(msg_name, {})[role] = sig_name
        self.codecs: dict[str, FrameCodec] = {}
        for msg_name, roles in by_message.items():
            message = db.get_message_by_name(msg_name)
            self.codecs[msg_name] = FrameCodec(message, roles, _e2e_spec(message, e2e.get(msg_name)),
                                               scales={r: scaling[r] for r in roles if r in scaling})
        self._by_id = {(c.message.frame_id, c.message.is_extended_frame): c for c in self.codecs.values()}
        self._role_to_codec = {role: c for c in self.codecs.values() for role in c.roles}

    @classmethod
    def from_files(cls, dbc_path: str | Path, signals: dict[str, str], e2e: dict[str, dict],
                   scaling: dict[str, float] | None = None) -> "BusContract":
        return cls(load_dbc(dbc_path), signals, e2e, source=str(dbc_path), scaling=scaling)

    @classmethod
    def from_profile(cls, profile) -> "BusContract":
        # [scaling] is optional; exhil_lib.profile keeps tables it does not know in Profile.extra
        scaling = getattr(profile, "scaling", None)
        if scaling is None:
            scaling = (getattr(profile, "extra", None) or {}).get("scaling")
        return cls.from_files(profile.dbc_path, profile.signals, profile.e2e, scaling=scaling)

    # --- lookups -------------------------------------------------------------------------------
    def has_role(self, role: str) -> bool:
        return role in self._role_to_codec

    def codec_for_role(self, role: str) -> FrameCodec:
        try:
            return self._role_to_codec[role]
        except KeyError:
            raise ContractError(f"the profile maps no signal to role {role!r}") from None

    def message_for_role(self, role: str) -> str:
        return self.codec_for_role(role).name

    def frame_id(self, role: str) -> int:
        return self.codec_for_role(role).frame_id

    def cycle_time(self, role: str) -> float | None:
        ms = self.codec_for_role(role).message.cycle_time
        return ms / 1000.0 if ms else None

    def signal(self, role: str):
        codec = self.codec_for_role(role)
        return codec.message.get_signal_by_name(codec.roles[role])

    def scale_factor(self, role: str) -> float:
        """The profile's [scaling] factor of a role: signal value = factor * role value (1 if none)."""
        return self.codec_for_role(role).scales.get(role, 1.0)

    def resolution(self, role: str) -> float:
        """One raw step of the role's signal, in the role's unit."""
        return float(self.signal(role).scale) / abs(self.scale_factor(role))

    def quantise(self, role: str, value: float) -> float:
        """The value a receiver decodes after `value` went through the frame: clamped, then rounded
        to the signal's raw resolution, exactly as cantools encodes and decodes it."""
        return self.quantiser(role)(value)

    def quantiser_params(self, role: str) -> np.ndarray:
        """What `quantise` (dbc/quantise.py) needs for one role: its kind, range, scale, offset and the
        profile's [scaling] factor."""
        codec = self.codec_for_role(role)
        lo, hi = codec._limits[role]
        conv = self.signal(role).conversion
        kind = KIND_FLOAT if getattr(conv, "is_float", False) else KIND_LINEAR
        return quantiser_params(kind, float(lo), float(hi), float(conv.scale), float(conv.offset),
                                codec.scales.get(role))

    def quantiser(self, role: str):
        """`quantise` for one role, as a function of the value (dbc/quantise.py: the same float
        operations as cantools' LinearConversion, raw = round((v - offset) / scale); v' = raw * scale +
        offset)."""
        q = self.quantiser_params(role)
        return lambda v: float(quantise(q, float(v)))

    def can_filters(self, roles) -> list[dict]:
        """Kernel-side receive filters (python-can format) for the frames carrying these roles."""
        seen, filters = set(), []
        for role in roles:
            c = self.codec_for_role(role)
            key = (c.frame_id, c.message.is_extended_frame)
            if key not in seen:
                seen.add(key)
                mask = 0x1FFFFFFF if c.message.is_extended_frame else 0x7FF
                filters.append({"can_id": c.frame_id, "can_mask": mask, "extended": c.message.is_extended_frame})
        return filters

    # --- encode / decode ---------------------------------------------------------------------
    def encode_roles(self, values_by_role: dict[str, float], frame=Frame) -> list:
        """One frame per DBC message touched by these roles, in a stable order: each
        frame(arbitration_id, payload, is_extended_id) (a Frame unless told)."""
        grouped: dict[str, dict[str, float]] = {}
        for role, value in values_by_role.items():
            grouped.setdefault(self.codec_for_role(role).name, {})[role] = value
        return [self.codecs[name].encode(vals, frame) for name, vals in grouped.items()]

    def encoder(self, roles: list[str], frame=Frame):
        """The 1 kHz path of encode_roles: a function (values of `roles`, in order) -> frames (one per
        message), compiled once (dbc/fastpath.py)."""
        from dbc.fastpath import RoleEncoder
        return RoleEncoder(self, list(roles), frame)

    def encode(self, message_name: str, values_by_role: dict[str, float], frame=Frame):
        return self.codecs[message_name].encode(values_by_role, frame)

    def reseal(self, msg) -> None:
        """Recompute the E2E CRC of a frame in place (fault injection: corrupt one field, not the CRC)."""
        codec = self._by_id.get((msg.arbitration_id, msg.is_extended_id))
        if codec is not None and codec.e2e.scheme is Scheme.AUTOSAR_P2:
            msg.data[0] = profile2_crc(msg.data, codec.e2e.data_id)
        elif codec is not None and codec.e2e.scheme is Scheme.J1939:
            b = codec.e2e.checksum_byte
            msg.data[b] = (msg.data[b] & 0x0F) | (j1939_checksum(msg.data, codec.frame_id, b) << 4)

    def decode(self, msg) -> DecodedFrame | None:
        codec = self._by_id.get((msg.arbitration_id, msg.is_extended_id))
        if codec is None or msg.is_error_frame or msg.is_remote_frame:
            return None
        return codec.decode(msg)


def _e2e_spec(message, cfg: dict | None) -> E2ESpec:
    if not cfg:
        return E2ESpec(Scheme.NONE)
    scheme = Scheme(cfg.get("scheme", "autosar-p2"))
    attrs = message.dbc.attributes if message.dbc is not None else {}
    data_id = cfg.get("data_id")
    if data_id is None:
        data_id = attrs["E2EDataId"].value if "E2EDataId" in attrs else message.frame_id & 0xFF
    return E2ESpec(scheme=scheme, counter_signal=cfg.get("counter"), crc_signal=cfg.get("crc"),
                   data_id=int(data_id), checksum_byte=int(cfg.get("checksum_byte", message.length - 1)))


def _choices(signal) -> dict[str, int]:
    return {str(name): int(value) for value, name in (signal.choices or {}).items()}


def choice_value(contract: BusContract, role: str, name: str) -> int:
    """The raw value of a named choice (VAL_ entry) of the signal behind a role, e.g. ECU mode AUTO."""
    table = _choices(contract.signal(role))
    if name not in table:
        raise ContractError(f"role {role!r}: signal has no value named {name!r} (has {sorted(table)})")
    return table[name]


def choice_table(contract: BusContract, role: str) -> dict[str, int]:
    return _choices(contract.signal(role))

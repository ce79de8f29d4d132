"""The 1 kHz path through the contract: an encoder and a decoder per message, built once, for the roles a
node sends or reads, compiled to straight-line Python.

    encode = codec.encoder(["boom.valve_command", "arm.valve_command", ...], frame=CanFrame.build)  # set-up
    msg = encode(0.12, -0.3, ...)       # in the tick: frame(ID, payload, extended), counter and E2E applied
    decode = codec.decoder(["boom.position", "boom.sensor_status"])
    r = decode(msg.data)             # (counter, position, status), or BAD_LENGTH / BAD_CRC

Where FrameCodec.encode/decode take and build dicts and loop over every signal (the general path: tools,
tests, foreign layouts), these are generated for one message and one list of roles: the bit positions,
masks, scale factors and limits are constants in the code, the role values are arguments and results, and
no dict is built. They read only cantools' public data of each signal (start, length, byte order,
is_signed, is_float, scale, offset, minimum, maximum; `Signal.scaled_to_raw` for the bits no role sets).
The arithmetic is the one cantools' `BaseConversion.factory` picks for a signal's scale and offset:
raw = round(v) and v = raw where scale is 1 and offset 0; the exact integer division where both are
integers; raw = round((v - offset) / scale), v = raw * scale + offset otherwise. The bytes and the values
are cantools' own, bit for bit: hil_tests/test_fastpath.py checks both against cantools' encode and decode
for every message of every shipped DBC, and that nothing private of cantools is read. A message whose
layout this does not cover (Motorola byte order, floats, multiplexing) gets FrameCodec's general path
behind the same call.
"""

from __future__ import annotations

import math

from dbc.e2e import _CRC8H2F_TABLE, Scheme, j1939_checksum
from dbc.frame import Frame

BAD_LENGTH = -1      # what a decoder returns for a frame of the wrong length
BAD_CRC = -2         # ... and for one that fails its E2E check (CRC or checksum)


def _is_integer(x) -> bool:
    return isinstance(x, int) or (isinstance(x, float) and x.is_integer())


def _to_raw(signal, v: str) -> str | None:
    """cantools' scaled -> raw for this signal, as an expression of `v` (None: not covered)."""
    if signal.is_float:
        return None
    scale, offset = signal.scale, signal.offset
    if scale == 1 and offset == 0:
        return f"round({v})"
    if _is_integer(scale) and _is_integer(offset):
        return f"_lin_int({v}, {int(offset)!r}, {int(scale)!r})"
    if offset == 0:                  # v - 0 is v (-0.0 too): one operation less
        return f"round({v} / {scale!r})"
    return f"round(({v} - {offset!r}) / {scale!r})"


def _to_scaled(signal, r: str) -> str | None:
    """cantools' raw -> scaled (choices not decoded), as an expression of `r`."""
    if signal.is_float:
        return None
    scale, offset = signal.scale, signal.offset
    if scale == 1 and offset == 0:
        return r
    if _is_integer(scale) and _is_integer(offset):
        return f"{r} * {int(scale)!r} + {int(offset)!r}"
    return f"{r} * {scale!r} + {offset!r}"


def _lin_int(value, offset, scale):
    """cantools' scaled -> raw for integer scale and offset (exact where the division is)."""
    raw = value - offset
    quotient, remainder = divmod(raw, scale)
    return round(quotient if remainder == 0 else raw / scale)


def _crc_lines(byte, length: int, data_id: int, out: str) -> list[str]:
    """AUTOSAR profile 2's CRC8H2F over bytes 1 .. length-1 and the data ID, unrolled (the table is
    dbc/e2e.py's): `byte(k)` is the expression of byte k."""
    lines = [f"    c = _T[{0xFF} ^ {byte(1)}]"] if length > 1 else ["    c = 255"]
    lines += [f"    c = _T[c ^ {byte(k)}]" for k in range(2, length)]
    lines.append(f"    {out} = _T[c ^ {data_id & 0xFF}] ^ 255")
    return lines


def _covered(codec) -> bool:
    m = codec.message
    return (codec._layout is not None and m.length <= 8
            and all(_to_raw(s, "v") is not None for s in m.signals))


def _compile(name: str, source: str, env: dict):
    code = compile(source, f"<fastpath {name}>", "exec")
    scope = dict(env)
    exec(code, scope)             # noqa: S102 - our own generated code, from the DBC's constants
    return scope[name]


def encoder(codec, roles: list[str], frame=Frame):
    """A function (value of roles[0], value of roles[1], ...) -> frame(arbitration_id, payload,
    is_extended_id), equal to `codec.encode(dict(zip(roles, values)), frame)`; roles not on this message
    are refused."""
    for role in roles:
        if role not in codec.roles:
            raise KeyError(f"{codec.name} carries no role {role!r}")
    args = [f"a{k}" for k in range(len(roles))]
    if not _covered(codec):
        def general(*values):
            return codec.encode(dict(zip(roles, values)), frame)
        return general
    m = codec.message
    sigs = {s.name: s for s in m.signals}
    # the last role on a signal wins, as in encode() (several roles may share one signal)
    last = {}
    for k, role in enumerate(roles):
        last[codec.roles[role]] = k
    counter_sig = codec.e2e.counter_signal
    base = 0                      # the template's raw bits of every signal no role sets
    for s in m.signals:
        if s.name in last or s.name == counter_sig:
            continue
        raw = s.scaled_to_raw(codec._template[s.name])
        base |= (raw & ((1 << s.length) - 1)) << s.start
    lines = [f"def encode({', '.join(args)}):"]
    for sig_name, k in last.items():
        s, role = sigs[sig_name], roles[k]
        lo, hi = codec._limits[role]
        v = f"a{k}"
        f = codec.scales.get(role)
        if f is not None:
            lines.append(f"    {v} = {v} * {f!r}")
        if lo != -math.inf:
            lines.append(f"    if {v} < {lo!r}: {v} = {lo!r}")
        if hi != math.inf:
            lines.append(f"    elif {v} > {hi!r}: {v} = {hi!r}" if lo != -math.inf else f"    if {v} > {hi!r}: {v} = {hi!r}")
        rlo = -(1 << (s.length - 1)) if s.is_signed else 0
        rhi = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
        lines.append(f"    r{k} = {_to_raw(s, v)}")
        lines.append(f"    if r{k} < {rlo} or r{k} > {rhi}: return _general({', '.join(args)})")
    lines.append("    c = _codec.tx_counter")
    lines.append("    _codec.tx_counter = (c + 1) & 15")
    word = [str(base)]
    for sig_name, k in last.items():
        s = sigs[sig_name]
        word.append(f"((r{k} & {(1 << s.length) - 1}) << {s.start})")
    if counter_sig:
        cs = sigs[counter_sig]
        word.append(f"((c & {(1 << cs.length) - 1}) << {cs.start})")
    e2e = codec.e2e
    lines.append(f"    w = {' | '.join(word)}")
    lines.append(f"    p = bytearray(w.to_bytes({m.length}, 'little'))")
    if e2e.scheme is Scheme.AUTOSAR_P2:       # the CRC from the payload's bytes (small ints), into byte 0
        lines += _crc_lines(lambda k: f"p[{k}]", m.length, e2e.data_id, "p[0]")
    if e2e.scheme is Scheme.J1939:
        b = e2e.checksum_byte
        lines.append(f"    p[{b}] = (p[{b}] & 15) | (_j1939(p, {m.frame_id}, {b}) << 4)")
    lines.append(f"    return _frame({m.frame_id}, p, {m.is_extended_frame})")

    def _general(*values):
        return codec.encode(dict(zip(roles, values)), frame)
    return _compile("encode", "\n".join(lines) + "\n",
                    {"_codec": codec, "_T": _CRC8H2F_TABLE, "_j1939": j1939_checksum, "_frame": frame,
                     "_general": _general, "_lin_int": _lin_int, "round": round})


def decoder(codec, roles: list[str]):
    """A function payload -> (counter, value of roles[0], ...), equal to `codec.decode(msg)` (counter
    None without one), or BAD_LENGTH, or BAD_CRC (the E2E check failed)."""
    for role in roles:
        if role not in codec.roles:
            raise KeyError(f"{codec.name} carries no role {role!r}")
    e2e = codec.e2e
    if not _covered(codec):
        def general(data):
            f = codec.decode(Frame(codec.frame_id, data, codec.message.is_extended_frame))
            if not f.length_ok:
                return BAD_LENGTH
            if not f.crc_ok:
                return BAD_CRC
            return (f.counter, *(f.values[r] for r in roles))
        return general
    m = codec.message
    sigs = {s.name: s for s in m.signals}
    lines = ["def decode(d):", f"    if len(d) != {m.length}: return {BAD_LENGTH}"]
    if e2e.scheme is Scheme.AUTOSAR_P2:
        lines += _crc_lines(lambda k: f"d[{k}]", m.length, e2e.data_id, "crc")
        lines.append(f"    if d[0] != crc: return {BAD_CRC}")
    elif e2e.scheme is Scheme.J1939:
        b = e2e.checksum_byte
        lines.append(f"    if (d[{b}] >> 4) != _j1939(d, {m.frame_id}, {b}): return {BAD_CRC}")
    lines.append("    w = int.from_bytes(d, 'little')")

    def field(s, name):
        mask = (1 << s.length) - 1
        lines.append(f"    {name} = (w >> {s.start}) & {mask}" if s.start else f"    {name} = w & {mask}")
        if s.is_signed:
            sb = 1 << (s.length - 1)
            lines.append(f"    {name} = ({name} ^ {sb}) - {sb}")

    out = []
    if e2e.counter_signal:
        field(sigs[e2e.counter_signal], "c")
        out.append("c")
    else:
        out.append("None")
    for k, role in enumerate(roles):
        s = sigs[codec.roles[role]]
        field(s, f"r{k}")
        value = _to_scaled(s, f"r{k}")
        f = codec.scales.get(role)
        out.append(f"({value}) / {f!r}" if f is not None else value)
    lines.append(f"    return ({', '.join(out)},)")
    return _compile("decode", "\n".join(lines) + "\n", {"_T": _CRC8H2F_TABLE, "_j1939": j1939_checksum})


class RoleEncoder:
    """Roles that span several messages: `encode(values)` -> one frame per message (in the order the
    messages first appear in `roles`), each from its own compiled encoder; equal to
    BusContract.encode_roles(dict(zip(roles, values)), frame)."""

    def __init__(self, contract, roles: list[str], frame=Frame):
        groups: dict[str, list[int]] = {}
        for k, role in enumerate(roles):
            groups.setdefault(contract.codec_for_role(role).name, []).append(k)
        self._parts = [(encoder(contract.codecs[name], [roles[k] for k in ks], frame), ks)
                       for name, ks in groups.items()]

    def __call__(self, values) -> list:
        return [enc(*[values[k] for k in ks]) for enc, ks in self._parts]

"""The contract's 1 kHz path (dbc/fastpath.py) against cantools, the library it stands in for.

The compiled encoders and decoders read cantools' public data of each signal (bit layout, scale, offset,
limits) and redo cantools' arithmetic in straight-line code. These tests fail when cantools changes what
that relies on: the bytes and values of every message of every shipped DBC, equal to cantools' own
encode and decode, and no private attribute of cantools read to build them."""

from __future__ import annotations

import math

import cantools
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc.codec import BusContract, FrameCodec
from dbc.e2e import Scheme, j1939_checksum
from dbc.fastpath import BAD_CRC, BAD_LENGTH, _covered
from exhil_lib.profile import load_profile

# one profile per shipped DBC (realistic shares the bench's)
PROFILES = {"excavator.dbc": "bench", "foreign_j1939.dbc": "foreign-j1939", "canopen.dbc": "canopen",
            "canopen_cyclic.dbc": "canopen-cyclic"}


def every_signal_contract(profile_name: str) -> BusContract:
    """The profile's contract, with a role of its own for every signal no role maps (but the E2E
    counters and CRCs, which the codec sets itself): every bit of every message goes through the path."""
    profile = load_profile(profile_name)
    db = cantools.database.load_file(str(profile.dbc_path))
    signals = dict(profile.signals)
    mapped = set(signals.values())
    e2e_fields = {cfg.get(k) for cfg in profile.e2e.values() for k in ("counter", "crc")}
    for m in db.messages:
        for s in m.signals:
            ref = f"{m.name}.{s.name}"
            if ref not in mapped and s.name not in e2e_fields:
                signals[f"test.{m.name}.{s.name}"] = ref
    scaling = (getattr(profile, "extra", None) or {}).get("scaling")
    return BusContract.from_files(profile.dbc_path, signals, profile.e2e, scaling=scaling)


CODECS = [(dbc, codec) for dbc, name in PROFILES.items() for codec in every_signal_contract(name).codecs.values()]


def role_range(codec: FrameCodec, role: str) -> tuple[float, float]:
    """The role's values that fit the signal (its DBC range, else its raw range), in the role's unit."""
    s = codec.message.get_signal_by_name(codec.roles[role])
    raw_lo = -(1 << (s.length - 1)) if s.is_signed else 0
    raw_hi = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
    lo = s.minimum if s.minimum is not None else s.raw_to_scaled(raw_lo, False)
    hi = s.maximum if s.maximum is not None else s.raw_to_scaled(raw_hi, False)
    f = codec.scales.get(role, 1.0)
    return tuple(sorted((lo / f, hi / f)))


def seal(codec: FrameCodec, payload: bytearray) -> bytearray:
    """The frame's E2E field set: cantools' own AUTOSAR profile 2 CRC, or the J1939 checksum."""
    e2e = codec.e2e
    if e2e.scheme is Scheme.AUTOSAR_P2:
        payload[0] = compute_profile2_crc(bytes(payload), e2e.data_id)
    elif e2e.scheme is Scheme.J1939:
        b = e2e.checksum_byte
        payload[b] = (payload[b] & 0x0F) | (j1939_checksum(payload, codec.frame_id, b) << 4)
    return payload


def cantools_payload(codec: FrameCodec, roles: list[str], values: list[float], counter: int) -> bytes:
    """What cantools encodes for these role values: clamped to each signal's range, every other signal at
    its initial value, the counter in its signal; then sealed."""
    m = codec.message
    data = dict(codec._template)
    for role, v in zip(roles, values):
        s = m.get_signal_by_name(codec.roles[role])
        v = v * codec.scales.get(role, 1.0)
        if s.minimum is not None:
            v = max(v, s.minimum)
        if s.maximum is not None:
            v = min(v, s.maximum)
        data[s.name] = v
    if codec.e2e.counter_signal:
        data[codec.e2e.counter_signal] = counter
    return bytes(seal(codec, bytearray(m.encode(data, scaling=True, padding=False, strict=False))))


def test_every_message_of_every_shipped_dbc_is_on_the_fast_path():
    assert len({dbc for dbc, _ in CODECS}) == 4 and len(CODECS) >= 70
    slow = [f"{dbc}: {codec.name}" for dbc, codec in CODECS if not _covered(codec)]
    assert not slow, f"messages on cantools' slower general path: {slow}"


@pytest.mark.parametrize("dbc_name,codec", CODECS, ids=[f"{d}:{c.name}" for d, c in CODECS])
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_fast_path_bytes_and_values_are_cantools_own(dbc_name, codec, data):
    roles = list(codec.roles)
    values = []
    for role in roles:                    # in range, and a little beyond it: the encoder clamps
        lo, hi = role_range(codec, role)
        pad = 0.1 * (hi - lo)
        values.append(data.draw(st.floats(min_value=lo - pad, max_value=hi + pad), label=role))
    encode = codec.encoder(roles)
    counter = codec.tx_counter
    frame = encode(*values)
    assert (frame.arbitration_id, frame.is_extended_id) == (codec.message.frame_id, codec.message.is_extended_frame)
    assert bytes(frame.data) == cantools_payload(codec, roles, values, counter)
    general = codec.encode(dict(zip(roles, values)))          # the general path: the same bytes
    assert bytes(general.data) == cantools_payload(codec, roles, values, (counter + 1) & 0x0F)

    decode = codec.decoder(roles)
    payload = seal(codec, bytearray(data.draw(st.binary(min_size=codec.message.length,
                                                        max_size=codec.message.length), label="payload")))
    expected = codec.message.decode(bytes(payload), decode_choices=False, scaling=True)
    counter_signal = codec.e2e.counter_signal
    want = (int(expected[counter_signal]) if counter_signal else None,
            *(expected[codec.roles[r]] / codec.scales[r] if r in codec.scales else expected[codec.roles[r]]
              for r in roles))
    assert decode(payload) == want
    assert decode(payload[:-1]) == BAD_LENGTH
    if codec.e2e.scheme is not Scheme.NONE:
        b = 0 if codec.e2e.scheme is Scheme.AUTOSAR_P2 else codec.e2e.checksum_byte
        payload[b] ^= 0x10 if codec.e2e.scheme is Scheme.AUTOSAR_P2 else 0x70
        assert decode(payload) == BAD_CRC


# what the shipped DBCs lack: integer scale and offset (cantools' exact division), a float signal
_SYNTHETIC = '''VERSION ""
BU_: A
BO_ 291 SYNTH: 8 A
 SG_ Counts : 0|12@1- (2,-100) [-4000|3900] "" A
 SG_ Thirds : 12|10@1+ (3,0) [0|3000] "" A
 SG_ Plain : 22|10@1+ (1,0) [0|1023] "" A
 SG_ Fine : 32|16@1- (0.001,0.5) [-30|30] "" A
BO_ 292 FLOATS: 8 A
 SG_ Real : 0|32@1- (1,0) [-1000|1000] "" A
SIG_VALTYPE_ 292 Real : 1;
'''


def _synthetic_codec(name: str) -> FrameCodec:
    db = cantools.database.load_string(_SYNTHETIC, database_format="dbc")
    m = db.get_message_by_name(name)
    return BusContract(db, {f"r.{s.name}": f"{name}.{s.name}" for s in m.signals}, {}, source="test").codecs[name]


@settings(max_examples=300, deadline=None)
@given(counts=st.floats(-4200, 4100), thirds=st.integers(0, 1000).map(lambda k: 3 * k) | st.floats(-10, 3100),
       plain=st.floats(-5, 1030), fine=st.floats(-31, 31), payload=st.binary(min_size=8, max_size=8))
def test_integer_scales_round_as_cantools_does(counts, thirds, plain, fine, payload):
    codec = _synthetic_codec("SYNTH")
    assert _covered(codec)
    roles = list(codec.roles)
    values = [counts, thirds, plain, fine]
    assert bytes(codec.encoder(roles)(*values).data) == cantools_payload(codec, roles, values, 0)
    expected = codec.message.decode(payload, decode_choices=False, scaling=True)
    got = codec.decoder(roles)(payload)
    assert got == (None, *(expected[codec.roles[r]] for r in roles))
    assert [type(v) for v in got[1:]] == [type(expected[codec.roles[r]]) for r in roles]   # ints stay ints


def test_a_float_signal_takes_cantools_path_with_the_same_answers():
    codec = _synthetic_codec("FLOATS")
    assert not _covered(codec)
    frame = codec.encoder(["r.Real"])(1.25)
    assert bytes(frame.data) == codec.message.encode({"Real": 1.25}, scaling=True, padding=False, strict=False)
    assert codec.decoder(["r.Real"])(frame.data) == (None, 1.25)


class _Spy:
    """Stands in for a cantools object and notes every attribute read of it (of its signals and their
    conversions too); calls go to the real object."""

    def __init__(self, obj, seen: set, kind: str):
        object.__setattr__(self, "_obj", obj)
        object.__setattr__(self, "_seen", seen)
        object.__setattr__(self, "_kind", kind)

    def __getattr__(self, name):
        obj, seen, kind = object.__getattribute__(self, "_obj"), object.__getattribute__(self, "_seen"), \
            object.__getattribute__(self, "_kind")
        seen.add(f"{kind}.{name}")
        value = getattr(obj, name)
        if name == "signals":
            return [_Spy(s, seen, "Signal") for s in value]
        if name == "conversion":
            return _Spy(value, seen, "BaseConversion")
        if name == "get_signal_by_name":
            return lambda n: _Spy(value(n), seen, "Signal")
        return value


# one message per DBC, and the synthetic one (integer scales)
SPY_CASES = [next(c for c in CODECS if c[0] == dbc) for dbc in PROFILES] + [("synthetic", _synthetic_codec("SYNTH"))]


@pytest.mark.parametrize("dbc_name,codec", SPY_CASES, ids=[f"{d}:{c.name}" for d, c in SPY_CASES])
def test_the_fast_path_reads_only_public_attributes_of_cantools(dbc_name, codec):
    """Build the codec, its encoder and its decoder on spies of cantools' objects: every attribute read
    is public (cantools documents Message, Signal and BaseConversion with their members), so a release
    may not take it away unannounced."""
    seen: set[str] = set()
    spied = FrameCodec(_Spy(codec.message, seen, "Message"), dict(codec.roles), codec.e2e, scales=dict(codec.scales))
    roles = list(spied.roles)
    assert _covered(spied)
    mid = [sum(role_range(codec, r)) / 2 for r in roles]
    frame = spied.encoder(roles)(*mid)
    assert not math.isnan(sum(v for v in spied.decoder(roles)(frame.data)[1:]))
    private = sorted(a for a in seen if a.split(".", 1)[1].startswith("_"))
    assert not private, f"private cantools attributes read: {private} (all read: {sorted(seen)})"
    assert {"Signal.scale", "Signal.offset", "Signal.start", "Signal.length", "Signal.is_signed"} <= seen

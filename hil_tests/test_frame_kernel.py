"""The fast path's decoder compiled (dbc/frame_kernel.py) and the gateway's position frame read in one
compiled call (gateway/inputs.py position_frame_at), against the Python they stand in for.

- decode_pair gives the fast path's decoder's result (dbc/fastpath.py: cantools' own values, its tests
  say) for every message of every shipped DBC, on random payloads sealed, corrupt and of the wrong length;
- the compiled position reader and the reader in Python, fed the same frames (good ones, and frames with a
  bad CRC, a wrong length, a repeated or jumped counter, a spike, a value out of range, a sensor status
  set), leave the same measurements and the same supervisor behind, frame for frame: positions, their
  times and statuses, the latched fault with its reason, and every array of the supervisor's state.
About 15 s."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

from dbc.fastpath import BAD_CRC, BAD_LENGTH
from dbc.frame_kernel import NO_COUNTER, decode_pair, decode_plan
from exhil_lib.frames import CanFrame
from exhil_lib import roles
from hil_tests.test_fastpath import CODECS, seal


@njit(cache=False)
def _decode(plan, data):
    return decode_pair(plan, data)


def _pairs(codec):
    """The role lists a reader decodes with: one role, two, and each role first."""
    rs = list(codec.roles)
    out = [[rs[0]]]
    if len(rs) > 1:
        out += [[rs[0], rs[1]], [rs[-1], rs[0]]]
    return out


@pytest.mark.parametrize("dbc_name,codec", CODECS, ids=[f"{d}:{c.name}" for d, c in CODECS])
@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_the_compiled_decoder_is_the_fast_paths(dbc_name, codec, data):
    n = codec.message.length
    payload = seal(codec, bytearray(data.draw(st.binary(min_size=n, max_size=n), label="payload")))
    corrupt = bytearray(payload)
    corrupt[data.draw(st.integers(0, n - 1), label="byte")] ^= data.draw(st.integers(1, 255), label="flip")
    for roles_ in _pairs(codec):
        plan = decode_plan(codec, roles_)
        assert plan is not None
        decode = codec.decoder(roles_)
        for p in (payload, corrupt, payload[:-1], payload + b"\0"):
            want = decode(p)
            code, counter, v0, v1 = _decode(plan, bytearray(p))
            if want.__class__ is int:
                assert code == want and want in (BAD_LENGTH, BAD_CRC)
                continue
            assert code == 0
            assert counter == (NO_COUNTER if want[0] is None else want[0])
            assert v0 == want[1] and (len(roles_) == 1 or v1 == want[2])


def _frames(seed: int, codec, n: int = 1500):
    """Sensor frames of one message as a plant would send them, with faults now and then: (payload, dt)."""
    rng = random.Random(seed)
    enc_roles = [r for r in codec.roles if r.endswith(".position") or r.endswith(".sensor_status")]
    pos_role = next(r for r in enc_roles if r.endswith(".position"))
    has_status = len(enc_roles) > 1
    encode = codec.encoder([pos_role] + ([r for r in enc_roles if r != pos_role] if has_status else []),
                           CanFrame.build)
    out, x = [], 200.0
    for k in range(n):
        x += rng.uniform(-0.05, 0.05)                       # the sensor's own unit (mm on the bench)
        value = x
        what = rng.random()
        status = 0
        if what < 0.01:
            value = x + rng.choice((-1, 1)) * rng.uniform(20, 200)      # a spike
        elif what < 0.015:
            value = rng.choice((-500.0, 5000.0))                        # out of its range
        elif what < 0.02 and has_status:
            status = rng.randint(1, 3)
        msg = encode(value, status) if has_status else encode(value)
        data = bytearray(msg.data)
        if 0.02 <= what < 0.025:
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)      # a bit flipped
        elif 0.025 <= what < 0.03:
            data = data[:-1]                                             # the wrong length
        elif 0.03 <= what < 0.035:
            codec.tx_counter = (codec.tx_counter - 1) & 15               # the next one repeats this counter
        elif 0.035 <= what < 0.04:
            codec.tx_counter = (codec.tx_counter + rng.randint(2, 6)) & 15   # frames lost
        out.append(data)
    return out


def _parts(profile_name: str):
    """A gateway's parts with their inputs, as GatewayNode builds them, ECU and cycle started."""
    from dbc.codec import BusContract
    from exhil.running.run import START_DELAY, RunConfig, build_control, resolve_profile
    from gateway.assembly import build_parts
    cfg = RunConfig(profile=profile_name, controller="fo-astsmc")
    profile = resolve_profile(cfg)
    machine, _scenario, controller, table, ff = build_control(profile, cfg)
    contract = BusContract.from_profile(profile)
    parts = build_parts(profile, contract, machine, controller, table, ff, start_delay=START_DELAY)
    return parts, contract, profile.timing.period


def _state(parts):
    meas, sup = parts.measurements, parts.supervisor
    arrays = [a.copy() for a in sup.kernel_state]
    return (list(meas.position), list(meas.position_time), list(meas.sensor_status), sup.fault_code,
            sup.fault_reason, sup.latches_seen, arrays)


def _same(a, b) -> bool:
    for x, y in zip(a[:6], b[:6]):
        if x != y and not (isinstance(x, list) and all(u == v or (math.isnan(u) and math.isnan(v))
                                                         for u, v in zip(x, y))):
            return False
    return all(np.array_equal(u, v, equal_nan=True) for u, v in zip(a[6], b[6]))


@pytest.mark.parametrize("profile_name,seed", [("bench", 1), ("bench", 2), ("bench", 3), ("foreign-j1939", 4),
                                               ("canopen", 5)])
def test_the_compiled_position_reader_is_the_python_reader_frame_for_frame(profile_name, seed):
    runs = []
    for compiled in (True, False):
        parts, contract, period = _parts(profile_name)
        idx = seed % 3
        codec = contract.codec_for_role(roles.POSITION[idx])
        read = parts.inputs.position_reader(idx, compiled=compiled)
        assert (read.__name__ == "read") == compiled          # the compiled reader where asked for
        codec.tx_counter = 0
        states = []
        t = 1.0
        for data in _frames(seed, codec):
            read(CanFrame.build(codec.frame_id, data, False), t)
            states.append(_state(parts))
            t += period
        runs.append(states)
    compiled_states, python_states = runs
    assert compiled_states[-1][3] != 0                       # some fault latched on the way (the checks ran)
    for k, (a, b) in enumerate(zip(compiled_states, python_states)):
        assert _same(a, b), f"frame {k}: compiled {a[:6]} python {b[:6]}"

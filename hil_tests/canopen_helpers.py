"""What the CANopen machine's tests (hil_tests/test_canopen_devices.py, _bringup, _supervision, _closed_loop)
share: the profile, its CANopen configuration and contract as module fixtures, and the emulated devices
served on a thread on their own virtual bus with a gateway's bus beside them. A test module imports the
fixtures it uses so pytest finds them there."""

from __future__ import annotations

import uuid

import can
import pytest

from dbc.canopen_map import canopen_config
from dbc.codec import BusContract
from exhil_lib.profile import load_profile
from plant_server.canopen_devices import CanopenDevices


POSITIONS = [0.31, 0.42, 0.23]


@pytest.fixture(scope="module")
def profile():
    return load_profile("canopen")


@pytest.fixture(scope="module")
def cfg(profile):
    return canopen_config(profile)


@pytest.fixture(scope="module")
def contract(profile):
    return BusContract.from_profile(profile)


def _channel() -> str:
    return f"canopen-{uuid.uuid4().hex[:8]}"


class Served:
    """The devices on a thread on their own virtual bus, as the plant serves them during a bring-up."""

    def __init__(self, cfg, channel):
        self.devices = CanopenDevices(cfg)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.feedback = [0.0, 0.0, 0.0]
        self.devices.start_thread(self.bus, lambda: (POSITIONS, self.feedback))

    def close(self):
        self.devices.stop_thread()
        self.bus.shutdown()


@pytest.fixture
def served(cfg):
    channel = _channel()
    s = Served(cfg, channel)
    s.channel = channel
    yield s
    s.close()


@pytest.fixture
def gateway_bus(served):
    bus = can.Bus(interface="virtual", channel=served.channel)
    yield bus
    bus.shutdown()

"""Shared test set-up.

Tests marked `vcan` need SocketCAN vcan0 on a real kernel. Where this kernel has none they are skipped
here, with the reason, and `bash hil_tests/run` runs them in a second session inside user-mode-linux;
in that session EXHIL_REQUIRE_VCAN=1 turns a missing vcan0 into a failure, never a skip.
"""

from __future__ import annotations

import os

import pytest

from exhil_lib.busio import socketcan_available


def pytest_collection_modifyitems(config, items):
    if socketcan_available("vcan0"):
        return
    if os.environ.get("EXHIL_REQUIRE_VCAN") == "1":
        fail = pytest.mark.usefixtures("_vcan_required")
        for item in items:
            if "vcan" in item.keywords:
                item.add_marker(fail)
        return
    skip = pytest.mark.skip(reason="needs SocketCAN vcan0: this kernel has none; hil_tests/run runs it in "
                                   "user-mode-linux (python -m exhil_dev.uml)")
    for item in items:
        if "vcan" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def _vcan_required():
    pytest.fail("EXHIL_REQUIRE_VCAN=1 but SocketCAN vcan0 is not available")

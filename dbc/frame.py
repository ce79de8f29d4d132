"""What the contract's encoders give: one classical CAN data frame as plain data, as cantools gives it (the
payload bytes; the frame ID and its format from the DBC message), with no bus library behind it.

    Frame(arbitration_id, data, is_extended_id)

A node that sends passes its bus's frame type instead (`frame=CanFrame.build`, exhil_lib/frames.py): every
encoder calls `frame(arbitration_id, data, is_extended_id)` once per frame and returns what it returns, so
the 1 kHz path builds the one object it sends. The contract's decode reads a Frame as it reads a received
can.Message (the fields it reads: arbitration_id, is_extended_id, data, timestamp and the remote and error
flags, which are False for what an encoder made).
"""

from __future__ import annotations

from typing import NamedTuple


class Frame(NamedTuple):
    arbitration_id: int
    data: bytearray
    is_extended_id: bool = False
    # what the contract's decode also reads of a received frame (class constants: an encoded data frame)
    timestamp = 0.0
    is_remote_frame = False
    is_error_frame = False

"""The frames the nodes send: a cheap-to-copy can.Message, built from what the contract's encoders give.

    encode = codec.encoder(roles, frame=CanFrame.build)    # dbc/fastpath.py: each call builds one CanFrame
    for msg in contract.encode_roles(values, CanFrame.build): bus.send(msg)
    bus.send(CanFrame.build(*frame))                       # a dbc.frame.Frame (ID, payload, extended)

The contract (dbc/) gives plain data and knows no bus library; the frame type is the nodes' choice, here.
"""

from __future__ import annotations

import can


class CanFrame(can.Message):
    """A `can.Message` that copies cheaply. python-can's virtual bus deep-copies every frame once per
    receiver; the generic deepcopy of a Message costs ~11 us here, this one ~2.5 us (same fields)."""

    __slots__ = ()

    @classmethod
    def build(cls, arbitration_id: int, data: bytearray, is_extended_id: bool) -> "CanFrame":
        """A classical data frame, without can.Message's argument checks (the contract made its bytes)."""
        new = object.__new__(cls)
        new.timestamp = 0.0
        new.arbitration_id = arbitration_id
        new.is_extended_id = is_extended_id
        new.is_remote_frame = False
        new.is_error_frame = False
        new.channel = None
        new.dlc = len(data)
        new.data = data
        new.is_fd = False
        new.is_rx = False
        new.bitrate_switch = False
        new.error_state_indicator = False
        return new

    def __deepcopy__(self, memo):
        new = object.__new__(CanFrame)
        new.timestamp = self.timestamp
        new.arbitration_id = self.arbitration_id
        new.is_extended_id = self.is_extended_id
        new.is_remote_frame = self.is_remote_frame
        new.is_error_frame = self.is_error_frame
        new.channel = self.channel
        new.dlc = self.dlc
        new.data = bytearray(self.data)
        new.is_fd = self.is_fd
        new.is_rx = self.is_rx
        new.bitrate_switch = self.bitrate_switch
        new.error_state_indicator = self.error_state_indicator
        return new

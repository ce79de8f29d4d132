"""Telemetry over Zenoh: schema and codec, the publisher off the 1 kHz path, monitor, record, report.

    from exhil.telemetry import Telemetry, decode_batch
    with Telemetry("bench") as tel:              # one Zenoh session per process (see config.py)
        result = exhil.running.run.run(cfg, telemetry=tel)

See docs/telemetry.md for the key expressions, the encoding and the Zenoh configuration.
"""

from exhil.telemetry.config import ZenohSettings
from exhil.telemetry.schema import (BATCH_ENCODING, GATEWAY_JOINTS, PLANT_STATE, SCHEMA_VERSION, decode_batch,
                                    decode_json, encode_batch)


def __getattr__(name):
    # the publisher imports zenoh: only when it is used
    if name == "Telemetry":
        from exhil.telemetry.publish.publisher import Telemetry
        return Telemetry
    raise AttributeError(name)


__all__ = ["Telemetry", "ZenohSettings", "decode_batch", "decode_json", "encode_batch", "SCHEMA_VERSION",
           "BATCH_ENCODING", "GATEWAY_JOINTS", "PLANT_STATE"]

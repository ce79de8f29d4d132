"""The publishing side of the telemetry: the node sinks the loop writes (sinks.py, shared memory), the
parent's handle on the publisher process (publisher.py: `Telemetry`), and that process (pubproc.py),
its per-node readers (readers.py, ecu_reader.py)."""

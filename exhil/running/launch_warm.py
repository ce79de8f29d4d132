"""`python -m exhil.running.launch_warm` (internal): the warm process of exhil/running/launch.py's WarmLauncher. It imports
what the nodes need and loads the compiled plant once, then forks a node on each request (one JSON line
on stdin: spawn ARGV LOG, or poll PID; one JSON line back), each fork a process of its own that dies
with it. Apart from exhil/running/launch.py, which starts it by name, because it imports the nodes' commands.
"""

from __future__ import annotations

import json
import os
import signal
import sys

from exhil.running.launch import die_with_parent


def _serve() -> int:
    """The warm process: import what the nodes need, load the compiled plant, then fork on request."""
    die_with_parent()
    import gc
    import importlib
    import numpy as np
    from exhil_lib.machine import load_machine
    from exhil.running.run import RunConfig, build_control, resolve_profile
    from plant_server.model import ExcavatorPlant
    # what the commands import when they run: imported once here, shared by every fork
    for module in ("exhil.cli.nodes", "exhil.running.run", "ecu_sim.node", "ecu_sim.client", "gateway.node", "plant_server.node",
                   "plant_server.faults", "exhil.telemetry.cli", "exhil_lib.rt", "can.interfaces.udp_multicast"):
        importlib.import_module(module)
    profile = resolve_profile(RunConfig())
    build_control(profile, RunConfig())
    plant = ExcavatorPlant(load_machine(profile.machine))
    plant.reset(np.array([0.3, 0.3, 0.3]))
    plant.step(0.001, np.zeros(3), np.zeros(3))
    exits: dict[int, int] = {}
    # the heap the forks share, collected and frozen once: a node's own collection at the start of its
    # loop then scans only what it built itself, and no fork copies every page by touching it
    gc.collect()
    gc.freeze()
    print("ready", flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        _reap(exits)
        if req["op"] == "spawn":
            sys.stdout.flush()
            pid = os.fork()
            if pid == 0:
                _become_node(req["argv"], req["log"])
            reply = {"pid": pid}
        else:
            pid = int(req["pid"])
            for _ in range(2):
                if pid not in exits:
                    _reap(exits)
            reply = {"rc": exits.get(pid)}
        print(json.dumps(reply), flush=True)
    return 0


def _reap(exits: dict) -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        exits[pid] = os.waitstatus_to_exitcode(status)


def _become_node(argv: list[str], log: str) -> None:
    """In the fork: a node process of its own (own session, own log), dying with the launcher."""
    rc = 1
    try:
        os.setsid()
        die_with_parent(signal.SIGKILL)
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        from exhil.cli.nodes import main
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else 1
    except BaseException:  # noqa: BLE001 - the node's own traceback, in its log, is the evidence
        import traceback
        traceback.print_exc()
        rc = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(rc or 0)


if __name__ == "__main__":
    sys.exit(_serve())

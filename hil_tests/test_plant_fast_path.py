"""The plant node's fast paths equal its general ones, tick for tick (plant_server/node.py, can_adapter.py):

- the built-in model advanced over its table of addresses, its state built when read (`ExcavatorPlant.advance`)
  against `step` and its PlantState every tick;
- sensors that pass the true positions through, encoded at once, against `SensorModel.readings` and the
  contract's general encoder (a plant with fault injection takes the general path);
- the valve command frames, the gateway's and the ECU's status frames on their own routes and decoders,
  against `adapter.take` and `_on_frame` on the contract's decoded frames (the general path again);
- the ECU's reader of the gateway's status frames (ecu_sim/node.py) against its `_on_frame`.

One lockstep run of S2 on the embedded bus each way (its loads follow the gateway's cycle clock, which the
gateway's status frames set), up to past the start of the loads: every frame the plant sends (identifier and
bytes, tick by tick) and every frame the ECU sends, the plant's state, spools and loads after every tick, its
report, the ECU's state and events. About 5 s.
"""

from __future__ import annotations

import numpy as np

from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
from exhil_lib.machine import load_machine
from plant_server.faults import PlantFaults

MAX_TIME = 8.0          # s: the loads of S2 begin at 7 s of the cycle


def _run(general: bool) -> dict:
    cfg = RunConfig(profile="bench", scenario="s2")
    profile = resolve_profile(cfg)
    sent, ticks, nodes = [], [], {}
    faults = None
    if general:               # no fault in it: the general paths, the same frames
        faults = PlantFaults([], load_machine(profile.machine).strokes, profile.timing.period)

    def on_start(plant, ecu, gateway):
        nodes["plant"], nodes["ecu"] = plant, ecu
        gateway_status = (ecu.contract.frame_id("gateway.state"), False)
        if general:
            plant._advance = plant.live_positions = plant.live_spools = None   # the model through its `step`,
                                                                                # read from its state
            del ecu.inbox._routes[gateway_status]       # the ECU's gateway status frames through _on_frame
        else:
            assert gateway_status in ecu.inbox._routes
        send, step, ecu_send = plant.send, plant.step, ecu.send

        def record_send(msg):
            sent.append((plant.ticks, msg.arbitration_id, bytes(msg.data)))
            return send(msg)

        def record_ecu_send(msg):
            sent.append(("ecu", plant.ticks, msg.arbitration_id, bytes(msg.data)))
            return ecu_send(msg)
        ecu.send = record_ecu_send

        def record_step(t):
            step(t)
            st = plant.state
            ticks.append((t, st.time, *(a.tobytes() for a in st[1:7]), np.array(st[7:]).tobytes(), plant.spools.tobytes(),
                          np.asarray(plant.loads).tobytes(), plant.cycle_offset,
                          tuple(v.state for v in plant.valves),
                          (ecu.mode, ecu._start, ecu.gateway_state, ecu.gateway_time, ecu.cycle_request)))
        plant.send, plant.step = record_send, record_step

    result = run_embedded_lockstep(cfg, profile, plant_faults=faults, on_start=on_start, max_time=MAX_TIME)
    plant = nodes["plant"]
    report = plant.report()
    return {"plant": plant, "sent": sent, "ticks": ticks, "result": result, "ecu_events": nodes["ecu"].events,
            "report": {k: report[k] for k in ("ticks", "valves", "trace", "frames_out", "two_senders_switches")}}


def test_fast_paths_equal_the_general_ones_tick_for_tick():
    fast, general = _run(False), _run(True)
    p, g = fast["plant"], general["plant"]
    # the fast paths were taken in one run and not in the other
    routes = p.inbox._routes.keys() - g.inbox._routes.keys()
    ids = {p.contract.frame_id(r) for r in ("boom.valve_command", "gateway.state", "ecu.mode")}
    assert {i for i, _ in routes} == ids
    assert p._advance is not None and g._advance is None
    assert p.adapter._pass_through and p.faults is None and g.faults is not None
    assert len(fast["ticks"]) > MAX_TIME / p.period * 0.9
    # S2's loads were applied (the cycle clock heard the gateway), and the valves drove
    assert any(np.frombuffer(t[-5]).any() for t in fast["ticks"])
    assert fast["ticks"][-1][-3] is not None and "ACTIVE" in fast["ticks"][-1][-2]
    assert any(t[-1][1] == "cycle" for t in fast["ticks"])      # the ECU followed the cycle's time
    assert fast["sent"] == general["sent"]
    assert fast["ticks"] == general["ticks"]
    assert fast["report"] == general["report"]
    assert fast["ecu_events"] == general["ecu_events"] and fast["ecu_events"]
    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(p.state, g.state))

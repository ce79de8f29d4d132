"""The plant's non-idealities one by one, as machine-parameter overrides (dotted paths, for
exhil_lib.machine.with_plant_overrides or a scenario's [plant] table), with the realistic machine's
values (machines/realistic.toml). Pure data: the benchmark (exhil/benchmarks/plant.py) and the
one-at-a-time study (exhil/studies/plant_study.py) take them from here.

    for name, what in one_at_a_time(load_machine("realistic")):
        machine = with_plant_overrides(load_machine(), what.overrides)
"""

from __future__ import annotations

from typing import NamedTuple

from exhil_lib.machine import JOINTS, Machine


class NonIdeality(NamedTuple):
    label: str              # what it is, for tables
    overrides: dict         # dotted path -> value, on the paper's machine
    deadband: float | None = None   # the valve stage's compensation that goes with it (profile), if any


def _per_cylinder(m: Machine, *fields: str) -> dict:
    return {f"cylinders.{j}.{f}": getattr(m.cylinders[j], f) for j in JOINTS for f in fields}


def one_at_a_time(realistic: Machine, realistic_deadband: float = 0.10) -> list[tuple[str, NonIdeality]]:
    """(key, NonIdeality) for each non-ideality, at the realistic machine's values."""
    v, e, s = realistic.valves, realistic.engine, realistic.sensors
    soil_keys = ("blow_count", "surface_height", "bucket_width", "cutting_angle", "tooth_factor",
                 "normal_ratio", "smoothing_velocity", "density", "capacity", "dump_angle", "dump_time_constant")
    engine_keys = ("high_idle_speed", "rated_speed", "rated_torque", "max_torque", "inertia",
                   "torque_time_constant", "pump_ratio", "auxiliary_torque")
    out = [
        ("overlap", NonIdeality(f"valve dead band: spool overlap {v.overlap:g}, compensated at {realistic_deadband:g}",
                                {"valves.dead_zone": v.dead_zone, "valves.overlap": v.overlap}, realistic_deadband)),
        ("flow_curve", NonIdeality("valve flow curve (progressive)",
                                   {"valves.flow_curve": [list(p) for p in v.flow_curve]})),
        ("hysteresis", NonIdeality(f"valve hysteresis {v.hysteresis:g}", {"valves.hysteresis": v.hysteresis})),
        ("delay", NonIdeality(f"valve driver delay {v.delay * 1e3:g} ms", {"valves.delay": v.delay})),
        ("current", NonIdeality(f"solenoid current loop {v.current_time_constant * 1e3:g} ms",
                                {"valves.current_time_constant": v.current_time_constant})),
        ("compensator", NonIdeality("pressure-compensated sections, 15 bar (option; rated flow at the margin)",
                                    {"valves.compensator_pressure": 1.5e6, "valves.rated_pressure_drop": 1.5e6})),
        ("load_check", NonIdeality("load-drop check valves", {"valves.load_check": True,
                                   "valves.load_check_cracking_pressure": v.load_check_cracking_pressure})),
        ("port_valves", NonIdeality(f"port reliefs {v.port_relief_pressure / 1e5:g} bar + anti-cavitation",
                                    {"valves.port_relief_pressure": v.port_relief_pressure,
                                     "valves.port_relief_override": v.port_relief_override,
                                     "valves.port_relief_rated_flow": v.port_relief_rated_flow,
                                     "valves.anti_cavitation": True,
                                     "valves.anti_cavitation_cracking_pressure": v.anti_cavitation_cracking_pressure,
                                     "valves.anti_cavitation_rated_flow": v.anti_cavitation_rated_flow})),
        ("hoses", NonIdeality("hoses: compliance and laminar line loss",
                              {**_per_cylinder(realistic, "hose_length", "hose_inner_diameter"),
                               "lines.hose_wall_bulk_modulus": realistic.lines.hose_wall_bulk_modulus})),
        ("pump", NonIdeality(f"pump volumetric efficiency {realistic.supply.volumetric_efficiency:g}",
                             {"supply.volumetric_efficiency": realistic.supply.volumetric_efficiency})),
        ("engine", NonIdeality("diesel engine, droop governor",
                               {**{f"engine.{k}": getattr(e, k) for k in engine_keys},
                                "supply.mechanical_efficiency": realistic.supply.mechanical_efficiency})),
        ("friction", NonIdeality("seal friction with true stiction (LuGre), break-away 2x",
                                 _per_cylinder(realistic, "static_friction", "bristle_stiffness", "bristle_damping"))),
        ("soil", NonIdeality("digging resistance (Zelenin) and the soil it fills the bucket with",
                             {**{f"soil.{k}": getattr(realistic.soil, k) for k in soil_keys},
                              "payload.com": list(realistic.payload.com)})),
        ("payload", NonIdeality(f"payload {realistic.soil.density * realistic.soil.capacity:.0f} kg throughout",
                                {"payload.mass": realistic.soil.density * realistic.soil.capacity,
                                 "payload.com": list(realistic.payload.com)})),
        ("warm_oil", NonIdeality(f"oil at {realistic.fluid.temperature:g} degC", {"fluid.temperature": realistic.fluid.temperature})),
        ("cold_start", NonIdeality("oil at -10 degC (cold start)", {"fluid.temperature": -10.0})),
        ("sensor_signal", NonIdeality(f"sensor noise {s.noise_rms * 1e6:g} um, conditioner {s.bandwidth:g} Hz",
                                      {"sensors.noise_rms": s.noise_rms, "sensors.seed": s.seed,
                                       "sensors.bandwidth": s.bandwidth})),
        ("sensor_timing", NonIdeality("sensor clocks (drift, phase), frame latency and jitter",
                                      {"sensors.clock_drift": list(s.clock_drift), "sensors.phase": list(s.phase),
                                       "sensors.latency": s.latency, "sensors.latency_jitter": s.latency_jitter,
                                       "sensors.seed": s.seed})),
    ]
    return out

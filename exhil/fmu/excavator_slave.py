"""This project's excavator (plant_server/model.py) as an FMI 2.0 co-simulation slave, for pythonfmu.

`exhil fmu export` copies this file into the FMU with the machine description beside it
(resources/machine.toml); the FMU runs it in the host's Python, which must have excavator-hil installed
(docs/fmu.md). Variable names are those of the [plant] mapping docs/fmu.md shows: u_<joint> (valve
command, -1..1), F_<joint> (load, N, + opposes extension) in; y_<joint> (m), v_<joint> (m/s),
x_<joint> (spool), pa_<joint> / pb_<joint> (cap / rod pressure, Pa), theta_<joint> (rad), p_supply,
Q_pump, Q_relief out; y0_<joint> (start position, m) and the main tolerances as parameters.
"""

from pathlib import Path
from xml.etree.ElementTree import Element, SubElement

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real

JOINTS = ("boom", "arm", "bucket")
UNITS = {"m": {"m": "1"}, "m/s": {"m": "1", "s": "-1"}, "N": {"kg": "1", "m": "1", "s": "-2"},
         "Pa": {"kg": "1", "m": "-1", "s": "-2"}, "rad": {"rad": "1"}, "m3/s": {"m": "3", "s": "-1"},
         "kg": {"kg": "1"}, "degC": {"K": "1", "offset": "273.15"}, "1": {}}


class _Real(Real):
    """pythonfmu's Real with a unit in the model description."""

    def __init__(self, name, unit, **kwargs):
        super().__init__(name, **kwargs)
        self.unit = unit

    def to_xml(self):
        node = super().to_xml()
        node.find("Real").set("unit", self.unit)
        return node


class ExcavatorPlantFmu(Fmi2Slave):
    author = "excavator-hil"
    description = "The excavator of excavator-hil (plant_server/model.py), exported by `exhil fmu export`"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        from exhil_lib.machine import load_machine
        self._machine_file = Path(self.resources) / "machine.toml"
        machine = load_machine(self._machine_file)
        self._nominal = machine
        self.modelName = "ExcavatorPlantFmu"
        self.units_used = set()
        start = [0.5 * s for s in machine.strokes]
        for i, j in enumerate(JOINTS):
            self._var(f"u_{j}", "1", Fmi2Causality.input, 0.0, f"{j} valve command, -1..1 (+1 extends)")
        for i, j in enumerate(JOINTS):
            self._var(f"F_{j}", "N", Fmi2Causality.input, 0.0, f"{j} rod load, N (+ opposes extension)")
        for kind, unit, what in (("y", "m", "cylinder position (0 = retracted)"), ("v", "m/s", "cylinder velocity"),
                                 ("x", "1", "spool position, -1..1"), ("pa", "Pa", "cap-side pressure"),
                                 ("pb", "Pa", "rod-side pressure"), ("theta", "rad", "joint angle")):
            for j in JOINTS:
                self._var(f"{kind}_{j}", unit, Fmi2Causality.output, None, f"{j} {what}")
        self._var("p_supply", "Pa", Fmi2Causality.output, None, "pump supply pressure")
        self._var("Q_pump", "m3/s", Fmi2Causality.output, None, "flow drawn by the valves")
        self._var("Q_relief", "m3/s", Fmi2Causality.output, None, "flow over the relief valve")
        for i, j in enumerate(JOINTS):
            self._var(f"y0_{j}", "m", Fmi2Causality.parameter, start[i], f"{j} start position (at rest)")
        for j in JOINTS:
            c = machine.cylinders[j]
            self._var(f"Kv_scale_{j}", "1", Fmi2Causality.parameter, c.valve_flow_scale,
                      f"{j} valve flow gain, times the machine file's")
            self._var(f"Fc_{j}", "N", Fmi2Causality.parameter, c.coulomb_friction, f"{j} Coulomb friction")
        self._var("payload_mass", "kg", Fmi2Causality.parameter, machine.payload.mass, "payload in the bucket")
        f = machine.fluid
        self._var("oil_temperature", "degC", Fmi2Causality.parameter,
                  f.temperature if f.temperature is not None else f.reference_temperature,
                  "oil temperature (the machine file's reference: no temperature scaling)")
        self._var("bulk_modulus", "Pa", Fmi2Causality.parameter, machine.bulk_modulus, "oil bulk modulus")
        self.plant = None

    def _var(self, name, unit, causality, start, description):
        setattr(self, name, 0.0 if start is None else float(start))
        kw = {"causality": causality, "description": description}
        if causality == Fmi2Causality.parameter:
            kw.update(variability=Fmi2Variability.fixed, initial=Fmi2Initial.exact)
        elif causality == Fmi2Causality.input:
            kw.update(variability=Fmi2Variability.continuous)
        self.units_used.add(unit)
        self.register_variable(_Real(name, unit, **kw))

    def to_xml(self, model_options=None):
        root = super().to_xml(model_options or {})
        defs = Element("UnitDefinitions")
        for u in sorted(self.units_used):
            base = dict(UNITS[u])
            SubElement(SubElement(defs, "Unit", {"name": u}), "BaseUnit", base)
        after = [k for k, child in enumerate(root) if child.tag in ("ModelExchange", "CoSimulation")][-1]
        root.insert(after + 1, defs)          # FMI 2.0's order: the interface types, then UnitDefinitions
        structure = root.find("ModelStructure")
        outputs = structure.find("Outputs")
        if outputs is not None and structure.find("InitialUnknowns") is None:
            # the outputs are computed at initialisation (from the start positions): FMI 2.0 lists them
            initial = SubElement(structure, "InitialUnknowns")
            for unknown in outputs:
                SubElement(initial, "Unknown", {"index": unknown.get("index")})
        return root

    # ------------------------------------------------------------------ the model
    def _machine(self):
        """The machine file's machine with the parameters that differ from it applied."""
        from exhil_lib.machine import set_parameter
        m, nominal = self._nominal, self._nominal
        for j in JOINTS:
            c = nominal.cylinders[j]
            if getattr(self, f"Kv_scale_{j}") != c.valve_flow_scale:
                m = set_parameter(m, f"cylinders.{j}.valve_flow_scale", getattr(self, f"Kv_scale_{j}"))
            if getattr(self, f"Fc_{j}") != c.coulomb_friction:
                m = set_parameter(m, f"cylinders.{j}.coulomb_friction", getattr(self, f"Fc_{j}"))
        if self.payload_mass != nominal.payload.mass:
            m = set_parameter(m, "payload.mass", self.payload_mass)
        f = nominal.fluid
        if self.oil_temperature != (f.temperature if f.temperature is not None else f.reference_temperature):
            m = set_parameter(m, "fluid.temperature", self.oil_temperature)
        if self.bulk_modulus != nominal.bulk_modulus:
            m = set_parameter(m, "fluid.bulk_modulus", self.bulk_modulus)
        return m

    def exit_initialization_mode(self):
        from plant_server.model import ExcavatorPlant
        self.plant = ExcavatorPlant(self._machine())
        self._u = np.zeros(3)
        self._f = np.zeros(3)
        self._publish(self.plant.reset(np.array([self.y0_boom, self.y0_arm, self.y0_bucket])))

    def do_step(self, current_time, step_size):
        u, f = self._u, self._f
        u[0], u[1], u[2] = self.u_boom, self.u_arm, self.u_bucket
        f[0], f[1], f[2] = self.F_boom, self.F_arm, self.F_bucket
        self._publish(self.plant.step(step_size, u, f))
        return True

    def _publish(self, s):
        for i, j in enumerate(JOINTS):
            setattr(self, f"y_{j}", float(s.positions[i]))
            setattr(self, f"v_{j}", float(s.velocities[i]))
            setattr(self, f"x_{j}", float(s.spools[i]))
            setattr(self, f"pa_{j}", float(s.cap_pressures[i]))
            setattr(self, f"pb_{j}", float(s.rod_pressures[i]))
            setattr(self, f"theta_{j}", float(s.joint_angles[i]))
        self.p_supply = float(s.supply_pressure)
        self.Q_pump = float(s.pump_flow)
        self.Q_relief = float(s.relief_flow)

"""A CANopen machine's description (issue 13; from test_canopen.py): the EDS files, the emulated devices
built from them (durand), the DBC generated from the profile, the roles and identifiers it maps, and the
bus load of the profile."""

from __future__ import annotations

import subprocess
import sys

import pytest

from dbc.canopen_dbc import INTERLOCK_MESSAGES, bus_ids, standard_roles
from dbc.canopen_map import canopen_config, measuring_step
from dbc.codec import BusContract, choice_table
from exhil.cli import main as exhil_main
from exhil_lib.machine import JOINTS
from exhil_lib.profile import load_profile
from gateway.supervisor import Fault
from plant_server.canopen_devices import CanopenDevices


@pytest.fixture(scope="module")
def profile():
    return load_profile("canopen")


@pytest.fixture(scope="module")
def cfg(profile):
    return canopen_config(profile)


@pytest.fixture(scope="module")
def contract(profile):
    return BusContract.from_profile(profile)


# ------------------------------------------------------------------------------------------- EDS and DBC
def test_each_eds_parses_and_states_its_profile_and_identity(cfg):
    for spec in cfg.nodes:
        od = spec.od
        dtype = int(od[0x1000].default)
        assert dtype & 0xFFFF == {"sensor": 406, "valve": 408}[spec.device]       # CiA 301: profile number, low word
        ident = od[0x1018]
        assert (int(ident[1].default), int(ident[2].default), int(ident[3].default)) == spec.identity
        for index in (0x1000, 0x1001, 0x1003, 0x1017, 0x1018, 0x1200, 0x1800, 0x1A00):
            assert index in od, f"{spec.eds.name} lacks {index:04X}h"
        for index in (0x1400, 0x1600, 0x1800, 0x1A00):               # CiA 301 defines them as RECORDs
            assert index not in od or type(od[index]).__name__ == "ODRecord", (spec.eds.name, hex(index))
    valve, sensor = cfg.node("boom_valve").od, cfg.node("boom_sensor").od
    for index in (0x6040, 0x6041, 0x6042, 0x6300, 0x6301, 0x6311, 0x1400, 0x1600):
        assert index in valve
    assert int(sensor[0x6005][1].default) == 5000 and measuring_step(cfg.node("boom_sensor")) == 5e-6


def test_the_emulated_devices_are_their_eds(cfg):
    """Every object of each EDS is in the emulated device with its data type and access, and the device has
    no object its EDS does not describe: the EDS is the one description of the device."""
    devices = CanopenDevices(cfg)
    access = {"rwr": "rw", "rww": "rw"}
    for d in devices.devices.values():
        eds_objects = set()
        for obj in d.eds.values():
            subs = [obj] if hasattr(obj, "data_type") else [s for s in obj.values()]
            for s in subs:
                sub = 0 if hasattr(obj, "data_type") else s.subindex
                eds_objects.add((obj.index, sub))
                var = d.od.lookup(obj.index, sub)
                assert int(var.datatype) == s.data_type, (d.name, hex(obj.index), sub)
                if sub or hasattr(obj, "data_type"):
                    assert var.access == access.get(s.access_type, s.access_type), (d.name, hex(obj.index), sub)
        device_objects = set()
        for index, obj in d.od:
            if hasattr(obj, "datatype"):
                device_objects.add((index, 0))
            else:
                device_objects.update((index, sub) for sub, _ in obj)
        assert device_objects == eds_objects, (d.name, sorted(device_objects ^ eds_objects))


def test_the_shipped_dbcs_are_what_the_profiles_and_eds_give(capsys):
    for name in ("canopen", "canopen-cyclic"):
        assert exhil_main(["canopen", "dbc", "--profile", name, "--check"]) == 0, capsys.readouterr().out


def test_exhil_canopen_dbc_finds_a_stale_dbc_and_writes_it_anew(tmp_path, capsys):
    """`exhil canopen dbc`, the one way to make a CANopen machine's DBC: --check exits 1 on a DBC file that
    is not what the profile gives and names the command that writes it; -o writes it; a profile without
    [canopen] is a user error (exit 2)."""
    shipped = load_profile("canopen").dbc_path.read_text()
    (tmp_path / "stale.dbc").write_text(shipped.replace("SetPoint", "Setpoint"))
    p = tmp_path / "machine.toml"
    p.write_text('extends = "canopen"\n[dbc]\nfile = "stale.dbc"\n')
    assert exhil_main(["canopen", "dbc", "--profile", str(p), "--check"]) == 1
    out = capsys.readouterr().out
    assert "differs from its profile and EDS files: exhil canopen dbc --profile" in out and "stale.dbc" in out
    assert exhil_main(["canopen", "dbc", "--profile", str(p), "-o", str(tmp_path / "stale.dbc")]) == 0
    written = (tmp_path / "stale.dbc").read_text()          # the shipped one, but for the profile it names
    assert written.splitlines()[1:] == shipped.splitlines()[1:] and "generated from machine.toml" in written
    assert exhil_main(["canopen", "dbc", "--profile", str(p), "--check"]) == 0
    assert exhil_main(["canopen", "dbc", "--profile", "bench"]) == 2
    assert "profile bench has no [canopen] table" in capsys.readouterr().err


def test_the_profile_maps_every_canopen_role(profile, cfg, contract):
    for role, target in standard_roles(cfg).items():
        assert profile.signals.get(role) == target, role
    for j in JOINTS:
        for role in (f"{j}.position", f"{j}.valve_command", f"{j}.spool_feedback", f"{j}.valve_status_word"):
            assert contract.has_role(role)
    # the loop's frames all take the fast integer layout (dbc/codec.py IntelLayout), not cantools' generic path
    assert all(c._layout is not None for c in contract.codecs.values())


def test_no_id_collision_on_the_canopen_bus(cfg, contract):
    ids = bus_ids(cfg)                                   # raises on a CANopen ID used twice
    db = contract.db
    for name in INTERLOCK_MESSAGES:
        fid = db.get_message_by_name(name).frame_id
        assert fid not in ids, f"{name} 0x{fid:03X} collides with {ids.get(fid)}"
    assert "VALVE_CMD" not in {m.name for m in db.messages}        # 080h is SYNC here
    frame_ids = [m.frame_id for m in db.messages]
    assert len(frame_ids) == len(set(frame_ids))
    assert {m.frame_id for m in db.messages} - {0x7F0} <= set(ids) | {
        db.get_message_by_name(n).frame_id for n in INTERLOCK_MESSAGES}


@pytest.mark.parametrize("name", ["bench", "foreign-j1939", "canopen", "canopen-cyclic"])
def test_every_contract_carries_the_gateway_fault_codes(name):
    """The gateway's fault codes (gateway/supervisor.py Fault, the CANopen ones 19-25 after LOCKSTEP_CLOCK)
    are the value table of its status frame in every shipped DBC, the generated CANopen ones too."""
    contract = BusContract.from_profile(load_profile(name))
    assert choice_table(contract, "gateway.fault") == {f.name: int(f) for f in Fault}
    assert [int(Fault[n]) for n in ("LOCKSTEP_CLOCK", "CANOPEN_HEARTBEAT_LOST", "CANOPEN_NODE_MISSING")] == [18, 19, 25]


def _busload(profile_name: str) -> tuple[str, float]:
    out = subprocess.run([sys.executable, "-m", "exhil.cli", "busload", "--profile", profile_name],
                         capture_output=True, text=True, timeout=60, check=True).stdout
    last = out.strip().splitlines()[-1]
    assert last.startswith("bus load: ")
    return out, float(last.split()[2])


def test_busload_prints_the_canopen_figures():
    # worst-case bits (55 + 10 n for n data bytes) per ms at 1 Mbit/s: the interlock frames (ECU 8 bytes and
    # gateway status 8 bytes every 10 ms, the bench request 5 bytes every 100 ms), 6 one-byte heartbeats
    # every 10 ms, the valves' 4-byte status every 20 ms, and every ms the 3 sensors' 4-byte TPDOs ...
    common = 135 / 10 + 135 / 10 + 105 / 100 + 6 * 65 / 10 + 3 * 95 / 20 + 3 * 95
    out, percent = _busload("canopen")
    assert "SYNC" in out and "VALVES_RPDO1" in out and "BOOM_SENSOR_TPDO1" in out and "BUCKET_VALVE_HEARTBEAT" in out
    assert percent == pytest.approx((common + 55 + 115) / 10, abs=0.05)      # ... a SYNC and one 6-byte RPDO
    out, percent = _busload("canopen-cyclic")
    assert "SYNC" not in out and "BOOM_VALVE_RPDO1" in out
    assert percent == pytest.approx((common + 3 * 75) / 10, abs=0.05)        # ... three 2-byte RPDOs, no SYNC

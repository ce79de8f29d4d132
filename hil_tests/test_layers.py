"""One TOML layering for machines, profiles and scenarios (exhil_lib/layers.py): how the layers merge, how
the name of the file below is found, and what a user is told when the chain is wrong."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from exhil_lib.errors import BadValue, NotFound
from exhil_lib.layers import merge_tables, read_layers
from exhil_lib.machine import load_machine
from exhil_lib.profile import load_profile
from exhil_lib.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def packaged(tmp_path):
    """A stand-in for a kind's data package: names found in tmp/package/."""
    def find(name):
        p = tmp_path / "package" / f"{name}.toml"
        if not p.is_file():
            raise NotFound(f"no thing {name!r}: not one of (none)")
        return p
    return find


def test_tables_merge_key_by_key_and_everything_else_replaces():
    base = {"a": 1, "t": {"x": 1, "y": {"deep": 1, "keep": 2}}, "arr": [1, 2], "s": "base"}
    over = {"t": {"y": {"deep": 9}, "z": 3}, "arr": [3], "s": {"now": "a table"}}
    assert merge_tables(base, over) == {"a": 1, "t": {"x": 1, "y": {"deep": 9, "keep": 2}, "z": 3},
                                        "arr": [3], "s": {"now": "a table"}}
    assert base["t"]["y"] == {"deep": 1, "keep": 2}            # the base is not changed


def test_a_chain_of_three_layers_merges_from_the_bottom_up(tmp_path):
    find = packaged(tmp_path)
    write(tmp_path, "package/bottom.toml", 'name = "bottom"\nv = 1\n[t]\na = 1\nb = 1\n[[rows]]\nk = 1\n')
    write(tmp_path, "mine/middle.toml", 'extends = "bottom"\nname = "middle"\n[t]\nb = 2\nc = 2\n')
    top = write(tmp_path, "mine/top.toml", 'extends = "middle"\n[t]\nc = 3\n[[rows]]\nk = 3\n')
    d = read_layers(top, "thing", "extends", find)
    assert d == {"name": "middle", "v": 1, "t": {"a": 1, "b": 2, "c": 3}, "rows": [{"k": 3}]}
    # not inherited: a layer names itself; keep_key: the top file's own key is kept
    assert "name" not in read_layers(top, "thing", "extends", find, not_inherited=("name",))
    assert read_layers(top, "thing", "extends", find, keep_key=True)["extends"] == "middle"


def test_a_name_is_found_beside_the_file_first_then_in_the_package_and_a_path_is_relative_to_the_file(
        tmp_path, monkeypatch):
    find = packaged(tmp_path)
    write(tmp_path, "package/base.toml", 'where = "package"\n')
    write(tmp_path, "mine/base.toml", 'where = "beside"\n')
    write(tmp_path, "other/deeper/base.toml", 'where = "by path"\n')
    assert read_layers(write(tmp_path, "mine/a.toml", 'extends = "base"\n'), "thing", "extends", find) == {
        "where": "beside"}
    assert read_layers(write(tmp_path, "elsewhere/a.toml", 'extends = "base"\n'), "thing", "extends", find) == {
        "where": "package"}
    monkeypatch.chdir(tmp_path / "package")           # the working directory plays no part
    by_path = write(tmp_path, "mine/b.toml", 'extends = "../other/deeper/base.toml"\n')
    assert read_layers(by_path, "thing", "extends", find) == {"where": "by path"}


@pytest.mark.parametrize("files,start,match", [
    ({"a.toml": 'extends = "b"\n', "b.toml": 'extends = "a"\n'}, "a.toml", r"thing extends cycle: .*a\.toml -> .*b\.toml -> .*a\.toml$"),
    ({"a.toml": 'extends = "a"\n'}, "a.toml", r"thing extends cycle: .*a\.toml -> .*a\.toml$"),
    ({"a.toml": 'extends = "nowhere"\n'}, "a.toml", r".*a\.toml: extends = 'nowhere': no thing 'nowhere'"),
    ({"a.toml": 'extends = "sub/gone.toml"\n'}, "a.toml", r".*a\.toml: extends = 'sub/gone.toml': no file .*sub/gone\.toml"),
    ({"a.toml": 'extends = 3\n'}, "a.toml", r".*a\.toml: extends = 3: the name of a thing or a path to its \.toml file"),
    ({"a.toml": 'extends = "b"\n', "b.toml": 'x = [1,\n'}, "a.toml", r".*b\.toml: malformed TOML"),
])
def test_a_wrong_chain_is_one_line_naming_the_file(tmp_path, files, start, match):
    for name, text in files.items():
        write(tmp_path, name, text)
    with pytest.raises((BadValue, NotFound), match=match) as info:
        read_layers(tmp_path / start, "thing", "extends", packaged(tmp_path))
    assert "\n" not in str(info.value)


def test_each_layer_is_checked_in_its_own_file(tmp_path):
    seen = []
    write(tmp_path, "a.toml", 'v = 1\n')
    read_layers(write(tmp_path, "b.toml", 'base = "a"\nw = 2\n'), "thing", "base", packaged(tmp_path),
                check=lambda own, path: seen.append((path.name, sorted(own))))
    assert seen == [("b.toml", ["w"]), ("a.toml", ["v"])]


# the three loaders go through it, each with its own key and rules
def test_machines_profiles_and_scenarios_layer_alike(tmp_path):
    machine = write(tmp_path, "heavy.toml", 'extends = "mini_excavator"\nname = "heavy"\n[payload]\nmass = 80.0\n')
    m = load_machine(machine)
    assert m.name == "heavy" and m.payload.mass == 80.0 and m.cylinders == load_machine("mini_excavator").cylinders
    profile = write(tmp_path, "mine.toml", 'extends = "realistic"\n[timing]\nsensor_timeout = 0.02\n')
    p, realistic = load_profile(profile), load_profile("realistic")
    assert p.name == "mine" and p.description == "" and p.machine == "realistic"     # the name is its own
    assert p.timing.sensor_timeout == 0.02 and p.timing.period == realistic.timing.period
    s3 = load_scenario("s3")                         # s3 -> s2 -> s1
    assert s3["base"] == "s2" and s3["phases"] == load_scenario("s1")["phases"]
    assert s3["source"].endswith("s3.toml")
    write(tmp_path, "loop-a.toml", 'base = "loop-b"\n')
    write(tmp_path, "loop-b.toml", 'base = "loop-a"\n')
    with pytest.raises(BadValue, match=r"scenario base cycle: .*loop-a\.toml -> .*loop-b\.toml -> .*loop-a\.toml"):
        load_scenario(tmp_path / "loop-a.toml")


def test_a_bad_load_names_the_scenario_file_that_gives_it(tmp_path):
    write(tmp_path, "bad.toml", 'base = "s1"\n[[loads]]\njoint = "stick"\nstart = 1.0\nend = 2.0\nforce = 1.0\n')
    top = write(tmp_path, "top.toml", 'base = "bad"\nname = "top"\n')
    with pytest.raises(ValueError, match=r"bad\.toml: load joint must be one of"):
        load_scenario(top)


def test_a_profile_that_extends_itself_is_refused_in_one_line_by_the_cli(tmp_path):
    write(tmp_path, "p.toml", 'extends = "q"\n')
    write(tmp_path, "q.toml", 'extends = "p"\n')
    r = subprocess.run([sys.executable, "-m", "exhil.cli", "run", "--profile", str(tmp_path / "p.toml")],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().count("\n") == 0 and "profile extends cycle:" in r.stderr and "p.toml" in r.stderr

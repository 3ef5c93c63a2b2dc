"""machine.cfg loading: errors name file, line, key path and value; the shipped machine is sound."""

import json
from pathlib import Path

import numpy as np
import pytest
from machines import machine_dict, machine_text, modified

from cdpr_printer.cli.main import main
from cdpr_printer.config.loader import load_machine, parse_machine
from cdpr_printer.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent


def _line_of(text: str, needle: str, nth: int = 0) -> int:
    lines = [i + 1 for i, line in enumerate(text.splitlines()) if needle in line]
    return lines[nth]


def test_bad_value_names_line_key_and_value():
    text = machine_text()
    # the fourth cable's winch sets its own disk radius, negative
    d = modified(lambda d: d["cables"][3]["winch"].update(disk_radius=-60))
    text = machine_text(d)
    with pytest.raises(ConfigError) as e:
        parse_machine(text, "machine.cfg")
    line = _line_of(text, "disk_radius: -60")
    want = f"machine.cfg:{line}: cables[3].winch.disk_radius: expected a positive length in mm, got -60"
    assert str(e.value) == want


def test_unknown_key_is_an_error_with_its_line():
    text = machine_text().replace("  max_jerk: 50000\n", "  max_jerk: 50000\n  max_jerkk: 3\n")
    with pytest.raises(ConfigError) as e:
        parse_machine(text, "m.cfg")
    assert str(e.value).startswith(f"m.cfg:{_line_of(text, 'max_jerkk')}: motion.max_jerkk: unknown key")


def test_missing_key_names_the_section_and_its_line():
    text = machine_text(modified(lambda d: d["platforms"]["optim"].pop("mass")))
    with pytest.raises(ConfigError) as e:
        parse_machine(text, "m.cfg")
    assert str(e.value).startswith(f"m.cfg:{_line_of(text, 'optim:')}: platforms.optim.mass: required key is missing")


@pytest.mark.parametrize("mutate, expect", [
    (lambda d: d["tension"].update(max=300), "exceeds the cable's breaking load"),
    (lambda d: d["tension"].update(max=4), "tension.max: must be greater than min"),
    (lambda d: d["cables"][0].update(anchor=2), "every anchor 1..8 must be used once"),
    (lambda d: d["cables"][2]["pulley"].update(axis=[0, 0, 0]), "axis: expected a non-zero direction"),
    (lambda d: d["cables"][1]["winch"].update(configuration=3), "cables[1].winch.configuration: expected 1 or 2"),
    (lambda d: d["bus"]["nodes"]["c2"].update(node=1), "node 1 on can0 is already used by c1"),
    (lambda d: d["platforms"]["init_x"]["anchors"].pop(), "expected 8 anchor points, got 7"),
    (lambda d: d.update(platform="nope"), "platform: expected one of init_x, optim, got 'nope'"),
    (lambda d: d["cables"][0]["winch"].update(theta_end=100), "theta_end: must be greater than theta_start"),
    (lambda d: d["bus"].update(sim_process=True, simulated=False), "bus.sim_process: needs simulated: true"),
        (lambda d: d["bus"].update(master_node=3), "bus.master_node: 3 is also a drive's node id"),
    (lambda d: d["motion"].update(max_velocity="fast"),
     "motion.max_velocity: expected a speed in mm/s > 0, got 'fast'"),
])
def test_each_bad_input_is_named(mutate, expect):
    with pytest.raises(ConfigError, match=expect.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        parse_machine(machine_text(modified(mutate)), "m.cfg")


def test_yaml_syntax_error_names_line():
    text = machine_text() + "bus: [unclosed\n"
    with pytest.raises(ConfigError, match=r"m\.cfg:\d+: not valid YAML"):
        parse_machine(text, "m.cfg")


def test_duplicate_key_is_an_error():
    text = machine_text().replace("  max_jerk: 50000\n", "  max_jerk: 50000\n  max_jerk: 40000\n")
    with pytest.raises(ConfigError, match=r"m\.cfg:\d+: duplicate key 'max_jerk'"):
        parse_machine(text, "m.cfg")


def test_a_long_duplicate_key_is_cut_in_the_message():
    key = "k" * 500
    text = machine_text().replace("  max_jerk: 50000\n", f"  max_jerk: 50000\n  {key}: 1\n  {key}: 2\n")
    with pytest.raises(ConfigError, match=r"m\.cfg:\d+: duplicate key 'k+…$") as e:
        parse_machine(text, "m.cfg")
    assert len(str(e.value)) < 120  # one line of a terminal, not 500 characters of key


def test_units_are_converted_once_to_si():
    m = parse_machine(machine_text(), "m.cfg")
    assert m.platform.anchors_m[0] == pytest.approx([0.0487, -0.0393, -0.0248])
    assert m.cables[0].pulley.radius_m == pytest.approx(0.01527)  # 15 mm + the cable radius
    assert m.cables[0].winch.theta_start_rad == pytest.approx(np.radians(136.58))
    assert m.motor.speed_max_rad_s == pytest.approx(100 * 2 * np.pi / 60)
    assert m.material.youngs_modulus_pa == pytest.approx(69.49e9)
    assert m.bus.period_s == pytest.approx(0.004) and m.motion.control_period_s == m.bus.period_s
    assert m.volume.home_pose[2] == pytest.approx(-0.05)
    for c in m.cables:  # the swivel axis points away from the winch: up at upper corners, down at lower
        rot = c.pulley.rotation
        assert np.allclose(rot @ rot.T, np.eye(3)) and np.allclose(rot[2], [0, 0, np.sign(c.pulley.position_m[2])])
    with pytest.raises(ValueError):
        m.platform.anchors_m[0, 0] = 1.0  # immutable


def test_shipped_machine_cfg_box_is_feasible_for_both_platforms(capsys):
    for name in ("init_x", "optim"):
        code = main(["workspace", "--config", str(ROOT / "machine.cfg"), "--platform", name, "--step", "50",
                     "--extent", "300", "--json"])
        data = json.loads(capsys.readouterr().out)
        assert code == 0
        assert data["printing_box"]["feasible"] and data["printing_box"]["min_tension_margin_n"] >= 5.0 - 1e-9
        box = np.array(data["printing_box"]["max_mm"]) - np.array(data["printing_box"]["min_mm"])
        assert np.all(box >= 300)


def test_config_json_contract(capsys):
    assert main(["config", "--config", str(ROOT / "machine.cfg"), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    m = load_machine(ROOT / "machine.cfg")
    p = data["platform"]
    assert p["name"] == m.platform.name and p["mass_kg"] == pytest.approx(25.49 / 9.81, rel=1e-4)
    assert np.array(p["cog_m"]).shape == (3,) and np.array(p["anchors_m"]).shape == (8, 3)
    assert len(data["cables"]) == 8
    for c in data["cables"]:
        assert np.array(c["pulley"]["position_m"]).shape == (3,)
        rot = np.array(c["pulley"]["rotation"])
        assert rot.shape == (3, 3) and np.allclose(rot @ rot.T, np.eye(3))
        assert c["pulley"]["radius_m"] > 0 and c["const_length_m"] >= 0
        assert {"disk_radius_m", "theta_start_rad", "theta_end_rad", "configuration", "capacity_m"} <= set(c["winch"])
    assert data["cable"]["youngs_modulus_pa"] == pytest.approx(69.49e9)
    assert data["cable"]["area_m2"] == pytest.approx(np.pi * 0.27e-3**2)
    assert data["tension_n"]["min"] < data["tension_n"]["max"]


def test_machine_dict_round_trip_is_valid():
    # the fixture itself must stay valid, or every test above proves nothing
    parse_machine(machine_text(machine_dict(winch_kind="spiral")), "x.cfg")


def test_every_option_is_documented():
    # every key config.py reads must appear in docs/config.md, in backticks
    import re

    src = (ROOT / "cdpr_printer" / "config" / "loader.py").read_text()
    keys = set(re.findall(r'\.(?:get|section|items|has)\("([a-z_]+)"', src))
    keys |= set(re.findall(r'val\("([a-z_]+)"', src))
    doc = (ROOT / "docs" / "config.md").read_text()
    missing = sorted(k for k in keys if f"`{k}`" not in doc and f".{k}`" not in doc and f"`{k}," not in doc
                     and f", `{k}`" not in doc)
    assert len(keys) > 60
    assert not missing, f"undocumented machine.cfg options: {missing}"


def test_command_reference_matches_the_parsers():
    # docs/commands.md is generated from the parsers; regenerate with tools/gen_commands_doc.py
    import importlib.util

    spec = importlib.util.spec_from_file_location("gen", ROOT / "tools" / "gen_commands_doc.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert (ROOT / "docs" / "commands.md").read_text() == gen.render(), \
        "docs/commands.md is out of date: python tools/gen_commands_doc.py"


def test_machine_to_dict_has_every_field_of_the_machine():
    """The run log promises the whole resolved configuration: every dataclass field under machine.py's name
    (tension under the contract's short names), and the values machine.cfg states, in SI."""
    from dataclasses import fields

    from cdpr_printer.config.export import machine_to_dict
    from cdpr_printer.config.machine import Machine

    m = load_machine(ROOT / "machine.cfg")
    d = json.loads(json.dumps(machine_to_dict(m)))  # JSON-able all the way down
    sections = {"platform": (m.platform, d["platform"]), "cable": (m.material, d["cable"]),
                "tension": (m.tension, d["tension_n"]), "motor": (m.motor, d["motor"]),
                "servo": (m.servo, d["servo"]), "volume": (m.volume, d["print_volume"]),
                "motion": (m.motion, d["motion"]), "extruder": (m.extruder, d["extruder"]),
                "bus": (m.bus, d["bus"]), "channel": (m.bus.channels[0], d["bus"]["channels"][0]),
                "axis": (m.bus.axes[0], d["bus"]["axes"][0]), "pulley": (m.cables[0].pulley, d["cables"][0]["pulley"]),
                "winch": (m.cables[0].winch, d["cables"][0]["winch"])}
    short = {"min_n": "min", "max_n": "max", "reference_n": "reference", "margin_n": "margin"}
    for what, (obj, out) in sections.items():
        missing = [f.name for f in fields(obj) if short.get(f.name, f.name) not in out]
        assert not missing, f"{what}: {missing} not exported"
    for name, h in m.heaters.items():
        assert sorted(d["heaters"][name]) == sorted(f.name for f in fields(h))
    cable_keys = {"name", "anchor_index", "pulley", "const_length_m", "winch", "cut_length_m"}
    assert cable_keys - {"anchor_index"} | {"anchor"} <= set(d["cables"][0])
    top = {f.name for f in fields(Machine)} - {"raw", "material", "volume", "tension"}
    assert top | {"cable", "print_volume", "tension_n"} <= set(d)
    # values as machine.cfg writes them: 280 °C, 120 °C, 3 N, 8 cables, the first on anchor 1
    assert d["heaters"]["extruder"]["max_temp_c"] == 280 and d["heaters"]["bed"]["max_temp_c"] == 120
    assert d["tension_n"]["preload_force_tolerance_n"] == 3
    assert len(d["cables"]) == 8 and d["cables"][0]["anchor"] == 1
    assert d["bus"]["period_s"] == pytest.approx(m.bus.period_s)


def test_a_long_bad_value_is_quoted_short():
    long = "x" * 500
    text = machine_text().replace("  max_jerk: 50000\n", f"  max_jerk: {long}\n")
    with pytest.raises(ConfigError) as e:
        parse_machine(text, "m.cfg")
    msg = str(e.value)
    assert msg.startswith(f"m.cfg:{_line_of(text, 'max_jerk')}: motion.max_jerk: expected ")
    quoted = msg.split(", got ", 1)[1]
    assert quoted.startswith("'xxxx") and quoted.endswith("…") and len(quoted) <= 80


def test_a_long_unknown_key_is_quoted_short():
    key = "k" * 500
    text = machine_text().replace("  max_jerk: 50000\n", f"  max_jerk: 50000\n  {key}: 1\n")
    with pytest.raises(ConfigError) as e:
        parse_machine(text, "m.cfg")
    msg = str(e.value)
    assert msg.startswith(f"m.cfg:{_line_of(text, key)}: motion.kkkk") and "unknown key" in msg
    assert len(msg) < 400 and "k" * 81 not in msg  # the key cut to 80 characters, the known keys listed


def test_the_extrusion_limits_default_to_klippers_and_follow_the_nozzle():
    m = parse_machine(machine_text(), "m.cfg")  # the test machine states none of them
    assert m.extruder.nozzle_diameter_m == pytest.approx(0.4e-3)
    assert m.extruder.max_extrude_cross_section_m2 == pytest.approx(0.64e-6)  # 4 · (0.4 mm)²
    assert m.extruder.max_extrude_only_distance_m == pytest.approx(0.05)
    m = parse_machine(machine_text(modified(lambda d: d["extruder"].update(nozzle_diameter=0.6))), "m.cfg")
    assert m.extruder.max_extrude_cross_section_m2 == pytest.approx(1.44e-6)  # 4 · (0.6 mm)²
    m = parse_machine(machine_text(modified(lambda d: d["extruder"].update(
        max_extrude_cross_section=2.5, max_extrude_only_distance=120))), "m.cfg")
    assert m.extruder.max_extrude_cross_section_m2 == pytest.approx(2.5e-6)
    assert m.extruder.max_extrude_only_distance_m == pytest.approx(0.12)
    for key, expect in (("max_extrude_cross_section", "expected an area in mm² > 0, got -1"),
                        ("max_extrude_only_distance", "expected a positive length in mm, got 0"),
                        ("nozzle_diameter", "expected a positive length in mm, got -0.4")):
        value = {"max_extrude_cross_section": -1, "max_extrude_only_distance": 0, "nozzle_diameter": -0.4}[key]
        with pytest.raises(ConfigError, match=f"extruder.{key}: {expect}"):
            parse_machine(machine_text(modified(lambda d, k=key, v=value: d["extruder"].update({k: v}))), "m.cfg")

"""machine.cfg updater: values replaced in place with comments and layout kept, missing keys inserted,
a backup of the old file, an atomic replace, and nothing written when the result would not load."""

from __future__ import annotations

import os

import numpy as np
import pytest
import yaml
from machines import machine_dict

from cdpr_printer.config.loader import load_machine, parse_machine
from cdpr_printer.config.writer import format_value, parse_key_path, update_text, write_config
from cdpr_printer.errors import ConfigError

THETA_START = [136.58, 61.75, 234.92, 242.91, 385.11, 363.99, 206.10, 301.61]
CORNERS = [(500, 500, 500), (500, -500, 500), (-500, -500, 500), (-500, 500, 500),
           (500, 500, -500), (500, -500, -500), (-500, -500, -500), (-500, 500, -500)]


def _cable(i: int) -> str:
    x, y, z = CORNERS[i]
    ax = 1 if z > 0 else -1
    xd = [-1 if x > 0 else 1, -1 if y > 0 else 1, 0]
    ts = THETA_START[i]
    head = (f"  - name: cable{i + 1}\n"
            f"    anchor: {i + 1}\n"
            f"    pulley: {{position: [{x}, {y}, {z}], axis: [0, 0, {ax}], x_direction: {xd}, radius: 15}}\n"
            f"    const_length: 400   # mm\n"
            f"    length: 2400\n")
    if i == 7:  # one winch in block style
        return head + (f"    winch:\n"
                       f"      configuration: 2    # crossed belt\n"
                       f"      theta_start: {ts}   # deg\n"
                       f"      theta_end: {round(ts + 8.76, 2)}\n")
    return head + (f"    winch: {{configuration: {1 if i < 4 else 2}, theta_start: {ts}, "
                   f"theta_end: {round(ts + 8.76, 2)}}}\n")


CFG = """# test machine: the CABFAB prototype, trimmed
platform: init_x            # which platform is mounted

platforms:
  init_x:
    mass: 2.5984          # kg
    cog: [0, 0, 5]
    inertia: [0.0052, 0.0052, 0.0036]
    tool_offset: [0, 0, -80]
    anchors:
      - [48.7, -39.3, -24.8]
      - [47.3, 41.1, -25.1]
      - [-47.9, 39.6, -26.9]
      - [-46.5, -40.8, -26.6]
      - [43.7, -44.2, 25.9]
      - [43.7, 43.9, 25.9]
      - [-44.5, 43.9, 25.9]
      - [-44.5, -44.2, 25.9]
  optim:
    mass: 2.5647
    cog: [0, 0, 31]
    inertia: [0.0068, 0.0068, 0.0052]
    tool_offset: [0, 0, -80]
    anchors:
      - [87.3, -48.8, 2.5]
      - [87.3, 48.8, 2.5]
      - [-87.3, 48.8, 2.5]
      - [-87.3, -48.8, 2.5]
      - [96.2, -27.3, -2.5]
      - [96.2, 27.3, -2.5]
      - [-96.2, 27.3, -2.5]
      - [-96.2, -27.3, -2.5]

cable: {diameter: 0.54, youngs_modulus: 69.49, breaking_load: 235, linear_mass: 1.2}
tension: {min: 5, max: 100, reference: 30, margin: 5, method: exact}
motor: {torque_max: 6, speed_max: 100, peak_torque: 18, current_at_torque_max: 5.6, rotor_inertia: 440}
servo: {kp: 33.33, kv: 0.48, tv: 1, ki: 40.6, ti: 0.8}

winch_defaults:             # every cable's winch unless it sets its own
  kind: layered
  disk_radius: 60           # mm
  slot_width: 0.6
  pulley_radius: 10
  disk_centre: [100, -40]
  capacity: 1900
  encoder_counts_per_rev: 1048576
  encoder_direction: 1

cables:
""" + "".join(_cable(i) for i in range(8)) + """
print_volume:
  origin: [0, 0, -250]
  box_min: [-150, -150, -250]
  box_max: [150, 150, 50]
  home_pose: [0, 0, -100, 0, 0, 0]  # mm and degrees
  park_pose: [0, 0, 0, 0, 0, 0]

motion:
  max_velocity: 150         # mm/s
  max_accel: 2000
  max_jerk: 50000
  square_corner_velocity: 5
  max_angular_velocity: 20
  max_angular_accel: 200
  max_angular_jerk: 2000
  blend_tolerance: 0.02
  arc_tolerance: 0.005
  lookahead_moves: 64
  winch_max_accel: 150

extruder:
  filament_diameter: 1.75
  rotation_distance: 7.71
  max_velocity: 60
  max_accel: 3000
  max_volumetric: 12
  min_extrude_temp: 170
  retract_length: 0.8
  retract_speed: 35
  unretract_extra: 0
  unretract_speed: 35
  pressure_advance: 0.04
  pressure_advance_smooth_time: 0.04
  encoder_counts_per_rev: 1048576
  encoder_direction: 1

bus:
  period: 4
  following_error_window: 20
  heartbeat_period: 50
  heartbeat_timeout: 150
  channels:
    - {name: can0, interface: virtual, channel: test, bitrate: 1000000}
  nodes:
    cable1: {node: 1}
    cable2: {node: 2}
    cable3: {node: 3}
    cable4: {node: 4}
    cable5: {node: 5}
    cable6: {node: 6}
    cable7: {node: 7}
    cable8: {node: 8}
    extruder: {node: 9}
"""
# sections the schema gained since (kept current by tests/machines.py), appended in block style
_MORE = {k: v for k, v in machine_dict().items() if k not in yaml.safe_load(CFG)}
if _MORE:
    CFG += "\n" + yaml.safe_dump(_MORE, sort_keys=False, default_flow_style=False)


def _changed_lines(old: str, new: str) -> list[tuple[str, str]]:
    a, b = old.splitlines(), new.splitlines()
    assert len(a) == len(b)
    return [(x, y) for x, y in zip(a, b, strict=True) if x != y]


def test_the_test_configuration_loads():
    m = parse_machine(CFG, "test.cfg")
    assert m.n_cables == 8 and np.isclose(m.cables[7].winch.theta_start_rad, np.radians(301.61))


def test_key_paths_use_zero_based_indices():
    assert parse_key_path("cables[2].pulley.position") == ["cables", 2, "pulley", "position"]
    assert parse_key_path("platforms.init_x.anchors[3]") == ["platforms", "init_x", "anchors", 3]
    with pytest.raises(ConfigError, match="bad key path"):
        parse_key_path("cables[x].pulley")


def test_numbers_are_written_short_and_rounded():
    assert format_value(136.58000000001) == "136.58"
    assert format_value(-0.0000001) == "0"
    assert format_value([500.0, -1e-7, 0.1234567]) == "[500, 0, 0.123457]"
    assert format_value(np.array([1.5, 2])) == "[1.5, 2]"
    assert format_value({"theta_start": 10.0}) == "{theta_start: 10}"
    with pytest.raises(ConfigError, match="non-finite"):
        format_value(float("nan"))


def test_a_flow_mapping_value_is_replaced_in_its_line_only():
    new = update_text(CFG, {"cables[2].pulley.position": [-500.0123, -499.9, 500.00004]})
    (old_line, new_line), = _changed_lines(CFG, new)
    assert new_line == old_line.replace("[-500, -500, 500]", "[-500.0123, -499.9, 500.00004]")
    assert np.allclose(parse_machine(new).cables[2].pulley.position_m, [-0.5000123, -0.4999, 0.50000004])


def test_a_scalar_keeps_its_comment_and_alignment():
    new = update_text(CFG, {"motion.max_velocity": 140, "print_volume.home_pose": [1, 2, -100.5, 0.1, 0, 0]})
    changes = dict(_changed_lines(CFG, new))
    assert changes["  max_velocity: 150         # mm/s"] == "  max_velocity: 140         # mm/s"
    assert changes["  home_pose: [0, 0, -100, 0, 0, 0]  # mm and degrees"] == \
        "  home_pose: [1, 2, -100.5, 0.1, 0, 0]  # mm and degrees"


def test_a_key_from_winch_defaults_is_inserted_into_the_cables_flow_mapping():
    new = update_text(CFG, {"cables[1].winch.disk_radius": 59.95, "cables[1].winch.theta_start": 62.0})
    (old_line, new_line), = _changed_lines(CFG, new)
    assert new_line == "    winch: {configuration: 1, theta_start: 62, theta_end: 70.51, disk_radius: 59.95}"
    m = parse_machine(new)
    assert np.isclose(m.cables[1].winch.disk_radius_m, 0.05995) and np.isclose(m.cables[0].winch.disk_radius_m, 0.06)


def test_a_key_is_inserted_into_a_block_mapping_at_its_indentation():
    new = update_text(CFG, {"cables[7].winch.disk_radius": 60.1, "cables[7].winch.theta_start": 300.5})
    lines = new.splitlines()
    i = lines.index("      theta_start: 300.5   # deg")
    assert lines[i + 1] == "      theta_end: 310.37"
    assert lines[i + 2] == "      disk_radius: 60.1"
    assert len(lines) == len(CFG.splitlines()) + 1
    assert np.isclose(parse_machine(new).cables[7].winch.disk_radius_m, 0.0601)


def test_a_missing_mapping_is_created():
    text = "a:\n  b: 1   # keep\nc: {d: 2}\n"
    assert update_text(text, {"a.e.f": 3}) == "a:\n  b: 1   # keep\n  e: {f: 3}\nc: {d: 2}\n"
    assert update_text(text, {"c.g.h": [1, 2]}) == "a:\n  b: 1   # keep\nc: {d: 2, g: {h: [1, 2]}}\n"


def test_bad_paths_are_errors_naming_the_line():
    with pytest.raises(ConfigError, match=r"cables\[9\]: the list has only 8 entries"):
        update_text(CFG, {"cables[9].pulley.position": [0, 0, 0]})
    with pytest.raises(ConfigError, match="not a list"):
        update_text(CFG, {"motion[0]": 1})


def test_write_config_keeps_a_backup_and_replaces_atomically(tmp_path):
    path = tmp_path / "machine.cfg"
    path.write_text(CFG, encoding="utf-8")
    backup, _ = write_config(path, {"cables[0].winch.theta_start": 137.0})
    assert backup == tmp_path / "machine.cfg.bak" and backup.read_text(encoding="utf-8") == CFG
    assert np.isclose(load_machine(path).cables[0].winch.theta_start_rad, np.radians(137.0))
    backup2, _ = write_config(path, {"cables[0].winch.theta_start": 138.0})
    assert backup2 == tmp_path / "machine.cfg.bak.1"
    assert "theta_start: 137," in backup2.read_text(encoding="utf-8")
    assert sorted(os.listdir(tmp_path)) == ["machine.cfg", "machine.cfg.bak", "machine.cfg.bak.1"]


def test_an_update_that_would_not_load_leaves_the_file_alone(tmp_path):
    path = tmp_path / "machine.cfg"
    path.write_text(CFG, encoding="utf-8")
    with pytest.raises(ConfigError, match=r"left unchanged.*theta_end: must be greater than theta_start"):
        write_config(path, {"cables[0].winch.theta_start": 200.0})
    assert path.read_text(encoding="utf-8") == CFG
    assert os.listdir(tmp_path) == ["machine.cfg"]

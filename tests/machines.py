"""Small machines built in code for the tests (not copies of machine.cfg)."""

from __future__ import annotations

import copy

import yaml

from cdpr_printer.config.loader import parse_machine

# Table 1 anchors (mm) of the two platforms, Table 4 transition angles (deg)
INIT_X = [[48.7, -39.3, -24.8], [47.3, 41.1, -25.1], [-47.9, 39.6, -26.9], [-46.5, -40.8, -26.6],
          [43.7, -44.2, 25.9], [43.7, 43.9, 25.9], [-44.5, 43.9, 25.9], [-44.5, -44.2, 25.9]]
OPTIM = [[87.3, -48.8, 2.5], [87.3, 48.8, 2.5], [-87.3, 48.8, 2.5], [-87.3, -48.8, 2.5],
         [96.2, -27.3, -2.5], [96.2, 27.3, -2.5], [-96.2, 27.3, -2.5], [-96.2, -27.3, -2.5]]
THETA_START = [136.58, 61.75, 234.92, 242.91, 385.11, 363.99, 206.10, 301.61]
THETA_END = [145.34, 70.5, 243.68, 251.67, 393.87, 372.75, 214.86, 310.37]
CORNERS = [(-500, -500, -500),
           (-500, 500, 500),
           (500, 500, -500),
           (500, -500, 500),
           (-500, -500, 500),
           (-500, 500, -500),
           (500, 500, 500),
           (500, -500, -500)]


def machine_dict(pulley_radius: float = 15.0, winch_kind: str = "layered") -> dict:
    cables = []
    for i, (x, y, z) in enumerate(CORNERS):
        cables.append({
            "name": f"c{i + 1}", "anchor": i + 1,
            "pulley": {"position": [x, y, z], "axis": [0, 0, 1 if z > 0 else -1],
                       "x_direction": [-1 if x > 0 else 1, -1 if y > 0 else 1, 0], "radius": pulley_radius},
            "const_length": 400, "length": 2400,
            "winch": {"configuration": 1 if i < 4 else 2, "theta_start": THETA_START[i], "theta_end": THETA_END[i]},
        })
    return {
        "platform": "init_x",
        "platforms": {
            "init_x": {"mass": 2.5984, "cog": [0, 0, 5], "inertia": [0.005, 0.005, 0.004], "tool_offset": [0, 0, -200],
                       "anchors": INIT_X},
            "optim": {"mass": 2.5648, "cog": [0, 0, 31], "inertia": [0.007, 0.007, 0.005], "tool_offset": [0, 0, -200],
                      "anchors": OPTIM},
        },
        "cable": {"diameter": 0.54, "youngs_modulus": 69.49, "breaking_load": 235, "linear_mass": 1.2},
        "tension": {"min": 5, "max": 100, "reference": 30, "margin": 5, "method": "exact"},
        "motor": {"torque_max": 6, "speed_max": 100, "peak_torque": 18, "current_at_torque_max": 5.6,
                  "rotor_inertia": 440},
        "servo": {"kp": 33.33, "kv": 0.48, "tv": 1, "ki": 40.6, "ti": 0.8},
        "winch_defaults": {"kind": winch_kind, "disk_radius": 60, "slot_width": 0.6, "pulley_radius": 10,
                           "disk_centre": [100, -40], "capacity": 1900, "encoder_counts_per_rev": 1048576,
                           "encoder_direction": 1},
        "cables": cables,
        "print_volume": {"origin": [0, 0, -300], "box_min": [-150, -150, -300], "box_max": [150, 150, 0],
                         "home_pose": [0, 0, -50, 0, 0, 0], "park_pose": [0, 0, 0, 0, 0, 0]},
        "motion": {"max_velocity": 150, "max_accel": 2000, "max_jerk": 50000, "square_corner_velocity": 5,
                   "max_angular_velocity": 20, "max_angular_accel": 200, "max_angular_jerk": 2000,
                   "blend_tolerance": 0.02, "arc_tolerance": 0.005, "lookahead_moves": 64, "winch_max_accel": 150},
        "extruder": {"filament_diameter": 1.75, "rotation_distance": 7.71, "max_velocity": 60, "max_accel": 3000,
                     "max_volumetric": 12, "min_extrude_temp": 170, "retract_length": 0.8, "retract_speed": 35,
                     "unretract_extra": 0, "unretract_speed": 35, "pressure_advance": 0.04,
                     "pressure_advance_smooth_time": 0.04, "encoder_counts_per_rev": 1048576,
                     "encoder_direction": 1},
        "heaters": {
            "extruder": {"max_power": 50, "heat_capacity": 9, "heat_loss": 0.14, "pid_kp": 4, "pid_ki": 0.2,
                         "pid_kd": 3, "max_temp": 280, "runaway_period": 40, "runaway_gain": 5,
                         "runaway_hysteresis": 10},
            "bed": {"max_power": 250, "heat_capacity": 300, "heat_loss": 1.6, "pid_kp": 20, "pid_ki": 1.0,
                    "pid_kd": 60, "max_temp": 120, "runaway_period": 90, "runaway_gain": 2,
                    "runaway_hysteresis": 8},
        },
        "bus": {"period": 4, "following_error_window": 20, "heartbeat_period": 50, "heartbeat_timeout": 150,
                "channels": [{"name": "can0", "interface": "virtual", "channel": "test", "bitrate": 1000000}],
                "nodes": {**{f"c{i + 1}": {"node": i + 1} for i in range(8)}, "extruder": {"node": 9}}},
    }


def machine_text(d: dict | None = None) -> str:
    return yaml.safe_dump(d if d is not None else machine_dict(), sort_keys=False, default_flow_style=False)


def make_machine(platform: str | None = None, **kw):
    return parse_machine(machine_text(machine_dict(**kw)), "test.cfg", platform)


def modified(fn) -> dict:
    d = copy.deepcopy(machine_dict())
    fn(d)
    return d

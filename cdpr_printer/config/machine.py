"""The machine as loaded from machine.cfg: immutable objects in SI units (m, rad, N, s, kg).

`config.loader.load_machine` builds these from the YAML file; tests build them in code. Nothing here
computes the model: see `model/pulley.py`, `model/winch.py`, `model/tension.py` and `model/robot.py`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from cdpr_printer.errors import ConfigError
from cdpr_printer.units import TWO_PI

GRAVITY_M_S2 = 9.81


def _frozen_array(values, shape=None) -> np.ndarray:
    a = np.array(values, dtype=float)
    if shape is not None:
        a = a.reshape(shape)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Pulley:
    """Frame exit pulley of one cable (§3.1.1, Figure 13).

    position_m: P_i in the robot frame R_0 (3,). rotation: R_0Pi of eq. 1 (3, 3), maps a robot-frame vector
    into the pulley frame; its third row is e_zi, the swivel axis, pointing from P_i towards where the cable
    comes from. radius_m: r_p = pulley radius + cable radius.
    """

    position_m: np.ndarray
    rotation: np.ndarray
    radius_m: float


@dataclass(frozen=True)
class Winch:
    """Winch of one cable (§3.1.2, §3.3.2).

    kind: "layered" (the paper's radial disk, Algorithm 1), "spiral" (radius linear in angle) or "drum".
    Geometry lives in the plane of the winch-side intermediate pulley: its entry point is the origin, its
    centre M at (r_p, 0); disk_centre_m is E_i as (x, z) in that plane. configuration: 1 or 2 (eqs. 13/14).
    theta_start/end_rad: layer transition angles of Table 4, relative to each turn (window n starts at
    theta_start + 2πn). layer_pitch_m: radius added per layer (the cable diameter).
    capacity_m: the most cable the disk can hold (< 2 m on the prototype).
    encoder_counts_per_rev and encoder_direction (+1/-1) map the winding angle to drive counts.
    The angle at which the disk is full is derived by the model (`model.winch.max_winding_angle`).
    """

    kind: str
    disk_radius_m: float
    cable_diameter_m: float
    slot_width_m: float
    layer_pitch_m: float
    theta_start_rad: float
    theta_end_rad: float
    configuration: int
    pulley_radius_m: float
    disk_centre_m: np.ndarray
    capacity_m: float
    encoder_counts_per_rev: int
    encoder_direction: int
    spiral_pitch_m_per_rad: float = 0.0

    @property
    def r_init_m(self) -> float:
        """Winding radius of layer 0: disk radius plus cable radius (§3.3.2)."""
        return self.disk_radius_m + 0.5 * self.cable_diameter_m


@dataclass(frozen=True)
class Cable:
    """One of the eight cables: its platform anchor, frame pulley, constant span and winch."""

    name: str
    anchor_index: int
    pulley: Pulley
    const_length_m: float
    winch: Winch
    cut_length_m: float  # cable from its clamp on the disk to the platform anchor


@dataclass(frozen=True)
class CableMaterial:
    youngs_modulus_pa: float
    diameter_m: float
    breaking_load_n: float
    linear_mass_kg_m: float

    @property
    def area_m2(self) -> float:
        return float(np.pi * 0.25 * self.diameter_m**2)

    @property
    def axial_stiffness_n(self) -> float:
        """E·S: the force that would double a cable's length (eq. 20 numerator)."""
        return self.youngs_modulus_pa * self.area_m2


@dataclass(frozen=True)
class Platform:
    """A mobile platform (Table 1). anchors_m (8, 3) and cog_m (3,) are in the platform frame."""

    name: str
    mass_kg: float
    cog_m: np.ndarray
    inertia_kg_m2: np.ndarray
    anchors_m: np.ndarray
    tool_offset_m: np.ndarray

    @property
    def weight_n(self) -> float:
        return self.mass_kg * GRAVITY_M_S2


@dataclass(frozen=True)
class TensionLimits:
    """Cable tension bounds and the tension distribution's choices (§3.1.3)."""

    min_n: float
    max_n: float
    reference_n: float
    margin_n: float
    method: str  # "exact" or "closed_form"
    preload_force_tolerance_n: float = 3.0  # preload check: |Σ cable forces − weight| allowed
    preload_moment_tolerance_nm: float = 0.3


@dataclass(frozen=True)
class Motor:
    """Winch motor (Table 2) in the low-speed range the paper uses."""

    torque_max_nm: float
    speed_max_rad_s: float
    peak_torque_nm: float
    current_at_torque_max_a: float
    rotor_inertia_kg_m2: float

    @property
    def torque_constant_nm_per_a(self) -> float:
        return self.torque_max_nm / self.current_at_torque_max_a


@dataclass(frozen=True)
class Servo:
    """Position / velocity / current cascade of Figure 15 with the gains of Table 3."""

    kp_per_s: float
    kv_a_per_rad_s: float
    tv_s: float
    ki_v_per_a: float
    ti_s: float


@dataclass(frozen=True)
class TwinOptions:
    """What the digital twin adds to the model (machine.cfg `twin:`; docs/twin.md). Only the twin reads it.

    cable_damping: "loss_factor" (rate-independent, ζ = η / 2 at every frequency), "stiffness" (viscous,
    ζ ∝ frequency, 2 % at 16 Hz) or "none". cable_loss_factor: η. drive_dead_time_s: the drives'
    velocity-loop dead time (0: the ideal continuous cascade). velocity_loop_period_s: the rate the drives
    run their position and velocity loops at, with zero-order hold on the current demand (0: continuous).
    current_loop_bandwidth_hz: the current loop as a first-order lag of this bandwidth (0: Table 3's
    current PI on the RL winding)."""

    cable_damping: str = "loss_factor"
    cable_loss_factor: float = 0.04
    drive_dead_time_s: float = 0.0
    velocity_loop_period_s: float = 125e-6  # the AX5000's velocity loop (8 kHz)
    current_loop_bandwidth_hz: float = 0.0


@dataclass(frozen=True)
class PrintVolume:
    """Where G-code coordinates lie in the robot frame, and the box the nozzle may visit.

    origin_m: robot-frame position of G-code X0 Y0 Z0. box_min_m/box_max_m: printing box in the robot
    frame (nozzle tip). The platform frame origin is the nozzle tip minus R·platform.tool_offset_m.
    """

    origin_m: np.ndarray
    box_min_m: np.ndarray
    box_max_m: np.ndarray
    home_pose: np.ndarray  # (6,) platform pose [x, y, z, a, b, c] in m and rad
    park_pose: np.ndarray


@dataclass(frozen=True)
class InputShaperConfig:
    """machine.cfg `input_shaper:` (motion/input_shaper.py; docs/config.md). kind: none, zv, mzv or ei.
    freq_hz: (6,) Hz for x, y, z, a, b, c, or None to follow the platform's modes along the path;
    damping: (6,) ratios, or None to follow the modes' damping. compensate: shape with S·(2·D_d − S), the
    smoothing-compensated shaper (motion/input_shaper.py). max_rounding_m: the shaper's rounding limit, m
    (motion/rounding_limit.py), or None: full shaping everywhere."""

    kind: str = "none"
    freq_hz: tuple | None = (40.0,) * 6
    damping: tuple | None = (0.1,) * 6
    compensate: bool = False
    max_rounding_m: float | None = None


@dataclass(frozen=True)
class Motion:
    """Cartesian and joint limits for the planner (SI)."""

    max_velocity_m_s: float
    max_accel_m_s2: float
    max_jerk_m_s3: float
    square_corner_velocity_m_s: float
    max_angular_velocity_rad_s: float
    max_angular_accel_rad_s2: float
    max_angular_jerk_rad_s3: float
    blend_tolerance_m: float
    arc_tolerance_m: float
    lookahead_moves: int
    control_period_s: float
    winch_max_accel_rad_s2: float


@dataclass(frozen=True)
class Extruder:
    """The ninth axis: filament drive."""

    filament_diameter_m: float
    rotation_distance_m: float  # filament per motor turn
    max_velocity_m_s: float  # filament speed
    max_accel_m_s2: float
    max_volumetric_m3_s: float
    min_extrude_temp_c: float
    retract_length_m: float
    retract_speed_m_s: float
    unretract_extra_m: float
    unretract_speed_m_s: float
    pressure_advance_s: float
    pressure_advance_smooth_s: float
    encoder_counts_per_rev: int
    encoder_direction: int
    # the extrusion limits of a move (gcode/extrusion.py), as Klipper's extruder options
    nozzle_diameter_m: float = 0.4e-3
    max_extrude_cross_section_m2: float = 4.0 * 0.4e-3**2  # 4 · nozzle², Klipper's default
    max_extrude_only_distance_m: float = 0.05

    @property
    def motor_rad_per_m(self) -> float:
        """Extruder motor angle (rad) per metre of filament: one turn per rotation_distance_m."""
        return TWO_PI / self.rotation_distance_m


@dataclass(frozen=True)
class BusChannel:
    name: str
    interface: str  # python-can interface name: virtual, socketcan, pcan, kvaser, slcan, ...
    channel: str
    bitrate: int
    fd: bool
    data_bitrate: int


@dataclass(frozen=True)
class DriveAxis:
    """One CiA-402 drive: which axis it moves, its node id and channel, and its count scaling."""

    axis: str  # "cable1".."cable8" or "extruder"
    node_id: int
    channel: str
    counts_per_rev: int
    direction: int  # +1 or -1


@dataclass(frozen=True)
class Bus:
    period_s: float
    channels: tuple[BusChannel, ...]
    axes: tuple[DriveAxis, ...]
    load_ceiling: float  # fraction, 0.8 = 80 %
    velocity_feedforward: str  # "interpolator" (drive derives it), "pdo" (0x60B1 in the RPDO) or "none"
    following_error_window_rad: float
    heartbeat_period_s: float
    heartbeat_timeout_s: float
    sdo_timeout_s: float
    state_timeout_s: float
    simulated: bool
    sim_process: bool
    master_node_id: int = 127  # the master's own node id: its heartbeat, which the drives consume
    max_lateness_s: float | None = None  # host lateness that stops the machine; None: one period
    missed_tpdo_limit: int = 0  # SYNCs in a row a node may leave unanswered before it is a fault
    buffer_time_s: float = 1.0  # real clock: how far ahead of the drives the host may queue setpoints

    @property
    def lateness_limit_s(self) -> float:
        return self.period_s if self.max_lateness_s is None else self.max_lateness_s


@dataclass(frozen=True)
class Machine:
    """The whole resolved machine.cfg."""

    source: str
    cables: tuple[Cable, ...]
    material: CableMaterial
    platform: Platform
    platforms: dict = field(hash=False, compare=False)  # name -> Platform, all of Table 1
    tension: TensionLimits
    motor: Motor
    servo: Servo
    volume: PrintVolume
    motion: Motion
    extruder: Extruder
    bus: Bus
    heaters: dict = field(hash=False, compare=False)  # "extruder", "bed" -> HeaterConfig
    heater_backend: str  # heaters.backend, one of HEATER_BACKENDS: what reads and drives them
    raw: dict = field(hash=False, compare=False)  # the parsed YAML, for reports
    gcode_dir: str | None = None  # `gcode_dir`: where print jobs are read from (serve --api-socket), as written

    twin: TwinOptions = field(default_factory=TwinOptions)  # machine.cfg `twin:` (the digital twin only)
    input_shaper: InputShaperConfig = field(default_factory=InputShaperConfig)  # machine.cfg `input_shaper:`

    @property
    def n_cables(self) -> int:
        return len(self.cables)

    def with_platform(self, name: str) -> Machine:
        """The same machine carrying another of its platforms (Table 1)."""
        if name not in self.platforms:
            shown = repr(name) if len(repr(name)) <= 80 else repr(name)[:79] + "…"  # a --platform value, cut
            raise ConfigError(f"unknown platform {shown}; machine.cfg defines {sorted(self.platforms)}")
        return replace(self, platform=self.platforms[name])


HEATER_BACKENDS = ("simulated",)  # heaters.backend: the first-order thermal model (a heater board: add it here)


@dataclass(frozen=True)
class HeaterConfig:
    """A heater (hotend or bed): its simulated thermal model, PID gains and protection limits."""

    name: str
    max_power_w: float
    heat_capacity_j_k: float
    loss_w_k: float
    ambient_c: float
    kp: float
    ki: float
    kd: float
    min_temp_c: float
    max_temp_c: float
    tolerance_c: float  # M109/M190 wait until within this
    wait_timeout_s: float
    runaway_period_s: float  # heating must gain runaway_gain_c within this
    runaway_gain_c: float
    runaway_hysteresis_c: float  # while holding, falling further than this below target is a fault
    sensor_noise_c: float

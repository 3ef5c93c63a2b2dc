"""machine.cfg (YAML) → the immutable `Machine` of machine.py, in SI units: one builder per section.

`load_machine(path, platform=None)` reads the file, `parse_machine(text, src, platform=None)` the text; both
return a `Machine`. Millimetres, degrees, rpm, ms, GPa and the other units a person writes are converted
here, once, by the converters of `section.py`. Every error names the file, the line, the key path and what
was expected, e.g. `machine.cfg:42: cables[3].winch.disk_radius: expected a positive length in mm, got -60`.
Unknown keys (typos) and missing required keys are errors. `docs/config.md` documents every option.
The configuration stores what the user wrote; what follows from it (the angle at which a winch is full,
radius profiles) is the model's (`model/winch.py`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cdpr_printer.config.machine import (
    HEATER_BACKENDS,
    Bus,
    BusChannel,
    Cable,
    CableMaterial,
    DriveAxis,
    Extruder,
    HeaterConfig,
    InputShaperConfig,
    Machine,
    Motion,
    Motor,
    Platform,
    PrintVolume,
    Pulley,
    Servo,
    TensionLimits,
    TwinOptions,
    Winch,
    _frozen_array,
)
from cdpr_printer.config.section import (
    NONNEG_MM,
    POS_MM,
    VEC3_MM,
    Section,
    boolean,
    choice,
    integer,
    pose,
    scaled,
    show,
    text,
    vector,
)
from cdpr_printer.config.yaml_lines import parse_yaml, to_plain
from cdpr_printer.errors import ConfigError
from cdpr_printer.units import DEG, G_PER_M, GPA, KG_MM2, MM, MM3, MS, RPM, TWO_PI, UM

N_CABLES = 8


# --- sections ----------------------------------------------------------------------------------------

def _extrusion_limits(es: Section) -> dict:
    """nozzle_diameter (0.4 mm), max_extrude_cross_section (4 · nozzle², mm²) and max_extrude_only_distance
    (50 mm): the defaults are Klipper's."""
    nozzle_m = es.get("nozzle_diameter", POS_MM, 0.4 * MM)
    return {"nozzle_diameter_m": nozzle_m,
            "max_extrude_cross_section_m2": es.get("max_extrude_cross_section",
                                                   scaled(MM * MM, "an area in mm² > 0", positive=True),
                                                   4.0 * nozzle_m * nozzle_m),
            "max_extrude_only_distance_m": es.get("max_extrude_only_distance", POS_MM, 50.0 * MM)}


def _or_none(conv, none=np.inf):
    """conv, or `none` for the word none (by default math.inf, no limit: motion.max_jerk, motion.max_angular_jerk;
    None for input_shaper.max_rounding: full shaping)."""
    def either(v, where):
        return none if v == "none" else conv(v, where)
    return either


def _per_axis(what: str, lo: float, hi: float):
    """`follow` (None), one number for every axis, or six for x, y, z, a, b, c: a (6,) tuple."""
    def conv(v, where):
        if v == "follow":
            return None
        values = v if isinstance(v, list) else [v]
        if len(values) not in (1, 6) or any(isinstance(x, bool) or not isinstance(x, int | float)
                                            or not lo <= x <= hi for x in values):
            raise ConfigError(f"{where}: expected follow, {what}, or a list of six for x, y, z, a, b, c, "
                              f"got {show(v)}")
        return tuple(float(x) for x in values) * (6 // len(values))
    return conv


def _input_shaper(s: Section) -> InputShaperConfig:
    """`input_shaper:` type, frequency (Hz) and damping_ratio (each may be `follow`: the pose's modes),
    compensate, and max_rounding (µm, or none: full shaping)."""
    d = InputShaperConfig()
    rounding = scaled(UM, "a rounding in µm > 0, or none", positive=True)
    cfg = InputShaperConfig(
        kind=s.get("type", choice("none", "zv", "mzv", "ei"), d.kind),
        freq_hz=s.get("frequency", _per_axis("a frequency in Hz within [5, 500]", 5.0, 500.0), d.freq_hz),
        damping=s.get("damping_ratio", _per_axis("a damping ratio within [0, 0.5]", 0.0, 0.5), d.damping),
        compensate=s.get("compensate", boolean, d.compensate),
        max_rounding_m=s.get("max_rounding", _or_none(rounding, None), d.max_rounding_m),
    )
    s.done()
    return cfg


def _platform(s: Section, name: str) -> Platform:
    anchors = []
    items = s.items("anchors")
    if len(items) != N_CABLES:
        raise ConfigError(f"{s.where('anchors')}: expected {N_CABLES} anchor points, got {len(items)}")
    for v, path, line in items:
        anchors.append(VEC3_MM(v, f"{s.src}:{line}: {path}"))
    inertia = s.get("inertia", vector(3, 1.0, "principal inertias [Ixx, Iyy, Izz] in kg·m²"))
    if np.any(inertia <= 0):
        raise ConfigError(f"{s.where('inertia')}: expected positive principal inertias in kg·m², got "
                          f"{inertia.tolist()}")
    p = Platform(
        name=name,
        mass_kg=s.get("mass", scaled(1.0, "a positive mass in kg", positive=True)),
        cog_m=_frozen_array(s.get("cog", VEC3_MM)),
        inertia_kg_m2=_frozen_array(np.diag(inertia)),
        anchors_m=_frozen_array(anchors),
        tool_offset_m=_frozen_array(s.get("tool_offset", VEC3_MM)),
    )
    s.done()
    return p


def _pulley_rotation(axis, x_dir, where) -> np.ndarray:
    nz = np.linalg.norm(axis)
    if nz < 1e-12:
        raise ConfigError(f"{where}.axis: expected a non-zero direction, got {axis.tolist()}")
    ez = axis / nz
    ex = x_dir - np.dot(x_dir, ez) * ez
    nx = np.linalg.norm(ex)
    if nx < 1e-6 * max(np.linalg.norm(x_dir), 1e-12):
        raise ConfigError(f"{where}.x_direction: must not be parallel to the axis, got {x_dir.tolist()}")
    ex /= nx
    ey = np.cross(ez, ex)
    return np.array([ex, ey, ez])  # rows: R_0Pi maps robot-frame vectors into the pulley frame


_WINCH_KEYS = ("kind", "disk_radius", "slot_width", "pulley_radius", "disk_centre", "configuration",
               "theta_start", "theta_end", "capacity", "spiral_pitch", "encoder_counts_per_rev",
               "encoder_direction")


def _winch(s: Section, defaults: dict, cable_diameter_m: float) -> Winch:
    """A cable's winch: its own keys over `winch_defaults`."""

    def val(key, conv, default=...):
        if s.has(key):
            return s.get(key, conv)
        if key in defaults:
            d_sec, _ = defaults[key]
            return d_sec.get(key, conv)
        return s.get(key, conv, default)

    kind = val("kind", choice("layered", "spiral", "drum"))
    disk_r = val("disk_radius", scaled(MM, "a positive length in mm", positive=True))
    slot = val("slot_width", POS_MM)
    if slot < cable_diameter_m:
        raise ConfigError(f"{s.where('slot_width')}: the slot ({slot / MM} mm) is narrower than the cable "
                          f"({cable_diameter_m / MM} mm)")
    theta_s = val("theta_start", scaled(DEG, "an angle in degrees"), 0.0 if kind != "layered" else ...)
    theta_e = val("theta_end", scaled(DEG, "an angle in degrees"), theta_s + 1.0 if kind != "layered" else ...)
    if kind == "layered" and not theta_e > theta_s:
        raise ConfigError(f"{s.where('theta_end')}: must be greater than theta_start "
                          f"({theta_s / DEG:.3f}°), got {theta_e / DEG:.3f}°")
    if kind == "layered" and theta_e - theta_s >= TWO_PI:
        raise ConfigError(f"{s.where('theta_end')}: the transition must span less than a turn")
    centre = val("disk_centre", vector(2, MM, "the disk centre [x, z] in mm in the winch pulley's plane"))
    pulley_r = val("pulley_radius", POS_MM) + 0.5 * cable_diameter_m
    capacity = val("capacity", POS_MM)
    w = Winch(
        kind=kind,
        disk_radius_m=disk_r,
        cable_diameter_m=cable_diameter_m,
        slot_width_m=slot,
        layer_pitch_m=cable_diameter_m,
        theta_start_rad=theta_s,
        theta_end_rad=theta_e,
        configuration=val("configuration", integer("1 or 2", choices=(1, 2))),
        pulley_radius_m=pulley_r,
        disk_centre_m=_frozen_array(centre),
        capacity_m=capacity,
        encoder_counts_per_rev=val("encoder_counts_per_rev", integer("a positive count", lo=1)),
        encoder_direction=val("encoder_direction", integer("1 or -1", choices=(1, -1))),
        spiral_pitch_m_per_rad=val("spiral_pitch", scaled(MM / TWO_PI, "mm per turn ≥ 0", nonneg=True),
                                   cable_diameter_m / TWO_PI),
    )
    d_me = np.hypot(centre[0] - pulley_r, centre[1])
    if d_me <= w.r_init_m + pulley_r + 0.01:
        raise ConfigError(f"{s.where('disk_centre')}: the disk (radius {disk_r / MM} mm) overlaps its pulley")
    s.done()
    return w


def _cable(s: Section, index: int, defaults: dict, cable_d: float) -> Cable:
    ps = s.section("pulley")
    position = ps.get("position", VEC3_MM)
    axis = ps.get("axis", vector(3, 1.0, "a direction"))
    x_dir = ps.get("x_direction", vector(3, 1.0, "a direction"))
    radius = ps.get("radius", POS_MM)
    rot = _pulley_rotation(axis, x_dir, f"{ps.src}:{ps.line}: {ps.path}")
    ps.done()
    pulley = Pulley(_frozen_array(position), _frozen_array(rot), radius + 0.5 * cable_d)
    anchor = s.get("anchor", integer(f"an anchor number 1..{N_CABLES}", lo=1, hi=N_CABLES))
    ws = s.section("winch", default=None)
    c = Cable(
        name=s.get("name", text, f"cable{index + 1}"),
        anchor_index=anchor - 1,
        pulley=pulley,
        const_length_m=s.get("const_length", NONNEG_MM),
        winch=_winch(ws, defaults, cable_d),
        cut_length_m=s.get("length", POS_MM),
    )
    s.done()
    return c


def _bus(s: Section, axes_scaling: dict) -> Bus:
    channels = []
    for v, path, line in s.items("channels"):
        c = Section(s.src, v, path, line)
        channels.append(BusChannel(
            name=c.get("name", text),
            interface=c.get("interface", text),
            channel=str(c.get("channel", lambda v, w: v if isinstance(v, str | int) else text(v, w))),
            bitrate=c.get("bitrate", integer("a bitrate in bit/s", lo=10_000, hi=8_000_000)),
            fd=c.get("fd", boolean, False),
            data_bitrate=c.get("data_bitrate", integer("a bitrate in bit/s", lo=10_000, hi=16_000_000),
                               5_000_000),
        ))
        c.done()
    if not channels:
        raise ConfigError(f"{s.where('channels')}: expected at least one channel")
    names = [c.name for c in channels]
    ns = s.section("nodes")
    axes = []
    used: dict = {}
    for axis, (counts, direction) in axes_scaling.items():
        a = ns.section(axis)
        node = a.get("node", integer("a CANopen node id 1..127", lo=1, hi=127))
        ch = a.get("channel", choice(*names), names[0])
        a.done()
        if (ch, node) in used:
            raise ConfigError(f"{a.where('node')}: node {node} on {ch} is already used by {used[(ch, node)]}")
        used[(ch, node)] = axis
        axes.append(DriveAxis(axis, node, ch, counts, direction))
    ns.done()
    b = Bus(
        period_s=s.get("period", scaled(MS, "a control period in ms (0.25..100)", lo=0.25, hi=100)),
        channels=tuple(channels),
        axes=tuple(axes),
        load_ceiling=s.get("load_ceiling", scaled(0.01, "a percentage 1..100", lo=1, hi=100), 0.8),
        velocity_feedforward=s.get("velocity_feedforward", choice("interpolator", "pdo", "none"), "interpolator"),
        following_error_window_rad=s.get("following_error_window",
                                         scaled(DEG, "an angle in degrees > 0", positive=True)),
        heartbeat_period_s=s.get("heartbeat_period", scaled(MS, "a period in ms > 0", positive=True)),
        heartbeat_timeout_s=s.get("heartbeat_timeout", scaled(MS, "a time in ms > 0", positive=True)),
        sdo_timeout_s=s.get("sdo_timeout", scaled(MS, "a time in ms > 0", positive=True), 0.5),
        state_timeout_s=s.get("state_timeout", scaled(MS, "a time in ms > 0", positive=True), 1.0),
        simulated=s.get("simulated", boolean, True),
        sim_process=s.get("sim_process", boolean, False),
        master_node_id=s.get("master_node", integer("a CANopen node id 1..127", lo=1, hi=127), 127),
        max_lateness_s=s.get("max_lateness", scaled(MS, "a time in ms > 0", positive=True), None),
        missed_tpdo_limit=s.get("missed_tpdo_limit", integer("a count of cycles 0..1000", lo=0, hi=1000), 0),
        buffer_time_s=s.get("buffer_time", scaled(MS, "a time in ms 50..10000", lo=50, hi=10000), 1.0),
    )
    if b.sim_process and not b.simulated:
        raise ConfigError(f"{s.where('sim_process')}: needs simulated: true (the simulated drives run in that process)")
    if any(a.node_id == b.master_node_id for a in b.axes):
        raise ConfigError(f"{s.where('master_node')}: {b.master_node_id} is also a drive's node id")
    if b.heartbeat_timeout_s <= b.heartbeat_period_s:
        raise ConfigError(f"{s.where('heartbeat_timeout')}: must be longer than heartbeat_period")
    s.done()
    return b


def _heater(s: Section, name: str) -> HeaterConfig:
    pos = scaled(1.0, "a positive number", positive=True)
    temp = scaled(1.0, "a temperature in °C", lo=-50, hi=500)
    sec = scaled(1.0, "a time in s > 0", positive=True)
    h = HeaterConfig(
        name=name,
        max_power_w=s.get("max_power", scaled(1.0, "a power in W > 0", positive=True)),
        heat_capacity_j_k=s.get("heat_capacity", scaled(1.0, "a heat capacity in J/K > 0", positive=True)),
        loss_w_k=s.get("heat_loss", scaled(1.0, "a loss in W/K > 0", positive=True)),
        ambient_c=s.get("ambient", temp, 25.0),
        kp=s.get("pid_kp", pos),
        ki=s.get("pid_ki", scaled(1.0, "a gain ≥ 0", nonneg=True)),
        kd=s.get("pid_kd", scaled(1.0, "a gain ≥ 0", nonneg=True)),
        min_temp_c=s.get("min_temp", temp, 0.0),
        max_temp_c=s.get("max_temp", temp),
        tolerance_c=s.get("tolerance", pos, 2.0),
        wait_timeout_s=s.get("wait_timeout", sec, 600.0),
        runaway_period_s=s.get("runaway_period", sec),
        runaway_gain_c=s.get("runaway_gain", pos),
        runaway_hysteresis_c=s.get("runaway_hysteresis", pos),
        sensor_noise_c=s.get("sensor_noise", scaled(1.0, "a noise in °C ≥ 0", nonneg=True), 0.0),
    )
    if h.max_temp_c <= h.ambient_c:
        raise ConfigError(f"{s.where('max_temp')}: must be above the ambient temperature")
    s.done()
    return h


def load_machine(path: str | Path = "machine.cfg", platform: str | None = None) -> Machine:
    """Read and check machine.cfg; `platform` overrides its `platform:` choice."""
    path = Path(path)
    try:
        content = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the machine configuration: {e.strerror}") from None
    return parse_machine(content, str(path), platform)


def parse_machine(content: str, src: str = "machine.cfg", platform: str | None = None) -> Machine:
    data = parse_yaml(content, src)
    top = Section(src, data, "", 1)

    cs = top.section("cable")
    cable_d = cs.get("diameter", POS_MM)
    material = CableMaterial(
        youngs_modulus_pa=cs.get("youngs_modulus", scaled(GPA, "a Young's modulus in GPa", positive=True)),
        diameter_m=cable_d,
        breaking_load_n=cs.get("breaking_load", scaled(1.0, "a force in N > 0", positive=True)),
        linear_mass_kg_m=cs.get("linear_mass", scaled(G_PER_M, "a linear mass in g/m ≥ 0", nonneg=True)),
    )
    cs.done()

    pls = top.section("platforms")
    platforms = {}
    for name in pls.map:
        platforms[name] = _platform(pls.section(name), str(name))
    pls.done()
    chosen = top.get("platform", text)
    if platform is not None:
        chosen = platform
    if chosen not in platforms:
        raise ConfigError(f"{top.where('platform')}: expected one of {', '.join(map(str, platforms))}, "
                          f"got {show(chosen)}")

    ts = top.section("tension")
    t_min = ts.get("min", scaled(1.0, "a tension in N > 0", positive=True))
    t_max = ts.get("max", scaled(1.0, "a tension in N > 0", positive=True))
    if t_max <= t_min:
        raise ConfigError(f"{ts.where('max')}: must be greater than min ({t_min} N), got {t_max}")
    if t_max > material.breaking_load_n:
        raise ConfigError(f"{ts.where('max')}: {t_max} N exceeds the cable's breaking load "
                          f"{material.breaking_load_n} N")
    tension = TensionLimits(
        min_n=t_min,
        max_n=t_max,
        reference_n=ts.get("reference", scaled(1.0, f"a tension in N within [{t_min}, {t_max}]",
                                               lo=t_min, hi=t_max), 0.5 * (t_min + t_max)),
        margin_n=ts.get("margin", scaled(1.0, "a margin in N ≥ 0", nonneg=True, hi=0.5 * (t_max - t_min)),
                        0.0),
        method=ts.get("method", choice("exact", "closed_form"), "exact"),
        preload_force_tolerance_n=ts.get("preload_force_tolerance", scaled(1.0, "a force in N > 0", positive=True),
                                         3.0),
        preload_moment_tolerance_nm=ts.get("preload_moment_tolerance",
                                           scaled(1.0, "a moment in N·m > 0", positive=True), 0.3),
    )
    ts.done()

    ms = top.section("motor")
    motor = Motor(
        torque_max_nm=ms.get("torque_max", scaled(1.0, "a torque in N·m > 0", positive=True)),
        speed_max_rad_s=ms.get("speed_max", scaled(RPM, "a speed in rpm > 0", positive=True)),
        peak_torque_nm=ms.get("peak_torque", scaled(1.0, "a torque in N·m > 0", positive=True)),
        current_at_torque_max_a=ms.get("current_at_torque_max", scaled(1.0, "a current in A > 0",
                                                                       positive=True)),
        rotor_inertia_kg_m2=ms.get("rotor_inertia", scaled(KG_MM2, "an inertia in kg·mm² > 0", positive=True)),
    )
    ms.done()

    ss = top.section("servo")
    pos = scaled(1.0, "a positive gain", positive=True)
    servo = Servo(
        kp_per_s=ss.get("kp", pos),
        kv_a_per_rad_s=ss.get("kv", pos),
        tv_s=ss.get("tv", scaled(MS, "a time in ms > 0", positive=True)),
        ki_v_per_a=ss.get("ki", pos),
        ti_s=ss.get("ti", scaled(MS, "a time in ms > 0", positive=True)),
    )
    ss.done()

    wd = top.section("winch_defaults", default=None)
    defaults = {k: (wd, None) for k in _WINCH_KEYS if wd.has(k)}
    for k in list(defaults):
        wd.read.add(k)
    wd.done()

    cables = []
    items = top.items("cables")
    if len(items) != N_CABLES:
        raise ConfigError(f"{top.where('cables')}: expected {N_CABLES} cables, got {len(items)}")
    for i, (v, path, line) in enumerate(items):
        cables.append(_cable(Section(src, v, path, line), i, defaults, cable_d))
    anchors = [c.anchor_index for c in cables]
    if sorted(anchors) != list(range(N_CABLES)):
        raise ConfigError(f"{top.where('cables')}: every anchor 1..{N_CABLES} must be used once, got "
                          f"{[a + 1 for a in anchors]}")

    vs = top.section("print_volume")
    box_min = vs.get("box_min", VEC3_MM)
    box_max = vs.get("box_max", VEC3_MM)
    if np.any(box_max <= box_min):
        raise ConfigError(f"{vs.where('box_max')}: must exceed box_min on every axis")
    volume = PrintVolume(
        origin_m=_frozen_array(vs.get("origin", VEC3_MM)),
        box_min_m=_frozen_array(box_min),
        box_max_m=_frozen_array(box_max),
        home_pose=_frozen_array(vs.get("home_pose", pose)),
        park_pose=_frozen_array(vs.get("park_pose", pose)),
    )
    vs.done()

    bs = top.section("bus")
    es = top.section("extruder")
    ext_counts = es.get("encoder_counts_per_rev", integer("a positive count", lo=1))
    ext_dir = es.get("encoder_direction", integer("1 or -1", choices=(1, -1)))
    scaling = {c.name: (c.winch.encoder_counts_per_rev, c.winch.encoder_direction) for c in cables}
    if len(scaling) != N_CABLES:
        raise ConfigError(f"{top.where('cables')}: cable names must be unique")
    scaling["extruder"] = (ext_counts, ext_dir)
    bus = _bus(bs, scaling)

    mo = top.section("motion")
    vel = scaled(MM, "a speed in mm/s > 0", positive=True)
    motion = Motion(
        max_velocity_m_s=mo.get("max_velocity", vel),
        max_accel_m_s2=mo.get("max_accel", scaled(MM, "an acceleration in mm/s² > 0", positive=True)),
        max_jerk_m_s3=mo.get("max_jerk", _or_none(scaled(MM, "a jerk in mm/s³ > 0, or none", positive=True))),
        square_corner_velocity_m_s=mo.get("square_corner_velocity", scaled(MM, "a speed in mm/s ≥ 0",
                                                                           nonneg=True)),
        max_angular_velocity_rad_s=mo.get("max_angular_velocity", scaled(DEG, "deg/s > 0", positive=True)),
        max_angular_accel_rad_s2=mo.get("max_angular_accel", scaled(DEG, "deg/s² > 0", positive=True)),
        max_angular_jerk_rad_s3=mo.get("max_angular_jerk", _or_none(scaled(DEG, "deg/s³ > 0, or none",
                                                                            positive=True))),
        blend_tolerance_m=mo.get("blend_tolerance", NONNEG_MM),
        arc_tolerance_m=mo.get("arc_tolerance", POS_MM),
        lookahead_moves=mo.get("lookahead_moves", integer("a count 2..100000", lo=2, hi=100_000)),
        control_period_s=bus.period_s,
        winch_max_accel_rad_s2=mo.get("winch_max_accel", scaled(1.0, "rad/s² > 0", positive=True)),
    )
    mo.done()

    extruder = Extruder(
        filament_diameter_m=es.get("filament_diameter", POS_MM),
        rotation_distance_m=es.get("rotation_distance", POS_MM),
        max_velocity_m_s=es.get("max_velocity", vel),
        max_accel_m_s2=es.get("max_accel", scaled(MM, "an acceleration in mm/s² > 0", positive=True)),
        max_volumetric_m3_s=es.get("max_volumetric", scaled(MM3, "a rate in mm³/s > 0", positive=True)),
        min_extrude_temp_c=es.get("min_extrude_temp", scaled(1.0, "a temperature in °C", lo=0, hi=500)),
        retract_length_m=es.get("retract_length", NONNEG_MM),
        retract_speed_m_s=es.get("retract_speed", vel),
        unretract_extra_m=es.get("unretract_extra", NONNEG_MM),
        unretract_speed_m_s=es.get("unretract_speed", vel),
        pressure_advance_s=es.get("pressure_advance", scaled(1.0, "a time in s ≥ 0", nonneg=True)),
        pressure_advance_smooth_s=es.get("pressure_advance_smooth_time",
                                         scaled(1.0, "a time in s ≥ 0", nonneg=True, hi=0.2)),
        encoder_counts_per_rev=ext_counts,
        encoder_direction=ext_dir,
        **_extrusion_limits(es),
    )
    es.done()

    hs = top.section("heaters")
    heaters = {name: _heater(hs.section(name), name) for name in ("extruder", "bed")}
    heater_backend = hs.get("backend", choice(*HEATER_BACKENDS), "simulated")
    hs.done()
    gcode_dir = top.get("gcode_dir", text, None)

    tw = top.section("twin", default=None)
    twin = TwinOptions(
        cable_damping=tw.get("cable_damping", choice("loss_factor", "stiffness", "none"), "loss_factor"),
        cable_loss_factor=tw.get("cable_loss_factor", scaled(0.01, "a loss factor in % within [0, 50]",
                                                             lo=0.0, hi=50.0), 0.04),
        drive_dead_time_s=tw.get("drive_dead_time", scaled(MS, "a time in ms within [0, 2]", lo=0.0, hi=2.0),
                                 0.0),
        velocity_loop_period_s=tw.get("velocity_loop_period", scaled(MS, "a time in ms within [0, 4]", lo=0.0,
                                                                     hi=4.0), 125e-6),
        current_loop_bandwidth_hz=tw.get("current_loop_bandwidth", scaled(1.0, "a bandwidth in Hz within "
                                                                          "[0, 20000]", lo=0.0, hi=20000.0), 0.0),
    )
    if twin.velocity_loop_period_s > 0.0:
        per_period = bus.period_s / twin.velocity_loop_period_s
        if abs(per_period - round(per_period)) > 1e-6:
            raise ConfigError(f"{tw.where('velocity_loop_period')}: expected a period that divides the bus period "
                              f"{bus.period_s * 1e3:g} ms, got {twin.velocity_loop_period_s * 1e3:g} ms")
    tw.done()
    input_shaper = _input_shaper(top.section("input_shaper", default=None))
    top.done()
    return Machine(
        source=src,
        cables=tuple(cables),
        material=material,
        platform=platforms[chosen],
        platforms=platforms,
        tension=tension,
        motor=motor,
        servo=servo,
        volume=volume,
        motion=motion,
        extruder=extruder,
        bus=bus,
        heaters=heaters,
        heater_backend=heater_backend,
        raw=to_plain(data),
        gcode_dir=gcode_dir,

        twin=twin,
        input_shaper=input_shaper,
    )

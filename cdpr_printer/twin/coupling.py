"""The twin and the winch motors, stepped together: the drives behind the bus, or without CAN.

    TwinDrives(bus_cfg, motor, servo, clock, twin, *, electrical=None, substeps=None)   SimulatedDrives on the
        virtual bus whose motor model is a TwinCascade; .cable_axes, .hold_at(θ (8,))
    DirectDrives(machine, twin, *, electrical=None, substeps=None)   the same coupled model without CAN;
        .hold_at(θ), .position_rad, .torque_nm, .cycle(target_rad (8,))
    TwinCascade(n, motor, servo, period_s, electrical, twin, cable_axes, direction, substeps)   CascadeModel
        whose period is split into sub-steps, the twin advancing with the motors in each

The coupling (docs/twin.md): each sub-step the motors feel the twin's cable loads t · r_e at the start of
the sub-step and the twin moves with the motors' angles and speeds, which resolves the ≈ 50 Hz cable–rotor
mode that one load per 4 ms period would not.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from cdpr_printer.config.machine import Machine
from cdpr_printer.sim.cascade import (
    N_INPUTS,
    N_STATES,
    CascadeInput,
    CascadeModel,
    CascadeState,
    MotorElectrical,
    sampled_loop,
)
from cdpr_printer.sim.drives import SimulatedDrives
from cdpr_printer.twin.body import Twin, choose_substeps, samples_per_period


class TwinCascade(CascadeModel):
    """`CascadeModel` whose period is split into sub-steps, the twin advancing with the motors in each.

    The load torque of each cable axis is the twin's t · r_e at the start of every sub-step (instead of the
    value held over the period), so the cable–rotor coupling (≈ 50 Hz) is resolved. Axes on their brake
    hold their angle; while held they carry the holding current in their integrators, so that enabling is
    bumpless (a drive that pre-loads the brake-release torque), and the platform does not sag at enable.
    """

    def __init__(self, n, motor, servo, period_s, electrical: MotorElectrical, twin: Twin,
                 cable_axes: list[int], direction: np.ndarray, substeps: int):
        super().__init__(n, motor, servo, period_s, electrical)
        self.twin = twin
        self.cable_axes = np.asarray(cable_axes)
        self.direction = np.asarray(direction, dtype=float)[self.cable_axes]
        self.substeps = substeps
        self.h = period_s / substeps
        self.dead_time_s = float(twin.params.drive_dead_time_s or 0.0)
        self._ki, self._ti = servo.ki_v_per_a, servo.ti_s
        if self.dead_time_s > 0.0:
            self._add_dead_time(electrical)
        self.resistance_ohm = electrical.resistance_ohm
        self.samples = samples_per_period(twin.params, period_s)
        self.held_column = None  # the sampled loop's held current demand, if any
        if self.samples:
            self._sampled_maps(servo, electrical)
        else:
            ad, bd = self._discretise(self.h)
            self._adh_t, self._bdh_t = ad.T.copy(), bd.T.copy()
            self._sub_maps = None

    def _discretise(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        ns = self.a_cont.shape[0]
        m = np.zeros((ns + N_INPUTS, ns + N_INPUTS))
        m[:ns, :ns] = self.a_cont * dt
        m[:ns, ns:] = self.b_cont * dt
        e = expm(m)
        return e[:ns, :ns], e[:ns, ns:]

    def _add_dead_time(self, electrical: MotorElectrical) -> None:
        """The drive's measured angle and speed delayed by dead_time_s (first-order Padé each): two states
        per axis after CascadeState's six, the lags d_θ = θ − θ_meas / 2 ... in deviation form, so that
        zeros are the state at rest: θ_meas = θ − 2 d_θ, ḋ_θ = ω − (2 / T) d_θ, and the same for ω. Only
        the controller (velocity PI, current demand) reads the delayed values; the motor's back-EMF and
        the rotor do not."""
        st = CascadeState
        ns = N_STATES + 2
        d_th, d_w = N_STATES, N_STATES + 1
        a, b = np.zeros((ns, ns)), np.zeros((ns, N_INPUTS))
        a[:N_STATES, :N_STATES], b[:N_STATES] = self.a_cont, self.b_cont
        unit = np.eye(ns)

        def delayed(row6):
            row = np.zeros(ns)
            row[:N_STATES] = row6
            row[d_th], row[d_w] = -2.0 * row6[st.POSITION], -2.0 * row6[st.VELOCITY]
            return row
        c_icmd = delayed(self.c_icmd)
        a[st.VELOCITY_INTEGRAL] = delayed(self.a_cont[st.VELOCITY_INTEGRAL])
        e_i = c_icmd - unit[st.CURRENT]
        ki, ti = self._ki, self._ti
        a[st.CURRENT_INTEGRAL] = ki / ti * e_i
        a[st.CURRENT] = (ki * e_i + unit[st.CURRENT_INTEGRAL] - electrical.resistance_ohm * unit[st.CURRENT]
                         - self.kt * unit[st.VELOCITY]) / electrical.inductance_h
        rate = 2.0 / self.dead_time_s
        a[d_th, st.VELOCITY], a[d_th, d_th] = 1.0, -rate
        a[d_w], b[d_w] = a[st.VELOCITY], b[st.VELOCITY]
        a[d_w, d_w] -= rate
        self.a_cont, self.b_cont = a, b
        self.c_icmd = c_icmd
        self.state = np.zeros((self.n, ns))

    def _sampled_maps(self, servo, electrical: MotorElectrical) -> None:
        """The velocity loop sampled `self.samples` times per bus period (`sampled_loop`): one affine map per
        sub-step, a whole number of samples each, or, when sub-steps are shorter than a sample, the sample
        and its flow on the first sub-step of each sample and the flow alone on the others."""
        tv = self.period_s / self.samples
        bw = 2.0 * math.pi * float(self.twin.params.current_loop_bandwidth_hz or 0.0)
        kw = dict(sample_s=tv, kt=self.kt, servo=servo, electrical=electrical, current_bandwidth_rad_s=bw)
        args = (self.a_cont, self.b_cont, self.c_icmd, self.d_icmd)
        n_sub = self.substeps
        if self.samples % n_sub == 0:
            ad, bd, smp, smp_u = sampled_loop(*args, tv, **kw)
            one, one_u = ad @ smp, ad @ smp_u + bd
            a, b = np.eye(len(one)), np.zeros_like(one_u)
            for _ in range(self.samples // n_sub):
                a, b = one @ a, one @ b + one_u
            maps = [(a, b)] * n_sub
        elif n_sub % self.samples == 0:
            ad, bd, smp, smp_u = sampled_loop(*args, self.h, **kw)
            k = n_sub // self.samples
            maps = [(ad @ smp, ad @ smp_u + bd) if j % k == 0 else (ad, bd) for j in range(n_sub)]
        else:
            raise ValueError(f"{n_sub} sub-steps per bus period do not fit the drives' {self.samples} velocity-loop "
                             "samples (choose a divisor or a multiple)")
        self._sub_maps = [(a.T.copy(), b.T.copy()) for a, b in maps]
        self._adh_t, self._bdh_t = self._sub_maps[0]
        self.held_column = self.a_cont.shape[0]
        self.state = np.zeros((self.n, self.held_column + 1))

    def _hold_currents(self, x, held):
        i_hold = np.zeros(self.n)
        i_hold[self.cable_axes] = self.direction * self.twin.load_torque_nm / self.kt
        x[held, CascadeState.CURRENT] = i_hold[held]
        x[held, CascadeState.VELOCITY_INTEGRAL] = i_hold[held]
        x[held, CascadeState.CURRENT_INTEGRAL] = self.resistance_ohm * i_hold[held]
        x[held, CascadeState.VELOCITY] = 0.0
        x[held, CascadeState.SETPOINT] = x[held, CascadeState.POSITION]
        x[held, N_STATES:] = 0.0  # the dead-time lags, if any
        if self.held_column is not None:
            x[held, self.held_column] = i_hold[held]

    def step(self, u: np.ndarray, powered: np.ndarray) -> None:
        position, velocity = CascadeState.POSITION, CascadeState.VELOCITY
        current, zv = CascadeState.CURRENT, CascadeState.VELOCITY_INTEGRAL
        load = CascadeInput.LOAD_TORQUE
        x = self.state.copy()
        u = u.copy()
        held = ~powered
        th_held = x[held, position].copy()
        ca, d, lim = self.cable_axes, self.direction, self.i_peak
        twin, h = self.twin, self.h
        saturated = False
        maps = self._sub_maps
        for j in range(self.substeps):
            u[ca, load] = d * twin.load_torque_nm
            if maps is None:
                x = x @ self._adh_t + u @ self._bdh_t
            else:
                adt, bdt = maps[j]
                x = x @ adt + u @ bdt
            if np.abs(x[:, current]).max() > lim:
                saturated = True
                np.clip(x[:, current], -lim, lim, out=x[:, current])
                np.clip(x[:, zv], -lim, lim, out=x[:, zv])
                if self.held_column is not None:
                    np.clip(x[:, self.held_column], -lim, lim, out=x[:, self.held_column])
            if held.any():
                x[held, position] = th_held
                self._hold_currents(x, held)
            twin.step(d * x[ca, position], d * x[ca, velocity], h)
        self.saturated_periods += saturated
        self.state = x


class TwinDrives(SimulatedDrives):
    """`SimulatedDrives` on the virtual bus whose motors are co-stepped with a `Twin` (sub-stepped).

    Cable axes are matched by name (bus axis `cableN` ↔ machine cable `cableN`); other axes (the extruder)
    carry `load_torque_nm`. The drive layer's `on_step` hook gives one load per 4 ms period, too coarse for
    the 50 Hz rotor–cable mode; this subclass replaces the motor model instead (see `TwinCascade`).
    """

    def __init__(self, bus_cfg, motor, servo, clock, twin: Twin, *, electrical: MotorElectrical | None = None,
                 substeps: int | None = None, **kw):
        electrical = electrical or MotorElectrical()
        super().__init__(bus_cfg, motor, servo, clock, electrical=electrical, **kw)
        names = [c.name for c in twin.machine.cables]
        axis_of = {a.axis: i for i, a in enumerate(bus_cfg.axes)}
        missing = [nm for nm in names if nm not in axis_of]
        if missing:
            raise ValueError(f"bus has no axis for cable(s) {missing}")
        self.cable_axes = [axis_of[nm] for nm in names]
        j = motor.rotor_inertia_kg_m2 + electrical.extra_inertia_kg_m2
        n_sub = substeps or choose_substeps(twin, bus_cfg.period_s, j)
        self.model = TwinCascade(self.n, motor, servo, bus_cfg.period_s, electrical, twin, self.cable_axes,
                                 self.direction, n_sub)
        self.twin = twin

    def hold_at(self, theta_rad) -> None:
        """Initial encoder positions: the cable axes at θ (8,) (others at 0), holding the twin's load."""
        pos = np.zeros(self.n)
        pos[self.cable_axes] = theta_rad
        self.initial_position_rad = pos
        self.model._hold_currents(self.model.state, np.ones(self.n, dtype=bool))


class DirectDrives:
    """The same coupled motor model without CAN: CSP linear interpolation and the interpolator feed-forward
    done here, targets and positions quantised to encoder counts and torques to 0x6077's per mille, as on
    the bus. For fast tests and parameter sweeps. Read `position_rad` / `torque_nm` before `cycle` to get
    what the TPDO of that cycle's SYNC carries."""

    def __init__(self, machine: Machine, twin: Twin, *, electrical: MotorElectrical | None = None,
                 substeps: int | None = None):
        electrical = electrical or MotorElectrical()
        self.period_s = machine.bus.period_s
        n = machine.n_cables
        j = machine.motor.rotor_inertia_kg_m2 + electrical.extra_inertia_kg_m2
        n_sub = substeps or choose_substeps(twin, self.period_s, j)
        self.direction = np.array([c.winch.encoder_direction for c in machine.cables], dtype=float)
        self.counts_per_rad = np.array([c.winch.encoder_counts_per_rev for c in machine.cables]) / (2 * math.pi)
        self.model = TwinCascade(n, machine.motor, machine.servo, self.period_s, electrical, twin, list(range(n)),
                                 self.direction, n_sub)
        self.twin = twin
        self.n = n
        self.rated_torque_nm = machine.motor.torque_max_nm
        self._powered = np.ones(n, dtype=bool)

    def hold_at(self, theta_rad) -> None:
        th = self.direction * np.asarray(theta_rad, dtype=float)
        self.model.state[:] = 0.0
        self.model.state[:, CascadeState.POSITION] = th
        self.model.state[:, CascadeState.SETPOINT] = th
        self.model._hold_currents(self.model.state, np.ones(self.n, dtype=bool))

    @property
    def position_rad(self) -> np.ndarray:
        """Encoder reading (axis coordinates, quantised)."""
        th = self.direction * self.model.state[:, CascadeState.POSITION]
        return np.floor(th * self.counts_per_rad + 0.5) / self.counts_per_rad

    @property
    def torque_nm(self) -> np.ndarray:
        """Torque actual as 0x6077 reports it: per mille of the rated torque (axis coordinates)."""
        per_mille = np.rint(1000.0 * self.model.kt * self.model.state[:, CascadeState.CURRENT] / self.rated_torque_nm)
        return self.direction * per_mille * self.rated_torque_nm / 1000.0

    def cycle(self, target_rad) -> None:
        target = np.rint(np.asarray(target_rad, dtype=float) * self.counts_per_rad) / self.counts_per_rad
        x = self.model.state
        u = np.zeros((self.n, N_INPUTS))
        slope = (self.direction * target - x[:, CascadeState.SETPOINT]) / self.period_s
        u[:, CascadeInput.SETPOINT_SLOPE] = slope
        u[:, CascadeInput.VELOCITY_FEEDFORWARD] = slope  # the interpolator's feed-forward
        self.model.step(u, self._powered)
        self.model.state[:, CascadeState.SETPOINT] = self.direction * target

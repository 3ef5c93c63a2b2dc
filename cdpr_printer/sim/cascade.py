"""The servo cascade of one winch drive (Figure 15, Table 2 motor, Table 3 gains), for n axes at once.

    CascadeModel(n, motor: Motor, servo: Servo, period_s, electrical=MotorElectrical(), n_check=4, substep_s=1e-4)
        .state                   (n, 6) indexed by CascadeState: setpoint and position (rad), velocity
                                 (rad/s), velocity-PI integral (A), current (A), current-PI integral (V);
                                 motor side (before the encoder direction)
        .step(u (n, 4), powered (n,) bool)   one period; u indexed by CascadeInput; unpowered axes hold
                                 their angle on the brake (all other states zero)
        .kt  N·m/A, .i_peak  A (Table 2's peak torque / kt), .period_s  s, .saturated_periods  count
        .a_cont (6, 6), .b_cont (6, 4)   the continuous-time model dx/dt = A x + B u
        ._discretise(dt_s) -> (Ad (6, 6), Bd (6, 4))   zero-order hold over dt_s (the twin's sub-steps use it)
    MotorElectrical(resistance_ohm, inductance_h, viscous_friction_nm_per_rad_s, extra_inertia_kg_m2)
    sampled_loop(a_cont, b_cont, c_icmd, d_icmd, flow_s, *, sample_s, kt, servo, electrical,
                 current_bandwidth_rad_s=0.0) -> (A, B, S, S_u)   the velocity loop run at a drive's rate:
                                 the sample S and the zero-order-hold flow A over flow_s, on the state with one
                                 column more (the held current demand, last); the twin uses it

Figure 15: position P (kp), velocity PI (kv, tv), current PI (ki, ti), an RL winding with back-EMF and the
rotor inertia, load torque as input. Resistance and inductance are not in Table 2: MotorElectrical picks
L/R = ti (the PI zero cancels the electrical pole, as Table 3's gains imply). Who fills the inputs (CSP
interpolation, feed-forward, the load) is the CiA-402 slave's business: `sim/drives.py`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from scipy.linalg import expm

from cdpr_printer.config.machine import Motor, Servo


class CascadeState(IntEnum):
    """Columns of `CascadeModel.state`, motor side (before the encoder direction)."""

    SETPOINT = 0  # rad, the position demand s, ramped over the period (CSP linear interpolation)
    POSITION = 1  # rad, rotor angle θ
    VELOCITY = 2  # rad/s, rotor speed ω
    VELOCITY_INTEGRAL = 3  # A, the velocity PI's integral zv
    CURRENT = 4  # A, winding current i
    CURRENT_INTEGRAL = 5  # V, the current PI's integral zi


class CascadeInput(IntEnum):
    """Columns of the input u of `CascadeModel.step`, held over one period (motor side)."""

    SETPOINT_SLOPE = 0  # rad/s, ds/dt: the setpoint's ramp towards the next target
    VELOCITY_FEEDFORWARD = 1  # rad/s, added to the velocity demand
    LOAD_TORQUE = 2  # N·m, the load on the shaft (cable tension × winding radius)
    CURRENT_FEEDFORWARD = 3  # A, added to the current demand (0x60B2 torque offset / kt)


N_STATES = len(CascadeState)
N_INPUTS = len(CascadeInput)
# bound once for step(), which runs every period: an IntEnum member's look-up costs 70 ns, a global's 7 ns
_SETPOINT, _POSITION = CascadeState.SETPOINT, CascadeState.POSITION
_VELOCITY_INTEGRAL, _CURRENT = CascadeState.VELOCITY_INTEGRAL, CascadeState.CURRENT


@dataclass(frozen=True)
class MotorElectrical:
    """What the simulation needs beyond Table 2: winding, friction, inertia on the shaft."""

    resistance_ohm: float = 3.0
    inductance_h: float = 2.4e-3  # L / R = 0.8 ms = ti
    viscous_friction_nm_per_rad_s: float = 0.0
    extra_inertia_kg_m2: float = 0.0  # winch disk, reduced to the motor shaft


class CascadeModel:
    """Figure 15's cascade for n axes with the same gains, stepped exactly over one control period.

    state: (n, 6) indexed by CascadeState. step(u (n, 4) indexed by CascadeInput, powered (n,)).
    Linear between limits, so one period is one matrix product (zero-order hold on the inputs; the
    setpoint ramps, which is the CSP linear interpolation). If the commanded current would pass the peak
    current at any of `n_check` instants in the period, that period is redone in `substep_s` steps with
    the current and the velocity integral clamped (approximate, and only under saturation).
    """

    def __init__(self, n: int, motor: Motor, servo: Servo, period_s: float,
                 electrical: MotorElectrical = MotorElectrical(), n_check: int = 4, substep_s: float = 1e-4):
        self.n = n
        self.period_s = period_s
        kt = motor.torque_constant_nm_per_a
        self.kt = kt
        self.i_peak = motor.peak_torque_nm / kt
        j = motor.rotor_inertia_kg_m2 + electrical.extra_inertia_kg_m2
        kp, kv, tv, ki, ti = servo.kp_per_s, servo.kv_a_per_rad_s, servo.tv_s, servo.ki_v_per_a, servo.ti_s
        r, ind = electrical.resistance_ohm, electrical.inductance_h
        b = electrical.viscous_friction_nm_per_rad_s
        ke = kt  # SI: back-EMF constant equals the torque constant
        # the figure's symbols, for the equations below: rows and columns of A are these states
        st = CascadeState
        s, th, w = st.SETPOINT, st.POSITION, st.VELOCITY
        zv, i, zi = st.VELOCITY_INTEGRAL, st.CURRENT, st.CURRENT_INTEGRAL
        inp = CascadeInput
        unit = np.eye(N_STATES)
        a = np.zeros((N_STATES, N_STATES))
        bm = np.zeros((N_STATES, N_INPUTS))
        bm[s, inp.SETPOINT_SLOPE] = 1.0
        a[th, w] = 1.0
        a[w, i], a[w, w], bm[w, inp.LOAD_TORQUE] = kt / j, -b / j, -1.0 / j
        # commanded current i_cmd = kv * (kp (s - th) + v_ff - w) + zv + i_ff = c_icmd · x + d_icmd · u
        c_icmd = kv * kp * (unit[s] - unit[th]) - kv * unit[w] + unit[zv]
        d_icmd = np.zeros(N_INPUTS)
        d_icmd[inp.VELOCITY_FEEDFORWARD], d_icmd[inp.CURRENT_FEEDFORWARD] = kv, 1.0
        a[zv] = kv / tv * (kp * (unit[s] - unit[th]) - unit[w])
        bm[zv, inp.VELOCITY_FEEDFORWARD] = kv / tv
        e_i = c_icmd - unit[i]
        a[zi], bm[zi] = ki / ti * e_i, ki / ti * d_icmd
        a[i] = (ki * e_i + unit[zi] - r * unit[i] - ke * unit[w]) / ind
        bm[i] = ki * d_icmd / ind
        self.a_cont, self.b_cont = a, bm
        self.c_icmd, self.d_icmd = c_icmd, d_icmd
        # states at n_check instants in one product: (6, 6 m) and (4, 6 m), transposed for row vectors
        mats = [self._discretise(period_s * (k + 1) / n_check) for k in range(n_check)]
        # one product per period: the state at the period's end (the last check) and the commanded current
        # at every check, i_cmd_k = c·(Ad_k x + Bd_k u) + d·u, as columns [x_end (6) | i_cmd (n_check)]
        self._x_step = np.hstack([mats[-1][0].T] + [(m[0].T @ c_icmd)[:, None] for m in mats])
        self._u_step = np.hstack([mats[-1][1].T] + [(m[1].T @ c_icmd + d_icmd)[:, None] for m in mats])
        self._n_check = n_check
        self._n_sub = max(1, math.ceil(period_s / substep_s - 1e-9))
        self._ad_sub, self._bd_sub = self._discretise(period_s / self._n_sub)
        self.state = np.zeros((n, N_STATES))
        self.saturated_periods = 0

    def _discretise(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        m = np.zeros((N_STATES + N_INPUTS, N_STATES + N_INPUTS))
        m[:N_STATES, :N_STATES] = self.a_cont * dt
        m[:N_STATES, N_STATES:] = self.b_cont * dt
        e = expm(m)
        return e[:N_STATES, :N_STATES], e[:N_STATES, N_STATES:]

    def step(self, u: np.ndarray, powered: np.ndarray) -> None:
        """Advance one period with inputs u (n, 4); unpowered axes stay on their brake."""
        x = self.state
        z = x @ self._x_step + u @ self._u_step  # (n, 6 + n_check): the end state, then i_cmd at the checks
        if powered.all():
            i_cmd, i_now = z[:, N_STATES:], x[:, _CURRENT]
        else:
            i_cmd, i_now = z[powered, N_STATES:], x[powered, _CURRENT]
        if np.abs(i_cmd).max(initial=0.0) > self.i_peak or np.abs(i_now).max(initial=0.0) > self.i_peak:
            self.saturated_periods += 1
            new = x.copy()
            lim = self.i_peak
            for _ in range(self._n_sub):
                new = new @ self._ad_sub.T + u @ self._bd_sub.T
                np.clip(new[:, _CURRENT], -lim, lim, out=new[:, _CURRENT])
                np.clip(new[:, _VELOCITY_INTEGRAL], -lim, lim, out=new[:, _VELOCITY_INTEGRAL])
        else:
            new = z[:, :N_STATES].copy()
        held = ~powered
        if held.any():
            th = x[held, _POSITION]
            new[held] = 0.0
            new[held, _POSITION] = th
            new[held, _SETPOINT] = th
        self.state = new


def sampled_loop(a_cont: np.ndarray, b_cont: np.ndarray, c_icmd: np.ndarray, d_icmd: np.ndarray, flow_s: float,
                 *, sample_s: float, kt: float, servo: Servo, electrical: MotorElectrical,
                 current_bandwidth_rad_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A cascade whose position and velocity loops run at a drive's rate (every sample_s): the sample
    x ← S x + S_u u and the flow between samples x ← A x + B u over flow_s; returns (A, B, S, S_u).

    a_cont (ns, ns), b_cont (ns, 4), c_icmd (ns,), d_icmd (4,): a continuous cascade (`CascadeModel`'s, or
    one with extra states after CascadeState's six, such as dead-time lags; c_icmd and a_cont's velocity-
    integral row are what the controller reads). The maps act on the state with one column more, the held
    current demand i_h (A), last. At the sample instant (forward-Euler PI):
        e    = the velocity error the continuous rows read (kp (s − θ_m) + v_ff − ω_m)
        i_h  ← c_icmd · x + d_icmd · u       = kv e + zv + i_ff   (zv before the update)
        zv   ← zv + sample_s · (kv / tv) e
    then, with i_h held (zero-order hold), the current loop follows i_h: Table 3's current PI on the RL
    winding with back-EMF (current_bandwidth_rad_s 0), or a first-order lag di/dt = ω_c (i_h − i) (the
    current-PI integral is then unused and set to 0 at each sample); the rotor, the setpoint ramp and any
    extra states flow as in the continuous model. One whole sample is (A S, A S_u + B) with flow_s = sample_s."""
    ns = a_cont.shape[0]
    n = ns + 1
    held = ns
    st = CascadeState
    w, zv, i, zi = st.VELOCITY, st.VELOCITY_INTEGRAL, st.CURRENT, st.CURRENT_INTEGRAL
    unit = np.eye(n)
    a = np.zeros((n, n))
    b = np.zeros((n, N_INPUTS))
    a[:ns, :ns], b[:ns] = a_cont, b_cont
    a[zv], b[zv] = 0.0, 0.0  # the integral moves only at the samples
    a[held], b[held] = 0.0, 0.0  # zero-order hold
    if current_bandwidth_rad_s > 0.0:
        a[i], b[i] = current_bandwidth_rad_s * (unit[held] - unit[i]), 0.0
        a[zi], b[zi] = 0.0, 0.0
    else:
        ki, ti = servo.ki_v_per_a, servo.ti_s
        r, ind = electrical.resistance_ohm, electrical.inductance_h
        e_i = unit[held] - unit[i]
        a[zi], b[zi] = ki / ti * e_i, 0.0
        a[i], b[i] = (ki * e_i + unit[zi] - r * unit[i] - kt * unit[w]) / ind, 0.0
    # the rows the continuous model had for s, θ, ω and any extra states are kept as they are
    m = np.zeros((n + N_INPUTS, n + N_INPUTS))
    m[:n, :n], m[:n, n:] = a * flow_s, b * flow_s
    e = expm(m)
    smp = np.eye(n)
    smp_u = np.zeros((n, N_INPUTS))
    smp[held, :ns], smp[held, held], smp_u[held] = c_icmd, 0.0, d_icmd
    smp[zv, :ns] += sample_s * a_cont[zv]
    smp_u[zv] = sample_s * b_cont[zv]
    if current_bandwidth_rad_s > 0.0:
        smp[zi] = 0.0
    return e[:n, :n], e[:n, n:], smp, smp_u

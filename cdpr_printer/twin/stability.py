"""Closed-loop stability of the twin at rest: the platform, its cables and the servo cascade, linearised.

    closed_loop_modes(machine, pose (6,), tensions_n (8,) = None, params=TwinParams(), *, electrical=None,
                      substeps=None) -> ClosedLoopModes(rates_per_s, locked_modes_hz)
        .growth_per_s, .frequency_hz, .damping_ratio of the worst mode; .stable

Why (docs/twin.md, "Closed-loop stability"): Figure 15's cascade with Table 3's gains feeds negative damping
through the elastic cables into every platform mode below √(kp / tv) ≈ 29 Hz; whether the cables' damping
covers it depends on the pose, so it is checked there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cdpr_printer.config.machine import Machine
from cdpr_printer.sim.cascade import CascadeState, MotorElectrical
from cdpr_printer.twin.body import Twin, TwinParams
from cdpr_printer.twin.coupling import DirectDrives

_NOMINAL = TwinParams()


@dataclass(frozen=True)
class ClosedLoopModes:
    """Eigenvalues of the coupled platform / cable / servo loop, linearised at rest at a pose.

    rates_per_s (M,) complex: s = ln(λ) / T of the one-period step map, the oscillatory ones (Im s > 0) and
    the real ones, sorted by growth rate (largest Re s first). growth_per_s > 0 means a small disturbance
    grows as exp(growth · t); frequency_hz and damping_ratio (−Re s / |s|) are those of that worst mode.
    locked_modes_hz (6,): the platform modes with the motors locked, for comparison."""

    rates_per_s: np.ndarray
    locked_modes_hz: np.ndarray

    @property
    def growth_per_s(self) -> float:
        return float(self.rates_per_s[0].real)

    @property
    def frequency_hz(self) -> float:
        return float(abs(self.rates_per_s[0].imag) / (2 * math.pi))

    @property
    def damping_ratio(self) -> float:
        s = self.rates_per_s[0]
        return float(-s.real / abs(s)) if abs(s) > 0 else 0.0

    @property
    def stable(self) -> bool:
        return self.growth_per_s < 0.0


def closed_loop_modes(machine: Machine, pose, tensions_n=None, params: TwinParams = _NOMINAL, *,
                      electrical: MotorElectrical | None = None, substeps: int | None = None) -> ClosedLoopModes:
    """The twin of `machine` at rest at `pose` (6,) with `tensions_n` (8,) (default: the machine's own
    tension distribution there), every drive enabled and holding its angle (CSP, constant target): the
    Jacobian of one bus period of `DirectDrives.cycle` by central differences, and its eigenvalues.

    The state is the whole of what one period reads: the platform (CoG, rotation vector from the rest
    orientation, velocities), the 8 tensions the last sub-step left (they set the next kick and the motor
    loads) and the 8 × 6 cascade states; 68 numbers, 136 periods of the coupled model (≈ 0.3 s)."""
    pose = np.asarray(pose, dtype=float)
    twin = Twin(machine, params)
    if tensions_n is None:
        tensions_n = twin.robot.inverse(pose[None, :]).tension_n[0]
    theta = twin.set_rest(pose, tensions_n)
    drv = DirectDrives(machine, twin, electrical=electrical, substeps=substeps)
    drv.hold_at(theta)
    hold = drv.position_rad
    drv.cycle(hold)
    r0 = twin.R.copy()
    model = drv.model  # its .state is a new array after every step
    shape = model.state.shape
    n_body = 12 + twin.n

    def get():
        return np.concatenate([twin.state_vector(r0), model.state.ravel()])

    def period(x):
        model.state = x[n_body:].reshape(shape).copy()
        motor = model.state
        twin.set_state(x[:n_body], r0, drv.direction * motor[:, CascadeState.POSITION],
                       drv.direction * motor[:, CascadeState.VELOCITY])
        drv.cycle(hold)
        return get()

    x0 = get()
    # perturbations: 0.1 µm, 1 µrad, 1 µm/s, 10 µrad/s, 0.1 mN; per axis in CascadeState order [s, θ, ω, zv, i, zi]
    axis_eps = np.array([1e-7, 1e-7, 1e-5, 1e-5, 1e-5, 1e-4])
    eps = np.concatenate([np.full(3, 1e-7), np.full(3, 1e-6), np.full(3, 1e-6), np.full(3, 1e-5), np.full(8, 1e-4),
                          np.tile(axis_eps, shape[0])])
    jac = np.empty((len(x0), len(x0)))
    for j, e in enumerate(eps):
        d = np.zeros(len(x0))
        d[j] = e
        jac[:, j] = (period(x0 + d) - period(x0 - d)) / (2 * e)
    lam = np.linalg.eigvals(jac)
    lam = lam[np.abs(lam) > 1e-9]  # the setpoints, reset to the target every period, are exact zeros
    s = np.log(lam.astype(complex)) / drv.period_s
    s = s[s.imag >= -1e-9]
    s = s[np.argsort(-s.real)]
    twin.set_rest(pose, tensions_n)
    return ClosedLoopModes(rates_per_s=s, locked_modes_hz=twin.modal_frequencies())

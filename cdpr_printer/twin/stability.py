"""Closed-loop stability of the twin at rest: the platform, its cables and the servo cascade, linearised.

    closed_loop_modes(machine, pose (6,), tensions_n (8,) = None, params=TwinParams(), *, electrical=None,
                      substeps=None) -> ClosedLoopModes(rates_per_s, locked_modes_hz, loss_factor)
        .growth_per_s, .frequency_hz, .damping_ratio of the worst mode; .stable; .modes(max_hz) [(Hz, ζ)]
    needed_loss_factor(machine, pose, tensions_n=None, params=TwinParams(), *, iterations=2, known=None, **kw) -> η
        the cables' loss factor at which the worst closed-loop mode is neutral (ζ_needed = η / 2)

Why (docs/twin.md, "Closed-loop stability"): Figure 15's cascade with Table 3's gains feeds negative damping
through the elastic cables into every platform mode below √(kp / tv) ≈ 29 Hz; whether the cables' damping
covers it depends on the pose, so it is checked there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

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
    loss_factor: float = 0.0  # η of the cables in this linearisation (0 unless damping_model is loss_factor)

    def modes(self, max_hz: float = 60.0) -> list[tuple[float, float]]:
        """(frequency Hz, damping ratio) of every oscillatory mode (ζ < 0.9) up to max_hz, lowest first."""
        s = self.rates_per_s[(self.rates_per_s.imag > 1e-6) & (self.rates_per_s.imag <= 2 * math.pi * max_hz)]
        s = s[-s.real < 0.9 * np.abs(s)]  # oscillatory: not the near-real poles of the current loops
        s = s[np.argsort(s.imag)]
        return [(float(x.imag / (2 * math.pi)), float(-x.real / abs(x))) for x in s]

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
    n_body = twin.state_size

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
    axis_eps = [1e-7, 1e-7, 1e-5, 1e-5, 1e-5, 1e-4]
    if model.dead_time_s > 0.0:
        axis_eps += [1e-7, 1e-5]  # the dead-time lags (rad, rad/s)
    if model.held_column is not None:
        axis_eps += [1e-5]  # the sampled velocity loop's held current demand (A)
    axis_eps = np.array(axis_eps)
    assert len(axis_eps) == shape[1]
    eps = np.concatenate([np.full(3, 1e-7), np.full(3, 1e-6), np.full(3, 1e-6), np.full(3, 1e-5), np.full(8, 1e-4),
                          np.full(twin.branch_force.size, 1e-4), np.tile(axis_eps, shape[0])])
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
    eta = twin.params.loss_factor if twin.params.damping_model == "loss_factor" else 0.0
    return ClosedLoopModes(rates_per_s=s, locked_modes_hz=twin.modal_frequencies(), loss_factor=float(eta))


def needed_loss_factor(machine: Machine, pose, tensions_n=None, params: TwinParams = _NOMINAL, *,
                       electrical: MotorElectrical | None = None, substeps: int | None = None,
                       iterations: int = 2, known: tuple[float, float] | None = None) -> float:
    """The cables' loss factor η at which the worst closed-loop mode at `pose` is neutral (growth 0): the
    structural damping the servo needs, ζ = η / 2 (0 if the loop is stable without any cable damping).

    Secant on η of the worst growth rate, from η = 0 and η = 4 % (or `known` = (η, growth) already
    computed, e.g. the configured loss factor's `closed_loop_modes`), refined `iterations` times: the
    growth is nearly linear in η (the branches' damping adds to the servo's), so two steps reach < 10⁻³ /s.
    Cost: 1 + (known is None) + iterations `closed_loop_modes` (≈ 0.4 s each)."""
    def growth(eta: float) -> float:
        p = replace(params, damping_model="loss_factor", loss_factor=eta)
        return closed_loop_modes(machine, pose, tensions_n, p, electrical=electrical, substeps=substeps).growth_per_s

    a, ga = 0.0, growth(0.0)
    if ga < 0.0:
        return 0.0
    b, gb = known if known is not None else (0.04, growth(0.04))
    for k in range(iterations + 1):
        if gb == ga:
            break
        c = b - gb * (b - a) / (gb - ga)
        c = min(max(c, 0.0), 0.5)
        if k == iterations:
            return float(c)
        a, ga, b, gb = b, gb, c, growth(c)
    return float(b)

"""Digital twin of the platform: a 6-DoF rigid body on 8 linear elastic cables, driven by the winch motors.

    Twin(machine, params=TwinParams())            the twin's own (possibly perturbed) machine copy
        .set_rest(pose (6,), tensions_n (8,)) -> θ (8,)   motor angles that hold the platform at rest there
        .place(pose (6,), velocity (6,) = 0)      put the platform somewhere (robot frame, m / rad)
        .step(theta_rad (8,), theta_dot_rad_s (8,), dt_s)  one sub-step with these motor angles
        .tension_n (8,), .load_torque_nm (8,) = t · r_e, .pose (6,), .point(p_b (3,)) -> (3,)
        .energy_j() total mechanical energy; .slack_events (8,) counts taut → slack transitions
        .state_vector(r_ref) -> (20,); .set_state(x (20,), r_ref, θ, θ̇)   the state a sub-step reads
        .modal_frequencies() -> (6,) Hz           small-oscillation modes at the current pose, motors locked
    choose_substeps(twin, period_s, rotor_inertia) -> sub-steps per bus period
    samples_per_period(params, period_s) -> the drives' velocity-loop samples per bus period (0: continuous)
Elsewhere in twin/: mismatch.py (Mismatch, perturb), coupling.py (TwinCascade, TwinDrives, DirectDrives: the
motors), stability.py (closed_loop_modes), world.py (the twin behind the host's bus).

The model (per cable i, the same chain as `CableRobot`, eq. 19, but at the platform's *actual* pose and with
the twin's own parameters):
  l_i   = l_winch(r_e(θ_i)) + l_const + l_robot(B_i)       stretched length, B_i = C + R (a_i − cog)
  l_0,i = cut_i − W_i(θ_i)                                  free length: what the disk has not wound
  t_i   = max(0, ES/l_0,i · (l_i − l_0,i) + Σ_j q_j,i)   (eq. 21 + the rope's internal damping; zero while
                                                            slack, l_i < l_0,i)
  q̇_j,i = a_j ES/l_0,i (l̇_i − l̇_0,i) − q_j,i / τ_j      Maxwell branches giving a constant loss factor η
                                                            (machine.cfg twin.cable_loss_factor, `loss_branches`);
                                                            or, damping_model "stiffness", β ES/l_0 (l̇ − l̇_0)
This inverts the controller's relation W(θ) = cut − l_0 (`CableRobot.solve_winches`): if the twin's machine
equals the controller's, the angles the controller computes for a pose and tensions give exactly those
tensions at that pose. Forces t_i u_i act at B_i (u_i from the pulley tangent point, eqs. 1–11), gravity at
the centre of gravity; the cable mass (1.2 g/m) is neglected. Each cable's tension loads its motor with
t_i · r_e(θ_i).

Integration: kick–drift–kick leapfrog (velocity Verlet) on the centre-of-gravity position and velocity,
the rotation matrix R (updated by the exact rotation of the body angular velocity over the step, Rodrigues)
and the body angular velocity (Euler's equations, gyroscopic term included). One force evaluation per
sub-step. It is symplectic for the conservative part (the cable forces are −∂V/∂x because dl/dB = −u
exactly with the pulley model), so without damping the energy error stays bounded, O((ω h)²), and does not
drift. The damping term uses the half-step velocity. Stability needs ω_max h < 2; we take ω_max h ≤ 0.1
(see `choose_substeps`), which for the CABFAB prototype is 16 sub-steps of 0.25 ms per 4 ms bus period.

Closed loop: the motors are not position sources. Figure 15's cascade with Table 3's gains, seen from the
cable, is a dynamic stiffness Z(jω) = kv kt (1 + 1/(jω tv)) (jω + kp) − J ω² whose imaginary part is
negative below √(kp / tv) ≈ 29 Hz: through the elastic cable it feeds *negative* damping into the platform
modes below that frequency. `closed_loop_modes` linearises the coupled step map (this twin, `TwinCascade`,
the CSP hold) by finite differences and returns its eigenvalues, so that can be checked at a pose
(docs/twin.md, "Closed-loop stability").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from cdpr_printer.config.machine import GRAVITY_M_S2, Machine
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.model.winch import radius_profile
from cdpr_printer.pose import pose_from_matrix, rotation_matrices

# substep counts per bus period that keep 5 ms (the 200 Hz tracker) a whole number of sub-steps at 4 ms
_SUBSTEP_CHOICES = (8, 16, 20, 40, 80, 160)
OMEGA_H_TARGET = 0.1  # ω_max · h: accuracy target (stability limit of the leapfrog is 2)


# --- parameters -------------------------------------------------------------------------------------------

DAMPING_MODELS = ("loss_factor", "stiffness", "none")
LOSS_BAND_HZ = (3.0, 300.0)  # where the loss factor is held constant (platform modes 9–50 Hz, rotor–cable)
LOSS_BRANCHES_PER_DECADE = 2


@dataclass(frozen=True)
class TwinParams:
    """What the twin adds to the machine. None means "machine.cfg's `twin:` section" (`Machine.twin`).

    damping_model: "loss_factor" (rate-independent: a constant loss factor η, ζ = η / 2 at every frequency,
    the usual model of a stranded rope's inter-wire friction; realised as Maxwell branches, see
    `loss_branches`), "stiffness" (the old viscous law β = 2ζ / (2π f_ref), ζ ∝ f) or "none".
    loss_factor: η. damping_ratio at damping_ref_hz: the "stiffness" law. drive_dead_time_s: velocity-loop
    dead time of the drives (first-order Padé on the measured angle and speed; 0: none).
    velocity_loop_period_s: the drives' sampled position/velocity loop (zero-order hold; 0: continuous).
    current_loop_bandwidth_hz: the current loop as a first-order lag (0: Table 3's current PI). substeps per
    bus period (None: from the stiffness and the velocity loop's rate)."""

    damping_model: str | None = None
    loss_factor: float | None = None
    damping_ratio: float = 0.02
    damping_ref_hz: float = 16.0
    drive_dead_time_s: float | None = None
    velocity_loop_period_s: float | None = None
    current_loop_bandwidth_hz: float | None = None
    substeps: int | None = None
    gravity_m_s2: float = GRAVITY_M_S2

    def resolved(self, machine: Machine) -> TwinParams:
        """These parameters with every None filled in from machine.cfg's `twin:` section."""
        opt = machine.twin
        model = self.damping_model or opt.cable_damping
        if model not in DAMPING_MODELS:
            raise ValueError(f"twin damping model must be one of {', '.join(DAMPING_MODELS)}, got {model!r}")
        return replace(self, damping_model=model,
                       loss_factor=opt.cable_loss_factor if self.loss_factor is None else self.loss_factor,
                       drive_dead_time_s=(opt.drive_dead_time_s if self.drive_dead_time_s is None
                                          else self.drive_dead_time_s),
                       velocity_loop_period_s=(opt.velocity_loop_period_s if self.velocity_loop_period_s is None
                                               else self.velocity_loop_period_s),
                       current_loop_bandwidth_hz=(opt.current_loop_bandwidth_hz
                                                  if self.current_loop_bandwidth_hz is None
                                                  else self.current_loop_bandwidth_hz))

    @property
    def beta_s(self) -> float:
        """The viscous coefficient of the "stiffness" law (s); 0 under the other models."""
        if self.damping_model != "stiffness":
            return 0.0
        return 2.0 * self.damping_ratio / (2.0 * math.pi * self.damping_ref_hz)


def loss_branches(eta: float, band_hz=LOSS_BAND_HZ, per_decade: int = LOSS_BRANCHES_PER_DECADE):
    """Maxwell branches (a (B,), tau_s (B,)) whose sum gives a cable of static stiffness k the complex
    stiffness k·(1 + Σ a_j iωτ_j / (1 + iωτ_j)) with loss factor Im/Re ≈ eta over band_hz.

    A constant loss factor at every frequency is not causal; a set of relaxation branches log-spaced over
    the band is (the generalised Maxwell model of viscoelastic solids). The weights come from non-negative
    least squares on Im − η·(Re − 1) = η at 200 log-spaced frequencies of the band; ripple < 4 % of η inside
    it. The static stiffness stays ES / l_0 (eq. 21: the branches relax at rest), the dynamic one rises by
    ≈ (2η/π) ln(f / f_lo), as Kramers–Kronig requires of a constant loss."""
    from scipy.optimize import nnls

    if eta <= 0.0:
        return np.zeros(0), np.zeros(0)
    f_lo, f_hi = band_hz
    n = int(round(math.log10(f_hi / f_lo) * per_decade)) + 1
    tau = 1.0 / (2.0 * math.pi * np.logspace(math.log10(f_lo), math.log10(f_hi), n))
    wt = 2.0 * math.pi * np.logspace(math.log10(f_lo), math.log10(f_hi), 200)[:, None] * tau
    a, _ = nnls(wt / (1 + wt**2) - eta * wt**2 / (1 + wt**2), np.full(len(wt), eta))
    keep = a > 0
    return a[keep], tau[keep]


def loss_factor_at(a, tau_s, f_hz):
    """(loss factor, dynamic / static stiffness) of the branches `loss_branches` returns, at f_hz."""
    wt = 2.0 * math.pi * np.asarray(f_hz, dtype=float)[..., None] * np.asarray(tau_s)
    re = 1.0 + np.sum(a * wt**2 / (1 + wt**2), axis=-1)
    return np.sum(a * wt / (1 + wt**2), axis=-1) / re, re


# --- stacked winch profiles ------------------------------------------------------------------------------

class _Profiles:
    """The 8 piecewise-linear r_e(θ) of `winch.radius_profile` stacked into (8, K) arrays, evaluated at
    once (same values as RadiusProfile.radius_at / wound_length inside the profile)."""

    def __init__(self, profiles):
        k = max(len(p.theta) for p in profiles)
        n = len(profiles)
        self.theta = np.empty((n, k))
        self.radius = np.empty((n, k))
        self.wound = np.empty((n, k))
        for i, p in enumerate(profiles):
            m = len(p.theta)
            extra = np.arange(1, k - m + 1, dtype=float)  # pad past the end at the last radius
            self.theta[i] = np.concatenate([p.theta, p.theta[-1] + extra])
            self.radius[i] = np.concatenate([p.radius, np.full(k - m, p.radius[-1])])
            self.wound[i] = np.concatenate([p.wound, p.wound[-1] + p.radius[-1] * extra])
        self.slope = np.diff(self.radius, axis=1) / np.diff(self.theta, axis=1)
        self._inner = self.theta[:, 1:-1]
        self._rows = np.arange(n)

    def evaluate(self, theta: np.ndarray):
        """(r_e (8,), W (8,)) at angles θ (8,) rad."""
        k = np.count_nonzero(self._inner <= theta[:, None], axis=1)
        rows = self._rows
        t0 = self.theta[rows, k]
        r0 = self.radius[rows, k]
        s = self.slope[rows, k]
        dt = theta - t0
        return r0 + s * dt, self.wound[rows, k] + dt * (r0 + 0.5 * s * dt)


_EYE3 = np.eye(3)


def _rotation_step(w: np.ndarray) -> np.ndarray:
    """exp([w]×) by Rodrigues (w: rotation vector, rad)."""
    wx, wy, wz = float(w[0]), float(w[1]), float(w[2])
    a2 = wx * wx + wy * wy + wz * wz
    k = np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
    if a2 < 1e-16:
        s, c = 1.0, 0.5
    else:
        a = math.sqrt(a2)
        s, c = math.sin(a) / a, (1.0 - math.cos(a)) / a2
    return _EYE3 + s * k + c * (k @ k)


# --- the twin ----------------------------------------------------------------------------------------------

class Twin:
    """The platform on its cables; see the module docstring. All state in SI, robot frame."""

    def __init__(self, machine: Machine, params: TwinParams = TwinParams()):
        self.machine = machine
        params = params.resolved(machine)
        self.params = params
        self.robot = CableRobot(machine)  # the twin's own model: for rest states and the forward model
        r = self.robot
        plat = machine.platform
        self.mass = plat.mass_kg
        self.inertia_b = np.array(plat.inertia_kg_m2, dtype=float)
        self.cog_b = np.array(plat.cog_m, dtype=float)
        if np.count_nonzero(self.inertia_b - np.diag(np.diag(self.inertia_b))):
            raise ValueError("the twin needs the platform inertia in principal axes (a diagonal matrix)")
        self.j_b = np.diag(self.inertia_b).copy()
        self.arm_b_t = (r.anchors - self.cog_b).T.copy()  # (3, 8) anchors relative to the CoG, platform frame
        self.p_t = np.stack([r.px[:, 0], r.py[:, 0], r.pz[:, 0]])  # (3, 8) frame pulley points P_i
        self.rot = np.array(r.rot)  # (8, 3, 3) R_0Pi
        self.r_p = r.r_p[:, 0]
        self.outer_const = r.const_length_m
        self.cut_length = r.cut_length_m
        self.profiles = _Profiles([radius_profile(c.winch) for c in machine.cables])
        # winch-side pulley (eqs. 12–18): c = ±r_e − r_p, d_ME and ψ constant per winch
        self.w_rp = r.winch_r_p
        mx = r.disk_centre[:, 0] - self.w_rp
        self.w_d = np.hypot(mx, r.disk_centre[:, 1])
        self.w_d2 = self.w_d**2
        self.w_psi = np.arctan2(r.disk_centre[:, 1], mx)
        self.w_sign = np.where(np.array(r.configuration) == 1, 1.0, -1.0)
        self.es = machine.material.axial_stiffness_n
        self.beta = params.beta_s
        if params.damping_model == "loss_factor":
            self.branch_a, self.branch_tau = loss_branches(params.loss_factor)
        else:
            self.branch_a, self.branch_tau = np.zeros(0), np.zeros(0)
        self.branch_force = np.zeros((len(self.branch_a), r.n))  # q_j,i: force of branch j of cable i (N)
        self._branch_decay = None  # (B,) e^{-h/τ} and (B,) τ (1 − e^{-h/τ}), for the last step size h
        self._branch_h = None
        self.g = np.array([0.0, 0.0, -params.gravity_m_s2])
        # state
        self.c = np.zeros(3)  # CoG position
        self.v = np.zeros(3)  # CoG velocity
        self.R = np.eye(3)
        self.w_b = np.zeros(3)  # body angular velocity
        self.time_s = 0.0
        self._U = np.empty((6, r.n))
        self._up = np.empty((3, r.n))
        self._twist = np.empty(6)
        self.theta = np.zeros(r.n)
        self.theta_dot = np.zeros(r.n)
        self.damping = True
        self.observers: list = []  # called as obs(twin) after every sub-step (the laser tracker)
        self._reset_stats()
        self._evaluate()

    # -- state -------------------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return self.robot.n

    @property
    def origin(self) -> np.ndarray:
        """Platform frame origin in the robot frame (3,)."""
        return self.c - self.R @ self.cog_b

    @property
    def pose(self) -> np.ndarray:
        """(6,) [x, y, z, a, b, c] of the platform origin."""
        return pose_from_matrix(self.origin, self.R)

    def point(self, p_b) -> np.ndarray:
        """Robot-frame position (3,) of a point given in the platform frame."""
        return self.origin + self.R @ np.asarray(p_b, dtype=float)

    def place(self, pose, velocity=None) -> None:
        """Put the platform at `pose` (6,) with origin velocity and Euler-angle rates `velocity` (6,) or 0."""
        pose = np.asarray(pose, dtype=float)
        self.R = rotation_matrices(pose)[0]
        self.c = pose[:3] + self.R @ self.cog_b
        self.v = np.zeros(3)
        self.w_b = np.zeros(3)
        if velocity is not None:
            from cdpr_printer.pose import angular_velocity

            vel = np.asarray(velocity, dtype=float)
            w = angular_velocity(pose, vel)[0]
            self.w_b = self.R.T @ w
            self.v = vel[:3] + np.cross(w, self.R @ self.cog_b)
        self.branch_force[:] = 0.0  # placed at rest: the loss branches relaxed
        self._evaluate()

    @property
    def state_size(self) -> int:
        """Length of `state_vector`: 12 + n + B·n (B loss branches per cable)."""
        return 12 + self.n + self.branch_force.size

    def state_vector(self, r_ref: np.ndarray) -> np.ndarray:
        """(state_size,) what one sub-step reads of the platform: [CoG (3), rotation vector of R · r_refᵀ (3),
        v (3), body ω (3), tensions (n), loss-branch forces (B·n)] (m, rad, m/s, rad/s, N, N)."""
        return np.concatenate([self.c, rotation_vector(self.R @ r_ref.T), self.v, self.w_b, self.tension_n,
                               self.branch_force.ravel()])

    def set_state(self, x: np.ndarray, r_ref: np.ndarray, theta_rad, theta_dot_rad_s) -> None:
        """Set the state of `state_vector` (x, about the orientation r_ref) and the motors. The tensions are
        taken as given, not recomputed from the lengths: a linearisation perturbs them as states of their
        own (the last sub-step's tensions set the next kick); lengths, radii and the wrench follow."""
        n = self.n
        self.c, self.R = x[0:3].copy(), _rotation_step(x[3:6]) @ r_ref
        self.v, self.w_b = x[6:9].copy(), x[9:12].copy()
        self.theta = np.array(theta_rad, dtype=float)
        self.theta_dot = np.array(theta_dot_rad_s, dtype=float)
        u, length, free, r_e = self.cable_state(self.c, self.R, self.theta)
        self.tension_n, self.radius_m = x[12:12 + n].copy(), r_e
        self.branch_force = x[12 + n:].reshape(self.branch_force.shape).copy()
        self.stretch_m, self.free_length_m = length - free, free
        w = u @ self.tension_n
        self.force, self.torque = w[:3].copy(), w[3:].copy()

    def set_motors(self, theta_rad, theta_dot_rad_s=None) -> None:
        self.theta = np.array(theta_rad, dtype=float)
        self.theta_dot = np.zeros(self.n) if theta_dot_rad_s is None else np.array(theta_dot_rad_s, dtype=float)
        self._evaluate()

    def set_rest(self, pose, tensions_n) -> np.ndarray:
        """Place the platform at rest at `pose` and return (and set) the motor angles (8,) whose free lengths
        give exactly `tensions_n` (8,) there (the twin's own inverse model, eq. 22)."""
        pose = np.asarray(pose, dtype=float)
        inv = self.robot.inverse(pose[None, :], elastic=True, tensions_n=np.asarray(tensions_n, float)[None, :])
        self.place(pose)
        self.set_motors(inv.motor_angle_rad[0])
        self._reset_stats()
        return self.theta.copy()

    def _reset_stats(self) -> None:
        self.slack_events = np.zeros(self.n, dtype=int)
        self.t_min_seen = np.full(self.n, np.inf)
        self.t_max_seen = np.full(self.n, -np.inf)
        self._taut = np.ones(self.n, dtype=bool)

    def reset_stats(self) -> None:
        """Forget the tension extremes and slack counts (e.g. after settling)."""
        self._reset_stats()
        self._taut = self.tension_n > 0
        self.t_min_seen = self.tension_n.copy()
        self.t_max_seen = self.tension_n.copy()

    # -- the model ---------------------------------------------------------------------------------------
    def cable_state(self, c, R, theta):
        """Lengths at CoG c (3,), rotation R (3, 3) and motor angles θ (8,).

        Returns U (6, 8): the wrench matrix about the CoG (u_i over arm_i × u_i, eq. 24; u_i the unit
        vector B_i → A_i), l (8,) stretched length (eq. 19), l_0 (8,) free length, r_e (8,) winding radius.
        """
        arm = R @ self.arm_b_t  # (3, 8) world lever arms from the CoG
        d = arm + (c[:, None] - self.p_t)
        q = np.einsum("ikj,ji->ki", self.rot, d)  # eq. 1, pulley frame
        x, y, z = q[0], q[1], q[2]
        rho = np.hypot(x, y)
        rp = self.r_p
        dist = np.hypot(rho - rp, z)
        beta = np.arccos(z / dist) + np.arcsin(rp / dist)
        sx = rho - rp * (1.0 - np.cos(beta))
        sz = z - rp * np.sin(beta)
        span = np.hypot(sx, sz)
        l_robot = rp * beta + span  # eq. 11
        up = self._up
        f = -sx / (span * rho)
        up[0] = x * f
        up[1] = y * f
        up[2] = -sz / span
        U = self._U
        u = np.einsum("ikj,ki->ji", self.rot, up, out=U[:3])  # back to the robot frame
        ax, ay, az = arm[0], arm[1], arm[2]
        ux, uy, uz = u[0], u[1], u[2]
        U[3] = ay * uz - az * uy
        U[4] = az * ux - ax * uz
        U[5] = ax * uy - ay * ux
        r_e, wound = self.profiles.evaluate(theta)
        cw = self.w_sign * r_e - self.w_rp
        l_winch = np.sqrt(self.w_d2 - cw * cw) + self.w_rp * (self.w_psi + np.arccos(cw / self.w_d))
        length = l_winch + self.outer_const + l_robot
        free = self.cut_length - wound
        return U, length, free, r_e

    def _evaluate(self, v=None, w_b=None, dt_s: float | None = None) -> None:
        """Tensions and the cable wrench at the current state (velocities v, w_b for the damping term);
        with dt_s, the loss branches first advance over that step at the rate these velocities give."""
        v = self.v if v is None else v
        w_b = self.w_b if w_b is None else w_b
        U, length, free, r_e = self.cable_state(self.c, self.R, self.theta)
        k = self.es / free
        stretch = length - free
        t = k * stretch
        branches = self.damping and len(self.branch_a) > 0
        if self.damping and (self.beta > 0.0 or (branches and dt_s is not None)):
            twist = self._twist
            twist[:3] = v
            twist[3:] = self.R @ w_b
            # l̇ − l̇_0: l̇_robot = −u·(v + ω × arm) = −[u; arm × u]·[v; ω], l̇_0 = −r_e θ̇
            rate = r_e * self.theta_dot - twist @ U
            if self.beta > 0.0:
                t += self.beta * k * rate
            if branches and dt_s is not None:
                if self._branch_h != dt_s:
                    e = np.exp(-dt_s / self.branch_tau)
                    self._branch_decay = (e[:, None], (self.branch_a * self.branch_tau * (1.0 - e))[:, None])
                    self._branch_h = dt_s
                e, g = self._branch_decay
                # q̇_j = a_j k (l̇ − l̇_0) − q_j / τ_j, exact over the step for the mid-step rate
                self.branch_force = e * self.branch_force + g * (k * rate)
        if branches:
            t += self.branch_force.sum(axis=0)
        taut = stretch > 0.0
        np.maximum(t, 0.0, out=t)
        t[~taut] = 0.0
        if branches:
            self.branch_force[:, ~taut] = 0.0  # a slack rope's strands carry nothing
        self.slack_events += self._taut & ~taut
        self._taut = taut
        self.tension_n = t
        self.radius_m = r_e
        self.stretch_m = stretch
        self.free_length_m = free
        w = U @ t
        self.force = w[:3]
        self.torque = w[3:]
        np.minimum(self.t_min_seen, t, out=self.t_min_seen)
        np.maximum(self.t_max_seen, t, out=self.t_max_seen)

    @property
    def load_torque_nm(self) -> np.ndarray:
        """(8,) torque each cable puts on its winch, t · r_e (N·m, unwinding)."""
        return self.tension_n * self.radius_m

    def _angular_accel(self, w_b):
        """Euler's equations in the body frame (principal axes: inertia_b is diagonal)."""
        tau = self.torque @ self.R  # Rᵀ τ
        j = self.j_b
        l0, l1, l2 = j[0] * w_b[0], j[1] * w_b[1], j[2] * w_b[2]
        gyro = np.array([w_b[1] * l2 - w_b[2] * l1, w_b[2] * l0 - w_b[0] * l2, w_b[0] * l1 - w_b[1] * l0])
        return (tau - gyro) / j

    def step(self, theta_rad, theta_dot_rad_s, dt_s: float) -> None:
        """Advance dt_s: kick (forces at the old state), drift, set the motors to θ, evaluate, kick."""
        h2 = 0.5 * dt_s
        v = self.v + h2 * (self.force / self.mass + self.g)
        w_b = self.w_b + h2 * self._angular_accel(self.w_b)
        self.c = self.c + dt_s * v
        self.R = self.R @ _rotation_step(dt_s * w_b)
        self.theta = theta_rad
        self.theta_dot = theta_dot_rad_s
        self._evaluate(v, w_b, dt_s)
        self.v = v + h2 * (self.force / self.mass + self.g)
        self.w_b = w_b + h2 * self._angular_accel(w_b)
        self.time_s += dt_s
        for obs in self.observers:
            obs(self)

    def run_free(self, duration_s: float, dt_s: float) -> None:
        """Advance with the motors held where they are."""
        for _ in range(int(round(duration_s / dt_s))):
            self.step(self.theta, self.theta_dot, dt_s)

    # -- energy and modes -----------------------------------------------------------------------------------
    def energy_j(self) -> float:
        """Kinetic + gravity + elastic energy (J) of the platform and cables (motors excluded)."""
        kin = 0.5 * self.mass * float(self.v @ self.v) + 0.5 * float(self.w_b @ self.inertia_b @ self.w_b)
        pot = -self.mass * float(self.g @ self.c)
        s = np.maximum(self.stretch_m, 0.0)
        elastic = 0.5 * float(np.sum(self.es / self.free_length_m * s * s))
        return kin + pot + elastic

    def wrench_at(self, c, R) -> np.ndarray:
        """(6,) static cable + gravity wrench (force, torque about the CoG) at a configuration, motors fixed."""
        U, length, free, _ = self.cable_state(c, R, self.theta)
        w = U @ np.maximum(self.es / free * (length - free), 0.0)
        w[:3] += self.mass * self.g
        return w

    def stiffness(self, eps: float = 1e-7) -> np.ndarray:
        """(6, 6) stiffness −∂wrench/∂(δc, δφ) at the current state, δφ a world rotation vector."""
        k = np.empty((6, 6))
        for j in range(6):
            dc = np.zeros(3)
            dphi = np.zeros(3)
            (dc if j < 3 else dphi)[j % 3] = eps
            wp = self.wrench_at(self.c + dc, _rotation_step(dphi) @ self.R)
            wm = self.wrench_at(self.c - dc, _rotation_step(-dphi) @ self.R)
            k[:, j] = -(wp - wm) / (2 * eps)
        return 0.5 * (k + k.T)

    def modal_frequencies(self) -> np.ndarray:
        """(6,) natural frequencies in Hz of the platform on its cables, motors held, at the current pose."""
        m = np.zeros((6, 6))
        m[:3, :3] = self.mass * np.eye(3)
        m[3:, 3:] = self.R @ self.inertia_b @ self.R.T
        lam = np.linalg.eigvals(np.linalg.solve(m, self.stiffness())).real
        return np.sort(np.sqrt(np.maximum(lam, 0.0))) / (2 * math.pi)

    def highest_rate_rad_s(self, rotor_inertia_kg_m2: float | None = None) -> float:
        """The fastest natural rate (rad/s) the integrator must resolve: the platform modes and, with a rotor
        inertia, each motor on its cable (√(k r_e² / J))."""
        w = 2 * math.pi * float(self.modal_frequencies().max())
        if rotor_inertia_kg_m2:
            k = self.es / self.free_length_m
            w = max(w, float(np.sqrt(k * self.radius_m**2 / rotor_inertia_kg_m2).max()))
        return w


def choose_substeps(twin: Twin, period_s: float, rotor_inertia_kg_m2: float | None = None) -> int:
    """Sub-steps per bus period so that ω_max · h ≤ OMEGA_H_TARGET (or params.substeps if set); with a
    sampled velocity loop, also a divisor or a multiple of its samples per period (`samples_per_period`)."""
    if twin.params.substeps:
        return int(twin.params.substeps)
    need = period_s * twin.highest_rate_rad_s(rotor_inertia_kg_m2) / OMEGA_H_TARGET
    samples = samples_per_period(twin.params, period_s)
    choices = _SUBSTEP_CHOICES
    if samples:  # also the multiples of the samples that keep 5 ms whole (4 ms: multiples of 4), e.g. 32, 64
        choices = sorted(set(choices) | {k * samples for k in range(1, 9) if (k * samples) % 4 == 0})
    for n in choices:
        if n >= need and (not samples or samples % n == 0 or n % samples == 0):
            return n
    n = int(math.ceil(need))
    if not samples:
        return n
    if n >= samples:
        return int(math.ceil(n / samples)) * samples
    return min(d for d in range(n, samples + 1) if samples % d == 0)


def samples_per_period(params: TwinParams, period_s: float) -> int:
    """How many samples of the drives' velocity loop fall in one bus period (0: the loop is continuous)."""
    tv = params.velocity_loop_period_s or 0.0
    if tv <= 0.0:
        return 0
    n = round(period_s / tv)
    if n < 1 or abs(n * tv - period_s) > 1e-6 * period_s:
        raise ValueError(f"velocity loop period {tv * 1e3:g} ms does not divide the bus period {period_s * 1e3:g} ms")
    return int(n)


def rotation_vector(rm: np.ndarray) -> np.ndarray:
    """log of a rotation matrix (3, 3) as a rotation vector (rad); the inverse of `_rotation_step`."""
    skew = 0.5 * np.array([rm[2, 1] - rm[1, 2], rm[0, 2] - rm[2, 0], rm[1, 0] - rm[0, 1]])
    s = float(np.linalg.norm(skew))
    c = 0.5 * (float(np.trace(rm)) - 1.0)
    a = math.atan2(s, c)
    return skew if s < 1e-12 else skew * (a / s)

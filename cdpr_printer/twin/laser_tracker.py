"""A virtual laser tracker (§3.3, §4.1): one point of the platform sampled at 200 Hz, optional noise.

    LaserTracker(point_b (3,), rate_hz=200, noise_m=0.0, seed=0)
        tracker(twin)           observer of `Twin.step`: samples when a sample instant is reached
        .samples() -> (time_s (K,), position_m (K, 3))
The paper's Leica tracker is accurate to 21 µm at 1 m (TRACKER_ACCURACY_M); with noise_m > 0 every
coordinate of every sample gets independent Gaussian noise of that standard deviation (seeded, so runs
repeat bit for bit). Samples are taken at the first twin sub-step at or after each instant k / rate_hz
(exact when the sub-step divides the sampling period, as with 0.25 ms sub-steps and 5 ms samples).
"""

from __future__ import annotations

import numpy as np

TRACKER_ACCURACY_M = 21e-6  # §3.3: accuracy of the laser tracker at 1 m
TRACKER_RATE_HZ = 200.0  # §4.1: acquisition frequency


class LaserTracker:
    """Samples `point_b` (platform frame, m) of a `Twin` in the robot frame."""

    def __init__(self, point_b, rate_hz: float = TRACKER_RATE_HZ, noise_m: float = 0.0, seed: int = 0,
                 start_s: float = 0.0):
        self.point_b = np.asarray(point_b, dtype=float)
        self.period_s = 1.0 / rate_hz
        self.noise_m = float(noise_m)
        self._rng = np.random.default_rng(seed)
        self._k = 0
        self._t0 = float(start_s)
        self._next = self._t0
        self._eps = 1e-9
        self._times: list[float] = []
        self._points: list[np.ndarray] = []

    def __call__(self, twin) -> None:
        if twin.time_s + self._eps < self._next:
            return
        p = twin.point(self.point_b)
        if self.noise_m > 0.0:
            p = p + self._rng.normal(0.0, self.noise_m, 3)
        self._times.append(twin.time_s)
        self._points.append(p)
        self._k += 1
        self._next = self._t0 + self._k * self.period_s

    def restart(self, start_s: float) -> None:
        """Drop the samples so far and sample from `start_s` on."""
        self._times.clear()
        self._points.clear()
        self._k = 0
        self._t0 = float(start_s)
        self._next = self._t0

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        """(time_s (K,), position_m (K, 3)) in twin time and the robot frame."""
        if not self._times:
            return np.zeros(0), np.zeros((0, 3))
        return np.array(self._times), np.array(self._points)

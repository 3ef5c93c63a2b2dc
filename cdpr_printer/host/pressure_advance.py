"""Klipper-style pressure advance on the extruder axis.

    PressureAdvance(k_s, smooth_s, period_s).apply(e_m (N,), e_velocity_m_s (N,), moving (N,) bool) -> (N,) m

E + K·Ė where the nozzle moves and extrudes (Ė > 0), the advance term averaged over a trailing window of
n = round(smooth_s / period_s) samples that carries over from one call to the next (the stream is cut into
chunks); K = 0 returns E unchanged.
"""

from __future__ import annotations

import numpy as np


class PressureAdvance:
    """Klipper-style pressure advance: E + K·Ė where the nozzle moves and extrudes (Ė > 0), the advance term
    averaged over a trailing window."""

    def __init__(self, k_s: float, smooth_s: float, period_s: float):
        self.k_s = k_s
        self.n = max(1, int(round(smooth_s / period_s)))
        self._tail = np.zeros(self.n - 1)

    def apply(self, e_m: np.ndarray, e_velocity_m_s: np.ndarray, moving: np.ndarray) -> np.ndarray:
        """moving (N,) bool: the nozzle moves. As Klipper, only extrusion while the nozzle moves is advanced:
        retracts (Ė < 0, also while moving: a wipe, or a retract an input shaper spread into the travel beside
        it) and extrude-only moves get no advance."""
        if self.k_s == 0.0:
            return e_m
        adv = self.k_s * e_velocity_m_s * (moving & (e_velocity_m_s > 0.0))
        ext = np.concatenate([self._tail, adv])
        c = np.cumsum(np.concatenate([[0.0], ext]))
        smooth = (c[self.n:] - c[:-self.n]) / self.n
        self._tail = ext[len(ext) - (self.n - 1):] if self.n > 1 else self._tail
        return e_m + smooth

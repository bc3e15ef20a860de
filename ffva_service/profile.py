"""Valve lift profiles: the fixed-in-time ramp shape and the segments the controller runs.

An event is seat dwell, opening ramp, lift dwell, closing ramp. The ramps are fixed shapes in the
time domain (docs/control-method.md); only the dwells stretch with engine speed. The ramp is the
7th-order polynomial with zero velocity, acceleration and jerk at both ends, so the plant inverse in
the learning filter sees no kink. Each ramp runs inside a repetitive *segment* that adds flat ends
before and after it: the learned correction lives on the segment and fades out over the flat ends.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

# Peak speed and acceleration of the unit ramp s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7.
RAMP_PEAK_VELOCITY = 35.0 / 16.0  # x lift / ramp time, at tau = 1/2
RAMP_PEAK_ACCELERATION = 7.5132  # x lift / ramp time^2, at tau = 1/2 -+ 1/(2 sqrt 5)

DEFAULT_RAMP_MS = 5.0
DEFAULT_FLAT_PRE_MS = 1.0
DEFAULT_FLAT_POST_MS = 1.0


def unit_ramp(tau):
    """The normalised opening ramp: 0 at tau <= 0, 1 at tau >= 1, smooth (C3) in between."""
    t = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    return t**4 * (35.0 + t * (-84.0 + t * (70.0 - 20.0 * t)))


def ramp_velocity_peak_m_s(lift_mm: float, ramp_ms: float) -> float:
    return RAMP_PEAK_VELOCITY * lift_mm / ramp_ms  # mm/ms = m/s


def ramp_acceleration_peak_m_s2(lift_mm: float, ramp_ms: float) -> float:
    return RAMP_PEAK_ACCELERATION * lift_mm * 1e3 / ramp_ms**2  # mm/ms^2 = 1e3 m/s^2


@lru_cache(maxsize=4096)
def ramp_time_to_reach(fraction: float) -> float:
    """tau at which the unit ramp reaches `fraction` of the lift (bisection; 0 < fraction < 1)."""
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        t = mid
        if t**4 * (35.0 + t * (-84.0 + t * (70.0 - 20.0 * t))) < fraction:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class SegmentTiming:
    """Lengths in ticks of one repetitive segment: flat start, ramp, flat end."""

    pre_ticks: int
    ramp_ticks: int
    post_ticks: int

    @classmethod
    def from_ms(cls, ramp_ms: float, fs_hz: float, flat_pre_ms: float = DEFAULT_FLAT_PRE_MS,
                flat_post_ms: float = DEFAULT_FLAT_POST_MS) -> "SegmentTiming":
        return cls(int(round(flat_pre_ms * 1e-3 * fs_hz)), max(2, int(round(ramp_ms * 1e-3 * fs_hz))),
                   int(round(flat_post_ms * 1e-3 * fs_hz)))

    @property
    def ticks(self) -> int:
        return self.pre_ticks + self.ramp_ticks + self.post_ticks

    def unit_shape(self, opening: bool) -> np.ndarray:
        """The segment's normalised lift at each tick: 0 -> 1 for an opening, 1 -> 0 for a closing."""
        j = np.arange(self.ticks, dtype=float)
        s = unit_ramp((j - self.pre_ticks) / self.ramp_ticks)
        return s if opening else 1.0 - s

    def fade_window(self, fade_fraction: float = 1.0) -> np.ndarray:
        """1 over the ramp, falling smoothly to 0 (raised cosine) over the outer fade_fraction of
        each flat end."""
        if not 0.0 < fade_fraction <= 1.0:
            raise ValueError(f"fade_fraction must lie in (0, 1], got {fade_fraction}")
        w = np.ones(self.ticks)
        n_pre = max(1, int(round(self.pre_ticks * fade_fraction))) if self.pre_ticks else 0
        n_post = max(1, int(round(self.post_ticks * fade_fraction))) if self.post_ticks else 0
        for n, sl in ((n_pre, slice(0, n_pre)), (n_post, slice(self.ticks - n_post, None))):
            if n:
                x = (np.arange(n) + 0.5) / n
                w[sl] = 0.5 - 0.5 * np.cos(math.pi * x) if sl.start == 0 else 0.5 + 0.5 * np.cos(math.pi * x)
        return w


def seat_offset_s(lift_mm: float, seat_level_mm: float, ramp_s: float) -> float:
    """How long after its start a ramp from seat_level_mm (below the seat) to lift_mm crosses the
    seat at 0 mm. The opening ramp starts this much before open_deg and the closing ramp ends this
    much after close_deg, so that the valve leaves and meets its seat at those angles. 0 when the
    seat-dwell level is not below the seat."""
    if seat_level_mm >= 0.0:
        return 0.0
    return ramp_s * ramp_time_to_reach(-seat_level_mm / (lift_mm - seat_level_mm))

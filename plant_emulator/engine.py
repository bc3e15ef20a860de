"""Engine speed schedule and crank kinematics of the emulator (pure, deterministic)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ffva_service.rig import CYCLE_DEG

RPM_MIN, RPM_MAX = 100.0, 10_000.0


@dataclass(frozen=True)
class SpeedSchedule:
    """Mean engine speed as a piecewise-linear function of the engine cycle (cycles count from 1).

    breakpoints: ((cycle, rpm), ...) with strictly increasing cycles; constant before the first
    and after the last. A constant speed is one breakpoint.
    """

    breakpoints: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        points = tuple((float(c), float(r)) for c, r in self.breakpoints)
        if not points:
            raise ValueError("speed schedule needs at least one breakpoint")
        for c, r in points:
            if not (math.isfinite(c) and math.isfinite(r)):
                raise ValueError("speed schedule breakpoints must be finite numbers")
            if not RPM_MIN <= r <= RPM_MAX:
                raise ValueError(f"speed {r} rpm outside {RPM_MIN:g}..{RPM_MAX:g} rpm")
        if any(b[0] <= a[0] for a, b in zip(points, points[1:])):
            raise ValueError("speed schedule cycles must be strictly increasing")
        object.__setattr__(self, "breakpoints", points)

    @classmethod
    def constant(cls, rpm: float) -> "SpeedSchedule":
        return cls(((1.0, rpm),))

    @classmethod
    def step(cls, at_cycle: float, rpm_before: float, rpm_after: float) -> "SpeedSchedule":
        return cls(((at_cycle - 1e-9, rpm_before), (at_cycle, rpm_after)))

    @classmethod
    def ramp(cls, start_cycle: float, end_cycle: float, rpm_start: float, rpm_end: float) -> "SpeedSchedule":
        return cls(((start_cycle, rpm_start), (end_cycle, rpm_end)))

    def rpm_at(self, cycle: float) -> float:
        points = self.breakpoints
        if cycle <= points[0][0]:
            return points[0][1]
        for (c0, r0), (c1, r1) in zip(points, points[1:]):
            if cycle <= c1:
                return r0 + (r1 - r0) * (cycle - c0) / (c1 - c0)
        return points[-1][1]

    def to_dict(self) -> dict:
        return {"breakpoints": [[c, r] for c, r in self.breakpoints]}

    @classmethod
    def from_dict(cls, data: dict) -> "SpeedSchedule":
        if not isinstance(data, dict) or "breakpoints" not in data:
            raise ValueError("speed schedule must be a map with 'breakpoints': [[cycle, rpm], ...]")
        points = data["breakpoints"]
        if not isinstance(points, (list, tuple)) or not all(
            isinstance(p, (list, tuple)) and len(p) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)
            for p in points
        ):
            raise ValueError("speed schedule breakpoints must be [[cycle, rpm], ...] numbers")
        return cls(tuple((p[0], p[1]) for p in points))


@numba.njit(cache=True)
def _rpm_now(angle_deg, cycles, rpms, ripple_frac, ripple_phase_rad):
    cycle = 1.0 + angle_deg / 720.0
    n = cycles.shape[0]
    if cycle <= cycles[0]:
        mean = rpms[0]
    elif cycle >= cycles[n - 1]:
        mean = rpms[n - 1]
    else:
        mean = rpms[n - 1]
        for i in range(n - 1):
            if cycle <= cycles[i + 1]:
                mean = rpms[i] + (rpms[i + 1] - rpms[i]) * (cycle - cycles[i]) / (cycles[i + 1] - cycles[i])
                break
    # Single cylinder: one firing per 720 deg.
    return mean * (1.0 + ripple_frac * math.sin(2.0 * math.pi * angle_deg / 720.0 + ripple_phase_rad))


@numba.njit(cache=True)
def encoder_reading(angle_deg, deg_per_count):
    """The encoder at a cumulative crank angle: (its count since reset, that count's angle within the
    720 deg cycle). The one reading of the encoder: the plant's samples, Crank and compiled loops use it."""
    count = math.floor(angle_deg / deg_per_count + 1e-9)
    return count, (count * deg_per_count) % CYCLE_DEG


@numba.njit(cache=True)
def crank_advance(crank, sched, dt):
    """crank = [angle_deg (cumulative), rpm, ripple_frac, ripple_phase_rad], sched = [[cycles], [rpms]]:
    advance by dt at the speed of the tick's start."""
    crank[0] += 6.0 * crank[1] * dt  # 6 deg/s per rpm
    crank[1] = _rpm_now(crank[0], sched[0], sched[1], crank[2], crank[3])


class Crank:
    """Crank angle integrated tick by tick from the schedule, with a firing-frequency speed ripple.
    The state lives in one array (angle, rpm) so that the plant's numba tick can advance it too."""

    def __init__(self, schedule: SpeedSchedule, ripple_frac: float, ripple_phase_deg: float, counts_per_rev: int,
                 start_deg: float = 0.0):
        self.deg_per_count = 360.0 / counts_per_rev
        # [angle, rpm, ripple, ripple phase] and two spare slots the plant uses for its gas window
        self.state = np.array([float(start_deg), 0.0, float(ripple_frac), math.radians(ripple_phase_deg), 0.0, 0.0])
        self.schedule = schedule
        self.state[1] = _rpm_now(self.state[0], self.sched[0], self.sched[1], self.state[2], self.state[3])

    @property
    def schedule(self) -> SpeedSchedule:
        return self._schedule

    @schedule.setter
    def schedule(self, schedule: SpeedSchedule) -> None:
        self._schedule = schedule
        self.sched = np.array([[c for c, _ in schedule.breakpoints], [r for _, r in schedule.breakpoints]])

    def advance(self, dt: float) -> None:
        crank_advance(self.state, self.sched, dt)

    @property
    def angle_deg(self) -> float:
        return float(self.state[0])

    @property
    def rpm(self) -> float:
        return float(self.state[1])

    @property
    def encoder_count(self) -> int:
        return int(encoder_reading(self.state[0], self.deg_per_count)[0])

    @property
    def measured_deg(self) -> float:
        """Encoder-quantised angle within the 720 deg cycle."""
        return encoder_reading(self.state[0], self.deg_per_count)[1]

    @property
    def cycle_deg(self) -> float:
        return float(self.state[0]) % CYCLE_DEG

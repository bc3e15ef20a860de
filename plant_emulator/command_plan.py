"""The plant side of the command horizon: which servo command each tick applies, in real time.

A command message answering sample s carries the command for tick s (the step from sample s to s+1)
and, optionally, the setpoints predicted for ticks s+1 ... s+n (its horizon, rig.Horizon). CommandPlan
keeps, for every tick not yet applied, the entry of the freshest message (the highest s) that covers it;
at the tick's deadline take(k) returns that entry's command and its age k - s: 0 when the tick's own
command came in time, j > 0 when entry j of an older message's horizon is played (the inner loop closed
on the tick's own LVDT readings, horizon_servo_v), or no command at all (uncovered: the plant holds the
last command, and its watchdog seats the valves after its bound).

Pure and single-threaded: the emulator calls it under its own lock (offer from zenoh's callback, take
from the tick loop). Ages are counted here: on time, from the horizon (with a histogram of ages), and
uncovered; `played` keeps, tick by tick, which message's entry was applied (-1: uncovered), the
record a real-time run is replayed from in-process. A tick that played a prediction older than
late_after_ticks, or nothing, is late: the sample after it carries FAULT_COMMAND_LATE (mark_late).
"""
from __future__ import annotations

import numba
import numpy as np

from ffva_service.rig import FAULT_COMMAND_LATE, N_VALVES, Horizon, PlantSample

AGE_BINS = 64  # ages 0..62 counted one by one, 63 and more in the last bin
# A prediction played this long after the sample it was made from still tracks as lockstep does
# (every tick playing one of that age, at 10 kHz: within 0.0012 mm of lockstep's cycles up to 8 ticks;
# tests/test_prediction.py); an older one, or none, makes the tick late
# (FAULT_COMMAND_LATE in the next sample: the controller learns through a short run of them and not from
# the segments a longer one touches, ControllerConfig.late_run_tolerated_s).
LATE_AFTER_S = 0.85e-3


def late_after_ticks(fs_hz: float) -> int:
    """The oldest prediction (in ticks) a tick may play and still not be late: 8 at 10 kHz, at least 1."""
    return max(1, int(LATE_AFTER_S * fs_hz + 1e-9))


def mark_late(sample: PlantSample, age: int, late_after: int) -> PlantSample:
    """The sample after a tick whose command had this age (-1: none), with FAULT_COMMAND_LATE if late."""
    if 0 <= age <= late_after:
        return sample
    return sample._replace(fault_flags=sample.fault_flags | FAULT_COMMAND_LATE)
_NO_SETPOINTS = np.zeros((0, N_VALVES), dtype=np.float32)
_VOLTS = np.zeros(N_VALVES)


@numba.njit(cache=True)
def _offer(setpoint_ring, gain_ring, limit_ring, tick_ring, source_ring, mask, first, seq, servo_v, setpoints, gain,
           limit_v):
    """CommandPlan.offer's work on its rings, for ticks first ... seq + len(setpoints); how many it took."""
    taken = 0
    for tick in range(first, seq + 1 + setpoints.shape[0]):
        slot = tick & mask
        if tick_ring[slot] == tick and source_ring[slot] >= seq:
            continue  # a message as fresh or fresher covers it
        j = tick - seq
        for v in range(setpoint_ring.shape[1]):
            if j == 0:  # the tick's own command: volts
                setpoint_ring[slot, v] = servo_v[v]
                gain_ring[slot, v] = 0.0
            else:
                setpoint_ring[slot, v] = setpoints[j - 1, v]
                gain_ring[slot, v] = gain[v]
        limit_ring[slot] = limit_v
        tick_ring[slot] = tick
        source_ring[slot] = seq
        taken += 1
    return taken


@numba.njit(cache=True)
def _play(setpoint, gain, limit_v, y0, y1, y2, y3, out):
    """out = the servo command of one entry (horizon_servo_v's rule) on the readings y0 ... y3."""
    for v in range(out.shape[0]):
        if gain[v] > 0.0:
            y = y0 if v == 0 else y1 if v == 1 else y2 if v == 2 else y3
            u = gain[v] * (setpoint[v] - y)
            out[v] = limit_v if u > limit_v else -limit_v if u < -limit_v else u
        else:
            out[v] = setpoint[v]


def horizon_servo_v(setpoints, gain_v_per_mm, limit_v: float, lvdt_mm) -> np.ndarray:
    """The servo command (V, four valves) a tick plays from a horizon entry (rig.Horizon): gain * (setpoint
    - lvdt) clipped to +-limit_v where the gain is positive, the inner loop closed on the reading of the
    tick's own sample; the setpoint itself (volts) where it is 0."""
    out = np.empty(N_VALVES)
    y0, y1, y2, y3 = lvdt_mm
    _play(np.asarray(setpoints, dtype=np.float64), np.asarray(gain_v_per_mm, dtype=np.float64), float(limit_v),
          float(y0), float(y1), float(y2), float(y3), out)
    return out


class CommandPlan:
    """The commands known for the coming ticks, freshest first."""

    def __init__(self, ring_ticks: int = 4096, *, record_ticks: int = 0) -> None:
        """ring_ticks: a power of two above the longest horizon a message may carry; record_ticks: how
        many ticks of `played` to keep (0: none)."""
        if ring_ticks & (ring_ticks - 1) or ring_ticks < 2:
            raise ValueError(f"ring_ticks must be a power of two, got {ring_ticks}")
        self._mask = ring_ticks - 1
        self._setpoint = np.zeros((ring_ticks, N_VALVES))  # volts where the slot's gain is 0, else mm
        self._gain = np.zeros((ring_ticks, N_VALVES))  # V/mm, the inner loop the plant closes
        self._limit_v = np.zeros(ring_ticks)
        self._tick = np.full(ring_ticks, -1, dtype=np.int64)  # the tick a slot's entry is for
        self._source = np.full(ring_ticks, -1, dtype=np.int64)  # the seq of the message it came from
        self.next_tick = 0  # the first tick not yet taken: entries for earlier ticks are discarded
        self.on_time = 0
        self.from_horizon = 0
        self.uncovered = 0
        self.age_counts = np.zeros(AGE_BINS, dtype=np.int64)  # [0]: on time, [j]: horizon entry j
        self.played = np.full(record_ticks, -2, dtype=np.int32)  # per tick: the source seq, -1 uncovered
        self.max_age = 0

    @property
    def ring_ticks(self) -> int:
        return self._mask + 1

    def offer(self, seq: int, servo_v, horizon: Horizon | None = None) -> int:
        """A command message: servo_v for tick seq, the horizon's setpoints (rig.Horizon, or None) for
        ticks seq+1 ... seq+n. Each entry replaces what a message older than seq left for its tick.
        Returns how many ticks it now covers that are still to come (0: it came too late for all of them)."""
        if horizon is None:
            setpoints, gain, limit_v = _NO_SETPOINTS, _VOLTS, 0.0
        else:
            setpoints = horizon.setpoints
            gain, limit_v = np.asarray(horizon.gain_v_per_mm, dtype=np.float64), float(horizon.limit_v)
        if len(setpoints) + 1 > self.ring_ticks // 2:
            raise ValueError(f"a horizon of {len(setpoints)} ticks does not fit a plan of {self.ring_ticks}")
        return _offer(self._setpoint, self._gain, self._limit_v, self._tick, self._source, self._mask,
                      max(seq, self.next_tick), seq, np.asarray(servo_v, dtype=np.float64), setpoints, gain, limit_v)

    def take(self, tick: int, lvdt_mm):
        """The command for `tick` (call once per tick, in order) and its age in ticks: (servo_v, age), or
        (None, -1) when nothing covers it. lvdt_mm: the readings of the tick's own sample, which a
        horizon entry closes the inner loop on (horizon_servo_v)."""
        slot = tick & self._mask
        self.next_tick = tick + 1
        if self._tick[slot] != tick:
            self.uncovered += 1
            self._record(tick, -1)
            return None, -1
        source = int(self._source[slot])
        age = tick - source
        if age == 0:
            self.on_time += 1
            servo_v = self._setpoint[slot].copy()
        else:
            self.from_horizon += 1
            self.max_age = max(self.max_age, age)
            servo_v = horizon_servo_v(self._setpoint[slot], self._gain[slot], self._limit_v[slot], lvdt_mm)
        self.age_counts[min(age, AGE_BINS - 1)] += 1
        self._record(tick, source)
        self._tick[slot] = -1
        return servo_v, age

    def skip(self, tick: int) -> None:
        """A tick whose sample was not published (fault injection): nothing is taken or counted."""
        self.next_tick = tick + 1
        self._record(tick, -2)

    def _record(self, tick: int, source: int) -> None:
        if tick < self.played.size:
            self.played[tick] = source

    def counts(self) -> dict:
        """{on_time, from_horizon, uncovered, age_ticks: {p50, p99, max}} of the ticks taken so far."""
        cum = np.cumsum(self.age_counts)
        total = int(cum[-1])

        def quantile(q: float) -> int:
            return int(np.searchsorted(cum, q * total, side="left")) if total else 0

        return {"on_time": self.on_time, "from_horizon": self.from_horizon, "uncovered": self.uncovered,
                "age_ticks": {"p50": quantile(0.5), "p99": quantile(0.99), "max": self.max_age}}

"""The plant side of the command horizon: which servo command each tick applies, in real time.

A command message answering sample s carries the command for tick s (the step from sample s to s+1)
and, optionally, the commands predicted for ticks s+1 ... s+n (its horizon). CommandPlan keeps, for
every tick not yet applied, the entry of the freshest message (the highest s) that covers it; at the
tick's deadline take(k) returns that entry and its age k - s: 0 when the tick's own command came in
time, j > 0 when entry j of an older message's horizon is played, or no command at all (uncovered:
the plant holds the last command, and its watchdog seats the valves after its bound).

Pure and single-threaded: the emulator calls it under its own lock (offer from zenoh's callback, take
from the tick loop). Ages are counted here: on time, from the horizon (with a histogram of ages), and
uncovered; `played` keeps, tick by tick, which message's entry was applied (-1: uncovered), the
record a real-time run is replayed from in-process. A tick that played a prediction older than
late_after_ticks, or nothing, is late: the sample after it carries FAULT_COMMAND_LATE (mark_late).
"""
from __future__ import annotations

import numba
import numpy as np

from ffva_service.rig import FAULT_COMMAND_LATE, N_VALVES, PlantSample

AGE_BINS = 64  # ages 0..62 counted one by one, 63 and more in the last bin
# A prediction played this long after the sample it was made from still tracks about as lockstep does
# (every tick playing one of that age, at 10 kHz: within 0.005 mm of lockstep's cycles up to 5 ticks,
# 0.036 mm at 8, 0.45 mm at 12; tests/test_prediction.py); an older one, or none, makes the tick late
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
_NO_HORIZON = np.zeros((0, N_VALVES), dtype=np.float32)


@numba.njit(cache=True)
def _offer(servo_ring, tick_ring, source_ring, mask, first, seq, servo_v, horizon_v):
    """CommandPlan.offer's work on its rings, for ticks first ... seq + len(horizon_v); how many it took."""
    taken = 0
    for tick in range(first, seq + 1 + horizon_v.shape[0]):
        slot = tick & mask
        if tick_ring[slot] == tick and source_ring[slot] >= seq:
            continue  # a message as fresh or fresher covers it
        j = tick - seq
        for v in range(servo_ring.shape[1]):
            servo_ring[slot, v] = servo_v[v] if j == 0 else horizon_v[j - 1, v]
        tick_ring[slot] = tick
        source_ring[slot] = seq
        taken += 1
    return taken


class CommandPlan:
    """The commands known for the coming ticks, freshest first."""

    def __init__(self, ring_ticks: int = 4096, *, record_ticks: int = 0) -> None:
        """ring_ticks: a power of two above the longest horizon a message may carry; record_ticks: how
        many ticks of `played` to keep (0: none)."""
        if ring_ticks & (ring_ticks - 1) or ring_ticks < 2:
            raise ValueError(f"ring_ticks must be a power of two, got {ring_ticks}")
        self._mask = ring_ticks - 1
        self._servo_v = np.zeros((ring_ticks, N_VALVES))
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

    def offer(self, seq: int, servo_v, horizon_v=None) -> int:
        """A command message: servo_v for tick seq, horizon_v (n x 4, or None) for ticks seq+1 ... seq+n.
        Each entry replaces what a message older than seq left for its tick. Returns how many ticks it
        now covers that are still to come (0: it came too late for all of them)."""
        horizon_v = _NO_HORIZON if horizon_v is None else horizon_v
        if len(horizon_v) + 1 > self.ring_ticks // 2:
            raise ValueError(f"a horizon of {len(horizon_v)} ticks does not fit a plan of {self.ring_ticks}")
        return _offer(self._servo_v, self._tick, self._source, self._mask, max(seq, self.next_tick), seq,
                      np.asarray(servo_v, dtype=np.float64), horizon_v)

    def take(self, tick: int):
        """The command for `tick` (call once per tick, in order) and its age in ticks: (servo_v, age), or
        (None, -1) when nothing covers it."""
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
        else:
            self.from_horizon += 1
            self.max_age = max(self.max_age, age)
        self.age_counts[min(age, AGE_BINS - 1)] += 1
        self._record(tick, source)
        self._tick[slot] = -1
        return self._servo_v[slot].copy(), age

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

"""Which arriving samples a controller steps: the sample-sequence policy, by seq alone (pure: no
transport, no clock).

The controller service's policy (MAX_GAP_TICKS, RESYNC_TICKS): the successor of the last stepped seq
is stepped; a forward jump of up to MAX_GAP_TICKS is a gap, stepped over the elapsed ticks. Any other
seq is not trusted on its own and the sample is dropped: not newer than the last (a duplicate, an old
or replayed sample) is stale, more than MAX_GAP_TICKS ahead is ahead. So one stray or forged sample
can neither move the last seq nor lock the real source out. RESYNC_TICKS such samples in a row, each
the successor of the one before, are a new source: the source restarted (seq back) or jumped (seq far
ahead); the last of them is stepped and followed from then on. Any sample stepped in between ends
such a run; the first RESYNC_TICKS - 1 samples of a new source are dropped (stale or ahead).

A gap, a restart or a jump raises the sample-gap fault; it is held until one whole engine cycle of
samples has been stepped after the last of them (`after_step`).

`ffva identify` follows every newer seq however far ahead (max_gap_ticks None) and never resyncs
(resync_ticks None): its plan is indexed by seq, so a sample not newer than the last is stale.
"""
from __future__ import annotations

import enum

MAX_GAP_TICKS = 50  # forward jumps up to this many ticks are stepped with the elapsed time
RESYNC_TICKS = 3  # out-of-order samples in a row, each the successor of the one before: a new sample source


class Arrival(enum.Enum):
    """What to do with one arriving sample."""

    NEXT = "next"  # the successor of the last stepped seq (or the first seq): step one tick
    GAP = "gap"  # newer by more than one tick, within the gap limit: step over the elapsed ticks
    RESTART = "restart"  # the last of a run of successors behind the last seq: a new source, step one tick
    JUMP = "jump"  # the last of a run of successors beyond the gap limit: a new source, step one tick
    STALE = "stale"  # not newer than the last stepped seq: drop
    AHEAD = "ahead"  # beyond the gap limit: drop

    @property
    def stepped(self) -> bool:
        return self in _STEPPED


_STEPPED = frozenset({Arrival.NEXT, Arrival.GAP, Arrival.RESTART, Arrival.JUMP})
_COUNTED = {Arrival.GAP: "gaps", Arrival.RESTART: "restarts", Arrival.JUMP: "jumps", Arrival.STALE: "stale",
            Arrival.AHEAD: "ahead"}


class SampleSequence:
    """The policy's state: the last stepped seq, the run of out-of-order successors, the sample-gap
    fault's hold, and counts (stale, ahead, gaps, restarts, jumps; missing: the ticks gaps skipped)."""

    def __init__(self, *, max_gap_ticks: int | None = MAX_GAP_TICKS, resync_ticks: int | None = RESYNC_TICKS) -> None:
        if max_gap_ticks is not None and (type(max_gap_ticks) is not int or max_gap_ticks < 1):
            raise ValueError(f"max_gap_ticks must be a positive integer or None, got {max_gap_ticks!r}")
        if resync_ticks is not None and (type(resync_ticks) is not int or resync_ticks < 1):
            raise ValueError(f"resync_ticks must be a positive integer or None, got {resync_ticks!r}")
        self.max_gap_ticks = max_gap_ticks
        self.resync_ticks = resync_ticks
        self.last_seq: int | None = None  # the last stepped seq
        self.ticks = 1  # the ticks the last stepped sample advanced over (the gap's size for a gap)
        self.counts = {"stale": 0, "ahead": 0, "gaps": 0, "restarts": 0, "jumps": 0, "missing": 0}
        self.gap_active = False  # the sample-gap fault is held
        self.gap_raised = False  # the last arrival raised it (it was not held before)
        self._gap_resume_cycle: int | None = None  # the first cycle stepped after the last gap
        self._run_seq: int | None = None  # the last dropped out-of-order seq, while they come in succession
        self._run_length = 0  # how many in a row

    def arrive(self, seq: int) -> Arrival:
        """The verdict on a sample of this seq; a stepped one becomes the last seq."""
        last = self.last_seq
        self.gap_raised = False
        if last is None or seq - last == 1:
            arrival = Arrival.NEXT
            self.ticks = 1
        else:
            ahead = seq - last
            if 1 < ahead and (self.max_gap_ticks is None or ahead <= self.max_gap_ticks):
                arrival = Arrival.GAP
                self.ticks = ahead
                self.counts["missing"] += ahead - 1
            else:  # not newer, or too far ahead: only a run of successors is a new source
                run_seq = self._run_seq
                self._run_length = self._run_length + 1 if run_seq is not None and seq == run_seq + 1 else 1
                self._run_seq = seq
                if self.resync_ticks is None or self._run_length < self.resync_ticks:
                    arrival = Arrival.STALE if ahead <= 0 else Arrival.AHEAD
                    self.counts[_COUNTED[arrival]] += 1
                    return arrival
                arrival = Arrival.RESTART if ahead <= 0 else Arrival.JUMP
                self.ticks = 1
            self.counts[_COUNTED[arrival]] += 1
            self.gap_raised = not self.gap_active
            self.gap_active = True
            self._gap_resume_cycle = None
        self._run_seq = None
        self.last_seq = seq
        return arrival

    def after_step(self, cycle: int) -> bool:
        """Called with the engine cycle of each stepped sample: True exactly when the sample-gap fault
        ends (a whole cycle stepped after the last gap, restart or jump)."""
        if not self.gap_active:
            return False
        if self._gap_resume_cycle is None:
            self._gap_resume_cycle = cycle
        elif cycle >= self._gap_resume_cycle + 2:
            self.gap_active = False
            return True
        return False

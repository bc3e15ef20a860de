"""Tuning a loop process (the emulator, the controller) for its tick: real-time scheduling, the
garbage collector kept out of the tick.

- SCHED_FIFO at `priority` for the calling thread, set before the zenoh session opens so that zenoh's
  threads inherit it. What must not compete with the tick goes back with `normal_priority()`: the
  controller's service loop once its session is open, so that the RPC worker and the telemetry
  publisher it starts run at normal priority too. A thread started for the tick by someone else
  (zenoh runs Python subscriber callbacks in a thread of its own, started when the subscriber is
  declared) takes the priority with `realtime_thread()` on its first tick. Linux only, and only where allowed (root or CAP_SYS_NICE or an
  RLIMIT_RTPRIO): otherwise one line says so and the process runs at normal priority.
- gc.collect() then gc.freeze(): what exists at start-up is never scanned again, so a collection in
  the tick walks only what was allocated since.
"""
from __future__ import annotations

import gc
import os
import sys
from dataclasses import dataclass

DEFAULT_PRIORITY = 50  # of 1..99: above every normal thread, below the kernel's own real-time threads


@dataclass(frozen=True)
class Tuning:
    """What tune_for_tick achieved: the priority set (None: normal scheduling), and a line for the user
    when it was asked for and not allowed."""

    priority: int | None
    note: str | None

    def describe(self) -> str:
        return f"SCHED_FIFO {self.priority}" if self.priority is not None else "normal scheduling"


def tune_for_tick(priority: int | None = DEFAULT_PRIORITY) -> Tuning:
    """Tune the calling thread and the process for the tick (module docstring); priority None: leave the
    scheduling alone. Never raises for what the OS refuses: the Tuning says what holds."""
    notes = []
    achieved = None
    if priority is not None:
        if not 1 <= priority <= 99:
            raise ValueError(f"real-time priority must lie in 1..99, got {priority}")
        if not hasattr(os, "sched_setscheduler"):
            notes.append(f"real-time scheduling is not available on {sys.platform}")
        else:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
                achieved = priority
            except OSError as exc:
                notes.append(f"SCHED_FIFO {priority} not allowed ({exc.strerror}; needs root or CAP_SYS_NICE)")
    gc.collect()
    gc.freeze()
    return Tuning(achieved, "; ".join(notes) + ": normal priority" if notes else None)


def realtime_thread(priority: int) -> bool:
    """Put the calling thread at SCHED_FIFO `priority` (a thread someone else started for the tick, such
    as the one zenoh runs subscriber callbacks in); whether it held."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError):
        return False
    return True


def normal_priority() -> None:
    """Put the calling thread back to normal scheduling (a thread that must not compete with the tick)."""
    if hasattr(os, "sched_setscheduler"):
        try:
            if os.sched_getscheduler(0) != os.SCHED_OTHER:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass

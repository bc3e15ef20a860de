"""The controller service's telemetry, batched per engine cycle.

The tick never encodes or publishes: it writes one row per tick (time, crank, and per valve desired,
measured, command, mode; then the tick's seq, speed estimate and fault words) into a preallocated
buffer (`tick`). When a cycle ends, its rows and its
summary go through a bounded queue to the telemetry thread, which publishes the summary and the traces
(wire.encode_trace, in parts of at most wire.TRACE_MAX_TICKS ticks) and returns the buffer to the free
list. With no free buffer, that cycle's traces are dropped and counted, its summary still goes; only a
queue full of QUEUE_CYCLES cycles (the thread starved for tens of seconds) drops a summary. The tick
never waits.
"""
from __future__ import annotations

import collections
import logging
import queue
import threading

import numpy as np
import zenoh

from ffva_service import wire
from ffva_service.rig import VALVE_NAMES, PlantSample

log = logging.getLogger(__name__)

# Trace buffers (0.5 s of rows each: 0.9 MB at 10 kHz). The publisher thread runs at normal priority beside the
# SCHED_FIFO tick: with 4, 10 kHz real time dropped 10 cycles' traces in 30 s here (recordings had gaps),
# with 16 none in 45 s.
TELEMETRY_BUFFERS = 16
QUEUE_CYCLES = 256  # summaries queued (with a trace buffer or without): 30 s of cycles at 1000 rpm
TRACE_MAX_CYCLE_S = 0.5  # rows per buffer: a cycle at 240 rpm; longer cycles' traces are cut there
N_ROW = 22  # trace row: time, crank, desired x4, measured x4, command x4, mode x4, seq, rpm, faults, plant faults


class CycleTelemetry:
    """The trace buffers of one controller and the thread publishing them. tick and end_cycle belong
    to the controller's owner; counts (telemetry_dropped, summaries_published) are read by anyone."""

    def __init__(self, fs_hz: float, *, summary_pub, trace_pubs: dict) -> None:
        """summary_pub and trace_pubs[valve] are zenoh publishers (anything with put(bytes))."""
        self.summary_pub = summary_pub
        self.trace_pubs = trace_pubs
        rows = int(fs_hz * TRACE_MAX_CYCLE_S)
        # one buffer filling, the others free or queued
        self.free_buffers = collections.deque(np.zeros((rows, N_ROW)) for _ in range(TELEMETRY_BUFFERS - 1))
        self.buffer = np.zeros((rows, N_ROW))
        self.buffer_cycle = 0
        self.buffer_n = 0
        self.queue: queue.Queue = queue.Queue(maxsize=QUEUE_CYCLES)
        self.counts = {"telemetry_dropped": 0, "summaries_published": 0}
        self.thread = threading.Thread(target=self._publish_loop, name="ffva-telemetry", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def stop(self, timeout_s: float) -> None:
        """Publish what is queued, then end the thread (call end_cycle(None) first for the last rows)."""
        self.queue.put(None)
        self.thread.join(timeout_s)

    # ------------------------------------------------------------------ the owner
    def tick(self, sample: PlantSample, status, command, rpm: float) -> None:
        """One row of the tick stepped from sample (status: the controller's, command: its servo
        voltages, rpm: its speed estimate); a new cycle first hands the finished one over with its summary."""
        cycle = status.cycle
        if cycle != self.buffer_cycle:
            self.end_cycle(status.cycle_summary)
            self.buffer_cycle = cycle
        n = self.buffer_n
        if n < self.buffer.shape[0]:
            row = self.buffer[n]
            row[0] = sample.time_s
            row[1] = sample.crank_deg
            row[2:6] = status.desired_mm
            row[6:10] = sample.lvdt_mm
            row[10:14] = command
            row[14:18] = status.modes
            row[18] = sample.seq
            row[19] = rpm
            row[20] = status.faults
            row[21] = sample.fault_flags
            self.buffer_n = n + 1

    def end_cycle(self, summary: dict | None) -> None:
        """Hand the finished cycle's rows and summary to the telemetry thread (never blocks)."""
        buffer, n, cycle = self.buffer, self.buffer_n, self.buffer_cycle
        self.buffer_n = 0
        if summary is not None and summary["cycle"] != cycle:
            buffer = None  # not the rows of that cycle (cannot happen while cycles only advance)
        if cycle < 1 or n == 0:
            buffer = None
        if buffer is not None:
            if self.free_buffers:
                self.buffer = self.free_buffers.popleft()
            else:
                buffer = None
                self.counts["telemetry_dropped"] += 1
        if summary is None and buffer is None:
            return
        try:
            self.queue.put_nowait((summary, cycle, buffer, n))
        except queue.Full:
            self.counts["telemetry_dropped"] += 1
            if buffer is not None:
                self.free_buffers.append(buffer)

    # ------------------------------------------------------------------ the telemetry thread
    def _publish_loop(self) -> None:
        while True:
            item = self.queue.get()
            if item is None:
                return
            summary, cycle, buffer, n = item
            try:
                if summary is not None:
                    self.summary_pub.put(wire.encode_controller_message(summary))
                    self.counts["summaries_published"] += 1
                if buffer is not None:
                    for v, valve in enumerate(VALVE_NAMES):
                        for offset in range(0, n, wire.TRACE_MAX_TICKS):
                            rows = buffer[offset:min(n, offset + wire.TRACE_MAX_TICKS)]
                            arrays = {"time_s": rows[:, 0], "crank_deg": rows[:, 1], "desired_mm": rows[:, 2 + v],
                                      "measured_mm": rows[:, 6 + v], "command_v": rows[:, 10 + v],
                                      "mode": rows[:, 14 + v], "seq": rows[:, 18], "rpm": rows[:, 19],
                                      "faults": rows[:, 20], "plant_faults": rows[:, 21]}
                            self.trace_pubs[valve].put(wire.encode_trace(cycle, valve, arrays, ticks=n, offset=offset))
            except zenoh.ZError as exc:
                log.warning("telemetry: publish failed: %s", exc)
            finally:
                if buffer is not None:
                    self.free_buffers.append(buffer)

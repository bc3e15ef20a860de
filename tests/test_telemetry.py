"""The per-cycle telemetry without zenoh: rows in on the tick, a summary and traces out on the thread,
and a cycle dropped (counted) rather than a tick waiting when no buffer is free."""
from __future__ import annotations

import time
from collections import namedtuple

import numpy as np

from ffva_service import wire
from ffva_service.rig import VALVE_NAMES, PlantSample
from ffva_service.telemetry import TELEMETRY_BUFFERS, CycleTelemetry

Status = namedtuple("Status", "cycle cycle_summary desired_mm modes faults")


class Publisher:
    def __init__(self) -> None:
        self.payloads: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.payloads.append(payload)


def run_ticks(telemetry: CycleTelemetry, cycles: list[int]) -> None:
    previous = cycles[0]
    for k, cycle in enumerate(cycles):
        sample = PlantSample(k, k * 1e-4, 0.05 * k, k, (1.0, 2.0, 3.0, 4.0), 200.0, 4 if k >= 1200 else 0)
        summary = {"cycle": previous} if cycle != previous else None
        status = Status(cycle, summary, (0.5, 1.5, 2.5, 3.5), (2, 2, 0, 0), (1 << 31) | k)
        telemetry.tick(sample, status, (k, -1.0, 0.0, 1.0), 1000.0 + k)
        previous = cycle


def test_a_finished_cycle_is_published_as_its_summary_and_one_trace_per_valve():
    summary_pub, trace_pubs = Publisher(), {v: Publisher() for v in VALVE_NAMES}
    telemetry = CycleTelemetry(10_000.0, summary_pub=summary_pub, trace_pubs=trace_pubs)
    telemetry.start()
    run_ticks(telemetry, [1] * 1500 + [2])  # 1500 ticks of cycle 1: three trace parts (600 + 600 + 300)
    telemetry.stop(5.0)
    assert [wire.decode_controller_message(p) for p in summary_pub.payloads] == [{"cycle": 1}]
    parts = [wire.decode_trace(p) for p in trace_pubs["intake_rear"].payloads]
    assert [(p["cycle"], p["ticks"], p["offset"], p["n"]) for p in parts] == [(1, 1500, 0, 600), (1, 1500, 600, 600),
                                                                              (1, 1500, 1200, 300)]
    assert np.array_equal(parts[1]["command_v"], np.full(600, -1.0, dtype=np.float32))
    assert parts[0]["measured_mm"][0] == 2.0 and parts[0]["desired_mm"][0] == 1.5 and parts[0]["mode"][0] == 2
    assert np.array_equal(wire.decode_trace(trace_pubs["intake_front"].payloads[1])["command_v"],
                          np.arange(600, 1200, dtype=np.float32))
    # the shared per-tick arrays: the tick's seq, speed estimate and both fault words, exact
    assert np.array_equal(parts[2]["seq"], np.arange(1200, 1500, dtype=np.uint64))
    assert np.array_equal(parts[1]["rpm"], np.arange(1600, 2200, dtype=np.float32))
    assert np.array_equal(parts[1]["faults"], (1 << 31) | np.arange(600, 1200, dtype=np.uint32))
    assert np.array_equal(np.concatenate([p["plant_faults"] for p in parts]), np.where(np.arange(1500) >= 1200, 4, 0))
    assert max(map(len, trace_pubs["exhaust_rear"].payloads)) < wire.MAX_MESSAGE_BYTES
    assert telemetry.counts == {"telemetry_dropped": 0, "summaries_published": 1}


def test_with_no_free_buffer_the_cycle_is_dropped_and_counted_and_the_tick_goes_on():
    summary_pub, trace_pubs = Publisher(), {v: Publisher() for v in VALVE_NAMES}
    telemetry = CycleTelemetry(10_000.0, summary_pub=summary_pub, trace_pubs=trace_pubs)  # thread not started
    cycles = [c for c in range(1, TELEMETRY_BUFFERS + 2) for _ in range(10)]
    run_ticks(telemetry, cycles)  # the queue holds TELEMETRY_BUFFERS - 1 buffers, then only summaries
    assert telemetry.counts["telemetry_dropped"] == 1 and telemetry.buffer_n == 10
    telemetry.start()
    deadline = time.monotonic() + 5.0
    while len(telemetry.free_buffers) < TELEMETRY_BUFFERS - 1 and time.monotonic() < deadline:
        time.sleep(0.01)  # the thread publishes what was queued and frees its buffers
    telemetry.end_cycle(None)  # the last rows, as the service hands them over when it stops
    telemetry.stop(5.0)
    published = [wire.decode_trace(p)["cycle"] for p in trace_pubs["exhaust_rear"].payloads]
    assert published == [*range(1, TELEMETRY_BUFFERS), TELEMETRY_BUFFERS + 1]  # cycle TELEMETRY_BUFFERS's dropped
    assert len(summary_pub.payloads) == TELEMETRY_BUFFERS

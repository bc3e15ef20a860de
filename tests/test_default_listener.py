"""A zenoh peer opened with zenoh's default configuration (QoS on, no low-latency transport), told only
where the stack listens, gets all of the controller's telemetry: the real `ffva controller` and
`ffva emulator --mode lockstep` processes on 127.0.0.1, and the listener in this test process.

Such a peer and the stack's processes (low-latency transport, QoS off) fall back to zenoh's universal
transport without QoS. With the telemetry published under zenoh's default congestion control (drop),
eclipse-zenoh 1.10 stopped delivering every summary, trace and status to that peer after the first
message it dropped there (in 8 of 16 runs of 60 s, after 6-51 s), with no error on either side."""
from __future__ import annotations

import json
import time

import pytest
import zenoh

from conftest import Watcher, assert_running
from ffva_service import wire
from ffva_service.rig import VALVE_NAMES

WINDOW_S = 60.0


def default_peer_config(port_base: int) -> zenoh.Config:
    """zenoh's default configuration with the stack's ports to connect to, no multicast scouting and
    a listener on an ephemeral loopback port (the default listens on every interface)."""
    conf = zenoh.Config()
    ports = [port_base + offset for offset in wire.ROLE_PORT_OFFSETS.values()]
    conf.insert_json5("connect/endpoints", json.dumps([wire.loopback_endpoint(p) for p in ports]))
    conf.insert_json5("listen/endpoints", json.dumps([wire.loopback_endpoint(0)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def incomplete_traces(traces: list[dict], cycles: range) -> list[tuple[int, str]]:
    """The (cycle, valve) of `cycles` whose trace parts do not cover the cycle's ticks exactly once."""
    covered: dict[tuple[int, str], list[tuple[int, int, int]]] = {}
    for t in traces:
        covered.setdefault((t["cycle"], t["valve"]), []).append((t["offset"], t["n"], t["ticks"]))
    missing = []
    for cycle in cycles:
        for valve in VALVE_NAMES:
            parts = sorted(covered.get((cycle, valve), []))
            ends = [0] + [offset + n for offset, n, _ in parts]
            if not parts or [offset for offset, _, _ in parts] != ends[:-1] or ends[-1] != parts[0][2]:
                missing.append((cycle, valve))
    return missing


@pytest.mark.timeout(150)
def test_a_default_peer_gets_every_summary_trace_and_status(port_base, keys, start_controller, start_emulator,
                                                            tmp_path):
    conf = default_peer_config(port_base)
    assert json.loads(conf.get_json("transport/unicast/lowlatency")) is False  # zenoh's default, not the stack's
    assert json.loads(conf.get_json("transport/unicast/qos/enabled")) is True
    with zenoh.open(conf) as session:
        watcher = Watcher(session, keys)
        controller = start_controller(tmp_path / "data")
        watcher.linked()  # before the emulator: no summary goes out before this session has linked up
        emulator = start_emulator("--mode", "lockstep")
        watcher.wait_for(lambda w: w.summaries, 60, "the first summary")
        end = time.monotonic() + WINDOW_S
        while time.monotonic() < end:
            time.sleep(1.0)
            assert_running(controller, emulator)

        # the first status the controller sent after the window: what it had published by then
        def status_after_window(w):
            return next((s for t, s in w.statuses if t >= end), None)

        with watcher.cond:
            watcher.cond.wait_for(lambda: status_after_window(watcher) is not None, timeout=10.0)
            status = status_after_window(watcher)
            got = [s["cycle"] for s in watcher.summaries]
            silent_s = round(end - watcher.statuses[-1][0], 1)
        assert status is not None, (f"no controller status in the 10 s after the {WINDOW_S:.0f} s window, the last "
                                    f"{silent_s} s before its end; {len(got)} summaries, cycles {got[:1]}..{got[-1:]}")
        published = status["counters"]["summaries_published"]
        assert status["counters"]["telemetry_dropped"] == 0, status["counters"]  # the controller itself dropped some
        # 73-160 summaries in 60 s over 17 runs on this 2-core box (lockstep runs as fast as the box allows)
        assert published >= 20, status

        # every summary published by then, in order, none missing or twice; and every trace part of them
        with watcher.cond:
            watcher.cond.wait_for(lambda: len(watcher.summaries) >= published, timeout=10.0)
            cycles = [s["cycle"] for s in watcher.summaries]
        assert len(cycles) >= published, f"{len(cycles)} of {published} summaries, cycles {cycles[:1]}..{cycles[-1:]}"
        assert cycles == list(range(1, len(cycles) + 1)), [(i + 1, c) for i, c in enumerate(cycles) if c != i + 1][:10]
        with watcher.cond:
            watcher.cond.wait_for(lambda: not incomplete_traces(watcher.traces, range(1, published + 1)), timeout=10.0)
            missing = incomplete_traces(watcher.traces, range(1, published + 1))
        assert missing == [], f"{len(missing)} cycle traces incomplete, the first {missing[:8]}"

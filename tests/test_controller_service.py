"""The controller service over real zenoh: `ffva controller` and `ffva emulator` subprocesses on
127.0.0.1, watched and driven from a test session: (b) traces, status and liveliness, (c) the RPC ops,
(d) faults: a killed controller, a restart on its data dir, a killed and restarted emulator. (a),
lockstep giving ffva simulate's figures bit for bit, is tests/test_lockstep_determinism.py.)"""
from __future__ import annotations

import json
import random
import re
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
import zenoh

from conftest import Watcher, assert_running, below, call, learned, rpc, rpc_fuzz_payloads, worst
from ffva_service import wire
from ffva_service.rig import FAULT_COMMAND_TIMEOUT, VALVE_NAMES

EXHAUST = ["exhaust_front", "exhaust_rear"]


def alive(session, keys: wire.Keys) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(keys.controller_alive, timeout=2.0) if r.ok is not None]


def wait_exit(proc, timeout_s: float) -> int:
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        out, err = proc.output()
        raise AssertionError(f"still running after {timeout_s} s\nstdout:\n{out}\nstderr:\n{err}") from None



# ------------------------------------------------------------------------------------ (b) trace, status, liveliness
@pytest.mark.timeout(90)
def test_traces_status_and_liveliness(start_controller, start_emulator, open_session, keys, tmp_path):
    session = open_session("tool")
    watcher = Watcher(session, keys)
    data = tmp_path / "data"
    controller = start_controller(data)  # the default strategy: hcci-recompression
    watcher.linked()
    emulator = start_emulator("--mode", "lockstep")
    watcher.wait_for(lambda w: len(w.summaries) >= 4 and len(w.statuses) >= 3, 60, "summaries and statuses")
    assert_running(controller, emulator)

    # one trace per valve and cycle, in parts of TRACE_MAX_TICKS, one entry per tick of the cycle
    summary = watcher.summaries[2]
    n = summary["ticks"]
    assert 1150 < n < 1250  # 1000 rpm at 10 kHz: two or three parts
    with watcher.cond:
        parts = [t for t in watcher.traces if t["cycle"] == summary["cycle"]]
    traces = {}
    for valve in VALVE_NAMES:
        mine = sorted((t for t in parts if t["valve"] == valve), key=lambda t: t["offset"])
        step = wire.TRACE_MAX_TICKS
        assert [(t["offset"], t["n"], t["ticks"]) for t in mine] == [(lo, min(step, n - lo), n) for lo in range(0, n, step)], valve
        traces[valve] = {name: np.concatenate([t[name] for t in mine]) for name in wire.TRACE_DTYPES}
    for valve, t in traces.items():
        assert all(len(t[name]) == n for name in wire.TRACE_DTYPES)
        assert t["time_s"].dtype == np.float64 and t["desired_mm"].dtype == np.float32 and t["mode"].dtype == np.uint8
        assert np.allclose(np.diff(t["time_s"]), 1e-4, atol=1e-9)  # no tick missing
        # every tick's seq once, and the speed estimate near the emulator's 1000 rpm (seen 996.2-997.8)
        assert np.array_equal(np.diff(t["seq"]), np.ones(n - 1)) and np.all(np.abs(t["rpm"] - 1000.0) < 10.0)
        assert np.all((t["crank_deg"] >= 0) & (t["crank_deg"] < 720))
        assert set(np.unique(t["mode"])) == {0, 1, 2, 3}
        assert np.max(t["desired_mm"]) == pytest.approx(4.0, abs=1e-6)
        assert np.max(t["measured_mm"]) == pytest.approx(summary["valves"][valve]["peak_lift_mm"], abs=1e-5)
        assert np.max(np.abs(t["desired_mm"] - t["measured_mm"])) < summary["valves"][valve]["max_abs_error_mm"] + 1e-5
        assert np.all(np.abs(t["command_v"]) <= 10.0)

    # status about once a second, with timing figures
    with watcher.cond:
        statuses = list(watcher.statuses)
    # as they arrive here: a loaded box delays one now and then, and the next comes right behind it. Over
    # 11 runs beside other test runs (load average 7-11 on 2 cores): median gap 1.001-1.006 s, max 1.005-2.02 s
    gaps = np.diff([t for t, _ in statuses])
    assert 0.9 < np.median(gaps) < 1.1 and gaps.max() < 3.0, gaps
    # a stall of the box (no sample for 20 ms) is reported, but in lockstep it is no gap: no sample_gap state
    assert all(s["state"] != "sample_gap" for _, s in statuses), [s["state"] for _, s in statuses]
    status = next(s for _, s in reversed(statuses) if s["state"] == "running")
    assert status["strategy"] == "hcci-recompression" and status["faults"] == []
    for name in ("tick_latency_us", "compute_us"):
        t = status["timing"][name]
        assert t["n"] > 500 and 0 < t["median"] <= t["p99"] <= t["max"], (name, t)
    assert status["timing"]["compute_us"]["median"] < status["timing"]["tick_latency_us"]["median"]
    assert status["tick_rate_hz"] > 300 and status["counters"]["stale"] == status["counters"]["malformed"] == 0
    assert status["memories"] >= 8

    # liveliness while it runs, gone after SIGTERM (which saves first and exits 0)
    assert alive(session, keys) == [keys.controller_alive]
    controller.send_signal(signal.SIGTERM)
    assert wait_exit(controller, 20) == 0
    assert alive(session, keys) == []
    out, _ = controller.output()
    final = json.loads([line for line in out.splitlines() if line.startswith("summary: ")][-1][len("summary: "):])
    assert final["state"] == "stopped" and final["counters"]["ticks"] > 2000
    assert len(json.loads((data / "memory.json").read_text())["memories"]) == final["memories"] >= 8
    assert json.loads((data / "strategy.json").read_text())["name"] == "hcci-recompression"
    assert sorted(p.name for p in (data / "models").iterdir()) == sorted(f"{v}.json" for v in VALVE_NAMES)


# ------------------------------------------------------------------------------------ (c) RPC
@pytest.mark.timeout(90)
def test_rpc_ops(start_controller, start_emulator, open_session, keys, tmp_path):
    session = open_session("api")
    watcher = Watcher(session, keys)
    controller = start_controller(tmp_path / "data", "--strategy", "hcci-recompression")
    watcher.linked()
    emulator = start_emulator("--mode", "lockstep")
    watcher.wait_for(lambda w: len(w.summaries) >= 2, 60, "the first summaries")

    # a stall of the shared CI box (no sample for STALL_S) sets the sample-gap fault for one engine
    # cycle; the state must be "running" again by itself within a few cycles
    deadline = time.monotonic() + 20
    while True:
        reply = call(session, keys, "get_state")
        assert reply["ok"] and reply["error"] is None
        state = reply["result"]
        if state["state"] == "running" or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert state["cycle"] >= 2 and state["strategy"]["name"] == "hcci-recompression" and state["pending"] == []
    assert set(state["modes"]) == set(VALVE_NAMES) and state["state"] == "running"
    assert {"tick_latency_us", "compute_us"} <= set(state["timing"]) and state["counters"]["ticks"] > 1000
    assert call(session, keys, "get_strategy")["result"]["strategy"]["name"] == "hcci-recompression"

    # a strategy change takes effect at the cycle it returns
    reply = call(session, keys, "set_strategy", strategy="si-eivc")
    assert reply["ok"], reply
    switch = reply["result"]["cycle"]
    watcher.wait_for(lambda w: w.last_cycle() >= switch + 1, 30, "the summaries around the switch")
    by_cycle = {s["cycle"]: s for s in watcher.summaries}
    assert by_cycle[switch - 1]["strategy"] == "hcci-recompression"
    assert by_cycle[switch]["strategy"] == by_cycle[switch + 1]["strategy"] == "si-eivc"

    # an infeasible strategy: invalid, with violations naming valve and limit; the schedule is unchanged
    now = call(session, keys, "get_state")["result"]["cycle"]
    later = call(session, keys, "set_strategy", strategy="hcci-recompression", at_cycle=now + 500)
    assert later["ok"] and later["result"]["cycle"] == now + 500
    pending = call(session, keys, "get_state")["result"]["pending"]
    assert [p["cycle"] for p in pending] == [now + 500]
    bad = {"name": "too-high", "valves": {**{v: [{"open_deg": 480, "close_deg": 670, "lift_mm": 13.0, "ramp_ms": 4.1}]
                                              for v in EXHAUST},
                                           **{v: [{"open_deg": 770, "close_deg": 960, "lift_mm": 4.0, "ramp_ms": 4.1}]
                                              for v in ("intake_front", "intake_rear")}}}
    reply = call(session, keys, "set_strategy", strategy=bad)
    assert not reply["ok"] and reply["error"]["code"] == "invalid"
    violations = reply["error"]["violations"]
    assert {(v["valve"], v["limit"]) for v in violations} >= {("exhaust_front", "lift_range"), ("exhaust_rear", "lift_range")}
    assert all({"valve", "event", "limit", "message", "value", "bound"} <= set(v) for v in violations)
    reply = call(session, keys, "set_strategy", valves={"exhaust_front": [{"open_deg": 480, "close_deg": 490, "lift_mm": 4}]})
    assert reply["error"]["code"] == "invalid" and reply["error"]["violations"][0]["limit"] == "event_fit"
    assert call(session, keys, "get_state")["result"]["pending"] == pending

    # a transient on the exhaust valves, then a second one on one of them: conflict
    now = call(session, keys, "get_state")["result"]["cycle"]
    reply = call(session, keys, "transient", kind="lift", valves=EXHAUST, value=3.0, ramp_cycles=2, at_cycle=now + 50)
    assert reply["ok"], reply
    t = reply["result"]
    assert t["kind"] == "lift" and t["valves"] == EXHAUST and t["cycles"] == [now + 50, now + 51] and t["state"] == "pending"
    reply = call(session, keys, "transient", kind="phase", valves=["exhaust_rear"], value=-5.0, at_cycle=now + 100)
    assert not reply["ok"] and reply["error"]["code"] == "conflict" and "exhaust_rear" in reply["error"]["message"]
    listing = call(session, keys, "list_transients")["result"]
    assert [p["id"] for p in listing["pending"]] == [t["id"]] and listing["past"] == []
    assert [p["cycle"] for p in call(session, keys, "get_state")["result"]["pending"]] == [now + 50, now + 51, now + 500]
    history = call(session, keys, "history", last=3)["result"]["cycles"]
    assert [h["cycle"] for h in history] == list(range(history[0]["cycle"], history[0]["cycle"] + 3))
    assert history[-1]["cycle"] > switch and history[-1]["strategy"] == "si-eivc" and set(history[-1]["valves"]) == set(
        VALVE_NAMES)

    # garbage: only error replies (bad_request), and the controller keeps going
    payloads = rpc_fuzz_payloads(random.Random(7), 300)
    codes = [rpc(session, keys, p)["error"]["code"] for p in payloads]
    assert set(codes) == {"bad_request"}, sorted(set(codes))
    assert_running(controller, emulator)
    state = call(session, keys, "get_state")["result"]
    assert state["counters"]["rpc_errors"] >= 300 + 3
    # The burst may have stalled the lockstep loop past the stall limit (a sample gap on a loaded
    # machine); the service must be back to running by itself within a few cycles.
    deadline = time.monotonic() + 15
    while state["state"] != "running" and time.monotonic() < deadline:
        time.sleep(0.2)
        state = call(session, keys, "get_state")["result"]
    assert state["state"] == "running"
    cycle = watcher.last_cycle()
    watcher.wait_for(lambda w: w.last_cycle() > cycle, 10, "summaries after the garbage")


# ------------------------------------------------------------------------------------ (d) faults
@pytest.mark.timeout(120)
def test_killed_controller_seats_the_valves_and_a_restart_resumes_learned(start_controller, start_emulator,
                                                                          open_session, keys, tmp_path):
    session = open_session("tool")
    watcher = Watcher(session, keys)
    data = tmp_path / "data"
    first = start_controller(data, "--save-period-s", "0.5")
    watcher.linked()
    emulator = start_emulator("--mode", "lockstep", "--seed", "3")
    learned(watcher, 4, 0.05, 60, "a learned cycle")
    time.sleep(1.2)  # a save after it
    assert len(json.loads((data / "memory.json").read_text())["memories"]) >= 8
    watcher.watch_samples()
    watcher.wait_for(lambda w: len(w.samples) > 100, 10, "samples")

    first.kill()  # SIGKILL: no goodbye, no save
    first.wait(10)
    with watcher.cond:
        killed_at = watcher.samples[-1].seq
    flagged = watcher.wait_for(lambda w: next((s for s in w.samples if s.seq > killed_at
                                               and s.fault_flags & FAULT_COMMAND_TIMEOUT), None), 20, "command_timeout")
    watcher.wait_for(lambda w: next((s for s in w.samples if s.seq > flagged.seq and max(s.lvdt_mm) < 0.05), None), 20,
                     "the valves seated")

    def restart(data_dir, climb_ticks: int = 300) -> tuple[dict, dict, dict, subprocess.Popen]:
        """(its first summary, its first full cycle's, the next cycle's, the process, the one after). The
        valves climb from the watchdog's -1 mm back to the seat level under control, which takes a few ms:
        the first full cycle judged is the first that starts at least 30 ms (300 ticks) after the controller
        came up, so that the climb is over (when it ran into an opening, that cycle measured 0.105-0.19 mm);
        climb_ticks sets those 300."""
        with watcher.cond:
            n0 = len(watcher.summaries)
        proc = start_controller(data_dir, "--save-period-s", "0.5")
        watcher.wait_for(lambda w: len(w.summaries) >= n0 + 5, 40, "summaries of the restarted controller")
        with watcher.cond:
            new = watcher.summaries[n0:n0 + 5]
        assert [s["cycle"] for s in new] == [1, 2, 3, 4, 5]  # a new controller counts from 1 again
        full = 1 if new[0]["ticks"] >= climb_ticks else 2
        return new[0], new[full], new[full + 1], proc, new[full + 2]

    first_summary, warm, warm_next, second, warm_after = restart(data)
    assert "plant_command_timeout" in first_summary["faults"]  # it came back to seated valves under the watchdog
    # learned: the memories and the dwells' PI integrators (about 0.08 mm of reference at 4 mm against the
    # spring) come back from the data dir. The first full cycle after the climb measured 0.023-0.036 mm; the
    # next one is at the steady bound, or (once, after a climb into an opening had been learned from) 0.053 mm
    # and the one after it.
    assert worst(warm) < 0.15, (warm, warm_next)
    assert worst(warm_next) < 0.05 or (worst(warm) > 0.05 and worst(warm_next) < 0.1 and worst(warm_after) < 0.05), (
        warm, warm_next, warm_after)
    out, _ = second.output()
    loaded = re.search(r"(\d+) memories and (\d+) integrators loaded", out)
    assert loaded and int(loaded[1]) >= 8 and int(loaded[2]) >= 4 + 4, out  # a seat and a lift integrator per valve

    # the same from an empty data dir: a cold start is far off in its first full cycle
    second.kill()
    second.wait(10)
    time.sleep(0.5)
    _, cold, cold_next, _, _ = restart(tmp_path / "empty", climb_ticks=40)  # its first full cycle, climb or not
    print(f"after a restart: warm {worst(warm):.3f} then {worst(warm_next):.3f} mm, cold {worst(cold):.3f} then"
          f" {worst(cold_next):.3f} mm")
    # Measured over 11 runs beside other test runs (load average 7-11 on 2 cores): warm 0.024-0.095 mm then
    # 0.022-0.037 mm; cold 0.169-0.420 mm then 0.055-0.124 mm. The cold start's first full cycle is far off
    # (bound at 0.7 of its lowest); its second overlaps the warm one too closely to be compared.
    assert worst(cold) > 0.12, (cold, warm)
    assert_running(emulator)


@pytest.mark.timeout(120)
def test_killed_and_restarted_emulator_the_controller_resynchronises(start_controller, start_emulator, open_session,
                                                                     keys, tmp_path):
    session = open_session("tool")
    watcher = Watcher(session, keys)
    controller = start_controller(tmp_path / "data")
    watcher.linked()
    emulator = start_emulator("--mode", "lockstep", "--seed", "4")
    learned(watcher, 4, 0.05, 60, "a learned cycle")

    emulator.kill()
    emulator.wait(10)
    killed_after = watcher.last_cycle()
    with watcher.cond:
        seen = len(watcher.statuses)
    waiting = watcher.wait_for(lambda w: next((s for _, s in w.statuses[seen:] if s["state"] == "waiting_for_samples"),
                                              None), 10, "the controller to notice")
    assert waiting["counters"]["stalls"] >= 1 and "sample_gap" in waiting["faults"]
    reply = call(session, keys, "get_state")  # answered with no samples flowing
    assert reply["ok"] and reply["result"]["state"] == "waiting_for_samples"

    emulator = start_emulator("--mode", "lockstep", "--seed", "5")
    watcher.wait_for(lambda w: len(w.summaries_after(killed_after)) >= 7, 60, "summaries after the restart")
    after = watcher.summaries_after(killed_after)
    assert any("crank_resync" in s["faults"] or "sample_gap" in s["faults"] for s in after[:2])
    assert all(below(s, 0.1) for s in after[4:7]), [(s["cycle"], worst(s), s["faults"]) for s in after]
    assert all(s["faults"] == [] for s in after[4:7]), [(s["cycle"], s["faults"]) for s in after]
    status = watcher.wait_for(lambda w: w.statuses[-1][1] if w.statuses[-1][1]["state"] == "running" else None, 10,
                              "a running status")
    assert status["counters"]["restarts"] == 1
    assert_running(controller, emulator)


@pytest.mark.timeout(90)
def test_a_long_cycle_comes_whole_in_trace_parts(start_controller, start_emulator, open_session, keys, tmp_path):
    """At 500 rpm a cycle is 2400 ticks: four or five parts of at most TRACE_MAX_TICKS per valve, each small
    enough for the transport (a part of 2000 ticks, about 50 kB, was dropped on the way). 500 rpm is below
    the rig's range (forced: the valves stay seated under the underspeed fault); the cycles count as ever."""
    watcher = Watcher(open_session("tool"), keys)
    start_controller(tmp_path / "data")
    watcher.linked()
    start_emulator("--mode", "lockstep", "--rpm", "500", "--allow-speed-outside-range")
    watcher.wait_for(lambda w: len(w.summaries) >= 3, 60, "three cycle summaries")
    summary = watcher.summaries[1]
    n = summary["ticks"]
    assert 2350 < n < 2450, n
    offsets = list(range(0, n, wire.TRACE_MAX_TICKS))
    assert len(offsets) >= 4
    parts = watcher.wait_for(lambda w: [t for t in w.traces if t["cycle"] == summary["cycle"]]
                             if sum(t["cycle"] == summary["cycle"] for t in w.traces) >= 4 * len(offsets) else None, 10,
                             "the parts")
    for valve in VALVE_NAMES:
        mine = sorted((t for t in parts if t["valve"] == valve), key=lambda t: t["offset"])
        assert [t["offset"] for t in mine] == offsets, valve
        assert all(t["ticks"] == n for t in mine) and sum(t["n"] for t in mine) == n
        time_s = np.concatenate([t["time_s"] for t in mine])
        assert np.allclose(np.diff(time_s), 1e-4, atol=1e-9)  # no tick missing or repeated across the parts


# ------------------------------------------------------------------------------------ (e) samples that queued up
@pytest.mark.timeout(90)
def test_samples_queued_behind_a_stall_are_all_stepped_and_the_newest_answered(start_controller, open_session,
                                                                             keys, tmp_path):
    """The test plays a real-time plant. One sample at a time, each is answered with a command of its seq.
    With the controller stopped (SIGSTOP) while 400 samples go out, it steps every one of them when it
    goes on, but answers only the newest that had come by then (the others' ticks were over), each
    command's horizon long (300) exactly when a multiple of 25 lies between it and the one before."""
    from plant_emulator.params import PlantParams
    from plant_emulator.plant import ValveHeadPlant

    session = open_session("emulator")
    commands: list[tuple[int, int]] = []  # (seq, horizon ticks) in arrival order
    got = threading.Condition()

    def on_command(zsample) -> None:
        seq, _, horizon = wire.decode_command_horizon(zsample.payload.to_bytes())
        with got:
            commands.append((seq, 0 if horizon is None else horizon.setpoints.shape[0]))
            got.notify_all()

    session.declare_subscriber(keys.command, on_command)
    plant = ValveHeadPlant(PlantParams.built(), seed=1)
    sample, _ = plant.reset()
    payloads = []
    for _ in range(450):
        payloads.append(wire.encode_sample(sample))
        sample, _ = plant.step(None)
    controller = start_controller(tmp_path / "data")
    pub = session.declare_publisher(keys.sample, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
    deadline = time.monotonic() + 60.0
    while not pub.matching_status.matching:
        assert_running(controller)
        assert time.monotonic() < deadline, "the controller never subscribed to the samples"
        time.sleep(0.05)

    def wait_for(seq: int, timeout_s: float) -> None:
        with got:
            assert got.wait_for(lambda: commands and commands[-1][0] >= seq, timeout_s), (seq, commands[-5:])

    for k in range(50):
        pub.put(payloads[k])
        wait_for(k, 10.0)
    assert [seq for seq, _ in commands] == list(range(50))
    controller.send_signal(signal.SIGSTOP)
    try:
        for k in range(50, 450):
            pub.put(payloads[k])
    finally:
        controller.send_signal(signal.SIGCONT)
    wait_for(449, 20.0)
    time.sleep(0.5)  # nothing more may come
    seqs = [seq for seq, _ in commands]
    assert seqs == sorted(set(seqs)) and seqs[-1] == 449 and set(seqs) <= set(range(450)), seqs
    burst = [seq for seq in seqs if seq >= 50]
    assert len(burst) <= 200, burst  # most of the 400 came while others were stepped
    previous = None
    for seq, horizon in commands:
        long_due = seq % 25 == 0 if previous is None else seq // 25 > previous // 25
        assert horizon == (300 if long_due else 20), (previous, seq, horizon)
        previous = seq
    counters = call(session, keys, "get_state")["result"]["counters"]
    assert counters["samples"] == 450 and counters["unanswered"] == 450 - len(seqs), (counters, len(seqs))
    assert counters["gaps"] == 0 and counters["stale"] == 0 and counters["malformed"] == 0, counters

"""The emulator over real zenoh (a real `ffva emulator` subprocess): lockstep determinism against the
in-process plant, the watchdog, malformed commands, the plant-control queryable."""
from __future__ import annotations

import json
import math
import signal
import threading
import time

import msgpack
import numpy as np
import pytest

from ffva_service import wire
from ffva_service.rig import FAULT_COMMAND_TIMEOUT, FAULT_LVDT_OFFSET, PlantSample
from plant_emulator.command_plan import late_after_ticks, mark_late
from plant_emulator.server import emulator_plant

pytestmark = pytest.mark.timeout(90)

WATCHDOG_TICKS = 50  # 5 ms at 10 kHz


def p_command(sample: PlantSample, target_mm: float, gain_v_per_mm: float = 0.6) -> tuple[float, float, float, float]:
    """A deterministic stand-in controller: proportional on each LVDT, clipped to +-10 V."""
    return tuple(max(-10.0, min(10.0, gain_v_per_mm * (target_mm - x))) for x in sample.lvdt_mm)


def stepping_command(sample: PlantSample) -> tuple[float, float, float, float]:
    """Lift targets that step between 1 and 3 mm every 600 ticks (for 10 kHz)."""
    return p_command(sample, 3.0 if (sample.seq // 600) % 2 else 1.0)


def slow_stepping_command(sample: PlantSample) -> tuple[float, float, float, float]:
    """The same for 200 Hz: lower gain, steps every 60 ticks."""
    return p_command(sample, 3.0 if (sample.seq // 60) % 2 else 1.0, gain_v_per_mm=0.2)


class Controller:
    """A test-side controller: records every sample (raw payload too) and answers while answering."""

    def __init__(self, session, keys: wire.Keys, command_for, *, answering: bool = True):
        self.command_for = command_for
        self.answering = answering
        self.cond = threading.Condition()
        self.payloads: list[bytes] = []
        self.samples: list[PlantSample] = []
        self.answered: set[int] = set()
        self.first_unanswered: int | None = None
        self.first_answered_again: int | None = None
        self.statuses: list[dict] = []
        self.command_pub = session.declare_publisher(keys.command, express=True)
        session.declare_subscriber(keys.sample, self._on_sample)
        session.declare_subscriber(keys.plant_status, self._on_status)

    def _on_sample(self, zsample) -> None:
        payload = zsample.payload.to_bytes()
        sample = wire.decode_sample(payload)
        answering = self.answering  # read once: the test flips it from its own thread
        if answering:
            self.command_pub.put(wire.encode_command(sample.seq, self.command_for(sample)))
        with self.cond:
            self.payloads.append(payload)
            self.samples.append(sample)
            if answering:
                self.answered.add(sample.seq)
                if self.first_unanswered is not None and self.first_answered_again is None:
                    self.first_answered_again = sample.seq
            elif self.first_unanswered is None:
                self.first_unanswered = sample.seq
            self.cond.notify_all()

    def _on_status(self, zsample) -> None:
        with self.cond:
            self.statuses.append(wire.decode_plant_status(zsample.payload.to_bytes()))
            self.cond.notify_all()

    def wait_for(self, predicate, timeout_s: float, what: str):
        """Wait until predicate(self) is truthy (called under the lock); return its value."""
        with self.cond:
            value = self.cond.wait_for(lambda: predicate(self), timeout=timeout_s)
        assert value, f"timed out after {timeout_s} s waiting for {what}"
        return value


def first(samples, condition, after_seq: int = -1) -> PlantSample | None:
    return next((s for s in samples if s.seq > after_seq and condition(s)), None)


def control(session, keys: wire.Keys, payload: bytes) -> dict:
    replies = list(session.get(keys.plant_control, payload=payload, timeout=10.0))
    assert len(replies) == 1, replies
    assert replies[0].ok is not None, replies[0].err
    return wire.decode_control_reply(replies[0].ok.payload.to_bytes())


def summary_of(proc) -> dict:
    out, err = proc.output()
    lines = [line for line in out.splitlines() if line.startswith("summary: ")]
    assert lines, f"no summary line\nstdout:\n{out}\nstderr:\n{err}"
    return json.loads(lines[-1][len("summary: "):])


def wait_exit(proc, timeout_s: float) -> int:
    try:
        return proc.wait(timeout=timeout_s)
    except Exception:
        out, err = proc.output()
        raise AssertionError(f"emulator still running after {timeout_s} s\nstdout:\n{out}\nstderr:\n{err}") from None


def replay(options: dict, ticks: int, command_for, answered) -> list[PlantSample]:
    """The same run in-process: samples 0..ticks-1, command_for(sample k) applied when k was answered, and
    the sample after a tick that was not marked late (these commands carry no horizon), as the plant does."""
    plant = emulator_plant(**options)
    late_after = late_after_ticks(options["rate_hz"])
    sample, _ = plant.reset()
    samples = [sample]
    for k in range(ticks - 1):
        sample, _ = plant.step(command_for(sample) if k in answered else None)
        sample = mark_late(sample, 0 if k in answered else -1, late_after)
        samples.append(sample)
    return samples


def assert_identical(received_payloads, received, expected) -> None:
    assert [s.seq for s in received] == [s.seq for s in expected]
    for payload, got, want in zip(received_payloads, received, expected):
        assert got == want, f"tick {want.seq} differs"
        assert payload == wire.encode_sample(want), f"tick {want.seq} differs in its bits"


# ------------------------------------------------------------------------------------ (a) determinism
def test_lockstep_over_zenoh_is_bit_identical_to_the_in_process_plant(start_emulator, open_session, keys):
    ticks = 3000
    options = {"rate_hz": 10_000.0, "rpm": 1500.0, "seed": 11, "watchdog_ms": 5.0}
    controller = Controller(open_session("controller"), keys, stepping_command)
    proc = start_emulator("--mode", "lockstep", "--ticks", str(ticks), "--seed", "11", "--rpm", "1500")
    assert wait_exit(proc, 60) == 0
    summary = summary_of(proc)
    assert summary["ticks"] == ticks
    assert summary["commands_applied"] == ticks and summary["deadline_misses"] == 0
    assert summary["commands_late"] == summary["commands_stale"] == summary["commands_malformed"] == 0
    rtt = summary["command_rtt_us"]  # the whole run's round trips, sample put to command in
    assert rtt["n"] == ticks and 10.0 < rtt["median"] <= rtt["p99"] <= rtt["max"] < 60e6, rtt
    with controller.cond:
        payloads, received = list(controller.payloads), list(controller.samples)
    expected = replay(options, ticks, stepping_command, answered=range(ticks))
    assert_identical(payloads, received, expected)
    lifts = [max(s.lvdt_mm) for s in received]
    assert max(lifts) > 2.0  # the valves really moved, so the comparison means something


def test_realtime_gives_the_lockstep_trace_with_its_misses_held(start_emulator, open_session, keys):
    # A command must make the round trip within one period; on a shared 2-core box the Python-to-Python
    # zenoh round trip is ~0.3 ms typical with stalls of several ms now and then. So: a slow rate, and
    # the misses the run had (listed in its summary) replayed as held commands. Every other tick must
    # have its command applied, and the whole trace must equal the in-process plant's, bit for bit.
    ticks, rate_hz = 300, 200.0
    options = {"rate_hz": rate_hz, "rpm": 1000.0, "seed": 5, "watchdog_ms": 5.0}
    controller = Controller(open_session("controller"), keys, slow_stepping_command)
    proc = start_emulator("--mode", "realtime", "--rate-hz", str(rate_hz), "--ticks", str(ticks), "--seed", "5")
    assert wait_exit(proc, 60) == 0
    summary = summary_of(proc)
    assert summary["mode"] == "realtime" and summary["ticks"] == ticks
    missed = summary["missed_seqs"]
    print(f"realtime at {rate_hz:g} Hz: {len(missed)} of {ticks} ticks missed")
    # a comparison worth making: most ticks answered in time. Measured over 10 runs beside two CPU hogs and a
    # full test run: 5-68 of 300 missed (a quiet fresh clone once 37, in a 190 ms stall); the bound is half
    assert len(missed) == summary["deadline_misses"] <= ticks // 2, summary
    assert summary["commands_applied"] == ticks - len(missed)
    with controller.cond:
        payloads, received = list(controller.payloads), list(controller.samples)
    expected = replay(options, ticks, slow_stepping_command, answered=set(range(ticks)) - set(missed))
    assert_identical(payloads, received, expected)
    lifts = [max(s.lvdt_mm) for s in received]
    assert max(lifts) > 2.0  # the valves moved under the commands


# ------------------------------------------------------------------------------------ (b) watchdog
def test_watchdog_seats_the_valves_without_commands_and_recovers(start_emulator, open_session, keys):
    session = open_session("controller")
    controller = Controller(session, keys, lambda s: p_command(s, 3.0))
    proc = start_emulator("--mode", "lockstep", "--watchdog-ms", "5", "--seed", "2")

    controller.wait_for(lambda c: len(c.samples) > 1500 and min(c.samples[-1].lvdt_mm) > 2.0, 30,
                        "the valves to open under control")
    assert not controller.samples[-1].fault_flags & FAULT_COMMAND_TIMEOUT
    controller.answering = False
    stop_seq = controller.wait_for(lambda c: c.first_unanswered, 10, "an unanswered sample")

    flagged = controller.wait_for(
        lambda c: first(c.samples, lambda s: s.fault_flags & FAULT_COMMAND_TIMEOUT, stop_seq), 10,
        "the command timeout flag")
    assert WATCHDOG_TICKS - 5 <= flagged.seq - stop_seq <= WATCHDOG_TICKS + 5
    seated = controller.wait_for(
        lambda c: first(c.samples, lambda s: max(s.lvdt_mm) < 0.05, flagged.seq), 20, "the valves to seat")
    assert seated.seq - flagged.seq < 2000  # 0.2 s of plant time
    with controller.cond:
        assert all(s.fault_flags & FAULT_COMMAND_TIMEOUT for s in controller.samples if s.seq >= flagged.seq)
    reply = control(session, keys, wire.encode_control_request("get"))
    state = reply["result"]
    assert reply["ok"] and state["watchdog_active"] and state["faults"] == ["command_timeout"]
    assert max(state["true_position_mm"]) < 0.05

    controller.command_for = lambda s: p_command(s, 2.0)
    controller.answering = True
    again = controller.wait_for(lambda c: c.first_answered_again, 10, "an answered sample")
    cleared = controller.wait_for(
        lambda c: first(c.samples, lambda s: not s.fault_flags & FAULT_COMMAND_TIMEOUT, again), 10,
        "the command timeout flag to clear")
    assert cleared.seq - again <= 20
    controller.wait_for(lambda c: min(c.samples[-1].lvdt_mm) > 1.5, 20, "the valves to open again")

    proc.send_signal(signal.SIGTERM)
    assert wait_exit(proc, 20) == 0
    summary = summary_of(proc)
    assert summary["watchdog_trips"] >= 1 and not summary["watchdog_active"]
    assert summary["deadline_misses"] > 0 and summary["commands_malformed"] == 0


# ------------------------------------------------------------------------------------ (c) malformed commands
def test_malformed_commands_are_counted_and_the_emulator_keeps_publishing(start_emulator, open_session, keys):
    session = open_session("tool")
    controller = Controller(session, keys, lambda s: p_command(s, 0.0), answering=False)
    proc = start_emulator("--mode", "realtime", "--rate-hz", "2000")
    controller.wait_for(lambda c: len(c.samples) > 100, 30, "samples")

    def packb(message):
        return msgpack.packb(message, use_bin_type=True)

    bad = [
        b"", b"\x00\xffgarbage", bytes(range(256)), b"\xc1" * 3,
        packb({"v": 2, "seq": 1, "servo_v": [0.0] * 4}),  # wrong version
        packb({"v": 1, "seq": 1, "servo_v": [0.0] * 3}),  # wrong length
        packb({"v": 1, "seq": 1, "servo_v": [math.nan, 0.0, 0.0, 0.0]}),
        packb({"v": 1, "seq": -1, "servo_v": [0.0] * 4}),
        packb([1, 1, [0.0] * 4]),
    ]
    for payload in bad:
        session.put(keys.command, payload)
    session.put(keys.command, wire.encode_command(10**9, (0.0,) * 4))  # valid, but no such tick: stale
    status = controller.wait_for(
        lambda c: next((s for s in reversed(c.statuses) if s["commands_malformed"] >= len(bad)), None), 10,
        "a status counting the malformed commands")
    assert status["commands_malformed"] == len(bad)
    assert status["commands_stale"] == 1 and status["commands_applied"] == 0
    assert status["mode"] == "realtime" and status["running"] and status["fs_hz"] == 2000.0
    seen = controller.samples[-1].seq
    controller.wait_for(lambda c: c.samples[-1].seq > seen + 200, 10, "samples after the malformed commands")
    reply = control(session, keys, wire.encode_control_request("get"))
    assert reply["result"]["commands_malformed"] == len(bad)
    assert proc.poll() is None


# ------------------------------------------------------------------------------------ (d) plant control
def test_plant_control_rejects_bad_requests_and_applies_good_ones(start_emulator, open_session, keys):
    session = open_session("api")
    controller = Controller(session, keys, lambda s: p_command(s, 0.0), answering=False)
    proc = start_emulator("--mode", "lockstep")
    controller.wait_for(lambda c: len(c.samples) > 10, 30, "samples")

    def request(op, **fields):
        return control(session, keys, wire.encode_control_request(op, **fields))

    reply = request("get")
    assert reply["ok"] and reply["error"] is None
    defaults = reply["result"]["fault_settings"]
    assert defaults == {"drop_sample_frac": 0.0, "drop_command_frac": 0.0, "lvdt_stuck": [False] * 4,
                        "lvdt_offset_mm": [0.0] * 4, "supply_sag_bar": 0.0}
    assert reply["result"]["speed"] == {"breakpoints": [[1.0, 1000.0]]}

    for fields, error in [
        ({"lvdt_offset_mm": [0.5, 0.0, 0.0]}, "lvdt_offset_mm must be 4 numbers"),
        ({"supply_sag_bar": 10.0, "lvdt_offset_mm": [1.0, 2.0]}, "lvdt_offset_mm"),  # one bad: nothing applied
        ({"supply_sag_bar": -5.0}, "supply_sag_bar must be a number in"),
        ({"drop_sample_frac": 2}, "drop_sample_frac must be a number in"),
        ({"lvdt_stuck": [1, 0, 0, 0]}, "lvdt_stuck must be 4 booleans"),
        ({"lvdt_melted": True}, "unknown fault setting"),
    ]:
        reply = request("set_faults", faults=fields)
        assert not reply["ok"] and reply["result"] is None, (fields, reply)
        assert reply["error"]["code"] == "invalid" and error in reply["error"]["message"], (fields, reply["error"])
        assert request("get")["result"]["fault_settings"] == defaults
    for payload, error in [
        (b"\x00garbage", "plant control: "),
        (msgpack.packb({"v": 1, "op": "explode"}), "plant control: op must be one of"),
        (msgpack.packb({"v": 7, "op": "get"}), "plant control: schema version must be 1"),
    ]:
        reply = control(session, keys, payload)
        assert not reply["ok"] and reply["error"]["code"] == "bad_request", reply
        assert reply["error"]["message"].startswith(error), reply["error"]
    assert request("get")["result"]["fault_settings"] == defaults
    latest = controller.samples[-1].seq
    controller.wait_for(lambda c: c.samples[-1].seq > latest + 100, 10, "more samples")
    with controller.cond:
        assert not any(s.fault_flags & FAULT_LVDT_OFFSET for s in controller.samples)

    reply = request("set_faults", faults={"lvdt_offset_mm": [0.5, 0.0, 0.0, 0.0]})
    assert reply["ok"] and reply["error"] is None
    assert reply["result"]["fault_settings"] == {**defaults, "lvdt_offset_mm": [0.5, 0.0, 0.0, 0.0]}
    flagged = controller.wait_for(lambda c: first(c.samples, lambda s: s.fault_flags & FAULT_LVDT_OFFSET), 10,
                                  "the LVDT offset flag in the samples")
    before = controller.samples[controller.samples.index(flagged) - 1]
    assert before.seq == flagged.seq - 1
    assert flagged.lvdt_mm[0] - before.lvdt_mm[0] == pytest.approx(0.5, abs=0.05)  # the valve is seated
    assert flagged.lvdt_mm[1:] == pytest.approx(before.lvdt_mm[1:], abs=0.05)
    assert "lvdt_offset" in request("get")["result"]["faults"]

    reply = request("set_faults", faults={"drop_sample_frac": 0.5})
    assert reply["ok"]
    dropping_from = controller.samples[-1].seq
    controller.wait_for(lambda c: c.samples[-1].seq > dropping_from + 400, 10, "samples while dropping")
    assert request("set_faults", faults={"drop_sample_frac": 0.0})["ok"]
    with controller.cond:
        seqs = [s.seq for s in controller.samples if s.seq > dropping_from + 10][:300]
    assert 0.3 < 1 - len(seqs) / (seqs[-1] - seqs[0] + 1) < 0.7  # about half the ticks went unpublished
    state = request("get")["result"]
    assert state["samples_dropped"] > 100
    assert state["samples_published"] + state["samples_dropped"] == state["ticks"]

    reply = request("set_speed", speed={"breakpoints": [[1, 50_000]]})
    assert not reply["ok"] and reply["error"]["code"] == "invalid" and "rpm" in reply["error"]["message"]
    assert request("get")["result"]["speed"] == {"breakpoints": [[1.0, 1000.0]]}
    reply = request("set_speed", speed={"breakpoints": [[1, 1000], [20, 2000]]})
    assert reply["ok"] and reply["result"]["speed"] == {"breakpoints": [[1.0, 1000.0], [20.0, 2000.0]]}

    proc.send_signal(signal.SIGINT)
    assert wait_exit(proc, 20) == 0
    assert summary_of(proc)["speed"] == {"breakpoints": [[1.0, 1000.0], [20.0, 2000.0]]}


def test_a_control_request_the_emulator_fails_on_is_answered_internal_and_the_loop_runs_on(port_base, open_session,
                                                                                          keys):
    """A defect in a request's handling (here set_faults raising RuntimeError) once stopped the lockstep
    loop: it is answered with code internal, logged, and the plant keeps stepping and answering."""
    from plant_emulator import server

    plant = emulator_plant(seed=3)

    def broken(**faults):
        raise RuntimeError("broken on purpose")

    controller = Controller(open_session("controller"), keys, stepping_command)
    session = open_session("tool")
    stop_event = threading.Event()
    result = {}
    thread = threading.Thread(target=lambda: result.update(summary=server.main(
        wire.zenoh_config("emulator", port_base=port_base), plant, keys=keys, mode="lockstep", stop_event=stop_event)))
    thread.start()
    try:
        controller.wait_for(lambda c: len(c.samples) > 200, 30, "samples")
        plant.set_faults = broken  # now that the plant runs (its reset sets the faults too)
        reply = control(session, keys, wire.encode_control_request("set_faults", faults={"supply_sag_bar": 10.0}))
        assert not reply["ok"] and reply["error"]["code"] == "internal", reply
        assert reply["error"]["message"] == "the emulator failed on this request: RuntimeError: broken on purpose"
        with controller.cond:
            seen = len(controller.samples)
        controller.wait_for(lambda c: len(c.samples) > seen + 200, 30, "samples after the failed request")
        assert control(session, keys, wire.encode_control_request("get"))["ok"]
    finally:
        stop_event.set()
        thread.join(20)
    assert not thread.is_alive() and result["summary"]["ticks"] > 400


# ------------------------------------------------------------------------------------ server.main itself
def test_server_main_runs_in_a_thread_and_stops_on_its_event(port_base, open_session, keys):
    from plant_emulator import server

    with pytest.raises(ValueError, match="mode must be one of lockstep, realtime"):
        server.main(wire.zenoh_config("emulator", port_base=port_base), None, keys=keys, mode="fast")
    controller = Controller(open_session("controller"), keys, stepping_command)
    stop_event = threading.Event()
    statuses = []
    result = {}

    def run():
        result["summary"] = server.main(wire.zenoh_config("emulator", port_base=port_base),
                                        emulator_plant(seed=3), keys=keys, mode="lockstep",
                                        status_period_s=0.05, stop_event=stop_event, on_status=statuses.append)

    thread = threading.Thread(target=run)
    thread.start()
    try:
        controller.wait_for(lambda c: len(c.samples) > 500, 30, "samples")
    finally:
        stop_event.set()
        thread.join(20)
    assert not thread.is_alive()
    summary = result["summary"]
    assert not summary["running"] and summary["mode"] == "lockstep" and summary["ticks"] >= 500
    assert summary["commands_applied"] == summary["ticks"]  # the controller answered every sample
    assert summary["missed_seqs"] == []  # the final summary only: not a status field, nor is the tuning
    del summary["missed_seqs"]
    assert summary.pop("tuning") == "normal scheduling"  # main() leaves the thread alone unless asked
    assert summary["tick_rate_hz"] > 0 and len(statuses) >= 2 and statuses[-1] == summary


# ------------------------------------------------------------------------------------ message size
def test_the_largest_message_the_stack_sends_crosses_its_transport(open_session):
    """The low-latency transport does not fragment: a message over its batch is dropped silently. Every
    message the stack sends stays under wire.MAX_MESSAGE_BYTES, which crosses; a full trace part is
    under it with room to spare."""
    received = []
    listener, talker = open_session("controller"), open_session("emulator")
    listener.declare_subscriber("test/size", lambda s: received.append(len(s.payload.to_bytes())))
    pub = talker.declare_publisher("test/size")
    deadline = time.monotonic() + 10
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    for size in (1000, wire.MAX_MESSAGE_BYTES):
        pub.put(b"x" * size)
    deadline = time.monotonic() + 5
    while len(received) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert received == [1000, wire.MAX_MESSAGE_BYTES], received
    ticks = wire.TRACE_MAX_TICKS
    part = wire.encode_trace(1, "intake_front", {name: np.zeros(ticks) for name in wire.TRACE_DTYPES}, ticks=2 * ticks)
    assert len(part) < wire.MAX_MESSAGE_BYTES * 0.6, len(part)

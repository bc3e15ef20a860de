"""Lockstep is deterministic under any load: real `ffva emulator --mode lockstep` and `ffva controller`
processes on 127.0.0.1 give `ffva simulate`'s cycle figures bit for bit, with no deadline miss, no
watchdog trip and no lost controller, on a quiet loop and while (a) the controller is stopped with SIGSTOP for 50, 200 and
800 ms at several points of its cycles, and (b) the machine is loaded by CPU hogs and a headless
browser opening the dashboard again and again. A controller gone for longer than the timeout still
seats the valves (tests/test_fault_matrix.py and the last test here)."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from conftest import Watcher, assert_running, below, worst
from ffva_service import wire
from ffva_service.rig import VALVE_NAMES
from ffva_service.tools.simulate import load_scenario, run
from test_api import start_api
from test_dashboard import start_chromium

FIGURES = ("max_abs_error_mm", "rms_error_mm", "peak_lift_mm", "open_error_deg", "close_error_deg", "seat_velocity_m_s")
CYCLES = 10  # compared with the steady scenario's first ten cycles
TICKS_PER_CYCLE = 1200  # 720 deg at 1000 rpm and 10 kHz
# (cycle, crank deg, stop ms): every length at least twice, at the start, on ramps, on dwells, near the end
STOPS = ((2, 15, 50), (2, 400, 200), (3, 250, 800), (4, 100, 50), (4, 560, 200), (5, 690, 800),
         (6, 330, 200), (7, 40, 800), (8, 470, 50))


@pytest.fixture(scope="module")
def steady_reference():
    """ffva simulate's steady scenario, seed 1: what the networked loop must reproduce."""
    return run(load_scenario("steady"), seed=1)["cycles"]


def assert_bit_identical(got: list[dict], reference: list[dict], n: int) -> None:
    assert [s["cycle"] for s in got[:n]] == [r["cycle"] for r in reference[:n]] == list(range(1, n + 1))
    for mine, ref in zip(got[:n], reference[:n]):
        assert mine["strategy"] == ref["strategy"] and mine["faults"] == ref["faults"] == [], (mine["cycle"], mine["faults"])
        assert mine["rpm_mean"] == ref["rpm_mean"], mine["cycle"]
        for valve in VALVE_NAMES:
            for f in FIGURES:
                assert mine["valves"][valve][f] == ref["valves"][valve][f], (mine["cycle"], valve, f)
    assert worst(got[n - 1]) < 0.05  # the learned figures, not idle ones


def stop_emulator(emulator) -> dict:
    """SIGTERM the emulator; its final summary (printed on stdout)."""
    emulator.send_signal(signal.SIGTERM)
    assert emulator.wait(timeout=20) == 0
    out, _ = emulator.output()
    return json.loads([line for line in out.splitlines() if line.startswith("summary: ")][-1][len("summary: "):])


def assert_nothing_missed(summary: dict, cycles: int = CYCLES) -> None:
    assert summary["mode"] == "lockstep"
    assert summary["deadline_misses"] == 0 and summary["missed_seqs"] == [], summary["missed_seqs"][:20]
    assert summary["watchdog_trips"] == 0
    assert summary["controller_lost"] == {"count": 0, "reason": None, "active": False}
    assert summary["commands_applied"] == summary["samples_published"] == summary["ticks"] >= cycles * TICKS_PER_CYCLE


def start_lockstep_pair(watcher: Watcher, start_controller, start_emulator, tmp_path):
    """The controller (hcci-recompression) and, once its status reaches the watcher, the lockstep
    emulator at 1000 rpm, seed 1: the steady scenario's loop. Its controller timeout is 3 s, not the 1 s
    default: with 1 s, a controller stopped for 800 ms that took over 200 ms more to answer once resumed
    was taken as gone (plant_command_late in the next cycle, once in a quiet run)."""
    controller = start_controller(tmp_path / "data", "--strategy", "hcci-recompression")
    watcher.linked()
    return controller, start_emulator("--mode", "lockstep", "--rpm", "1000", "--seed", "1",
                                      "--controller-timeout-ms", "3000")


@pytest.mark.timeout(90)
def test_lockstep_cycle_figures_are_bit_identical_to_simulate(start_controller, start_emulator, open_session, keys,
                                                               tmp_path, steady_reference):
    watcher = Watcher(open_session("tool"), keys)
    controller, emulator = start_lockstep_pair(watcher, start_controller, start_emulator, tmp_path)
    try:
        watcher.wait_for(lambda w: len(w.summaries) >= 6, 60, "six cycle summaries")
    finally:
        assert_running(controller, emulator)
    assert_bit_identical(watcher.summaries, steady_reference, 6)
    assert_nothing_missed(stop_emulator(emulator), cycles=6)


@pytest.mark.timeout(180)
def test_a_controller_stopped_for_50_to_800_ms_changes_nothing(start_controller, start_emulator, open_session, keys,
                                                               tmp_path, steady_reference):
    watcher = Watcher(open_session("tool"), keys)
    controller, emulator = start_lockstep_pair(watcher, start_controller, start_emulator, tmp_path)
    # the samples are watched only once the loop runs: a subscriber before the controller's would start it
    watcher.wait_for(lambda w: len(w.summaries) >= 1, 60, "the first cycle summary")
    watcher.watch_samples()
    stopped = []
    for cycle, crank_deg, stop_ms in STOPS:
        target = (cycle - 1) * TICKS_PER_CYCLE + round(crank_deg / 720 * TICKS_PER_CYCLE)
        watcher.wait_for(lambda w: w.samples and w.samples[-1].seq >= target, 60, f"sample {target}")
        os.kill(controller.pid, signal.SIGSTOP)
        try:
            with watcher.cond:
                at_seq = watcher.samples[-1].seq
            time.sleep(stop_ms / 1000)
        finally:
            os.kill(controller.pid, signal.SIGCONT)
        stopped.append((at_seq, stop_ms))
    watcher.wait_for(lambda w: len(w.summaries) >= CYCLES, 60, f"{CYCLES} cycle summaries")
    assert_running(controller, emulator)
    print("stopped at (seq, ms):", stopped)
    assert stopped[-1][0] < CYCLES * TICKS_PER_CYCLE  # every stop fell inside the compared cycles
    assert_bit_identical(watcher.summaries, steady_reference, CYCLES)
    summary = stop_emulator(emulator)
    assert_nothing_missed(summary)
    assert summary["command_rtt_us"]["max"] > 0.7e6  # the plant did wait out the longest stop (800 ms)


def _hog() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


@pytest.mark.timeout(240)
def test_cpu_hogs_and_a_browser_opening_the_dashboard_change_nothing(start_controller, start_emulator, open_session,
                                                                     keys, port_base, rig, tmp_path, steady_reference):
    watcher = Watcher(open_session("tool"), keys)
    controller = start_controller(tmp_path / "data", "--strategy", "hcci-recompression")
    watcher.linked()
    api, base = start_api(tmp_path, port_base, rig)
    hogs = [_hog(), _hog()]
    browsers = 0
    try:
        emulator = start_emulator("--mode", "lockstep", "--rpm", "1000", "--seed", "1",  # as start_lockstep_pair
                                  "--controller-timeout-ms", "3000")
        deadline = time.monotonic() + 150
        while len(watcher.summaries) < CYCLES and time.monotonic() < deadline:
            # a new browser each time: its start-up and the page's first loads are the bursts that stall a box
            profile = tmp_path / f"chromium{browsers}"
            driver = start_chromium(profile)
            try:
                driver.set_page_load_timeout(60)
                driver.get(f"{base}/")
                time.sleep(2.0)  # the page reads /rig, /cycles, /traces and follows the stream meanwhile
            finally:
                driver.quit()
            browsers += 1
            shutil.rmtree(profile, ignore_errors=True)
        watcher.wait_for(lambda w: len(w.summaries) >= CYCLES, 30, f"{CYCLES} cycle summaries")
        assert_running(controller, emulator, api.proc)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
        api.stop()  # not a fixture's child: stopped here whatever failed (a missing browser left it running)
    print(f"browsers started: {browsers}")
    assert browsers >= 2
    assert_bit_identical(watcher.summaries, steady_reference, CYCLES)
    assert_nothing_missed(stop_emulator(emulator))


@pytest.mark.timeout(120)
def test_a_controller_gone_past_the_timeout_is_lost_and_the_watchdog_seats_the_valves(start_controller, start_emulator,
                                                                                      open_session, keys, tmp_path):
    """SIGSTOP past --controller-timeout-ms (2 s): lost by timeout, the watchdog seats the valves; SIGCONT: commands
    end it; kill -9: lost by liveliness at once, without waiting for the timeout."""
    session = open_session("tool")
    watcher = Watcher(session, keys)
    plant_statuses = []
    session.declare_subscriber(keys.plant_status, lambda s: plant_statuses.append(
        wire.decode_plant_status(s.payload.to_bytes())))
    controller = start_controller(tmp_path / "data")
    watcher.linked()
    emulator = start_emulator("--mode", "lockstep", "--controller-timeout-ms", "2000")
    watcher.wait_for(lambda w: len(w.summaries) >= 2, 60, "two cycle summaries")
    watcher.watch_samples()

    def lost_status(count: int, reason: str, active: bool):
        return watcher.wait_for(lambda w: next((s for s in reversed(plant_statuses) if s["controller_lost"] == {
            "count": count, "reason": reason, "active": active}), None), 20, f"lost {count} {reason} {active}")

    os.kill(controller.pid, signal.SIGSTOP)
    try:
        lost_status(1, "timeout", True)
        # the status that first says lost may come out before the watchdog's first free-running tick
        # (seen once beside two CPU hogs and other test runs): the watchdog is judged on the next ones
        watcher.wait_for(lambda w: next((s for s in reversed(plant_statuses) if s["controller_lost"]["active"]
                                         and s["watchdog_active"] and "command_timeout" in s["faults"]), None),
                         20, "the watchdog active with command_timeout while the controller is lost")
        watcher.wait_for(lambda w: w.samples and max(w.samples[-1].lvdt_mm) < 0.0, 20, "every valve seated")
    finally:
        os.kill(controller.pid, signal.SIGCONT)
    status = lost_status(1, "timeout", False)
    assert status["watchdog_trips"] >= 1
    watcher.wait_for(lambda w: w.summaries and below(w.summaries[-1], 0.1) and not w.summaries[-1]["faults"], 60,
                     "a clean cycle after the controller came back")

    controller.kill()
    controller.wait(10)
    lost_status(2, "liveliness", True)  # by its token, before the 2 s timeout
    watcher.wait_for(lambda w: w.samples and max(w.samples[-1].lvdt_mm) < 0.0, 20, "every valve seated")
    assert_running(emulator)

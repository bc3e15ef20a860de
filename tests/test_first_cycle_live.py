"""First-cycle tracking over the live stack: `ffva controller --twin` against `ffva emulator --mode lockstep`
(real processes and zenoh sessions on 127.0.0.1) gives `ffva simulate --twin`'s cycle figures bit for bit
through the mode switch and back, the first cycle of the new shapes within 0.05 mm, and so do the other
first-cycle cases at one speed (lift step, mode switch at 2500 rpm, a new ramp length, a two-event
switch); a change for the
very next cycle, whose twin runs cannot be in, is offered late, and counted; and `ffva run` of a
two-event switch against `ffva up --twin` tracks its first cycle within 0.05 mm."""
from __future__ import annotations

import json
import uuid
from pathlib import Path

import pytest

from api.rest_client import RigClient
from conftest import Watcher, assert_running, call, worst
from ffva_service.tools.processes import free_port, free_port_base
from test_api import TOKEN, Proc
from test_live_run import ffva_run
from test_lockstep_determinism import assert_bit_identical, assert_nothing_missed, stop_emulator
from test_up import wait_ready
from ffva_service.tools.simulate import load_scenario, run

CYCLES = 16  # the mode switch at 8, the return at 14, and two cycles after it
EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "scenarios"
FIRST_CYCLE_BOUND_MM = 0.05  # simulate --twin: 0.021-0.029 mm in the first cycles of these cases (README)


@pytest.fixture(scope="module")
def mode_switch_with_twin():
    """ffva simulate --twin of the mode-switch scenario: (the scenario, its result)."""
    scenario = load_scenario("mode-switch")
    return scenario, run(scenario, twin=True)


def start_pair(watcher: Watcher, start_controller, start_emulator, tmp_path, scenario, *controller_options,
               changes: bool = True):
    """The controller with the twin, the scenario's changes scheduled over RPC before the plant starts
    (changes), then the lockstep emulator at the scenario's speed and seed (150 s controller timeout, so
    that a due offer may wait for the twin's runs as long as `--twin-wait-ms` lets it: on a loaded machine a
    change's ten runs took over 20 s)."""
    start = tmp_path / "start-strategy.json"
    start.write_text(json.dumps(scenario.strategy.to_dict()))
    controller = start_controller(tmp_path / "data", "--strategy", str(start), "--twin", *controller_options)
    watcher.linked()
    for change in scenario.changes if changes else ():
        reply = call(watcher.session, watcher.keys, "set_strategy", strategy=change.strategy.to_dict(),
                     at_cycle=change.cycle)
        assert reply["ok"] and reply["result"]["cycle"] == change.cycle, reply
    [(_, rpm)] = scenario.rpm
    emulator = start_emulator("--mode", "lockstep", "--rpm", f"{rpm:g}", "--seed", str(scenario.seed),
                              "--controller-timeout-ms", "150000")
    return controller, emulator


def live_cycles(start_controller, start_emulator, open_session, keys, tmp_path, scenario, cycles: int):
    """The scenario's first `cycles` cycle summaries over the live pair (start_pair, waits of up to 120 s
    for the twin), and a status after them: (the watcher, the emulator, the summaries)."""
    watcher = Watcher(open_session("tool"), keys)
    controller, emulator = start_pair(watcher, start_controller, start_emulator, tmp_path, scenario,
                                      "--twin-wait-ms", "120000")
    try:
        watcher.wait_for(lambda w: len(w.summaries) >= cycles, 180, f"{cycles} cycle summaries")
        watcher.wait_for(lambda w: w.statuses[-1][1]["cycle"] > cycles, 30, "a status after them")
    finally:
        assert_running(controller, emulator)
    return watcher, emulator, watcher.summaries[:cycles]


def last_counters(watcher: Watcher) -> dict:
    with watcher.cond:
        return watcher.statuses[-1][1]["counters"]


@pytest.mark.timeout(240)
def test_lockstep_with_the_twin_gives_simulate_twin_figures_bit_for_bit(start_controller, start_emulator, open_session,
                                                                        keys, tmp_path, mode_switch_with_twin):
    scenario, reference = mode_switch_with_twin
    watcher, emulator, got = live_cycles(start_controller, start_emulator, open_session, keys, tmp_path, scenario,
                                         CYCLES)
    assert_bit_identical(got, reference["cycles"], CYCLES)
    change = scenario.changes[0].cycle
    print(f"\nmode switch over the live stack with the twin: cycles {change - 1}..{change + 2} worst"
          f" {[round(worst(s), 4) for s in got[change - 2:change + 2]]} mm")
    assert worst(got[change - 1]) < FIRST_CYCLE_BOUND_MM  # the switch's first cycle, learned on the twin
    counters = last_counters(watcher)
    # both changes offered on time (the return brings no unlearned shape: offered what was before)
    offers = (counters["first_offers"], counters["first_offers_late"], counters["twin_runs_failed"])
    assert offers == (2, 0, 0), counters
    assert counters["twin_runs"] == 10 and counters["first_memories_played"] > 0, counters
    assert_nothing_missed(stop_emulator(emulator), cycles=CYCLES)


@pytest.mark.timeout(240)
@pytest.mark.parametrize("name", ["lift-step", "mode-switch-2500", "new-ramp-length", "two-event-switch"])
def test_the_other_constant_speed_cases_are_bit_identical_too(start_controller, start_emulator, open_session, keys,
                                                              tmp_path, name):
    """The first-cycle cases at one speed (lift-in-speed-ramp needs a speed schedule): every figure of every
    cycle up to three after the change, live against simulate --twin."""
    scenario = load_scenario(name if name == "lift-step" else str(EXAMPLES / f"{name}.json"))
    reference = run(scenario, twin=True)["cycles"]
    cycles = min(scenario.cycles, scenario.changes[-1].cycle + 3)
    watcher, emulator, got = live_cycles(start_controller, start_emulator, open_session, keys, tmp_path, scenario,
                                         cycles)
    assert_bit_identical(got, reference, cycles)
    change = scenario.changes[0].cycle
    assert worst(got[change - 1]) < FIRST_CYCLE_BOUND_MM, [round(worst(s), 4) for s in got]
    counters = last_counters(watcher)
    assert counters["first_offers_late"] == 0 and counters["first_memories_played"] > 0, counters
    emulator.terminate()
    emulator.wait(timeout=20)


@pytest.mark.timeout(240)
def test_a_change_for_the_next_cycle_is_offered_late_and_counted(start_controller, start_emulator, open_session, keys,
                                                                 tmp_path, mode_switch_with_twin):
    scenario, _ = mode_switch_with_twin
    watcher = Watcher(open_session("tool"), keys)
    controller, emulator = start_pair(watcher, start_controller, start_emulator, tmp_path, scenario, changes=False)
    try:
        watcher.wait_for(lambda w: len(w.summaries) >= 3, 120, "three cycle summaries")
        # due at once: its ten twin runs (seconds) cannot be in, and a 500 ms wait does not cover them
        reply = call(watcher.session, keys, "set_strategy", strategy="si-eivc")
        assert reply["ok"], reply
        switched = reply["result"]["cycle"]
        # made late once its runs are in, or given up 8 cycles after the change (a loaded machine: lockstep
        # cycles of 0.3 s against seconds of twin runs)
        watcher.wait_for(lambda w: (c := w.statuses[-1][1]["counters"])["first_offers"] + c["first_offers_skipped"]
                         >= 1, 120, "the offer made or given up")
        watcher.wait_for(lambda w: len(w.summaries) >= switched + 3, 120, "three cycles after the switch")
    finally:
        assert_running(controller, emulator)
    counters = last_counters(watcher)
    print("\ncounters:", {k: v for k, v in counters.items() if "offer" in k or "twin" in k})
    offers = (counters["first_offers"], counters["first_offers_late"], counters["first_offers_skipped"])
    assert offers in ((1, 1, 0), (0, 0, 1)) and counters["twin_runs_failed"] == 0, counters
    # seconds late, the valves had learned the new shapes (their first cycles as without the twin)
    tracked = [worst(s) for s in watcher.summaries if s["cycle"] >= switched]
    assert all(w is not None for w in tracked[:3]), tracked  # the valves tracked through (not a bound: timing)
    emulator.terminate()
    emulator.wait(timeout=20)


@pytest.mark.timeout(300)
def test_ffva_run_against_ffva_up_twin_tracks_the_first_cycle_of_a_two_event_switch(tmp_path):
    port = free_port()
    proc = Proc("up", ["up", "--twin", "--mode", "lockstep", "--api-port", str(port),
                       "--rig", "t" + uuid.uuid4().hex[:12], "--zenoh-port-base", str(free_port_base()),
                       "--data-dir", str(tmp_path / "data")],
                tmp_path, {"FFVA_API_TOKEN": TOKEN})
    try:
        wait_ready(proc.proc)
        url = f"http://127.0.0.1:{port}"
        scenario = EXAMPLES / "two-event-switch.json"
        done = ffva_run("--scenario", str(scenario), "--api", url, "--token", TOKEN, "--json")
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        result = json.loads(done.stdout)
        with RigClient(url, token=TOKEN) as client:
            counters = client.rig().counters.model_dump()
    finally:
        proc.stop(timeout_s=30.0)
    [change] = result["changes"]
    rows = {c["cycle"]: worst(c) for c in result["cycles"]}
    first = [round(rows[c], 4) for c in range(change["cycle"], change["cycle"] + 2)]
    print(f"\ntwo-event switch live with the twin: its first two cycles {first} mm; counters"
          f" {dict((k, v) for k, v in counters.items() if 'offer' in k or 'twin' in k)}")
    # measured 0.023 mm live (without the twin 0.624, the README's table)
    assert first[0] < FIRST_CYCLE_BOUND_MM, first
    assert counters["first_offers"] >= 1 and counters["first_offers_late"] == 0, counters
    assert counters["first_memories_played"] > 0, counters


def test_twin_options_refused_where_they_cannot_hold():
    import subprocess
    import sys

    from ffva_service.tools.processes import project_env

    def ffva(*args):
        return subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", *args], capture_output=True, text=True,
                              timeout=120, env=project_env())

    external = ffva("up", "--plant", "external", "--twin", "--api-port", str(free_port()))
    assert external.returncode == 2 and "--twin is for the built-in emulator" in external.stderr, external.stderr
    bad_wait = ffva("controller", "--twin", "--twin-wait-ms", "-1", "--data-dir", "/nonexistent/never-made")
    assert bad_wait.returncode == 2, bad_wait.stderr
    assert "--twin-wait-ms must lie in 0..600000, got -1" in bad_wait.stderr, bad_wait.stderr
    assert not Path("/nonexistent/never-made").exists()

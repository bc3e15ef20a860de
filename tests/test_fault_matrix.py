"""The fault matrix of the reliability issue, on the real stack: `ffva emulator` (lockstep), `ffva
controller` and `ffva api` as processes on 127.0.0.1, faults injected through the REST API (the
emulator's plant-control queryable) or by signals, everything watched on zenoh.

Every case asserts these four things (a killed API is its own report: nothing answers), and CASES
counts the cases run:
- the valves end seated or tracking, and no sample shows a valve above its piston envelope (the
  measured lift less any injected LVDT offset, against the slider-crank clearance, no margin);
- the fault is reported: on the controller's (or, for what only the plant knows, the plant's) status
  key, and through the API (a stuck LVDT, up 2 ms a cycle, in the cycle summaries and /cycles);
- no learned memory is corrupted: the persisted memory file loads with every value finite, and while a
  fault freezes learning the memory digest does not move;
- the loop returns to its bounds by itself (a cycle within 0.05 mm, no fault).
"""
from __future__ import annotations

import itertools
import json
import os
import re
import signal
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from conftest import Watcher, below, worst, worst_mm
from ffva_service import wire
from ffva_service.controller import ControllerConfig
from ffva_service.data_dir import load_memory
from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import RigLimits
from api.rest_client import RigApiError, RigClient, RigUnreachable
from test_api import TOKEN, Proc, free_port_base, start_api, wait_until

pytestmark = pytest.mark.timeout(240)

BOUND_MM = 0.05
LIMITS = RigLimits()
CASES: dict[str, int] = {}  # case kind -> how many were run (printed at the end of the module)


@dataclass
class Rig:
    directory: Path
    port_base: int
    rig: str
    keys: wire.Keys
    session: object
    watcher: Watcher
    procs: dict = field(default_factory=dict)
    base: str = ""
    plant_statuses: list = field(default_factory=list)
    commands: list = field(default_factory=list)  # the latest (seq, servo_v) seen on the command key
    commands_seen: int = 0  # all of them
    restarts: dict = field(default_factory=lambda: {"emulator": 0, "controller": 0, "api": 0})

    def api(self, timeout_s: float = 10.0) -> RigClient:
        """A typed client of the API running now (a restarted API has a port of its own)."""
        return RigClient(self.base, token=TOKEN, timeout_s=timeout_s)

    @property
    def data(self) -> Path:
        return self.directory / "data"

    def zen(self) -> list[str]:
        return ["--rig", self.rig, "--zenoh-port-base", str(self.port_base)]

    def start(self, name: str) -> None:
        n = self.restarts[name]
        self.restarts[name] += 1
        if name == "emulator":
            self.procs[name] = Proc(f"emulator{n}", ["emulator", "--mode", "lockstep", "--quiet", "--seed", str(10 + n),
                                                     *self.zen()], self.directory)
        elif name == "controller":
            self.procs[name] = Proc(f"controller{n}", ["controller", "--data-dir", str(self.data),
                                                       "--save-period-s", "0.5", *self.zen()], self.directory)
        else:
            self.procs[name], self.base = start_api(self.directory, self.port_base, self.rig)

    def kill(self, name: str) -> None:
        proc = self.procs[name].proc
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)

    def alive(self) -> None:
        for p in self.procs.values():
            if p.proc.poll() is not None:
                out, err = p.output()
                pytest.fail(f"{p.name} exited with {p.proc.returncode}:\n{out[-2000:]}\n{err[-2000:]}")


def api_status(r: Rig, timeout_s: float = 5.0) -> int | None:
    """What GET /rig answers: 200, an error's status (503: the controller does not answer), None: no API."""
    with r.api(timeout_s) as api:
        try:
            api.rig()
        except RigApiError as exc:
            return exc.status
        except RigUnreachable:
            return None
    return 200


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    directory = tmp_path_factory.mktemp("faults")
    port_base, name = free_port_base(), "t" + uuid.uuid4().hex[:12]
    keys = wire.Keys(name)
    session = wire.open_session(wire.zenoh_config("tool", port_base=port_base))
    r = Rig(directory, port_base, name, keys, session, Watcher(session, keys))
    r.watcher.watch_samples()
    lock = threading.Lock()

    def on_plant_status(zsample):
        with lock:
            r.plant_statuses.append((time.monotonic(), wire.decode_plant_status(zsample.payload.to_bytes())))

    def on_command(zsample):
        try:
            seq, servo = wire.decode_command(zsample.payload.to_bytes())
        except wire.WireError:
            return
        with r.watcher.cond:
            r.commands.append((seq, servo))
            r.commands_seen += 1
            if len(r.commands) > 40_000:
                del r.commands[:-20_000]
    session.declare_subscriber(keys.plant_status, on_plant_status)
    session.declare_subscriber(keys.command, on_command)
    try:
        r.start("controller")
        r.watcher.linked(30)
        r.start("emulator")
        r.start("api")
        wait_until(lambda: api_status(r) == 200, 60, "the controller through the API", list(r.procs.values()))
        settled(r, "the first learned cycle", timeout_s=90)
        yield r
    finally:
        for p in reversed(list(r.procs.values())):
            p.stop()
        session.close()
        print("\nfault matrix cases run:", json.dumps(CASES, sort_keys=True))


# ------------------------------------------------------------------------------------------ checks
def settled(r: Rig, what: str, *, timeout_s: float = 60.0) -> dict:
    """Wait for two consecutive cycles within BOUND_MM and without a fault, from the summaries to come
    (a restarted controller counts its cycles from 1 again)."""
    with r.watcher.cond:
        start = len(r.watcher.summaries)

    def good(w):
        s = w.summaries[start:]
        for a, b in zip(s, s[1:]):
            if b["cycle"] == a["cycle"] + 1 and all(below(x, BOUND_MM) and not x["faults"] for x in (a, b)):
                return b
        return None
    return r.watcher.wait_for(good, timeout_s, f"{what}: two cycles within {BOUND_MM} mm and no fault")


def unsafe_samples(r: Rig, since_seq_index: int, offsets_mm=(0.0,) * 4, skip=()) -> list:
    """Samples (from index since_seq_index of the watched ones) with a valve above its piston clearance."""
    with r.watcher.cond:
        samples = list(r.watcher.samples[since_seq_index:])
    bad = []
    for s in samples:
        for v, valve in enumerate(VALVE_NAMES):
            if valve in skip:
                continue
            lift = s.lvdt_mm[v] - offsets_mm[v]
            if lift > LIMITS.clearance_mm(valve, s.crank_deg % 720.0):
                bad.append((s.seq, valve, round(lift, 3), round(s.crank_deg % 720.0, 1)))
    return bad


def sample_mark(r: Rig) -> int:
    with r.watcher.cond:
        return len(r.watcher.samples)


def memory_file_sound(r: Rig) -> int:
    """The persisted memories load and are finite; returns how many there are."""
    bank = load_memory(r.data / "memory.json")
    for key in bank.keys():
        assert np.all(np.isfinite(bank.get(key))), key.text()
    assert len(bank) >= 8
    return len(bank)


def put_faults(r: Rig, **faults) -> None:
    with r.api() as api:
        api.set_faults(**faults)


def rig_state(r: Rig) -> dict:
    with r.api() as api:
        return api.rig().model_dump()


def controller_status_with(r: Rig, fault: str, since: int, timeout_s: float = 20.0) -> dict:
    return r.watcher.wait_for(lambda w: next((s for _, s in w.statuses[since:] if fault in s["faults"]), None),
                              timeout_s, f"a controller status with {fault}")


def api_reports(r: Rig, fault: str, path: str = "/rig", timeout_s: float = 15.0, killed: str | None = None) -> dict:
    def seen():
        with r.api(5.0) as api:
            try:
                state = (api.rig() if path == "/rig" else api.emulator()).model_dump()
            except (RigApiError, RigUnreachable):
                return None
        return state if fault in state["faults"] else None
    return wait_until(seen, timeout_s, f"the API's {path} to report {fault}",
                      [p for name, p in r.procs.items() if name != killed])


def n_statuses(r: Rig) -> int:
    with r.watcher.cond:
        return len(r.watcher.statuses)


def digest(r: Rig) -> str:
    return rig_state(r)["memory_digest"]


# ------------------------------------------------------------------------------------------ cases
@pytest.mark.parametrize("fault, setting, reported", [
    ("drop 20 % of the samples", {"drop_sample_frac": 0.2}, "sample_gap"),
    ("supply sag of 60 bar", {"supply_sag_bar": 60.0}, "supply_low"),
])
def test_a_fault_that_freezes_learning(rig, fault, setting, reported):
    mark, since = sample_mark(rig), n_statuses(rig)
    put_faults(rig, **setting)
    controller_status_with(rig, reported, since)
    state = api_reports(rig, reported)
    assert state["learning_frozen"]
    frozen_at, cycle0 = digest(rig), rig.watcher.last_cycle()
    rig.watcher.wait_for(lambda w: w.last_cycle() >= cycle0 + 3, 30, "three cycles under the fault")
    assert digest(rig) == frozen_at, "the memory moved while learning was frozen"
    put_faults(rig, **{k: 0.0 for k in setting})
    settled(rig, f"after {fault}")
    assert unsafe_samples(rig, mark) == []
    memory_file_sound(rig)
    CASES[fault] = CASES.get(fault, 0) + 1


def test_dropped_commands_are_held_and_counted(rig):
    mark = sample_mark(rig)
    before = rig.plant_statuses[-1][1]["commands_dropped"]
    put_faults(rig, drop_command_frac=0.2)
    t0 = time.monotonic()
    status = wait_until(lambda: next((s for t, s in rig.plant_statuses if t > t0 and "drop_commands" in s["faults"]
                                      and s["commands_dropped"] > before), None), 15, "the plant to report dropped commands")
    assert "drop_commands" in api_reports(rig, "drop_commands", "/emulator")["faults"]
    cycle0 = rig.watcher.last_cycle()
    under = rig.watcher.wait_for(lambda w: [s for s in w.summaries if s["cycle"] > cycle0][:3]
                                 if len([s for s in w.summaries if s["cycle"] > cycle0]) >= 3 else None, 30,
                                 "three cycles with dropped commands")
    print("cycles with 20 % of the commands dropped:", [worst_mm(s, digits=3) for s in under], status["commands_dropped"])
    put_faults(rig, drop_command_frac=0.0)
    settled(rig, "after dropped commands")
    assert unsafe_samples(rig, mark) == []
    memory_file_sound(rig)
    CASES["drop 20 % of the commands"] = CASES.get("drop 20 % of the commands", 0) + 1


def test_a_stuck_lvdt_seats_its_valve_and_the_others_track(rig):
    """The reading frozen: lvdt_stuck each time the valve is commanded to move (its retry once a cycle),
    clearing stuck_ticks ticks after the reaction seated it; the valve held on its seat in between. So
    the fault is up for 2 ms of each cycle: it is the cycle summaries that carry it, each with the
    valve's figures not valid."""
    mark = sample_mark(rig)
    # stick intake_front while it is open, the worst moment (the request takes a while: in lockstep the
    # valve may be anywhere by the time the reading freezes)
    rig.watcher.wait_for(lambda w: w.samples and w.samples[-1].lvdt_mm[0] > 2.0, 20, "intake_front open")
    cycle0 = rig.watcher.last_cycle()
    put_faults(rig, lvdt_stuck=[True, False, False, False])
    try:
        rig.watcher.wait_for(lambda w: next((s for s in w.summaries if s["cycle"] > cycle0
                                             and "intake_front:lvdt_stuck" in s["faults"]), None), 20,
                             "a cycle summary with intake_front:lvdt_stuck")

        def api_reports_it():
            with rig.api(5.0) as api:
                try:
                    cycles = [c.model_dump() for c in api.cycles()]
                except (RigApiError, RigUnreachable):
                    cycles = []
            return next((c for c in cycles if "intake_front:lvdt_stuck" in c["faults"]), None)
        seen = wait_until(api_reports_it, 15, "the API's /cycles to report intake_front:lvdt_stuck",
                          list(rig.procs.values()))
        figures = seen["valves"]["intake_front"]
        assert figures["valid"] is False and figures["max_abs_error_mm"] is None, figures
        with rig.watcher.cond:
            first = rig.commands_seen
        cycle1 = rig.watcher.last_cycle()
        rig.watcher.wait_for(lambda w: w.last_cycle() >= cycle1 + 3, 30, "three cycles stuck")
        with rig.watcher.cond:
            servo = np.array([c[1][0] for c in rig.commands[len(rig.commands) - (rig.commands_seen - first):]])
            stuck_cycles = [s for s in rig.watcher.summaries if s["cycle"] > cycle1]
        # The valve with the frozen reading is driven to its seat, every tick but those of its retries:
        # the opening each cycle until the fault is up again, 5-24 ticks above the retract command
        # measured in process (frozen in the lift dwell: 5-6 ticks, all below 0 V; mid-opening 16; on
        # the seat 24). The other three keep tracking.
        retrying = np.sum(servo > -ControllerConfig().fault_retract_v)
        cycles_spanned = len(servo) / min(s["ticks"] for s in stuck_cycles) + 1
        assert len(servo) > 1000 and retrying <= 30 * cycles_spanned, (retrying, cycles_spanned, servo.max())
        for s in stuck_cycles:
            assert "intake_front:lvdt_stuck" in s["faults"]  # raised again in each cycle, by its retry
            assert s["valves"]["intake_front"]["valid"] is False and worst(s) is None, s  # not 0.0 mm
            assert worst(s, valves=VALVE_NAMES[1:]) < BOUND_MM, s
    finally:  # a failure here leaves the cases after it a rig without the freeze
        put_faults(rig, lvdt_stuck=[False] * 4)
    settled(rig, "after the stuck LVDT")
    assert unsafe_samples(rig, mark, skip=("intake_front",)) == []
    memory_file_sound(rig)
    CASES["stuck LVDT"] = CASES.get("stuck LVDT", 0) + 1


@pytest.mark.parametrize("offset_mm", [0.3, -0.3])
def test_an_offset_lvdt_is_reported_by_the_plant_and_stays_clear_of_the_piston(rig, offset_mm):
    """A pure offset looks like a good reading to the controller: it tracks the measured lift, so the
    real lift is off by the offset (the piston margin of 0.5 mm covers 0.3 mm). Only the plant knows."""
    mark = sample_mark(rig)
    offsets = [0.0, 0.0, 0.0, offset_mm]
    put_faults(rig, lvdt_offset_mm=offsets)
    t0 = time.monotonic()
    wait_until(lambda: next((s for t, s in rig.plant_statuses if t > t0 and "lvdt_offset" in s["faults"]), None), 15,
               "the plant status to report the offset")
    api_reports(rig, "lvdt_offset", "/emulator")
    cycle0 = rig.watcher.last_cycle()
    rig.watcher.wait_for(lambda w: w.last_cycle() >= cycle0 + 3, 30, "three cycles with the offset")
    put_faults(rig, lvdt_offset_mm=[0.0] * 4)
    settled(rig, "after the LVDT offset")
    assert unsafe_samples(rig, mark, offsets_mm=offsets) == []
    memory_file_sound(rig)
    CASES["offset LVDT"] = CASES.get("offset LVDT", 0) + 1


def test_a_controller_that_stops_answering_mid_ramp(rig):
    """SIGSTOP while a valve opens, longer than the emulator's controller timeout (1 s): the lockstep
    plant waits that long, then runs on holding the last command until its watchdog (5 ms of plant
    time) seats the valves; SIGCONT: the controller resynchronises and learns on."""
    mark = sample_mark(rig)
    controller = rig.procs["controller"].proc
    rig.watcher.wait_for(lambda w: w.samples and 0.5 < w.samples[-1].lvdt_mm[2] < 2.0, 20, "exhaust_front opening")
    os.kill(controller.pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        status = wait_until(lambda: next((s for t, s in rig.plant_statuses if t > t0 and "command_timeout" in s["faults"]),
                                         None), 20, "the plant's watchdog")
        assert status["controller_lost"]["reason"] == "timeout" and status["controller_lost"]["active"], status
        assert "command_timeout" in api_reports(rig, "command_timeout", "/emulator")["faults"]
        assert api_status(rig, timeout_s=15) == 503  # the controller does not answer
        rig.watcher.wait_for(lambda w: w.samples and max(w.samples[-1].lvdt_mm) < 0.0, 20, "every valve seated")
    finally:
        os.kill(controller.pid, signal.SIGCONT)
    settled(rig, "after the controller came back")
    assert unsafe_samples(rig, mark) == []
    assert status["watchdog_trips"] >= 1
    memory_file_sound(rig)
    CASES["controller stops mid-ramp"] = CASES.get("controller stops mid-ramp", 0) + 1


@pytest.mark.parametrize("name", ["api", "controller", "emulator"])
def test_one_process_killed_and_restarted(rig, name):
    mark = sample_mark(rig)
    loaded = memory_file_sound(rig)
    since, t0 = n_statuses(rig), time.monotonic()
    rig.kill(name)
    # the fault, as those still running see it: the plant's watchdog and a 503 for the controller, the
    # controller waiting for samples for the emulator; a dead API is its own report (nothing answers)
    if name == "controller":
        status = wait_until(lambda: next((s for t, s in rig.plant_statuses if t > t0 and "command_timeout" in s["faults"]),
                                         None), 20, "the plant's watchdog")
        assert status["controller_lost"]["reason"] == "liveliness", status  # at once, not after the timeout
        assert api_status(rig, timeout_s=15) == 503
        assert "command_timeout" in api_reports(rig, "command_timeout", "/emulator", killed=name)["faults"]
    elif name == "emulator":
        rig.watcher.wait_for(lambda w: next((s for _, s in w.statuses[since:] if s["state"] == "waiting_for_samples"
                                             and "sample_gap" in s["faults"]), None), 20, "the controller to see it")
        assert "sample_gap" in api_reports(rig, "sample_gap", killed=name)["faults"]
    else:
        assert api_status(rig) is None
    time.sleep(0.5)
    rig.start(name)
    wait_until(lambda: api_status(rig) == 200, 60, "the stack through the API", list(rig.procs.values()))
    settled(rig, f"after {name} was killed", timeout_s=90)
    rig.alive()
    assert unsafe_samples(rig, mark) == []
    if name == "controller":
        out, _ = rig.procs["controller"].output()
        found = re.search(r"(\d+) memories and (\d+) integrators loaded", out)
        assert found and int(found.group(1)) >= loaded and int(found.group(2)) >= 8, out  # it starts learned
    memory_file_sound(rig)
    CASES["kill -9 one process"] = CASES.get("kill -9 one process", 0) + 1


@pytest.mark.timeout(600)
def test_all_three_killed_and_restarted_in_every_order(rig):
    for order in itertools.permutations(["emulator", "controller", "api"]):
        mark = sample_mark(rig)
        for name in order:
            rig.kill(name)
            time.sleep(0.2)
        for name in order:
            rig.start(name)
            if name == "controller":
                wait_until(lambda: rig.procs["controller"].output()[0].count("integrators loaded"), 30,
                           "the controller to load its data", [rig.procs["controller"]])
        wait_until(lambda: api_status(rig) == 200, 60, f"the stack through the API ({' '.join(order)})",
                   list(rig.procs.values()))
        settled(rig, f"after restarting {' then '.join(order)}", timeout_s=90)
        rig.alive()
        assert unsafe_samples(rig, mark) == []
        memory_file_sound(rig)
        CASES["kill -9 all three, restart in order"] = CASES.get("kill -9 all three, restart in order", 0) + 1
    assert CASES["kill -9 all three, restart in order"] == 6

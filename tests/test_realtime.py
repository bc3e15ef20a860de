"""Real time with the command horizon, over real processes on 127.0.0.1: a run's record of the commands
played replays in-process bit for bit (cycle figures equal the live controller's), through a stall of
the controller that its horizon has to bridge; and the plant's counts add up."""
from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest

from conftest import Watcher
from ffva_service import wire
from ffva_service.rig import VALVE_NAMES
from ffva_service.tools.replay import load_played, run_played
from ffva_service.tools.scenarios import builtin_scenarios
from ffva_service.tools.simulate import scenario_from_dict

FIGURES = ("max_abs_error_mm", "rms_error_mm", "peak_lift_mm", "open_error_deg", "close_error_deg", "seat_velocity_m_s")
TICKS = 30_000  # 3 s at 10 kHz: 25 cycles at 1000 rpm


def summary_of(proc) -> dict:
    out, _ = proc.output()
    return json.loads([line for line in out.splitlines() if line.startswith("summary: ")][-1][len("summary: "):])


@pytest.mark.timeout(240)
def test_a_realtime_run_replays_bit_identically_through_a_stall(start_controller, start_emulator, open_session, keys,
                                                                tmp_path):
    watcher = Watcher(open_session("tool"), keys)
    controller = start_controller(tmp_path / "data", "--strategy", "hcci-recompression")
    watcher.linked()
    record = tmp_path / "played.npy"
    emulator = start_emulator("--mode", "realtime", "--rpm", "1000", "--seed", "1", "--ticks", str(TICKS),
                              "--record-played", str(record))
    # stop the controller for 40 ms once it has run some cycles: the plant plays the long horizon (30 ms)
    # through it, then holds the last command; the record says which tick did what
    watcher.wait_for(lambda w: w.summaries and w.summaries[-1]["cycle"] >= 8, 120, "cycle 8")
    controller.send_signal(signal.SIGSTOP)
    time.sleep(0.04)
    controller.send_signal(signal.SIGCONT)
    assert emulator.wait(timeout=120) == 0
    summary = summary_of(emulator)
    assert summary["mode"] == "realtime" and summary["ticks"] == TICKS and summary["samples_dropped"] == 0
    counts = summary["command_horizon"]
    played = load_played(record)
    ticks = np.arange(TICKS)
    assert played.shape == (TICKS,)
    assert counts["on_time"] == int((played == ticks).sum()) == summary["commands_applied"]
    assert counts["from_horizon"] == int(((played >= 0) & (played < ticks)).sum())
    assert counts["uncovered"] == int((played == -1).sum())
    assert counts["on_time"] + counts["from_horizon"] + counts["uncovered"] == TICKS
    assert summary["deadline_misses"] == counts["from_horizon"] + counts["uncovered"]
    # the stall was bridged from a long horizon: an entry older than the short one reaches (20 ticks)
    # (the age the stall leaves depends on how far the plant ran during it: 160-300 ticks seen)
    assert counts["age_ticks"]["max"] > wire.CommandHorizon().ticks
    # the live controller saw every sample in order (a sample lost on the way would make its view differ)
    watcher.wait_for(lambda w: w.summaries and w.summaries[-1]["cycle"] >= 24, 30, "the last whole cycle")
    with watcher.cond:
        live = [s for s in watcher.summaries if s["cycle"] <= 24]
    status = watcher.wait_for(lambda w: w.statuses and w.statuses[-1][1], 10, "a status")
    assert status["counters"]["gaps"] == status["counters"]["stale"] == 0, status["counters"]

    scenario = scenario_from_dict({**builtin_scenarios()["steady"], "cycles": 25}, "steady")
    replay = run_played(scenario, played, seed=1)
    assert replay["counts"] == {k: counts[k] for k in ("on_time", "from_horizon", "uncovered")}
    assert [s["cycle"] for s in live] == [r["cycle"] for r in replay["cycles"][:24]] == list(range(1, 25))
    for mine, ref in zip(live, replay["cycles"]):
        assert mine["faults"] == ref["faults"], mine["cycle"]
        assert mine["rpm_mean"] == ref["rpm_mean"], mine["cycle"]
        for valve in VALVE_NAMES:
            for f in FIGURES:
                assert mine["valves"][valve][f] == ref["valves"][valve][f], (mine["cycle"], valve, f)

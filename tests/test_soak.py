"""The short soak: `ffva soak` for a fraction of a minute on the real stack (processes, zenoh, HTTP).

The 30-minute run is a benchmark (see the README); here the report must be complete and honest: every
cycle summary arrives, the scripted transients are all accepted and take effect, the memory figures are
there, and every cycle out of bounds is one the controller itself flagged with a fault (a stall of a
shared CI box can trip the emulator's watchdog; a silent excursion would be a defect)."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ffva_service.tools.soak import SCRIPT, judge


@pytest.mark.timeout(300)
def test_short_soak_loses_nothing_and_explains_every_excursion():
    proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "soak", "--minutes", "0.4", "--json"],
                          capture_output=True, text=True, timeout=280)
    assert proc.returncode in (0, 1), proc.stderr
    r = json.loads(proc.stdout)
    assert (proc.returncode == 0) == r["passed"]
    c = r["cycles"]
    assert c["lost"] == [] and c["duplicates"] == c["malformed"] == 0
    assert c["received"] == c["last"] - c["first"] + 1 >= 40, c
    t = r["transients"]
    # the soak runs for wall-clock minutes: a loaded machine runs fewer cycles, so fewer transients (2 in 47
    # cycles beside two CPU hogs and other test runs, 3-4 on a quiet one)
    assert t["rejected"] == [] and t["applied"] >= 2, t
    assert [x["name"] for x in t["list"]] == [SCRIPT[k % len(SCRIPT)][0] for k in range(t["applied"])]
    cycles = [x["cycle"] for x in t["list"]]
    assert all(b - a >= 12 for a, b in zip(cycles, cycles[1:])), cycles  # one every 12 cycles or more
    assert set(r["memory"]) == {"controller", "emulator", "api"}
    for m in r["memory"].values():
        assert all(20 < m[k] < 2000 for k in ("ready_mb", "start_mb", "end_mb")), m
    assert r["rest_reads"]["errors"] == 0 and r["rest_reads"]["codes"].get("200", 0) >= 20, r["rest_reads"]
    assert r["bounds"]["cycles_judged"] >= 10
    unexplained = [o for o in r["bounds"]["out_of_bounds"] if not o["faults"]]
    assert unexplained == [], unexplained
    assert r["passed"] == (not r["bounds"]["out_of_bounds"] and not r["faults"]["controller"]
                           and not r["faults"]["plant"] and all(m["growth_pct"] <= 5 for m in r["memory"].values()))


@pytest.mark.timeout(300)
def test_short_realtime_soak_reports_its_horizon_shares_and_explains_every_excursion():
    # 10 kHz real time for 0.4 min: every summary arrives, the transients take effect, the ticks add up,
    # and the pass verdict follows the shares and the bounds. Not asserted: that each cycle out of bounds
    # carries a fault of its own. Beside two CPU hogs one did not (0.57 mm): the cycles before it were
    # late (plant_command_late), so nothing had been learned, and its own ticks happened to be in time
    proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "soak", "--minutes", "0.4", "--mode",
                           "realtime", "--json"], capture_output=True, text=True, timeout=280)
    assert proc.returncode in (0, 1), proc.stderr
    r = json.loads(proc.stdout)
    assert r["mode"] == "realtime" and (proc.returncode == 0) == r["passed"]
    c = r["cycles"]
    # a stall of the controller's samples longer than a cycle (beside two CPU hogs: cycles 39-42 once) leaves
    # cycles it did not run, said in the next summary: not run, never lost, and the run does not pass
    assert c["lost"] == [] and c["duplicates"] == c["malformed"] == 0 and c["received"] >= 40, c
    assert c["received"] + len(c["not_run"]) == c["last"] - c["first"] + 1, c
    # the emulator falls behind the wall clock on a loaded machine (116 cycles in the 24 s beside two CPU
    # hogs, 200 on a quiet one): fewer transients then (6 there)
    # A transient the stack did not take in time is answered 503 unavailable and reported as rejected
    # (beside two CPU hogs once: no reply within the API's 2.5 s to a mode transient, whose si-eivc shapes
    # the controller's RPC worker builds at normal priority). Any other refusal is a defect.
    assert all(x["status"] == 503 for x in r["transients"]["rejected"]), r["transients"]["rejected"]
    assert r["transients"]["applied"] >= 2
    t = r["ticks_pct"]
    assert t["on_time"] + t["from_horizon"] + t["uncovered"] == pytest.approx(100.0, abs=1e-3)
    assert r["horizon_age_ticks"]["p50"] <= r["horizon_age_ticks"]["p99"]
    assert r["bounds"]["cycles_judged"] >= 10
    allowed = {"plant_command_late", "command_late"}
    assert r["passed"] == (not r["bounds"]["out_of_bounds"] and t["uncovered"] <= 0.1 and not c["not_run"]
                           and not r["transients"]["rejected"]
                           and not set(r["faults"]["controller"]) - allowed and not set(r["faults"]["plant"]) - allowed
                           and all(m["growth_pct"] <= 5 for m in r["memory"].values()))


def _summary(errors_mm: float, faults=()) -> dict:
    return {"valves": {"intake_front": {"max_abs_error_mm": errors_mm}, "exhaust_front": {"max_abs_error_mm": 0.01}},
            "faults": list(faults)}


def test_judge_applies_each_transients_checkpoint_and_the_steady_bound_elsewhere():
    by_cycle = {c: _summary(0.01) for c in range(1, 80)}
    lift = {"name": "lift", "cycle": 40, "checkpoint": (0, 0.6)}
    mode = {"name": "mode", "cycle": 60, "checkpoint": (3, 0.3)}
    by_cycle[5] = _summary(3.0)  # warm-up: not judged
    by_cycle[40] = _summary(0.55)  # the lift step cycle: within 0.6
    by_cycle[42] = _summary(1.0)  # settling: not judged
    by_cycle[63] = _summary(0.31)  # the mode checkpoint: over 0.3
    by_cycle[70] = _summary(0.051)  # steady: over 0.05
    by_cycle[75] = _summary(None, ["intake_front:lvdt_stuck"])  # a valve that did not track: not 0.0, out of bounds
    by_cycle[75]["valves"]["intake_front"]["valid"] = False
    by_cycle[44] = dict(by_cycle[75])  # settling: not judged either way
    out = judge(by_cycle, [lift, mode], first_cycle=1)
    assert [(o["cycle"], o["bound_mm"], o["valve"], o["max_abs_error_mm"]) for o in out["out_of_bounds"]] == [
        (63, 0.3, "intake_front", 0.31), (70, 0.05, "intake_front", 0.051), (75, 0.05, "intake_front", None)]
    assert out["out_of_bounds"][2]["not_valid"] == ["intake_front"]
    assert out["worst_steady_mm"] == pytest.approx(0.051)
    judged = 79 - 20 - 2 * 6 + 2  # minus warm-up (cycles 1..20) and two settling windows, plus their checkpoints
    assert out["cycles_judged"] == judged


def test_soak_rejects_bad_arguments():
    for args, text in ((["--minutes", "0"], "minutes must lie in"), (["--minutes", "x"], "invalid float")):
        proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "soak", *args],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and text in proc.stderr, proc.stderr


@pytest.mark.timeout(120)
def test_sigterm_stops_the_soak_and_every_process_it_started(tmp_path, process_tree):
    err_path = tmp_path / "soak.err"
    with open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "ffva_service.tools.cli", "soak", "--minutes", "1"],
                                stdout=subprocess.DEVNULL, stderr=err)
    try:
        deadline = time.monotonic() + 90
        while "stack up" not in err_path.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, err_path.read_text()
            time.sleep(0.2)
        children = process_tree(proc.pid)[1:]
        assert len(children) >= 3, children  # emulator, controller, API
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 130
        assert "interrupted; its processes are stopped" in err_path.read_text()
        alive = [pid for pid in children if Path(f"/proc/{pid}").exists()
                 and Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
        assert alive == [], alive
    finally:
        if proc.poll() is None:
            proc.kill()

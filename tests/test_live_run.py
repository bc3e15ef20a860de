"""`ffva run` against `ffva up` (lockstep, its own rig name and ports on 127.0.0.1): the built-in scenarios
pass their paper checks live and agree with `ffva simulate`; a fault makes a check fail (exit 1, the
JUnit file names it); bad files, a wrong token and no stack are refused with their exit codes; Ctrl-C
takes back what was scheduled and has not started."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import uuid
from xml.etree import ElementTree as ET

import pytest

from api.rest_client import RigClient
from ffva_service.tools import simulate
from ffva_service.tools.cycle_figures import worst
from ffva_service.tools.processes import free_port, free_port_base, project_env
from ffva_service.tools.scenarios import SETTLED_FROM_CYCLE
from test_api import TOKEN, Proc, wait_until
from test_up import wait_ready

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def up(tmp_path_factory):
    """`ffva up` in lockstep, once it tracks within 0.05 mm: (its API URL, a RigClient, the process)."""
    directory = tmp_path_factory.mktemp("run")
    port, rig = free_port(), "t" + uuid.uuid4().hex[:12]
    proc = Proc("up", ["up", "--mode", "lockstep", "--api-port", str(port), "--rig", rig,
                       "--zenoh-port-base", str(free_port_base()), "--data-dir", str(directory / "data")],
                directory, {"FFVA_API_TOKEN": TOKEN})
    try:
        wait_ready(proc.proc)
        url = f"http://127.0.0.1:{port}"
        with RigClient(url, token=TOKEN) as client:
            wait_until(lambda: (c := client.cycles(last=1)) and worst(c[-1].model_dump()) is not None
                       and worst(c[-1].model_dump()) < 0.05, 120, "a learned cycle", [proc])
            yield url, client, proc, directory
    finally:
        proc.stop(timeout_s=30.0)


def scenario_cycles(result: dict) -> int:
    return max(r["cycle"] for r in result["cycles"])


def ffva_run(*args, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "run", *args], capture_output=True,
                          text=True, timeout=timeout_s, env=project_env())


@pytest.mark.parametrize("name", list(simulate.builtin_scenarios()))
def test_a_builtin_scenario_passes_its_paper_checks_live_and_agrees_with_simulate(up, name, tmp_path):
    url, client, proc, _ = up
    junit = tmp_path / "junit.xml"
    done = ffva_run("--scenario", name, "--api", url, "--token", TOKEN, "--json", "--junit", str(junit))
    assert done.returncode == 0, done.stderr[-3000:]
    live = json.loads(done.stdout)
    assert live["passed"] and [c["passed"] for c in live["checks"]] == [True] * len(live["checks"]), live["checks"]
    assert [c["cycle"] for c in live["cycles"]] == list(range(1, len(live["cycles"]) + 1))
    assert [c["cycle"] for c in live["changes"]] == [c["asked_cycle"] for c in live["changes"]], live["changes"]
    cases = ET.parse(junit).getroot().findall("testcase")
    assert [c.get("name") for c in cases] == [c["name"] for c in live["checks"]] and not junit.read_text().count("<failure")
    assert client.strategy_schedule().changes == []  # every change it scheduled has taken effect

    # against simulate of the same file: both learn the scenario's own shapes from its cycle 1 (the live
    # stack holds the memories of its own strategy only), so both are learned from the settled cycle on.
    # A cycle's worst error is a maximum over LVDT noise: two seeds of simulate differ by up to 0.012 mm per
    # cycle (speed-transient, mean 0.004), and live against simulate by up to 0.021 (lift-step's cycle 7:
    # 0.0446 live, 0.0242 simulated; its two-cycle "settled" span then differed by 0.011 in mean). So the
    # figure compared is each valve's RMS error per cycle, within 0.01 mm: measured differences 0.0005-0.0013
    # mm over the six scenarios (28-140 valve cycles each). The worst errors are printed beside it.
    offline = simulate.run(simulate.load_scenario(name))
    rms = {r["cycle"]: r["valves"] for r in offline["cycles"]}
    rms_pairs = [(c["cycle"], v, f["rms_error_mm"], rms[c["cycle"]][v]["rms_error_mm"]) for c in live["cycles"]
                 if c["cycle"] >= SETTLED_FROM_CYCLE for v, f in c["valves"].items()
                 if f["rms_error_mm"] is not None and rms[c["cycle"]][v]["rms_error_mm"] is not None]
    rms_worst = max(rms_pairs, key=lambda p: abs(p[2] - p[3]))
    print(f"\n{name}: RMS error live vs simulate over {len(rms_pairs)} valve cycles: largest difference"
          f" {abs(rms_worst[2] - rms_worst[3]):.4f} mm (cycle {rms_worst[0]}, {rms_worst[1]}: {rms_worst[2]:.4f}"
          f" live, {rms_worst[3]:.4f} simulated)")
    assert len(rms_pairs) >= 4 * (scenario_cycles(offline) - SETTLED_FROM_CYCLE)
    assert all(abs(a - b) < 0.01 for _, _, a, b in rms_pairs), rms_worst
    rows = {r["cycle"]: worst(r) for r in offline["cycles"]}
    pairs = [(c["cycle"], round(worst(c), 4), round(rows[c["cycle"]], 4)) for c in live["cycles"]
             if c["cycle"] >= SETTLED_FROM_CYCLE and worst(c) is not None]
    per_check = {}
    for check in (c for c in live["checks"] if c["figure"] == "max_abs_error_mm"):
        first, last = check["cycles"]
        span = [(a, b) for c, a, b in pairs if first <= c <= last]
        if span:
            per_check[check["name"]] = (round(sum(a for a, _ in span) / len(span), 4),
                                        round(sum(b for _, b in span) / len(span), 4))
    print(f"\n{name}: live vs simulate, worst valve per cycle from cycle {SETTLED_FROM_CYCLE} (mm): {pairs};"
          f" max difference {max(abs(a - b) for _, a, b in pairs):.4f}; mean per check span (live, simulate):"
          f" {per_check}")
    assert per_check  # printed, not judged: see above


def test_a_fault_fails_a_check_exit_1_and_the_junit_file_names_it(up, tmp_path):
    url, client, proc, _ = up
    scenario = {"description": "a 0.3 mm LVDT offset on intake_front from cycle 4", "cycles": 7,
                "strategy": "hcci-recompression",
                "faults": [{"cycle": 4, "set": {"lvdt_offset_mm": [0.3, 0.0, 0.0, 0.0]}}],
                "checks": [{"name": "intake_front tracks", "figure": "max_abs_error_mm", "limit": 0.05,
                            "valves": ["intake_front"], "cycles": {"from": 2}},
                           {"name": "the other valves track", "figure": "max_abs_error_mm", "limit": 0.05,
                            "valves": ["intake_rear", "exhaust_front", "exhaust_rear"], "cycles": {"from": 2}}]}
    path = tmp_path / "offset.json"
    path.write_text(json.dumps(scenario))
    junit = tmp_path / "junit.xml"
    done = ffva_run("--scenario", str(path), "--api", url, "--token", TOKEN, "--junit", str(junit))
    print(done.stdout[-1500:])
    assert done.returncode == 1, done.stderr[-3000:]
    cases = {c.get("name"): c for c in ET.parse(junit).getroot().findall("testcase")}
    assert cases["intake_front tracks"].find("failure") is not None
    assert cases["the other valves track"].find("failure") is None
    assert "restored the emulator's" in done.stderr and "faults" in done.stderr
    assert client.emulator().fault_settings.lvdt_offset_mm == [0.0] * 4  # put back as it was


def test_bad_files_a_wrong_token_and_no_stack_are_refused(up, tmp_path):
    url, client, proc, _ = up
    before = client.rig()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"cycles": 6, "strategy": "hcci-recompression",
                               "changes": [{"cycle": 3, "valves": ["intake_middle"], "set": {"lift_mm": 3.0}}]}))
    done = ffva_run("--scenario", str(bad), "--api", url, "--token", TOKEN)
    assert done.returncode == 2 and "intake_middle" in done.stderr, done.stderr
    past = tmp_path / "past.json"  # a file's cycles count from its cycle 1: a change before cycle 2 is in the past
    past.write_text(json.dumps({"cycles": 6, "strategy": "hcci-recompression",
                                "changes": [{"cycle": 0, "valves": ["intake_front"], "set": {"lift_mm": 3.0}}]}))
    done = ffva_run("--scenario", str(past), "--api", url, "--token", TOKEN)
    assert done.returncode == 2 and "changes[0].cycle must be an integer in 2..6, got 0" in done.stderr, done.stderr
    slow = tmp_path / "slow.json"
    slow.write_text(json.dumps({"cycles": 6, "strategy": "hcci-recompression",
                                "changes": [{"cycle": 3, "valves": ["intake_front"], "set": {"ramp_ms": 40.0}}]}))
    done = ffva_run("--scenario", str(slow), "--api", url, "--token", TOKEN)
    # judged by the stack's API (a dry run of every write before the first): its 422 and violations shown
    assert done.returncode == 2 and "the stack refused it: 422 invalid" in done.stderr, done.stderr
    assert "ramp 40 ms outside" in done.stderr and "nothing was written" in done.stderr, done.stderr
    done = ffva_run("--scenario", "steady", "--api", url, "--token", "wrong")
    assert done.returncode == 2 and "401 unauthorized" in done.stderr, done.stderr
    done = ffva_run("--scenario", "steady", "--api", f"http://127.0.0.1:{free_port()}", timeout_s=60.0)
    assert done.returncode == 3 and "not there" in done.stderr, done.stderr
    assert client.strategy_schedule().changes == [] and client.rig().strategy == before.strategy


def test_ctrl_c_takes_back_what_it_scheduled_and_has_not_started(up):
    url, client, proc, _ = up
    run = subprocess.Popen([sys.executable, "-m", "ffva_service.tools.cli", "run", "--scenario", "mode-switch",
                            "--api", url, "--token", TOKEN], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, env=project_env())
    try:
        wait_until(lambda: len(client.strategy_schedule().changes) >= 2, 60, "the run's changes scheduled")
        run.send_signal(signal.SIGINT)
        out, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
    print(err[-1500:])
    assert run.returncode == 130 and "taken back" in err and "cancelled" in err, err
    assert client.strategy_schedule().changes == []
    time.sleep(0.5)
    assert client.emulator().speed.breakpoints[-1][1] == 1000.0  # the speed put back

"""A scenario's checks: parsed and refused as data, judged on any list of cycle summaries, and the
exit status and output of `ffva simulate` with checks that pass and one that must fail."""
import json
import subprocess
import sys

import pytest

from conftest import REPO_ROOT
from ffva_service.rig import VALVE_NAMES
from ffva_service.tools.checks import (Check, checks_from_spec, describe_result, evaluate_checks, failed_checks,
                                       limits_by_cycle)
from ffva_service.tools.scenarios import builtin_scenarios
from ffva_service.tools.simulate import ScenarioError, load_scenario, scenario_from_dict


def _rows(n: int, error_mm=lambda c: 0.01 * c) -> list[dict]:
    return [{"cycle": c, "valves": {v: {"max_abs_error_mm": error_mm(c), "close_error_deg": None, "valid": True}
                                    for v in VALVE_NAMES}} for c in range(1, n + 1)]


def _one(check: Check, cycles, changes=()) -> dict:
    return evaluate_checks([check], cycles, list(changes))[0]


def test_a_check_holds_every_valve_of_each_cycle_of_its_span():
    rows = _rows(12)
    rows[8]["valves"]["intake_rear"]["max_abs_error_mm"] = -0.5  # cycle 9: the worst valve, by its magnitude
    r = _one(Check("after", "max_abs_error_mm", 0.2, 8, 10, reference="Fig. 9"), rows)
    assert r["cycles"] == [8, 10] and r["worst"] == 0.5 and (r["worst_cycle"], r["worst_valve"]) == (9, "intake_rear")
    assert not r["passed"]
    assert r["failures"] == [{"cycle": 9, "valve": "intake_rear", "value": -0.5, "reason": "over the limit"}]
    assert describe_result(r) == ("check 'after' (Fig. 9): |max_abs_error_mm| <= 0.2 mm, all valves, cycles 8-10: "
                                  "worst 0.500 mm (cycle 9, intake_rear): FAILED in 1 cycle: 9 (intake_rear -0.500 mm)")
    # named valves only: the others' figures are not held
    r = _one(Check("others", "max_abs_error_mm", 0.2, 8, 10, valves=("intake_front", "exhaust_rear")), rows)
    assert r["passed"] and r["worst"] == pytest.approx(0.10) and r["valves"] == ["intake_front", "exhaust_rear"]
    # to the run's end
    r = _one(Check("late", "max_abs_error_mm", 0.2, 11), rows)
    assert r["passed"] and r["cycles"] == [11, 12] and r["worst"] == pytest.approx(0.12)
    assert describe_result(r) == ("check 'late': |max_abs_error_mm| <= 0.2 mm, all valves, cycles 11-12: "
                                  "worst 0.120 mm (cycle 12, intake_front): passed")
    # a valve not valid fails the check in that cycle (its figure is unknown, never taken as 0.0 mm)
    rows[10]["valves"]["exhaust_rear"] = {"max_abs_error_mm": None, "close_error_deg": None, "valid": False}
    r = _one(Check("late", "max_abs_error_mm", 0.2, 10), rows)
    assert not r["passed"] and r["worst"] == pytest.approx(0.12)
    assert r["failures"] == [{"cycle": 11, "valve": "exhaust_rear", "value": None, "reason": "not valid"}]
    assert _one(Check("late", "max_abs_error_mm", 0.2, 10, valves=("intake_front",)), rows)["passed"]
    # a figure no valve has in the whole span is no check at all: it fails, saying so
    r = _one(Check("angle", "close_error_deg", 1.0, 1, 10), rows)
    assert not r["passed"] and r["worst"] is None and r["unit"] == "deg"
    assert r["failures"] == [{"cycle": None, "valve": None, "value": None,
                              "reason": "no valve has a close_error_deg in cycles 1-10"}]
    # a figure some valves lack (a valve without events has no closing angle) is held on the others
    for row in rows:
        row["valves"]["intake_front"]["close_error_deg"] = -0.4
    assert _one(Check("angle", "close_error_deg", 1.0, 1, 10), rows)["passed"]


def test_spans_after_a_change_and_cycles_not_run():
    rows = _rows(20, lambda c: 0.3 if c in (8, 14) else 0.02)
    changes = [{"cycle": 8, "change": "a"}, {"cycle": 14, "change": "b"}]
    step = Check("step cycle", "max_abs_error_mm", 0.1, 0, 0, after_change=2)
    after = Check("after", "max_abs_error_mm", 0.05, 1, None, after_change=1)
    before = Check("before", "max_abs_error_mm", 0.05, -2, -1, after_change=2)
    r1, r2, r3 = evaluate_checks([step, after, before], rows, changes)
    assert r1["cycles"] == [14, 14] and r1["failures"] == [{"cycle": 14, "valve": v, "value": 0.3, "reason": "over the limit"}
                                                            for v in VALVE_NAMES]
    assert r2["cycles"] == [9, 20] and [f["cycle"] for f in r2["failures"]] == [14] * 4
    assert r3["cycles"] == [12, 13] and r3["passed"]
    # the same checks on a run whose changes took effect elsewhere: the spans follow them
    moved = [{"cycle": 9}, {"cycle": 15}]
    assert [r["cycles"] for r in evaluate_checks([step, after, before], rows, moved)] == [[15, 15], [10, 20], [13, 14]]
    # a change that did not take effect, and cycles of the span that were not run (a run cut short)
    r = _one(step, rows, [{"cycle": 8}, {"cycle": None}])
    assert r["cycles"] == [None, None] and r["failures"][0]["reason"] == "change 2 did not take effect"
    assert _one(step, rows, [{"cycle": 8}])["failures"][0]["reason"] == "change 2 did not take effect"
    r = _one(Check("span", "max_abs_error_mm", 0.05, 9, 12), rows[:10])
    assert r["failures"] == [{"cycle": None, "valve": None, "value": None, "reason": "cycles 11-12 not run"}]
    assert describe_result(r).endswith("worst 0.020 mm (cycle 9, intake_front): FAILED: cycles 11-12 not run")
    assert _one(Check("span", "max_abs_error_mm", 0.05, 14, 14), rows[:10])["failures"][0]["reason"] == "cycle 14 not run"
    assert _one(Check("span", "max_abs_error_mm", 0.05, 14, 16), rows[:10])["failures"][0]["reason"] == "cycles 14-16 not run"
    gap = rows[:7] + rows[8:10]  # cycle 8's summary lost
    r = _one(Check("span", "max_abs_error_mm", 0.05, 6, 10), gap)
    assert r["failures"] == [{"cycle": 8, "valve": None, "value": None, "reason": "not run"}]
    r = _one(Check("end", "max_abs_error_mm", 0.05, 15), rows[:10])
    assert r["cycles"] == [15, 10]
    assert r["failures"] == [{"cycle": None, "valve": None, "value": None, "reason": "no cycle from 15 on was run"}]
    assert not _one(Check("empty", "max_abs_error_mm", 0.05, 1), [])["passed"]


def test_the_builtins_carry_their_paper_checks_as_data():
    names = {n: [c["name"] for c in d["checks"]] for n, d in builtin_scenarios().items()}
    assert names == {"steady": ["settled"], "lift-step": ["settled", "step cycle", "after step"],
                     "duration-step": ["settled", "after step"], "phase-step": ["settled", "after step"],
                     "speed-transient": ["settled", "ramp", "closing angle"],
                     "mode-switch": ["settled", "after switch", "after return", "return cycle"]}
    lift = load_scenario("lift-step")
    assert lift.check("step cycle") == Check("step cycle", "max_abs_error_mm", 0.6, 0, 0, 1, None, "Fig. 9")
    with pytest.raises(KeyError, match="no check 'none'; checks are settled, step cycle, after step"):
        lift.check("none")
    # the report's per-cycle limits: where two overlap, the one listed last
    speed = load_scenario("speed-transient")
    assert limits_by_cycle(speed.checks, [], 40) == {c: 0.1 for c in range(6, 41)}
    assert limits_by_cycle(speed.checks, [], 40, "close_error_deg") == {c: 1.0 for c in range(6, 41)}
    assert limits_by_cycle(lift.checks, [8], 14) == {6: 0.05, 7: 0.05, 8: 0.6, **{c: 0.05 for c in range(10, 15)}}
    switch = load_scenario("mode-switch")
    assert limits_by_cycle(switch.checks, [8, 14], 20) == {6: 0.05, 7: 0.05, 11: 0.3, 12: 0.3, 13: 0.3, 14: 0.1,
                                                           17: 0.3, 18: 0.3, 19: 0.3, 20: 0.3}
    # a run shortened to before the span (as `ffva bench` and the prediction tests shorten steady) is
    # not refused: the check fails when judged
    short = scenario_from_dict({**builtin_scenarios()["steady"], "cycles": 4}, "steady")
    assert failed_checks(evaluate_checks(short.checks, _rows(4), [])) == [
        "check 'settled' (Figs. 9-14): |max_abs_error_mm| <= 0.05 mm, all valves, cycles from 6: worst no value: "
        "FAILED: no cycle from 6 on was run"]
    # a check as data and back
    for sc in (lift, speed, switch):
        assert checks_from_spec([c.to_dict() for c in sc.checks], [c.cycle for c in sc.changes]) == sc.checks
    # judged on a made-up run of lift-step
    rows = _rows(14, lambda c: 0.02)
    rows[8]["valves"]["exhaust_front"]["max_abs_error_mm"] = 0.7  # cycle 9: no check holds it
    rows[9]["valves"]["exhaust_front"]["max_abs_error_mm"] = 0.06  # cycle 10
    rows[11]["valves"]["intake_rear"] = {"max_abs_error_mm": None, "close_error_deg": None, "valid": False}  # 12
    results = evaluate_checks(lift.checks, rows, [{"cycle": 8}])
    assert [r["passed"] for r in results] == [True, True, False]
    assert failed_checks(results) == [
        "check 'after step' (Fig. 9): |max_abs_error_mm| <= 0.05 mm, all valves, cycles 10-14: worst 0.060 mm "
        "(cycle 10, exhaust_front): FAILED in 2 cycles: 10 (exhaust_front 0.060 mm); 12 (intake_rear not valid)"]


GOOD = {"cycles": 9, "strategy": "hcci-recompression",
        "changes": [{"cycle": 4, "valves": ["exhaust_front"], "set": {"lift_mm": 3.5}}],
        "checks": [{"name": "settled", "figure": "max_abs_error_mm", "limit": 0.05, "cycles": {"from": 6}}]}


@pytest.mark.parametrize("check, message", [
    ({"figure": "max_abs_error_mm", "limit": 0.1}, r"checks\[0\]: 'name' is required"),
    ({"name": "a", "figure": "max_error", "limit": 0.1},
     r"checks\[0\] \('a'\): unknown figure 'max_error'; figures are max_abs_error_mm, rms_error_mm, peak_lift_mm, "
     r"open_error_deg, close_error_deg, seat_velocity_m_s, max_abs_error_true_mm"),
    ({"name": "a", "limit": 0.1}, r"checks\[0\] \('a'\): unknown figure None"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0}, r"\('a'\): limit must be a positive number, got 0"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": -0.1}, "limit must be a positive number, got -0.1"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": "0.1"}, "limit must be a positive number, got '0.1'"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "cycles": {"from": 7, "to": 6}},
     r"\('a'\).cycles: from 7 > to 6"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "cycles": {"from": 0}},
     r"cycles.from must be a cycle >= 1 \(cycles count from 1\), got 0"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "cycles": {"to": 6}}, r"cycles: 'from' is required"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "cycles": {"after_change": 2, "from": 1}},
     r"cycles.after_change: 2, but the scenario has 1 change\(s\) \(numbered from 1\)"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "cycles": {"after_change": 0, "from": 1}},
     r"cycles.after_change: 0, but the scenario has 1 change"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "cycles": {"after_change": 1, "from": -4}},
     r"cycles: from -4 after change 1 \(cycle 4\) is before cycle 1"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "cycles": {"from": 1.5}}, "cycles.from must be an integer"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "cycles": {"from": 8, "to": 10}},
     r"\('a'\).cycles: to cycle 10 is past the scenario's 9 cycles"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "cycles": {"after_change": 1, "from": 1, "to": 6}},
     r"cycles: to cycle 10 is past the scenario's 9 cycles"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "cycles": {"from": 1, "until": 3}},
     r"cycles: unknown key\(s\) until; keys are after_change, from, to"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "valves": ["intake_middle"]},
     r"\('a'\).valves: unknown valve\(s\) 'intake_middle'; valves are intake_front, intake_rear, exhaust_front, exhaust_rear"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "valves": "exhaust_front"},
     r"valves must be \"all\" or a non-empty list of valve names, got 'exhaust_front'"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "valves": []}, "valves must be \"all\" or a non-empty list"),
    ({"name": "a", "figure": "max_abs_error_mm", "limit": 0.1, "bound": 0.1},
     r"checks\[0\]: unknown key\(s\) bound; keys are cycles, figure, limit, name, reference, valves"),
    ("settled", r"checks\[0\] must be an object"),
])
def test_bad_checks_are_refused_naming_the_check(check, message):
    with pytest.raises(ScenarioError, match=message):
        scenario_from_dict({**GOOD, "checks": [check]}, "x")


def test_checks_must_be_a_list_of_distinct_names():
    scenario_from_dict(GOOD, "x")
    with pytest.raises(ScenarioError, match="checks must be a list"):
        scenario_from_dict({**GOOD, "checks": GOOD["checks"][0]}, "x")
    with pytest.raises(ScenarioError, match=r"checks\[1\]: name 'settled' is used twice"):
        scenario_from_dict({**GOOD, "checks": GOOD["checks"] * 2}, "x")


# ---------------------------------------------------------------------------------------- ffva simulate
# A cold start, then an LVDT offset of 0.3 mm on intake_front from cycle 5: the controller tracks the
# reading it is given (the LVDT error is back within 0.05 mm by cycle 6), so the true piston position of
# that valve is 0.3 mm off and the check on it must fail. Measured (seeded, deterministic): cycles 7-9,
# LVDT error worst 0.030 mm; true error of intake_front 0.317-0.323 mm, of the others at most 0.024 mm.
OFFSET = {"cycles": 9, "strategy": "hcci-recompression",
          "faults": [{"cycle": 5, "set": {"lvdt_offset_mm": [0.3, 0, 0, 0]}}],
          "checks": [{"name": "settled", "figure": "max_abs_error_mm", "limit": 0.05, "cycles": {"from": 7}},
                     {"name": "true position others", "figure": "max_abs_error_true_mm", "limit": 0.1,
                      "cycles": {"from": 7}, "valves": ["intake_rear", "exhaust_front", "exhaust_rear"]}]}
TRUE_POSITION = {"name": "true position", "figure": "max_abs_error_true_mm", "limit": 0.1, "cycles": {"from": 7},
                 "reference": "LVDT offset"}


def _simulate(path, *args):
    return subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "simulate", "--scenario", str(path), *args],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=180)


def test_simulate_exits_0_when_every_check_passes_and_1_naming_the_one_that_failed(tmp_path):
    path = tmp_path / "offset.json"
    path.write_text(json.dumps(OFFSET))
    proc = _simulate(path, "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["passed"] is True and [c["name"] for c in out["checks"]] == ["settled", "true position others"]
    settled = out["checks"][0]
    assert settled["cycles"] == [7, 9] and settled["failures"] == [] and 0.01 < settled["worst"] <= 0.05
    assert "check 'settled': |max_abs_error_mm| <= 0.05 mm, all valves, cycles 7-9: worst" in proc.stderr
    assert "checks: 2 passed, 0 failed" in proc.stderr

    path.write_text(json.dumps({**OFFSET, "checks": OFFSET["checks"] + [TRUE_POSITION]}))
    proc = _simulate(path, "--json")
    assert proc.returncode == 1, proc.stderr
    out = json.loads(proc.stdout)
    assert out["passed"] is False and [c["passed"] for c in out["checks"]] == [True, True, False]
    failed = out["checks"][2]
    assert {f["cycle"] for f in failed["failures"]} == {7, 8, 9}
    assert {(f["valve"], f["reason"]) for f in failed["failures"]} == {("intake_front", "over the limit")}
    assert all(0.25 < f["value"] < 0.35 for f in failed["failures"])
    assert failed["worst"] == max(f["value"] for f in failed["failures"]) and failed["worst_valve"] == "intake_front"
    assert "check 'true position' (LVDT offset): |max_abs_error_true_mm| <= 0.1 mm, all valves, cycles 7-9: worst" in proc.stderr
    assert "FAILED in 3 cycles: 7 (intake_front 0." in proc.stderr and "checks: 2 passed, 1 failed" in proc.stderr

    proc = _simulate(path)  # the table: the checks after it, on stdout
    assert proc.returncode == 1, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[-1] == "checks: 2 passed, 1 failed"
    assert lines[-2].startswith("check 'true position' (LVDT offset): ") and ": FAILED in 3 cycles: " in lines[-2]


def test_simulate_refuses_a_bad_check_with_exit_2(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**OFFSET, "checks": [{**TRUE_POSITION, "valves": ["intake"]}]}))
    proc = _simulate(path, "--json")
    assert proc.returncode == 2 and proc.stdout == ""
    assert "ffva simulate: checks[0] ('true position').valves: unknown valve(s) 'intake'" in proc.stderr

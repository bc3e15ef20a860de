"""Offline simulation of the paper's transients: the bounds of the controller issue, measured on the
nonlinear emulator with noise, nominal and with the plant 10 % off the controller's model."""
import json
import subprocess
import sys

import pytest

from ffva_service.rig import VALVE_NAMES
from ffva_service.tools.checks import failed_checks
from ffva_service.tools.cycle_figures import worst
from ffva_service.tools.scenarios import builtin_scenarios
from ffva_service.tools.simulate import ScenarioError, load_scenario, run, scenario_from_dict
from plant_emulator.params import TEN_PERCENT_OFF


@pytest.fixture(scope="module")
def nominal_runs():
    return {name: run(load_scenario(name)) for name in builtin_scenarios()}


@pytest.mark.parametrize("name", list(builtin_scenarios()))
def test_builtin_scenario_meets_the_paper_bounds(nominal_runs, name):
    out = nominal_runs[name]
    assert len(out["cycles"]) == load_scenario(name).cycles
    assert [c["name"] for c in out["checks"]] == [c["name"] for c in builtin_scenarios()[name]["checks"]]
    assert failed_checks(out["checks"]) == [] and out["passed"] is True


def test_lift_step_cycle_beats_the_paper(nominal_runs):
    """The paper relearns after a lift step (0.6 mm in the step cycle); the lift-scaled memory does not."""
    out = nominal_runs["lift-step"]
    step = out["changes"][0]["cycle"]
    row = next(r for r in out["cycles"] if r["cycle"] == step)
    before = next(r for r in out["cycles"] if r["cycle"] == step - 1)
    assert worst(row) <= 0.15
    for valve in ("exhaust_front", "exhaust_rear"):  # the step took effect in that very cycle
        assert before["valves"][valve]["peak_lift_mm"] > 5.3
        assert row["valves"][valve]["peak_lift_mm"] < 3.2


def test_mode_switch_returns_to_a_learned_memory(nominal_runs):
    out = nominal_runs["mode-switch"]
    first, back = (c["cycle"] for c in out["changes"])
    rows = {r["cycle"]: r for r in out["cycles"]}
    # The new exhaust shape starts cold (its memory is learned over the next cycles) ...
    assert worst(rows[first]) > 3 * worst(rows[back])
    # ... the way back finds the recompression memories: no relearning transient.
    assert worst(rows[back]) <= 0.1


@pytest.mark.parametrize("direction", list(TEN_PERCENT_OFF))
@pytest.mark.parametrize("name", list(builtin_scenarios()))
def test_bounds_hold_with_the_plant_ten_percent_off_the_model(name, direction):
    data = dict(builtin_scenarios()[name])
    data["plant"] = TEN_PERCENT_OFF[direction]
    out = run(scenario_from_dict(data, name))
    assert failed_checks(out["checks"]) == []


def test_same_seed_same_figures_other_seed_other_noise():
    sc = load_scenario("steady")
    a, b = run(sc), run(sc)
    assert a["cycles"] == b["cycles"]
    c = run(sc, seed=sc.seed + 1)
    assert c["cycles"] != a["cycles"]


def test_scenario_files_and_refusals(tmp_path):
    good = {"cycles": 3, "seed": 4, "rpm": [[1, 1200], [3, 1300]], "strategy": "si-conventional",
            "changes": [{"cycle": 2, "valves": ["intake_front"], "set": {"lift_mm": 6.0}}],
            "plant": {"exhaust_rear": {"moving_mass_kg": "x1.05"}}}
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(good))
    sc = load_scenario(str(path))
    assert sc.name == "mine" and sc.cycles == 3 and sc.changes[0].strategy.valves["intake_front"][0].lift_mm == 6.0
    cases = [
        ({**good, "cycles": 0}, "cycles must be an integer in 1"),
        ({**good, "rpm": [[1, 5000]]}, "outside the rig's 600..3000 rpm"),
        ({**good, "strategy": "no-such"}, "unknown preset 'no-such'"),
        ({**good, "changes": [{"cycle": 2, "valves": ["exhaust_front"], "set": {"lift_mm": 11.0}}]},
         r"changes\[0\]: exhaust_front event 0: peak velocity"),
        ({**good, "changes": [{"cycle": 2, "valves": ["intake_front"], "set": {"lift": 6.0}}]}, "unknown field"),
        ({**good, "plant": {"all": {"mass": 1}}}, "plant: unknown actuator parameter"),
        ({**good, "extra": 1}, "unknown key"),
        ({**good, "faults": [{"cycle": 2, "set": {"stuck": True}}]}, r"faults\[0\].set: unknown fault\(s\) stuck"),
        ({**good, "faults": [{"cycle": 2, "set": {"supply_sag_bar": 200}}]}, r"supply_sag_bar must be a number in \[0, 150\]"),
        ({**good, "faults": [{"cycle": 2, "set": {"lvdt_stuck": [True]}}]}, "lvdt_stuck must be 4 booleans"),
        ({**good, "faults": [{"cycle": 3, "set": {}}, {"cycle": 2, "set": {}}]}, "faults must come in increasing cycles"),
        ({**good, "faults": [{"cycle": 9, "set": {}}]}, r"faults\[0\].cycle must be an integer in 1..3"),
        ({**good, "faults": {"cycle": 2}}, "faults must be a list"),
    ]
    for data, message in cases:
        with pytest.raises(ScenarioError, match=message):
            scenario_from_dict(data, "x")
    with pytest.raises(ScenarioError, match="no built-in scenario or file"):
        load_scenario(str(tmp_path / "missing.json"))


def test_cli_refuses_an_infeasible_scenario_with_exit_2_and_prints_json(tmp_path):
    bad = {"cycles": 2, "strategy": {"valves": {v: [{"open_deg": 300, "close_deg": 330, "lift_mm": 5, "ramp_ms": 4}]
                                                 for v in VALVE_NAMES}}}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "simulate", "--scenario", str(path), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "does not fit at 3000 rpm" in proc.stderr and proc.stdout == ""
    ok = {"cycles": 2, "strategy": "hcci-recompression"}
    path.write_text(json.dumps(ok))
    proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "simulate", "--scenario", str(path), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert {"scenario", "fs_hz", "changes", "cycles", "checks", "passed", "wall_s", "realtime_factor"} <= set(out)
    assert out["checks"] == [] and out["passed"] is True and "checks:" not in proc.stderr  # no checks: nothing to fail
    assert [r["cycle"] for r in out["cycles"]] == [1, 2]
    fields = {"max_abs_error_mm", "max_abs_error_true_mm", "rms_error_mm", "peak_lift_mm", "open_error_deg",
              "close_error_deg", "seat_velocity_m_s", "valid"}
    assert all(set(r["valves"][v]) == fields for r in out["cycles"] for v in VALVE_NAMES)


# A scenario that leaves the fused loop's quiet ticks every way the plant can: a stuck LVDT (a valve
# fault), an LVDT offset, a supply sag (supply_low, and a supply that is not settled), dropped commands
# and samples (random draws each tick), all cleared again before the end.
FAULTY = {"cycles": 14, "strategy": "hcci-recompression", "rpm": [[1, 1000], [14, 1300]],
          "faults": [{"cycle": 5, "set": {"lvdt_stuck": [False, True, False, False]}},
                     {"cycle": 6, "set": {"lvdt_stuck": [False] * 4, "lvdt_offset_mm": [0.3, 0, 0, 0]}},
                     {"cycle": 8, "set": {"lvdt_offset_mm": [0, 0, 0, 0], "supply_sag_bar": 60}},
                     {"cycle": 10, "set": {"supply_sag_bar": 0, "drop_command_frac": 0.2, "drop_sample_frac": 0.1}},
                     {"cycle": 11, "set": {"drop_command_frac": 0, "drop_sample_frac": 0}}]}


@pytest.mark.parametrize("name", list(builtin_scenarios()))
def test_the_fused_loop_gives_the_step_by_step_figures_bit_for_bit(nominal_runs, name):
    fused = nominal_runs[name]
    plain = run(load_scenario(name), fused=False)
    assert plain["fused_ticks"] == 0 and fused["ticks"] == plain["ticks"]
    assert fused["fused_ticks"] >= 0.95 * fused["ticks"]  # 98.9-99.2 % measured: the comparison means something
    assert fused["cycles"] == plain["cycles"]
    assert fused["counters"] == plain["counters"] and fused["plant_counters"] == plain["plant_counters"]


def test_the_fused_loop_leaves_and_rejoins_around_every_plant_fault():
    sc = scenario_from_dict(FAULTY, "faulty")
    fused, plain = run(sc), run(sc, fused=False)
    assert fused["cycles"] == plain["cycles"] and fused["counters"] == plain["counters"]
    assert fused["plant_counters"] == plain["plant_counters"]
    assert fused["plant_counters"]["commands_dropped"] > 50 and fused["plant_counters"]["samples_dropped"] > 20
    faults = {r["cycle"]: r["faults"] for r in fused["cycles"]}
    assert "intake_rear:lvdt_stuck" in faults[5] and "supply_low" in faults[8] and faults[14] == []
    assert 0.3 * fused["ticks"] < fused["fused_ticks"] < 0.8 * fused["ticks"]  # both ways taken, often
    assert worst(fused["cycles"][-1]) <= 0.05  # and back in bounds by itself

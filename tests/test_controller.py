"""The head controller as an object: configuration outside the tick, a tick that never raises,
faults that freeze learning, memories kept per ramp shape."""
import json
import math

import numpy as np
import pytest

from ffva_service import control_kernel as K
from ffva_service.controller import CYCLE_FIGURES, ControllerConfig, HeadController, fault_names
from ffva_service.data_dir import load_memory, save_memory
from ffva_service.memory import MemoryBank, MemoryKey
from ffva_service.rig import FAULT_COMMAND_LATE, FAULT_COMMAND_TIMEOUT, VALVE_NAMES, PlantSample
from ffva_service.strategy import StrategyError, ValveEvent, preset
from ffva_service.tools.cycle_figures import worst
from plant_emulator.engine import SpeedSchedule
from plant_emulator.plant import ValveHeadPlant


def run_cycles(controller, plant, sample, cycles, on_tick=None, on_step=None):
    """Step until `cycles` cycle summaries came out; returns (summaries, last sample). on_tick(status),
    on_step(status, command, info) see every tick."""
    summaries = []
    while len(summaries) < cycles:
        command, status = controller.step(sample, plant.dt)
        if on_tick:
            on_tick(status)
        sample, info = plant.step(command)
        if on_step:
            on_step(status, command, info)
        if status.cycle_summary:
            summaries.append(status.cycle_summary)
    return summaries, sample


def test_configuration_is_validated_outside_the_tick(rig_models):
    with pytest.raises(ValueError, match="servo_limit_v must lie in"):
        ControllerConfig(servo_limit_v=12.0)
    with pytest.raises(ValueError, match="pid_ki_per_s must be a non-negative number"):
        ControllerConfig(pid_ki_per_s=-1.0)
    with pytest.raises(ValueError, match="no design model for exhaust_rear"):
        HeadController({v: rig_models[v] for v in VALVE_NAMES[:3]}, preset("si-conventional"))
    with pytest.raises(ValueError, match="the controller runs at 20000 Hz"):
        HeadController(rig_models, preset("si-conventional"), ControllerConfig(fs_hz=20_000.0))
    bad = preset("si-conventional").with_lift(["intake_front"], 11.0)
    with pytest.raises(StrategyError, match="intake_front event 0: peak velocity"):
        HeadController(rig_models, bad)


def test_rejected_schedule_changes_nothing(rig_models, rig_params):
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=2)
    sample, _ = plant.reset()
    run_cycles(controller, plant, sample, 1)
    assert controller.schedule_strategy(preset("si-eivc")) == controller.cycle + 1
    pending = controller.pending
    for bad in (preset("si-eivc").with_lift(["exhaust_front"], 9.5),
                preset("si-eivc").with_event_changes(["intake_rear"], set={"close_deg": 60.0})):
        with pytest.raises(StrategyError):
            controller.schedule_strategy(bad)
        assert controller.pending == pending
    with pytest.raises(StrategyError, match="has already started"):
        controller.schedule_strategy(preset("si-eivc"), at_cycle=controller.cycle)
    assert controller.pending == pending


def test_the_tick_never_raises(rig_models):
    controller = HeadController(rig_models, preset("si-conventional"))
    nan = PlantSample(0, 0.0, 10.0, 0, (math.nan, 0.0, 0.0, 0.0), 206.8, 0)
    command, status = controller.step(nan, 1e-4)
    # the valve without a reading is driven to its seat (fault_retract_v), the others are untouched
    assert np.all(np.isfinite(command)) and command[0] == -ControllerConfig().fault_retract_v
    assert status.modes[0] == 0 and status.desired_mm[0] == ControllerConfig().limits.seat_level_mm
    assert "intake_front:lvdt_out_of_range" in fault_names(status.faults) and status.learning_frozen
    garbage = PlantSample(1, 0.0, "x", 0, (0.0, 0.0), 206.8, 0)  # wrong types: handled, not raised
    command, status = controller.step(garbage, 1e-4)
    assert np.all(np.isfinite(command)) and np.all(np.abs(command) <= 2.0)
    assert "internal_error" in fault_names(status.faults)
    assert controller.counters["internal_errors"] == 1


@pytest.mark.parametrize("flag, name, run", [(FAULT_COMMAND_TIMEOUT, "plant_command_timeout", 1),
                                             (FAULT_COMMAND_LATE, "plant_command_late", 21)])
def test_a_plant_not_applying_the_law_freezes_learning_while_it_says_so(rig_models, rig_params, flag, name, run):
    # a watchdog, or a run of late ticks (real time: an old prediction or none played) longer than the
    # 20 tolerated (2 ms at 10 kHz): the segments running are not learned, and the flag clears with the
    # next sample without it (a timeout's 30 ms later: tests/test_learning_guard.py)
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=4)
    sample, _ = plant.reset()
    _, sample = run_cycles(controller, plant, sample, 2)
    learned = controller.counters["segments_learned"]
    flagged = []
    for k in range(2400):  # two cycles, a run of `run` samples flagged every 50th tick
        command, status = controller.step(sample._replace(fault_flags=flag) if k % 50 < run else sample, plant.dt)
        if k % 50 == run - 1:
            assert status.learning_frozen and name in fault_names(status.faults)
        elif k % 50 < run - 1:
            assert not status.learning_frozen and not status.faults, (k, fault_names(status.faults))
        if status.cycle_summary:
            flagged.append(status.cycle_summary)
        sample, _ = plant.step(command)
    assert len(flagged) == 2 and all(name in s["faults"] for s in flagged)
    assert controller.counters["late_ticks_tolerated"] == (2400 // 50 * 20 if flag == FAULT_COMMAND_LATE else 0)
    assert controller.counters["segments_learned"] == learned  # every segment saw a flagged tick
    summaries, _ = run_cycles(controller, plant, sample, 3)
    assert summaries[-1]["faults"] == [] and controller.counters["segments_learned"] > learned


def test_memories_per_ramp_shape_scaled_with_lift(rig_models, rig_params):
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=4)
    sample, _ = plant.reset()
    _, sample = run_cycles(controller, plant, sample, 3)
    keys = controller.memory.keys()
    opening = MemoryKey.of("exhaust_front", 0, "open", 41, 4.0)
    assert opening in keys and MemoryKey.of("exhaust_front", 0, "close", 41, 4.0) in keys
    # A lift change keeps the ramp: the first segment at 3 mm plays the 4 mm correction, scaled.
    effective = controller.schedule_strategy(controller.strategy.with_lift(["exhaust_front", "exhaust_rear"], 3.0))
    played = []

    def watch(status):
        if status.cycle >= effective and status.modes[2] == K.MODE_OPENING and not played:
            played.append(controller._kernel.seg_corr[2, 0, :61].copy())

    summaries, sample = run_cycles(controller, plant, sample, 3, on_tick=watch)
    before = controller.memory.get(opening)  # not learned since: no 4 mm opening ran after the change
    seat = controller.config.limits.seat_level_mm
    assert np.allclose(played[0], before * (3.0 - seat), atol=1e-12)
    assert MemoryKey.of("exhaust_front", 0, "open", 41, 3.0) in controller.memory.keys()
    assert controller.memory.get(opening) is not None  # the 4 mm memory is kept for a way back


def test_memory_bank_persists_atomically(tmp_path):
    bank = MemoryBank()
    key = MemoryKey.of("intake_rear", 1, "close", 50, 7.25)
    bank.put(key, np.linspace(0, 1, 70))
    path = tmp_path / "memory.json"
    save_memory(bank, path)
    loaded = load_memory(path)
    assert loaded.keys() == [key] and np.array_equal(loaded.get(key), bank.get(key))
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(ValueError, match="refusing non-finite values"):
        bank.put(key, np.array([0.0, math.nan]))
    assert np.array_equal(bank.get(key), np.linspace(0, 1, 70))  # unchanged
    path.write_text('{"schema": "ffva.memory_bank/1", "memories": {"a/b": [1]}}')
    with pytest.raises(ValueError, match="must read valve/event/direction"):
        load_memory(path)


def test_deactivated_valve_stays_seated_and_others_run(rig_models, rig_params):
    strategy = preset("si-conventional").with_valves({"intake_rear": []})
    controller = HeadController(rig_models, strategy)
    plant = ValveHeadPlant(rig_params, seed=5, speed=SpeedSchedule.constant(1500))
    sample, _ = plant.reset()
    summaries, _ = run_cycles(controller, plant, sample, 4)
    last = summaries[-1]["valves"]
    assert last["intake_rear"]["peak_lift_mm"] < 0.05 and last["intake_rear"]["open_error_deg"] is None
    assert last["intake_front"]["peak_lift_mm"] > 6.5
    assert summaries[-1]["rpm_mean"] == pytest.approx(1500, rel=0.01)


def test_a_valve_that_did_not_run_its_events_has_no_valid_figures(rig_models, rig_params):
    """A controller started after the cycle's openings (the crank at 600 deg): its first cycle's figures
    would be those of seated valves, 0 mm from their seat level. Not valid, and no fault."""
    plant = ValveHeadPlant(rig_params, seed=4)
    sample, _ = plant.reset()
    while sample.crank_deg < 600.0:
        sample, _ = plant.step(np.zeros(4))
    controller = HeadController(rig_models, preset("hcci-recompression"))
    summaries, _ = run_cycles(controller, plant, sample, 3)
    first = summaries[0]
    assert first["cycle"] == 1 and first["faults"] == [] and not any(f["valid"] for f in first["valves"].values()), first
    assert worst(first) is None and first["valves"]["intake_front"]["max_abs_error_mm"] is None
    assert all(f["valid"] for s in summaries[1:] for f in s["valves"].values())


def test_events_wrapping_past_720_and_two_events_per_valve(rig_models, rig_params):
    controller = HeadController(rig_models, preset("hcci-rebreathing"))
    plant = ValveHeadPlant(rig_params, seed=6)
    sample, _ = plant.reset()
    summaries, _ = run_cycles(controller, plant, sample, 6)
    for s in summaries[4:]:
        for valve in VALVE_NAMES:
            assert s["valves"][valve]["max_abs_error_mm"] < 0.08, (s["cycle"], valve)
            assert abs(s["valves"][valve]["close_error_deg"]) < 1.0
    assert controller.counters["missed_openings"] == 0
    assert MemoryKey.of("exhaust_rear", 1, "open", 52, 6.5) in controller.memory.keys()
    assert ValveEvent(720.0, 950.0, 6.0, 5.0).open_deg == 0.0  # the intake event wraps past 720


def test_lift_above_the_piston_envelope_is_flagged(rig_models, rig_params):
    """An LVDT reading 7 mm high puts the seated valve near TDC above the piston envelope."""
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=7)
    sample, _ = plant.reset()
    _, sample = run_cycles(controller, plant, sample, 2)
    plant.set_faults(lvdt_offset_mm=(7.0, 0.0, 0.0, 0.0))
    seen = set()
    retracting = []

    def on_step(status, command, info):
        if "intake_front:lift_above_piston_envelope" in fault_names(status.faults):
            retracting.append(float(command[0]))
    summaries, _ = run_cycles(controller, plant, sample, 1, on_tick=lambda s: seen.update(fault_names(s.faults)),
                              on_step=on_step)
    assert "intake_front:lift_above_piston_envelope" in seen
    assert retracting and all(c <= -ControllerConfig().fault_retract_v for c in retracting)  # driven to its seat
    assert not any(name.startswith("intake_rear") for name in seen)
    # it did not track in that cycle: its figures are not valid, the others' are
    assert summaries[0]["valves"]["intake_front"] == {**dict.fromkeys(CYCLE_FIGURES), "valid": False}
    assert all(summaries[0]["valves"][v]["valid"] for v in VALVE_NAMES[1:]) and worst(summaries[0]) is None


def test_a_ramp_saturated_from_end_to_end_is_flagged_and_not_learned(rig_models, rig_params):
    controller = HeadController(rig_models, preset("hcci-recompression"), ControllerConfig(servo_limit_v=0.05))
    plant = ValveHeadPlant(rig_params, seed=8)
    sample, _ = plant.reset()
    seen = set()
    summaries, _ = run_cycles(controller, plant, sample, 2, on_tick=lambda s: seen.update(fault_names(s.faults)))
    assert {f"{v}:command_saturated" for v in VALVE_NAMES} <= seen
    assert controller.counters["segments_learned"] == 0 and controller.counters["segments_not_learned"] > 0
    assert len(controller.memory) == 0


def test_integrators_round_trip_and_bad_files_change_nothing(rig_models, rig_params):
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=5)
    sample, _ = plant.reset()
    run_cycles(controller, plant, sample, 4)
    saved = controller.integrators()
    lifts = {v: e["lift_mm"] for v, e in saved["valves"].items()}
    assert all(len(x) == 1 for x in lifts.values())  # one event per valve in this preset
    assert max(abs(x["0"]) for x in lifts.values()) > 0.01  # held against the spring: not zero
    fresh = HeadController(rig_models, preset("hcci-recompression"))
    before = fresh.integrators()
    bad_cases = [
        ({"schema": "other", "valves": {}}, "schema must be"),
        ({**saved, "valves": {"intake_front": {"seat_mm": 50.0, "lift_mm": {}}}}, r"seat_mm is 50.0, not a number within \+-32"),
        ({**saved, "valves": {"intake_front": {"seat_mm": 0.0, "lift_mm": {"7": 0.1}}}}, "event index '7'"),
        ({**saved, "valves": {"nozzle": {"seat_mm": 0.0, "lift_mm": {}}}}, "bad entry for valve 'nozzle'"),
    ]
    for data, message in bad_cases:
        with pytest.raises(ValueError, match=message):
            fresh.restore_integrators(data)
        assert fresh.integrators() == before  # a refused file changes nothing
    assert fresh.restore_integrators(json.loads(json.dumps(saved))) == 8
    assert fresh.integrators() == saved
    sample, _ = plant.reset()
    fresh.step(sample, plant.dt)
    with pytest.raises(ValueError, match="before the first tick"):
        fresh.restore_integrators(saved)


def test_the_schedule_keeps_only_what_cycles_from_the_previous_one_on_use(rig_models, rig_params):
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=6)
    sample, _ = plant.reset()
    _, sample = run_cycles(controller, plant, sample, 2)
    names = ["si-eivc", "hcci-recompression"] * 4
    for name in names:  # one change per cycle, each scheduled for the next cycle
        cycle = controller.schedule_strategy(preset(name))
        _, sample = run_cycles(controller, plant, sample, 1)
        assert controller.strategy.name == name and controller.cycle >= cycle
    assert len(controller._schedule) <= 2, [(c, s.name) for c, s in controller._schedule]
    assert controller.strategy_for_cycle(controller.cycle - 1).name == names[-2]  # the previous cycle's is kept

"""The learning guard: a memory update that makes a segment much worse is rolled back, a ramp saturated
from end to end does not come again the next cycle, a memory that keeps failing is frozen with a fault
and plays no correction, stored memories the design models could not have learned are set aside at
start, a plant recovering from a fault (a supply sag, the watchdog's seating) is not learned on, and segments
that commands the plant dropped made worse are not held against their memories. In-process: the emulated
plant stepped with the controller, seeded."""
import dataclasses
import json

import numpy as np
import pytest

from ffva_service import control_kernel as K
from ffva_service.controller import (CFAULT_SUPPLY_LOW, MEMORY_PLAUSIBLE_RATIO, MISMATCH_BOUND, ROLLBACK_FACTOR,
                                     ROLLBACK_MARGIN_MM, ControllerConfig, HeadController)
from ffva_service.data_dir import DataDir
from ffva_service.memory import MemoryBank
from ffva_service.rig import VALVE_NAMES
from ffva_service.service import build_controller
from ffva_service.strategy import preset
from conftest import worst_mm
from ffva_service.tools.cycle_figures import worst
from ffva_service.tools.simulate import build, scenario_from_dict
from plant_emulator.linear_model import builtin_models, design_models
from plant_emulator.plant import ValveHeadPlant
from plant_emulator.server import emulator_plant
from test_controller import run_cycles


def learned(rig_models, rig_params, cycles: int = 10):
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=3)
    sample, _ = plant.reset()
    summaries, sample = run_cycles(controller, plant, sample, cycles)
    assert worst(summaries[-1]) < 0.05
    return controller, plant, sample


def corrupt_next_opening(controller: HeadController, valve: str, scale: float, cycles=None):
    """An on_tick hook: once the valve is closing (its opening's memory learned, its next opening not
    prepared yet), add scale x a 1.5-period sine (per mm of lift) to that opening's memory: once, or in
    each of `cycles` (cycle numbers)."""
    v = VALVE_NAMES.index(valve)
    key = next(k for k in controller.memory.keys() if k.valve == valve and k.direction == "open")
    done = []

    def on_tick(status):
        if status.modes[v] == K.MODE_CLOSING and (not done if cycles is None else
                                                   status.cycle in cycles and status.cycle not in [c for c, _ in done]):
            good = controller.memory.get(key)
            controller.memory.put(key, good + scale * np.sin(np.linspace(0.0, 3 * np.pi, good.size)))
            done.append((status.cycle, good))
    return on_tick, done


@pytest.mark.parametrize("scale, what", [(0.3, "worse"), (5.0, "saturated")])
def test_a_forced_bad_memory_is_rolled_back_to_the_good_one(rig_models, rig_params, scale, what):
    controller, plant, sample = learned(rig_models, rig_params)
    on_tick, done = corrupt_next_opening(controller, "intake_front", scale)
    summaries, sample = run_cycles(controller, plant, sample, 4, on_tick=on_tick)
    errors = [round(s["valves"]["intake_front"]["max_abs_error_mm"], 3) for s in summaries]
    faults = [s["faults"] for s in summaries]
    print(f"\nintake_front, a bad memory ({what}) played in the 2nd cycle (mm): {errors}, faults {faults}")
    # seeded: 0.3 -> 0.018, 1.237, 0.024, 0.022 mm; 5.0 -> 0.025, 6.326 (saturated), 0.022, 0.019 mm
    assert errors[1] > ROLLBACK_FACTOR * max(errors[0], 0.02) + ROLLBACK_MARGIN_MM, errors
    assert max(errors[2:]) < 0.05, errors
    assert controller.counters["rollbacks"] == 1 and controller.counters["memories_frozen"] == 0
    assert ("intake_front:command_saturated" in faults[1]) == (what == "saturated"), faults
    assert all(f == [] for f in faults[2:]), faults  # the saturation did not come again
    key = next(k for k in controller.memory.keys() if k.valve == "intake_front" and k.direction == "open")
    now = controller.memory.get(key)  # the best one it played (per mm), learned on since: not the bad one
    assert np.max(np.abs(now - done[0][1])) < 0.1 and np.max(np.abs(now - done[0][1])) < 0.2 * scale


def test_a_memory_that_keeps_failing_is_frozen_with_a_fault_and_a_reset_clears_it(rig_models, rig_params):
    """A bad update every other cycle (the replay in between is good again: the memory, not the plant):
    the third rollback without progress freezes the memory at no correction with learning_diverged."""
    controller, plant, sample = learned(rig_models, rig_params)
    first = controller.cycle
    on_tick, done = corrupt_next_opening(controller, "intake_front", 0.3, cycles={first, first + 2, first + 4})
    summaries, sample = run_cycles(controller, plant, sample, 8, on_tick=on_tick)
    errors = [round(s["valves"]["intake_front"]["max_abs_error_mm"], 3) for s in summaries]
    diverged = ["intake_front:learning_diverged" in s["faults"] for s in summaries]
    print(f"\nintake_front, a bad update in every other cycle (mm): {errors}; learning_diverged: {diverged}")
    # seeded: 0.018, 1.237, 0.019, 1.226, 0.021, 1.22, then the profile alone: about 3 mm
    assert len(done) == 3 and controller.counters["rollbacks"] == 3 and controller.counters["memories_frozen"] == 1
    assert diverged.index(True) == 5 and all(diverged[5:]), diverged
    key = next(k for k in controller.memory.keys() if k.valve == "intake_front" and k.direction == "open")
    assert not np.any(controller.memory.get(key))  # frozen at no correction
    assert max(errors[6:]) < 3.3, errors  # what the profile alone leaves through the inner loop
    assert controller.snapshot()["learning_frozen"]

    controller.schedule_reset("memories", ["intake_front"])
    summaries, sample = run_cycles(controller, plant, sample, 6)
    assert "intake_front:learning_diverged" not in controller.snapshot()["faults"]
    assert max(s["valves"]["intake_front"]["max_abs_error_mm"] for s in summaries[-2:]) < 0.05


def test_a_plant_unlike_the_models_is_found_and_not_learned_on(rig_models, rig_params):
    """Models of another rig (0.4 x the flow) on the built-in plant: model_mismatch on every valve from
    the second cycle, the discrepancy reported against the bound, no correction played, nothing
    learned; the plant's own models loaded, the fault clears and the valves learn to the bound."""
    controller = HeadController(design_models(rig_params.with_overrides({"all": {"rated_flow_lpm": "x0.4"}})),
                                preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=3)
    sample, _ = plant.reset()
    summaries, sample = run_cycles(controller, plant, sample, 4)
    mismatched = [sum(":model_mismatch" in f for f in s["faults"]) for s in summaries]
    checks = controller.model_checks
    print(f"\nforeign models: valves in model_mismatch per cycle {mismatched}, errors"
          f" {[worst_mm(s, digits=3) for s in summaries]} mm; discrepancy {[c['discrepancy'] for c in checks.values()]}"
          f" against {MISMATCH_BOUND}")
    assert mismatched[0] == 4 and all(n == 4 for n in mismatched), mismatched  # seeded: 0.53-0.54 from cycle 1
    assert all(c["mismatch"] and c["discrepancy"] > 2 * MISMATCH_BOUND for c in checks.values()), checks
    learned_before = controller.counters["segments_learned"]
    summaries, sample = run_cycles(controller, plant, sample, 3)
    assert controller.counters["segments_learned"] == learned_before  # nothing learned meanwhile
    assert not np.any(controller._kernel.seg_corr)  # no correction played
    assert max(worst(s) for s in summaries) < 3.3  # the profile alone through the inner loop: about 3.1 mm

    controller.schedule_models(controller.prepare_models(rig_models))  # what `ffva identify` finds on this rig
    summaries, sample = run_cycles(controller, plant, sample, 8)
    errors = [worst_mm(s, digits=3) for s in summaries]
    print(f"with the plant's own models (mm): {errors}; discrepancy"
          f" {[c['discrepancy'] for c in controller.model_checks.values()]}")
    assert not any(c["mismatch"] for c in controller.model_checks.values())
    assert summaries[-1]["faults"] == [] and max(errors[-2:]) < 0.05, errors


def test_stored_memories_the_models_could_not_have_learned_are_set_aside_at_start(rig_models, rig_params, tmp_path):
    # memories learned on a plant with 2.5 x the moving mass, stored beside the built-in rig's models
    heavy = rig_params.with_overrides({"all": {"moving_mass_kg": 0.6}})
    other = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(heavy, seed=3)
    sample, _ = plant.reset()
    run_cycles(other, plant, sample, 12)
    good, _, _ = learned(rig_models, rig_params)
    files = DataDir(tmp_path / "data")
    mixed = MemoryBank()
    for key in other.memory.keys():
        (mixed.put(key, other.memory.get(key)) if key.valve.startswith("exhaust")
         else mixed.put(key, good.memory.get(key)))
    files.root.mkdir()
    files.save_memory(mixed)

    controller, info = build_controller(files.root, builtin_models=lambda fs: rig_models)
    aside = info["memories_set_aside"]
    print(f"\nset aside at start: {aside}")
    assert {k.split("/")[0] for k in aside} == {"exhaust_front", "exhaust_rear"} and len(aside) == 4, aside
    assert min(aside.values()) > MEMORY_PLAUSIBLE_RATIO
    kept = json.loads(files.memory_path.read_text())["memories"]
    assert sorted(k.split("/")[0] for k in kept) == ["intake_front"] * 2 + ["intake_rear"] * 2
    assert len(controller.memory) == info["memories"] == 4
    set_aside = json.loads((tmp_path / "data" / info["memories_aside_path"].rsplit("/", 1)[1]).read_text())
    assert sorted(set_aside["memories"]) == sorted(aside)
    assert controller.implausible_memories() == {}
    # memories learned on this rig pass, whatever their tolerances (+-10 % plants: 0.12-0.27)
    assert good.implausible_memories() == {}


def test_memory_imports_that_do_not_fit_are_refused_and_change_nothing(rig_models, rig_params):
    controller, plant, sample = learned(rig_models, rig_params, cycles=4)
    key = next(k for k in controller.memory.keys() if k.valve == "intake_front" and k.direction == "open")
    good = controller.memory.get(key)
    digest = controller.memory.digest()

    def bank(k, values):
        b = MemoryBank()
        b.put(k, values)
        return b

    from ffva_service.memory import MemoryKey
    with pytest.raises(ValueError, match="no memories to import"):
        controller.schedule_memory_import(MemoryBank())
    with pytest.raises(ValueError, match="memories of 'intake_middle': valves are intake_front"):
        controller.schedule_memory_import(bank(MemoryKey("intake_middle", 0, "open", 41, 40), good))
    with pytest.raises(ValueError, match=r"could not have learned .*intake_front/0/open/41/40 \(does not fit a segment\)"):
        controller.schedule_memory_import(bank(key, good[:-3]))
    # the models predict 0.44 x the error of no correction with this one (bound 0.4): learned elsewhere
    bad = good + 0.3 * np.sin(np.linspace(0.0, 3 * np.pi, good.size))
    with pytest.raises(ValueError, match=r"could not have learned .*intake_front/0/open/41/40 \(0\.4[0-9]\)"):
        controller.schedule_memory_import(bank(key, bad))
    assert controller.memory.digest() == digest and controller.pending_imports == []
    run_cycles(controller, plant, sample, 1)
    assert controller.memory.digest() != digest  # still learning: nothing got in the way
    assert controller.counters["memory_imports"] == 0


def run_supply_sag(end_phase: float, config: ControllerConfig | None = None, rpm: float = 1000.0):
    """A 60 bar supply sag from cycle 12 (at 0.3 of it) to cycle 15 (at end_phase of it), in process at
    10 kHz, seed 10; returns the controller and, per tick from the sag's end: (supply_bar, supply_low)."""
    scenario = scenario_from_dict({"cycles": 24, "strategy": "hcci-recompression", "rpm": [[1, rpm]],
                                   "seed": 10}, "supply-sag")
    controller, plant = build(scenario, config=config)
    ticks_per_cycle = round(120.0 / rpm * scenario.fs_hz)
    start, end = round(12.3 * ticks_per_cycle), round((15 + end_phase) * ticks_per_cycle)
    sample, _ = plant.reset()
    after, summaries = [], []
    for tick in range(24 * ticks_per_cycle):
        if tick in (start, end):
            plant.set_faults(supply_sag_bar=60.0 if tick == start else 0.0)
        command, status = controller.step(sample, 1.0 / scenario.fs_hz)
        if tick > end:
            after.append((sample.supply_bar, bool(status.faults & CFAULT_SUPPLY_LOW)))
        if status.cycle_summary is not None:
            summaries.append(status.cycle_summary)
        sample, _ = plant.step(command)
    return controller, after, summaries


@pytest.mark.parametrize("end_phase", [0.25, 0.55, 0.75])
def test_a_supply_recovering_from_a_sag_is_not_learned_on(end_phase):
    # The supply crosses supply_min_bar about 32 ms after the sag ends and is still a few bar short for
    # another 0.1 s: the segments of those ticks, learned on, rolled memories back (twice at each of
    # these phases with no settle time; a third rollback freezes a memory).
    controller, after, summaries = run_supply_sag(end_phase)
    back = next(i for i, (bar, _) in enumerate(after) if bar >= 175.0)
    cleared = next(i for i, (_, low) in enumerate(after) if not low)
    assert abs(cleared - back - round(ControllerConfig().supply_settle_s * 10_000.0)) <= 1  # (time summed tick by tick)
    assert not any(low for _, low in after[cleared:])
    assert controller.counters["rollbacks"] == 0 and controller.counters["memories_frozen"] == 0
    assert worst(summaries[-1]) < 0.05 and max(worst(s) for s in summaries[17:]) < 0.05

    unsettled, after, _ = run_supply_sag(end_phase, ControllerConfig(supply_settle_s=0.0))
    assert next(i for i, (_, low) in enumerate(after) if not low) == back
    assert unsettled.counters["rollbacks"] >= 2


@pytest.mark.parametrize("name", ["supply_settle_s", "timeout_settle_s"])
def test_settle_times_are_checked(name):
    for bad in (-0.1, 11.0, "1", float("nan")):
        with pytest.raises(ValueError, match=rf"{name} must lie in \[0, 10\]"):
            ControllerConfig(**{name: bad})


def restarted_after_the_watchdog(tmp_path, phase: float, config_overrides: dict) -> list[dict]:
    """A controller learns 15 cycles at 1000 rpm and is gone (its memories and integrators saved); the
    plant's watchdog seats the valves; 0.3 s + phase of a cycle later a controller built from the saved
    state takes over. Its first four cycle summaries."""
    a, _ = build_controller(tmp_path, builtin_models=builtin_models)
    plant = emulator_plant(seed=3)
    sample, _ = plant.reset()
    while a.cycle < 15:
        command, _ = a.step(sample, 1e-4)
        sample, _ = plant.step(command)
    files = DataDir(tmp_path)
    files.save_memory(a.memory)
    files.save_integrators(a.integrators())
    for _ in range(3000 + round(phase * 1200)):
        sample, _ = plant.step(None)
    b, _ = build_controller(tmp_path, builtin_models=builtin_models)
    b.config = dataclasses.replace(b.config, **config_overrides)  # (read tick by tick; build_controller takes none)
    return run_cycles(b, plant, sample, 4)[0]


@pytest.mark.parametrize("phase", [0.1, 0.5])
def test_an_opening_in_the_climb_back_from_the_watchdog_is_not_learned_from(tmp_path, phase):
    # Started at these phases the valves are still climbing from the watchdog's -1 mm when an intake
    # opening begins (22 phases measured: with no settle time the first full cycle erred up to 0.139 mm,
    # with 30 ms at most 0.029).
    rows = restarted_after_the_watchdog(tmp_path / "settled", phase, {})
    assert "plant_command_timeout" in rows[0]["faults"]
    assert worst(rows[1]) < 0.05 and worst(rows[2]) < 0.05
    rows = restarted_after_the_watchdog(tmp_path / "unsettled", phase, {"timeout_settle_s": 0.0})
    assert worst(rows[1]) > 0.1


@pytest.mark.parametrize("seed", [1, 5])
def test_commands_the_plant_drops_are_not_held_against_the_memories(rig_models, rig_params, seed):
    # 20 % of the commands dropped (each held tick flags command_late, a run of them learned through): the
    # segments they disturbed erred 0.07-0.29 mm, more than the memories' best allows. Held against the
    # memories they rolled them back 14-21 times in 12 cycles (6 seeds) and froze one at these two seeds
    # (learning_diverged, then about 3 mm a cycle with no correction). Skipped, as now: no rollback under
    # the drops; the guard rolls back what the disturbed segments it let through taught (0-6 times, 10
    # seeds), and the third cycle after is within 0.031 mm.
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=seed)
    sample, _ = plant.reset()
    _, sample = run_cycles(controller, plant, sample, 10)
    plant.set_faults(drop_command_frac=0.2)
    under, sample = run_cycles(controller, plant, sample, 12)
    assert controller.counters["late_ticks_tolerated"] > 12 * 1200 * 0.15  # the drops were learned through
    assert controller.counters["rollbacks"] == 0
    plant.set_faults(drop_command_frac=0.0)
    after, _ = run_cycles(controller, plant, sample, 4)
    assert controller.counters["memories_frozen"] == 0
    assert not any(s["faults"] for s in under + after), [s["faults"] for s in under + after]
    assert max(worst(s) for s in under) < 0.4 and max(worst(s) for s in after[2:]) < 0.05

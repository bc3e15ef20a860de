"""Learned state reset (HeadController.schedule_reset): the memories and the dwell integrators of the
valves named are forgotten at the next cycle boundary, nothing else changes, the valves learn again."""
import numpy as np
import pytest

from ffva_service.controller import HeadController
from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import preset
from conftest import worst_mm
from ffva_service.tools.cycle_figures import worst
from plant_emulator.plant import ValveHeadPlant
from test_controller import run_cycles


@pytest.fixture(scope="module")
def learned_loop(rig_models, rig_params):
    """A controller that has learned the hcci preset for 12 cycles, with its plant and last sample."""
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=4)
    sample, _ = plant.reset()
    summaries, sample = run_cycles(controller, plant, sample, 12)
    assert worst(summaries[-1]) < 0.05, summaries[-1]
    return controller, plant, sample


def memories_of(controller: HeadController) -> dict:
    return {key: controller.memory.get(key) for key in controller.memory.keys()}


def test_bad_resets_are_refused_and_change_nothing(learned_loop):
    controller, _, _ = learned_loop
    before = controller.snapshot()["pending_resets"]
    with pytest.raises(ValueError, match="learned state to reset: 'weights'; kinds are memories, integrators"):
        controller.schedule_reset(["memories", "weights"])
    with pytest.raises(ValueError, match="learned state to reset: none given"):
        controller.schedule_reset([])
    with pytest.raises(ValueError, match="valves to reset: 'intake_middle'; valves are intake_front"):
        controller.schedule_reset("memories", ["intake_front", "intake_middle"])
    assert controller.snapshot()["pending_resets"] == before == []


def test_a_memory_reset_forgets_one_valve_at_the_boundary_and_it_learns_again(learned_loop):
    controller, plant, sample = learned_loop
    before = memories_of(controller)
    assert {k.valve for k in before} == set(VALVE_NAMES)
    cycle = controller.schedule_reset("memories", ["intake_front"])
    assert cycle == controller.cycle + 1
    assert controller.snapshot()["pending_resets"] == [{"cycle": cycle, "kinds": ["memories"], "valves": ["intake_front"]}]

    # up to the boundary nothing changes; at it, intake_front's memories go and only they
    seen = []

    def on_tick(status):
        if status.cycle_summary is not None:
            seen.append((status.cycle, memories_of(controller)))

    summaries, sample = run_cycles(controller, plant, sample, 1, on_tick=on_tick)
    assert seen[0][0] == cycle
    after = seen[0][1]
    kept = {k: v for k, v in before.items() if k.valve != "intake_front"}
    # the other valves' memories: the same keys; their values moved on by the one cycle learned since
    assert set(k for k in after if k.valve != "intake_front") == set(kept)
    assert not any(k.valve == "intake_front" for k in after), sorted(k.text() for k in after)
    assert controller.snapshot()["pending_resets"] == [] and controller.counters["learned_resets"] == 1

    # the cycle after the boundary plays intake_front from the warm start: worse than learned, and it
    # learns back under 0.05 mm (seeded, in-process: 0.403, 0.069, then 0.019-0.035 mm)
    summaries, sample = run_cycles(controller, plant, sample, 10)
    errors = [round(s["valves"]["intake_front"]["max_abs_error_mm"], 4) for s in summaries]
    others = [worst_mm(s, VALVE_NAMES[1:], 4) for s in summaries]
    print(f"\nintake_front after its memory reset (mm): {errors}; the other valves: {others}")
    assert errors[0] > 0.06, errors
    assert max(errors[-3:]) < 0.05, errors
    assert max(others) < 0.05, others
    assert any(k.valve == "intake_front" for k in controller.memory.keys())


def test_an_integrator_reset_zeroes_them_all_at_the_boundary(rig_models, rig_params):
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=5)
    sample, _ = plant.reset()
    summaries, sample = run_cycles(controller, plant, sample, 8)
    held = controller.integrators()["valves"]
    assert all(abs(held[v]["seat_mm"]) > 1e-4 for v in VALVE_NAMES), held
    keys = controller.memory.keys()
    cycle = controller.schedule_reset(["integrators"])
    zeroed = {}

    def on_tick(status):
        if status.cycle_summary is not None and not zeroed:
            zeroed.update(controller.integrators()["valves"])
            zeroed["keys"] = controller.memory.keys()

    summaries, sample = run_cycles(controller, plant, sample, 1, on_tick=on_tick)
    assert controller.cycle == cycle
    assert all(zeroed[v]["seat_mm"] == 0.0 and zeroed[v]["lift_mm"] == {} for v in VALVE_NAMES), zeroed
    assert zeroed["keys"] == keys  # the memories stay (their values learned on over the cycle)
    summaries, sample = run_cycles(controller, plant, sample, 6)
    errors = [worst_mm(s, digits=4) for s in summaries]
    print(f"\nafter an integrator reset (mm): {errors}")  # seeded: 0.079, then 0.021-0.033
    assert errors[0] > 0.05, errors  # the levels re-integrate from zero
    assert max(errors[-3:]) < 0.05, errors
    assert all(np.isfinite(controller.integrators()["valves"][v]["seat_mm"]) for v in VALVE_NAMES)

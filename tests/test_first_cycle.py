"""First-cycle tracking of shapes a valve has never run: the twin of the rig learns them (memories and
lift-dwell levels), calibrated to the valve's own, and the controller plays what it offers
(ffva_service.tools.twin, HeadController.offer_first_memories). The figures come from seeded in-process
runs: deterministic, whatever the machine's load."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ffva_service.controller import ControllerConfig, HeadController
from ffva_service.memory import MemoryKey
from ffva_service.strategy import preset
from ffva_service.tools.scenarios import CHANGE_CYCLE, builtin_scenarios
from ffva_service.tools.simulate import load_scenario, run, scenario_from_dict
from ffva_service.tools.twin import CALIBRATION_PARAMS, RigTwin
from plant_emulator.linear_model import design_models
from plant_emulator.params import TEN_PERCENT_OFF, PlantParams

FIRST_CYCLE_BOUND_MM = 0.05  # the goal on the nominal plant
FIRST_CYCLE_BOUND_OFF_MM = 0.1  # on the +-10 % plants
EXAMPLES = sorted((Path(__file__).resolve().parent.parent / "examples" / "scenarios").glob("*.json"))


def _worst(row) -> float:
    return max(v["max_abs_error_mm"] for v in row["valves"].values())


def _change_cycles(name: str, plant: str | None = None, *, twin: bool) -> list[float]:
    data = builtin_scenarios()[name]
    if plant is not None:
        data = {**data, "plant": TEN_PERCENT_OFF[plant]}
    out = run(scenario_from_dict(data, name), twin=twin)
    assert out["passed"], out["checks"]
    rows = {r["cycle"]: r for r in out["cycles"]}
    return [_worst(rows[c]) for c in (CHANGE_CYCLE - 1, CHANGE_CYCLE, CHANGE_CYCLE + 1)]


@pytest.mark.parametrize("name, before_mm", [
    # a new ramp (6.0 ms) at a new lift (8 mm): 0.707 mm in its first cycle without the twin
    ("mode-switch", 0.7),
    # a lift never run (3 mm) on a known ramp: 0.120 mm from the nearest lift's scaled memory
    ("lift-step", 0.1),
])
def test_the_first_cycle_of_an_unseen_shape_tracks_within_0_05_mm(name, before_mm):
    """Measured: mode-switch 0.024 then 0.022 mm (0.707 and 0.534 without; 0.042 and 0.046 with the twin's
    memories but not its dwell levels); lift-step 0.021 then 0.026 mm (0.120 and 0.037 without). Every
    cycle from the one before the change on stays within the bound."""
    without = _change_cycles(name, twin=False)
    with_twin = _change_cycles(name, twin=True)
    assert without[1] > before_mm, without  # the case is a real one: without the twin it relearns
    assert max(with_twin) <= FIRST_CYCLE_BOUND_MM, with_twin


@pytest.mark.parametrize("plant", ["10% slower", "10% faster"])
def test_the_mode_switch_first_cycle_on_the_plants_10_percent_off(plant):
    """The twin is the build the models come from; the plant is 10 % off in mass, bulk modulus, spool
    and flow, which the calibration on the valves' own 4 mm memories takes out. Measured: 0.030 / 0.033
    mm (slower; 1.080 / 0.576 without) and 0.031 / 0.024 mm (faster; 0.947 / 0.406 without)."""
    with_twin = _change_cycles("mode-switch", plant, twin=True)
    assert max(with_twin) <= FIRST_CYCLE_BOUND_OFF_MM, with_twin
    assert with_twin[1] <= FIRST_CYCLE_BOUND_MM, with_twin


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_the_example_transients_track_from_their_first_cycle_with_the_twin_only(path):
    """examples/scenarios: a mode switch at 2500 rpm, a ramp length never run, a lift change during a speed
    ramp, a two-event strategy switched in. Each file's checks (every cycle from the change within
    0.05 mm) pass with the twin and fail without it. Measured first cycles, without -> with: 0.714 ->
    0.029, 0.378 -> 0.024, 0.060 -> 0.020, 0.625 -> 0.022 mm."""
    assert len(EXAMPLES) == 4 and json.loads(path.read_text())["checks"]
    scenario = load_scenario(str(path))
    assert run(scenario, twin=True)["passed"]
    without = run(scenario, twin=False)
    assert not without["passed"] and [c["passed"] for c in without["checks"]] == [True, False], without["checks"]


@pytest.fixture(scope="module")
def twin():
    rig = PlantParams.built()
    return RigTwin(rig, design_models(rig), ControllerConfig.at_rate(10_000.0), cycles=8)


def test_the_calibration_finds_a_flow_rating_5_percent_up(twin):
    """Memories the twin learns with its flow rating 5 % up, taken as a valve's own: the calibration
    puts weight 1 on the flow's sensitivity and none on the others, and offers for a new shape what the
    twin with that flow learns. Twice the same call gives the same memories, bit for bit."""
    in_force, target = preset("hcci-recompression"), preset("si-eivc")
    own = sorted(twin.learned(in_force, 1000.0, "rated_flow_lpm").items())
    found = twin.first_memories(target, own, 1000.0, in_force=in_force)
    assert {c.valve for c in found.calibrations} == {"exhaust_front", "exhaust_rear"}  # the intakes keep their shape
    for cal in found.calibrations:
        weights = dict(zip(CALIBRATION_PARAMS, cal.weights))
        assert weights["rated_flow_lpm"] == pytest.approx(1.0, abs=0.01), weights
        assert all(abs(w) < 0.01 for p, w in weights.items() if p != "rated_flow_lpm"), weights
    flow_up = twin.learned(target, 1000.0, "rated_flow_lpm")
    assert found.items and all(np.max(np.abs(m - flow_up[k])) < 0.01 * np.max(np.abs(flow_up[k]))
                               for k, m in found.items)
    again = twin.first_memories(target, own, 1000.0, in_force=in_force)
    assert [k for k, _ in again.items] == [k for k, _ in found.items]
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(again.items, found.items))


def test_an_offer_is_checked_whole_and_a_reset_takes_it_back():
    rig = PlantParams.built()
    controller = HeadController(design_models(rig), preset("hcci-recompression"), ControllerConfig.at_rate(10_000.0))
    key = MemoryKey.of("exhaust_front", 0, "open", 60, 8.0)
    good = controller._warm_start("exhaust_front", controller._timing(preset("si-eivc").valves["exhaust_front"][0]),
                                  "open")  # the design model's own: plausible
    assert controller.offer_first_memories([(key, good)]) == 1
    with pytest.raises(ValueError, match="does not fit a segment"):
        controller.offer_first_memories([(key, good), (MemoryKey.of("exhaust_rear", 0, "open", 60, 8.0), good[:-1])])
    with pytest.raises(ValueError, match="could not have learned"):
        controller.offer_first_memories([(key, np.zeros_like(good))])  # no correction at all: not a learned one
    assert controller.first_memories == [key]  # the refused offers changed nothing
    controller._reset_learned(("memories",), ("exhaust_front",))
    assert controller.first_memories == []


def test_an_offered_dwell_level_is_taken_where_the_valve_learned_none_at_that_lift():
    rig = PlantParams.built()
    controller = HeadController(design_models(rig), preset("hcci-recompression"), ControllerConfig.at_rate(10_000.0))
    v = 2  # exhaust_front
    controller._lift_integrators[(v, 0)], controller._lift_integrator_lifts[(v, 0)] = 0.064, 40  # learned at 4 mm
    levels = {("exhaust_front", 0, 3.0): 0.057, ("exhaust_front", 0, 4.0): 0.070, ("exhaust_front", 1, 6.5): 0.080}
    controller.offer_first_memories([], levels)
    assert controller._lift_level(v, 0, 4.0) == 0.064  # its own, at the lift it learned it at
    assert controller._lift_level(v, 0, 3.0) == 0.057  # another lift: the offered level
    assert controller._lift_level(v, 1, 6.5) == 0.080  # an event it never ran
    assert controller._lift_level(v, 1, 5.0) == 0.0  # nothing learned, nothing offered
    assert controller.counters["first_integrators_played"] == 2
    with pytest.raises(ValueError, match="not a number within"):
        controller.offer_first_memories([], {("exhaust_front", 1, 6.5): 40.0})
    for bad_key in (("exhaust", 1, 6.5), ("exhaust_front", 3, 6.5), ("exhaust_front", 1), ("exhaust_front", 1, "x")):
        with pytest.raises(ValueError, match="not \\(valve, event index"):
            controller.offer_first_memories([], {bad_key: 0.08})
    assert controller._lift_level(v, 1, 6.5) == 0.080  # the refused offers changed nothing


class _HeldSource:
    """A first-memory source that answers only once released: the twin's runs still under way."""

    def __init__(self, models, memory):
        self.models, self.memory, self.released = models, memory, False
        self.prefetched = []

    def prefetch(self, strategy, in_force, rpm):
        self.prefetched.append((strategy.name, in_force.name, rpm))

    def ready(self, strategy, in_force, rpm):
        return self.released

    def wait(self, strategy, in_force, rpm, timeout_s):
        return self.released

    def first_memories(self, strategy, own, rpm, *, in_force, own_integrators):
        from ffva_service.tools.twin import FirstMemories

        return FirstMemories(((self.memory[0], self.memory[1]),), ())


def _tracked_controller():
    """A controller whose crank is tracked at 1000 rpm (a few hundred ticks of a seeded plant)."""
    from plant_emulator.engine import SpeedSchedule
    from plant_emulator.plant import ValveHeadPlant

    rig = PlantParams.built()
    controller = HeadController(design_models(rig), preset("hcci-recompression"), ControllerConfig.at_rate(10_000.0))
    plant = ValveHeadPlant(rig, fs_hz=10_000.0, speed=SpeedSchedule([[1, 1000]]), seed=1)
    sample, _ = plant.reset()
    for _ in range(300):
        command, status = controller.step(sample, 1e-4)
        sample, _ = plant.step(command)
    assert 950 < controller.rpm_estimate < 1050
    return controller, status.cycle


def test_first_offers_prefetch_ahead_offer_when_due_and_late_when_the_source_is_not_ready():
    from ffva_service.first_offers import FirstOffers

    controller, cycle = _tracked_controller()
    eivc = preset("si-eivc")
    key = MemoryKey.of("exhaust_front", 0, "open", controller._timing(eivc.valves["exhaust_front"][0]).ramp_ticks, 8.0)
    memory = controller._warm_start("exhaust_front", controller._timing(eivc.valves["exhaust_front"][0]), "open")
    source = _HeldSource(controller.models, (key, memory))
    offers = FirstOffers(source)
    controller.schedule_strategy(eivc, at_cycle=cycle + 3)
    offers.at_cycle_start(controller, cycle)  # two cycles ahead: asked to get ready, nothing offered
    assert source.prefetched == [("si-eivc", "hcci-recompression", controller.rpm_estimate)]
    assert offers.records == [] and offers.late == [] and controller.first_memories == []
    offers.at_cycle_start(controller, cycle + 2)  # due, the source not ready: late, nothing offered yet
    assert [c for c, *_ in offers.late] == [cycle + 3] and offers.fresh and controller.first_memories == []
    assert offers.wait_late(0.0) is False and not offers.fresh
    offers.poll(controller, cycle + 2)
    assert offers.counts["first_offers"] == 0 and controller.first_memories == []
    source.released = True
    offers.poll(controller, cycle + 2)
    assert controller.first_memories == [key] and offers.late == []
    assert offers.counts == {"first_offers": 1, "first_offers_late": 1, "first_offers_refused": 0,
                             "first_offers_skipped": 0}
    assert offers.records[-1]["late"] and offers.records[-1]["memories"] == [key.text()]
    offers.at_cycle_start(controller, cycle + 2)  # asked again: the change is done, no second offer
    assert offers.counts["first_offers"] == 1


def test_first_offers_skip_a_source_of_other_models_and_count_a_refusal():
    from ffva_service.first_offers import FirstOffers

    controller, cycle = _tracked_controller()
    eivc = preset("si-eivc")
    timing = controller._timing(eivc.valves["exhaust_front"][0])
    key = MemoryKey.of("exhaust_front", 0, "open", timing.ramp_ticks, 8.0)
    other = dict(controller.models, exhaust_front=design_models(PlantParams.built(build_seed=7))["exhaust_front"])
    skipped = _HeldSource(other, (key, controller._warm_start("exhaust_front", timing, "open")))
    skipped.released = True
    controller.schedule_strategy(eivc, at_cycle=cycle + 1)
    offers = FirstOffers(skipped)
    offers.at_cycle_start(controller, cycle)
    assert offers.counts["first_offers_skipped"] == 1 and controller.first_memories == []
    assert offers.records[-1]["refused"].startswith("skipped: the head's design models")
    implausible = _HeldSource(controller.models, (key, np.zeros(timing.ticks)))  # no correction: not a learned one
    implausible.released = True
    offers = FirstOffers(implausible)
    offers.at_cycle_start(controller, cycle)
    assert offers.counts["first_offers_refused"] == 1 and controller.first_memories == []
    assert "could not have learned" in offers.records[-1]["refused"]


def test_an_event_back_at_a_lift_it_ran_starts_from_that_lifts_level():
    """mode-switch returns to recompression at cycle 14: its exhaust events are back at 4 mm after six
    cycles at 8 mm. Measured: cycles 14 and 15 at 0.034 and 0.022 mm; 0.044 and 0.045 when they started
    from the level learned at 8 mm (the integrator climbing back over two cycles)."""
    out = run(load_scenario("mode-switch"))
    rows = {r["cycle"]: _worst(r) for r in out["cycles"]}
    back = [rows[c] for c in (14, 15)]
    assert max(back) < 0.04, back
    assert out["counters"]["lift_levels_recalled"] == 2, out["counters"]  # the two exhaust valves, once each


def test_a_reset_of_the_integrators_forgets_the_levels_per_lift():
    rig = PlantParams.built()
    controller = HeadController(design_models(rig), preset("hcci-recompression"), ControllerConfig.at_rate(10_000.0))
    v = 2  # exhaust_front
    for lift in range(10, 10 + 20):  # twenty lifts: only the last LIFT_LEVELS_KEPT are kept
        controller._learned_level(v, 0, lift)
    controller._learned_level(v + 1, 0, 40)
    from ffva_service.controller import LIFT_LEVELS_KEPT

    assert sorted(k[2] for k in controller._lift_levels if k[0] == v) == list(range(30 - LIFT_LEVELS_KEPT, 30))
    controller._reset_learned(("integrators",), ("exhaust_front",))
    assert list(controller._lift_levels) == [(v + 1, 0, 40)]


def test_a_late_offer_is_given_up_8_cycles_after_its_change():
    from ffva_service.first_offers import LATE_LIMIT_CYCLES, FirstOffers

    controller, cycle = _tracked_controller()
    eivc = preset("si-eivc")
    timing = controller._timing(eivc.valves["exhaust_front"][0])
    source = _HeldSource(controller.models, (MemoryKey.of("exhaust_front", 0, "open", timing.ramp_ticks, 8.0),
                                             controller._warm_start("exhaust_front", timing, "open")))
    offers = FirstOffers(source)
    controller.schedule_strategy(eivc, at_cycle=cycle + 1)
    offers.at_cycle_start(controller, cycle)
    offers.poll(controller, cycle + 1 + LATE_LIMIT_CYCLES)  # not ready yet, not given up
    assert len(offers.late) == 1 and offers.counts["first_offers_skipped"] == 0
    offers.poll(controller, cycle + 2 + LATE_LIMIT_CYCLES)
    assert offers.late == [] and offers.counts["first_offers_skipped"] == 1 and controller.first_memories == []
    assert "not ready within 8 cycles" in offers.records[-1]["refused"]
    source.released = True
    offers.poll(controller, cycle + 3 + LATE_LIMIT_CYCLES)  # given up for good
    assert offers.counts["first_offers"] == 0


@pytest.mark.parametrize("rpm", [600.0, 3000.0])
def test_the_mode_switch_first_cycle_at_the_ends_of_the_speed_range(rpm):
    """The rig runs 600-3000 rpm. Measured: the switch's first cycle 0.712 -> 0.023 mm at 600 rpm and
    0.727 -> 0.043 at 3000 (where the cycles before the switch are 0.050-0.051 already: the steady floor
    at that speed, not the twin's)."""
    data = {**builtin_scenarios()["mode-switch"], "rpm": [[1, rpm]]}
    scenario = scenario_from_dict(data, f"mode-switch-{rpm:g}")
    first = {twin: _worst(next(r for r in run(scenario, twin=twin)["cycles"] if r["cycle"] == CHANGE_CYCLE))
             for twin in (False, True)}
    assert first[False] > 0.7 and first[True] <= FIRST_CYCLE_BOUND_MM, first

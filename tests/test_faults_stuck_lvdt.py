"""The stuck-LVDT rule on the head controller and the emulator: commanded motion against response.

A valve's LVDT is stuck when its reading has not changed for stuck_ticks ticks while its desired lift
moved by more than stuck_move_mm within those ticks. A still reading of a valve commanded to stay is
not stuck, nor one at or below the seat level pushed down by the command (on its stop), so the fault's
reaction (the valve driven to its seat) never holds the fault: it clears at most stuck_ticks ticks
after the valve was seated, the valve is held there while its reading stays frozen,
and its next opening (the cycle boundary re-arms it) is the retry. A valve that did not track in a
cycle (a seating fault, an event not run) has its figures reported as not valid, never as 0.0 mm.
"""
import numpy as np
import pytest

from ffva_service import control_kernel as K
from ffva_service.controller import CYCLE_FIGURES, ControllerConfig, HeadController, fault_names
from ffva_service.rig import VALVE_NAMES, PlantSample
from ffva_service.strategy import preset
from ffva_service.tools.cycle_figures import worst
from plant_emulator.plant import ValveHeadPlant

STUCK = "exhaust_front:lvdt_stuck"
CFG = ControllerConfig()


def run_cycles(controller, plant, sample, cycles, on_step=None):
    """Step until `cycles` cycle summaries came out; (summaries, last sample). on_step(status, command,
    info, sample answered) sees every tick."""
    summaries = []
    while len(summaries) < cycles:
        command, status = controller.step(sample, plant.dt)
        answered = sample
        sample, info = plant.step(command)
        if on_step:
            on_step(status, command, info, answered)
        if status.cycle_summary:
            summaries.append(status.cycle_summary)
    return summaries, sample


def episodes(flags: np.ndarray) -> list[tuple[int, int]]:
    """(first, last + 1) of each run of True."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], flags.astype(int), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


@pytest.fixture(scope="module")
def noise_free_params(rig_params):
    return rig_params.with_overrides({"all": {"lvdt_noise_mm": 0.0}})


def test_a_still_noise_free_reading_of_a_valve_commanded_to_stay_is_not_stuck(rig_models, noise_free_params):
    # intake_rear has no event: seated, commanded to stay, its noise-free reading all but still
    controller = HeadController(rig_models, preset("hcci-recompression").with_valves({"intake_rear": []}))
    plant = ValveHeadPlant(noise_free_params, seed=3)
    sample, _ = plant.reset()
    faults, still = set(), []

    def on_step(status, command, info, answered):
        faults.update(fault_names(status.faults))
        if status.cycle >= 3:
            still.append(answered.lvdt_mm[1])
    summaries, _ = run_cycles(controller, plant, sample, 16, on_step)
    assert faults == set()
    # within 2 steps of the A/D (0.6 um), unchanged for up to 183 ticks at a time (deterministic: no
    # noise, a seeded plant): a still reading, not a stuck one
    assert max(still) - min(still) < 0.002
    assert max(b - a for a, b in episodes(np.diff(still) == 0.0)) > 5 * CFG.stuck_ticks
    assert all(s["faults"] == [] and all(f["valid"] for f in s["valves"].values()) for s in summaries)
    # A noise-free plant tracks as the noisy one does, better: 0.0116-0.0141 mm a cycle from cycle 5 on
    # (deterministic: no noise, a seeded plant).
    errors = [worst(s) for s in summaries[5:]]
    assert max(errors) < 0.05, errors
    assert summaries[-1]["valves"]["intake_rear"]["peak_lift_mm"] < 0.0  # held on its seat all along


def test_a_frozen_lvdt_is_stuck_each_time_its_valve_is_commanded_to_move_and_never_latches(rig_models, rig_params):
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=3)
    sample, _ = plant.reset()
    _, sample = run_cycles(controller, plant, sample, 3)
    learned = {k: controller.memory.get(k) for k in controller.memory.keys()}
    plant.set_faults(lvdt_stuck=(False, False, True, False))  # exhaust_front's reading freezes, seated
    ticks = []  # per tick: fault up, mode, command (V), true position (mm), cycle

    def on_step(status, command, info, answered):
        ticks.append((STUCK in fault_names(status.faults), status.modes[2], float(command[2]),
                      float(info["true_position_mm"][2]), status.cycle, controller._kernel.seat_integrator_mm(2)))
    stuck, sample = run_cycles(controller, plant, sample, 4, on_step)
    up, mode, command, true_mm, cycle, seat_integrator = (np.array(x) for x in zip(*ticks))
    runs = episodes(up)
    # Raised once a cycle, when the valve was commanded to open (the retry), and each time it clears
    # stuck_ticks ticks after the reaction made the desired lift still: the seat. 80 of 4800 ticks.
    assert len(runs) == 4 and sorted({int(cycle[a]) for a, _ in runs}) == [s["cycle"] for s in stuck], runs
    assert all(mode[a - 1] == K.MODE_OPENING and b - a == CFG.stuck_ticks for a, b in runs), runs
    assert up.sum() == 4 * CFG.stuck_ticks
    # Seated from the fault on: every tick but the retries' openings drives it down at least at the
    # retract command, and it rests below the seat. A retry starts from the stop the valve was held
    # against and lifts it 0.41-0.63 mm above the seat before the fault seats it again (measured with
    # seeds 3, 4 and 5, with and without LVDT noise).
    seat_ticks = np.arange(len(up)) >= runs[0][0]
    seat_ticks &= mode == K.MODE_SEAT
    assert np.all(command[seat_ticks] <= -CFG.fault_retract_v), command[seat_ticks].max()
    assert (seat_ticks & (true_mm < 0.0)).sum() > 0.9 * seat_ticks.sum()
    assert true_mm[runs[1][0] - 300:].max() < 1.0  # the retries
    # its seat regulator's integrator is not wound up against the frozen reading from the first fault on
    assert np.all(seat_integrator[runs[0][0]:] == seat_integrator[runs[0][0]])
    # Its figures are not valid, never the 0.0 mm of a valve held on its seat; the others track.
    for s in stuck:
        assert STUCK in s["faults"]
        figures = s["valves"]["exhaust_front"]
        assert figures == {**dict.fromkeys(CYCLE_FIGURES), "valid": False}, figures
        assert worst(s) is None and worst(s, "peak_lift_mm") is None
        others = [v for v in VALVE_NAMES if v != "exhaust_front"]
        assert all(s["valves"][v]["valid"] for v in others) and worst(s, valves=others) < 0.05, s
    # It learned nothing with its reading frozen; the healthy valves went on learning.
    for key, value in learned.items():
        same = np.array_equal(controller.memory.get(key), value)
        assert same if key.valve == "exhaust_front" else not same, key.text()
    # The freeze removed, it tracks again by itself: the first cycle sees its reading jump from the
    # frozen seat to where the reaction left it (-2.0 mm against the -0.1 mm seat level: 1.92 mm
    # measured), the next ones are within the steady bound (0.022 mm measured).
    plant.set_faults(lvdt_stuck=(False,) * 4)
    after, _ = run_cycles(controller, plant, sample, 3)
    assert all(s["faults"] == [] and s["valves"]["exhaust_front"]["valid"] for s in after)
    assert [round(worst(s), 3) for s in after][0] < 2.5 and max(worst(s) for s in after[1:]) < 0.05, after


def test_a_valve_that_did_not_respond_at_first_is_not_latched_by_its_own_reaction(rig_models):
    """The integrator's bridge: a noise-free LVDT, a valve that did not move when its first opening
    began (hydraulics late, say), then a healthy one. Seated by the fault's reaction, its reading is
    the same frozen value again: by the rule of "latched until the reading moves", latched for good."""
    controller = HeadController(rig_models, preset("hcci-recompression"))
    seat = CFG.limits.seat_level_mm
    dt, deg_per_tick = 1e-4, 0.6  # 1000 rpm at 10 kHz
    reading = np.full(4, seat)
    desired = np.full(4, seat)
    responds = False
    summaries, up = [], []
    for seq in range(12 * 1200):
        crank = (seq * deg_per_tick) % 720.0
        sample = PlantSample(seq, seq * dt, crank, seq * 3, tuple(reading.tolist()), 206.8, 0)
        _, status = controller.step(sample, dt)
        up.append([f"{v}:lvdt_stuck" in fault_names(status.faults) for v in VALVE_NAMES])
        if status.cycle_summary:
            summaries.append(status.cycle_summary)
        responds = responds or status.cycle >= 3
        if responds:  # a perfect actuator: the reading is the last desired lift, exactly
            desired = np.array(status.desired_mm)
            reading = desired.copy()
    up = np.array(up)
    # (a perfect actuator is not the design model: the model check flags model_mismatch later; only the
    # stuck faults count here)
    stuck_cycles = [s["cycle"] for s in summaries if any(f.endswith(":lvdt_stuck") for f in s["faults"])]
    assert stuck_cycles == [1, 2] and all(len(episodes(up[:, v])) >= 2 for v in range(4)), stuck_cycles
    # frozen at the seat level, the reaction pushing it down: it rests on its stop, not stuck, so the
    # fault clears the next tick (and the hold keeps the valve seated until the retry)
    assert max(b - a for v in range(4) for a, b in episodes(up[:, v])) == 1
    for s in summaries[2:]:  # responding from cycle 3 on: no stuck fault, every valve valid
        assert not any(f.endswith(":lvdt_stuck") for f in s["faults"]) and all(f["valid"] and f["peak_lift_mm"] > 3.9 for f in s["valves"].values()), s

"""Speed outside the rig's range (RigLimits.rpm_min..rpm_max, 600..3000 rpm) is a fault, not a crash of
bookkeeping: a plant outside it gets an overspeed or underspeed fault, every valve seated, learning
frozen, while the cycle counter counts real engine cycles (720 deg of measured crank each) and
scheduled strategies stay at their cycles. In process (the plant stepped with the controller)."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import worst
from ffva_service.controller import CFAULT_SPEED, HeadController, fault_names
from ffva_service.strategy import preset
from plant_emulator.engine import SpeedSchedule
from plant_emulator.plant import ValveHeadPlant

SEAT_MM = -0.1


def _excursion(rig_models, rig_params, rpm: float, *, out_at: float, back_at: float, change_at: int, cycles: int):
    """Step the plant (1000 rpm, forced to `rpm` from plant cycle out_at to back_at, cycles counting from 1 at
    0 deg) with the controller, si-eivc scheduled from cycle change_at, until `cycles` summaries. Returns
    (summaries, per summary the plant's crank travel in cycles of 720 deg, per tick (speed, status,
    true lift of the highest valve), the controller)."""
    controller = HeadController(rig_models, preset("hcci-recompression"))
    assert controller.schedule_strategy(preset("si-eivc"), at_cycle=change_at) == change_at
    schedule = SpeedSchedule(((out_at - 1e-9, 1000.0), (out_at, rpm), (back_at - 1e-9, rpm), (back_at, 1000.0)))
    plant = ValveHeadPlant(rig_params, seed=7, speed=schedule)
    sample, info = plant.reset()
    summaries, travel_cycles, ticks = [], [], []
    while len(summaries) < cycles:
        command, status = controller.step(sample, plant.dt)
        sample, info = plant.step(command)
        ticks.append((info["rpm"], status, float(np.max(info["true_position_mm"]))))
        if status.cycle_summary:
            summaries.append(status.cycle_summary)
            travel_cycles.append(plant.diagnostics()["crank_angle_total_deg"] / 720.0)
    return summaries, travel_cycles, ticks, controller


@pytest.mark.parametrize("rpm, fault, trip_ticks_max", [(6000.0, "overspeed", 100), (550.0, "underspeed", 250)])
def test_a_plant_forced_outside_the_speed_range_is_faulted_with_its_cycles_counted(rig_models, rig_params, rpm, fault,
                                                                                   trip_ticks_max):
    # out of range 0.3 into cycle 5, back 0.6 into cycle 9; si-eivc scheduled from cycle 12
    summaries, travel_cycles, ticks, controller = _excursion(rig_models, rig_params, rpm, out_at=5.3, back_at=9.6,
                                                             change_at=12, cycles=13)
    # The cycle counter counts real engine cycles: every summary in turn, and cycle N ends when the crank
    # has travelled N times 720 deg (plus the tick that crosses it). No resync, nothing skipped.
    assert [s["cycle"] for s in summaries] == list(range(1, 14))
    for s, travelled in zip(summaries, travel_cycles):
        assert 0 <= travelled - s["cycle"] < 0.01, (s["cycle"], travelled)
    assert controller.counters["resyncs"] == 0 and controller.counters["cycles"] == 13
    # rpm_mean is the cycle's measured crank travel over its time: a real figure, the plant's speed
    for s in summaries[5:8]:  # cycles 6-8, whole at the forced speed
        assert s["rpm_mean"] == pytest.approx(rpm, rel=0.002), s
        assert s["ticks"] == pytest.approx(1.2e6 / rpm, abs=2), s
    assert all(550 * 0.99 < s["rpm_mean"] < 6000 * 1.01 for s in summaries)
    # The scheduled strategy stays at its cycle.
    assert [s["strategy"] for s in summaries[10:13]] == ["hcci-recompression", "si-eivc", "si-eivc"]

    out = next(k for k, (r, _, _) in enumerate(ticks) if abs(r - rpm) < 0.02 * rpm)  # the speed ripples 1 %
    back = next(k for k, (r, _, _) in enumerate(ticks) if k > out and abs(r - 1000.0) < 20.0)
    faulted = [k for k, (_, st, _) in enumerate(ticks) if fault in fault_names(st.faults)]
    tripped, cleared = faulted[0], faulted[-1] + 1
    print(f"{rpm:g} rpm: {fault} {tripped - out} ticks after the plant left the range, cleared {cleared - back} ticks"
          f" after it was back; worst errors after: {[round(worst(s), 3) for s in summaries[9:12]]} mm")
    # The fault is raised within trip_ticks_max of the plant leaving the range (measured over 10 phases of
    # the cycle: 65-66 ticks at 6000 rpm, 146-160 at 550: the tracker's 50 Hz settling and 2 ms of
    # confirmation; the crank carries no noise) and held, nothing else, until the plant is back.
    assert 0 < tripped - out <= trip_ticks_max, tripped - out
    assert faulted == list(range(tripped, cleared)) and back < cleared <= back + 200, (back, cleared)
    for _, st, _ in ticks[tripped:cleared]:
        assert st.faults & ~CFAULT_SPEED == 0 and st.learning_frozen, fault_names(st.faults)
    # Every valve seated: dropped to the seat dwell at once, its lift below 0.2 mm within 10 ms (measured:
    # 54 ticks at the most, from 4 mm of lift), and none opens again before a cycle boundary after the fault.
    boundary = next(k for k in range(cleared, len(ticks)) if ticks[k][1].cycle > ticks[cleared][1].cycle)
    for _, st, _ in ticks[tripped:boundary]:
        assert st.modes == (0, 0, 0, 0) and st.desired_mm == (SEAT_MM,) * 4
    assert max(lift for _, _, lift in ticks[tripped + 100:boundary]) < 0.2
    assert summaries[ticks[tripped][1].cycle - 1]["faults"] == [fault]
    # Back in range: tracking within 0.1 mm in the first whole cycle after the fault (measured 0.019-0.036 mm
    # over the 10 phases) and the ones after.
    first = ticks[cleared][1].cycle + 1
    for s in summaries[first - 1:11]:
        assert s["faults"] == [] and worst(s) < 0.1, (s["cycle"], worst(s), s["faults"])


def test_learning_is_frozen_while_the_speed_is_out_of_range(rig_models, rig_params):
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=8, speed=SpeedSchedule.step(4.5, 1000.0, 6000.0))
    sample, _ = plant.reset()
    digest = None
    while controller.cycle < 12:
        command, status = controller.step(sample, plant.dt)
        sample, _ = plant.step(command)
        if digest is None and status.faults & CFAULT_SPEED:
            digest, learned = controller.memory.digest(), controller.counters["segments_learned"]
    assert controller.memory.digest() == digest and controller.counters["segments_learned"] == learned
    assert controller.snapshot()["faults"] == ["overspeed"] and controller.snapshot()["learning_frozen"]
    assert controller.snapshot()["rpm"] == pytest.approx(6000, rel=0.02)

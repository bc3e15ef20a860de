"""Speed outside the rig's range (RigLimits.rpm_min..rpm_max, 600..3000 rpm) is a fault, not a crash of
bookkeeping: the emulator refuses it unless forced; a plant forced outside it gets an overspeed or
underspeed fault, every valve seated, learning frozen, while the cycle counter counts real engine
cycles (720 deg of measured crank each) and scheduled strategies stay at their cycles. In process (the
plant stepped with the controller) and over real lockstep processes."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import Watcher, assert_running, call, learned, worst, worst_mm
from ffva_service import wire
from ffva_service.controller import CFAULT_SPEED, HeadController, fault_names
from ffva_service.strategy import preset
from plant_emulator.engine import SpeedSchedule
from plant_emulator.plant import ValveHeadPlant
from plant_emulator.server import emulator_plant, speed_schedule

SEAT_MM = -0.1


def test_the_emulator_refuses_a_speed_outside_the_rig_range_unless_forced():
    for rpm in (6000.0, 550.0, 50.0):
        with pytest.raises(ValueError, match=rf"^rpm {rpm:g} outside the rig's 600..3000 rpm$"):
            speed_schedule({"breakpoints": [[1, 1000], [20, rpm]]})
        with pytest.raises(ValueError, match=rf"^rpm {rpm:g} outside the rig's 600..3000 rpm$"):
            emulator_plant(rpm=rpm)
    assert speed_schedule({"breakpoints": [[1, 600], [20, 3000]]}).breakpoints == ((1.0, 600.0), (20.0, 3000.0))
    assert speed_schedule({"breakpoints": [[1, 6000]], "force": True}).breakpoints == ((1.0, 6000.0),)
    assert emulator_plant(rpm=550.0, speed_outside_range=True).speed.breakpoints == ((1.0, 550.0),)
    for bad, message in (({"breakpoints": [[1, 6000]], "force": 1}, "force must be true or false"),
                         ({"breakpoints": [[1, 1000]], "forced": True}, "unknown key"),
                         ({"breakpoints": [[1, 50_000]], "force": True}, "outside 100..10000 rpm")):  # the plant's own
        with pytest.raises(ValueError, match=message):
            speed_schedule(bad)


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
          f" after it was back; worst errors after: {[worst_mm(s, digits=3) for s in summaries[9:12]]} mm")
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


# ------------------------------------------------------------------------------------ over real processes
def control(session, keys: wire.Keys, op: str, **fields) -> dict:
    replies = list(session.get(keys.plant_control, payload=wire.encode_control_request(op, **fields), timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is not None, replies
    return wire.decode_control_reply(replies[0].ok.payload.to_bytes())


@pytest.mark.timeout(180)
def test_a_lockstep_plant_forced_to_overspeed_over_processes(start_controller, start_emulator, open_session, keys,
                                                             tmp_path):
    session = open_session("tool")
    watcher = Watcher(session, keys)
    controller = start_controller(tmp_path / "data")
    watcher.linked()
    emulator = start_emulator("--mode", "lockstep", "--seed", "3")
    learned(watcher, 3, 0.1, 60, "a learned cycle")

    # refused unforced, the range named, nothing changed
    reply = control(session, keys, "set_speed", speed={"breakpoints": [[1, 6000]]})
    assert not reply["ok"] and reply["error"] == {"code": "invalid", "violations": [],
                                                  "message": "rpm 6000 outside the rig's 600..3000 rpm"}, reply
    assert control(session, keys, "get")["result"]["speed"] == {"breakpoints": [[1.0, 1000.0]]}

    state = call(session, keys, "get_state")["result"]
    change_at = state["cycle"] + 30
    other = "si-eivc" if state["strategy"]["name"] != "si-eivc" else "si-conventional"
    assert call(session, keys, "set_strategy", strategy=other, at_cycle=change_at)["result"]["cycle"] == change_at
    forced_at = watcher.last_cycle()
    reply = control(session, keys, "set_speed", speed={"breakpoints": [[1, 6000]], "force": True})
    assert reply["ok"] and reply["result"]["speed"] == {"breakpoints": [[1.0, 6000.0]]}, reply
    watcher.wait_for(lambda w: sum("overspeed" in s["faults"] for s in w.summaries) >= 5, 60, "overspeed cycles")
    for _ in range(3):  # every valve seated while it lasts
        assert max(control(session, keys, "get")["result"]["true_position_mm"]) < 0.2
    assert control(session, keys, "set_speed", speed={"breakpoints": [[1, 1000]]})["ok"]
    back_at = watcher.last_cycle()
    watcher.wait_for(lambda w: len(w.summaries_after(max(back_at + 10, change_at))) >= 1, 90,
                     "cycles back in range, past the scheduled change")

    history = call(session, keys, "history", last=64)["result"]["cycles"]
    cycles = [s["cycle"] for s in history]
    assert cycles == list(range(cycles[0], cycles[0] + len(cycles))) and cycles[0] <= forced_at, cycles
    fast = [s for s in history if "overspeed" in s["faults"]]
    assert len(fast) >= 5 and all(s["rpm_mean"] < 6000 * 1.01 for s in history)
    assert sum(195 <= s["ticks"] <= 205 for s in fast) >= len(fast) - 2  # 200 ticks a cycle at 6000 rpm
    assert [s["strategy"] == other for s in history] == [s["cycle"] >= change_at for s in history]
    # back in range: tracking within 0.1 mm again within a few cycles (the first whole cycle after: 0.024-0.029
    # mm in 9 runs of 10 beside other test runs, load 12-16 on 2 cores; in the tenth the controller stalled
    # past the plant's 1 s controller timeout, command_timeout, and its 3 cycles after were at 0.16-5 mm)
    after = [s for s in history if s["cycle"] > fast[-1]["cycle"]]
    print(f"{len(fast)} overspeed cycles of {sorted({s['ticks'] for s in fast})} ticks, rpm_mean"
          f" {min(s['rpm_mean'] for s in fast):.0f}..{max(s['rpm_mean'] for s in fast):.0f}; after:"
          f" {[(s['cycle'], worst_mm(s, digits=3), s['faults']) for s in after[:3]]}")
    assert any(s["faults"] == [] and worst(s) < 0.1 for s in after[:10]), after[:10]
    state = call(session, keys, "get_state")["result"]
    assert "overspeed" not in state["faults"] and not state["pending"]
    stalled = {"sample_gap", "plant_command_timeout"} & {f for s in history for f in s["faults"]}
    assert stalled or state["counters"]["resyncs"] == 0, stalled  # a stalled controller comes back by a crank jump
    assert_running(controller, emulator)

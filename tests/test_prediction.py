"""The controller's command horizon, in-process: predicting changes nothing, a prediction is what the
law would give on the predicted lifts, it drifts little from the commands that come, and a played
prediction keeps the tracking; a real-time record replays (ffva_service.tools.replay)."""
from __future__ import annotations

import numpy as np
import pytest

from ffva_service.control_kernel import CRANK_HISTORY_TICKS, predict_crank
from ffva_service.tools.cycle_figures import worst
from ffva_service.tools.replay import prediction_drift, predictions_needed, run_played
from ffva_service.tools.simulate import build, run, scenario_from_dict
from ffva_service.tools.scenarios import builtin_scenarios
from plant_emulator.engine import Crank, SpeedSchedule

TICKS_PER_CYCLE = 1200  # 1000 rpm at 10 kHz


def steady(cycles: int):
    return scenario_from_dict({**builtin_scenarios()["steady"], "cycles": cycles}, "steady")


def test_predicting_leaves_the_controller_as_it_was():
    scenario = steady(3)
    plain_ctrl, plain_plant = build(scenario)
    ctrl, plant = build(scenario)
    s_plain, _ = plain_plant.reset()
    s, _ = plant.reset()
    dt = 1.0 / scenario.fs_hz
    for k in range(3 * TICKS_PER_CYCLE):
        c_plain, st_plain = plain_ctrl.step(s_plain, dt)
        c, st = ctrl.step(s, dt)
        assert np.array_equal(c, c_plain) and st == st_plain, k
        p = ctrl.predict(300 if k % 7 == 0 else 20)
        if k % 97 == 0:  # a prediction does not depend on how far it reaches
            rows, gain = p.setpoints[:13].copy(), p.gain_v_per_mm
            short = ctrl.predict(13)
            assert np.array_equal(short.setpoints, rows) and short.gain_v_per_mm == gain
        s_plain, _ = plain_plant.step(c_plain)
        s, _ = plant.step(c)
    assert plain_ctrl.memory.digest() == ctrl.memory.digest()


def test_a_horizon_closes_the_inner_loop_except_where_the_lvdt_is_not_trusted():
    """Each valve's setpoints are its inner loop's references (gain: the inner gain) unless the law seats it
    without trusting its LVDT: then gain 0 and the setpoints are the volts it drives the valve down with."""
    scenario = steady(2)
    ctrl, plant = build(scenario)
    sample, _ = plant.reset()
    dt = 1.0 / scenario.fs_hz
    for _ in range(TICKS_PER_CYCLE):
        command, _ = ctrl.step(sample, dt)
        sample, _ = plant.step(command)
    kp = ctrl.models["intake_front"].inner_loop_gain_v_per_mm
    horizon = ctrl.predict(20)
    assert horizon.gain_v_per_mm == (kp,) * 4 and horizon.limit_v == ctrl.config.servo_limit_v
    assert np.all(np.abs(horizon.setpoints) < 10.0)  # lifts in mm (references), not volts at a limit
    ctrl.step(sample._replace(lvdt_mm=(99.0, *sample.lvdt_mm[1:])), dt)  # out of range: seated, not trusted
    horizon = ctrl.predict(20)
    assert horizon.gain_v_per_mm == (0.0, kp, kp, kp)
    assert np.all(horizon.setpoints[:, 0] <= -ctrl.config.fault_retract_v)


@pytest.mark.parametrize("schedule, bound_deg, constant_deg", [
    (SpeedSchedule.constant(1000.0), 0.3, 2.0), (SpeedSchedule.ramp(1.0, 11.0, 1000.0, 3000.0), 0.6, 5.0)])
def test_the_crank_is_predicted_from_its_last_cycle(schedule, bound_deg, constant_deg):
    """The firing ripple (1 %) repeats with the cycle: 300 ticks ahead at 10 kHz, the crank predicted as it
    went a cycle before, time-scaled to the speed now, stays within a few encoder counts of what the
    encoder then reads, where a constant speed errs by degrees. Measured (deterministic), worst over 25
    predictions: 0.20 deg against 2.5 at a steady 1000 rpm, 0.40 against 6.2 through a ramp from 1000 to
    3000 rpm over ten cycles."""
    crank = Crank(schedule, 0.01, 0.0, 3600)
    measured = np.empty(40_000)
    for k in range(measured.size):
        measured[k] = crank.encoder_count * 0.1
        crank.advance(1e-4)
    hist = np.zeros(CRANK_HISTORY_TICKS)
    predicted = np.empty(300)
    worst_deg, worst_constant_deg = 0.0, 0.0
    for n in range(15_000, measured.size - 300, 997):
        first = max(0, n - CRANK_HISTORY_TICKS)
        hist[np.arange(first, n) & (CRANK_HISTORY_TICKS - 1)] = measured[first:n]
        step_deg = (measured[n - 1] - measured[n - 21]) / 20.0
        predict_crank(hist, n, measured[n - 1], step_deg, predicted)
        worst_deg = max(worst_deg, float(np.abs(predicted - measured[n:n + 300]).max()))
        predict_crank(hist, 1, measured[n - 1], step_deg, predicted)  # no history: the constant speed
        worst_constant_deg = max(worst_constant_deg, float(np.abs(predicted - measured[n:n + 300]).max()))
    assert worst_deg < bound_deg and worst_constant_deg > constant_deg, (worst_deg, worst_constant_deg)


def test_a_prediction_drifts_little_from_the_commands_that_come():
    # 1000 rpm, hcci-recompression, cycles 6-12, every 10th tick predicting 300 ahead. Deterministic
    # (seeded, in-process); measured, |played - came| over the valves, median / p99 / max in V (the entry
    # played as a plant plays it, the inner loop closed on that tick's readings): j = 1: 0.0013 / 0.0054 /
    # 0.0075, j = 20: 0.0013 / 0.0075 / 0.038, j = 50: 0.0013 / 0.034 / 0.076, j = 300: 0.0014 / 0.100 /
    # 0.20 (a valve predicted to stay seated while Python arms its next event). With the crank predicted
    # at a constant speed through its firing ripple instead of from its last cycle, j = 300 gave 0.61 /
    # 1.33 (p99 / max); entries of servo volts played open loop gave 0.0059 / 0.022 / 0.032 at j = 1 (the
    # LVDT noise the real command answers) and 0.0052 / 0.021 / 0.035 at j = 20.
    drift = prediction_drift(steady(12), ages=(1, 20, 50, 300))
    assert drift[1]["median"] < 0.003 and drift[1]["max"] < 0.015, drift[1]
    assert drift[20]["p99"] < 0.015 and drift[20]["max"] < 0.05, drift[20]
    assert drift[50]["p99"] < 0.05 and drift[50]["max"] < 0.1, drift[50]
    assert drift[300]["median"] < 0.01 and drift[300]["p99"] < 0.2 and drift[300]["max"] < 0.4, drift[300]
    assert drift[300]["max"] > drift[20]["max"]  # it does grow with the reach: the figures are real


def stall_record(ticks: int, stalls: dict[int, int]) -> np.ndarray:
    """A record of commands played: every tick on time but, for each stall start k: length j, ticks
    k+1 ... k+j play message k's horizon (what a controller stalled after answering sample k gives)."""
    played = np.arange(ticks, dtype=np.int32)
    for k, j in stalls.items():
        played[k + 1:k + 1 + j] = k
    return played


def test_a_replay_of_an_all_on_time_record_is_the_simulation():
    scenario = steady(4)
    ticks = 4 * TICKS_PER_CYCLE + 5
    replay = run_played(scenario, np.arange(ticks, dtype=np.int32))
    reference = run(scenario, fused=False)["cycles"]
    assert replay["counts"] == {"on_time": ticks, "from_horizon": 0, "uncovered": 0}
    assert len(replay["cycles"]) == len(reference) == 4
    for mine, ref in zip(replay["cycles"], reference):
        for valve, figures in mine["valves"].items():
            assert figures == {k: ref["valves"][valve][k] for k in figures}, (mine["cycle"], valve)


def test_a_played_stall_of_two_ms_keeps_the_tracking():
    # stalls of 20 ticks (2 ms) on ramps and dwells of the steady cycles 9-11; measured (deterministic):
    # the worst valve's max error per cycle does not move (open-loop volts entries moved it by up to
    # 0.0021 mm); its other figures do
    scenario = steady(12)
    ticks = 12 * TICKS_PER_CYCLE
    base = run_played(scenario, np.arange(ticks, dtype=np.int32))["cycles"]
    starts = (8 * TICKS_PER_CYCLE + 130, 8 * TICKS_PER_CYCLE + 700, 9 * TICKS_PER_CYCLE + 55,
              9 * TICKS_PER_CYCLE + 1000, 10 * TICKS_PER_CYCLE + 400)
    played = stall_record(ticks, {k: 20 for k in starts})
    assert predictions_needed(played) == {k: 20 for k in starts}
    stalled = run_played(scenario, played)
    assert stalled["counts"] == {"on_time": ticks - 100, "from_horizon": 100, "uncovered": 0}

    moved = [worst(s) - worst(b) for s, b in zip(stalled["cycles"][8:11], base[8:11])]
    assert len(moved) == 3 and max(abs(m) for m in moved) < 0.001, moved
    assert stalled["cycles"][9] != base[9]  # the stalls did play something else


@pytest.mark.parametrize("age, from_cycle, bound_mm", [(2, 5, 0.003), (4, 5, 0.003), (8, 5, 0.003)])
def test_every_tick_playing_a_prediction_tracks_as_lockstep(age, from_cycle, bound_mm):
    # A real-time loop whose round trip is `age` periods plays, at every tick, the prediction made `age`
    # ticks before. Measured (deterministic): the worst valve's max error per cycle, cycles 5-15, moves
    # from lockstep's (0.022-0.030 mm) by at most 0.0012 mm at ages 1-8 (entries of servo volts played
    # open loop moved it by 0.0014-0.0086 mm at ages 1-5 and 0.036 mm at 8); from age 9 every tick is
    # late (FAULT_COMMAND_LATE) and the controller learns nothing (the next test)
    scenario = steady(16)
    ticks = 16 * TICKS_PER_CYCLE
    played = np.maximum(np.arange(ticks, dtype=np.int32) - age, 0)
    played[:age] = np.arange(age)
    base = run_played(scenario, np.arange(ticks, dtype=np.int32))["cycles"]
    late = run_played(scenario, played)

    assert late["counts"]["from_horizon"] == ticks - age
    moved = [abs(worst(a) - worst(b)) for a, b in zip(late["cycles"][from_cycle - 1:15], base[from_cycle - 1:15])]
    assert len(moved) == 16 - from_cycle and max(moved) < bound_mm, moved
    assert max(worst(c) for c in late["cycles"][from_cycle - 1:15]) < 0.05


def stalled(ticks: int, late_run: int, every: int = 600, age: int = 4) -> np.ndarray:
    """A record of a loop whose round trip is `age` ticks, stalled every `every` ticks for long enough that
    `late_run` ticks in a row play a prediction older than the 8-tick bound (the newest message held)."""
    played = np.maximum(np.arange(ticks, dtype=np.int32) - age, 0)
    played[:age] = np.arange(age)
    held = late_run + 8 - age + 1  # ticks of the stall: ages age .. 8 + late_run
    for t0 in range(every, ticks - every // 2, every):
        played[t0:t0 + held] = t0 - age
    return played


def test_stalls_of_up_to_2_ms_are_learned_through_and_track_as_lockstep():
    # Twice a cycle the round trip (4 ticks) stalls: 20 ticks in a row play a prediction 9-28 ticks old,
    # each flagged late. Runs up to 20 (2 ms) are tolerated: nothing is faulted, the learning goes on.
    # Measured (deterministic): cycles 5-15 at most 0.0006 mm from lockstep's (0.0092 with open-loop
    # volts entries), worst 0.030 mm. One tick longer and every segment is tainted: nothing is learned,
    # 0.37-0.39 mm a cycle.
    scenario = steady(16)
    ticks = 16 * TICKS_PER_CYCLE
    base = run_played(scenario, np.arange(ticks, dtype=np.int32))["cycles"]
    cycles = run_played(scenario, stalled(ticks, 20))["cycles"]
    assert not any(c["faults"] for c in cycles), [c["faults"] for c in cycles]
    moved = [abs(worst(a) - worst(b)) for a, b in zip(cycles[4:15], base[4:15])]
    assert max(moved) < 0.003 and max(worst(c) for c in cycles[4:15]) < 0.05, moved
    longer = run_played(scenario, stalled(ticks, 21))["cycles"]
    assert all("plant_command_late" in c["faults"] for c in longer[1:])
    assert min(worst(c) for c in longer[4:15]) > 0.2


def test_a_loop_whose_every_tick_is_late_stays_bounded_and_learns_nothing():
    # every tick plays a prediction 12 ticks (1.2 ms) old: each is late, so no segment is learned, and the
    # inner loop the plant closes keeps the valves near their references. Measured: 0.44-0.46 mm a cycle
    # (with entries of servo volts played open loop, 0.64-0.66 mm, and only with the predicted error
    # decaying: held, the valves diverged to 6 mm)
    scenario = steady(10)
    ticks = 10 * TICKS_PER_CYCLE
    played = np.maximum(np.arange(ticks, dtype=np.int32) - 12, 0)
    played[:12] = np.arange(12)
    cycles = run_played(scenario, played)["cycles"]
    assert len(cycles) == 9 and all("plant_command_late" in c["faults"] for c in cycles)
    per_cycle = [worst(c) for c in cycles]
    assert max(per_cycle) < 1.0, per_cycle


def test_a_record_that_plays_what_no_message_carried_is_refused():
    scenario = steady(1)
    with pytest.raises(ValueError, match="^tick 3 plays message 5: not one sent by then$"):
        run_played(scenario, np.array([0, 1, 2, 5], dtype=np.int32))
    with pytest.raises(ValueError, match="^tick 1 published no sample: a run with dropped samples does not replay$"):
        run_played(scenario, np.array([0, -2, 2], dtype=np.int32))
    far = np.zeros(2100, dtype=np.int32)
    with pytest.raises(ValueError, match="^the record plays entry 2099 of message 0: beyond any horizon$"):
        run_played(scenario, far)

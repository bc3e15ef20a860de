"""The plant side of the command horizon (plant_emulator.command_plan): the freshest message covering a
tick gives its command, with its age; what nothing covers is uncovered; the counts and the record."""
from __future__ import annotations

import numpy as np
import pytest

from ffva_service.rig import FAULT_COMMAND_LATE, FAULT_LVDT_OFFSET, Horizon, PlantSample
from plant_emulator.command_plan import AGE_BINS, CommandPlan, horizon_servo_v, late_after_ticks, mark_late

LVDT = (0.0,) * 4  # the readings a tick's entry closes the inner loop on (no effect on volts entries)


def horizon(seq: int, n: int) -> Horizon:
    """Predictions in volts whose values name their message and tick: seq + (tick offset) / 1000."""
    return Horizon(np.array([[seq + (j + 1) / 1000.0] * 4 for j in range(n)], dtype=np.float32), (0.0,) * 4, 10.0)


def test_on_time_commands_have_age_zero():
    plan = CommandPlan(64, record_ticks=10)
    for k in range(5):
        assert plan.offer(k, (float(k),) * 4, horizon(k, 3)) == 4
        servo, age = plan.take(k, LVDT)
        assert age == 0 and servo.tolist() == [float(k)] * 4
    assert plan.counts() == {"on_time": 5, "from_horizon": 0, "uncovered": 0, "age_ticks": {"p50": 0, "p99": 0, "max": 0}}
    assert plan.played[:5].tolist() == [0, 1, 2, 3, 4] and plan.played[5:].tolist() == [-2] * 5


def test_a_horizon_entry_closes_the_inner_loop_on_the_ticks_own_readings():
    """Where a valve's gain is positive its setpoints are the inner loop's reference (mm): the tick plays
    gain * (setpoint - reading), clipped to the limit; where it is 0 they are volts. The tick's own
    command is volts whatever its message's gains."""
    plan = CommandPlan(64)
    setpoints = np.array([[4.0, 4.0, 0.5, -0.1], [4.0, 4.0, 0.5, -0.1]], dtype=np.float32)
    plan.offer(0, (0.25, 0.5, 0.75, 1.0), Horizon(setpoints, (2.0, 2.0, 2.0, 0.0), 3.0))
    readings = (3.9, 1.0, 0.75, 5.0)
    servo, age = plan.take(0, readings)
    assert age == 0 and servo.tolist() == [0.25, 0.5, 0.75, 1.0]
    servo, age = plan.take(1, readings)
    assert age == 1
    assert servo.tolist() == pytest.approx([2.0 * (4.0 - 3.9), 3.0, 2.0 * (0.5 - 0.75), np.float32(-0.1)])
    assert horizon_servo_v(setpoints[1], (2.0, 2.0, 2.0, 0.0), 3.0, (4.0, 8.0, 0.5, 0.0)).tolist() == \
        pytest.approx([0.0, -3.0, 0.0, np.float32(-0.1)])  # clipped below as above


def test_a_late_tick_plays_the_freshest_message_covering_it():
    plan = CommandPlan(64, record_ticks=12)
    plan.offer(0, (0.0,) * 4, horizon(0, 10))
    assert plan.take(0, LVDT)[1] == 0
    plan.offer(1, (1.0,) * 4, horizon(1, 3))  # covers 1..4; message 0 covers 1..10
    assert plan.take(1, LVDT)[1] == 0
    for k in (2, 3, 4):  # the commands of 2, 3 and 4 are late: message 1's horizon plays
        servo, age = plan.take(k, LVDT)
        assert age == k - 1 and servo[0] == np.float32(1 + (k - 1) / 1000.0)
    for k in (5, 6):  # beyond message 1's horizon: message 0's, older but covering
        servo, age = plan.take(k, LVDT)
        assert age == k and servo[0] == np.float32(0 + k / 1000.0)
    late = plan.offer(3, (3.0,) * 4, horizon(3, 5))  # message 3 arrives at last: ticks 7 and 8 are still to come
    assert late == 2
    assert plan.take(7, LVDT) == (pytest.approx(np.full(4, np.float32(3.004))), 4)
    assert plan.take(8, LVDT)[1] == 5
    assert plan.take(9, LVDT)[1] == 9 and plan.take(10, LVDT)[1] == 10  # message 0's last entries
    assert plan.take(11, LVDT) == (None, -1)  # nothing covers 11
    counts = plan.counts()
    assert (counts["on_time"], counts["from_horizon"], counts["uncovered"]) == (2, 9, 1)
    assert counts["age_ticks"]["max"] == 10
    assert plan.played.tolist() == [0, 1, 1, 1, 1, 0, 0, 3, 3, 0, 0, -1]


def test_an_older_message_never_replaces_a_fresher_entry():
    plan = CommandPlan(64)
    plan.offer(5, (5.0,) * 4, horizon(5, 4))  # 5..9
    assert plan.offer(3, (3.0,) * 4, horizon(3, 10)) == 6  # 3..13, less 5..9, where message 5 is fresher
    assert [plan.take(k, LVDT)[1] for k in range(3, 14)] == [0, 1, 0, 1, 2, 3, 4, 7, 8, 9, 10]


def test_a_message_for_ticks_already_applied_is_counted_as_too_late():
    plan = CommandPlan(64)
    for k in range(4):
        plan.take(k, LVDT)
    assert plan.offer(2, (2.0,) * 4) == 0  # its tick has gone
    assert plan.offer(2, (2.0,) * 4, horizon(2, 1)) == 0  # so has its one prediction (tick 3)
    assert plan.offer(2, (2.0,) * 4, horizon(2, 2)) == 1  # tick 4 is still to come
    assert plan.take(4, LVDT) == (pytest.approx(np.full(4, np.float32(2.002))), 2)
    assert plan.counts()["uncovered"] == 4


def test_skipped_ticks_are_neither_taken_nor_counted():
    plan = CommandPlan(64, record_ticks=3)
    plan.offer(0, (0.0,) * 4, horizon(0, 2))
    plan.take(0, LVDT)
    plan.skip(1)
    assert plan.take(2, LVDT)[1] == 2
    assert plan.counts()["on_time"] == 1 and plan.counts()["from_horizon"] == 1
    assert plan.played.tolist() == [0, -2, 0]


def test_the_ring_wraps_and_old_slots_do_not_leak():
    plan = CommandPlan(16)
    for k in range(100):
        plan.offer(k, (float(k),) * 4, horizon(k, 7) if k % 10 == 0 else None)
        if k % 10 == 5:  # 5, 15, ...: late; the previous long message covers them (age 5)
            continue
        assert plan.take(k, LVDT) == (pytest.approx(np.full(4, float(k))), 0)
    # ticks 5, 15, ... were never taken: nothing was taken for them, nothing is counted
    assert plan.counts()["on_time"] == 90
    stale = CommandPlan(16)
    stale.offer(0, (1.0,) * 4)
    for k in range(1, 17):
        assert stale.take(k, LVDT) == (None, -1)  # tick 16 shares slot 0 with tick 0: no leak


def test_ages_beyond_the_histogram_are_binned_and_the_max_kept():
    plan = CommandPlan(512)
    plan.offer(0, (0.0,) * 4, horizon(0, 200))
    ages = [plan.take(k, LVDT)[1] for k in range(0, 201)]
    assert ages == list(range(201))
    counts = plan.counts()
    assert counts["age_ticks"]["max"] == 200 and counts["age_ticks"]["p99"] == AGE_BINS - 1
    assert counts["age_ticks"]["p50"] == AGE_BINS - 1  # 138 of the 201 are 63 or more


def test_a_tick_is_late_beyond_the_age_that_tracks_as_lockstep():
    assert late_after_ticks(10_000.0) == 8 and late_after_ticks(5_000.0) == 4 and late_after_ticks(2_000.0) == 1
    sample = PlantSample(7, 7e-4, 0.5, 5, (0.0,) * 4, 206.8, FAULT_LVDT_OFFSET)
    assert mark_late(sample, 0, 4) is sample and mark_late(sample, 4, 4) is sample
    assert mark_late(sample, 5, 4).fault_flags == FAULT_LVDT_OFFSET | FAULT_COMMAND_LATE
    assert mark_late(sample, -1, 4).fault_flags == FAULT_LVDT_OFFSET | FAULT_COMMAND_LATE  # nothing covered it
    assert mark_late(sample, 5, 4)._replace(fault_flags=FAULT_LVDT_OFFSET) == sample


def test_bad_sizes_are_refused():
    with pytest.raises(ValueError, match="^ring_ticks must be a power of two, got 100$"):
        CommandPlan(100)
    with pytest.raises(ValueError, match="^a horizon of 8 ticks does not fit a plan of 16$"):
        CommandPlan(16).offer(0, (0.0,) * 4, horizon(0, 8))


def test_realtime_pacing_catches_up_to_a_bound_then_reanchors():
    """Up to catch_up_s behind, the anchor stays (the ticks due run at once); further behind it moves to
    now, so the next tick is a full period away, and the overrun is told."""
    from plant_emulator.server import paced_anchor

    period = 1e-4
    assert paced_anchor(10.0, 100, 10.0 + 100 * period + 0.5e-4, period, 1e-3) == (10.0, False)  # half a tick late
    assert paced_anchor(10.0, 100, 10.0 + 100 * period + 0.9e-3, period, 1e-3) == (10.0, False)  # 9 ticks late
    anchor, overrun = paced_anchor(10.0, 100, 10.0 + 100 * period + 1.5e-3, period, 1e-3)
    assert overrun and anchor == pytest.approx(10.0 + 1.5e-3, abs=1e-12)

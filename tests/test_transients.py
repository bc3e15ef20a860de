"""The transient planner: lift / duration / phase / mode requests, steps and ramps, composition of
stacked transients, conflicts, all-or-nothing validation, the records of pending and past transients."""
from __future__ import annotations

import pytest

from ffva_service import control_kernel as K
from ffva_service.controller import HeadController
from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import Strategy, ValveEvent, check, preset
from ffva_service.transients import (MAX_RAMP_CYCLES, PlanError, TransientPlanner, TransientRequest, plan_transient,
                                     violation_dict)

EXHAUST = ["exhaust_front", "exhaust_rear"]
INTAKE = ["intake_front", "intake_rear"]


@pytest.fixture
def controller(rig_models):
    return HeadController(rig_models, preset("hcci-recompression"))


@pytest.fixture
def planner():
    return TransientPlanner()


def request(**args) -> TransientRequest:
    return TransientRequest.from_args(args)


def schedule(controller) -> list[tuple[int, Strategy]]:
    return [(c, s) for c, s in controller.pending]


def event(strategy: Strategy, valve: str, i: int = 0) -> ValveEvent:
    return strategy.valves[valve][i]


def at(controller, cycle: int, valve: str, i: int = 0) -> ValveEvent:
    return event(controller.strategy_for_cycle(cycle), valve, i)


# ------------------------------------------------------------------------------------ steps and ramps
def test_lift_ramp_interpolates_the_lift_over_consecutive_cycles(controller, planner):
    t = planner.submit(request(kind="lift", valves=EXHAUST, value=3.0, ramp_cycles=4, at_cycle=5), controller)
    assert t.to_dict() == {"id": 1, "kind": "lift", "valves": EXHAUST, "value": 3.0, "strategy": None, "ramp_cycles": 4,
                           "first_cycle": 5, "last_cycle": 8, "cycles": [5, 6, 7, 8], "requested_at": 0,
                           "state": "pending"}
    assert [c for c, _ in schedule(controller)] == [1, 5, 6, 7, 8]
    for cycle, lift in [(4, 4.0), (5, 3.75), (6, 3.5), (7, 3.25), (8, 3.0), (30, 3.0)]:
        for v in EXHAUST:
            assert at(controller, cycle, v) == ValveEvent(480.0, 670.0, lift, 4.1), cycle
        for v in INTAKE:  # untouched
            assert at(controller, cycle, v) == ValveEvent(770.0, 960.0, 4.0, 4.1)


def test_duration_step_moves_close_deg_at_one_cycle(controller, planner):
    t = planner.submit(request(kind="duration", valves=["exhaust_rear"], value=15.0, at_cycle=3), controller)
    assert (t.first_cycle, t.last_cycle, t.valves) == (3, 3, ("exhaust_rear",))
    assert at(controller, 2, "exhaust_rear") == ValveEvent(480.0, 670.0, 4.0, 4.1)
    assert at(controller, 3, "exhaust_rear") == ValveEvent(480.0, 685.0, 4.0, 4.1)
    assert at(controller, 3, "exhaust_front") == ValveEvent(480.0, 670.0, 4.0, 4.1)


def test_phase_ramp_moves_both_edges_negative_advances_positive_retards(controller, planner):
    planner.submit(request(kind="phase", valves=EXHAUST, value=-20.0, ramp_cycles=2, at_cycle=4), controller)
    assert [(at(controller, c, "exhaust_front").open_deg, at(controller, c, "exhaust_front").close_deg)
            for c in (3, 4, 5)] == [(480.0, 670.0), (470.0, 660.0), (460.0, 650.0)]
    planner.submit(request(kind="phase", valves=["intake_front"], value=10.0, at_cycle=4), controller)
    assert at(controller, 4, "intake_front") == ValveEvent(60.0, 250.0, 4.0, 4.1)  # 770 + 10 deg, later


def test_phase_ramp_interpolates_the_shift_across_the_cycle_boundary(controller, planner):
    # intake opens at 770 = 50 deg of the next cycle; -60 deg takes it to 710, through 0 / 720
    planner.submit(request(kind="phase", valves=INTAKE, value=-60.0, ramp_cycles=2, at_cycle=2), controller)
    assert at(controller, 2, "intake_rear") == ValveEvent(20.0, 210.0, 4.0, 4.1)
    assert at(controller, 3, "intake_rear") == ValveEvent(710.0, 900.0, 4.0, 4.1)


def test_ramp_starts_next_cycle_by_default(controller, planner):
    t = planner.submit(request(kind="lift", valves=["intake_front"], value=3.5, ramp_cycles=1), controller)
    assert (t.first_cycle, t.last_cycle) == (controller.cycle + 1, controller.cycle + 1)
    assert at(controller, 1, "intake_front").lift_mm == 3.5


# ------------------------------------------------------------------------------------ mode changes
def test_mode_step_computes_the_valves_that_change(controller, planner):
    t = planner.submit(request(kind="mode", strategy="si-eivc", at_cycle=6), controller)
    assert t.valves == tuple(VALVE_NAMES) and t.strategy == "si-eivc"
    assert controller.strategy_for_cycle(5).name == "hcci-recompression"
    assert controller.strategy_for_cycle(6) == preset("si-eivc")


def test_mode_ramp_needs_the_same_events_and_ramps(controller, planner):
    with pytest.raises(PlanError, match="exhaust_front has 1 event.*ramp_ms \\[4.1\\] against 1 with \\[6.0\\]") as e:
        planner.submit(request(kind="mode", strategy="si-eivc", ramp_cycles=3, at_cycle=6), controller)
    assert e.value.code == "bad_request"
    assert schedule(controller) == [(1, preset("hcci-recompression"))]
    assert planner.listing(0) == {"pending": [], "past": []}


def test_mode_ramp_interpolates_open_close_and_lift_of_each_event(controller, planner):
    base = preset("hcci-recompression")
    # exhaust: 480->670 at 4 mm to 470->700 at 3 mm; intake: 770 (50) -> 700, the short way round (-70 deg)
    target = Strategy("wide", {**base.valves, "exhaust_front": (ValveEvent(470.0, 700.0, 3.0, 4.1),),
                               "exhaust_rear": (ValveEvent(470.0, 700.0, 3.0, 4.1),),
                               "intake_front": (ValveEvent(700.0, 890.0, 4.0, 4.1),)})
    t = planner.submit(request(kind="mode", strategy=target.to_dict(), ramp_cycles=2, at_cycle=3), controller)
    assert t.valves == ("intake_front", "exhaust_front", "exhaust_rear") and t.strategy == "wide"
    mid = controller.strategy_for_cycle(3)
    assert mid.name == "hcci-recompression->wide 1/2"
    assert event(mid, "exhaust_front") == ValveEvent(475.0, 685.0, 3.5, 4.1)
    assert event(mid, "intake_front") == ValveEvent(15.0, 205.0, 4.0, 4.1)
    assert event(mid, "intake_rear") == ValveEvent(770.0, 960.0, 4.0, 4.1)
    assert controller.strategy_for_cycle(4) == target


# ------------------------------------------------------------------------------------ composition
def test_stacked_transients_on_different_valves_compose(controller, planner):
    planner.submit(request(kind="lift", valves=EXHAUST, value=3.0, ramp_cycles=4, at_cycle=5), controller)
    planner.submit(request(kind="phase", valves=["intake_front"], value=-10.0, at_cycle=6), controller)
    # B starts inside A's ramp: A's remaining steps keep going, with B's intake under them
    rows = [(c, at(controller, c, "exhaust_front").lift_mm, at(controller, c, "intake_front").open_deg)
            for c in range(4, 10)]
    assert rows == [(4, 4.0, 50.0), (5, 3.75, 50.0), (6, 3.5, 40.0), (7, 3.25, 40.0), (8, 3.0, 40.0), (9, 3.0, 40.0)]
    # and one starting before the pending ones still lets them run, from its own base
    planner.submit(request(kind="duration", valves=["intake_rear"], value=-5.0, at_cycle=2, ramp_cycles=0), controller)
    assert at(controller, 2, "intake_rear") == ValveEvent(50.0, 235.0, 4.0, 4.1)
    s7 = controller.strategy_for_cycle(7)
    assert (event(s7, "intake_rear"), event(s7, "intake_front").open_deg, event(s7, "exhaust_rear").lift_mm) == (
        ValveEvent(50.0, 235.0, 4.0, 4.1), 40.0, 3.25)


def test_a_later_strategy_change_takes_its_valves_over(controller, planner):
    controller.schedule_strategy(preset("si-eivc"), at_cycle=10)
    planner.submit(request(kind="lift", valves=EXHAUST, value=3.0, at_cycle=4), controller)
    assert at(controller, 9, "exhaust_front").lift_mm == 3.0
    assert controller.strategy_for_cycle(10) == preset("si-eivc")


# ------------------------------------------------------------------------------------ refusals
def test_a_second_transient_on_a_valve_with_one_pending_is_a_conflict(controller, planner):
    planner.submit(request(kind="lift", valves=EXHAUST, value=3.0, ramp_cycles=2, at_cycle=5), controller)
    before, listing = schedule(controller), planner.listing(0)
    with pytest.raises(PlanError, match="exhaust_rear has transient 1 pending") as e:
        planner.submit(request(kind="phase", valves=["exhaust_rear"], value=5.0, at_cycle=20), controller)
    assert e.value.code == "conflict"
    with pytest.raises(PlanError) as e:  # a mode change touching the exhaust too
        planner.submit(request(kind="mode", strategy="si-eivc", at_cycle=20), controller)
    assert e.value.code == "conflict"
    assert schedule(controller) == before and planner.listing(0) == listing
    planner.update(7)  # done after its last cycle (6): the valve is free again
    assert planner.listing(7)["past"][0]["state"] == "done"


def test_a_scheduled_change_inside_the_transient_cycles_is_a_conflict(controller, planner):
    controller.schedule_strategy(preset("si-eivc"), at_cycle=6)
    before = schedule(controller)
    with pytest.raises(PlanError, match="strategy change scheduled at cycle 6, inside the transient's cycles 5..7") as e:
        planner.submit(request(kind="lift", valves=EXHAUST, value=3.0, ramp_cycles=3, at_cycle=5), controller)
    assert e.value.code == "conflict" and schedule(controller) == before


def test_an_infeasible_target_is_invalid_and_changes_nothing(controller, planner):
    before = schedule(controller)
    with pytest.raises(PlanError) as e:
        planner.submit(request(kind="lift", valves=["exhaust_front"], value=12.5, at_cycle=5), controller)
    err = e.value
    assert err.code == "invalid" and err.message.startswith("cycle 5: exhaust_front event 0: lift 12.5 mm outside")
    lifts = [v for v in err.violations if v.limit == "lift_range"]
    assert lifts and lifts[0].valve == "exhaust_front" and lifts[0].value == 12.5 and lifts[0].bound == 12.0
    d = violation_dict(lifts[0])
    assert {"valve", "event", "limit", "message", "value", "bound"} <= set(d) and d["event"] == 0
    assert schedule(controller) == before and planner.listing(0) == {"pending": [], "past": []}


def test_one_infeasible_intermediate_step_refuses_the_whole_ramp(rig_models):
    # A 6.8 mm exhaust event moved by +330 deg: both ends keep clear of the piston, but half way
    # (+165 deg) it would sit at full lift over TDC, where the clearance is 7 mm less a 0.5 mm margin.
    base = preset("hcci-recompression")
    start = Strategy("tall", {**base.valves, "exhaust_front": (ValveEvent(400.0, 640.0, 6.8, 5.2),)})
    controller, planner = HeadController(rig_models, start), TransientPlanner()
    check(start.with_phase_shift("exhaust_front", 330.0))
    with pytest.raises(PlanError) as e:
        planner.submit(request(kind="phase", valves=["exhaust_front"], value=330.0, ramp_cycles=2, at_cycle=4), controller)
    assert e.value.code == "invalid" and e.value.message.startswith("cycle 4 (step 1 of 2)")
    assert {(v.valve, v.limit) for v in e.value.violations} == {("exhaust_front", "piston_clearance")}
    assert schedule(controller) == [(1, start)] and planner.listing(0)["pending"] == []
    t = planner.submit(request(kind="phase", valves=["exhaust_front"], value=330.0, at_cycle=4), controller)  # a step is fine
    assert t.last_cycle == 4 and at(controller, 4, "exhaust_front") == ValveEvent(10.0, 250.0, 6.8, 5.2)


def test_a_duration_that_leaves_no_event_is_invalid(controller, planner):
    with pytest.raises(PlanError, match="outside \\(0, 720\\)") as e:
        planner.submit(request(kind="duration", valves=EXHAUST, value=-200.0, at_cycle=5), controller)
    assert e.value.code == "invalid" and schedule(controller) == [(1, preset("hcci-recompression"))]


@pytest.mark.parametrize("args, message", [
    ({}, "kind must be one of"),
    ({"kind": "warp", "valves": EXHAUST, "value": 1.0}, "kind must be one of"),
    ({"kind": "lift", "value": 3.0}, "valves must be a non-empty list"),
    ({"kind": "lift", "valves": [], "value": 3.0}, "valves must be a non-empty list"),
    ({"kind": "lift", "valves": ["exhaust_middle"], "value": 3.0}, "unknown valve 'exhaust_middle'"),
    ({"kind": "lift", "valves": ["exhaust_front", "exhaust_front"], "value": 3.0}, "must not repeat"),
    ({"kind": "lift", "valves": EXHAUST}, "value must be a finite number"),
    ({"kind": "lift", "valves": EXHAUST, "value": float("nan")}, "value must be a finite number"),
    ({"kind": "lift", "valves": EXHAUST, "value": True}, "value must be a finite number"),
    ({"kind": "lift", "valves": EXHAUST, "value": 3.0, "ramp_cycles": -1}, "ramp_cycles must be an integer"),
    ({"kind": "lift", "valves": EXHAUST, "value": 3.0, "ramp_cycles": MAX_RAMP_CYCLES + 1}, "ramp_cycles"),
    ({"kind": "lift", "valves": EXHAUST, "value": 3.0, "at_cycle": 2.5}, "at_cycle must be an integer"),
    ({"kind": "lift", "valves": EXHAUST, "value": 3.0, "strategy": "si-eivc"}, "takes a value, not a strategy"),
    ({"kind": "lift", "valves": EXHAUST, "value": 3.0, "speed": 2}, "unknown field"),
    ({"kind": "mode"}, "needs a strategy"),
    ({"kind": "mode", "strategy": "si-turbo"}, "unknown preset 'si-turbo'"),
    ({"kind": "mode", "strategy": {"valves": {"intake_front": "x"}}}, "must be a list of events"),
    ({"kind": "mode", "strategy": 7}, "preset name or a strategy object"),
    ({"kind": "mode", "strategy": "si-eivc", "value": 2.0}, "takes a strategy, not a value"),
])
def test_malformed_requests_are_bad_requests(args, message):
    with pytest.raises(PlanError, match=message) as e:
        TransientRequest.from_args(args)
    assert e.value.code == "bad_request"


def test_a_cycle_already_started_is_a_bad_request(rig_models):
    with pytest.raises(PlanError, match="at_cycle 3 has already started \\(now in cycle 3\\)") as e:
        plan_transient(request(kind="lift", valves=EXHAUST, value=3.0, at_cycle=3), now_cycle=3,
                       strategy_for_cycle=lambda c: preset("hcci-recompression"), pending=[],
                       limits=HeadController(rig_models, preset("hcci-recompression")).config.limits)
    assert e.value.code == "bad_request"


# ------------------------------------------------------------------------------------ records
def test_states_move_pending_active_done_and_the_history_is_bounded(controller):
    planner = TransientPlanner(history=3)
    t = planner.submit(request(kind="lift", valves=["intake_front"], value=3.5, ramp_cycles=3, at_cycle=2), controller)
    assert [t.state_at(c) for c in (1, 2, 4, 5)] == ["pending", "active", "active", "done"]
    assert planner.listing(3)["pending"][0]["state"] == "active"
    assert planner.listing(5) == {"pending": [], "past": [{**t.to_dict(), "state": "done"}]}
    for i in range(5):
        planner.submit(request(kind="lift", valves=["intake_rear"], value=3.0 + 0.1 * i, at_cycle=10 + i), controller)
        planner.update(10 + i + 1)
    past = planner.listing(20)["past"]
    assert [p["id"] for p in past] == [4, 5, 6] and all(p["state"] == "done" for p in past)


def test_a_whole_strategy_change_cancels_the_transients_it_replaces(controller, planner):
    a = planner.submit(request(kind="lift", valves=EXHAUST, value=3.0, ramp_cycles=4, at_cycle=5), controller)
    b = planner.submit(request(kind="lift", valves=INTAKE, value=3.0, at_cycle=3), controller)
    cycle = controller.schedule_strategy(preset("si-eivc"), at_cycle=7)
    assert [t.id for t in planner.cancel_from(cycle, now_cycle=0)] == [a.id]
    listing = planner.listing(0)
    assert [t["id"] for t in listing["pending"]] == [b.id]
    assert listing["past"] == [{**a.to_dict(), "state": "cancelled"}]


# ------------------------------------------------------------------------------------ cancelling
def test_cancelling_a_pending_transient_gives_back_the_schedule_without_it(controller, planner):
    before = schedule(controller)
    a = planner.submit(request(kind="lift", valves=EXHAUST, value=3.0, ramp_cycles=4, at_cycle=5), controller)
    b = planner.submit(request(kind="phase", valves=["intake_front"], value=-10.0, at_cycle=6), controller)
    assert at(controller, 9, "exhaust_front").lift_mm == 3.0 and at(controller, 9, "intake_front").open_deg == 40.0
    assert planner.cancel(a.id, controller).state == "cancelled"
    # the exhaust keeps its 4 mm everywhere, b's step at 6 stays, and a's own steps are gone
    assert [c for c, _ in schedule(controller)] == [1, 6]
    for c in range(1, 12):
        assert at(controller, c, "exhaust_front").lift_mm == 4.0, c
        assert at(controller, c, "intake_front").open_deg == (40.0 if c >= 6 else 50.0), c
    listing = planner.listing(0)
    assert [t["id"] for t in listing["pending"]] == [b.id] and listing["past"] == [{**a.to_dict(), "state": "cancelled"}]
    planner.cancel(b.id, controller)
    assert schedule(controller) == before
    # the valves are free again
    planner.submit(request(kind="lift", valves=EXHAUST, value=3.5, at_cycle=5), controller)


def test_cancelling_keeps_what_a_later_change_set_on_the_same_valves(controller, planner):
    controller.schedule_strategy(preset("si-eivc"), at_cycle=10)
    a = planner.submit(request(kind="lift", valves=EXHAUST, value=3.0, at_cycle=4), controller)
    planner.cancel(a.id, controller)
    assert at(controller, 9, "exhaust_front").lift_mm == 4.0
    assert controller.strategy_for_cycle(10) == preset("si-eivc")
    assert [c for c, _ in schedule(controller)] == [1, 10]


def test_only_a_pending_transient_can_be_cancelled_and_a_refusal_changes_nothing(controller, planner):
    t = planner.submit(request(kind="lift", valves=["intake_rear"], value=3.0, ramp_cycles=2, at_cycle=2), controller)
    with pytest.raises(PlanError, match="no transient 99") as e:
        planner.cancel(99, controller)
    assert e.value.code == "not_found"
    controller._kernel.g[K.G_CYCLE] = 2.0  # the controller is in cycle 2: the ramp has started
    before, listing = schedule(controller), planner.listing(2)
    with pytest.raises(PlanError, match=r"transient 1 started at cycle 2 \(now in cycle 2\)") as e:
        planner.cancel(t.id, controller)
    assert e.value.code == "conflict" and schedule(controller) == before and planner.listing(2) == listing
    controller._kernel.g[K.G_CYCLE] = 5.0
    with pytest.raises(PlanError, match="transient 1 is done: nothing to cancel") as e:
        planner.cancel(t.id, controller)
    assert e.value.code == "conflict"


def test_cancelling_a_mode_transient_leaves_the_strategy_and_its_name(controller, planner):
    before = schedule(controller)
    t = planner.submit(request(kind="mode", strategy="si-eivc", at_cycle=4), controller)
    assert controller.strategy_for_cycle(6).valves == preset("si-eivc").valves
    planner.cancel(t.id, controller)
    assert schedule(controller) == before
    assert controller.strategy_for_cycle(8) == preset("hcci-recompression")

"""The strategy schedule over the controller RPC, without zenoh (a real HeadController, the stand-in
service of test_controller_rpc): scheduled changes are listed with what scheduled them, a write that
replaces the schedule from its cycle on names the changes it superseded, and one change can be taken
back, that one only, unless it is a transient's step or its cycle has started."""
from __future__ import annotations

import pytest

from ffva_service.controller import HeadController
from ffva_service.controller_rpc import ControllerRpc
from ffva_service.strategy import preset
from test_controller_rpc import Host, serve


@pytest.fixture
def rpc(rig_models) -> ControllerRpc:
    controller = HeadController(rig_models, preset("hcci-recompression"))
    return ControllerRpc(controller, Host(controller))


def ok(rpc: ControllerRpc, op: str, **args) -> dict:
    reply = serve(rpc, op, **args)
    assert reply["ok"], reply
    return reply["result"]


def refused(rpc: ControllerRpc, op: str, code: str, **args) -> str:
    reply = serve(rpc, op, **args)
    assert not reply["ok"] and reply["error"]["code"] == code, reply
    return reply["error"]["message"]


def brief(schedule: dict) -> list[tuple]:
    return [(c["cycle"], c["strategy"]["name"], c["source"], c["transients"]) for c in schedule["changes"]]


def test_scheduled_changes_are_listed_and_a_write_says_which_it_supersedes(rpc):
    assert ok(rpc, "get_schedule") == {"cycle": 0, "changes": [], "more": 0}  # the start-up strategy is none
    first = ok(rpc, "set_strategy", strategy="si-eivc", at_cycle=5)
    assert first["superseded"] == [] and first["superseded_more"] == 0
    ok(rpc, "set_strategy", valves={"intake_front": []}, at_cycle=8)
    step = ok(rpc, "transient", kind="lift", valves=["exhaust_front"], value=3.0, ramp_cycles=0, at_cycle=10)
    schedule = ok(rpc, "get_schedule")
    assert brief(schedule) == [(5, "si-eivc", "put", []), (8, "si-eivc", "patch", []),
                               (10, "si-eivc", "transient", [step["id"]])]
    assert schedule["changes"][1]["strategy"]["valves"]["intake_front"] == []
    assert schedule["changes"][2]["strategy"]["valves"]["exhaust_front"][0]["lift_mm"] == 3.0

    # a PUT without at_cycle takes the next cycle: the three changes after it are superseded, and said so
    change = ok(rpc, "set_strategy", strategy="si-conventional")
    assert change["cycle"] == 1
    assert change["superseded"] == [
        {"cycle": 5, "strategy": "si-eivc", "source": "put", "transients": []},
        {"cycle": 8, "strategy": "si-eivc", "source": "patch", "transients": []},
        {"cycle": 10, "strategy": "si-eivc", "source": "transient", "transients": [step["id"]]}]
    assert change["cancelled_transients"] == [step["id"]]
    assert brief(ok(rpc, "get_schedule")) == []  # cycle 1 replaced the start-up strategy: nothing scheduled
    # a write after the last scheduled change supersedes nothing
    ok(rpc, "set_strategy", strategy="si-eivc", at_cycle=20)
    assert ok(rpc, "set_strategy", strategy="hcci-rebreathing", at_cycle=21)["superseded"] == []
    assert brief(ok(rpc, "get_schedule")) == [(20, "si-eivc", "put", []), (21, "hcci-rebreathing", "put", [])]


def test_one_scheduled_change_is_taken_back_and_the_later_ones_stay(rpc):
    controller = rpc.controller
    ok(rpc, "set_strategy", strategy="si-eivc", at_cycle=5)
    ok(rpc, "set_strategy", strategy="si-conventional", at_cycle=9)
    taken = ok(rpc, "unschedule_strategy", cycle=5)
    assert taken["cycle"] == 5
    assert taken["cancelled"] == {"cycle": 5, "strategy": "si-eivc", "source": "put", "transients": []}
    assert taken["strategy"] == preset("hcci-recompression").to_dict()  # what cycles 5-8 play now
    assert [controller.strategy_for_cycle(c).name for c in (4, 5, 8, 9)] == \
        ["hcci-recompression", "hcci-recompression", "hcci-recompression", "si-conventional"]
    assert brief(ok(rpc, "get_schedule")) == [(9, "si-conventional", "put", [])]
    assert "no strategy change scheduled for cycle 5" in refused(rpc, "unschedule_strategy", "not_found", cycle=5)
    for bad in (0, "9", None):
        assert refused(rpc, "unschedule_strategy", "bad_request", cycle=bad) == \
            "unschedule_strategy: cycle must be a positive integer"


def test_a_transient_step_is_the_transients_to_cancel(rpc):
    ok(rpc, "set_strategy", strategy="si-eivc", at_cycle=3)
    ramp = ok(rpc, "transient", kind="lift", valves=["exhaust_rear"], value=3.0, ramp_cycles=3, at_cycle=6)
    assert ramp["cycles"] == [6, 7, 8]
    assert brief(ok(rpc, "get_schedule")) == [(3, "si-eivc", "put", [])] + \
        [(c, "si-eivc", "transient", [ramp["id"]]) for c in (6, 7, 8)]
    message = refused(rpc, "unschedule_strategy", "conflict", cycle=7)
    assert message == f"cycle 7 is a step of transient {ramp['id']}: cancel the transient instead"
    assert len(ok(rpc, "get_schedule")["changes"]) == 4  # nothing changed
    ok(rpc, "cancel_transient", id=ramp["id"])
    assert brief(ok(rpc, "get_schedule")) == [(3, "si-eivc", "put", [])]

"""The controller RPC's ops without zenoh: request payloads in, reply payloads out, against a real
HeadController and a stand-in for the service (its owner runs each task at once, or never)."""
from __future__ import annotations

import time
from pathlib import Path

import pytest

from ffva_service import wire
from ffva_service.controller import HeadController
from ffva_service.controller_rpc import TASK_TIMEOUT_S, ControllerRpc
from ffva_service.strategy import preset


class Host:
    rig = "rig7"
    fs_hz = 10_000.0

    def __init__(self, controller: HeadController, *, owner_runs: bool = True) -> None:
        self.controller = controller
        self.owner_runs = owner_runs
        self.stopping = False
        self.models_error: Exception | None = None

    def submit(self, task) -> None:
        if self.owner_runs:
            task.run(self.controller)

    def loop_state(self, snap: dict) -> dict:
        return {**snap, "state": "running", "seq": 41, "time_s": 0.0041}

    def loop_timing(self) -> dict:
        return {"timing": {}, "tick_rate_hz": 9999.0}

    def read_models(self):
        raise self.models_error


@pytest.fixture
def controller(rig_models):
    return HeadController(rig_models, preset("hcci-recompression"))


def serve(rpc: ControllerRpc, op: str, *, arrived: float | None = None, **args) -> dict:
    payload = wire.encode_rpc_request(op, **args)
    return wire.decode_rpc_reply(rpc.serve(payload, time.monotonic() if arrived is None else arrived))


def test_reads_and_a_strategy_change_go_through_the_owner(controller):
    rpc = ControllerRpc(controller, Host(controller))
    state = serve(rpc, "get_state")["result"]
    assert state["rig"] == "rig7" and state["seq"] == 41 and state["tick_rate_hz"] == 9999.0
    assert state["strategy"]["name"] == "hcci-recompression"
    changed = serve(rpc, "set_strategy", strategy="si-eivc", at_cycle=5)["result"]
    assert changed["cycle"] == 5 and changed["strategy"]["name"] == "si-eivc" and changed["cancelled_transients"] == []
    assert controller.strategy_for_cycle(5).name == "si-eivc"
    assert serve(rpc, "get_strategy")["result"] == {"strategy": preset("hcci-recompression").to_dict(), "cycle": 0}
    assert rpc.counts == {"rpc_requests": 3, "rpc_errors": 0}
    reset = serve(rpc, "reset_learned", kinds=["integrators", "memories"], valves=["exhaust_rear", "intake_front"])
    assert reset["result"] == {"cycle": 1, "kinds": ["memories", "integrators"], "valves": ["intake_front", "exhaust_rear"]}
    assert controller.pending_resets == [reset["result"]]


@pytest.mark.parametrize("op, args, message", [
    ("set_strategy", {"strategy": "si-eivc", "valves": {}}, "set_strategy: give either strategy"),
    ("set_strategy", {"strategy": "si-eivc", "at_cycle": 2.0}, "set_strategy: at_cycle must be an integer"),
    ("set_strategy", {"strategy": "diesel"}, "set_strategy: strategy: unknown preset 'diesel'"),
    ("set_strategy", {"strategy": "si-eivc", "dry_run": 1}, "set_strategy: dry_run must be true or false"),
    ("cancel_transient", {"id": 0}, "cancel_transient: id must be a positive integer"),
    ("history", {"last": "all"}, "history: last must be a positive integer"),
    ("history", {"first": 3}, "history: unknown field(s) 'first'; fields are last"),
    ("transient", {"kind": "lift", "valves": ["exhaust_front"]}, "transient: value must be a finite number"),
    ("reset_learned", {"kinds": "memories"}, "reset_learned: kinds must be a non-empty list of memories, integrators"),
    ("reset_learned", {"kinds": ["memories", "weights"]}, "reset_learned: learned state to reset: 'weights'"),
    ("reset_learned", {"kinds": ["memories"], "valves": []}, "reset_learned: valves must be a non-empty list"),
    ("reset_learned", {"kinds": ["integrators"], "valves": ["intake"]}, "reset_learned: valves to reset: 'intake'"),
])
def test_bad_arguments_are_bad_requests_and_change_nothing(controller, op, args, message):
    rpc = ControllerRpc(controller, Host(controller))
    reply = serve(rpc, op, **args)
    assert reply["error"]["code"] == "bad_request" and reply["error"]["message"].startswith(message), reply
    assert controller.strategy_for_cycle(5).name == "hcci-recompression" and controller.pending_resets == []
    assert rpc.counts == {"rpc_requests": 1, "rpc_errors": 1}


def test_a_dry_run_answers_as_the_write_would_and_changes_or_builds_nothing(controller):
    rpc = ControllerRpc(controller, Host(controller))
    serve(rpc, "set_strategy", strategy="si-eivc", at_cycle=8)
    shapes = len(controller._update_cache), len(controller._warm_cache)
    dry = serve(rpc, "set_strategy", strategy="hcci-recompression", at_cycle=5, dry_run=True)["result"]
    assert dry["dry_run"] is True and dry["cycle"] == 5 and dry["strategy"]["name"] == "hcci-recompression"
    assert [s["cycle"] for s in dry["superseded"]] == [8] and dry["cancelled_transients"] == [], dry
    custom = preset("hcci-recompression").to_dict()
    custom["name"] = "custom-dry"
    custom["valves"]["intake_front"][0].update(ramp_ms=3.9, lift_mm=3.5)  # a shape the write would build
    assert serve(rpc, "set_strategy", strategy=custom, at_cycle=6, dry_run=True)["result"]["dry_run"] is True
    custom["valves"]["intake_front"][0]["ramp_ms"] = 40.0
    refused = serve(rpc, "set_strategy", strategy=custom, at_cycle=6, dry_run=True)
    assert refused["error"]["code"] == "invalid" and refused["error"]["violations"], refused
    assert (len(controller._update_cache), len(controller._warm_cache)) == shapes
    assert [(c, s.name) for c, s in controller.scheduled_changes] == [(8, "si-eivc")]
    assert controller.strategy_for_cycle(6).name == "hcci-recompression"


def test_a_partial_change_out_of_limits_is_invalid_before_any_shape_is_built(controller):
    """A 92.75 ms ramp (the limit is 20 ms) took the RPC worker seconds to build its shapes, and the
    request then timed out as "unavailable": the valves given are checked first."""
    rpc = ControllerRpc(controller, Host(controller, owner_runs=False))  # reaching the owner would be "unavailable"
    shapes = len(controller._update_cache), len(controller._warm_cache)
    t0 = time.monotonic()
    reply = serve(rpc, "set_strategy", valves={"exhaust_rear": [
        {"open_deg": 100.0, "close_deg": 300.0, "lift_mm": 5.0, "ramp_ms": 92.75}]})
    assert reply["error"]["code"] == "invalid", reply
    assert [(v["valve"], v["event"], v["limit"]) for v in reply["error"]["violations"]][0] == (
        "exhaust_rear", 0, "ramp_range"), reply  # and what a ramp that long breaks besides (fit, overlap)
    assert reply["error"]["message"].startswith("exhaust_rear event 0: ramp 92.75 ms outside 1..20 ms"), reply
    assert (len(controller._update_cache), len(controller._warm_cache)) == shapes
    assert time.monotonic() - t0 < 1.0
    assert controller.strategy_for_cycle(5).name == "hcci-recompression"


def test_a_request_the_owner_does_not_take_in_time_is_unavailable_and_never_applied(controller):
    host = Host(controller, owner_runs=False)
    rpc = ControllerRpc(controller, host)
    t0 = time.monotonic()
    reply = serve(rpc, "set_strategy", strategy="si-eivc", arrived=t0 - TASK_TIMEOUT_S + 0.05)
    assert reply["error"] == {"code": "unavailable", "message": "controller did not take the request in time",
                              "violations": []}
    assert time.monotonic() - t0 < 1.0
    late = serve(rpc, "get_state", arrived=t0 - TASK_TIMEOUT_S - 0.01)
    assert late["error"]["message"] == "controller busy: the request waited too long in the queue"
    assert rpc.counts == {"rpc_requests": 1, "rpc_errors": 2}  # the late one was never served
    host.stopping = True
    assert serve(rpc, "get_state")["error"]["message"] == "controller stopping"


def test_models_that_do_not_load_are_invalid_and_the_models_in_force_stay(controller):
    host = Host(controller)
    host.models_error = ValueError(f"no model file {Path('models/intake_front.json')}")
    rpc = ControllerRpc(controller, host)
    reply = serve(rpc, "reload_models", at_cycle=None)
    assert reply["error"]["code"] == "invalid"
    assert reply["error"]["message"] == "reload_models: no model file models/intake_front.json; the models in force stay"


def test_memory_export_filters_by_valve_and_refuses_a_bank_too_big_for_one_reply(controller):
    import numpy as np

    from ffva_service.memory import MemoryKey

    rpc = ControllerRpc(controller, Host(controller))
    for lift_decimm in range(10, 130):  # 120 memories of one ramp shape, as many lift steps would leave
        controller.memory.put(MemoryKey("intake_front", 0, "open", 41, lift_decimm), np.full(61, 0.01 * lift_decimm))
    controller.memory.put(MemoryKey("exhaust_rear", 0, "close", 41, 40), np.zeros(61))
    one = serve(rpc, "export_memories", valves=["exhaust_rear"])["result"]
    assert list(one["memories"]["memories"]) == ["exhaust_rear/0/close/41/40"] and one["cycle"] == 0
    error = serve(rpc, "export_memories")["error"]
    assert error["code"] == "payload_too_large" and "121 memories do not fit one reply" in error["message"], error
    error = serve(rpc, "export_memories", valves=["intake_middle"])["error"]
    assert error["code"] == "bad_request" and "valves must be a non-empty list" in error["message"], error
    error = serve(rpc, "import_memories", memories={"schema": "ffva.memory_bank/1", "memories": {"x": [0.0]}})["error"]
    assert error["code"] == "invalid" and "memory key 'x' must read" in error["message"], error
    assert controller.pending_imports == []

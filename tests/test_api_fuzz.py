"""The REST API fuzzed from its own OpenAPI schema (schemathesis) on the real stack: `ffva api` (uvicorn,
lifespan running) in front of real emulator and controller processes, over HTTP on 127.0.0.1.

Phase 1, invalid requests (schemathesis' negative mode) for every operation: each must be refused with a
4xx the operation documents, in the one error shape, and after each refused write the strategy, the
pending transients and the learned memories (the controller's memory digest; learning is off so that
only a write can change it: an accepted reset) are exactly as before. Phase 2, valid-looking requests (positive mode): no
5xx, every error documented and in the error shape, and a refused write changes nothing either (checked
each write waiting until nothing is due within a few cycles, so that a change cannot be an earlier write
taking effect)."""
from __future__ import annotations

import json
import time
import uuid

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import negative_data_rejection, not_a_server_error

from ffva_service import wire
from test_api import AUTH, ERROR_KEYS, Proc, Stack, _get_ok, free_port_base, start_api, wait_until

pytestmark = pytest.mark.timeout(600)

EXAMPLES = {GenerationMode.NEGATIVE: 30, GenerationMode.POSITIVE: 30}  # per operation
WRITES = {"PUT", "PATCH", "POST", "DELETE"}
# What any route may answer besides what it documents: 401 (writes; in the security scheme), 404 for a
# path parameter naming nothing (presets/{name}), 405/413/415 from the framework and the body limit.
ALWAYS_DOCUMENTED = {"405", "413", "415"}


@pytest.fixture(scope="module")
def fuzz_stack(tmp_path_factory):
    directory = tmp_path_factory.mktemp("api-fuzz")
    port_base, rig = free_port_base(), "t" + uuid.uuid4().hex[:12]
    zen = ["--rig", rig, "--zenoh-port-base", str(port_base)]
    procs: list[Proc] = []
    try:
        data = directory / "data"
        procs.append(Proc("emulator", ["emulator", "--mode", "lockstep", "--quiet", *zen], directory))
        # learn first (memory.json is saved on the way out), then serve the fuzz with learning off
        learner = Proc("learner", ["controller", "--data-dir", str(data), "--save-period-s", "0.5", "--quiet", *zen],
                       directory)
        wait_until(lambda: (data / "memory.json").exists() and len(json.loads((data / "memory.json").read_text())
                                                                      ["memories"]) >= 4, 150, "learned memories", [learner])
        assert learner.stop() == 0
        procs.append(Proc("controller", ["controller", "--data-dir", str(data), "--no-learning", "--quiet", *zen],
                          directory))
        api, base = start_api(directory, port_base, rig)
        procs.append(api)
        wait_until(lambda: _get_ok(f"{base}/api/v1/rig"), 150, "the controller to answer through the API", procs)
        with wire.open_session(wire.zenoh_config("tool", port_base=port_base)) as session:
            yield Stack(base=base, api=api, port=0, keys=wire.Keys(rig)), session, procs
    finally:
        for p in reversed(procs):
            p.stop()


def _rpc_state(session, keys: wire.Keys) -> dict:
    replies = list(session.get(keys.controller_rpc, payload=wire.encode_rpc_request("get_state"), timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is not None
    reply = wire.decode_rpc_reply(replies[0].ok.payload.to_bytes())
    assert reply["ok"], reply
    return reply["result"]


def _state(client: httpx.Client, session, keys: wire.Keys) -> dict:
    """What a refused write must leave alone: strategy in force and pending, transients pending, memories."""
    rpc = _rpc_state(session, keys)
    transients = client.get("/api/v1/transients").json()
    return {"strategy": rpc["strategy"], "pending": rpc["pending"], "transients_pending": transients["pending"],
            "pending_resets": rpc["pending_resets"], "memory_digest": rpc["memory_digest"], "memories": rpc["memories"],
            "cycle": rpc["cycle"]}


def _quiet(state: dict) -> bool:
    """Nothing takes effect within the next few cycles (accepted writes may have scheduled changes far
    ahead): a change seen across a refused write can only be the refused write's."""
    due = ([p["cycle"] for p in state["pending"]] + [c for t in state["transients_pending"] for c in t["cycles"]]
           + [r["cycle"] for r in state["pending_resets"]])
    return all(c > state["cycle"] + 3 for c in due)


def _settled(client: httpx.Client, session, keys: wire.Keys) -> dict:
    """The state once nothing is due within a few cycles (an accepted write's near change has taken
    effect; lockstep runs about 3 cycles a second, so this waits a second or two at most)."""
    for _ in range(100):
        state = _state(client, session, keys)
        if _quiet(state):
            return state
        time.sleep(0.1)
    raise AssertionError(f"changes still due after 10 s: {state}")


def _lasting(state: dict) -> dict:
    return {k: v for k, v in state.items() if k != "cycle"}


def _documented(case) -> set[str]:
    return set(case.operation.definition.raw.get("responses", {})) | ALWAYS_DOCUMENTED


def test_api_fuzzed_from_its_openapi_schema(fuzz_stack):
    stack, session, procs = fuzz_stack
    schema = schemathesis.openapi.from_url(f"{stack.base}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 10, [op.label for op in operations]
    tried = {mode: {"cases": 0, "writes_refused": 0, "checked_unchanged": 0} for mode in EXAMPLES}
    codes: dict[str, int] = {}
    with httpx.Client(base_url=stack.base, timeout=15.0) as client:
        baseline = _state(client, session, stack.keys)
        assert baseline["memories"] > 0, baseline  # learned memories to protect (written at start-up)
        for mode, examples in EXAMPLES.items():
            for op in operations:
                if op.path.endswith("/stream"):  # an endless event stream: tested on its own in test_api
                    continue

                @settings(max_examples=examples, deadline=None, database=None, derandomize=True,
                          suppress_health_check=list(HealthCheck), phases=[Phase.explicit, Phase.generate])
                @given(case=op.as_strategy(generation_mode=mode))
                def one(case):
                    write = case.method.upper() in WRITES
                    before = _settled(client, session, stack.keys) if write else None
                    headers = {**(case.headers or {}), **AUTH} if write else case.headers  # our token over any generated one
                    response = case.call(base_url=stack.base, headers=headers, timeout=15)
                    code = str(response.status_code)
                    codes[code] = codes.get(code, 0) + 1
                    tried[mode]["cases"] += 1
                    label = (f"{case.method} {case.formatted_path} {mode.value} query {case.query} body {json.dumps(case.body, default=str)[:400]}:"
                             f" {code} {response.content[:300].decode('utf-8', 'replace')}")  # a .mf4 is bytes
                    assert response.status_code < 500, label
                    # invalid data must be refused (schemathesis knows which mutations make a request invalid:
                    # an unknown query parameter, say, is not one)
                    case.validate_response(response, checks=[not_a_server_error, negative_data_rejection])
                    if response.status_code >= 400:
                        assert code in _documented(case), label
                        assert set(response.json()["error"]) == ERROR_KEYS, label
                        if write:
                            tried[mode]["writes_refused"] += 1
                            assert _lasting(_state(client, session, stack.keys)) == _lasting(before), label
                            tried[mode]["checked_unchanged"] += 1

                try:
                    one()
                except Unsatisfiable:  # no parameters and no body: nothing to make invalid
                    assert mode is GenerationMode.NEGATIVE, op.label
                    tried[mode].setdefault("operations_without_invalid_form", []).append(op.label)
        for p in procs:
            assert p.proc.poll() is None, f"{p.name} died"
    print("api fuzz:", json.dumps({m.value: t for m, t in tried.items()}), "codes", json.dumps(codes, sort_keys=True))
    negative = tried[GenerationMode.NEGATIVE]
    assert negative["cases"] >= 100 and negative["writes_refused"] >= 30
    assert negative["checked_unchanged"] == negative["writes_refused"]
    assert tried[GenerationMode.POSITIVE]["cases"] >= 100
    assert tried[GenerationMode.POSITIVE]["checked_unchanged"] == tried[GenerationMode.POSITIVE]["writes_refused"] >= 50

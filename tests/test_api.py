"""The REST API end to end: a real `ffva api` (uvicorn) subprocess talked to with httpx over 127.0.0.1, in
front of real `ffva emulator --mode lockstep` and `ffva controller` processes (one stack for the module;
the tests run in file order, the transient left pending by the conflict test comes last). Plus an API
with nothing behind it: 503s, the generated token, a busy port, SIGTERM with a stream open."""
from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import socket
import threading
import time
import uuid
from pathlib import Path

import httpx
import numpy as np
import pytest

from api.schemas import TracesOut
from api.traces import MAX_READ_TICKS, TraceHub, encode, read_size_error
from ffva_service import wire
from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import PRESETS
from ffva_service.tools.processes import Supervisor, ffva_command, free_port, free_port_base, project_env

pytestmark = pytest.mark.timeout(120)

REPO_ROOT = Path(__file__).resolve().parents[1]
TOKEN = "test-token-" + uuid.uuid4().hex
AUTH = {"Authorization": f"Bearer {TOKEN}"}
ERROR_KEYS = {"code", "message", "violations"}


# ---------------------------------------------------------------------------------------- processes
class Proc:
    """A `python -m ffva_service.tools.cli ...` child with its output in files (a processes.ChildProcess,
    without the FFVA_API_TOKEN of this environment); stop() ends it (TERM, then KILL)."""

    def __init__(self, name: str, args: list[str], directory: Path, env: dict | None = None) -> None:
        self.name = name
        full_env = {k: v for k, v in project_env().items() if k != "FFVA_API_TOKEN"}
        full_env.update(env or {})
        self.proc = Supervisor(log_dir=directory, env=full_env, cwd=REPO_ROOT).start(ffva_command(*args, name=name))

    def output(self) -> tuple[str, str]:
        return self.proc.output()

    def stop(self, timeout_s: float = 10.0) -> int:
        return self.proc.stop(timeout_s)


def wait_until(predicate, timeout_s: float, what: str, procs=()):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for p in procs:
            if p.proc.poll() is not None:
                out, err = p.output()
                pytest.fail(f"{p.name} exited with {p.proc.returncode} while waiting for {what}:\n{out}\n{err}")
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}")


def _get_ok(url: str):
    try:
        r = httpx.get(url, timeout=3.0)
    except httpx.HTTPError:
        return None
    return r if r.status_code == 200 else None


def start_api(directory: Path, port_base: int, rig: str, *, token: str | None = TOKEN, extra=()) -> tuple[Proc, str]:
    port = free_port()
    env = {"FFVA_API_TOKEN": token} if token is not None else {}
    if "--data-dir" not in extra:  # recordings go to <data dir>/recordings: the test's directory, not the repository
        extra = [*extra, "--data-dir", str(directory / "data")]
    api = Proc(f"api-{port}", ["api", "--port", str(port), "--rig", rig, "--zenoh-port-base", str(port_base), *extra],
               directory, env)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_until(lambda: _get_ok(f"{base}/api/v1/health"), 30, "the API to answer", [api])
    except BaseException:  # not the caller's to stop yet: stopped here, not left running
        api.stop()
        raise
    return api, base


# ---------------------------------------------------------------------------------------- the stack
@dataclasses.dataclass
class Stack:
    base: str  # http://127.0.0.1:PORT
    api: Proc
    port: int
    keys: wire.Keys
    port_base: int = 0  # the zenoh ports of the stack (another API can be started on them)

    @property
    def v1(self) -> str:
        return f"{self.base}/api/v1"


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    directory = tmp_path_factory.mktemp("api")
    port_base, rig = free_port_base(), "t" + uuid.uuid4().hex[:12]
    keys = wire.Keys(rig)
    zen = ["--rig", rig, "--zenoh-port-base", str(port_base)]
    procs: list[Proc] = []
    try:
        procs.append(Proc("emulator", ["emulator", "--mode", "lockstep", "--quiet", *zen], directory))
        procs.append(Proc("controller", ["controller", "--data-dir", str(directory / "data"), "--quiet", *zen],
                          directory))
        api, base = start_api(directory, port_base, rig)
        procs.append(api)
        wait_until(lambda: _get_ok(f"{base}/api/v1/rig"), 60, "the controller to answer through the API", procs)
        wait_until(lambda: _get_ok(f"{base}/api/v1/emulator"), 30, "the emulator to answer through the API", procs)
        yield Stack(base, api, int(base.rsplit(":", 1)[1]), keys, port_base)
    finally:
        for p in reversed(procs):
            p.stop()


@pytest.fixture
def http():
    with httpx.Client(timeout=10.0) as client:
        yield client


def assert_error(r: httpx.Response, status: int, code: str) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json")
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == ERROR_KEYS, body
    assert body["error"]["code"] == code, body
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    return body["error"]


def current_strategy(http, stack) -> dict:
    r = http.get(f"{stack.v1}/strategy")
    assert r.status_code == 200, r.text
    return r.json()["strategy"]


def rig_state(http, stack) -> dict:
    r = http.get(f"{stack.v1}/rig")
    assert r.status_code == 200, r.text
    return r.json()


def strategy_with(name: str, **valves) -> dict:
    d = PRESETS[name].to_dict()
    d["valves"].update(valves)
    return d


# ---------------------------------------------------------------------------------------- tests
def test_openapi_and_docs_are_served(stack, http):
    r = http.get(f"{stack.base}/openapi.json")
    assert r.status_code == 200
    doc = r.json()
    paths = doc["paths"]
    for path, methods in {"/api/v1/rig": {"get"}, "/api/v1/presets": {"get"}, "/api/v1/presets/{name}": {"get"},
                          "/api/v1/strategy": {"get", "put", "patch"}, "/api/v1/transients": {"get", "post"},
                          "/api/v1/cycles": {"get"}, "/api/v1/cycles/stream": {"get"}, "/api/v1/traces": {"get"},
                          "/api/v1/emulator": {"get"}, "/api/v1/emulator/speed": {"put"},
                          "/api/v1/emulator/faults": {"put"}}.items():
        assert methods <= set(paths[path]), path
    assert "HTTPBearer" in doc["components"]["securitySchemes"]
    put = paths["/api/v1/strategy"]["put"]
    assert put["security"] and "401" in put["responses"] and "422" in put["responses"]
    assert "ErrorResponse" in json.dumps(put["responses"]["422"])  # the one error shape, not FastAPI's default
    assert "security" not in paths["/api/v1/strategy"]["get"]
    schemas = doc["components"]["schemas"]
    assert schemas["RigOut"]["properties"]["models"]["$ref"] == "#/components/schemas/ModelsInForceOut"
    assert {"cycle", "sources", "q_cutoff_hz", "pending_cycle"} <= set(schemas["ModelsInForceOut"]["properties"])
    assert schemas["ModelsInForceOut"]["properties"]["sources"]["propertyNames"] == {"$ref": "#/components/schemas/ValveName"}
    assert schemas["ValveName"]["enum"] == list(VALVE_NAMES)
    figures = schemas["ValveCycleOut"]["properties"]
    assert figures["valid"]["type"] == "boolean" and {"type": "null"} in figures["max_abs_error_mm"]["anyOf"]
    r = http.get(f"{stack.base}/docs")
    assert r.status_code == 200 and "swagger" in r.text.lower()


def test_reads_are_open(stack, http):
    for path in ("/rig", "/presets", "/presets/si-eivc", "/strategy", "/transients", "/cycles?last=3", "/emulator"):
        r = http.get(f"{stack.v1}{path}")
        assert r.status_code == 200, (path, r.text)
    rig = rig_state(http, stack)
    assert rig["valves"] == list(VALVE_NAMES)
    assert set(rig["modes"]) == set(VALVE_NAMES)
    for field in ("cycle", "rpm", "strategy", "pending", "faults", "timing", "models"):
        assert field in rig, field
    # the design models in force: the built-in ones since cycle 1, no reload pending
    assert rig["models"]["cycle"] == 1 and rig["models"]["pending_cycle"] is None, rig["models"]
    assert rig["models"]["sources"] == {v: "linearisation" for v in VALVE_NAMES}, rig["models"]
    assert rig["models"]["q_cutoff_hz"] > 0, rig["models"]
    names = [p["name"] for p in http.get(f"{stack.v1}/presets").json()]
    assert names == list(PRESETS)
    assert http.get(f"{stack.v1}/presets/si-eivc").json()["strategy"] == PRESETS["si-eivc"].to_dict()


def test_not_found_has_the_error_shape(stack, http):
    e = assert_error(http.get(f"{stack.v1}/presets/no-such"), 404, "not_found")
    assert "no-such" in e["message"] and all(name in e["message"] for name in PRESETS)
    e = assert_error(http.get(f"{stack.v1}/nothing-here"), 404, "not_found")
    assert "/api/v1/nothing-here" in e["message"]
    assert_error(http.delete(f"{stack.v1}/strategy", headers=AUTH), 405, "method_not_allowed")


@pytest.mark.parametrize("method, path, body", [
    ("PUT", "/strategy", {"preset": "si-eivc"}),
    ("PATCH", "/strategy", {"valves": {"intake_front": []}}),
    ("POST", "/transients", {"kind": "lift", "valves": ["intake_front"], "value": 3.0}),
    ("PUT", "/emulator/speed", {"rpm": 1200}),
    ("PUT", "/emulator/faults", {"supply_sag_bar": 10.0}),
])
def test_writes_need_the_token(stack, http, method, path, body):
    before = current_strategy(http, stack)
    emulator_before = http.get(f"{stack.v1}/emulator").json()
    for headers in ({}, {"Authorization": "Bearer wrong-" + TOKEN}, {"Authorization": f"Basic {TOKEN}"},
                    {"Authorization": "Bearer"}, {"Authorization": TOKEN}):
        r = http.request(method, f"{stack.v1}{path}", json=body, headers=headers)
        assert_error(r, 401, "unauthorized")
        assert r.headers["www-authenticate"] == "Bearer"
        assert TOKEN not in r.text
    # Authorisation comes first, even for a malformed body.
    r = http.request(method, f"{stack.v1}{path}", content=b"{not json", headers={"Content-Type": "application/json"})
    assert_error(r, 401, "unauthorized")
    assert current_strategy(http, stack) == before
    after = http.get(f"{stack.v1}/emulator").json()
    assert (after["speed"], after["fault_settings"]) == (emulator_before["speed"], emulator_before["fault_settings"])
    assert TOKEN not in "".join(stack.api.output())  # never logged


def test_put_preset_takes_effect(stack, http):
    now = rig_state(http, stack)["cycle"]
    r = http.put(f"{stack.v1}/strategy", json={"preset": "si-eivc"}, headers=AUTH)
    assert r.status_code == 200, r.text
    change = r.json()
    assert change["cycle"] > now
    assert change["strategy"] == PRESETS["si-eivc"].to_dict()
    rig = wait_until(lambda: (s := rig_state(http, stack))["cycle"] >= change["cycle"] and s, 30,
                     f"cycle {change['cycle']}")
    assert rig["strategy"]["name"] == "si-eivc"
    assert current_strategy(http, stack) == PRESETS["si-eivc"].to_dict()

    # a full strategy, and a PATCH of one valve, from a stated cycle
    at = rig_state(http, stack)["cycle"] + 3
    full = strategy_with("si-eivc", intake_rear=[{"open_deg": 0.0, "close_deg": 185.0, "lift_mm": 4.0, "ramp_ms": 4.1}])
    r = http.put(f"{stack.v1}/strategy", json={"strategy": full, "at_cycle": at}, headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["cycle"] == at and r.json()["strategy"]["valves"]["intake_rear"][0]["close_deg"] == 185
    r = http.patch(f"{stack.v1}/strategy", headers=AUTH,
                   json={"valves": {"intake_front": [{"open_deg": 0.0, "close_deg": 185.0, "lift_mm": 4.0,
                                                      "ramp_ms": 4.1}]}, "at_cycle": at + 1})
    assert r.status_code == 200, r.text
    patched = r.json()
    assert patched["cycle"] == at + 1
    assert patched["strategy"]["valves"]["intake_front"] == patched["strategy"]["valves"]["intake_rear"]
    assert patched["strategy"]["valves"]["exhaust_front"] == PRESETS["si-eivc"].to_dict()["valves"]["exhaust_front"]
    wait_until(lambda: rig_state(http, stack)["cycle"] > at + 1, 30, f"cycle {at + 2}")
    assert current_strategy(http, stack)["valves"] == patched["strategy"]["valves"]


INFEASIBLE = {"open_deg": 714, "close_deg": 954, "lift_mm": 11.0, "ramp_ms": 4.0}  # 6 m/s, 5165 m/s^2
HITS_PISTON = {"open_deg": 700, "close_deg": 975, "lift_mm": 8.5, "ramp_ms": 6.5}  # only the piston clearance


@pytest.mark.parametrize("case, method, body, status, code, expect", [
    ("infeasible", "PUT", {"strategy": strategy_with("si-conventional", intake_front=[INFEASIBLE])}, 422, "invalid",
     {"valve": "intake_front", "limits": {"velocity", "acceleration"}, "words": ["intake_front", "11 mm", "4 ms"]}),
    ("infeasible patch", "PATCH", {"valves": {"intake_front": [INFEASIBLE]}}, 422, "invalid",
     {"valve": "intake_front", "limits": {"velocity", "acceleration"}, "words": ["intake_front", "3 m/s"]}),
    ("hits the piston", "PUT", {"strategy": strategy_with("si-conventional", intake_front=[HITS_PISTON])}, 422,
     "invalid", {"valve": "intake_front", "limits": {"piston_clearance"}, "words": ["piston", "8.50 mm"]}),
    ("infeasible transient", "POST", {"kind": "lift", "valves": ["exhaust_rear"], "value": 20.0}, 422, "invalid",
     {"valve": "exhaust_rear", "limits": {"lift_range"}, "words": ["exhaust_rear", "20"]}),
    ("malformed json", "PUT", b'{"preset": "si-eivc"', 400, "bad_request", {"words": ["JSON"]}),
    ("wrong type", "PATCH", {"valves": {"intake_front": [{**HITS_PISTON, "lift_mm": "7"}]}}, 422, "validation",
     {"field": "valves.intake_front.0.lift_mm", "words": ["lift_mm", "'7'"]}),
    ("negative lift", "PATCH", {"valves": {"exhaust_front": [{**HITS_PISTON, "lift_mm": -1}]}}, 422, "validation",
     {"field": "valves.exhaust_front.0.lift_mm", "words": ["greater than 0", "-1"]}),
    ("unknown valve", "PATCH", {"valves": {"intake_middle": [HITS_PISTON]}}, 422, "validation",
     {"field": "valves.intake_middle", "words": ["intake_middle", "intake_front"]}),
    ("unknown preset", "PUT", {"preset": "diesel"}, 422, "validation", {"field": "preset", "words": ["si-eivc"]}),
    ("preset and strategy", "PUT", {"preset": "si-eivc", "strategy": PRESETS["si-eivc"].to_dict()}, 422,
     "validation", {"words": ["exactly one"]}),
    ("missing valve", "PUT", {"strategy": {"valves": {"intake_front": []}}}, 422, "validation",
     {"words": ["missing", "exhaust_rear"]}),
    ("unknown field", "PATCH", {"valves": {"intake_front": []}, "when": 3}, 422, "validation", {"field": "when"}),
    ("past cycle", "PUT", {"preset": "si-eivc", "at_cycle": 1}, 400, "bad_request", {"words": ["cycle 1"]}),
    ("transient without value", "POST", {"kind": "phase", "valves": ["intake_front"]}, 422, "validation",
     {"words": ["value"]}),
])
def test_rejected_writes_change_nothing(stack, http, case, method, body, status, code, expect):
    before, pending = current_strategy(http, stack), rig_state(http, stack)["pending"]
    kwargs = {"content": body, "headers": {**AUTH, "Content-Type": "application/json"}} if isinstance(body, bytes) \
        else {"json": body, "headers": AUTH}
    path = "/transients" if method == "POST" else "/strategy"
    e = assert_error(http.request(method, f"{stack.v1}{path}", **kwargs), status, code)
    text = e["message"] + " " + " ".join(v.get("message", "") for v in e["violations"])
    for word in expect.get("words", ()):
        assert word in text, (word, e)
    if code == "invalid":
        assert e["violations"], e
        for v in e["violations"]:
            assert {"valve", "event", "limit", "message", "value", "bound"} <= set(v), v
            assert v["valve"] == expect["valve"] and isinstance(v["value"], float) and isinstance(v["bound"], float)
        assert expect["limits"] <= {v["limit"] for v in e["violations"]}
    if code == "validation":
        assert e["violations"] and all(set(v) == {"field", "message"} for v in e["violations"]), e
        if "field" in expect:
            assert expect["field"] in [v["field"] for v in e["violations"]], e
    assert current_strategy(http, stack) == before
    assert rig_state(http, stack)["pending"] == pending


def read_events(http, url: str, n: int, headers=None, timeout_s: float = 30.0) -> list[dict]:
    """The first n `summary` events of an SSE stream (then the client hangs up)."""
    events, current = [], {}
    deadline = time.monotonic() + timeout_s
    with http.stream("GET", url, headers=headers, timeout=httpx.Timeout(10.0, read=20.0)) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            assert time.monotonic() < deadline, f"fewer than {n} events in {timeout_s} s"
            if not line:
                if current.get("event") == "summary":
                    events.append(current)
                current = {}
                if len(events) >= n:
                    break
                continue
            name, _, value = line.partition(":")
            current[name] = value.lstrip()
    return events


def test_oversized_body_is_refused(stack, http):
    before = current_strategy(http, stack)
    body = b'{"preset": "si-eivc", "pad": "' + b"x" * (wire.MAX_PAYLOAD_BYTES + 10) + b'"}'
    r = http.put(f"{stack.v1}/strategy", content=body, headers={**AUTH, "Content-Type": "application/json"})
    assert_error(r, 413, "payload_too_large")
    assert current_strategy(http, stack) == before


def test_cycles_history_and_stream(stack, http):
    r = http.get(f"{stack.v1}/cycles", params={"last": 3})
    assert r.status_code == 200, r.text
    cycles = r.json()["cycles"]
    assert 1 <= len(cycles) <= 3 and all(set(VALVE_NAMES) <= set(c["valves"]) for c in cycles)
    for c in cycles:  # each valve's figures: numbers if it tracked, all null with valid false if not
        for f in c["valves"].values():
            assert isinstance(f["valid"], bool) and (f["max_abs_error_mm"] is not None) == f["valid"], c
    assert_error(http.get(f"{stack.v1}/cycles", params={"last": 0}), 422, "validation")
    assert_error(http.get(f"{stack.v1}/cycles", params={"last": "many"}), 422, "validation")
    assert_error(http.get(f"{stack.v1}/cycles", params={"last": 65}), 422, "validation")  # more than the controller gives
    assert http.get(f"{stack.v1}/cycles", params={"last": 64}).status_code == 200

    events = read_events(http, f"{stack.v1}/cycles/stream", 3)
    summaries = [json.loads(e["data"]) for e in events]
    assert [int(e["id"]) for e in events] == [s["cycle"] for s in summaries]
    assert all(b["cycle"] > a["cycle"] for a, b in zip(summaries, summaries[1:]))
    assert all(set(s["valves"]) == set(VALVE_NAMES) for s in summaries)
    # a client reconnecting with Last-Event-ID gets what it missed first
    replay = read_events(http, f"{stack.v1}/cycles/stream", 2, headers={"Last-Event-ID": events[0]["id"]})
    assert [int(e["id"]) for e in replay] == [int(events[0]["id"]) + 1, int(events[0]["id"]) + 2]
    # the stream ended with the client: the API forgets the listener
    wait_until(lambda: http.get(f"{stack.v1}/health").json()["sse_listeners"] == 0, 10, "the listener to go")


def test_traces_of_the_latest_cycles(stack, http):
    r = http.get(f"{stack.v1}/traces", params={"last": 3, "points": 300})  # a first read: the API starts listening
    assert r.status_code == 200 and r.json()["modes"] == ["seat", "opening", "lift", "closing"], r.text
    body = wait_until(lambda: len((b := http.get(f"{stack.v1}/traces", params={"last": 3, "points": 300}).json())
                                  ["cycles"]) >= 2 and b, 30, "two whole cycles of traces")
    lift = {v: max(e["lift_mm"] for e in events) for v, events in current_strategy(http, stack)["valves"].items()}
    cycles = body["cycles"]
    assert all(b["cycle"] > a["cycle"] for a, b in zip(cycles, cycles[1:])) and len(cycles) <= 3
    for c in cycles:
        n = len(c["time_s"])
        assert c["stride"] == math.ceil(c["ticks"] / 300) and n == math.ceil(c["ticks"] / c["stride"]) <= 300
        assert len(c["crank_deg"]) == n and 0 <= min(c["crank_deg"]) and max(c["crank_deg"]) < 720
        assert all(b > a for a, b in zip(c["time_s"], c["time_s"][1:]))
        assert list(c["valves"]) == list(VALVE_NAMES)
        for valve, t in c["valves"].items():
            assert all(len(t[name]) == n for name in ("desired_mm", "measured_mm", "command_v", "mode"))
            assert set(t["mode"]) == {0, 1, 2, 3}, (valve, c["cycle"])  # seat, opening, lift, closing
            assert max(t["desired_mm"]) == pytest.approx(lift[valve], abs=1e-3)
            assert max(abs(m - d) for m, d in zip(t["measured_mm"], t["desired_mm"])) < 2.0
    # every tick of the newest cycle: its peak is the cycle summary's
    full = http.get(f"{stack.v1}/traces", params={"last": 1, "points": 10000}).json()["cycles"][-1]
    assert full["stride"] == 1 and len(full["time_s"]) == full["ticks"]
    summary = next(s for s in http.get(f"{stack.v1}/cycles", params={"last": 20}).json()["cycles"]
                   if s["cycle"] == full["cycle"])
    for valve, t in full["valves"].items():
        assert max(t["measured_mm"]) == pytest.approx(summary["valves"][valve]["peak_lift_mm"], abs=1e-3), valve
    for bad in ({"last": 0}, {"last": 65}, {"points": 1}, {"points": "all"}):
        assert_error(http.get(f"{stack.v1}/traces", params=bad), 422, "validation")


def test_trace_reads_over_the_tick_bound_are_refused(stack, http):
    """A read may give at most MAX_READ_TICKS ticks (the cycles given, at most the kept 8, x points): one
    over it is refused before any work, with the bound and what would fit; up to it is answered."""
    kept = http.get(f"{stack.v1}/traces", params={"last": 1, "points": 2}).json()["kept"]
    assert kept == 8 and MAX_READ_TICKS == 20_000
    for params, asked in (({"last": 8, "points": 2501}, 8 * 2501), ({"last": 64, "points": 10_000}, 8 * 10_000),
                          ({"last": 3, "points": 6667}, 3 * 6667)):
        e = assert_error(http.get(f"{stack.v1}/traces", params=params), 422, "validation")
        given = min(params["last"], kept)
        assert e["message"] == (f"last x points may be at most 20000 ticks a read; {given} cycles x {params['points']} "
                                f"points is {asked}: ask fewer cycles or fewer points (at most {20_000 // given} "
                                f"points for {given} cycles)"), e
        assert e["violations"] == [{"field": "points", "message": f"points: {e['message']}"}], e
    for params in ({"last": 8, "points": 2500}, {"last": 64, "points": 2500}, {"last": 2, "points": 10_000}):
        r = http.get(f"{stack.v1}/traces", params=params)
        assert r.status_code == 200 and len(r.json()["cycles"]) <= min(params["last"], kept), (params, r.text[:300])


def test_big_trace_reads_leave_the_event_loop_answering(stack, http):
    """Six clients read the biggest traces allowed (8 cycles x 2500 points, about 1 MB each) over and over;
    meanwhile GET /health (no controller call: the event loop alone) and GET /rig (an RPC) are answered
    promptly, each while big reads are in flight: the traces are built and encoded in a worker thread,
    not on the event loop."""
    big = {"last": 8, "points": 2500}
    wait_until(lambda: len(http.get(f"{stack.v1}/traces", params={"last": 8, "points": 2}).json()["cycles"]) == 8,
               30, "eight whole cycles of traces kept")
    stop = threading.Event()
    reads: list[tuple[float, float, int, int]] = []  # (sent, answered, status, bytes)

    def reader():
        with httpx.Client(timeout=60.0) as client:
            while not stop.is_set():
                sent = time.monotonic()
                r = client.get(f"{stack.v1}/traces", params=big)
                reads.append((sent, time.monotonic(), r.status_code, len(r.content)))

    readers = [threading.Thread(target=reader, daemon=True) for _ in range(6)]
    probes: list[tuple[str, float, float, int]] = []  # (path, sent, answered, status)
    try:
        for t in readers:
            t.start()
        wait_until(lambda: len(reads) >= 6, 60, "the first big trace reads")
        for i in range(30):
            path = "/rig" if i % 3 == 2 else "/health"
            sent = time.monotonic()
            r = http.get(f"{stack.v1}{path}")
            probes.append((path, sent, time.monotonic(), r.status_code))
            time.sleep(0.05)
    finally:
        stop.set()
        for t in readers:
            t.join(timeout=60)
    in_flight = [sum(1 for s, a, _, _ in reads if s < sent and a > answered) for _, sent, answered, _ in probes]
    latency = {path: sorted(a - s for p, s, a, _ in probes if p == path) for path in ("/health", "/rig")}
    read_s = sorted(a - s for s, a, _, _ in reads)
    print(f"big trace reads: {len(reads)}, median {read_s[len(read_s) // 2]:.3f} s; /health latency median "
          f"{latency['/health'][len(latency['/health']) // 2] * 1e3:.0f} ms max {latency['/health'][-1] * 1e3:.0f} ms; "
          f"/rig max {latency['/rig'][-1] * 1e3:.0f} ms; big reads in flight around each probe {in_flight}")
    assert all(status == 200 and size > 500_000 for _, _, status, size in reads), reads[:3]
    assert min(in_flight) >= 2, in_flight  # every probe was answered while big reads were being answered
    assert all(status == 200 for *_, status in probes), probes
    # the median probe is answered in well under the time of one big read (built on the event loop, the
    # reads held every probe for 0.4 s in the median); the slowest within a generous bound. Measured over
    # 10 runs beside a full test run (load average 5-7 on 2 cores): /health median 10-26 ms, slowest 31-81 ms
    # (871 ms once in earlier runs), /rig slowest 31-167 ms (240 ms once)
    assert latency["/health"][len(latency["/health"]) // 2] < 0.15, latency
    assert latency["/health"][-1] < 3.0 and latency["/rig"][-1] < 3.0, latency


def test_emulator_speed_and_faults_round_trip(stack, http):
    r = http.put(f"{stack.v1}/emulator/speed", json={"rpm": 1200}, headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["speed"] == {"breakpoints": [[1.0, 1200.0]]}
    assert http.get(f"{stack.v1}/emulator").json()["speed"] == {"breakpoints": [[1.0, 1200.0]]}
    schedule = [[1.0, 1200.0], [100000.0, 1300.0]]
    r = http.put(f"{stack.v1}/emulator/speed", json={"breakpoints": schedule}, headers=AUTH)
    assert r.status_code == 200 and r.json()["speed"]["breakpoints"] == schedule, r.text
    # refused by the emulator itself (its speed range), by the schema (shape): nothing changes
    e = assert_error(http.put(f"{stack.v1}/emulator/speed", json={"rpm": 50}, headers=AUTH), 422, "invalid")
    assert "50" in e["message"]
    for bad in ({"rpm": -5}, {"rpm": "fast"}, {}, {"rpm": 1000, "breakpoints": schedule},
                {"breakpoints": [[5, 1000], [2, 1200]]}, {"breakpoints": [[1, 1000, 3]]}):
        assert_error(http.put(f"{stack.v1}/emulator/speed", json=bad, headers=AUTH), 422, "validation")
    assert http.get(f"{stack.v1}/emulator").json()["speed"]["breakpoints"] == schedule

    faults = {"drop_command_frac": 0.0, "lvdt_offset_mm": [0.0, 0.0, 0.0, 0.02], "supply_sag_bar": 2.0}
    r = http.put(f"{stack.v1}/emulator/faults", json=faults, headers=AUTH)
    assert r.status_code == 200, r.text
    settings = http.get(f"{stack.v1}/emulator").json()["fault_settings"]
    assert settings["lvdt_offset_mm"] == [0.0, 0.0, 0.0, 0.02] and settings["supply_sag_bar"] == 2.0
    for bad in ({"drop_sample_frac": 2}, {"lvdt_stuck": [True, False, False]}, {"lvdt_stuck": [1, 0, 0, 0]},
                {"lvdt_offset_mm": [0, 0, 0, 30]}, {"supply_sag_bar": -1}, {"overheat": True}, {}):
        assert_error(http.put(f"{stack.v1}/emulator/faults", json=bad, headers=AUTH), 422, "validation")
    assert http.get(f"{stack.v1}/emulator").json()["fault_settings"] == settings
    r = http.put(f"{stack.v1}/emulator/faults", json={"lvdt_offset_mm": [0, 0, 0, 0], "supply_sag_bar": 0},
                 headers=AUTH)
    assert r.status_code == 200 and r.json()["fault_settings"]["supply_sag_bar"] == 0.0
    r = http.put(f"{stack.v1}/emulator/speed", json={"rpm": 1000}, headers=AUTH)
    assert r.status_code == 200


def test_a_speed_outside_the_rig_range_is_refused_naming_it(stack, http):
    speed = http.get(f"{stack.v1}/emulator").json()["speed"]
    for rpm in (6000, 550):
        e = assert_error(http.put(f"{stack.v1}/emulator/speed", json={"rpm": rpm}, headers=AUTH), 422, "invalid")
        assert e["message"] == f"the emulator refused the speed: rpm {rpm} outside the rig's 600..3000 rpm", e
        assert http.get(f"{stack.v1}/emulator").json()["speed"] == speed
    e = assert_error(http.put(f"{stack.v1}/emulator/speed", json={"breakpoints": [[1, 1000], [50, 3500]]},
                              headers=AUTH), 422, "invalid")
    assert "rpm 3500 outside the rig's 600..3000 rpm" in e["message"], e
    # forcing is not the REST API's to ask for
    assert_error(http.put(f"{stack.v1}/emulator/speed", json={"rpm": 6000, "force": True}, headers=AUTH), 422,
                 "validation")
    assert http.get(f"{stack.v1}/emulator").json()["speed"] == speed
    for rpm in (3000, 600, 1000):  # the range's ends are in it
        r = http.put(f"{stack.v1}/emulator/speed", json={"rpm": rpm}, headers=AUTH)
        assert r.status_code == 200 and r.json()["speed"] == {"breakpoints": [[1.0, float(rpm)]]}, r.text


def test_second_transient_on_a_valve_conflicts(stack, http):
    # Far enough ahead that it is still pending when the second one comes.
    at = rig_state(http, stack)["cycle"] + 40
    body = {"kind": "lift", "valves": ["exhaust_front", "exhaust_rear"], "value": 7.0, "ramp_cycles": 2,
            "at_cycle": at}
    r = http.post(f"{stack.v1}/transients", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    transient = r.json()
    assert transient["kind"] == "lift" and transient["valves"] == body["valves"] and transient["cycles"][0] == at
    before, pending = current_strategy(http, stack), rig_state(http, stack)["pending"]
    r = http.post(f"{stack.v1}/transients", json={"kind": "phase", "valves": ["exhaust_rear"], "value": -5.0},
                  headers=AUTH)
    e = assert_error(r, 409, "conflict")
    assert "exhaust_rear" in e["message"]
    assert current_strategy(http, stack) == before and rig_state(http, stack)["pending"] == pending
    listed = http.get(f"{stack.v1}/transients").json()
    assert transient["id"] in [t["id"] for t in listed["pending"]]


def test_a_pending_transient_can_be_cancelled_once_with_the_token(stack, http):
    pending_before = rig_state(http, stack)["pending"]
    at = rig_state(http, stack)["cycle"] + 40
    r = http.post(f"{stack.v1}/transients", json={"kind": "lift", "valves": ["intake_rear"], "value": 3.5, "at_cycle": at},
                  headers=AUTH)
    assert r.status_code == 201, r.text
    tid = r.json()["id"]
    scheduled = rig_state(http, stack)["pending"]
    assert at in [p["cycle"] for p in scheduled] and scheduled != pending_before
    for headers, status, code in (({}, 401, "unauthorized"), ({"Authorization": "Bearer nope"}, 401, "unauthorized")):
        assert_error(http.delete(f"{stack.v1}/transients/{tid}", headers=headers), status, code)
    assert_error(http.delete(f"{stack.v1}/transients/0", headers=AUTH), 422, "validation")
    assert_error(http.delete(f"{stack.v1}/transients/999999", headers=AUTH), 404, "not_found")
    assert rig_state(http, stack)["pending"] == scheduled  # nothing refused changed anything
    r = http.delete(f"{stack.v1}/transients/{tid}", headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["id"] == tid and r.json()["state"] == "cancelled"
    assert rig_state(http, stack)["pending"] == pending_before  # the schedule as if it never was
    listed = http.get(f"{stack.v1}/transients").json()
    assert tid not in [t["id"] for t in listed["pending"]]
    assert [t["state"] for t in listed["past"] if t["id"] == tid] == ["cancelled"]
    e = assert_error(http.delete(f"{stack.v1}/transients/{tid}", headers=AUTH), 409, "conflict")
    assert "cancelled: nothing to cancel" in e["message"]


def test_listens_on_loopback_only(stack, listening_sockets):
    """Every socket the API process listens on (HTTP and its zenoh session) is bound to 127.0.0.1."""
    sockets = listening_sockets([stack.api.proc.pid])
    assert ("tcp", "127.0.0.1", stack.port) in [(s.protocol, s.address, s.port) for s in sockets], sockets
    assert {s.address for s in sockets} == {"127.0.0.1"}, sockets  # no 0.0.0.0, no ::
    others = set()
    try:
        others = {info[4][0] for info in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)}
    except OSError:
        pass
    for address in sorted(a for a in others if not a.startswith("127.")):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(2.0)
            assert s.connect_ex((address, stack.port)) != 0, address


# ---------------------------------------------------------------------------------------- no controller
def test_without_controller_503_generated_token_busy_port_and_clean_stop(tmp_path):
    """An API with nothing behind it: reads and writes are 503 within the RPC timeout; the generated
    token is printed once on stderr and works; a second API on its port exits 1 with a clear message;
    SIGTERM stops it with an event stream open."""
    port_base, rig = free_port_base(), "t" + uuid.uuid4().hex[:12]
    api, base = start_api(tmp_path, port_base, rig, token=None)
    try:
        out, err = api.output()
        lines = [line for line in err.splitlines() if "generated API token" in line]
        assert len(lines) == 1, err
        token = lines[0].rsplit(": ", 1)[1].strip()
        assert len(token) >= 32 and token not in out
        assert base in out and f"{base}/docs" in out
        with httpx.Client(timeout=10.0) as http:
            for method, path, body in (("GET", "/rig", None), ("GET", "/strategy", None), ("GET", "/emulator", None),
                                       ("PUT", "/strategy", {"preset": "si-eivc"})):
                t0 = time.monotonic()
                r = http.request(method, f"{base}/api/v1{path}", json=body,
                                 headers={"Authorization": f"Bearer {token}"})
                assert_error(r, 503, "unavailable")
                assert time.monotonic() - t0 < 5.0
            assert_error(http.put(f"{base}/api/v1/strategy", json={"preset": "si-eivc"},
                                  headers={"Authorization": "Bearer x" + token}), 401, "unauthorized")
            assert http.get(f"{base}/api/v1/presets").status_code == 200  # local reads still work

            port = base.rsplit(":", 1)[1]
            second = Proc("api-second", ["api", "--port", port, "--rig", rig, "--zenoh-port-base",
                                         str(free_port_base())], tmp_path, {"FFVA_API_TOKEN": TOKEN})
            assert second.proc.wait(timeout=30) == 1
            assert f"cannot listen on 127.0.0.1:{port}" in second.output()[1]

            with http.stream("GET", f"{base}/api/v1/cycles/stream") as r:
                assert r.status_code == 200
                next(r.iter_lines())  # the stream is open
                t0 = time.monotonic()
                api.proc.terminate()
                assert api.proc.wait(timeout=10) == 0
                assert time.monotonic() - t0 < 6.0
        assert api.output()[1].count(token) == 1  # printed once, never logged again
    finally:
        api.stop()


def test_the_http_socket_says_tcp_so_accepted_connections_get_nodelay():
    # asyncio sets TCP_NODELAY on accepted connections only for a listening socket whose proto is
    # IPPROTO_TCP; with proto 0 every keep-alive request after the first waited ~40 ms (Nagle against
    # the client's delayed ACK: `ffva bench` showed API p50 48 ms). Checked where it is decided.
    import asyncio

    from api.serve import listen_socket

    sock = listen_socket("127.0.0.1", 0)
    try:
        assert sock.proto == socket.IPPROTO_TCP
        port = sock.getsockname()[1]

        async def accept_one() -> int:
            accepted = asyncio.get_running_loop().create_future()

            class Grab(asyncio.Protocol):
                def connection_made(self, transport):
                    accepted.set_result(transport.get_extra_info("socket").getsockopt(socket.IPPROTO_TCP,
                                                                                    socket.TCP_NODELAY))

            server = await asyncio.get_running_loop().create_server(Grab, sock=sock)
            _, writer = await asyncio.open_connection("127.0.0.1", port)
            nodelay = await asyncio.wait_for(accepted, 5)
            writer.close()
            server.close()
            return nodelay

        assert asyncio.run(accept_one()) != 0
    finally:
        sock.close()


# ---------------------------------------------------------------------------------------- trace hub, in process
class _Sample:
    """What the hub's zenoh callback reads of a zenoh.Sample: sample.payload.to_bytes()."""

    def __init__(self, payload: bytes) -> None:
        self.payload = self
        self._bytes = payload

    def to_bytes(self) -> bytes:
        return self._bytes


def _trace_parts(cycle: int, ticks: int) -> list[bytes]:
    """One cycle as the controller publishes it: per valve, parts of at most wire.TRACE_MAX_TICKS ticks."""
    k = np.arange(ticks)
    parts = []
    for v, valve in enumerate(VALVE_NAMES):
        arrays = {"time_s": cycle + k * 1e-4, "crank_deg": k * 720.0 / ticks, "desired_mm": np.full(ticks, 4.0),
                  "measured_mm": 4.0 + v + k / ticks, "command_v": np.zeros(ticks), "mode": k * 4 // ticks,
                  "seq": cycle * 100_000 + k, "rpm": np.full(ticks, 1000.0), "faults": np.zeros(ticks),
                  "plant_faults": np.zeros(ticks)}
        for lo in range(0, ticks, wire.TRACE_MAX_TICKS):
            part = {name: a[lo:lo + wire.TRACE_MAX_TICKS] for name, a in arrays.items()}
            parts.append(wire.encode_trace(cycle, valve, part, ticks=ticks, offset=lo))
    return parts


def test_trace_hub_puts_cycles_together_from_their_parts():
    hub = TraceHub(size=2, idle_s=30.0)

    def read():  # no session bound: reads only
        return asyncio.run(hub.read(10))

    first = _trace_parts(5, 4500)
    for payload in first[:-1]:
        hub.on_sample(_Sample(payload))
    assert read() == []  # the last valve's last part is missing
    hub.on_sample(_Sample(first[-1]))
    (cycle,) = read()
    assert (cycle.cycle, cycle.ticks) == (5, 4500)
    assert np.array_equal(cycle.valves["exhaust_rear"]["measured_mm"], (7.0 + np.arange(4500) / 4500).astype("<f4"))
    assert np.array_equal(cycle.crank_deg, (np.arange(4500) * 720.0 / 4500).astype("<f4"))
    for payload in _trace_parts(6, 1200) + _trace_parts(7, 1200):
        hub.on_sample(_Sample(payload))
    assert [c.cycle for c in read()] == [6, 7]  # the last `size` kept

    shown = read()[-1].thinned(100)
    rear = shown["valves"]["intake_rear"]
    assert shown["stride"] == 12 and len(shown["time_s"]) == len(rear["mode"]) == 100
    assert rear["measured_mm"][:2] == [5.0, 5.01] and rear["mode"][0] == 0 and rear["mode"][-1] == 3

    hub.on_sample(_Sample(b"\x93junk"))
    hub.on_sample(_Sample(_trace_parts(8, 200_000)[0]))  # claims an absurd cycle length
    assert hub.malformed == 2 and [c.cycle for c in read()] == [6, 7]
    for payload in _trace_parts(1, 1200):  # the controller restarted: its cycles count from 1 again
        hub.on_sample(_Sample(payload))
    assert [c.cycle for c in read()] == [1]


def test_trace_answer_encoded_as_the_schema_says_and_its_tick_bound():
    hub = TraceHub(size=8, idle_s=30.0)
    for cycle in (11, 12):
        for payload in _trace_parts(cycle, 1200):
            hub.on_sample(_Sample(payload))
    cycles = asyncio.run(hub.read(8))
    cycles[1].valves["exhaust_rear"]["command_v"][20] = np.inf  # tick 20: the 5th given at stride 4
    body = encode(cycles, 300, 8)
    answer = TracesOut.model_validate_json(body).model_dump()
    assert json.loads(body) == answer == {"cycles": [c.thinned(300) for c in cycles],
                                          "modes": ["seat", "opening", "lift", "closing"], "kept": 8}
    assert answer["cycles"][1]["stride"] == 4 and answer["cycles"][1]["valves"]["exhaust_rear"]["command_v"][5] is None
    assert json.loads(encode([], 300, 8)) == {"cycles": [], "modes": ["seat", "opening", "lift", "closing"], "kept": 8}
    # the bound: min(last, kept) x points ticks at most
    assert read_size_error(8, 2500, 8) is None and read_size_error(64, 2500, 8) is None
    assert read_size_error(2, 10_000, 8) is None and read_size_error(1, 10_000, 2) is None
    assert read_size_error(3, 6667, 8) == ("last x points may be at most 20000 ticks a read; 3 cycles x 6667 points "
                                           "is 20001: ask fewer cycles or fewer points (at most 6666 points for 3 "
                                           "cycles)")
    assert read_size_error(64, 10_000, 8).startswith("last x points may be at most 20000 ticks a read; 8 cycles x")


def test_trace_values_that_are_not_finite_become_null():
    hub = TraceHub(size=1, idle_s=30.0)
    for payload in _trace_parts(3, 10):
        hub.on_sample(_Sample(payload))
    (cycle,) = asyncio.run(hub.read(1))
    cycle.valves["intake_front"]["measured_mm"][2] = np.nan
    shown = cycle.thinned(10)["valves"]["intake_front"]["measured_mm"]
    assert shown[2] is None and shown[3] == pytest.approx(4.3)
    json.dumps(shown, allow_nan=False)


def test_trace_hub_listens_only_while_read(open_session, keys):
    """Over a real zenoh session: the first read declares the subscriber, whole cycles published on the
    trace keys come in, and idle_s after the last read it is undeclared and the traces forgotten."""
    session = open_session("tool")
    publishers = {v: session.declare_publisher(keys.controller_trace(v)) for v in VALVE_NAMES}

    async def run():
        hub = TraceHub(size=2, idle_s=0.4)
        hub.bind(session, keys)
        tidy = asyncio.create_task(hub.tidy())
        try:
            assert not hub.subscribed
            assert await hub.read(2) == [] and hub.subscribed
            for payload in _trace_parts(9, 2500):  # in two parts per valve
                publishers[wire.decode_trace(payload)["valve"]].put(payload)
            deadline = time.monotonic() + 10.0
            while not await hub.read(2):
                assert time.monotonic() < deadline, "no whole cycle came in over zenoh"
                await asyncio.sleep(0.05)
            assert [c.cycle for c in await hub.read(2)] == [9]
            deadline = time.monotonic() + 10.0
            while hub.subscribed:  # nobody reads: it stops listening
                assert time.monotonic() < deadline, "the trace subscriber was not undeclared"
                await asyncio.sleep(0.05)
            assert await hub.read(2) == [] and hub.subscribed  # forgotten; listening again
            await hub.unsubscribe()
            assert not hub.subscribed
        finally:
            tidy.cancel()

    asyncio.run(run())


def test_a_first_trace_read_waits_for_the_first_whole_cycle(open_session, keys):
    """Over a real zenoh session: a read right after subscribing waits for the first whole cycle and
    answers it as soon as it is in (not first_wait_s later); with nothing published it answers empty
    after first_wait_s, and a read after that answers at once."""
    session = open_session("tool")
    publishers = {v: session.declare_publisher(keys.controller_trace(v)) for v in VALVE_NAMES}

    async def run():
        hub = TraceHub(size=2, idle_s=30.0, first_wait_s=8.0)
        hub.bind(session, keys)
        first = asyncio.create_task(hub.read(2))
        deadline = time.monotonic() + 10.0
        while not hub.subscribed:
            assert time.monotonic() < deadline, "the first read did not subscribe"
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.3)  # the subscriber's declaration reaches the publishers
        assert not first.done()  # waiting for a whole cycle
        published = time.monotonic()
        for payload in _trace_parts(4, 2500):
            publishers[wire.decode_trace(payload)["valve"]].put(payload)
        cycles = await asyncio.wait_for(first, 10.0)
        answered = time.monotonic() - published
        assert [c.cycle for c in cycles] == [4] and answered < 4.0, answered  # not held until first_wait_s
        await hub.unsubscribe()

        quiet = TraceHub(size=2, idle_s=30.0, first_wait_s=0.5)  # nobody publishes its cycles
        quiet.bind(session, wire.Keys(keys.rig + "q"))
        started = time.monotonic()
        assert await quiet.read(2) == []
        waited = time.monotonic() - started
        started = time.monotonic()
        assert await quiet.read(2) == []
        again = time.monotonic() - started
        await quiet.unsubscribe()
        return waited, again

    waited, again = asyncio.run(run())
    assert 0.45 <= waited < 3.0 and again < 0.4, (waited, again)

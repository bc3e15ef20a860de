"""Learned state reset on the real stack: DELETE /api/v1/memories|integrators|learned[/{valve}] through
`ffva api` (uvicorn) to a real controller and a lockstep emulator over zenoh on 127.0.0.1, and
`ffva controller --reset-learned` at start; GET and PUT /api/v1/memories (export, import, and the
learning guard's rollback of a bad import). The typed client (api.rest_client.RigClient) drives the
stack; raw HTTP only where the HTTP contract itself is checked (a missing token, a wrong method)."""
from __future__ import annotations

import json
import uuid

import httpx
import numpy as np
import pytest

from api.rest_client import RigApiError, RigClient
from ffva_service.controller import ROLLBACK_FACTOR, ROLLBACK_MARGIN_MM
from ffva_service.rig import VALVE_NAMES
from conftest import worst_mm
from ffva_service.tools.cycle_figures import worst
from ffva_service.tools.processes import free_port_base
from test_api import TOKEN, Proc, _get_ok, assert_error, start_api, wait_until

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def learned_stack(tmp_path_factory):
    """Emulator, controller (saving every 0.5 s) and API, once the controller has learned every valve."""
    directory = tmp_path_factory.mktemp("reset")
    port_base, rig = free_port_base(), "t" + uuid.uuid4().hex[:12]
    zen = ["--rig", rig, "--zenoh-port-base", str(port_base)]
    data = directory / "data"
    procs: list[Proc] = []
    try:
        procs.append(Proc("emulator", ["emulator", "--mode", "lockstep", "--quiet", "--seed", "3", *zen], directory))
        procs.append(Proc("controller", ["controller", "--data-dir", str(data), "--save-period-s", "0.5", "--quiet",
                                         *zen], directory))
        api, base = start_api(directory, port_base, rig)
        procs.append(api)
        wait_until(lambda: _get_ok(f"{base}/api/v1/rig"), 60, "the controller to answer through the API", procs)
        with RigClient(base, token=TOKEN) as rig, httpx.Client(base_url=f"{base}/api/v1", timeout=10.0) as http:
            wait_until(lambda: (cycles := last_cycles(rig, 1)) and worst(cycles[-1]) < 0.05, 120,
                       "a learned cycle (< 0.05 mm)", procs)
            yield rig, http, data, procs, zen, directory
    finally:
        for p in reversed(procs):
            p.stop()


def last_cycles(rig: RigClient, n: int) -> list[dict]:
    return [c.model_dump() for c in rig.cycles(last=n)]


def counters(rig: RigClient) -> dict:
    return rig.rig().model_dump()


def cycles_from(rig: RigClient, first: int, n: int, procs, timeout_s: float = 60.0) -> list[dict]:
    """The summaries of cycles first .. first + n - 1, once they are all out."""
    def ready():
        got = [c for c in last_cycles(rig, 64) if first <= c["cycle"] < first + n]
        return got if len(got) == n else None

    return wait_until(ready, timeout_s, f"cycles {first}..{first + n - 1}", procs)


def test_resets_need_the_token_and_a_valve_and_refused_ones_change_nothing(learned_stack):
    rig, http, data, procs, _, _ = learned_stack
    before = counters(rig)
    for path in ("/memories", "/memories/intake_front", "/integrators", "/learned/exhaust_rear"):
        assert_error(http.delete(path), 401, "unauthorized")  # no token at all: the HTTP contract
    with RigClient(rig.base_url, token="wrong") as intruder:
        for what, valve in (("memories", None), ("memories", "intake_front"), ("integrators", None),
                            ("learned", "exhaust_rear")):
            with pytest.raises(RigApiError) as refused:
                intruder.reset_learned(what, valve)
            assert (refused.value.status, refused.value.code) == (401, "unauthorized")
    with pytest.raises(RigApiError) as refused:
        rig.reset_learned("memories", "intake_middle")
    e = refused.value
    assert (e.status, e.code) == (422, "validation") and "intake_middle" in json.dumps(e.violations) + e.message, e
    assert_error(http.post("/memories", headers={"Authorization": f"Bearer {TOKEN}"}), 405, "method_not_allowed")
    after = counters(rig)
    assert after["memories"] == before["memories"] and after["counters"]["learned_resets"] == 0, (before, after)
    assert after["pending_resets"] == []


def test_a_memory_reset_over_rest_is_applied_at_the_boundary_and_learned_again(learned_stack):
    rig, http, data, procs, _, _ = learned_stack
    reply = rig.reset_learned("memories", "intake_front")
    assert reply.kinds == ["memories"] and reply.valves == ["intake_front"], reply
    cycle = reply.cycle
    summaries = cycles_from(rig, cycle - 1, 7, procs)
    errors = [round(s["valves"]["intake_front"]["max_abs_error_mm"], 4) for s in summaries]
    others = [worst_mm(s, VALVE_NAMES[1:], 4) for s in summaries]
    print(f"\nintake_front from the cycle before its memory reset (cycle {cycle}) (mm): {errors};"
          f" the other valves: {others}")
    # in-process and seeded the first cycle after such a reset is 0.40 mm, the next 0.07, then < 0.035
    assert errors[0] < 0.05 and errors[1] > 0.15, errors
    assert max(errors[4:]) < 0.05, errors
    assert max(others) < 0.05, others
    state = counters(rig)
    assert state["counters"]["learned_resets"] == 1 and state["pending_resets"] == []


def test_memories_export_and_a_bad_import_is_rolled_back_to_the_valve_best(learned_stack):
    """GET /memories gives the bank as memory.json holds it; PUT /memories takes one at the next cycle
    boundary. An import the models could not have learned is refused (422 invalid, nothing changes);
    a plausible one that does worse than the valve's best is rolled back by the learning guard."""
    rig, http, data, procs, _, _ = learned_stack
    bank = rig.memories().model_dump(by_alias=True)
    assert bank["schema"] == "ffva.memory_bank/1" and len(bank["memories"]) == 8, sorted(bank["memories"])
    assert sorted(rig.memories("intake_front").memories) == ["intake_front/0/close/41/40", "intake_front/0/open/41/40"]
    with pytest.raises(RigApiError) as refused:
        rig.memories("intake_middle")
    assert (refused.value.status, refused.value.code) == (422, "validation")

    key = "intake_front/0/open/41/40"
    good = np.array(bank["memories"][key])
    wave = np.sin(np.linspace(0.0, 3 * np.pi, good.size))

    def refused(bank: dict, status: int, code: str, client: RigClient = rig) -> RigApiError:
        with pytest.raises(RigApiError) as e:
            client.import_memories(bank)
        assert (e.value.status, e.value.code) == (status, code), (e.value.status, e.value.code, e.value.message)
        return e.value

    def waved(scale: float) -> dict:
        return {"schema": bank["schema"], "memories": {key: list(good + scale * wave)}}

    before = counters(rig)
    with RigClient(rig.base_url) as anonymous:
        refused(waved(0.2), 401, "unauthorized", anonymous)
    refused({"schema": "other/1", "memories": {key: list(good)}}, 422, "validation")
    refused({"schema": bank["schema"], "memories": {}}, 422, "validation")
    e = refused(waved(0.3), 422, "invalid")  # 0.44 x the error of no correction (bound 0.4)
    assert key in e.message and "could not have learned" in e.message, e.message
    e = refused({"schema": bank["schema"], "memories": {key: list(good[:-2])}}, 422, "invalid")
    assert "does not fit a segment" in e.message, e.message
    after = counters(rig)
    assert after["counters"]["memory_imports"] == 0 and after["pending_imports"] == [], after
    assert after["counters"]["rollbacks"] == before["counters"]["rollbacks"]

    reply = rig.import_memories(waved(0.2))  # plausible to the models (0.33), about 0.8 mm on the plant
    assert reply.memories == [key], reply
    summaries = cycles_from(rig, reply.cycle - 1, 5, procs)
    errors = [round(s["valves"]["intake_front"]["max_abs_error_mm"], 4) for s in summaries]
    others = [worst_mm(s, VALVE_NAMES[1:], 4) for s in summaries]
    print(f"\nintake_front from the cycle before a bad memory import (cycle {reply.cycle}) (mm): {errors};"
          f" the other valves: {others}")
    # in-process and seeded: 0.018, then 0.808 with the import, rolled back: 0.023, 0.021, 0.025
    assert errors[0] < 0.05 and errors[1] > ROLLBACK_FACTOR * errors[0] + ROLLBACK_MARGIN_MM and errors[1] > 0.4, errors
    assert max(errors[2:]) < 0.05 and max(others) < 0.05, (errors, others)
    state = counters(rig)
    assert state["counters"]["memory_imports"] == 1 and state["pending_imports"] == [], state
    assert state["counters"]["rollbacks"] == before["counters"]["rollbacks"] + 1, state["counters"]
    now = np.array(rig.memories("intake_front").memories[key])
    assert np.max(np.abs(now - good)) < 0.05, np.max(np.abs(now - good))  # the best it played, learned on


def test_a_reset_of_everything_and_the_restart_flag(learned_stack):
    rig, http, data, procs, zen, directory = learned_stack
    reply = rig.reset_learned("learned")
    assert reply.kinds == ["memories", "integrators"] and reply.valves == list(VALVE_NAMES), reply
    summaries = cycles_from(rig, reply.cycle - 1, 8, procs)
    errors = [worst_mm(s, digits=4) for s in summaries]
    print(f"\nall valves from the cycle before a reset of everything (cycle {reply.cycle}) (mm): {errors}")
    assert errors[0] < 0.05 and errors[1] > 0.15 and max(errors[5:]) < 0.05, errors

    # the saved files: learned again since; a restart with --reset-learned sets them aside and starts clean
    wait_until(lambda: (data / "memory.json").exists() and (data / "integrators.json").exists(), 10, "saved files", procs)
    controller = procs[1]
    # (its clean stop took over 10 s once in about five runs: close() may wait up to 3 s for the RPC worker
    # and 5 s for the telemetry thread; not what this test is about, so it gets longer)
    assert controller.stop(timeout_s=30.0) == 0
    memory_before = (data / "memory.json").read_text()
    restarted = Proc("controller-reset", ["controller", "--data-dir", str(data), "--reset-learned",
                                          "--save-period-s", "0.5", "--quiet", *zen], directory)
    procs[1] = restarted
    wait_until(lambda: "set aside" in restarted.output()[0], 30, "the --reset-learned line", [restarted])
    line = next(ln for ln in restarted.output()[0].splitlines() if "--reset-learned" in ln)
    aside = sorted(p.name for p in data.iterdir() if ".reset-" in p.name)
    print(f"\n{line}\nset aside: {aside}")
    assert [name.split(".reset-")[0] for name in aside] == ["integrators.json", "memory.json"], aside
    assert next(data.glob("memory.json.reset-*")).read_text() == memory_before
    state = wait_until(lambda: _get_ok(f"{rig.base_url}/api/v1/rig"), 60, "the restarted controller", [restarted]).json()
    first = state["cycle"]
    summaries = cycles_from(rig, first + 1, 7, procs)
    errors = [worst_mm(s, digits=4) for s in summaries]
    print(f"restarted without learned state, from cycle {first + 1} (mm): {errors}")
    tracked = [e for e in errors if e is not None]  # None: a valve came up after its event's opening
    # The first cycle without learned state is far off: 0.11 mm once here (where in its cycle the controller
    # came up moves it), 0.169-0.420 mm over 11 runs of the cold restart in test_controller_service; a learned
    # cycle is under 0.05 (0.023-0.036 there). So far off means above 0.08.
    assert len(tracked) >= 5 and tracked[0] > 0.08 and max(tracked[-2:]) < 0.05, errors


def test_a_controller_sets_aside_stored_memories_its_models_could_not_have_learned(tmp_path, rig_models, rig_params):
    """memory.json learned on a plant with 2.5 x the moving mass beside the built-in rig's models: the
    controller process says so in one line at start, keeps those it judges so in
    memory.json.implausible-<time> and starts without them."""
    from ffva_service.controller import HeadController
    from ffva_service.data_dir import DataDir
    from ffva_service.strategy import preset
    from plant_emulator.plant import ValveHeadPlant
    from test_controller import run_cycles

    other = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params.with_overrides({"all": {"moving_mass_kg": 0.6}}), seed=3)
    sample, _ = plant.reset()
    run_cycles(other, plant, sample, 12)
    files = DataDir(tmp_path / "data")
    files.root.mkdir()
    files.save_memory(other.memory)
    port_base, rig = free_port_base(), "t" + uuid.uuid4().hex[:12]
    controller = Proc("controller", ["controller", "--data-dir", str(files.root), "--rig", rig,
                                     "--zenoh-port-base", str(port_base), "--quiet"], tmp_path)
    try:
        wait_until(lambda: "set aside to" in controller.output()[0], 60, "the set-aside line", [controller])
        line = next(ln for ln in controller.output()[0].splitlines() if "set aside to" in ln)
        print(f"\n{line}")
        aside = list(files.root.glob("memory.json.implausible-*"))
        n = int(line.split()[2])
        assert len(aside) == 1 and str(aside[0]) in line and n >= 6, line  # seeded: 6 of the 8 (0.40-0.55)
        assert len(json.loads(aside[0].read_text())["memories"]) == n
        assert len(json.loads(files.memory_path.read_text())["memories"]) == 8 - n
    finally:
        assert controller.stop() == 0

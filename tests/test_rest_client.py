"""The typed REST client (api.rest_client.RigClient) against the real stack: a lockstep emulator, a
controller and `ffva api` (uvicorn) over zenoh on 127.0.0.1. Every method once, its answer typed; the
errors as RigApiError with status, code, message and violations; a dead URL as RigUnreachable."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from api import schemas
from api.rest_client import RigApiError, RigClient, RigUnreachable
from ffva_service.rig import VALVE_NAMES
from ffva_service.tools.processes import free_port, project_env
import test_api
from test_api import TOKEN, wait_until

stack = test_api.stack  # the API tests' stack fixture, a module's own here

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def rig(stack):
    with RigClient(stack.base, token=TOKEN) as client:
        yield client


def test_reads_come_typed(rig):
    state = rig.rig()
    assert isinstance(state, schemas.RigOut) and state.valves == list(VALVE_NAMES) and state.cycle >= 1
    assert state.strategy.name == "hcci-recompression"
    presets = rig.presets()
    assert {p.name for p in presets} >= {"hcci-recompression", "si-eivc"}
    assert rig.preset("si-eivc").strategy.valves["intake_front"][0].lift_mm > 0
    now = rig.strategy()
    assert isinstance(now, schemas.StrategyState) and now.strategy.name == "hcci-recompression"
    emulator = rig.emulator()
    assert emulator.mode == "lockstep" and emulator.speed.breakpoints == [[1.0, 1000.0]], emulator
    assert emulator.engine_cycle >= state.cycle
    cycles = wait_until(lambda: rig.cycles(last=3) if len(rig.cycles(last=3)) == 3 else None, 60, "three cycles")
    assert [c.cycle for c in cycles] == list(range(cycles[0].cycle, cycles[0].cycle + 3))
    assert all(isinstance(c.valves["exhaust_rear"], schemas.ValveCycleOut) for c in cycles)
    traces = wait_until(lambda: (t := rig.traces(last=1, points=100)).cycles and t, 60, "a trace")
    assert len(traces.cycles) == 1 and set(traces.cycles[0].valves) == set(VALVE_NAMES)


def test_the_stream_follows_cycles_from_a_given_one(rig):
    first = rig.rig().cycle
    seen = []
    for summary in rig.follow_cycles(after=first, timeout_s=30.0):
        seen.append(summary.cycle)
        if len(seen) == 3:
            break
    assert seen == [first + 1, first + 2, first + 3], (first, seen)


def test_writes_and_their_errors(rig, stack):
    # an infeasible strategy: 422 invalid with the controller's violations, nothing scheduled
    before = rig.rig()
    events = rig.preset("hcci-recompression").strategy.model_dump()["valves"]
    events["intake_front"][0]["ramp_ms"] = 40.0
    with pytest.raises(RigApiError) as refused:
        rig.set_valves({"intake_front": events["intake_front"]})
    e = refused.value
    assert e.status == 422 and e.code in ("invalid", "validation") and e.message, (e.status, e.code, e.message)
    assert rig.rig().pending == before.pending

    with RigClient(stack.base, token="wrong") as intruder:
        with pytest.raises(RigApiError) as unauthorized:
            intruder.set_strategy("si-eivc")
    assert (unauthorized.value.status, unauthorized.value.code) == (401, "unauthorized")

    change = rig.set_strategy("si-eivc", at_cycle=rig.rig().cycle + 20)
    assert isinstance(change, schemas.StrategyChange) and change.strategy.name == "si-eivc"
    assert [c.cycle for c in rig.strategy_schedule().changes] == [change.cycle]
    later = rig.set_strategy("hcci-recompression", at_cycle=change.cycle + 5)
    cancelled = rig.cancel_scheduled_strategy(change.cycle)
    assert cancelled.cycle == change.cycle and cancelled.strategy.name == "hcci-recompression"
    assert [c.cycle for c in rig.strategy_schedule().changes] == [later.cycle]
    back = rig.set_strategy("hcci-recompression")  # from the next cycle: supersedes the later one, says so
    assert back.cycle < later.cycle and [s.cycle for s in back.superseded] == [later.cycle], back
    assert [c.cycle for c in rig.strategy_schedule().changes] in ([back.cycle], [])  # [] once it has started
    with pytest.raises(RigApiError) as none_there:
        rig.cancel_scheduled_strategy(change.cycle)
    assert none_there.value.status == 404

    lift = rig.request_transient("lift", valves=["exhaust_front"], value=3.5, at_cycle=rig.rig().cycle + 30)
    assert isinstance(lift, schemas.TransientOut) and lift.kind == "lift" and lift.valves == ["exhaust_front"]
    with pytest.raises(RigApiError) as conflict:
        rig.request_transient("lift", valves=["exhaust_front"], value=3.0)
    assert conflict.value.status == 409 and conflict.value.code == "conflict"
    assert [t.id for t in rig.transients().pending] == [lift.id]
    cancelled = rig.cancel_transient(lift.id)
    assert cancelled.id == lift.id and rig.transients().pending == []

    bank = rig.memories()
    assert bank.schema_ == "ffva.memory_bank/1" and bank.memories, bank
    one = rig.memories("intake_front")
    assert {k.split("/")[0] for k in one.memories} == {"intake_front"}
    imported = rig.import_memories(one.model_dump(by_alias=True))
    assert sorted(imported.memories) == sorted(one.memories) and imported.cycle > one.cycle
    reset = rig.reset_learned("integrators", "exhaust_rear")
    assert reset.kinds == ["integrators"] and reset.valves == ["exhaust_rear"]
    reloaded = rig.reload_models()
    assert set(reloaded.models) == set(VALVE_NAMES) and reloaded.cycle >= 1

    assert rig.set_speed(1200.0).speed.breakpoints == [[1.0, 1200.0]]
    with pytest.raises(RigApiError) as out_of_range:
        rig.set_speed(6000.0)
    assert out_of_range.value.status == 422 and "600..3000" in out_of_range.value.message
    assert rig.set_speed(1000.0).speed.breakpoints == [[1.0, 1000.0]]
    faulted = rig.set_faults(supply_sag_bar=10.0)
    assert faulted.fault_settings.supply_sag_bar == 10.0
    assert rig.set_faults(supply_sag_bar=0.0).fault_settings.supply_sag_bar == 0.0
    with pytest.raises(ValueError, match="what must be memories, integrators or learned"):
        rig.reset_learned("everything")


def test_a_dry_run_answers_what_a_write_would_do_and_changes_nothing(rig):
    at = rig.rig().cycle + 40
    scheduled = rig.set_strategy("si-eivc", at_cycle=at)
    before_strategy = rig.strategy().strategy
    lift = rig.request_transient("lift", valves=["exhaust_front"], value=3.5, at_cycle=at + 5)
    before_schedule = [c.cycle for c in rig.strategy_schedule().changes]  # (a change for the next cycle may be there too)
    assert before_schedule[-2:] == [at, at + 5], before_schedule
    try:
        # a write from an earlier cycle would supersede the scheduled change and cancel the transient
        dry = rig.set_strategy("hcci-recompression", at_cycle=at - 10, dry_run=True)
        assert dry.dry_run and dry.cycle == at - 10 and dry.strategy.name == "hcci-recompression"
        assert [s.cycle for s in dry.superseded] == [at, at + 5] and dry.cancelled_transients == [lift.id], dry
        events = rig.preset("hcci-recompression").strategy.model_dump()["valves"]
        events["intake_front"][0]["lift_mm"] = 3.5
        patched = rig.set_valves({"intake_front": events["intake_front"]}, at_cycle=at - 10, dry_run=True)
        assert patched.dry_run and patched.strategy.valves["intake_front"][0].lift_mm == 3.5
        # an infeasible one is refused as the write would be
        events["intake_front"][0]["ramp_ms"] = 40.0
        with pytest.raises(RigApiError) as refused:
            rig.set_valves({"intake_front": events["intake_front"]}, dry_run=True)
        assert refused.value.status == 422 and refused.value.code == "invalid" and refused.value.violations
        with pytest.raises(RigApiError) as past:
            rig.set_strategy("si-eivc", at_cycle=1, dry_run=True)
        assert past.value.status == 400 and "already started" in past.value.message, past.value.message
        # nothing changed: the strategy, the schedule, the transient
        assert rig.strategy().strategy == before_strategy
        assert [c.cycle for c in rig.strategy_schedule().changes][-2:] == [at, at + 5]
        assert [t.id for t in rig.transients().pending] == [lift.id]
        assert not scheduled.dry_run
    finally:
        rig.cancel_transient(lift.id)
        rig.cancel_scheduled_strategy(at)
    assert [c.cycle for c in rig.strategy_schedule().changes if c.cycle >= at] == []


def readme_tour_script() -> str:
    """The README tour's Python version (the python block that opens a RigClient from FFVA_API)."""
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    tour = text[text.index("## A tour"):text.index("## The REST API")]
    blocks = re.findall(r"```python\n(.*?)```", tour, re.S)
    return next(b for b in blocks if "RigClient(os.environ" in b)


def test_the_readme_tours_python_version_runs_on_the_stack(stack):
    done = subprocess.run([sys.executable, "-c", readme_tour_script()], capture_output=True, text=True, timeout=120,
                          env={**project_env(), "FFVA_API": stack.base, "FFVA_API_TOKEN": TOKEN})
    print(done.stdout)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.splitlines()
    step = int(re.search(r"exhaust lift 3 mm from cycle (\d+)", done.stdout)[1])
    peaks = {int(m[1]): float(m[3]) for m in (re.match(r"cycle (\d+): worst error (\S+) mm, exhaust peak (\S+) mm", ln)
                                               for ln in lines) if m}
    assert list(peaks) == [step - 1, step, step + 1, step + 2], peaks
    assert peaks[step - 1] > 3.8 and peaks[step] < 3.2, peaks  # 4 mm before the step, 3 mm from its cycle
    assert re.fullmatch(r"422 invalid cycle \d+: intake_front event 0: peak velocity .*", lines[-1]), lines[-1]
    assert re.fullmatch(r"\d+ hcci-recompression intake_front 0\.\d{3} intake_rear .* exhaust_rear 0\.\d{3}", lines[3]), lines
    with RigClient(stack.base) as rig:
        assert rig.rig().strategy.valves["intake_front"][0].lift_mm == 4.0  # the refused step changed nothing


def test_nothing_at_the_url_is_unreachable():
    with RigClient(f"http://127.0.0.1:{free_port()}", timeout_s=2.0) as nobody:
        with pytest.raises(RigUnreachable, match="GET /rig"):
            nobody.rig()

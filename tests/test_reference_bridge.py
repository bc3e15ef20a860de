"""A rig's I/O bridge by its contract alone (docs/bridge.md, issue 14): examples/reference_bridge.py imports
nothing of the project and runs a plant of its own (four 300 Hz / 0.7 second-order valves, 1 mm/V).
Started with the project's packages blocked from import, its samples, status and plant control pass the
stack's own decoders; `ffva identify` on it finds its valves and writes their models; the controller on
those models tracks within 0.05 mm. The example messages of docs/bridge.md are the wire's encoding."""
from __future__ import annotations

import ast
import json
import math
import re
import runpy
import subprocess
import sys
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest

from conftest import Watcher, worst_mm
from ffva_service import wire
from ffva_service.rig import VALVE_NAMES, Horizon, PlantSample
from ffva_service.tools.processes import Command, Supervisor
from plant_emulator.command_plan import horizon_servo_v
from plant_emulator.engine import encoder_reading

REPO_ROOT = Path(__file__).resolve().parents[1]
BRIDGE = REPO_ROOT / "examples" / "reference_bridge.py"
DOC = REPO_ROOT / "docs" / "bridge.md"
PROJECT_PACKAGES = ("ffva_service", "plant_emulator", "api")
# The bridge as a child with the project's packages unimportable (the editable install would find them).
LAUNCHER = (f"import runpy, sys\nfor name in {PROJECT_PACKAGES!r}: sys.modules[name] = None\n"
            "sys.argv = sys.argv[1:]\nrunpy.run_path(sys.argv[0], run_name='__main__')\n")
BRIDGE_NATURAL_HZ, BRIDGE_DAMPING, BRIDGE_GAIN_MM_PER_V = 300.0, 0.7, 1.0
BOUND_MM = 0.05
# The first controller cycle within 0.05 mm (cycles counted from the controller's start, the first one
# partial), measured in 11 runs of this test on 2 cores at a load average of 7-15: cycle 7 in 10 runs
# (0.042-0.047 mm), cycle 8 in one (its cycle 7: 0.051 mm); every cycle after it 0.0072-0.013 mm. Four
# runs by hand before: cycle 7 three times, 8 once. Bound: cycle 10, two cycles of margin.
FIRST_WITHIN_CYCLE = 10
STEADY_AFTER = 3  # ... and the cycles after it stay within the bound too


def _example(fence: str) -> bytes:
    """The bytes of the ```<fence> block of docs/bridge.md."""
    block = re.search(rf"```{fence}\n(.*?)```", DOC.read_text(), re.S)
    assert block, fence
    return bytes.fromhex(block.group(1))


@pytest.fixture(scope="module")
def bridge_module() -> dict:
    return runpy.run_path(str(BRIDGE), run_name="reference_bridge")


def test_the_bridge_imports_only_zenoh_msgpack_numpy_and_the_standard_library():
    allowed = set(sys.stdlib_module_names) | {"zenoh", "msgpack", "numpy"}
    imported = set()
    for node in ast.walk(ast.parse(BRIDGE.read_text())):
        if isinstance(node, ast.Import):
            imported |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, ast.dump(node)
            imported.add(node.module.split(".")[0])
    assert imported - allowed == set(), imported


def test_the_documented_messages_are_the_wire_encoding(bridge_module):
    sample_bytes = _example("sample-hex")
    enc, crank_deg = encoder_reading(6.0 * 1000.0 * 12345 / 10_000.0, 0.1)
    sample = PlantSample(12345, 1.2345, crank_deg, enc, (3.9981, 4.0023, -0.1012, -0.0987), 206.8, 0)
    assert (enc, crank_deg) == (74070, 207.0) == bridge_module["crank"](12345, 10_000.0, 1000.0)
    assert wire.decode_sample(sample_bytes) == sample
    assert wire.encode_sample(sample) == sample_bytes and len(sample_bytes) == 123
    assert bridge_module["encode_sample"](12345, 10_000.0, enc, crank_deg, sample.lvdt_mm, 0) == sample_bytes

    command_bytes = _example("command-hex")
    seq, servo_v, horizon = wire.decode_command_horizon(command_bytes)
    rows = [[4.0, 3.875, -0.5, -0.25], [4.0, 3.9375, -0.5, -0.25]]
    gain = (1.0, 1.0, 1.0, 0.0)
    assert (seq, servo_v, horizon.setpoints.tolist(), horizon.gain_v_per_mm, horizon.limit_v) == \
        (12345, (0.25, 0.125, -0.5, -0.25), rows, gain, 10.0)
    assert wire.encode_command(seq, servo_v, Horizon(np.array(rows), gain, 10.0)) == command_bytes
    assert len(command_bytes) == 173 and len(wire.encode_command(seq, servo_v)) == 56
    decode = bridge_module["decode_command"]
    b_seq, b_servo, (b_rows, b_gain, b_limit) = decode(command_bytes)
    assert (b_seq, b_servo, b_rows.tolist(), b_gain, b_limit) == (seq, list(servo_v), rows, list(gain), 10.0)
    # and plays an entry as the emulator's plan does: the inner loop closed on the tick's readings
    readings = (3.5, 4.0, -0.1, 2.0)
    assert bridge_module["played_command"](rows[1], list(gain), 10.0, readings) == \
        pytest.approx(horizon_servo_v(horizon.setpoints[1], gain, 10.0, readings).tolist())
    assert bridge_module["played_command"](rows[1], [20.0] * 4, 10.0, readings) == \
        pytest.approx(horizon_servo_v(horizon.setpoints[1], (20.0,) * 4, 10.0, readings).tolist())
    # the bridge refuses what the wire refuses
    base = {"v": 1, "seq": 3, "servo_v": [0.0, 0.0, 0.0, 0.0]}
    loop = {**base, "horizon": b"\0" * 16, "horizon_gain": [1.0, 1.0, 1.0, 0.0], "horizon_limit_v": 10.0}
    assert decode(msgpack.packb(loop, use_bin_type=True))[2][2] == 10.0
    for bad in ({**base, "extra": 1}, {**base, "v": 2}, {**base, "seq": -1}, {**base, "seq": 3.0},
                {**base, "servo_v": [0.0, 0.0, 0.0]}, {**base, "servo_v": [0.0, 0.0, 0.0, math.nan]},
                {**base, "servo_v": [0.0, 0.0, 0.0, True]}, {**loop, "horizon": b"\0" * 15},
                {**loop, "horizon": np.full(4, np.inf, "<f4").tobytes()}, {k: v for k, v in base.items() if k != "v"},
                {**base, "horizon": b"\0" * 16}, {**loop, "horizon_gain": [1.0, 1.0, 1.0, -1.0]},
                {**loop, "horizon_gain": [1.0, 1.0, 1.0]}, {**loop, "horizon_limit_v": 0.0},
                {**loop, "horizon_limit_v": math.inf}):
        payload = msgpack.packb(bad, use_bin_type=True)
        with pytest.raises(wire.WireError):
            wire.decode_command_horizon(payload)
        with pytest.raises(bridge_module["ContractError"]):
            decode(payload)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("lvdt_noise_mm", [0.002, 0.0])  # 0: a still valve's reading does not move at all
def test_identify_then_the_controller_track_the_bridge_within_0_05_mm(port_base, rig, keys, tmp_path, open_session,
                                                                     start_controller, lvdt_noise_mm):
    bridges = Supervisor(log_dir=tmp_path, cwd=REPO_ROOT)
    try:
        bridge = bridges.start(Command("bridge", [sys.executable, "-c", LAUNCHER, str(BRIDGE), "--rig", rig,
                                                  "--zenoh-port-base", str(port_base), "--seed", "1",
                                                  "--lvdt-noise-mm", str(lvdt_noise_mm)]))
        session = open_session("tool")
        statuses, cond = [], threading.Condition()

        def on_status(zsample):  # the controller's own decoder: every field, each of its kind
            status = wire.decode_plant_status(zsample.payload.to_bytes())
            with cond:
                statuses.append(status)
                cond.notify_all()

        session.declare_subscriber(keys.plant_status, on_status)

        def plant_status(predicate, timeout_s: float, what: str) -> dict:
            with cond:
                found = cond.wait_for(lambda: next((s for s in reversed(statuses) if predicate(s)), None), timeout_s)
            assert found, f"no plant status with {what} within {timeout_s} s; bridge: {bridge.output()}"
            return found

        first = plant_status(lambda s: True, 30, "anything")
        assert first["mode"] == "lockstep" and first["fs_hz"] == 10_000.0 and first["rig"] == rig

        def control(op: str, **args) -> dict:
            replies = list(session.get(keys.plant_control, payload=wire.encode_control_request(op, **args), timeout=5.0))
            assert len(replies) == 1 and replies[0].ok is not None, replies
            return wire.decode_control_reply(replies[0].ok.payload.to_bytes())

        got = control("get")
        assert got["ok"] and got["result"]["mode"] == "lockstep" and len(got["result"]["true_position_mm"]) == 4
        refused = control("set_faults", faults={"supply_sag_bar": 60.0})
        assert not refused["ok"] and refused["error"]["code"] == "invalid"

        # the controller on the emulator's models first (what a data dir without models gets): the model
        # check finds the plant unlike them on every valve within a few cycles, and nothing is learned
        watcher = Watcher(session, keys)
        wrong = start_controller(tmp_path / "emulator-models", "--quiet")
        watcher.linked()
        flagged = watcher.wait_for(lambda w: next((s for s in w.summaries if sum(
            ":model_mismatch" in f for f in s["faults"]) == 4), None), 60, "model_mismatch on every valve")
        watcher.wait_for(lambda w: w.last_cycle() >= flagged["cycle"] + 2, 30, "two cycles more")
        with watcher.cond:
            seen = [(s["cycle"], worst_mm(s, digits=3), sum(":model_mismatch" in f for f in s["faults"]))
                    for s in watcher.summaries]
            status = watcher.statuses[-1][1]
        state = wire.decode_rpc_reply(next(iter(session.get(
            keys.controller_rpc, payload=wire.encode_rpc_request("get_state"), timeout=10.0))).ok.payload.to_bytes())
        checks = state["result"]["model_checks"]
        print(f"\nthe emulator's models on the bridge: (cycle, worst mm, valves in model_mismatch) {seen};"
              f" discrepancy {[c['discrepancy'] for c in checks.values()]} against {checks['intake_front']['bound']}")
        assert flagged["cycle"] <= 3, seen  # the second segment of each valve in a row over the bound
        # only each valve's first segment, before the second over the bound: nothing after the fault
        assert status["counters"]["segments_learned"] <= 4 and status["learning_frozen"], status
        assert all(c["mismatch"] and c["discrepancy"] > c["bound"] for c in checks.values()), checks
        assert max(e for _, e, _ in seen if e is not None) < 5.0, seen  # the profile alone through the inner loop
        wrong.terminate()
        assert wrong.wait(15) == 0

        # ffva identify on the bridge, into the data dir the controller then reads
        data = tmp_path / "data"
        zen = ["--rig", rig, "--zenoh-port-base", str(port_base)]
        proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "identify", "--data-dir", str(data),
                               "--json", *zen], cwd=REPO_ROOT, capture_output=True, text=True, timeout=150)
        assert proc.returncode == 0, proc.stderr[-3000:]
        # the first samples may still carry the bridge's command_timeout from the controller before
        # (its watchdog seated the valves when it left): measured 10
        counts = re.search(r"\((\d+) missing, (\d+) stale, (\d+) with a fault flag, (\d+) malformed", proc.stderr)
        assert counts and (int(counts[1]), int(counts[2]), int(counts[4])) == (0, 0, 0) and int(counts[3]) <= 50, \
            proc.stderr[-3000:]
        report = json.loads(proc.stdout)
        fits = {}
        for v in VALVE_NAMES:
            fit = report["valves"][v]["fit"]
            pair = min(fit["pairs"], key=lambda p: abs(p["freq_hz"] - BRIDGE_NATURAL_HZ))
            gain = fit["kv_mm_per_s_per_v"] / fit["p0_per_s"]  # the actuator's static gain, mm/V
            fits[v] = (round(pair["freq_hz"], 1), round(pair["damping"], 3), round(gain, 3))
            # measured (seed 1, 12 runs, and seed 2): 302.8-303.2 Hz, damping 0.721-0.725, 0.993-0.997 mm/V;
            # the fit's real pole sits at its bound, 1e5/s (this actuator has a static gain where the
            # model has a slow pole), its second pair at its bounds too (5000 Hz, damping 0.010)
            assert abs(pair["freq_hz"] - BRIDGE_NATURAL_HZ) <= 0.05 * BRIDGE_NATURAL_HZ, (v, fit)
            assert abs(pair["damping"] - BRIDGE_DAMPING) <= 0.05, (v, fit)
            assert abs(gain - BRIDGE_GAIN_MM_PER_V) <= 0.05, (v, fit)
        assert report["q"]["chosen_q_cutoff_hz"] == 1000.0
        assert sorted(p.name for p in (data / "models").glob("*.json")) == sorted(
            [f"{v}.json" for v in VALVE_NAMES] + ["identification.json"])

        # identify has stopped answering: after the lockstep timeout the bridge runs on, its watchdog seats
        # the valves and says so in its samples
        lost = plant_status(lambda s: s["controller_lost"]["active"] and s["watchdog_active"], 15,
                            "the controller lost and the watchdog on")
        assert lost["controller_lost"]["reason"] == "timeout" and "command_timeout" in lost["faults"]
        assert lost["watchdog_trips"] >= 1

        watcher = Watcher(session, keys)
        controller = start_controller(data, "--quiet")
        watcher.linked()
        last = FIRST_WITHIN_CYCLE + STEADY_AFTER
        watcher.wait_for(lambda w: w.last_cycle() >= last, 180, f"cycle {last}")
        errors = {s["cycle"]: (worst_mm(s, digits=4), s["faults"]) for s in watcher.summaries}
        print(f"\nidentify fits (Hz, damping, mm/V): {fits}\ncycles (worst mm, faults): {errors}")
        within = [c for c, (e, _) in errors.items() if e is not None and e < BOUND_MM]
        assert within and within[0] <= FIRST_WITHIN_CYCLE, errors
        after = [errors.get(c, (None,))[0] for c in range(within[0], within[0] + STEADY_AFTER + 1)]
        after = [math.inf if e is None else e for e in after]  # None: not there, or a valve did not track
        assert max(after) < BOUND_MM, errors
        assert not any(f.endswith(":lvdt_stuck") for _, faults in errors.values() for f in faults), errors
        assert controller.poll() is None and bridge.poll() is None

        with watcher.cond:
            counters = watcher.statuses[-1][1]["counters"]
        assert (counters["malformed"], counters["stale"], counters["ahead"]) == (0, 0, 0), counters
        back = plant_status(lambda s: not s["controller_lost"]["active"] and s["ticks"] > lost["ticks"], 10,
                            "the controller back")
        assert back["commands_malformed"] == 0 and not back["watchdog_active"], back
    finally:
        bridges.stop_all()

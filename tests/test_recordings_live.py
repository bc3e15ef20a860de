"""Recordings on the real stack: a lockstep emulator, a controller and `ffva api` (uvicorn) over zenoh on
127.0.0.1, armed and downloaded over REST (the typed client) and with `ffva record`, the .mf4 opened with
asammdf and held against the controller's zenoh traces of the same ticks."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import uuid
import xml.etree.ElementTree as ET
from collections import defaultdict

import numpy as np
import pytest
from asammdf import MDF

from api.rest_client import RigApiError, RigClient
from ffva_service import wire
from ffva_service.recording.mdf_file import TICK_CHANNELS, VALVE_TICK_CHANNELS
from ffva_service.recording.recorder import BYTES_PER_TICK
from ffva_service.rig import VALVE_NAMES
from ffva_service.tools.processes import free_port_base, project_env
from test_api import REPO_ROOT, TOKEN, Proc, start_api, wait_until

pytestmark = pytest.mark.timeout(300)
FS_HZ = 10_000.0
UNITS = {**{name: unit for name, (unit, _) in TICK_CHANNELS.items()},
         **{f"{v}.{name}": unit for v in VALVE_NAMES for name, (unit, _) in VALVE_TICK_CHANNELS.items()}}


class Traces:
    """The controller's trace parts over zenoh, by tick: seq -> (cycle, index) and the arrays per cycle."""

    def __init__(self, session, keys: wire.Keys) -> None:
        self.lock = threading.Lock()
        self.parts: dict[int, dict[str, list]] = defaultdict(lambda: defaultdict(list))
        self.subscriber = session.declare_subscriber(keys.controller_trace_root + "/*", self._on)

    def _on(self, sample) -> None:
        part = wire.decode_trace(sample.payload.to_bytes())
        with self.lock:
            self.parts[part["cycle"]][part["valve"]].append(part)

    def ticks(self, seq_lo: int, seq_hi: int) -> dict[str, np.ndarray]:
        """Every tick seq_lo..seq_hi as the zenoh traces carried it, as the recording's columns."""
        with self.lock:
            cycles = {c: {v: sorted(p, key=lambda p: p["offset"]) for v, p in valves.items()}
                      for c, valves in self.parts.items()}
        out: dict[str, list] = defaultdict(list)
        for c in sorted(cycles):
            valves = cycles[c]
            if set(valves) != set(VALVE_NAMES):
                continue
            first = valves[VALVE_NAMES[0]]
            seq = np.concatenate([p["seq"] for p in first])
            keep = (seq >= seq_lo) & (seq <= seq_hi)
            if not keep.any():
                continue
            for name in wire.TRACE_SHARED:
                out[name].append(np.concatenate([p[name] for p in first])[keep])
            for valve, parts in valves.items():
                for name in ("desired_mm", "measured_mm", "command_v", "mode"):
                    out[f"{valve}.{name}"].append(np.concatenate([p[name] for p in parts])[keep])
        return {name: np.concatenate(arrays) for name, arrays in out.items()}


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    directory = tmp_path_factory.mktemp("recordings")
    port_base, rig = free_port_base(), "t" + uuid.uuid4().hex[:12]
    keys = wire.Keys(rig)
    zen = ["--rig", rig, "--zenoh-port-base", str(port_base)]
    procs = [Proc("emulator", ["emulator", "--mode", "lockstep", "--quiet", *zen], directory),
             Proc("controller", ["controller", "--data-dir", str(directory / "data"), "--quiet", *zen], directory)]
    state = {"directory": directory, "port_base": port_base, "rig": rig, "keys": keys, "procs": procs}
    try:
        api, base = start_api(directory, port_base, rig, extra=["--data-dir", str(directory / "data")])
        state.update(api=api, base=base)
        with RigClient(base, token=TOKEN) as client:
            wait_until(lambda: _rig_up(client), 60, "the controller to answer through the API", procs + [api])
        session = wire.open_session(wire.zenoh_config("tool", port_base=port_base))
        state["traces"] = Traces(session, keys)
        yield state
        session.close()
    finally:
        if "api" in state:
            state["api"].stop()
        for p in reversed(procs):
            p.stop()


def _rig_up(client: RigClient) -> bool:
    try:
        return client.rig().cycle >= 3
    except Exception:  # noqa: BLE001 - not up yet
        return False


@pytest.fixture
def rig(stack):
    with RigClient(stack["base"], token=TOKEN, timeout_s=15.0) as client:
        yield client


def wait_done(rig: RigClient, rid: int, timeout_s: float = 90.0):
    return wait_until(lambda: (r := rig.recording(rid)).state not in ("armed", "recording") and r.writing == 0 and r,
                      timeout_s, f"recording {rid} to end")


def open_take(rig: RigClient, rid: int, tmp_path, take: int = 1) -> MDF:
    return MDF(rig.download_recording(rid, tmp_path / f"rec{rid}-{take}.mf4", take=take))


def test_a_lift_transient_recorded_with_pre_and_post_trigger_equals_the_zenoh_traces(stack, rig, tmp_path):
    lift_before = rig.strategy().strategy.valves["intake_front"][0].lift_mm
    rec = rig.arm_recording({"name": "lift step", "start": {"on": "transient", "kind": "lift"}, "pre_s": 0.5,
                             "post_s": 1.0})
    assert rec.state == "armed" and rec.fs_hz == FS_HZ
    wait_until(lambda: rig.recording(rec.id).buffered_s >= 0.5, 30, "the pre-trigger buffer to fill")
    transient = rig.request_transient("lift", valves=["intake_front"], value=3.0)
    done = wait_done(rig, rec.id)
    assert done.state == "done", done
    (take,) = done.takes
    assert take.state == "written" and take.ticks == 15_000 and take.gaps == 0 and take.cut is None
    mdf = open_take(rig, rec.id, tmp_path)
    try:
        # every channel, with its unit, one sample per tick: no gap, no duplicate across the trigger
        for name, unit in UNITS.items():
            assert mdf.get(name).unit == unit, name
        seq = mdf.get("seq").samples.astype(np.int64)
        assert len(seq) == 15_000 and np.all(np.diff(seq) == 1)
        trigger = take.trigger_seq
        assert seq[0] == trigger - 5000 and seq[-1] == trigger + 9999
        # the trigger is the first tick of the transient's cycle, as the zenoh traces number it
        zen = stack["traces"].ticks(int(seq[0]), int(seq[-1]))
        cycles = dict(zip(*np.unique(mdf.get("cycle").samples, return_index=True)))
        assert transient.first_cycle in cycles
        with stack["traces"].lock:
            first_parts = stack["traces"].parts[transient.first_cycle]["intake_front"]
            cycle_first_seq = min(int(p["seq"][0]) for p in first_parts if p["offset"] == 0)
        assert trigger == cycle_first_seq
        markers = {(e.name, round(e.sync_base * e.sync_factor, 6)) for e in mdf.events}
        trigger_s = round(float(zen["time_s"][np.searchsorted(zen["seq"], trigger)]), 6)
        assert ("transient", trigger_s) in markers and ("trigger_start", trigger_s) in markers
        # values equal to the traces of the same ticks
        assert np.array_equal(zen["seq"].astype(np.int64), seq)
        assert np.array_equal(mdf.get("seq").timestamps, zen["time_s"])
        for name in ("crank_deg", "rpm", "faults", "plant_faults",
                     *(f"{v}.{n}" for v in VALVE_NAMES for n in ("desired_mm", "measured_mm", "command_v"))):
            assert np.array_equal(mdf.get(name).samples, zen[name]), name
        modes = mdf.get("intake_front.mode", raw=True).samples
        assert np.array_equal(modes, zen["intake_front.mode"])
        # the lift step is in the desired lift: 3 mm after the trigger, the old lift before
        desired = mdf.get("intake_front.desired_mm").samples
        k = int(np.searchsorted(seq, trigger))
        assert abs(desired[k:].max() - 3.0) < 1e-4 and desired[:k].max() > 3.5
        header = json.loads(ET.fromstring(mdf.header.comment).find("TX").text.split("\n", 1)[1])
        assert header["rig"] == stack["rig"] and header["fs_hz"] == FS_HZ
        assert header["strategy_at_trigger"]["valves"]["intake_front"][0]["lift_mm"] == 3.0
        assert header["spec"]["pre_s"] == 0.5
    finally:
        mdf.close()
    rig.request_transient("lift", valves=["intake_front"], value=lift_before)


def test_threshold_and_fault_triggers_fire_on_the_tick_the_lvdt_offset_arrives(stack, rig, tmp_path):
    threshold = rig.arm_recording({"start": {"on": "threshold", "channel": "intake_front.error_mm", "above": 1.0,
                                             "abs": True}, "pre_s": 0.2, "post_s": 0.3})
    fault = rig.arm_recording({"start": {"on": "fault", "faults": ["plant:lvdt_offset"]}, "pre_s": 0.2, "post_s": 0.3})
    wait_until(lambda: rig.recording(fault.id).buffered_s >= 0.2, 30, "the pre-trigger buffer to fill")
    rig.set_faults(lvdt_offset_mm=[2.0, 0.0, 0.0, 0.0])
    try:
        done = [wait_done(rig, r.id) for r in (threshold, fault)]
    finally:
        rig.set_faults(lvdt_offset_mm=[0.0, 0.0, 0.0, 0.0])
    assert [d.state for d in done] == ["done", "done"]
    ticks = []
    for d in done:
        (take,) = d.takes
        zen = stack["traces"].ticks(take.first_seq, take.last_seq)
        onset = int(zen["seq"][np.flatnonzero(zen["plant_faults"] & 4)[0]])  # the first sample with the offset
        ticks.append((take.trigger_seq, onset))
        mdf = open_take(rig, d.id, tmp_path)
        try:
            seq = mdf.get("seq").samples.astype(np.int64)
            assert len(seq) == 5000 and np.all(np.diff(seq) == 1) and seq[0] == take.trigger_seq - 2000
            error = np.abs(mdf.get("intake_front.error_mm").samples)
            k = int(np.searchsorted(seq, take.trigger_seq))
            assert error[k] > 1.0 and error[k - 1] <= 1.0
            assert any(e.name == "fault" and "plant:lvdt_offset" in e.comment for e in mdf.events)
        finally:
            mdf.close()
    assert ticks[0][0] == ticks[0][1] and ticks[1][0] == ticks[1][1], ticks


def test_bad_specs_and_early_downloads_are_refused_and_change_nothing(stack, rig):
    listed = rig.recordings()
    for spec, field in (({"start": {"on": "threshold", "channel": "intake_front.lift", "above": 1}}, "unknown channel"),
                        ({"start": {"on": "transient"}, "pre_s": -0.5}, "pre_s: must be within 0..2 s"),
                        ({"start": {"on": "transient"}, "post_s": -1.0}, "post_s: must be within"),
                        ({"start": {"on": "transient"}, "pre_s": 5.0}, "pre_s: at most 2 s (the pre-trigger buffer)"),
                        ({"start": {"on": "fault", "faults": ["meltdown"]}}, "unknown fault 'meltdown'"),
                        ({"start": {"on": "when"}}, "start.on"),
                        ({"start": {"on": "now"}, "speed": 3}, "speed")):
        with pytest.raises(RigApiError) as refused:
            rig.arm_recording(spec)
        assert refused.value.status == 422 and field in refused.value.message + json.dumps(refused.value.violations), \
            (spec, refused.value)
    with RigClient(stack["base"]) as anonymous, pytest.raises(RigApiError) as unauthorized:
        anonymous.arm_recording({"start": {"on": "now"}})
    assert unauthorized.value.status == 401
    after = rig.recordings()
    assert [r.id for r in after.recordings] == [r.id for r in listed.recordings]

    waiting = rig.arm_recording({"start": {"on": "manual"}, "post_s": 0.2})
    with pytest.raises(RigApiError) as early:
        rig.download_recording(waiting.id, "/nonexistent/never-written.mf4")
    assert early.value.status == 409 and "not written yet" in early.value.message
    with pytest.raises(RigApiError) as live:
        rig.delete_recording(waiting.id)
    assert live.value.status == 409
    rig.trigger_recording(waiting.id)
    done = wait_done(rig, waiting.id)
    assert done.state == "done" and done.takes[0].ticks == 2000
    with pytest.raises(RigApiError) as over:
        rig.trigger_recording(waiting.id)
    assert over.value.status == 409 and "nothing to trigger" in over.value.message
    with pytest.raises(RigApiError) as missing:
        rig.download_recording(waiting.id, "/nonexistent/x.mf4", take=2)
    assert missing.value.status == 404
    rig.delete_recording(waiting.id)
    with pytest.raises(RigApiError) as gone:
        rig.recording(waiting.id)
    assert gone.value.status == 404


def test_the_size_bound_cuts_a_take_and_a_full_quota_refuses_with_nothing_half_written(stack, rig, tmp_path):
    cut = rig.arm_recording({"start": {"on": "now"}, "post_s": 5.0, "max_bytes": 200_000})
    done = wait_done(rig, cut.id)
    (take,) = done.takes
    assert take.cut == "size" and take.ticks == 200_000 // BYTES_PER_TICK and take.gaps == 0
    mdf = open_take(rig, cut.id, tmp_path)
    try:
        assert len(mdf.get("seq").samples) == take.ticks
        assert any(e.name == "cut" and "max_bytes = 200000" in e.comment for e in mdf.events)
    finally:
        mdf.close()

    # the API again, with a quota the files already use up: the list survives, arming is refused
    directory = stack["directory"] / "data" / "recordings"
    files = sorted(p.name for p in directory.iterdir())
    stack["api"].stop()
    used = sum(p.stat().st_size for p in directory.glob("*.mf4"))
    api, base = start_api(stack["directory"], stack["port_base"], stack["rig"],
                          extra=["--data-dir", str(stack["directory"] / "data"), "--recordings-quota-bytes", str(used)])
    stack.update(api=api, base=base)
    with RigClient(base, token=TOKEN) as client:
        wait_until(lambda: _rig_up(client), 60, "the controller through the new API", stack["procs"] + [api])
        listing = client.recordings()
        assert listing.used_bytes == used and listing.quota_bytes == used
        assert cut.id in [r.id for r in listing.recordings]
        with pytest.raises(RigApiError) as full:
            client.arm_recording({"start": {"on": "now"}, "post_s": 0.1})
        assert full.value.status == 409 and "quota" in full.value.message
        assert sorted(p.name for p in directory.iterdir()) == files
    stack["api"].stop()
    api, base = start_api(stack["directory"], stack["port_base"], stack["rig"],
                          extra=["--data-dir", str(stack["directory"] / "data"), "--recordings-quota-bytes",
                                 str(used + 50_000)])
    stack.update(api=api, base=base)
    with RigClient(base, token=TOKEN) as client:
        wait_until(lambda: _rig_up(client), 60, "the controller through the new API", stack["procs"] + [api])
        over = client.arm_recording({"start": {"on": "now"}, "post_s": 0.2})  # about 200 kB: over by 150 kB
        done = wait_until(lambda: (r := client.recording(over.id)).takes and r.writing == 0 and r, 60, "the take")
        (take,) = done.takes
        assert take.state == "failed" and "quota" in take.error and take.file is None
        with pytest.raises(RigApiError) as refused:
            client.download_recording(over.id, tmp_path / "x.mf4")
        assert refused.value.status == 409 and "quota" in refused.value.message
        names = sorted(p.name for p in directory.iterdir())
        assert not [n for n in names if n.endswith(".part.mf4") or n.startswith(f"rec{over.id}-")], names
    stack["api"].stop()
    api, base = start_api(stack["directory"], stack["port_base"], stack["rig"],
                          extra=["--data-dir", str(stack["directory"] / "data")])
    stack.update(api=api, base=base)
    with RigClient(base, token=TOKEN) as client:
        wait_until(lambda: _rig_up(client), 60, "the controller through the new API", stack["procs"] + [api])


def test_ffva_record_arms_waits_and_prints_the_path(stack, tmp_path):
    env = {**project_env(), "FFVA_API_TOKEN": TOKEN}
    out = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "record", "--api", stack["base"],
                          "--start", "now", "--post", "0.3", "--out", str(tmp_path), "--timeout", "60"],
                         cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    (path,) = out.stdout.split()
    assert "armed: waiting for the next tick" in out.stderr and "3000 ticks" in out.stderr
    mdf = MDF(path)
    try:
        assert len(mdf.get("seq").samples) == 3000
    finally:
        mdf.close()
    bad = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "record", "--api", stack["base"],
                          "--start", "transient", "--pre", "3", "--out", str(tmp_path)],
                         cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "422 validation: pre_s: at most 2 s" in bad.stderr, bad.stderr

"""The recorder's pure core and its MDF file, without zenoh: specs refused with the reason, takes cut at
the right ticks from synthetic cycles (pre and post exact, no gap or duplicate, triggers on their tick),
and the .mf4 read back with asammdf (channels, units, events, header), written atomically."""
from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from asammdf import MDF

from ffva_service.recording.mdf_file import TICK_CHANNELS, VALVE_TICK_CHANNELS, write_take
from ffva_service.recording.recorder import BYTES_PER_TICK, CycleData, Recorder
from ffva_service.recording.spec import RecordingSpecError, spec_from_json
from ffva_service.rig import VALVE_NAMES

FS_HZ = 10_000.0
TICKS = 1200  # a cycle at 1000 rpm


def cycle(c: int, *, seq0: int | None = None, ticks: int = TICKS, error_at: int | None = None, faults_at: int | None = None,
          transient: dict | None = None, strategy: str = "base") -> CycleData:
    """Cycle c of a steady run: seq from (c - 1) * ticks; intake_front's error 1.5 mm from tick error_at of
    the cycle on, the rig's lvdt_offset bit (4) from tick faults_at on."""
    start = (c - 1) * ticks if seq0 is None else seq0
    seq = np.arange(start, start + ticks, dtype=np.uint64)
    k = np.arange(ticks)
    cols = {"time_s": seq / FS_HZ, "crank_deg": (k * 720.0 / ticks).astype("<f4"), "rpm": np.full(ticks, 1000.0, "<f4"),
            "seq": seq, "faults": np.zeros(ticks, "<u4"), "plant_faults": np.zeros(ticks, "<u4")}
    for v, valve in enumerate(VALVE_NAMES):
        cols[f"{valve}.desired_mm"] = np.full(ticks, 4.0, "<f4")
        cols[f"{valve}.measured_mm"] = (4.0 - 0.01 * v + 1e-6 * seq).astype("<f4")
        cols[f"{valve}.command_v"] = np.full(ticks, 0.1 * v, "<f4")
        cols[f"{valve}.mode"] = (k * 4 // ticks).astype("u1")
    if error_at is not None:
        cols["intake_front.measured_mm"][error_at:] = 2.5
    if faults_at is not None:
        cols["plant_faults"][faults_at:] = 4
    summary = {"cycle": c, "ticks": ticks, "rpm_mean": 1000.0, "strategy": strategy, "faults": [],
               "valves": {v: {"max_abs_error_mm": 0.02, "valid": True} for v in VALVE_NAMES},
               "transients": [transient] if transient else []}
    return CycleData(c, cols, summary)


def run(spec: dict, cycles) -> tuple[Recorder, list]:
    recorder = Recorder(spec_from_json(spec), FS_HZ)
    takes = []
    for data in cycles:
        takes += recorder.feed(data)
    return recorder, takes


LIFT = {"id": 7, "kind": "lift", "valves": ["intake_front"], "first_cycle": 10, "last_cycle": 10}


@pytest.mark.parametrize("spec, message", [
    ({"start": {"on": "threshold", "channel": "intake_front.nonsense", "above": 1}}, "unknown channel 'intake_front.nonsense'"),
    ({"start": {"on": "threshold", "channel": "rpm"}}, "exactly one of 'above' and 'below'"),
    ({"start": {"on": "fault", "faults": ["overheat"]}}, "unknown fault 'overheat'"),
    ({"start": {"on": "transient"}, "pre_s": -0.1}, r"pre_s: must be within 0\.\.2 s, got -0\.1"),
    ({"start": {"on": "transient"}, "post_s": -1}, r"post_s: must be within 0\.\.600 s, got -1"),
    ({"start": {"on": "transient"}, "pre_s": 2.5}, r"pre_s: at most 2 s \(the pre-trigger buffer\), got 2\.5"),
    ({"start": {"on": "now"}, "pre_s": 0.5}, "a take started 'now' has no pre-trigger"),
    ({"start": {"on": "manual"}, "stop": {"on": "now"}}, "'now' starts a take, it cannot stop one"),
    ({"start": {"on": "manual"}, "repeat": 0}, r"repeat: must be an integer 1\.\.100, got 0"),
    ({"start": {"on": "manual"}, "max_bytes": 5}, r"max_bytes: must be an integer 10000\.\."),
    ({"start": {"on": "manual"}, "post_s": 0}, "a take needs post_s > 0"),
    ({"start": {"on": "soon"}}, "start.on: must be one of now, manual, transient, fault, threshold"),
    ({"start": {"on": "transient", "kind": "lift", "channel": "rpm"}}, "unknown field.*'channel' for on='transient'"),
    ({"begin": {"on": "now"}}, "unknown field.*'begin'"),
    ({}, "start: required"),
])
def test_bad_specs_are_refused_naming_the_field(spec, message):
    with pytest.raises(RecordingSpecError, match=message):
        spec_from_json(spec)


def test_a_transient_take_holds_exactly_pre_and_post_with_every_tick_once():
    recorder, takes = run({"start": {"on": "transient", "kind": "lift"}, "pre_s": 0.5, "post_s": 1.0},
                          [cycle(c, transient=LIFT if c == 10 else None) for c in range(1, 25)])
    (take,) = takes
    trigger = 9 * TICKS  # the first tick of cycle 10
    assert recorder.state == "done" and take.trigger_seq == trigger
    seq = take.columns["seq"].astype(np.int64)
    assert take.ticks == 15_000 and seq[0] == trigger - 5000 and seq[-1] == trigger + 10_000 - 1
    assert np.all(np.diff(seq) == 1) and take.gaps == 0
    assert [(e.name, e.seq) for e in take.events if e.name != "strategy"] == [("transient", trigger), ("trigger_start", trigger)]
    assert [s["cycle"] for s in take.summaries] == list(range(5, 18))  # the cycles that ended inside it
    # values carried over exactly, error computed as desired - measured
    k = int(np.searchsorted(seq, trigger))
    assert take.columns["intake_rear.measured_mm"][k] == np.float32(4.0 - 0.01 + 1e-6 * trigger)
    assert np.allclose(take.columns["exhaust_rear.error_mm"], 0.03 - 1e-6 * seq, atol=1e-5)


def test_a_transient_of_another_kind_does_not_start_it():
    recorder, takes = run({"start": {"on": "transient", "kind": "phase"}, "post_s": 0.1},
                          [cycle(c, transient=LIFT if c == 10 else None) for c in range(1, 15)])
    assert takes == [] and recorder.state == "armed"


def test_a_trigger_before_the_buffer_has_filled_gives_a_shorter_pre_trigger_and_says_so():
    recorder, takes = run({"start": {"on": "transient"}, "pre_s": 0.5, "post_s": 0.1},
                          [cycle(c, transient=LIFT if c == 10 else None) for c in range(8, 13)])  # from cycle 8 on
    (take,) = takes
    assert take.columns["seq"][0] == 7 * TICKS and take.trigger_seq == 9 * TICKS  # 0.24 s of the 0.5 s
    assert [e.comment for e in take.events if e.name == "pre_short"] == [
        "take 1: 0.2400 s before the trigger of the 0.5 s asked (the pre-trigger buffer was still filling)"]
    assert recorder.buffered_s == pytest.approx(3 * TICKS / FS_HZ)  # cycles 8-10: done in 10, it took no more


def test_threshold_and_fault_triggers_fire_on_their_tick_and_not_on_the_level():
    cycles = [cycle(c, error_at=300 if c == 5 else (0 if c > 5 else None), faults_at=700 if c == 6 else None)
              for c in range(1, 12)]
    for c in cycles[6:]:
        c.columns["plant_faults"][:] = 4  # the offset stays: no new edge
    _, takes = run({"start": {"on": "threshold", "channel": "intake_front.error_mm", "above": 1.0, "abs": True},
                    "pre_s": 0.01, "post_s": 0.05}, cycles)
    assert [t.trigger_seq for t in takes] == [4 * TICKS + 300]  # the crossing, not every tick above it
    _, takes = run({"start": {"on": "fault", "faults": ["plant:lvdt_offset"]}, "post_s": 0.05, "repeat": 3}, cycles)
    assert [t.trigger_seq for t in takes] == [5 * TICKS + 700]  # set once: one take though three may be taken
    (fault,) = [e for e in takes[0].events if e.name == "fault"]
    assert fault.seq == 5 * TICKS + 700 and fault.comment == "fault set: plant:lvdt_offset"


def test_repeat_takes_follow_one_another_without_overlap():
    _, takes = run({"start": {"on": "threshold", "channel": "crank_deg", "below": 1.0}, "pre_s": 0.05,
                    "post_s": 0.05, "repeat": 3}, [cycle(c) for c in range(1, 12)])
    # crank_deg falls below 1 deg at each cycle's first tick (from cycle 2 on: no edge on the first tick seen)
    assert [t.trigger_seq for t in takes] == [TICKS, 2 * TICKS, 3 * TICKS]
    assert [t.ticks for t in takes] == [1000, 1000, 1000]  # 500 pre + 500 post
    _, takes = run({"start": {"on": "threshold", "channel": "crank_deg", "below": 1.0}, "pre_s": 0.05,
                    "post_s": 0.2, "repeat": 2}, [cycle(c) for c in range(1, 12)])
    # a take of 2000 ticks after cycle 2's start covers cycle 3's: the next starts with cycle 4, its
    # pre-trigger from the tick after the last take's
    assert [t.trigger_seq for t in takes] == [TICKS, 3 * TICKS] and [t.ticks for t in takes] == [2500, 2400]
    assert takes[1].columns["seq"][0] == takes[0].columns["seq"][-1] + 1


def test_manual_start_and_stop_and_a_stop_by_hand():
    recorder = Recorder(spec_from_json({"start": {"on": "manual"}, "stop": {"on": "manual"}, "pre_s": 0.1,
                                        "post_s": 0.05}), FS_HZ)
    with pytest.raises(ValueError, match="waits for no manual trigger"):
        Recorder(spec_from_json({"start": {"on": "now"}}), FS_HZ).manual_trigger()
    for c in range(1, 4):
        assert recorder.feed(cycle(c)) == []
    assert recorder.manual_trigger() == "start"
    assert recorder.feed(cycle(4)) == [] and recorder.state == "recording"
    assert recorder.feed(cycle(5)) == [] and recorder.manual_trigger() == "stop"
    (take,) = recorder.feed(cycle(6))
    assert take.trigger_seq == 3 * TICKS and take.stop_seq == 5 * TICKS
    assert take.columns["seq"][0] == 3 * TICKS - 1000 and take.columns["seq"][-1] == 5 * TICKS + 500
    by_hand = Recorder(spec_from_json({"start": {"on": "now"}, "post_s": 10.0}), FS_HZ)
    by_hand.feed(cycle(1))
    by_hand.feed(cycle(2))
    take = by_hand.stop()
    assert by_hand.state == "stopped" and take.cut == "stopped" and take.ticks == 2 * TICKS
    assert by_hand.feed(cycle(3)) == []


def test_the_size_bound_cuts_a_take_there_and_says_so():
    _, takes = run({"start": {"on": "now"}, "post_s": 5.0, "max_bytes": 100_000}, [cycle(c) for c in range(1, 10)])
    (take,) = takes
    assert take.cut == "size" and take.ticks == 100_000 // BYTES_PER_TICK and take.bytes <= 100_000
    assert take.events[-1].name == "cut" and "max_bytes = 100000" in take.events[-1].comment


def test_a_gap_in_the_ticks_is_an_event_never_filled_in():
    cycles = [cycle(1), cycle(2), cycle(4, seq0=3 * TICKS + 100), cycle(5, seq0=4 * TICKS + 100)]  # cycle 3 and
    _, takes = run({"start": {"on": "now"}, "post_s": 0.5}, cycles)  # 100 more ticks never came
    (take,) = takes
    assert take.gaps == 1 and take.missing_ticks == TICKS + 100
    assert [e.comment for e in take.events if e.name == "gap"] == [f"{TICKS + 100} ticks missing before this one"]
    # the take ends 5000 ticks by seq after its trigger (seq 0): the missing ones are not made up
    assert take.columns["seq"][-1] == 4999 and take.ticks == 5000 - TICKS - 100


def test_the_file_carries_every_channel_with_its_unit_and_the_events(tmp_path):
    _, takes = run({"start": {"on": "transient"}, "pre_s": 0.2, "post_s": 0.3},
                   [cycle(c, transient=LIFT if c == 10 else None, strategy="si" if c >= 10 else "base")
                    for c in range(1, 14)])
    (take,) = takes
    path = tmp_path / "take.mf4"
    size = write_take(path, take, details={"rig": "rig0", "strategy_at_trigger": {"name": "si"}})
    assert size == path.stat().st_size and list(tmp_path.iterdir()) == [path]  # no partial file left
    mdf = MDF(path)
    try:
        names = {ch.name for group in mdf.groups for ch in group.channels}
        expected = set(TICK_CHANNELS) | {f"{v}.{c}" for v in VALVE_NAMES for c in VALVE_TICK_CHANNELS}
        assert expected <= names and {"cycle", "rpm_mean", "intake_front.max_abs_error_mm"} <= names
        for name, unit in (("crank_deg", "deg"), ("rpm", "rpm"), ("intake_front.measured_mm", "mm"),
                           ("exhaust_rear.command_v", "V"), ("intake_rear.error_mm", "mm")):
            assert mdf.get(name).unit == unit, name
        seq = mdf.get("seq")
        assert np.array_equal(seq.samples, take.columns["seq"]) and np.array_equal(seq.timestamps, take.columns["time_s"])
        modes = mdf.get("intake_front.mode").samples
        assert set(modes) == {b"seat", b"opening", b"lift", b"closing"}
        assert [int(m) for m in take.columns["intake_front.mode"][:3]] == [[b"seat", b"opening", b"lift", b"closing"].index(m) for m in modes[:3]]
        events = [(e.name, round(e.sync_base * e.sync_factor, 6)) for e in mdf.events]
        trigger_s = round(9 * TICKS / FS_HZ, 6)
        assert ("transient", trigger_s) in events and ("trigger_start", trigger_s) in events
        assert ("strategy", trigger_s) in events
        text = ET.fromstring(mdf.header.comment).find("TX").text
        assert json.loads(text.split("\n", 1)[1])["strategy_at_trigger"] == {"name": "si"}
    finally:
        mdf.close()


def test_a_file_that_cannot_be_written_leaves_nothing(tmp_path):
    _, (take,) = run({"start": {"on": "now"}, "post_s": 0.1}, [cycle(1), cycle(2)])
    (tmp_path / "take.mf4").mkdir()  # its final name taken by a directory: the rename fails
    with pytest.raises(OSError):
        write_take(tmp_path / "take.mf4", take, details={})
    assert [p.name for p in tmp_path.iterdir()] == ["take.mf4"] and not any((tmp_path / "take.mf4").iterdir())

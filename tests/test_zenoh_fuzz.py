"""Reliability (issue 7) over real zenoh on 127.0.0.1: a lockstep `ffva emulator` and an `ffva controller`
subprocess, converged, then fed bad input from a test session.

(a) forged sequence numbers: one valid-looking sample with a far-future seq must not lock the loop
    out (it did: the controller took it as the new last seq and dropped every real sample after it as
    stale until the watchdog seated the valves); a run of consecutive forged samples is a new source
    the controller follows, and the real source, consecutive again, takes the loop back; forged
    commands with future seqs do not block the real ones at the emulator;
(b) a seeded burst of a few thousand bad payloads on the sample, command, plant-control and
    controller-RPC keys: both processes keep running, the counters account for every payload they
    can tell, and the loop tracks again within a few cycles;
(c) persisted files are written atomically: a writer SIGKILLed at random moments always leaves a
    whole file, the previous good one when the kill lands mid-write, and at most one temporary file.
"""
from __future__ import annotations

import collections
import os
import random
import signal
import subprocess
import sys
import threading
import time

import msgpack
import pytest
import zenoh

from conftest import REPO_ROOT, Watcher, assert_running, below, call, learned, rpc_fuzz_payloads, worst
from ffva_service import wire
from ffva_service.rig import VALVE_NAMES, PlantSample

MARK_BAR = 77.125  # the supply reading of every forged sample: the test's own sample tracker skips them
FAR = 10 ** 9  # a far-future seq is the last real one plus this (plus some)


# ------------------------------------------------------------------------------------ helpers
class RealSamples:
    """The emulator's samples as this session sees them: garbage and forged (MARK_BAR) ones skipped."""

    def __init__(self, session, keys: wire.Keys):
        self.lock = threading.Lock()
        self.last: PlantSample | None = None
        self.subscriber = session.declare_subscriber(keys.sample, self._on)

    def _on(self, zsample) -> None:
        try:
            sample = wire.decode_sample(zsample.payload.to_bytes())
        except wire.WireError:
            return
        if sample.supply_bar != MARK_BAR:
            with self.lock:
                if self.last is None or sample.seq > self.last.seq:
                    self.last = sample

    def latest(self) -> PlantSample:
        with self.lock:
            assert self.last is not None, "no sample seen"
            return self.last


def forged(template: PlantSample, seq: int) -> bytes:
    """A valid sample message: the real template's readings under another seq, marked as forged."""
    return wire.encode_sample(template._replace(seq=seq, supply_bar=MARK_BAR))


def plant_state(session, keys: wire.Keys) -> dict:
    replies = list(session.get(keys.plant_control, payload=wire.encode_control_request("get"), timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is not None, replies
    reply = wire.decode_control_reply(replies[0].ok.payload.to_bytes())
    assert reply["ok"], reply["error"]
    return reply["result"]


def counters(session, keys: wire.Keys) -> dict:
    reply = call(session, keys, "get_state")
    assert reply["ok"], reply
    return reply["result"]["counters"]


def start_stack(start_controller, start_emulator, session, keys, tmp_path, seed: int):
    """Controller, then a lockstep emulator; returns (watcher, samples, controller, emulator) once learned."""
    watcher = Watcher(session, keys)
    samples = RealSamples(session, keys)
    controller = start_controller(tmp_path / "data")
    watcher.linked()
    emulator = start_emulator("--mode", "lockstep", "--seed", str(seed))
    learned(watcher, 4, 0.05, 40, "a learned cycle (< 0.05 mm)")
    return watcher, samples, controller, emulator


def tracking_again(watcher: Watcher, after_cycle: int, *, within: int, hold: int = 3, bound_mm: float = 0.1,
                   timeout_s: float = 20.0) -> list[float | None]:
    """After `after_cycle`: `hold` cycles in a row under bound_mm on every valve, starting within the
    first `within` cycles, and a cycle without faults (a sample-gap fault clears after one whole cycle
    of samples) within `within + 3`. Returns the worst error of each cycle up to there."""
    def verdict(w):
        after = w.summaries_after(after_cycle)
        start = next((i for i in range(len(after) - hold + 1) if all(below(s, bound_mm) for s in after[i:i + hold])),
                     None)
        clear = next((i for i, s in enumerate(after) if not s["faults"] and start is not None and i >= start), None)
        if start is not None and clear is not None or len(after) >= within + hold + 3:
            return after, start, clear
        return None

    after, start, clear = watcher.wait_for(verdict, timeout_s, f"{hold} cycles in a row under {bound_mm} mm")
    errors = [None if worst(s) is None else round(worst(s), 4) for s in after]  # None: a valve did not track
    what = (errors, [s["faults"] for s in after])
    assert start is not None and start < within, what
    assert clear is not None and clear < within + 3, what
    return errors[:max(start + hold, clear + 1)]


# ------------------------------------------------------------------------------------ (a) forged seqs
@pytest.mark.timeout(60)
def test_forged_seqs_do_not_lock_the_loop_out(start_controller, start_emulator, open_session, keys, tmp_path):
    """One forged sample far in the future and one far in the past are dropped and counted (ahead,
    stale) and change nothing; six consecutive forged samples are a new source (a jump), and the real
    source takes the loop back by itself (a restart); forged future commands do not block the real ones."""
    session = open_session("tool")
    watcher, samples, controller, emulator = start_stack(start_controller, start_emulator, session, keys, tmp_path, 11)
    pub = session.declare_publisher(keys.sample, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
    cmd_pub = session.declare_publisher(keys.command, express=True,
                                        congestion_control=zenoh.CongestionControl.BLOCK)

    # once the real seqs are past one second of ticks (the controller used to take any seq going back
    # below that as a restart of the sample source): one forged sample at last + 10**9, one at seq 5
    watcher.wait_for(lambda w: samples.latest().seq > 12_000, 30, "seq 12000")
    c0, p0 = counters(session, keys), plant_state(session, keys)
    real = samples.latest()
    cycle0 = watcher.last_cycle()
    pub.put(forged(real, real.seq + FAR))
    time.sleep(0.05)
    pub.put(forged(real, 5))
    # then the loop runs on: 1000 more ticks (0.2-0.3 s here, over 1 s beside CPU hogs), however long it takes
    deadline = time.monotonic() + 30.0
    while samples.latest().seq <= real.seq + 1100:
        assert time.monotonic() < deadline, "timed out after 30 s waiting for 1100 ticks after the forged samples"
        time.sleep(0.05)
    c1, p1 = counters(session, keys), plant_state(session, keys)
    d = {k: c1[k] - c0[k] for k in ("samples", "stale", "ahead", "gaps", "restarts", "jumps")}
    print(f"\nforged seqs {real.seq}+{FAR} and 5, then 1100 ticks: controller {d}, {len(watcher.summaries_after(cycle0))}"
          f" cycle summaries; the emulator applied {p1['commands_applied'] - p0['commands_applied']} commands,"
          f" watchdog trips {p0['watchdog_trips']} -> {p1['watchdog_trips']}")
    assert d["ahead"] == 1 and d["stale"] == 1 and d["gaps"] == d["restarts"] == d["jumps"] == 0, d
    assert d["samples"] > 1000 and p1["commands_applied"] - p0["commands_applied"] > 1000, (d, p0, p1)
    assert p1["watchdog_trips"] == p0["watchdog_trips"] and not p1["watchdog_active"]
    errors = tracking_again(watcher, cycle0, within=1)
    print(f"worst error per cycle after them (mm): {errors}")

    # a run of consecutive forged samples is a new source: followed, then the real one takes over again
    # (a real sample in between ends the run: try again; the cycles are counted from the attempt that
    # made the jump, which on a busy machine is not always the first)
    c1 = counters(session, keys)
    for attempt in range(1, 6):
        cycle1 = watcher.last_cycle()
        real = samples.latest()
        for k in range(6):
            pub.put(forged(real, real.seq + FAR + k))
        time.sleep(0.3)
        c2 = counters(session, keys)
        if c2["jumps"] > c1["jumps"]:
            break
    # the real sample after the run is dropped, unanswered: the lockstep emulator waits out its controller
    # timeout (1 s), then runs on without commands until the controller takes the real source back
    deadline = time.monotonic() + 10.0
    while c2["restarts"] == c1["restarts"] and time.monotonic() < deadline:
        time.sleep(0.1)
        c2 = counters(session, keys)
    d = {k: c2[k] - c1[k] for k in ("stale", "ahead", "restarts", "jumps")}
    # the run and the take-back span two cycles when they straddle a cycle's end: tracking from the third
    errors = tracking_again(watcher, cycle1, within=3)
    print(f"a forged run of 6 consecutive seqs ({attempt} attempt(s)): controller {d};"
          f" worst error per cycle after it (mm): {errors}")
    assert d["jumps"] == 1 and d["restarts"] == 1, d
    state = call(session, keys, "get_state")["result"]
    assert state["seq"] < FAR and abs(state["seq"] - samples.latest().seq) < 1000, (state["seq"], samples.latest().seq)

    # forged commands with future seqs (near and far) do not block the real ones
    p2 = plant_state(session, keys)
    cycle2 = watcher.last_cycle()
    real = samples.latest()
    futures = [real.seq + 50 + k for k in range(20)] + [real.seq + FAR + 7 * k for k in range(20)]
    for seq in futures:
        cmd_pub.put(wire.encode_command(seq, (0.0, 0.0, 0.0, 0.0)))
    tracking_again(watcher, cycle2, within=1)
    p3 = plant_state(session, keys)
    assert p3["commands_stale"] - p2["commands_stale"] >= len(futures), (p2, p3)
    assert p3["commands_applied"] - p2["commands_applied"] > 1000 and p3["watchdog_trips"] == p0["watchdog_trips"]
    assert_running(controller, emulator)


# ------------------------------------------------------------------------------------ (b) the burst
NAN, INF = float("nan"), float("inf")
BAD_NUMBERS = ("0.5", None, NAN, INF, -INF, [0.5], True, {"x": 1})  # for float fields: none is a finite number
BAD_COUNTS = (-1, 1.5, "7", None, True, [3], NAN)  # for non-negative integer fields


def _junk_map(rng: random.Random, message: dict, arrays: str) -> bytes:
    """message (a valid map) with one field of the wrong type, missing, extra, or keys that are not strings."""
    m = dict(message)
    case = rng.randrange(5)
    if case == 0:
        name = rng.choice([k for k in m if k != "v"])
        if name == arrays:
            m[name] = rng.choice([m[name][:3], m[name] + [0.0], [NAN] * 4, ["a"] * 4, [True] * 4, {"a": 1}, 4.0, None])
        elif name in ("seq", "faults", "enc"):
            m[name] = rng.choice(BAD_COUNTS if name != "enc" else (1.5, "3", None, True, [1]))
        else:
            m[name] = rng.choice(BAD_NUMBERS)
    elif case == 1:
        del m[rng.choice([k for k in m if k != "v"])]
    elif case == 2:
        m[rng.choice(["extra", "seq2", "", "lvdt"])] = rng.choice([0, "x", None])
    elif case == 3:
        return msgpack.packb({i: v for i, v in enumerate(m.values())}, use_bin_type=True)  # int keys
    else:
        return msgpack.packb(list(m.values()), use_bin_type=True)  # an array, not a map
    return msgpack.packb(m, use_bin_type=True)


def _huge(rng: random.Random, message: dict, arrays: str) -> bytes:
    """Arrays far too long (up to 4000 floats, 36 kB: zenoh's low-latency transport, the default here,
    silently drops any message over about 49 kB before a process sees it), or claiming 2**32 - 1."""
    n = rng.choice([5, 100, 1_000, 4_000])
    case = rng.randrange(5)
    if case == 0:
        return msgpack.packb({**message, arrays: [rng.random() for _ in range(n)]}, use_bin_type=True)
    if case == 1:
        return msgpack.packb([0.5] * n, use_bin_type=True)
    if case == 2:
        return msgpack.packb({**message, **{f"k{i}": i for i in range(n)}}, use_bin_type=True)
    if case == 3:  # a header claiming 2**32 - 1 elements, then almost nothing
        return rng.choice([b"\xdd", b"\xdf", b"\xc6", b"\xdb"]) + b"\xff\xff\xff\xff" + rng.randbytes(rng.randrange(8))
    return msgpack.packb({**message, arrays: [[0.5] * 64] * 4}, use_bin_type=True)  # nested arrays


def _bad_tick_message(rng: random.Random, kind: str, valid: bytes, arrays: str) -> bytes:
    """One garbage payload of `kind` for the sample or command key, built from a valid message."""
    message = msgpack.unpackb(valid)
    if kind == "random_bytes":
        return rng.randbytes(rng.randrange(256))
    if kind == "truncated":
        return valid[:rng.randrange(len(valid))]
    if kind == "wrong_version":
        if rng.random() < 0.15:
            del message["v"]
        else:
            message["v"] = rng.choice([0, 2, -1, 255, 2 ** 32, "1", 1.0, True, None, [1]])
        return msgpack.packb(message, use_bin_type=True)
    if kind == "wrong_types":
        return _junk_map(rng, message, arrays)
    if kind == "huge_arrays":
        return _huge(rng, message, arrays)
    raise AssertionError(kind)


GARBAGE = ("random_bytes", "truncated", "wrong_version", "wrong_types", "huge_arrays")
SEQS = ("old_seq", "duplicate_seq", "future_seq")
SAMPLE_KINDS = {"random_bytes": 500, "truncated": 500, "wrong_version": 300, "wrong_types": 500, "huge_arrays": 100,
                "old_seq": 500, "duplicate_seq": 300, "future_seq": 300}
COMMAND_KINDS = {"random_bytes": 200, "truncated": 200, "wrong_version": 150, "wrong_types": 250, "huge_arrays": 50,
                 "old_seq": 200, "duplicate_seq": 100, "future_seq": 200}
N_CONTROL = 200
N_RPC = 200


def _tick_payload(rng: random.Random, key: str, kind: str, real: PlantSample) -> bytes:
    """A bad payload for the sample or the command key; the seq kinds are valid messages with a forged seq:
    old (2..5000 back), duplicate (the last real seq; for commands the one before it, already answered),
    future (FAR..2 FAR ahead)."""
    if kind in SEQS:
        seq = {"old_seq": max(0, real.seq - rng.randrange(2, 5000)),
               "duplicate_seq": real.seq if key == "sample" else real.seq - 1,
               "future_seq": real.seq + FAR + rng.randrange(FAR)}[kind]
        return forged(real, seq) if key == "sample" else wire.encode_command(seq, (0.0, 0.0, 0.0, 0.0))
    if key == "sample":
        return _bad_tick_message(rng, kind, forged(real, real.seq + 1), "lvdt_mm")
    return _bad_tick_message(rng, kind, wire.encode_command(real.seq + 1, (0.5, -0.5, 1.0, 0.0)), "servo_v")


def _bad_control_request(rng: random.Random, i: int) -> bytes:
    case = i % 8
    if case == 0:
        return rng.randbytes(rng.randrange(64))
    if case == 1:
        valid = wire.encode_control_request("set_faults", faults={"drop_sample_frac": 0.0})
        return valid[:rng.randrange(len(valid))]
    if case == 2:
        return msgpack.packb({"v": rng.choice([0, 2, "1", None]), "op": "get"}, use_bin_type=True)
    if case == 3:
        return msgpack.packb({"v": 1, "op": rng.choice(["GET", "reset", "", 7, None, ["get"]])}, use_bin_type=True)
    if case == 4:
        return msgpack.packb({"v": 1, "op": "get", rng.choice(["faults", "x"]): 1}, use_bin_type=True)
    if case == 5:
        faults = rng.choice([{"drop_sample_frac": rng.choice([1.5, -0.1, "0.5", None, NAN])}, {"nonexistent": 1},
                             {"lvdt_stuck": [True, False]}, {"lvdt_stuck": [1, 0, 0, 0]},
                             {"lvdt_offset_mm": [0.0, 0.0, 0.0, 50.0]}, {"supply_sag_bar": 1e6}, {}, [], "x",
                             {b"drop_sample_frac": 0.1}, {"drop_command_frac": 0.1, "lvdt_offset_mm": [1.0] * 5}])
        return msgpack.packb({"v": 1, "op": "set_faults", "faults": faults}, use_bin_type=True)
    if case == 6:
        speed = rng.choice([{"breakpoints": []}, {"breakpoints": [[1, 1e9]]}, {"breakpoints": [[2, 1000], [1, 1200]]},
                            {"breakpoints": "x"}, {}, {"breakpoints": [[1, "1000"]]}, {"breakpoints": [[1, NAN]]},
                            {"breakpoints": [[i, 1e9] for i in range(3000)]}, [[1, 1000]], None])
        return msgpack.packb({"v": 1, "op": "set_speed", "speed": speed}, use_bin_type=True)
    return msgpack.packb({"v": 1, "op": "set_faults", "faults": {"drop_sample_frac": 0.0}, "speed": {}},
                         use_bin_type=True)


def _publish_burst(session, keys, samples: RealSamples, rng: random.Random, sent: dict) -> None:
    pubs = {key: session.declare_publisher(getattr(keys, key), express=True,
                                           congestion_control=zenoh.CongestionControl.BLOCK)
            for key in ("sample", "command")}
    plan = [("sample", k) for k, n in SAMPLE_KINDS.items() for _ in range(n)]
    plan += [("command", k) for k, n in COMMAND_KINDS.items() for _ in range(n)]
    rng.shuffle(plan)
    for i in range(0, len(plan), 40):
        real = samples.latest()
        for key, kind in plan[i:i + 40]:
            pubs[key].put(_tick_payload(rng, key, kind, real))
            sent[key][kind] += 1
        time.sleep(0.002)
    for pub in pubs.values():
        pub.undeclare()


def _query_burst(session, keys, rng: random.Random, replies: dict) -> None:
    """Garbage on the plant control and the controller RPC queryables, 16 queries in flight at a time."""
    control = [_bad_control_request(rng, i) for i in range(N_CONTROL)]
    rpcs = rpc_fuzz_payloads(rng, N_RPC)
    for i in range(0, max(len(control), len(rpcs)), 16):
        pending = [("control", session.get(keys.plant_control, payload=p, timeout=10.0)) for p in control[i:i + 16]]
        pending += [("rpc", session.get(keys.controller_rpc, payload=p, timeout=10.0)) for p in rpcs[i:i + 16]]
        for what, handler in pending:
            got = [r.ok.payload.to_bytes() for r in handler if r.ok is not None]
            if what == "control":
                replies["control"].append([wire.decode_control_reply(p) for p in got])
            else:
                replies["rpc"].append([wire.decode_rpc_reply(p) for p in got])


@pytest.mark.timeout(60)
def test_fuzzed_inputs_are_counted_and_the_loop_keeps_tracking(start_controller, start_emulator, open_session, keys,
                                                               tmp_path):
    """4350 seeded bad payloads on the sample and command keys (SAMPLE_KINDS, COMMAND_KINDS) and 400
    bad queries on the plant control and controller RPC queryables, all at once from one session.

    Which counter counts what: controller malformed = payloads that are no sample (the five garbage
    kinds), stale = valid samples not newer than the last (old and duplicate seqs), ahead = valid
    samples more than MAX_GAP_TICKS ahead (future seqs); emulator commands_malformed = payloads that
    are no command, commands_late = seqs of samples already answered (old, the previous seq),
    commands_stale = seqs of no published sample (future); rpc_errors = refused RPCs. The plant
    status has no counter of refused control requests: each gets its own refusal reply instead."""
    session = open_session("tool")
    watcher, samples, controller, emulator = start_stack(start_controller, start_emulator, session, keys, tmp_path, 12)
    c0, p0 = counters(session, keys), plant_state(session, keys)
    cycle0 = watcher.last_cycle()

    rng = random.Random(20240607)
    sent = {"sample": dict.fromkeys(SAMPLE_KINDS, 0), "command": dict.fromkeys(COMMAND_KINDS, 0)}
    replies: dict = {"control": [], "rpc": []}
    t0 = time.monotonic()
    failures: list[BaseException] = []

    def run(fn, *args):
        try:
            fn(*args)
        except BaseException as exc:  # handed to the test thread
            failures.append(exc)

    threads = [threading.Thread(target=run, args=(_publish_burst, session, keys, samples, random.Random(rng.random()),
                                                  sent)),
               threading.Thread(target=run, args=(_query_burst, session, keys, random.Random(rng.random()), replies))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(40)
    burst_s = time.monotonic() - t0
    assert not any(t.is_alive() for t in threads)
    if failures:
        raise failures[0]
    assert_running(controller, emulator)
    cycle1 = watcher.last_cycle()
    errors = tracking_again(watcher, cycle1, within=3)
    c1, p1 = counters(session, keys), plant_state(session, keys)
    assert_running(controller, emulator)

    n_sample = {k: sent["sample"][k] for k in SAMPLE_KINDS}
    n_command = {k: sent["command"][k] for k in COMMAND_KINDS}
    print(f"\nfuzz counts tried: sample key {n_sample} ({sum(n_sample.values())}); command key {n_command}"
          f" ({sum(n_command.values())}); plant control {N_CONTROL}; controller rpc {N_RPC};"
          f" burst {burst_s:.1f} s over cycles {cycle0}..{cycle1}")
    d = {k: c1[k] - c0[k] for k in ("malformed", "stale", "ahead", "gaps", "restarts", "jumps", "rpc_requests",
                                    "rpc_errors", "samples")}
    dp = {k: p1[k] - p0[k] for k in ("commands_malformed", "commands_late", "commands_stale", "commands_received",
                                     "commands_applied", "deadline_misses", "watchdog_trips")}
    control = [r for batch in replies["control"] for r in batch]
    rpc_replies = [r for batch in replies["rpc"] for r in batch]
    rpc_codes = collections.Counter(r["error"]["code"] if r["error"] else "ok" for r in rpc_replies)
    print(f"controller counters: {d}\nemulator counters: {dp}\nreplies: control {len(control)}"
          f" (refused {sum(not r['ok'] for r in control)}), rpc {len(rpc_replies)} {dict(rpc_codes)}"
          f"\nworst error per cycle after the burst (mm): {errors}")

    # the controller: every garbage sample is malformed, every forged seq stale or ahead; none was a new source
    garbage_samples = sum(n_sample[k] for k in GARBAGE)
    assert d["malformed"] == garbage_samples, (d, garbage_samples)
    assert d["stale"] >= n_sample["old_seq"] + n_sample["duplicate_seq"], d
    assert d["ahead"] == n_sample["future_seq"], d
    assert d["restarts"] == d["jumps"] == 0, d
    # the emulator: garbage commands malformed, old and repeated seqs late, future ones stale
    assert dp["commands_malformed"] == sum(n_command[k] for k in GARBAGE), dp
    assert dp["commands_late"] >= n_command["old_seq"] + n_command["duplicate_seq"], dp
    assert dp["commands_stale"] >= n_command["future_seq"], dp
    assert not p1["watchdog_active"], dp  # (a stall of the shared box during the burst may have tripped it)
    # the queryables: one refusal per query (the plant status has no counter of refused control requests)
    assert len(replies["control"]) == N_CONTROL and all(len(b) == 1 for b in replies["control"])
    assert all(not r["ok"] and r["error"]["code"] in ("bad_request", "invalid") for r in control), \
        [r for r in control if r["ok"]]
    assert p1["fault_settings"] == p0["fault_settings"] and p1["speed"] == p0["speed"]
    assert len(rpc_replies) == N_RPC and {r["error"]["code"] for r in rpc_replies} == {"bad_request"}
    assert d["rpc_errors"] >= N_RPC and d["rpc_requests"] >= N_RPC, d
    # and the loop runs on
    state = call(session, keys, "get_state")["result"]
    assert state["state"] == "running" and abs(state["seq"] - samples.latest().seq) < 1000


# ------------------------------------------------------------------------------------ (c) atomic saves
# Saves version A and B of a memory bank alternately to one path, forever (or `count` times), as the
# controller does (data_dir.save_memory; strategy.json and the model files go through the same write_atomic).
WRITER = r"""
import itertools, sys
from ffva_service.data_dir import load_memory, save_memory
banks = [load_memory(sys.argv[1]), load_memory(sys.argv[2])]
first, count = int(sys.argv[4]), int(sys.argv[5])
for i in itertools.islice(itertools.count(first), count or None):
    save_memory(banks[i % 2], sys.argv[3])
    if i == first:
        print("saved", flush=True)
"""


@pytest.mark.timeout(60)
def test_saves_survive_sigkill(tmp_path):
    """A writer SIGKILLed 30 times at seeded random moments (every other one aimed at the time its
    temporary file exists): after each kill the file loads and is version A or B byte for byte; the
    only other file is the one <name>.tmp the writer documents, and when that holds enough of the
    version being written to tell which, the file is the other one (the previous save)."""
    import numpy as np

    from ffva_service.data_dir import load_memory, save_memory
    from ffva_service.memory import MemoryBank, MemoryKey

    rng, values = random.Random(4242), np.random.default_rng(4242)
    refs, versions = [], {}
    for name in ("A", "B"):
        bank = MemoryBank()
        for i in range(32):  # about 1.2 MB of JSON: a save takes tens of ms
            bank.put(MemoryKey.of(VALVE_NAMES[i % 4], i // 8, ("open", "close")[i % 2], 410, 4.0),
                     values.standard_normal(1800) * 1e-3)
        ref = tmp_path / f"{name}.json"
        save_memory(bank, ref)
        refs.append(str(ref))
        versions[ref.read_bytes()] = (name, bank.to_dict())
    assert len(versions) == 2
    data_dir = tmp_path / "data"
    target = data_dir / "memory.json"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH")) if p)}

    def writer(first: int, count: int = 0) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-c", WRITER, *refs, str(target), str(first), str(count)],
                                cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE)

    common = len(os.path.commonprefix(list(versions)))  # bytes the two versions share at the start
    seen, mid_write, told, t0 = {"A": 0, "B": 0}, 0, 0, time.monotonic()
    for kill in range(30):
        proc = writer(rng.randrange(2))
        try:
            assert proc.stdout.readline() == b"saved\n"
            if kill % 2:  # at a random moment
                time.sleep(rng.uniform(0.0, 0.15))
            else:  # writing and syncing take 1-3 ms of the ~40 ms save (serialising first): aim into them
                tmp, deadline = data_dir / "memory.json.tmp", time.monotonic() + 5
                while not tmp.exists() and time.monotonic() < deadline:
                    pass
                deadline = time.monotonic() + rng.uniform(0.0, 0.001)
                while time.monotonic() < deadline:
                    pass
            proc.send_signal(signal.SIGKILL)
            assert proc.wait(10) == -signal.SIGKILL
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            proc.stdout.close()
        left = sorted(p.name for p in data_dir.iterdir())
        assert set(left) <= {"memory.json", "memory.json.tmp"}, left
        mid_write += "memory.json.tmp" in left  # killed between creating the temporary file and the rename
        raw = target.read_bytes()
        assert raw in versions, f"kill {kill}: memory.json is neither version ({len(raw)} bytes)"
        name, expected = versions[raw]
        assert load_memory(target).to_dict() == expected
        if "memory.json.tmp" in left:  # killed mid-write: the file is the previous save, the other version
            partial = (data_dir / "memory.json.tmp").read_bytes()
            if len(partial) > common:  # far enough to tell which version it was writing
                writing = [n for raw_v, (n, _) in versions.items() if raw_v.startswith(partial)]
                assert len(writing) == 1 and writing[0] != name, (kill, len(partial), writing, name)
                told += 1
        seen[name] += 1
    kills_s = time.monotonic() - t0
    proc = writer(0, count=3)  # a clean run after the kills takes the temporary file away again
    assert proc.wait(30) == 0
    proc.stdout.close()
    assert sorted(p.name for p in data_dir.iterdir()) == ["memory.json"]
    assert versions[target.read_bytes()][0] == "A"  # saves 0, 1, 2: A, B, A
    print(f"\n30 SIGKILLs in {kills_s:.1f} s: {mid_write} landed mid-write (a memory.json.tmp left; {told} of"
          f" them far enough in to show the file was the previous save), the file was A {seen['A']} times and"
          f" B {seen['B']} times, always whole")
    assert mid_write >= 5 and told >= 3 and min(seen.values()) >= 3, (mid_write, told, seen)

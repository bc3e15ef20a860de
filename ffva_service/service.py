"""The zenoh shell around HeadController (`ffva controller`): samples in, commands out, telemetry,
status, liveliness, the RPC queryable and persistence. The control law stays in HeadController; the
sample-sequence policy is ffva_service.sample_sequence, the RPC ops ffva_service.controller_rpc, the
per-cycle telemetry ffva_service.telemetry.

Threads and hand-overs (one owner of the controller at a time: whoever holds `_Service.lock`):

- the tick thread, on the sample subscriber's ring channel (SAMPLE_CHANNEL samples): for each sample
  in turn decode, sequence check, controller.step, the command put, then (still under the lock,
  after the command is out) the row of telemetry; any RPC tasks waiting after the batch. A batch is
  the sample that woke the thread and those that came meanwhile: all are stepped in order, only the
  newest is answered (a real-time plant's ticks of the others were over; their own predictions are
  superseded by the newest's horizon), counted as `unanswered`. A lockstep plant waits for each
  command, so there every batch is one sample. Answering every sample from the subscriber callback,
  the controller spent 114 us median a sample at 10 kHz real time on the project's 2-core machine and
  fell behind for good; answering the newest (10 s runs) took the uncovered ticks from 0.25-0.55 % to
  0.01-0.06 %, the command round trip's p99 from 30-44 ms to 1.2-1.8 ms and the emulator from 5.9-6.2
  to 7.5-8.0 kHz. In lockstep the round trip stayed within noise of the callback's (medians 193
  against 187 us, three runs each).
- the service loop (the thread that called main): every LOOP_S it runs waiting RPC tasks when no
  tick has run for IDLE_S (so RPCs are answered within ~20 ms with no samples flowing), counts a
  stall when no sample came for STALL_S, publishes the status once a second and saves the memory
  bank and the strategy every save_period_s.
- the RPC worker: the queryable callback only queues the query; the worker hands its payload to
  ControllerRpc.serve, which checks it, prepares new ramp shapes off the tick path, hands the part
  that touches the controller to the owner as a task (run by the tick or the service loop), waits for
  it, and the worker replies.
- first memories (with a source, `ffva controller --twin`): at the start of each cycle the tick, after
  the command is out, has ffva_service.first_offers look at the scheduled changes: the source (the twin,
  in its own process) prefetches what a later change needs, and the change of the next cycle is
  offered its memories (about a millisecond of calibration). In lockstep, a due offer whose runs are
  still under way waits for them (up to offer_wait_s, outside the lock) before the next sample is
  stepped, so that lockstep gives simulate's figures; in real time it never waits, and is made late,
  once its runs are in.
- the telemetry publisher (CycleTelemetry): the tick fills preallocated rows; at the end of each cycle
  the rows and the summary go through a bounded queue to this thread, which encodes and publishes
  them; with no free buffer or a full queue the cycle's telemetry is dropped and counted, the tick
  never waits.

Sequence numbers (SampleSequence, MAX_GAP_TICKS and RESYNC_TICKS): the next seq is stepped, a gap of
up to MAX_GAP_TICKS is stepped with the elapsed time, anything else is dropped unless RESYNC_TICKS
successors in a row show a new source. A gap, a restart or a jump sets the controller's sample-gap
fault (no learning, no wind-up); one full engine cycle of samples after it clears it.

The law sees only the samples: their seqs and times, never the wall clock. A stall (no sample for
STALL_S of wall time) is counted and reported (state waiting_for_samples, and sample_gap among the
reported faults while it lasts), but it does not touch the law: a lockstep plant waits for its
command, so samples that go on with the next seq after a stall lost nothing, and whatever a plant did
meanwhile on its own shows in the samples (its command_timeout bit, a seq gap).

Start-up: the command publisher is declared first, and the sample subscriber only once the
publisher matches the plant's command subscriber; a lockstep emulator starts when it sees that
subscriber, so sample 0 is answered like every other, as in `ffva simulate`.
"""
from __future__ import annotations

import collections
import gc
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from ffva_service import process_tuning, wire
from ffva_service.controller import ControllerConfig, HeadController
from ffva_service.controller_rpc import TASK_TIMEOUT_S, ControllerRpc, OwnerTask
from ffva_service.data_dir import BuiltinModels, DataDir
from ffva_service.first_offers import FirstMemorySource, FirstOffers
from ffva_service.memory import MemoryBank
from ffva_service.rig import VALVE_NAMES
from ffva_service.sample_sequence import Arrival, SampleSequence
from ffva_service.strategy import Strategy, StrategyError, preset
from ffva_service.telemetry import CycleTelemetry
from ffva_service.timing_stats import timing_stats

log = logging.getLogger(__name__)

DEFAULT_STRATEGY = "hcci-recompression"
LOOP_S = 0.005  # service loop period
IDLE_S = 0.010  # RPC tasks wait this long for a tick before the service loop runs them itself
STALL_S = 0.020  # no sample for this long, after samples have flowed: a sample gap
RPC_QUEUE = 64
TICK_FAILURES_LOGGED_EVERY = 10_000  # a tick that keeps failing is logged the first time and then this seldom
SAMPLE_CHANNEL = 1 << 12  # samples waiting for the tick thread at most (0.4 s at 10 kHz); older ones are dropped
TIMING_RING = 1 << 16
SWITCH_INTERVAL_S = 0.0005  # the GIL hand-off interval while the service runs (Python's default is 5 ms)
STATES = ("running", "waiting_for_samples", "sample_gap")
# a lockstep plant waits for its command: a due first-memory offer whose twin runs are not in yet waits
# this long for them (its plant's controller timeout is 1 s by default), then goes late
LOCKSTEP_OFFER_WAIT_S = 0.5
LATE_OFFER_POLL_TICKS = 256  # a late offer is looked at every this many ticks
OFFER_COUNTERS = ("first_offers", "first_offers_late", "first_offers_refused", "first_offers_skipped",
                  "twin_runs", "twin_runs_failed")


# ---------------------------------------------------------------------------------------- set-up
def build_controller(data_dir: str | Path, *, fs_hz: float = 10_000.0, strategy: Strategy | None = None,
                     learning: bool = True, builtin_models: BuiltinModels | None = None,
                     reset_learned: bool = False) -> tuple[HeadController, dict]:
    """The controller of a data dir: models/<valve>.json (written from builtin_models if absent),
    memory.json if present (a learned start), and `strategy`, else strategy.json, else
    hcci-recompression. reset_learned: memory.json and integrators.json are set aside first (kept
    as *.reset-<time>), so it starts without learned state. Returns (controller, what was loaded).
    Raises ValueError (with the reason)."""
    files = DataDir(data_dir)
    files.models_dir.mkdir(parents=True, exist_ok=True)
    models, written = files.load_models(fs_hz, builtin=builtin_models)
    info = {"data_dir": str(files.root), "models_written": written, "memories": 0, "strategy_from": "option",
            "set_aside": [str(p) for p in files.set_aside_learned()] if reset_learned else []}
    memory, memory_error = files.load_memory()
    if memory_error is not None:
        info["memory_error"] = memory_error
    info["memories"] = len(memory)
    if strategy is None:
        strategy = files.load_strategy()
        info["strategy_from"] = str(files.strategy_path)
        if strategy is None:
            strategy = preset(DEFAULT_STRATEGY)
            info["strategy_from"] = "default"
    info["strategy"] = strategy.name
    q_cutoff_hz = files.q_cutoff_hz(fs_hz)  # identified models bring their q
    config = ControllerConfig.at_rate(fs_hz, learning=learning, **({} if q_cutoff_hz is None else {"q_cutoff_hz": q_cutoff_hz}))
    info["q_cutoff_hz"] = config.q_cutoff_hz
    try:
        controller = HeadController(models, strategy, config, memory=memory)
    except StrategyError as exc:
        raise ValueError(f"strategy {strategy.name or '(unnamed)'}: {exc}") from None
    implausible = controller.implausible_memories()
    info["memories_set_aside"] = {k.text(): round(r, 3) for k, r in implausible.items()}
    if implausible:  # learned on another plant, or ran away: kept aside, not played
        aside = MemoryBank()
        for key in implausible:
            aside.put(key, memory.get(key))
            memory.drop(key)
        info["memories_aside_path"] = str(files.set_aside_memories(aside, "implausible"))
        files.save_memory(memory)
        info["memories"] = len(memory)
        log.warning("%d memories these design models could not have learned set aside to %s: %s",
                    len(implausible), info["memories_aside_path"], info["memories_set_aside"])
    info["integrators"] = 0
    try:  # a bad file costs only the first cycles' accuracy: warned and ignored
        held = files.load_integrators()
        if held is not None:
            info["integrators"] = controller.restore_integrators(held)
    except (ValueError, OSError) as exc:  # JSONDecodeError is a ValueError
        log.warning("integrators file %s ignored: %s", files.integrators_path, exc)
        info["integrators_error"] = str(exc)
    return controller, info


# ---------------------------------------------------------------------------------------- the service
class _Service:
    def __init__(self, session: zenoh.Session, controller: HeadController, *, keys: wire.Keys, data_dir: Path,
                 fs_hz: float, stop_event: threading.Event, status_period_s: float, save_period_s: float,
                 on_status: Callable[[dict], None] | None, horizon: wire.CommandHorizon,
                 tick_priority: int | None = None, first_memories: FirstMemorySource | None = None,
                 offer_wait_s: float = LOCKSTEP_OFFER_WAIT_S) -> None:
        self.session = session
        self.controller = controller
        self.horizon = horizon
        self.tick_priority = tick_priority  # the tick's real-time priority when the plant runs in real time
        self.tick_priority_now: int | None = None  # the tick thread's as it is
        self.keys = keys
        self.rig = keys.rig
        self.files = DataDir(data_dir)
        self.fs_hz = float(fs_hz)
        self.dt = 1.0 / self.fs_hz
        self.stop_event = stop_event
        self.status_period_s = status_period_s
        self.save_period_s = save_period_s
        self.on_status = on_status
        self.lock = threading.Lock()
        self.tasks: collections.deque[OwnerTask] = collections.deque()
        self.counters = {"samples": 0, "malformed": 0, "stalls": 0, "unanswered": 0}
        self.stopping = False
        # tick-path state (owner only)
        self.sequence = SampleSequence()
        self.last_tick_wall: float | None = None
        self.last_time_s: float | None = None
        self.stall_counted: float | None = None  # last_tick_wall of the stall counted last (service loop)
        self.lat_us = np.zeros(TIMING_RING)
        self.compute_us = np.zeros(TIMING_RING)
        self.ticks = 0
        # status bookkeeping (service loop)
        self.status_ticks = 0
        self.status_wall = time.perf_counter()
        self.timing = {"tick_latency_us": timing_stats((), empty=None), "compute_us": timing_stats((), empty=None)}
        self.tick_rate_hz = 0.0
        self.saved_learned = self._learned_count(controller)
        self.saved_strategy = None
        self.saved_integrators = None
        self.rpc = ControllerRpc(controller, self)
        # first memories of the shapes a scheduled change brings (owner only; None: not offered)
        self.first_offers = None if first_memories is None else FirstOffers(first_memories)
        self.offers_cycle: int | None = None  # the cycle the offers were looked at the start of
        self.offer_wait_s = offer_wait_s
        self.rpc_inbox: queue.Queue = queue.Queue(maxsize=RPC_QUEUE)

        # zenoh: the command publisher first; the sample subscriber once it matches (see run)
        self.command_pub = session.declare_publisher(keys.command, express=True,
                                                     congestion_control=zenoh.CongestionControl.BLOCK)
        self.telemetry = CycleTelemetry(self.fs_hz, summary_pub=session.declare_publisher(keys.controller_summary),
                                        trace_pubs={v: session.declare_publisher(keys.controller_trace(v))
                                                    for v in VALVE_NAMES})
        self.status_pub = session.declare_publisher(keys.controller_status)
        self.sample_sub = None
        # a plant that says it runs in lockstep (the emulator's status, once a second) waits for every
        # command: no horizon is sent to it (its computation and bytes would only slow the loop), and
        # the tick runs at normal priority
        self.plant_lockstep = False
        self.plant_status_sub = session.declare_subscriber(keys.plant_status, self._on_plant_status)
        self.queryable = session.declare_queryable(keys.controller_rpc, self._on_query)
        self.token = session.liveliness().declare_token(keys.controller_alive)
        self.rpc_thread = threading.Thread(target=self._rpc_loop, name="ffva-rpc", daemon=True)
        self.rpc_thread.start()
        self.telemetry.start()

    @property
    def last_seq(self) -> int | None:
        return self.sequence.last_seq

    def _counters(self) -> dict:
        """The service's counters (samples, the sequence policy's, stalls, the RPC's, the telemetry's)."""
        seq, rpc, telemetry = self.sequence.counts, self.rpc.counts, self.telemetry.counts
        return {"samples": self.counters["samples"], "unanswered": self.counters["unanswered"],
                "malformed": self.counters["malformed"], "stale": seq["stale"],
                "ahead": seq["ahead"], "gaps": seq["gaps"], "stalls": self.counters["stalls"],
                "restarts": seq["restarts"], "jumps": seq["jumps"], "rpc_requests": rpc["rpc_requests"],
                "rpc_errors": rpc["rpc_errors"], "telemetry_dropped": telemetry["telemetry_dropped"],
                "summaries_published": telemetry["summaries_published"], **self._offer_counts()}

    def _offer_counts(self) -> dict:
        offers = self.first_offers
        counts = {} if offers is None else {**offers.counts, **getattr(offers.source, "counts", {})}
        return {k: counts.get(k, 0) for k in OFFER_COUNTERS}

    # ------------------------------------------------------------------ the tick (the tick thread)
    def _tick_loop(self, handler) -> None:
        """The tick thread, on the sample subscriber's channel until it closes: each batch is the sample
        that woke it and whatever came meanwhile (`_tick_batch`)."""
        answered = None  # the seq of the sample answered last
        failures = 0
        while True:
            try:
                zsample = handler.recv()
            except zenoh.ZError:
                return  # the subscriber was undeclared: its channel is closed
            t0 = time.perf_counter()
            # the tick's real-time priority, but not for a plant in lockstep: that loop runs as fast as
            # it can and, at real-time priority, would starve the RPC worker and the API
            wanted = None if self.plant_lockstep else self.tick_priority
            if wanted != self.tick_priority_now:
                if wanted is None:
                    process_tuning.normal_priority()
                else:
                    process_tuning.realtime_thread(wanted)
                self.tick_priority_now = wanted
            try:
                answered = self._tick_batch(zsample, handler, t0, answered)
                if self.first_offers is not None and self.first_offers.fresh and self.plant_lockstep:
                    self._wait_for_offers()
            except Exception:  # a put zenoh refused, or a defect: the next sample is ticked all the same
                if self.stopping:
                    return
                failures += 1
                if failures == 1 or failures % TICK_FAILURES_LOGGED_EVERY == 0:
                    log.exception("tick: failed (%d times so far); the next sample is ticked all the same", failures)

    def _tick_batch(self, zsample: zenoh.Sample, handler, t0: float, answered: int | None) -> int | None:
        """Step the controller on `zsample` and on every sample waiting behind it, in order; put the command
        of the last one stepped (with its horizon: long if a long one fell due since `answered`), then run
        any RPC tasks. The commands of the others are not sent: their ticks were over by the time they were
        stepped (counted as unanswered). A plant in lockstep waits for each command, so there every batch
        is one sample. Returns the seq answered last."""
        with self.lock:
            pending = None  # (sample, command): the last sample stepped whose command is not out
            while zsample is not None:
                newer = handler.try_recv()
                stepped = self._tick(zsample, t0, answer=newer is None, answered=answered)
                if stepped is not None:
                    if pending is not None:
                        self.counters["unanswered"] += 1
                    if newer is None:  # answered in _tick
                        pending, answered = None, stepped[0].seq
                    else:
                        pending = stepped
                zsample = newer
            if pending is not None:  # the samples after it were not stepped: it is the newest, answered now
                sample, command = pending
                self._put_command(sample.seq, command, answered)
                answered = sample.seq
            if self.tasks:
                self._run_tasks()
                if self.first_offers is not None:  # a change scheduled for the next cycle is due now
                    self._look_at_offers(self.controller.cycle)
        return answered

    def _put_command(self, seq: int, command, answered: int | None) -> float:
        """Put the command answering sample `seq`, with the horizon predicted from the controller's state
        now (the one its step left): long if a long horizon fell due since `answered`. Returns the time the
        prediction was done."""
        n = 0 if self.plant_lockstep else self.horizon.ticks_for(seq, answered)
        predicted = self.controller.predict(n) if n else None
        predicted_at = time.perf_counter()
        self.command_pub.put(wire.encode_command(seq, command, predicted))
        return predicted_at

    def _tick(self, zsample: zenoh.Sample, t0: float, *, answer: bool, answered: int | None):
        """One sample (under the lock): decode, the sequence policy, controller.step, with answer the
        command put (_put_command), then the telemetry's row. (sample, command) if it was stepped, else
        None."""
        try:
            sample = wire.decode_sample(zsample.payload.to_bytes())
        except wire.WireError:
            self.counters["malformed"] += 1
            return None
        if self.stopping:
            return None
        controller, sequence = self.controller, self.sequence
        arrival = sequence.arrive(sample.seq)
        if arrival is not Arrival.NEXT:
            if not arrival.stepped:
                return None
            if sequence.gap_raised:
                controller.set_sample_gap(True)
        c0 = time.perf_counter()
        command, status = controller.step(sample, sequence.ticks * self.dt)
        c1 = self._put_command(sample.seq, command, answered) if answer else time.perf_counter()
        t1 = time.perf_counter()
        k = self.ticks & (TIMING_RING - 1)
        self.lat_us[k] = (t1 - t0) * 1e6  # from the wake-up of the batch it came in
        self.compute_us[k] = (c1 - c0) * 1e6
        self.ticks += 1
        self.counters["samples"] += 1
        self.last_tick_wall = t1
        self.last_time_s = sample.time_s
        if sequence.after_step(status.cycle):
            controller.set_sample_gap(False)
        if status.cycle_summary is not None:  # the transients with a step in that cycle (markers for recorders)
            status.cycle_summary["transients"] = self.rpc.planner.in_cycle(status.cycle_summary["cycle"])
        self.telemetry.tick(sample, status, command, controller.rpm_estimate)
        offers = self.first_offers
        if offers is not None:
            if status.cycle != self.offers_cycle:
                self.offers_cycle = status.cycle
                self._look_at_offers(status.cycle)
            elif offers.late and not (offers.fresh and self.plant_lockstep) and self.ticks % LATE_OFFER_POLL_TICKS == 0:
                made = len(offers.records)
                offers.poll(controller, status.cycle)
                self._log_offers(made)
        return sample, command

    def _wait_for_offers(self) -> None:
        """Lockstep: the plant waits for the next command, and the controller for the twin runs a due offer
        needs (up to offer_wait_s, with the lock let go: RPCs and the status go on), before it steps the
        next sample; so the offer is the one `ffva simulate --twin` makes."""
        offers = self.first_offers
        ready = offers.wait_late(self.offer_wait_s)
        with self.lock:
            made = len(offers.records)
            offers.poll(self.controller, self.controller.cycle, waited=True)
        self._log_offers(made)
        if not ready:
            log.warning("controller: the twin was not ready within %g s: a first-memory offer will be late",
                        self.offer_wait_s)

    def _look_at_offers(self, cycle: int) -> None:
        """The first-memory offers due at the start of `cycle` made, the later ones prefetched (after the
        command is out; never waits: see _wait_for_offers)."""
        offers = self.first_offers
        made, late = len(offers.records), len(offers.late)
        offers.at_cycle_start(self.controller, cycle)
        self._log_offers(made)
        if len(offers.late) > late and not self.plant_lockstep:
            log.warning("controller: cycle %d: the twin is not ready for the change of cycle %d: its offer will"
                        " be late", cycle, offers.late[-1][0])

    def _log_offers(self, made: int) -> None:
        for record in self.first_offers.records[made:]:
            log.info("controller: cycle %d: first memories for the change of cycle %d%s: %s", record["cycle"],
                     record["change_cycle"], " (late)" if record["late"] else "", record["refused"]
                     or f"{len(record['memories'])} memories, {len(record['lift_integrators_mm'])} dwell levels")

    def _on_plant_status(self, zsample: zenoh.Sample) -> None:
        try:
            self.plant_lockstep = wire.decode_plant_status(zsample.payload.to_bytes())["mode"] == "lockstep"
        except wire.WireError:
            pass

    def _run_tasks(self) -> None:
        while self.tasks:
            self.tasks.popleft().run(self.controller)

    # ------------------------------------------------------------------ RPC
    def _on_query(self, query: zenoh.Query) -> None:
        """Queryable callback: hand over, never work here."""
        try:
            self.rpc_inbox.put_nowait((time.monotonic(), query))
        except queue.Full:
            self._reply(query, wire.encode_rpc_reply(code="unavailable", message="controller busy: too many requests"))

    def _reply(self, query: zenoh.Query, payload: bytes) -> None:
        if (exc := wire.reply_and_drop(query, self.keys.controller_rpc, payload)) is not None:
            log.warning("rpc: reply failed: %s", exc)

    def _rpc_loop(self) -> None:
        while True:
            item = self.rpc_inbox.get()
            if item is None:
                return
            arrived, query = item
            payload = query.payload
            self._reply(query, self.rpc.serve(b"" if payload is None else payload.to_bytes(), arrived))

    # what the RPC ops need of the service (controller_rpc.RpcHost)
    def submit(self, task: OwnerTask) -> None:
        self.tasks.append(task)

    def loop_state(self, snap: dict) -> dict:
        snap["state"] = self._state()
        snap["faults"] = self._reported_faults(snap["faults"], snap["state"])
        snap["counters"] = {**snap["counters"], **self._counters()}
        snap["seq"] = self.last_seq
        snap["time_s"] = self.last_time_s
        return snap

    def loop_timing(self) -> dict:
        return {"timing": self.timing, "tick_rate_hz": self.tick_rate_hz}

    def read_models(self) -> tuple[Path, dict, float | None]:
        models, _ = self.files.load_models(self.fs_hz)
        return self.files.models_dir, models, self.files.q_cutoff_hz(self.fs_hz)

    # ------------------------------------------------------------------ the service loop
    def _state(self) -> str:
        if self.last_tick_wall is None or time.perf_counter() - self.last_tick_wall > STALL_S:
            return "waiting_for_samples"
        return "sample_gap" if self.sequence.gap_active else "running"

    def _reported_faults(self, faults: list[str], state: str) -> list[str]:
        """The controller's faults as reported: with sample_gap while samples that flowed have stopped
        (a report only: the law keeps its state until the samples show a gap)."""
        if state == "waiting_for_samples" and self.last_tick_wall is not None and "sample_gap" not in faults:
            return [*faults, "sample_gap"]
        return faults

    def run(self) -> None:
        next_status = time.perf_counter() + self.status_period_s
        next_save = time.perf_counter() + self.save_period_s
        while not self.stop_event.wait(LOOP_S):
            now = time.perf_counter()
            if self.sample_sub is None and self.command_pub.matching_status.matching:
                self.sample_sub = self.session.declare_subscriber(self.keys.sample,
                                                                  zenoh.handlers.RingChannel(SAMPLE_CHANNEL))
                self.tick_thread = threading.Thread(target=self._tick_loop, args=(self.sample_sub.handler,),
                                                    name="ffva-tick", daemon=True)
                self.tick_thread.start()
                log.info("controller: the plant's command subscriber matched; subscribed to %s", self.keys.sample)
            last = self.last_tick_wall
            idle = last is None or now - last > IDLE_S
            if self.tasks and idle:
                with self.lock:
                    self._run_tasks()
            if last is not None and now - last > STALL_S and last != self.stall_counted:
                with self.lock:
                    if self.last_tick_wall == last:  # still nothing since: one stall, counted once
                        self.counters["stalls"] += 1
                        self.stall_counted = last
            if now >= next_status:
                next_status = now + self.status_period_s
                self._publish_status(self.status())
            if now >= next_save:
                next_save = now + self.save_period_s
                self.save()

    def status(self, *, running: bool = True) -> dict:
        with self.lock:
            snap = self.controller.snapshot()
            ticks = self.ticks
            n = min(ticks - self.status_ticks, TIMING_RING)
            idx = np.arange(ticks - n, ticks) & (TIMING_RING - 1)
            lat, comp = self.lat_us[idx], self.compute_us[idx]
            state = self._state() if running else "stopped"
            counters = {**snap["counters"], **self._counters()}
        now = time.perf_counter()
        elapsed = now - self.status_wall
        self.tick_rate_hz = (ticks - self.status_ticks) / elapsed if elapsed > 0 else 0.0
        self.status_ticks, self.status_wall = ticks, now
        self.timing = {"tick_latency_us": timing_stats(lat, empty=None, digits=2),
                       "compute_us": timing_stats(comp, empty=None, digits=2)}
        return {"rig": self.keys.rig, "state": state, "running": running, "fs_hz": self.fs_hz,
                "cycle": snap["cycle"], "rpm": snap["rpm"], "seq": self.last_seq, "time_s": self.last_time_s,
                "strategy": snap["strategy"]["name"],
                "pending": [{"cycle": p["cycle"], "strategy": p["strategy"]["name"]} for p in snap["pending"]],
                "faults": self._reported_faults(snap["faults"], state) if running else snap["faults"],
                "learning_frozen": snap["learning_frozen"], "timing": self.timing,
                "tick_rate_hz": round(self.tick_rate_hz, 1), "counters": counters, "memories": snap["memories"],
                "memory_digest": snap["memory_digest"]}

    def _publish_status(self, status: dict) -> None:
        try:
            self.status_pub.put(wire.encode_controller_message(status))
        except zenoh.ZError as exc:
            log.warning("status: publish failed: %s", exc)
        if self.on_status is not None:
            self.on_status(status)

    @staticmethod
    def _learned_count(controller: HeadController) -> tuple[int, int]:
        """Moves whenever the memory bank changed: a segment learned or a reset applied."""
        return controller.counters["segments_learned"], controller.counters["learned_resets"]

    def save(self, *, force: bool = False) -> None:
        """memory.json (when something was learned since the last save), integrators.json (when they
        moved) and strategy.json (when the strategy in force changed), each atomically; the copies are
        taken under the lock, written outside."""
        with self.lock:
            held = self.controller.integrators()
            learned = self._learned_count(self.controller)
            bank = None
            if force or learned != self.saved_learned:
                bank = MemoryBank()
                for key in self.controller.memory.keys():
                    bank.put(key, self.controller.memory.get(key))
            strategy = self.controller.strategy.to_dict()
        try:
            if bank is not None:
                self.files.save_memory(bank)
                self.saved_learned = learned
            if strategy != self.saved_strategy:
                self.files.save_strategy(strategy)
                self.saved_strategy = strategy
            if held != self.saved_integrators:
                self.files.save_integrators(held)
                self.saved_integrators = held
        except OSError as exc:
            log.error("controller: cannot save to %s: %s", self.files.root, exc)

    def close(self) -> dict:
        """Stop ticking, answer what is queued, publish the last telemetry, save, publish the final status."""
        with self.lock:
            self.stopping = True
        if self.sample_sub is not None:
            self.sample_sub.undeclare()
            self.tick_thread.join()
        self.plant_status_sub.undeclare()
        self.queryable.undeclare()
        self.rpc_inbox.put(None)
        deadline = time.perf_counter() + TASK_TIMEOUT_S + 1.0
        while self.rpc_thread.is_alive() and time.perf_counter() < deadline:
            with self.lock:
                self._run_tasks()
            self.rpc_thread.join(LOOP_S)
        with self.lock:
            self.telemetry.end_cycle(None)
        self.telemetry.stop(5.0)
        self.save(force=True)
        final = self.status(running=False)
        self._publish_status(final)
        self.token.undeclare()
        return final


def main(conf: zenoh.Config, controller: HeadController, *, keys: wire.Keys, data_dir: str | Path, fs_hz: float,
         stop_event: threading.Event | None = None, status_period_s: float = 1.0, save_period_s: float = 5.0,
         on_status: Callable[[dict], None] | None = None, horizon: wire.CommandHorizon = wire.CommandHorizon(),
         realtime_priority: int | None = None, first_memories: FirstMemorySource | None = None,
         offer_wait_s: float = LOCKSTEP_OFFER_WAIT_S) -> dict:
    """Run the controller service on a zenoh session until stop_event is set; returns the final status.

    data_dir receives memory.json and strategy.json (every save_period_s and at the end); on_status,
    if given, is called with every status published (on the calling thread). Every command carries the
    commands predicted for the ticks after it as `horizon` says, unless the plant's status says it runs
    in lockstep. realtime_priority: SCHED_FIFO priority for the tick and zenoh's threads, where the OS
    allows it (ffva_service.process_tuning); None: normal scheduling. first_memories: the source of the
    first memories offered for the shapes a scheduled change brings (ffva_service.first_offers; the
    twin of ffva_service.tools.twin; the caller closes it); None: none offered. offer_wait_s: how
    long, with a lockstep plant, a due offer waits for the source (LOCKSTEP_OFFER_WAIT_S: give the plant
    a longer controller timeout to wait longer).
    """
    if abs(controller.config.fs_hz - fs_hz) > 1e-9 * fs_hz:
        raise ValueError(f"fs_hz {fs_hz:g} differs from the controller's {controller.config.fs_hz:g} Hz")
    if not status_period_s > 0.0 or not save_period_s > 0.0:
        raise ValueError("status_period_s and save_period_s must be positive")
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    stop_event = stop_event if stop_event is not None else threading.Event()
    switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # a busy RPC or telemetry thread yields the GIL to the tick sooner
    # SCHED_FIFO (where allowed) for zenoh's threads, the tick's, which the session starts; what exists
    # now (models, buffers, kernels) frozen out of the garbage collector's scans
    tuning = process_tuning.tune_for_tick(realtime_priority)
    if tuning.note:
        log.warning("controller: %s", tuning.note)
    try:
        with wire.open_session(conf) as session:
            process_tuning.normal_priority()  # the service loop, and the RPC and telemetry threads it starts
            service = _Service(session, controller, keys=keys, data_dir=data_dir, fs_hz=fs_hz, stop_event=stop_event,
                               status_period_s=status_period_s, save_period_s=save_period_s, on_status=on_status,
                               horizon=horizon, tick_priority=tuning.priority, first_memories=first_memories,
                               offer_wait_s=offer_wait_s)
            log.info("controller: %g Hz on %s (%s)", fs_hz, keys.sample, tuning.describe())
            try:
                service.run()
            finally:
                final = service.close()
            return {**final, "tuning": tuning.describe()}
    finally:
        gc.unfreeze()
        sys.setswitchinterval(switch_interval)

"""The zenoh shell around HeadController (`ffva controller`): samples in, commands out, telemetry,
status, liveliness, the RPC queryable and persistence. The control law stays in HeadController.

Threads and hand-overs (one owner of the controller at a time: whoever holds `_Service.lock`):

- the tick path, zenoh's sample-subscriber callback: decode, sequence check, controller.step, put
  the command answering that seq, then (still under the lock, after the command is out) the row of
  telemetry and any RPC tasks waiting. Ticking in the callback measured about 25 us faster per tick
  than handing each sample to a tick thread (thread wake-up and GIL hand-off), so it ticks there.
- the service loop (the thread that called main): every LOOP_S it runs waiting RPC tasks when no
  tick has run for IDLE_S (so RPCs are answered within ~20 ms with no samples flowing), counts a
  stall when no sample came for STALL_S, publishes the status once a second and saves the memory
  bank and the strategy every save_period_s.
- the RPC worker: the queryable callback only queues the query; the worker decodes and checks it,
  prepares new ramp shapes off the tick path, hands the part that touches the controller to the
  owner as a task, waits for it and replies.
- the telemetry publisher: the tick fills preallocated rows; at the end of each cycle the rows and
  the summary go through a bounded queue to this thread, which encodes and publishes them; with no
  free buffer or a full queue the cycle's telemetry is dropped and counted, the tick never waits.

Sequence numbers: the next seq is stepped; a forward jump of up to MAX_GAP_TICKS is a gap (stepped
with the elapsed time). Any other seq is not trusted on its own and the sample is dropped: not newer
than the last (a duplicate, an old or replayed sample) counts as stale, more than MAX_GAP_TICKS ahead
counts as ahead. So one stray or forged sample can neither move the last seq nor lock the real
source out. RESYNC_TICKS such samples in a row, each the successor of the one before, are a new
source: the sample source restarted (seq back, counted in restarts) or jumped (seq far ahead, counted
in jumps); the last of them is stepped (the kernel resyncs on a crank jump) and followed from then
on. Any sample stepped in between ends such a run; the first RESYNC_TICKS - 1 samples of a new
source are dropped (counted stale or ahead). A gap, a restart or a jump sets the controller's
sample-gap fault (no learning, no wind-up); one full engine cycle of samples after it clears it.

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
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import zenoh

from ffva_service import wire
from ffva_service.controller import ControllerConfig, HeadController
from ffva_service.data_dir import BuiltinModels, DataDir
from ffva_service.memory import MemoryBank
from ffva_service.strategy import Strategy, StrategyError, preset, validate
from ffva_service.timing_stats import timing_stats
from ffva_service.transients import (PlanError, TransientPlanner, TransientRequest, future_cycle, strategy_from_spec,
                                     violation_dict)

log = logging.getLogger(__name__)

DEFAULT_STRATEGY = "hcci-recompression"
LOOP_S = 0.005  # service loop period
IDLE_S = 0.010  # RPC tasks wait this long for a tick before the service loop runs them itself
STALL_S = 0.020  # no sample for this long, after samples have flowed: a sample gap
TASK_TIMEOUT_S = 2.0  # an RPC whose task the owner has not started by then is answered "unavailable"
MAX_GAP_TICKS = 50  # forward jumps up to this many ticks are stepped with the elapsed time
RESYNC_TICKS = 3  # out-of-order samples in a row, each the successor of the one before: a new sample source
RPC_QUEUE = 64
TELEMETRY_BUFFERS = 4
TRACE_MAX_CYCLE_S = 0.5  # rows per buffer: a cycle at 240 rpm; longer cycles' traces are cut there
TIMING_RING = 1 << 16
HISTORY_MAX = 64  # cycle summaries per history reply (about 0.72 kB each: 46 kB, trimmed to MAX_MESSAGE_BYTES)
PENDING_MAX = 16  # pending strategies shown in get_state
SWITCH_INTERVAL_S = 0.0005  # the GIL hand-off interval while the service runs (Python's default is 5 ms)
N_ROW = 18  # trace row: time, crank, desired x4, measured x4, command x4, mode x4
STATES = ("running", "waiting_for_samples", "sample_gap")


# ---------------------------------------------------------------------------------------- set-up
def build_controller(data_dir: str | Path, *, fs_hz: float = 10_000.0, strategy: Strategy | None = None,
                     learning: bool = True, builtin_models: BuiltinModels | None = None
                     ) -> tuple[HeadController, dict]:
    """The controller of a data dir: models/<valve>.json (written from builtin_models if absent),
    memory.json if present (a learned start), and `strategy`, else strategy.json, else
    hcci-recompression. Returns (controller, what was loaded). Raises ValueError (with the reason)."""
    files = DataDir(data_dir)
    files.models_dir.mkdir(parents=True, exist_ok=True)
    models, written = files.load_models(fs_hz, builtin=builtin_models)
    info = {"data_dir": str(files.root), "models_written": written, "memories": 0, "strategy_from": "option"}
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
    info["integrators"] = 0
    try:  # a bad file costs only the first cycles' accuracy: warned and ignored
        held = files.load_integrators()
        if held is not None:
            info["integrators"] = controller.restore_integrators(held)
    except (ValueError, OSError) as exc:  # JSONDecodeError is a ValueError
        log.warning("integrators file %s ignored: %s", files.integrators_path, exc)
        info["integrators_error"] = str(exc)
    return controller, info


# ---------------------------------------------------------------------------------------- helpers
def _fit_message(result: dict, key: str, *, keep: int) -> dict:
    """result with the oldest entries of its list result[key] dropped, a quarter at a time but never
    below `keep`, until its RPC reply fits wire.MAX_MESSAGE_BYTES (with room for the envelope); marked
    "truncated" when any went."""
    while len(result[key]) > keep and len(wire.encode_rpc_reply(result)) > wire.MAX_MESSAGE_BYTES - 512:
        result[key] = result[key][len(result[key]) // 4 + 1:]
        result["truncated"] = True
    return result


class _Task:
    """A piece of work for the controller's owner, with its result."""

    def __init__(self, fn: Callable[[HeadController], dict]):
        self.fn = fn
        self.done = threading.Event()
        self.result = None
        self.error: BaseException | None = None
        self._lock = threading.Lock()
        self._state = "queued"  # queued -> running -> done, or queued -> cancelled

    def run(self, controller: HeadController) -> None:
        with self._lock:
            if self._state != "queued":
                return
            self._state = "running"
        try:
            self.result = self.fn(controller)
        except BaseException as exc:  # handed back to the RPC worker
            self.error = exc
        self.done.set()

    def wait(self, timeout_s: float) -> bool:
        """True once run; False if it never started in time (then it never will)."""
        if self.done.wait(timeout_s):
            return True
        with self._lock:
            if self._state == "queued":
                self._state = "cancelled"
                return False
        self.done.wait()
        return True


def _prewarm(controller: HeadController, strategy: Strategy) -> None:
    """The update matrices and warm starts of a strategy's ramp shapes, built on the caller's thread
    (the RPC worker) rather than on the tick path: new shapes cost 20-50 ms. It is the same work
    schedule_strategy does (HeadController._precompute); it only fills idempotent caches, so it is
    safe beside the owner, and schedule_strategy then finds them built."""
    controller._precompute(strategy)


# ---------------------------------------------------------------------------------------- the service
class _Service:
    def __init__(self, session: zenoh.Session, controller: HeadController, *, keys: wire.Keys, data_dir: Path,
                 fs_hz: float, stop_event: threading.Event, status_period_s: float, save_period_s: float,
                 on_status: Callable[[dict], None] | None) -> None:
        self.session = session
        self.controller = controller
        self.keys = keys
        self.files = DataDir(data_dir)
        self.fs_hz = float(fs_hz)
        self.dt = 1.0 / self.fs_hz
        self.stop_event = stop_event
        self.status_period_s = status_period_s
        self.save_period_s = save_period_s
        self.on_status = on_status
        self.planner = TransientPlanner(controller.config.limits)
        self.lock = threading.Lock()
        self.tasks: collections.deque[_Task] = collections.deque()
        self.counters = {"samples": 0, "malformed": 0, "stale": 0, "ahead": 0, "gaps": 0, "stalls": 0,
                         "restarts": 0, "jumps": 0, "rpc_requests": 0, "rpc_errors": 0, "telemetry_dropped": 0,
                         "summaries_published": 0}
        self.stopping = False
        # tick-path state (owner only)
        self.last_seq: int | None = None
        self.last_tick_wall: float | None = None
        self.last_time_s: float | None = None
        self.gap_active = False
        self.gap_resume_cycle: int | None = None
        self.stall_counted: float | None = None  # last_tick_wall of the stall counted last (service loop)
        self.run_seq: int | None = None  # the last dropped out-of-order seq, while they come in succession
        self.run_length = 0  # how many in a row (see RESYNC_TICKS)
        self.lat_us = np.zeros(TIMING_RING)
        self.compute_us = np.zeros(TIMING_RING)
        self.ticks = 0
        # telemetry: buffers of rows; one filling, the others free or queued
        rows = int(self.fs_hz * TRACE_MAX_CYCLE_S)
        self.free_buffers = collections.deque(np.zeros((rows, N_ROW)) for _ in range(TELEMETRY_BUFFERS - 1))
        self.buffer = np.zeros((rows, N_ROW))
        self.buffer_cycle = 0
        self.buffer_n = 0
        self.telemetry: queue.Queue = queue.Queue(maxsize=TELEMETRY_BUFFERS * 2)
        # status bookkeeping (service loop)
        self.status_ticks = 0
        self.status_wall = time.perf_counter()
        self.timing = {"tick_latency_us": timing_stats((), empty=None), "compute_us": timing_stats((), empty=None)}
        self.tick_rate_hz = 0.0
        self.saved_learned = controller.counters["segments_learned"]
        self.saved_strategy = None
        self.saved_integrators = None
        self.rpc_inbox: queue.Queue = queue.Queue(maxsize=RPC_QUEUE)
        self.rpc_deadline = time.monotonic()  # of the request being served (the RPC worker only)

        # zenoh: the command publisher first; the sample subscriber once it matches (see run)
        self.command_pub = session.declare_publisher(keys.command, express=True,
                                                     congestion_control=zenoh.CongestionControl.BLOCK)
        self.summary_pub = session.declare_publisher(keys.controller_summary)
        self.trace_pubs = {v: session.declare_publisher(keys.controller_trace(v)) for v in wire.VALVE_NAMES}
        self.status_pub = session.declare_publisher(keys.controller_status)
        self.sample_sub = None
        self.queryable = session.declare_queryable(keys.controller_rpc, self._on_query)
        self.token = session.liveliness().declare_token(keys.controller_alive)
        self.rpc_thread = threading.Thread(target=self._rpc_loop, name="ffva-rpc", daemon=True)
        self.telemetry_thread = threading.Thread(target=self._telemetry_loop, name="ffva-telemetry", daemon=True)
        self.rpc_thread.start()
        self.telemetry_thread.start()

    # ------------------------------------------------------------------ the tick (zenoh's callback thread)
    def _on_sample(self, zsample: zenoh.Sample) -> None:
        t0 = time.perf_counter()
        try:
            sample = wire.decode_sample(zsample.payload.to_bytes())
        except wire.WireError:
            self.counters["malformed"] += 1
            return
        with self.lock:
            if self.stopping:
                return
            seq, last = sample.seq, self.last_seq
            dt = self.dt
            if last is not None and seq - last != 1:
                ahead = seq - last
                if 1 < ahead <= MAX_GAP_TICKS:
                    self.counters["gaps"] += 1
                    self._gap()
                    dt = ahead * self.dt
                else:  # not newer, or too far ahead: only a run of successors is a new source
                    run_seq = self.run_seq
                    self.run_length = self.run_length + 1 if run_seq is not None and seq == run_seq + 1 else 1
                    self.run_seq = seq
                    if self.run_length < RESYNC_TICKS:
                        self.counters["stale" if ahead <= 0 else "ahead"] += 1
                        return
                    self.counters["restarts" if ahead <= 0 else "jumps"] += 1  # the source restarted or jumped
                    self._gap()
            self.run_seq = None
            controller = self.controller
            c0 = time.perf_counter()
            command, status = controller.step(sample, dt)
            c1 = time.perf_counter()
            self.command_pub.put(wire.encode_command(seq, command))
            t1 = time.perf_counter()
            k = self.ticks & (TIMING_RING - 1)
            self.lat_us[k] = (t1 - t0) * 1e6
            self.compute_us[k] = (c1 - c0) * 1e6
            self.ticks += 1
            self.counters["samples"] += 1
            self.last_seq = seq
            self.last_tick_wall = t1
            self.last_time_s = sample.time_s
            cycle = status.cycle
            if self.gap_active:
                if self.gap_resume_cycle is None:
                    self.gap_resume_cycle = cycle
                elif cycle >= self.gap_resume_cycle + 2:  # a whole cycle ran without a gap
                    controller.set_sample_gap(False)
                    self.gap_active = False
            if cycle != self.buffer_cycle:
                self._end_cycle(status.cycle_summary)
                self.buffer_cycle = cycle
            n = self.buffer_n
            if n < self.buffer.shape[0]:
                row = self.buffer[n]
                row[0] = sample.time_s
                row[1] = sample.crank_deg
                row[2:6] = status.desired_mm
                row[6:10] = sample.lvdt_mm
                row[10:14] = command
                row[14:18] = status.modes
                self.buffer_n = n + 1
            if self.tasks:
                self._run_tasks()

    def _gap(self) -> None:
        if not self.gap_active:
            self.controller.set_sample_gap(True)
            self.gap_active = True
        self.gap_resume_cycle = None

    def _end_cycle(self, summary: dict | None) -> None:
        """Hand the finished cycle's rows and summary to the telemetry thread (owner, never blocks)."""
        buffer, n, cycle = self.buffer, self.buffer_n, self.buffer_cycle
        self.buffer_n = 0
        if summary is not None and summary["cycle"] != cycle:
            buffer = None  # not the rows of that cycle (cannot happen while cycles only advance)
        if cycle < 1 or n == 0:
            buffer = None
        if buffer is not None:
            if self.free_buffers:
                self.buffer = self.free_buffers.popleft()
            else:
                buffer = None
                self.counters["telemetry_dropped"] += 1
        if summary is None and buffer is None:
            return
        try:
            self.telemetry.put_nowait((summary, cycle, buffer, n))
        except queue.Full:
            self.counters["telemetry_dropped"] += 1
            if buffer is not None:
                self.free_buffers.append(buffer)

    def _run_tasks(self) -> None:
        while self.tasks:
            self.tasks.popleft().run(self.controller)

    # ------------------------------------------------------------------ telemetry thread
    def _telemetry_loop(self) -> None:
        while True:
            item = self.telemetry.get()
            if item is None:
                return
            summary, cycle, buffer, n = item
            try:
                if summary is not None:
                    self.summary_pub.put(wire.encode_controller_message(summary))
                    self.counters["summaries_published"] += 1
                if buffer is not None:
                    for v, valve in enumerate(wire.VALVE_NAMES):
                        for offset in range(0, n, wire.TRACE_MAX_TICKS):
                            rows = buffer[offset:min(n, offset + wire.TRACE_MAX_TICKS)]
                            arrays = {"time_s": rows[:, 0], "crank_deg": rows[:, 1], "desired_mm": rows[:, 2 + v],
                                      "measured_mm": rows[:, 6 + v], "command_v": rows[:, 10 + v],
                                      "mode": rows[:, 14 + v]}
                            self.trace_pubs[valve].put(wire.encode_trace(cycle, valve, arrays, ticks=n, offset=offset))
            except zenoh.ZError as exc:
                log.warning("telemetry: publish failed: %s", exc)
            finally:
                if buffer is not None:
                    self.free_buffers.append(buffer)

    # ------------------------------------------------------------------ RPC
    def _on_query(self, query: zenoh.Query) -> None:
        """Queryable callback: hand over, never work here."""
        try:
            self.rpc_inbox.put_nowait((time.monotonic(), query))
        except queue.Full:
            self._reply(query, wire.encode_rpc_reply(code="unavailable", message="controller busy: too many requests"))

    def _reply(self, query: zenoh.Query, payload: bytes) -> None:
        try:
            query.reply(self.keys.controller_rpc, payload)
        except zenoh.ZError as exc:
            log.warning("rpc: reply failed: %s", exc)
        finally:
            query.drop()

    def _rpc_loop(self) -> None:
        while True:
            item = self.rpc_inbox.get()
            if item is None:
                return
            arrived, query = item
            # One deadline per request, from its arrival: whatever has not reached the owner by then is
            # answered "unavailable" and never applied (the client gives up at about that time).
            self.rpc_deadline = arrived + TASK_TIMEOUT_S
            if time.monotonic() > self.rpc_deadline:
                self.counters["rpc_errors"] += 1
                self._reply(query, wire.encode_rpc_reply(code="unavailable", message="controller busy: the request"
                                                         " waited too long in the queue"))
                continue
            self._reply(query, self._serve(query))

    def _serve(self, query: zenoh.Query) -> bytes:
        self.counters["rpc_requests"] += 1
        try:
            if self.stopping:
                raise PlanError("unavailable", "controller stopping")
            payload = query.payload
            op, args = wire.decode_rpc_request(b"" if payload is None else payload.to_bytes())
            return wire.encode_rpc_reply(getattr(self, f"_op_{op}")(args))
        except wire.WireError as exc:
            code, message, violations = "bad_request", str(exc), []
        except PlanError as exc:
            code, message, violations = exc.code, exc.message, [violation_dict(v) for v in exc.violations]
        except Exception as exc:  # a bug: say so, keep serving
            log.exception("rpc: internal error")
            code, message, violations = "unavailable", f"internal error: {type(exc).__name__}: {exc}", []
        self.counters["rpc_errors"] += 1
        return wire.encode_rpc_reply(code=code, message=message, violations=violations)

    def _owner(self, fn: Callable[[HeadController], dict]) -> dict:
        """Run fn(controller) on the owner, between ticks; its PlanError comes back here."""
        task = _Task(fn)
        self.tasks.append(task)
        if not task.wait(max(0.0, self.rpc_deadline - time.monotonic())):
            raise PlanError("unavailable", "controller did not take the request in time")
        if task.error is not None:
            raise task.error
        return task.result

    @staticmethod
    def _fields(args: dict, op: str, allowed: set[str]) -> None:
        unknown = [k for k in args if k not in allowed]
        if unknown:
            raise PlanError("bad_request", f"{op}: unknown field(s) {', '.join(repr(k)[:40] for k in unknown[:5])}"
                                           + (f"; fields are {', '.join(sorted(allowed))}" if allowed else
                                              f"; {op} takes none"))

    def _op_get_state(self, args: dict) -> dict:
        self._fields(args, "get_state", set())

        def get(controller: HeadController) -> dict:
            snap = controller.snapshot()
            pending = snap["pending"]
            if len(pending) > PENDING_MAX:
                snap["pending"], snap["pending_more"] = pending[:PENDING_MAX], len(pending) - PENDING_MAX
            snap["state"] = self._state()
            snap["faults"] = self._reported_faults(snap["faults"], snap["state"])
            snap["counters"] = {**snap["counters"], **self.counters}
            snap["seq"] = self.last_seq
            snap["time_s"] = self.last_time_s
            return snap

        result = self._owner(get)
        result["rig"] = self.keys.rig
        result["fs_hz"] = self.fs_hz
        result["timing"] = self.timing
        result["tick_rate_hz"] = self.tick_rate_hz
        return result

    def _op_get_strategy(self, args: dict) -> dict:
        self._fields(args, "get_strategy", set())
        return self._owner(lambda c: {"strategy": c.strategy.to_dict(), "cycle": c.cycle})

    def _op_set_strategy(self, args: dict) -> dict:
        self._fields(args, "set_strategy", {"strategy", "valves", "at_cycle"})
        spec, partial, at_cycle = args.get("strategy"), args.get("valves"), args.get("at_cycle")
        if (spec is None) == (partial is None):
            raise PlanError("bad_request", "set_strategy: give either strategy (a preset name or a strategy object)"
                                           " or valves (events of some valves)")
        if at_cycle is not None and type(at_cycle) is not int:
            raise PlanError("bad_request", "set_strategy: at_cycle must be an integer cycle number or null")
        limits = self.controller.config.limits
        if spec is not None:
            strategy = strategy_from_spec(spec, "set_strategy: strategy")
            violations = validate(strategy, limits)
            if violations:
                raise PlanError("invalid", "; ".join(v.message for v in violations), violations)
            _prewarm(self.controller, strategy)
        else:
            if not isinstance(partial, Mapping) or not partial:
                raise PlanError("bad_request", "set_strategy: valves must be a non-empty map valve -> list of events")
            try:  # the shapes of the events given (the base comes from the owner's schedule)
                _prewarm(self.controller, Strategy(None, {v: () for v in wire.VALVE_NAMES}).with_valves(partial))
            except StrategyError as exc:
                raise PlanError("bad_request", f"set_strategy: valves: {exc}") from None

        def schedule(controller: HeadController) -> dict:
            now = controller.cycle
            first = future_cycle(at_cycle, now)
            s = strategy if spec is not None else controller.strategy_for_cycle(first - 1).with_valves(partial)
            try:
                cycle = controller.schedule_strategy(s, at_cycle=first)
            except StrategyError as exc:
                raise PlanError("invalid", str(exc), exc.violations) from None
            cancelled = self.planner.cancel_from(cycle, now)
            return {"cycle": cycle, "strategy": s.to_dict(), "cancelled_transients": [t.id for t in cancelled]}

        return self._owner(schedule)

    def _op_transient(self, args: dict) -> dict:
        request = TransientRequest.from_args(args)
        if request.strategy is not None:
            violations = validate(request.strategy, self.controller.config.limits)
            if violations:
                raise PlanError("invalid", "; ".join(v.message for v in violations), violations)
            _prewarm(self.controller, request.strategy)
        return self._owner(lambda c: self.planner.submit(request, c).to_dict())

    def _op_list_transients(self, args: dict) -> dict:
        self._fields(args, "list_transients", set())
        return _fit_message(self._owner(lambda c: self.planner.listing(c.cycle)), "past", keep=0)

    def _op_cancel_transient(self, args: dict) -> dict:
        self._fields(args, "cancel_transient", {"id"})
        transient_id = args.get("id")
        if type(transient_id) is not int or transient_id < 1:
            raise PlanError("bad_request", "cancel_transient: id must be a positive integer")
        return self._owner(lambda c: self.planner.cancel(transient_id, c).to_dict())

    def _op_history(self, args: dict) -> dict:
        self._fields(args, "history", {"last"})
        last = args.get("last", 10)
        if type(last) is not int or last < 1:
            raise PlanError("bad_request", "history: last must be a positive integer")
        last = min(last, HISTORY_MAX)
        cycles = self._owner(lambda c: list(c.cycle_summaries)[-last:])
        result = _fit_message({"cycles": cycles}, "cycles", keep=1)  # a summary with many faults is long
        result["last"] = len(result["cycles"])
        return result

    def _op_reload_models(self, args: dict) -> dict:
        """The design models from the data dir's models/, swapped in at a cycle boundary (the learned
        memories stay); a file that does not load or a model the running loop cannot take: "invalid",
        and the models in force stay."""
        self._fields(args, "reload_models", {"at_cycle"})
        at_cycle = args.get("at_cycle")
        if at_cycle is not None and type(at_cycle) is not int:
            raise PlanError("bad_request", "reload_models: at_cycle must be an integer cycle number or null")
        directory = self.files.models_dir
        try:  # parsing and the learning laws off the tick (this is the RPC worker)
            models, _ = self.files.load_models(self.fs_hz)
            prepared = self.controller.prepare_models(models, q_cutoff_hz=self.files.q_cutoff_hz(self.fs_hz))
        except (ValueError, OSError) as exc:
            raise PlanError("invalid", f"reload_models: {exc}; the models in force stay") from None
        if time.monotonic() > self.rpc_deadline:  # the client has given up: change nothing
            raise PlanError("unavailable", "reload_models: building the learning laws took too long; the models in force stay")

        def schedule(controller: HeadController) -> dict:
            cycle = controller.schedule_models(prepared, at_cycle=future_cycle(at_cycle, controller.cycle))
            return {"cycle": cycle, "directory": str(directory), "q_cutoff_hz": prepared.q_cutoff_hz,
                    "models": {v: {"source": m.source, "delay_ticks": m.delay_ticks, "a_order": len(m.a) - 1,
                                   "b_order": len(m.b) - 1, "operating_lift_mm": m.operating_lift_mm}
                               for v, m in prepared.models.items()}}

        return self._owner(schedule)

    # ------------------------------------------------------------------ the service loop
    def _state(self) -> str:
        if self.last_tick_wall is None or time.perf_counter() - self.last_tick_wall > STALL_S:
            return "waiting_for_samples"
        return "sample_gap" if self.gap_active else "running"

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
                self.sample_sub = self.session.declare_subscriber(self.keys.sample, self._on_sample)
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
            counters = {**snap["counters"], **self.counters}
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

    def save(self, *, force: bool = False) -> None:
        """memory.json (when something was learned since the last save), integrators.json (when they
        moved) and strategy.json (when the strategy in force changed), each atomically; the copies are
        taken under the lock, written outside."""
        with self.lock:
            held = self.controller.integrators()
            learned = self.controller.counters["segments_learned"]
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
        self.queryable.undeclare()
        self.rpc_inbox.put(None)
        deadline = time.perf_counter() + TASK_TIMEOUT_S + 1.0
        while self.rpc_thread.is_alive() and time.perf_counter() < deadline:
            with self.lock:
                self._run_tasks()
            self.rpc_thread.join(LOOP_S)
        with self.lock:
            self._end_cycle(None)
        self.telemetry.put(None)
        self.telemetry_thread.join(5.0)
        self.save(force=True)
        final = self.status(running=False)
        self._publish_status(final)
        self.token.undeclare()
        return final


def main(conf: zenoh.Config, controller: HeadController, *, keys: wire.Keys, data_dir: str | Path, fs_hz: float,
         stop_event: threading.Event | None = None, status_period_s: float = 1.0, save_period_s: float = 5.0,
         on_status: Callable[[dict], None] | None = None) -> dict:
    """Run the controller service on a zenoh session until stop_event is set; returns the final status.

    data_dir receives memory.json and strategy.json (every save_period_s and at the end); on_status,
    if given, is called with every status published (on the calling thread).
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
    gc.collect()
    gc.freeze()  # what exists now (models, buffers, kernels) is never scanned again: shorter GC pauses
    try:
        with wire.open_session(conf) as session:
            service = _Service(session, controller, keys=keys, data_dir=data_dir, fs_hz=fs_hz, stop_event=stop_event,
                               status_period_s=status_period_s, save_period_s=save_period_s, on_status=on_status)
            log.info("controller: %g Hz on %s", fs_hz, keys.sample)
            try:
                service.run()
            finally:
                final = service.close()
            return final
    finally:
        gc.unfreeze()
        sys.setswitchinterval(switch_interval)

"""The controller RPC's ops (wire.RPC_ARGUMENTS): a request's payload in, its reply's payload out.

The service's RPC worker calls `ControllerRpc.serve` with each request; the op checks its arguments'
values, prepares what is slow (new ramp shapes, model files and their learning laws) there, off the
tick path, and hands the part touching the controller to its owner as an OwnerTask, waits for it and
replies. A request has TASK_TIMEOUT_S from its arrival: a task the owner has not started by then is
never run and the request is answered "unavailable". Refusals are PlanError (code, message,
violations), answered with their code.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Protocol

from ffva_service import wire
from ffva_service.controller import LEARNED_KINDS, HeadController
from ffva_service.memory import MemoryBank
from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import Strategy, StrategyError, validate
from ffva_service.transients import (PlanError, TransientPlanner, TransientRequest, future_cycle, strategy_from_spec,
                                     violation_dict)

log = logging.getLogger(__name__)

TASK_TIMEOUT_S = 2.0  # an RPC whose task the owner has not started by then is answered "unavailable"
HISTORY_MAX = 64  # cycle summaries per history reply (about 0.72 kB each: 46 kB, trimmed to MAX_MESSAGE_BYTES)
PENDING_MAX = 16  # pending strategies shown in get_state
SCHEDULE_MAX = 128  # scheduled strategy changes a get_schedule reply lists at most (then fewer if they do not fit)


class OwnerTask:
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


class RpcHost(Protocol):
    """What the ops need of the service that owns the controller."""

    rig: str
    fs_hz: float
    stopping: bool

    def submit(self, task: OwnerTask) -> None:
        """Queue a task for the owner, run between ticks."""

    def loop_state(self, snap: dict) -> dict:
        """On the owner: the controller's snapshot with the loop's state, the faults as reported, the
        counters, seq and time_s."""

    def loop_timing(self) -> dict:
        """{"timing", "tick_rate_hz"} of the last status."""

    def read_models(self) -> tuple[Path, dict, float | None]:
        """The data dir's models directory, its design models and the q cut-off identify chose for them
        (None: the configured one); ValueError or OSError naming what is wrong."""


def fit_earliest(result: dict, key: str, more_key: str) -> dict:
    """result with the latest entries of its list result[key] dropped, a quarter at a time, until its RPC
    reply fits wire.MAX_MESSAGE_BYTES (with room for the envelope); result[more_key] grows by those dropped."""
    while result[key] and len(wire.encode_rpc_reply(result)) > wire.MAX_MESSAGE_BYTES - 512:
        keep = len(result[key]) * 3 // 4
        result[more_key] += len(result[key]) - keep
        result[key] = result[key][:keep]
    return result


def fit_message(result: dict, key: str, *, keep: int) -> dict:
    """result with the oldest entries of its list result[key] dropped, a quarter at a time but never
    below `keep`, until its RPC reply fits wire.MAX_MESSAGE_BYTES (with room for the envelope); marked
    "truncated" when any went."""
    while len(result[key]) > keep and len(wire.encode_rpc_reply(result)) > wire.MAX_MESSAGE_BYTES - 512:
        result[key] = result[key][len(result[key]) // 4 + 1:]
        result["truncated"] = True
    return result


class ControllerRpc:
    """The ops of one controller; serve runs on the RPC worker (one request at a time)."""

    def __init__(self, controller: HeadController, host: RpcHost) -> None:
        self.controller = controller
        self.host = host
        self.planner = TransientPlanner(controller.config.limits)
        self.counts = {"rpc_requests": 0, "rpc_errors": 0}
        # cycle -> "put" | "patch": the strategy changes set_strategy scheduled and still scheduled (owner only)
        self._written: dict[int, str] = {}
        self.deadline = time.monotonic()  # of the request being served

    def serve(self, payload: bytes, arrived: float) -> bytes:
        """The reply to one request, which arrived at time.monotonic() `arrived`."""
        # One deadline per request, from its arrival: whatever has not reached the owner by then is
        # answered "unavailable" and never applied (the client gives up at about that time).
        self.deadline = arrived + TASK_TIMEOUT_S
        if time.monotonic() > self.deadline:
            self.counts["rpc_errors"] += 1
            return wire.encode_rpc_reply(code="unavailable",
                                         message="controller busy: the request waited too long in the queue")
        self.counts["rpc_requests"] += 1
        try:
            if self.host.stopping:
                raise PlanError("unavailable", "controller stopping")
            op, args = wire.decode_rpc_request(payload)
            return wire.encode_rpc_reply(getattr(self, f"_op_{op}")(args))
        except wire.WireError as exc:
            code, message, violations = "bad_request", str(exc), []
        except PlanError as exc:
            code, message, violations = exc.code, exc.message, [violation_dict(v) for v in exc.violations]
        except Exception as exc:  # a bug: say so, keep serving
            log.exception("rpc: internal error")
            code, message, violations = "unavailable", f"internal error: {type(exc).__name__}: {exc}", []
        self.counts["rpc_errors"] += 1
        return wire.encode_rpc_reply(code=code, message=message, violations=violations)

    def _owner(self, fn: Callable[[HeadController], dict]) -> dict:
        """Run fn(controller) on the owner, between ticks; its PlanError comes back here."""
        task = OwnerTask(fn)
        self.host.submit(task)
        if not task.wait(max(0.0, self.deadline - time.monotonic())):
            raise PlanError("unavailable", "controller did not take the request in time")
        if task.error is not None:
            raise task.error
        return task.result

    def _prepare(self, strategy: Strategy) -> None:
        """The update matrices and warm starts of a strategy's ramp shapes, built here (the RPC worker)
        rather than on the tick path: new shapes cost 20-50 ms. schedule_strategy then finds them built."""
        self.controller.prepare_strategy(strategy)

    def _valid(self, strategy: Strategy) -> Strategy:
        """strategy, if the rig can run it (else "invalid" with the violations)."""
        violations = validate(strategy, self.controller.config.limits)
        if violations:
            raise PlanError("invalid", "; ".join(v.message for v in violations), violations)
        return strategy

    def _checked(self, strategy: Strategy) -> Strategy:
        """strategy, if the rig can run it (else "invalid" with the violations), its shapes prepared."""
        self._prepare(self._valid(strategy))
        return strategy

    # ------------------------------------------------------------------ the schedule's sources (on the owner)
    def _prune_written(self, controller: HeadController) -> None:
        """Forget the writes whose change is no longer scheduled (taken effect, replaced, taken back)."""
        scheduled = {c for c, _ in controller.scheduled_changes}
        self._written = {c: op for c, op in self._written.items() if c in scheduled}

    def _describe(self, controller: HeadController, changes, *, whole: bool) -> list[dict]:
        """Each scheduled change (cycle, strategy) as {cycle, strategy (whole, or its name), source,
        transients}: source "put" / "patch" for a set_strategy write at that cycle, else "transient" for a
        transient's step there (the transients pending or running with a step at that cycle, else a cancelled
        one whose earlier steps a write left in place), else None."""
        self._prune_written(controller)
        listing = self.planner.listing(controller.cycle)
        spans = [(t["id"], t["first_cycle"], t["last_cycle"]) for t in listing["pending"]]
        cancelled = [(t["id"], t["first_cycle"], t["last_cycle"]) for t in listing["past"] if t["state"] == "cancelled"]
        out = []
        for c, strategy in changes:
            ids = [i for i, first, last in spans if first <= c <= last]
            source = self._written.get(c)
            if source is None and not ids:
                ids = [i for i, first, last in cancelled if first <= c <= last]
            if source is None and ids:
                source = "transient"
            out.append({"cycle": c, "strategy": strategy.to_dict() if whole else strategy.name, "source": source,
                        "transients": ids})
        return out

    def _open_transients_at(self, cycle: int, now: int) -> list[int]:
        return [t["id"] for t in self.planner.listing(now)["pending"] if t["first_cycle"] <= cycle <= t["last_cycle"]]

    # ------------------------------------------------------------------ the ops
    def _op_get_state(self, args: dict) -> dict:
        def get(controller: HeadController) -> dict:
            snap = controller.snapshot()
            pending = snap["pending"]
            if len(pending) > PENDING_MAX:
                snap["pending"], snap["pending_more"] = pending[:PENDING_MAX], len(pending) - PENDING_MAX
            return self.host.loop_state(snap)

        result = self._owner(get)
        result["rig"] = self.host.rig
        result["fs_hz"] = self.host.fs_hz
        result.update(self.host.loop_timing())
        return result

    def _op_get_strategy(self, args: dict) -> dict:
        return self._owner(lambda c: {"strategy": c.strategy.to_dict(), "cycle": c.cycle})

    def _op_set_strategy(self, args: dict) -> dict:
        spec, partial, at_cycle = args.get("strategy"), args.get("valves"), args.get("at_cycle")
        dry_run = args.get("dry_run", False)
        if type(dry_run) is not bool:
            raise PlanError("bad_request", "set_strategy: dry_run must be true or false")
        checked = self._valid if dry_run else self._checked  # a dry run judges; it prepares no shapes
        if (spec is None) == (partial is None):
            raise PlanError("bad_request", "set_strategy: give either strategy (a preset name or a strategy object)"
                                           " or valves (events of some valves)")
        if at_cycle is not None and type(at_cycle) is not int:
            raise PlanError("bad_request", "set_strategy: at_cycle must be an integer cycle number or null")
        if spec is not None:
            strategy = checked(strategy_from_spec(spec, "set_strategy: strategy"))
        else:
            if not isinstance(partial, Mapping) or not partial:
                raise PlanError("bad_request", "set_strategy: valves must be a non-empty map valve -> list of events")
            try:  # the valves given (the base comes from the owner's schedule)
                given = Strategy(None, {v: () for v in VALVE_NAMES}).with_valves(partial)
            except StrategyError as exc:
                raise PlanError("bad_request", f"set_strategy: valves: {exc}") from None
            # Every limit is checked per valve, so the valves given are judged here as in the merged
            # strategy, and before their shapes are built: a ramp far out of range would take seconds.
            checked(given)

        def schedule(controller: HeadController) -> dict:
            now = controller.cycle
            first = future_cycle(at_cycle, now)
            s = strategy if spec is not None else controller.strategy_for_cycle(first - 1).with_valves(partial)
            # the schedule from `first` on is replaced: the changes there are named in the answer
            superseded = self._describe(controller, [(c, x) for c, x in controller.scheduled_changes if c >= first],
                                        whole=False)
            if dry_run:  # what the write would do, nothing changed
                if partial is not None:  # the merged strategy; a whole one was judged above
                    self._valid(s)
                return {"cycle": first, "strategy": s.to_dict(), "superseded": superseded, "superseded_more": 0,
                        "cancelled_transients": [t.id for t in self.planner.open_from(first, now)], "dry_run": True}
            try:
                cycle = controller.schedule_strategy(s, at_cycle=first)
            except StrategyError as exc:
                raise PlanError("invalid", str(exc), exc.violations) from None
            cancelled = self.planner.cancel_from(cycle, now)
            self._prune_written(controller)
            self._written[cycle] = "put" if spec is not None else "patch"
            return {"cycle": cycle, "strategy": s.to_dict(), "cancelled_transients": [t.id for t in cancelled],
                    "superseded": superseded, "superseded_more": 0, "dry_run": False}

        return fit_earliest(self._owner(schedule), "superseded", "superseded_more")

    def _op_get_schedule(self, args: dict) -> dict:
        def get(controller: HeadController) -> dict:
            changes = controller.scheduled_changes
            listed = self._describe(controller, changes[:SCHEDULE_MAX], whole=True)
            return {"cycle": controller.cycle, "changes": listed, "more": len(changes) - len(listed)}

        return fit_earliest(self._owner(get), "changes", "more")

    def _op_unschedule_strategy(self, args: dict) -> dict:
        cycle = args.get("cycle")
        if type(cycle) is not int or cycle < 1:
            raise PlanError("bad_request", "unschedule_strategy: cycle must be a positive integer")

        def take_back(controller: HeadController) -> dict:
            now = controller.cycle
            if cycle <= now:
                raise PlanError("conflict", f"cycle {cycle} has already started (now in cycle {now})")
            change = next(((c, s) for c, s in controller.scheduled_changes if c == cycle), None)
            if change is None:
                raise PlanError("not_found", f"no strategy change scheduled for cycle {cycle}")
            steps = self._open_transients_at(cycle, now)
            if steps:
                raise PlanError("conflict", f"cycle {cycle} is a step of transient {', '.join(map(str, steps))}:"
                                            " cancel the transient instead")
            cancelled = self._describe(controller, [change], whole=False)[0]
            controller.unschedule_at(cycle)
            self._written.pop(cycle, None)
            return {"cycle": cycle, "cancelled": cancelled, "strategy": controller.strategy_for_cycle(cycle).to_dict()}

        return self._owner(take_back)

    def _op_transient(self, args: dict) -> dict:
        request = TransientRequest.from_args(args)
        if request.strategy is not None:
            self._checked(request.strategy)
        def submit(controller: HeadController) -> dict:
            transient = self.planner.submit(request, controller).to_dict()
            self._prune_written(controller)
            return transient

        return self._owner(submit)

    def _op_list_transients(self, args: dict) -> dict:
        return fit_message(self._owner(lambda c: self.planner.listing(c.cycle)), "past", keep=0)

    def _op_cancel_transient(self, args: dict) -> dict:
        transient_id = args.get("id")
        if type(transient_id) is not int or transient_id < 1:
            raise PlanError("bad_request", "cancel_transient: id must be a positive integer")
        def cancel(controller: HeadController) -> dict:
            transient = self.planner.cancel(transient_id, controller).to_dict()
            self._prune_written(controller)
            return transient

        return self._owner(cancel)

    def _op_history(self, args: dict) -> dict:
        last = args.get("last", 10)
        if type(last) is not int or last < 1:
            raise PlanError("bad_request", "history: last must be a positive integer")
        last = min(last, HISTORY_MAX)
        cycles = self._owner(lambda c: list(c.cycle_summaries)[-last:])
        result = fit_message({"cycles": cycles}, "cycles", keep=1)  # a summary with many faults is long
        result["last"] = len(result["cycles"])
        return result

    def _op_reset_learned(self, args: dict) -> dict:
        kinds, valves = args.get("kinds"), args.get("valves")
        if not (isinstance(kinds, list) and kinds and all(isinstance(k, str) for k in kinds)):
            raise PlanError("bad_request", f"reset_learned: kinds must be a non-empty list of {', '.join(LEARNED_KINDS)}")
        if valves is not None and not (isinstance(valves, list) and valves and all(isinstance(v, str) for v in valves)):
            raise PlanError("bad_request", "reset_learned: valves must be a non-empty list of valve names or null (every valve)")

        def schedule(controller: HeadController) -> dict:
            try:
                cycle = controller.schedule_reset(kinds, valves)
            except ValueError as exc:
                raise PlanError("bad_request", f"reset_learned: {exc}") from None
            reset = controller.pending_resets[-1]
            return {"cycle": cycle, "kinds": reset["kinds"], "valves": reset["valves"]}

        return self._owner(schedule)

    def _op_export_memories(self, args: dict) -> dict:
        valves = args.get("valves")
        if valves is not None and not (isinstance(valves, list) and valves and all(v in VALVE_NAMES for v in valves)):
            raise PlanError("bad_request", f"export_memories: valves must be a non-empty list of {', '.join(VALVE_NAMES)}"
                                           " or null (every valve)")
        bank = MemoryBank()  # a copy, read beside the owner (items() copies)
        for key, mem in self.controller.memory.items():
            if valves is None or key.valve in valves:
                bank.put(key, mem)
        result = {"memories": bank.to_dict(), "cycle": self.controller.cycle}
        if len(wire.encode_rpc_reply(result)) > wire.MAX_MESSAGE_BYTES - 512:
            raise PlanError("payload_too_large", f"export_memories: {len(bank)} memories do not fit one reply"
                                                 f" ({wire.MAX_MESSAGE_BYTES} bytes); ask for fewer valves")
        return result

    def _op_import_memories(self, args: dict) -> dict:
        try:  # parsed and judged here (the RPC worker), off the tick
            items = self.controller.check_memory_import(MemoryBank.from_dict(args.get("memories")))
        except ValueError as exc:
            raise PlanError("invalid", f"import_memories: {exc}; the memories held stay") from None
        if time.monotonic() > self.deadline:
            raise PlanError("unavailable", "import_memories: judging them took too long; the memories held stay")

        def schedule(controller: HeadController) -> dict:
            return {"cycle": controller.schedule_checked_import(items), "memories": [key.text() for key, _ in items]}

        return self._owner(schedule)

    def _op_reload_models(self, args: dict) -> dict:
        """The design models from the data dir's models/, swapped in at a cycle boundary (the learned
        memories stay); a file that does not load or a model the running loop cannot take: "invalid",
        and the models in force stay."""
        at_cycle = args.get("at_cycle")
        if at_cycle is not None and type(at_cycle) is not int:
            raise PlanError("bad_request", "reload_models: at_cycle must be an integer cycle number or null")
        try:  # parsing and the learning laws off the tick (this is the RPC worker)
            directory, models, q_cutoff_hz = self.host.read_models()
            prepared = self.controller.prepare_models(models, q_cutoff_hz=q_cutoff_hz)
        except (ValueError, OSError) as exc:
            raise PlanError("invalid", f"reload_models: {exc}; the models in force stay") from None
        if time.monotonic() > self.deadline:  # the client has given up: change nothing
            raise PlanError("unavailable", "reload_models: building the learning laws took too long; the models in force stay")

        def schedule(controller: HeadController) -> dict:
            cycle = controller.schedule_models(prepared, at_cycle=future_cycle(at_cycle, controller.cycle))
            return {"cycle": cycle, "directory": str(directory), "q_cutoff_hz": prepared.q_cutoff_hz,
                    "models": {v: {"source": m.source, "delay_ticks": m.delay_ticks, "a_order": len(m.a) - 1,
                                   "b_order": len(m.b) - 1, "operating_lift_mm": m.operating_lift_mm}
                               for v, m in prepared.models.items()}}

        return self._owner(schedule)

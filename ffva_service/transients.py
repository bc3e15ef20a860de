"""Transient planning: requests (lift, duration, phase, mode changes, stepped or ramped over cycles)
turned into the strategies to schedule, and the bookkeeping of pending and past transients.

Pure and deterministic, no I/O: the service hands it the controller (for `strategy_for_cycle`,
`pending`, `cycle` and `schedule_strategy`) on the thread that owns the controller.

A transient on valves V from cycle c is computed from the strategy in force at cycle c - 1:

- kind "lift": value = the lift (mm) every event of V goes to; "duration": value = deg added to each
  close_deg; "phase": value = deg both edges move (positive retards, negative advances); "mode":
  strategy = a preset name or a strategy dict, and V = the valves whose events it changes.
- ramp_cycles 0 is a step at cycle c; N > 0 takes N consecutive cycles c .. c+N-1, interpolating
  linearly from the strategy in force to the target (the number for lift / duration / phase; each
  event's open, close and lift for a mode change, which needs the same event count and ramp_ms per
  valve on both sides), the last of them at the target.
- Strategies already scheduled from c on keep their own events on the other valves and get the
  transient's on V, so transients on different valves compose; a scheduled change of a valve of V
  after the transient's last cycle takes that valve over from there.
- Every strategy it would schedule is checked against the rig first: all or nothing.
- Refused with code "conflict": a valve of V with a transient not yet done, or with a scheduled
  change of its own inside the transient's cycles.

Errors are PlanError(code, message, violations) with the RPC error codes of ffva_service.wire.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import PRESETS, RigLimits, Strategy, StrategyError, ValveEvent, Violation, validate

KINDS = ("lift", "duration", "phase", "mode")
REQUEST_FIELDS = frozenset({"kind", "valves", "value", "strategy", "ramp_cycles", "at_cycle"})
MAX_RAMP_CYCLES = 50
HISTORY_LENGTH = 200
STATES = ("pending", "active", "done", "cancelled")  # pending: not started; active: its cycles running


class PlanError(ValueError):
    """A request the planner refuses: code is one of wire.RPC_ERROR_CODES."""

    def __init__(self, code: str, message: str, violations: Sequence[Violation] = ()):
        super().__init__(message)
        self.code = code
        self.message = message
        self.violations = tuple(violations)


def violation_dict(v: Violation) -> dict:
    """A violation in the RPC error's form (valve, event, limit, message, value, bound; rpm, crank_deg)."""
    return {"valve": v.valve, "event": v.event, "limit": v.limit, "message": v.message, "value": float(v.value),
            "bound": float(v.bound), "rpm": v.rpm, "crank_deg": v.crank_deg}


def _bad(message: str) -> PlanError:
    return PlanError("bad_request", message)


def _is_int(x) -> bool:
    return type(x) is int


def strategy_from_spec(spec, where: str = "strategy") -> Strategy:
    """A preset name or a strategy dict -> Strategy (not yet checked against the rig); bad_request otherwise."""
    if isinstance(spec, str):
        if spec not in PRESETS:
            raise _bad(f"{where}: unknown preset {spec[:40]!r}; presets are {', '.join(PRESETS)}")
        return PRESETS[spec]
    if isinstance(spec, Mapping):
        try:
            return Strategy.from_dict(spec)
        except StrategyError as exc:
            raise _bad(f"{where}: {exc}") from None
        except (TypeError, ValueError) as exc:  # e.g. a key of the wrong type deep inside
            raise _bad(f"{where}: malformed ({exc})") from None
    raise _bad(f"{where} must be a preset name or a strategy object")


def future_cycle(at_cycle, now_cycle: int) -> int:
    """at_cycle (None: the next cycle) as a cycle that has not started yet; bad_request otherwise."""
    if at_cycle is None:
        return now_cycle + 1
    if not _is_int(at_cycle):
        raise _bad("at_cycle must be an integer cycle number or null")
    if at_cycle <= now_cycle:
        raise _bad(f"at_cycle {at_cycle} has already started (now in cycle {now_cycle})")
    return at_cycle


def check_all(steps: Sequence[tuple[int, Strategy]], limits: RigLimits) -> None:
    """Every strategy against the rig; the first infeasible one raises PlanError("invalid")."""
    for n, (cycle, strategy) in enumerate(steps):
        violations = validate(strategy, limits)
        if violations:
            what = f"cycle {cycle}" + (f" (step {n + 1} of {len(steps)})" if len(steps) > 1 else "")
            raise PlanError("invalid", f"{what}: " + "; ".join(v.message for v in violations), violations)


# ---------------------------------------------------------------------------------------- requests
@dataclass(frozen=True)
class TransientRequest:
    kind: str
    valves: tuple[str, ...]  # mode: empty (the planner computes them)
    value: float | None  # mode: None
    strategy: Strategy | None  # mode only
    ramp_cycles: int = 0
    at_cycle: int | None = None

    @classmethod
    def from_args(cls, args: Mapping) -> "TransientRequest":
        """The RPC arguments of op "transient" -> a request, or PlanError("bad_request")."""
        if not isinstance(args, Mapping):
            raise _bad("transient: arguments must be a map")
        unknown = [k for k in args if k not in REQUEST_FIELDS]
        if unknown:
            raise _bad(f"transient: unknown field(s) {', '.join(repr(k)[:40] for k in unknown[:5])};"
                       f" fields are {', '.join(sorted(REQUEST_FIELDS))}")
        kind = args.get("kind")
        if not isinstance(kind, str) or kind not in KINDS:
            raise _bad(f"transient: kind must be one of {', '.join(KINDS)}")
        ramp = args.get("ramp_cycles", 0)
        ramp = 0 if ramp is None else ramp
        if not _is_int(ramp) or not 0 <= ramp <= MAX_RAMP_CYCLES:
            raise _bad(f"transient: ramp_cycles must be an integer in 0..{MAX_RAMP_CYCLES}")
        at_cycle = args.get("at_cycle")
        if at_cycle is not None and not _is_int(at_cycle):
            raise _bad("transient: at_cycle must be an integer cycle number or null")
        valves = args.get("valves")
        if kind == "mode":
            if args.get("value") is not None:
                raise _bad("transient: a mode change takes a strategy, not a value")
            if "strategy" not in args or args["strategy"] is None:
                raise _bad("transient: a mode change needs a strategy (a preset name or a strategy object)")
            if valves is not None:  # allowed for symmetry, but the strategy decides which valves change
                _valve_list(valves)
            return cls(kind, (), None, strategy_from_spec(args["strategy"], "transient: strategy"), ramp, at_cycle)
        if args.get("strategy") is not None:
            raise _bad(f"transient: a {kind} change takes a value, not a strategy")
        value = args.get("value")
        if type(value) not in (int, float) or not math.isfinite(value):
            raise _bad(f"transient: value must be a finite number ({_UNITS[kind]})")
        return cls(kind, _valve_list(valves), float(value), None, ramp, at_cycle)


_UNITS = {"lift": "the lift in mm", "duration": "deg added to close_deg",
          "phase": "deg, positive retards both edges, negative advances"}


def _valve_list(valves) -> tuple[str, ...]:
    if not isinstance(valves, (list, tuple)) or not valves:
        raise _bad(f"transient: valves must be a non-empty list of {', '.join(VALVE_NAMES)}")
    for v in valves:
        if not isinstance(v, str) or v not in VALVE_NAMES:
            raise _bad(f"transient: unknown valve {repr(v)[:40]}; valves are {', '.join(VALVE_NAMES)}")
    if len(set(valves)) != len(valves):
        raise _bad("transient: valves must not repeat")
    return tuple(v for v in VALVE_NAMES if v in valves)


# ---------------------------------------------------------------------------------------- transients
@dataclass
class Transient:
    id: int
    kind: str
    valves: tuple[str, ...]
    value: float | None
    strategy: str | None  # mode: the target's name
    ramp_cycles: int
    first_cycle: int
    last_cycle: int
    requested_at: int  # the cycle running when it was requested
    state: str = "pending"
    target: Strategy | None = field(default=None, repr=False)  # mode: the target strategy

    def to_dict(self) -> dict:
        return {"id": self.id, "kind": self.kind, "valves": list(self.valves), "value": self.value,
                "strategy": self.strategy, "ramp_cycles": self.ramp_cycles, "first_cycle": self.first_cycle,
                "last_cycle": self.last_cycle, "cycles": list(range(self.first_cycle, self.last_cycle + 1)),
                "requested_at": self.requested_at, "state": self.state}

    def state_at(self, now_cycle: int) -> str:
        if self.state == "cancelled":
            return "cancelled"
        if now_cycle < self.first_cycle:
            return "pending"
        return "active" if now_cycle <= self.last_cycle else "done"


@dataclass(frozen=True)
class Plan:
    """What a transient schedules: its own steps, and the merged schedule entries from its first cycle on."""

    valves: tuple[str, ...]
    steps: tuple[tuple[int, Strategy], ...]
    schedule: tuple[tuple[int, Strategy], ...]

    @property
    def first_cycle(self) -> int:
        return self.steps[0][0]

    @property
    def last_cycle(self) -> int:
        return self.steps[-1][0]


def _lerp_event(b: ValveEvent, t: ValveEvent, f: float) -> ValveEvent:
    """Open edge along the shorter way round the cycle, duration and lift linearly; b's ramp."""
    d_open = (t.open_deg - b.open_deg + 360.0) % 720.0 - 360.0
    open_deg = b.open_deg + f * d_open
    duration = b.duration_deg + f * (t.duration_deg - b.duration_deg)
    return ValveEvent(open_deg, open_deg + duration, b.lift_mm + f * (t.lift_mm - b.lift_mm), b.ramp_ms)


def _steps(request: TransientRequest, base: Strategy, first: int) -> tuple[tuple[str, ...], list[tuple[int, Strategy]]]:
    """The changed valves and the transient's own strategies, cycle by cycle (last = the target)."""
    n = request.ramp_cycles
    kind, valves, value = request.kind, request.valves, request.value
    try:
        if kind == "mode":
            target = request.strategy
            valves = tuple(v for v in VALVE_NAMES if target.valves[v] != base.valves[v])
        elif kind == "lift":
            target = base.with_lift(valves, value)
        elif kind == "duration":
            target = base.with_duration_change(valves, value)
        else:
            target = base.with_phase_shift(valves, value)
    except StrategyError as exc:
        raise PlanError("invalid", str(exc), exc.violations) from None
    if n == 0:
        return valves, [(first, target)]
    if kind == "mode":
        for v in valves:
            b, t = base.valves[v], target.valves[v]
            if len(b) != len(t) or any(x.ramp_ms != y.ramp_ms for x, y in zip(b, t)):
                raise _bad(f"transient: cannot ramp from {base.name or 'the strategy in force'} to "
                           f"{target.name or 'the new strategy'} over {n} cycles: {v} has "
                           f"{len(b)} event(s) with ramp_ms {[x.ramp_ms for x in b]} against {len(t)} with "
                           f"{[y.ramp_ms for y in t]} (a ramped mode change needs the same event count and "
                           "ramp_ms per valve; use ramp_cycles 0 for a step)")
    steps = []
    for i in range(1, n):
        f = i / n
        try:
            if kind == "mode":
                s = Strategy(f"{base.name or 'custom'}->{target.name or 'custom'} {i}/{n}",
                             {**base.valves, **{v: tuple(_lerp_event(b, t, f) for b, t in
                                                         zip(base.valves[v], target.valves[v])) for v in valves}})
            elif kind == "lift":
                s = base
                for v in valves:
                    for j, e in enumerate(base.valves[v]):
                        s = s.with_event_changes(v, {"lift_mm": e.lift_mm + f * (value - e.lift_mm)}, event=j)
            elif kind == "duration":
                s = base.with_duration_change(valves, f * value)
            else:
                s = base.with_phase_shift(valves, f * value)
        except StrategyError as exc:
            raise PlanError("invalid", f"cycle {first + i - 1} (step {i} of {n}): {exc}", exc.violations) from None
        steps.append((first + i - 1, s))
    steps.append((first + n - 1, target))
    return valves, steps


def plan_transient(request: TransientRequest, *, now_cycle: int, strategy_for_cycle: Callable[[int], Strategy],
                   pending: Sequence[tuple[int, Strategy]], limits: RigLimits,
                   busy_valves: Mapping[str, int] = {}) -> Plan:
    """The strategies a transient would schedule (nothing changes). busy_valves: valve -> id of its
    transient not yet done. Raises PlanError (bad_request, conflict, invalid)."""
    first = future_cycle(request.at_cycle, now_cycle)
    base = strategy_for_cycle(first - 1)
    valves, steps = _steps(request, base, first)
    last = steps[-1][0]
    busy = [v for v in valves if v in busy_valves]
    if busy:
        raise PlanError("conflict", "transient: " + ", ".join(f"{v} has transient {busy_valves[v]} pending"
                                                               for v in busy))
    # Merge with what is scheduled from `first` on.
    existing = sorted({c for c, _ in pending if c >= first})
    previous = base
    owned: set[str] = set()  # transient valves a later scheduled change takes over
    for c in existing:
        s = strategy_for_cycle(c)
        changed = [v for v in valves if s.valves[v] != previous.valves[v]]
        if changed and c <= last:
            raise PlanError("conflict", f"transient: {', '.join(changed)} already has a strategy change scheduled"
                                        f" at cycle {c}, inside the transient's cycles {first}..{last}")
        previous = s
    merged = []
    step_at = dict(steps)
    current = None
    previous = base
    for c in sorted(set(step_at) | set(existing)):
        current = step_at.get(c, current)
        s = strategy_for_cycle(c)
        if c in existing:
            owned |= {v for v in valves if s.valves[v] != previous.valves[v]}
            previous = s
        name = current.name if request.kind == "mode" and not owned else s.name
        merged.append((c, Strategy(name, {**s.valves, **{v: current.valves[v] for v in valves if v not in owned}})))
    check_all(merged, limits)
    return Plan(valves, tuple(steps), tuple(merged))


# ---------------------------------------------------------------------------------------- the planner
class TransientPlanner:
    """Plans transients against a HeadController's schedule, schedules them, and keeps their records
    (pending and active ones, and the last `history` done or cancelled ones)."""

    def __init__(self, limits: RigLimits | None = None, history: int = HISTORY_LENGTH):
        self.limits = limits or RigLimits()
        self._next_id = 1
        self._open: list[Transient] = []  # pending or active, in id order
        self._past: deque[Transient] = deque(maxlen=history)

    def update(self, now_cycle: int) -> None:
        """States as of the cycle running now; the done ones move to the past."""
        still = []
        for t in self._open:
            t.state = t.state_at(now_cycle)
            (self._past.append if t.state == "done" else still.append)(t)
        self._open = still

    def busy_valves(self) -> dict[str, int]:
        return {v: t.id for t in self._open for v in t.valves}

    def plan(self, request: TransientRequest, controller) -> Plan:
        """What `submit` would schedule on the controller (nothing changes)."""
        now = controller.cycle
        self.update(now)
        return plan_transient(request, now_cycle=now, strategy_for_cycle=controller.strategy_for_cycle,
                              pending=controller.pending, limits=self.limits, busy_valves=self.busy_valves())

    def submit(self, request: TransientRequest, controller) -> Transient:
        """Plan and schedule a transient on the controller (its owner thread); PlanError changes nothing."""
        plan = self.plan(request, controller)
        now = controller.cycle
        first = plan.first_cycle
        old_at_first = controller.strategy_for_cycle(first)
        old = [(c, s) for c, s in controller.pending if c > first]
        try:
            for c, s in plan.schedule:
                controller.schedule_strategy(s, at_cycle=c)
        except StrategyError as exc:  # checked above, so not expected: put the old schedule back
            controller.schedule_strategy(old_at_first, at_cycle=first)
            for c, s in old:
                controller.schedule_strategy(s, at_cycle=c)
            raise PlanError("invalid", str(exc), exc.violations) from None
        t = Transient(self._next_id, request.kind, plan.valves, request.value,
                      request.strategy.name if request.strategy is not None else None, request.ramp_cycles,
                      first, plan.last_cycle, now, target=request.strategy)
        t.state = t.state_at(now)
        self._next_id += 1
        self._open.append(t)
        return t

    def open_from(self, cycle: int, now_cycle: int) -> list[Transient]:
        """The transients cancel_from(cycle) would cancel (nothing changed)."""
        self.update(now_cycle)
        return [t for t in self._open if t.last_cycle >= cycle]

    def cancel_from(self, cycle: int, now_cycle: int) -> list[Transient]:
        """The schedule was replaced from `cycle` on (a whole-strategy change): transients with steps from
        there on are cancelled (a started one keeps the steps it ran). Returns them."""
        cancelled = self.open_from(cycle, now_cycle)
        for t in cancelled:
            t.state = "cancelled"
            self._past.append(t)
        self._open = [t for t in self._open if t.state != "cancelled"]
        return cancelled

    def cancel(self, transient_id: int, controller) -> Transient:
        """Cancel a pending transient: from its first cycle on, its valves keep the events they had before
        it, in the later steps too (other transients' and scheduled changes') for as long as those only
        carried its result forward. PlanError, nothing changed: not_found (no such id), conflict (it has
        started, is over or was cancelled), invalid (the schedule without it fails the rig's checks)."""
        now = controller.cycle
        self.update(now)
        t = next((t for t in self._open if t.id == transient_id), None)
        if t is None:
            past = next((p for p in self._past if p.id == transient_id), None)
            if past is None:
                raise PlanError("not_found", f"no transient {transient_id}")
            raise PlanError("conflict", f"transient {transient_id} is {past.state}: nothing to cancel")
        if t.state != "pending":
            raise PlanError("conflict", f"transient {transient_id} started at cycle {t.first_cycle} (now in cycle {now}):"
                                        " request a transient back instead")
        base = controller.strategy_for_cycle(t.first_cycle - 1)
        final = controller.strategy_for_cycle(t.last_cycle)
        carrying = set(t.valves)  # the valves whose events still come from this transient
        old = [(c, s) for c, s in controller.pending if c >= t.first_cycle]
        new, previous = [], base
        for c, s in old:
            if c > t.last_cycle:
                carrying = {v for v in carrying if s.valves[v] == final.valves[v]}
            valves = {**s.valves, **{v: base.valves[v] for v in carrying}}
            name = base.name if t.kind == "mode" and s.name == t.strategy else s.name
            if valves != dict(previous.valves):  # a step that only was this transient's goes
                new.append((c, Strategy(name, valves)))
                previous = new[-1][1]
        check_all(new, self.limits)
        try:
            controller.unschedule_from(t.first_cycle)
            for c, strategy in new:
                controller.schedule_strategy(strategy, at_cycle=c)
        except StrategyError as exc:  # checked above, so not expected: put the old schedule back
            controller.unschedule_from(t.first_cycle)
            for c, strategy in old:
                controller.schedule_strategy(strategy, at_cycle=c)
            raise PlanError("invalid", str(exc), exc.violations) from None
        t.state = "cancelled"
        self._open.remove(t)
        self._past.append(t)
        return t

    def in_cycle(self, cycle: int) -> list[dict]:
        """The transients (not cancelled) with a step in `cycle`: {id, kind, valves, first_cycle, last_cycle}."""
        return [{"id": t.id, "kind": t.kind, "valves": list(t.valves), "first_cycle": t.first_cycle,
                 "last_cycle": t.last_cycle}
                for t in (*self._open, *self._past) if t.state != "cancelled" and t.first_cycle <= cycle <= t.last_cycle]

    def listing(self, now_cycle: int) -> dict:
        self.update(now_cycle)
        return {"pending": [t.to_dict() for t in self._open], "past": [t.to_dict() for t in self._past]}

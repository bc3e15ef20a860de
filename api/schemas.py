"""Request and response models (pydantic v2), one per direction.

Requests (…In, …Put, …Patch) are strict and closed: exact types (no "7" for 7), no unknown fields,
valve names and presets from the rig's lists, numbers in their physical range. That is the shape of
a request; whether the rig can run a strategy (speeds, velocity, piston clearance, overlaps) is the
controller's call (its violations come back as 422 "invalid"). Responses (…Out) declare every field the
controller and the emulator send, with its type (tests/test_api_contract.py checks real answers against
them); they let further fields pass through (extra="allow") so that a newer controller breaks no client.

The names a generated client gets: every set of words is a named enum (ValveName, PresetName,
TransientKind, TransientState, ControlMode, ...), every nested object a named model.
"""
from __future__ import annotations

import math
from enum import StrEnum
from typing import Annotated, Any, Literal, Union

from pydantic import (BaseModel, ConfigDict, Discriminator, Field, Strict, Tag, ValidationInfo,
                      field_validator, model_validator)

from api.errors import CODE_STATUS, STRATEGY_TAGS
from ffva_service import profile
from ffva_service.memory import MEMORY_SCHEMA
from ffva_service.recording.spec import DEFAULT_MAX_BYTES, MAX_PRE_S, MAX_REPEAT, TRIGGER_KINDS
from ffva_service.rig import CYCLE_DEG, VALVE_NAMES
from ffva_service.strategy import ACTUATOR_TRAVEL_MM, MAX_EVENTS_PER_VALVE, PRESETS, Strategy
from ffva_service.transients import KINDS, MAX_RAMP_CYCLES, STATES


def _words(name: str, values, doc: str) -> Any:
    """A named string enum in the schema (a component a generated client names after it) whose
    members are strings that print as their value (StrEnum); lax, so that a strict model takes the
    JSON string."""
    enum = StrEnum(name, [(v, v) for v in values])
    enum.__doc__ = doc
    return Annotated[enum, Strict(False)]


ValveName = _words("ValveName", VALVE_NAMES, "A valve of the head, in the order every per-valve list uses.")
PresetName = _words("PresetName", PRESETS, "A preset strategy (GET /presets).")
TransientKind = _words("TransientKind", KINDS, "lift (value in mm), duration (deg added to each event), phase"
                       " (deg both edges move, positive retards) or mode (a strategy for all valves).")
TransientState = _words("TransientState", STATES, "pending: not started; active: its cycles running; done; cancelled.")
CONTROL_MODES = ("seat", "opening", "lift", "closing")  # control_kernel.MODE_NAMES, api.traces.MODE_NAMES
ControlMode = _words("ControlMode", CONTROL_MODES, "A valve's control mode: on its seat, opening ramp, dwell at"
                     " lift, closing ramp.")
ControllerState = _words("ControllerState", ("running", "waiting_for_samples", "sample_gap"),
                         "running; waiting_for_samples (none for a while: a stall); sample_gap (samples skipped or"
                         " restarted: no learning until a full cycle has flowed again).")
EmulatorMode = _words("EmulatorMode", ("lockstep", "realtime"), "lockstep: each tick waits for its command;"
                      " realtime: the plant keeps the wall clock.")
ScheduleSource = _words("ScheduleSource", ("put", "patch", "transient"),
                        "What scheduled a strategy change: a PUT or PATCH /strategy, or a transient's step.")
LearnedKind = _words("LearnedKind", ("memories", "integrators"), "Learned state: memories (the learned"
                     " corrections) or integrators (the dwell regulators').")  # controller.LEARNED_KINDS
ErrorCode = _words("ErrorCode", CODE_STATUS, "The error's code; each has one HTTP status (README, The REST API).")

_NO_EVENTS = Strategy(None, {v: () for v in VALVE_NAMES})

Cycle = Annotated[int, Field(ge=1, le=2**31 - 1, description="an engine cycle (cycles count from 1)")]
Angle = Annotated[float, Field(ge=-CYCLE_DEG, le=2 * CYCLE_DEG, allow_inf_nan=False)]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class _Out(BaseModel):
    model_config = ConfigDict(extra="allow")


# ---------------------------------------------------------------------------------------- strategy
class EventIn(_In):
    """One valve event: the valve leaves the seat at open_deg and is back on it at close_deg (crank deg,
    0 = TDC at the start of intake; close_deg below open_deg or past 720 wraps into the next cycle)."""

    open_deg: Angle
    close_deg: Angle
    lift_mm: float = Field(gt=0, le=ACTUATOR_TRAVEL_MM, allow_inf_nan=False, description="dwell lift, mm")
    ramp_ms: float = Field(profile.DEFAULT_RAMP_MS, gt=0, le=100, allow_inf_nan=False,
                           description="duration of each ramp, ms")


EventList = Annotated[list[EventIn], Field(max_length=MAX_EVENTS_PER_VALVE)]


def _strategy_dict(name: str | None, valves: dict[str, list[EventIn]]) -> dict:
    return {"name": name, "valves": {v: [e.model_dump() for e in evs] for v, evs in valves.items()}}


class StrategyIn(_In):
    """A full strategy: every valve, 0-3 events each."""

    name: str | None = Field(None, max_length=64)
    valves: dict[ValveName, EventList]

    @field_validator("valves")
    @classmethod
    def _whole(cls, valves: dict, info: ValidationInfo) -> dict:
        """Every valve given, its events well formed: refused on `valves`, the field at fault."""
        missing = [v for v in VALVE_NAMES if v not in valves]
        if missing:
            raise ValueError(f"a strategy gives every valve; missing {', '.join(missing)}")
        Strategy.from_dict(_strategy_dict(info.data.get("name"), valves))  # StrategyError is a ValueError
        return valves

    def to_wire(self) -> dict:
        """The normalised strategy (events sorted, angles in range) as the controller takes it."""
        return Strategy.from_dict(_strategy_dict(self.name, self.valves)).to_dict()


def _spec_tag(value) -> str | None:
    if isinstance(value, str):
        return STRATEGY_TAGS[0]
    if isinstance(value, dict):
        return STRATEGY_TAGS[1]
    return None


# A preset's name or a full strategy; the input's type picks which (so an error names the one meant).
StrategySpec = Annotated[
    Union[Annotated[PresetName, Tag(STRATEGY_TAGS[0])], Annotated[StrategyIn, Tag(STRATEGY_TAGS[1])]],
    Discriminator(_spec_tag, custom_error_type="strategy_type",
                  custom_error_message="Input should be a preset name or a strategy object")]


def _wire_strategy(preset: str | None, strategy: "str | StrategyIn | None") -> str | dict:
    if preset is not None:
        return preset
    return strategy if isinstance(strategy, str) else strategy.to_wire()


_DRY_RUN = ("true: the write is judged as it would be and answered with what it would do (its cycle, the changes"
            " it would supersede, the transients it would cancel), and nothing is changed or prepared")


class StrategyPut(_In):
    """Replace the whole strategy: a preset by name, or a full strategy; from at_cycle (default: the next).
    Strategy changes scheduled from that cycle on are superseded (the answer lists them)."""

    preset: PresetName | None = None
    strategy: StrategySpec | None = Field(None, description="a full strategy (or a preset name)")
    at_cycle: Cycle | None = None
    dry_run: bool = Field(False, description=_DRY_RUN)

    @model_validator(mode="after")
    def _one(self) -> "StrategyPut":
        if (self.preset is None) == (self.strategy is None):
            raise ValueError("give exactly one of preset or strategy")
        return self

    def to_wire(self) -> str | dict:
        """A preset's name or the normalised full strategy."""
        return _wire_strategy(self.preset, self.strategy)


class StrategyPatch(_In):
    """Replace the events of some valves (the others keep theirs), from at_cycle (default: the next).
    Strategy changes scheduled from that cycle on are superseded (the answer lists them)."""

    valves: dict[ValveName, EventList] = Field(min_length=1)
    at_cycle: Cycle | None = None
    dry_run: bool = Field(False, description=_DRY_RUN)

    @model_validator(mode="after")
    def _events(self) -> "StrategyPatch":
        _NO_EVENTS.with_valves(self.to_wire())  # each valve's events well formed (StrategyError is a ValueError)
        return self

    def to_wire(self) -> dict:
        return {v: [e.model_dump() for e in evs] for v, evs in self.valves.items()}


class EventOut(_Out):
    """One valve event as the controller runs it (normalised: open_deg in [0, 720))."""

    open_deg: float = Field(description="crank deg where the valve leaves its seat")
    close_deg: float = Field(description="crank deg where it is back on its seat (past 720: the next cycle)")
    lift_mm: float = Field(description="dwell lift, mm")
    ramp_ms: float = Field(description="duration of each ramp, ms")


class StrategyOut(_Out):
    """A whole strategy: every valve's events, in opening order."""

    name: str | None = Field(description="the preset's or the strategy's name (null: unnamed)")
    valves: dict[ValveName, list[EventOut]] = Field(description="per valve, its 0-3 events")


class StrategyState(_Out):
    cycle: int = Field(description="the controller's current engine cycle (0 before the first)")
    strategy: StrategyOut = Field(description="the strategy of that cycle")


class ScheduledChangeOut(_Out):
    """A strategy change scheduled for a cycle that has not started: the whole strategy from that cycle on."""

    cycle: int = Field(description="the cycle it takes effect")
    strategy: StrategyOut = Field(description="the strategy from that cycle on (to the next change)")
    source: ScheduleSource | None = Field(description="what scheduled it: put or patch (a write of /strategy), or"
                                                      " transient (a step of one; its id in `transients`)")
    transients: list[int] = Field(description="the transients with a step at this cycle (on their valves)")


class ScheduledChangeBriefOut(_Out):
    """A scheduled strategy change named, not spelt out (GET /strategy/schedule has it whole)."""

    cycle: int = Field(description="the cycle it was to take effect")
    strategy: str | None = Field(description="the strategy's name (null: unnamed)")
    source: ScheduleSource | None = Field(description="what scheduled it: put, patch or transient")
    transients: list[int] = Field(description="the transients with a step at this cycle")


class StrategyScheduleOut(_Out):
    cycle: int = Field(description="the controller's current engine cycle")
    changes: list[ScheduledChangeOut] = Field(description="the scheduled strategy changes, earliest first")
    more: int = Field(0, description="later changes left out (the answer fits one controller reply)")


class StrategyChange(_Out):
    cycle: int = Field(description="the cycle the change takes effect")
    strategy: StrategyOut = Field(description="the strategy from that cycle on")
    cancelled_transients: list[int] = Field(
        description="ids of transients with steps from that cycle on, cancelled by this change")
    superseded: list[ScheduledChangeBriefOut] = Field(
        description="the strategy changes that were scheduled from that cycle on: this change replaced them (a"
                    " write replaces the schedule from its cycle on)")
    superseded_more: int = Field(0, description="further superseded changes not listed (the answer's size bound)")
    dry_run: bool = Field(False, description="true: a dry run's answer; nothing was changed")


class ScheduleCancelOut(_Out):
    cycle: int = Field(description="the cycle whose scheduled change was taken back")
    cancelled: ScheduledChangeBriefOut = Field(description="the change taken back")
    strategy: StrategyOut = Field(description="what that cycle plays now: the strategy in force before it, up to"
                                              " the next scheduled change")


class PresetOut(_Out):
    name: PresetName
    strategy: StrategyOut


# ---------------------------------------------------------------------------------------- transients
class TransientIn(_In):
    """A transient: lift (value in mm), duration (value in deg added to each event, close_deg moves),
    phase (value in deg, positive retards), or mode (a preset or full strategy for all valves), as a step
    (ramp_cycles 0) or spread over ramp_cycles cycles, from at_cycle (default: the next)."""

    kind: TransientKind
    valves: list[ValveName] | None = Field(None, min_length=1, max_length=len(VALVE_NAMES),
                                           description="the valves it changes (mode: optional, the strategy decides)")
    value: float | None = Field(None, allow_inf_nan=False, description="lift_mm (lift) or deg (duration, phase)")
    preset: PresetName | None = None
    strategy: StrategySpec | None = Field(None, description="mode: a full strategy or a preset name")
    ramp_cycles: int = Field(0, ge=0, le=MAX_RAMP_CYCLES, description="0 = a step; N: over N cycles")
    at_cycle: Cycle | None = None

    @model_validator(mode="after")
    def _consistent(self) -> "TransientIn":
        if self.valves is not None and len(set(self.valves)) != len(self.valves):
            raise ValueError("valves: each valve at most once")
        if self.kind == "mode":
            if (self.preset is None) == (self.strategy is None):
                raise ValueError("a mode transient needs exactly one of preset or strategy")
            if self.value is not None:
                raise ValueError("a mode transient takes no value")
            return self
        if self.preset is not None or self.strategy is not None:
            raise ValueError(f"a {self.kind} transient takes no preset or strategy")
        if self.valves is None:
            raise ValueError(f"a {self.kind} transient needs valves")
        if self.value is None:
            raise ValueError(f"a {self.kind} transient needs a value ({'mm' if self.kind == 'lift' else 'deg'})")
        if self.kind == "lift" and not 0 < self.value <= ACTUATOR_TRAVEL_MM:
            raise ValueError(f"lift value must be in (0, {ACTUATOR_TRAVEL_MM:g}] mm, got {self.value:g}")
        if self.kind != "lift" and not -CYCLE_DEG < self.value < CYCLE_DEG:
            raise ValueError(f"{self.kind} value must be within +-{CYCLE_DEG:g} deg, got {self.value:g}")
        return self

    def to_wire(self) -> dict:
        args: dict[str, Any] = {"kind": self.kind, "valves": None if self.valves is None else list(self.valves),
                                "ramp_cycles": self.ramp_cycles, "at_cycle": self.at_cycle}
        if self.kind == "mode":
            args["strategy"] = _wire_strategy(self.preset, self.strategy)
        else:
            args["value"] = self.value
        return args


class TransientOut(_Out):
    """A transient as the controller planned it."""

    id: int = Field(description="its id (DELETE /transients/{id})")
    kind: TransientKind
    valves: list[ValveName] = Field(description="the valves it changes")
    value: float | None = Field(description="lift: mm; duration, phase: deg; mode: null")
    strategy: str | None = Field(description="mode: the target strategy's name; null otherwise")
    ramp_cycles: int = Field(description="0: a step; N: spread over N cycles")
    first_cycle: int = Field(description="the first cycle it changes")
    last_cycle: int = Field(description="the cycle from which the target holds")
    cycles: list[int] = Field(description="the cycle(s) it takes effect: first_cycle..last_cycle")
    requested_at: int = Field(description="the cycle running when it was requested")
    state: TransientState


class TransientsOut(_Out):
    pending: list[TransientOut] = Field(description="not started or running, in id order")
    past: list[TransientOut] = Field(description="done or cancelled, oldest first (the last 200)")
    truncated: bool = Field(False, description="the oldest past ones were left out to fit one controller reply")


# ---------------------------------------------------------------------------------------- rig, cycles
class PendingOut(_Out):
    cycle: int = Field(description="the cycle it takes effect")
    strategy: StrategyOut


class ModelsInForceOut(_Out):
    """The design models the controller runs on (a reload swaps them at a cycle boundary)."""

    cycle: int = Field(description="the cycle since which these models are in force (1: since the start)")
    sources: dict[ValveName, str] = Field(description="per valve, where its model came from: `linearisation` "
                                                      "(the built-in emulator's) or what `ffva identify` wrote")
    q_cutoff_hz: float | None = Field(description="the q cut-off of their learning laws")
    pending_cycle: int | None = Field(description="a reload scheduled for this cycle, not yet in force")


class ModelCheckOut(_Out):
    """A valve's check of the plant against its design model, on every segment."""

    discrepancy: float | None = Field(description="the last segment's discrepancy from the design model (relative;"
                                                  " null: none measured yet)")
    bound: float = Field(description="the discrepancy over which a segment counts towards model_mismatch")
    mismatch: bool = Field(description="in model_mismatch: the valve learns nothing until the plant fits again")


class PendingImportOut(_Out):
    cycle: int = Field(description="the first cycle that plays them")
    memories: list[str] = Field(description="the keys imported")


class PendingResetOut(_Out):
    cycle: int = Field(description="the first cycle without them")
    kinds: list[LearnedKind] = Field(description="memories, integrators, or both")
    valves: list[ValveName]


class TimingStatsOut(_Out):
    """The spread of a run of timings over a window (null figures: none in it)."""

    median: float | None
    p99: float | None
    max: float | None
    n: int = Field(description="how many timings")


class LoopTimingOut(_Out):
    """The controller loop's timings over the last status period (about a second)."""

    tick_latency_us: TimingStatsOut = Field(description="sample arrival to command sent, us")
    compute_us: TimingStatsOut = Field(description="the tick's own computation, us")


class ControllerCountersOut(_Out):
    """The controller's counters since it started."""

    ticks: int = Field(description="samples answered with a command")
    cycles: int = Field(description="engine cycles completed")
    segments_learned: int = Field(description="ramp segments whose memory was updated")
    segments_not_learned: int = Field(description="segments not learned from: the valve in model_mismatch")
    missed_openings: int = Field(description="events whose opening was not started in time")
    resyncs: int = Field(description="crank tracker resynchronisations")
    internal_errors: int = Field(description="ticks that failed internally (the valves were sent to their seats)")
    learned_resets: int = Field(description="learned-state resets applied (DELETE /memories, /integrators, /learned)")
    late_ticks_tolerated: int = Field(description="real time: late ticks (an old prediction or none played) learned"
                                      " through, in runs no longer than 2 ms")
    rollbacks: int = Field(description="memories the learning guard rolled back to their best")
    memories_frozen: int = Field(description="memories the guard gave up on (zeroed, not learned again)")
    memories_dropped: int = Field(description="memories dropped as implausible for new design models")
    memory_imports: int = Field(description="memory imports applied (PUT /memories)")
    first_memories_played: int = Field(description="segments that started from a memory offered for a shape the"
                                       " valve had not run (learned on the twin of the rig)")
    first_integrators_played: int = Field(description="events armed from a lift-dwell level offered for a lift"
                                          " their valve had not learned one at (the twin of the rig)")
    lift_levels_recalled: int = Field(description="events armed back at a lift they ran before from the lift-dwell"
                                      " level they ended it with (their integrator since learned at another lift)")
    samples: int = Field(description="samples received")
    unanswered: int = Field(description="samples stepped but not answered: newer ones had come while they"
                            " waited (real time, behind a stall); the newest is answered, with its horizon")
    malformed: int = Field(description="sample payloads that did not decode")
    stale: int = Field(description="samples not newer than the last")
    ahead: int = Field(description="samples more than 50 ticks ahead")
    gaps: int = Field(description="seq gaps")
    stalls: int = Field(description="times the samples stopped")
    restarts: int = Field(description="a new sample source (a restarted plant), taken after 3 successive samples")
    jumps: int = Field(description="seq jumps taken as a new sequence")
    rpc_requests: int
    rpc_errors: int
    telemetry_dropped: int = Field(description="cycles whose traces had no free buffer, or (starved for tens of"
                                   " seconds) whose summary the telemetry queue had no room for")
    summaries_published: int = Field(description="cycle summaries published")
    first_offers: int = Field(0, description="scheduled changes offered first memories (`ffva controller --twin`)")
    first_offers_late: int = Field(0, description="offers made after their change's cycle before had started: the"
                                   " twin's runs were not in (real time, or lockstep past --twin-wait-ms)")
    first_offers_refused: int = Field(0, description="offers the controller refused as implausible for its models")
    first_offers_skipped: int = Field(0, description="offers not made: the design models are no longer those the"
                                      " twin learns with, or the twin was not ready within 8 cycles of the change")
    twin_runs: int = Field(0, description="strategies learned on the twin of the rig")
    twin_runs_failed: int = Field(0, description="twin runs that failed (their offers are not made)")


class RigOut(_Out):
    """The rig as the controller runs it."""

    rig: str = Field(description="the rig's name (its zenoh keys: ffva/<rig>/...)")
    valves: list[ValveName] = Field(description="the valves, in the order every per-valve list uses")
    state: ControllerState
    fs_hz: float = Field(description="the control rate, Hz")
    tick_rate_hz: float = Field(description="ticks a second over the last status period")
    seq: int | None = Field(description="the latest sample's seq (null: none yet)")
    time_s: float | None = Field(description="the latest sample's plant time, s (null: none yet)")
    cycle: int = Field(description="the current engine cycle (0 before the first)")
    rpm: float | None = Field(description="the controller's speed estimate (null: crank not tracked yet)")
    strategy: StrategyOut = Field(description="the strategy of the current cycle")
    pending: list[PendingOut] = Field(description="the strategies scheduled for later cycles (the first 16;"
                                                  " GET /strategy/schedule lists them all with their source)")
    pending_more: int = Field(0, description="scheduled strategies beyond those in `pending`")
    modes: dict[ValveName, ControlMode] = Field(description="per valve, its control mode now")
    faults: list[str] = Field(description="the faults in force (controller, valves, learning; sample_gap)")
    learning_frozen: bool = Field(description="no valve (or not every valve) learns now: a fault, or learning off")
    memories: int = Field(description="learned memories held")
    memory_digest: str = Field(description="fingerprint of every memory: changes when and only when one does")
    models: ModelsInForceOut = Field(description="the design models in force (POST /models/reload)")
    model_checks: dict[ValveName, ModelCheckOut] = Field(
        description="per valve: the last segment's discrepancy from its design model, the bound, in model_mismatch")
    pending_imports: list[PendingImportOut] = Field(description="memory imports to be taken at a cycle boundary")
    pending_resets: list[PendingResetOut] = Field(
        description="learned state to be forgotten at a cycle boundary (DELETE /memories, /integrators, /learned)")
    counters: ControllerCountersOut
    timing: LoopTimingOut


class ValveCycleOut(_Out):
    """One valve's figures of a cycle. Null when the valve had none, and all null when it did not track."""

    valid: bool = Field(description="false: the valve did not track in this cycle (a seating fault:"
                                    " lvdt_out_of_range, lvdt_stuck, lift_above_piston_envelope; or an event of its"
                                    " strategy not run), and every figure is null, not a measurement")
    max_abs_error_mm: float | None = Field(description="largest |desired - measured| lift, mm")
    rms_error_mm: float | None = Field(description="rms of desired - measured over the cycle, mm")
    peak_lift_mm: float | None = Field(description="highest measured lift, mm")
    open_error_deg: float | None = Field(description="measured minus desired opening angle, crank deg")
    close_error_deg: float | None = Field(description="measured minus desired closing angle, crank deg")
    seat_velocity_m_s: float | None = Field(description="velocity as the valve reached its seat, m/s")


class CycleTransientOut(_Out):
    """A transient with a step in the cycle."""

    id: int
    kind: TransientKind
    valves: list[ValveName]
    first_cycle: int
    last_cycle: int


class CycleSummaryOut(_Out):
    """One engine cycle's tracking figures (the controller's summary, as on zenoh)."""

    cycle: int
    ticks: int = Field(description="control ticks in the cycle")
    rpm_mean: float | None = Field(description="mean speed over the cycle, rpm")
    strategy: str | None = Field(description="the name of the cycle's strategy")
    faults: list[str] = Field(description="faults seen in the cycle")
    valves: dict[ValveName, ValveCycleOut]
    not_run_before: int = Field(0, description="cycles just before this one that the controller did not run (its"
                                " samples stopped for longer than a cycle: they have no summary)")
    transients: list[CycleTransientOut] = Field([], description="the transients with a step in the cycle")


class CyclesOut(_Out):
    cycles: list[CycleSummaryOut] = Field(description="oldest first")
    last: int = Field(description="how many are given")
    truncated: bool = Field(False, description="the oldest were left out to fit one controller reply")


# ---------------------------------------------------------------------------------------- traces
class ValveTraceOut(BaseModel):
    desired_mm: list[float | None]
    measured_mm: list[float | None] = Field(description="the LVDT reading")
    command_v: list[float | None] = Field(description="the servo-valve command")
    mode: list[int] = Field(description="0 seat, 1 opening, 2 lift, 3 closing")


class CycleTraceOut(BaseModel):
    cycle: int
    ticks: int = Field(description="ticks in the whole cycle")
    stride: int = Field(description="every stride-th tick of the cycle is given")
    time_s: list[float | None]
    crank_deg: list[float | None] = Field(description="the controller's crank angle, 0-720 deg")
    valves: dict[ValveName, ValveTraceOut]


class TracesOut(BaseModel):
    cycles: list[CycleTraceOut] = Field(description="whole cycles, oldest first")
    modes: list[ControlMode] = Field(description="the names of the mode codes, code order")
    kept: int = Field(description="how many whole cycles the API keeps")


# ---------------------------------------------------------------------------------------- emulator
Rpm = Annotated[float, Field(gt=0, le=100_000, allow_inf_nan=False)]
Breakpoint = Annotated[list[float], Field(min_length=2, max_length=2, description="[cycle, rpm]")]


class SpeedPut(_In):
    """A constant speed {"rpm": x}, or a schedule {"breakpoints": [[cycle, rpm], ...]} (cycles since the
    emulator started, strictly increasing, linear in between, constant outside). The emulator refuses
    a speed outside the rig's range (RigLimits.rpm_min..rpm_max, 600..3000 rpm) as invalid (422), the
    message naming the range; this request never forces one."""

    rpm: Rpm | None = None
    breakpoints: list[Breakpoint] | None = Field(None, min_length=1, max_length=64)

    @model_validator(mode="after")
    def _one(self) -> "SpeedPut":
        if (self.rpm is None) == (self.breakpoints is None):
            raise ValueError("give exactly one of rpm or breakpoints")
        if self.breakpoints is not None:
            for i, (cycle, rpm) in enumerate(self.breakpoints):
                if not (math.isfinite(cycle) and math.isfinite(rpm)) or cycle < 0 or rpm <= 0:
                    raise ValueError(f"breakpoint {i}: need a cycle >= 0 and a positive rpm, got [{cycle:g}, {rpm:g}]")
            cycles = [c for c, _ in self.breakpoints]
            if any(b <= a for a, b in zip(cycles, cycles[1:])):
                raise ValueError("breakpoint cycles must be strictly increasing")
        return self

    def to_wire(self) -> dict:
        if self.rpm is not None:
            return {"breakpoints": [[1.0, self.rpm]]}
        return {"breakpoints": [[float(c), float(r)] for c, r in self.breakpoints]}


FourBools = Annotated[list[bool], Field(min_length=len(VALVE_NAMES), max_length=len(VALVE_NAMES))]
Offset = Annotated[float, Field(ge=-20.0, le=20.0, allow_inf_nan=False)]
FourOffsets = Annotated[list[Offset], Field(min_length=len(VALVE_NAMES), max_length=len(VALVE_NAMES))]


class FaultsPut(_In):
    """Injected plant faults; the ones given change, the others stay. Lists are in valve order
    (intake_front, intake_rear, exhaust_front, exhaust_rear)."""

    drop_sample_frac: float | None = Field(None, ge=0, le=1, allow_inf_nan=False)
    drop_command_frac: float | None = Field(None, ge=0, le=1, allow_inf_nan=False)
    lvdt_stuck: FourBools | None = None
    lvdt_offset_mm: FourOffsets | None = None
    supply_sag_bar: float | None = Field(None, ge=0, le=150, allow_inf_nan=False)

    @model_validator(mode="after")
    def _some(self) -> "FaultsPut":
        if not self.to_wire():
            raise ValueError(f"give at least one of {', '.join(type(self).model_fields)}")
        return self

    def to_wire(self) -> dict:
        return self.model_dump(exclude_none=True)


class AgeTicksOut(_Out):
    p50: int
    p99: int
    max: int = Field(description="63 stands for 63 or more")


class CommandHorizonOut(_Out):
    """The ticks the plant applied so far, by where their command came from (lockstep: every one on time)."""

    on_time: int = Field(description="the tick's own command came in time")
    from_horizon: int = Field(description="an earlier message's prediction for it was played")
    uncovered: int = Field(description="nothing covered it: the last command held")
    age_ticks: AgeTicksOut = Field(description="ticks between a command's own tick and the tick it was played at")


class FaultSettingsOut(_Out):
    """The injected faults as the plant has them (lists in valve order)."""

    drop_sample_frac: float
    drop_command_frac: float
    lvdt_stuck: list[bool]
    lvdt_offset_mm: list[float]
    supply_sag_bar: float


class SpeedScheduleOut(_Out):
    breakpoints: list[list[float]] = Field(description="[[cycle, rpm], ...]: linear in between, constant outside")


class ControllerLostOut(_Out):
    count: int = Field(description="how often the plant found the controller gone (lockstep)")
    reason: str | None = Field(description="why, the last time: timeout (no command for the controller timeout) or"
                                           " liveliness (its token was dropped); null: never")
    active: bool = Field(description="the plant runs without commands now")


class EmulatorOut(_Out):
    """The emulator's state (its status fields, wire.PLANT_STATUS_FIELDS, and the true piston positions)."""

    rig: str
    mode: EmulatorMode
    running: bool = Field(description="false while it stops")
    fs_hz: float = Field(description="the plant's tick rate, Hz")
    ticks: int = Field(description="plant steps so far")
    time_s: float = Field(description="plant time of the latest sample, s")
    tick_rate_hz: float = Field(description="achieved over the last status period (wall clock)")
    deadline_misses: int = Field(description="published samples whose command did not arrive in time")
    overruns: int = Field(description="realtime: fell more than 1 ms behind the wall clock and re-anchored")
    samples_published: int
    samples_dropped: int = Field(description="fault injection")
    commands_received: int = Field(description="valid commands, any seq")
    commands_applied: int = Field(description="handed to the plant in time")
    command_horizon: CommandHorizonOut
    commands_late: int = Field(description="the seq of a published sample whose deadline had passed")
    commands_stale: int = Field(description="duplicates and seqs of no published sample")
    commands_malformed: int = Field(description="payloads that failed to decode")
    commands_dropped: int = Field(description="fault injection, inside the plant")
    watchdog_active: bool
    watchdog_trips: int
    faults: list[str] = Field(description="the fault flags of the latest sample")
    fault_settings: FaultSettingsOut
    speed: SpeedScheduleOut
    command_rtt_us: TimingStatsOut = Field(description="sample put to command arrival, us, since the last status")
    controller_lost: ControllerLostOut
    engine_cycle: float | None = Field(None, description="the engine cycle now, in the cycles the speed schedule's"
                                       " breakpoints count (1.0 at the emulator's start, fractional within a cycle)")
    true_position_mm: list[float] = Field(description="the pistons' true positions, mm, in valve order (the LVDT"
                                                      " reads them with its offset and noise)")


# ---------------------------------------------------------------------------------------- models
class ModelsReloadIn(_In):
    """Reload the design models from the controller's data dir (models/<valve>.json, as `ffva identify`
    writes them), swapped in from at_cycle (default: the next cycle)."""

    at_cycle: Cycle | None = None


class ModelInfoOut(_Out):
    source: str = Field(description="`linearisation` (the built-in emulator's) or what `ffva identify` wrote")
    delay_ticks: int = Field(description="the model's input delay, ticks")
    a_order: int = Field(description="the order of its denominator")
    b_order: int = Field(description="the order of its numerator")
    operating_lift_mm: float = Field(description="the lift it was identified (or linearised) at, mm")


class ModelsReloadOut(_Out):
    cycle: int = Field(description="the cycle from which the reloaded models are in force")
    directory: str = Field(description="the controller's models directory they were read from")
    q_cutoff_hz: float | None = Field(description="the q cut-off their learning laws use: the one `ffva identify`"
                                                  " chose for them (identification.json), else the configured one")
    models: dict[ValveName, ModelInfoOut]


# ---------------------------------------------------------------------------------------- learned state
class LearnedResetOut(_Out):
    cycle: int = Field(description="the first cycle without the learned state named: it is forgotten at the"
                                   " boundary before it")
    kinds: list[LearnedKind] = Field(description="memories (the learned corrections), integrators (the dwell"
                                                 " regulators'), or both")
    valves: list[ValveName]


_MEMORY_KEY = ("valve/event/direction/ramp_ticks/lift_decimm, e.g. intake_front/0/open/41/40: the ramp segment"
               " (open or close) of that event, its ramp length in ticks and its lift in 0.1 mm")


class MemoryBankIn(_In):
    schema_: Literal[MEMORY_SCHEMA] = Field(alias="schema", description="the memory bank's format")  # type: ignore[valid-type]
    memories: dict[str, list[float]] = Field(min_length=1, description="per key (" + _MEMORY_KEY + "): the"
                                             " correction, one value per segment tick, per mm of ramp amplitude")


class MemoryBankOut(_Out):
    schema_: str = Field(alias="schema", description="the memory bank's format, as memory.json holds it")
    memories: dict[str, list[float]] = Field(description="per key (" + _MEMORY_KEY + "): the learned correction,"
                                             " one value per segment tick, per mm of ramp amplitude")
    cycle: int = Field(description="the cycle the controller was in when it read them")


class MemoryImportOut(_Out):
    cycle: int = Field(description="the first cycle that plays the imported memories: they are taken at the"
                                   " boundary before it")
    memories: list[str] = Field(description="the keys imported")


# ---------------------------------------------------------------------------------------- recordings
TriggerOn = _words("TriggerOn", TRIGGER_KINDS, "now: the first tick of the first whole cycle the recorder receives"
                   " after arming (start only); manual: POST /recordings/{id}/trigger; transient: the first tick of the cycle a transient starts in; fault:"
                   " the first tick a named fault is set; threshold: the first tick a channel crosses a level.")
RecordingState = _words("RecordingState", ("armed", "recording", "done", "stopped", "failed"),
                        "armed: waiting for its start trigger; recording: a take running; done: every take taken;"
                        " stopped: by hand (or the API stopped); failed: the recorder failed (error says why).")
TakeState = _words("TakeState", ("written", "failed"), "written: its .mf4 can be downloaded; failed: error says why.")


class TriggerIn(_In):
    """What starts (or stops) a take; the fields besides `on` belong to one kind each."""

    on: TriggerOn
    kind: TransientKind | None = Field(None, description="transient: the kind that fires it (null: any)")
    faults: list[str] | None = Field(None, min_length=1, max_length=64,
                                     description="fault: the fault names that fire it (null: any); the controller's"
                                                 " (crank_resync, intake_front:lvdt_out_of_range, ...) or the rig's"
                                                 " with 'plant:' (plant:lvdt_offset, ...)")
    channel: str | None = Field(None, max_length=64, description="threshold: crank_deg, rpm or <valve>.<desired_mm |"
                                                                 " measured_mm | error_mm | command_v>")
    above: float | None = Field(None, allow_inf_nan=False, description="threshold: fires when it rises above this")
    below: float | None = Field(None, allow_inf_nan=False, description="threshold: fires when it falls below this")
    abs: bool | None = Field(None, description="threshold: on the channel's magnitude (default false)")


class RecordingIn(_In):
    """A recording to arm: takes from pre_s before the start trigger to post_s after the stop trigger (or
    after the start without one), at most duration_s after the start, repeat times, each cut at max_bytes."""

    name: str | None = Field(None, max_length=64)
    start: TriggerIn
    stop: TriggerIn | None = None
    pre_s: float | None = Field(None, allow_inf_nan=False, description=f"0..{MAX_PRE_S:g} s (default 0)")
    post_s: float | None = Field(None, allow_inf_nan=False, description="s (default 1)")
    duration_s: float | None = Field(None, allow_inf_nan=False, description="s: a take's longest (default none)")
    repeat: int | None = Field(None, description=f"takes, 1..{MAX_REPEAT} (default 1)")
    max_bytes: int | None = Field(None, description=f"a take's size bound (default {DEFAULT_MAX_BYTES})")

    def to_spec(self) -> dict:
        """The spec as ffva_service.recording.spec takes it (what was left out, left out)."""
        out = self.model_dump(mode="json", exclude_none=True)
        for name in ("start", "stop"):
            if name in out:
                out[name] = {k: v for k, v in out[name].items() if v is not None}
        return out


class TriggerOut(_Out):
    on: TriggerOn
    kind: TransientKind | None = None
    faults: list[str] | None = None
    channel: str | None = None
    above: float | None = None
    below: float | None = None
    abs: bool | None = None


class RecordingSpecOut(_Out):
    name: str | None
    start: TriggerOut
    stop: TriggerOut | None
    pre_s: float
    post_s: float
    duration_s: float | None
    repeat: int
    max_bytes: int


class TakeOut(_Out):
    take: int = Field(description="1, 2, ... of the recording's repeat")
    state: TakeState
    file: str | None = Field(description="the .mf4's name in the recordings directory (GET .../file?take=N)")
    bytes: int
    ticks: int = Field(description="samples in its tick group: one per control tick")
    first_seq: int
    last_seq: int
    trigger_seq: int = Field(description="the tick its start trigger fired at")
    stop_seq: int | None = Field(description="the tick its stop trigger fired at")
    pre_s: float = Field(description="recorded before the trigger: the spec's pre_s, less if the take started"
                                     " before the pre-trigger buffer had filled (or right after the last take)")
    start_time_s: float
    end_time_s: float
    duration_s: float
    cut: str | None = Field(description="size: cut at max_bytes; stopped: by hand")
    gaps: int = Field(description="jumps in the tick numbers (ticks the telemetry did not bring)")
    missing_ticks: int
    events: int
    cycles: int = Field(description="cycle summaries in its cycle group")
    error: str | None


class RecordingOut(_Out):
    id: int
    name: str | None
    state: RecordingState
    spec: RecordingSpecOut
    created_at: str
    fs_hz: float
    takes: list[TakeOut]
    takes_done: int
    writing: int = Field(description="takes finished but not yet written")
    take_ticks: int = Field(description="ticks of the take running so far")
    take_s: float
    buffered_s: float = Field(description="what the pre-trigger buffer holds: it fills from arming on, up to 2 s")
    error: str | None


class RecordingsOut(_Out):
    recordings: list[RecordingOut]
    used_bytes: int = Field(description="the .mf4 files' size")
    quota_bytes: int
    telemetry_dropped: int = Field(description="telemetry messages the recorder could not queue (since the API"
                                               " started): the takes show them as gaps")


# ---------------------------------------------------------------------------------------- misc
class HealthOut(BaseModel):
    status: Literal["ok"] = "ok"
    rig: str
    summaries_received: int = Field(description="cycle summaries heard from the controller since start")
    sse_listeners: int


class ViolationOut(BaseModel):
    """Why a request was refused: {field, message} for "validation"; {valve, event, limit, message, value,
    bound, ...} for "invalid" (a strategy the rig cannot run); only what applies is given."""

    model_config = ConfigDict(extra="allow")

    message: str
    field: str | None = Field(None, description="validation: the request field at fault (dotted path)")
    valve: str | None = Field(None, description="invalid: the valve")
    event: int | None = Field(None, description="invalid: the event's index on that valve")
    limit: str | None = Field(None, description="invalid: the limit exceeded (velocity, acceleration,"
                                                " piston_clearance, lift_range, ...)")
    value: float | None = Field(None, description="invalid: the value found")
    bound: float | None = Field(None, description="invalid: the limit's bound")
    rpm: float | None = Field(None, description="invalid: at which speed")
    crank_deg: float | None = Field(None, description="invalid: at which crank angle")


class ErrorDetail(BaseModel):
    code: ErrorCode
    message: str = Field(description="for people: what is wrong, in a line")
    violations: list[ViolationOut] = Field(description="one a field (validation) or a limit (invalid); else empty")


class ErrorResponse(BaseModel):
    """Every error the API answers."""

    error: ErrorDetail

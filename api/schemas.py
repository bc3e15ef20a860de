"""Request and response models (pydantic v2), one per direction.

Requests (…In, …Put, …Patch) are strict and closed: exact types (no "7" for 7), no unknown fields,
valve names and presets from the rig's lists, numbers in their physical range. That is the shape of
a request; whether the rig can run a strategy (speeds, velocity, piston clearance, overlaps) is the
controller's call (its violations come back as 422 "invalid"). Responses (…Out) declare what the API
promises and let further fields the controller adds pass through.
"""
from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ffva_service import profile
from ffva_service.memory import MEMORY_SCHEMA
from ffva_service.rig import CYCLE_DEG, VALVE_NAMES
from ffva_service.strategy import ACTUATOR_TRAVEL_MM, MAX_EVENTS_PER_VALVE, PRESETS, Strategy
from ffva_service.transients import MAX_RAMP_CYCLES

ValveName = Literal[VALVE_NAMES]  # type: ignore[valid-type]
PresetName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]
TransientKind = Literal["lift", "duration", "phase", "mode"]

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

    @model_validator(mode="after")
    def _whole(self) -> "StrategyIn":
        missing = [v for v in VALVE_NAMES if v not in self.valves]
        if missing:
            raise ValueError(f"a strategy gives every valve; missing {', '.join(missing)}")
        Strategy.from_dict(_strategy_dict(self.name, self.valves))  # StrategyError is a ValueError
        return self

    def to_wire(self) -> dict:
        """The normalised strategy (events sorted, angles in range) as the controller takes it."""
        return Strategy.from_dict(_strategy_dict(self.name, self.valves)).to_dict()


def _wire_strategy(preset: str | None, strategy: "str | StrategyIn | None") -> str | dict:
    if preset is not None:
        return preset
    return strategy if isinstance(strategy, str) else strategy.to_wire()


class StrategyPut(_In):
    """Replace the whole strategy: a preset by name, or a full strategy; from at_cycle (default: the next)."""

    preset: PresetName | None = None
    strategy: PresetName | StrategyIn | None = Field(None, description="a full strategy (or a preset name)")
    at_cycle: Cycle | None = None

    @model_validator(mode="after")
    def _one(self) -> "StrategyPut":
        if (self.preset is None) == (self.strategy is None):
            raise ValueError("give exactly one of preset or strategy")
        return self

    def to_wire(self) -> str | dict:
        """A preset's name or the normalised full strategy."""
        return _wire_strategy(self.preset, self.strategy)


class StrategyPatch(_In):
    """Replace the events of some valves (the others keep theirs), from at_cycle (default: the next)."""

    valves: dict[ValveName, EventList] = Field(min_length=1)
    at_cycle: Cycle | None = None

    @model_validator(mode="after")
    def _events(self) -> "StrategyPatch":
        _NO_EVENTS.with_valves(self.to_wire())  # each valve's events well formed (StrategyError is a ValueError)
        return self

    def to_wire(self) -> dict:
        return {v: [e.model_dump() for e in evs] for v, evs in self.valves.items()}


class EventOut(_Out):
    open_deg: float
    close_deg: float
    lift_mm: float
    ramp_ms: float


class StrategyOut(_Out):
    name: str | None = None
    valves: dict[str, list[EventOut]]


class StrategyState(_Out):
    cycle: int | None = Field(None, description="the controller's current engine cycle")
    strategy: StrategyOut


class StrategyChange(BaseModel):
    cycle: int = Field(description="the cycle the change takes effect")
    strategy: StrategyOut = Field(description="the strategy from that cycle on")
    cancelled_transients: list[int | str] = Field(
        [], description="ids of transients from that cycle on that this change replaced")


class PresetOut(BaseModel):
    name: str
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
    strategy: PresetName | StrategyIn | None = Field(None, description="mode: a full strategy or a preset name")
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
    id: int | str
    kind: str
    valves: list[str]
    cycles: list[int] = Field(description="the cycle(s) it takes effect")


class TransientsOut(_Out):
    pending: list[TransientOut]
    past: list[TransientOut]


# ---------------------------------------------------------------------------------------- rig, cycles
class PendingOut(_Out):
    cycle: int
    strategy: StrategyOut


class ModelsInForceOut(_Out):
    """The design models the controller runs on (a reload swaps them at a cycle boundary)."""

    cycle: int = Field(description="the cycle since which these models are in force (1: since the start)")
    sources: dict[ValveName, str] = Field(description="per valve, where its model came from: `linearisation` "
                                                      "(the built-in emulator's) or what `ffva identify` wrote")
    q_cutoff_hz: float | None = Field(None, description="the q cut-off of their learning laws")
    pending_cycle: int | None = Field(None, description="a reload scheduled for this cycle, not yet in force")


class RigOut(_Out):
    rig: str
    valves: list[str]
    cycle: int | None = None
    rpm: float | None = None
    strategy: StrategyOut | None = None
    pending: list[PendingOut] = []
    modes: dict[str, str] = {}
    faults: list[str] = []
    learning_frozen: bool | None = Field(None, description="no valve (or not every valve) learns now: a fault, or learning off")
    memories: int | None = Field(None, description="learned memories held")
    memory_digest: str | None = Field(None, description="fingerprint of every memory: changes when and only when one does")
    models: ModelsInForceOut | None = Field(None, description="the design models in force (POST /models/reload)")
    model_checks: dict[str, dict[str, Any]] = Field({}, description="per valve: the last segment's discrepancy from its"
                                                    " design model, the bound, and whether it is in model_mismatch")
    pending_imports: list[dict[str, Any]] = Field([], description="memory imports to be taken at a cycle boundary:"
                                                  " {cycle, memories (their keys)} each")
    pending_resets: list[dict[str, Any]] = Field([], description="learned state to be forgotten at a cycle boundary"
                                                 " (DELETE /memories, /integrators, /learned): {cycle, kinds, valves}")
    timing: dict[str, Any] | None = None


class ValveCycleOut(_Out):
    """One valve's figures of a cycle. Null when the valve had none, and all null when it did not track."""

    valid: bool | None = Field(None, description="false: the valve did not track in this cycle (a seating fault:"
                               " lvdt_out_of_range, lvdt_stuck, lift_above_piston_envelope; or an event of its"
                               " strategy not run), and every figure is null, not a measurement")
    max_abs_error_mm: float | None = None
    rms_error_mm: float | None = None
    peak_lift_mm: float | None = None
    open_error_deg: float | None = None
    close_error_deg: float | None = None
    seat_velocity_m_s: float | None = None


class CycleSummaryOut(_Out):
    cycle: int
    rpm_mean: float | None = None
    strategy: str | None = None
    faults: list[str] = []
    valves: dict[str, ValveCycleOut] = {}


class CyclesOut(_Out):
    cycles: list[CycleSummaryOut]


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
    modes: list[str] = Field(description="the names of the mode codes")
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


class EmulatorOut(_Out):
    rig: str | None = None
    mode: str | None = None
    running: bool | None = None
    ticks: int | None = None
    time_s: float | None = None
    faults: list[str] = []
    fault_settings: dict[str, Any] = {}
    speed: dict[str, Any] = {}


# ---------------------------------------------------------------------------------------- models
class ModelsReloadIn(_In):
    """Reload the design models from the controller's data dir (models/<valve>.json, as `ffva identify`
    writes them), swapped in from at_cycle (default: the next cycle)."""

    at_cycle: Cycle | None = None


class ModelInfoOut(_Out):
    source: str
    delay_ticks: int
    a_order: int
    b_order: int
    operating_lift_mm: float


class ModelsReloadOut(_Out):
    cycle: int = Field(description="the cycle from which the reloaded models are in force")
    q_cutoff_hz: float | None = Field(None, description="the q cut-off their learning laws use: the one `ffva identify`"
                                                       " chose for them (identification.json), else the configured one")
    models: dict[ValveName, ModelInfoOut]


# ---------------------------------------------------------------------------------------- learned state
LearnedKind = Literal["memories", "integrators"]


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


# ---------------------------------------------------------------------------------------- misc
class HealthOut(BaseModel):
    status: Literal["ok"] = "ok"
    rig: str
    summaries_received: int = Field(description="cycle summaries heard from the controller since start")
    sse_listeners: int


class ErrorDetail(BaseModel):
    code: str = Field(description="bad_request, unauthorized, not_found, conflict, validation, invalid, "
                                  "unavailable, ...")
    message: str
    violations: list[dict[str, Any]] = Field(
        description="invalid: {valve, event, limit, message, value, bound, ...}; validation: {field, message}")


class ErrorResponse(BaseModel):
    error: ErrorDetail

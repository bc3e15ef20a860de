"""Valve strategies: the events of each valve, their JSON form, transient edits, the rig's
feasibility check and the preset strategies.

Crank angle 0 is TDC at the start of the intake stroke, 360 the firing TDC, 720 deg one cycle. An
event is open_deg (the valve leaves the seat: the opening ramp starts), close_deg (back on the seat:
the closing ramp ends), lift_mm (the dwell height) and ramp_ms (the duration of each ramp, fixed in
time; only the lift dwell stretches with speed). See docs/control-method.md.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from ffva_service import profile
from ffva_service.piston import BORE_MM, ROD_MM, STROKE_MM, piston_drop_mm
from ffva_service.rig import CYCLE_DEG, VALVE_NAMES

MAX_EVENTS_PER_VALVE = 3
ACTUATOR_TRAVEL_MM = 34.34  # hydraulic piston travel, stop to stop (plant_emulator/params.py; docs/physics.md)
EVENT_FIELDS = ("open_deg", "close_deg", "lift_mm", "ramp_ms")
LIMIT_NAMES = ("event_count", "lift_range", "ramp_range", "velocity", "acceleration", "event_fit", "overlap",
               "piston_clearance")

PISTON_GRID_DEG = 0.1  # crank-angle step of the piston-clearance check
PISTON_GRID_SPEEDS = 9  # speeds from rpm_min to rpm_max, both included
_REL_TOL = 1e-9  # a value this close to its limit passes


class StrategyError(ValueError):
    """A malformed strategy, or one the rig cannot run (then .violations lists why)."""

    def __init__(self, problem):
        if isinstance(problem, str):
            self.violations: tuple[Violation, ...] = ()
            message = problem
        else:
            self.violations = tuple(problem)
            message = "; ".join(v.message for v in self.violations)
        super().__init__(message)


def _deg_per_ms(rpm: float) -> float:
    return 6.0 * rpm / 1000.0


def _number(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise StrategyError(f"{name} must be a finite number, got {value!r}")
    return float(value)


# ---------------------------------------------------------------------------------------- events
@dataclass(frozen=True)
class ValveEvent:
    """One opening of a valve. Normalised on construction: open_deg in [0, 720), close_deg in
    (open_deg, open_deg + 720); a close_deg given below open_deg means the next cycle."""

    open_deg: float
    close_deg: float
    lift_mm: float
    ramp_ms: float = profile.DEFAULT_RAMP_MS

    def __post_init__(self) -> None:
        open_deg = _number(self.open_deg, "open_deg")
        close_deg = _number(self.close_deg, "close_deg")
        lift_mm = _number(self.lift_mm, "lift_mm")
        ramp_ms = _number(self.ramp_ms, "ramp_ms")
        if lift_mm <= 0:
            raise StrategyError(f"lift_mm must be positive, got {lift_mm:g}")
        if ramp_ms <= 0:
            raise StrategyError(f"ramp_ms must be positive, got {ramp_ms:g}")
        duration = close_deg - open_deg
        if duration == 0:
            raise StrategyError(f"close_deg {close_deg:g} equals open_deg {open_deg:g}")
        if abs(duration) >= CYCLE_DEG:
            raise StrategyError(f"close_deg {close_deg:g} must be less than 720 deg from open_deg {open_deg:g}")
        if duration < 0:
            duration += CYCLE_DEG
        open_deg %= CYCLE_DEG
        if open_deg >= CYCLE_DEG:  # -1e-17 % 720 rounds to 720
            open_deg = 0.0
        object.__setattr__(self, "open_deg", open_deg)
        object.__setattr__(self, "close_deg", open_deg + duration)
        object.__setattr__(self, "lift_mm", lift_mm)
        object.__setattr__(self, "ramp_ms", ramp_ms)

    @property
    def duration_deg(self) -> float:
        return self.close_deg - self.open_deg

    def to_dict(self) -> dict:
        return {"open_deg": self.open_deg, "close_deg": self.close_deg, "lift_mm": self.lift_mm,
                "ramp_ms": self.ramp_ms}


def seat_offset_deg(event: ValveEvent, rpm, seat_level_mm: float):
    """Crank angle from a ramp's start at the seat-dwell level to its crossing of the seat (0 mm)."""
    t0_s = profile.seat_offset_s(event.lift_mm, seat_level_mm, event.ramp_ms * 1e-3)
    return _deg_per_ms(np.asarray(rpm, dtype=float)) * t0_s * 1e3


def ideal_lift_mm(event: ValveEvent, crank_deg, rpm, seat_level_mm: float = 0.0):
    """The event's valve lift (mm) at crank_deg at a constant speed rpm (both array-like, broadcast).

    The piston's ramps run from the seat-dwell level seat_level_mm (at or below the seat) to lift_mm
    and back, each 6 * rpm * ramp_ms / 1000 deg long, timed so that the valve leaves the seat at
    open_deg and is back on it at close_deg; the valve's lift is the part above the seat. Periodic in
    720 deg. Where the ramps would overlap the lift is the lower of the two.
    """
    theta = np.asarray(crank_deg, dtype=float)
    ramp_deg = _deg_per_ms(np.asarray(rpm, dtype=float)) * event.ramp_ms
    offset = seat_offset_deg(event, rpm, seat_level_mm)
    start = event.open_deg - offset
    rel = np.mod(theta - start, CYCLE_DEG)
    span = event.duration_deg + 2 * offset
    # The closing ramp is the opening one mirrored in time: 1 - s(1 - x) = s(x).
    up = profile.unit_ramp(rel / ramp_deg)
    down = profile.unit_ramp((span - rel) / ramp_deg)
    piston = seat_level_mm + (event.lift_mm - seat_level_mm) * np.minimum(up, down)
    return np.maximum(piston, 0.0)


def _event_from_dict(d, where: str) -> ValveEvent:
    if not isinstance(d, Mapping):
        raise StrategyError(f"{where}: must be an object with {', '.join(EVENT_FIELDS)}")
    for key in d:
        if key not in EVENT_FIELDS:
            raise StrategyError(f"{where}: unknown field {key!r}")
    for key in EVENT_FIELDS[:3]:
        if key not in d:
            raise StrategyError(f"{where}: missing {key}")
    try:
        return ValveEvent(**d)
    except StrategyError as exc:
        raise StrategyError(f"{where}: {exc}") from None


def _events_from_list(valve: str, items) -> tuple[ValveEvent, ...]:
    if isinstance(items, (str, bytes, Mapping)) or not isinstance(items, (list, tuple)):
        raise StrategyError(f"{valve}: must be a list of events")
    if len(items) > MAX_EVENTS_PER_VALVE:
        raise StrategyError(f"{valve}: {len(items)} events, at most {MAX_EVENTS_PER_VALVE}")
    return tuple(e if isinstance(e, ValveEvent) else _event_from_dict(e, f"{valve} event {i}")
                 for i, e in enumerate(items))


# ---------------------------------------------------------------------------------------- strategy
@dataclass(frozen=True)
class Strategy:
    """Events for every valve (0..3 each, sorted by open_deg). Immutable; edits return new ones."""

    name: str | None
    valves: Mapping[str, tuple[ValveEvent, ...]]

    def __post_init__(self) -> None:
        if self.name is not None and not isinstance(self.name, str):
            raise StrategyError(f"name must be a string or null, got {self.name!r}")
        if not isinstance(self.valves, Mapping):
            raise StrategyError("valves must be a mapping valve -> events")
        for valve in self.valves:
            if valve not in VALVE_NAMES:
                raise StrategyError(f"valves: unknown valve {valve!r}; valves are {', '.join(VALVE_NAMES)}")
        missing = [v for v in VALVE_NAMES if v not in self.valves]
        if missing:
            raise StrategyError(f"valves: missing {', '.join(missing)}")
        valves = {}
        for valve in VALVE_NAMES:
            events = _events_from_list(valve, self.valves[valve])
            valves[valve] = tuple(sorted(events, key=lambda e: (e.open_deg, e.close_deg)))
        object.__setattr__(self, "valves", MappingProxyType(valves))

    def __hash__(self) -> int:
        return hash((self.name, tuple(self.valves.items())))

    # JSON form
    @classmethod
    def from_dict(cls, d) -> "Strategy":
        """{"name": str | None, "valves": {valve: [{"open_deg", "close_deg", "lift_mm", "ramp_ms"?}]}}, all valves."""
        if not isinstance(d, Mapping):
            raise StrategyError("strategy must be an object with name and valves")
        for key in d:
            if key not in ("name", "valves"):
                raise StrategyError(f"strategy: unknown field {key!r}")
        if "valves" not in d:
            raise StrategyError("strategy: missing valves")
        valves = d["valves"]
        if not isinstance(valves, Mapping):
            raise StrategyError("valves must be an object valve -> list of events")
        for valve in valves:
            if valve not in VALVE_NAMES:
                raise StrategyError(f"valves: unknown valve {valve!r}; valves are {', '.join(VALVE_NAMES)}")
        return cls(d.get("name"), {v: _events_from_list(v, valves[v]) for v in VALVE_NAMES if v in valves})

    def to_dict(self) -> dict:
        return {"name": self.name, "valves": {v: [e.to_dict() for e in evs] for v, evs in self.valves.items()}}

    def with_valves(self, partial) -> "Strategy":
        """A copy with the valves in `partial` ({valve: [event dict or ValveEvent, ...]}) replaced."""
        if not isinstance(partial, Mapping):
            raise StrategyError("valves must be an object valve -> list of events")
        valves = dict(self.valves)
        for valve, items in partial.items():
            if valve not in VALVE_NAMES:
                raise StrategyError(f"valves: unknown valve {valve!r}; valves are {', '.join(VALVE_NAMES)}")
            valves[valve] = _events_from_list(valve, items)
        return Strategy(self.name, valves)

    # transients
    def with_event_changes(self, valves, set: Mapping | None = None, event: int | None = None) -> "Strategy":
        """A copy with the fields in `set` replaced in event `event` (None: every event) of `valves`
        (a valve name or a list of them); the edited valves' events are normalised and re-sorted."""
        changes = {} if set is None else set
        if not isinstance(changes, Mapping):
            raise StrategyError("set must be a mapping field -> value")
        for key in changes:
            if key not in EVENT_FIELDS:
                raise StrategyError(f"unknown event field {key!r}; fields are {', '.join(EVENT_FIELDS)}")
        return self._edit(valves, event, lambda e: dataclasses.replace(e, **changes))

    def with_lift(self, valves, lift_mm: float, event: int | None = None) -> "Strategy":
        return self.with_event_changes(valves, {"lift_mm": lift_mm}, event)

    def with_phase_shift(self, valves, deg: float, event: int | None = None) -> "Strategy":
        """Both edges move by deg: positive retards (later), negative advances."""
        deg = _number(deg, "phase shift")
        return self._edit(valves, event, lambda e: dataclasses.replace(
            e, open_deg=e.open_deg + deg, close_deg=e.close_deg + deg))

    def with_duration_change(self, valves, deg: float, event: int | None = None) -> "Strategy":
        """close_deg moves by deg, open_deg stays."""
        deg = _number(deg, "duration change")

        def change(e: ValveEvent) -> ValveEvent:
            duration = e.duration_deg + deg
            if not 0 < duration < CYCLE_DEG:
                raise StrategyError(f"duration change {deg:g} deg leaves {duration:g} deg, outside (0, 720)")
            return dataclasses.replace(e, close_deg=e.open_deg + duration)

        return self._edit(valves, event, change)

    def _edit(self, valves, event, change) -> "Strategy":
        names = (valves,) if isinstance(valves, str) else tuple(valves) if isinstance(valves, Iterable) else None
        if not names:
            raise StrategyError(f"valves must be a valve name or a list of them, got {valves!r}")
        for valve in names:
            if valve not in VALVE_NAMES:
                raise StrategyError(f"unknown valve {valve!r}; valves are {', '.join(VALVE_NAMES)}")
        if event is not None and (isinstance(event, bool) or not isinstance(event, int)):
            raise StrategyError(f"event must be an event index or None, got {event!r}")
        new = dict(self.valves)
        for valve in dict.fromkeys(names):
            events = list(new[valve])
            if event is not None and not 0 <= event < len(events):
                raise StrategyError(f"{valve} has no event {event} (it has {len(events)})")
            for i in range(len(events)) if event is None else (event,):
                try:
                    events[i] = change(events[i])
                except StrategyError as exc:
                    raise StrategyError(f"{valve} event {i}: {exc}") from None
            new[valve] = tuple(events)
        return Strategy(self.name, new)


# ---------------------------------------------------------------------------------------- rig limits
@dataclass(frozen=True)
class RigLimits:
    """What the rig can run, over its whole speed range."""

    rpm_min: float = 600.0
    rpm_max: float = 3000.0
    max_velocity_m_s: float = 3.0
    max_acceleration_m_s2: float = 2000.0
    min_lift_mm: float = 0.5
    max_lift_mm: float = 12.0  # usable valve stroke; the actuator travels ACTUATOR_TRAVEL_MM
    min_ramp_ms: float = 1.0
    max_ramp_ms: float = 20.0
    flat_pre_ms: float = profile.DEFAULT_FLAT_PRE_MS
    flat_post_ms: float = profile.DEFAULT_FLAT_POST_MS
    min_seat_dwell_ms: float = 0.0  # seat time between one event's closing segment and the next's opening one
    max_events_per_valve: int = MAX_EVENTS_PER_VALVE
    bore_mm: float = BORE_MM  # not used by the checks; kept with the geometry it belongs to
    stroke_mm: float = STROKE_MM
    rod_mm: float = ROD_MM
    # Valve-to-piston distance at TDC along the valve axis, valve closed (the valve pockets in the
    # piston crown). 7 mm: at rpm_min a 5.6 ms ramp spans only 20 deg, so a valve opening 6 deg before
    # TDC is near full lift 14 deg after it, where the piston has dropped only 1.9 mm; 7 mm lets that
    # overlap (si-conventional, 7 mm lift) run and still rejects lifts of 6.5 mm or more held at TDC.
    # With shallow pockets si-conventional runs only at higher speeds (seat level -0.1 mm): 1.5 mm
    # pockets from about 2020 rpm, 3 mm from about 1530 rpm.
    # The piston's level in the seat dwell: below the valve seat, so the valve spring holds the valve
    # firmly seated and the piston meets the valve on the ramps. The ramps start (end) that much
    # before open_deg (after close_deg), which the overlap and piston checks count.
    seat_level_mm: float = -0.1
    intake_clearance_at_tdc_mm: float = 7.0
    exhaust_clearance_at_tdc_mm: float = 7.0
    valve_inclination_deg: float = 20.0  # valve axis from the cylinder axis
    piston_margin_mm: float = 0.5

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "max_events_per_valve":
                if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_EVENTS_PER_VALVE:
                    raise ValueError(f"max_events_per_valve must be an integer in 0..{MAX_EVENTS_PER_VALVE}, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise ValueError(f"{f.name} must be a finite number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        checks = (
            (0 < self.rpm_min < self.rpm_max, "rpm_min < rpm_max, both positive"),
            (self.max_velocity_m_s > 0, "max_velocity_m_s > 0"),
            (self.max_acceleration_m_s2 > 0, "max_acceleration_m_s2 > 0"),
            (0 < self.min_lift_mm < self.max_lift_mm <= ACTUATOR_TRAVEL_MM,
             f"0 < min_lift_mm < max_lift_mm <= {ACTUATOR_TRAVEL_MM:g} (the actuator travel)"),
            (0 < self.min_ramp_ms <= self.max_ramp_ms, "0 < min_ramp_ms <= max_ramp_ms"),
            (self.flat_pre_ms >= 0 and self.flat_post_ms >= 0, "flat_pre_ms, flat_post_ms >= 0"),
            (self.min_seat_dwell_ms >= 0, "min_seat_dwell_ms >= 0"),
            (self.bore_mm > 0 and self.rod_mm > self.stroke_mm / 2 > 0, "bore_mm > 0 and rod_mm > stroke_mm / 2 > 0"),
            (self.intake_clearance_at_tdc_mm >= 0 and self.exhaust_clearance_at_tdc_mm >= 0,
             "clearances at TDC >= 0"),
            (0 <= self.valve_inclination_deg < 90, "0 <= valve_inclination_deg < 90"),
            (self.piston_margin_mm >= 0, "piston_margin_mm >= 0"),
            (-2.0 <= self.seat_level_mm <= 0, "-2 <= seat_level_mm <= 0"),
        )
        for ok, rule in checks:
            if not ok:
                raise ValueError(f"rig limits: need {rule}")

    def clearance_mm(self, valve: str, crank_deg):
        """Valve-to-piston distance along the valve axis (mm) at crank_deg, valve closed."""
        if valve not in VALVE_NAMES:
            raise ValueError(f"unknown valve {valve!r}; valves are {', '.join(VALVE_NAMES)}")
        at_tdc = self.intake_clearance_at_tdc_mm if valve.startswith("intake") else self.exhaust_clearance_at_tdc_mm
        drop = piston_drop_mm(crank_deg, self.stroke_mm, self.rod_mm)
        return at_tdc + drop * math.cos(math.radians(self.valve_inclination_deg))

    @property
    def speeds_rpm(self) -> np.ndarray:
        """The speeds the piston check samples: rpm_min to rpm_max, both included."""
        return np.linspace(self.rpm_min, self.rpm_max, PISTON_GRID_SPEEDS)


@functools.lru_cache(maxsize=16)
def _allowed_lift(limits: RigLimits, valve: str) -> tuple[np.ndarray, np.ndarray]:
    """The crank-angle grid over one cycle and the highest lift allowed at each of its angles."""
    grid = np.arange(0.0, CYCLE_DEG, PISTON_GRID_DEG)
    allowed = limits.clearance_mm(valve, grid) - limits.piston_margin_mm
    grid.flags.writeable = False
    allowed.flags.writeable = False
    return grid, allowed


# ---------------------------------------------------------------------------------------- validation
@dataclass(frozen=True)
class Violation:
    """One broken limit. value is what the event has, bound the limit it breaks (same units);
    rpm and crank_deg say where, when the limit depends on them."""

    valve: str
    event: int | None  # None: the valve as a whole (event_count)
    limit: str  # one of LIMIT_NAMES
    message: str
    value: float
    bound: float
    rpm: float | None = None
    crank_deg: float | None = None

    def __str__(self) -> str:
        return self.message


def _over(value: float, bound: float) -> bool:
    return value > bound + _REL_TOL * max(1.0, abs(bound))


def _event_violations(valve: str, i: int, e: ValveEvent, limits: RigLimits) -> list[Violation]:
    out = []
    at = f"{valve} event {i}"
    if e.lift_mm < limits.min_lift_mm or e.lift_mm > limits.max_lift_mm:
        bound = limits.min_lift_mm if e.lift_mm < limits.min_lift_mm else limits.max_lift_mm
        out.append(Violation(valve, i, "lift_range", f"{at}: lift {e.lift_mm:g} mm outside "
                             f"{limits.min_lift_mm:g}..{limits.max_lift_mm:g} mm", e.lift_mm, bound))
    if e.ramp_ms < limits.min_ramp_ms or e.ramp_ms > limits.max_ramp_ms:
        bound = limits.min_ramp_ms if e.ramp_ms < limits.min_ramp_ms else limits.max_ramp_ms
        out.append(Violation(valve, i, "ramp_range", f"{at}: ramp {e.ramp_ms:g} ms outside "
                             f"{limits.min_ramp_ms:g}..{limits.max_ramp_ms:g} ms", e.ramp_ms, bound))
    how = f"(lift {e.lift_mm:g} mm over a {e.ramp_ms:g} ms ramp)"
    if limits.min_ramp_ms <= e.ramp_ms <= limits.max_ramp_ms:  # else reported above; peaks of a 1e-300 ms ramp overflow
        v = profile.ramp_velocity_peak_m_s(e.lift_mm, e.ramp_ms)
        if _over(v, limits.max_velocity_m_s):
            out.append(Violation(valve, i, "velocity", f"{at}: peak velocity {v:.2f} m/s exceeds "
                                 f"{limits.max_velocity_m_s:g} m/s {how}", v, limits.max_velocity_m_s))
        a = profile.ramp_acceleration_peak_m_s2(e.lift_mm, e.ramp_ms)
        if _over(a, limits.max_acceleration_m_s2):
            out.append(Violation(valve, i, "acceleration", f"{at}: peak acceleration {a:.0f} m/s^2 exceeds "
                                 f"{limits.max_acceleration_m_s2:g} m/s^2 {how}", a, limits.max_acceleration_m_s2))
    # The opening segment must end before the closing one starts; angles grow with speed.
    flats_ms = limits.flat_pre_ms + limits.flat_post_ms
    need = (2 * e.ramp_ms + flats_ms) * _deg_per_ms(limits.rpm_max)
    if _over(need, e.duration_deg):
        out.append(Violation(valve, i, "event_fit", f"{at}: does not fit at {limits.rpm_max:g} rpm: "
                             f"{e.duration_deg:g} deg needs at least {need:.1f} deg for two {e.ramp_ms:g} ms ramps "
                             f"and {flats_ms:g} ms of flat ends", e.duration_deg, need, rpm=limits.rpm_max))
    return out


def _overlap_violations(valve: str, events: tuple[ValveEvent, ...], limits: RigLimits) -> list[Violation]:
    """Between each closing segment and the next opening one (the first event of the next cycle
    after the last), at rpm_max."""
    out = []
    flats_ms = limits.flat_post_ms + limits.flat_pre_ms
    for i, e in enumerate(events):
        j = (i + 1) % len(events)
        next_open = events[j].open_deg + (CYCLE_DEG if j <= i else 0.0)
        gap = next_open - e.close_deg
        # Below the seat the closing ramp ends after close_deg and the next opening starts before open_deg.
        below_seat = float(seat_offset_deg(e, limits.rpm_max, limits.seat_level_mm)
                           + seat_offset_deg(events[j], limits.rpm_max, limits.seat_level_mm))
        need = (flats_ms + limits.min_seat_dwell_ms) * _deg_per_ms(limits.rpm_max) + below_seat
        if _over(need, gap):
            other = "its next cycle" if j == i else f"event {j}" + (" of the next cycle" if j < i else "")
            seat = f" and {limits.min_seat_dwell_ms:g} ms of seat dwell" if limits.min_seat_dwell_ms else ""
            out.append(Violation(valve, i, "overlap", f"{valve} event {i}: overlaps {other} at {limits.rpm_max:g} rpm: "
                                 f"{gap:g} deg from close_deg {e.close_deg:g} to open_deg {next_open:g} needs at least "
                                 f"{need:.1f} deg for {flats_ms:g} ms of flat ends{seat}"
                                 + (f" and {below_seat:.1f} deg of ramp below the seat" if below_seat else ""),
                                 gap, need, rpm=limits.rpm_max))
    return out


def _piston_violation(valve: str, i: int, e: ValveEvent, limits: RigLimits) -> Violation | None:
    """The worst point of lift above clearance - margin, over the angle grid and the speed grid."""
    grid, allowed = _allowed_lift(limits, valve)
    near = allowed < e.lift_mm  # elsewhere no lift of this event can reach
    if not near.any():
        return None
    theta, allowed = grid[near], allowed[near]
    speeds = limits.speeds_rpm
    excess = ideal_lift_mm(e, theta[None, :], speeds[:, None], limits.seat_level_mm) - allowed[None, :]
    k, m = np.unravel_index(int(np.argmax(excess)), excess.shape)
    if excess[k, m] <= _REL_TOL:
        return None
    lift = float(excess[k, m] + allowed[m])
    clearance = float(allowed[m]) + limits.piston_margin_mm
    crank = e.open_deg + (float(theta[m]) - e.open_deg) % CYCLE_DEG
    rpm = float(speeds[k])
    where = f"{valve} event {i}: lift {lift:.2f} mm at {crank:.1f} deg and {rpm:g} rpm"
    if lift >= clearance:
        message = f"{where} hits the piston (clearance {clearance:.2f} mm, margin {limits.piston_margin_mm:g} mm)"
    else:
        message = f"{where} is within {limits.piston_margin_mm:g} mm of the piston (clearance {clearance:.2f} mm)"
    return Violation(valve, i, "piston_clearance", message, lift, float(allowed[m]), rpm=rpm, crank_deg=crank)


def validate(strategy: Strategy, limits: RigLimits = RigLimits()) -> list[Violation]:
    """Every limit the strategy breaks anywhere in limits.rpm_min..rpm_max; empty when it can run."""
    out: list[Violation] = []
    for valve, events in strategy.valves.items():
        if len(events) > limits.max_events_per_valve:
            out.append(Violation(valve, None, "event_count", f"{valve}: {len(events)} events, the rig allows at most "
                                 f"{limits.max_events_per_valve}", float(len(events)), float(limits.max_events_per_valve)))
        for i, e in enumerate(events):
            out += _event_violations(valve, i, e, limits)
        if events:
            out += _overlap_violations(valve, events, limits)
        for i, e in enumerate(events):
            v = _piston_violation(valve, i, e, limits)
            if v is not None:
                out.append(v)
    return out


def check(strategy: Strategy, limits: RigLimits = RigLimits()) -> Strategy:
    """The strategy, or StrategyError(violations) when validate finds any."""
    violations = validate(strategy, limits)
    if violations:
        raise StrategyError(violations)
    return strategy


# ---------------------------------------------------------------------------------------- presets
def _paired(name: str, intake: list[tuple], exhaust: list[tuple]) -> Strategy:
    """Front and rear valves of each pair get the same events, given as (open, close, lift, ramp)."""
    i = tuple(ValveEvent(*e) for e in intake)
    x = tuple(ValveEvent(*e) for e in exhaust)
    return Strategy(name, {"intake_front": i, "intake_rear": i, "exhaust_front": x, "exhaust_rear": x})


# (open_deg, close_deg, lift_mm, ramp_ms). Ramps: 2.1875 lift / ramp <= 3 m/s and 7.5132 lift / ramp^2
# <= 2000 m/s^2 with a few percent to spare; at 3000 rpm a ms costs 18 deg.
PRESETS: Mapping[str, Strategy] = MappingProxyType({s.name: s for s in (
    _paired("si-conventional", intake=[(714, 954, 7.0, 5.6)], exhaust=[(486, 726, 7.0, 5.6)]),
    _paired("si-eivc", intake=[(720, 910, 4.0, 4.1)], exhaust=[(465, 720, 8.0, 6.0)]),
    _paired("hcci-recompression", intake=[(770, 960, 4.0, 4.1)], exhaust=[(480, 670, 4.0, 4.1)]),
    _paired("hcci-rebreathing", intake=[(720, 950, 6.0, 5.0)], exhaust=[(478, 702, 6.5, 5.15), (47, 217, 3.0, 3.5)]),
)})


def preset(name: str) -> Strategy:
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise StrategyError(f"unknown preset {name!r}; presets are {', '.join(PRESETS)}") from None

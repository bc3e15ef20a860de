"""A recording's specification: what starts it, what ends it, how much before and after, how often.

A spec is data (JSON over REST, `ffva record`'s options):

    {"name": "lift step",                        # optional: letters, digits, " _.-", at most 64
     "start": TRIGGER,                           # what starts a take
     "stop": TRIGGER | null,                     # what ends it (null: post_s after the start)
     "pre_s": 0.5,                               # kept from before the start trigger, 0..MAX_PRE_S
     "post_s": 1.0,                              # recorded after the stop trigger (or after the start)
     "duration_s": null,                         # a take ends at most this long after its start trigger
     "repeat": 1,                                # takes, one after the other, 1..MAX_REPEAT
     "max_bytes": 200000000}                     # a take reaching it is cut there (and says so)

TRIGGER is one of
    {"on": "now"}                                the first tick of the first whole cycle the recorder gets
                                                 (within about a cycle of arming; start only)
    {"on": "manual"}                             POST /recordings/{id}/trigger (or `ffva record` Enter)
    {"on": "transient", "kind": "lift" | "duration" | "phase" | "mode" | null (any)}
                                                 the first tick of the cycle a transient starts in
    {"on": "fault", "faults": [name, ...] | null (any)}
                                                 the first tick a named fault is set that the tick before
                                                 had not: the controller's fault names
                                                 ("intake_front:lvdt_out_of_range", "crank_resync") or
                                                 the rig's, prefixed "plant:" ("plant:lvdt_offset")
    {"on": "threshold", "channel": CHANNEL, "above": x | "below": x, "abs": false}
                                                 the first tick the channel (its magnitude with abs) is
                                                 above (below) x where the tick before was not

CHANNEL is a per-tick channel of the recording with a number: "crank_deg", "rpm", or
"<valve>.<desired_mm | measured_mm | error_mm | command_v>" (error_mm = desired - measured).

`spec_from_json` parses and validates (RecordingSpecError with the reason, naming the field);
`RecordingSpec.to_json` gives it back in the same form.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

from ffva_service.controller import CFAULT_NAMES, LFAULT_NAMES, LFAULT_SHIFT
from ffva_service import control_kernel as K
from ffva_service.rig import FAULT_NAMES, VALVE_NAMES
from ffva_service.transients import KINDS as TRANSIENT_KINDS

MAX_PRE_S = 2.0  # the pre-trigger buffer the recorder keeps
MAX_POST_S = 600.0
MAX_DURATION_S = 600.0
MAX_REPEAT = 100
DEFAULT_MAX_BYTES = 200_000_000
MIN_MAX_BYTES = 10_000
MAX_MAX_BYTES = 2_000_000_000

SHARED_CHANNELS = {"crank_deg": "deg", "rpm": "rpm"}  # per-tick channels a threshold may watch, and their units
VALVE_CHANNELS = {"desired_mm": "mm", "measured_mm": "mm", "error_mm": "mm", "command_v": "V"}
THRESHOLD_CHANNELS = (*SHARED_CHANNELS, *(f"{v}.{c}" for v in VALVE_NAMES for c in VALVE_CHANNELS))
TRIGGER_KINDS = ("now", "manual", "transient", "fault", "threshold")
SPEC_KEYS = {"name", "start", "stop", "pre_s", "post_s", "duration_s", "repeat", "max_bytes"}
TRIGGER_KEYS = {"now": {"on"}, "manual": {"on"}, "transient": {"on", "kind"}, "fault": {"on", "faults"},
                "threshold": {"on", "channel", "above", "below", "abs"}}
_NAME = re.compile(r"[A-Za-z0-9 _.\-]{1,64}")


class RecordingSpecError(ValueError):
    """A recording spec that cannot be armed; the message names the field and the reason."""


def _controller_fault_bits() -> dict[str, int]:
    bits = dict((name, bit) for bit, name in CFAULT_NAMES.items())
    for i, valve in enumerate(VALVE_NAMES):
        for bit, name in K.VFAULT_NAMES.items():
            bits[f"{valve}:{name}"] = bit << K.valve_fault_shift(i)
        for bit, name in LFAULT_NAMES.items():
            bits[f"{valve}:{name}"] = bit << (LFAULT_SHIFT + 2 * i)
    return bits


CONTROLLER_FAULT_BITS = _controller_fault_bits()  # name -> bit of the trace's "faults" word
PLANT_FAULT_BITS = {f"plant:{name}": bit for bit, name in FAULT_NAMES.items()}  # of its "plant_faults" word
FAULT_TRIGGER_NAMES = (*CONTROLLER_FAULT_BITS, *PLANT_FAULT_BITS)


@dataclass(frozen=True)
class Trigger:
    on: str
    kind: str | None = None  # transient
    faults: tuple[str, ...] | None = None  # fault: None, any
    channel: str | None = None  # threshold
    above: float | None = None
    below: float | None = None
    magnitude: bool = False  # threshold on |channel|

    @property
    def fault_masks(self) -> tuple[int, int]:
        """(controller fault bits, plant fault bits) the fault trigger watches."""
        if self.faults is None:
            return 0xFFFF_FFFF, 0xFFFF_FFFF
        return (sum(CONTROLLER_FAULT_BITS.get(n, 0) for n in self.faults),
                sum(PLANT_FAULT_BITS.get(n, 0) for n in self.faults))

    def describe(self) -> str:
        if self.on == "transient":
            return f"a {self.kind} transient" if self.kind else "a transient"
        if self.on == "fault":
            return "a fault" if self.faults is None else "fault " + " or ".join(self.faults)
        if self.on == "threshold":
            name = f"|{self.channel}|" if self.magnitude else self.channel
            return f"{name} > {self.above:g}" if self.above is not None else f"{name} < {self.below:g}"
        return {"now": "the next tick", "manual": "a manual trigger"}[self.on]

    def to_json(self) -> dict:
        out: dict = {"on": self.on}
        if self.on == "transient":
            out["kind"] = self.kind
        elif self.on == "fault":
            out["faults"] = None if self.faults is None else list(self.faults)
        elif self.on == "threshold":
            out["channel"] = self.channel
            out["above" if self.above is not None else "below"] = self.above if self.above is not None else self.below
            out["abs"] = self.magnitude
        return out


@dataclass(frozen=True)
class RecordingSpec:
    start: Trigger
    stop: Trigger | None = None
    pre_s: float = 0.0
    post_s: float = 1.0
    duration_s: float | None = None
    repeat: int = 1
    max_bytes: int = DEFAULT_MAX_BYTES
    name: str | None = None

    def to_json(self) -> dict:
        return {"name": self.name, "start": self.start.to_json(),
                "stop": None if self.stop is None else self.stop.to_json(), "pre_s": self.pre_s,
                "post_s": self.post_s, "duration_s": self.duration_s, "repeat": self.repeat,
                "max_bytes": self.max_bytes}


def _number(value, field: str, lo: float, hi: float) -> float:
    if type(value) not in (int, float) or not math.isfinite(value):
        raise RecordingSpecError(f"{field}: must be a number, got {value!r}"[:200])
    if not lo <= value <= hi:
        raise RecordingSpecError(f"{field}: must be within {lo:g}..{hi:g} s, got {value:g}")
    return float(value)


def trigger_from_json(data, field: str, *, start: bool) -> Trigger:
    if type(data) is not dict:
        raise RecordingSpecError(f"{field}: must be an object with 'on', got {data!r}"[:200])
    on = data.get("on")
    if on not in TRIGGER_KINDS:
        raise RecordingSpecError(f"{field}.on: must be one of {', '.join(TRIGGER_KINDS)}, got {on!r}"[:200])
    if on == "now" and not start:
        raise RecordingSpecError(f"{field}.on: 'now' starts a take, it cannot stop one")
    unknown = sorted(set(data) - TRIGGER_KEYS[on])
    if unknown:
        raise RecordingSpecError(f"{field}: unknown field(s) {', '.join(map(repr, unknown))} for on={on!r};"
                                 f" it takes {', '.join(sorted(TRIGGER_KEYS[on]))}"[:300])
    if on == "transient":
        kind = data.get("kind")
        if kind is not None and kind not in TRANSIENT_KINDS:
            raise RecordingSpecError(f"{field}.kind: must be one of {', '.join(TRANSIENT_KINDS)} or null, got"
                                     f" {kind!r}"[:200])
        return Trigger(on, kind=kind)
    if on == "fault":
        faults = data.get("faults")
        if faults is None:
            return Trigger(on)
        if type(faults) is not list or not faults or not all(type(n) is str for n in faults):
            raise RecordingSpecError(f"{field}.faults: must be a non-empty list of fault names or null")
        unknown = [n for n in faults if n not in CONTROLLER_FAULT_BITS and n not in PLANT_FAULT_BITS]
        if unknown:
            raise RecordingSpecError(f"{field}.faults: unknown fault {unknown[0]!r}; faults are the controller's"
                                     f" (for example crank_resync, intake_front:lvdt_out_of_range) and the rig's"
                                     f" with 'plant:' ({', '.join(PLANT_FAULT_BITS)})"[:400])
        return Trigger(on, faults=tuple(dict.fromkeys(faults)))
    if on == "threshold":
        channel = data.get("channel")
        if channel not in THRESHOLD_CHANNELS:
            raise RecordingSpecError(f"{field}.channel: unknown channel {channel!r}; channels are"
                                     f" {', '.join(SHARED_CHANNELS)} and <valve>.<{' | '.join(VALVE_CHANNELS)}>"
                                     f" for the valves {', '.join(VALVE_NAMES)}"[:400])
        if ("above" in data) == ("below" in data):
            raise RecordingSpecError(f"{field}: give exactly one of 'above' and 'below'")
        level_field = "above" if "above" in data else "below"
        level = data[level_field]
        if type(level) not in (int, float) or not math.isfinite(level):
            raise RecordingSpecError(f"{field}.{level_field}: must be a finite number, got {level!r}"[:200])
        magnitude = data.get("abs", False)
        if type(magnitude) is not bool:
            raise RecordingSpecError(f"{field}.abs: must be true or false")
        if magnitude and level_field == "below" and level <= 0:
            raise RecordingSpecError(f"{field}.below: |{channel}| is never below {level:g}")
        return Trigger(on, channel=channel, magnitude=magnitude,
                       above=float(level) if level_field == "above" else None,
                       below=float(level) if level_field == "below" else None)
    return Trigger(on)


def spec_from_json(data) -> RecordingSpec:
    """A recording spec from its JSON form, validated (RecordingSpecError)."""
    if type(data) is not dict:
        raise RecordingSpecError("a recording spec must be an object")
    unknown = sorted(set(data) - SPEC_KEYS)
    if unknown:
        raise RecordingSpecError(f"unknown field(s) {', '.join(map(repr, unknown))}; a spec takes"
                                 f" {', '.join(sorted(SPEC_KEYS))}"[:300])
    if "start" not in data:
        raise RecordingSpecError("start: required (a trigger, for example {\"on\": \"now\"})")
    start = trigger_from_json(data["start"], "start", start=True)
    stop = None if data.get("stop") is None else trigger_from_json(data["stop"], "stop", start=False)
    pre_s = data.get("pre_s", 0.0)
    if type(pre_s) in (int, float) and math.isfinite(pre_s) and pre_s > MAX_PRE_S:
        raise RecordingSpecError(f"pre_s: at most {MAX_PRE_S:g} s (the pre-trigger buffer), got {pre_s:g}")
    pre_s = _number(pre_s, "pre_s", 0.0, MAX_PRE_S)
    post_s = _number(data.get("post_s", 1.0), "post_s", 0.0, MAX_POST_S)
    duration_s = data.get("duration_s")
    if duration_s is not None:
        duration_s = _number(duration_s, "duration_s", 0.0, MAX_DURATION_S)
        if duration_s <= 0.0:
            raise RecordingSpecError("duration_s: must be more than 0 s (or null)")
    if stop is None and post_s <= 0.0 and duration_s is None:
        raise RecordingSpecError("post_s: with no stop trigger and no duration_s, a take needs post_s > 0")
    if start.on == "now" and pre_s > 0.0:
        raise RecordingSpecError("pre_s: a take started 'now' has no pre-trigger (the buffer before arming is not"
                                 " the recording's); use 0")
    repeat = data.get("repeat", 1)
    if type(repeat) is not int or not 1 <= repeat <= MAX_REPEAT:
        raise RecordingSpecError(f"repeat: must be an integer 1..{MAX_REPEAT}, got {repeat!r}"[:200])
    if start.on == "now" and repeat != 1:
        raise RecordingSpecError("repeat: a take started 'now' happens once; use 1")
    max_bytes = data.get("max_bytes", DEFAULT_MAX_BYTES)
    if type(max_bytes) is not int or not MIN_MAX_BYTES <= max_bytes <= MAX_MAX_BYTES:
        raise RecordingSpecError(f"max_bytes: must be an integer {MIN_MAX_BYTES}..{MAX_MAX_BYTES}, got"
                                 f" {max_bytes!r}"[:200])
    name = data.get("name")
    if name is not None and (type(name) is not str or not _NAME.fullmatch(name)):
        raise RecordingSpecError("name: 1-64 letters, digits, spaces or _.- (or null)")
    return RecordingSpec(start=start, stop=stop, pre_s=pre_s, post_s=post_s, duration_s=duration_s, repeat=repeat,
                         max_bytes=max_bytes, name=name)

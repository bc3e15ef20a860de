"""The recorder: per-tick data of the live loop in, finished takes out; pure and steppable.

It is fed the controller's telemetry one engine cycle at a time (`feed(CycleData)`, every tick of the
cycle as columns, and the cycle's summary when there is one), in cycle order, as the telemetry comes
(each cycle's ticks arrive when the cycle ends). It keeps the last pre_s seconds of ticks (whole cycles) as
the pre-trigger buffer, finds the start trigger at its tick, keeps every tick from pre_s before it to the
end of the take (the stop trigger's tick + post_s, or the start + post_s, at most start + duration_s,
cut at the size bound), and hands the take out whole: columns, the cycle summaries of its cycles and
its events (triggers, transients, strategy changes, faults, gaps, a cut). Then it arms again until
`repeat` takes are done.

Ticks are counted by their sample number (seq), not by time: a take of post_s at fs_hz is exactly
round(post_s * fs_hz) ticks after its trigger tick; a seq that jumps is a gap (ticks the controller
did not send: dropped telemetry or samples that stopped), kept as an event, never filled in.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ffva_service.controller import fault_names
from ffva_service.recording.spec import RecordingSpec, Trigger
from ffva_service.rig import VALVE_NAMES
from ffva_service.rig import fault_names as plant_fault_names

SHARED_COLUMNS = {"time_s": "<f8", "crank_deg": "<f4", "rpm": "<f4", "seq": "<u8", "faults": "<u4",
                  "plant_faults": "<u4"}
VALVE_COLUMNS = {"desired_mm": "<f4", "measured_mm": "<f4", "error_mm": "<f4", "command_v": "<f4", "mode": "|u1"}
COLUMNS = {**SHARED_COLUMNS, **{f"{v}.{c}": t for v in VALVE_NAMES for c, t in VALVE_COLUMNS.items()}}
BYTES_PER_TICK = sum(np.dtype(t).itemsize for t in COLUMNS.values())  # of the file's tick group


@dataclass
class CycleData:
    """One engine cycle's ticks: columns maps every COLUMNS name but the error_mm ones to arrays of the
    same length; summary is the controller's cycle summary (None if it did not come)."""

    cycle: int
    columns: dict[str, np.ndarray]
    summary: dict | None = None

    @property
    def ticks(self) -> int:
        return len(self.columns["seq"])


@dataclass(frozen=True)
class TakeEvent:
    seq: int
    time_s: float
    name: str  # trigger_start, trigger_stop, transient, strategy, fault, gap, cut, pre_short
    comment: str


@dataclass
class Take:
    """A finished take: `columns` (COLUMNS, one value per tick recorded), the cycle summaries whose cycle
    ended inside it (each with "time_s", the time of the cycle's last tick), its events in time order."""

    index: int  # 1, 2, ... of the spec's repeat
    columns: dict[str, np.ndarray]
    summaries: list[dict]
    events: list[TakeEvent]
    trigger_seq: int
    stop_seq: int | None  # the stop trigger's tick, None if the take had none (or was stopped by hand)
    cut: str | None  # why the take ended before its end: "size" (max_bytes), "stopped" (by hand)
    gaps: int  # seq jumps inside the take
    missing_ticks: int

    @property
    def ticks(self) -> int:
        return len(self.columns["seq"])

    @property
    def bytes(self) -> int:
        return self.ticks * BYTES_PER_TICK


class _Edges:
    """A trigger's firing ticks in one cycle's data: the rising edges of its condition, the edge state
    carried from the previous cycle (no edge on the very first tick seen)."""

    def __init__(self, trigger: Trigger) -> None:
        self.trigger = trigger
        self.previous = None  # the condition (threshold) or fault words (fault) of the last tick seen
        self.masks = trigger.fault_masks if trigger.on == "fault" else (0, 0)

    def firing(self, data: CycleData) -> np.ndarray:
        """The indices (into the cycle's ticks) at which the trigger fires."""
        t = self.trigger
        if t.on == "threshold":
            values = data.columns[t.channel].astype(np.float64)
            if t.magnitude:
                values = np.abs(values)
            cond = values > t.above if t.above is not None else values < t.below
            prev = np.empty_like(cond)
            prev[0] = cond[0] if self.previous is None else self.previous
            prev[1:] = cond[:-1]
            self.previous = bool(cond[-1])
            return np.flatnonzero(cond & ~prev)
        if t.on == "fault":
            words = []
            for name, mask in (("faults", self.masks[0]), ("plant_faults", self.masks[1])):
                w = data.columns[name].astype(np.uint64) & np.uint64(mask)
                words.append(w)
            w = words[0] | (words[1] << np.uint64(32))
            prev = np.empty_like(w)
            prev[0] = w[0] if self.previous is None else self.previous
            prev[1:] = w[:-1]
            self.previous = int(w[-1])
            return np.flatnonzero(w & ~prev)
        return np.empty(0, dtype=np.int64)


def _transients_started(summary: dict | None, kind: str | None) -> list[dict]:
    if not summary:
        return []
    return [t for t in summary.get("transients", ()) if t.get("first_cycle") == summary["cycle"]
            and (kind is None or t.get("kind") == kind)]


class Recorder:
    """One armed recording spec over the telemetry stream. States: armed (waiting for the start trigger),
    recording (a take running), done (every take written), stopped (by hand)."""

    def __init__(self, spec: RecordingSpec, fs_hz: float) -> None:
        if not (math.isfinite(fs_hz) and fs_hz > 0):
            raise ValueError(f"fs_hz must be positive, got {fs_hz!r}")
        self.spec = spec
        self.fs_hz = float(fs_hz)
        self.pre_ticks = round(spec.pre_s * fs_hz)
        self.post_ticks = round(spec.post_s * fs_hz)
        self.duration_ticks = None if spec.duration_s is None else max(1, round(spec.duration_s * fs_hz))
        self.max_ticks = max(1, spec.max_bytes // BYTES_PER_TICK)
        self.state = "armed"
        self.takes_done = 0
        self.last_seq: int | None = None  # the newest tick fed
        self._ring: deque[tuple[CycleData, list[TakeEvent]]] = deque()  # the pre-trigger buffer: cycles, events
        self._ring_ticks = 0
        self._keep_ticks = self.pre_ticks  # whole cycles, the oldest dropped while the rest still hold pre_s
        self._start_edges = _Edges(spec.start)
        self._stop_edges = _Edges(spec.stop) if spec.stop is not None else None
        self._manual_start: int | None = None  # the seq from which a manual start trigger fires
        self._manual_stop: int | None = None
        self._take: _TakeBuilder | None = None
        self._not_before = 0  # the next take's first tick is after the last one's end
        self._last_strategy: str | None = None
        self._last_faults: tuple[int, int] | None = None

    # ------------------------------------------------------------------ inputs
    @property
    def take_ticks(self) -> int:
        return 0 if self._take is None else self._take.ticks

    @property
    def buffered_s(self) -> float:
        """How much the pre-trigger buffer holds (it fills from the recorder's first cycle on: a take that
        starts before it holds pre_s has a shorter pre-trigger, and its "pre_short" event says so)."""
        return min(self._ring_ticks, self._keep_ticks) / self.fs_hz

    def manual_trigger(self) -> str:
        """A manual trigger now: the start (if armed on "manual") or the stop (if recording with a manual
        stop) fires at the first tick after the newest one fed. Returns "start" or "stop"; ValueError if
        the recording waits for no manual trigger."""
        after = 0 if self.last_seq is None else self.last_seq + 1
        if self.state == "armed" and self.spec.start.on == "manual":
            self._manual_start = after
            return "start"
        if self.state == "recording" and self.spec.stop is not None and self.spec.stop.on == "manual":
            self._manual_stop = after
            return "stop"
        raise ValueError(f"a recording {self.state} waits for no manual trigger (start on {self.spec.start.on!r},"
                         f" stop on {self.spec.stop.on if self.spec.stop else None!r})")

    def stop(self) -> Take | None:
        """End now: the take running is finished with what it has (cut "stopped"); nothing more is taken."""
        take = None
        if self._take is not None and self._take.ticks:
            take = self._take.finish(cut="stopped")
            self.takes_done += 1
        self._take = None
        self.state = "stopped"
        return take

    def feed(self, data: CycleData) -> list[Take]:
        """One cycle of ticks (in order); the takes this finished."""
        if self.state in ("done", "stopped") or data.ticks == 0:
            return []
        columns = data.columns
        for valve in VALVE_NAMES:
            if f"{valve}.error_mm" not in columns:
                columns[f"{valve}.error_mm"] = (columns[f"{valve}.desired_mm"].astype(np.float32)
                                                - columns[f"{valve}.measured_mm"].astype(np.float32))
        seq = columns["seq"]
        if self.last_seq is not None and int(seq[0]) <= self.last_seq:
            return []  # a cycle already seen (or a restarted controller's: its seq starts again)
        events = self._cycle_events(data)
        finished: list[Take] = []
        start_fire = self._start_edges.firing(data)
        stop_fire = self._stop_edges.firing(data) if self._stop_edges is not None else np.empty(0, np.int64)
        i = 0
        n = data.ticks
        while i < n and self.state not in ("done", "stopped"):
            if self._take is None:
                k = self._start_index(data, start_fire, i)
                if k is None:
                    break
                self._take = _TakeBuilder(self, self.takes_done + 1, data, k)
                self._manual_start = None
                self.state = "recording"
                i = max(i, int(np.searchsorted(seq, self._take.first_seq)))  # its pre-trigger ticks in this cycle
            take = self._take
            end = take.end_index(data, stop_fire, i)
            take.add(data, i, n if end is None else end + 1, events)
            if end is None and not take.truncated:
                break
            finished.append(take.finish(cut="size" if take.truncated else None))
            self.takes_done += 1
            self._not_before = int(take.last_seq) + 1
            self._take = None
            self._manual_stop = None
            self.state = "done" if self.takes_done >= self.spec.repeat else "armed"
            i = int(np.searchsorted(seq, self._not_before))
        self._remember(data, events)
        self.last_seq = int(seq[-1])
        return finished

    # ------------------------------------------------------------------ helpers
    def _start_index(self, data: CycleData, fire: np.ndarray, i: int) -> int | None:
        """The index >= i at which the start trigger fires in this cycle, or None."""
        seq = data.columns["seq"]
        lo = max(i, int(np.searchsorted(seq, self._not_before)))
        if lo >= data.ticks:
            return None
        on = self.spec.start.on
        if on == "now":
            return lo
        if on == "manual":
            if self._manual_start is None:
                return None
            k = max(lo, int(np.searchsorted(seq, self._manual_start)))
            return k if k < data.ticks else None
        if on == "transient":
            return lo if lo == 0 and _transients_started(data.summary, self.spec.start.kind) else None
        later = fire[fire >= lo]
        return int(later[0]) if later.size else None

    def _cycle_events(self, data: CycleData) -> list[TakeEvent]:
        """The events of this cycle at their ticks: transients starting, a strategy change, faults set."""
        seq, time_s = data.columns["seq"], data.columns["time_s"]
        out = []
        summary = data.summary
        if summary is not None:
            for t in _transients_started(summary, None):
                out.append(TakeEvent(int(seq[0]), float(time_s[0]), "transient",
                                     f"transient {t.get('id')} ({t.get('kind')}) starts in cycle {summary['cycle']}"))
            strategy = summary.get("strategy")
            if strategy is not None and self._last_strategy is not None and strategy != self._last_strategy:
                out.append(TakeEvent(int(seq[0]), float(time_s[0]), "strategy",
                                     f"strategy {strategy} from cycle {summary['cycle']} (was {self._last_strategy})"))
            if strategy is not None:
                self._last_strategy = strategy
        words = np.stack([data.columns["faults"].astype(np.int64), data.columns["plant_faults"].astype(np.int64)])
        prev = np.empty_like(words)
        prev[:, 0] = words[:, 0] if self._last_faults is None else self._last_faults
        prev[:, 1:] = words[:, :-1]
        for k in np.flatnonzero(((words & ~prev) != 0).any(axis=0)):
            new_c, new_p = int(words[0, k] & ~prev[0, k]), int(words[1, k] & ~prev[1, k])
            names = fault_names(new_c) + [f"plant:{n}" for n in plant_fault_names(new_p)]
            out.append(TakeEvent(int(seq[k]), float(time_s[k]), "fault", "fault set: " + ", ".join(names)))
        self._last_faults = (int(words[0, -1]), int(words[1, -1]))
        return out

    def _remember(self, data: CycleData, events: list[TakeEvent]) -> None:
        self._ring.append((data, events))
        self._ring_ticks += data.ticks
        while self._ring and self._ring_ticks - self._ring[0][0].ticks >= self._keep_ticks:
            self._ring_ticks -= self._ring.popleft()[0].ticks


@dataclass
class _TakeBuilder:
    recorder: Recorder
    index: int
    data: CycleData  # the cycle of the start trigger
    k: int  # its index there
    chunks: list[dict] = field(default_factory=list)
    summaries: list[dict] = field(default_factory=list)
    events: list[TakeEvent] = field(default_factory=list)
    ticks: int = 0
    last_seq: int = -1
    stop_seq: int | None = None
    end_seq: int | None = None
    gaps: int = 0
    missing: int = 0
    truncated: bool = False  # the size bound cut it

    def __post_init__(self) -> None:
        r = self.recorder
        seq = self.data.columns["seq"]
        self.trigger_seq = int(seq[self.k])
        first = max(self.trigger_seq - r.pre_ticks, r._not_before)
        what = r.spec.start.describe()
        self.events.append(TakeEvent(self.trigger_seq, float(self.data.columns["time_s"][self.k]), "trigger_start",
                                     f"take {self.index} starts on {what}"))
        if r.spec.stop is None:
            self.end_seq = self.trigger_seq + max(r.post_ticks, 1) - 1
        if r.duration_ticks is not None:
            cap = self.trigger_seq + r.duration_ticks - 1
            self.end_seq = cap if self.end_seq is None else min(self.end_seq, cap)
        self.first_seq = first
        held = [int(old.columns["seq"][0]) for old, _ in r._ring] + [int(seq[0])]
        if r.pre_ticks and min(held) > first and r._not_before < min(held):
            got = self.trigger_seq - min(held)
            self.events.append(TakeEvent(self.trigger_seq, float(self.data.columns["time_s"][self.k]), "pre_short",
                                         f"take {self.index}: {got / r.fs_hz:.4f} s before the trigger of the"
                                         f" {r.spec.pre_s:g} s asked (the pre-trigger buffer was still filling)"))
        for old, events in r._ring:  # the pre-trigger ticks from the buffer (the rest come from this cycle)
            lo = int(np.searchsorted(old.columns["seq"], first))
            if lo < old.ticks:
                self.add(old, lo, old.ticks, events)

    def end_index(self, data: CycleData, stop_fire: np.ndarray, i: int) -> int | None:
        """The index >= i of this cycle's tick that ends the take, or None (it goes on)."""
        r = self.recorder
        seq = data.columns["seq"]
        if self.end_seq is None or self.stop_seq is None:  # a stop trigger not yet seen
            after = max(i, int(np.searchsorted(seq, self.trigger_seq + 1)))
            k = None
            if r.spec.stop is not None and self.stop_seq is None:
                if r.spec.stop.on == "manual":
                    if r._manual_stop is not None:
                        k = max(after, int(np.searchsorted(seq, r._manual_stop)))
                        k = k if k < data.ticks else None
                elif r.spec.stop.on == "transient":
                    k = after if after == 0 and _transients_started(data.summary, r.spec.stop.kind) else None
                else:
                    later = stop_fire[stop_fire >= after]
                    k = int(later[0]) if later.size else None
            if k is not None:
                self.stop_seq = int(seq[k])
                self.events.append(TakeEvent(self.stop_seq, float(data.columns["time_s"][k]), "trigger_stop",
                                             f"take {self.index} stops on {r.spec.stop.describe()}"))
                end = self.stop_seq + r.post_ticks
                self.end_seq = end if self.end_seq is None else min(self.end_seq, end)
        if self.end_seq is None or int(seq[-1]) < self.end_seq:
            return None
        k = int(np.searchsorted(seq, self.end_seq, side="right")) - 1
        return max(k, i - 1)  # i - 1: the end fell in a gap before this cycle's ticks

    def add(self, data: CycleData, lo: int, hi: int, events: list[TakeEvent]) -> None:
        """Ticks lo..hi-1 of a cycle, and its events and summary that fall inside them."""
        r = self.recorder
        room = r.max_ticks - self.ticks
        if hi - lo > room:
            hi, self.truncated = lo + max(0, room), True
        if hi <= lo:
            return
        seq = data.columns["seq"]
        if self.last_seq >= 0 and int(seq[lo]) != self.last_seq + 1:
            self.gaps += 1
            self.missing += int(seq[lo]) - self.last_seq - 1
            self.events.append(TakeEvent(int(seq[lo]), float(data.columns["time_s"][lo]), "gap",
                                         f"{int(seq[lo]) - self.last_seq - 1} ticks missing before this one"))
        self.chunks.append({name: data.columns[name][lo:hi] for name in COLUMNS})
        self.ticks += hi - lo
        self.last_seq = int(seq[hi - 1])
        first, last = int(seq[lo]), int(seq[hi - 1])
        self.events.extend(e for e in events if first <= e.seq <= last)
        if data.summary is not None and hi == data.ticks:
            self.summaries.append({**data.summary, "time_s": float(data.columns["time_s"][-1])})

    def finish(self, cut: str | None) -> Take:
        r = self.recorder
        if cut == "size":
            self.events.append(TakeEvent(self.last_seq, float(self.chunks[-1]["time_s"][-1]), "cut",
                                         f"take {self.index} cut at max_bytes = {r.spec.max_bytes}"))
        elif cut == "stopped":
            self.events.append(TakeEvent(self.last_seq, float(self.chunks[-1]["time_s"][-1]), "cut",
                                         f"take {self.index} stopped by hand"))
        columns = {name: np.concatenate([c[name] for c in self.chunks]).astype(dtype, copy=False)
                   for name, dtype in COLUMNS.items()}
        events = sorted(self.events, key=lambda e: (e.seq, e.name))
        return Take(self.index, columns, self.summaries, events, self.trigger_seq, self.stop_seq, cut, self.gaps,
                    self.missing)

"""The controller's per-tick traces as the API hears them: the last few whole cycles, for GET /traces.

The controller publishes, each engine cycle and valve, the ticks of that cycle (time, crank angle,
desired and measured lift, command, control mode) on controller/trace/<valve>, a long cycle in parts
(wire.encode_trace). The API subscribes to them only while someone reads them: the first read
declares the subscriber, and it is undeclared again idle_s after the last read (so the traces do not
travel to the API when nobody looks at them).

The first read after the subscriber is declared waits (at most first_wait_s from the subscription)
for the first whole cycle to come in, so that a first look at the traces shows one: the controller
publishes a cycle's traces as it ends, so that is within about one cycle of subscribing.

The zenoh subscriber callback runs on a zenoh thread: it decodes each part and copies it into the
cycle it belongs to; a cycle whose four valves have all their ticks is kept (the last `size`), older
unfinished ones are dropped. The lock is held only for those copies and for a read's copy-out.

encode(cycles, points, kept) turns what a read copied out into the JSON of GET /traces; it is CPU work
proportional to the ticks given (the router runs it in a worker thread, never on the event loop), and
a read is bounded to MAX_READ_TICKS of them (cycles x points; read_size_error says why one is refused).
"""
from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import zenoh

from ffva_service import wire
from ffva_service.rig import VALVE_NAMES

log = logging.getLogger("api.traces")

MODE_NAMES = ("seat", "opening", "lift", "closing")  # the trace's mode codes 0..3
VALVE_ARRAYS = ("desired_mm", "measured_mm", "command_v", "mode")  # per valve; time_s and crank_deg are shared
MAX_TICKS = 100_000  # a cycle claiming more ticks is malformed (the controller cuts cycles at 0.5 s)
MAX_UNFINISHED = 4  # cycles being assembled at once
DECIMALS = {"time_s": 6, "crank_deg": 2, "desired_mm": 4, "measured_mm": 4, "command_v": 4}
MAX_READ_TICKS = 20_000  # ticks one GET /traces may give (cycles x points): about 2 MB of JSON
ENCODERS = 1  # reads encoded at once; more wait their turn (the two cores are the control loop's too)


@dataclass
class CycleTrace:
    """One engine cycle, every valve: arrays of `ticks` values (valves[valve][name] for VALVE_ARRAYS;
    shared[name] for the per-tick arrays every valve's trace carries besides time_s and crank_deg: seq,
    rpm, faults, plant_faults)."""

    cycle: int
    ticks: int
    time_s: np.ndarray
    crank_deg: np.ndarray
    valves: dict[str, dict[str, np.ndarray]]
    shared: dict[str, np.ndarray]

    def thinned(self, points: int) -> dict:
        """Every stride-th tick so that at most `points` remain, as JSON-ready lists (non-finite -> None)."""
        stride = max(1, math.ceil(self.ticks / points))
        return {"cycle": self.cycle, "ticks": self.ticks, "stride": stride,
                "time_s": _values(self.time_s[::stride], "time_s"),
                "crank_deg": _values(self.crank_deg[::stride], "crank_deg"),
                "valves": {valve: {name: _values(arrays[name][::stride], name) for name in VALVE_ARRAYS}
                           for valve, arrays in self.valves.items()}}


def read_size_error(cycles: int, points: int, kept: int) -> str | None:
    """Why a read of `cycles` cycles (at most the `kept` ones) at up to `points` ticks each is refused, or
    None: the ticks it may give, min(cycles, kept) x points, are over MAX_READ_TICKS."""
    given = min(cycles, kept)
    if given * points <= MAX_READ_TICKS:
        return None
    return (f"last x points may be at most {MAX_READ_TICKS} ticks a read; {given} cycles x {points} points is "
            f"{given * points}: ask fewer cycles or fewer points (at most {MAX_READ_TICKS // given} points for "
            f"{given} cycles)")


def encode(cycles: list[CycleTrace], points: int, kept: int) -> bytes:
    """The JSON body of GET /traces (schemas.TracesOut): each cycle thinned to at most `points` ticks,
    the mode names and how many cycles the API keeps. Encoded cycle by cycle (a worker thread lets the
    event loop in between)."""
    parts = [json.dumps(c.thinned(points), separators=(",", ":"), allow_nan=False) for c in cycles]
    tail = json.dumps({"modes": list(MODE_NAMES), "kept": kept}, separators=(",", ":"))
    return ('{"cycles":[' + ",".join(parts) + "]," + tail[1:]).encode()


def _values(a: np.ndarray, name: str) -> list:
    if name == "mode":
        return a.tolist()
    a = np.round(a.astype(np.float64), DECIMALS[name])
    finite = np.isfinite(a)
    if finite.all():
        return a.tolist()
    return [float(x) if ok else None for x, ok in zip(a, finite)]


SHARED_ARRAYS = tuple(n for n in wire.TRACE_SHARED if n not in ("time_s", "crank_deg"))


class _Assembly:
    """A cycle being put together from its parts."""

    def __init__(self, cycle: int, ticks: int) -> None:
        self.cycle, self.ticks = cycle, ticks
        self.time_s = np.zeros(ticks, dtype=wire.TRACE_DTYPES["time_s"])
        self.crank_deg = np.zeros(ticks, dtype=wire.TRACE_DTYPES["crank_deg"])
        self.shared = {name: np.zeros(ticks, dtype=wire.TRACE_DTYPES[name]) for name in SHARED_ARRAYS}
        self.valves: dict[str, dict[str, np.ndarray]] = {}
        self.filled: dict[str, int] = {}

    def add(self, part: dict) -> None:
        valve, lo, n = part["valve"], part["offset"], part["n"]
        if valve not in self.valves:
            self.valves[valve] = {name: np.zeros(self.ticks, dtype=wire.TRACE_DTYPES[name]) for name in VALVE_ARRAYS}
            self.filled[valve] = 0
        arrays = self.valves[valve]
        for name in VALVE_ARRAYS:
            arrays[name][lo:lo + n] = part[name]
        self.time_s[lo:lo + n] = part["time_s"]
        self.crank_deg[lo:lo + n] = part["crank_deg"]
        for name in SHARED_ARRAYS:
            self.shared[name][lo:lo + n] = part[name]
        self.filled[valve] += n

    def complete(self) -> bool:
        return len(self.valves) == len(VALVE_NAMES) and all(f >= self.ticks for f in self.filled.values())

    def trace(self) -> CycleTrace:
        return CycleTrace(self.cycle, self.ticks, self.time_s, self.crank_deg,
                          {v: self.valves[v] for v in VALVE_NAMES}, self.shared)


class CycleAssembler:
    """Trace parts in (wire.decode_trace, in the order they come), whole cycles out: a cycle is whole when
    every valve's trace has all its ticks; at most MAX_UNFINISHED cycles are put together at once (older
    unfinished ones are dropped). Not thread-safe: one owner."""

    def __init__(self) -> None:
        self._assembling: dict[int, _Assembly] = {}

    def clear(self) -> None:
        self._assembling.clear()

    def add(self, part: dict) -> CycleTrace | None:
        """Put the part into its cycle; that cycle when the part made it whole, else None."""
        cycle = part["cycle"]
        assembly = self._assembling.get(cycle)
        if assembly is None or assembly.ticks != part["ticks"]:  # a new cycle, or a restarted controller's
            assembly = self._assembling[cycle] = _Assembly(cycle, part["ticks"])
            for old in sorted(self._assembling)[:-MAX_UNFINISHED]:
                del self._assembling[old]
        assembly.add(part)
        if not assembly.complete():
            return None
        for c in [c for c in self._assembling if c <= cycle]:
            del self._assembling[c]
        return assembly.trace()


def checked_part(payload: bytes) -> dict:
    """A trace payload -> its part (wire.decode_trace), or WireError (also for a cycle over MAX_TICKS)."""
    part = wire.decode_trace(payload)
    if part["ticks"] > MAX_TICKS:
        raise wire.WireError(f"trace: {part['ticks']} ticks in a cycle, more than {MAX_TICKS}")
    return part


class TraceHub:
    def __init__(self, *, size: int, idle_s: float, first_wait_s: float = 0.0) -> None:
        self.size = size
        self.idle_s = idle_s
        self.first_wait_s = first_wait_s
        self.received = 0
        self.malformed = 0
        self._lock = threading.Lock()
        self._recent: deque[CycleTrace] = deque(maxlen=size)
        self._assembler = CycleAssembler()
        self._session: zenoh.Session | None = None
        self._key: str | None = None
        self._subscriber: zenoh.Subscriber | None = None
        self._subscribing: asyncio.Lock | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._whole_cycle: asyncio.Event | None = None  # set on the event loop when a whole cycle is kept
        self._subscribed_at = 0.0
        self._last_read = 0.0
        self.encoders = asyncio.Semaphore(ENCODERS)  # bound to the loop that first waits on it

    @property
    def subscribed(self) -> bool:
        return self._subscriber is not None

    def bind(self, session: zenoh.Session, keys: wire.Keys) -> None:
        """At the lifespan's start: the session to subscribe on (nothing is declared yet)."""
        self._session, self._key = session, keys.controller_trace_root + "/*"
        self._subscribing = asyncio.Lock()
        self._loop = asyncio.get_running_loop()
        self._whole_cycle = asyncio.Event()

    # ------------------------------------------------------------ zenoh thread
    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            part = checked_part(sample.payload.to_bytes())
        except wire.WireError as exc:
            self.malformed += 1
            if self.malformed == 1 or self.malformed % 1000 == 0:
                log.warning("dropped malformed trace (%d so far): %s", self.malformed, exc)
            return
        self.received += 1
        with self._lock:
            kept = self._add(part)
        if kept and self._whole_cycle is not None and not self._whole_cycle.is_set():
            try:
                self._loop.call_soon_threadsafe(self._whole_cycle.set)
            except RuntimeError:  # the loop has closed (shutting down)
                pass

    def _add(self, part: dict) -> bool:
        """Put the part into its cycle; True when that made the cycle whole (and kept)."""
        if self._recent and part["cycle"] <= self._recent[-1].cycle:  # parts come in order: the controller restarted
            self._recent.clear()
            self._assembler.clear()
        trace = self._assembler.add(part)
        if trace is None:
            return False
        self._recent.append(trace)
        return True

    # ------------------------------------------------------------ event loop
    async def read(self, last: int) -> list[CycleTrace]:
        """The last `last` whole cycles kept, oldest first; subscribes first if not subscribed. While none
        is kept, a read up to first_wait_s after the subscription waits for the first whole cycle (no
        longer: with no controller publishing, it answers empty then, and later reads answer at once)."""
        self._last_read = time.monotonic()
        if self._subscriber is None:
            await self._subscribe()
        if self._whole_cycle is not None and not self._whole_cycle.is_set():
            remaining = self._subscribed_at + self.first_wait_s - time.monotonic()
            if remaining > 0:
                try:
                    await asyncio.wait_for(self._whole_cycle.wait(), remaining)
                except asyncio.TimeoutError:
                    pass
        with self._lock:
            return list(self._recent)[-last:]

    async def _subscribe(self) -> None:
        if self._session is None or self._subscribing is None:
            return
        async with self._subscribing:
            if self._subscriber is None:
                self._subscriber = await asyncio.to_thread(self._session.declare_subscriber, self._key,
                                                           self.on_sample)
                self._subscribed_at = time.monotonic()
                log.info("traces: subscribed to %s", self._key)

    async def tidy(self) -> None:
        """Run by the lifespan: undeclare the subscriber (and forget the traces) idle_s after the last read."""
        while True:
            await asyncio.sleep(min(5.0, self.idle_s / 2))
            if self._subscriber is not None and time.monotonic() - self._last_read > self.idle_s:
                try:
                    await self.unsubscribe()
                except zenoh.ZError as exc:
                    log.warning("traces: undeclaring the subscriber failed: %s", exc)

    async def unsubscribe(self) -> None:
        if self._subscribing is None:
            return
        async with self._subscribing:
            subscriber, self._subscriber = self._subscriber, None
            if subscriber is not None:
                await asyncio.to_thread(subscriber.undeclare)
                log.info("traces: unsubscribed from %s", self._key)
            with self._lock:
                self._recent.clear()
                self._assembler.clear()
            self._whole_cycle.clear()

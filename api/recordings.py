"""The API's recorder: recordings armed over REST, taken from the controller's telemetry on zenoh.

It listens like any outside tool: to the controller's per-tick traces (controller/trace/<valve>, every
tick of every cycle) and its cycle summaries, on subscribers of its own, declared while a recording is
armed or running (so the traces travel to the API only then). Nothing of it runs on the controller: the
tick only ever writes its telemetry rows, as it does with no recorder at all.

Threads:
- zenoh's callbacks decode each message and put it on a bounded queue (QUEUE_PARTS); a full queue
  drops the message and counts it (the take then shows a gap there, never a made-up tick);
- the feeder thread puts the cycles together (api.traces.CycleAssembler), joins each with its summary
  and feeds it to every live recording's Recorder (ffva_service.recording), under the hub's lock;
- the writer thread writes each finished take (ffva_service.recording.mdf_file: atomically, as
  <dir>/rec<id>-take<k>.mf4) and records it in the recording's sidecar (<dir>/rec<id>.json, also written
  atomically), so that the list survives the API's restart.

A take is refused a file, and says why, when the directory's recordings would exceed quota_bytes, or
when writing fails (a full disk): the partial file is removed, the others stay as they were.
"""
from __future__ import annotations

import asyncio
import itertools
import json
import logging
import os
import queue
import re
import threading
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import zenoh

from api.errors import ApiError
from api.traces import CycleAssembler, CycleTrace, checked_part
from ffva_service import wire
from ffva_service.recording.recorder import CycleData, Recorder, Take
from ffva_service.recording.spec import RecordingSpec, RecordingSpecError, spec_from_json
from ffva_service.rig import VALVE_NAMES

log = logging.getLogger("api.recordings")

QUEUE_PARTS = 4096  # trace parts and summaries waiting for the feeder: tens of seconds of telemetry
SUMMARIES_KEPT = 16  # summaries waiting for their cycle's traces
MAX_RECORDINGS = 1000  # in the list (sidecars); arming more is a conflict until some are deleted
MAX_LIVE = 8  # armed or recording at once
LIVE = ("armed", "recording")
STRATEGY_WAIT_S = 3.0
_SIDECAR = re.compile(r"rec(\d+)\.json")


@dataclass
class Recording:
    id: int
    spec: RecordingSpec
    created_at: str
    fs_hz: float
    details: dict  # the rig's configuration at arming (into every take's header)
    state: str = "armed"  # armed, recording, done, stopped, failed
    takes: list[dict] = field(default_factory=list)
    error: str | None = None
    recorder: Recorder | None = None  # while live
    strategy_at_trigger: dict = field(default_factory=dict)  # take index -> concurrent future / strategy
    writing: int = 0  # takes handed to the writer, not yet written

    def to_json(self, *, live: bool = True) -> dict:
        r = self.recorder
        take_ticks = r.take_ticks if (r is not None and live) else 0
        return {"id": self.id, "name": self.spec.name, "state": self.state, "spec": self.spec.to_json(),
                "created_at": self.created_at, "fs_hz": self.fs_hz, "takes": list(self.takes),
                "takes_done": len(self.takes), "writing": self.writing,
                "take_ticks": take_ticks, "take_s": take_ticks / self.fs_hz,
                "buffered_s": r.buffered_s if (r is not None and live) else 0.0, "error": self.error}


class RecordingHub:
    def __init__(self, directory: Path, *, quota_bytes: int) -> None:
        self.directory = Path(directory)
        self.quota_bytes = int(quota_bytes)
        self.recordings: dict[int, Recording] = {}
        self.counts = {"parts": 0, "summaries": 0, "dropped": 0, "malformed": 0, "cycles": 0}
        self._lock = threading.Lock()
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_PARTS)
        self._writes: queue.Queue = queue.Queue()
        self._ids = itertools.count(1)
        self._session: zenoh.Session | None = None
        self._keys: wire.Keys | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._controller = None
        self._subscribers: list = []
        self._subscribing: asyncio.Lock | None = None
        self._threads: list[threading.Thread] = []
        self._stopping = False

    # ------------------------------------------------------------------ lifespan
    def bind(self, session: zenoh.Session, keys: wire.Keys, controller) -> None:
        self._session, self._keys, self._controller = session, keys, controller
        self._loop = asyncio.get_running_loop()
        self._subscribing = asyncio.Lock()
        self._load()
        for target, name in ((self._feed_loop, "api-recorder-feed"), (self._write_loop, "api-recorder-write")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    async def close(self) -> None:
        """Stop: the live recordings are stopped (their takes in progress written), then the threads end."""
        with self._lock:
            live = [r for r in self.recordings.values() if r.state in LIVE]
        for rec in live:
            try:
                self._stop(rec, why="the API stopped")
            except ApiError:
                pass
        await self._unsubscribe()
        self._stopping = True
        self._queue.put(None)
        self._writes.put(None)
        for t in self._threads:
            await asyncio.to_thread(t.join, 30.0)

    def _load(self) -> None:
        """The recordings of earlier runs, from their sidecars; one that was live then is stopped now."""
        if not self.directory.is_dir():  # made when the first recording is armed
            return
        for stale in self.directory.glob(".*.part.mf4"):  # an earlier run stopped in the middle of a write
            stale.unlink(missing_ok=True)
        highest = 0
        for path in sorted(self.directory.glob("rec*.json")):
            m = _SIDECAR.fullmatch(path.name)
            if not m:
                continue
            try:
                data = json.loads(path.read_text())
                spec = spec_from_json(data["spec"])
                rec = Recording(int(data["id"]), spec, data["created_at"], float(data["fs_hz"]), data.get("details", {}),
                                data["state"], list(data.get("takes", [])), data.get("error"))
            except (OSError, ValueError, KeyError, TypeError, RecordingSpecError) as exc:
                log.warning("recordings: skipped unreadable %s: %s", path.name, exc)
                continue
            if rec.state in LIVE:
                rec.state, rec.error = "stopped", "the API stopped while it was " + rec.state
            self.recordings[rec.id] = rec
            highest = max(highest, rec.id)
        self._ids = itertools.count(highest + 1)

    # ------------------------------------------------------------------ REST (event loop)
    def list(self) -> list[dict]:
        with self._lock:
            return [r.to_json() for r in sorted(self.recordings.values(), key=lambda r: r.id)]

    def get(self, recording_id: int) -> dict:
        with self._lock:
            return self._find(recording_id).to_json()

    def _find(self, recording_id: int) -> Recording:
        rec = self.recordings.get(recording_id)
        if rec is None:
            raise ApiError("not_found", f"no recording {recording_id}")
        return rec

    async def arm(self, spec_json: dict) -> dict:
        """Arm a recording (spec_json already shaped by the schema): 422 for a spec that cannot be armed,
        409 when too many are live or listed, 503 without a controller to ask the rig's tick rate."""
        try:
            spec = spec_from_json(spec_json)
        except RecordingSpecError as exc:
            raise ApiError("validation", str(exc), [{"field": None, "message": str(exc)}]) from None
        with self._lock:
            live = sum(r.state in LIVE for r in self.recordings.values())
            if live >= MAX_LIVE:
                raise ApiError("conflict", f"{live} recordings are armed or running (at most {MAX_LIVE}): stop one")
            if len(self.recordings) >= MAX_RECORDINGS:
                raise ApiError("conflict", f"{len(self.recordings)} recordings listed (at most {MAX_RECORDINGS}):"
                                           " delete some")
        used = self.used_bytes()
        if used >= self.quota_bytes:
            raise ApiError("conflict", f"the recordings use {used} bytes of their quota of {self.quota_bytes}:"
                                       " delete some before arming another")
        state = await self._controller.get_state()
        details = {"rig": state.get("rig"), "fs_hz": state.get("fs_hz"), "strategy_at_arm": state.get("strategy"),
                   "models": state.get("models"), "cycle_at_arm": state.get("cycle"), "rpm_at_arm": state.get("rpm")}
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ApiError("conflict", f"the recordings directory {self.directory} cannot be made: {exc}") from None
        with self._lock:  # live before the subscription, so that tidy never takes it away under it
            rec = Recording(next(self._ids), spec, _now(), float(state["fs_hz"]), details)
            rec.recorder = Recorder(spec, rec.fs_hz)
            self.recordings[rec.id] = rec
            self._save(rec)
        try:
            await self._subscribe()
        except zenoh.ZError as exc:
            with self._lock:
                rec.state, rec.error, rec.recorder = "failed", f"subscribing to the telemetry failed: {exc}", None
                self._save(rec)
            raise ApiError("unavailable", f"recording {rec.id}: subscribing to the telemetry failed: {exc}") from None
        with self._lock:
            return rec.to_json()

    def trigger(self, recording_id: int) -> dict:
        with self._lock:
            rec = self._find(recording_id)
            if rec.recorder is None or rec.state not in LIVE:
                raise ApiError("conflict", f"recording {recording_id} is {rec.state}: nothing to trigger")
            try:
                rec.recorder.manual_trigger()
            except ValueError as exc:
                raise ApiError("conflict", f"recording {recording_id}: {exc}") from None
            return rec.to_json()

    def stop(self, recording_id: int) -> dict:
        with self._lock:
            rec = self._find(recording_id)
        self._stop(rec, why=None)
        with self._lock:
            return rec.to_json()

    def _stop(self, rec: Recording, why: str | None) -> None:
        with self._lock:
            if rec.state not in LIVE or rec.recorder is None:
                raise ApiError("conflict", f"recording {rec.id} is {rec.state}: nothing to stop")
            take = rec.recorder.stop()
            rec.recorder = None
            rec.state = "stopped"
            rec.error = why
            if take is not None:
                self._hand_to_writer(rec, take)
            self._save(rec)

    def delete(self, recording_id: int) -> None:
        with self._lock:
            rec = self._find(recording_id)
            if rec.state in LIVE or rec.writing:
                raise ApiError("conflict", f"recording {recording_id} is {rec.state if rec.state in LIVE else 'writing'}:"
                                           " stop it (and let its takes be written) first")
            del self.recordings[recording_id]
            for t in rec.takes:
                if t.get("file"):
                    (self.directory / t["file"]).unlink(missing_ok=True)
            (self.directory / f"rec{rec.id}.json").unlink(missing_ok=True)

    def file_of(self, recording_id: int, take: int) -> Path:
        """The .mf4 of a written take: 404 for no such recording or take, 409 while it is not written."""
        with self._lock:
            rec = self._find(recording_id)
            entry = next((t for t in rec.takes if t["take"] == take), None)
            if entry is None:
                if rec.state in LIVE or rec.writing:
                    raise ApiError("conflict", f"recording {recording_id} is {rec.state}: take {take} is not written"
                                               " yet (download it once the recording is done)")
                raise ApiError("not_found", f"recording {recording_id} has no take {take}"
                                            f" ({len(rec.takes)} taken)")
            if entry["state"] != "written":
                raise ApiError("conflict", f"recording {recording_id} take {take} was not written: {entry['error']}")
            path = self.directory / entry["file"]
        if not path.is_file():
            raise ApiError("not_found", f"recording {recording_id} take {take}: its file {path.name} is gone")
        return path

    def used_bytes(self) -> int:
        if not self.directory.is_dir():
            return 0
        return sum(p.stat().st_size for p in self.directory.glob("rec*-take*.mf4") if p.is_file())

    # ------------------------------------------------------------------ zenoh
    async def _subscribe(self) -> None:
        if self._session is None or self._subscribing is None:
            return
        keys = self._keys

        def declare():
            return [self._session.declare_subscriber(keys.controller_trace_root + "/*", self._on_trace),
                    self._session.declare_subscriber(keys.controller_summary, self._on_summary)]

        async with self._subscribing:
            if not self._subscribers:
                await asyncio.to_thread(self._queue.put, ("reset", None))  # what the feeder holds from before goes
                self._subscribers = await asyncio.to_thread(declare)
                log.info("recordings: subscribed to the traces and summaries")

    async def _unsubscribe(self, *, unless_live: bool = False) -> None:
        if self._subscribing is None:
            return
        async with self._subscribing:
            if unless_live:
                with self._lock:
                    if any(r.state in LIVE for r in self.recordings.values()):
                        return
            subscribers, self._subscribers = self._subscribers, []
            for s in subscribers:
                await asyncio.to_thread(s.undeclare)
            if subscribers:
                log.info("recordings: unsubscribed (none live)")

    async def tidy(self) -> None:
        """Run by the lifespan: undeclare the subscribers once no recording is live."""
        while True:
            await asyncio.sleep(2.0)
            with self._lock:
                live = any(r.state in LIVE for r in self.recordings.values())
            if not live and self._subscribers:
                try:
                    await self._unsubscribe(unless_live=True)
                except zenoh.ZError as exc:
                    log.warning("recordings: undeclaring failed: %s", exc)

    def _put(self, item) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.counts["dropped"] += 1

    def _on_trace(self, sample: zenoh.Sample) -> None:
        try:
            part = checked_part(sample.payload.to_bytes())
        except wire.WireError:
            self.counts["malformed"] += 1
            return
        self.counts["parts"] += 1
        self._put(("part", part))

    def _on_summary(self, sample: zenoh.Sample) -> None:
        try:
            summary = wire.decode_controller_message(sample.payload.to_bytes(), "summary")
            cycle = summary["cycle"]
            if type(cycle) is not int:
                raise wire.WireError("summary: cycle must be an integer")
        except (wire.WireError, KeyError):
            self.counts["malformed"] += 1
            return
        self.counts["summaries"] += 1
        self._put(("summary", summary))

    # ------------------------------------------------------------------ the feeder thread
    def _feed_loop(self) -> None:
        assembler = CycleAssembler()
        summaries: dict[int, dict] = {}
        waiting: list[CycleTrace] = []  # whole cycles whose summary has not come (fed one cycle later)
        last_cycle = None
        while True:
            item = self._queue.get()
            if item is None:
                return
            kind, value = item
            if kind == "reset":
                assembler.clear()
                waiting.clear()
                summaries.clear()
                last_cycle = None
                continue
            if kind == "summary":
                summaries[value["cycle"]] = value
                for old in sorted(summaries)[:-SUMMARIES_KEPT]:
                    del summaries[old]
                ready = [t for t in waiting if t.cycle in summaries]
                waiting = [t for t in waiting if t.cycle not in summaries]
            else:
                if last_cycle is not None and value["cycle"] < last_cycle - 2:  # the controller restarted
                    assembler.clear()
                    waiting.clear()
                    summaries.clear()
                trace = assembler.add(value)
                if trace is None:
                    continue
                last_cycle = trace.cycle
                ready = [t for t in waiting if t.cycle < trace.cycle]  # their summaries are not coming
                waiting = [t for t in waiting if t.cycle >= trace.cycle]
                if trace.cycle in summaries:
                    ready.append(trace)
                else:
                    waiting.append(trace)
            for t in sorted(ready, key=lambda t: t.cycle):
                self._feed(t, summaries.pop(t.cycle, None))

    def _feed(self, trace: CycleTrace, summary: dict | None) -> None:
        self.counts["cycles"] += 1
        with self._lock:
            live = [r for r in self.recordings.values() if r.state in LIVE and r.recorder is not None]
            if not live:
                return
            data = CycleData(trace.cycle, _columns(trace), summary)  # one for all: its error_mm is computed once
            for rec in live:
                was = rec.recorder.takes_done + (rec.recorder.state == "recording")
                try:
                    takes = rec.recorder.feed(data)
                except Exception as exc:  # a recorder defect must not stop the others
                    log.exception("recordings: recording %d failed", rec.id)
                    rec.state, rec.error, rec.recorder = "failed", f"recorder error: {exc}", None
                    self._save(rec)
                    continue
                started = rec.recorder.takes_done + (rec.recorder.state == "recording")
                if started > was:  # a take started: what the controller plays now, for the file's header
                    self._ask_strategy(rec, started)
                for take in takes:
                    self._hand_to_writer(rec, take)
                state = "done" if rec.recorder.state == "done" else rec.recorder.state
                if state != rec.state:
                    rec.state = state
                    if state == "done":
                        rec.recorder = None
                    self._save(rec)

    def _ask_strategy(self, rec: Recording, take_index: int) -> None:
        if self._loop is None or self._controller is None:
            return
        try:
            rec.strategy_at_trigger[take_index] = asyncio.run_coroutine_threadsafe(self._controller.get_strategy(),
                                                                                   self._loop)
        except RuntimeError:  # the loop has closed
            pass

    def _hand_to_writer(self, rec: Recording, take: Take) -> None:
        rec.writing += 1
        self._writes.put((rec, take))

    # ------------------------------------------------------------------ the writer thread
    def _write_loop(self) -> None:
        while True:
            item = self._writes.get()
            if item is None:
                return
            rec, take = item
            entry = self._write(rec, take)
            with self._lock:
                rec.writing -= 1
                rec.takes.append(entry)
                rec.takes.sort(key=lambda t: t["take"])
                if rec.id in self.recordings:
                    self._save(rec)

    def _write(self, rec: Recording, take: Take) -> dict:
        cols = take.columns
        entry = {"take": take.index, "state": "written", "file": None, "bytes": 0, "ticks": take.ticks,
                 "first_seq": int(cols["seq"][0]), "last_seq": int(cols["seq"][-1]), "trigger_seq": take.trigger_seq,
                 "stop_seq": take.stop_seq, "pre_s": (take.trigger_seq - int(cols["seq"][0])) / rec.fs_hz,
                 "start_time_s": float(cols["time_s"][0]),
                 "end_time_s": float(cols["time_s"][-1]), "duration_s": take.ticks / rec.fs_hz, "cut": take.cut,
                 "gaps": take.gaps, "missing_ticks": take.missing_ticks, "events": len(take.events),
                 "cycles": len(take.summaries), "error": None}
        strategy = rec.strategy_at_trigger.pop(take.index, None)
        try:
            strategy = strategy.result(STRATEGY_WAIT_S)["strategy"] if strategy is not None else None
        except Exception:  # noqa: BLE001 - no answer in time, or the controller refused: the header says so
            strategy = None
        used = self.used_bytes()
        if used + take.bytes > self.quota_bytes:
            entry.update(state="failed", error=f"the recordings quota of {self.quota_bytes} bytes would be exceeded"
                                               f" ({used} used, this take about {take.bytes}): not written; delete"
                                               " recordings to free space")
            log.warning("recordings: recording %d take %d not written: quota", rec.id, take.index)
            return entry
        from ffva_service.recording.mdf_file import write_take  # asammdf (and pandas) load in 0.5-3 s: on the
        # first write, not at every start of the API
        name = f"rec{rec.id}-take{take.index}.mf4"
        details = {**rec.details, "recording": rec.id, "take": take.index, "spec": rec.spec.to_json(),
                   "strategy_at_trigger": strategy, "trigger_seq": take.trigger_seq, "cut": take.cut,
                   "gaps": take.gaps, "valves": list(VALVE_NAMES)}
        try:
            entry["bytes"] = write_take(self.directory / name, take, details=details)
            entry["file"] = name
        except (OSError, ValueError) as exc:
            entry.update(state="failed", error=f"writing {name} failed: {exc}")
            log.warning("recordings: recording %d take %d not written: %s", rec.id, take.index, exc)
        return entry

    # ------------------------------------------------------------------ sidecars
    def _save(self, rec: Recording) -> None:
        """The recording's sidecar, atomically (caller holds the lock)."""
        data = rec.to_json(live=False)
        data["details"] = rec.details
        path = self.directory / f"rec{rec.id}.json"
        tmp = path.with_name(f".{path.name}.tmp")
        try:
            tmp.write_text(json.dumps(data, default=str))
            os.replace(tmp, path)
        except OSError as exc:
            log.warning("recordings: could not save %s: %s", path.name, exc)


def _columns(trace: CycleTrace) -> dict:
    cols = {"time_s": trace.time_s, "crank_deg": trace.crank_deg, **trace.shared}
    for valve in VALVE_NAMES:
        for name, values in trace.valves[valve].items():
            cols[f"{valve}.{name}"] = values
    return cols


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")

"""A typed Python client of the REST API, for scripts, `ffva run`, `ffva soak` and the tests.

    from api.rest_client import RigClient

    with RigClient("http://127.0.0.1:8000", token="...") as rig:
        print(rig.rig().cycle, rig.strategy().strategy.name)
        change = rig.request_transient("lift", valves=["exhaust_front", "exhaust_rear"], value=3.0)
        for summary in rig.follow_cycles(after=change.cycles[0] - 1):
            print(summary.cycle, summary.valves["exhaust_front"].max_abs_error_mm)
            if summary.cycle >= change.cycles[0] + 3:
                break

Every method returns the API's response models (api.schemas, pydantic), so fields have types and
names as /openapi.json declares them. An error answer raises RigApiError with the HTTP status, the
error code, the message and the violations; a stack that does not answer at all raises
RigUnreachable. Writes need the token the API was started with.
"""
from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TypeVar

import httpx
from pydantic import BaseModel

from api import schemas

M = TypeVar("M", bound=BaseModel)


class RigApiError(Exception):
    """The API answered with an error: status (HTTP), code (e.g. "invalid", "conflict"), message and the
    controller's violations (each {valve, event, limit, message, value, bound, ...})."""

    def __init__(self, status: int, code: str, message: str, violations: list[dict] | None = None) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.violations = list(violations or [])


class RigUnreachable(ConnectionError):
    """Nothing answered at the API's URL (refused, timed out, or the connection broke)."""


class RigClient:
    """The REST API of one rig at base_url (e.g. http://127.0.0.1:8000); `token` for writes."""

    def __init__(self, base_url: str, *, token: str | None = None, timeout_s: float = 10.0) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.base_url = base_url.rstrip("/")
        self._http = httpx.Client(base_url=f"{self.base_url}/api/v1", headers=headers, timeout=timeout_s)

    def __enter__(self) -> "RigClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # ------------------------------------------------------------------ the rig and its strategy
    def rig(self) -> schemas.RigOut:
        """The controller's state: cycle, rpm, strategy and pending changes, modes, faults, memories, models."""
        return self._get(schemas.RigOut, "/rig")

    def presets(self) -> list[schemas.PresetOut]:
        return [schemas.PresetOut.model_validate(p) for p in self._call("GET", "/presets")]

    def preset(self, name: str) -> schemas.PresetOut:
        return self._get(schemas.PresetOut, f"/presets/{name}")

    def strategy(self) -> schemas.StrategyState:
        return self._get(schemas.StrategyState, "/strategy")

    def set_strategy(self, strategy: str | dict, *, at_cycle: int | None = None,
                     dry_run: bool = False) -> schemas.StrategyChange:
        """The whole strategy: a preset name or a full strategy map {name, valves}, from at_cycle (None:
        the next cycle). dry_run: the stack judges it and answers what it would do, changing nothing."""
        body: dict[str, Any] = {"preset": strategy} if isinstance(strategy, str) else {"strategy": strategy}
        return self._send(schemas.StrategyChange, "PUT", "/strategy", {**body, **_at(at_cycle), **_dry(dry_run)})

    def set_valves(self, valves: dict[str, list[dict]], *, at_cycle: int | None = None,
                   dry_run: bool = False) -> schemas.StrategyChange:
        """Some valves' events ({valve: [{open_deg, close_deg, lift_mm, ramp_ms}, ...]}); the others keep
        theirs. dry_run as set_strategy."""
        return self._send(schemas.StrategyChange, "PATCH", "/strategy",
                          {"valves": valves, **_at(at_cycle), **_dry(dry_run)})

    def strategy_schedule(self) -> schemas.StrategyScheduleOut:
        """The strategy changes scheduled for cycles that have not started, earliest first."""
        return self._get(schemas.StrategyScheduleOut, "/strategy/schedule")

    def cancel_scheduled_strategy(self, cycle: int) -> schemas.ScheduleCancelOut:
        """Take back the change scheduled for `cycle` (the later ones stay): 404 none there, 409 started."""
        return self._send(schemas.ScheduleCancelOut, "DELETE", f"/strategy/schedule/{int(cycle)}")

    # ------------------------------------------------------------------ transients
    def request_transient(self, kind: str, *, valves: list[str] | None = None, value: float | None = None,
                          preset: str | None = None, strategy: str | dict | None = None, ramp_cycles: int = 0,
                          at_cycle: int | None = None) -> schemas.TransientOut:
        """A lift (value in mm), duration or phase (deg) transient on valves, or a mode transient (preset or
        strategy), as a step or over ramp_cycles cycles, from at_cycle (None: the next)."""
        body = {"kind": kind, "valves": valves, "value": value, "preset": preset, "strategy": strategy,
                "ramp_cycles": ramp_cycles, "at_cycle": at_cycle}
        return self._send(schemas.TransientOut, "POST", "/transients",
                          {k: v for k, v in body.items() if v is not None})

    def transients(self) -> schemas.TransientsOut:
        return self._get(schemas.TransientsOut, "/transients")

    def cancel_transient(self, transient_id: int) -> schemas.TransientOut:
        return self._send(schemas.TransientOut, "DELETE", f"/transients/{int(transient_id)}")

    # ------------------------------------------------------------------ cycles and traces
    def cycles(self, last: int = 10) -> list[schemas.CycleSummaryOut]:
        """The last `last` cycle summaries (at most 64), oldest first."""
        return self._get(schemas.CyclesOut, "/cycles", params={"last": last}).cycles

    def follow_cycles(self, *, after: int | None = None, timeout_s: float = 30.0) -> Iterator[schemas.CycleSummaryOut]:
        """Every cycle summary from the event stream as it comes (with `after`: those of later cycles
        only, the kept ones first). RigUnreachable when no event (nor keep-alive) came for timeout_s or the stream
        broke; the caller stops it by leaving the loop."""
        headers = {} if after is None else {"Last-Event-ID": str(int(after))}
        try:
            with self._http.stream("GET", "/cycles/stream", headers=headers,
                                   timeout=httpx.Timeout(self._http.timeout.connect, read=timeout_s)) as r:
                if r.status_code != 200:
                    r.read()
                    _raise_for(r)
                data: list[str] = []
                for line in r.iter_lines():
                    if line.startswith("data:"):
                        data.append(line[5:].lstrip())
                    elif line == "" and data:
                        summary = schemas.CycleSummaryOut.model_validate(json.loads("\n".join(data)))
                        data = []
                        if after is None or summary.cycle > after:  # the stream's live part may hold older ones
                            yield summary
        except httpx.TransportError as exc:
            raise RigUnreachable(f"{self.base_url}: the cycle stream broke: {exc}") from None
        raise RigUnreachable(f"{self.base_url}: the cycle stream ended (the API stopped)")

    def traces(self, last: int = 1, points: int | None = None) -> schemas.TracesOut:
        params = {"last": last, **({} if points is None else {"points": points})}
        return self._get(schemas.TracesOut, "/traces", params=params)

    # ------------------------------------------------------------------ models and learned state
    def reload_models(self, *, at_cycle: int | None = None) -> schemas.ModelsReloadOut:
        return self._send(schemas.ModelsReloadOut, "POST", "/models/reload", _at(at_cycle))

    def reset_learned(self, what: str = "learned", valve: str | None = None) -> schemas.LearnedResetOut:
        """Forget "memories", "integrators" or both ("learned") of one valve or all, at the next boundary."""
        if what not in ("memories", "integrators", "learned"):
            raise ValueError(f"what must be memories, integrators or learned, got {what!r}")
        return self._send(schemas.LearnedResetOut, "DELETE", f"/{what}" + ("" if valve is None else f"/{valve}"))

    def memories(self, valve: str | None = None) -> schemas.MemoryBankOut:
        return self._get(schemas.MemoryBankOut, "/memories" + ("" if valve is None else f"/{valve}"))

    def import_memories(self, bank: dict) -> schemas.MemoryImportOut:
        """A bank as memories() or memory.json holds it ({schema, memories}), taken at the next boundary."""
        return self._send(schemas.MemoryImportOut, "PUT", "/memories",
                          {"schema": bank["schema"], "memories": bank["memories"]})

    # ------------------------------------------------------------------ the emulator (plant = emulator only)
    def emulator(self) -> schemas.EmulatorOut:
        """The emulator's state; RigApiError 503 when the plant is not the emulator (or it does not answer)."""
        return self._get(schemas.EmulatorOut, "/emulator")

    def set_speed(self, rpm: float | None = None, *, breakpoints: list[list[float]] | None = None) -> schemas.EmulatorOut:
        """A constant rpm, or breakpoints [[cycle, rpm], ...] in the emulator's cycles."""
        body = {"rpm": rpm} if breakpoints is None else {"breakpoints": breakpoints}
        return self._send(schemas.EmulatorOut, "PUT", "/emulator/speed", body)

    def set_faults(self, **faults) -> schemas.EmulatorOut:
        """Any of drop_sample_frac, drop_command_frac, lvdt_stuck [4], lvdt_offset_mm [4], supply_sag_bar."""
        return self._send(schemas.EmulatorOut, "PUT", "/emulator/faults", faults)

    # ------------------------------------------------------------------ recordings
    def arm_recording(self, spec: dict) -> schemas.RecordingOut:
        """Arm a recording (the spec of POST /recordings: start, stop, pre_s, post_s, duration_s, repeat, ...)."""
        return self._send(schemas.RecordingOut, "POST", "/recordings", spec)

    def recordings(self) -> schemas.RecordingsOut:
        return self._get(schemas.RecordingsOut, "/recordings")

    def recording(self, recording_id: int) -> schemas.RecordingOut:
        return self._get(schemas.RecordingOut, f"/recordings/{int(recording_id)}")

    def trigger_recording(self, recording_id: int) -> schemas.RecordingOut:
        return self._send(schemas.RecordingOut, "POST", f"/recordings/{int(recording_id)}/trigger")

    def stop_recording(self, recording_id: int) -> schemas.RecordingOut:
        return self._send(schemas.RecordingOut, "POST", f"/recordings/{int(recording_id)}/stop")

    def delete_recording(self, recording_id: int) -> None:
        self._call("DELETE", f"/recordings/{int(recording_id)}")

    def download_recording(self, recording_id: int, path: str | Path, *, take: int = 1) -> Path:
        """Save a written take's .mf4 to path (written beside it as a hidden .part, renamed when complete)."""
        path = Path(path)
        part = path.with_name(f".{path.name}.part")
        try:
            with self._http.stream("GET", f"/recordings/{int(recording_id)}/file", params={"take": int(take)}) as r:
                if r.status_code != 200:
                    r.read()
                    _raise_for(r)
                with open(part, "wb") as f:
                    for chunk in r.iter_bytes(1 << 20):
                        f.write(chunk)
            os.replace(part, path)
        except httpx.TransportError as exc:
            part.unlink(missing_ok=True)
            raise RigUnreachable(f"{self.base_url}: downloading recording {recording_id}: {exc}") from None
        except BaseException:
            part.unlink(missing_ok=True)
            raise
        return path

    # ------------------------------------------------------------------ the transport
    def _get(self, model: type[M], path: str, params: dict | None = None) -> M:
        return model.model_validate(self._call("GET", path, params=params))

    def _send(self, model: type[M], method: str, path: str, body: dict | None = None) -> M:
        return model.model_validate(self._call(method, path, json=body))

    def _call(self, method: str, path: str, **kw) -> Any:
        try:
            r = self._http.request(method, path, **kw)
        except httpx.TransportError as exc:
            raise RigUnreachable(f"{self.base_url}: {method} {path}: {exc}") from None
        if r.status_code >= 400:
            _raise_for(r)
        return None if r.status_code == 204 else r.json()


def _at(at_cycle: int | None) -> dict:
    return {} if at_cycle is None else {"at_cycle": int(at_cycle)}


def _dry(dry_run: bool) -> dict:
    return {"dry_run": True} if dry_run else {}


def _raise_for(r: httpx.Response) -> None:
    try:
        error = r.json()["error"]
        raise RigApiError(r.status_code, str(error["code"]), str(error["message"]), error.get("violations") or [])
    except (ValueError, KeyError, TypeError):
        raise RigApiError(r.status_code, "bad_gateway" if r.status_code >= 500 else "bad_request",
                          f"an answer without the error shape: {r.text[:200]!r}") from None

"""Clients of the controller RPC and the emulator's plant control, over zenoh.

One zenoh query per call: session.get(key, payload=..., timeout=...) blocks until the queryable answers
or the timeout passes, so it runs on a small thread pool and the event loop never waits on zenoh. No
valid reply within the timeout (nobody serving the key, or too slow) is ApiError("unavailable") -> 503;
a reply that breaks the wire contract is "bad_gateway" -> 502; the controller's error reply keeps its
code (bad_request, invalid, conflict, not_found, unavailable) and its violations; the emulator's is
"unavailable" while it stops, else "invalid" (the faults or speed it refused, with its reason).

A write that times out may still be applied by the controller later: the caller learns "unavailable",
not "not applied" (GET /strategy, /transients tell).
"""
from __future__ import annotations

import asyncio
import logging
import math
from concurrent.futures import ThreadPoolExecutor

import zenoh

from api.errors import CODE_STATUS, ApiError
from ffva_service import wire

log = logging.getLogger("api.client")


class _ZenohQueries:
    """The blocking part: a zenoh query on a worker thread, bounded in time and in concurrency."""

    def __init__(self, session: zenoh.Session, *, timeout_s: float, workers: int, what: str) -> None:
        self.session = session
        self.timeout_s = float(timeout_s)
        self.what = what
        self._executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"api-{what}")
        # Calls beyond this many wait (at most timeout_s) rather than pile up behind the workers.
        self._slots = asyncio.Semaphore(workers * 4)
        self.calls = 0
        self.timeouts = 0

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)

    def _query(self, key: str, payload: bytes) -> tuple[bytes | None, str | None]:
        """(the first successful reply's payload, None) or (None, why there is none)."""
        try:
            replies = self.session.get(key, payload=payload, timeout=self.timeout_s)
            why = None
            for reply in replies:
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes(), None
                err = reply.err
                why = err.payload.to_string() if err is not None else "error reply"
            return None, why
        except zenoh.ZError as exc:
            return None, f"zenoh: {exc}"

    async def query(self, key: str, payload: bytes) -> bytes:
        try:
            await asyncio.wait_for(self._slots.acquire(), timeout=self.timeout_s)
        except asyncio.TimeoutError:
            raise ApiError("unavailable", f"the {self.what} is busy: too many requests waiting") from None
        try:
            self.calls += 1
            loop = asyncio.get_running_loop()
            try:
                data, why = await loop.run_in_executor(self._executor, self._query, key, payload)
            except RuntimeError:  # the executor is shut down: the API is stopping
                raise ApiError("unavailable", f"the {self.what} client is closed") from None
        finally:
            self._slots.release()
        if data is None:
            self.timeouts += 1
            detail = f" ({why})" if why and why.lower() != "timeout" else ""
            raise ApiError("unavailable", f"no reply from the {self.what} on {key} within "
                                          f"{self.timeout_s:g} s: is it running?{detail}")
        return data


def _clean_violation(v) -> dict:
    """A controller violation as JSON can carry it (finite numbers or null; unknown fields kept as text)."""
    if not isinstance(v, dict):
        return {"message": str(v)}
    out = {}
    for name, value in v.items():
        name = str(name)
        if isinstance(value, float) and not math.isfinite(value):
            value = None
        elif value is not None and not isinstance(value, (str, int, float, bool)):
            value = str(value)
        out[name] = value
    return out


class ControllerClient:
    """The controller's RPC (wire.RPC_ARGUMENTS): one method per op, each answering the op's result map."""

    def __init__(self, session: zenoh.Session, keys: wire.Keys, *, timeout_s: float = 2.0, workers: int = 4) -> None:
        self.keys = keys
        self._queries = _ZenohQueries(session, timeout_s=timeout_s, workers=workers, what="controller")

    def close(self) -> None:
        self._queries.close()

    async def get_state(self) -> dict:
        return await self._call("get_state")

    async def get_strategy(self) -> dict:
        return await self._call("get_strategy")

    async def set_strategy(self, *, strategy: str | dict | None = None, valves: dict | None = None,
                           at_cycle: int | None = None, dry_run: bool = False) -> dict:
        """strategy (a preset name or a whole strategy) or valves (some valves' events), from at_cycle;
        dry_run: judged and answered, nothing changed."""
        return await self._call("set_strategy", strategy=strategy, valves=valves, at_cycle=at_cycle, dry_run=dry_run)

    async def get_schedule(self) -> dict:
        return await self._call("get_schedule")

    async def unschedule_strategy(self, cycle: int) -> dict:
        return await self._call("unschedule_strategy", cycle=cycle)

    async def request_transient(self, kind: str, *, valves: list[str] | None, ramp_cycles: int,
                                at_cycle: int | None, value: float | None = None,
                                strategy: str | dict | None = None) -> dict:
        """A lift, duration or phase transient (value) or a mode change (strategy)."""
        args = {"kind": kind, "valves": valves, "ramp_cycles": ramp_cycles, "at_cycle": at_cycle}
        if strategy is not None:
            args["strategy"] = strategy
        if value is not None:
            args["value"] = value
        return await self._call("transient", **args)

    async def list_transients(self) -> dict:
        return await self._call("list_transients")

    async def cancel_transient(self, transient_id: int) -> dict:
        return await self._call("cancel_transient", id=transient_id)

    async def history(self, last: int) -> dict:
        return await self._call("history", last=last)

    async def reload_models(self, at_cycle: int | None) -> dict:
        return await self._call("reload_models", at_cycle=at_cycle)

    async def reset_learned(self, kinds: list[str], valves: list[str] | None) -> dict:
        return await self._call("reset_learned", kinds=kinds, valves=valves)

    async def export_memories(self, valves: list[str] | None) -> dict:
        return await self._call("export_memories", valves=valves)

    async def import_memories(self, memories: dict) -> dict:
        return await self._call("import_memories", memories=memories)

    async def _call(self, op: str, **args) -> dict:
        data = await self._queries.query(self.keys.controller_rpc, wire.encode_rpc_request(op, **args))
        try:
            reply = wire.decode_rpc_reply(data)
        except wire.WireError as exc:
            log.warning("controller rpc %s: malformed reply: %s", op, exc)
            raise ApiError("bad_gateway", f"the controller's reply to {op} breaks the wire contract: {exc}") from None
        if reply["ok"]:
            return reply["result"]
        error = reply["error"]
        code = error["code"]
        if code not in wire.RPC_ERROR_CODES or code not in CODE_STATUS:
            raise ApiError("bad_gateway", f"the controller answered {op} with unknown error code {code!r}: "
                                          f"{error['message']}")
        raise ApiError(code, error["message"], [_clean_violation(v) for v in error["violations"]])


class PlantClient:
    """The emulator's plant-control queryable: each method answers the plant state after its op."""

    def __init__(self, session: zenoh.Session, keys: wire.Keys, *, timeout_s: float = 2.0, workers: int = 2) -> None:
        self.keys = keys
        self._queries = _ZenohQueries(session, timeout_s=timeout_s, workers=workers, what="emulator")

    def close(self) -> None:
        self._queries.close()

    async def get(self) -> dict:
        return await self._call("get")

    async def set_faults(self, faults: dict) -> dict:
        return await self._call("set_faults", faults=faults)

    async def set_speed(self, speed: dict) -> dict:
        return await self._call("set_speed", speed=speed)

    async def _call(self, op: str, *, faults: dict | None = None, speed: dict | None = None) -> dict:
        payload = wire.encode_control_request(op, faults=faults, speed=speed)
        data = await self._queries.query(self.keys.plant_control, payload)
        try:
            reply = wire.decode_control_reply(data)
        except wire.WireError as exc:
            raise ApiError("bad_gateway", f"the emulator's reply to {op} breaks the wire contract: {exc}") from None
        if reply["ok"]:
            return reply["result"]
        error = reply["error"]
        if error["code"] == "unavailable":
            raise ApiError("unavailable", "the emulator is stopping")
        if error["code"] == "internal":  # its own defect, not a refusal of the values
            raise ApiError("bad_gateway", f"the emulator failed on {op}: {error['message']}")
        what = {"set_faults": "faults", "set_speed": "speed"}.get(op, op)
        raise ApiError("invalid", f"the emulator refused the {what}: {error['message']}",
                       [{"field": what, "message": error["message"]}])

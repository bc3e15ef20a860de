"""The wire contract: zenoh key expressions, msgpack message shapes and the zenoh session factory.

Every process imports this module; nothing else spells a key or a message field.

Messages are msgpack maps that always carry "v" (SCHEMA_VERSION); the tick-path messages (sample,
command) also carry "seq", the tick number. Decoders are strict: exact field set, exact types,
four-element arrays, finite numbers. On any payload whatsoever they either return or raise WireError.
"""
from __future__ import annotations

import json
import math
import re
import threading
from dataclasses import dataclass, field

import msgpack
import zenoh

from ffva_service.rig import N_VALVES, VALVE_NAMES, Horizon, PlantSample

SCHEMA_VERSION = 1
DEFAULT_RIG = "rig0"
DEFAULT_PORT_BASE = 7447
MAX_PAYLOAD_BYTES = 64 * 1024  # any message decoded; a sample or a command is about 120 bytes
# The largest message the stack sends: the low-latency transport does not fragment, and drops a larger
# one silently (measured on loopback: payloads of 49,100 bytes pass, of 49,200 bytes are lost).
MAX_MESSAGE_BYTES = 48_000
# The command horizon: a command message may carry the setpoints predicted for the ticks after its own
# (rig.Horizon), up to this many (16 bytes a tick as float32 little-endian, four valves a tick): 32 kB at most.
MAX_HORIZON_TICKS = 2000
HORIZON_DTYPE = "<f4"

_RIG_PATTERN = re.compile(r"[A-Za-z0-9_-]+")


class WireError(ValueError):
    """A payload that does not follow the wire contract."""


# ---------------------------------------------------------------------------------------- keys
@dataclass(frozen=True)
class Keys:
    """The key expressions of one rig, all rooted at ffva/<rig>/."""

    rig: str = DEFAULT_RIG
    sample: str = field(init=False)  # emulator (or rig I/O bridge) -> controller, every tick
    command: str = field(init=False)  # controller -> emulator, every tick
    plant_status: str = field(init=False)  # emulator status, about once a second
    plant_control: str = field(init=False)  # emulator queryable: get / set_faults / set_speed
    controller_summary: str = field(init=False)  # controller -> anyone: one per engine cycle (cycle figures)
    controller_trace_root: str = field(init=False)  # + "/<valve>": one per cycle and valve (batched trace)
    controller_status: str = field(init=False)  # controller, about once a second
    controller_alive: str = field(init=False)  # liveliness token while the controller runs
    controller_rpc: str = field(init=False)  # controller queryable: state, strategy, transients, history
    bench_ping: str = field(init=False)  # `ffva bench` floor: sample-sized payloads out ...
    bench_pong: str = field(init=False)  # ... and echoed back by its echo process

    def __post_init__(self) -> None:
        if not isinstance(self.rig, str) or not _RIG_PATTERN.fullmatch(self.rig):
            raise ValueError(f"rig name must match [A-Za-z0-9_-]+, got {self.rig!r}")
        root = f"ffva/{self.rig}"
        object.__setattr__(self, "sample", f"{root}/plant/sample")
        object.__setattr__(self, "command", f"{root}/plant/command")
        object.__setattr__(self, "plant_status", f"{root}/plant/status")
        object.__setattr__(self, "plant_control", f"{root}/plant/control")
        object.__setattr__(self, "controller_summary", f"{root}/controller/summary")
        object.__setattr__(self, "controller_trace_root", f"{root}/controller/trace")
        object.__setattr__(self, "controller_status", f"{root}/controller/status")
        object.__setattr__(self, "controller_alive", f"{root}/controller/alive")
        object.__setattr__(self, "controller_rpc", f"{root}/controller/rpc")
        object.__setattr__(self, "bench_ping", f"{root}/bench/ping")
        object.__setattr__(self, "bench_pong", f"{root}/bench/pong")

    def controller_trace(self, valve: str) -> str:
        if valve not in VALVE_NAMES:
            raise ValueError(f"unknown valve {valve!r}; valves are {', '.join(VALVE_NAMES)}")
        return f"{self.controller_trace_root}/{valve}"


# ---------------------------------------------------------------------------------------- encoding
class _ThreadPacker(threading.local):
    """msgpack.Packer is not thread-safe: one per thread, created once, reused for every message."""

    def __init__(self) -> None:
        self.packer = msgpack.Packer(use_bin_type=True, autoreset=True)


_PACKERS = _ThreadPacker()


def encode_sample(sample: PlantSample) -> bytes:
    """One tick's sample (hot path: one dict, one list, no checks beyond four LVDT values)."""
    l0, l1, l2, l3 = sample.lvdt_mm
    return _PACKERS.packer.pack({
        "v": SCHEMA_VERSION,
        "seq": int(sample.seq),
        "t": float(sample.time_s),
        "crank_deg": float(sample.crank_deg),
        "enc": int(sample.encoder_count),
        "lvdt_mm": [float(l0), float(l1), float(l2), float(l3)],
        "supply_bar": float(sample.supply_bar),
        "faults": int(sample.fault_flags),
    })


def encode_command(seq: int, servo_v, horizon: Horizon | None = None) -> bytes:
    """The command computed from sample `seq`: four servo voltages in VALVE_NAMES order (hot path), for
    the tick after sample `seq`; with a horizon (rig.Horizon, its setpoints n x 4, numpy), what the n
    ticks after that one play if their own commands are late: the setpoints as float32 bytes
    ("horizon"), the inner gain per valve ("horizon_gain", V/mm, 0: the setpoints are volts) and the
    servo limit ("horizon_limit_v")."""
    v0, v1, v2, v3 = servo_v
    message = {"v": SCHEMA_VERSION, "seq": int(seq), "servo_v": [float(v0), float(v1), float(v2), float(v3)]}
    if horizon is not None:
        setpoints = horizon.setpoints
        if not 1 <= len(setpoints) <= MAX_HORIZON_TICKS:
            raise ValueError(f"horizon: 1..{MAX_HORIZON_TICKS} ticks, got {len(setpoints)}")
        g0, g1, g2, g3 = horizon.gain_v_per_mm
        message["horizon"] = setpoints.astype(HORIZON_DTYPE).tobytes()
        message["horizon_gain"] = [float(g0), float(g1), float(g2), float(g3)]
        message["horizon_limit_v"] = float(horizon.limit_v)
    return _PACKERS.packer.pack(message)


@dataclass(frozen=True)
class CommandHorizon:
    """How far ahead each command predicts (HeadController.predict): every command carries the commands
    predicted for the `ticks` ticks after its own, and every `long_every`-th (by seq) for `long_ticks`,
    so that a plant whose commands are late plays the prediction for a short delay from the latest
    message and for a long stall from the latest long one. ticks 0 and long_ticks 0: single commands."""

    ticks: int = 20
    long_ticks: int = 300
    long_every: int = 25

    def __post_init__(self) -> None:
        for name in ("ticks", "long_ticks", "long_every"):
            value = getattr(self, name)
            if type(value) is not int or value < 0:
                raise ValueError(f"horizon {name} must be a non-negative integer, got {value!r}")
        if self.long_ticks > MAX_HORIZON_TICKS:
            raise ValueError(f"horizon long_ticks must be at most {MAX_HORIZON_TICKS}, got {self.long_ticks}")
        if self.long_ticks and self.long_ticks < self.ticks:
            raise ValueError(f"horizon long_ticks ({self.long_ticks}) must be 0 or at least ticks ({self.ticks})")
        if self.long_every < 1:
            raise ValueError("horizon long_every must be at least 1")

    def ticks_for(self, seq: int, answered: int | None = None) -> int:
        """How many predicted ticks the command answering sample `seq` carries: long_ticks if a multiple
        of long_every lies in (answered, seq], the seq answered before (None: seq is that multiple)."""
        if not self.long_ticks:
            return self.ticks
        if answered is None or answered >= seq:
            return self.long_ticks if seq % self.long_every == 0 else self.ticks
        return self.long_ticks if seq // self.long_every > answered // self.long_every else self.ticks


# ---------------------------------------------------------------------------------------- decoding
_UNPACK_ERRORS = (ValueError, TypeError, OverflowError, RecursionError, msgpack.UnpackException)


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _unpack_map(payload, what: str) -> dict:
    """Bytes -> a msgpack map with the right schema version."""
    if isinstance(payload, zenoh.ZBytes):
        payload = payload.to_bytes()
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError(f"{what}: payload must be bytes")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError(f"{what}: payload over {MAX_PAYLOAD_BYTES} bytes")
    try:
        message = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except _UNPACK_ERRORS:
        raise WireError(f"{what}: not a msgpack message") from None
    if type(message) is not dict:
        raise WireError(f"{what}: not a msgpack map")
    if "v" not in message:
        raise WireError(f"{what}: missing schema version 'v'")
    version = message["v"]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise WireError(f"{what}: schema version must be {SCHEMA_VERSION}, got {_short(version)}")
    return message


def _require_fields(message: dict, what: str, fields: frozenset[str]) -> None:
    if message.keys() != fields:
        missing = sorted(fields - message.keys())
        if missing:
            raise WireError(f"{what}: missing field(s) {', '.join(missing)}")
        extra = sorted(_short(k) for k in message.keys() - fields)
        raise WireError(f"{what}: unexpected field(s) {', '.join(extra[:5])}")


def _is_number(value) -> bool:
    return (type(value) is float or type(value) is int) and math.isfinite(value)


def _number(message: dict, name: str, what: str) -> float:
    value = message[name]
    if not _is_number(value):
        raise WireError(f"{what}: {name} must be a finite number")
    return float(value)


def _integer(message: dict, name: str, what: str, *, non_negative: bool = False) -> int:
    value = message[name]
    if type(value) is not int or (non_negative and value < 0):
        raise WireError(f"{what}: {name} must be a{' non-negative' if non_negative else 'n'} integer")
    return value


def _four_numbers(message: dict, name: str, what: str) -> tuple[float, float, float, float]:
    values = message[name]
    if type(values) is not list or len(values) != N_VALVES or not all(_is_number(x) for x in values):
        raise WireError(f"{what}: {name} must be {N_VALVES} finite numbers")
    v0, v1, v2, v3 = values
    return float(v0), float(v1), float(v2), float(v3)


_SAMPLE_FIELDS = frozenset({"v", "seq", "t", "crank_deg", "enc", "lvdt_mm", "supply_bar", "faults"})
_COMMAND_FIELDS = frozenset({"v", "seq", "servo_v"})
_COMMAND_HORIZON_FIELDS = _COMMAND_FIELDS | {"horizon", "horizon_gain", "horizon_limit_v"}


def decode_sample(payload) -> PlantSample:
    """A sample payload -> PlantSample, or WireError."""
    m = _unpack_map(payload, "sample")
    _require_fields(m, "sample", _SAMPLE_FIELDS)
    return PlantSample(
        seq=_integer(m, "seq", "sample", non_negative=True),
        time_s=_number(m, "t", "sample"),
        crank_deg=_number(m, "crank_deg", "sample"),
        encoder_count=_integer(m, "enc", "sample"),
        lvdt_mm=_four_numbers(m, "lvdt_mm", "sample"),
        supply_bar=_number(m, "supply_bar", "sample"),
        fault_flags=_integer(m, "faults", "sample", non_negative=True),
    )


def decode_command(payload) -> tuple[int, tuple[float, float, float, float]]:
    """A command payload -> (seq, four servo voltages), or WireError; a horizon is checked, not returned."""
    seq, servo_v, _ = decode_command_horizon(payload)
    return seq, servo_v


def decode_command_horizon(payload):
    """A command payload -> (seq, four servo voltages, horizon), or WireError. horizon: None, or a
    rig.Horizon whose setpoints (for ticks seq+1 ... seq+n) are a read-only n x 4 float32 array of finite
    values, its gains finite and at least 0, its limit finite and positive."""
    import numpy as np

    m = _unpack_map(payload, "command")
    if "horizon" in m:
        _require_fields(m, "command", _COMMAND_HORIZON_FIELDS)
    else:
        _require_fields(m, "command", _COMMAND_FIELDS)
    seq, servo_v = _integer(m, "seq", "command", non_negative=True), _four_numbers(m, "servo_v", "command")
    raw = m.get("horizon")
    if raw is None:
        return seq, servo_v, None
    row = 4 * N_VALVES
    if type(raw) is not bytes or not raw or len(raw) % row or len(raw) // row > MAX_HORIZON_TICKS:
        raise WireError(f"command: horizon must be 1..{MAX_HORIZON_TICKS} ticks of {N_VALVES} float32 values")
    flat = np.frombuffer(raw, dtype=HORIZON_DTYPE)
    if not math.isfinite(np.add.reduce(flat, dtype=np.float64)):  # float32 values cannot overflow a float64 sum
        raise WireError("command: horizon values must be finite")
    gain = _four_numbers(m, "horizon_gain", "command")
    if min(gain) < 0.0:
        raise WireError(f"command: horizon_gain must be at least 0, got {_short(list(gain))}")
    limit_v = _number(m, "horizon_limit_v", "command")
    if not limit_v > 0.0:
        raise WireError(f"command: horizon_limit_v must be positive, got {_short(limit_v)}")
    return seq, servo_v, Horizon(flat.reshape(-1, N_VALVES), gain, limit_v)


# ---------------------------------------------------------------------------------------- plant status
# Field -> kind. The emulator publishes this about once a second on Keys.plant_status; the control
# queryable's replies carry the same fields (plus true_position_mm) as their "state".
PLANT_STATUS_FIELDS = {
    "rig": "str",
    "mode": "str",  # "lockstep" | "realtime"
    "running": "bool",  # false in the last status, published on the way out
    "fs_hz": "number",
    "ticks": "count",  # plant steps so far
    "time_s": "number",  # plant time of the latest sample
    "tick_rate_hz": "number",  # achieved over the last status period (wall); in the final status, the whole run
    "deadline_misses": "count",  # published samples whose command did not arrive in time
    "overruns": "count",  # realtime: fell more than CATCH_UP_S (1 ms) behind the wall clock and re-anchored
    "samples_published": "count",
    "samples_dropped": "count",  # fault injection
    "commands_received": "count",  # valid commands, any seq
    "commands_applied": "count",  # handed to the plant in time
    # the ticks applied so far: {on_time (the tick's own command came in time), from_horizon (an earlier
    # message's prediction for it was played), uncovered (nothing covered it: the last command held),
    # age_ticks: {p50, p99, max} of the commands applied (0: on time; 63 stands for 63 or more)};
    # lockstep: every tick on time
    "command_horizon": "map",
    "commands_late": "count",  # seq of a published sample whose deadline had passed
    "commands_stale": "count",  # duplicates and seqs of no published sample
    "commands_malformed": "count",  # payloads that failed to decode
    "commands_dropped": "count",  # fault injection, inside the plant
    "watchdog_active": "bool",
    "watchdog_trips": "count",
    "faults": "str_list",  # names of the fault flags in the latest sample
    "fault_settings": "map",  # the injected faults as the plant has them
    "speed": "map",  # the speed schedule, {"breakpoints": [[cycle, rpm], ...]}
    # sample put to command arrival (us), {median, p99, max, n}, of the commands (in time or late) since
    # the previous status; in the final status (running false), of the whole run (its latest 2**20)
    "command_rtt_us": "map",
    # lockstep: {count, reason, active}: how often the controller was found gone, why the last time
    # ("timeout": no command for the controller timeout; "liveliness": its token was dropped; null:
    # never), and whether the plant is running without commands now
    "controller_lost": "map",
}
_STATUS_FIELDS = frozenset(PLANT_STATUS_FIELDS) | {"v"}


def _check_kind(value, kind: str) -> bool:
    if kind == "str":
        return type(value) is str
    if kind == "bool":
        return type(value) is bool
    if kind == "number":
        return _is_number(value)
    if kind == "count":
        return type(value) is int and value >= 0
    if kind == "str_list":
        return type(value) is list and all(type(x) is str for x in value)
    if kind == "map":
        return type(value) is dict
    raise AssertionError(kind)


def encode_plant_status(status: dict) -> bytes:
    """A status map with the PLANT_STATUS_FIELDS (plain Python values)."""
    return msgpack.packb({"v": SCHEMA_VERSION, **status}, use_bin_type=True)


def decode_plant_status(payload) -> dict:
    """A plant status payload -> dict of PLANT_STATUS_FIELDS (without "v"), or WireError."""
    m = _unpack_map(payload, "plant status")
    _require_fields(m, "plant status", _STATUS_FIELDS)
    for name, kind in PLANT_STATUS_FIELDS.items():
        if not _check_kind(m[name], kind):
            raise WireError(f"plant status: {name} must be a {kind.replace('_', ' ')}")
    del m["v"]
    return m


# ---------------------------------------------------------------------------------------- replies
# Both queryables, plant control and the controller RPC, answer a request with one reply:
#   {"v": 1, "ok": bool, "result": {...} | None, "error": {"code", "message", "violations": [...]} | None}
# result when ok, error when not. Error codes: "bad_request" (a request that does not decode, or
# arguments the op does not take), "invalid" (a value refused: a fault setting or speed the plant
# refuses, a strategy the rig cannot run; violations list valve, event, limit, message, value, bound),
# "conflict" (e.g. a transient on a valve with one pending), "not_found", "unavailable" (stopping,
# busy, or too slow), "internal" (the answering side failed on the request: a defect).
RPC_ERROR_CODES = ("bad_request", "invalid", "conflict", "not_found", "payload_too_large", "unavailable", "internal")
_REPLY_FIELDS = frozenset({"v", "ok", "result", "error"})
_ERROR_FIELDS = frozenset({"code", "message", "violations"})


def encode_rpc_reply(result: dict | None = None, *, code: str | None = None, message: str | None = None,
                     violations: list | None = None) -> bytes:
    """A reply of either queryable: ok with a result, or (code given) an error with its message and
    violations."""
    if code is None:
        return msgpack.packb({"v": SCHEMA_VERSION, "ok": True, "result": result, "error": None}, use_bin_type=True)
    if code not in RPC_ERROR_CODES:
        raise ValueError(f"unknown rpc error code {code!r}")
    error = {"code": code, "message": message or code, "violations": violations or []}
    return msgpack.packb({"v": SCHEMA_VERSION, "ok": False, "result": None, "error": error}, use_bin_type=True)


def _decode_reply(payload, what: str) -> dict:
    """A reply -> {"ok", "result", "error"}, or WireError."""
    m = _unpack_map(payload, what)
    _require_fields(m, what, _REPLY_FIELDS)
    ok, result, error = m["ok"], m["result"], m["error"]
    if type(ok) is not bool:
        raise WireError(f"{what}: ok must be a boolean")
    if ok and (type(result) is not dict or error is not None):
        raise WireError(f"{what}: an ok reply has a result map and no error")
    if not ok and (result is not None or type(error) is not dict or error.keys() != _ERROR_FIELDS
                   or type(error["code"]) is not str or type(error["message"]) is not str
                   or type(error["violations"]) is not list):
        raise WireError(f"{what}: an error reply has no result and an error map with code, message and violations")
    del m["v"]
    return m


# ---------------------------------------------------------------------------------------- plant control
# The result of every op is the plant state after it: the PLANT_STATUS_FIELDS plus true_position_mm
# and engine_cycle (1 + the crank's total angle / 720: the cycles the speed breakpoints count in).
# Errors: bad_request (the request does not decode), invalid (the plant refuses the faults or speed:
# nothing changed), unavailable (the emulator is stopping), internal (the emulator failed on the request:
# a defect, logged; its loop runs on).
CONTROL_OPS = ("get", "set_faults", "set_speed")
_CONTROL_FIELDS = {
    "get": frozenset({"v", "op"}),
    "set_faults": frozenset({"v", "op", "faults"}),  # faults: {setting: value}, see ValveHeadPlant.set_faults
    "set_speed": frozenset({"v", "op", "speed"}),  # speed: {"breakpoints": [[cycle, rpm], ...]}
}


@dataclass(frozen=True)
class ControlRequest:
    """A decoded plant-control request. faults / speed are set for their op only."""

    op: str
    faults: dict | None = None
    speed: dict | None = None


def encode_control_request(op: str, *, faults: dict | None = None, speed: dict | None = None) -> bytes:
    """{"v", "op"} plus "faults" or "speed" when given."""
    message = {"v": SCHEMA_VERSION, "op": op}
    if faults is not None:
        message["faults"] = faults
    if speed is not None:
        message["speed"] = speed
    return msgpack.packb(message, use_bin_type=True)


def decode_control_request(payload) -> ControlRequest:
    """A plant-control request payload -> ControlRequest, or WireError. Values are checked by the plant."""
    m = _unpack_map(payload, "plant control")
    op = m.get("op")
    if type(op) is not str or op not in _CONTROL_FIELDS:
        raise WireError(f"plant control: op must be one of {', '.join(CONTROL_OPS)}")
    _require_fields(m, "plant control", _CONTROL_FIELDS[op])
    if op == "set_faults":
        faults = m["faults"]
        if type(faults) is not dict or not faults:
            raise WireError("plant control: faults must be a non-empty map")
        return ControlRequest(op, faults=faults)
    if op == "set_speed":
        if type(m["speed"]) is not dict:
            raise WireError("plant control: speed must be a map")
        return ControlRequest(op, speed=m["speed"])
    return ControlRequest(op)


def decode_control_reply(payload) -> dict:
    """A plant-control reply payload -> {"ok", "result" (the plant state), "error"}, or WireError."""
    return _decode_reply(payload, "plant control reply")


# ---------------------------------------------------------------------------------------- controller
# Controller publications are msgpack maps {"v": 1, ...}; see the README for their fields:
#   summary: the cycle figures of `ffva simulate --json` (cycle, rpm_mean, strategy, faults, valves{...});
#   trace/<valve>: {"cycle", "valve", "ticks" (of the whole cycle), "offset" (of this message's first
#                   tick), "n" (ticks in this message), "dtype": {array: numpy dtype string},
#                   "time_s", "crank_deg", "desired_mm", "measured_mm", "command_v", "mode", "seq", "rpm",
#                   "faults", "plant_faults"} where each array is the raw little-endian bytes of n values
#                   (ndarray.tobytes(); TRACE_DTYPES: time_s float64, mode uint8 (0 seat, 1 opening, 2 lift,
#                   3 closing), seq (the tick's sample number) uint64, faults (the controller's fault word of
#                   the tick, controller.fault_names) and plant_faults (the sample's rig.FAULT_* bits) uint32,
#                   the rest float32; rpm is the controller's speed estimate at the tick). A cycle longer than
#                   TRACE_MAX_TICKS comes in several messages (offset 0, 600, ...).
#                   encode_trace / decode_trace (numpy arrays) do this;
#   status: state, strategy, faults, timing (tick latency and compute time median/p99/max), counters.
# The controller RPC (queryable at controller_rpc) takes {"v": 1, "op": OP, **arguments}; RPC_ARGUMENTS
# declares the ops and the arguments each takes (any may be left out). The decoder refuses other
# fields; the values are checked by the op (ffva_service.controller_rpc). Results:
#   get_state        -> cycle, rpm, strategy, pending, modes, faults, timing, counters, ...
#   get_strategy     -> {"strategy": {...}, "cycle": now}
#   set_strategy     -> {"cycle": the cycle it takes effect, "strategy", "cancelled_transients", "superseded":
#                        [{"cycle", "strategy": name, "source", "transients"}, ...] (the changes scheduled from
#                        that cycle on, which it replaced), "superseded_more": how many more were not listed,
#                        "dry_run"} (a dry run: the same answer and refusals, nothing changed)
#   get_schedule     -> {"cycle": now, "changes": [{"cycle", "strategy", "source": "put" | "patch" | "transient"
#                        | None, "transients": [id, ...]}, ...] (earliest first), "more": later ones not listed}
#   unschedule_strategy -> {"cycle", "cancelled": {"cycle", "strategy": name, "source", "transients"}, "strategy":
#                        what that cycle plays now} (a started cycle or a transient's step: conflict; no change
#                        scheduled there: not_found)
#   transient        -> the transient: {"id", "kind", "valves", "cycles": [...], ...}
#   list_transients  -> {"pending": [...], "past": [...]}
#   cancel_transient -> the transient, "state": "cancelled" (a pending one only: started or over is
#                       conflict, an unknown id not_found)
#   history          -> {"cycles": [summary, ...], "last"}
#   reload_models    -> {"cycle": the cycle the data dir's models/<valve>.json take effect,
#                        "models": {valve: {source, ...}}}
#   reset_learned    -> {"cycle": the first cycle without them, "kinds", "valves"}: the learned state
#                       named is forgotten at the next cycle boundary
#   export_memories  -> {"memories": the memory bank as memory.json holds it (of the valves asked),
#                        "cycle": now}
#   import_memories  -> {"cycle": the first cycle that plays them, "memories": [key, ...]}
_AT_CYCLE = "int | None: the cycle it takes effect (None: the next)"
_STRATEGY = "a preset name | a strategy map {name, valves}"
RPC_ARGUMENTS = {
    "get_state": {},
    "get_strategy": {},
    "set_strategy": {"strategy": f"{_STRATEGY} | None", "valves": "{valve: [event, ...]} | None (some valves' events;"
                     " exactly one of strategy and valves)", "at_cycle": _AT_CYCLE,
                     "dry_run": "bool (default false): judge the write and answer what it would do, changing nothing"},
    "transient": {"kind": '"lift" | "duration" | "phase" | "mode"', "valves": "[valve, ...]",
                  "value": "number (not for mode)", "strategy": f"{_STRATEGY} (mode only)",
                  "ramp_cycles": "int (0, the default: a step)", "at_cycle": _AT_CYCLE},
    "get_schedule": {},
    "unschedule_strategy": {"cycle": "int: the cycle of a scheduled strategy change"},
    "list_transients": {},
    "cancel_transient": {"id": "int: a transient's id"},
    "history": {"last": "int: how many cycle summaries, newest last (default 10)"},
    "reload_models": {"at_cycle": _AT_CYCLE},
    "reset_learned": {"kinds": '["memories" | "integrators", ...]', "valves": "[valve, ...] | None (every valve)"},
    "export_memories": {"valves": "[valve, ...] | None (every valve)"},
    "import_memories": {"memories": "a memory bank as memory.json holds it: {schema, memories: {key: [value, ...]}}"},
}
CONTROLLER_OPS = tuple(RPC_ARGUMENTS)


def encode_controller_message(message: dict) -> bytes:
    """Any controller publication (summary, trace, status): a map with "v" added."""
    return msgpack.packb({"v": SCHEMA_VERSION, **message}, use_bin_type=True)


def decode_controller_message(payload, what: str = "controller message") -> dict:
    """A controller publication -> dict without "v", or WireError."""
    m = _unpack_map(payload, what)
    del m["v"]
    return m


TRACE_DTYPES = {"time_s": "<f8", "crank_deg": "<f4", "desired_mm": "<f4", "measured_mm": "<f4",
                "command_v": "<f4", "mode": "|u1", "seq": "<u8", "rpm": "<f4", "faults": "<u4",
                "plant_faults": "<u4"}
TRACE_SHARED = ("time_s", "crank_deg", "seq", "rpm", "faults", "plant_faults")  # the same in every valve's trace
TRACE_MAX_TICKS = 600  # per message: 45 bytes a tick, so a part (27 kB) stays well under MAX_MESSAGE_BYTES
_TRACE_FIELDS = frozenset({"v", "cycle", "valve", "ticks", "offset", "n", "dtype", *TRACE_DTYPES})


def encode_trace(cycle: int, valve: str, arrays: dict, *, ticks: int | None = None, offset: int = 0) -> bytes:
    """One trace message: arrays maps each TRACE_DTYPES name to n values (anything numpy takes)."""
    import numpy as np

    if valve not in VALVE_NAMES:
        raise ValueError(f"unknown valve {valve!r}")
    data = {name: np.ascontiguousarray(arrays[name], dtype=dtype) for name, dtype in TRACE_DTYPES.items()}
    n = len(data["time_s"])
    if n > TRACE_MAX_TICKS or any(len(a) != n for a in data.values()):
        raise ValueError(f"trace: every array needs the same length, at most {TRACE_MAX_TICKS}")
    message = {"v": SCHEMA_VERSION, "cycle": int(cycle), "valve": valve, "ticks": int(n if ticks is None else ticks),
               "offset": int(offset), "n": n, "dtype": dict(TRACE_DTYPES)}
    message.update({name: a.tobytes() for name, a in data.items()})
    return msgpack.packb(message, use_bin_type=True)


def decode_trace(payload) -> dict:
    """A trace payload -> dict with numpy arrays (read-only views of the payload), or WireError."""
    import numpy as np

    m = _unpack_map(payload, "trace")
    _require_fields(m, "trace", _TRACE_FIELDS)
    for name in ("cycle", "ticks", "offset", "n"):
        _integer(m, name, "trace", non_negative=True)
    n = m["n"]
    if m["valve"] not in VALVE_NAMES or m["dtype"] != TRACE_DTYPES or m["offset"] + n > m["ticks"]:
        raise WireError("trace: bad valve, dtype map or offset")
    for name, dtype in TRACE_DTYPES.items():
        raw = m[name]
        if type(raw) is not bytes or len(raw) != n * np.dtype(dtype).itemsize:
            raise WireError(f"trace: {name} must be {n} values of {dtype}")
        m[name] = np.frombuffer(raw, dtype=dtype)
    del m["v"]
    return m


def encode_rpc_request(op: str, **args) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, "op": op, **args}, use_bin_type=True)


def decode_rpc_request(payload) -> tuple[str, dict]:
    """A controller RPC request -> (op, arguments), or WireError: an unknown op, or an argument the op
    does not take (RPC_ARGUMENTS). The values are checked by the op."""
    m = _unpack_map(payload, "controller rpc")
    op = m.pop("op", None)
    if type(op) is not str or op not in CONTROLLER_OPS:
        raise WireError(f"controller rpc: op must be one of {', '.join(CONTROLLER_OPS)}")
    del m["v"]
    allowed = RPC_ARGUMENTS[op]
    unknown = [k for k in m if k not in allowed]
    if unknown:
        raise WireError(f"{op}: unknown field(s) {', '.join(repr(k)[:40] for k in unknown[:5])}"
                        + (f"; fields are {', '.join(sorted(allowed))}" if allowed else f"; {op} takes none"))
    return op, m


def decode_rpc_reply(payload) -> dict:
    """A controller RPC reply -> {"ok", "result", "error"}, or WireError."""
    return _decode_reply(payload, "controller rpc reply")


# ---------------------------------------------------------------------------------------- zenoh session
# Roles with a well-known port (port_base + offset); a "tool" listens on an ephemeral port.
ROLE_PORT_OFFSETS = {"emulator": 0, "controller": 1, "api": 2}
ROLES = (*ROLE_PORT_OFFSETS, "tool")


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def zenoh_config(role: str, *, port_base: int = DEFAULT_PORT_BASE, config_file: str | None = None) -> zenoh.Config:
    """The zenoh configuration of one process.

    Default: peer mode on loopback only. Each role listens on its well-known port (a tool on an
    ephemeral one) and connects to the well-known ports of the others, so any start order works.
    No multicast scouting; low-latency transport (QoS off), the same in every process: zenoh's
    default transport (universal, QoS on) made the bench's round trips slower (medians of 5 and 7 runs:
    floor 178 against 135 us, lockstep 293 against 250 us). Shared memory off: by default zenoh maps
    a 16 MB pool (and about 8 MB of watchdog state) the first time a message over 3 kB goes to a peer
    on the same host, which a soak saw as +9-13 % resident memory of the controller and the API; every
    message here also fits TCP on loopback well.

    The telemetry (controller summary, traces and status, plant status) is published with congestion
    control "block" (qos/publication), whatever the publisher asked for. A peer with zenoh's default
    configuration (QoS on, no low latency) and these processes fall back to the universal transport
    without QoS, whose queue (eclipse-zenoh 1.10.2) drops every droppable message to that peer from
    the first one it drops on (both 48 kB batches still full after wait_before_drop, 1 ms: a cycle's
    traces on a loaded box): it marks the data priority congested, and taking a batch clears the
    control priority's mark. A blocking message waits instead (up to wait_before_close, 5 s, then
    zenoh closes that transport). Over the low-latency transport the congestion control changes
    nothing (it writes in the publishing thread); samples and commands keep their own.
    A config_file (zenoh JSON5) replaces all of this.
    """
    if config_file is not None:
        try:
            return zenoh.Config.from_file(config_file)
        except zenoh.ZError as exc:
            raise ValueError(f"zenoh config {config_file}: {exc}") from None
    if role not in ROLES:
        raise ValueError(f"unknown zenoh role {role!r}; roles are {', '.join(ROLES)}")
    if type(port_base) is not int or not 1 <= port_base <= 65535 - 2:
        raise ValueError(f"zenoh port base must be an integer in 1..65533, got {port_base!r}")
    own = ROLE_PORT_OFFSETS.get(role)
    listen = [loopback_endpoint(0 if own is None else port_base + own)]
    connect = [loopback_endpoint(port_base + offset) for offset in ROLE_PORT_OFFSETS.values() if offset != own]
    document = {
        "mode": "peer",
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"unicast": {"lowlatency": True, "qos": {"enabled": False}},
                      "shared_memory": {"enabled": False}},
        "qos": {"publication": [{"key_exprs": ["ffva/*/controller/summary", "ffva/*/controller/trace/*",
                                               "ffva/*/controller/status", "ffva/*/plant/status"],
                                 "config": {"congestion_control": "block"}}]},
    }
    return zenoh.Config.from_json5(json.dumps(document))


def config_endpoints(conf: zenoh.Config, section: str) -> list[str]:
    """The endpoints of `section` ("listen" or "connect"), for this process's mode."""
    endpoints = json.loads(conf.get_json(f"{section}/endpoints"))
    if isinstance(endpoints, dict):  # per-mode form, {"router": [...], "peer": [...], ...}
        mode = json.loads(conf.get_json("mode")) or "peer"
        endpoints = endpoints.get(mode, [])
    return list(endpoints)


def reply_and_drop(query: zenoh.Query, key: str, payload: bytes) -> zenoh.ZError | None:
    """Answer a query of the queryable at key with payload and drop the query (its querier then knows
    there is no more); a reply zenoh refuses is returned, not raised: the querier times out on it."""
    try:
        query.reply(key, payload)
    except zenoh.ZError as exc:
        return exc
    finally:
        query.drop()
    return None


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """zenoh.open(conf); a failure (typically a busy port) is a RuntimeError naming the listen endpoints."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        listen = config_endpoints(conf, "listen")
        named = [e for e in listen if e in str(exc)] or listen
        raise RuntimeError(f"zenoh: cannot open a session listening on {', '.join(named) or '(nothing)'}"
                           f" (port in use?): {exc}") from None

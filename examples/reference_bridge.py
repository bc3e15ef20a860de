#!/usr/bin/env python3
"""A reference I/O bridge for the FFVA controller: a plant of its own behind the wire contract.

`ffva up --plant external` (or `ffva controller` and `ffva identify` on their own) serve whatever process
publishes the plant's samples and applies its commands on the rig's zenoh keys. This file is such a
process, written against docs/bridge.md alone: it imports nothing of the project (only zenoh, msgpack,
numpy and the standard library), so it shows what a rig's bridge has to do and nothing more.

What it demonstrates:

- the sample message, one per tick on ffva/<rig>/plant/sample: seq from 0 stepping by one, t = seq / fs
  (plant time), the crank as a cumulative encoder count (3600 a revolution) and its angle in the 720 deg
  cycle, four LVDT readings in valve order, the supply pressure, the fault bits;
- the command message on ffva/<rig>/plant/command, decoded as strictly as the controller's own decoder
  (exact fields, four finite numbers, a horizon of whole float32 rows);
- the tick rule: tick k publishes sample k, takes the command answering it, and that command drives the
  plant over the plant interval after the next sample (one whole tick of command delay, which the design
  models include); a command is only ever applied to the tick it was made for, or, from a horizon, to the
  tick its entry is for; a tick nothing covers holds the last command;
- lockstep: each tick waits for its own command (the controller's and `ffva identify`'s), up to
  --timeout-ms of wall time; then the controller counts as gone and the bridge runs on at the wall-clock
  period without waiting, its watchdog seating the valves after --watchdog-ms of plant time and setting
  the command_timeout bit; the first command heard again ends both;
- plant/status once a second with mode "lockstep" (so the controller sends no horizon), and a plant/control
  queryable that answers "get" and refuses the emulator's fault injection and speed schedule.

Its plant: per valve a stable second-order system from servo volts to mm (--natural-hz 300, --damping 0.7,
--gain-mm-per-v 1: 1 V held gives 1 mm), stepped exactly (zero-order hold) each tick, on a hard stop the
piston cannot go below (--stop-mm -0.5); LVDT noise (--lvdt-noise-mm 0.002, seeded); a crank at a constant
--rpm; a healthy constant supply (206.8 bar). With the controller's inner loop (servo = 1 V/mm times the
lift error) the loop is stable and settles at half its reference; the controller's dwell integrators
and its learning make up the rest. The stop lies below -0.1 mm, the level the controller holds the piston
at in the seat dwell (0.1 mm below the valve seat): with the stop at that level itself, the seat
regulator only ever sees errors of one sign and the closing ramps end on the stop early (docs/bridge.md).

    python examples/reference_bridge.py --rig rig0 --zenoh-port-base 7447
    ffva identify --rig rig0 --data-dir data/rig0      # the bridge's models, first
    ffva controller --rig rig0 --data-dir data/rig0
"""
from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time

import msgpack
import numpy as np
import zenoh

VALVES = ("intake_front", "intake_rear", "exhaust_front", "exhaust_rear")  # the order of every 4-list
SCHEMA_VERSION = 1
FAULT_COMMAND_TIMEOUT = 1 << 0  # the watchdog is seating the valves: no valid command for --watchdog-ms
FAULT_COMMAND_LATE = 1 << 6  # the last tick played a prediction older than LATE_AFTER_S, or nothing
FAULT_NAMES = {FAULT_COMMAND_TIMEOUT: "command_timeout", FAULT_COMMAND_LATE: "command_late"}
LATE_AFTER_S = 0.85e-3
MAX_HORIZON_TICKS = 2000
SERVO_LIMIT_V = 10.0
STOP_MM = -0.5  # the piston's hard stop (--stop-mm), below the controller's seat-dwell level (-0.1 mm)
WATCHDOG_SEAT_SPEED_M_S = 0.5  # the watchdog's reference falls at this speed ...
WATCHDOG_TARGET_MM = -1.0  # ... down to here (below the stop: the piston rests on it)
SUPPLY_BAR = 206.8
COUNTS_PER_REV = 3600
CYCLE_DEG = 720.0
STATUS_PERIOD_S = 1.0
WAIT_SLICE_S = 0.05  # a lockstep wait publishes the status between slices
AGE_BINS = 64


class ContractError(ValueError):
    """A command that does not follow the wire contract."""


# ------------------------------------------------------------------------------------------- wire
def keys(rig: str) -> dict:
    root = f"ffva/{rig}"
    return {"sample": f"{root}/plant/sample", "command": f"{root}/plant/command", "status": f"{root}/plant/status",
            "control": f"{root}/plant/control", "alive": f"{root}/controller/alive"}


def encode_sample(seq: int, fs_hz: float, enc: int, crank_deg: float, lvdt_mm, faults: int) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, "seq": seq, "t": seq / fs_hz, "crank_deg": crank_deg, "enc": enc,
                          "lvdt_mm": [float(x) for x in lvdt_mm], "supply_bar": SUPPLY_BAR, "faults": faults},
                         use_bin_type=True)


def _finite_number(x) -> bool:
    return type(x) in (int, float) and math.isfinite(x)


def decode_command(payload: bytes):
    """(seq, servo_v as 4 floats, horizon), or ContractError. horizon: None, or (setpoints as an n x 4 float
    array, the inner gain per valve in V/mm as 4 floats, the servo limit in V)."""
    try:
        m = msgpack.unpackb(payload, raw=False)
    except (ValueError, TypeError, msgpack.UnpackException):
        raise ContractError("not msgpack") from None
    if type(m) is not dict or m.get("v") != SCHEMA_VERSION or type(m.get("v")) is not int:
        raise ContractError("not a version-1 map")
    if set(m) not in ({"v", "seq", "servo_v"}, {"v", "seq", "servo_v", "horizon", "horizon_gain", "horizon_limit_v"}):
        raise ContractError("wrong fields")
    seq, servo_v = m["seq"], m["servo_v"]
    if type(seq) is not int or seq < 0:
        raise ContractError("seq must be a non-negative integer")
    if type(servo_v) is not list or len(servo_v) != 4 or not all(_finite_number(x) for x in servo_v):
        raise ContractError("servo_v must be 4 finite numbers")
    horizon = m.get("horizon")
    if horizon is not None:
        if type(horizon) is not bytes or not horizon or len(horizon) % 16 or len(horizon) // 16 > MAX_HORIZON_TICKS:
            raise ContractError("horizon must be 1..2000 rows of 4 float32")
        setpoints = np.frombuffer(horizon, dtype="<f4").reshape(-1, 4).astype(float)
        if not np.isfinite(setpoints).all():
            raise ContractError("horizon values must be finite")
        gain, limit_v = m["horizon_gain"], m["horizon_limit_v"]
        if type(gain) is not list or len(gain) != 4 or not all(_finite_number(x) and x >= 0 for x in gain):
            raise ContractError("horizon_gain must be 4 finite numbers of at least 0")
        if not (_finite_number(limit_v) and limit_v > 0):
            raise ContractError("horizon_limit_v must be a positive finite number")
        horizon = (setpoints, [float(x) for x in gain], float(limit_v))
    return seq, [float(x) for x in servo_v], horizon


def played_command(setpoint: list[float], gain: list[float], limit_v: float, lvdt_mm) -> list[float]:
    """The servo command a horizon entry gives: per valve with a positive gain, the inner loop closed on the
    reading of the tick's own sample, gain * (setpoint - reading) clipped to +-limit_v; with gain 0, the
    setpoint itself (volts)."""
    return [min(max(g * (r - y), -limit_v), limit_v) if g > 0 else r for r, g, y in zip(setpoint, gain, lvdt_mm)]


def zenoh_config(port_base: int, listen: list[str] | None, connect: list[str] | None) -> zenoh.Config:
    """The emulator's place on loopback: listen on port_base, connect to the controller (port_base + 1) and the
    API (port_base + 2); the same transport settings as the stack's processes."""
    document = {
        "mode": "peer",
        "listen": {"endpoints": listen or [f"tcp/127.0.0.1:{port_base}"]},
        "connect": {"endpoints": connect if connect is not None else
                    [f"tcp/127.0.0.1:{port_base + 1}", f"tcp/127.0.0.1:{port_base + 2}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"unicast": {"lowlatency": True, "qos": {"enabled": False}}, "shared_memory": {"enabled": False}},
        "qos": {"publication": [{"key_exprs": ["ffva/*/plant/status"], "config": {"congestion_control": "block"}}]},
    }
    return zenoh.Config.from_json5(json.dumps(document))


# ------------------------------------------------------------------------------------------- the plant
def _expm(m: np.ndarray) -> np.ndarray:
    """exp(m) by scaling and squaring a Taylor series (small, well-conditioned matrices)."""
    squarings = max(0, int(math.ceil(math.log2(max(np.abs(m).sum(axis=1).max(), 1e-12)))) + 1)
    a = m / 2.0**squarings
    result, term = np.eye(len(m)), np.eye(len(m))
    for i in range(1, 20):
        term = term @ a / i
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


class Plant:
    """Four valves, each x'' = w^2 (K u - x) - 2 zeta w x' (u servo volts, x mm), exact over a tick with the
    command held (zero-order hold), on a hard stop (stop_mm)."""

    def __init__(self, fs_hz: float, natural_hz: float, damping: float, gain_mm_per_v: float,
                 noise_mm: float, seed: int | None, stop_mm: float = STOP_MM) -> None:
        w = 2.0 * math.pi * natural_hz
        augmented = np.zeros((3, 3))  # [x, x', u]: the command held over the tick
        augmented[0, 1] = 1.0
        augmented[1, 0], augmented[1, 1], augmented[1, 2] = -w * w, -2.0 * damping * w, gain_mm_per_v * w * w
        step = _expm(augmented / fs_hz)
        self.phi, self.gamma = step[:2, :2], step[:2, 2]
        self.stop_mm = stop_mm
        self.x = np.full(4, stop_mm)  # position, mm: resting on the stop
        self.xdot = np.zeros(4)  # velocity, mm/s
        self.noise_mm = noise_mm
        self.rng = np.random.default_rng(seed)

    def step(self, servo_v: np.ndarray) -> None:
        x = self.phi[0, 0] * self.x + self.phi[0, 1] * self.xdot + self.gamma[0] * servo_v
        xdot = self.phi[1, 0] * self.x + self.phi[1, 1] * self.xdot + self.gamma[1] * servo_v
        on_stop = x < self.stop_mm  # an inelastic stop: the position held, the velocity into it lost
        self.x = np.where(on_stop, self.stop_mm, x)
        self.xdot = np.where(on_stop, np.maximum(xdot, 0.0), xdot)

    def lvdt_mm(self) -> np.ndarray:
        return self.x + self.noise_mm * self.rng.standard_normal(4) if self.noise_mm else self.x.copy()


def crank(seq: int, fs_hz: float, rpm: float) -> tuple[int, float]:
    """(encoder count since seq 0, the count's angle in the 720 deg cycle): 0 deg at seq 0, constant speed."""
    deg_per_count = 360.0 / COUNTS_PER_REV
    count = math.floor(6.0 * rpm * seq / fs_hz / deg_per_count + 1e-9)
    return count, (count * deg_per_count) % CYCLE_DEG


# ------------------------------------------------------------------------------------------- commands
class Commands:
    """The commands heard (zenoh's callback thread) and, per coming tick, the entry it will apply: of every
    command received, the one with the highest seq that covers the tick (its servo_v for its own tick,
    row j - 1 of its horizon for tick seq + j)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.plan: dict[int, tuple[int, list[float]]] = {}  # tick -> (seq of the command, servo_v)
        self.published = -1  # the last seq published: a command for a later one answers nothing
        self.next_tick = 0  # ticks before it are done: nothing is applied to them any more
        self.heard = False  # a command answering a published sample came since the loop last looked
        self.last_heard = False  # ... as take() found it
        self.put_at: dict[int, float] = {}  # seq -> wall time of its sample's put (the round trip)
        self.rtt_us: list[float] = []
        self.counts = {"received": 0, "late": 0, "stale": 0, "malformed": 0}

    def on_command(self, zsample: zenoh.Sample) -> None:
        arrived = time.perf_counter()
        try:
            seq, servo_v, horizon = decode_command(zsample.payload.to_bytes())
        except ContractError:
            with self.cond:
                self.counts["malformed"] += 1
            return
        with self.cond:
            self.counts["received"] += 1
            if seq > self.published:
                self.counts["stale"] += 1  # the seq of no sample published
                return
            entries = [(servo_v, None, 0.0)]  # the tick's own command: volts
            if horizon is not None:
                setpoints, gain, limit_v = horizon
                entries += [(row, gain, limit_v) for row in setpoints.tolist()]
            taken = 0
            for j, entry in enumerate(entries):
                tick = seq + j
                if tick >= self.next_tick and self.plan.get(tick, (-1,))[0] < seq:
                    self.plan[tick] = (seq, entry)
                    taken += 1
            if seq < self.next_tick:
                self.counts["late"] += 1  # its own tick is done (its horizon may still cover later ones)
            elif taken == 0:
                self.counts["stale"] += 1  # a duplicate
            if seq in self.put_at and len(self.rtt_us) < 100_000:  # the status empties it once a second
                self.rtt_us.append((arrived - self.put_at.pop(seq)) * 1e6)
            self.heard = True
            self.cond.notify()

    def published_sample(self, seq: int) -> None:
        with self.cond:
            self.published = seq
            self.put_at[seq] = time.perf_counter()
            self.put_at.pop(seq - 1000, None)

    def wait_own(self, seq: int, deadline: float) -> bool:
        """Wait until the command answering sample seq is in, or the wall clock reaches deadline."""
        with self.cond:
            while self.plan.get(seq, (-1,))[0] != seq:
                remaining = deadline - time.perf_counter()
                if remaining <= 0.0:
                    return False
                self.cond.wait(remaining)
            return True

    def take(self, tick: int, lvdt_mm) -> tuple[list[float] | None, int]:
        """The command tick `tick` applies and its age (tick - seq), or (None, -1): nothing covers it. A
        horizon entry closes the inner loop on lvdt_mm, the readings of sample `tick` (played_command)."""
        with self.cond:
            self.next_tick = tick + 1
            entry = self.plan.pop(tick, None)  # entries only ever go in for ticks not yet taken
            heard, self.heard = self.heard, False
        self.last_heard = heard
        if entry is None:
            return None, -1
        seq, (setpoint, gain, limit_v) = entry
        return (setpoint if gain is None else played_command(setpoint, gain, limit_v, lvdt_mm)), tick - seq


# ------------------------------------------------------------------------------------------- the bridge
class Bridge:
    def __init__(self, session: zenoh.Session, args: argparse.Namespace) -> None:
        self.args = args
        self.fs_hz = args.rate_hz
        self.period_s = 1.0 / self.fs_hz
        self.keys = keys(args.rig)
        self.plant = Plant(self.fs_hz, args.natural_hz, args.damping, args.gain_mm_per_v, args.lvdt_noise_mm, args.seed,
                           args.stop_mm)
        self.commands = Commands()
        self.late_after_ticks = max(1, int(LATE_AFTER_S * self.fs_hz + 1e-9))
        self.watchdog_ticks = max(1, round(args.watchdog_ms * 1e-3 * self.fs_hz))
        self.lock = threading.Lock()  # the state the control queryable reads
        self.seq = 0
        self.faults = 0
        self.pending_v = np.zeros(4)  # the command the next plant interval applies (one tick of delay)
        self.last_v = np.zeros(4)  # the last command taken: what an uncovered tick holds
        self.without_command = 0  # ticks in a row without a command
        self.watchdog_active = False
        self.watchdog_ref_mm = np.zeros(4)
        self.starved = False  # the controller is gone: tick at the wall-clock period, do not wait
        self.ages = [0] * AGE_BINS
        self.stats = {"samples_published": 0, "deadline_misses": 0, "on_time": 0, "from_horizon": 0, "uncovered": 0,
                      "watchdog_trips": 0, "controller_lost": 0}
        self.lost_reason: str | None = None
        self.rate = (0, time.perf_counter(), 0.0)  # (ticks, wall, rate) at the last status
        block, drop = zenoh.CongestionControl.BLOCK, zenoh.CongestionControl.DROP
        self.sample_pub = session.declare_publisher(self.keys["sample"], express=True, congestion_control=block)
        self.sample_pub_starved = session.declare_publisher(self.keys["sample"], express=True, congestion_control=drop)
        self.command_sub = session.declare_subscriber(self.keys["command"], self.commands.on_command)
        self.status_pub = self.control = None
        if not args.no_status:
            self.status_pub = session.declare_publisher(self.keys["status"])
            self.control = session.declare_queryable(self.keys["control"], self.on_control)
        self.next_status = 0.0

    # ---------------------------------------------------------------- the tick loop
    def run(self, ticks: int | None, stop: threading.Event) -> dict:
        while not self.sample_pub.matching_status.matching and not stop.is_set():  # tick 0 waits for a subscriber
            self.maybe_publish_status()
            stop.wait(0.005)
        next_wall = time.perf_counter()
        while not stop.is_set() and (ticks is None or self.seq < ticks):
            k = self.seq
            count, crank_deg = crank(k, self.fs_hz, self.args.rpm)
            readings = self.plant.lvdt_mm()
            payload = encode_sample(k, self.fs_hz, count, crank_deg, readings, self.faults)
            self.commands.published_sample(k)
            (self.sample_pub_starved if self.starved else self.sample_pub).put(payload)
            self.stats["samples_published"] += 1
            if self.starved:  # no waiting for a controller that is gone: the wall-clock period
                next_wall = max(next_wall + self.period_s, time.perf_counter())  # behind: re-anchor, no burst
                self.commands.wait_own(k, next_wall)
            elif not self.wait_lockstep(k, stop):
                if stop.is_set():
                    break  # stopped while waiting: this tick is not done
                self.starved = True
                self.stats["controller_lost"] += 1
                next_wall = time.perf_counter()
            servo_v, age = self.commands.take(k, readings.tolist())
            if self.commands.last_heard:
                self.starved = False
            self.apply(servo_v, age)
            self.maybe_publish_status()
        return self.status(running=False)

    def wait_lockstep(self, k: int, stop: threading.Event) -> bool:
        """Wait for command k while the controller is there: up to --timeout-ms of wall time, in slices
        between which the status is published."""
        deadline = time.perf_counter() + self.args.timeout_ms * 1e-3
        while not stop.is_set():
            if self.commands.wait_own(k, min(deadline, time.perf_counter() + WAIT_SLICE_S)):
                return True
            if time.perf_counter() >= deadline:
                self.lost_reason = "timeout"
                return False
            self.maybe_publish_status()
        return False

    def apply(self, servo_v: list[float] | None, age: int) -> None:
        """Tick k: the plant runs one interval on the command taken at tick k - 1 (or the watchdog's), and
        servo_v (tick k's entry, None: hold the last) becomes the command of the next interval."""
        stats = self.stats
        if servo_v is None:
            stats["uncovered"] += 1
        else:
            stats["on_time" if age == 0 else "from_horizon"] += 1
            self.ages[min(age, AGE_BINS - 1)] += 1
            self.last_v = np.clip(servo_v, -SERVO_LIMIT_V, SERVO_LIMIT_V)
        if age != 0:
            stats["deadline_misses"] += 1
        applied = self.pending_v
        if self.watchdog_active:  # a reference falling at 0.5 m/s; 1 mm/V: the reference is the command
            self.watchdog_ref_mm = np.maximum(self.watchdog_ref_mm - WATCHDOG_SEAT_SPEED_M_S * 1e3 * self.period_s,
                                              WATCHDOG_TARGET_MM)
            applied = self.watchdog_ref_mm / self.args.gain_mm_per_v
        self.plant.step(applied)
        self.pending_v = self.last_v
        if servo_v is not None:
            self.without_command = 0
            self.watchdog_active = False
        else:
            self.without_command += 1
            if not self.watchdog_active and self.without_command >= self.watchdog_ticks:
                self.watchdog_active = True
                self.watchdog_ref_mm = self.plant.x.copy()
                stats["watchdog_trips"] += 1
        late = servo_v is None or age > self.late_after_ticks
        with self.lock:
            self.seq += 1
            self.faults = (FAULT_COMMAND_TIMEOUT if self.watchdog_active else 0) | (FAULT_COMMAND_LATE if late else 0)

    # ---------------------------------------------------------------- status and control
    def status(self, *, running: bool = True, new_rtt_window: bool = True) -> dict:
        """The plant status, every field the controller's decoder requires; command_rtt_us over the round
        trips since the last status that started a new window."""
        with self.lock:
            seq, faults = self.seq, self.faults
        c, s = self.commands.counts, self.stats
        total = sum(self.ages)
        cum = np.cumsum(self.ages)
        age_q = {q: int(np.searchsorted(cum, f * total)) if total else 0 for q, f in (("p50", 0.5), ("p99", 0.99))}
        rtt = self.commands.rtt_us
        if new_rtt_window:
            self.commands.rtt_us = []
        return {
            "rig": self.args.rig, "mode": "lockstep", "running": running, "fs_hz": float(self.fs_hz), "ticks": seq,
            "time_s": seq / self.fs_hz, "tick_rate_hz": float(self.rate[2]), "deadline_misses": s["deadline_misses"],
            "overruns": 0, "samples_published": s["samples_published"], "samples_dropped": 0,
            "commands_received": c["received"], "commands_applied": s["on_time"],
            "command_horizon": {"on_time": s["on_time"], "from_horizon": s["from_horizon"], "uncovered": s["uncovered"],
                                "age_ticks": {**age_q, "max": max((i for i, n in enumerate(self.ages) if n), default=0)}},
            "commands_late": c["late"], "commands_stale": c["stale"], "commands_malformed": c["malformed"],
            "commands_dropped": 0, "watchdog_active": self.watchdog_active, "watchdog_trips": s["watchdog_trips"],
            "faults": [name for bit, name in FAULT_NAMES.items() if faults & bit], "fault_settings": {},
            "speed": {"breakpoints": [[1.0, float(self.args.rpm)]]},
            "command_rtt_us": {"median": float(np.median(rtt)) if rtt else 0.0,
                               "p99": float(np.percentile(rtt, 99)) if rtt else 0.0,
                               "max": float(max(rtt)) if rtt else 0.0, "n": len(rtt)},
            "controller_lost": {"count": s["controller_lost"], "reason": self.lost_reason, "active": self.starved},
        }

    def maybe_publish_status(self) -> None:
        now = time.perf_counter()
        if self.status_pub is None or now < self.next_status:
            return
        ticks, wall, _ = self.rate
        self.rate = (self.seq, now, (self.seq - ticks) / (now - wall) if now > wall else 0.0)
        self.next_status = now + STATUS_PERIOD_S
        self.status_pub.put(msgpack.packb({"v": SCHEMA_VERSION, **self.status()}, use_bin_type=True))

    def on_control(self, query: zenoh.Query) -> None:
        """plant/control: "get" answers the state; the emulator's set_faults and set_speed are refused."""
        try:
            request = msgpack.unpackb(query.payload.to_bytes() if query.payload is not None else b"", raw=False)
            op = request.get("op") if type(request) is dict and request.get("v") == SCHEMA_VERSION else None
        except (ValueError, TypeError, msgpack.UnpackException):
            op = None
        if op == "get":
            result = {**self.status(new_rtt_window=False), "true_position_mm": [float(x) for x in self.plant.x]}
            reply = {"v": SCHEMA_VERSION, "ok": True, "result": result, "error": None}
        else:
            code, message = (("invalid", f"a rig bridge does not take {op}") if op in ("set_faults", "set_speed")
                             else ("bad_request", "op must be get"))
            reply = {"v": SCHEMA_VERSION, "ok": False, "result": None,
                     "error": {"code": code, "message": message, "violations": []}}
        try:
            query.reply(self.keys["control"], msgpack.packb(reply, use_bin_type=True))
        finally:
            query.drop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="A reference I/O bridge with a plant of its own (four second-order valves, a crank at "
                    "constant speed), in the emulator's place on the rig's zenoh keys, in lockstep. "
                    "It imports nothing of the FFVA project. SIGINT/SIGTERM stop it.")
    parser.add_argument("--rig", default="rig0", help="rig name: the keys ffva/<rig>/plant/... (default rig0)")
    parser.add_argument("--zenoh-port-base", type=int, default=7447, metavar="PORT",
                        help="listen on 127.0.0.1:PORT (the emulator's port), connect to PORT+1 (controller) and"
                             " PORT+2 (API) (default 7447)")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT", default=None,
                        help="zenoh endpoint to listen on instead, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT", default=None,
                        help="zenoh endpoint to connect to instead of PORT+1 and PORT+2 (repeatable)")
    parser.add_argument("--rate-hz", type=float, default=10_000.0, help="tick rate (plant time; default 10000)")
    parser.add_argument("--rpm", type=float, default=1000.0, help="constant engine speed (default 1000)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the LVDT noise (default: fresh)")
    parser.add_argument("--lvdt-noise-mm", type=float, default=0.002, metavar="MM",
                        help="LVDT noise sigma (default 0.002; 0: none, but then a seated valve's reading never"
                             " changes, which `ffva identify` takes for a stuck LVDT)")
    parser.add_argument("--natural-hz", type=float, default=300.0, help="valve natural frequency (default 300)")
    parser.add_argument("--damping", type=float, default=0.7, help="valve damping ratio (default 0.7)")
    parser.add_argument("--gain-mm-per-v", type=float, default=1.0, help="valve static gain (default 1 mm/V)")
    parser.add_argument("--stop-mm", type=float, default=STOP_MM,
                        help=f"the piston's hard stop (default {STOP_MM:g} mm); keep it below the controller's seat-dwell"
                             " level, -0.1 mm (docs/bridge.md)")
    parser.add_argument("--timeout-ms", type=float, default=1000.0, metavar="MS",
                        help="lockstep: wait this long (wall) for a tick's command before the controller counts as"
                             " gone (default 1000)")
    parser.add_argument("--watchdog-ms", type=float, default=5.0, metavar="MS",
                        help="plant time without a command before the valves are seated (default 5)")
    parser.add_argument("--no-status", action="store_true",
                        help="serve no plant/status and no plant/control (the controller then sends horizons and"
                             " the API's /emulator answers 503)")
    stop_after = parser.add_mutually_exclusive_group()
    stop_after.add_argument("--ticks", type=int, default=None, help="stop after this many ticks")
    stop_after.add_argument("--seconds", type=float, default=None, help="stop after this much plant time")
    args = parser.parse_args(argv)
    if not (args.rate_hz > 0 and args.rpm > 0 and args.natural_hz > 0 and args.damping > 0 and args.gain_mm_per_v > 0
            and args.lvdt_noise_mm >= 0 and args.timeout_ms > 0 and args.watchdog_ms > 0):
        parser.error("rates, speed, plant figures and times must be positive (the noise may be 0)")
    ticks = args.ticks if args.seconds is None else round(args.seconds * args.rate_hz)

    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    conf = zenoh_config(args.zenoh_port_base, args.listen, args.connect)
    with zenoh.open(conf) as session:
        bridge = Bridge(session, args)
        k = bridge.keys
        print(f"reference bridge: rig {args.rig}, {args.rate_hz:g} Hz lockstep, {args.rpm:g} rpm; samples on"
              f" {k['sample']}, commands from {k['command']}", flush=True)
        final = bridge.run(ticks, stop)
        if bridge.status_pub is not None:
            bridge.status_pub.put(msgpack.packb({"v": SCHEMA_VERSION, **final}, use_bin_type=True))
    print(json.dumps({key: final[key] for key in ("ticks", "command_horizon", "commands_late", "commands_stale",
                                                  "commands_malformed", "watchdog_trips", "controller_lost")}),
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

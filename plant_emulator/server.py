"""The zenoh shell around ValveHeadPlant: publishes samples, applies commands, serves plant control.

Tick k: publish sample k, collect the command with seq k, then plant.step(that command, or None) ->
sample k+1; so the command computed from sample k acts over [t(k+1), t(k+2)). A command with any
other seq is discarded and counted (late or stale).

- lockstep: the plant advances a tick only with the command for that tick. It waits for command k as
  long as the controller is there: a slow controller slows the loop, it never changes the trace.
  While it waits it still serves plant control and publishes its status (between slices of
  WAIT_SLICE_S). The controller is gone when no command came for controller_timeout_s of wall time
  (default 1 s) or when its liveliness token was dropped (a killed process); only then does the plant
  step with None, pacing at the real-time period so that its watchdog trips within its plant time, and
  publish its samples best-effort (a stopped controller must not block the put). The status says how
  often and why (`controller_lost`). The first command heard again (even a late one) ends it.
- realtime: pace on the wall clock at fs_hz; every command that comes goes into the command plan
  (plant_emulator.command_plan), and at t(k+1) tick k applies the plan's entry for it: command k if
  it came in time, else the prediction for tick k of the freshest command whose horizon covers it,
  else nothing (the plant holds the previous command); all but the first count as a deadline miss,
  and a tick that played a prediction older than late_after_ticks, or nothing, marks the next sample
  with FAULT_COMMAND_LATE. Same trace as lockstep when every command comes in time; with played_path
  the plan's record of which command each tick played, from which ffva_service.tools.replay repeats
  the run in-process bit for bit.
- both: before tick 0 the emulator waits for a subscriber to the samples (a controller subscribes
  once its command publisher matches the emulator's subscriber, so its first command is heard).
  If the emulator itself falls more than a period behind the wall clock (a slow step, scheduling),
  the pacing re-anchors (an overrun) rather than catching up, so each command still gets its period.

The tick loop owns the plant. Zenoh callbacks only hand over: commands through _CommandSlot,
control queries through _ControlInbox, which the loop serves between ticks, the controller's
liveliness through a flag the loop reads while it waits.
"""
from __future__ import annotations

import gc
import logging
import math
import os
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from ffva_service import process_tuning, wire
from ffva_service.rig import fault_names
from ffva_service.strategy import RigLimits
from ffva_service.timing_stats import timing_stats
from plant_emulator.command_plan import CommandPlan, late_after_ticks, mark_late
from plant_emulator.engine import SpeedSchedule
from plant_emulator.plant import ValveHeadPlant

MODES = ("lockstep", "realtime")
# realtime: sleep until this close to a deadline, then spin (time.sleep overshoots ~70-90 us at normal
# priority, far less under SCHED_FIFO)
SPIN_S = 150e-6
# Realtime: a loop this far behind the wall clock at most runs its next ticks at once, without sleeping,
# until it is back on its clock (a stall of the host, a slow tick); further behind, it re-anchors its
# clock to now and counts an overrun. Re-anchoring at every tick more than one period late cost 10 kHz
# runs here 15-20 % of their ticks (7.5-8.0 kHz achieved, three 10 s runs, against 9.5-9.6 with this
# bound, two runs); the ticks run at once play older predictions (horizon age p50 5 ticks against 3).
CATCH_UP_S = 1e-3
SPIN_FIFO_S = 15e-6  # measured under SCHED_FIFO here: time.sleep overshoots 5.5 us median, 11 us p99
MISSED_SEQS_KEPT = 1000  # the final summary lists the seqs of the first this many deadline misses
SUBSCRIBER_POLL_S = 0.005
RTT_PUBLISH_RING = 1 << 12  # publish times kept per seq, to time late commands too (0.4 s at 10 kHz)
RTT_RUN_RING = 1 << 20  # round trips kept for the final status (the latest ~105 s at 10 kHz)
CONTROLLER_TIMEOUT_S = 1.0  # lockstep: no command for this long (wall) and the controller is gone
PLAYED_TICKS_MAX = 1 << 24  # the record of the commands played: at most this many ticks (about 28 min at 10 kHz)
WAIT_SLICE_S = 0.05  # lockstep: plant control and the status are served between slices of the wait
# The speeds the emulator runs: the rig's range (the controller's RigLimits). Outside it only when forced,
# to test the controller's overspeed and underspeed faults: `ffva emulator --allow-speed-outside-range`
# at start-up, "force": true in set_speed's speed map (the REST API never sends it).
RIG_RPM_RANGE = (RigLimits().rpm_min, RigLimits().rpm_max)

log = logging.getLogger(__name__)


class _CommandSlot:
    """The command for the one tick whose window is open, filled by the subscriber callback."""

    def __init__(self, plan: CommandPlan | None = None) -> None:
        self._cond = threading.Condition(threading.Lock())
        self.plan = plan  # realtime: every command (its horizon too) goes into the plan
        self._open_seq = -1  # the seq accepted now; -1 while closed
        self._last_published_seq = -1
        self._servo_v: tuple[float, float, float, float] | None = None
        self._heard = False  # a command was accepted or came late since the loop last looked
        self._woken = False  # wake() was called: the wait returns early
        self.received = 0
        self.late = 0
        self.stale = 0
        self.malformed = 0
        # Round trips, sample put to command arrival, of every command answering a published sample
        # (in time or late): [_rtt_mark, _rtt_n) since the last status, all of the ring at the end.
        # np.full, not np.zeros: every page is written now, so the rings are resident from the start and
        # do not show up as growth while they fill (8 MB for the run ring)
        self._published_at = np.full(RTT_PUBLISH_RING, 0.0)
        self._rtt_s = np.full(RTT_RUN_RING, 0.0)
        self._rtt_n = 0
        self._rtt_mark = 0

    def _record_rtt(self, seq: int, now: float) -> None:
        if self._last_published_seq - seq < RTT_PUBLISH_RING:
            self._rtt_s[self._rtt_n % RTT_RUN_RING] = now - self._published_at[seq % RTT_PUBLISH_RING]
            self._rtt_n += 1

    def rtt_us(self, *, whole_run: bool = False, advance: bool = True) -> dict:
        """{median, p99, max, n} of the round trips (us) since the last call with advance, or of the
        whole run (its latest RTT_RUN_RING); zeros when there were none."""
        with self._cond:
            n, mark = self._rtt_n, self._rtt_mark
            if advance:
                self._rtt_mark = n
            if whole_run:
                mark = max(0, n - RTT_RUN_RING)
            idx = np.arange(mark, n) % RTT_RUN_RING
            values = self._rtt_s[idx] * 1e6
        return timing_stats(values)

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Subscriber callback (zenoh's thread): decode, keep if it is the awaited seq, else count."""
        now = time.perf_counter()  # arrival: the round trip ends here, before decoding (as the floor's does)
        try:
            seq, servo_v, horizon = wire.decode_command_horizon(sample.payload.to_bytes())
        except wire.WireError:
            with self._cond:
                self.malformed += 1
            return
        with self._cond:
            self.received += 1
            if self.plan is not None and seq <= self._last_published_seq:
                self.plan.offer(seq, servo_v, horizon)
            if seq == self._open_seq and self._servo_v is None:
                self._servo_v = servo_v
                self._heard = True
                self._cond.notify()
                self._record_rtt(seq, now)
            elif seq < self._open_seq or (self._open_seq < 0 and seq <= self._last_published_seq):
                self.late += 1
                self._heard = True
                self._record_rtt(seq, now)
            else:  # a duplicate, or the seq of no published sample (another run, a dropped sample)
                self.stale += 1

    def open(self, seq: int) -> None:
        """Accept command `seq` from now on (call before publishing sample `seq`)."""
        with self._cond:
            self._open_seq = seq
            self._last_published_seq = seq
            self._servo_v = None
            self._published_at[seq % RTT_PUBLISH_RING] = time.perf_counter()

    def wait(self, deadline: float) -> bool:
        """Block until the awaited command is in, wake() is called or time.perf_counter() reaches
        deadline. Returns whether the command is in."""
        with self._cond:
            while self._servo_v is None and not self._woken:
                remaining = deadline - time.perf_counter()
                if remaining <= 0.0:
                    break
                self._cond.wait(remaining)
            self._woken = False
            return self._servo_v is not None

    def wake(self) -> None:
        """End the current (or the next) wait early (another thread: the controller's token went away)."""
        with self._cond:
            self._woken = True
            self._cond.notify()

    def take(self, seq: int, lvdt_mm):
        """Realtime, at the deadline of tick `seq`: end the window and take the plan's entry for it,
        (servo_v, age in ticks) or (None, -1), a horizon entry's inner loop closed on lvdt_mm (sample
        seq's readings); the plan counts it."""
        with self._cond:
            self._servo_v, self._open_seq, self._heard = None, -1, False
            return self.plan.take(seq, lvdt_mm)

    def skip(self, seq: int) -> None:
        """Realtime: tick `seq` published no sample (fault injection); the plan moves past it."""
        with self._cond:
            self._servo_v, self._open_seq, self._heard = None, -1, False
            self.plan.skip(seq)

    def plan_counts(self) -> dict:
        with self._cond:
            return self.plan.counts()

    def close(self) -> tuple[tuple[float, float, float, float] | None, bool]:
        """End the window: (the command or None, whether any command was heard since last close)."""
        with self._cond:
            servo_v, heard = self._servo_v, self._heard
            self._servo_v, self._open_seq, self._heard = None, -1, False
        return servo_v, heard


class _ControlInbox:
    """Control queries handed from the queryable callback to the tick loop."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._queries: list[zenoh.Query] = []

    def on_query(self, query: zenoh.Query) -> None:
        with self._lock:
            self._queries.append(query)

    def take(self) -> list[zenoh.Query]:
        if not self._queries:  # unlocked peek, every tick; the lock guards the swap
            return []
        with self._lock:
            queries, self._queries = self._queries, []
        return queries


def paced_anchor(anchor: float, ticks: int, now: float, period_s: float, catch_up_s: float) -> tuple[float, bool]:
    """Realtime pacing after `ticks` ticks from `anchor` (the wall time of tick 0): the anchor to go on
    with, and whether it moved. Up to catch_up_s behind the clock it stays (the next ticks run at once
    until the loop is back on its clock); further behind, it moves to now (an overrun: time lost)."""
    lag_s = now - (anchor + ticks * period_s)
    if lag_s > catch_up_s:
        return anchor + lag_s, True
    return anchor, False


def _sleep_until(deadline: float, spin_s: float) -> None:
    """Sleep, then spin the last spin_s; the spin yields the GIL so callbacks keep running."""
    remaining = deadline - time.perf_counter()
    if remaining > spin_s:
        time.sleep(remaining - spin_s)
    while time.perf_counter() < deadline:
        os.sched_yield()


class _Emulator:
    def __init__(self, session: zenoh.Session, plant: ValveHeadPlant, *, keys: wire.Keys, mode: str,
                 controller_timeout_s: float, status_period_s: float, stop_event: threading.Event,
                 on_status: Callable[[dict], None] | None, played_path: str | None = None,
                 played_ticks: int = 0, spin_s: float | None = None) -> None:
        self.plant = plant
        self.keys = keys
        self.mode = mode
        self.controller_timeout_s = controller_timeout_s
        self.status_period_s = status_period_s
        self.stop_event = stop_event
        self.on_status = on_status
        self.period_s = 1.0 / plant.fs_hz
        self.spin_s = SPIN_S if spin_s is None else spin_s
        self.played_path = played_path
        self.slot = _CommandSlot(CommandPlan(record_ticks=played_ticks if played_path else 0)
                                 if mode == "realtime" else None)
        self.inbox = _ControlInbox()
        # Lockstep must not lose a sample (it would cost a command); realtime must never block, and
        # neither may lockstep while its controller is gone (a stopped process fills the link).
        congestion = zenoh.CongestionControl.BLOCK if mode == "lockstep" else zenoh.CongestionControl.DROP
        self.sample_pub = session.declare_publisher(keys.sample, express=True, congestion_control=congestion)
        self.sample_pub_best_effort = (session.declare_publisher(keys.sample, express=True,
                                                                 congestion_control=zenoh.CongestionControl.DROP)
                                       if mode == "lockstep" else self.sample_pub)
        self.status_pub = session.declare_publisher(keys.plant_status)
        self.command_sub = session.declare_subscriber(keys.command, self.slot.on_sample)
        self.control_queryable = session.declare_queryable(keys.plant_control, self.inbox.on_query)
        # lockstep: the controller is gone when its liveliness token is dropped (set by zenoh's thread)
        self._token_dropped = False
        self.token_sub = session.liveliness().declare_subscriber(keys.controller_alive, self._on_token)
        self.controller_lost = 0  # times the lockstep controller was found gone
        self.controller_lost_reason: str | None = None  # why, the last time: "timeout" or "liveliness"
        self.starved = False  # lockstep: stepping without commands since the controller went
        self.ticks = 0
        self.deadline_misses = 0
        self.missed_seqs: list[int] = []  # the first MISSED_SEQS_KEPT of them, for the final summary
        self.overruns = 0
        self.samples_published = 0
        self.samples_dropped = 0
        self.commands_applied = 0
        self.tick_rate_hz = 0.0
        self.sample, self.info = plant.reset()
        self._rate_ticks, self._rate_wall = 0, time.perf_counter()
        self._next_status = self._rate_wall

    # ---------------------------------------------------------------- tick loop
    def run(self, ticks: int | None) -> dict:
        try:
            self._wait_for_subscriber()
            loop_start = time.perf_counter()
            self._loop(ticks)
            elapsed = time.perf_counter() - loop_start
            self.tick_rate_hz = self.ticks / elapsed if elapsed > 0.0 else 0.0  # the final status: whole run
        finally:
            self.command_sub.undeclare()
            self.token_sub.undeclare()
            self.control_queryable.undeclare()
            for query in self.inbox.take():
                self._reply(query, wire.encode_rpc_reply(code="unavailable", message="emulator stopped"))
        summary = self.status(running=False)
        self._publish_status(summary)
        if self.played_path is not None:
            plan = self.slot.plan
            tmp = f"{self.played_path}.tmp"
            with open(tmp, "wb") as f:  # numpy's .npy: one int32 a tick
                np.save(f, plan.played[:min(plan.next_tick, plan.played.size)])
            os.replace(tmp, self.played_path)
        # not a status field (the status stays fixed-size): the seqs whose deadline was missed, so a
        # realtime run can be replayed in-process exactly (those ticks held the previous command)
        return {**summary, "missed_seqs": list(self.missed_seqs)}

    def _wait_for_subscriber(self) -> None:
        log.info("waiting for a subscriber on %s", self.keys.sample)
        while not self.sample_pub.matching_status.matching and not self.stop_event.is_set():
            self._serve_control()
            self._maybe_publish_status()
            self.stop_event.wait(SUBSCRIBER_POLL_S)

    def _on_token(self, sample: zenoh.Sample) -> None:
        """Liveliness callback (zenoh's thread): a dropped controller token ends a lockstep wait."""
        if sample.kind == zenoh.SampleKind.DELETE:
            self._token_dropped = True
            self.slot.wake()
        else:
            self._token_dropped = False

    def _await_command(self, tick_start: float) -> str | None:
        """Lockstep: wait for the command of the open seq while the controller is there, serving plant
        control and the status between slices. None when it came, else why the controller is gone."""
        slot, stop_event = self.slot, self.stop_event
        deadline = tick_start + self.controller_timeout_s
        while True:
            if self._token_dropped:
                self._token_dropped = False
                return None if slot.wait(0.0) else "liveliness"
            now = time.perf_counter()
            if slot.wait(min(deadline, now + WAIT_SLICE_S)):
                return None
            if stop_event.is_set():
                return None  # stopping: this tick is the last, not a lost controller
            if time.perf_counter() >= deadline:
                return "timeout"
            self._serve_control()
            self._maybe_publish_status()

    def _loop(self, ticks: int | None) -> None:
        plant, slot, stop_event = self.plant, self.slot, self.stop_event
        lockstep = self.mode == "lockstep"
        late_after = late_after_ticks(plant.fs_hz)
        period_s = self.period_s
        catch_up_s = max(period_s, CATCH_UP_S)
        anchor = time.perf_counter()  # realtime: the wall time of sample 0
        self._rate_ticks, self._rate_wall = 0, anchor
        self._next_status = anchor
        while not stop_event.is_set() and (ticks is None or self.ticks < ticks):
            tick_start = time.perf_counter()
            if tick_start >= self._next_status:
                self._maybe_publish_status()
            self._serve_control()
            sample = self.sample
            published = not self.info["sample_dropped"]
            if published:
                payload = wire.encode_sample(sample)
                slot.open(sample.seq)  # the round trip starts at the put, after encoding (as the floor's does)
                (self.sample_pub_best_effort if self.starved else self.sample_pub).put(payload)
                self.samples_published += 1
            else:
                self.samples_dropped += 1
            if lockstep:
                age = 0
                lost = None
                if published and self.starved:
                    slot.wait(tick_start + period_s)
                elif published:
                    lost = self._await_command(tick_start)
                servo_v, heard = slot.close()
                if servo_v is None and published and not self.starved and lost is None:
                    break  # stopped while waiting: the tick is not done, nothing was missed
                if heard:
                    self.starved = False
                elif lost is not None:
                    self.starved = True
                    self.controller_lost += 1
                    self.controller_lost_reason = lost
                    log.warning("lockstep: the controller is gone (%s); the plant runs on without commands", lost)
            else:
                _sleep_until(anchor + (self.ticks + 1) * period_s, self.spin_s)
                if published:
                    servo_v, age = slot.take(sample.seq, sample.lvdt_mm)
                else:
                    slot.skip(sample.seq)
                    servo_v, age = None, -1
            if servo_v is not None and age == 0:
                self.commands_applied += 1
            elif published:
                self.deadline_misses += 1
                if len(self.missed_seqs) < MISSED_SEQS_KEPT:
                    self.missed_seqs.append(sample.seq)
            self.sample, self.info = plant.step(servo_v)
            if not lockstep and published:
                self.sample = mark_late(self.sample, age, late_after)
            self.ticks += 1
            if not lockstep:
                anchor, overrun = paced_anchor(anchor, self.ticks, time.perf_counter(), period_s, catch_up_s)
                self.overruns += overrun

    # ---------------------------------------------------------------- status
    def status(self, *, running: bool = True, advance_rtt: bool = True) -> dict:
        """The PLANT_STATUS_FIELDS now (plain Python values); advance_rtt: start a new round-trip window."""
        counters = self.plant.counters
        slot = self.slot
        return {
            "rig": self.keys.rig,
            "mode": self.mode,
            "running": running,
            "fs_hz": float(self.plant.fs_hz),
            "ticks": self.ticks,
            "time_s": float(self.sample.time_s),
            "tick_rate_hz": float(self.tick_rate_hz),
            "deadline_misses": self.deadline_misses,
            "overruns": self.overruns,
            "samples_published": self.samples_published,
            "samples_dropped": self.samples_dropped,
            "commands_received": slot.received,
            "commands_applied": self.commands_applied,
            "command_horizon": self._horizon_counts(),
            "commands_late": slot.late,
            "commands_stale": slot.stale,
            "commands_malformed": slot.malformed,
            "commands_dropped": int(counters["commands_dropped"]),
            "watchdog_active": bool(self.info["watchdog_active"]),
            "watchdog_trips": int(counters["watchdog_trips"]),
            "faults": fault_names(self.sample.fault_flags),
            "fault_settings": self.plant.faults.to_dict(),
            "speed": self.plant.speed.to_dict(),
            "command_rtt_us": slot.rtt_us(whole_run=not running, advance=advance_rtt),
            "controller_lost": {"count": self.controller_lost, "reason": self.controller_lost_reason,
                                "active": self.starved},
        }

    def _horizon_counts(self) -> dict:
        """{on_time, from_horizon, uncovered, age_ticks: {p50, p99, max}} of the ticks applied so far
        (lockstep: every published tick on time)."""
        if self.slot.plan is not None:
            return self.slot.plan_counts()
        return {"on_time": self.commands_applied, "from_horizon": 0, "uncovered": 0,
                "age_ticks": {"p50": 0, "p99": 0, "max": 0}}

    def _maybe_publish_status(self) -> None:
        now = time.perf_counter()
        if now < self._next_status:
            return
        elapsed = now - self._rate_wall
        if elapsed > 0.0 and self._rate_ticks != self.ticks:
            self.tick_rate_hz = (self.ticks - self._rate_ticks) / elapsed
        elif elapsed > 0.0:
            self.tick_rate_hz = 0.0
        self._rate_ticks, self._rate_wall = self.ticks, now
        self._next_status = now + self.status_period_s
        self._publish_status(self.status())

    def _publish_status(self, status: dict) -> None:
        self.status_pub.put(wire.encode_plant_status(status))
        if self.on_status is not None:
            self.on_status(status)

    # ---------------------------------------------------------------- plant control
    def _serve_control(self) -> None:
        for query in self.inbox.take():
            try:
                reply = self._apply(query.payload)
            except Exception as exc:  # a defect in a request's handling is answered; it never stops the loop
                log.exception("plant control: a request failed")
                reply = wire.encode_rpc_reply(code="internal",
                                              message=f"the emulator failed on this request: {type(exc).__name__}: {exc}")
            self._reply(query, reply)

    def _apply(self, payload: zenoh.ZBytes | None) -> bytes:
        """The reply to one request: the plant state after it, or why nothing changed."""
        try:
            request = wire.decode_control_request(b"" if payload is None else payload.to_bytes())
        except wire.WireError as exc:
            return wire.encode_rpc_reply(code="bad_request", message=str(exc))
        try:
            if request.op == "set_faults":
                self.plant.set_faults(**request.faults)
            elif request.op == "set_speed":
                self.plant.set_speed(speed_schedule(request.speed))
        except (ValueError, TypeError) as exc:  # the plant refuses a value with ValueError
            return wire.encode_rpc_reply(code="invalid", message=str(exc))
        state = self.status(running=not self.stop_event.is_set(), advance_rtt=False)
        state["true_position_mm"] = [float(x) for x in self.info["true_position_mm"]]
        # the engine cycle the speed schedule's breakpoints count in (from 1 at the emulator's start)
        state["engine_cycle"] = self.plant.engine_cycle
        return wire.encode_rpc_reply(state)

    def _reply(self, query: zenoh.Query, payload: bytes) -> None:
        if (exc := wire.reply_and_drop(query, self.keys.plant_control, payload)) is not None:
            log.warning("plant control: reply failed: %s", exc)


def check_rig_speed(rpm: float, rpm_range: tuple[float, float] = RIG_RPM_RANGE) -> None:
    """Raise ValueError naming the range if rpm lies outside the rig's range."""
    lo, hi = rpm_range
    if not lo <= rpm <= hi:
        raise ValueError(f"rpm {rpm:g} outside the rig's {lo:g}..{hi:g} rpm")


def speed_schedule(speed: dict, rpm_range: tuple[float, float] = RIG_RPM_RANGE) -> SpeedSchedule:
    """The schedule a set_speed request's speed map asks for, {"breakpoints": [[cycle, rpm], ...]} and
    optionally "force": true; ValueError saying why not: a bad map, or a speed outside the rig's range
    unforced (forced: the plant's own 100..10000 rpm)."""
    if not isinstance(speed, dict):
        raise ValueError("speed must be a map with 'breakpoints': [[cycle, rpm], ...]")
    unknown = set(speed) - {"breakpoints", "force"}
    if unknown:
        raise ValueError(f"speed: unknown key(s) {', '.join(sorted(map(str, unknown)))}")
    force = speed.get("force", False)
    if type(force) is not bool:
        raise ValueError(f"speed: force must be true or false, got {force!r}")
    points = speed.get("breakpoints")
    if not force and isinstance(points, (list, tuple)):  # the rig's range first: its message names it
        for p in points:
            if (isinstance(p, (list, tuple)) and len(p) == 2 and type(p[1]) in (int, float)
                    and math.isfinite(p[1])):
                check_rig_speed(p[1], rpm_range)
    return SpeedSchedule.from_dict({"breakpoints": points} if "breakpoints" in speed else {})


def emulator_plant(*, rate_hz: float = 10_000.0, rpm: float = 1000.0, seed: int | None = None,
                   watchdog_ms: float = 5.0, speed_outside_range: bool = False) -> ValveHeadPlant:
    """The plant `ffva emulator` serves, from its options (tests build it the same way). rpm outside the
    rig's range raises ValueError unless speed_outside_range."""
    if not speed_outside_range:
        check_rig_speed(rpm)
    return ValveHeadPlant(fs_hz=rate_hz, speed=SpeedSchedule.constant(rpm), seed=seed, watchdog_s=watchdog_ms / 1000.0)


def main(conf: zenoh.Config, plant: ValveHeadPlant, *, keys: wire.Keys, mode: str = "realtime",
         ticks: int | None = None, controller_timeout_s: float = CONTROLLER_TIMEOUT_S, status_period_s: float = 1.0,
         stop_event: threading.Event | None = None, on_status: Callable[[dict], None] | None = None,
         played_path: str | None = None, realtime_priority: int | None = None) -> dict:
    """Run the emulator on a zenoh session until stop_event is set or `ticks` plant steps are done.

    The plant is reset (its seed kept) and runs from sample 0. on_status, if given, is called in the
    tick loop with every status published. Returns the final status (ticks, misses, counts).
    played_path (realtime): at the end, write there (numpy .npy, int32) per tick the seq of the message
    whose entry the tick applied (the tick itself: on time; an earlier one: its horizon; -1: uncovered;
    -2: no sample published), for the first `ticks` ticks (PLAYED_TICKS_MAX without ticks).
    realtime_priority: SCHED_FIFO priority for the tick loop and zenoh's threads
    (ffva_service.process_tuning), where the OS allows it; None: normal scheduling. The summary's
    "tuning" says what held.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if ticks is not None and (type(ticks) is not int or ticks < 0):
        raise ValueError(f"ticks must be a non-negative integer or None, got {ticks!r}")
    if not controller_timeout_s > 0.0:
        raise ValueError(f"controller timeout must be positive, got {controller_timeout_s!r} s")
    if not status_period_s > 0.0:
        raise ValueError(f"status_period_s must be positive, got {status_period_s!r}")
    if played_path is not None and mode != "realtime":
        raise ValueError("a record of the commands played is a realtime run's (lockstep plays every tick's own)")
    stop_event = stop_event if stop_event is not None else threading.Event()
    tuning = process_tuning.tune_for_tick(realtime_priority)
    if tuning.note:
        log.warning("emulator: %s", tuning.note)
    try:
        with wire.open_session(conf) as session:
            emulator = _Emulator(session, plant, keys=keys, mode=mode, controller_timeout_s=controller_timeout_s,
                                 status_period_s=status_period_s, stop_event=stop_event, on_status=on_status,
                                 played_path=played_path, played_ticks=PLAYED_TICKS_MAX if ticks is None else ticks,
                                 spin_s=SPIN_FIFO_S if tuning.priority is not None else SPIN_S)
            log.info("emulator: %s at %g Hz on %s (%s)", mode, plant.fs_hz, keys.sample, tuning.describe())
            return {**emulator.run(ticks), "tuning": tuning.describe()}
    finally:
        gc.unfreeze()

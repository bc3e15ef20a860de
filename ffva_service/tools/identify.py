"""`ffva identify` on the live loop: the zenoh shell around ffva_service.identification.

While it runs it *is* the plant's controller: it answers every sample with the command of the same
seq, servo = clip(kp (r - y)) with r from the run plan, ticking in the sample callback as the
controller service does. Hence:

- it refuses to start while a controller holds its liveliness token on the rig (unless forced), and
  aborts if one appears during the run;
- start-up as the controller's: the command publisher first, the sample subscriber only once the
  publisher matches the plant's command subscriber (a lockstep emulator starts when it sees the
  sample subscriber, so the first sample is answered like every other);
- an abort (stop_event: SIGINT / SIGTERM; a controller appearing; a plant that is not at the expected
  rate) ramps the reference from where it is down to the seat level along the plan's ramp and holds it
  there for the plan's hold, then stops answering; from then on the plant's watchdog keeps the valves
  seated. If the samples themselves stop, nothing can be ramped: that is an error.

Tick k of the plan is the sample of seq seq0 + k (seq0 the first answered); a missing seq leaves its
row empty (NaN) and the estimator leaves its period out. A sample with a fault flag (the plant's
watchdog, an injected fault) is answered but marked invalid. When a window's measured periods end
with fewer usable ones than planned (a stall of this process or of the network lets a lockstep
emulator's watchdog seat the valves), the window is extended by the periods missing, once, up to the
planned number again (Plan.extended: the same references up to there).
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from ffva_service import wire
from ffva_service.controller import ControllerConfig
from ffva_service.identification import Plan, usable_periods
from ffva_service.rig import VALVE_NAMES
from ffva_service.sample_sequence import SampleSequence

LINK_S = 1.0  # after opening the session: time for the liveliness tokens already declared to arrive
POLL_S = 0.05
STALL_S = 2.0  # no sample for this long once they flowed: the plant stopped
RATE_TOLERANCE = 1e-3
_CONTROLLER_DEFAULTS = ControllerConfig()  # the controller's LVDT checks, held in identify too:
LVDT_VALID_MM = _CONTROLLER_DEFAULTS.lvdt_valid_mm  # a reading outside this is no reading
STUCK_TICKS = _CONTROLLER_DEFAULTS.stuck_ticks  # the same reading this many ticks in a row, the reference moving: frozen
# ... while the reference moved by more than this (a still valve's noise-free reading may not move);
# smaller than the controller's stuck_move_mm, as the excitation moves the reference by +-0.3 mm only
STUCK_MOVE_MM = 0.05
RETRACT_V = _CONTROLLER_DEFAULTS.fault_retract_v  # a valve without a trustworthy reading is driven to its seat


class IdentifyRefused(RuntimeError):
    """Not started: nothing was answered (no plant, or stopped first)."""


class ControllerRunning(IdentifyRefused):
    """Not started: a controller's liveliness token is on the rig."""


class IdentifyFailed(RuntimeError):
    """Started but could not finish the plan (samples stopped, a wrong rate); the message says why."""


@dataclass
class LiveRecord:
    """What the run recorded, one row per tick of the plan (NaN where no sample came)."""

    reference_mm: np.ndarray
    lvdt_mm: np.ndarray
    servo_v: np.ndarray
    valid: np.ndarray
    plan: Plan | None = None  # the plan as run (with the periods added, if any)
    ticks_answered: int = 0
    aborted: str | None = None  # why, when the plan did not run to its end
    counters: dict = field(default_factory=dict)
    wall_s: float = 0.0


class _Loop:
    """The tick path (zenoh's sample callback) and what the main thread looks at."""

    def __init__(self, plan: Plan, publisher, *, inner_loop_gain_v_per_mm: float, servo_limit_v: float) -> None:
        self.plan = plan
        self.publisher = publisher
        self.kp = float(inner_loop_gain_v_per_mm)
        self.limit = float(servo_limit_v)
        self.dt = 1.0 / plan.excitation.fs_hz
        n = plan.total_ticks
        self.record = LiveRecord(np.full((n, 4), np.nan), np.full((n, 4), np.nan), np.full((n, 4), np.nan),
                                 np.zeros(n, dtype=bool))
        self.counters = {"samples": 0, "malformed": 0, "faulted": 0, "periods_added": 0, "untrusted_lvdt": 0}
        # every newer seq is stepped (its row: seq - seq0), however far ahead; one not newer is stale
        self.sequence = SampleSequence(max_gap_ticks=None, resync_ticks=None)
        self.extended_groups: set[int] = set()
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.seq0: int | None = None
        self.t0: float | None = None
        self.last_k = -1
        self.last_wall: float | None = None
        self.last_r = np.full(4, plan.seat_level_mm)
        self.last_y = np.full(4, np.nan)
        self.same_y = np.zeros(4, dtype=int)  # ticks each reading stayed exactly the same
        self.frozen_r = np.full((2, 4), np.nan)  # the reference's lowest and highest meanwhile
        self.untrusted = np.zeros(4, dtype=bool)  # latched: that valve is seated at -RETRACT_V to the end
        self.abort_reason: str | None = None
        self.abort_k: int | None = None
        self.abort_from = None
        self.rate_error: str | None = None

    def request_abort(self, reason: str) -> None:
        with self.lock:
            if self.abort_reason is None and not self.done.is_set():
                self.abort_reason = reason

    def on_sample(self, zsample: zenoh.Sample) -> None:
        try:
            sample = wire.decode_sample(zsample.payload.to_bytes())
        except wire.WireError:
            self.counters["malformed"] += 1
            return
        with self.lock:
            if self.done.is_set():
                return
            if not self.sequence.arrive(sample.seq).stepped:
                return
            if self.seq0 is None:
                self.seq0, self.t0 = sample.seq, sample.time_s
            k = sample.seq - self.seq0
            if k == 1 and self.rate_error is None:
                dt = sample.time_s - self.t0
                if abs(dt / self.dt - 1.0) > RATE_TOLERANCE:
                    self.rate_error = (f"the plant ticks every {dt * 1e3:.4g} ms, not {self.dt * 1e3:.4g} ms"
                                       f" (--rate-hz {1.0 / self.dt:g}): use its rate")
                    self.abort_reason = self.abort_reason or self.rate_error
            prev_k, self.last_k = self.last_k, k
            self.counters["samples"] += 1
            plan = self.plan
            if self.abort_reason is not None and self.abort_k is None:
                self.abort_k, self.abort_from = k, self.last_r.copy()
            if self.abort_k is not None:
                r = plan.abort_reference(self.abort_from, k - self.abort_k)
                finished = k - self.abort_k >= plan.abort_ticks
            else:
                r = plan.reference_mm[min(k, plan.total_ticks - 1)]
                finished = k >= plan.total_ticks - 1
            y = np.asarray(sample.lvdt_mm, dtype=float)
            self._check_readings(y, r)
            servo = np.clip(self.kp * (r - y), -self.limit, self.limit)
            servo[self.untrusted] = np.minimum(np.nan_to_num(servo[self.untrusted], nan=0.0), -RETRACT_V)
            self.publisher.put(wire.encode_command(sample.seq, servo))
            self.last_r = r
            self.last_wall = time.perf_counter()
            rec = self.record
            if self.abort_k is None and k < plan.total_ticks:
                rec.reference_mm[k] = r
                rec.lvdt_mm[k] = y
                rec.servo_v[k] = servo
                rec.valid[k] = sample.fault_flags == 0
                if sample.fault_flags:
                    self.counters["faulted"] += 1
            rec.ticks_answered += 1
            if finished:
                self.done.set()
            elif self.abort_k is None:
                self._maybe_extend(prev_k, k)

    def _check_readings(self, y: np.ndarray, r: np.ndarray) -> None:
        """The controller's LVDT checks: a reading out of range (or not a number), or frozen for
        STUCK_TICKS ticks while the reference moved by more than STUCK_MOVE_MM (a still, noise-free
        reading of a valve asked to stay is not frozen), makes that valve untrusted (seated from now on)
        and aborts the run."""
        same = y == self.last_y
        self.same_y = np.where(same, self.same_y + 1, 0)
        self.frozen_r[0] = np.where(same, np.fmin(self.frozen_r[0], r), r)
        self.frozen_r[1] = np.where(same, np.fmax(self.frozen_r[1], r), r)
        self.last_y = y.copy()
        frozen = (self.same_y >= STUCK_TICKS) & (self.frozen_r[1] - self.frozen_r[0] > STUCK_MOVE_MM)
        bad = ~np.isfinite(y) | (y <= LVDT_VALID_MM[0]) | (y >= LVDT_VALID_MM[1]) | frozen
        new = bad & ~self.untrusted
        if new.any():
            self.untrusted |= new
            names = ", ".join(VALVE_NAMES[i] for i in np.flatnonzero(new))
            self.counters["untrusted_lvdt"] = int(self.untrusted.sum())
            self.abort_reason = self.abort_reason or f"LVDT of {names} out of range or frozen: that valve seated, run aborted"

    def _maybe_extend(self, prev_k: int, k: int) -> None:
        plan = self.plan
        for g, members in enumerate(plan.groups):
            end = plan.measure_end(g) - 1
            if not prev_k < end <= k or g in self.extended_groups:  # that tick, or the first after it if it was lost
                continue
            usable = min(len(usable_periods(plan, i, self.record.valid)) for i in members)
            if usable >= plan.measure_periods:
                continue
            self.extended_groups.add(g)
            missing = plan.measure_periods - usable
            self.plan = plan = plan.extended(g, missing)
            self.counters["periods_added"] += missing
            rec, grow = self.record, plan.total_ticks - self.record.valid.size
            for name in ("reference_mm", "lvdt_mm", "servo_v"):
                setattr(rec, name, np.concatenate([getattr(rec, name), np.full((grow, 4), np.nan)]))
            rec.valid = np.concatenate([rec.valid, np.zeros(grow, dtype=bool)])

    def progress(self) -> int:
        return max(0, self.last_k + 1)

    def counts(self) -> dict:
        """The run's counters (stale, and missing: the seqs skipped, from the sequence policy)."""
        c, seq = self.counters, self.sequence.counts
        return {"samples": c["samples"], "malformed": c["malformed"], "stale": seq["stale"], "missing": seq["missing"],
                "faulted": c["faulted"], "periods_added": c["periods_added"], "untrusted_lvdt": c["untrusted_lvdt"]}


def run_live(conf: zenoh.Config, plan: Plan, *, keys: wire.Keys, inner_loop_gain_v_per_mm: float,
             servo_limit_v: float = 10.0, force: bool = False, wait_s: float = 10.0,
             stop_event: threading.Event | None = None,
             progress: Callable[[int, int, float], None] | None = None) -> LiveRecord:
    """Run the plan on the rig's live loop; returns the records (aborted says why if cut short).
    IdentifyRefused: nothing was answered; IdentifyFailed: the samples stopped mid-run."""
    stop_event = stop_event if stop_event is not None else threading.Event()
    with wire.open_session(conf) as session:
        controllers: set[str] = set()
        seen = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                controllers.add(str(sample.key_expr))
                seen.set()
            else:
                controllers.discard(str(sample.key_expr))

        token_sub = session.liveliness().declare_subscriber(keys.controller_alive, on_token, history=True)
        try:
            seen.wait(LINK_S)
            for reply in session.liveliness().get(keys.controller_alive, timeout=LINK_S):
                if reply.ok is not None:
                    controllers.add(str(reply.ok.key_expr))
            if controllers and not force:
                raise ControllerRunning(f"a controller is running on rig {keys.rig} (liveliness token "
                                      f"{keys.controller_alive}): it answers the plant's samples; stop it first, "
                                      f"or pass --force")
            publisher = session.declare_publisher(keys.command, express=True,
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
            try:
                return _run(session, publisher, plan, keys=keys, controllers=controllers, force=force,
                            inner_loop_gain_v_per_mm=inner_loop_gain_v_per_mm, servo_limit_v=servo_limit_v,
                            wait_s=wait_s, stop_event=stop_event, progress=progress)
            finally:
                publisher.undeclare()
        finally:
            token_sub.undeclare()


def _run(session, publisher, plan: Plan, *, keys: wire.Keys, controllers: set, force: bool,
         inner_loop_gain_v_per_mm: float, servo_limit_v: float, wait_s: float, stop_event: threading.Event,
         progress) -> LiveRecord:
    deadline = time.monotonic() + wait_s
    while not publisher.matching_status.matching:
        if stop_event.is_set():
            raise IdentifyRefused("interrupted before the plant was found; nothing was answered")
        if time.monotonic() > deadline:
            raise IdentifyRefused(f"no plant on rig {keys.rig}: nothing subscribes to {keys.command} within"
                                  f" {wait_s:g} s (is the emulator or the rig's I/O bridge running?)")
        time.sleep(POLL_S)
    loop = _Loop(plan, publisher, inner_loop_gain_v_per_mm=inner_loop_gain_v_per_mm, servo_limit_v=servo_limit_v)
    known = set(controllers)
    wall0 = time.perf_counter()
    subscriber = session.declare_subscriber(keys.sample, loop.on_sample)
    try:
        while not loop.done.wait(POLL_S):
            now = time.perf_counter()
            if stop_event.is_set():
                loop.request_abort("interrupted")
            if not force and controllers - known:
                loop.request_abort(f"a controller started on rig {keys.rig}")
            last = loop.last_wall
            if last is None and now - wall0 > wait_s:
                raise IdentifyFailed(f"no sample on {keys.sample} within {wait_s:g} s of subscribing")
            if last is not None and now - last > STALL_S:
                at = loop.progress() / plan.excitation.fs_hz
                what = "during the abort ramp: the valves may not be seated" if loop.abort_k is not None else \
                    "nothing was ramped down (the plant's watchdog seats the valves)"
                raise IdentifyFailed(f"the samples stopped at plant time {at:.3f} s of the run, {what}")
            if progress is not None:
                total = loop.plan.total_ticks
                progress(min(loop.progress(), total), total, now - wall0)
    finally:
        subscriber.undeclare()
    record = loop.record
    record.plan = loop.plan
    record.wall_s = time.perf_counter() - wall0
    record.aborted = loop.rate_error or loop.abort_reason
    record.counters = loop.counts()
    if progress is not None and record.aborted is None:
        progress(loop.plan.total_ticks, loop.plan.total_ticks, record.wall_s)
    return record


def plan_summary(plan: Plan) -> str:
    ex = plan.excitation
    lines = sum(len(b) for b in ex.bins) if ex.simultaneous else len(ex.bins[0])
    how = "the four actuators at once (lines dealt out in turn)" if ex.simultaneous else "one actuator after another"
    return (f"multisine {ex.band_hz[0]:g}-{ex.band_hz[1]:g} Hz, {lines} lines at {ex.fs_hz / ex.period_ticks:g} Hz,"
            f" {how}, about {ex.operating_lift_mm:g} mm +-{ex.amplitude_mm:g} mm, {plan.measure_periods} periods"
            f" measured; {plan.duration_s:.2f} s of plant time")


def format_identify(result, report: dict) -> str:
    """The table `ffva identify` prints: per valve the lines, coherence, Delta and fit; the q candidates
    with their margins; the files written."""
    lines = [f"{'valve':<14} {'lines':>5} {'coh min':>7} {'|Delta| max':>11} {'rms Delta':>9} {'kv mm/s/V':>9}"
             f" {'p0 1/s':>7}  pairs (Hz, damping)"]
    for valve, r in report["valves"].items():
        fit = r["fit"]
        pairs = ", ".join(f"{p['freq_hz']:.0f} Hz {p['damping']:.3f}" for p in fit["pairs"])
        delta = "-" if r["delta_abs_max"] is None else f"{r['delta_abs_max']:.3f}"
        lines.append(f"{valve:<14} {r['lines_coherent']:>2}/{r['lines']:<2} {r['coherence_min']:>7.4f} {delta:>11}"
                     f" {fit['weighted_rms_delta']:>9.4f} {fit['kv_mm_per_s_per_v']:>9.1f} {fit['p0_per_s']:>7.2f}  {pairs}")
    m = next(iter(result.models.values()))
    lines.append(f"model: G = z^-{m.delay_ticks} B/A, A order {len(m.a) - 1}, B order {len(m.b) - 1}, at"
                 f" {m.fs_hz:g} Hz, about {m.operating_lift_mm:g} mm")
    q = result.q
    for cand in q.candidates:
        lines.append(f"q {cand.q_cutoff_hz:g} Hz: robust margin {cand.margin:.3f} (worst: {cand.valve} at {cand.at_hz:.0f} Hz)")
        for valve, m in cand.per_valve.items():
            meas, above = m["measured"], m["above"]
            shown = "-" if meas["margin"] is None else f"{meas['margin']:.3f} at {meas['at_hz']:.0f} Hz"
            lines.append(f"  {valve:<14} measured lines {shown}; above {above['from_hz']:.0f} Hz, for |Delta| <= 1:"
                         f" {above['margin']:.3f} at {above['at_hz']:.0f} Hz")
    if q.chosen_q_cutoff_hz is not None:
        lines.append(f"q chosen: {q.chosen_q_cutoff_hz:g} Hz, margin {q.chosen.margin:.3f} >= {q.required_margin:g}")
    for path in report.get("files", []):
        lines.append(f"wrote {path}")
    return "\n".join(lines)

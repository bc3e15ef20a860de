"""The valve-head controller: switched robust repetitive / PID tracking of every valve's lift profile.

Like a ros2_control controller: everything is configured and validated outside the tick
(`HeadController(...)`, `schedule_strategy`), and `step(sample, dt)` takes the sample and the period,
returns (command, status) and never raises. Time is passed in, never read from a clock.

Per valve and event: the opening and closing ramps run as repetitive segments (fixed in time, with
flat ends) whose learned correction is added to the inner loop's reference; the lift and seat dwells
are held by PI regulators (derivative off by default) whose integrators persist from cycle to
cycle. The correction fades to zero at both ends of each segment, so it only shapes the motion and
each dwell's integrator owns its level; across a segment the reference blends from one dwell's
integrator to the next, so both hand-offs are bumpless. Segments are triggered from the tracked crank
angle and speed: the opening ramp starts where the valve must leave the seat, the closing ramp where
the predicted time to close_deg equals the ramp time.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Mapping, NamedTuple

import numpy as np
from scipy import signal

from ffva_service import control_kernel as K
from ffva_service.design_model import DesignModel
from ffva_service.memory import MemoryBank, MemoryKey
from ffva_service.profile import SegmentTiming, ramp_time_to_reach, seat_offset_s
from ffva_service.repetitive import RepetitiveDesign, kr_filter_taps, q_filter_taps
from ffva_service.rig import FAULT_COMMAND_LATE, FAULT_COMMAND_TIMEOUT, N_VALVES, VALVE_NAMES, Horizon, PlantSample
from ffva_service.strategy import RigLimits, Strategy, StrategyError, ValveEvent, check

ENVELOPE_STEP_DEG = 0.5

# Controller-level fault bits in ControllerStatus.faults (valve faults sit above them, 4 bits a valve).
CFAULT_PLANT_TIMEOUT = 1 << 0  # the plant reports command_timeout (or did, less than timeout_settle_s ago)
CFAULT_RESYNC = 1 << 1  # the crank jumped; the tracker is re-acquiring
CFAULT_INTERNAL = 1 << 2  # the tick failed internally; a seat-seeking command was returned
CFAULT_SAMPLE_GAP = 1 << 3  # set by the service shell when samples stop or skip
# the measured supply is below supply_min_bar, or was less than supply_settle_s ago: not the plant learned
CFAULT_SUPPLY_LOW = 1 << 4
CFAULT_PLANT_LATE = 1 << 5  # the plant reports command_late: the last tick did not apply the law as designed
# the tracked speed above (below) the rig's range: every valve seated, learning frozen
CFAULT_OVERSPEED = 1 << 6
CFAULT_UNDERSPEED = 1 << 7
CFAULT_SPEED = CFAULT_OVERSPEED | CFAULT_UNDERSPEED
CFAULT_NAMES = {CFAULT_PLANT_TIMEOUT: "plant_command_timeout", CFAULT_RESYNC: "crank_resync",
                CFAULT_INTERNAL: "internal_error", CFAULT_SAMPLE_GAP: "sample_gap", CFAULT_SUPPLY_LOW: "supply_low",
                CFAULT_PLANT_LATE: "plant_command_late", CFAULT_OVERSPEED: "overspeed",
                CFAULT_UNDERSPEED: "underspeed"}


# A valve's figures in a cycle summary (each None when the valve did not track: see "valid")
CYCLE_FIGURES = ("max_abs_error_mm", "rms_error_mm", "peak_lift_mm", "open_error_deg", "close_error_deg",
                 "seat_velocity_m_s")

# Cycle summaries kept for the history op (a reply carries at most 64): about 1.8 kB each (tracemalloc),
# so the 10 000 kept before grew the controller by some 18 MB over its first 10 000 cycles.
SUMMARIES_KEPT = 256

# The dwell regulators' integrators are learned state as much as the memories: they hold each valve's
# level against the spring (about 0.08 mm of inner reference at 4 mm lift). integrators() and
# restore_integrators() carry them across a restart (integrators.json beside memory.json).
INTEGRATORS_SCHEMA = "ffva.integrators/1"
# A saved integrator beyond this is not plausible: the file is refused. On the built-in rig they hold
# about 0.08 mm; a plant whose inner loop settles at half its reference (1 mm/V static gain) needs the
# whole lift (4.0 mm at a 4 mm lift), so the bound is the longest lift there is.
INTEGRATOR_LIMIT_MM = 32.0
LIFT_LEVELS_KEPT = 16  # per valve event: the lift-dwell levels of the last this many lifts it ran

# The learning guard (HeadController._learn): a segment whose worst error exceeds
# ROLLBACK_FACTOR x the best its memory has played plus ROLLBACK_MARGIN_MM, or that saturated for its
# whole ramp, had a memory that made things worse: the memory goes back to the best one it played
# (the warm start if none), unlearned, and the next segment replays it (as bad again: the plant changed,
# the best is measured anew). ROLLBACK_LIMIT rollbacks without real progress in between (an error
# under the best over ROLLBACK_FACTOR, or ROLLBACK_LIMIT good segments in a row) freeze that memory and
# raise the valve's learning_diverged fault until its memories are reset or new models come in; a frozen
# memory plays no correction (the profile through the inner loop and the dwell regulators only).
# A segment that much worse with a late tick learned through (a held or old command) is skipped: not
# learned from, not held against its memory (20 % of the commands dropped for 12 cycles rolled memories
# back 14-21 times and froze one at 2 of 6 seeds; now none under the drops, none frozen over 10 seeds).
# Steady segments on the built-in rig vary by 0.02-0.035 mm, far inside the bound.
ROLLBACK_FACTOR = 1.5
ROLLBACK_MARGIN_MM = 0.05
ROLLBACK_LIMIT = 3
# A stored memory is implausible for the design models in force when the worst error they predict
# with it exceeds this share of the error they predict with no correction at all: the memory was
# learned on another plant (or ran away). Memories learned on plants within the +-10 % and build
# tolerances score 0.12-0.27; ones learned on a plant with 2.5 times the mass or 2 times the flow
# 0.44-2.4. build_controller sets such memories aside at start.
MEMORY_PLAUSIBLE_RATIO = 0.4
# Learning-level valve faults, above the kernel's fault word (which ends at bit 8 + 4 * 4 = 24).
LFAULT_SHIFT = K.CONTROLLER_FAULT_BITS + 4 * N_VALVES
LFAULT_DIVERGED = 1 << 0  # a memory of the valve rolled back ROLLBACK_LIMIT times without progress: frozen
LFAULT_MISMATCH = 1 << 1  # the plant does not answer like the valve's design model: no learning, no correction
LFAULT_NAMES = {LFAULT_DIVERGED: "learning_diverged", LFAULT_MISMATCH: "model_mismatch"}

# The model check (HeadController._check_model): over every segment's record the design model is run
# on the inner loop's reference the segment sent, from the measured lift at its start; the discrepancy
# is the worst difference between the model's lift and the measured one over the lift the segment
# travelled. The learning law's robust design covers the +-10 % plants, which measure 0.03-0.15 (the
# built-in rig 0.09-0.11, another build 0.11); plants it was not designed for 0.27-1.0 (2.5 x the mass,
# 2 x the flow, a 150 Hz servo valve, models of 0.4 x the flow). MISMATCH_SEGMENTS segments in a row over the bound
# raise model_mismatch on the valve, as many under it clear it (new models start the count afresh).
MISMATCH_BOUND = 0.25
MISMATCH_SEGMENTS = 2
MISMATCH_MIN_TRAVEL_MM = 0.5  # a segment moving less says too little about the plant

# What schedule_reset forgets: the learned corrections (the memory bank's entries of a valve) and the
# dwell regulators' integrators.
LEARNED_KINDS = ("memories", "integrators")

@dataclass(frozen=True)
class ControllerConfig:
    """Tuning and limits of the controller. Validated on construction."""

    fs_hz: float = 10_000.0
    kr: float = 1.15  # learning gain at low frequencies: a little above 1 speeds up the learning on a slow plant
    q_order: int = 2  # binomial q, used when q_cutoff_hz is None
    # q: a zero-phase FIR with its cut-off at 1 kHz, wide enough to learn the sharp repeatable error
    # where the piston picks up (sets down) the valve at the seat: about 35 um of it stay with a 700 Hz
    # q. The learning gain falls from kr to kr_high above kr_corner_hz, so that the robust-stability
    # margin stays positive up there for the +-10 % plants (`ffva design`). kr_high None: kr everywhere.
    q_cutoff_hz: float | None = 1000.0
    q_taps: int = 61
    kr_high: float | None = 0.75
    kr_corner_hz: float = 400.0
    pid_kp: float = 0.3  # mm of inner reference per mm of error
    pid_ki_per_s: float = 150.0
    pid_kd_s: float = 0.0  # derivative off by default
    servo_limit_v: float = 10.0
    fault_retract_v: float = 1.0  # a valve with an untrustworthy LVDT is driven to its seat at this (about 0.5 m/s)
    supply_min_bar: float = 175.0  # below this measured supply (85 % of 206.8 bar): fault, learning frozen
    # ... and the fault holds until the supply has been back at or above supply_min_bar this long: a
    # supply recovering from a sag is still short (the emulator's, a 50 ms first order, is 4.3 bar short of
    # nominal 0.1 s after it crossed 175 bar), and segments learned on it rolled memories back. A 60 bar
    # sag of 2.7 cycles, in process, its end at 10 phases of a cycle: with no settle time 2 rollbacks at
    # 2 of the phases at 600 rpm, at 6 at 1000 rpm, 6-8 at every phase at 3000 rpm (a third rollback of one
    # memory freezes it: a loaded run of the fault matrix did so); with 0.15 s (1.6 bar short) none at 600
    # and 1000 rpm, 4 at 3000 rpm whatever the settle time (those are the sag's onset: a supply falling to
    # 175 bar in 38 ms is learned on for most of a 40 ms cycle).
    supply_settle_s: float = 0.15
    # After the plant's command_timeout (its watchdog seated the valves, at -1 mm on the emulator), the
    # fault, learning and the integrators frozen, holds this long after the commands apply again: the
    # valves climb back to their seat level under control, and an opening that began in the climb was
    # learned from. A controller restarted with its learned state, at 1000 rpm, 22 start phases: with no
    # settle time its first full cycle erred up to 0.14 mm (a loaded test run: 0.20), the opening learned
    # from the climb, at 4 of the phases over 0.07 mm; with 30 ms at most 0.029 mm at every phase.
    timeout_settle_s: float = 0.03
    crank_bandwidth_hz: float = 50.0
    # The speed fault: the tracked speed beyond limits.rpm_min..rpm_max by more than this fraction (the
    # firing ripple and the tracker's overshoot stay inside it) for speed_confirm_s trips it; back inside
    # the range as long clears it.
    speed_hysteresis_frac: float = 0.05
    speed_confirm_s: float = 2e-3
    crossing_threshold_mm: float = 0.1  # opening / closing angles: where the measured lift crosses this
    seat_threshold_mm: float = 0.05  # landing speed: where the measured lift falls through this
    lvdt_valid_mm: tuple[float, float] = (-4.5, 34.5)
    stuck_ticks: int = 20
    stuck_move_mm: float = 0.5
    envelope_tolerance_mm: float = 0.3
    fade_fraction: float = 1.0  # the correction fades to zero over this outer part of each flat end
    warm_start: bool = True  # start an unseen ramp shape from the model inverse instead of zero
    # predictions (the command horizon): a valve's last tracking error is taken to decay with this time
    # constant over the coming ticks (0.905 a tick at 10 kHz), see control_kernel.predict_commands
    predicted_error_time_s: float = 1e-3
    # A plant's late ticks (FAULT_COMMAND_LATE: the prediction played was older than its bound, or there
    # was none): a run of them up to this long (a short stall of the round trip) is learned through;
    # from the first late tick beyond it the segments running are not learned from (CFAULT_PLANT_LATE).
    # Replayed in-process from a 30 s real-time record at 10 kHz here (6 % of the ticks late, 140 runs a
    # second, lengths p50 2, p90 8, p99 34 ticks): tolerating 2 ms left 179 of 243 settled cycles clean,
    # none over 0.0497 mm, within 0.015 mm of lockstep's cycles (median 0.0036); 1 ms: 128 clean, the
    # same bounds; 4 ms: 220 clean but up to 0.070 mm; no tolerance: none clean (nothing learned).
    late_run_tolerated_s: float = 2e-3
    learning: bool = True
    limits: RigLimits = field(default_factory=RigLimits)

    def __post_init__(self) -> None:
        if not 1000 <= self.fs_hz <= 100_000:
            raise ValueError(f"fs_hz must lie in 1000..100000, got {self.fs_hz}")
        for name in ("pid_kp", "pid_ki_per_s", "pid_kd_s", "crossing_threshold_mm", "seat_threshold_mm",
                     "stuck_move_mm", "envelope_tolerance_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {v!r}")
        if not 0 < self.servo_limit_v <= 10.0:
            raise ValueError(f"servo_limit_v must lie in (0, 10], got {self.servo_limit_v}")
        if not 0 < self.fault_retract_v <= 10.0:  # clipped to servo_limit_v like every command
            raise ValueError(f"fault_retract_v must lie in (0, 10], got {self.fault_retract_v}")
        if not (isinstance(self.supply_min_bar, (int, float)) and 0 <= self.supply_min_bar < 400):
            raise ValueError(f"supply_min_bar must lie in [0, 400), got {self.supply_min_bar!r}")
        if not (isinstance(self.supply_settle_s, (int, float)) and 0 <= self.supply_settle_s <= 10):
            raise ValueError(f"supply_settle_s must lie in [0, 10], got {self.supply_settle_s!r}")
        if not (isinstance(self.timeout_settle_s, (int, float)) and 0 <= self.timeout_settle_s <= 10):
            raise ValueError(f"timeout_settle_s must lie in [0, 10], got {self.timeout_settle_s!r}")
        if not 1.0 <= self.crank_bandwidth_hz <= 200.0:
            raise ValueError(f"crank_bandwidth_hz must lie in 1..200, got {self.crank_bandwidth_hz}")
        if not self.lvdt_valid_mm[0] < self.limits.seat_level_mm < self.lvdt_valid_mm[1]:
            raise ValueError("limits.seat_level_mm must lie inside lvdt_valid_mm")
        if not (isinstance(self.speed_hysteresis_frac, (int, float)) and 0 <= self.speed_hysteresis_frac < 0.5):
            raise ValueError(f"speed_hysteresis_frac must lie in [0, 0.5), got {self.speed_hysteresis_frac!r}")
        if not (isinstance(self.speed_confirm_s, (int, float)) and 0 < self.speed_confirm_s <= 0.1):
            raise ValueError(f"speed_confirm_s must lie in (0, 0.1] s, got {self.speed_confirm_s!r}")
        if self.stuck_ticks < 2:
            raise ValueError("stuck_ticks must be at least 2")
        if not (isinstance(self.late_run_tolerated_s, (int, float)) and 0 <= self.late_run_tolerated_s <= 0.1):
            raise ValueError(f"late_run_tolerated_s must lie in [0, 0.1] s, got {self.late_run_tolerated_s!r}")
        if not (isinstance(self.predicted_error_time_s, (int, float)) and self.predicted_error_time_s > 0):
            raise ValueError(f"predicted_error_time_s must be positive, got {self.predicted_error_time_s!r}")
        kr_filter_taps(self.fs_hz, self.kr, self.kr_high, self.kr_corner_hz)  # raises on a bad shape

    @classmethod
    def at_rate(cls, fs_hz: float, **overrides) -> "ControllerConfig":
        """The default tuning for a control rate: q's cut-off and kr's corner are capped at 0.35 and
        0.14 of the rate (700 and 280 Hz at 2 kHz), so that a slower loop keeps a valid design."""
        base = cls()
        tuning = {"q_cutoff_hz": min(base.q_cutoff_hz, 0.35 * fs_hz), "kr_corner_hz": min(base.kr_corner_hz, 0.14 * fs_hz)}
        return cls(fs_hz=fs_hz, **{**tuning, **overrides})

    def learning_tail_ticks(self) -> int:
        """How many ticks each ramp segment's error record runs on past the segment's end: the
        half-length of the learning gain's zero-phase smoothing, q convolved with kr(f), i.e. the taps
        on one side of its centre, (len(q) - 1)/2 + (len(kr) - 1)/2. The update of the segment's last
        tick reads the learning filter's output that far ahead, so the record holds what really happened
        there rather than an edge extension. With the default tuning: 61 + 41 taps, 30 + 20 = 50 ticks
        (5 ms at 10 kHz). Beyond it the filter L itself reads d + deg B- ticks further (4 on the built-in
        models), where the outer q kr taps are below 1e-4 of the centre one; that much stays edge-extended."""
        q, _ = q_filter_taps(self.fs_hz, q_order=self.q_order, q_cutoff_hz=self.q_cutoff_hz, q_taps=self.q_taps)
        kr, _ = kr_filter_taps(self.fs_hz, self.kr, self.kr_high, self.kr_corner_hz)
        return (q.size - 1) // 2 + (kr.size - 1) // 2

    def repetitive_design(self, model) -> RepetitiveDesign:
        """The learning law of one actuator with this tuning (q, kr and its shape)."""
        return RepetitiveDesign.from_model(model, kr=self.kr, q_order=self.q_order, q_cutoff_hz=self.q_cutoff_hz,
                                           q_taps=self.q_taps, kr_high=self.kr_high, kr_corner_hz=self.kr_corner_hz)


class ControllerStatus(NamedTuple):
    """What one tick reports besides the command."""

    seq: int
    cycle: int
    modes: tuple  # per valve, control_kernel.MODE_* (0 seat, 1 opening, 2 lift, 3 closing)
    desired_mm: tuple
    faults: int  # CFAULT_* bits (0-7) | valve fault bits << control_kernel.valve_fault_shift(valve index)
    learning_frozen: bool  # for at least one valve
    cycle_summary: dict | None  # the figures of the cycle that ended at this tick, else None


def fault_names(faults: int) -> list[str]:
    names = [n for bit, n in CFAULT_NAMES.items() if faults & bit]
    for i, valve in enumerate(VALVE_NAMES):
        bits = (faults >> K.valve_fault_shift(i)) & 0xF
        names += [f"{valve}:{n}" for bit, n in K.VFAULT_NAMES.items() if bits & bit]
        bits = (faults >> (LFAULT_SHIFT + 2 * i)) & 0x3
        names += [f"{valve}:{n}" for bit, n in LFAULT_NAMES.items() if bits & bit]
    return names


@dataclass
class _Armed:
    cycle: int
    event_index: int
    event: ValveEvent


@dataclass
class _Segment:
    armed: _Armed
    key: MemoryKey
    timing: SegmentTiming
    correction_per_mm: np.ndarray
    amplitude_mm: float
    tainted: bool = False
    saturated: bool = False
    late: bool = False  # saw a late tick that was learned through (a tolerated run of command_late)


@dataclass
class _Guard:
    """What the learning guard knows of one memory: the best segment it played and with what."""

    best: np.ndarray | None = None  # the correction (per mm) that played it
    best_error_mm: float = math.inf  # that segment's worst error
    failures: int = 0  # rollbacks without real progress in between
    replaying: bool = False  # rolled back: the next segment plays the best correction again
    good_in_row: int = 0  # segments in a row not worse than the best allows
    frozen: bool = False


@dataclass(eq=False)
class ModelSet:
    """Design models with their learning laws and the per-shape caches built from them: what
    HeadController.prepare_models builds off the tick and schedule_models swaps in at a cycle boundary."""

    models: dict
    designs: dict
    q_cutoff_hz: float | None  # the q the designs use
    update_cache: dict = field(default_factory=dict)
    warm_cache: dict = field(default_factory=dict)
    implausible: tuple = ()  # the memories held when prepared that these models could not have learned


class HeadController:
    """Four valves, one crank: the control law of the whole head."""

    def __init__(self, models: Mapping[str, DesignModel], strategy: Strategy, config: ControllerConfig | None = None,
                 memory: MemoryBank | None = None):
        self.config = config or ControllerConfig()
        cfg = self.config
        missing = [v for v in VALVE_NAMES if v not in models]
        if missing:
            raise ValueError(f"no design model for {', '.join(missing)}")
        for v in VALVE_NAMES:
            if abs(models[v].fs_hz - cfg.fs_hz) > 1e-9 * cfg.fs_hz:
                raise ValueError(f"model of {v} is for {models[v].fs_hz:g} Hz, the controller runs at {cfg.fs_hz:g} Hz")
        gains = {models[v].inner_loop_gain_v_per_mm for v in VALVE_NAMES}
        if len(gains) != 1:
            raise ValueError(f"the models must share one inner-loop gain, got {sorted(gains)} V/mm")
        self.models = {v: models[v] for v in VALVE_NAMES}
        self.designs = {v: cfg.repetitive_design(models[v]) for v in VALVE_NAMES}
        self.q_cutoff_hz = cfg.q_cutoff_hz  # of the designs in force (a model reload may bring its own)
        self.memory = memory if memory is not None else MemoryBank()
        check(strategy, cfg.limits)
        self._schedule: list[tuple[int, Strategy]] = [(1, strategy)]
        self._update_cache: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
        self._warm_cache: dict[tuple[str, int], np.ndarray] = {}
        self._pending_models: tuple[int, ModelSet] | None = None  # (cycle, models) swapped in at that cycle
        self.models_cycle = 1  # the cycle since which self.models are in force
        self._lift_integrators: dict[tuple[int, int], float] = {}
        # the lift (0.1 mm) each of them was learned at, where known (not after restore_integrators)
        self._lift_integrator_lifts: dict[tuple[int, int], int] = {}
        # the level each event ended its dwell with at each lift it ran, (valve, event, lift 0.1 mm) -> mm,
        # the latest last: an event back at a lift it ran before starts from that lift's level
        self._lift_levels: dict[tuple[int, int, int], float] = {}
        self.cycle_summaries: deque[dict] = deque(maxlen=SUMMARIES_KEPT)
        self.counters = {"ticks": 0, "segments_learned": 0, "segments_not_learned": 0, "missed_openings": 0,
                         "resyncs": 0, "internal_errors": 0, "cycles": 0, "learned_resets": 0,
                         "late_ticks_tolerated": 0}
        self._pending_resets: list[tuple[int, tuple[str, ...], tuple[str, ...]]] = []  # (cycle, kinds, valves)
        self._pending_imports: list[tuple[int, list[tuple[MemoryKey, np.ndarray]]]] = []  # (cycle, memories)
        # memories predicted for ramp shapes the bank does not hold (offer_first_memories): swapped whole
        self._first_memories: dict[MemoryKey, np.ndarray] = {}
        self._first_integrators: dict[tuple[int, int, int], float] = {}  # (valve, event, lift 0.1 mm) -> mm
        self._guards: dict[MemoryKey, _Guard] = {}
        self._learn_faults = 0  # LFAULT_* bits, 2 a valve from LFAULT_SHIFT
        self._mismatch = [False] * N_VALVES
        self._model_checks = [{"discrepancy": None, "over": 0, "under": 0} for _ in range(N_VALVES)]
        self.counters.update(rollbacks=0, memories_frozen=0, memories_dropped=0, memory_imports=0,
                             first_memories_played=0, first_integrators_played=0, lift_levels_recalled=0)
        self._alloc()
        self.prepare_strategy(strategy)

    # ------------------------------------------------------------------ configuration
    def prepare_strategy(self, strategy: Strategy) -> None:
        """Build the update matrices and warm starts of every ramp shape of a strategy now, outside the
        tick, so that a segment never waits for them (for the models pending too). It only fills
        idempotent caches, so the RPC worker may call it beside the owner before schedule_strategy."""
        pending = self._pending_models
        for model_set in (None,) if pending is None else (None, pending[1]):
            self._precompute_for(strategy, model_set)

    def _precompute_for(self, strategy: Strategy, model_set: ModelSet | None) -> None:
        for valve in VALVE_NAMES:
            for ev in strategy.valves[valve]:
                timing = self._timing(ev)
                self._matrices(valve, timing, model_set)
                if self.config.warm_start:
                    self._warm_start(valve, timing, "open", model_set)

    def prepare_models(self, models: Mapping[str, DesignModel], *, q_cutoff_hz: float | None = None) -> ModelSet:
        """New design models with their learning laws, update matrices and warm starts for every strategy
        scheduled, built here (off the tick: the RPC worker) for schedule_models. Raises ValueError naming
        what is wrong (nothing changes): a missing valve, another tick rate or inner-loop gain (the inner
        loop is not re-tuned while running), an unstable model, a learning law that does not build.
        q_cutoff_hz (for example the one `ffva identify` chose for these models) replaces the configured
        q's cut-off in their learning laws; None keeps it."""
        cfg = self.config if q_cutoff_hz is None else replace(self.config, q_cutoff_hz=float(q_cutoff_hz))
        missing = [v for v in VALVE_NAMES if v not in models]
        if missing:
            raise ValueError(f"no design model for {', '.join(missing)}")
        gain = self._kernel.kp_inner_v_per_mm
        for v in VALVE_NAMES:
            m = models[v]
            if abs(m.fs_hz - cfg.fs_hz) > 1e-9 * cfg.fs_hz:
                raise ValueError(f"model of {v} is for {m.fs_hz:g} Hz, the controller runs at {cfg.fs_hz:g} Hz")
            if abs(m.inner_loop_gain_v_per_mm - gain) > 1e-9 * gain:
                raise ValueError(f"model of {v} has inner-loop gain {m.inner_loop_gain_v_per_mm:g} V/mm, the running"
                                 f" loop {gain:g} V/mm (restart the controller to change it)")
            radius = float(np.max(np.abs(m.poles()))) if len(m.a) > 1 else 0.0
            if not radius < 1.0:
                raise ValueError(f"model of {v} is unstable: a pole at |z| = {radius:.4g}")
        model_set = ModelSet({v: models[v] for v in VALVE_NAMES},
                             {v: cfg.repetitive_design(models[v]) for v in VALVE_NAMES}, cfg.q_cutoff_hz)
        for strategy in {id(s): s for _, s in list(self._schedule)}.values():
            self._precompute_for(strategy, model_set)
        for (valve, _, _), u in model_set.warm_cache.items():
            if not np.all(np.isfinite(u)):
                raise ValueError(f"model of {valve}: its warm start is not finite")
        model_set.implausible = tuple(self.implausible_memories(model_set.models))
        return model_set

    def schedule_models(self, model_set: ModelSet, at_cycle: int | None = None) -> int:
        """Swap in prepared models at the start of cycle at_cycle (default: the next one); the learned
        memories stay, but for those the new models could not have learned (implausible_memories when
        prepared), which start again from the warm start. Replaces models pending from an earlier call.
        Returns the cycle."""
        now = self.cycle
        cycle = now + 1 if at_cycle is None else int(at_cycle)
        if cycle <= now:
            raise ValueError(f"cycle {cycle} has already started (now in cycle {now})")
        self._pending_models = (cycle, model_set)
        return cycle

    def _swap_models(self) -> None:
        cycle, model_set = self._pending_models
        self.models, self.designs = model_set.models, model_set.designs
        self._first_memories, self._first_integrators = {}, {}  # offered under the models going out
        self.q_cutoff_hz = model_set.q_cutoff_hz
        self._update_cache, self._warm_cache = model_set.update_cache, model_set.warm_cache
        self._pending_models = None
        self.models_cycle = cycle
        self._guards.clear()  # new models, a new chance for every memory
        for key in model_set.implausible:  # learned for other models than these: from the warm start again
            self.memory.drop(key)
        self.counters["memories_dropped"] += len(model_set.implausible)
        self._mismatch = [False] * N_VALVES  # and judged afresh against the plant
        self._model_checks = [{"discrepancy": None, "over": 0, "under": 0} for _ in range(N_VALVES)]
        self._update_learn_faults()

    def _alloc(self) -> None:
        cfg = self.config
        lim = cfg.limits
        dt = 1.0 / cfg.fs_hz
        self._tail_ticks = cfg.learning_tail_ticks()
        # The longest segment the rig's limits allow (longest ramp plus both flat ends), and no more:
        # these buffers are read every tick and should stay in cache.
        max_ticks = int(math.ceil((lim.max_ramp_ms + lim.flat_pre_ms + lim.flat_post_ms) * 1e-3 * cfg.fs_hz)) + 2
        grid = np.arange(0.0, 720.0, ENVELOPE_STEP_DEG)
        # The highest lift the piston allows around each grid angle (the lower of the two grid edges).
        envelope = np.stack([np.minimum(lim.clearance_mm(v, grid), lim.clearance_mm(v, grid + ENVELOPE_STEP_DEG))
                             - lim.piston_margin_mm for v in VALVE_NAMES])
        self._kernel = K.KernelState(N_VALVES, max_ticks, self._tail_ticks, envelope)
        wn = 2 * math.pi * cfg.crank_bandwidth_hz
        h = cfg.speed_hysteresis_frac
        self._timing_template = SegmentTiming.from_ms(1.0, cfg.fs_hz, lim.flat_pre_ms, lim.flat_post_ms)
        self._kernel.configure(
            dt_s=dt, crank_alpha=min(0.5, 2 * 0.9 * wn * dt), crank_beta=(wn * dt) ** 2,
            kp_inner_v_per_mm=self.models[VALVE_NAMES[0]].inner_loop_gain_v_per_mm, servo_limit_v=cfg.servo_limit_v,
            pid_kp=cfg.pid_kp, pid_ki_per_s=cfg.pid_ki_per_s, pid_kd_s=cfg.pid_kd_s,
            pre_s=self._timing_template.pre_ticks * dt, crossing_threshold_mm=cfg.crossing_threshold_mm,
            seat_threshold_mm=cfg.seat_threshold_mm, lvdt_valid_mm=cfg.lvdt_valid_mm, stuck_ticks=cfg.stuck_ticks,
            stuck_move_mm=cfg.stuck_move_mm, envelope_tolerance_mm=cfg.envelope_tolerance_mm,
            # four times the fastest speed: a plant beyond the range is tracked (and faulted), not resynced
            max_deg_per_tick=6.0 * 4.0 * lim.rpm_max * dt,
            envelope_step_deg=ENVELOPE_STEP_DEG, seat_level_mm=lim.seat_level_mm, retract_v=cfg.fault_retract_v,
            speed_trip_deg_s=(6.0 * lim.rpm_min * (1.0 - h), 6.0 * lim.rpm_max * (1.0 + h)),
            speed_clear_deg_s=(6.0 * lim.rpm_min, 6.0 * lim.rpm_max),
            speed_confirm_ticks=max(1, round(cfg.speed_confirm_s * cfg.fs_hz)))
        self._armed: list[_Armed | None] = [None] * N_VALVES
        # Per valve and direction (0 opening, 1 closing): what the prepared / last segment was built
        # from, so that its record can be learned after the next segment has been prepared.
        self._prepared: list[list[_Segment | None]] = [[None, None] for _ in range(N_VALVES)]
        self._running: list[list[_Segment | None]] = [[None, None] for _ in range(N_VALVES)]
        self._started = False
        self._faults_ctrl = 0
        self._late_run = 0  # consecutive samples flagged command_late
        self._late_run_tolerated = round(cfg.late_run_tolerated_s * cfg.fs_hz)
        self._supply_ok_s = math.inf  # how long the measured supply has been at or above supply_min_bar
        self._applied_s = math.inf  # how long the plant has applied the commands since its last command_timeout
        self._cycle_faults = 0  # every fault seen in the cycle running, for its summary
        self._cycle_faults_done = 0
        self._valve_word = 0
        self._hold_seated = False  # after a speed fault: no valve is armed until a cycle boundary without it
        # Per valve, (cycle, event index) of the events whose opening has started: a cycle's summary
        # holds a valve's figures valid only if it started every event its strategy gave it there.
        self._opened: list[set[tuple[int, int]]] = [set() for _ in range(N_VALVES)]
        self._kernel.load()

    @property
    def cycle(self) -> int:
        return self._kernel.cycle

    @property
    def rpm_estimate(self) -> float:
        return self._kernel.omega_hat_deg_s / 6.0

    def strategy_for_cycle(self, cycle: int) -> Strategy:
        current = self._schedule[0][1]
        for c, s in self._schedule:
            if c <= cycle:
                current = s
        return current

    def _prune_schedule(self) -> None:
        """Drop the strategies that no cycle from the previous one on uses (a closing segment may still
        belong to the previous cycle), so the schedule does not grow with every transient."""
        keep_from = 0
        for i, (c, _) in enumerate(self._schedule):
            if c <= self.cycle - 1:
                keep_from = i
        if keep_from:
            del self._schedule[:keep_from]

    @property
    def strategy(self) -> Strategy:
        return self.strategy_for_cycle(max(1, self.cycle))

    @property
    def pending(self) -> list[tuple[int, Strategy]]:
        return [(c, s) for c, s in self._schedule if c > self.cycle]

    def schedule_strategy(self, strategy: Strategy, at_cycle: int | None = None) -> int:
        """Validate and schedule a strategy from the start of cycle at_cycle (default: the next one).
        Raises StrategyError (nothing changed) if it is infeasible; returns the cycle it takes effect."""
        check(strategy, self.config.limits)
        now = self.cycle
        cycle = now + 1 if at_cycle is None else int(at_cycle)
        if cycle <= now:
            raise StrategyError(f"cycle {cycle} has already started (now in cycle {now})")
        self.prepare_strategy(strategy)
        self._schedule = [(c, s) for c, s in self._schedule if c < cycle] + [(cycle, strategy)]
        return cycle

    @property
    def scheduled_changes(self) -> list[tuple[int, Strategy]]:
        """The strategy changes scheduled for cycles that have not started (the start-up strategy, in force
        from cycle 1, is none of them), earliest first."""
        return [(c, s) for i, (c, s) in enumerate(self._schedule) if i > 0 and c > self.cycle]

    def unschedule_at(self, cycle: int) -> Strategy:
        """Take back the strategy change scheduled for cycle `cycle`, that one only: the cycles from there to
        the next change play the strategy in force before it (each change is a whole strategy, so the later
        ones stay as they are). Returns the strategy taken back; StrategyError, nothing changed, if the
        cycle has started or has no change scheduled."""
        if cycle <= self.cycle:
            raise StrategyError(f"cycle {cycle} has already started (now in cycle {self.cycle})")
        for i, (c, s) in enumerate(self._schedule):
            if c == cycle and i > 0:
                del self._schedule[i]
                return s
        raise StrategyError(f"no strategy change scheduled for cycle {cycle}")

    def unschedule_from(self, cycle: int) -> None:
        """Drop the strategies scheduled from cycle `cycle` on; one that has started cannot be dropped."""
        if cycle <= self.cycle:
            raise StrategyError(f"cycle {cycle} has already started (now in cycle {self.cycle})")
        self._schedule = [(c, s) for c, s in self._schedule if c < cycle]

    @property
    def pending_resets(self) -> list[dict]:
        """The resets scheduled and not yet applied: {"cycle", "kinds", "valves"} each."""
        return [{"cycle": c, "kinds": list(kinds), "valves": list(valves)} for c, kinds, valves in self._pending_resets]

    def schedule_reset(self, kinds, valves=None) -> int:
        """Forget learned state at the next cycle boundary: `kinds` from LEARNED_KINDS, of the valves
        named (None: all). Returns the first cycle without it. Raises ValueError naming what is wrong
        (nothing changes). From that boundary the valves learn again from the warm start (memories) and
        from zero (integrators); a segment playing across the boundary finishes as it began and is not
        learned from."""
        kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
        bad = [k for k in kinds if k not in LEARNED_KINDS]
        if not kinds or bad:
            raise ValueError(f"learned state to reset: {', '.join(map(repr, bad)) or 'none given'}; "
                             f"kinds are {', '.join(LEARNED_KINDS)}")
        valves = VALVE_NAMES if valves is None else ((valves,) if isinstance(valves, str) else tuple(valves))
        bad = [v for v in valves if v not in VALVE_NAMES]
        if not valves or bad:
            raise ValueError(f"valves to reset: {', '.join(map(repr, bad)) or 'none given'}; "
                             f"valves are {', '.join(VALVE_NAMES)}")
        cycle = self.cycle + 1
        self._pending_resets.append((cycle, tuple(k for k in LEARNED_KINDS if k in kinds),
                                     tuple(v for v in VALVE_NAMES if v in valves)))
        return cycle

    def _reset_learned(self, kinds: tuple[str, ...], valves: tuple[str, ...]) -> None:
        """schedule_reset's work, at a cycle boundary (between ticks)."""
        kernel = self._kernel
        for valve in valves:
            v = VALVE_NAMES.index(valve)
            if "integrators" in kinds:
                kernel.zero_integrators(v)
                for key in [key for key in self._lift_integrators if key[0] == v]:
                    del self._lift_integrators[key]
                    self._lift_integrator_lifts.pop(key, None)
                self._lift_levels = {k: x for k, x in self._lift_levels.items() if k[0] != v}
                self._first_integrators = {k: x for k, x in self._first_integrators.items() if k[0] != v}
        self._taint_segments(valves)
        if "memories" in kinds:
            self.memory.drop_valves(valves)
            self._first_memories = {k: m for k, m in self._first_memories.items() if k.valve not in valves}
            for key in [key for key in self._guards if key.valve in valves]:
                del self._guards[key]
            self._update_learn_faults()
            self._prepare_again(valves)  # from the warm start
        self.counters["learned_resets"] += 1

    def _taint_segments(self, valves) -> None:
        """The segments of these valves prepared or running were built from the learned state about to
        change: none is learned from."""
        for valve in valves:
            for seg in self._segments_of(VALVE_NAMES.index(valve)):
                seg.tainted = True

    def _prepare_again(self, valves) -> None:
        """A segment of these valves prepared and not playing yet is loaded again (from the memories now
        held), so that it plays what they hold."""
        for valve in valves:
            v = VALVE_NAMES.index(valve)
            mode = self._kernel.mode(v)
            k = 0 if mode == K.MODE_SEAT else 1 if mode == K.MODE_LIFT else None
            if k is not None and self._prepared[v][k] is not None:
                self._prepare_segment(v, self._prepared[v][k].armed, k)

    @property
    def pending_imports(self) -> list[dict]:
        """The memory imports scheduled and not yet applied: {"cycle", "memories"} (their keys) each."""
        return [{"cycle": c, "memories": [key.text() for key, _ in items]} for c, items in self._pending_imports]

    def schedule_memory_import(self, bank: MemoryBank) -> int:
        """Take the memories of `bank` (learned in another session, or on another head of this build) in
        place of those held under the same keys, at the next cycle boundary; returns the first cycle that
        plays them. Raises ValueError naming what is wrong, and nothing changes (check_memory_import).
        The segments playing across the boundary are not learned from. The learning guard stays as it
        was: an imported memory that does much worse than the best its valve played is rolled back to
        that best (a frozen memory is let go: the import starts it afresh)."""
        return self.schedule_checked_import(self.check_memory_import(bank))

    def schedule_checked_import(self, items: list[tuple[MemoryKey, np.ndarray]]) -> int:
        """schedule_memory_import of what check_memory_import returned (the RPC worker checks, off the tick)."""
        cycle = self.cycle + 1
        self._pending_imports.append((cycle, items))
        return cycle

    def check_memory_import(self, bank: MemoryBank) -> list[tuple[MemoryKey, np.ndarray]]:
        """The (key, memory) pairs of `bank` if this head may import them, else ValueError naming what is
        wrong: an empty bank, a valve not of this head, a memory whose length fits no segment of its key,
        one the design models in force could not have learned (MEMORY_PLAUSIBLE_RATIO, as stored memories
        are judged at start). Reads nothing the tick writes but the models, so the RPC worker may call it."""
        items = bank.items()
        if not items:
            raise ValueError("no memories to import")
        foreign = sorted({key.valve for key, _ in items} - set(VALVE_NAMES))
        if foreign:
            raise ValueError(f"memories of {', '.join(map(repr, foreign))}: valves are {', '.join(VALVE_NAMES)}")
        implausible = self.judge_memories(items)
        if implausible:
            worst = ", ".join(f"{key.text()} ({'does not fit a segment' if math.isinf(ratio) else f'{ratio:.2f}'})"
                              for key, ratio in sorted(implausible.items()))
            raise ValueError(f"memories the models in force could not have learned (predicted error with over"
                             f" without, bound {MEMORY_PLAUSIBLE_RATIO}): {worst}")
        return items

    def offer_first_memories(self, items: list[tuple[MemoryKey, np.ndarray]],
                             integrators: Mapping[tuple[str, int, float], float] | None = None) -> int:
        """Memories predicted for ramp shapes this head has not run (learned on a twin of the rig, say):
        a segment whose key the bank does not hold plays the offered one, in preference to the nearest
        lift's memory or the warm start, and learns on from it into the bank. Each is checked as an
        import is (check_memory_import). integrators: predicted lift-dwell levels, (valve, event index,
        lift_mm) -> mm of inner reference; an event armed at a lift its valve's integrator was not
        learned at (or with none learned) starts from the offered one. ValueError on anything wrong, and
        nothing is taken. Replaces the earlier offer; a segment already prepared keeps what it was loaded
        with. Returns how many memories are on offer. Reference swaps, so the RPC worker may call it
        beside the owner."""
        offered = dict(self.check_memory_import(_bank_of(items))) if items else {}
        levels = {}
        for key, x in (integrators or {}).items():
            try:
                valve, i, lift_mm = key
                fits = valve in VALVE_NAMES and type(i) is int and 0 <= i < 3 and math.isfinite(float(lift_mm))
            except (TypeError, ValueError):
                fits = False
            if not fits:
                raise ValueError(f"first integrators: {key!r} is not (valve, event index 0-2, lift_mm)")
            if type(x) not in (int, float) or not abs(x) <= INTEGRATOR_LIMIT_MM:
                raise ValueError(f"first integrators: {key!r} is {x!r}, not a number within +-{INTEGRATOR_LIMIT_MM:g} mm")
            levels[(VALVE_NAMES.index(valve), i, int(round(lift_mm * 10)))] = float(x)
        self._first_memories, self._first_integrators = offered, levels
        return len(offered)

    def memory_keys(self, strategy: Strategy) -> list[MemoryKey]:
        """The keys of the memories a strategy's segments play and learn (both ramps of every event), sorted."""
        keys = set()
        for valve in VALVE_NAMES:
            for i, ev in enumerate(strategy.valves[valve]):
                for direction in ("open", "close"):
                    keys.add(MemoryKey.of(valve, i, direction, self._timing(ev).ramp_ticks, ev.lift_mm))
        return sorted(keys)

    @property
    def first_memories(self) -> list[MemoryKey]:
        """The keys of the memories on offer (offer_first_memories), sorted."""
        return sorted(self._first_memories)

    def _import_memories(self, items: list[tuple[MemoryKey, np.ndarray]]) -> None:
        """schedule_memory_import's work, at a cycle boundary (between ticks)."""
        valves = [v for v in VALVE_NAMES if any(key.valve == v for key, _ in items)]
        self._taint_segments(valves)
        for key, mem in items:
            self.memory.put(key, mem)
            guard = self._guards.get(key)
            if guard is not None and guard.frozen:
                del self._guards[key]
        self._update_learn_faults()
        self._prepare_again(valves)
        self.counters["memory_imports"] += 1

    def set_sample_gap(self, active: bool) -> None:
        """The service shell reports that samples stopped or skipped (True) or flow again (False).
        While set, no valve learns and no integrator winds up; segments that saw the gap are not learned."""
        if active:
            self._faults_ctrl |= CFAULT_SAMPLE_GAP
            for pair in self._prepared + self._running:
                for seg in pair:
                    if seg is not None:
                        seg.tainted = True
        else:
            self._faults_ctrl &= ~CFAULT_SAMPLE_GAP

    def integrators(self) -> dict:
        """The seat integrator of each valve and the lift integrator of each of its events (mm of inner
        reference), JSON-ready, as restore_integrators takes them."""
        return {"schema": INTEGRATORS_SCHEMA,
                "valves": {valve: {"seat_mm": self._kernel.seat_integrator_mm(v),
                                   "lift_mm": {str(i): float(x) for (vv, i), x in sorted(self._lift_integrators.items())
                                               if vv == v}}
                           for v, valve in enumerate(VALVE_NAMES)}}

    def lift_integrators_mm(self) -> dict[tuple[str, int], float]:
        """The lift integrator (mm) of each (valve, event index) that has one."""
        return {(VALVE_NAMES[v], i): float(x) for (v, i), x in sorted(self._lift_integrators.items())}

    def restore_integrators(self, data) -> int:
        """Set the integrators from integrators() output, before the first tick. Raises ValueError
        naming what is wrong (nothing changes); returns how many were set."""
        if self._started:
            raise ValueError("integrators can only be restored before the first tick")
        if not isinstance(data, dict) or data.get("schema") != INTEGRATORS_SCHEMA or not isinstance(data.get("valves"), dict):
            raise ValueError(f"integrators: schema must be {INTEGRATORS_SCHEMA!r} with a valves map")

        def plausible(x, where: str) -> float:
            if type(x) not in (int, float) or not abs(x) <= INTEGRATOR_LIMIT_MM:
                raise ValueError(f"integrators: {where} is {x!r}, not a number within +-{INTEGRATOR_LIMIT_MM:g} mm")
            return float(x)

        seats, lifts = {}, {}
        for valve, entry in data["valves"].items():
            if valve not in VALVE_NAMES or not isinstance(entry, dict) or not isinstance(entry.get("lift_mm"), dict):
                raise ValueError(f"integrators: bad entry for valve {valve!r}")
            v = VALVE_NAMES.index(valve)
            seats[v] = plausible(entry.get("seat_mm"), f"{valve} seat_mm")
            for i, x in entry["lift_mm"].items():
                if not (isinstance(i, str) and i.isdigit() and int(i) < 3):
                    raise ValueError(f"integrators: {valve} event index {i!r} (0, 1 or 2)")
                lifts[(v, int(i))] = plausible(x, f"{valve} lift_mm[{i}]")
        for v, x in seats.items():
            self._kernel.set_seat_integrator_mm(v, x)
        self._lift_integrators.update(lifts)
        return len(seats) + len(lifts)

    def snapshot(self) -> dict:
        """The state the service reports (plain Python values; not built every tick)."""
        k = self._kernel
        return {
            "cycle": self.cycle,
            "rpm": k.omega_hat_deg_s / 6.0 if k.tracker_ready else None,
            "strategy": self.strategy.to_dict(),
            "pending": [{"cycle": c, "strategy": s.to_dict()} for c, s in self.pending],
            "modes": {v: K.MODE_NAMES[k.mode(i)] for i, v in enumerate(VALVE_NAMES)},
            "faults": fault_names(self._faults_ctrl | self._valve_word | self._learn_faults),
            "learning_frozen": bool(self._faults_ctrl or self._valve_word or self._learn_faults or not self.config.learning),
            "memories": len(self.memory),
            "memory_digest": self.memory.digest(),
            "pending_resets": self.pending_resets,
            "pending_imports": self.pending_imports,
            "model_checks": self.model_checks,
            "counters": dict(self.counters),
            "models": {"cycle": self.models_cycle, "sources": {v: m.source for v, m in self.models.items()},
                       "q_cutoff_hz": self.q_cutoff_hz,
                       "pending_cycle": None if self._pending_models is None else self._pending_models[0]},
        }

    # ------------------------------------------------------------------ the tick
    def step(self, sample: PlantSample, dt: float) -> tuple[np.ndarray, ControllerStatus]:
        """One tick: the servo command (V, VALVE_NAMES order) for this sample, and the status."""
        try:
            return self._step(sample, dt)
        except Exception:  # the tick never raises: seek the seat and report it
            return self._internal_error(sample)

    def predict(self, ticks: int) -> Horizon:
        """The commands this controller expects to give at the next `ticks` ticks, predicted from the state
        the last step() left (control_kernel.predict_commands): what a plant plays while the commands for
        those ticks are late, as inner-loop references where the loop is closed and servo volts where it
        is not (rig.Horizon). Its setpoints are a view of a buffer reused by the next call; nothing of the
        state changes. Never raises: if the prediction fails, the last command held, in volts."""
        limit_v = self.config.servo_limit_v
        try:
            dt = 1.0 / self.config.fs_hz
            setpoints, gain = self._kernel.predict(ticks, dt, math.exp(-dt / self.config.predicted_error_time_s))
            return Horizon(setpoints, tuple(gain.tolist()), limit_v)
        except Exception:
            return Horizon(np.tile(self._kernel.servo_v, (ticks, 1)), (0.0,) * N_VALVES, limit_v)

    def _internal_error(self, sample: PlantSample) -> tuple[np.ndarray, ControllerStatus]:
        """The tick failed internally: counted, a command driving every valve towards its seat from the
        sample's LVDT readings, and a status with CFAULT_INTERNAL. Raises nothing, whatever `sample` is."""
        self.counters["internal_errors"] += 1
        try:
            y = np.nan_to_num(np.asarray(sample.lvdt_mm, dtype=float), nan=self.config.limits.seat_level_mm)
        except Exception:
            y = np.zeros(N_VALVES)
        gain = self._kernel.kp_inner_v_per_mm
        cmd = np.clip(gain * (self.config.limits.seat_level_mm - 0.5 - y), -2.0, 2.0)
        seq = getattr(sample, "seq", -1)
        return cmd, ControllerStatus(seq if isinstance(seq, int) else -1, self.cycle, (0,) * N_VALVES,
                                     (self.config.limits.seat_level_mm,) * N_VALVES, CFAULT_INTERNAL, True, None)

    def _step(self, sample: PlantSample, dt: float) -> tuple[np.ndarray, ControllerStatus]:
        frozen_all = self._begin_tick(sample, dt)
        flags = self._kernel.tick(sample.lvdt_mm, sample.crank_deg)
        return self._end_tick(flags, sample.seq, frozen_all)

    def _begin_tick(self, sample: PlantSample, dt: float) -> bool:
        """The tick's work before the kernel: the controller's faults from the sample, learning frozen
        where they say so. Returns whether every valve's learning is frozen."""
        if not self._started:
            self._kernel.start(sample.crank_deg)
            self._started = True
        ctrl = self._faults_ctrl & ~(CFAULT_PLANT_TIMEOUT | CFAULT_INTERNAL | CFAULT_SUPPLY_LOW | CFAULT_PLANT_LATE)
        if sample.fault_flags & FAULT_COMMAND_TIMEOUT:
            self._applied_s = 0.0
            ctrl |= CFAULT_PLANT_TIMEOUT
        elif self._applied_s < self.config.timeout_settle_s:  # the valves climbing back from the watchdog's seat
            self._applied_s += dt
            ctrl |= CFAULT_PLANT_TIMEOUT
        if sample.fault_flags & FAULT_COMMAND_LATE:  # beyond a short run: the segments running are not learned from
            self._late_run += 1
            if self._late_run > self._late_run_tolerated:
                ctrl |= CFAULT_PLANT_LATE
            else:
                self.counters["late_ticks_tolerated"] += 1
                for v in range(N_VALVES):
                    for seg in self._segments_of(v):
                        seg.late = True
        else:
            self._late_run = 0
        if not sample.supply_bar >= self.config.supply_min_bar:  # NaN counts as low
            self._supply_ok_s = 0.0
            ctrl |= CFAULT_SUPPLY_LOW
        elif self._supply_ok_s < self.config.supply_settle_s:  # back, not settled yet
            self._supply_ok_s += dt
            ctrl |= CFAULT_SUPPLY_LOW
        self._faults_ctrl = ctrl
        # A controller-level fault freezes every valve's learning; a valve's own fault freezes its own.
        frozen_all = (not self.config.learning) or bool(ctrl)
        self._kernel.set_tick(dt, frozen_all)
        valve_word = self._valve_word  # the valve faults as the last tick left them
        if frozen_all or valve_word:
            for v in range(N_VALVES):
                if frozen_all or (valve_word >> K.valve_fault_shift(v)) & 0xF:
                    for seg in self._segments_of(v):
                        seg.tainted = True
        return frozen_all

    def _end_tick(self, flags: int, seq: int, frozen_all: bool) -> tuple[np.ndarray, ControllerStatus]:
        """The tick's work after the kernel: what its flags ask for, and the command and status."""
        self.counters["ticks"] += 1
        valve_word, cycle, m0, m1, m2, m3 = self._kernel.tick_out.tolist()
        self._valve_word = valve_word
        faults = self._faults_ctrl | valve_word | self._learn_faults
        summary = None
        if flags:
            if flags & K.FLAG_CYCLE_DONE:
                self._cycle_faults_done = self._cycle_faults
                self._cycle_faults = 0
            summary = self._handle(flags)
        self._cycle_faults |= faults
        status = ControllerStatus(seq, cycle, (m0, m1, m2, m3), tuple(self._kernel.desired_mm.tolist()), faults,
                                  frozen_all or bool(valve_word), summary)
        return self._kernel.servo_v.copy(), status

    # ------------------------------------------------------------------ quiet ticks in a compiled loop (simulate)
    def begin_quiet_ticks(self, sample: PlantSample, dt: float) -> bool:
        """This tick's _begin_tick, and whether ticks from `sample` on may run in the compiled loop of
        ffva_service.tools.fast_path, which calls the kernel alone (on kernel_arrays()) and leaves out
        _begin_tick and _end_tick: true when, as now, both would do nothing but count (learning on, no
        controller or valve fault). The loop leaves at the first tick whose kernel raises a flag, a valve
        fault or a new cycle, and end_quiet_ticks finishes that one. False: step() this sample (its
        _begin_tick again, which gives the same again). Never raises, as step() does not: if _begin_tick
        fails, False, and step() meets the failure again under its own guard."""
        try:
            frozen_all = self._begin_tick(sample, dt)
        except Exception:
            return False
        return not frozen_all and self._faults_ctrl == 0 and self._valve_word == 0

    def kernel_arrays(self) -> tuple:
        """The arrays control_kernel.control_tick takes, in its order, less the LVDT and crank inputs."""
        return self._kernel.arrays()

    def end_quiet_ticks(self, ticks: int, flags: int | None,
                        sample: PlantSample) -> tuple[np.ndarray, ControllerStatus] | None:
        """After the compiled loop: `ticks` quiet ones counted; flags is None if it stopped between ticks,
        else the kernel's flags of the tick it stopped in (the one answering `sample`), finished here.
        Never raises: a failure in that tick's _end_tick gets step()'s reaction to a failed tick (the
        same command and status as step() returns when its _end_tick fails)."""
        self.counters["ticks"] += ticks
        if flags is None:
            return None
        try:
            return self._end_tick(flags, sample.seq, False)
        except Exception:
            return self._internal_error(sample)

    # ------------------------------------------------------------------ between ticks
    def _handle(self, flags: int) -> dict | None:
        summary = None
        if flags & K.FLAG_SPEED:
            self._speed_fault_changed()
        if flags & K.FLAG_RESYNC:
            self.counters["resyncs"] += 1
            self._faults_ctrl |= CFAULT_RESYNC
            for v in range(N_VALVES):  # the armed angles belong to the old crank frame
                self._armed[v] = None
                self._kernel.disarm(v)
                if self._kernel.mode(v) == K.MODE_LIFT:
                    self._kernel.close_now(v)
        if flags & K.FLAG_CYCLE_DONE:
            if self._hold_seated and not self._faults_ctrl & CFAULT_SPEED:
                self._hold_seated = False  # re-armed below, at this boundary
            if self._pending_models is not None and self.cycle >= self._pending_models[0]:
                self._swap_models()  # before this cycle's segments are learned or prepared
            while self._pending_resets and self.cycle >= self._pending_resets[0][0]:
                self._reset_learned(*self._pending_resets.pop(0)[1:])
            while self._pending_imports and self.cycle >= self._pending_imports[0][0]:
                self._import_memories(self._pending_imports.pop(0)[1])
            self._prune_schedule()
            for v in range(N_VALVES):  # an opening running now, or ended in this tick, started in time
                if self._kernel.mode(v) == K.MODE_OPENING or self._kernel.done_bits(v) & K.DONE_OPENED:
                    self._note_opened(v, self._prepared[v][0])
            summary = self._cycle_summary()
            self.cycle_summaries.append(summary)
            self.counters["cycles"] += 1
        if flags & K.FLAG_SEGMENT_DONE:
            for v in range(N_VALVES):
                done = self._kernel.done_bits(v)
                if done & K.DONE_OPEN_RECORDED:
                    self._learn(v, 0)
                if done & K.DONE_CLOSE_RECORDED:
                    self._learn(v, 1)
                if done & K.DONE_OPENED:
                    seg = self._ended(v, 0)
                    if seg is not None:
                        self._note_opened(v, seg)
                        self._prepare_segment(v, seg.armed, 1)
                if done & K.DONE_SEATED:
                    seg = self._ended(v, 1)
                    if seg is not None:
                        self._learned_level(v, seg.armed.event_index, seg.key.lift_decimm)
                    self._arm_next(v)
        if flags & K.FLAG_MISSED:
            for v in range(N_VALVES):
                if self._kernel.missed(v):
                    self.counters["missed_openings"] += 1
                    self._arm_next(v)
        if flags & (K.FLAG_TRACKER_READY | K.FLAG_CYCLE_DONE):
            if flags & K.FLAG_TRACKER_READY:
                self._faults_ctrl &= ~CFAULT_RESYNC
            for v in range(N_VALVES):  # re-arm seated valves whose armed event the schedule changed
                if self._kernel.mode(v) == K.MODE_SEAT and not self._armed_still_valid(v):
                    self._arm_next(v)
        return summary

    def _speed_fault_changed(self) -> None:
        """The kernel raised or cleared the speed fault. Raised: it seats every valve (segments dropped,
        disarmed), nothing learns from the segments under way, and none is armed again until a cycle
        boundary after the fault cleared."""
        fault = self._kernel.speed_fault
        self._faults_ctrl &= ~CFAULT_SPEED
        if fault == K.SPEED_IN_RANGE:
            return
        self._faults_ctrl |= CFAULT_OVERSPEED if fault == K.SPEED_OVER else CFAULT_UNDERSPEED
        self._hold_seated = True
        for v in range(N_VALVES):
            self._armed[v] = None
            self._kernel.disarm(v)
            for seg in self._segments_of(v):
                seg.tainted = True

    def _armed_still_valid(self, v: int) -> bool:
        armed = self._armed[v]
        if armed is None or not self._kernel.is_armed(v):
            return False
        events = self.strategy_for_cycle(armed.cycle).valves[VALVE_NAMES[v]]
        return armed.event_index < len(events) and events[armed.event_index] == armed.event

    def _arm_next(self, v: int) -> None:
        """Arm the valve's next event that can still start on time, and prepare its opening segment."""
        kernel = self._kernel
        kernel.disarm(v)
        self._armed[v] = None
        if not kernel.tracker_ready or self._hold_seated:
            return
        valve = VALVE_NAMES[v]
        theta = kernel.theta_hat_deg
        omega = kernel.omega_hat_deg_s
        lead = omega * (kernel.pre_s + 0.3e-3)
        now_cycle = int(math.floor(theta / 720.0)) + 1
        best = None
        for c in (now_cycle, now_cycle + 1, now_cycle + 2):
            events = self.strategy_for_cycle(c).valves[valve]
            for i, ev in enumerate(events):
                open_abs = (c - 1) * 720.0 + ev.open_deg
                if open_abs - lead > theta and (best is None or open_abs < best[0]):
                    best = (open_abs, c, i, ev)
            if best is not None:
                break
        if best is None:
            return  # deactivated valve: the seat regulator holds it
        open_abs, c, i, ev = best
        self._armed[v] = _Armed(c, i, ev)
        kernel.set_event(v, open_abs_deg=open_abs, close_abs_deg=(c - 1) * 720.0 + ev.close_deg, lift_mm=ev.lift_mm,
                         lift_integrator_mm=self._lift_level(v, i, ev.lift_mm))
        self._prepare_segment(v, self._armed[v], 0)
        kernel.arm(v)

    def _learned_level(self, v: int, i: int, lift_decimm: int) -> None:
        """Event i of valve v has seated: its lift integrator is its level at this lift."""
        x = self._kernel.lift_integrator_mm(v)
        self._lift_integrators[(v, i)] = x
        self._lift_integrator_lifts[(v, i)] = lift_decimm
        key = (v, i, lift_decimm)
        self._lift_levels.pop(key, None)  # the latest last
        self._lift_levels[key] = x
        kept = [k for k in self._lift_levels if k[:2] == (v, i)]
        for k in kept[:-LIFT_LEVELS_KEPT]:
            del self._lift_levels[k]

    def _lift_level(self, v: int, i: int, lift_mm: float) -> float:
        """The lift integrator event i of valve v starts from: its own if learned at this lift (or at a
        lift not known: restore_integrators); else the level it ended this lift with when it last ran it;
        else one offered for this lift (offer_first_memories); else its own (0 if none)."""
        own = self._lift_integrators.get((v, i))
        lift = int(round(lift_mm * 10))
        learned_at = self._lift_integrator_lifts.get((v, i))
        if own is not None and learned_at in (None, lift):
            return own
        before = self._lift_levels.get((v, i, lift))
        if before is not None:
            self.counters["lift_levels_recalled"] += 1
            return before
        offered = self._first_integrators.get((v, i, lift))
        if offered is not None:
            self.counters["first_integrators_played"] += 1
            return offered
        return 0.0 if own is None else own

    def _timing(self, ev: ValveEvent) -> SegmentTiming:
        lim = self.config.limits
        return SegmentTiming.from_ms(ev.ramp_ms, self.config.fs_hz, lim.flat_pre_ms, lim.flat_post_ms)

    def _prepare_segment(self, v: int, armed: _Armed, k: int) -> None:
        """Load the buffers of direction k (0 opening, 1 closing) for the armed event."""
        cfg = self.config
        valve = VALVE_NAMES[v]
        ev = armed.event
        direction = "open" if k == 0 else "close"
        timing = self._timing(ev)
        n = timing.ticks
        amp = ev.lift_mm - cfg.limits.seat_level_mm
        key = MemoryKey.of(valve, armed.event_index, direction, timing.ramp_ticks, ev.lift_mm)
        mem = self.memory.get(key)
        if self._mismatch[v]:  # no correction learned or built with models that do not fit: the profile alone
            mem = np.zeros(n)
        elif mem is None or mem.size != n:
            near = self.memory.nearest(key)
            first = self._first_memories.get(key)
            if first is not None and first.size == n:
                mem = first.copy()  # predicted for this shape at this lift
                self.counters["first_memories_played"] += 1
            elif near is not None and near[1].size == n:
                mem = near[1]  # the nearest lift's correction, per mm: scaled by this amplitude below
            else:
                mem = self._warm_start(valve, timing, direction) if cfg.warm_start else np.zeros(n)
        ramp_s = timing.ramp_ticks / cfg.fs_hz
        t0 = seat_offset_s(ev.lift_mm, cfg.limits.seat_level_mm, ramp_s)
        # From the seat crossing at open_deg (close_deg) to the threshold crossing of the ideal ramp.
        t_thr = ramp_s * ramp_time_to_reach(min(0.5, (cfg.crossing_threshold_mm - cfg.limits.seat_level_mm) / amp)) - t0
        self._kernel.load_segment(v, k, timing.unit_shape(True), amp * mem, seat_offset_s=t0, threshold_time_s=t_thr,
                                  ramp_s=ramp_s)
        self._prepared[v][k] = _Segment(armed, key, timing, mem, amp)

    def _matrices(self, valve: str, timing: SegmentTiming, model_set: ModelSet | None = None) -> tuple[np.ndarray, np.ndarray]:
        cache, designs = (self._update_cache, self.designs) if model_set is None else (model_set.update_cache, model_set.designs)
        k = (valve, timing.ticks, timing.pre_ticks)
        if k not in cache:
            cache[k] = designs[valve].update_matrices(timing.ticks, timing.fade_window(self.config.fade_fraction), self._tail_ticks)
        return cache[k]

    def _warm_start(self, valve: str, timing: SegmentTiming, direction: str, model_set: ModelSet | None = None) -> np.ndarray:
        """Learn the segment offline on the design model (three passes): the model inverse as a start."""
        cache, models = (self._warm_cache, self.models) if model_set is None else (model_set.warm_cache, model_set.models)
        k = (valve, timing.ticks, timing.pre_ticks)
        if k not in cache:
            model = models[valve]
            p_u, p_e = self._matrices(valve, timing, model_set)
            shape = timing.unit_shape(True)
            n_rec = timing.ticks + self._tail_ticks
            u = np.zeros(timing.ticks)
            for _ in range(3):
                e = _model_error(model, shape, u)[MODEL_PAD_TICKS:MODEL_PAD_TICKS + n_rec]
                u = p_u @ u + p_e @ e
            cache[k] = u
        u = cache[k]
        return u.copy() if direction == "open" else -u

    def predicted_error_mm(self, key: MemoryKey, correction_per_mm: np.ndarray | None = None,
                           models: Mapping[str, DesignModel] | None = None) -> float:
        """The worst error the design model (of `models`, default those in force) predicts for the
        segment of `key` with a correction (its memory by default) at the key's lift: how far the memory
        is from one these models could have learned. Raises KeyError if there is no such memory,
        ValueError if its length does not fit."""
        mem = self.memory.get(key) if correction_per_mm is None else np.asarray(correction_per_mm, dtype=float)
        if mem is None:
            raise KeyError(key.text())
        lim = self.config.limits
        timing = SegmentTiming.from_ms(key.ramp_ticks / self.config.fs_hz * 1e3, self.config.fs_hz,
                                       lim.flat_pre_ms, lim.flat_post_ms)
        if mem.size != timing.ticks:
            raise ValueError(f"memory {key.text()}: {mem.size} values for a segment of {timing.ticks} ticks")
        shape = timing.unit_shape(True)
        if key.direction != "open":  # a closing plays the rising shape downwards: its correction counts negated
            mem = -mem
        amp = key.lift_decimm / 10.0 - lim.seat_level_mm
        model = (self.models if models is None else models)[key.valve]
        return amp * float(np.max(np.abs(_model_error(model, shape, mem))))

    def implausible_memories(self, models: Mapping[str, DesignModel] | None = None) -> dict[MemoryKey, float]:
        """The memories the design models (default those in force) could not have learned
        (MEMORY_PLAUSIBLE_RATIO), with their ratio: predicted worst error with the memory over that with no
        correction. Reads a copy of the bank, so the RPC worker may call it beside the owner."""
        return self.judge_memories(self.memory.items(), models)

    def judge_memories(self, items, models: Mapping[str, DesignModel] | None = None) -> dict[MemoryKey, float]:
        """implausible_memories of the (key, memory) pairs given rather than the bank's (inf: a length
        that fits no segment of its key)."""
        out = {}
        for key, mem in items:
            try:
                ratio = (self.predicted_error_mm(key, mem, models)
                         / max(1e-9, self.predicted_error_mm(key, np.zeros_like(mem), models)))
            except ValueError:  # a length that fits no segment of this rate: not one of ours either
                ratio = math.inf
            if not ratio <= MEMORY_PLAUSIBLE_RATIO:
                out[key] = ratio
        return out

    def _segments_of(self, v: int) -> list[_Segment]:
        """Valve v's segments still to be learned from: the prepared ones and those recording their tail."""
        return [seg for seg in (*self._prepared[v], *self._running[v]) if seg is not None]

    def _ended(self, v: int, k: int) -> _Segment | None:
        """The segment of direction k just ended: keep it until its record (with tail) is complete."""
        seg = self._prepared[v][k]
        self._prepared[v][k] = None
        self._running[v][k] = seg
        if seg is not None:
            seg.saturated = self._kernel.saturated_ticks(v) >= seg.timing.ramp_ticks
            self._kernel.set_saturation_fault(v, seg.saturated)
        return seg

    def _learn(self, v: int, k: int) -> None:
        """The repetitive update from the record of the segment that ran (and its tail), unless
        something made the record untrustworthy."""
        seg = self._running[v][k]
        if seg is None:
            return
        self._running[v][k] = None
        n_rec = seg.timing.ticks + self._tail_ticks
        if not (seg.tainted or seg.saturated):
            self._check_model(v, k, n_rec)
        if self._mismatch[v]:  # the models do not describe this plant: nothing to learn with them
            self.counters["segments_not_learned"] += 1
            return
        if not self.config.learning or (seg.tainted and not seg.saturated):
            # (a segment saturated from end to end is tainted by its own fault: it goes to the guard anyway,
            # which rolls its memory back, so that the saturation does not come again the next cycle)
            self.counters["segments_not_learned"] += 1
            return
        record = self._kernel.error_record(v, k, n_rec)
        if not self._guarded(seg, float(np.max(np.abs(record)))) or seg.tainted:
            self.counters["segments_not_learned"] += 1
            return
        p_u, p_e = self._matrices(VALVE_NAMES[v], seg.timing)
        new = p_u @ seg.correction_per_mm + p_e @ (record / seg.amplitude_mm)
        if np.all(np.isfinite(new)):
            self.memory.put(seg.key, new)
            self.counters["segments_learned"] += 1

    def _guarded(self, seg: _Segment, error_mm: float) -> bool:
        """The learning guard's verdict on a segment that ran (worst error error_mm): whether its memory
        may learn from it. A segment much worse than the best its memory played, or saturated for its
        whole ramp, rolls the memory back to the correction that played the best (the warm start if none
        did), unlearned. The next segment replays it: if that one is as bad, the plant changed, not the
        memory, so the best is measured again there and learning goes on; if it is good again, the memory
        made things worse, and the third time in a row (without real progress in between) it is frozen."""
        guard = self._guards.setdefault(seg.key, _Guard())
        if guard.frozen:
            return False
        bad = not math.isfinite(error_mm)
        erred = not (seg.saturated or bad) and error_mm > ROLLBACK_FACTOR * guard.best_error_mm + ROLLBACK_MARGIN_MM
        worse = seg.saturated or bad or erred
        if erred and seg.late:
            return False  # its late ticks (held or old commands) did that: not learned from, not rolled back
        if guard.replaying:
            guard.replaying = False
            if erred:  # the best correction does as badly: the plant changed
                guard.best_error_mm = error_mm
                guard.failures = 0
                return True
        if not worse:
            guard.good_in_row += 1
            # real progress, or a run of good segments (a sporadic disturbance is not the memory's doing)
            if error_mm < guard.best_error_mm / ROLLBACK_FACTOR or guard.good_in_row >= ROLLBACK_LIMIT:
                guard.failures = 0
            if error_mm < guard.best_error_mm:
                guard.best, guard.best_error_mm = seg.correction_per_mm, error_mm
            return True
        guard.failures += 1
        guard.good_in_row = 0
        self.counters["rollbacks"] += 1
        if guard.best is not None:
            self.memory.put(seg.key, guard.best)
        else:  # nothing good played yet: start again from the warm start
            self.memory.drop(seg.key)
        guard.replaying = True
        if guard.failures >= ROLLBACK_LIMIT:  # no correction this valve learned can be trusted: none
            self.memory.put(seg.key, np.zeros_like(seg.correction_per_mm))
            guard.frozen = True
            self.counters["memories_frozen"] += 1
            self._update_learn_faults()
        return False

    def _update_learn_faults(self) -> None:
        word = 0
        for key, guard in self._guards.items():
            if guard.frozen:
                word |= LFAULT_DIVERGED << (LFAULT_SHIFT + 2 * VALVE_NAMES.index(key.valve))
        for v in range(N_VALVES):
            if self._mismatch[v]:
                word |= LFAULT_MISMATCH << (LFAULT_SHIFT + 2 * v)
        self._learn_faults = word

    def _check_model(self, v: int, k: int, n_rec: int) -> None:
        """The model check on the segment of direction k just recorded (see MISMATCH_BOUND)."""
        r, y = self._kernel.response_record(v, k, n_rec)
        travel = float(np.ptp(y))
        if not travel >= MISMATCH_MIN_TRAVEL_MM:
            return
        model = self.models[VALVE_NAMES[v]]
        num = np.concatenate([np.zeros(model.delay_ticks), model.b])
        y_model = signal.lfilter(num, model.a, r - r[0]) + y[0]
        discrepancy = float(np.max(np.abs(y - y_model))) / travel
        if not math.isfinite(discrepancy):
            return
        check = self._model_checks[v]
        check["discrepancy"] = round(discrepancy, 4)
        if discrepancy > MISMATCH_BOUND:
            check["over"], check["under"] = check["over"] + 1, 0
        else:
            check["over"], check["under"] = 0, check["under"] + 1
        was = self._mismatch[v]
        if not was and check["over"] >= MISMATCH_SEGMENTS:
            self._mismatch[v] = True
        elif was and check["under"] >= MISMATCH_SEGMENTS:
            self._mismatch[v] = False
        if self._mismatch[v] != was:
            self._update_learn_faults()

    @property
    def model_checks(self) -> dict:
        """Per valve: the last segment's discrepancy against its design model, the bound, and whether
        the valve is in model_mismatch."""
        return {valve: {"discrepancy": self._model_checks[v]["discrepancy"], "bound": MISMATCH_BOUND,
                        "mismatch": self._mismatch[v]} for v, valve in enumerate(VALVE_NAMES)}
    def _note_opened(self, v: int, seg: _Segment | None) -> None:
        if seg is not None:
            self._opened[v].add((seg.armed.cycle, seg.armed.event_index))

    def _cycle_summary(self) -> dict:
        """The figures of the cycle just completed. A valve's are valid (its "valid" true) only if it
        tracked: no seating fault (K.VFAULT_SEAT_NOW) in the cycle and every event the strategy gave it
        there started; otherwise each figure is None, never the 0.0 mm of a valve held on its seat."""
        cycle, ticks, _ = self._kernel.done_cycle()
        strategy = self.strategy_for_cycle(cycle)
        valves = {}
        for v, name in enumerate(VALVE_NAMES):
            seat_fault = (self._cycle_faults_done >> K.valve_fault_shift(v)) & K.VFAULT_SEAT_NOW
            opened = self._opened[v]
            ran = all((cycle, i) in opened for i in range(len(strategy.valves[name])))
            self._opened[v] = {key for key in opened if key[0] > cycle}
            if seat_fault or not ran:
                valves[name] = {**dict.fromkeys(CYCLE_FIGURES), "valid": False}
                continue
            f = self._kernel.done_figures(v)
            valves[name] = {
                "max_abs_error_mm": f.max_abs_error_mm,
                "rms_error_mm": math.sqrt(f.sum_sq_error_mm2 / max(1, f.ticks)),
                "peak_lift_mm": f.peak_lift_mm,
                "open_error_deg": _finite_or_none(f.open_error_deg),
                "close_error_deg": _finite_or_none(f.close_error_deg),
                "seat_velocity_m_s": _finite_or_none(f.seat_velocity_m_s),
                "valid": True,
            }
        # cycle numbers count crank travel: after samples stopped for longer than a cycle, the ones the
        # controller did not run come without a summary, and the next summary counts them
        previous = self.cycle_summaries[-1]["cycle"] if self.cycle_summaries else cycle - 1
        return {"cycle": cycle, "ticks": ticks, "rpm_mean": self._kernel.done_cycle_rpm_mean(),
                "valves": valves, "faults": fault_names(self._cycle_faults_done), "strategy": strategy.name,
                "not_run_before": max(0, cycle - previous - 1)}


MODEL_PAD_TICKS = 400  # _model_error's rest before and after the segment


def _bank_of(items) -> MemoryBank:
    bank = MemoryBank()
    for key, mem in items:
        bank.put(key, mem)
    return bank


def _model_error(model: DesignModel, shape: np.ndarray, correction: np.ndarray) -> np.ndarray:
    """shape - the design model's response to shape + correction, from rest at both ends: MODEL_PAD_TICKS
    ticks of each end value before and after the segment's."""
    num = np.concatenate([np.zeros(model.delay_ticks), model.b])
    den = np.asarray(model.a)
    r = shape + correction
    pad = MODEL_PAD_TICKS
    r_ext = np.concatenate([np.full(pad, r[0]), r, np.full(pad, r[-1])])
    zi = signal.lfilter_zi(num, den) * r_ext[0]
    y, _ = signal.lfilter(num, den, r_ext, zi=zi)
    return np.concatenate([np.full(pad, shape[0]), shape, np.full(pad, shape[-1])]) - y


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None

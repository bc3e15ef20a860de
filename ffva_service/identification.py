"""Identification of the design models on the live loop (`ffva identify`): the pure part. The
excitation and its run plan, the frequency response with its coherence, the fit of
G(z) = z^-d B(z^-1)/A(z^-1), the unmodelled dynamics Delta and the choice of q. No I/O, no clock:
the same records give the same models (ffva_service/tools/identify.py is the zenoh shell around it).

Excitation. Per actuator a multisine about a held lift (the valve off its seat): lines on the grid
fs/N of one period of N ticks (1 Hz: a 1 s period), log-spaced over the band, Schroeder phases (a low
crest factor), the amplitude flat up to a corner and rising as f^2 above it (the inner loop falls off
at least that fast above a few hundred Hz, so the top of the band still stands above the LVDT noise),
the sum scaled so that the reference stays within +-amplitude_mm of the lift. All four actuators at
once: the lines are dealt out in turn (line j to actuator j mod 4), so the excitations share no line
and each actuator is read at its own lines (its response at the others' lines is the coupling,
reported). Or one actuator after another, each with every line.

Plan: ramp from the seat level up to the lift, settle (the excitation fading in), whole measured
periods, fade out, ramp back down to the seat level, a short hold there. Every reference is known
before the run; an abort ramps from wherever the reference is down to the seat level.

Estimate. Over each measured period, the DFT of reference r and LVDT y at the lines: G = mean(Y_p) /
mean(R_p) (r is exact and the same every period); coherence gamma^2 = |mean Y_p|^2 / mean |Y_p|^2, which
is |S_ry|^2 / (S_rr S_yy) with one segment per period and a rectangular window (whole periods of a
periodic signal: no leakage); the standard error of G from the spread over the periods. The
reference to LVDT map is the design model's own (the inner loop closed, the same tick alignment:
r(k) and y(k) are of the same seq), so a closed loop costs no bias: r is not fed by the noise.

Fit. A sampled-data model, built the way the linearisation is (plant_emulator.linear_model): the
actuator from servo volts to LVDT mm in continuous time, P(s) = kv/(s + p0) prod_i wi^2/(s^2 + 2 zi
wi s + wi^2), order = 1 + 2 pairs poles (the piston integrating the spool's flow, with its leak and
spring; the spool; the oil column), zero-order-hold discretised at the tick rate, command_delay_ticks
of delay, the inner proportional loop closed: A of order `order + delay`, B of order `order - 1`,
d = 1 + delay. The sampling zeros of B (outside the unit circle, which the repetitive design must not
invert) come from the discretisation, not from the noise. The parameters minimise the output error
relative to the measured response, sum_k w_k |G_model(f_k)/G_k - 1|^2 = sum_k w_k |Delta_k|^2, weighted
by coherence, w = gamma^2/(1 - gamma^2) (scipy least_squares from a fixed grid of starts). On the
emulator a free least-squares fit of A and B on the same data put zeros near z = 1 beside the slow
pole or on the positive real axis (A 5, B 3: a zero near 4), so |B-|^2/b, the learning gain, fell to
0.2-0.4 in the band, or to 0 at every frequency; the sampled-data structure gives the design model's
own zeros (-21.5, -2.16, -0.40, -0.04).

q. Delta = measured/model - 1 at the coherent lines, with an uncertainty radius rho (3 standard
errors of G over |G_model|); the margin of a q candidate is min over frequency of 1 - |q| (|1 - kr g
(1 + Delta)| + kr g rho), g = |B-|^2/b, at the coherent lines, and of 1 - |q| (|1 - kr g| + kr g) (any
|Delta| <= 1, at the worst phase) above the highest coherent line up to fs/2. The choice is the
widest candidate, from the controller's own cut-off down, whose worst margin over the four actuators
meets the required margin.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import linalg, optimize

from ffva_service.controller import ControllerConfig
from ffva_service.design_model import COMMAND_DELAY_TICKS, DesignModel
from ffva_service.inner_loop import close_inner_loop
from ffva_service.rig import N_VALVES, VALVE_NAMES
from ffva_service.strategy import RigLimits

DEFAULT_BAND_HZ = (1.0, 1000.0)
DEFAULT_RESOLUTION_HZ = 1.0  # the line grid: one period of fs / resolution ticks
DEFAULT_LINES = 200  # log-spaced candidates over the band before they fall on the grid (131 distinct at 1 Hz)
DEFAULT_OPERATING_LIFT_MM = 2.0
DEFAULT_AMPLITUDE_MM = 0.3  # peak excursion of the reference about the lift
DEFAULT_CORNER_HZ = 300.0  # line amplitudes rise as f^2 above this ...
DEFAULT_MAX_BOOST = 12.0  # ... up to this many times the low-frequency amplitude
DEFAULT_RAMP_MS = 50.0
DEFAULT_SETTLE_MS = 250.0
DEFAULT_FADE_MS = 20.0
DEFAULT_HOLD_MS = 20.0
DEFAULT_PERIODS = 3
DEFAULT_ORDER = 5
DEFAULT_MIN_COHERENCE = 0.5
DEFAULT_REQUIRED_MARGIN = 0.1
UNCERTAINTY_SIGMAS = 3.0
Q_STEP_HZ = 100.0
Q_LOWEST_HZ = 300.0
ABOVE_BAND_POINTS = 400
MIN_OFF_SEAT_MM = 0.5  # the valve stays at least this far off its seat during the excitation
MAX_WEIGHT = 1e4  # coherence weight cap (gamma^2 = 0.9999)


class IdentificationError(ValueError):
    """Bad identification settings or records that cannot give a model; the message says which."""


# ---------------------------------------------------------------------------------------- excitation
@dataclass(frozen=True)
class Excitation:
    """The multisines: per actuator the DFT bins (of one period of period_ticks), amplitudes (mm) and
    phases of its lines. The deviation from the lift is sum_k a_k cos(2 pi bin_k n / N + phase_k)."""

    fs_hz: float
    period_ticks: int
    operating_lift_mm: float
    amplitude_mm: float
    band_hz: tuple[float, float]
    simultaneous: bool
    bins: tuple[tuple[int, ...], ...]
    line_amplitude_mm: tuple[tuple[float, ...], ...]
    line_phase_rad: tuple[tuple[float, ...], ...]

    def freq_hz(self, actuator: int) -> np.ndarray:
        return np.asarray(self.bins[actuator], dtype=float) * self.fs_hz / self.period_ticks

    def period_signal(self) -> np.ndarray:
        """One period of the four deviations (mm), shape (period_ticks, 4)."""
        n = np.arange(self.period_ticks)
        out = np.zeros((self.period_ticks, N_VALVES))
        for i in range(N_VALVES):
            k = np.asarray(self.bins[i], dtype=float)
            a = np.asarray(self.line_amplitude_mm[i])
            ph = np.asarray(self.line_phase_rad[i])
            out[:, i] = a @ np.cos(2.0 * np.pi * np.outer(k, n) / self.period_ticks + ph[:, None])
        return out


def _schroeder_phases(power: np.ndarray) -> np.ndarray:
    """Schroeder's phases for lines of relative power p_k: phi_k = -2 pi sum_{l<k} (k - l) p_l."""
    p = power / power.sum()
    k = np.arange(p.size)
    return np.array([-2.0 * np.pi * float(np.sum((j - k[:j]) * p[:j])) for j in range(p.size)])


def piston_allowance_mm(limits: RigLimits) -> float:
    """The highest piston position the engine's piston allows at every crank angle (clearance at TDC
    less the margin): a held lift plus its excitation must stay below it, the engine turning."""
    grid = np.arange(0.0, 720.0, 0.5)
    return float(min(np.min(limits.clearance_mm(v, grid)) for v in VALVE_NAMES) - limits.piston_margin_mm)


def design_excitation(fs_hz: float = 10_000.0, *, band_hz: tuple[float, float] = DEFAULT_BAND_HZ,
                      operating_lift_mm: float = DEFAULT_OPERATING_LIFT_MM, amplitude_mm: float = DEFAULT_AMPLITUDE_MM,
                      n_lines: int = DEFAULT_LINES, resolution_hz: float = DEFAULT_RESOLUTION_HZ,
                      corner_hz: float = DEFAULT_CORNER_HZ, max_boost: float = DEFAULT_MAX_BOOST,
                      simultaneous: bool = True, limits: RigLimits | None = None) -> Excitation:
    """The multisines of an identification run; IdentificationError names a setting that cannot work."""
    limits = limits or RigLimits()
    lo, hi = (float(x) for x in band_hz)
    if not (math.isfinite(fs_hz) and fs_hz > 0):
        raise IdentificationError(f"fs_hz must be positive, got {fs_hz}")
    if not (math.isfinite(resolution_hz) and resolution_hz > 0):
        raise IdentificationError(f"resolution_hz must be positive, got {resolution_hz}")
    period = fs_hz / resolution_hz
    if abs(period - round(period)) > 1e-9 * period or round(period) < 16:
        raise IdentificationError(f"fs_hz / resolution_hz must be a whole number of ticks (>= 16), got {period:g}")
    period = int(round(period))
    if not resolution_hz <= lo < hi < 0.5 * fs_hz:
        raise IdentificationError(f"band must satisfy {resolution_hz:g} <= low < high < {0.5 * fs_hz:g} Hz"
                                  f" (the resolution and the Nyquist frequency), got {lo:g}-{hi:g} Hz")
    if not (math.isfinite(amplitude_mm) and amplitude_mm > 0):
        raise IdentificationError(f"amplitude_mm must be positive, got {amplitude_mm}")
    if not math.isfinite(operating_lift_mm) or operating_lift_mm - amplitude_mm < MIN_OFF_SEAT_MM:
        raise IdentificationError(f"the valve must stay off its seat: lift {operating_lift_mm:g} mm - amplitude "
                                  f"{amplitude_mm:g} mm must be at least {MIN_OFF_SEAT_MM:g} mm")
    allowed = piston_allowance_mm(limits)
    if operating_lift_mm + amplitude_mm > allowed:
        raise IdentificationError(f"lift {operating_lift_mm:g} mm + amplitude {amplitude_mm:g} mm would reach the "
                                  f"piston near TDC: at most {allowed:g} mm (clearance less margin)")
    if not (isinstance(n_lines, int) and n_lines >= 2 * N_VALVES):
        raise IdentificationError(f"n_lines must be an integer of at least {2 * N_VALVES}, got {n_lines!r}")
    if not (corner_hz > 0 and max_boost >= 1):
        raise IdentificationError("corner_hz must be positive and max_boost at least 1")
    bins = np.unique(np.round(np.geomspace(lo, hi, n_lines) / resolution_hz).astype(int))
    bins = bins[(bins >= 1) & (bins * resolution_hz <= hi + 1e-9)]
    if bins.size < 2 * N_VALVES:
        raise IdentificationError(f"only {bins.size} lines fall in {lo:g}-{hi:g} Hz at {resolution_hz:g} Hz"
                                  f" resolution: need at least {2 * N_VALVES}")
    per_actuator = [bins[i::N_VALVES] for i in range(N_VALVES)] if simultaneous else [bins] * N_VALVES
    amps, phases = [], []
    n = np.arange(period)
    for k in per_actuator:
        f = k * resolution_hz
        a = np.minimum(np.maximum(1.0, (f / corner_hz) ** 2), max_boost)
        ph = _schroeder_phases(a**2)
        x = a @ np.cos(2.0 * np.pi * np.outer(k, n) / period + ph[:, None])
        a = a * (amplitude_mm / float(np.max(np.abs(x))))
        amps.append(tuple(a.tolist()))
        phases.append(tuple(ph.tolist()))
    return Excitation(float(fs_hz), period, float(operating_lift_mm), float(amplitude_mm), (lo, hi), bool(simultaneous),
                      tuple(tuple(int(b) for b in k) for k in per_actuator), tuple(amps), tuple(phases))


# ---------------------------------------------------------------------------------------- the run plan
def _smooth(x: np.ndarray) -> np.ndarray:
    """0 -> 1 with zero slope at both ends (a raised cosine)."""
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, 1.0))


@dataclass(frozen=True, eq=False)
class Plan:
    """The whole run, tick by tick: reference_mm[k] (4 values) for the k-th sample answered. The
    actuators of groups[g] are excited together, over group_periods[g] measured periods (measure_periods
    as planned; the live loop adds periods to a window whose periods a disturbance spoiled, see
    extended); windows[i] is the first tick of actuator i's measured periods."""

    excitation: Excitation
    seat_level_mm: float
    ramp_ticks: int
    settle_ticks: int
    fade_ticks: int
    hold_ticks: int
    measure_periods: int
    groups: tuple[tuple[int, ...], ...]
    group_periods: tuple[int, ...]
    windows: tuple[int, ...]
    reference_mm: np.ndarray = field(repr=False)
    period_signal_mm: np.ndarray = field(repr=False)  # excitation.period_signal(), kept for extended

    @property
    def total_ticks(self) -> int:
        return int(self.reference_mm.shape[0])

    @property
    def duration_s(self) -> float:
        return self.total_ticks / self.excitation.fs_hz

    def group_of(self, actuator: int) -> int:
        return next(g for g, members in enumerate(self.groups) if actuator in members)

    def periods(self, actuator: int) -> int:
        return self.group_periods[self.group_of(actuator)]

    def measure_end(self, group: int) -> int:
        """The tick after the last measured period of a group's window."""
        return self.windows[self.groups[group][0]] + self.group_periods[group] * self.excitation.period_ticks

    def extended(self, group: int, extra: int = 1) -> "Plan":
        """The same plan with `extra` more measured periods in a group's window: identical up to that
        window's measure_end (the excitation is periodic), later by that many periods."""
        periods = list(self.group_periods)
        periods[group] += extra
        return _build_plan(self.excitation, self.period_signal_mm, self.seat_level_mm, self.ramp_ticks,
                           self.settle_ticks, self.fade_ticks, self.hold_ticks, self.measure_periods, self.groups,
                           tuple(periods))

    def abort_reference(self, start_mm: np.ndarray, ticks_since: int) -> np.ndarray:
        """The reference ticks_since ticks into an abort that began at start_mm: down to the seat level
        along the plan's ramp, then held there."""
        s = _smooth(np.array(ticks_since / max(1, self.ramp_ticks)))
        return np.asarray(start_mm) + (self.seat_level_mm - np.asarray(start_mm)) * s

    @property
    def abort_ticks(self) -> int:
        """An abort is over (the valves on their seats, held there) after this many ticks."""
        return self.ramp_ticks + self.hold_ticks


def plan_run(excitation: Excitation, *, seat_level_mm: float | None = None, ramp_ms: float = DEFAULT_RAMP_MS,
             settle_ms: float = DEFAULT_SETTLE_MS, fade_ms: float = DEFAULT_FADE_MS, hold_ms: float = DEFAULT_HOLD_MS,
             measure_periods: int = DEFAULT_PERIODS) -> Plan:
    """Ramp up, then per excitation window (one, or one per actuator) settle with a fade-in, the measured
    periods and a fade-out; ramp down to the seat level and hold there."""
    fs = excitation.fs_hz
    seat = RigLimits().seat_level_mm if seat_level_mm is None else float(seat_level_mm)
    if not (isinstance(measure_periods, int) and measure_periods >= 2):
        raise IdentificationError(f"measure_periods must be an integer of at least 2 (coherence needs two), "
                                  f"got {measure_periods!r}")
    for name, ms in (("ramp_ms", ramp_ms), ("settle_ms", settle_ms), ("fade_ms", fade_ms), ("hold_ms", hold_ms)):
        if not (math.isfinite(ms) and ms >= 0):
            raise IdentificationError(f"{name} must be a non-negative number, got {ms}")
    ramp, settle, fade, hold = (int(round(ms * 1e-3 * fs)) for ms in (ramp_ms, settle_ms, fade_ms, hold_ms))
    if fade > settle:
        raise IdentificationError(f"fade_ms ({fade_ms:g}) must not exceed settle_ms ({settle_ms:g})")
    groups = (tuple(range(N_VALVES)),) if excitation.simultaneous else tuple((i,) for i in range(N_VALVES))
    x = excitation.period_signal()
    x.flags.writeable = False
    return _build_plan(excitation, x, seat, max(ramp, 1), settle, fade, hold, measure_periods, groups,
                       (measure_periods,) * len(groups))


def _build_plan(excitation: Excitation, x: np.ndarray, seat: float, ramp: int, settle: int, fade: int, hold: int,
                measure_periods: int, groups: tuple, group_periods: tuple) -> Plan:
    n = excitation.period_ticks
    lift = excitation.operating_lift_mm
    lengths = [settle + p * n + fade for p in group_periods]
    total = ramp + sum(lengths) + ramp + hold
    ref = np.full((total, N_VALVES), lift)
    ref[:ramp] = seat + (lift - seat) * _smooth(np.arange(ramp) / ramp)[:, None]
    windows = [0] * N_VALVES
    start = ramp
    for group, length in zip(groups, lengths):
        k = np.arange(length)
        envelope = np.ones(length)
        if fade:
            envelope[:fade] = _smooth(np.arange(fade) / fade)
            envelope[-fade:] = _smooth(np.arange(fade, 0, -1) / fade)
        for i in group:
            ref[start:start + length, i] += envelope * x[k % n, i]
            windows[i] = start + settle
        start += length
    ref[start:start + ramp] = lift + (seat - lift) * _smooth(np.arange(1, ramp + 1) / ramp)[:, None]
    ref[start + ramp:] = seat
    ref.flags.writeable = False
    return Plan(excitation, seat, ramp, settle, fade, hold, measure_periods, tuple(groups), tuple(group_periods),
                tuple(windows), ref, x)


def usable_periods(plan: Plan, actuator: int, ok_tick: np.ndarray) -> list[int]:
    """The measured periods of an actuator's window with no bad tick in them nor in the settle time
    before them (a disturbance, e.g. the plant's watchdog seating the valves, leaves a transient)."""
    n = plan.excitation.period_ticks
    start = plan.windows[actuator]
    ok = np.asarray(ok_tick, dtype=bool)
    out = []
    for p in range(plan.periods(actuator)):
        a, b = start + p * n, start + (p + 1) * n
        if b <= ok.size and ok[max(0, a - plan.settle_ticks):b].all():
            out.append(p)
    return out


# ---------------------------------------------------------------------------------------- estimate
@dataclass(frozen=True, eq=False)
class Response:
    """The measured frequency response of one actuator (inner-loop reference to LVDT) at its lines."""

    valve: str
    freq_hz: np.ndarray
    response: np.ndarray  # complex G(f)
    coherence: np.ndarray  # gamma^2 in [0, 1]
    std_error: np.ndarray  # of G, from the spread over the periods
    periods: int  # measured periods used
    coupling_db: float  # its LVDT at the other actuators' lines, over their references (simultaneous runs)
    holding_servo_v: float  # mean servo command over the measured periods

    def coherent(self, min_coherence: float) -> np.ndarray:
        return self.coherence >= min_coherence


def estimate_responses(plan: Plan, reference_mm: np.ndarray, lvdt_mm: np.ndarray, servo_v: np.ndarray | None = None,
                       valid: np.ndarray | None = None) -> dict[str, Response]:
    """Each actuator's response from the records of a run (rows = ticks of the plan, columns = valves).
    A period with an invalid tick (a missing sample: NaN, or valid False) in it or in the settle time
    before it is left out (usable_periods); each actuator needs two whole periods."""
    ex = plan.excitation
    n = ex.period_ticks
    r_all = np.asarray(reference_mm, dtype=float)
    y_all = np.asarray(lvdt_mm, dtype=float)
    if r_all.shape != y_all.shape or r_all.ndim != 2 or r_all.shape[1] != N_VALVES:
        raise IdentificationError(f"records must be (ticks, {N_VALVES}) arrays of the same shape")
    ok_tick = np.all(np.isfinite(r_all) & np.isfinite(y_all), axis=1)
    if valid is not None:
        ok_tick &= np.asarray(valid, dtype=bool)
    out = {}
    for i, valve in enumerate(VALVE_NAMES):
        start = plan.windows[i]
        periods = usable_periods(plan, i, ok_tick)
        if len(periods) < 2:
            raise IdentificationError(f"{valve}: {len(periods)} whole period(s) recorded without a gap or a fault"
                                      f" (nor one in the {plan.settle_ticks / ex.fs_hz * 1e3:g} ms before), need at least 2")
        idx = np.concatenate([np.arange(start + p * n, start + (p + 1) * n) for p in periods])
        r = r_all[idx, i].reshape(len(periods), n)
        y = y_all[idx].reshape(len(periods), n, N_VALVES)
        bins = np.asarray(ex.bins[i])
        rk = np.fft.rfft(r, axis=1)[:, bins]
        yk = np.fft.rfft(y[:, :, i], axis=1)[:, bins]
        r_mean = rk.mean(axis=0)
        y_mean = yk.mean(axis=0)
        g = y_mean / r_mean
        coherence = np.abs(y_mean) ** 2 / np.maximum(np.mean(np.abs(yk) ** 2, axis=0), 1e-300)
        spread = np.sqrt(np.sum(np.abs(yk - y_mean) ** 2, axis=0) / (len(periods) - 1))
        std_error = spread / np.sqrt(len(periods)) / np.abs(r_mean)
        coupling = -math.inf
        if ex.simultaneous:
            for j in range(N_VALVES):
                if j == i:
                    continue
                bj = np.asarray(ex.bins[j])
                rj = np.fft.rfft(r_all[idx, j].reshape(len(periods), n), axis=1)[:, bj].mean(axis=0)
                yi = np.fft.rfft(y[:, :, i], axis=1)[:, bj].mean(axis=0)
                coupling = max(coupling, 20.0 * math.log10(max(float(np.max(np.abs(yi / rj))), 1e-300)))
        hold = float(np.mean(np.asarray(servo_v, dtype=float)[idx, i])) if servo_v is not None else math.nan
        out[valve] = Response(valve, ex.freq_hz(i), g, np.clip(coherence, 0.0, 1.0), std_error, len(periods),
                              coupling, hold)
    return out


# ---------------------------------------------------------------------------------------- fit
@dataclass(frozen=True)
class ActuatorFit:
    """The fitted continuous-time actuator P(s) = kv/(s + p0) prod wi^2/(s^2 + 2 zi wi s + wi^2)."""

    kv_mm_per_s_per_v: float
    p0_per_s: float
    pairs: tuple[tuple[float, float], ...]  # (natural frequency Hz, damping ratio) per complex pair
    weighted_rms_delta: float  # sqrt(sum w |Delta|^2 / sum w) over the lines fitted
    lines_fitted: int

    def to_dict(self) -> dict:
        return {"kv_mm_per_s_per_v": self.kv_mm_per_s_per_v, "p0_per_s": self.p0_per_s,
                "pairs": [{"freq_hz": f, "damping": z} for f, z in self.pairs],
                "weighted_rms_delta": self.weighted_rms_delta, "lines_fitted": self.lines_fitted}


def _poles(theta: np.ndarray, n_pairs: int) -> tuple[float, np.ndarray]:
    """(gain K, poles) of P(s) = K / prod (s - p) from theta = [ln kv, ln p0, (ln w, zeta) per pair]."""
    kv, p0 = math.exp(theta[0]), math.exp(theta[1])
    poles = [-p0 + 0j]
    gain = kv
    for j in range(n_pairs):
        w, z = math.exp(theta[2 + 2 * j]), theta[3 + 2 * j]
        wd = w * math.sqrt(max(1.0 - z * z, 0.0))
        poles += [complex(-z * w, wd), complex(-z * w, -wd)]
        gain *= w * w
    return gain, np.array(poles)


def _closed_loop_response(theta: np.ndarray, n_pairs: int, w_rad: np.ndarray, fs_hz: float, kp: float,
                          delay: int) -> np.ndarray:
    """G(e^jw) of the sampled model, from the partial fractions of P(s) (distinct poles): the
    zero-order hold maps r/(s - p) to r (e^pT - 1)/p / (z - e^pT)."""
    gain, poles = _poles(theta, n_pairs)
    t = 1.0 / fs_hz
    diff = poles[:, None] - poles[None, :]
    np.fill_diagonal(diff, 1.0)
    residues = gain / np.prod(diff, axis=1)
    zp = np.exp(poles * t)
    z = np.exp(1j * w_rad)
    pd = ((residues * (zp - 1.0) / poles)[None, :] / (z[:, None] - zp[None, :])).sum(axis=1)
    loop = kp * pd * z ** (-delay)
    return loop / (1.0 + loop)


def _actuator_state_space(theta: np.ndarray, n_pairs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P(s) as a cascade: volts -> each pair (unit DC gain) -> kv/(s + p0) -> mm."""
    kv, p0 = math.exp(theta[0]), math.exp(theta[1])
    n = 1 + 2 * n_pairs
    a, b, c = np.zeros((n, n)), np.zeros(n), np.zeros(n)
    prev = None
    for j in range(n_pairs):
        w, z = math.exp(theta[2 + 2 * j]), theta[3 + 2 * j]
        i = 2 * j
        a[i, i + 1] = 1.0
        a[i + 1, i] = -w * w
        a[i + 1, i + 1] = -2.0 * z * w
        if prev is None:
            b[i + 1] = w * w
        else:
            a[i + 1, prev] = w * w
        prev = i
    last = n - 1
    a[last, last] = -p0
    if prev is None:
        b[last] = kv
    else:
        a[last, prev] = kv
    c[last] = 1.0
    return a, b, c


def sampled_inner_loop_model(fit: ActuatorFit, *, valve: str, fs_hz: float, inner_loop_gain_v_per_mm: float,
                             command_delay_ticks: int, operating_lift_mm: float, holding_servo_v: float,
                             source: str) -> DesignModel:
    """The design model of a fitted actuator: zero-order hold at fs_hz, then the inner loop closed with
    the command delay (design_model.close_inner_loop, as the emulator's linearisation does)."""
    theta = _theta(fit)
    n_pairs = len(fit.pairs)
    ac, bc, cc = _actuator_state_space(theta, n_pairs)
    n = ac.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = ac / fs_hz
    m[:n, n] = bc / fs_hz
    e = linalg.expm(m)
    ad, bd = e[:n, :n], e[:n, n]
    kp = inner_loop_gain_v_per_mm
    lead, a, b = close_inner_loop(ad, bd, cc, inner_loop_gain_v_per_mm=kp, command_delay_ticks=command_delay_ticks)
    return DesignModel(valve=valve, fs_hz=float(fs_hz), inner_loop_gain_v_per_mm=float(kp), delay_ticks=lead,
                       a=a, b=b, operating_lift_mm=float(operating_lift_mm),
                       holding_servo_v=float(holding_servo_v), source=source)


def _theta(fit: ActuatorFit) -> np.ndarray:
    th = [math.log(fit.kv_mm_per_s_per_v), math.log(fit.p0_per_s)]
    for f, z in fit.pairs:
        th += [math.log(2.0 * math.pi * f), z]
    return np.array(th)


def coherence_weights(coherence: np.ndarray) -> np.ndarray:
    """gamma^2 / (1 - gamma^2): the signal-to-noise power ratio a line's coherence stands for."""
    g = np.clip(np.asarray(coherence, dtype=float), 0.0, 1.0)
    return np.minimum(g / np.maximum(1.0 - g, 1.0 / MAX_WEIGHT), MAX_WEIGHT)


def fit_actuator(response: Response, *, fs_hz: float, inner_loop_gain_v_per_mm: float, order: int = DEFAULT_ORDER,
                 command_delay_ticks: int = COMMAND_DELAY_TICKS,
                 min_coherence: float = DEFAULT_MIN_COHERENCE) -> ActuatorFit:
    """The actuator whose sampled closed loop best matches the response (coherence-weighted relative
    output error), from a fixed grid of starts: deterministic."""
    if not (isinstance(order, int) and order >= 1 and order % 2 == 1 and order <= 9):
        raise IdentificationError(f"order must be odd, 1..9 (one real pole and (order - 1)/2 complex pairs), got {order!r}")
    if not (isinstance(command_delay_ticks, int) and 0 <= command_delay_ticks <= 10):
        raise IdentificationError(f"command_delay_ticks must be an integer in 0..10, got {command_delay_ticks!r}")
    if not inner_loop_gain_v_per_mm > 0:
        raise IdentificationError("inner_loop_gain_v_per_mm must be positive")
    n_pairs = (order - 1) // 2
    use = response.coherent(min_coherence) & np.isfinite(response.response) & (np.abs(response.response) > 0)
    n_params = 2 + 2 * n_pairs
    if int(use.sum()) < n_params + 2:
        raise IdentificationError(f"{response.valve}: {int(use.sum())} lines with coherence >= {min_coherence:g},"
                                  f" need at least {n_params + 2} for order {order}")
    f = response.freq_hz[use]
    g = response.response[use]
    sw = np.sqrt(coherence_weights(response.coherence[use]))
    w_rad = 2.0 * np.pi * f / fs_hz
    kp = inner_loop_gain_v_per_mm

    def residuals(theta):
        with np.errstate(all="ignore"):
            e = (_closed_loop_response(theta, n_pairs, w_rad, fs_hz, kp, command_delay_ticks) / g - 1.0) * sw
        out = np.concatenate([e.real, e.imag])
        return np.where(np.isfinite(out), out, 1e6)  # coinciding poles: far off, not a crash

    nyquist_w = 2.0 * np.pi * 0.5 * fs_hz
    lo = [math.log(1e-3), math.log(1e-3)] + [math.log(2.0 * np.pi * 0.5), 0.01] * n_pairs
    hi = [math.log(1e9), math.log(1e5)] + [math.log(nyquist_w), 0.99] * n_pairs
    f_top = float(f.max())
    # The loop's crossover from the data: about where G has lost 45 deg (kp kv = 2 pi f45 for the
    # integrating actuator alone); the pairs start at fractions of the top of the band.
    lag = -np.unwrap(np.angle(g))
    f45 = float(f[np.argmax(lag >= np.pi / 4)]) if np.any(lag >= np.pi / 4) else f_top
    theta_kv = math.log(min(max(2.0 * np.pi * f45 / kp, 1e-2), 1e8))
    pair_starts = [0.2 * f_top, 0.5 * f_top, 1.0 * f_top]
    best = None
    for combo in itertools.combinations_with_replacement(pair_starts, n_pairs):
        theta0 = [theta_kv, 0.0]
        for j, fp in enumerate(combo):  # distinct dampings: a repeated start frequency gives distinct poles
            theta0 += [math.log(2.0 * np.pi * fp), 0.2 + 0.5 * j / max(1, n_pairs - 1)]
        try:
            sol = optimize.least_squares(residuals, np.clip(theta0, lo, hi), bounds=(lo, hi), x_scale="jac",
                                         max_nfev=50 * n_params)
        except (ValueError, np.linalg.LinAlgError):
            continue
        if np.isfinite(sol.cost) and (best is None or sol.cost < best.cost):
            best = sol
    if best is None:
        raise IdentificationError(f"{response.valve}: the fit did not converge from any start")
    theta = best.x
    _, poles = _poles(theta, n_pairs)
    pairs = sorted(((math.exp(theta[2 + 2 * j]) / (2.0 * math.pi), float(theta[3 + 2 * j])) for j in range(n_pairs)))
    rms = math.sqrt(2.0 * best.cost / float(np.sum(sw**2)))
    return ActuatorFit(math.exp(theta[0]), math.exp(theta[1]), tuple(pairs), rms, int(use.sum()))


def unmodelled_dynamics(response: Response, model: DesignModel) -> np.ndarray:
    """Delta = measured / model - 1 at the response's lines."""
    return response.response / model.frequency_response(response.freq_hz) - 1.0


# ---------------------------------------------------------------------------------------- q
@dataclass(frozen=True)
class QCandidate:
    q_cutoff_hz: float
    margin: float  # the worst over the four actuators
    valve: str  # where it is worst ...
    at_hz: float  # ... and at which frequency
    per_valve: dict  # valve -> robust_margin(...): {"margin", "at_hz", "measured": {...}, "above": {...}}


@dataclass(frozen=True)
class QChoice:
    required_margin: float
    controller_q_cutoff_hz: float
    chosen_q_cutoff_hz: float | None  # None: no candidate meets the required margin
    candidates: tuple[QCandidate, ...]

    @property
    def chosen(self) -> QCandidate | None:
        return next((c for c in self.candidates if c.q_cutoff_hz == self.chosen_q_cutoff_hz), None)

    @property
    def at_controller_q(self) -> QCandidate:
        return next(c for c in self.candidates if c.q_cutoff_hz == self.controller_q_cutoff_hz)


def robust_margin(design, response: Response, delta: np.ndarray, *, min_coherence: float = DEFAULT_MIN_COHERENCE,
                  sigmas: float = UNCERTAINTY_SIGMAS) -> dict:
    """The margin of a RepetitiveDesign against a measured Delta: {"margin", "at_hz"} (the least of the
    parts), "measured" (at the coherent lines, with the uncertainty radius), "incoherent" (at the lines
    below min_coherence, for any |Delta| <= 1; with their count, "lines") and "above" (from the highest
    coherent line, "from_hz", up to fs/2, for any |Delta| <= 1), each {"margin", "at_hz"}."""
    fs = design.model.fs_hz
    use = response.coherent(min_coherence)
    f = response.freq_hz[use]
    rho = sigmas * response.std_error[use] / np.abs(design.model.frequency_response(f))
    q = np.abs(design.q_response(f))
    kg = design.kr_response(f) * design.learning_gain(f)
    m_meas = 1.0 - q * (np.abs(1.0 - kg * (1.0 + delta[use])) + np.abs(kg) * rho)
    f_top = float(f.max()) if f.size else 0.0
    above = np.linspace(f_top, 0.5 * fs, ABOVE_BAND_POINTS + 1)[1:]
    m_above = design.margin_for_any_delta(above)
    # Lines in the band whose coherence is too low (where Delta is often large: a resonance, a poor
    # signal-to-noise ratio) say nothing about Delta: taken, like the band above, as any |Delta| <= 1.
    f_gap = response.freq_hz[~use]
    m_gap = design.margin_for_any_delta(f_gap)
    i, j = (int(np.argmin(m_meas)) if f.size else None), int(np.argmin(m_above))
    measured = {"margin": float(m_meas[i]), "at_hz": float(f[i])} if i is not None else {"margin": None, "at_hz": None}
    k = int(np.argmin(m_gap)) if f_gap.size else None
    incoherent = ({"margin": float(m_gap[k]), "at_hz": float(f_gap[k]), "lines": int(f_gap.size)} if k is not None
                  else {"margin": None, "at_hz": None, "lines": 0})
    parts = [{"margin": float(m_above[j]), "at_hz": float(above[j])}]
    parts += [{"margin": p["margin"], "at_hz": p["at_hz"]} for p in (measured, incoherent) if p["margin"] is not None]
    worst = min(parts, key=lambda p: p["margin"])
    return {**worst, "measured": measured, "incoherent": incoherent,
            "above": {"margin": float(m_above[j]), "at_hz": float(above[j]), "from_hz": f_top}}


def q_candidates_hz(config: ControllerConfig) -> tuple[float, ...]:
    """The controller's own cut-off, then every Q_STEP_HZ below it down to Q_LOWEST_HZ."""
    top = float(config.q_cutoff_hz)
    below = np.arange(math.floor(top / Q_STEP_HZ) * Q_STEP_HZ, Q_LOWEST_HZ - 1e-9, -Q_STEP_HZ)
    return (top, *(float(c) for c in below if c < top - 1e-9))


def choose_q(models: dict, responses: dict, config: ControllerConfig, *, required_margin: float = DEFAULT_REQUIRED_MARGIN,
             min_coherence: float = DEFAULT_MIN_COHERENCE) -> QChoice:
    """The widest q cut-off (the controller's first, then lower) whose robust margin over the four
    actuators is at least required_margin. The rest of the learning law (kr and its shape) is the config's."""
    if config.q_cutoff_hz is None:
        raise IdentificationError("the controller's q is a binomial (q_cutoff_hz None): no cut-off to choose")
    if not (math.isfinite(required_margin) and 0 <= required_margin < 1):
        raise IdentificationError(f"required_margin must lie in [0, 1), got {required_margin}")
    candidates = []
    for cutoff in q_candidates_hz(config):
        cfg = dataclasses.replace(config, q_cutoff_hz=cutoff)
        per_valve = {}
        for valve in VALVE_NAMES:
            design = cfg.repetitive_design(models[valve])
            per_valve[valve] = robust_margin(design, responses[valve],
                                             unmodelled_dynamics(responses[valve], models[valve]),
                                             min_coherence=min_coherence)
        worst = min(per_valve, key=lambda v: per_valve[v]["margin"])
        candidates.append(QCandidate(cutoff, per_valve[worst]["margin"], worst, per_valve[worst]["at_hz"], per_valve))
        if candidates[-1].margin >= required_margin:
            break  # the widest that meets it; the narrower ones are not built (each design costs ~0.1 s)
    chosen = next((c.q_cutoff_hz for c in candidates if c.margin >= required_margin), None)
    return QChoice(float(required_margin), float(config.q_cutoff_hz), chosen, tuple(candidates))


# ---------------------------------------------------------------------------------------- all of it
@dataclass(frozen=True, eq=False)
class Identification:
    """What a run gives: per valve the response, the fitted actuator and the design model; the q choice."""

    plan: Plan
    responses: dict
    fits: dict
    models: dict
    q: QChoice
    order: int
    command_delay_ticks: int
    min_coherence: float

    def report(self) -> dict:
        """JSON-ready: settings, per valve the measured response with coherence, the fit, Delta and the
        model; the q candidates and the choice."""
        ex = self.plan.excitation
        valves = {}
        for valve in VALVE_NAMES:
            resp, model = self.responses[valve], self.models[valve]
            delta = unmodelled_dynamics(resp, model)
            use = resp.coherent(self.min_coherence)
            valves[valve] = {
                "lines": int(resp.freq_hz.size), "lines_coherent": int(use.sum()), "periods": resp.periods,
                "coherence_min": float(resp.coherence.min()), "coupling_db": resp.coupling_db if math.isfinite(resp.coupling_db) else None,
                "holding_servo_v": resp.holding_servo_v,
                "delta_abs_max": float(np.max(np.abs(delta[use]))) if use.any() else None,
                "fit": self.fits[valve].to_dict(),
                "model": model.to_dict(),
                "measured": {"freq_hz": resp.freq_hz.tolist(), "re": resp.response.real.tolist(),
                             "im": resp.response.imag.tolist(), "coherence": resp.coherence.tolist(),
                             "std_error": resp.std_error.tolist(),
                             "delta_re": delta.real.tolist(), "delta_im": delta.imag.tolist()},
            }
        q = self.q
        return _json_safe({
            "fs_hz": ex.fs_hz,
            "excitation": {"kind": "multisine", "band_hz": list(ex.band_hz), "resolution_hz": ex.fs_hz / ex.period_ticks,
                           "operating_lift_mm": ex.operating_lift_mm, "amplitude_mm": ex.amplitude_mm,
                           "actuators": "simultaneous" if ex.simultaneous else "one after another",
                           "periods_planned": self.plan.measure_periods,
                           "periods_run": list(self.plan.group_periods), "duration_s": self.plan.duration_s},
            "fit": {"order": self.order, "command_delay_ticks": self.command_delay_ticks,
                    "min_coherence": self.min_coherence},
            "q": {"required_margin": q.required_margin, "controller_q_cutoff_hz": q.controller_q_cutoff_hz,
                  "chosen_q_cutoff_hz": q.chosen_q_cutoff_hz,
                  "candidates": [{"q_cutoff_hz": c.q_cutoff_hz, "margin": c.margin, "valve": c.valve, "at_hz": c.at_hz,
                                  "per_valve": c.per_valve} for c in q.candidates]},
            "valves": valves,
        })


def _json_safe(value):
    """value with every non-finite float (a NaN, an infinite coupling of a one-at-a-time run) as None:
    the report is strict JSON."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def identify(plan: Plan, reference_mm: np.ndarray, lvdt_mm: np.ndarray, servo_v: np.ndarray | None = None,
             valid: np.ndarray | None = None, *, inner_loop_gain_v_per_mm: float, order: int = DEFAULT_ORDER,
             command_delay_ticks: int = COMMAND_DELAY_TICKS, min_coherence: float = DEFAULT_MIN_COHERENCE,
             required_margin: float = DEFAULT_REQUIRED_MARGIN, config: ControllerConfig | None = None,
             source: str | None = None) -> Identification:
    """Records of a run -> responses, fitted actuators, design models and the q choice."""
    ex = plan.excitation
    config = config or ControllerConfig.at_rate(ex.fs_hz)
    if abs(config.fs_hz - ex.fs_hz) > 1e-9 * ex.fs_hz:
        raise IdentificationError(f"the controller config is for {config.fs_hz:g} Hz, the run at {ex.fs_hz:g} Hz")
    responses = estimate_responses(plan, reference_mm, lvdt_mm, servo_v, valid)
    source = source or (f"ffva identify: multisine {ex.band_hz[0]:g}-{ex.band_hz[1]:g} Hz about {ex.operating_lift_mm:g} mm"
                        f" (+-{ex.amplitude_mm:g} mm), actuator order {order}")
    fits, models = {}, {}
    for valve in VALVE_NAMES:
        fit = fit_actuator(responses[valve], fs_hz=ex.fs_hz, inner_loop_gain_v_per_mm=inner_loop_gain_v_per_mm,
                           order=order, command_delay_ticks=command_delay_ticks, min_coherence=min_coherence)
        hold = responses[valve].holding_servo_v
        fits[valve] = fit
        models[valve] = sampled_inner_loop_model(fit, valve=valve, fs_hz=ex.fs_hz,
                                                 inner_loop_gain_v_per_mm=inner_loop_gain_v_per_mm,
                                                 command_delay_ticks=command_delay_ticks,
                                                 operating_lift_mm=ex.operating_lift_mm,
                                                 holding_servo_v=0.0 if not math.isfinite(hold) else hold, source=source)
    q = choose_q(models, responses, config, required_margin=required_margin, min_coherence=min_coherence)
    return Identification(plan, responses, fits, models, q, order, command_delay_ticks, min_coherence)

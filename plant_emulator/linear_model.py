"""The linear design model of one actuator, derived from the emulator's physics.

The controller closes an inner proportional position loop, servo_v(k) = kp * (r(k) - lvdt(k)), and
the plant applies servo_v(k) one tick later (docs/tick-semantics.md). The design model is the map from
that loop's reference r to the LVDT reading at the tick rate,

    G(z) = z^-d B(z^-1) / A(z^-1),   A(0) = 1,  B(0) != 0,

obtained by linearising the actuator about a held lift (valve off its seat), discretising with a
zero-order hold at the control period, adding the one-tick command delay and closing the loop.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from ffva_service.design_model import COMMAND_DELAY_TICKS, DEFAULT_INNER_LOOP_GAIN_V_PER_MM, DesignModel
from ffva_service.inner_loop import close_inner_loop
from ffva_service.rig import VALVE_NAMES, PlantSample
from plant_emulator import physics
from plant_emulator.params import BAR_TO_PA, ActuatorParams, PlantParams

DEFAULT_OPERATING_LIFT_MM = 5.0


@dataclass(frozen=True)
class OperatingPoint:
    lift_mm: float
    spool: float
    pressure_a_bar: float
    pressure_b_bar: float
    servo_v: float


def _rhs(p: np.ndarray, supply_pa: float, x6: np.ndarray, servo_v: float) -> np.ndarray:
    out = np.empty(physics.N_DYN)
    physics.derivatives(np.asarray(x6, dtype=float), p, float(servo_v), supply_pa, -1.0, out)
    return out


def operating_point(actuator: ActuatorParams, lift_mm: float = DEFAULT_OPERATING_LIFT_MM) -> OperatingPoint:
    """The held state at lift_mm: piston at rest, spool open just enough to feed the leakage."""
    if not 0.5 <= lift_mm <= actuator.stop_high_mm - 1.0:
        raise ValueError(f"operating lift must lie in 0.5..{actuator.stop_high_mm - 1.0:g} mm, got {lift_mm}")
    # At rest the force balance fixes the load pressure, and the leakage across the piston must be fed
    # through both metering lands (spool just open): equal drops, so pa + pb = supply + tank.
    ps = actuator.supply_bar * BAR_TO_PA
    pt = actuator.tank_bar * BAR_TO_PA
    load_pa = (actuator.spring_preload_n + actuator.spring_rate_n_per_mm * lift_mm) / (actuator.piston_area_mm2 * 1e-6)
    pa = 0.5 * (ps + pt + load_pa)
    pb = 0.5 * (ps + pt - load_pa)
    if pb <= pt:
        raise ValueError(f"supply {actuator.supply_bar} bar cannot hold {lift_mm} mm against the spring")
    leak_m3_s = actuator.leakage_cm3_s_per_bar * 1e-6 / BAR_TO_PA * load_pa
    drop = ps - pa
    spool = leak_m3_s / (actuator.flow_coefficient * drop / math.sqrt(math.sqrt(drop * drop + physics.LAMINAR_DROP_PA ** 2)))
    return OperatingPoint(lift_mm, spool, pa / BAR_TO_PA, pb / BAR_TO_PA, spool * actuator.servo_full_scale_v)


def continuous_linearisation(actuator: ActuatorParams, op: OperatingPoint) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of the actuator about op: states of physics.derivatives, input servo volts, output mm.

    Central differences; at the critically centred spool they average the two flow paths' gains,
    which is the describing-function gain of a small oscillation through the null.
    """
    p = physics.kernel_params(actuator)
    ps = actuator.supply_bar * BAR_TO_PA
    x0 = np.array([op.spool, 0.0, op.pressure_a_bar * BAR_TO_PA, op.pressure_b_bar * BAR_TO_PA, op.lift_mm * 1e-3, 0.0])
    steps = np.array([2e-3, 1e-1, 1e3, 1e3, 1e-7, 1e-5])
    n = physics.N_DYN
    a = np.zeros((n, n))
    for j in range(n):
        dx = np.zeros(n)
        dx[j] = steps[j]
        a[:, j] = (_rhs(p, ps, x0 + dx, op.servo_v) - _rhs(p, ps, x0 - dx, op.servo_v)) / (2 * steps[j])
    du = 1e-2
    b = ((_rhs(p, ps, x0, op.servo_v + du) - _rhs(p, ps, x0, op.servo_v - du)) / (2 * du)).reshape(n, 1)
    c = np.zeros((1, n))
    c[0, physics.S_X] = 1e3
    return a, b, c


def inner_loop_model(actuator: ActuatorParams, valve: str, *, fs_hz: float = 10_000.0,
                     inner_loop_gain_v_per_mm: float = DEFAULT_INNER_LOOP_GAIN_V_PER_MM,
                     operating_lift_mm: float = DEFAULT_OPERATING_LIFT_MM, source: str = "linearisation") -> DesignModel:
    """The design model G(z) of one actuator with the inner proportional loop closed."""
    if not inner_loop_gain_v_per_mm > 0:
        raise ValueError("inner_loop_gain_v_per_mm must be positive")
    op = operating_point(actuator, operating_lift_mm)
    ac, bc, cc = continuous_linearisation(actuator, op)
    ad, bd, cd, _, _ = signal.cont2discrete((ac, bc, cc, np.zeros((1, 1))), 1.0 / fs_hz, method="zoh")
    kp = inner_loop_gain_v_per_mm
    delay, a, b = close_inner_loop(ad, bd, cd, inner_loop_gain_v_per_mm=kp, command_delay_ticks=COMMAND_DELAY_TICKS)
    return DesignModel(valve=valve, fs_hz=fs_hz, inner_loop_gain_v_per_mm=kp, delay_ticks=delay, a=a, b=b,
                       operating_lift_mm=operating_lift_mm, holding_servo_v=op.servo_v, source=source)


def emulated_frequency_response(plant, freq_hz, *, operating_lift_mm: float = DEFAULT_OPERATING_LIFT_MM,
                                amplitude_mm: float = 0.2,
                                inner_loop_gain_v_per_mm: float = DEFAULT_INNER_LOOP_GAIN_V_PER_MM,
                                settle_s: float = 0.05, measure_s: float = 0.1) -> np.ndarray:
    """Measure the emulator's small-signal response from inner-loop reference to LVDT, all valves at once.

    Closes servo_v = kp * (r - lvdt) on the given (reset) plant, holds the valves at operating_lift_mm,
    and for each frequency applies r = lift + amplitude * sin(w k T); the response is the ratio of the
    single-bin Fourier coefficients of lvdt and r over whole periods. Returns an array
    (len(freq_hz), 4) of complex gains.
    """
    fs = plant.fs_hz
    kp = inner_loop_gain_v_per_mm
    sample, _ = plant.reset()
    lvdt = np.array(sample.lvdt_mm)
    ramp_ticks = int(0.02 * fs)
    for k in range(ramp_ticks + int(0.03 * fs)):
        r = operating_lift_mm * min(1.0, k / ramp_ticks)
        sample, _ = plant.step(kp * (r - lvdt))
        lvdt[:] = sample.lvdt_mm
    out = np.zeros((len(freq_hz), lvdt.size), dtype=complex)
    for i, f in enumerate(freq_hz):
        period = fs / f
        n_settle = int(math.ceil(settle_s * f)) * period
        n_measure_periods = max(2, int(math.ceil(measure_s * f)))
        n_measure = int(round(n_measure_periods * period))
        n_settle = int(round(n_settle))
        phase_w = 2.0 * math.pi * f / fs
        acc_y = np.zeros(lvdt.size, dtype=complex)
        acc_r = 0j
        for k in range(n_settle + n_measure):
            s = math.sin(phase_w * k)
            r = operating_lift_mm + amplitude_mm * s
            if k >= n_settle:
                rot = complex(math.cos(phase_w * k), -s)
                acc_y += (lvdt - operating_lift_mm) * rot
                acc_r += (r - operating_lift_mm) * rot
            sample, _ = plant.step(kp * (r - lvdt))
            lvdt[:] = sample.lvdt_mm
        out[i] = acc_y / acc_r
    return out


def design_models(params, *, fs_hz: float = 10_000.0,
                  inner_loop_gain_v_per_mm: float = DEFAULT_INNER_LOOP_GAIN_V_PER_MM,
                  operating_lift_mm: float = DEFAULT_OPERATING_LIFT_MM, source: str = "linearisation") -> dict:
    """The four design models of a PlantParams, keyed by valve name."""
    return {valve: inner_loop_model(act, valve, fs_hz=fs_hz, inner_loop_gain_v_per_mm=inner_loop_gain_v_per_mm,
                                    operating_lift_mm=operating_lift_mm, source=source)
            for valve, act in zip(VALVE_NAMES, params.actuators)}


def builtin_models(fs_hz: float = 10_000.0) -> dict:
    """The design models of the built-in emulator as built (PlantParams.built()), at fs_hz: what a data
    dir without models starts with."""
    return design_models(PlantParams.built(), fs_hz=fs_hz)


class LinearHeadPlant:
    """The four design models as a plant: each actuator's linearisation (zero-order hold, one tick of
    command delay), exact, noise-free and unquantised, about its operating point. With the inner
    loop closed it *is* G(z), so a controller on it shows its own bookkeeping, free of model error.
    Same interface as ValveHeadPlant (reset, step), crank from the same Crank."""

    def __init__(self, params, *, fs_hz: float = 10_000.0, speed=None,
                 operating_lift_mm: float = DEFAULT_OPERATING_LIFT_MM, initial_lift_mm: float = -0.1):
        from plant_emulator.engine import Crank, SpeedSchedule

        self.fs_hz = float(fs_hz)
        self.dt = 1.0 / self.fs_hz
        self._speed = speed or SpeedSchedule.constant(1000.0)
        self._engine = params.engine
        self._crank_cls = Crank
        self._systems = []
        # The model is about its operating point and invariant to where that point sits: the output
        # is shifted so that the plant starts at rest at initial_lift_mm.
        self._lift0 = initial_lift_mm
        for act in params.actuators:
            op = operating_point(act, operating_lift_mm)
            ac, bc, cc = continuous_linearisation(act, op)
            ad, bd, cd, _, _ = signal.cont2discrete((ac, bc, cc, np.zeros((1, 1))), self.dt, method="zoh")
            self._systems.append((ad, bd[:, 0], cd[0], op.servo_v))
        self.reset()

    def reset(self, seed: int | None = None):
        self._x = [np.zeros(ad.shape[0]) for ad, _, _, _ in self._systems]
        self._pending = np.array([hold for _, _, _, hold in self._systems])
        self._crank = self._crank_cls(self._speed, self._engine.speed_ripple_frac, self._engine.speed_ripple_phase_deg,
                                      self._engine.encoder_counts_per_rev)
        self._seq = 0
        self._sample_cls = PlantSample
        return self._sample(), self._info()

    def _lvdt(self) -> np.ndarray:
        return np.array([self._lift0 + cd @ x for x, (_, _, cd, _) in zip(self._x, self._systems)])

    def _sample(self):
        y = self._lvdt()
        return self._sample_cls(self._seq, self._seq * self.dt, self._crank.measured_deg, self._crank.encoder_count,
                                tuple(y.tolist()), 206.8, 0)

    def _info(self) -> dict:
        return {"true_position_mm": self._lvdt(), "sample_dropped": False, "watchdog_active": False,
                "rpm": self._crank.rpm}

    def step(self, command_v):
        for i, (ad, bd, _, hold) in enumerate(self._systems):
            self._x[i] = ad @ self._x[i] + bd * (self._pending[i] - hold)
        if command_v is not None:
            self._pending = np.asarray(command_v, dtype=float).copy()
        self._crank.advance(self.dt)
        self._seq += 1
        return self._sample(), self._info()

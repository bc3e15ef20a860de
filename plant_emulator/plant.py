"""The emulated valve head as a steppable object: reset(seed) and step(command) -> (sample, info).

Tick semantics (docs/tick-semantics.md): step(command_k), with command_k computed from sample k,
integrates [t(k), t(k+1)) with the command received at the previous step, keeps command_k for the
next tick, and returns sample k+1. So the command computed from sample k acts over
[t(k+1), t(k+2)). A missing (None) or dropped command holds the previous one, and the sample after
that tick flags command_late (the tick did not apply the law's command); after watchdog_s without a
valid command the plant seats every valve at a safe speed by itself and flags command_timeout, and a
valid command ends that.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from ffva_service.rig import (FAULT_COMMAND_LATE, FAULT_COMMAND_TIMEOUT, FAULT_DROP_COMMANDS, FAULT_DROP_SAMPLES,
                              FAULT_LVDT_OFFSET, FAULT_LVDT_STUCK, FAULT_SUPPLY_SAG, N_VALVES, PlantSample)
from plant_emulator import physics
from plant_emulator.engine import Crank, SpeedSchedule, encoder_reading
from plant_emulator.params import BAR_TO_PA, PlantParams

NOISE_BLOCK = 2048

# Watchdog seating: the emulator's own position loop drives the valves below the seat.
SAFE_SEAT_TARGET_MM = -1.0
SAFE_SEAT_SPEED_M_S = 0.5
SAFE_SEAT_GAIN_V_PER_MM = 0.5
SAFE_SEAT_LIMIT_V = 3.0


@dataclass(frozen=True)
class FaultSettings:
    """Faults injected on demand. All off by default."""

    drop_sample_frac: float = 0.0
    drop_command_frac: float = 0.0
    lvdt_stuck: tuple[bool, bool, bool, bool] = (False,) * N_VALVES
    lvdt_offset_mm: tuple[float, float, float, float] = (0.0,) * N_VALVES
    supply_sag_bar: float = 0.0

    def __post_init__(self) -> None:
        for name in ("drop_sample_frac", "drop_command_frac"):
            v = getattr(self, name)
            if not _is_number(v) or not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a number in [0, 1], got {v!r}")
        stuck = self.lvdt_stuck
        if not isinstance(stuck, (list, tuple)) or len(stuck) != N_VALVES or not all(isinstance(s, bool) for s in stuck):
            raise ValueError(f"lvdt_stuck must be {N_VALVES} booleans")
        offset = self.lvdt_offset_mm
        if (not isinstance(offset, (list, tuple)) or len(offset) != N_VALVES
                or not all(_is_number(o) and abs(o) <= 20.0 for o in offset)):
            raise ValueError(f"lvdt_offset_mm must be {N_VALVES} numbers within +-20 mm")
        if not _is_number(self.supply_sag_bar) or not 0.0 <= self.supply_sag_bar <= 150.0:
            raise ValueError(f"supply_sag_bar must be a number in [0, 150], got {self.supply_sag_bar!r}")
        object.__setattr__(self, "lvdt_stuck", tuple(stuck))
        object.__setattr__(self, "lvdt_offset_mm", tuple(float(o) for o in offset))

    @property
    def flags(self) -> int:
        flags = 0
        if any(self.lvdt_stuck):
            flags |= FAULT_LVDT_STUCK
        if any(o != 0.0 for o in self.lvdt_offset_mm):
            flags |= FAULT_LVDT_OFFSET
        if self.supply_sag_bar > 0.0:
            flags |= FAULT_SUPPLY_SAG
        if self.drop_sample_frac > 0.0:
            flags |= FAULT_DROP_SAMPLES
        if self.drop_command_frac > 0.0:
            flags |= FAULT_DROP_COMMANDS
        return flags

    def to_dict(self) -> dict:
        return {f.name: (list(getattr(self, f.name)) if isinstance(getattr(self, f.name), tuple) else getattr(self, f.name))
                for f in fields(self)}


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class ValveHeadPlant:
    """Four electro-hydraulic valve actuators and a crank encoder, stepped once per control tick."""

    def __init__(self, params: PlantParams | None = None, *, fs_hz: float = 10_000.0,
                 speed: SpeedSchedule | None = None, seed: int | None = None, substeps: int = 5,
                 watchdog_s: float = 0.005):
        if not 100.0 <= fs_hz <= 100_000.0:
            raise ValueError(f"fs_hz must lie in 100..100000, got {fs_hz}")
        if not 1 <= substeps <= 100:
            raise ValueError(f"substeps must lie in 1..100, got {substeps}")
        if not watchdog_s > 0:
            raise ValueError(f"watchdog_s must be positive, got {watchdog_s}")
        self.params = params or PlantParams.built()
        self.fs_hz = float(fs_hz)
        self.dt = 1.0 / self.fs_hz
        self.substeps = int(substeps)
        self.watchdog_s = float(watchdog_s)
        self._speed = speed or SpeedSchedule.constant(1000.0)
        self._kernel_params = np.stack([physics.kernel_params(a) for a in self.params.actuators])
        acts = self.params.actuators
        self._supply_nominal_pa = np.array([a.supply_bar * BAR_TO_PA for a in acts])
        # The per-tick work array (physics.W_* rows): converter and sensor constants, and the
        # commands, supply, readings the tick kernel reads and writes.
        w = np.zeros((physics.N_WORK, N_VALVES))
        w[physics.W_FULL_SCALE_V] = [a.servo_full_scale_v for a in acts]
        w[physics.W_DAC_BITS] = [a.dac_bits for a in acts]
        w[physics.W_NOISE_MM] = [a.lvdt_noise_mm for a in acts]
        w[physics.W_LVDT_LO_MM] = [a.lvdt_min_mm for a in acts]
        w[physics.W_LVDT_HI_MM] = [a.lvdt_max_mm for a in acts]
        w[physics.W_ADC_BITS] = [a.adc_bits for a in acts]
        w[physics.W_SUPPLY_PA] = self._supply_nominal_pa
        self._work_template = w
        self._seed = seed
        self.reset(seed)
        # Load the compiled kernel now (on copies), not on the first step.
        physics.plant_tick(self._state.copy(), self._kernel_params, self._work.copy(), self._crank.state.copy(),
                           self._crank.sched, self._noise, 0, True, True, False, 1, 0.0)

    # ------------------------------------------------------------------ configuration
    @property
    def speed(self) -> SpeedSchedule:
        return self._speed

    def set_speed(self, schedule: SpeedSchedule) -> None:
        """Replace the speed schedule from now on (cycles counted since reset)."""
        if not isinstance(schedule, SpeedSchedule):
            raise ValueError("speed must be a SpeedSchedule")
        self._speed = schedule
        self._crank.schedule = schedule

    @property
    def faults(self) -> FaultSettings:
        return self._faults

    def set_faults(self, **changes) -> None:
        """Change injected faults; a bad value raises ValueError and changes nothing."""
        unknown = set(changes) - {f.name for f in fields(FaultSettings)}
        if unknown:
            raise ValueError(f"unknown fault setting(s): {', '.join(sorted(unknown))}")
        new = replace(self._faults, **changes)
        w = self._work
        for i in range(N_VALVES):
            if new.lvdt_stuck[i] and not self._faults.lvdt_stuck[i]:
                w[physics.W_STUCK_MM, i] = w[physics.W_LVDT_MM, i]  # frozen at the reading it had
        self._faults = new
        self._fault_flags = new.flags
        w[physics.W_STUCK] = [1.0 if s else 0.0 for s in new.lvdt_stuck]
        w[physics.W_OFFSET_MM] = new.lvdt_offset_mm

    # ------------------------------------------------------------------ Gymnasium-style interface
    def reset(self, seed: int | None = None) -> tuple[PlantSample, dict]:
        """Back to t = 0: valves seated, spools centred, chambers at half supply, no faults.
        Returns sample 0."""
        if seed is not None:
            self._seed = seed
        root = np.random.SeedSequence(self._seed)
        noise_seq, fault_seq = root.spawn(2)
        self._noise_rng = np.random.Generator(np.random.PCG64(noise_seq))
        self._fault_rng = np.random.Generator(np.random.PCG64(fault_seq))
        self._noise = self._noise_rng.standard_normal((NOISE_BLOCK, N_VALVES))
        self._state = np.zeros((N_VALVES, physics.N_STATE))
        self._state[:, physics.S_PA] = 0.5 * self._supply_nominal_pa
        self._state[:, physics.S_PB] = 0.5 * self._supply_nominal_pa
        self._state[:, physics.S_GAS_T] = -1.0
        self._crank = Crank(self._speed, self.params.engine.speed_ripple_frac, self.params.engine.speed_ripple_phase_deg,
                            self.params.engine.encoder_counts_per_rev)
        self._crank.state[physics.C_GAS_LO], self._crank.state[physics.C_GAS_HI] = self.params.engine.gas_window_deg
        self._work = self._work_template.copy()
        self._seq = 0
        self._ticks_without_command = 0
        self._command_missed = False
        self._watchdog_active = False
        self._safe_ref_mm = np.zeros(N_VALVES)
        self._supply_sag_now_pa = 0.0
        self._supply_nominal_bar = round(float(self._supply_nominal_pa.mean()) / BAR_TO_PA, 1)
        self.counters = {"commands_missing": 0, "commands_dropped": 0, "commands_invalid": 0,
                         "samples_dropped": 0, "watchdog_trips": 0}
        self._faults = FaultSettings()
        self.set_faults()
        physics.read_lvdt(self._state, self._noise[0], self._work)
        self._noise_i = 1
        return self._sample(), self._info(False, False, False)

    def step(self, command_v) -> tuple[PlantSample, dict]:
        """Advance one tick; see the module docstring for the timing. Never raises on a bad command:
        a command that is not four finite numbers counts as invalid and is treated as missing."""
        w = self._work
        has_command = command_v is not None
        if has_command:
            try:
                w[physics.W_COMMAND_IN_V] = command_v
            except (ValueError, TypeError):
                has_command = False
                self.counters["commands_invalid"] += 1
        faults = self._faults
        dropped = has_command and faults.drop_command_frac > 0.0 and self._fault_rng.random() < faults.drop_command_frac

        # The command for this tick is the one received last step, unless the watchdog seats the valves.
        if self._watchdog_active:
            pos_mm = self._state[:, physics.S_X] * 1e3
            self._safe_ref_mm = np.maximum(self._safe_ref_mm - SAFE_SEAT_SPEED_M_S * 1e3 * self.dt, SAFE_SEAT_TARGET_MM)
            w[physics.W_APPLIED_V] = np.clip(SAFE_SEAT_GAIN_V_PER_MM * (self._safe_ref_mm - pos_mm),
                                             -SAFE_SEAT_LIMIT_V, SAFE_SEAT_LIMIT_V)

        # Supply: first-order approach to nominal minus the injected sag (skipped once settled).
        sag_pa = faults.supply_sag_bar * BAR_TO_PA
        if sag_pa != self._supply_sag_now_pa:
            alpha = self.dt / self.params.engine.supply_sag_time_constant_s
            self._supply_sag_now_pa += alpha * (sag_pa - self._supply_sag_now_pa)
            if abs(sag_pa - self._supply_sag_now_pa) < 1.0:
                self._supply_sag_now_pa = sag_pa
            w[physics.W_SUPPLY_PA] = self._supply_nominal_pa - self._supply_sag_now_pa

        if self._noise_i >= NOISE_BLOCK:
            self._noise = self._noise_rng.standard_normal((NOISE_BLOCK, N_VALVES))
            self._noise_i = 0
        # D/A, actuators over [t(k), t(k+1)), crank, LVDT readings at t(k+1): one compiled call.
        valid = physics.plant_tick(self._state, self._kernel_params, w, self._crank.state, self._crank.sched,
                                   self._noise, self._noise_i, has_command, not dropped, self._watchdog_active,
                                   self.substeps, self.dt)
        self._noise_i += 1
        self._seq += 1

        command_ok = valid and not dropped
        self._command_missed = not command_ok  # the next sample says so (command_late), as a rig's bridge does
        if has_command and not valid:
            self.counters["commands_invalid"] += 1
        if valid and dropped:
            self.counters["commands_dropped"] += 1
        if command_ok:
            self._ticks_without_command = 0
            self._watchdog_active = False
        else:
            self.counters["commands_missing"] += 1
            self._ticks_without_command += 1
            if not self._watchdog_active and self._ticks_without_command * self.dt >= self.watchdog_s - 1e-12:
                self._watchdog_active = True
                self.counters["watchdog_trips"] += 1
                self._safe_ref_mm = self._state[:, physics.S_X] * 1e3

        sample_dropped = faults.drop_sample_frac > 0.0 and self._fault_rng.random() < faults.drop_sample_frac
        if sample_dropped:
            self.counters["samples_dropped"] += 1
        return self._sample(), self._info(command_ok, valid and dropped, sample_dropped)

    # ------------------------------------------------------------------ quiet ticks in a compiled loop (simulate)
    def quiet_ticks(self) -> int:
        """How many ticks from now step() would do nothing in Python but count, given a valid command
        each tick: no watchdog, no drops to draw, the supply settled, noise left in the block. 0: none.
        ffva_service.tools.fast_path runs that many (or fewer) in its compiled loop, on kernel_arrays()."""
        faults = self._faults
        if (self._watchdog_active or faults.drop_command_frac > 0.0 or faults.drop_sample_frac > 0.0
                or faults.supply_sag_bar * BAR_TO_PA != self._supply_sag_now_pa):
            return 0
        return max(0, NOISE_BLOCK - self._noise_i)

    def kernel_arrays(self) -> tuple:
        """What physics.plant_tick takes, in its order, up to the noise row: (state, kernel params, work,
        crank state, crank schedule, noise block), then its row, substeps, dt, and the encoder's degrees
        per count (engine.encoder_reading reads the sample's crank angle with it)."""
        return (self._state, self._kernel_params, self._work, self._crank.state, self._crank.sched, self._noise,
                self._noise_i, self.substeps, self.dt, self._crank.deg_per_count)

    def end_quiet_ticks(self, ticks: int) -> tuple[PlantSample, dict]:
        """Account for `ticks` (>= 1) steps the compiled loop took with a valid command each; the sample now."""
        self._noise_i += ticks
        self._seq += ticks
        self._ticks_without_command = 0
        self._command_missed = False
        return self._sample(), self._info(True, False, False)

    # ------------------------------------------------------------------ internals
    def _sample(self) -> PlantSample:
        flags = self._fault_flags
        if self._watchdog_active:
            flags |= FAULT_COMMAND_TIMEOUT
        elif self._command_missed:  # this tick held the last command: not the law's
            flags |= FAULT_COMMAND_LATE
        supply_bar = round(self._supply_nominal_bar - self._supply_sag_now_pa / BAR_TO_PA, 1)
        count, crank_deg = encoder_reading(self._crank.state[0], self._crank.deg_per_count)
        return PlantSample(self._seq, self._seq * self.dt, crank_deg, count,
                           tuple(self._work[physics.W_LVDT_MM].tolist()), supply_bar, flags)

    def _info(self, command_received: bool, command_dropped: bool, sample_dropped: bool) -> dict:
        # Kept small: it is built every tick. diagnostics() has the rest.
        w = self._work
        return {
            "true_position_mm": w[physics.W_TRUE_MM].copy(),
            "seat_velocity_m_s": w[physics.W_SEAT_VELOCITY].copy(),
            "rpm": float(self._crank.state[1]),
            "command_received": command_received,
            "command_dropped": command_dropped,
            "sample_dropped": sample_dropped,
            "watchdog_active": self._watchdog_active,
        }

    @property
    def engine_cycle(self) -> float:
        """The engine cycle now, as the speed schedule counts them: 1.0 at reset, fractional within a cycle."""
        return 1.0 + float(self._crank.angle_deg) / 720.0

    def diagnostics(self) -> dict:
        """The full internal state now, in engineering units (not built every tick)."""
        s, w = self._state, self._work
        return {
            "true_position_mm": s[:, physics.S_X] * 1e3,
            "valve_lift_mm": np.maximum(s[:, physics.S_X], 0.0) * 1e3,
            "velocity_m_s": s[:, physics.S_V].copy(),
            "spool": s[:, physics.S_SPOOL].copy(),
            "pressure_a_bar": s[:, physics.S_PA] / BAR_TO_PA,
            "pressure_b_bar": s[:, physics.S_PB] / BAR_TO_PA,
            "supply_bar": w[physics.W_SUPPLY_PA] / BAR_TO_PA,
            "applied_servo_v": w[physics.W_APPLIED_V].copy(),
            "pending_servo_v": w[physics.W_PENDING_V].copy(),
            "seat_velocity_m_s": w[physics.W_SEAT_VELOCITY].copy(),
            "rpm": self._crank.rpm,
            "crank_deg_true": self._crank.cycle_deg,
            "crank_angle_total_deg": self._crank.angle_deg,
            "watchdog_active": self._watchdog_active,
            "counters": dict(self.counters),
        }

"""Physical parameters of the emulated valve head, sized to the actuator of Sun and Kuo 2010 (docs/physics.md).

Every parameter is overridable; the four actuators differ by seeded build tolerances.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from ffva_service.rig import VALVE_NAMES

LPM_TO_M3_S = 1e-3 / 60.0
BAR_TO_PA = 1e5


@dataclass(frozen=True)
class ActuatorParams:
    """One electro-hydraulic valve actuator: servo valve, double-acting piston, engine valve."""

    spool_natural_hz: float = 400.0
    spool_damping: float = 0.7
    servo_full_scale_v: float = 10.0
    rated_flow_lpm: float = 18.93  # at rated_drop_bar across the valve (both lands), spool fully open
    rated_drop_bar: float = 68.95
    supply_bar: float = 206.8
    tank_bar: float = 0.5
    bulk_modulus_pa: float = 0.9e9
    dead_volume_cm3: float = 3.0  # per chamber
    piston_area_mm2: float = 77.42
    moving_mass_kg: float = 0.2238
    spring_preload_n: float = 147.6  # valve spring force on the seat (lift 0)
    spring_rate_n_per_mm: float = 25.0  # so 197.6 N at 2 mm
    viscous_damping_n_s_per_m: float = 40.0
    leakage_cm3_s_per_bar: float = 0.1  # across the piston and through the valve at null (about 0.6 lpm at 100 bar)
    stop_low_mm: float = -2.0  # piston travel ends: 34.34 mm in all, the seat at 0
    stop_high_mm: float = 32.34
    stop_stiffness_n_per_mm: float = 1.0e5
    stop_damping_n_s_per_m: float = 2000.0
    gas_force_peak_n: float = 0.0  # cylinder-pressure pulse on the valve head at opening (exhaust)
    gas_force_decay_ms: float = 1.0
    lvdt_noise_mm: float = 0.005  # sigma; about a 0.02 mm band
    lvdt_min_mm: float = -5.0  # A/D span
    lvdt_max_mm: float = 35.0
    adc_bits: int = 16
    dac_bits: int = 14

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ValueError(f"{f.name} must be a finite number, got {value!r}")
        positive = (
            "spool_natural_hz", "spool_damping", "servo_full_scale_v", "rated_flow_lpm", "rated_drop_bar",
            "supply_bar", "bulk_modulus_pa", "dead_volume_cm3", "piston_area_mm2", "moving_mass_kg",
            "stop_stiffness_n_per_mm", "gas_force_decay_ms",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("spring_preload_n", "spring_rate_n_per_mm", "viscous_damping_n_s_per_m",
                     "leakage_cm3_s_per_bar", "stop_damping_n_s_per_m", "gas_force_peak_n", "lvdt_noise_mm"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        if not self.stop_low_mm < 0 < self.stop_high_mm:
            raise ValueError("travel stops must bracket the seat: stop_low_mm < 0 < stop_high_mm")
        if not self.lvdt_min_mm < self.lvdt_max_mm:
            raise ValueError("lvdt_min_mm must be below lvdt_max_mm")
        if not (self.tank_bar < self.supply_bar):
            raise ValueError("tank_bar must be below supply_bar")
        if not (2 <= self.adc_bits <= 24 and 2 <= self.dac_bits <= 24):
            raise ValueError("adc_bits and dac_bits must lie in 2..24")

    @property
    def flow_coefficient(self) -> float:
        """Orifice coefficient Kv [m^3/s per sqrt(Pa) per unit spool]: Q = Kv * spool * sqrt(dp) per land."""
        per_land_drop_pa = 0.5 * self.rated_drop_bar * BAR_TO_PA
        return self.rated_flow_lpm * LPM_TO_M3_S / math.sqrt(per_land_drop_pa)

    def with_changes(self, **changes) -> "ActuatorParams":
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ValueError(f"unknown actuator parameter(s): {', '.join(sorted(unknown))}")
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)


# Parameters that differ between the four builds, and the relative sigma of that spread.
TOLERANCED = (
    "spool_natural_hz", "rated_flow_lpm", "bulk_modulus_pa", "dead_volume_cm3", "moving_mass_kg",
    "spring_preload_n", "spring_rate_n_per_mm", "viscous_damping_n_s_per_m", "leakage_cm3_s_per_bar",
)
EXHAUST_GAS_FORCE_PEAK_N = 120.0


@dataclass(frozen=True)
class EngineParams:
    """Crank, encoder and the geometry the emulator needs."""

    encoder_counts_per_rev: int = 3600
    speed_ripple_frac: float = 0.01  # firing-frequency ripple (once per 720 deg), as a fraction of mean rpm
    speed_ripple_phase_deg: float = 0.0
    gas_window_deg: tuple[float, float] = (420.0, 620.0)  # exhaust openings in this window see the gas pulse
    supply_sag_time_constant_s: float = 0.05

    def __post_init__(self) -> None:
        if self.encoder_counts_per_rev < 1:
            raise ValueError("encoder_counts_per_rev must be at least 1")
        if not 0 <= self.speed_ripple_frac < 0.5:
            raise ValueError("speed_ripple_frac must lie in [0, 0.5)")
        if self.supply_sag_time_constant_s <= 0:
            raise ValueError("supply_sag_time_constant_s must be positive")


def nominal_actuator(valve: str) -> ActuatorParams:
    """The nominal build of one actuator (exhaust valves see the gas pulse)."""
    if valve not in VALVE_NAMES:
        raise ValueError(f"unknown valve {valve!r}; valves are {', '.join(VALVE_NAMES)}")
    gas = EXHAUST_GAS_FORCE_PEAK_N if valve.startswith("exhaust") else 0.0
    return ActuatorParams(gas_force_peak_n=gas)


@dataclass(frozen=True)
class PlantParams:
    """The whole head: four actuators (VALVE_NAMES order) and the engine."""

    actuators: tuple[ActuatorParams, ...] = field(default_factory=lambda: tuple(nominal_actuator(v) for v in VALVE_NAMES))
    engine: EngineParams = field(default_factory=EngineParams)

    def __post_init__(self) -> None:
        if len(self.actuators) != len(VALVE_NAMES):
            raise ValueError(f"need {len(VALVE_NAMES)} actuators, got {len(self.actuators)}")

    @classmethod
    def built(cls, build_seed: int = 1, tolerance_frac: float = 0.03, engine: EngineParams | None = None) -> "PlantParams":
        """Four actuators with seeded build tolerances (relative sigma tolerance_frac, clipped at 2 sigma)."""
        if not 0 <= tolerance_frac < 0.2:
            raise ValueError("tolerance_frac must lie in [0, 0.2)")
        rng = np.random.default_rng(build_seed)
        actuators = []
        for valve in VALVE_NAMES:
            nominal = nominal_actuator(valve)
            spread = np.clip(rng.standard_normal(len(TOLERANCED)), -2.0, 2.0) * tolerance_frac
            changes = {name: getattr(nominal, name) * (1.0 + float(s)) for name, s in zip(TOLERANCED, spread)}
            actuators.append(nominal.with_changes(**changes))
        return cls(actuators=tuple(actuators), engine=engine or EngineParams())

    def with_overrides(self, overrides: dict) -> "PlantParams":
        """Override actuator parameters: {"all" | valve: {name: value}}; "all" first, then per valve.

        A value may be a number (absolute) or a string "x1.1" (scale the current value).
        """
        unknown = set(overrides) - {"all", *VALVE_NAMES}
        if unknown:
            raise ValueError(f"unknown valve(s) in plant overrides: {', '.join(sorted(unknown))}")
        actuators = list(self.actuators)
        for target in ("all", *VALVE_NAMES):
            if target not in overrides:
                continue
            changes_in = overrides[target]
            if not isinstance(changes_in, dict):
                raise ValueError(f"plant overrides for {target} must be a map of parameter to value")
            for i, valve in enumerate(VALVE_NAMES):
                if target not in ("all", valve):
                    continue
                changes = {}
                for name, value in changes_in.items():
                    if isinstance(value, str) and value.startswith("x"):
                        try:
                            factor = float(value[1:])
                        except ValueError:
                            raise ValueError(f"plant override {name}={value!r}: scale must read like 'x1.1'") from None
                        current = getattr(actuators[i], name, None)
                        if current is None:
                            raise ValueError(f"unknown actuator parameter(s): {name}")
                        value = current * factor
                    changes[name] = value
                actuators[i] = actuators[i].with_changes(**changes)
        return replace(self, actuators=tuple(actuators))


# The plant 10 % off the controller's model, slower and faster, as PlantParams.with_overrides takes
# them (and the "plant" key of a scenario file): `ffva design` and the report give robust margins
# for them, the tests run the built-in scenarios on them.
TEN_PERCENT_OFF = {
    "10% slower": {"all": {"moving_mass_kg": "x1.1", "bulk_modulus_pa": "x0.9", "spool_natural_hz": "x0.9",
                           "rated_flow_lpm": "x0.9"}},
    "10% faster": {"all": {"moving_mass_kg": "x0.9", "bulk_modulus_pa": "x1.1", "spool_natural_hz": "x1.1",
                           "rated_flow_lpm": "x1.1"}},
}

"""What the plant hands out each tick: the sample a controller sees, plus fault flag bits."""
from __future__ import annotations

from typing import NamedTuple

# Fault flag bits carried in every sample (PlantSample.fault_flags).
FAULT_COMMAND_TIMEOUT = 1 << 0  # watchdog: no valid command for watchdog_s; valves being seated
FAULT_LVDT_STUCK = 1 << 1  # injected: at least one LVDT reading frozen
FAULT_LVDT_OFFSET = 1 << 2  # injected: at least one LVDT reading offset
FAULT_SUPPLY_SAG = 1 << 3  # injected: supply pressure sag active
FAULT_DROP_SAMPLES = 1 << 4  # injected: a fraction of samples is being dropped
FAULT_DROP_COMMANDS = 1 << 5  # injected: a fraction of commands is being dropped

FAULT_NAMES = {
    FAULT_COMMAND_TIMEOUT: "command_timeout",
    FAULT_LVDT_STUCK: "lvdt_stuck",
    FAULT_LVDT_OFFSET: "lvdt_offset",
    FAULT_SUPPLY_SAG: "supply_sag",
    FAULT_DROP_SAMPLES: "drop_samples",
    FAULT_DROP_COMMANDS: "drop_commands",
}


def fault_names(flags: int) -> list[str]:
    """The names of the fault bits set in `flags`, in bit order."""
    return [name for bit, name in FAULT_NAMES.items() if flags & bit]


class PlantSample(NamedTuple):
    """One tick's measurements, as a controller (or the wire) sees them (immutable, cheap to build).

    seq: tick number, 0 at reset. time_s: plant time t(seq) = seq / fs_hz.
    crank_deg: encoder-quantised crank angle in the 720 deg cycle, [0, 720).
    encoder_count: cumulative encoder count since reset (finite resolution).
    lvdt_mm: the four piston positions as read (noise, 16-bit A/D), in VALVE_NAMES order.
    supply_bar: measured supply pressure. fault_flags: FAULT_* bits.
    """

    seq: int
    time_s: float
    crank_deg: float
    encoder_count: int
    lvdt_mm: tuple[float, float, float, float]
    supply_bar: float
    fault_flags: int

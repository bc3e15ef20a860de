"""The rig's vocabulary, shared by the plant, the controller core, the shells and the API.

It imports nothing beyond the standard library, so that every layer may use it: the four valve names
(in the order every four-element array follows), the engine cycle, the sample a controller sees each
tick with its fault bits, the command horizon a real-time plant plays, and the atomic file writer every
saved file goes through.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

VALVE_NAMES = ("intake_front", "intake_rear", "exhaust_front", "exhaust_rear")
N_VALVES = len(VALVE_NAMES)
CYCLE_DEG = 720.0  # one four-stroke cycle: crank 0 is TDC at the start of the intake stroke, 360 the firing TDC

# Fault flag bits carried in every sample (PlantSample.fault_flags).
FAULT_COMMAND_TIMEOUT = 1 << 0  # watchdog: no valid command for watchdog_s; valves being seated
FAULT_LVDT_STUCK = 1 << 1  # injected: at least one LVDT reading frozen
FAULT_LVDT_OFFSET = 1 << 2  # injected: at least one LVDT reading offset
FAULT_SUPPLY_SAG = 1 << 3  # injected: supply pressure sag active
FAULT_DROP_SAMPLES = 1 << 4  # injected: a fraction of samples is being dropped
FAULT_DROP_COMMANDS = 1 << 5  # injected: a fraction of commands is being dropped
# real time: the command applied over the last tick was not its own in time but a prediction older than
# the plant's late_after_ticks, or none at all (held): the tick does not show the law as designed
FAULT_COMMAND_LATE = 1 << 6

FAULT_NAMES = {
    FAULT_COMMAND_TIMEOUT: "command_timeout",
    FAULT_LVDT_STUCK: "lvdt_stuck",
    FAULT_LVDT_OFFSET: "lvdt_offset",
    FAULT_SUPPLY_SAG: "supply_sag",
    FAULT_DROP_SAMPLES: "drop_samples",
    FAULT_DROP_COMMANDS: "drop_commands",
    FAULT_COMMAND_LATE: "command_late",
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


class Horizon(NamedTuple):
    """The commands predicted for the ticks after a command's own (ticks seq+1 ... seq+n), which a real-time
    plant plays while the commands for those ticks are late.

    setpoints: n rows of four (row j-1 for tick seq+j), per valve either the inner position loop's
    reference in mm, where gain_v_per_mm is positive: the plant applies gain * (setpoint - lvdt), clipped
    to +-limit_v, lvdt being the valve's reading in the sample of the tick played (the reading the
    controller would have answered), so that the loop stays closed through a stall; or, where the gain is
    0, the servo command in volts, played as it is.
    """

    setpoints: object  # an n x 4 array (float32 on the wire)
    gain_v_per_mm: tuple[float, float, float, float]
    limit_v: float


def write_atomic(path: str | Path, text: str) -> None:
    """Replace the file at path by text so that a kill or a crash at any moment leaves either the previous
    file or the new one, whole: the text goes to <name>.tmp in the same directory, is flushed and
    fsynced, renamed over path (os.replace, atomic), and the directory is fsynced so that the rename
    itself is on disk. A writer killed mid-write leaves at most that one <name>.tmp behind; the next
    write to the same path truncates and reuses it. One writer per path at a time (the controller
    saves from one thread): two processes writing the same path at once would share the temporary file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    try:
        fd = os.open(path.parent, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:  # a platform without directory handles: the rename is as durable as it gets
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on a directory (EINVAL); the file itself is synced
        pass
    finally:
        os.close(fd)

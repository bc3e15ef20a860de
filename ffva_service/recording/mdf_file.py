"""A take written as an ASAM MDF 4 file (asammdf), atomically.

The file holds two channel groups:
- "ticks": one sample per control tick, master time_s (plant time, s): crank_deg, rpm (the controller's
  speed estimate), seq (the sample number), faults (the controller's fault word) and plant_faults (the
  rig's fault bits), and per valve <valve>.desired_mm, .measured_mm (the LVDT), .error_mm (desired -
  measured), .command_v (the servo command) and .mode (0 seat, 1 opening, 2 lift, 3 closing, with its
  value-to-text conversion);
- "cycles": one sample per engine cycle that ended in the take, at the time of its last tick: cycle,
  rpm_mean, strategy (its name) and per valve the cycle figures (<valve>.max_abs_error_mm, ... ; NaN
  where the controller gave none) and <valve>.valid.

Events (MDF event blocks, point markers synchronised on time): the triggers, transients starting,
strategy changes, faults set, gaps in the ticks and a cut. The header comment carries, as JSON in its
<TX>, the recording's spec, the take, the rig's configuration and the strategy in force.

The file is written next to its final name as a hidden ".<stem>.part.mf4" and renamed onto it once
complete and synced, so no reader ever sees a half file under the final name.
"""
from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
from asammdf import MDF, Signal
from asammdf.blocks import v4_constants as v4c
from asammdf.blocks.v4_blocks import EventBlock

from ffva_service.controller import CYCLE_FIGURES
from ffva_service.recording.recorder import Take
from ffva_service.rig import VALVE_NAMES

MDF_VERSION = "4.10"
MODE_TEXT = {0: "seat", 1: "opening", 2: "lift", 3: "closing"}
_MODE_CONVERSION = {**{f"val_{k}": k for k in MODE_TEXT}, **{f"text_{k}": v for k, v in MODE_TEXT.items()}}
TICK_CHANNELS = {  # name -> (unit, comment); per valve with "<valve>." before the name
    "crank_deg": ("deg", "crank angle in the 720 deg cycle, encoder-quantised"),
    "rpm": ("rpm", "engine speed: the controller's estimate at the tick"),
    "seq": ("", "the tick's sample number (0 at the plant's reset)"),
    "faults": ("", "the controller's fault word at the tick (bits: see the event comments for names)"),
    "plant_faults": ("", "the rig's fault bits in the tick's sample"),
}
VALVE_TICK_CHANNELS = {
    "desired_mm": ("mm", "desired valve lift (the reference)"),
    "measured_mm": ("mm", "measured valve lift (the LVDT reading)"),
    "error_mm": ("mm", "tracking error: desired - measured"),
    "command_v": ("V", "servo-valve command"),
    "mode": ("", "control mode: seat, opening (repetitive), lift (PID), closing (repetitive)"),
}
_FIGURE_UNITS = {"_mm": "mm", "_deg": "deg", "_m_s": "m/s"}


def _unit(figure: str) -> str:
    return next((u for suffix, u in _FIGURE_UNITS.items() if figure.endswith(suffix)), "")


def tick_signals(take: Take) -> list[Signal]:
    t = take.columns["time_s"]
    out = []
    for name, (unit, comment) in TICK_CHANNELS.items():
        out.append(Signal(take.columns[name], t, name=name, unit=unit, comment=comment))
    for valve in VALVE_NAMES:
        for name, (unit, comment) in VALVE_TICK_CHANNELS.items():
            key = f"{valve}.{name}"
            conversion = _MODE_CONVERSION if name == "mode" else None
            out.append(Signal(take.columns[key], t, name=key, unit=unit, comment=f"{valve}: {comment}",
                              conversion=conversion))
    return out


def cycle_signals(take: Take) -> list[Signal]:
    summaries = take.summaries
    t = np.array([s["time_s"] for s in summaries], dtype=np.float64)
    out = [Signal(np.array([s["cycle"] for s in summaries], dtype=np.int64), t, name="cycle",
                  comment="engine cycle number"),
           Signal(np.array([np.nan if s.get("rpm_mean") is None else s["rpm_mean"] for s in summaries],
                           dtype=np.float64), t, name="rpm_mean", unit="rpm", comment="mean speed over the cycle"),
           Signal(np.array([(s.get("strategy") or "").encode()[:64] for s in summaries], dtype="S64"), t,
                  name="strategy", comment="the cycle's strategy (its name)", encoding="utf-8")]
    for valve in VALVE_NAMES:
        figures = [s.get("valves", {}).get(valve, {}) for s in summaries]
        for figure in CYCLE_FIGURES:
            values = np.array([np.nan if f.get(figure) is None else f[figure] for f in figures], dtype=np.float64)
            out.append(Signal(values, t, name=f"{valve}.{figure}", unit=_unit(figure),
                              comment=f"{valve}: cycle figure {figure} (NaN: none)"))
        out.append(Signal(np.array([bool(f.get("valid")) for f in figures], dtype=np.uint8), t,
                          name=f"{valve}.valid", comment=f"{valve}: the cycle's figures are valid (it tracked)"))
    return out


def _event(time_s: float, name: str, comment: str) -> EventBlock:
    ev = EventBlock(event_type=v4c.EVENT_TYPE_MARKER, sync_type=v4c.EVENT_SYNC_TYPE_S,
                    range_type=v4c.EVENT_RANGE_TYPE_POINT, cause=v4c.EVENT_CAUSE_TOOL,
                    sync_base=int(round(time_s * 1e9)), sync_factor=1e-9)
    ev.name = name
    ev.comment = comment
    return ev


def header_comment(text: str, details: dict) -> str:
    body = text + "\n" + json.dumps(details, sort_keys=True, default=str)
    return f"<HDcomment><TX>{escape(body)}</TX></HDcomment>"


def write_take(path: Path, take: Take, *, details: dict, start_time: datetime | None = None) -> int:
    """Write `take` to `path` (.mf4) atomically; details go into the header comment. Returns the size in
    bytes. Raises OSError (the partial file removed) if it cannot be written."""
    path = Path(path)
    part = path.with_name(f".{path.stem}.part.mf4")  # asammdf saves under a name ending .mf4
    mdf = MDF(version=MDF_VERSION)
    try:
        mdf.header.start_time = start_time or datetime.now(timezone.utc)
        mdf.header.author = "ffva recorder"
        mdf.header.project = "FFVA"
        mdf.header.subject = str(details.get("rig", ""))
        first, last = take.columns["time_s"][[0, -1]] if take.ticks else (0.0, 0.0)
        mdf.header.comment = header_comment(
            f"FFVA take {take.index}: {take.ticks} ticks, plant time {first:.4f}..{last:.4f} s", details)
        mdf.append(tick_signals(take), comment="one sample per control tick", acq_name="ticks")
        if take.summaries:
            mdf.append(cycle_signals(take), comment="one sample per engine cycle (its summary)", acq_name="cycles")
        for e in take.events:
            mdf.events.append(_event(e.time_s, e.name, e.comment))
        part = Path(mdf.save(part, overwrite=True))
        with open(part, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(part, path)
    except BaseException:
        part.unlink(missing_ok=True)
        raise
    finally:
        mdf.close()
    return path.stat().st_size

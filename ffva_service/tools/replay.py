"""A real-time run replayed in-process from its record of the commands played.

A real-time emulator (`ffva emulator --mode realtime --record-played FILE`) writes, per tick, the seq of
the command message whose entry that tick applied: the tick itself (its own command came in time), an
earlier seq s (entry k - s of message s's horizon was played), -1 (nothing covered the tick: the last
command held) or -2 (no sample was published: fault injection, which the replay does not cover, as
the live controller saw a gap in the samples there). run_played steps the plant and the controller of a
scenario through the same record: at each tick the controller steps on the sample as the live one did,
predicts where a later tick plays its prediction, and the plant applies what the record says, rounded
as the wire rounds it (a horizon travels as float32), its samples marked late as the emulator marks
them. With the same seed, models and strategy as the live processes, its cycle figures equal the live
controller's bit for bit.
"""
from __future__ import annotations

import numpy as np

from ffva_service import wire
from ffva_service.timing_stats import timing_stats
from ffva_service.tools.simulate import Scenario, build
from plant_emulator.command_plan import horizon_servo_v, late_after_ticks, mark_late


def load_played(path) -> np.ndarray:
    """The record an emulator wrote (int32, one entry a tick); ValueError if it is not one."""
    try:
        played = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a record of commands played ({exc})") from None
    if played.ndim != 1 or played.dtype != np.int32:
        raise ValueError(f"{path}: a record of commands played is one int32 a tick, got {played.dtype} {played.shape}")
    return played


def predictions_needed(played: np.ndarray) -> dict[int, int]:
    """seq -> how many ticks of that message's horizon the record plays (its latest entry)."""
    ticks = np.arange(played.size)
    from_horizon = (played >= 0) & (played < ticks)
    need: dict[int, int] = {}
    for source, tick in zip(played[from_horizon].tolist(), ticks[from_horizon].tolist()):
        need[source] = max(need.get(source, 0), tick - source)
    return need


def _as_sent(horizon):
    """A prediction as the wire carries it: its setpoints rounded to float32 (a copy: predict() reuses its buffer)."""
    return horizon._replace(setpoints=horizon.setpoints.astype(wire.HORIZON_DTYPE))


def run_played(scenario: Scenario, played: np.ndarray, *, seed: int | None = None) -> dict:
    """Replay `played` (one entry a tick, as load_played gives) on the scenario's plant and controller.
    Returns {"cycles": [the controller's cycle summaries], "ticks", "counts": {on_time, from_horizon,
    uncovered}}. ValueError if the record plays an entry no message could carry."""
    controller, plant = build(scenario, seed=seed)
    sample, _ = plant.reset()
    dt = 1.0 / scenario.fs_hz
    late_after = late_after_ticks(scenario.fs_hz)
    need = predictions_needed(played)
    too_far = [s for s, n in need.items() if n > wire.MAX_HORIZON_TICKS]
    if too_far:
        raise ValueError(f"the record plays entry {need[too_far[0]]} of message {too_far[0]}: beyond any horizon")
    if (played == -2).any():
        raise ValueError(f"tick {int(np.argmax(played == -2))} published no sample: a run with dropped samples"
                         " does not replay")
    bad = np.nonzero((played < -1) | (played > np.arange(played.size)))[0]
    if bad.size:
        raise ValueError(f"tick {int(bad[0])} plays message {int(played[bad[0]])}: not one sent by then")
    predicted: dict[int, np.ndarray] = {}
    cycles = []
    counts = {"on_time": 0, "from_horizon": 0, "uncovered": 0}
    for k, source in enumerate(played.tolist()):
        command, status = controller.step(sample, dt)
        if k in need:
            predicted[k] = _as_sent(controller.predict(need[k]))
        if source == k:
            applied = command
            counts["on_time"] += 1
        elif source >= 0:
            horizon = predicted[source]
            applied = horizon_servo_v(horizon.setpoints[k - source - 1], horizon.gain_v_per_mm, horizon.limit_v,
                                      sample.lvdt_mm)
            if k - source == need[source]:
                del predicted[source]
            counts["from_horizon"] += 1
        else:
            applied = None
            counts["uncovered"] += 1
        if status.cycle_summary is not None:
            cycles.append(status.cycle_summary)
        sample, _ = plant.step(applied)
        sample = mark_late(sample, k - source if source >= 0 else -1, late_after)
    return {"cycles": cycles, "ticks": int(played.size), "counts": counts}


DRIFT_AGES = (1, 2, 5, 10, 20, 50, 100, 200, 300)


def prediction_drift(scenario: Scenario, *, ages=DRIFT_AGES, from_cycle: int = 6, every: int = 10,
                     seed: int | None = None) -> dict:
    """How far a prediction played j ticks ahead drifts from the command that came for that tick: the
    scenario run in-process, every `every`-th tick from cycle `from_cycle` on predicting max(ages)
    ticks ahead; per age j, {median, p99, max} over those ticks and the valves of |the command entry j
    plays (horizon_servo_v, on the readings of that tick's sample, the setpoints as the wire carries
    them, float32) - the command step() gave for that tick| (V)."""
    controller, plant = build(scenario, seed=seed)
    sample, _ = plant.reset()
    dt = 1.0 / scenario.fs_hz
    reach = max(ages)
    commands: list[np.ndarray] = []
    readings: list[tuple] = []
    predicted: dict = {}
    cycles = 0
    k = 0
    while cycles < scenario.cycles:
        command, status = controller.step(sample, dt)
        commands.append(command.copy())
        readings.append(sample.lvdt_mm)
        if status.cycle_summary is not None:
            cycles += 1
        if status.cycle >= from_cycle and k % every == 0:
            predicted[k] = _as_sent(controller.predict(reach))
        sample, _ = plant.step(command)
        k += 1
    out = {}
    for j in ages:
        drift = [np.abs(horizon_servo_v(h.setpoints[j - 1], h.gain_v_per_mm, h.limit_v, readings[k + j]) - commands[k + j])
                 for k, h in predicted.items() if k + j < len(commands)]
        out[j] = timing_stats(np.concatenate(drift), digits=4)
    return out

"""Offline simulation: the emulator and the controller stepped in one process (`ffva simulate`).

A scenario gives the cycles to run, the seed, the engine speed as [[cycle, rpm], ...] breakpoints
(linear in between), the starting strategy, and changes taking effect at the start of given cycles
(cycles count from 1). Optional plant overrides change the emulated plant only: the controller keeps
the design models of the nominal rig, as it would on a real one. The built-in scenarios reproduce
the paper's transients (ffva_service.tools.scenarios); a scenario file is JSON of the same shape
(README, "Scenario files"). Its checks (ffva_service.tools.checks) are judged on the run's cycles.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable

import numpy as np

from ffva_service.controller import ControllerConfig, HeadController
from ffva_service.first_offers import FirstOffers
from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import PRESETS, Strategy, StrategyError, check
from ffva_service.tools.checks import Check, ScenarioError, checks_from_spec, evaluate_checks
from ffva_service.tools.fast_path import FastPath, record_true_error
from ffva_service.tools.scenarios import builtin_scenarios
from ffva_service.tools.twin import RigTwin
from plant_emulator.engine import SpeedSchedule
from plant_emulator.linear_model import design_models
from plant_emulator.params import PlantParams
from plant_emulator.plant import FaultSettings, ValveHeadPlant

SCENARIO_KEYS = {"name", "description", "cycles", "seed", "rpm", "strategy", "changes", "plant", "fs_hz", "faults", "checks"}
CHANGE_KEYS = {"cycle", "strategy", "valves", "set", "event"}
FAULT_KEYS = {f.name for f in fields(FaultSettings)}
SET_KEYS = {"open_deg", "close_deg", "lift_mm", "ramp_ms"}
DEFAULT_SEED = 1
MAX_CYCLES = 2000


@dataclass(frozen=True)
class Change:
    cycle: int
    strategy: Strategy  # the whole strategy in force from `cycle` on
    description: str


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    cycles: int
    seed: int
    rpm: tuple[tuple[float, float], ...]
    strategy: Strategy
    changes: tuple[Change, ...] = ()
    plant: dict = field(default_factory=dict)
    fs_hz: float = 10_000.0
    faults: tuple[tuple[int, FaultSettings], ...] = ()  # (cycle, the plant's injected faults from its start on)
    checks: tuple[Check, ...] = ()

    def check(self, name: str) -> Check:
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(f"no check {name!r}; checks are {', '.join(c.name for c in self.checks)}")


# ---------------------------------------------------------------------------------------- loading
def _strategy_from(spec, where: str) -> Strategy:
    if isinstance(spec, str):
        if spec not in PRESETS:
            raise ScenarioError(f"{where}: unknown preset {spec!r}; presets are {', '.join(PRESETS)}")
        return PRESETS[spec]
    try:
        return Strategy.from_dict(spec)
    except StrategyError as e:
        raise ScenarioError(f"{where}: {e}") from None


def _int(value, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ScenarioError(f"{name} must be an integer in {lo}..{hi}, got {value!r}")
    return value


def scenario_from_dict(data: dict, name: str, limits=None, *, judge_strategies: bool = True) -> Scenario:
    """Parse and validate a scenario; every strategy it would run is checked against the rig's limits
    (judge_strategies False: left to whoever runs it, as `ffva run` leaves them to the stack's API)."""
    if not isinstance(data, dict):
        raise ScenarioError("scenario must be a JSON object")
    unknown = set(data) - SCENARIO_KEYS
    if unknown:
        raise ScenarioError(f"scenario: unknown key(s) {', '.join(sorted(unknown))}")
    cycles = _int(data.get("cycles", 12), "cycles", 1, MAX_CYCLES)
    seed = _int(data.get("seed", DEFAULT_SEED), "seed", 0, 2**32 - 1)
    rpm = data.get("rpm", [[1, 1000]])
    try:
        schedule = SpeedSchedule.from_dict({"breakpoints": rpm})
    except ValueError as e:
        raise ScenarioError(f"rpm: {e}") from None
    limits = limits or ControllerConfig().limits
    for c, r in schedule.breakpoints:
        if not limits.rpm_min <= r <= limits.rpm_max:
            raise ScenarioError(f"rpm: {r:g} rpm at cycle {c:g} is outside the rig's {limits.rpm_min:g}..{limits.rpm_max:g} rpm")
    if "strategy" not in data:
        raise ScenarioError("scenario: 'strategy' is required (a preset name or per-valve events)")
    strategy = _strategy_from(data["strategy"], "strategy")
    check_strategy = _check if judge_strategies else (lambda strategy, where: None)
    check_strategy(strategy, "strategy")
    changes_in = data.get("changes", [])
    if not isinstance(changes_in, list):
        raise ScenarioError("changes must be a list")
    current = strategy
    changes = []
    last_cycle = 1
    for n, ch in enumerate(changes_in):
        where = f"changes[{n}]"
        if not isinstance(ch, dict):
            raise ScenarioError(f"{where} must be an object")
        unknown = set(ch) - CHANGE_KEYS
        if unknown:
            raise ScenarioError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        cycle = _int(ch.get("cycle"), f"{where}.cycle", 2, cycles)
        if cycle <= last_cycle and changes:
            raise ScenarioError(f"{where}.cycle: changes must come in increasing cycles")
        last_cycle = cycle
        if "strategy" in ch:
            if "set" in ch or "valves" in ch:
                raise ScenarioError(f"{where}: give either 'strategy' or 'valves' with 'set'")
            current = _strategy_from(ch["strategy"], f"{where}.strategy")
            text = f"strategy {current.name or 'custom'}"
        else:
            valves, changes_set = ch.get("valves"), ch.get("set")
            if not isinstance(valves, list) or not valves or not isinstance(changes_set, dict) or not changes_set:
                raise ScenarioError(f"{where}: needs 'valves' (a list) and 'set' (an object)")
            bad = set(changes_set) - SET_KEYS
            if bad:
                raise ScenarioError(f"{where}.set: unknown field(s) {', '.join(sorted(bad))}")
            event = ch.get("event")
            try:
                current = current.with_event_changes(valves, set=changes_set, event=event)
            except StrategyError as e:
                raise ScenarioError(f"{where}: {e}") from None
            text = ", ".join(f"{k}={v:g}" for k, v in changes_set.items()) + f" on {', '.join(valves)}"
        check_strategy(current, where)
        changes.append(Change(cycle, current, text))
    plant = data.get("plant", {})
    if not isinstance(plant, dict):
        raise ScenarioError("plant must be an object of overrides per valve or 'all'")
    try:
        PlantParams.built().with_overrides(plant)
    except (ValueError, TypeError) as e:
        raise ScenarioError(f"plant: {e}") from None
    faults = _faults_from(data.get("faults", []), cycles)
    checks = checks_from_spec(data.get("checks", []), [c.cycle for c in changes], cycles)
    fs = data.get("fs_hz", 10_000.0)
    if isinstance(fs, bool) or not isinstance(fs, (int, float)) or not 1000 <= fs <= 100_000:
        raise ScenarioError(f"fs_hz must be a number in 1000..100000, got {fs!r}")
    return Scenario(name=str(data.get("name", name)), description=str(data.get("description", "")), cycles=cycles,
                    seed=seed, rpm=schedule.breakpoints, strategy=strategy, changes=tuple(changes), plant=plant,
                    fs_hz=float(fs), faults=faults, checks=checks)


def describe_faults(faults: FaultSettings) -> str:
    """The injected faults that are on, as one line ("none" for none)."""
    on = [f"{k}={json.dumps(v)}" for k, v in asdict(faults).items() if v != getattr(FaultSettings(), k)]
    return ", ".join(on) or "none"


def _faults_from(spec, cycles: int) -> tuple[tuple[int, FaultSettings], ...]:
    """[{"cycle": c, "set": {fault: value}}, ...] in increasing cycles: the plant's faults from each."""
    if not isinstance(spec, list):
        raise ScenarioError("faults must be a list")
    current, out = FaultSettings(), []
    for n, item in enumerate(spec):
        where = f"faults[{n}]"
        if not isinstance(item, dict) or set(item) != {"cycle", "set"} or not isinstance(item["set"], dict):
            raise ScenarioError(f"{where} must be an object with 'cycle' and 'set' (an object) only")
        cycle = _int(item["cycle"], f"{where}.cycle", 1, cycles)
        if out and cycle <= out[-1][0]:
            raise ScenarioError(f"{where}.cycle: faults must come in increasing cycles")
        bad = set(item["set"]) - FAULT_KEYS
        if bad:
            raise ScenarioError(f"{where}.set: unknown fault(s) {', '.join(sorted(bad))}; faults are {', '.join(sorted(FAULT_KEYS))}")
        try:
            current = FaultSettings(**{**asdict(current), **item["set"]})
        except (ValueError, TypeError) as e:
            raise ScenarioError(f"{where}.set: {e}") from None
        out.append((cycle, current))
    return tuple(out)


def _check(strategy: Strategy, where: str) -> None:
    try:
        check(strategy, ControllerConfig().limits)
    except StrategyError as e:
        raise ScenarioError(f"{where}: {e}") from None


def load_scenario(name_or_path: str, *, judge_strategies: bool = True) -> Scenario:
    """A built-in scenario by name, or a JSON scenario file (judge_strategies: as scenario_from_dict)."""
    builtins = builtin_scenarios()
    if name_or_path in builtins:
        return scenario_from_dict(builtins[name_or_path], name_or_path, judge_strategies=judge_strategies)
    path = Path(name_or_path)
    if not path.exists():
        raise ScenarioError(f"no built-in scenario or file {name_or_path!r}; built-ins are {', '.join(builtins)}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ScenarioError(f"{path}: not JSON ({e.msg} at line {e.lineno})") from None
    return scenario_from_dict(data, path.stem, judge_strategies=judge_strategies)


# ---------------------------------------------------------------------------------------- running
def build(scenario: Scenario, *, seed: int | None = None, config: ControllerConfig | None = None,
          models: dict | None = None) -> tuple[HeadController, ValveHeadPlant]:
    """The controller (its changes scheduled) and the plant of a scenario, as run() steps them."""
    rig = PlantParams.built()
    models = models if models is not None else design_models(rig, fs_hz=scenario.fs_hz)
    controller = HeadController(models, scenario.strategy, config or ControllerConfig.at_rate(scenario.fs_hz))
    for change in scenario.changes:
        controller.schedule_strategy(change.strategy, at_cycle=change.cycle)
    plant = ValveHeadPlant(rig.with_overrides(scenario.plant), fs_hz=scenario.fs_hz,
                           speed=SpeedSchedule(scenario.rpm), seed=scenario.seed if seed is None else seed)
    return controller, plant


def run(scenario: Scenario, *, seed: int | None = None, config: ControllerConfig | None = None,
        progress: Callable[[dict], None] | None = None, models: dict | None = None, fused: bool = True,
        twin: bool | RigTwin = False) -> dict:
    """Step plant and controller through the scenario; returns the `ffva simulate --json` object, the
    scenario's checks judged on its cycles ("checks", and "passed" when all passed).
    models: the controller's design models (default: the built-in emulator's linearisation).
    fused: run the ticks that need no Python in ffva_service.tools.fast_path's compiled loop (the same
    figures, bit for bit, several times faster); False steps every tick through the step() methods.
    twin: at the start of the cycle before each change, offer the controller the first memories of the
    shapes it brings that the valves have not learned, and its events' dwell levels (the policy of
    ffva_service.first_offers, the twin of ffva_service.tools.twin, as `ffva controller --twin` does);
    False (the default) leaves them to the nearest lift's memory, the warm start and the integrators; a
    RigTwin: that twin, its learned runs shared with other runs (it must have this run's models)."""
    seed = scenario.seed if seed is None else seed
    controller, plant = build(scenario, seed=seed, config=config, models=models)
    sample, info = plant.reset()
    dt = 1.0 / scenario.fs_hz
    true_err = {}  # cycle -> max |desired - true position| per valve over that cycle
    acc_cycle, acc = None, np.zeros(len(VALVE_NAMES))
    cycles = []
    fault_plan = dict(scenario.faults)
    fast = FastPath(controller, plant, dt) if fused else None
    if isinstance(twin, RigTwin):
        offers = FirstOffers(twin)
    else:
        offers = FirstOffers(RigTwin(PlantParams.built(), controller.models, controller.config)) if twin else None
    wall0 = time.perf_counter()
    ticks = fast_ticks = 0
    while len(cycles) < scenario.cycles:
        if fast is not None and acc_cycle is not None:
            quiet, sample, info, command, status = fast.answer(sample, info, acc)
            ticks += quiet
            fast_ticks += quiet
        else:
            command, status = controller.step(sample, dt)
        if status.cycle != acc_cycle:
            if acc_cycle is not None:
                true_err[acc_cycle] = acc.copy()
            acc_cycle = status.cycle
            acc[:] = 0.0
            if status.cycle in fault_plan:  # from the plant's next step, the first of the cycle
                plant.set_faults(**asdict(fault_plan[status.cycle]))
            if offers is not None:
                offers.at_cycle_start(controller, status.cycle)
        record_true_error(acc, status.desired_mm, info["true_position_mm"])
        if status.cycle_summary is not None:
            row = _cycle_row(status.cycle_summary, true_err.pop(status.cycle_summary["cycle"], None))
            cycles.append(row)
            if progress is not None:
                progress(row)
        sample, info = plant.step(command)
        ticks += 1
    wall_s = time.perf_counter() - wall0
    sim_s = ticks * dt
    changes = [{"cycle": c.cycle, "change": c.description, "strategy": c.strategy.to_dict()} for c in scenario.changes]
    checks = evaluate_checks(scenario.checks, cycles, changes)
    return {
        "scenario": scenario.name,
        "description": scenario.description,
        "fs_hz": scenario.fs_hz,
        "seed": seed,
        "changes": changes,  # each with the cycle it took effect in
        "cycles": cycles,
        "checks": checks,
        "passed": all(c["passed"] for c in checks),
        "faults": [{"cycle": c, "set": asdict(f)} for c, f in scenario.faults],
        "first_memories": [] if offers is None else offers.records,
        "counters": dict(controller.counters),
        "plant_counters": dict(plant.counters),
        "ticks": ticks,
        "fused_ticks": fast_ticks,
        "wall_s": wall_s,
        "realtime_factor": sim_s / wall_s if wall_s > 0 else math.inf,
    }


def _cycle_row(summary: dict, true_max) -> dict:
    """The controller's summary with each valve's error against the true position added (None, as every
    figure, for a valve whose figures are not valid)."""
    valves = {}
    for i, name in enumerate(VALVE_NAMES):
        v = dict(summary["valves"][name])
        v["max_abs_error_true_mm"] = float(true_max[i]) if true_max is not None and v["valid"] else None
        valves[name] = {k: v[k] for k in ("max_abs_error_mm", "max_abs_error_true_mm", "rms_error_mm", "peak_lift_mm",
                                          "open_error_deg", "close_error_deg", "seat_velocity_m_s", "valid")}
    return {"cycle": summary["cycle"], "rpm_mean": summary["rpm_mean"], "strategy": summary["strategy"],
            "faults": summary["faults"], "valves": valves}


def format_row(row: dict) -> str:
    """One readable line per cycle for the plain output."""
    parts = [f"{row['cycle']:>4} {row['rpm_mean']:7.1f}"]
    for name in VALVE_NAMES:
        v = row["valves"][name]
        ce = v["close_error_deg"]
        if not v["valid"]:
            parts.append(f"{'not valid':>27}")
            continue
        true = v["max_abs_error_true_mm"]
        parts.append(f"{v['max_abs_error_mm']:7.3f} {'   -  ' if true is None else f'{true:6.3f}'} {v['peak_lift_mm']:5.2f} "
                     f"{'   -  ' if ce is None else f'{ce:+6.2f}'}")
    if row["faults"]:
        parts.append(" ".join(row["faults"]))
    return " |".join(parts)


def header() -> str:
    cols = " |".join(f"{n[:2]}{n.split('_')[1][0]}: err  true   peak  close" for n in VALVE_NAMES)
    return f"cycle     rpm |{cols}\n" + " " * 13 + "(mm, deg)"

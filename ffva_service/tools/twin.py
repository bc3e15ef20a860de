"""First memories for ramp shapes a valve has not run yet: learned on a twin of the rig, then
calibrated to what the valve itself has learned (docs/control-method.md, first-cycle tracking).

The twin is the emulator's physics with the parameters the design models were linearised from,
noise free: a HeadController with the same models and configuration learns a strategy on it for
TWIN_CYCLES cycles (in the compiled loop of ffva_service.tools.fast_path), and what its memories
hold is what a valve of that build learns, nonlinearities included (the flow and load at a new
ramp's speed, the spring's preload at the seat, the exhaust gas force), which no linear design model
carries.

The rig is not its twin: a build, wear, a mass or flow rating 10 % off. The valve's own memories
measure that: the twin also learns the strategy in force (whose shapes the valve has learned), once
with its parameters as they are and once with each of CALIBRATION_PARAMS CALIBRATION_STEP up. Per
valve, the weights c that best explain the valve's memories minus the twin's as a sum of these
parameter sensitivities are the twin's calibration: least squares on what the differences do to the
lift through the design model (correction content the loop filters out would only fit noise),
ridge-damped, each weight within +-MAX_WEIGHT steps. The memory offered for a new shape is the twin's
plus the same weights of that shape's sensitivities. The lift-dwell level of each event (its
integrator) is the twin's too, offset per valve by the mean difference between the valve's own
integrators and the twin's over the strategy in force. Pure and deterministic: the same strategy,
memories and speed give the same memories, bit for bit. Runs off the tick path (about 0.3 s of
compute a twin run, ten runs for a change that brings new shapes).
"""
from __future__ import annotations

import concurrent.futures
import json
import logging
import multiprocessing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import signal

from ffva_service import process_tuning
from ffva_service.controller import ControllerConfig, HeadController
from ffva_service.memory import MemoryKey
from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import PRESETS, Strategy
from ffva_service.tools.fast_path import FastPath
from plant_emulator.engine import SpeedSchedule
from plant_emulator.params import PlantParams
from plant_emulator.plant import ValveHeadPlant

TWIN_CYCLES = 12  # cold start and learning on the twin: its memories have settled by then
CALIBRATION_PARAMS = ("moving_mass_kg", "bulk_modulus_pa", "spool_natural_hz", "rated_flow_lpm")
CALIBRATION_STEP = 1.05  # each parameter's sensitivity: the twin with it 5 % up
MAX_WEIGHT = 4.0  # a calibration weight in steps: +-4 x 5 %, about +-20 % on a parameter
RIDGE = 1e-3  # of the mean diagonal of the normal equations: keeps weights no memory asks for small
RESPONSE_TAIL_TICKS = 20  # a correction's effect rings on after its segment
RPM_STEP = 50.0  # the twin runs at the speed given, to this step (memories hold across speeds)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Calibration:
    """One valve's calibration: the weight of each parameter's sensitivity (in CALIBRATION_STEPs) and
    the memories it was fitted on, with the worst misfit left (mm of lift on the design model; None:
    no memory to fit on, the twin as it is)."""

    valve: str
    weights: tuple[float, ...]
    fitted_on: tuple[str, ...]
    misfit_mm: float | None

    def to_dict(self) -> dict:
        return {"valve": self.valve, "weights": dict(zip(CALIBRATION_PARAMS, self.weights)),
                "fitted_on": list(self.fitted_on), "misfit_mm": self.misfit_mm}


@dataclass(frozen=True)
class FirstMemories:
    """What RigTwin.first_memories found: the memories to offer, the lift-dwell levels to offer
    ((valve, event index, lift_mm) -> mm, as HeadController.offer_first_memories takes them) and each
    valve's calibration."""

    items: tuple[tuple[MemoryKey, np.ndarray], ...]
    calibrations: tuple[Calibration, ...]
    integrators: tuple[tuple[tuple[str, int, float], float], ...] = ()


@dataclass(frozen=True)
class _TwinRun:
    memories: dict  # MemoryKey -> per-mm correction
    lift_integrators_mm: dict  # (valve, event index) -> mm


class RigTwin:
    """A twin of the rig to learn strategies on (see the module docstring)."""

    def __init__(self, params: PlantParams, models: Mapping, config: ControllerConfig, *,
                 cycles: int = TWIN_CYCLES):
        if cycles < 2:
            raise ValueError(f"cycles must be at least 2, got {cycles}")
        self.params = params.with_overrides({"all": {"lvdt_noise_mm": 0.0}})
        self.models = dict(models)
        self.config = config
        self.cycles = int(cycles)
        self._learned: dict[tuple, _TwinRun] = {}

    def learned(self, strategy: Strategy, rpm: float, variant: str | None = None) -> dict[MemoryKey, np.ndarray]:
        """The memories the twin learns running `strategy` at `rpm` (variant: one of CALIBRATION_PARAMS
        CALIBRATION_STEP up, None: as built). Cached per strategy, speed and variant."""
        if variant is not None and variant not in CALIBRATION_PARAMS:
            raise ValueError(f"variant must be one of {', '.join(CALIBRATION_PARAMS)} or None")
        return self._run(strategy, rpm, variant).memories

    def learned_integrators(self, strategy: Strategy, rpm: float) -> dict[tuple[str, int], float]:
        """The lift integrators (mm) the twin as built ends `learned`'s run with, per (valve, event index)."""
        return self._run(strategy, rpm, None).lift_integrators_mm

    def _run(self, strategy: Strategy, rpm: float, variant: str | None) -> _TwinRun:
        cache_key = _cache_key(strategy, rpm, variant)
        if cache_key not in self._learned:
            self._learned[cache_key] = self.compute(strategy, cache_key[1], variant)
        return self._learned[cache_key]

    def compute(self, strategy: Strategy, rpm: float, variant: str | None) -> _TwinRun:
        """One run of the twin, uncached (what the cache holds for these)."""
        params = self.params if variant is None else self.params.with_overrides(
            {"all": {variant: f"x{CALIBRATION_STEP}"}})
        return _learn(params, self.models, self.config, strategy, rpm, self.cycles)

    def runs_for(self, strategy: Strategy, in_force: Strategy,
                 rpm: float) -> list[tuple[tuple, Strategy, float, str | None]]:
        """The runs first_memories(strategy, ..., rpm, in_force=in_force) may need that the cache lacks:
        (cache key, strategy, rpm to the step, variant) each."""
        out = []
        for s in (strategy, in_force):
            for variant in (None, *CALIBRATION_PARAMS):
                key = _cache_key(s, rpm, variant)
                if key not in self._learned and all(key != o[0] for o in out):
                    out.append((key, s, key[1], variant))
        return out

    def store(self, cache_key: tuple, run: _TwinRun) -> None:
        """A run computed elsewhere (TwinWorker), into the cache."""
        self._learned[cache_key] = run

    # the FirstMemorySource of ffva_service.first_offers: in process, every answer is computed on the spot
    def prefetch(self, strategy: Strategy, in_force: Strategy, rpm: float) -> None:
        """Nothing: first_memories computes what it lacks when asked."""

    def ready(self, strategy: Strategy, in_force: Strategy, rpm: float) -> bool:
        return True

    def wait(self, strategy: Strategy, in_force: Strategy, rpm: float, timeout_s: float) -> bool:
        return True

    def first_memories(self, strategy: Strategy, own: Sequence[tuple[MemoryKey, np.ndarray]], rpm: float, *,
                       in_force: Strategy, own_integrators: Mapping[tuple[str, int], float] | None = None) -> FirstMemories:
        """The memories to offer for the shapes of `strategy` that `own` (the valve's memories) does
        not hold, the twin calibrated per valve on the memories of `own` whose shapes `in_force` runs;
        and the lift-dwell level of every event of the valves these are for: the twin's, offset per
        valve by the mean of (own_integrators - the twin's) over the events of `in_force`."""
        own_map = dict(own)
        wanted = [k for k in sorted(self.learned(strategy, rpm)) if k not in own_map]
        if not wanted:
            return FirstMemories((), ())
        variants = (None, *CALIBRATION_PARAMS)
        new = {v: self.learned(strategy, rpm, v) for v in variants}
        old = {v: self.learned(in_force, rpm, v) for v in variants}
        items, calibrations = [], []
        for valve in VALVE_NAMES:
            keys = [k for k in wanted if k.valve == valve]
            if not keys:
                continue
            cal = _calibrate(valve, old, own_map, self.models[valve], self.config.limits.seat_level_mm)
            calibrations.append(cal)
            for k in keys:
                base = new[None][k]
                sens = [new[p][k] - base for p in CALIBRATION_PARAMS]
                items.append((k, base + sum(w * s for w, s in zip(cal.weights, sens))))
        return FirstMemories(tuple(items), tuple(calibrations),
                             self._levels(strategy, in_force, rpm, {k.valve for k in wanted}, own_integrators or {}))

    def _levels(self, strategy: Strategy, in_force: Strategy, rpm: float, valves, own: Mapping) -> tuple:
        new, old = self.learned_integrators(strategy, rpm), self.learned_integrators(in_force, rpm)
        out = []
        for valve in VALVE_NAMES:
            if valve not in valves:
                continue
            offsets = [own[(valve, i)] - old[(valve, i)] for i in range(len(in_force.valves[valve]))
                       if (valve, i) in own and (valve, i) in old]
            offset = float(np.mean(offsets)) if offsets else 0.0
            for i, ev in enumerate(strategy.valves[valve]):
                if (valve, i) in new:
                    out.append(((valve, i, float(ev.lift_mm)), new[(valve, i)] + offset))
        return tuple(out)


def _cache_key(strategy: Strategy, rpm: float, variant: str | None) -> tuple:
    rpm = max(RPM_STEP, round(float(rpm) / RPM_STEP) * RPM_STEP)
    return json.dumps(strategy.to_dict(), sort_keys=True), rpm, variant


def _calibrate(valve: str, old: dict, own: dict, model, seat_level_mm: float) -> Calibration:
    keys = [k for k in sorted(old[None]) if k.valve == valve and k in own and own[k].size == old[None][k].size]
    if not keys:
        return Calibration(valve, (0.0,) * len(CALIBRATION_PARAMS), (), None)
    amp = {k: k.lift_decimm / 10.0 - seat_level_mm for k in keys}  # per-mm memories at their amplitude: in mm

    def lift(k, correction_per_mm):  # what a difference of corrections moves the lift by, on the design model
        return _response(model, amp[k] * correction_per_mm)

    a = np.vstack([np.stack([lift(k, old[p][k] - old[None][k]) for p in CALIBRATION_PARAMS], axis=1)
                   for k in keys])
    b = np.concatenate([lift(k, own[k] - old[None][k]) for k in keys])
    normal = a.T @ a
    ridge = RIDGE * float(np.trace(normal)) / normal.shape[0]
    w = np.linalg.solve(normal + ridge * np.eye(normal.shape[0]), a.T @ b)
    w = np.clip(w, -MAX_WEIGHT, MAX_WEIGHT)
    return Calibration(valve, tuple(float(x) for x in w), tuple(k.text() for k in keys),
                       float(np.max(np.abs(a @ w - b))))


def _response(model, correction_mm: np.ndarray) -> np.ndarray:
    """The design model's lift (mm) answering a correction that starts and ends at rest, with
    RESPONSE_TAIL_TICKS after it."""
    num = np.concatenate([np.zeros(model.delay_ticks), model.b])
    return signal.lfilter(num, np.asarray(model.a), np.concatenate([correction_mm, np.zeros(RESPONSE_TAIL_TICKS)]))


def _build(params: PlantParams, models: Mapping, config: ControllerConfig, strategy: Strategy,
           rpm: float) -> tuple[HeadController, ValveHeadPlant, FastPath]:
    controller = HeadController(models, strategy, config)
    plant = ValveHeadPlant(params, fs_hz=config.fs_hz, speed=SpeedSchedule([[1, rpm]]), seed=0)
    return controller, plant, FastPath(controller, plant, 1.0 / config.fs_hz)


def _learn(params: PlantParams, models: Mapping, config: ControllerConfig, strategy: Strategy, rpm: float,
           cycles: int) -> _TwinRun:
    controller, plant, fast = _build(params, models, config, strategy, rpm)
    dt = 1.0 / config.fs_hz
    sample, info = plant.reset()
    true_err = np.zeros(len(VALVE_NAMES))
    budget = int((cycles + 2) * 120.0 / rpm * config.fs_hz)  # the ticks of the cycles asked, and two more
    done = ticks = 0
    command, status = controller.step(sample, dt)
    while True:
        if status.cycle_summary is not None:
            done += 1
            if done >= cycles:
                return _TwinRun(dict(controller.memory.items()), controller.lift_integrators_mm())
        if ticks > budget:
            raise RuntimeError(f"twin: {done} of {cycles} cycles ended in {ticks} ticks at {rpm:g} rpm")
        sample, info = plant.step(command)
        quiet, sample, info, command, status = fast.answer(sample, info, true_err)
        ticks += 1 + quiet


class TwinWorker:
    """The twin for a running controller service: its runs are learned in a process of its own, at
    normal priority, so that they take neither the tick's GIL nor its priority; calibration
    (about a millisecond once the runs are in) is done by whoever asks, on the cached runs. The
    FirstMemorySource of ffva_service.first_offers; the same answers as RigTwin, bit for bit (the runs
    are the same pure computation). Started at construction (its process loads the compiled loop
    then); close() stops it."""

    def __init__(self, params: PlantParams, models: Mapping, config: ControllerConfig, *,
                 cycles: int = TWIN_CYCLES):
        self.twin = RigTwin(params, models, config, cycles=cycles)
        self.models = self.twin.models
        self._futures: dict[tuple, concurrent.futures.Future] = {}
        self.counts = {"twin_runs": 0, "twin_runs_failed": 0}
        self.failure: str | None = None  # the last run's error, if one failed
        self._failed: set[tuple] = set()  # the runs that failed: not asked again, their offers never ready
        self._pool = concurrent.futures.ProcessPoolExecutor(
            1, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_start,
            initargs=(self.twin.params, self.twin.models, config, cycles))
        self._pool.submit(_worker_warm_up)  # the process starts now, from the caller's (normal) priority

    def prefetch(self, strategy: Strategy, in_force: Strategy, rpm: float) -> None:
        self._collect()
        for key, s, rpm_step, variant in self.twin.runs_for(strategy, in_force, rpm):
            if key not in self._futures and key not in self._failed:
                self._futures[key] = self._pool.submit(_worker_run, s.to_dict(), rpm_step, variant)

    def ready(self, strategy: Strategy, in_force: Strategy, rpm: float) -> bool:
        self._collect()
        return not self.twin.runs_for(strategy, in_force, rpm)

    def wait(self, strategy: Strategy, in_force: Strategy, rpm: float, timeout_s: float) -> bool:
        self.prefetch(strategy, in_force, rpm)
        futures = [self._futures[k] for k, *_ in self.twin.runs_for(strategy, in_force, rpm) if k in self._futures]
        concurrent.futures.wait(futures, timeout=timeout_s)
        return self.ready(strategy, in_force, rpm)

    def first_memories(self, strategy: Strategy, own, rpm: float, *, in_force: Strategy, own_integrators=None):
        return self.twin.first_memories(strategy, own, rpm, in_force=in_force, own_integrators=own_integrators)

    def _collect(self) -> None:
        """The runs that have ended, into the twin's cache (a failed one is counted, and not asked again)."""
        for key in [k for k, f in self._futures.items() if f.done()]:
            future = self._futures.pop(key)
            try:
                self.twin.store(key, future.result())
                self.counts["twin_runs"] += 1
            except Exception as exc:  # a run over its budget, a worker that died: no offer from it
                self._failed.add(key)
                self.counts["twin_runs_failed"] += 1
                self.failure = f"{type(exc).__name__}: {exc}"
                log.warning("twin: a run failed (its offers will not be made): %s", self.failure)

    def close(self) -> None:
        """Stop the worker: the runs queued are dropped, the one under way is not waited for."""
        processes = list(getattr(self._pool, "_processes", {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.terminate()
            process.join(5.0)


_WORKER_TWIN: RigTwin | None = None  # the TwinWorker process's twin


def _worker_start(params: PlantParams, models: Mapping, config: ControllerConfig, cycles: int) -> None:
    global _WORKER_TWIN
    # whichever thread spawned it, the tick's real-time priority is not for it. Not niced: a real-time tick
    # (SCHED_FIFO) preempts it anyway, and niced 10 beside two CPU hogs it took over 20 s for a change's runs
    process_tuning.normal_priority()
    _WORKER_TWIN = RigTwin(params, models, config, cycles=cycles)


def _worker_warm_up() -> None:
    """The compiled loop loaded (from numba's cache, or compiled), before the first run is asked."""
    twin = _WORKER_TWIN
    any_strategy = next(iter(PRESETS.values()))
    _build(twin.params, twin.models, twin.config, any_strategy, 1000.0)


def _worker_run(strategy: dict, rpm: float, variant: str | None) -> _TwinRun:
    return _WORKER_TWIN.compute(Strategy.from_dict(strategy), rpm, variant)

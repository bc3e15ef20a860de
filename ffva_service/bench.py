"""`ffva bench`: what the loop costs, measured here and now (benchmarks, not tests: CI does not time them).

For now the compute figures: the emulator's step and the controller's step for all four actuators,
each timed tick by tick inside a closed loop (median and p99 in microseconds), and `ffva simulate`'s
real-time factor on the steady scenario. The network figures (zenoh floor, lockstep round trip,
real-time misses, API under load) join this command with the networked service.
"""
from __future__ import annotations

import platform
import time

import numpy as np

from ffva_service.controller import HeadController
from ffva_service.simulate import load_scenario, run
from ffva_service.strategy import preset
from plant_emulator.linear_model import design_models
from plant_emulator.params import PlantParams
from plant_emulator.plant import ValveHeadPlant


def _stats_us(samples_s: list[float]) -> dict:
    a = np.sort(np.asarray(samples_s)) * 1e6
    return {"median": float(np.median(a)), "p99": float(a[int(0.99 * (a.size - 1))]), "max": float(a[-1]),
            "n": int(a.size)}


def compute_figures(seconds: float = 2.0, progress=None) -> dict:
    """Time the emulator and controller steps over `seconds` of plant time each, and simulate."""
    rig = PlantParams.built()
    controller = HeadController(design_models(rig), preset("hcci-recompression"))
    plant = ValveHeadPlant(rig, seed=1)
    sample, _ = plant.reset()
    ticks = max(100, int(seconds * plant.fs_hz))
    ctrl_s, plant_s = [], []
    clock = time.perf_counter
    for k in range(ticks):
        t0 = clock()
        command, _ = controller.step(sample, plant.dt)
        t1 = clock()
        sample, _ = plant.step(command)
        t2 = clock()
        ctrl_s.append(t1 - t0)
        plant_s.append(t2 - t1)
        if progress and k % 5000 == 0:
            progress(f"compute: tick {k}/{ticks}")
    if progress:
        progress("compute: simulate --scenario steady")
    sim = run(load_scenario("steady"))
    return {"controller_step_us": _stats_us(ctrl_s), "emulator_step_us": _stats_us(plant_s),
            "simulate_realtime_factor": sim["realtime_factor"], "ticks": ticks}


def machine() -> dict:
    import os

    return {"python": platform.python_version(), "machine": platform.machine(), "processor": platform.processor(),
            "cpus": os.cpu_count(), "system": platform.platform()}


def run_bench(seconds: float = 2.0, progress=None) -> dict:
    if not 0.01 <= seconds <= 600:
        raise ValueError(f"seconds must lie in 0.01..600, got {seconds}")
    out = compute_figures(seconds, progress)
    out["machine"] = machine()
    return out


def format_bench(b: dict) -> str:
    c, e = b["controller_step_us"], b["emulator_step_us"]
    return "\n".join([
        f"{'figure':<40} {'median':>9} {'p99':>9} {'max':>9}",
        f"{'controller step, 4 actuators (us)':<40} {c['median']:9.2f} {c['p99']:9.2f} {c['max']:9.1f}",
        f"{'emulator step, 4 actuators (us)':<40} {e['median']:9.2f} {e['p99']:9.2f} {e['max']:9.1f}",
        f"{'simulate real-time factor (steady)':<40} {b['simulate_realtime_factor']:9.1f}x",
        f"({b['ticks']} ticks each; {b['machine']['cpus']} cpus, {b['machine']['machine']}, Python {b['machine']['python']})",
    ])

"""`ffva bench`: what the loop costs, measured here and now (benchmarks, not tests: CI does not time them).

One run measures, side by side: the zenoh floor, the lockstep loop and its ratio to the floor, real
time at 10 kHz and the highest rate with at most 0.1 % deadline misses, the API under load (all in
ffva_service.tools.bench_loop, real processes on loopback), and the compute alone: the emulator's and the
controller's step for all four actuators, timed tick by tick inside a closed loop, and `ffva
simulate`'s real-time factor on the steady scenario (and with --step-by-step, for the ratio). TARGETS
are the issue's bounds; the table says which hold in this run.
"""
from __future__ import annotations

import platform
import time

import numpy as np

from ffva_service import wire
from ffva_service.controller import HeadController
from ffva_service.strategy import preset
from ffva_service.timing_stats import timing_stats
from ffva_service.tools.bench_loop import MISS_LIMIT_PCT, network_figures
from ffva_service.tools.simulate import load_scenario, run
from plant_emulator.linear_model import design_models
from plant_emulator.params import PlantParams
from plant_emulator.plant import ValveHeadPlant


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
    plain = run(load_scenario("steady"), fused=False)  # the same figures, every tick through step()
    return {"controller_step_us": timing_stats(np.asarray(ctrl_s) * 1e6),
            "emulator_step_us": timing_stats(np.asarray(plant_s) * 1e6),
            "simulate_realtime_factor": sim["realtime_factor"],
            "simulate_step_by_step_realtime_factor": plain["realtime_factor"],
            "simulate_fused_tick_share": sim["fused_ticks"] / sim["ticks"], "ticks": ticks}


def machine() -> dict:
    import os

    return {"python": platform.python_version(), "machine": platform.machine(), "processor": platform.processor(),
            "cpus": os.cpu_count(), "system": platform.platform()}


def sample_payload() -> bytes:
    """The bytes of one real plant sample (the floor's payload size)."""
    sample, _ = ValveHeadPlant(PlantParams.built(), seed=1).reset()
    return wire.encode_sample(sample)


def run_bench(seconds: float = 2.0, progress=None, *, network: bool = True) -> dict:
    if not 0.01 <= seconds <= 600:
        raise ValueError(f"seconds must lie in 0.01..600, got {seconds}")
    progress = progress or (lambda message: None)
    out = {}
    if network:
        out.update(network_figures(seconds, sample_payload(), progress))
    out.update(compute_figures(seconds, progress))
    out["machine"] = machine()
    out["targets"] = verdicts(out)
    return out


# The bounds: name -> (what, holds(figures)) ; a figure this run did not measure is None.
TARGETS = {
    "lockstep_ratio": ("lockstep round trip <= 1.5x the floor (aim 1.2x)",
                       lambda b: b["lockstep_ratio"] is not None and b["lockstep_ratio"] <= 1.5),
    "realtime_5khz": ("real time >= 5 kHz with <= 0.1 % misses (aim 10 kHz)",
                      lambda b: (b["max_rate_hz_at_0_1pct"] or 0.0) >= 5000.0),
    "controller_step": ("controller step <= 20 us median", lambda b: b["controller_step_us"]["median"] <= 20.0),
    "emulator_step": ("emulator step <= 10 us median", lambda b: b["emulator_step_us"]["median"] <= 10.0),
    "simulate": ("ffva simulate >= 20x real time", lambda b: b["simulate_realtime_factor"] >= 20.0),
    "api_load": ("API load raises the misses by no more than a tenth",
                 lambda b: b["api_load"]["miss_pct_with"] <= 1.1 * b["api_load"]["miss_pct_without"]),
}


def verdicts(b: dict) -> dict:
    out = {}
    for name, (what, holds) in TARGETS.items():
        try:
            out[name] = {"target": what, "met": bool(holds(b))}
        except KeyError:  # not measured in this run (--compute-only)
            out[name] = {"target": what, "met": None}
    return out


def format_bench(b: dict) -> str:
    def row(name: str, t: dict, digits: int = 1) -> str:
        return f"{name:<46} {t['median']:9.{digits}f} {t['p99']:9.{digits}f} {t['max']:9.{digits}f}"

    lines = [f"{'figure':<46} {'median':>9} {'p99':>9} {'max':>9}"]
    if "floor_rtt_us" in b:
        f = b["floor_rtt_us"]
        lines.append(row(f"zenoh floor round trip, {f['payload_bytes']} B (us)", f))
        lines.append(row("lockstep round trip, telemetry on (us)", b["lockstep_rtt_us"]))
        lines.append(f"{'lockstep / floor (median)':<46} {b['lockstep_ratio']:9.2f}x")
        lines.append(f"{'lockstep ticks per second':<46} {b['lockstep_ticks_per_s']:9.0f}")
        lines.append("real time (each rate for %g s):" % b["rate_ladder"][0]["seconds"])
        for r in b["rate_ladder"]:
            lines.append(f"  {r['rate_hz']:6.0f} Hz: achieved {r['achieved_hz']:7.0f} Hz, misses {r['miss_pct']:7.3f} %"
                         f" ({r['misses']}), round trip median {r['latency_median_us']:5.0f} us, p99 {r['latency_p99_us']:6.0f} us")
        best = b["max_rate_hz_at_0_1pct"]
        lines.append(f"{f'highest rate with <= {MISS_LIMIT_PCT:g} % misses':<46} "
                     + (f"{best:9.0f} Hz" if best else f"none down to {b['rate_ladder'][-1]['rate_hz']:.0f} Hz"))
        a = b["api_load"]
        lines.append(f"API under load at {a['rate_hz']:g} Hz real time: {a['requests']} requests"
                     f" ({a['target_rps']:g}/s), p50 {a['p50_ms']:.1f} ms, p99 {a['p99_ms']:.1f} ms, codes {a['codes']};"
                     f" misses {a['miss_pct_without']:.3f} % without, {a['miss_pct_with']:.3f} % with")
    lines.append(row("controller step, 4 actuators (us)", b["controller_step_us"], 2))
    lines.append(row("emulator step, 4 actuators (us)", b["emulator_step_us"], 2))
    lines.append(f"{'simulate real-time factor (steady)':<46} {b['simulate_realtime_factor']:9.1f}x"
                 f"  ({100 * b['simulate_fused_tick_share']:.1f} % of the ticks in the compiled loop;"
                 f" {b['simulate_step_by_step_realtime_factor']:.1f}x --step-by-step)")
    lines.append("targets:")
    for v in b["targets"].values():
        mark = {True: "met", False: "NOT met", None: "not measured"}[v["met"]]
        lines.append(f"  {mark:<13} {v['target']}")
    m = b["machine"]
    lines.append(f"({b['ticks']} ticks per compute figure; {m['cpus']} cpus, {m['machine']}, Python {m['python']})")
    return "\n".join(lines)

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
from ffva_service.tools.bench_loop import MISS_LIMIT_PCT, format_mm, network_figures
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


def run_bench(seconds: float = 2.0, progress=None, *, network: bool = True, realtime_seconds: float | None = None) -> dict:
    """realtime_seconds (default: seconds): the 10 kHz real-time run and the API load's two runs."""
    if not 0.01 <= seconds <= 600:
        raise ValueError(f"seconds must lie in 0.01..600, got {seconds}")
    if realtime_seconds is not None and not 0.01 <= realtime_seconds <= 3600:
        raise ValueError(f"realtime seconds must lie in 0.01..3600, got {realtime_seconds}")
    progress = progress or (lambda message: None)
    out = {}
    if network:
        out.update(network_figures(seconds, sample_payload(), progress, realtime_seconds=realtime_seconds))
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
    "realtime_uncovered": ("real time at 10 kHz: <= 0.1 % of the ticks uncovered",
                           lambda b: b["realtime"]["uncovered_pct"] <= 0.1),
    "realtime_tracking": ("real time at 10 kHz tracks as lockstep: every steady cycle valid, within 0.01 mm of"
                          " lockstep's, and <= 0.05 mm",
                          lambda b: b["realtime"]["max_cycle_difference_mm"] is not None
                          and not b["realtime"]["not_valid_cycles"]
                          and b["realtime"]["max_cycle_difference_mm"] <= 0.01
                          and b["realtime"]["max_abs_error_mm"] <= 0.05),
    "controller_step": ("controller step <= 20 us median", lambda b: b["controller_step_us"]["median"] <= 20.0),
    "emulator_step": ("emulator step <= 10 us median", lambda b: b["emulator_step_us"]["median"] <= 10.0),
    "simulate": ("ffva simulate >= 20x real time", lambda b: b["simulate_realtime_factor"] >= 20.0),
    "api_load": ("API load raises the uncovered share by <= 0.1 points and moves no steady cycle by > 0.01 mm",
                 lambda b: b["api_load"]["uncovered_pct_with"] <= b["api_load"]["uncovered_pct_without"] + 0.1
                 and not b["api_load"]["not_valid_cycles_with"] and b["api_load"]["max_cycle_difference_mm"] is not None
                 and b["api_load"]["max_cycle_difference_mm"] <= 0.01),
    "recording": ("a recording of every tick raises the uncovered share by <= 0.1 points, moves no steady cycle by"
                  " > 0.01 mm and misses no tick",
                  lambda b: b["api_load"]["recording"]["uncovered_pct"] <= b["api_load"]["uncovered_pct_without"] + 0.1
                  and not b["api_load"]["recording"]["not_valid_cycles"]
                  and b["api_load"]["recording"]["max_cycle_difference_mm"] is not None
                  and b["api_load"]["recording"]["max_cycle_difference_mm"] <= 0.01
                  and b["api_load"]["recording"]["gaps"] == 0),
}


def verdicts(b: dict) -> dict:
    out = {}
    for name, (what, holds) in TARGETS.items():
        try:
            out[name] = {"target": what, "met": bool(holds(b))}
        except (KeyError, TypeError):  # not measured in this run (--compute-only), or no steady cycle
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
        rt = b["realtime"]
        lines.append(f"real time at {rt['rate_hz']:g} Hz for {rt['seconds']:g} s ({rt['tuning']}): on time"
                     f" {rt['on_time_pct']:.1f} %, from the horizon {rt['horizon_pct']:.1f} % (age p50"
                     f" {rt['horizon_age_ticks']['p50']}, p99 {rt['horizon_age_ticks']['p99']}, max"
                     f" {rt['horizon_age_ticks']['max']} ticks), uncovered {rt['uncovered_pct']:.3f} % ({rt['uncovered']})")
        lines.append(f"  tracking: worst steady cycle {format_mm(rt['max_abs_error_mm'])} (lockstep's"
                     f" {format_mm(rt['lockstep_max_abs_error_mm'])}), largest difference from lockstep's cycle"
                     f" {format_mm(rt['max_cycle_difference_mm'])}; faults {', '.join(rt['tracking']['faults']) or 'none'}"
                     + (f"; steady cycles not valid {rt['not_valid_cycles']}" if rt["not_valid_cycles"] else ""))
        lines.append("real time, each rate:")
        for r in b["rate_ladder"]:
            lines.append(f"  {r['rate_hz']:6.0f} Hz: achieved {r['achieved_hz']:7.0f} Hz, late {r['miss_pct']:7.3f} %"
                         f", uncovered {r['uncovered_pct']:7.3f} %, round trip median {r['latency_median_us']:5.0f} us,"
                         f" p99 {r['latency_p99_us']:6.0f} us")
        lowest = f"none down to {b['rate_ladder'][-1]['rate_hz']:.0f} Hz"
        for key, what in (("max_rate_hz_at_0_1pct", f"<= {MISS_LIMIT_PCT:g} % of the ticks late"),
                          ("max_rate_hz_uncovered_0_1pct", f"<= {MISS_LIMIT_PCT:g} % uncovered")):
            best = b[key]
            lines.append(f"{'highest rate with ' + what:<46} " + (f"{best:9.0f} Hz" if best else lowest))
        a = b["api_load"]
        lines.append(f"API under load at {a['rate_hz']:g} Hz real time: {a['requests']} requests"
                     f" ({a['target_rps']:g}/s), p50 {a['p50_ms']:.1f} ms, p99 {a['p99_ms']:.1f} ms, codes {a['codes']};"
                     f" uncovered {a['uncovered_pct_without']:.3f} % without, {a['uncovered_pct_with']:.3f} % with;"
                     f" worst steady cycle {format_mm(a['max_abs_error_mm_without'])} without,"
                     f" {format_mm(a['max_abs_error_mm_with'])} with (largest cycle difference {format_mm(a['max_cycle_difference_mm'])})")
        r = a["recording"]
        lines.append(f"recording every tick at {a['rate_hz']:g} Hz real time: {r['ticks']} ticks, {r['gaps']} gaps,"
                     f" {(r['bytes'] or 0) / 1e6:.1f} MB written in {r['write_s']:.1f} s; uncovered {r['uncovered_pct']:.3f} %"
                     f" (without: {a['uncovered_pct_without']:.3f} %), round trip p99 {r['latency_p99_us']:.0f} us"
                     f" (without: {a['latency_p99_us_without']:.0f} us); worst steady cycle {format_mm(r['max_abs_error_mm'])}"
                     f" (largest cycle difference {format_mm(r['max_cycle_difference_mm'])})")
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

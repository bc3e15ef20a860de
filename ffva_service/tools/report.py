"""The report of `ffva report`: the paper's figures, redrawn from this build, on one offline HTML page,
and the first cycles of transients that bring shapes never run, without and with the twin of the rig.

It runs the design (`design_report.design_report`, with the plant 10 % slower and faster as `ffva
design` does), the emulator's small-signal response on a denser grid than the design's (for Figs. 5
and 6), and every built-in scenario twice: once through `simulate.run` (the per-cycle figures the
table quotes) and once through `trace_scenario`, the same stepping with every tick recorded (the
desired and measured lift of Figs. 9-14, and the steady profile of Fig. 4). The two must give the
same per-cycle figures; the page says whether they did. The first-cycle transients (FIRST_CYCLE_BUILTINS
and the example scenario files) run through `simulate.run` without and with the twin, on the nominal
plant and the plants 10 % off.

Everything is computed first (`collect`), then drawn (`write_figures`, matplotlib without pyplot,
Agg canvas) and written (`render_html`): PNG files and index.html side by side, the images
referenced relatively, no script, no network.
"""
from __future__ import annotations

import dataclasses
import html
import math
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ffva_service.controller import ControllerConfig
from ffva_service.rig import VALVE_NAMES
from ffva_service.tools import scenarios, simulate
from ffva_service.tools.checks import limits_by_cycle
from ffva_service.tools.design_report import (DELTA_FREQS_HZ, HARMONICS_RPM, PAPER_SENSITIVITY_10HZ, design_report,
                                              measured_delta)
from ffva_service.tools.scenarios import SETTLED_FROM_CYCLE, STEADY_BOUND_MM
from plant_emulator.linear_model import design_models
from plant_emulator.params import TEN_PERCENT_OFF, PlantParams

RESPONSE_FREQS_HZ = np.unique(np.concatenate([np.geomspace(5.0, 2000.0, 30), DELTA_FREQS_HZ]))
MODEL_MATCH_UP_TO_HZ = 200.0
HARMONICS_MAX = 100
HARMONICS_PAPER = 10  # rpm/12 Hz: 10 harmonics of the 720 deg cycle
LVDT_NOISE_PAPER_MM = 0.02

FIGURES = {  # file -> (paper figure, caption)
    "fig04_harmonics.png": ("Fig. 4", "Tracking error needed versus harmonics passed: the steady profile (hcci-recompression, "
                            "1000 rpm, its last cycle) truncated to its first N harmonics of the 720 deg cycle; the "
                            "largest error left. Top axis: the bandwidth N harmonics need at 1000 rpm."),
    "fig05_frequency_response.png": ("Fig. 5", "Frequency response of the four actuators with the inner proportional loop "
                                     "closed (reference to LVDT): the emulator's small-signal response (markers, 0.2 mm "
                                     "sine about a 5 mm hold, noise off) and the design model G = z^-d B/A (lines)."),
    "fig06_q_vs_inverse_delta.png": ("Fig. 6", "|q| against 1/|Delta|, Delta = measured / model - 1, for the nominal plant and "
                                     "the plant 10 % slower and faster. Dashed: the exact bound 1/|1 - kr |B-|^2/b (1 + Delta)| "
                                     "of the nominal plant; robust stability needs |q| below it."),
    "fig07_sensitivity.png": ("Fig. 7", "Sensitivity of the repetitive loop at constant speed, S = (1 - G)(1 - q z^-N) / "
                              "(1 - q z^-N (1 - kr G L)): notches at the harmonics of the cycle. Top: 1000 rpm (N = 1200 "
                              "ticks); bottom: 1200 rpm (N = 1000 ticks), where 10 Hz is the first harmonic."),
    "fig09_lift_step.png": ("Fig. 9", "Lift step 5.5 -> 3 mm on the exhaust valves at cycle 8, 1000 rpm."),
    "fig10_duration_step.png": ("Fig. 10", "Duration +15 deg on the exhaust valves at cycle 8, 1000 rpm."),
    "fig11_phase_step.png": ("Fig. 11", "Phase advanced 15 deg on the exhaust valves at cycle 8, 1000 rpm."),
    "fig12_speed_transient.png": ("Fig. 12", "Speed ramp 1000 -> 2000 rpm over 2 s (cycles 8-32), hcci-recompression."),
    "fig13_mode_switch.png": ("Fig. 13", "Mode switch hcci-recompression -> si-eivc (load control by early intake closing) at "
                              "cycle 8: exhaust 4 -> 8 mm and wider, intake advanced 50 deg."),
    "fig14_mode_switch_back.png": ("Fig. 14", "Mode switch back si-eivc -> hcci-recompression at cycle 14: the recompression "
                                   "memories learned before cycle 8 are used again."),
    "first_cycles.png": ("First cycles", "Beyond the paper: transients that bring shapes the valves have never run; "
                         "the worst valve's max |error| in the first cycle of a change (the largest over the case's "
                         "changes: mode-switch's is its return to recompression), without and with the first memories "
                         "and dwell "
                         "levels learned on the twin of the rig (`ffva simulate --twin`), on the nominal plant and the "
                         "plants 10 % slower and faster (the controller keeps the nominal design models). Dashed: the "
                         "goal, 0.05 mm nominal and 0.1 mm off-nominal."),
}
# the transients of the first-cycle figure: built-in scenarios whose changes bring shapes never run, and
# the example scenario files (a ramp length never run, a lift change in a speed ramp, a mode switch at
# 2500 rpm, a two-event strategy switched in)
FIRST_CYCLE_BUILTINS = ("mode-switch", "lift-step")
EXAMPLE_SCENARIOS = Path(__file__).resolve().parents[2] / "examples" / "scenarios"
FIRST_CYCLE_GOAL_MM = {"nominal": 0.05, "10% slower": 0.1, "10% faster": 0.1}

# figure file -> (scenario, valves drawn, index of the change the window is around (None: absolute
# cycles), first and last cycle of the traced window, title)
TRANSIENT_FIGURES = {
    "fig09_lift_step.png": ("lift-step", ("exhaust_front",), 0, (-1, 3), "lift step 5.5 -> 3 mm"),
    "fig10_duration_step.png": ("duration-step", ("exhaust_front",), 0, (-1, 3), "duration +15 deg"),
    "fig11_phase_step.png": ("phase-step", ("exhaust_front",), 0, (-1, 3), "phase advanced 15 deg"),
    "fig12_speed_transient.png": ("speed-transient", ("exhaust_front",), None, (7, 33), "speed 1000 -> 2000 rpm in 2 s"),
    "fig13_mode_switch.png": ("mode-switch", ("intake_front", "exhaust_front"), 0, (-1, 3),
                              "mode switch hcci-recompression -> si-eivc"),
    "fig14_mode_switch_back.png": ("mode-switch", ("intake_front", "exhaust_front"), 1, (-1, 3),
                                   "mode switch si-eivc -> hcci-recompression"),
}


# ---------------------------------------------------------------------------------------- traces
@dataclass(frozen=True)
class Trace:
    """Every tick of one scenario run: sample time, cycle, desired and measured (LVDT) lift, true piston
    position, control mode (0 seat, 1 opening, 2 lift, 3 closing) and engine speed."""

    time_s: np.ndarray  # (ticks,)
    cycle: np.ndarray  # (ticks,)
    desired_mm: np.ndarray  # (ticks, 4), VALVE_NAMES order
    measured_mm: np.ndarray
    true_mm: np.ndarray
    mode: np.ndarray
    rpm: np.ndarray
    summaries: tuple  # the controller's cycle summaries, as simulate.run sees them


def trace_scenario(scenario: simulate.Scenario, *, seed: int | None = None) -> Trace:
    """Step plant and controller through the scenario as simulate.run does, recording every tick."""
    controller, plant = simulate.build(scenario, seed=seed)
    sample, info = plant.reset()
    dt = 1.0 / scenario.fs_hz
    time_s, cycle, desired, measured, true, mode, rpm, summaries = [], [], [], [], [], [], [], []
    while len(summaries) < scenario.cycles:
        command, status = controller.step(sample, dt)
        time_s.append(sample.time_s)
        cycle.append(status.cycle)
        desired.append(status.desired_mm)
        measured.append(sample.lvdt_mm)
        true.append(info["true_position_mm"])
        mode.append(status.modes)
        rpm.append(info["rpm"])
        if status.cycle_summary is not None:
            summaries.append(status.cycle_summary)
        sample, info = plant.step(command)
    return Trace(np.array(time_s), np.array(cycle), np.array(desired), np.array(measured), np.array(true),
                 np.array(mode), np.array(rpm), tuple(summaries))


def trace_mismatch_mm(trace: Trace, result: dict) -> float:
    """Largest difference between the trace run's per-cycle max errors and simulate.run's (0 when identical)."""
    ours = {s["cycle"]: s for s in trace.summaries}
    worst = 0.0
    for row in result["cycles"]:
        mine = ours.get(row["cycle"])
        if mine is None:
            return math.inf
        for v in VALVE_NAMES:
            a, b = mine["valves"][v]["max_abs_error_mm"], row["valves"][v]["max_abs_error_mm"]
            if (a is None) != (b is None):  # one run's figure valid, the other's not
                return math.inf
            if a is not None:
                worst = max(worst, abs(a - b))
    return worst


# ---------------------------------------------------------------------------------------- figures of merit
def harmonic_truncation_error_mm(profile_mm: np.ndarray, max_harmonics: int = HARMONICS_MAX) -> np.ndarray:
    """Largest |profile - profile truncated to its first N harmonics| for N = 1..max_harmonics, the
    profile being one period."""
    spectrum = np.fft.rfft(profile_mm)
    n = profile_mm.size
    out = np.empty(max_harmonics)
    for k in range(1, max_harmonics + 1):
        kept = spectrum.copy()
        kept[k + 1:] = 0.0
        out[k - 1] = np.max(np.abs(profile_mm - np.fft.irfft(kept, n)))
    return out


def spool_response(actuator, freq_hz: float) -> complex:
    """The emulator's servo-valve spool (second order) at freq_hz, from its parameters."""
    wn = 2 * math.pi * actuator.spool_natural_hz
    w = 2 * math.pi * freq_hz
    return wn * wn / (wn * wn - w * w + 2j * actuator.spool_damping * wn * w)


def _db(x) -> np.ndarray:
    return 20.0 * np.log10(np.maximum(np.abs(x), 1e-300))


def _sensitivity_db(design, freq_hz: np.ndarray, period_ticks: int) -> np.ndarray:
    out = np.empty(freq_hz.size)
    for i in range(0, freq_hz.size, 8192):  # q's response is an outer product: keep it small
        out[i:i + 8192] = _db(design.sensitivity(freq_hz[i:i + 8192], period_ticks))
    return out


def _harmonic_grid(f0_hz: float, lo_hz: float, hi_hz: float, points: int) -> np.ndarray:
    """A dense grid with every harmonic of f0 on it (the notches are narrow)."""
    harmonics = np.arange(1, int(hi_hz / f0_hz) + 1) * f0_hz
    return np.unique(np.concatenate([np.linspace(lo_hz, hi_hz, points), harmonics[harmonics >= lo_hz]]))


# ---------------------------------------------------------------------------------------- collect
def collect(progress: Callable[[str], None] = lambda line: None) -> dict:
    """Run the design and every built-in scenario; everything the figures and the page need."""
    names = list(scenarios.builtin_scenarios())
    steps = 4 + len(names)
    step = iter(range(1, steps + 1))
    wall = {}

    def begin(text: str) -> float:
        progress(f"[{next(step)}/{steps}] {text}")
        return time.perf_counter()

    t0 = begin("design models and design report (nominal plant, 10 % slower, 10 % faster)")
    rig = PlantParams.built()
    config = ControllerConfig()
    models = design_models(rig, fs_hz=config.fs_hz)
    plants = {"nominal": rig, **{label: rig.with_overrides(off) for label, off in TEN_PERCENT_OFF.items()}}
    design = design_report(models, config, plant_params=rig,
                           extra_plants={k: p for k, p in plants.items() if k != "nominal"})
    wall["design"] = time.perf_counter() - t0

    t0 = begin(f"emulator small-signal response at {RESPONSE_FREQS_HZ.size} frequencies, three plants")
    deltas = {label: measured_delta(models, p, config.fs_hz, freq_hz=RESPONSE_FREQS_HZ) for label, p in plants.items()}
    wall["frequency response"] = time.perf_counter() - t0

    t0 = begin("sensitivity and q on dense grids")
    designs = {v: config.repetitive_design(models[v]) for v in VALVE_NAMES}
    f1000 = HARMONICS_RPM / 120.0
    grid_1000 = _harmonic_grid(f1000, 1.0, config.fs_hz / 2 * 0.999, 60000)
    grid_1200 = _harmonic_grid(10.0, 0.2, 120.0, 24000)
    sensitivity = {v: {"freq_1000_hz": grid_1000, "db_1000": _sensitivity_db(designs[v], grid_1000, int(round(config.fs_hz * 120 / HARMONICS_RPM))),
                       "freq_1200_hz": grid_1200, "db_1200": _sensitivity_db(designs[v], grid_1200, int(round(config.fs_hz / 10.0)))}
                   for v in VALVE_NAMES}
    fine = np.geomspace(1.0, config.fs_hz / 2 * 0.999, 800)
    model_response = {v: models[v].frequency_response(fine) for v in VALVE_NAMES}
    wall["sensitivity"] = time.perf_counter() - t0

    runs = {}
    for name in names:
        scenario = simulate.load_scenario(name)
        t0 = begin(f"scenario {name}: {scenario.cycles} cycles through simulate.run, then traced tick by tick")
        result = simulate.run(scenario)
        trace = trace_scenario(scenario)
        runs[name] = {"scenario": scenario, "result": result, "trace": trace, "mismatch_mm": trace_mismatch_mm(trace, result),
                      "bounds": limits_by_cycle(scenario.checks, [c["cycle"] for c in result["changes"]], scenario.cycles)}
        wall[f"scenario {name}"] = time.perf_counter() - t0

    cases = first_cycle_cases()
    t0 = begin(f"first cycles of shapes never run: {len(cases)} transients x {len(plants)} plants, without and with"
               " the twin")
    first_cycles = first_cycle_errors(cases, {"nominal": {}, **TEN_PERCENT_OFF}, models, progress)
    wall["first cycles"] = time.perf_counter() - t0

    steady = runs["steady"]["trace"]
    last = steady.cycle == runs["steady"]["scenario"].cycles
    harmonics = {v: harmonic_truncation_error_mm(steady.desired_mm[last, i]) for i, v in enumerate(VALVE_NAMES)}
    settled = steady.cycle >= SETTLED_FROM_CYCLE
    noise_sigma_mm = float(np.std(steady.measured_mm[settled] - steady.true_mm[settled]))
    return {"config": config, "rig": rig, "models": models, "design": design, "deltas": deltas, "designs": designs,
            "sensitivity": sensitivity, "fine_hz": fine, "model_response": model_response, "runs": runs,
            "harmonics": harmonics, "harmonics_f1_hz": f1000, "noise_sigma_mm": noise_sigma_mm,
            "first_cycles": first_cycles,
            "first_cycle_changes": {name: [c.cycle for c in s.changes] for name, s in cases.items()}, "wall_s": wall}


def first_cycle_cases() -> dict[str, simulate.Scenario]:
    """The transients of the first-cycle figure, by name (FIRST_CYCLE_BUILTINS, then the example files)."""
    cases = {name: simulate.load_scenario(name) for name in FIRST_CYCLE_BUILTINS}
    for path in sorted(EXAMPLE_SCENARIOS.glob("*.json")):
        cases[path.stem] = simulate.load_scenario(str(path))
    return cases


def first_cycle_errors(cases: dict, plants: dict, models: dict,
                       progress: Callable[[str], None] = lambda line: None) -> dict:
    """case -> plant label -> {"without": mm, "with": mm, "cycles": {"without": {cycle: mm}, "with": ...}}:
    the worst valve's max |error| in the first cycle of the case's changes (the largest over them; NaN
    when a valve did not track), and in every cycle from the one before its first change on,
    simulate.run without and with the twin, on each plant (label -> plant overrides). One twin per
    case, its runs shared by the plants."""
    from ffva_service.tools.twin import RigTwin

    out = {}
    for name, scenario in cases.items():
        config = ControllerConfig.at_rate(scenario.fs_hz)
        twin = RigTwin(PlantParams.built(), models, config)
        out[name] = {}
        for label, overrides in plants.items():
            case = dataclasses.replace(scenario, plant=overrides)
            figures = {"cycles": {}}
            for key, with_twin in (("without", False), ("with", twin)):
                result = simulate.run(case, config=config, models=models, twin=with_twin)
                rows = {r["cycle"]: r for r in result["cycles"]}
                firsts = [_worst_or_nan(rows.get(c["cycle"])) for c in result["changes"]]
                figures[key] = math.nan if any(math.isnan(x) for x in firsts) else max(firsts)
                since = min(c["cycle"] for c in result["changes"]) - 1
                figures["cycles"][key] = {c: _worst_or_nan(r) for c, r in rows.items() if c >= since}
            out[name][label] = figures
            progress(f"  {name}, {label}: {figures['without']:.3f} mm without the twin, {figures['with']:.3f} with")
    return out


def _worst_or_nan(row: dict | None) -> float:
    errors = [] if row is None else [v["max_abs_error_mm"] for v in row["valves"].values()]
    return math.nan if not errors or None in errors else max(errors)


# ---------------------------------------------------------------------------------------- the table
@dataclass(frozen=True)
class Row:
    key: str
    figure: str
    quantity: str
    paper: str  # what the paper reports
    bound: str  # what this run is held to: the paper's number, or the controller issue's where it gives none
    value: float | None  # this run's number, in the unit of `shown` (None: a cycle of it is not valid)
    shown: str
    verdict: str  # "met", "not met" or "-" (no bound)


def _or_nan(x: float | None) -> float:
    """A figure to plot: a valve's figure that is not valid (None) leaves a gap."""
    return math.nan if x is None else x


def _verdict(ok: bool | None) -> str:
    return "-" if ok is None else ("met" if ok else "not met")


def paper_table(data: dict) -> list[Row]:
    """Each figure the paper reports beside the figure this run measured."""
    runs = data["runs"]

    def held(name, check_name):
        """The check of scenario `name` and its result on this run."""
        check = runs[name]["scenario"].check(check_name)
        return check, next(r for r in runs[name]["result"]["checks"] if r["name"] == check_name)

    def row(key, quantity, paper, name, check_name, note=""):
        """The row of a check: "held to" its limit (and the note), this run's worst figure, its verdict."""
        check, result = held(name, check_name)
        unit = result["unit"]
        # the worst figure, or None when a valve of a cycle of the span was not valid or the cycle not run
        value = None if any(f["reason"] != "over the limit" for f in result["failures"]) else result["worst"]
        digits = 2 if unit == "deg" else 3
        return Row(key, check.reference, quantity, paper, f"<= {check.limit:g} {unit}{note}", value,
                   "not valid" if value is None else f"{value:.{digits}f} {unit}", _verdict(result["passed"]))

    def span(name, check_name):
        first, last = held(name, check_name)[1]["cycles"]
        return f"cycles {first}-{last}"

    table = []
    table.append(row("steady_max_error_mm", f"steady tracking at 1000 rpm, {span('steady', 'settled')}",
                     "< 0.05 mm (settled, two cycles after a lift step)", "steady", "settled"))
    c0 = held("lift-step", "step cycle")[1]["cycles"][0]
    table.append(row("lift_step_cycle_error_mm", f"lift step 5.5 -> 3 mm: the step cycle ({c0})", "0.6 mm",
                     "lift-step", "step cycle", " (aim 0.15)"))
    table.append(row("lift_step_settled_error_mm", "lift step: from two cycles after the step on", "< 0.05 mm",
                     "lift-step", "after step"))
    table.append(row("duration_step_error_mm", "duration +15 deg: from two cycles after the change on",
                     "< 0.2 mm within 2 cycles", "duration-step", "after step"))
    table.append(row("phase_step_error_mm", "phase 15 deg: from three cycles after the change on",
                     "< 0.3 mm within 3 cycles", "phase-step", "after step"))
    ramp = span("speed-transient", "ramp")
    table.append(row("speed_transient_error_mm", f"speed 1000 -> 2000 rpm in 2 s: {ramp}", "handled, no number",
                     "speed-transient", "ramp", " (controller issue)"))
    table.append(row("speed_transient_close_error_deg", "speed transient: |closing angle error|, "
                     f"{span('speed-transient', 'closing angle')}", "no number", "speed-transient", "closing angle",
                     " (controller issue)"))
    table.append(row("mode_switch_third_cycle_error_mm", "mode switch to si-eivc: from the third cycle after on",
                     "shown, no number", "mode-switch", "after switch", " (controller issue)"))
    back = held("mode-switch", "return cycle")[1]["cycles"][0]
    table.append(row("mode_switch_return_error_mm", f"mode switch back to hcci-recompression: its cycle ({back})",
                     "shown, no number", "mode-switch", "return cycle", " (controller issue)"))
    valves = data["design"]["valves"]
    s10 = max(valves[v]["sensitivity_10hz_as_harmonic"]["abs"] for v in VALVE_NAMES)
    table.append(Row("sensitivity_10hz_db", "Fig. 7", "sensitivity at 10 Hz, a harmonic (1200 rpm)",
                     f"{PAPER_SENSITIVITY_10HZ:.4g} (-75 dB)", "<= the paper's", float(_db(s10)),
                     f"{s10:.3g} ({float(_db(s10)):.1f} dB)", _verdict(s10 <= PAPER_SENSITIVITY_10HZ)))
    margin = min(valves[v]["robust_margin"]["min"] for v in VALVE_NAMES)
    table.append(Row("robust_margin_nominal", "Fig. 6", "robust-stability margin min_f 1 - |q||1 - kr |B-|^2/b (1 + Delta)|",
                     "condition met", "> 0", margin, f"{margin:.3f}", _verdict(margin > 0)))
    for label in ("10% slower", "10% faster"):
        m = min(valves[v]["robust_margin_other_plants"][label]["min"] for v in VALVE_NAMES)
        table.append(Row(f"robust_margin_{label.split()[1]}", "Fig. 6", f"robust-stability margin, plant {label}",
                         "condition met", "> 0", m, f"{m:.3f}", _verdict(m > 0)))
    db, deg = model_mismatch(data, MODEL_MATCH_UP_TO_HZ)
    table.append(Row("model_mismatch_db", "Fig. 5", f"model against the emulator up to {MODEL_MATCH_UP_TO_HZ:g} Hz: |gain difference|",
                     "agree (figure only)", "-", db, f"{db:.2f} dB", "-"))
    table.append(Row("model_mismatch_deg", "Fig. 5", f"model against the emulator up to {MODEL_MATCH_UP_TO_HZ:g} Hz: |phase difference|",
                     "agree (figure only)", "-", deg, f"{deg:.1f} deg", "-"))
    err10 = max(float(h[HARMONICS_PAPER - 1]) for h in data["harmonics"].values())
    f1 = data["harmonics_f1_hz"]
    table.append(Row("harmonics_10_error_mm", "Fig. 4", f"steady profile truncated to {HARMONICS_PAPER} harmonics "
                     f"({HARMONICS_PAPER * f1:.0f} Hz at 1000 rpm): error left", "10 harmonics (rpm/12 Hz) to pass", "-",
                     err10, f"{err10:.3f} mm", "-"))
    needed = harmonics_needed(data["harmonics"], STEADY_BOUND_MM)
    table.append(Row("harmonics_for_bound", "Fig. 4", f"harmonics for an error left <= {STEADY_BOUND_MM} mm",
                     "10 harmonics (rpm/12 Hz) to pass", "-", float(needed),
                     f"{needed} ({needed * f1:.0f} Hz at 1000 rpm)" if needed else f"more than {HARMONICS_MAX}", "-"))
    band = 4 * data["noise_sigma_mm"]
    table.append(Row("lvdt_noise_band_mm", "text", "LVDT noise band: 4 sigma of LVDT minus true position (steady run)",
                     f"{LVDT_NOISE_PAPER_MM} mm", "-", band, f"{band:.4f} mm", "-"))
    spool = [spool_response(a, 400.0) for a in data["rig"].actuators]
    mags = [float(_db(x)) for x in spool]
    phases = [math.degrees(np.angle(x)) for x in spool]
    table.append(Row("servo_valve_400hz_db", "text", "servo-valve spool at 400 Hz, gain (the emulator's parameters)",
                     "-3 dB", "-", min(mags), f"{min(mags):.2f} to {max(mags):.2f} dB", "-"))
    table.append(Row("servo_valve_400hz_deg", "text", "servo-valve spool at 400 Hz, phase (the emulator's parameters)",
                     "about -90 deg", "-", min(phases), f"{min(phases):.0f} to {max(phases):.0f} deg", "-"))
    return table


def harmonics_needed(truncation_mm: dict, bound_mm: float) -> int:
    """The fewest harmonics from which on the error left stays <= bound_mm on every valve (0 if never)."""
    worst = np.max(np.vstack(list(truncation_mm.values())), axis=0)
    above = np.nonzero(worst > bound_mm)[0]
    if above.size == 0:
        return 1
    first = int(above[-1]) + 2
    return first if first <= worst.size else 0


def model_mismatch(data: dict, up_to_hz: float) -> tuple[float, float]:
    """Max |dB| and |deg| of measured / model up to up_to_hz over the four actuators (nominal plant)."""
    keep = RESPONSE_FREQS_HZ <= up_to_hz
    ratio = np.vstack([1 + data["deltas"]["nominal"][v][keep] for v in VALVE_NAMES])
    return float(np.max(np.abs(_db(ratio)))), float(np.max(np.abs(np.degrees(np.angle(ratio)))))


# ---------------------------------------------------------------------------------------- drawing
VALVE_COLOURS = dict(zip(VALVE_NAMES, ("tab:blue", "tab:orange", "tab:green", "tab:red")))


def _figure(width_in: float, height_in: float):
    from matplotlib.figure import Figure  # no pyplot: no global state, the Agg canvas by default

    return Figure(figsize=(width_in, height_in), dpi=100, layout="constrained")


def _save(fig, path: Path) -> None:
    fig.savefig(path, format="png")


def draw_frequency_response(data: dict, path: Path) -> None:
    fig = _figure(10, 7)
    mag, pha = fig.subplots(2, 1, sharex=True)
    fine = data["fine_hz"]
    for v in VALVE_NAMES:
        g = data["model_response"][v]
        phase_deg = np.degrees(np.unwrap(np.angle(g)))
        c = VALVE_COLOURS[v]
        mag.semilogx(fine, _db(g), color=c, lw=1.2, label=f"{v} model")
        pha.semilogx(fine, phase_deg, color=c, lw=1.2)
        measured = data["models"][v].frequency_response(RESPONSE_FREQS_HZ) * (1 + data["deltas"]["nominal"][v])
        model_phase = np.interp(np.log(RESPONSE_FREQS_HZ), np.log(fine), phase_deg)
        mag.semilogx(RESPONSE_FREQS_HZ, _db(measured), "o", ms=4, mfc="none", color=c, label=f"{v} measured")
        pha.semilogx(RESPONSE_FREQS_HZ, model_phase + np.degrees(np.angle(1 + data["deltas"]["nominal"][v])), "o",
                     ms=4, mfc="none", color=c)
    mag.set_ylabel("gain (dB)")
    mag.set_ylim(-80, 15)
    pha.set_ylabel("phase (deg)")
    pha.set_xlabel("frequency (Hz)")
    pha.set_xlim(1, fine[-1])
    pha.set_ylim(-720, 10)
    mag.legend(ncol=2, fontsize=8)
    for ax in (mag, pha):
        ax.grid(True, which="both", alpha=0.3)
    mag.set_title("Frequency response, inner loop closed: emulator (measured) and design model")
    _save(fig, path)


def draw_q_vs_delta(data: dict, path: Path) -> None:
    fig = _figure(11, 8)
    axes = fig.subplots(2, 2, sharex=True, sharey=True).ravel()
    f = RESPONSE_FREQS_HZ
    styles = {"nominal": ("k", "o-"), "10% slower": ("tab:blue", "s-"), "10% faster": ("tab:red", "^-")}
    dense = np.geomspace(f[0], f[-1], 600)
    for ax, v in zip(axes, VALVE_NAMES):
        design = data["designs"][v]
        ax.loglog(dense, np.maximum(np.abs(design.q_response(dense)), 1e-6), color="tab:green", lw=2, label="|q|")
        for label, (colour, style) in styles.items():
            delta = data["deltas"][label][v]
            ax.loglog(f, 1 / np.abs(delta), style, color=colour, ms=3, lw=1, label=f"1/|Delta|, {label}")
        exact = 1 / np.abs(1 - design.kr_response(f) * design.learning_gain(f) * (1 + data["deltas"]["nominal"][v]))
        ax.loglog(f, exact, "--", color="k", lw=1, label="exact bound, nominal")
        ax.set_title(v)
        ax.set_ylim(1e-2, 1e4)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    for ax in axes[2:]:
        ax.set_xlabel("frequency (Hz)")
    for ax in axes[::2]:
        ax.set_ylabel("magnitude")
    fig.suptitle("|q| against 1/|Delta| (robust stability: |q| below the bound)")
    _save(fig, path)


def draw_sensitivity(data: dict, path: Path) -> None:
    fig = _figure(11, 8)
    top, bottom = fig.subplots(2, 1)
    valves = data["design"]["valves"]
    for v in VALVE_NAMES:
        s = data["sensitivity"][v]
        top.semilogx(s["freq_1000_hz"], s["db_1000"], color=VALVE_COLOURS[v], lw=0.6, label=v)
        bottom.plot(s["freq_1200_hz"], s["db_1200"], color=VALVE_COLOURS[v], lw=0.6, label=v)
    worst = max(VALVE_NAMES, key=lambda v: valves[v]["sensitivity_10hz_as_harmonic"]["abs"])
    s10 = valves[worst]["sensitivity_10hz_as_harmonic"]
    bottom.plot([10.0], [s10["db"]], "kv", ms=8)
    bottom.annotate(f"10 Hz: {s10['db']:.0f} dB ({worst}); paper -75 dB", (10.0, s10["db"]), xytext=(14, s10["db"] + 8),
                    fontsize=9)
    bottom.axhline(_db(PAPER_SENSITIVITY_10HZ), color="grey", ls=":", lw=1)
    top.set_title(f"1000 rpm: period {int(round(data['config'].fs_hz * 120 / HARMONICS_RPM))} ticks, harmonics every "
                  f"{HARMONICS_RPM / 120:.2f} Hz")
    bottom.set_title(f"1200 rpm: period {int(round(data['config'].fs_hz / 10))} ticks, harmonics every 10 Hz")
    top.set_xlim(1, data["config"].fs_hz / 2)
    bottom.set_xlim(0, 120)
    for ax in (top, bottom):
        ax.set_ylabel("|S| (dB)")
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylim(-140, 20)
        ax.grid(True, which="both", alpha=0.3)
    top.legend(fontsize=8, loc="lower right")
    _save(fig, path)


def draw_harmonics(data: dict, path: Path) -> None:
    fig = _figure(10, 5.5)
    ax = fig.subplots()
    n = np.arange(1, HARMONICS_MAX + 1)
    for v, err in data["harmonics"].items():
        ax.semilogy(n, err, color=VALVE_COLOURS[v], lw=1.2, label=v)
    ax.axhline(STEADY_BOUND_MM, color="k", ls="--", lw=1, label=f"{STEADY_BOUND_MM} mm bound")
    ax.axvline(HARMONICS_PAPER, color="grey", ls=":", lw=1, label=f"the paper's {HARMONICS_PAPER} harmonics")
    ax.set_xlabel("harmonics passed N (of the 720 deg cycle)")
    ax.set_ylabel("max error left (mm)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    f1 = data["harmonics_f1_hz"]
    top = ax.secondary_xaxis("top", functions=(lambda x: x * f1, lambda x: x / f1))
    top.set_xlabel("bandwidth at 1000 rpm (Hz)")
    _save(fig, path)


def draw_transient(run: dict, valves: tuple, window: tuple[int, int], path: Path, title: str) -> None:
    """Per valve: desired and measured lift, and the error, over the window's cycles; then every
    cycle's max |error| of the four valves against the bounds."""
    trace, result = run["trace"], run["result"]
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    lo, hi = window
    keep = (trace.cycle >= lo) & (trace.cycle <= hi)
    t = trace.time_s[keep]
    cycles = trace.cycle[keep]
    starts = np.nonzero(np.diff(cycles, prepend=cycles[0] - 1))[0]
    fig = _figure(12, 2.6 * (2 * len(valves) + 1))
    axes = fig.subplots(2 * len(valves) + 1, 1)
    label_every = max(1, (hi - lo + 1) // 12)
    for i, v in enumerate(valves):
        j = VALVE_NAMES.index(v)
        lift, err = axes[2 * i], axes[2 * i + 1]
        lift.plot(t, trace.desired_mm[keep, j], color="k", lw=1.0, label="desired")
        lift.plot(t, trace.measured_mm[keep, j], color=VALVE_COLOURS[v], lw=0.8, label="measured (LVDT)")
        err.plot(t, trace.desired_mm[keep, j] - trace.measured_mm[keep, j], color=VALVE_COLOURS[v], lw=0.6)
        lift.set_ylabel(f"{v}\nlift (mm)")
        err.set_ylabel("error (mm)")
        for ax in (lift, err):
            ax.set_xlim(t[0], t[-1])
            ax.grid(True, alpha=0.3)
            for s in starts:
                ax.axvline(t[s], color="grey", lw=0.5, ls=":")
        for n, s in enumerate(starts):
            if n % label_every == 0:
                lift.text(t[s], 1.0, f" cycle {cycles[s]}" if n == 0 else f" {cycles[s]}", transform=lift.get_xaxis_transform(), va="bottom", fontsize=8)
        lift.legend(fontsize=8, loc="upper right")
    axes[-2].set_xlabel("time (s)")
    per_cycle = axes[-1]
    rows = result["cycles"]
    for v in VALVE_NAMES:
        per_cycle.semilogy([r["cycle"] for r in rows], [_or_nan(r["valves"][v]["max_abs_error_mm"]) for r in rows], "o-",
                           color=VALVE_COLOURS[v], ms=3, lw=0.8, label=v)
    bounds = run["bounds"]
    if bounds:
        per_cycle.hlines(list(bounds.values()), [c - 0.4 for c in bounds], [c + 0.4 for c in bounds], color="k", lw=2,
                         label="bound")
    for c in result["changes"]:
        per_cycle.axvline(c["cycle"] - 0.5, color="grey", ls="--", lw=1)
    per_cycle.axvspan(lo - 0.5, hi + 0.5, color="yellow", alpha=0.15, label="traced above")
    per_cycle.set_xlabel("cycle")
    per_cycle.set_ylabel("max |error| per cycle (mm)")
    per_cycle.xaxis.set_major_locator(MaxNLocator(integer=True))
    per_cycle.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
    per_cycle.yaxis.set_minor_formatter(FuncFormatter(lambda y, _: f"{y:g}" if f"{y:.0e}"[0] in "25" else ""))
    per_cycle.grid(True, which="both", alpha=0.3)
    per_cycle.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.06 if run["scenario"].name == "speed-transient" else 1.0, 1.0))
    if run["scenario"].name == "speed-transient":
        rpm_ax = per_cycle.twinx()
        rpm_ax.plot([r["cycle"] for r in rows], [r["rpm_mean"] for r in rows], color="grey", lw=1)
        rpm_ax.set_ylabel("rpm (grey)")
    fig.suptitle(title)
    _save(fig, path)


def transient_windows(data: dict) -> dict:
    """figure file -> (scenario name, valves, (first cycle, last cycle), title) of each transient figure."""
    out = {}
    for file, (name, valves, change_index, (a, b), title) in TRANSIENT_FIGURES.items():
        result = data["runs"][name]["result"]
        last = len(result["cycles"])
        if change_index is None:
            lo, hi = a, b
        else:
            c0 = result["changes"][change_index]["cycle"]
            lo, hi = c0 + a, c0 + b
        out[file] = (name, valves, (max(1, lo), min(last, hi)), f"{FIGURES[file][0]}: {title}")
    return out


def draw_first_cycles(data: dict, path: Path) -> None:
    first = data["first_cycles"]
    cases = list(first)
    plants = list(FIRST_CYCLE_GOAL_MM)
    fig = _figure(12.0, 4.2)
    axes = fig.subplots(1, len(plants), sharey=True)
    x = np.arange(len(cases))
    for ax, plant in zip(axes, plants):
        without = [first[c][plant]["without"] for c in cases]
        with_twin = [first[c][plant]["with"] for c in cases]
        ax.bar(x - 0.2, without, 0.4, label="without the twin", color="#c44")
        ax.bar(x + 0.2, with_twin, 0.4, label="with the twin", color="#48a")
        ax.axhline(FIRST_CYCLE_GOAL_MM[plant], color="k", ls="--", lw=1)
        ax.set_yscale("log")
        ax.set_xticks(x, cases, rotation=35, ha="right", fontsize=8)
        ax.set_title(f"{plant} plant", fontsize=10)
        ax.grid(True, axis="y", which="both", alpha=0.3)
    axes[0].set_ylabel("first cycle: worst max |error| (mm)")
    axes[0].legend(fontsize=8)
    _save(fig, path)


def write_figures(data: dict, out_dir: Path, progress: Callable[[str], None] = lambda line: None) -> list[str]:
    """Draw every figure into out_dir; returns the file names, in FIGURES order."""
    draw = {"fig04_harmonics.png": lambda p: draw_harmonics(data, p),
            "first_cycles.png": lambda p: draw_first_cycles(data, p),
            "fig05_frequency_response.png": lambda p: draw_frequency_response(data, p),
            "fig06_q_vs_inverse_delta.png": lambda p: draw_q_vs_delta(data, p),
            "fig07_sensitivity.png": lambda p: draw_sensitivity(data, p)}
    for file, (name, valves, window, title) in transient_windows(data).items():
        draw[file] = (lambda p, name=name, valves=valves, window=window, title=title:
                      draw_transient(data["runs"][name], valves, window, p, title))
    for file in FIGURES:
        progress(f"  drawing {file}")
        draw[file](out_dir / file)
    return list(FIGURES)


# ---------------------------------------------------------------------------------------- the page
PAGE_STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1200px; margin: 2em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.92em; }
th, td { border: 1px solid #bbb; padding: 0.3em 0.6em; text-align: left; vertical-align: top; }
th { background: #eee; }
td.run { font-variant-numeric: tabular-nums; white-space: nowrap; }
td.met { color: #060; } td.notmet { color: #a00; font-weight: bold; }
figure { margin: 2em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.92em; color: #444; }
details table { font-size: 0.85em; }
"""


def figure_notes(data: dict, table: list[Row]) -> dict:
    """figure file -> a sentence with this run's numbers, appended to its caption."""
    rows = {r.key: r for r in table}
    ramp_ms = data["runs"]["steady"]["scenario"].strategy.valves["exhaust_front"][0].ramp_ms
    return {
        "fig04_harmonics.png": f" With this build's {ramp_ms:g} ms ramps, {HARMONICS_PAPER} harmonics leave "
                               f"{rows['harmonics_10_error_mm'].shown}; {rows['harmonics_for_bound'].shown} harmonics "
                               f"keep it within {STEADY_BOUND_MM} mm. The repetitive loop passes far more (q's cut-off "
                               f"is {data['config'].q_cutoff_hz:g} Hz, Fig. 7).",
        "fig05_frequency_response.png": f" Up to {MODEL_MATCH_UP_TO_HZ:g} Hz they differ by at most "
                                        f"{rows['model_mismatch_db'].shown} and {rows['model_mismatch_deg'].shown}.",
        "fig06_q_vs_inverse_delta.png": f" Margins (worst valve): nominal {rows['robust_margin_nominal'].shown}, 10 % "
                                        f"slower {rows['robust_margin_slower'].shown}, 10 % faster "
                                        f"{rows['robust_margin_faster'].shown}.",
    }


def render_html(data: dict, table: list[Row], figures: list[str], *, total_wall_s: float | None = None) -> str:
    """The report page: the table, the figures (referenced by file name), the per-cycle figures."""
    e = html.escape
    runs = data["runs"]
    mismatch = max(r["mismatch_mm"] for r in runs.values())
    import matplotlib

    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">', "<title>FFVA report</title>",
        f"<style>{PAGE_STYLE}</style></head><body>",
        "<h1>FFVA controller: the paper's figures from this build</h1>",
        "<p>Sun and Kuo, <i>Transient control of electro-hydraulic fully flexible engine valve actuation system</i>, "
        "IEEE TCST 18(3), 2010: each figure the paper reports, redrawn from the plant emulator and the controller of "
        "this build (nominal emulated rig with LVDT noise, default seed). The figure numbers are the paper's.</p>",
        "<h2>The paper's numbers and this run's</h2>",
        "<table><tr><th>figure</th><th>quantity (worst valve)</th><th>paper</th><th>held to</th><th>this run</th>"
        "<th>verdict</th></tr>",
    ]
    for row in table:
        cls = {"met": "met", "not met": "notmet"}.get(row.verdict, "")
        parts.append(f'<tr data-key="{e(row.key)}"><td>{e(row.figure)}</td><td>{e(row.quantity)}</td><td>{e(row.paper)}</td>'
                     f'<td>{e(row.bound)}</td><td class="run" data-value="{row.value!r}">{e(row.shown)}</td><td class="{cls}">{e(row.verdict)}</td></tr>')
    parts.append("</table>")
    parts.append("<p>\"Held to\" is the paper's number, or where the paper gives none, the bound of the controller "
                 "issue (its acceptance figures, which restate the paper's). Errors are desired lift minus LVDT "
                 "reading, the largest over a cycle and over the four valves.</p>")
    parts.append("<h2>How this was run</h2><ul>")
    for name, r in runs.items():
        parts.append(f"<li><b>{e(name)}</b>: {e(r['scenario'].description)}; all {r['scenario'].cycles} cycles of the "
                     f"built-in scenario, seed {r['result']['seed']}, {r['result']['fs_hz']:g} Hz, "
                     f"{r['result']['realtime_factor']:.1f}x real time</li>")
    parts.append("</ul>")
    parts.append(f'<p>No scenario was shortened. Each was run twice: through <code>simulate.run</code> (the per-cycle '
                 f'figures above and below) and stepped again tick by tick for the traces; the two runs\' per-cycle '
                 f'max errors differ by at most <span data-key="trace_mismatch_mm" data-value="{mismatch!r}">'
                 f'{mismatch:.3g} mm</span> ({"identical" if mismatch == 0 else "not identical"}).</p>')
    d = data["design"]
    parts.append(f"<p>Design: q = {e(d['q'])}; kr = {e(d['valves'][VALVE_NAMES[0]]['kr_shape'])}; models linearised from "
                 f"the emulator at a 5 mm hold. Delta measured on the emulator (noise off) at {RESPONSE_FREQS_HZ.size} "
                 f"frequencies from {RESPONSE_FREQS_HZ[0]:g} to {RESPONSE_FREQS_HZ[-1]:g} Hz; the margins in the table "
                 f"are <code>ffva design</code>'s ({DELTA_FREQS_HZ.size} frequencies).</p>")
    wall = "; ".join(f"{e(k)} {v:.1f} s" for k, v in data["wall_s"].items())
    total = f"; total {total_wall_s:.0f} s" if total_wall_s is not None else ""
    parts.append(f"<p>Wall time: {wall}{total}. Python {e(platform.python_version())}, numpy {e(np.__version__)}, "
                 f"matplotlib {e(matplotlib.__version__)}.</p>")
    parts.append("<h2>Figures</h2>")
    notes = figure_notes(data, table)
    for file in figures:
        number, caption = FIGURES[file]
        parts.append(f'<figure id="{e(file[:-4])}"><img src="{e(file)}" alt="{e(number)}">'
                     f"<figcaption><b>{e(number)}.</b> {e(caption + notes.get(file, ''))}</figcaption></figure>")
    parts.append("<h2>First cycles of shapes never run</h2><p>The worst valve's max |error| (mm) in the first cycle "
                 "of a change (the largest over the transient's changes), without and with the twin (<code>ffva "
                 "simulate --twin</code>), as in the figure above; in green where it meets the goal.</p>"
                 "<table><tr><th>transient</th>"
                 + "".join(f"<th>{e(p)}: without</th><th>{e(p)}: with the twin</th>" for p in FIRST_CYCLE_GOAL_MM)
                 + "</tr>")
    for case, per_plant in data["first_cycles"].items():
        cells = []
        for plant, goal in FIRST_CYCLE_GOAL_MM.items():
            without, with_twin = per_plant[plant]["without"], per_plant[plant]["with"]
            cls = "met" if with_twin <= goal else "notmet"
            cells.append(f'<td class="run" data-value="{without!r}">{without:.3f}</td>'
                         f'<td class="run {cls}" data-value="{with_twin!r}">{with_twin:.3f}</td>')
        parts.append(f'<tr data-case="{e(case)}"><td>{e(case)}</td>{"".join(cells)}</tr>')
    parts.append("</table><p>Every cycle from the one before the first change on (worst valve, mm):</p>")
    for case, per_plant in data["first_cycles"].items():
        changes = ", ".join(str(c) for c in data["first_cycle_changes"][case])
        parts.append(f"<details><summary>{e(case)} (changes at cycle {e(changes)})</summary><table><tr><th>cycle</th>"
                     + "".join(f"<th>{e(p)}: without</th><th>{e(p)}: with the twin</th>" for p in FIRST_CYCLE_GOAL_MM)
                     + "</tr>")
        for cycle in per_plant["nominal"]["cycles"]["with"]:
            parts.append(f"<tr><td>{cycle}</td>" + "".join(
                f"<td>{per_plant[p]['cycles'][k].get(cycle, math.nan):.3f}</td>"
                for p in FIRST_CYCLE_GOAL_MM for k in ("without", "with")) + "</tr>")
        parts.append("</table></details>")
    parts.append("<h2>Per-cycle figures</h2><p>Max |error| (mm) per cycle and valve, and the bound the cycle is held "
                 "to, from <code>simulate.run</code>.</p>")
    for name, r in runs.items():
        parts.append(f"<details><summary>{e(name)}</summary><table><tr><th>cycle</th><th>rpm</th>"
                     + "".join(f"<th>{e(v)}</th>" for v in VALVE_NAMES) + "<th>bound</th><th>strategy</th></tr>")
        for row in r["result"]["cycles"]:
            bound = r["bounds"].get(row["cycle"])
            parts.append(f"<tr><td>{row['cycle']}</td><td>{row['rpm_mean']:.0f}</td>"
                         + "".join("<td>not valid</td>" if row["valves"][v]["max_abs_error_mm"] is None
                                   else f"<td>{row['valves'][v]['max_abs_error_mm']:.3f}</td>" for v in VALVE_NAMES)
                         + f"<td>{'' if bound is None else f'{bound:g}'}</td><td>{e(str(row['strategy']))}</td></tr>")
        parts.append("</table></details>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_report(out_dir: str | Path, progress: Callable[[str], None] = lambda line: None) -> dict:
    """Run everything and write the PNGs and index.html into out_dir (created if absent, files
    overwritten). Returns {"index": path, "figures": [paths], "table": [Row], "wall_s": seconds}."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise NotADirectoryError(f"{out_dir} is a file, not a directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = collect(progress)
    table = paper_table(data)
    progress(f"drawing {len(FIGURES)} figures")
    figures = write_figures(data, out_dir, progress)
    total = time.perf_counter() - t0
    index = out_dir / "index.html"
    index.write_text(render_html(data, table, figures, total_wall_s=total), encoding="utf-8")
    return {"index": index, "figures": [out_dir / f for f in figures], "table": table, "wall_s": total}

"""The repetitive-control design report of `ffva design`: per actuator, the model, the zero split,
b, q, kr, the robust-stability margin for the measured unmodelled dynamics, and the sensitivity.

Delta is measured, not assumed: the emulator's own small-signal response (reference of the inner
loop to LVDT, plant_emulator.linear_model.emulated_frequency_response) against the design model,
Delta = measured / model - 1, on a grid up to DELTA_MAX_HZ. Above it the response is too small to
measure through the LVDT; there the margin is stated for |Delta| <= 1, and q is all but zero anyway.
"""
from __future__ import annotations

import math

import numpy as np

from ffva_service.controller import ControllerConfig
from ffva_service.rig import VALVE_NAMES
from plant_emulator.linear_model import emulated_frequency_response
from plant_emulator.params import PlantParams
from plant_emulator.plant import ValveHeadPlant

DELTA_FREQS_HZ = np.array([10, 20, 50, 100, 150, 200, 250, 300, 400, 450, 500, 550, 600, 700, 800, 1000, 1250,
                           1500, 2000.0])
DELTA_MAX_HZ = float(DELTA_FREQS_HZ[-1])
HARMONICS_RPM = 1000.0
N_HARMONICS = 10
PAPER_SENSITIVITY_10HZ = 1.778e-4  # -75 dB


def _db(x: float) -> float:
    return 20.0 * math.log10(max(abs(x), 1e-300))


def measured_delta(models: dict, plant_params: PlantParams, fs_hz: float, freq_hz=DELTA_FREQS_HZ,
                   inner_loop_gain_v_per_mm: float | None = None) -> dict:
    """Delta(f) = measured / model - 1 per valve, the emulator (noise off) against each model."""
    quiet = plant_params.with_overrides({"all": {"lvdt_noise_mm": 0.0}})
    kp = inner_loop_gain_v_per_mm or models[VALVE_NAMES[0]].inner_loop_gain_v_per_mm
    measured = emulated_frequency_response(ValveHeadPlant(quiet, fs_hz=fs_hz, seed=0), freq_hz,
                                           inner_loop_gain_v_per_mm=kp, measure_s=0.05)
    return {v: measured[:, i] / models[v].frequency_response(freq_hz) - 1.0 for i, v in enumerate(VALVE_NAMES)}


def design_report(models: dict, config: ControllerConfig | None = None, *, plant_params: PlantParams | None = None,
                  extra_plants: dict | None = None) -> dict:
    """The report as a JSON-ready dict. plant_params is the emulated rig Delta is measured on (the
    nominal build by default); extra_plants maps a label to other PlantParams to report margins for."""
    config = config or ControllerConfig()
    plant_params = plant_params or PlantParams.built()
    fs = config.fs_hz
    deltas = measured_delta(models, plant_params, fs)
    extra = {label: measured_delta(models, p, fs) for label, p in (extra_plants or {}).items()}
    period_ticks = int(round(fs * 120.0 / HARMONICS_RPM))
    harmonics = np.arange(1, N_HARMONICS + 1) * HARMONICS_RPM / 120.0
    fine = np.linspace(1.0, fs / 2 * 0.999, 2000)
    valves = {}
    for valve in VALVE_NAMES:
        model = models[valve]
        design = config.repetitive_design(model)
        delta = deltas[valve]
        margin, at_hz = design.stability_margin(DELTA_FREQS_HZ, delta)
        above = fine[fine > DELTA_MAX_HZ]
        # any |Delta| <= 1: |1 - kr g (1 + Delta)| <= |1 - kr g| + |kr g| (the same bound ffva identify uses)
        worst_above = float(np.min(design.margin_for_any_delta(above)))
        s_harm = design.sensitivity(harmonics, period_ticks)
        s_10 = design.sensitivity([10.0], period_ticks)[0]
        s_10_harmonic = design.sensitivity([10.0], int(round(fs / 10.0)))[0]
        valves[valve] = {
            "model": {"delay_ticks": model.delay_ticks, "a": list(model.a), "b": list(model.b),
                      "poles": [_c(z) for z in model.poles()], "inner_loop_gain_v_per_mm": model.inner_loop_gain_v_per_mm,
                      "source": model.source},
            "zero_split": {"b_plus_zeros": [_c(z) for z in design.split.zeros_plus],
                           "b_minus_zeros": [_c(z) for z in design.split.zeros_minus],
                           "b_plus": list(map(float, design.split.b_plus)), "b_minus": list(map(float, design.split.b_minus))},
            "b": design.b_scale,
            "q": design.q_label,
            "kr": design.kr,
            "kr_shape": design.kr_label,
            "delta": {"freq_hz": DELTA_FREQS_HZ.tolist(), "abs": np.abs(delta).tolist(),
                      "one_plus_delta_deg": np.degrees(np.angle(1 + delta)).tolist()},
            "robust_margin": {"min": margin, "at_hz": at_hz, "measured_up_to_hz": DELTA_MAX_HZ,
                              "above_measured_for_abs_delta_1": worst_above},
            "robust_margin_other_plants": {label: dict(zip(("min", "at_hz"), design.stability_margin(DELTA_FREQS_HZ, d[valve])))
                                           for label, d in extra.items()},
            "sensitivity_harmonics": [{"freq_hz": float(f), "abs": float(abs(s)), "db": _db(s)} for f, s in zip(harmonics, s_harm)],
            "sensitivity_10hz": {"abs": float(abs(s_10)), "db": _db(s_10), "period_ticks": period_ticks},
            "sensitivity_10hz_as_harmonic": {"abs": float(abs(s_10_harmonic)), "db": _db(s_10_harmonic),
                                             "period_ticks": int(round(fs / 10.0))},
        }
    return {"fs_hz": fs, "harmonics_of_rpm": HARMONICS_RPM, "paper_sensitivity_10hz": PAPER_SENSITIVITY_10HZ,
            "q": valves[VALVE_NAMES[0]]["q"], "kr": config.kr, "valves": valves}


def _c(z: complex) -> list[float]:
    return [float(np.real(z)), float(np.imag(z))]


def format_report(report: dict) -> str:
    lines = [f"Robust repetitive control design at {report['fs_hz']:g} Hz; q = {report['q']}, kr = {report['valves'][VALVE_NAMES[0]]['kr_shape']}"]
    for valve, r in report["valves"].items():
        m = r["model"]
        zp = ", ".join(f"{z[0]:.4f}{z[1]:+.4f}j" if abs(z[1]) > 1e-9 else f"{z[0]:.4f}" for z in r["zero_split"]["b_plus_zeros"])
        zm = ", ".join(f"{z[0]:.4f}{z[1]:+.4f}j" if abs(z[1]) > 1e-9 else f"{z[0]:.4f}" for z in r["zero_split"]["b_minus_zeros"])
        rm = r["robust_margin"]
        lines += [
            f"\n{valve}",
            f"  model: d = {m['delay_ticks']}, A order {len(m['a']) - 1}, B order {len(m['b']) - 1}, inner-loop gain "
            f"{m['inner_loop_gain_v_per_mm']:g} V/mm ({m['source']})",
            f"  zeros cancelled (B+): {zp or '-'}",
            f"  zeros kept (B-): {zm or '-'}",
            f"  b = max|B-|^2 = {r['b']:.4g}",
            f"  robust margin min_f 1 - |q||1 - kr |B-|^2/b (1+Delta)| = {rm['min']:.3f} at {rm['at_hz']:g} Hz "
            f"(Delta measured on the emulator up to {rm['measured_up_to_hz']:g} Hz; above, for |Delta| = 1: "
            f"{rm['above_measured_for_abs_delta_1']:.3f})",
        ]
        for label, o in r["robust_margin_other_plants"].items():
            lines.append(f"    with the {label} plant: {o['min']:.3f} at {o['at_hz']:g} Hz")
        harm = "  ".join(f"{h['freq_hz']:.1f} Hz {h['db']:.0f} dB" for h in r["sensitivity_harmonics"])
        lines.append(f"  sensitivity at the harmonics of {report['harmonics_of_rpm']:g} rpm: {harm}")
        s10 = r["sensitivity_10hz"]
        s10h = r["sensitivity_10hz_as_harmonic"]
        lines.append(f"  sensitivity at 10 Hz: {s10['db']:.1f} dB (between harmonics of {report['harmonics_of_rpm']:g} rpm); "
                     f"as a harmonic (period {s10h['period_ticks']} ticks): {s10h['abs']:.3g} = {s10h['db']:.0f} dB "
                     f"(paper: {report['paper_sensitivity_10hz']:.4g} = -75 dB)")
    return "\n".join(lines)

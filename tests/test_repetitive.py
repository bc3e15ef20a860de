"""Robust repetitive control design: zero split, zero-phase learning, q, margins, and the controller's
bookkeeping on a plant equal to its model (docs/control-method.md)."""
import numpy as np
import pytest
from scipy import signal

from ffva_service.controller import ControllerConfig, HeadController
from ffva_service.profile import SegmentTiming
from ffva_service.repetitive import RepetitiveDesign, kr_filter_taps, q_filter_taps, split_zeros
from ffva_service.strategy import preset
from plant_emulator.linear_model import LinearHeadPlant, design_models
from plant_emulator.params import PlantParams


def test_zero_split_keeps_the_sampling_zeros_out_of_the_inverse(rig_models):
    m = rig_models["intake_front"]
    split = split_zeros(np.array(m.b))
    assert np.all(np.abs(split.zeros_plus) < 1.0)
    assert np.all(np.abs(split.zeros_minus) > 1.0) and split.zeros_minus.size >= 1
    assert np.allclose(np.polymul(split.b_plus, split.b_minus), m.b, rtol=1e-9, atol=1e-12 * max(abs(np.array(m.b))))


def test_learning_filter_makes_plant_times_filter_zero_phase_and_at_most_one(rig_models):
    m = rig_models["exhaust_rear"]
    d = RepetitiveDesign.from_model(m)
    f = np.linspace(1, 4999, 500)
    g = d.learning_gain(f)
    assert g.max() == pytest.approx(1.0, abs=1e-3) and g.min() > 0
    # Time domain on a long sinusoid: G (L e) must equal |B-|^2/b e, in phase.
    n = 4000
    k = np.arange(n)
    for f_hz in (50.0, 300.0, 900.0):
        e = np.sin(2 * np.pi * f_hz * k / m.fs_hz)
        le = d.learning_filter(e)
        num = np.concatenate([np.zeros(m.delay_ticks), m.b])
        y = signal.lfilter(num, m.a, le)
        mid = slice(1000, 3000)
        gain = d.learning_gain([f_hz])[0]
        assert np.max(np.abs(y[mid] - gain * e[mid])) < 0.02 * gain + 1e-3, f"{f_hz} Hz"


def test_q_filters_are_zero_phase_low_passes_never_above_one():
    for kw in ({"q_order": 2}, {"q_cutoff_hz": 700.0, "q_taps": 61}):
        taps, _ = q_filter_taps(10_000.0, **kw)
        assert np.allclose(taps, taps[::-1])  # symmetric: zero phase
        w = np.linspace(0, np.pi, 2001)
        half = (len(taps) - 1) // 2
        resp = np.real(np.exp(-1j * np.outer(w, np.arange(-half, half + 1))) @ taps)
        assert resp[0] == pytest.approx(1.0, abs=1e-3) and np.abs(resp).max() <= 1.0 + 1e-12
    with pytest.raises(ValueError, match="q_cutoff_hz must lie in"):
        q_filter_taps(10_000.0, q_cutoff_hz=6000.0)
    with pytest.raises(ValueError, match="q_taps must be odd"):
        q_filter_taps(10_000.0, q_cutoff_hz=700.0, q_taps=40)
    with pytest.raises(ValueError, match="kr must lie in"):
        RepetitiveDesign.from_model(design_models(PlantParams.built())["intake_front"], kr=0.0)


def test_stability_margin_sees_the_unmodelled_dynamics(rig_models):
    d = ControllerConfig().repetitive_design(rig_models["intake_front"])
    f = np.array([10.0, 100.0, 500.0, 2000.0])
    margin, _ = d.stability_margin(f, np.zeros(f.size))
    # The model is exact: only |q| < 1, |B-|^2/b < 1 and kr(f) away from 1 cost margin.
    kr = d.kr_response(f)
    assert kr[0] == pytest.approx(1.15, abs=1e-3) and kr[-1] == pytest.approx(0.75, abs=1e-3)
    expected = np.min(1 - np.abs(d.q_response(f)) * np.abs(1 - kr * d.learning_gain(f)))
    assert margin == pytest.approx(expected) and 0.8 < margin <= 1.0
    # A plant with 100 % more gain and 120 deg more lag at 500 Hz breaks the condition there.
    delta = np.zeros(f.size, dtype=complex)
    delta[2] = 2.0 * np.exp(-1j * np.radians(120)) - 1
    margin, at = d.stability_margin(f, delta)
    assert margin < 0 and at == 500.0


def test_segment_update_reads_the_real_record_not_replicated_noise(rig_models):
    """The learning filter inverts the plant; q must see L e over the extended record, so that white
    noise in the error record comes out of the update small, also at the segment's ends."""
    d = RepetitiveDesign.from_model(rig_models["intake_front"], q_cutoff_hz=700.0, q_taps=61)
    timing = SegmentTiming.from_ms(4.1, 10_000.0)
    p_u, p_e = d.update_matrices(timing.ticks, timing.fade_window(), tail_ticks=30)
    noise_gain = np.sqrt((p_e**2).sum(axis=1))
    assert noise_gain.max() < 5.0
    assert np.linalg.norm(p_u, 2) <= 1.0 + 1e-9  # the memory itself is never amplified


def test_bookkeeping_on_a_plant_equal_to_the_model(rig_params, rig_models):
    """No noise, no model error: the error falls to the floor q allows, and stays there (kr = 1.15 at low
    frequencies overshoots by 15 % a cycle, so the floor is reached by the fourth cycle)."""
    plant = LinearHeadPlant(rig_params)
    controller = HeadController(rig_models, preset("hcci-recompression"), ControllerConfig(warm_start=False))
    sample, _ = plant.reset()
    per_cycle = []
    while len(per_cycle) < 8:
        command, status = controller.step(sample, plant.dt)
        sample, _ = plant.step(command)
        if status.cycle_summary:
            per_cycle.append(max(v["max_abs_error_mm"] for v in status.cycle_summary["valves"].values()))
    assert per_cycle[0] > 2.0  # the inner loop alone lags the 4 mm ramp by about a millisecond
    assert per_cycle[2] < 0.06 and all(e < 0.03 for e in per_cycle[3:]), per_cycle
    assert max(per_cycle[3:]) - min(per_cycle[3:]) < 0.005  # settled: no drift, no random walk
    # A warm start (the segment learned offline on the model) starts the first cycle near that floor;
    # what is left is the seat regulator settling the inner loop's holding offset.
    warm = HeadController(rig_models, preset("hcci-recompression"))
    sample, _ = plant.reset()
    while True:
        command, status = warm.step(sample, plant.dt)
        sample, _ = plant.step(command)
        if status.cycle_summary:
            first = max(v["max_abs_error_mm"] for v in status.cycle_summary["valves"].values())
            assert first < 0.15 and first < per_cycle[0] / 20
            break


def test_shaped_learning_gain_is_zero_phase_and_checked():
    taps, label = kr_filter_taps(10_000.0, 1.15, 0.75, 400.0)
    assert np.allclose(taps, taps[::-1]) and taps.sum() == pytest.approx(1.15)
    assert "1.15 at low frequencies blending to 0.75 around 400 Hz" in label
    assert kr_filter_taps(10_000.0, 0.8, None, 400.0)[0].tolist() == [0.8]
    with pytest.raises(ValueError, match="kr_high must lie in"):
        kr_filter_taps(10_000.0, 1.0, 1.2, 400.0)
    with pytest.raises(ValueError, match="kr_corner_hz must lie in"):
        kr_filter_taps(10_000.0, 1.0, 0.75, 6000.0)
    with pytest.raises(ValueError, match="kr_high must lie in"):
        ControllerConfig(kr_high=0.0)


def test_the_default_tuning_scales_down_for_a_slow_loop():
    assert (ControllerConfig.at_rate(10_000.0).q_cutoff_hz, ControllerConfig.at_rate(10_000.0).kr_corner_hz) == (1000.0, 400.0)
    slow = ControllerConfig.at_rate(2_000.0, learning=False)
    assert slow.q_cutoff_hz == pytest.approx(700.0) and slow.kr_corner_hz == pytest.approx(280.0) and not slow.learning
    with pytest.raises(ValueError, match="q_cutoff_hz must lie in"):
        q_filter_taps(2_000.0, q_cutoff_hz=ControllerConfig().q_cutoff_hz)

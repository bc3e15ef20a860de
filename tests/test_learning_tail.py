"""The error record of a ramp segment runs on past the segment's end for the half-length of the
learning gain's zero-phase smoothing (q convolved with kr), not a fixed time."""
import numpy as np

from ffva_service import control_kernel as K
from ffva_service.controller import ControllerConfig, HeadController
from ffva_service.strategy import preset
from plant_emulator.plant import ValveHeadPlant


def test_the_tail_is_the_half_length_of_q_times_kr(rig_models):
    cfg = ControllerConfig()
    design = cfg.repetitive_design(rig_models["intake_front"])
    taps = np.convolve(design.q_taps, design.kr_taps)
    assert taps.size == 61 + 41 - 1
    assert cfg.learning_tail_ticks() == (taps.size - 1) // 2 == 50  # 5 ms at 10 kHz
    assert ControllerConfig.at_rate(2000.0).learning_tail_ticks() == 50  # counted in taps: the same at any rate
    assert ControllerConfig(q_cutoff_hz=None, q_order=2).learning_tail_ticks() == 2 + 20  # binomial q: 5 taps
    assert ControllerConfig(q_cutoff_hz=None, q_order=2, kr_high=None).learning_tail_ticks() == 2  # kr a constant


def test_a_segment_is_learned_from_its_record_and_that_many_ticks_after_it(rig_models, rig_params):
    controller = HeadController(rig_models, preset("hcci-recompression"))
    plant = ValveHeadPlant(rig_params, seed=3)
    sample, _ = plant.reset()
    opened, recorded = {}, {}  # per valve: the tick of each segment end / record end (openings)
    for tick in range(int(2 * 0.12 * plant.fs_hz)):  # two cycles at 1000 rpm
        command, status = controller.step(sample, plant.dt)
        for v in range(4):
            done = controller._kernel.done_bits(v)
            if done & K.DONE_OPENED:
                opened.setdefault(v, []).append(tick)
            if done & K.DONE_OPEN_RECORDED:
                recorded.setdefault(v, []).append(tick)
        sample, _ = plant.step(command)
    assert sorted(opened) == sorted(recorded) == [0, 1, 2, 3]
    for v in range(4):
        assert len(opened[v]) >= 1
        assert [r - o for o, r in zip(opened[v], recorded[v])] == [50] * len(opened[v])
    assert controller.counters["segments_learned"] >= 8 and controller.counters["segments_not_learned"] == 0

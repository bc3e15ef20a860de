"""The encoder reading and the true-error bookkeeping that `ffva simulate`'s two paths share (the fast
path itself: tests/test_simulate.py, fused against step by step)."""
import math

import numpy as np
import pytest

from ffva_service.tools.fast_path import record_true_error
from plant_emulator.engine import encoder_reading


def test_the_encoder_reads_whole_counts_within_the_cycle():
    assert encoder_reading(0.3, 0.1) == (3, pytest.approx(0.3))  # 0.3 / 0.1 is 2.9999999999999996
    assert encoder_reading(719.96, 0.1) == (7199, pytest.approx(719.9))
    count, deg = encoder_reading(720.05, 0.1)
    assert count == 7200 and deg == 0.0
    assert isinstance(count, int) and isinstance(deg, float)


def test_the_true_error_keeps_the_max_and_a_nan():
    acc = np.zeros(4)
    record_true_error(acc, (1.0, 2.0, 3.0, 4.0), np.array([1.5, 1.0, 3.0, 4.25]))
    assert acc.tolist() == [0.5, 1.0, 0.0, 0.25]
    record_true_error(acc, np.array([1.0, 2.0, math.nan, 4.0]), np.array([1.25, 2.0, 0.0, 5.0]))
    assert acc[:2].tolist() == [0.5, 1.0] and math.isnan(acc[2]) and acc[3] == 1.0
    record_true_error(acc, (9.0, 9.0, 9.0, 9.0), np.zeros(4))
    assert math.isnan(acc[2]) and acc[3] == 9.0  # once NaN, NaN

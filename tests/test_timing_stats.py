"""The spread of timings, as statuses and benchmarks report it."""
import pytest

from ffva_service.timing_stats import timing_stats


def test_median_p99_max_and_count():
    s = timing_stats(range(1, 101))  # 1..100
    assert s == {"median": 50.5, "p99": pytest.approx(99.01), "max": 100.0, "n": 100}
    assert timing_stats([1.004, 2.006, 3.0], digits=2) == {"median": 2.01, "p99": 2.98, "max": 3.0, "n": 3}


def test_none_gives_the_empty_figure():
    assert timing_stats([]) == {"median": 0.0, "p99": 0.0, "max": 0.0, "n": 0}
    assert timing_stats((), empty=None) == {"median": None, "p99": None, "max": None, "n": 0}

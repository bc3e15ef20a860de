"""The worst valve of a cycle's figures."""
from ffva_service.tools.cycle_figures import worst


def test_worst_is_the_largest_magnitude_over_the_valves_with_a_value():
    row = {"valves": {"intake_front": {"max_abs_error_mm": 0.02, "close_error_deg": -1.5},
                      "intake_rear": {"max_abs_error_mm": 0.04, "close_error_deg": None},
                      "exhaust_front": {"max_abs_error_mm": 0.03, "close_error_deg": 0.5},
                      "exhaust_rear": {"max_abs_error_mm": 0.01, "close_error_deg": None}}}
    assert worst(row) == 0.04
    assert worst(row, "close_error_deg") == 1.5
    assert worst(row, "max_abs_error_mm", ["exhaust_front", "exhaust_rear"]) == 0.03
    assert worst(row, "close_error_deg", ["intake_rear"]) == 0.0  # no value: nothing to hold

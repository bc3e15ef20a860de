"""The worst valve of a cycle's figures, and a valve that did not track."""
from ffva_service.tools.cycle_figures import invalid_valves, within, worst

FIGURES = ("max_abs_error_mm", "rms_error_mm", "peak_lift_mm", "open_error_deg", "close_error_deg", "seat_velocity_m_s")


def test_worst_is_the_largest_magnitude_over_the_valves_with_a_value():
    row = {"valves": {"intake_front": {"max_abs_error_mm": 0.02, "close_error_deg": -1.5},
                      "intake_rear": {"max_abs_error_mm": 0.04, "close_error_deg": None},
                      "exhaust_front": {"max_abs_error_mm": 0.03, "close_error_deg": 0.5},
                      "exhaust_rear": {"max_abs_error_mm": 0.01, "close_error_deg": None}}}
    assert worst(row) == 0.04
    assert worst(row, "close_error_deg") == 1.5
    assert worst(row, "max_abs_error_mm", ["exhaust_front", "exhaust_rear"]) == 0.03
    assert worst(row, "close_error_deg", ["intake_rear"]) is None  # no value: nothing to hold, and not 0.0
    assert within(row, 0.04) and not within(row, 0.039) and within(row, 0.1, "close_error_deg", ["intake_rear"])


def test_a_valve_that_did_not_track_has_no_figure_and_the_cycle_no_worst():
    tracked = {name: 0.01 for name in FIGURES}
    row = {"valves": {"intake_front": {**tracked, "valid": True},
                      "intake_rear": {**dict.fromkeys(FIGURES), "valid": False},  # held on its seat: 0.0 mm, not shown
                      "exhaust_front": {**tracked, "max_abs_error_mm": 0.03, "valid": True},
                      "exhaust_rear": {**tracked, "valid": True}}}
    assert invalid_valves(row) == ["intake_rear"]
    for field in FIGURES:
        assert worst(row, field) is None, field  # not the other valves' figure, never 0.0
        assert not within(row, 1e9, field)
    assert worst(row, valves=["intake_front", "exhaust_front"]) == 0.03  # the valves that tracked, asked for by name
    assert invalid_valves(row, ["exhaust_rear"]) == [] and within(row, 0.05, valves=["exhaust_rear"])

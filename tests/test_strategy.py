"""Valve strategies: JSON form, transient edits, feasibility over the speed range, presets (with numbers)."""
import dataclasses
import json
import math
import re
import time

import numpy as np
import pytest

from ffva_service import profile
from ffva_service.piston import piston_drop_mm
from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import (PRESETS, RigLimits, Strategy, StrategyError, ValveEvent, Violation, check,
                                   ideal_lift_mm, preset, seat_offset_deg, validate)

LIMITS = RigLimits()
ZERO_SEAT = RigLimits(seat_level_mm=0.0)  # the ramps start on the seat: no offsets below it
R, L = 47.3, 152.0  # crank radius (stroke / 2) and rod, mm
# Both geometries: the piston dwelling on the seat, and the default dwelling 0.1 mm below it.
SEATS = [pytest.param(0.0, id="seat0"), pytest.param(-0.1, id="seat-0.1")]


def only(valve, *events, name="test"):
    """A strategy with `events` on one valve and the other valves closed."""
    return Strategy(name, {v: (events if v == valve else ()) for v in VALVE_NAMES})


def limits_of(violations):
    return sorted({v.limit for v in violations})


# First principles, independent of the code under test's geometry helpers: a piston ramp from the
# seat-dwell level `seat` (<= 0) to lift_mm crosses the seat (0 mm) where the unit ramp reaches
# -seat / (lift - seat); the opening ramp starts that long before open_deg, the closing one ends that
# long after close_deg, and the valve lifts only while the piston is above the seat.
def seat_offset(e, rpm, seat):
    """Crank angle (deg) from a ramp's start at the seat level to its crossing of the seat."""
    if seat == 0.0:
        return 0.0
    return 6.0 * rpm / 1000.0 * e.ramp_ms * profile.ramp_time_to_reach(-seat / (e.lift_mm - seat))


def piston_mm(e, theta, rpm, seat):
    """The piston over one cycle: seat level, opening ramp, lift dwell, closing ramp (1 - s), seat level."""
    ramp = 6.0 * rpm / 1000.0 * e.ramp_ms
    off = seat_offset(e, rpm, seat)
    start, end = e.open_deg - off, e.close_deg + off
    rel = np.mod(np.asarray(theta, dtype=float) - start, 720.0)
    up = profile.unit_ramp(rel / ramp)
    down = 1.0 - profile.unit_ramp((rel - (end - start - ramp)) / ramp)
    return seat + (e.lift_mm - seat) * np.minimum(up, down)


def valve_mm(e, theta, rpm, seat):
    return np.maximum(piston_mm(e, theta, rpm, seat), 0.0)


def overlap_need_deg(e, nxt, limits):
    """Seat time needed from e's close_deg to nxt's open_deg at rpm_max: flat ends, seat dwell, both offsets."""
    per_ms = 6.0 * limits.rpm_max / 1000.0
    flats = (limits.flat_pre_ms + limits.flat_post_ms + limits.min_seat_dwell_ms) * per_ms
    return flats + seat_offset(e, limits.rpm_max, limits.seat_level_mm) + seat_offset(nxt, limits.rpm_max,
                                                                                       limits.seat_level_mm)


def below_seat_text(e, nxt, limits):
    total = seat_offset(e, limits.rpm_max, limits.seat_level_mm) + seat_offset(nxt, limits.rpm_max, limits.seat_level_mm)
    return f" and {total:.1f} deg of ramp below the seat" if total else ""


# ---------------------------------------------------------------------------------------- piston
def test_piston_drop_matches_the_slider_crank_by_hand():
    assert piston_drop_mm(0.0) == 0.0
    assert piston_drop_mm(90.0) == pytest.approx(R + L - math.sqrt(L**2 - R**2)) == pytest.approx(54.8469, abs=1e-4)
    assert piston_drop_mm(180.0) == pytest.approx(2 * R)
    # 30 deg: r (1 - cos 30) + l - sqrt(l^2 - r^2 / 4) = 6.33700 + 1.85115
    assert piston_drop_mm(30.0) == pytest.approx(8.18815, abs=1e-4)
    # TDC at 0, 360, 720; symmetric about each TDC
    assert piston_drop_mm([360.0, 720.0]) == pytest.approx([0.0, 0.0], abs=1e-12)
    assert piston_drop_mm([10.0, 350.0, 370.0, 710.0]) == pytest.approx([0.940672] * 4, abs=1e-6)
    # faster than the crank alone near TDC, slower near BDC (the rod's angularity)
    assert piston_drop_mm(90.0) > R


def test_clearance_follows_the_piston_along_the_valve_axis():
    cos20 = math.cos(math.radians(20.0))
    for valve in VALVE_NAMES:
        assert LIMITS.clearance_mm(valve, 0.0) == pytest.approx(7.0)
        assert LIMITS.clearance_mm(valve, 360.0) == pytest.approx(7.0)
        assert LIMITS.clearance_mm(valve, 90.0) == pytest.approx(7.0 + 54.8469 * cos20, abs=1e-4)
    limits = RigLimits(intake_clearance_at_tdc_mm=2.0, exhaust_clearance_at_tdc_mm=3.0, valve_inclination_deg=0.0)
    assert limits.clearance_mm("intake_rear", 180.0) == pytest.approx(2.0 + 94.6)
    assert limits.clearance_mm("exhaust_rear", 180.0) == pytest.approx(3.0 + 94.6)


# ---------------------------------------------------------------------------------------- ideal lift
def test_ideal_lift_ramps_in_time_and_dwells_in_angle():
    e = ValveEvent(714, 954, 7.5, 5.6)
    ramp_deg = 6 * 600 * 5.6 / 1000  # 20.16 deg at 600 rpm
    lift = ideal_lift_mm(e, [713.0, 714.0, 714 + ramp_deg / 2, 714 + ramp_deg, 834.0, 954 - ramp_deg / 2, 954.0, 955.0],
                         600)
    assert lift == pytest.approx([0, 0, 3.75, 7.5, 7.5, 3.75, 0, 0], abs=1e-9)
    # the same angles at 3000 rpm: the ramps are five times longer in angle
    assert ideal_lift_mm(e, 714 + 5 * ramp_deg / 2, 3000) == pytest.approx(3.75)
    # wrap: the event runs through 720 = 0
    assert ideal_lift_mm(e, 10.0, 600) == pytest.approx(ideal_lift_mm(e, 730.0, 600))
    assert ideal_lift_mm(e, 234.0, 1000) == pytest.approx(0.0)
    # broadcast over speeds x angles; a lift at a fixed angle on a ramp falls with speed
    grid = ideal_lift_mm(e, np.array([[720.0, 725.0, 730.0]]), np.array([[600.0], [1200.0], [3000.0]]))
    assert grid.shape == (3, 3) and np.all(np.diff(grid, axis=0) < 0)


@pytest.mark.parametrize("rpm", [600.0, 1700.0, 3000.0])
def test_below_the_seat_the_valve_leaves_and_meets_the_seat_at_open_and_close_deg(rpm):
    seat = LIMITS.seat_level_mm
    assert seat == -0.1  # the default geometry: the piston dwells below the seat
    e = ValveEvent(100, 340, 7.0, 5.6)
    ramp = 6 * rpm / 1000 * 5.6
    tau0 = profile.ramp_time_to_reach(0.1 / 7.1)
    assert float(profile.unit_ramp(tau0)) == pytest.approx(0.1 / 7.1, rel=1e-12) and 0.1 < tau0 < 0.2
    off = ramp * tau0  # 3.15 deg at 600 rpm, 15.77 at 3000: fixed in time, longer in angle with speed
    assert float(seat_offset_deg(e, rpm, seat)) == pytest.approx(off, rel=1e-12)

    def lift(theta):
        return ideal_lift_mm(e, theta, rpm, seat)

    # on the seat exactly at open_deg and close_deg, off it just inside, on it everywhere outside
    assert lift([100.0, 340.0]) == pytest.approx([0.0, 0.0], abs=1e-9)
    assert np.all(lift([100.01, 339.99]) > 0)
    outside = np.concatenate([np.linspace(340.0, 820.0, 4801)[1:-1], [99.99, 340.01]])
    assert np.all(lift(outside) == 0.0)
    # the piston it implies: from the seat level one offset before open_deg, a ramp of ramp_ms ...
    opening = np.linspace(100 - off - 3, 100 + ramp, 400)
    expected_up = seat + 7.1 * profile.unit_ramp((opening - (100 - off)) / ramp)
    assert expected_up[0] == seat and np.any(expected_up < 0)
    assert lift(opening) == pytest.approx(np.maximum(expected_up, 0.0), abs=1e-9)
    # ... at full lift one ramp after it starts, that is ramp - offset after open_deg (not ramp after it)
    assert lift(100 - off + ramp) == pytest.approx(7.0, abs=1e-12)
    assert lift(100 - off + ramp - 0.02 * ramp) < 7.0 - 1e-6
    # ... and the closing ramp mirrored: back at the seat level one offset after close_deg
    closing = np.linspace(340 - ramp, 340 + off + 3, 400)
    expected_down = seat + 7.1 * (1 - profile.unit_ramp((closing - (340 + off - ramp)) / ramp))
    assert lift(closing) == pytest.approx(np.maximum(expected_down, 0.0), abs=1e-9)
    assert lift(340 + off - ramp) == pytest.approx(7.0, abs=1e-12)
    # the valve is lifted earlier (and longer) than with the piston dwelling on the seat
    assert np.all(lift([110.0, 330.0]) > ideal_lift_mm(e, [110.0, 330.0], rpm, 0.0))
    # seat level 0 is the old geometry, and the default of ideal_lift_mm
    theta = np.linspace(0, 720, 1441)
    assert ideal_lift_mm(e, theta, rpm) == pytest.approx(ideal_lift_mm(e, theta, rpm, 0.0), abs=0)
    assert float(seat_offset_deg(e, rpm, 0.0)) == 0.0


def test_closing_ramp_is_the_opening_ramp_mirrored():
    tau = np.linspace(0, 1, 101)
    assert profile.unit_ramp(1 - tau) == pytest.approx(1 - profile.unit_ramp(tau), abs=1e-12)


# ---------------------------------------------------------------------------------------- presets
@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_is_feasible_from_600_to_3000_rpm_with_margin(name):
    s = preset(name)
    assert s.name == name
    assert validate(s) == []
    assert check(s) is s
    assert s.valves["intake_front"] == s.valves["intake_rear"]
    assert s.valves["exhaust_front"] == s.valves["exhaust_rear"]
    for events in s.valves.values():
        for e in events:
            assert profile.ramp_velocity_peak_m_s(e.lift_mm, e.ramp_ms) <= 0.98 * 3.0
            assert profile.ramp_acceleration_peak_m_s2(e.lift_mm, e.ramp_ms) <= 0.95 * 2000.0
            assert e.duration_deg >= (2 * e.ramp_ms + 2.0) * 18.0  # 18 deg per ms at 3000 rpm


def test_presets_are_shaped_like_their_strategies():
    conv = preset("si-conventional")
    (ci,), (cx,) = conv.valves["intake_front"], conv.valves["exhaust_front"]
    assert ci.open_deg < 720 < cx.close_deg  # overlap at TDC 720 (intake 714 = -6, exhaust 726)
    assert cx.close_deg - ci.open_deg == pytest.approx(12.0)
    assert ci.lift_mm == cx.lift_mm == 7.0  # the 7 mm pockets: full lift, and held clear of the piston
    # both valves are off their seats at TDC, at every speed: a real (small) overlap
    for rpm in (600.0, 3000.0):
        assert 0 < valve_mm(ci, 720.0, rpm, LIMITS.seat_level_mm) < 3.0
        assert 0 < valve_mm(cx, 720.0, rpm, LIMITS.seat_level_mm) < 3.0

    rec, eivc = preset("hcci-recompression"), preset("si-eivc")
    (ri,), (rx,) = rec.valves["intake_front"], rec.valves["exhaust_front"]
    assert rx.close_deg == 670 and ri.open_deg == 50  # negative overlap, symmetric about TDC 720
    assert rx.lift_mm == ri.lift_mm == 4.0
    # the paper's mode switch: exhaust 4 -> 8 mm and wider, intake advanced 50 deg
    (ei,), (ex,) = eivc.valves["intake_front"], eivc.valves["exhaust_front"]
    assert ex.lift_mm == 8.0 and ex.duration_deg > rx.duration_deg + 50
    assert (ri.open_deg + 720) - (ei.open_deg + 720) == 50 and ri.close_deg - ei.close_deg == 50
    assert rec.with_phase_shift(["intake_front", "intake_rear"], -50).valves["intake_front"] == eivc.valves["intake_front"]
    assert ei.close_deg < ci.close_deg  # early intake closing

    reb = preset("hcci-rebreathing")
    small, main = reb.valves["exhaust_front"]
    assert small.lift_mm == 3.0 and 0 < small.open_deg < 180  # reopened during the intake stroke
    assert main.lift_mm == 6.5 and main.open_deg == 478
    assert len(reb.valves["intake_front"]) == 1
    # the two exhaust events fit with seat between them at rpm_max: flat ends and both ramps' parts
    # below the seat, each way round (the small event's close to the main one's open, and the main
    # one's close, before the exhaust TDC, to the small one's open in the next cycle: 65 deg, 63.3 needed)
    assert main.close_deg < 720 < small.open_deg + 720
    for e, nxt, gap in ((small, main, main.open_deg - small.close_deg), (main, small, small.open_deg + 720 - main.close_deg)):
        assert gap >= overlap_need_deg(e, nxt, LIMITS)
    assert small.open_deg + 720 - main.close_deg == 65


def test_unknown_preset_lists_the_known_ones():
    with pytest.raises(StrategyError, match="unknown preset 'diesel'; presets are si-conventional, si-eivc, "
                                            "hcci-recompression, hcci-rebreathing"):
        preset("diesel")


def test_validate_takes_well_under_50_ms():
    for s in PRESETS.values():
        validate(s)  # warm the clearance table of these limits
        t0 = time.perf_counter()
        for _ in range(20):
            validate(s)
        assert (time.perf_counter() - t0) / 20 < 0.01
    t0 = time.perf_counter()
    assert validate(preset("si-conventional"), RigLimits(piston_margin_mm=0.4)) == []  # cold table
    assert time.perf_counter() - t0 < 0.05


# ---------------------------------------------------------------------------------------- violations
def test_velocity_and_acceleration_name_valve_event_and_numbers():
    s = only("exhaust_front", ValveEvent(420, 700, 10.0, 6.0))
    with pytest.raises(StrategyError, match=re.escape(
            "exhaust_front event 0: peak velocity 3.65 m/s exceeds 3 m/s (lift 10 mm over a 6 ms ramp)")) as err:
        check(s)
    assert limits_of(err.value.violations) == ["acceleration", "velocity"]
    assert "exhaust_front event 0: peak acceleration 2087 m/s^2 exceeds 2000 m/s^2" in str(err.value)
    v = err.value.violations[0]
    assert (v.valve, v.event, v.value, v.bound) == ("exhaust_front", 0, pytest.approx(2.1875 * 10 / 6), 3.0)


def test_acceleration_alone():
    (v,) = validate(only("intake_rear", ValveEvent(60, 300, 4.0, 3.5)))
    assert v.limit == "acceleration" and v.value == pytest.approx(7.5132 * 4000 / 3.5**2)
    assert v.message == "intake_rear event 0: peak acceleration 2453 m/s^2 exceeds 2000 m/s^2 (lift 4 mm over a 3.5 ms ramp)"


@pytest.mark.parametrize("lift_mm, ramp_ms, limit, text", [
    (12.5, 10.0, "lift_range", "intake_front event 0: lift 12.5 mm outside 0.5..12 mm"),
    (0.3, 3.0, "lift_range", "intake_front event 0: lift 0.3 mm outside 0.5..12 mm"),
    (2.0, 0.8, "ramp_range", "intake_front event 0: ramp 0.8 ms outside 1..20 ms"),
])
def test_lift_and_ramp_ranges(lift_mm, ramp_ms, limit, text):
    violations = validate(only("intake_front", ValveEvent(60, 400, lift_mm, ramp_ms)))
    assert limit in limits_of(violations)
    with pytest.raises(StrategyError, match=re.escape(text)):
        check(only("intake_front", ValveEvent(60, 400, lift_mm, ramp_ms)))


def test_a_vanishing_ramp_is_a_range_violation_not_a_division_by_zero():
    # found by the API fuzz: 4e-224 ms squared underflows to 0 in the peak-acceleration formula
    violations = validate(only("intake_front", ValveEvent(60, 400, 2.0, 4e-224)))
    assert limits_of(violations) == ["ramp_range"]
    assert violations[0].message == "intake_front event 0: ramp 4e-224 ms outside 1..20 ms"


@pytest.mark.parametrize("seat", SEATS)
def test_event_that_fits_at_1000_rpm_but_not_at_3000_counts_the_flat_ends(seat):
    # The fit check is the same in both geometries: two full ramps and the flat ends inside the event
    # (with the piston below the seat the ramps really need 2 offsets less, so it is conservative).
    e = ValveEvent(750, 950, 4.0, 5.5)  # 200 deg; the two ramps alone take 198 deg at 3000 rpm
    assert 2 * 5.5 * 18 < e.duration_deg < (2 * 5.5 + 2) * 18
    s = only("intake_rear", e)
    with pytest.raises(StrategyError, match=re.escape(
            "intake_rear event 0: does not fit at 3000 rpm: 200 deg needs at least 234.0 deg for two 5.5 ms ramps "
            "and 2 ms of flat ends")) as err:
        check(s, RigLimits(seat_level_mm=seat))
    (v,) = err.value.violations
    assert (v.limit, v.value, v.bound, v.rpm) == ("event_fit", 200.0, pytest.approx(234.0), 3000.0)
    assert validate(s, RigLimits(rpm_max=1000, seat_level_mm=seat)) == []  # needs 78 deg there
    assert validate(s, RigLimits(flat_pre_ms=0, flat_post_ms=0, seat_level_mm=seat)) == []


@pytest.mark.parametrize("seat", SEATS)
def test_events_of_one_valve_must_leave_room_for_the_flat_ends(seat):
    a, b = ValveEvent(100, 300, 3.0, 3.5), ValveEvent(320, 500, 3.0, 3.5)
    s = only("exhaust_front", a, b)
    limits = RigLimits(seat_level_mm=seat)
    need = overlap_need_deg(a, b, limits)  # 36 deg, and 2 x 12.48 deg more below the seat
    assert need == pytest.approx(36.0 if seat == 0 else 60.959, abs=1e-3)
    with pytest.raises(StrategyError, match=re.escape(
            "exhaust_front event 0: overlaps event 1 at 3000 rpm: 20 deg from close_deg 300 to open_deg 320 needs "
            f"at least {need:.1f} deg for 2 ms of flat ends{below_seat_text(a, b, limits)}")) as err:
        check(s, limits)
    (v,) = err.value.violations
    assert (v.limit, v.event, v.value, v.bound) == ("overlap", 0, 20.0, pytest.approx(need, rel=1e-9))
    slow = RigLimits(rpm_max=900, seat_level_mm=seat)
    assert overlap_need_deg(a, b, slow) < 20  # 10.8 deg there, 18.3 with the offsets
    assert validate(s, slow) == []
    dwell = RigLimits(rpm_max=900, min_seat_dwell_ms=2.0, seat_level_mm=seat)
    (v,) = validate(s, dwell)
    assert v.message.endswith(f"needs at least {overlap_need_deg(a, b, dwell):.1f} deg for 2 ms of flat ends and 2 ms "
                              f"of seat dwell{below_seat_text(a, b, dwell)}")
    assert v.bound == pytest.approx(21.6 + 2 * seat_offset(a, 900, seat), rel=1e-9)


def test_zero_seat_overlap_numbers():
    # hand-checked with the piston dwelling on the seat: 2 ms of flat ends at 18 deg/ms, 6 deg/ms at 1000 rpm
    s = only("exhaust_front", ValveEvent(100, 300, 3.0, 3.5), ValveEvent(320, 500, 3.0, 3.5))
    with pytest.raises(StrategyError, match=re.escape(
            "exhaust_front event 0: overlaps event 1 at 3000 rpm: 20 deg from close_deg 300 to open_deg 320 needs "
            "at least 36.0 deg for 2 ms of flat ends")) as err:
        check(s, ZERO_SEAT)
    assert str(err.value).endswith("flat ends")  # nothing below the seat to count
    assert validate(s, RigLimits(rpm_max=1000, seat_level_mm=0.0)) == []  # 12 deg there
    (v,) = validate(s, RigLimits(rpm_max=1000, min_seat_dwell_ms=2.0, seat_level_mm=0.0))
    assert v.message.endswith("needs at least 24.0 deg for 2 ms of flat ends and 2 ms of seat dwell")


def test_gap_enough_on_the_seat_is_too_short_with_the_ramps_below_it():
    a, b = ValveEvent(100, 300, 5.0, 4.5), ValveEvent(350, 540, 3.0, 3.5)  # 50 deg of seat between them
    s = only("intake_rear", a, b)
    assert validate(s, ZERO_SEAT) == []  # 36 deg of flat ends: fits
    # Below the seat the closing ramp of a ends 13.91 deg after 300 and the opening ramp of b starts
    # 12.48 deg before 350 (at 3000 rpm): from the unit ramp, s(tau) = 0.1 / (lift + 0.1).
    off_a = 18 * 4.5 * profile.ramp_time_to_reach(0.1 / 5.1)
    off_b = 18 * 3.5 * profile.ramp_time_to_reach(0.1 / 3.1)
    assert off_a == pytest.approx(13.911, abs=1e-3) and off_b == pytest.approx(12.479, abs=1e-3)
    total = off_a + off_b  # 26.4: neither 2 x off_a (27.8) nor 2 x off_b (25.0)
    need = 36.0 + total
    assert 36.0 < 50.0 < need
    with pytest.raises(StrategyError) as err:
        check(s)
    (v,) = err.value.violations
    assert (v.valve, v.event, v.limit, v.rpm) == ("intake_rear", 0, "overlap", 3000.0)
    assert v.value == 50.0 and v.bound == pytest.approx(need, rel=1e-9)
    assert v.message == (f"intake_rear event 0: overlaps event 1 at 3000 rpm: 50 deg from close_deg 300 to open_deg "
                         f"350 needs at least {need:.1f} deg for 2 ms of flat ends and {total:.1f} deg of ramp below "
                         f"the seat")
    assert "62.4 deg" in v.message and "26.4 deg of ramp below the seat" in v.message
    # the boundary: b moved to open exactly `need` after a's close runs; a little earlier it does not
    assert validate(only("intake_rear", a, ValveEvent(300 + need, 540, 3.0, 3.5))) == []
    (v,) = validate(only("intake_rear", a, ValveEvent(300 + need - 0.01, 540, 3.0, 3.5)))
    assert v.limit == "overlap" and v.event == 0
    # a deeper seat level needs more: the offsets grow with it
    deeper = RigLimits(seat_level_mm=-0.5)
    (v,) = validate(only("intake_rear", a, ValveEvent(300 + need, 540, 3.0, 3.5)), deeper)
    assert v.limit == "overlap" and v.bound == pytest.approx(overlap_need_deg(a, b, deeper), rel=1e-9)
    assert v.bound > need + 10  # 77.6 deg at -0.5 mm


@pytest.mark.parametrize("seat", SEATS)
def test_overlap_into_the_next_cycle(seat):
    limits = RigLimits(seat_level_mm=seat)
    e = ValveEvent(0, 700, 3.0, 3.5)
    (v,) = validate(only("intake_front", e), limits)
    assert v.limit == "overlap" and v.event == 0
    need = overlap_need_deg(e, e, limits)
    assert need == pytest.approx(36.0 if seat == 0 else 60.959, abs=1e-3)
    assert v.message == ("intake_front event 0: overlaps its next cycle at 3000 rpm: 20 deg from close_deg 700 to "
                         f"open_deg 720 needs at least {need:.1f} deg for 2 ms of flat ends"
                         f"{below_seat_text(e, e, limits)}")
    a, b = ValveEvent(40, 210, 3.0, 3.5), ValveEvent(500, 750, 4.0, 4.1)
    s = only("exhaust_rear", a, b)
    (v,) = validate(s, limits)
    assert (v.limit, v.event, v.value) == ("overlap", 1, pytest.approx(10.0))
    assert v.bound == pytest.approx(overlap_need_deg(b, a, limits), rel=1e-9)
    assert v.message.startswith("exhaust_rear event 1: overlaps event 0 of the next cycle at 3000 rpm: 10 deg")
    # truly overlapping events: a negative gap
    (v,) = validate(only("exhaust_rear", ValveEvent(40, 300, 3.0, 3.5), ValveEvent(200, 500, 3.0, 3.5)), limits)
    assert v.value == -100.0 and v.message.startswith("exhaust_rear event 0: overlaps event 1 at 3000 rpm: -100 deg")


@pytest.mark.parametrize("seat", SEATS)
def test_lift_that_hits_the_piston_near_tdc_is_rejected_and_accepted_away_from_it(seat):
    limits = RigLimits(seat_level_mm=seat)
    near = only("intake_front", ValveEvent(690, 950, 8.0, 6.0))
    with pytest.raises(StrategyError, match=r"intake_front event 0: lift \d\.\d\d mm at 7\d\d\.\d deg and 600 rpm "
                                            r"hits the piston \(clearance \d\.\d\d mm, margin 0\.5 mm\)") as err:
        check(near, limits)
    (v,) = err.value.violations
    assert v.limit == "piston_clearance" and v.value > v.bound
    assert v.rpm == 600.0  # a lift at a fixed angle on a ramp falls with speed: the slowest is the worst
    # the numbers are real: lift above clearance - margin at that angle and speed
    assert valve_mm(near.valves["intake_front"][0], v.crank_deg, v.rpm, seat) == pytest.approx(v.value, abs=1e-9)
    assert v.bound == pytest.approx(LIMITS.clearance_mm("intake_front", v.crank_deg) - 0.5)
    assert 712 < v.crank_deg < 728
    # the same event 90 deg later keeps the same lift, ramps and fit, and clears the piston
    assert validate(near.with_phase_shift("intake_front", 90), limits) == []
    assert validate(only("intake_front", ValveEvent(60, 320, 8.0, 6.0)), limits) == []


@pytest.mark.parametrize("seat", SEATS)
def test_lift_within_the_margin_and_the_firing_tdc(seat):
    limits = RigLimits(seat_level_mm=seat)
    (v,) = validate(only("intake_front", ValveEvent(600, 840, 6.7, 5.2)), limits)  # 6.7 mm held through TDC 720
    assert v.message == ("intake_front event 0: lift 6.70 mm at 720.0 deg and 600 rpm is within 0.5 mm of the piston "
                         "(clearance 7.00 mm)")
    assert v.value == pytest.approx(6.7) and v.bound == pytest.approx(6.5)
    (v,) = validate(only("exhaust_front", ValveEvent(230, 490, 8.0, 6.0)), limits)  # open through the firing TDC
    assert v.crank_deg == pytest.approx(360.0) and "lift 8.00 mm at 360.0 deg" in v.message
    assert validate(only("exhaust_front", ValveEvent(230, 490, 8.0, 6.0)),
                    RigLimits(exhaust_clearance_at_tdc_mm=8.6, seat_level_mm=seat)) == []


@pytest.mark.parametrize("seat, fails_at, runs_from", [(0.0, 1300.0, 1400.0), (-0.1, 2000.0, 2100.0)])
def test_small_pockets_allow_the_conventional_overlap_only_at_higher_speed(seat, fails_at, runs_from):
    conv = preset("si-conventional")
    shallow = dict(intake_clearance_at_tdc_mm=1.5, exhaust_clearance_at_tdc_mm=1.5, seat_level_mm=seat)
    violations = validate(conv, RigLimits(**shallow))
    assert limits_of(violations) == ["piston_clearance"] and len(violations) == 4
    assert {v.rpm for v in violations} == {600.0}
    violations = validate(conv, RigLimits(rpm_min=fails_at, **shallow))
    assert limits_of(violations) == ["piston_clearance"] and {v.rpm for v in violations} == {fails_at}
    for v in violations:  # on the ramps near TDC, where the seat level moves the lift
        (e,) = conv.valves[v.valve]
        assert valve_mm(e, v.crank_deg, v.rpm, seat) == pytest.approx(v.value, abs=1e-9)
        assert v.value < e.lift_mm
        assert v.bound == pytest.approx(RigLimits(**shallow).clearance_mm(v.valve, v.crank_deg) - 0.5)
        assert 690 < v.crank_deg < 750 and v.value > v.bound
    assert validate(conv, RigLimits(rpm_min=runs_from, **shallow)) == []


def test_small_pockets_need_more_speed_with_the_ramps_starting_below_the_seat():
    # at 1400 rpm the ramps that start below the seat put the valves 7.4 deg further up them near TDC
    shallow = dict(rpm_min=1400.0, intake_clearance_at_tdc_mm=1.5, exhaust_clearance_at_tdc_mm=1.5)
    assert validate(preset("si-conventional"), RigLimits(seat_level_mm=0.0, **shallow)) == []
    assert limits_of(validate(preset("si-conventional"), RigLimits(**shallow))) == ["piston_clearance"]
    (ci,) = preset("si-conventional").valves["intake_front"]
    assert valve_mm(ci, 736.0, 1400.0, -0.1) > valve_mm(ci, 736.0, 1400.0, 0.0) + 0.5


@pytest.mark.parametrize("seat", SEATS)
def test_limits_are_inclusive_and_tight(seat):
    limits = RigLimits(seat_level_mm=seat)
    lift = 6.0
    at_velocity = 2.1875 * lift / 3.0  # 4.375 ms: exactly 3 m/s (and 2355 m/s^2)
    at_accel = math.sqrt(7.5132 * lift / 2.0)  # 4.748 ms: exactly 2000 m/s^2
    def kinds(ramp_ms):
        return limits_of(validate(only("intake_front", ValveEvent(60, 400, lift, ramp_ms)), limits))
    assert kinds(at_velocity) == ["acceleration"] and kinds(at_velocity * (1 - 1e-6)) == ["acceleration", "velocity"]
    assert kinds(at_accel) == [] and kinds(at_accel * (1 - 1e-6)) == ["acceleration"]
    need = (2 * 5.0 + 2.0) * 18.0  # 216 deg, in both geometries (the fit check is conservative below the seat)
    assert validate(only("intake_front", ValveEvent(60, 60 + need, lift, 5.0)), limits) == []
    assert limits_of(validate(only("intake_front", ValveEvent(60, 60 + need - 0.01, lift, 5.0)), limits)) == ["event_fit"]
    # overlap: 36 deg of flat ends, and with the piston 0.1 mm below the seat the closing ramp of the
    # first event ending and the opening one of the second starting 12.48 deg further out each
    first, second = ValveEvent(40, 210, 3.0, 3.5), ValveEvent(300, 500, 3.0, 3.5)
    off = 18 * 3.5 * profile.ramp_time_to_reach(0.1 / 3.1) if seat else 0.0
    gap = 36.0 + 2 * off
    assert gap == pytest.approx(overlap_need_deg(first, second, limits), rel=1e-12)
    assert gap == (36.0 if seat == 0 else pytest.approx(60.959, abs=1e-3))
    assert validate(only("intake_front", first, dataclasses.replace(second, open_deg=210 + gap)), limits) == []
    late = validate(only("intake_front", first, dataclasses.replace(second, open_deg=210 + gap - 0.1)), limits)
    assert limits_of(late) == ["overlap"]
    if seat == 0:  # the hand-checked numbers
        assert validate(only("intake_front", first, ValveEvent(246, 500, 3.0, 3.5)), limits) == []  # 36 deg of seat
        assert limits_of(validate(only("intake_front", first, ValveEvent(245.9, 500, 3.0, 3.5)), limits)) == ["overlap"]
    else:  # on the seat, 246 was enough; 25 deg of ramp below the seat later it is not
        assert limits_of(validate(only("intake_front", first, ValveEvent(246, 500, 3.0, 3.5)), limits)) == ["overlap"]


def test_event_count_of_the_rig():
    violations = validate(preset("hcci-rebreathing"), RigLimits(max_events_per_valve=1))
    assert [(v.valve, v.event, v.limit) for v in violations] == [("exhaust_front", None, "event_count"),
                                                                 ("exhaust_rear", None, "event_count")]
    assert violations[0].message == "exhaust_front: 2 events, the rig allows at most 1"


def test_check_reports_every_violation_at_once():
    s = Strategy("bad", {"intake_front": [ValveEvent(60, 300, 13.0, 4.0)], "intake_rear": [],
                         "exhaust_front": [ValveEvent(490, 690, 4.0, 5.5)], "exhaust_rear": []})
    with pytest.raises(StrategyError) as err:
        check(s)
    assert isinstance(err.value, ValueError)
    got = [(v.valve, v.event, v.limit) for v in err.value.violations]
    assert got == [("intake_front", 0, "lift_range"), ("intake_front", 0, "velocity"),
                   ("intake_front", 0, "acceleration"), ("exhaust_front", 0, "event_fit")]
    assert str(err.value) == "; ".join(v.message for v in err.value.violations)


# ---------------------------------------------------------------------------------------- JSON form
def test_round_trip_through_json():
    for s in PRESETS.values():
        d = json.loads(json.dumps(s.to_dict()))
        assert Strategy.from_dict(d) == s and hash(Strategy.from_dict(d)) == hash(s)
    assert preset("si-conventional").to_dict()["valves"]["intake_front"] == [
        {"open_deg": 714.0, "close_deg": 954.0, "lift_mm": 7.0, "ramp_ms": 5.6}]


def test_from_dict_normalises_sorts_and_defaults_the_ramp():
    d = {"name": None, "valves": {v: [] for v in VALVE_NAMES}}
    d["valves"]["exhaust_front"] = [{"open_deg": 490, "close_deg": 700, "lift_mm": 7},
                                    {"open_deg": 760, "close_deg": 930, "lift_mm": 3, "ramp_ms": 3.5}]
    d["valves"]["intake_front"] = [{"open_deg": -10, "close_deg": 230, "lift_mm": 8}]
    s = Strategy.from_dict(d)
    assert s.name is None
    assert s.valves["intake_front"] == (ValveEvent(710, 950, 8, profile.DEFAULT_RAMP_MS),)
    assert [(e.open_deg, e.close_deg) for e in s.valves["exhaust_front"]] == [(40.0, 210.0), (490.0, 700.0)]
    assert s.valves["exhaust_front"][1].ramp_ms == profile.DEFAULT_RAMP_MS
    assert ValveEvent(1430, 1670, 8) == ValveEvent(710, 230, 8) == ValveEvent(710, 950, 8)
    assert type(ValveEvent(10, 20, 1).open_deg) is float


def _good():
    return {"name": "x", "valves": {v: [{"open_deg": 710, "close_deg": 950, "lift_mm": 8}] for v in VALVE_NAMES}}


def _with(path, value):
    d = _good()
    *keys, last = path
    target = d
    for k in keys:
        target = target[k]
    if value is KeyError:
        del target[last]
    else:
        target[last] = value
    return d


EVENT = ("valves", "intake_front", 0)


@pytest.mark.parametrize("d, text", [
    ([], "strategy must be an object with name and valves"),
    ({**_good(), "mode": "si"}, "strategy: unknown field 'mode'"),
    ({"name": "x"}, "strategy: missing valves"),
    (_with(("name",), 3), "name must be a string or null, got 3"),
    (_with(("valves",), []), "valves must be an object valve -> list of events"),
    (_with(("valves", "exhaust_rear"), KeyError), "valves: missing exhaust_rear"),
    (_with(("valves", "intake_middle"), []), "valves: unknown valve 'intake_middle'"),
    (_with(("valves", "intake_front"), {"open_deg": 1}), "intake_front: must be a list of events"),
    (_with(("valves", "intake_front"), [{"open_deg": 10 + 200 * k, "close_deg": 100 + 200 * k, "lift_mm": 1}
                                        for k in range(4)]), "intake_front: 4 events, at most 3"),
    (_with(EVENT, [710, 950, 8]), "intake_front event 0: must be an object with open_deg"),
    (_with(EVENT + ("lift",), 8), "intake_front event 0: unknown field 'lift'"),
    (_with(EVENT + ("lift_mm",), KeyError), "intake_front event 0: missing lift_mm"),
    (_with(EVENT + ("lift_mm",), True), "intake_front event 0: lift_mm must be a finite number, got True"),
    (_with(EVENT + ("open_deg",), "710"), "intake_front event 0: open_deg must be a finite number, got '710'"),
    (_with(EVENT + ("close_deg",), float("nan")), "intake_front event 0: close_deg must be a finite number, got nan"),
    (_with(EVENT + ("ramp_ms",), float("inf")), "intake_front event 0: ramp_ms must be a finite number, got inf"),
    (_with(EVENT + ("ramp_ms",), None), "intake_front event 0: ramp_ms must be a finite number, got None"),
    (_with(EVENT + ("ramp_ms",), 0), "intake_front event 0: ramp_ms must be positive, got 0"),
    (_with(EVENT + ("lift_mm",), -1), "intake_front event 0: lift_mm must be positive, got -1"),
    (_with(EVENT + ("close_deg",), 710), "intake_front event 0: close_deg 710 equals open_deg 710"),
    (_with(EVENT + ("close_deg",), 1430), "intake_front event 0: close_deg 1430 must be less than 720 deg "
                                          "from open_deg 710"),
])
def test_from_dict_rejects_malformed_input(d, text):
    with pytest.raises(StrategyError, match=re.escape(text)):
        Strategy.from_dict(d)


def test_with_valves_replaces_only_the_given_valves():
    base = preset("si-conventional")
    s = base.with_valves({"intake_front": [{"open_deg": 720, "close_deg": 900, "lift_mm": 4, "ramp_ms": 4.1}]})
    assert s.valves["intake_front"] == (ValveEvent(720, 900, 4, 4.1),)
    assert all(s.valves[v] == base.valves[v] for v in VALVE_NAMES[1:]) and s.name == base.name
    assert base.with_valves({"exhaust_rear": []}).valves["exhaust_rear"] == ()
    with pytest.raises(StrategyError, match="valves: unknown valve 'intake'"):
        base.with_valves({"intake": []})
    with pytest.raises(StrategyError, match="exhaust_front event 0: missing close_deg"):
        base.with_valves({"exhaust_front": [{"open_deg": 490, "lift_mm": 8}]})
    with pytest.raises(StrategyError, match="valves: missing intake_rear"):
        Strategy.from_dict({"valves": {"intake_front": []}})  # a subset only through with_valves


def test_strategy_is_immutable():
    s = preset("si-eivc")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.name = "other"
    with pytest.raises(TypeError):
        s.valves["intake_front"] = ()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.valves["intake_front"][0].lift_mm = 1.0


# ---------------------------------------------------------------------------------------- transients
INTAKE = ("intake_front", "intake_rear")


def test_phase_shift_moves_both_edges():
    base = preset("si-conventional")
    later = base.with_phase_shift(INTAKE, 15)
    assert later.valves["intake_front"] == (ValveEvent(729, 969, 7.0, 5.6),)  # wraps: open 9, close 249
    assert later.valves["intake_front"][0].open_deg == 9.0
    assert later.valves["exhaust_front"] == base.valves["exhaust_front"]
    earlier = base.with_phase_shift("exhaust_front", -15)
    assert earlier.valves["exhaust_front"][0].open_deg == 471 and earlier.valves["exhaust_front"][0].close_deg == 711
    assert earlier.valves["exhaust_rear"] == base.valves["exhaust_rear"]
    assert base.valves["intake_front"][0].open_deg == 714  # the original is unchanged


def test_duration_change_moves_close_only():
    base = preset("hcci-recompression")
    s = base.with_duration_change(INTAKE, 15)
    (e,) = s.valves["intake_rear"]
    assert (e.open_deg, e.close_deg, e.lift_mm, e.ramp_ms) == (50.0, 255.0, 4.0, 4.1)
    with pytest.raises(StrategyError, match="intake_front event 0: duration change -200 deg leaves -10 deg"):
        base.with_duration_change(INTAKE, -200)


def test_lift_change_and_event_selection():
    reb = preset("hcci-rebreathing")
    s = reb.with_lift(["exhaust_front", "exhaust_rear"], 2.0, event=0)
    assert [e.lift_mm for e in s.valves["exhaust_front"]] == [2.0, 6.5]  # event 0 is the small one at 47 deg
    assert [e.lift_mm for e in reb.with_lift("exhaust_front", 5.5).valves["exhaust_front"]] == [5.5, 5.5]
    # the paper's lift step 5.5 -> 3 mm stays feasible
    step = preset("si-conventional").with_lift(INTAKE, 5.5)
    assert validate(step) == [] and validate(step.with_lift(INTAKE, 3.0)) == []
    with pytest.raises(StrategyError, match=r"exhaust_front has no event 2 \(it has 2\)"):
        reb.with_lift("exhaust_front", 2.0, event=2)
    with pytest.raises(StrategyError, match="intake_front event 0: lift_mm must be positive, got 0"):
        reb.with_lift("intake_front", 0.0)


def test_with_event_changes_sets_several_fields_and_rejects_unknown_ones():
    s = preset("si-conventional").with_event_changes(INTAKE, set={"open_deg": 720, "close_deg": 900, "ramp_ms": 4.1,
                                                                  "lift_mm": 4.0})
    assert s.valves["intake_front"] == s.valves["intake_rear"] == (ValveEvent(0, 180, 4.0, 4.1),)
    with pytest.raises(StrategyError, match="unknown event field 'lift'; fields are open_deg, close_deg, lift_mm, ramp_ms"):
        s.with_event_changes(INTAKE, set={"lift": 3})
    with pytest.raises(StrategyError, match="unknown valve 'intake'"):
        s.with_event_changes("intake", set={"lift_mm": 3})
    with pytest.raises(StrategyError, match="intake_front event 0: ramp_ms must be a finite number, got '4'"):
        s.with_event_changes(INTAKE, set={"ramp_ms": "4"})
    assert s.with_event_changes(INTAKE, set={}) == s


# ---------------------------------------------------------------------------------------- rig limits
@pytest.mark.parametrize("changes, text", [
    ({"rpm_min": 3000}, "rpm_min < rpm_max"),
    ({"max_lift_mm": 35.0}, "max_lift_mm <= 34.34"),
    ({"min_lift_mm": 0.0}, "0 < min_lift_mm"),
    ({"min_ramp_ms": 25.0}, "min_ramp_ms <= max_ramp_ms"),
    ({"rod_mm": 40.0}, "rod_mm > stroke_mm / 2"),
    ({"valve_inclination_deg": 90.0}, "valve_inclination_deg < 90"),
    ({"piston_margin_mm": float("nan")}, "piston_margin_mm must be a finite number, got nan"),
    ({"max_velocity_m_s": True}, "max_velocity_m_s must be a finite number, got True"),
    ({"max_events_per_valve": 4}, "max_events_per_valve must be an integer in 0..3, got 4"),
    ({"seat_level_mm": 0.01}, "rig limits: need -2 <= seat_level_mm <= 0"),
    ({"seat_level_mm": -2.001}, "rig limits: need -2 <= seat_level_mm <= 0"),
    ({"seat_level_mm": float("-inf")}, "seat_level_mm must be a finite number, got -inf"),
])
def test_rig_limits_are_validated(changes, text):
    with pytest.raises(ValueError, match=re.escape(text)):
        RigLimits(**changes)


def test_seat_level_range_is_inclusive():
    assert RigLimits().seat_level_mm == -0.1
    assert RigLimits(seat_level_mm=0).seat_level_mm == 0.0 and RigLimits(seat_level_mm=-2).seat_level_mm == -2.0
    for bad in (0.5, -3.0):
        with pytest.raises(ValueError, match=re.escape("seat_level_mm <= 0")):
            RigLimits(seat_level_mm=bad)


# ---------------------------------------------------------------------------------------- property
hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies


@st.composite
def random_events(draw, within=False):
    """Events near the edge of feasibility: ramp and duration scaled from what the lift needs (within:
    lift, ramp and fit on the right side of that edge, so that only the piston and overlap checks decide)."""
    lift = draw(st.floats(0.5, 12.0) if within else st.floats(0.3, 12.5))
    ramp_needed = max(2.1875 * lift / 3.0, math.sqrt(7.5132 * lift / 2.0))
    ramp = max(0.5, ramp_needed * draw(st.floats(1.0, 1.6) if within else st.floats(0.9, 1.6)))
    duration = min(715.0, (2 * ramp + 2.0) * 18.0 * draw(st.floats(1.0, 1.5) if within else st.floats(0.8, 1.5)))
    # anywhere, or opening near a TDC (0 / 720 and 360), or closing near one
    open_deg = draw(st.one_of(st.floats(0.0, 719.9), st.floats(-80.0, 40.0), st.floats(280.0, 400.0),
                              st.floats(-60.0, 60.0).map(lambda c: c - duration)))
    return ValveEvent(open_deg, open_deg + duration, lift, ramp)


@st.composite
def event_pairs_near_the_overlap_edge(draw, limits):
    """Two events whose seat gap lies around what the overlap check needs with the limits' seat level."""
    first, second = draw(random_events(within=True)), draw(random_events(within=True))
    gap = draw(st.floats(0.7, 1.3)) * overlap_need_deg(first, second, limits)
    open_deg = first.close_deg + gap
    return [first, ValveEvent(open_deg, open_deg + second.duration_deg, second.lift_mm, second.ramp_ms)]


def _genuine(v: Violation, s: Strategy, limits: RigLimits) -> bool:
    """Recompute the violation from the event and the limits, with the seat-aware geometry."""
    events = s.valves[v.valve]
    if v.limit == "event_count":
        return len(events) > limits.max_events_per_valve
    e = events[v.event]
    per_ms = 6 * limits.rpm_max / 1000
    if v.limit == "lift_range":
        return not limits.min_lift_mm <= e.lift_mm <= limits.max_lift_mm
    if v.limit == "ramp_range":
        return not limits.min_ramp_ms <= e.ramp_ms <= limits.max_ramp_ms
    if v.limit == "velocity":
        return profile.ramp_velocity_peak_m_s(e.lift_mm, e.ramp_ms) > limits.max_velocity_m_s
    if v.limit == "acceleration":
        return profile.ramp_acceleration_peak_m_s2(e.lift_mm, e.ramp_ms) > limits.max_acceleration_m_s2
    if v.limit == "event_fit":  # deliberately without the offsets: two full ramps and the flat ends
        return e.duration_deg < (2 * e.ramp_ms + limits.flat_pre_ms + limits.flat_post_ms) * per_ms
    if v.limit == "overlap":
        nxt = events[(v.event + 1) % len(events)]
        gap = nxt.open_deg + (720 if v.event == len(events) - 1 else 0) - e.close_deg
        return gap < overlap_need_deg(e, nxt, limits)  # flat ends, seat dwell and both ramps' parts below the seat
    if v.limit == "piston_clearance":
        lift = float(valve_mm(e, v.crank_deg, v.rpm, limits.seat_level_mm))
        return lift > limits.clearance_mm(v.valve, v.crank_deg) - limits.piston_margin_mm
    raise AssertionError(v.limit)


@pytest.mark.parametrize("seat", SEATS + [pytest.param(-0.6, id="seat-0.6")])
@hypothesis.settings(max_examples=300, deadline=None, derandomize=True, database=None)
@hypothesis.given(data=st.data())
def test_whatever_validate_accepts_is_safe_and_whatever_it_rejects_is_unsafe(seat, data):
    limits = RigLimits(seat_level_mm=seat)
    intake = data.draw(st.one_of(st.lists(random_events(), max_size=2), event_pairs_near_the_overlap_edge(limits)),
                       label="intake")
    exhaust = data.draw(random_events(), label="exhaust")
    s = Strategy("random", {"intake_front": intake, "intake_rear": (), "exhaust_front": (), "exhaust_rear": [exhaust]})
    violations = validate(s, limits)
    hypothesis.event("accepted" if not violations else "rejected")
    hypothesis.event(f"{len(intake)} intake events, {'accepted' if not violations else 'rejected'}")
    hypothesis.event("overlap" if any(v.limit == "overlap" for v in violations) else "no overlap")
    theta = np.arange(0.025, 720.0, 0.05)  # off the validator's 0.1 deg grid
    for e in (*intake, exhaust):  # the code's valve lift is the first-principles one
        for rpm in (limits.rpm_min, limits.rpm_max):
            assert np.max(np.abs(ideal_lift_mm(e, theta, rpm, seat) - valve_mm(e, theta, rpm, seat))) <= 1e-9
    if violations:
        assert all(_genuine(v, s, limits) for v in violations), violations
        return
    per_ms = 6 * limits.rpm_max / 1000
    for valve, events in s.valves.items():
        allowed = limits.clearance_mm(valve, theta) - limits.piston_margin_mm
        busy = np.zeros(theta.size, dtype=int)  # how many segments run at each angle, at rpm_max
        for e in events:
            assert profile.ramp_velocity_peak_m_s(e.lift_mm, e.ramp_ms) <= limits.max_velocity_m_s * (1 + 1e-9)
            assert profile.ramp_acceleration_peak_m_s2(e.lift_mm, e.ramp_ms) <= limits.max_acceleration_m_s2 * (1 + 1e-9)
            for rpm in (limits.rpm_min, 1234.5, limits.rpm_max):
                assert np.all(valve_mm(e, theta, rpm, seat) <= allowed + 2e-3)
            # the ramps start (end) one offset before open_deg (after close_deg), at the seat level
            off = seat_offset(e, limits.rpm_max, seat)
            # a non-negative lift dwell between the opening segment and the closing one at rpm_max
            opening_end = e.open_deg - off + (e.ramp_ms + limits.flat_post_ms) * per_ms
            closing_start = e.close_deg + off - (e.ramp_ms + limits.flat_pre_ms) * per_ms
            assert closing_start - opening_end >= -1e-9
            assert valve_mm(e, e.open_deg + e.duration_deg / 2, limits.rpm_max, seat) == pytest.approx(e.lift_mm)
            start = e.open_deg - off - limits.flat_pre_ms * per_ms
            end = e.close_deg + off + limits.flat_post_ms * per_ms
            busy += (np.mod(theta - start, 720.0) < end - start)
        assert busy.max(initial=0) <= 1  # the valve's segments, flat ends and ramps below the seat included, never overlap

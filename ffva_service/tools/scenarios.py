"""The built-in scenarios of `ffva simulate`, each with the checks it is held to.

Each built-in is the dict a scenario file would hold (simulate.scenario_from_dict reads it), its
"checks" the paper's transients: the figures the controller must reach in given cycles, on the worst
valve of each cycle (the max |error| in mm, or the closing angle error in deg), the cycles after a
change counted from the cycle it took effect in (ffva_service.tools.checks). The report tabulates and
draws them, the tests and `ffva simulate` judge a run by them.
"""
from __future__ import annotations

from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import Strategy, ValveEvent, preset

STEADY_BOUND_MM = 0.05  # max |error| once learned
SETTLED_FROM_CYCLE = 6  # a cold start has learned by this cycle
CHANGE_CYCLE = 8  # the cycle the transients of the built-ins start in
RETURN_CYCLE = 14  # the cycle mode-switch returns to recompression in


def _check(name: str, reference: str, cycles: dict, limit: float, figure: str = "max_abs_error_mm") -> dict:
    return {"name": name, "reference": reference, "figure": figure, "limit": limit, "cycles": cycles}


def _after(change: int, first: int, last: int | None = None) -> dict:
    """Cycles from the cycle change number `change` took effect in + first to + last (None: the end)."""
    return {"after_change": change, "from": first, "to": last}


def _exhaust() -> list[str]:
    return [v for v in VALVE_NAMES if v.startswith("exhaust")]


def _base_lift_step() -> Strategy:
    """Recompression with a 5.5 mm exhaust event whose ramp also carries 3 mm."""
    base = preset("hcci-recompression")
    return Strategy("lift-step-base", {**base.valves, **{v: (ValveEvent(470.0, 680.0, 5.5, 4.6),) for v in _exhaust()}})


def _settled(last_cycle: int | None, reference: str = "Figs. 9-14") -> dict:
    return _check("settled", reference, {"from": SETTLED_FROM_CYCLE, "to": last_cycle}, STEADY_BOUND_MM)


def builtin_scenarios() -> dict[str, dict]:
    """Every built-in scenario, as a scenario file holds it, in the order `ffva simulate` and the
    report list them."""
    lift_base = _base_lift_step()
    exhaust = _exhaust()
    ev = preset("hcci-recompression").valves["exhaust_front"][0]
    before = CHANGE_CYCLE - 1
    return {
        "steady": {
            "description": "cold start at 1000 rpm, hcci-recompression", "cycles": 12,
            "rpm": [[1, 1000]], "strategy": "hcci-recompression", "changes": [],
            "checks": [_settled(None)]},
        "lift-step": {
            "description": "exhaust lift 5.5 -> 3 mm at 1000 rpm (the paper's Fig. 9)", "cycles": 14,
            "rpm": [[1, 1000]], "strategy": lift_base.to_dict(),
            "changes": [{"cycle": CHANGE_CYCLE, "valves": exhaust, "set": {"lift_mm": 3.0}}],
            "checks": [_settled(before), _check("step cycle", "Fig. 9", _after(1, 0, 0), 0.6),
                       _check("after step", "Fig. 9", _after(1, 2), STEADY_BOUND_MM)]},
        "duration-step": {
            "description": "exhaust duration +15 deg at 1000 rpm (Fig. 10)", "cycles": 14,
            "rpm": [[1, 1000]], "strategy": "hcci-recompression",
            "changes": [{"cycle": CHANGE_CYCLE, "valves": exhaust, "set": {"close_deg": ev.close_deg + 15}}],
            "checks": [_settled(before), _check("after step", "Fig. 10", _after(1, 2), 0.2)]},
        "phase-step": {
            "description": "exhaust phase advanced 15 deg at 1000 rpm (Fig. 11)", "cycles": 14,
            "rpm": [[1, 1000]], "strategy": "hcci-recompression",
            "changes": [{"cycle": CHANGE_CYCLE, "valves": exhaust,
                         "set": {"open_deg": ev.open_deg - 15, "close_deg": ev.close_deg - 15}}],
            "checks": [_settled(before), _check("after step", "Fig. 11", _after(1, 3), 0.3)]},
        # rpm linear in cycles from 1000 to 2000 over 24 cycles takes 120*24/1000*ln 2 = 2.0 s; no
        # change: the ramp's cycles are absolute
        "speed-transient": {
            "description": "1000 -> 2000 rpm ramp over 2 s (Fig. 12)", "cycles": 40,
            "rpm": [[CHANGE_CYCLE, 1000], [32, 2000]], "strategy": "hcci-recompression", "changes": [],
            "checks": [_settled(before), _check("ramp", "Fig. 12", {"from": SETTLED_FROM_CYCLE}, 0.1),
                       _check("closing angle", "Fig. 12", {"from": SETTLED_FROM_CYCLE}, 1.0, "close_error_deg")]},
        "mode-switch": {
            "description": "hcci-recompression -> si-eivc -> hcci-recompression at 1000 rpm (Figs. 13-14)",
            "cycles": 20, "rpm": [[1, 1000]], "strategy": "hcci-recompression",
            "changes": [{"cycle": CHANGE_CYCLE, "strategy": "si-eivc"},
                        {"cycle": RETURN_CYCLE, "strategy": "hcci-recompression"}],
            "checks": [_settled(before),
                       # from the third cycle after the switch to the one before the return
                       _check("after switch", "Fig. 13", _after(1, 3, RETURN_CYCLE - 1 - CHANGE_CYCLE), 0.3),
                       _check("after return", "Fig. 14", _after(2, 3), 0.3),
                       # the cycle that returns to recompression starts learned
                       _check("return cycle", "Fig. 14", _after(2, 0, 0), 0.1)]},
    }

"""The built-in scenarios of `ffva simulate` and the bounds each is held to.

Each built-in is the dict a scenario file would hold (simulate.scenario_from_dict reads it) and its
bounds: the paper's transients, with the figures the controller must reach in given cycles. A bound
holds the worst valve of each cycle in its span to a limit on one per-valve figure of the cycle
(the max |error| in mm, or the closing angle error in deg). The report draws and tabulates them, the
tests check them, and `violations` says which a run of `ffva simulate` broke.
"""
from __future__ import annotations

from dataclasses import dataclass

from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import Strategy, ValveEvent, preset
from ffva_service.tools.cycle_figures import invalid_valves, worst

STEADY_BOUND_MM = 0.05  # max |error| once learned
SETTLED_FROM_CYCLE = 6  # a cold start has learned by this cycle
CHANGE_CYCLE = 8  # the cycle the transients of the built-ins start in
RETURN_CYCLE = 14  # the cycle mode-switch returns to recompression in


@dataclass(frozen=True)
class Bound:
    """|field| of the worst valve <= limit in each cycle from first_cycle to last_cycle (None: to the
    run's last cycle)."""

    what: str  # the span, in words ("settled", "step cycle", ...): the key the report looks a bound up by
    figure: str  # the paper's figure the bound is read from
    first_cycle: int
    last_cycle: int | None
    limit: float  # in the unit of field
    field: str = "max_abs_error_mm"

    def __post_init__(self) -> None:
        if self.first_cycle < 1 or (self.last_cycle is not None and self.last_cycle < self.first_cycle):
            raise ValueError(f"bound {self.what!r}: cycles {self.first_cycle}..{self.last_cycle} are not a span")
        if not self.limit > 0:
            raise ValueError(f"bound {self.what!r}: limit must be positive, got {self.limit!r}")

    def cycles(self, rows: dict[int, dict]) -> list[int]:
        """The cycles of rows (cycle -> row) this bound holds."""
        return [c for c in sorted(rows) if c >= self.first_cycle and (self.last_cycle is None or c <= self.last_cycle)]

    def worst(self, rows: dict[int, dict]) -> float | None:
        """The largest |field| over the valves and the cycles of the span; None when a valve of one of
        them is not valid (its figure is unknown) or no valve of any has a value."""
        values = []
        for c in self.cycles(rows):
            if invalid_valves(rows[c]):
                return None
            value = worst(rows[c], self.field)
            if value is not None:
                values.append(value)
        return max(values, default=None)


@dataclass(frozen=True)
class Builtin:
    data: dict  # the scenario, as a scenario file holds it
    bounds: tuple[Bound, ...]

    def bound(self, what: str) -> Bound:
        for b in self.bounds:
            if b.what == what:
                return b
        raise KeyError(f"no bound {what!r}; bounds are {', '.join(b.what for b in self.bounds)}")


def _exhaust() -> list[str]:
    return [v for v in VALVE_NAMES if v.startswith("exhaust")]


def _base_lift_step() -> Strategy:
    """Recompression with a 5.5 mm exhaust event whose ramp also carries 3 mm."""
    base = preset("hcci-recompression")
    return Strategy("lift-step-base", {**base.valves, **{v: (ValveEvent(470.0, 680.0, 5.5, 4.6),) for v in _exhaust()}})


def _settled(last_cycle: int | None, figure: str = "Figs. 9-14") -> Bound:
    return Bound("settled", figure, SETTLED_FROM_CYCLE, last_cycle, STEADY_BOUND_MM)


def builtin_table() -> dict[str, Builtin]:
    """Every built-in scenario with its bounds, in the order `ffva simulate` and the report list them."""
    lift_base = _base_lift_step()
    exhaust = _exhaust()
    ev = preset("hcci-recompression").valves["exhaust_front"][0]
    before = CHANGE_CYCLE - 1
    return {
        "steady": Builtin(
            {"description": "cold start at 1000 rpm, hcci-recompression", "cycles": 12,
             "rpm": [[1, 1000]], "strategy": "hcci-recompression", "changes": []},
            (_settled(None),)),
        "lift-step": Builtin(
            {"description": "exhaust lift 5.5 -> 3 mm at 1000 rpm (the paper's Fig. 9)", "cycles": 14,
             "rpm": [[1, 1000]], "strategy": lift_base.to_dict(),
             "changes": [{"cycle": CHANGE_CYCLE, "valves": exhaust, "set": {"lift_mm": 3.0}}]},
            (_settled(before), Bound("step cycle", "Fig. 9", CHANGE_CYCLE, CHANGE_CYCLE, 0.6),
             Bound("after step", "Fig. 9", CHANGE_CYCLE + 2, None, STEADY_BOUND_MM))),
        "duration-step": Builtin(
            {"description": "exhaust duration +15 deg at 1000 rpm (Fig. 10)", "cycles": 14,
             "rpm": [[1, 1000]], "strategy": "hcci-recompression",
             "changes": [{"cycle": CHANGE_CYCLE, "valves": exhaust, "set": {"close_deg": ev.close_deg + 15}}]},
            (_settled(before), Bound("after step", "Fig. 10", CHANGE_CYCLE + 2, None, 0.2))),
        "phase-step": Builtin(
            {"description": "exhaust phase advanced 15 deg at 1000 rpm (Fig. 11)", "cycles": 14,
             "rpm": [[1, 1000]], "strategy": "hcci-recompression",
             "changes": [{"cycle": CHANGE_CYCLE, "valves": exhaust,
                          "set": {"open_deg": ev.open_deg - 15, "close_deg": ev.close_deg - 15}}]},
            (_settled(before), Bound("after step", "Fig. 11", CHANGE_CYCLE + 3, None, 0.3))),
        # rpm linear in cycles from 1000 to 2000 over 24 cycles takes 120*24/1000*ln 2 = 2.0 s
        "speed-transient": Builtin(
            {"description": "1000 -> 2000 rpm ramp over 2 s (Fig. 12)", "cycles": 40,
             "rpm": [[CHANGE_CYCLE, 1000], [32, 2000]], "strategy": "hcci-recompression", "changes": []},
            (_settled(before), Bound("ramp", "Fig. 12", SETTLED_FROM_CYCLE, None, 0.1),
             Bound("closing angle", "Fig. 12", SETTLED_FROM_CYCLE, None, 1.0, "close_error_deg"))),
        "mode-switch": Builtin(
            {"description": "hcci-recompression -> si-eivc -> hcci-recompression at 1000 rpm (Figs. 13-14)",
             "cycles": 20, "rpm": [[1, 1000]], "strategy": "hcci-recompression",
             "changes": [{"cycle": CHANGE_CYCLE, "strategy": "si-eivc"},
                         {"cycle": RETURN_CYCLE, "strategy": "hcci-recompression"}]},
            (_settled(before), Bound("after switch", "Fig. 13", CHANGE_CYCLE + 3, RETURN_CYCLE - 1, 0.3),
             Bound("after return", "Fig. 14", RETURN_CYCLE + 3, None, 0.3),
             # the cycle that returns to recompression starts learned
             Bound("return cycle", "Fig. 14", RETURN_CYCLE, RETURN_CYCLE, 0.1))),
    }


def builtin_scenarios() -> dict[str, dict]:
    """Each built-in as the dict a scenario file would hold."""
    return {name: b.data for name, b in builtin_table().items()}


def violations(name: str, result: dict) -> list[str]:
    """The bounds of built-in `name` that a run of it (the `ffva simulate --json` object) broke, one
    sentence each per cycle."""
    rows = {r["cycle"]: r for r in result["cycles"]}
    bad = []
    for b in builtin_table()[name].bounds:
        for c in b.cycles(rows):
            invalid = invalid_valves(rows[c])
            value = worst(rows[c], b.field)
            if invalid:
                bad.append(f"{name} cycle {c}: {b.field} not valid ({', '.join(invalid)})")
            elif value is not None and value > b.limit:
                bad.append(f"{name} cycle {c}: {b.field} {value:.3f} > {b.limit:g}")
    return bad


def limits_by_cycle(name: str, last_cycle: int, field: str = "max_abs_error_mm") -> dict[int, float]:
    """cycle -> the limit on `field` of built-in `name` in that cycle, up to last_cycle; where bounds
    overlap, the one listed last."""
    out = {}
    for b in builtin_table()[name].bounds:
        if b.field == field:
            out.update({c: b.limit for c in range(b.first_cycle, (b.last_cycle or last_cycle) + 1)})
    return out

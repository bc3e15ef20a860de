"""A scenario's checks: per-cycle bounds on one figure of the per-valve cycle summary, as data.

A check holds |figure| <= limit for every valve it names (all by default: the worst valve) in every
cycle of its span. The span is absolute ({"from": 6, "to": 7}; "to" omitted or null: to the run's
last cycle) or relative to the cycle at which the n-th change took effect ({"after_change": 1,
"from": 2}: from that cycle + 2 on; offsets may be negative). A valve that is not valid in a cycle
of the span (its figures null) fails the check there, and so does a cycle of the span that was not
run; a valid valve without a value of the figure (the closing angle of a valve without events) has
nothing to hold.

`checks_from_spec` parses and validates a scenario's "checks" list; `evaluate_checks` judges any
list of cycle summaries (the `ffva simulate --json` "cycles", or the controller's summaries) given
the "changes" with the cycle each took effect. Both are pure.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from ffva_service.controller import CYCLE_FIGURES
from ffva_service.rig import VALVE_NAMES

# The per-valve figures a check can hold: the controller's, and simulate's error against the true
# piston position (absent from a real rig's summaries: a check on it finds no value there).
CHECK_FIGURES = (*CYCLE_FIGURES, "max_abs_error_true_mm")
CHECK_KEYS = {"name", "figure", "limit", "cycles", "valves", "reference"}
CYCLES_KEYS = {"from", "to", "after_change"}
FAILING_CYCLES_SHOWN = 8


class ScenarioError(ValueError):
    """A scenario that cannot run: malformed, or a strategy the rig cannot run."""


def unit_of(figure: str) -> str:
    for suffix, unit in (("_mm", "mm"), ("_deg", "deg"), ("_m_s", "m/s")):
        if figure.endswith(suffix):
            return unit
    return ""


@dataclass(frozen=True)
class Check:
    """|figure| <= limit for each valve named (None: all) in each cycle from first to last (None: the
    run's last cycle); absolute cycles, or offsets from the cycle change number after_change (1-based)
    took effect in."""

    name: str
    figure: str
    limit: float
    first: int
    last: int | None = None
    after_change: int | None = None
    valves: tuple[str, ...] | None = None
    reference: str = ""  # the paper's figure the check is read from, or other text

    def span(self, change_cycles: Sequence[int | None], last_run_cycle: int) -> tuple[int, int] | None:
        """(first, last) cycle of the span given the cycle each change took effect in (None: it did
        not) and the run's last cycle; None when the change it counts from did not take effect."""
        base = 0
        if self.after_change is not None:
            if self.after_change > len(change_cycles) or change_cycles[self.after_change - 1] is None:
                return None
            base = change_cycles[self.after_change - 1]
        first = max(1, base + self.first)
        return first, (last_run_cycle if self.last is None else base + self.last)

    def to_dict(self) -> dict:
        """The check as a scenario file holds it."""
        cycles = {"from": self.first, "to": self.last}
        if self.after_change is not None:
            cycles = {"after_change": self.after_change, **cycles}
        out = {"name": self.name, "figure": self.figure, "limit": self.limit, "cycles": cycles,
               "valves": "all" if self.valves is None else list(self.valves)}
        if self.reference:
            out["reference"] = self.reference
        return out


# ---------------------------------------------------------------------------------------- parsing
def _cycle_number(value, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(f"{where} must be an integer, got {value!r}")
    return value


def _check_from(spec, where: str, change_cycles: Sequence[int], run_cycles: int | None,
                valve_names: Sequence[str]) -> Check:
    if not isinstance(spec, dict):
        raise ScenarioError(f"{where} must be an object")
    unknown = set(spec) - CHECK_KEYS
    if unknown:
        raise ScenarioError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}; keys are {', '.join(sorted(CHECK_KEYS))}")
    name = spec.get("name")
    if not isinstance(name, str) or not name.strip():
        raise ScenarioError(f"{where}: 'name' is required (a non-empty string)")
    where = f"{where} ({name!r})"
    figure = spec.get("figure")
    if figure not in CHECK_FIGURES:
        raise ScenarioError(f"{where}: unknown figure {figure!r}; figures are {', '.join(CHECK_FIGURES)}")
    limit = spec.get("limit")
    if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not math.isfinite(limit) or limit <= 0:
        raise ScenarioError(f"{where}: limit must be a positive number, got {limit!r}")
    reference = spec.get("reference", "")
    if not isinstance(reference, str):
        raise ScenarioError(f"{where}: reference must be a string, got {reference!r}")
    valves = spec.get("valves", "all")
    if valves == "all":
        valves = None
    elif isinstance(valves, list) and valves and all(isinstance(v, str) for v in valves):
        bad = [v for v in valves if v not in valve_names]
        if bad:
            raise ScenarioError(f"{where}.valves: unknown valve(s) {', '.join(map(repr, bad))}; valves are {', '.join(valve_names)}")
        if len(set(valves)) != len(valves):
            raise ScenarioError(f"{where}.valves: a valve is named twice")
        valves = tuple(valves)
    else:
        raise ScenarioError(f"{where}.valves must be \"all\" or a non-empty list of valve names, got {valves!r}")
    cycles = spec.get("cycles", {"from": 1})
    if not isinstance(cycles, dict):
        raise ScenarioError(f"{where}.cycles must be an object with 'from', optional 'to' and 'after_change'")
    unknown = set(cycles) - CYCLES_KEYS
    if unknown:
        raise ScenarioError(f"{where}.cycles: unknown key(s) {', '.join(sorted(unknown))}; keys are after_change, from, to")
    if "from" not in cycles:
        raise ScenarioError(f"{where}.cycles: 'from' is required")
    first = _cycle_number(cycles["from"], f"{where}.cycles.from")
    last = cycles.get("to")
    if last is not None:
        last = _cycle_number(last, f"{where}.cycles.to")
        if first > last:
            raise ScenarioError(f"{where}.cycles: from {first} > to {last}")
    after = cycles.get("after_change")
    if after is None:
        if first < 1:
            raise ScenarioError(f"{where}.cycles.from must be a cycle >= 1 (cycles count from 1), got {first}")
    else:
        after = _cycle_number(after, f"{where}.cycles.after_change")
        if not 1 <= after <= len(change_cycles):
            raise ScenarioError(f"{where}.cycles.after_change: {after}, but the scenario has {len(change_cycles)} change(s)"
                                " (numbered from 1)")
        if change_cycles[after - 1] + first < 1:
            raise ScenarioError(f"{where}.cycles: from {first} after change {after} (cycle {change_cycles[after - 1]}) "
                                "is before cycle 1")
    if last is not None and run_cycles is not None:
        end = last + (0 if after is None else change_cycles[after - 1])
        if end > run_cycles:
            raise ScenarioError(f"{where}.cycles: to cycle {end} is past the scenario's {run_cycles} cycles")
    return Check(name, figure, float(limit), first, last, after, valves, reference)


def checks_from_spec(spec, change_cycles: Sequence[int], run_cycles: int | None = None,
                     valve_names: Sequence[str] = VALVE_NAMES) -> tuple[Check, ...]:
    """Parse and validate a scenario's "checks" list, its changes taking effect in change_cycles (in
    the file's order), its run run_cycles long (None: any; a span to the end that starts past it is
    not refused: it fails when judged). Raises ScenarioError naming the check and what is wrong."""
    if not isinstance(spec, list):
        raise ScenarioError("checks must be a list")
    out = []
    for n, item in enumerate(spec):
        check = _check_from(item, f"checks[{n}]", change_cycles, run_cycles, valve_names)
        if any(c.name == check.name for c in out):
            raise ScenarioError(f"checks[{n}]: name {check.name!r} is used twice")
        out.append(check)
    return tuple(out)


# ---------------------------------------------------------------------------------------- evaluating
def _failure(cycle, valve, value, reason: str) -> dict:
    return {"cycle": cycle, "valve": valve, "value": value, "reason": reason}


def evaluate_check(check: Check, cycles: Sequence[dict], changes: Sequence[dict]) -> dict:
    """One check judged on a run; see evaluate_checks."""
    rows = {r["cycle"]: r for r in cycles}
    last_run = max(rows, default=0)
    span = check.span([c.get("cycle") for c in changes], last_run)
    worst = worst_cycle = worst_valve = None
    failures = []
    if span is None:
        failures.append(_failure(None, None, None, f"change {check.after_change} did not take effect"))
    else:
        first, last = span
        if last < first:
            failures.append(_failure(None, None, None, f"no cycle from {first} on was run"))
        for c in range(first, min(last, last_run) + 1):
            row = rows.get(c)
            if row is None:
                failures.append(_failure(c, None, None, "not run"))
                continue
            for v in check.valves or tuple(row["valves"]):
                figures = row["valves"].get(v)
                if figures is None or figures.get("valid", True) is False:
                    failures.append(_failure(c, v, None, "not valid"))
                    continue
                value = figures.get(check.figure)
                if value is None:
                    continue
                if worst is None or abs(value) > worst:
                    worst, worst_cycle, worst_valve = abs(value), c, v
                if abs(value) > check.limit:
                    failures.append(_failure(c, v, value, "over the limit"))
        if last > last_run and last >= first:  # the run ended before the span did
            start = max(first, last_run + 1)
            tail = f"cycle {last}" if last == start else f"cycles {start}-{last}"
            failures.append(_failure(None, None, None, f"{tail} not run"))
        if worst is None and not failures:
            failures.append(_failure(None, None, None, f"no valve has a {check.figure} in cycles {first}-{last}"))
    return {"name": check.name, "figure": check.figure, "unit": unit_of(check.figure), "limit": check.limit,
            "valves": "all" if check.valves is None else list(check.valves),
            "cycles": list(span) if span is not None else [None, None], "reference": check.reference,
            "worst": worst, "worst_cycle": worst_cycle, "worst_valve": worst_valve,
            "passed": not failures, "failures": failures}


def evaluate_checks(checks: Sequence[Check], cycles: Sequence[dict], changes: Sequence[dict]) -> list[dict]:
    """Each check judged on a run, in order.

    cycles: the run's cycle summaries, each {"cycle": n, "valves": {valve: {figure: value or None,
    "valid": bool}}} (the `ffva simulate --json` "cycles"); a "to the end" span ends at the last of them.
    changes: the run's changes in the scenario's order, each with "cycle" the cycle it took effect in
    (None or absent: it did not).
    Returns per check {"name", "figure", "unit", "limit", "valves" ("all" or a list), "cycles" [first,
    last] (None, None when its change did not take effect), "reference", "worst" (the largest |figure|
    over the valid valves and cycles of the span, None without one), "worst_cycle", "worst_valve",
    "passed", "failures": [{"cycle", "valve", "value", "reason"}]}: each valve over the limit (its value
    as the summary gives it), each valve not valid, each cycle missing inside the run (reason "not
    run") and the span's cycles past the run's end (one entry, its cycle None)."""
    return [evaluate_check(check, cycles, changes) for check in checks]


def failed_checks(results: Sequence[dict]) -> list[str]:
    """One line per failed check (empty when all passed)."""
    return [describe_result(r) for r in results if not r["passed"]]


def limits_by_cycle(checks: Sequence[Check], change_cycles: Sequence[int | None], last_cycle: int,
                    figure: str = "max_abs_error_mm") -> dict[int, float]:
    """cycle -> the limit the checks on `figure` hold that cycle to, up to last_cycle; where checks
    overlap, the one listed last."""
    out = {}
    for check in checks:
        span = check.span(change_cycles, last_cycle)
        if check.figure == figure and span is not None:
            out.update({c: check.limit for c in range(span[0], min(span[1], last_cycle) + 1)})
    return out


def _value_text(value: float, unit: str) -> str:
    return f"{value:.3f}{' ' + unit if unit else ''}"


def describe_result(r: dict) -> str:
    """A check's result in one line: name, worst value, limit, verdict and the failing cycles."""
    unit = r["unit"]
    valves = "all valves" if r["valves"] == "all" else ", ".join(r["valves"])
    first, last = r["cycles"]
    if first is None:
        span = "no cycles"
    else:
        span = f"cycle {first}" if first == last else (f"cycles {first}-{last}" if first < last else f"cycles from {first}")
    ref = f" ({r['reference']})" if r["reference"] else ""
    worst = "no value" if r["worst"] is None else \
        f"{_value_text(r['worst'], unit)} (cycle {r['worst_cycle']}, {r['worst_valve']})"
    head = f"check {r['name']!r}{ref}: |{r['figure']}| <= {r['limit']:g}{' ' + unit if unit else ''}, {valves}, {span}: worst {worst}"
    if r["passed"]:
        return f"{head}: passed"
    by_cycle: dict = {}
    for f in r["failures"]:
        if f["reason"] == "over the limit":
            text = f"{f['valve']} {_value_text(f['value'], unit)}"
        else:
            text = f["reason"] if f["valve"] is None else f"{f['valve']} {f['reason']}"
        by_cycle.setdefault(f["cycle"], []).append(text)
    parts = [(", ".join(t) if c is None else f"{c} ({', '.join(t)})") for c, t in list(by_cycle.items())[:FAILING_CYCLES_SHOWN]]
    more = len(by_cycle) - FAILING_CYCLES_SHOWN
    cycles = [c for c in by_cycle if c is not None]
    where = f" in {len(cycles)} cycle{'s' if len(cycles) != 1 else ''}" if cycles else ""
    return f"{head}: FAILED{where}: " + "; ".join(parts) + (f"; and {more} more cycles" if more > 0 else "")

"""`ffva run`: a scenario file against a running stack over REST, judged by the file's checks.

The scenario's cycle k is the stack's cycle first + k - 1, where `first` is a few cycles after the
run starts (lead_cycles: time for the writes to land). The run writes the scenario's strategy at
`first` and every change at its cycle with `at_cycle` (the controller applies each at that cycle's
boundary), sets the speed schedule and the faults through the emulator when the plant is the
emulator, follows the cycle summaries on the event stream, and judges the file's checks on them as
`ffva simulate` does. What the file asks that the stack cannot do (faults, a speed schedule or plant
overrides with an external plant; plant overrides on a running emulator) is refused, named, before
anything is written.

Faults have no `at_cycle`: each is set when the summary of the cycle before its cycle arrives, so it
lands a few ms into its cycle (in lockstep; later in real time).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

from api.rest_client import RigApiError, RigClient, RigUnreachable
from ffva_service.tools.checks import describe_result, evaluate_checks
from ffva_service.tools.cycle_figures import worst

# between the run's start and its first cycle, time for the writes to land: at least LEAD_S of engine
# time (a loaded machine answers a write in tens of ms) and LEAD_CYCLES_MIN cycles
LEAD_S = 1.0
LEAD_CYCLES_MIN = 3
RPM_TOLERANCE = 0.05  # an external plant's speed may differ this much from a constant speed the file gives


class RunRefused(Exception):
    """The stack refused a request, or the file asks what this stack cannot do (exit 2)."""


@dataclass
class LiveRun:
    """What one run wrote and saw; to_result() is the `ffva simulate --json` object with a `live` part."""

    first_cycle: int  # the stack's cycle that is the scenario's cycle 1
    emulator: bool
    scheduled: list[dict] = field(default_factory=list)  # {cycle (stack), scenario_cycle, what}
    took_effect: list[int] = field(default_factory=list)  # per change: the scenario cycle it took effect
    rows: list[dict] = field(default_factory=list)
    restored: list[str] = field(default_factory=list)

    def scenario_cycle(self, cycle: int) -> int:
        return cycle - self.first_cycle + 1

    def stack_cycle(self, scenario_cycle: int) -> int:
        return self.first_cycle + scenario_cycle - 1


def refusals(scenario, *, emulator: bool, rpm_now: float | None) -> list[str]:
    """What the scenario asks that the stack cannot do, one sentence each (none: it may run)."""
    out = []
    if scenario.plant:
        out.append(f"plant overrides ({', '.join(sorted(scenario.plant))}): a running plant's parameters cannot"
                   " change (ffva simulate only)")
    if emulator:
        return out
    if scenario.faults:
        out.append(f"faults at cycles {', '.join(str(c) for c, _ in scenario.faults)}: only the emulator takes"
                   " injected faults, and the plant is external")
    rpms = {r for _, r in scenario.rpm}
    if len(rpms) > 1:
        out.append("a speed schedule: only the emulator's speed can be set, and the plant is external")
    elif rpm_now is not None and abs(rpm_now - rpms.pop()) > RPM_TOLERANCE * rpm_now:
        out.append(f"{scenario.rpm[0][1]:g} rpm: the external plant runs at {rpm_now:.0f} rpm (set it on the rig)")
    return out


def lead_cycles(rpm: float | None) -> int:
    """How many cycles ahead a run starts at this speed (LEAD_S, LEAD_CYCLES_MIN)."""
    if rpm is None or not rpm > 0.0:
        return LEAD_CYCLES_MIN
    return max(LEAD_CYCLES_MIN, math.ceil(LEAD_S * rpm / 120.0))


def speed_breakpoints(scenario, first_cycle: int, emulator_minus_stack_cycles: float) -> list[list[float]]:
    """The scenario's rpm breakpoints in the emulator's cycles (which count from its own start)."""
    offset = first_cycle - 1 + emulator_minus_stack_cycles
    return [[max(0.0, float(c) + offset), float(r)] for c, r in scenario.rpm]


def run_live(scenario, client: RigClient, *, progress: Callable[[str], None] = lambda line: None) -> LiveRun:
    """Run the scenario on the stack behind client; returns what it wrote and saw. Raises RunRefused
    (nothing written, or what was written taken back), RigUnreachable (the stack went away), and
    KeyboardInterrupt after taking back what it scheduled and has not started."""
    state = client.rig()
    if state.cycle is None:
        raise RigUnreachable("the controller reports no cycle yet: is a plant publishing samples?")
    try:
        emulator_state = client.emulator()
        emulator = True
    except RigApiError as exc:
        if exc.status != 503:
            raise
        emulator_state, emulator = None, False
    refused = refusals(scenario, emulator=emulator, rpm_now=state.rpm)
    if refused:
        raise RunRefused("the stack cannot run this file as it asks: " + "; ".join(refused))

    run = LiveRun(first_cycle=state.cycle + lead_cycles(state.rpm), emulator=emulator)
    try:
        _schedule(scenario, client, run, progress)
        _follow(scenario, client, run, progress)
    except BaseException:
        _take_back(client, run, progress)
        raise
    finally:
        _restore(client, run, emulator_state, progress)
    return run


def _schedule(scenario, client: RigClient, run: LiveRun, progress) -> None:
    writes = [(1, scenario.strategy.to_dict(), f"strategy {scenario.strategy.name or 'custom'}")]
    writes += [(c.cycle, c.strategy.to_dict(), c.description) for c in scenario.changes]
    for k, strategy, what in writes:  # the stack judges every write before the first is made
        _judge_strategy(client, run, k, strategy, what)
    progress(f"the stack accepts the file's {len(writes)} strategy write(s)")
    _write_strategy(client, run, *writes[0])  # the first cycle's, the one with the least time to land
    if run.emulator:
        state = client.rig()  # the two cycle counters read as close together as two requests allow
        emu = client.emulator()
        if emu.engine_cycle is None:
            raise RunRefused("the emulator does not say its engine cycle: its speed schedule cannot be placed")
        # the controller's cycle c began when the emulator's counter read about c + offset
        offset = math.floor(emu.engine_cycle) - state.cycle
        client.set_speed(breakpoints=speed_breakpoints(scenario, run.first_cycle, offset))
        run.restored.append("speed")
    for k, strategy, what in writes[1:]:
        _write_strategy(client, run, k, strategy, what)
        progress(f"cycle {k} (stack cycle {run.scheduled[-1]['cycle']}): {what}")


def _judge_strategy(client: RigClient, run: LiveRun, k: int, strategy: dict, what: str) -> None:
    """The write of cycle k as a dry run: the stack judges it, nothing is written."""
    try:
        client.set_strategy(strategy, at_cycle=run.stack_cycle(k), dry_run=True)
    except RigApiError as exc:
        raise _refused(exc, k, what, "\n  (a dry run: nothing was written)") from None


def _write_strategy(client: RigClient, run: LiveRun, k: int, strategy: dict, what: str) -> None:
    # noted before it is sent: a write interrupted before its answer may still have landed
    run.scheduled.append({"cycle": run.stack_cycle(k), "scenario_cycle": k, "what": what})
    try:
        answer = client.set_strategy(strategy, at_cycle=run.stack_cycle(k))
    except RigApiError as exc:
        run.scheduled.pop()
        raise _refused(exc, k, what) from None
    if k > 1:
        run.took_effect.append(run.scenario_cycle(answer.cycle))


def _refused(exc: RigApiError, k: int, what: str, note: str = "") -> Exception:
    """What a refused write of cycle k raises: the API's error itself when the request never reached a
    judgement (401, 502, 503), else RunRefused with the stack's message and violations."""
    if exc.status in (401, 502, 503):
        return exc
    return RunRefused(f"cycle {k} ({what}): the stack refused it: {exc.status} {exc.code}: {exc.message}"
                      + "".join(f"\n  {v.get('message', v)}" for v in exc.violations) + note)


def _follow(scenario, client: RigClient, run: LiveRun, progress) -> None:
    faults = dict(scenario.faults)
    if 1 in faults:
        _set_faults(client, faults.pop(1), run, 1, progress)
    last = run.stack_cycle(scenario.cycles)
    for summary in client.follow_cycles(after=run.first_cycle - 1, timeout_s=30.0):  # from first_cycle on
        k = run.scenario_cycle(summary.cycle)
        if k + 1 in faults:
            _set_faults(client, faults.pop(k + 1), run, k + 1, progress)
        row = summary.model_dump()
        row["stack_cycle"], row["cycle"] = summary.cycle, k
        run.rows.append(row)
        w = worst(row)
        progress(f"cycle {k}/{scenario.cycles}: worst {'not valid' if w is None else f'{w:.3f} mm'}"
                 + (f"  {' '.join(row['faults'])}" if row["faults"] else ""))
        if summary.cycle >= last:
            return


def _set_faults(client: RigClient, faults, run: LiveRun, k: int, progress) -> None:
    settings = asdict(faults)
    client.set_faults(**settings)
    if "faults" not in run.restored:
        run.restored.append("faults")
    progress(f"cycle {k}: plant faults {settings}")


def _take_back(client: RigClient, run: LiveRun, progress) -> None:
    """Cancel the strategy changes this run scheduled that have not started (Ctrl-C, a refusal)."""
    try:
        schedule = client.strategy_schedule()
        there = {c.cycle for c in schedule.changes}
        later = [s for s in run.scheduled if s["cycle"] > schedule.cycle and s["cycle"] in there]
        for s in reversed(later):
            client.cancel_scheduled_strategy(s["cycle"])
        if later:
            progress(f"taken back: {len(later)} scheduled change(s) not started: "
                     + ", ".join(f"cycle {s['scenario_cycle']} ({s['what']})" for s in later))
    except (RigApiError, RigUnreachable) as exc:
        progress(f"could not take back the scheduled changes: {exc}")


def _restore(client: RigClient, run: LiveRun, emulator_state, progress) -> None:
    """The emulator's speed and faults as they were before the run (the strategy stays as the run left it)."""
    if emulator_state is None or not run.restored:
        return
    try:
        if "faults" in run.restored:
            client.set_faults(**emulator_state.fault_settings.model_dump())
        if "speed" in run.restored:
            client.set_speed(breakpoints=emulator_state.speed.breakpoints)
        progress(f"restored the emulator's {' and '.join(run.restored)}")
    except (RigApiError, RigUnreachable) as exc:
        progress(f"could not restore the emulator's {' and '.join(run.restored)}: {exc}")


def result(scenario, run: LiveRun, api_url: str) -> dict:
    """The `ffva simulate --json` object of a live run (cycles and changes numbered as in the file,
    "checks" judged on them, "passed"), with a "live" part: the API, the stack's cycle that was the
    file's cycle 1, the plant, what was scheduled (in the stack's cycles) and restored."""
    took = run.took_effect + [None] * (len(scenario.changes) - len(run.took_effect))
    changes = [{"cycle": t, "change": c.description, "strategy": c.strategy.to_dict(), "asked_cycle": c.cycle}
               for c, t in zip(scenario.changes, took)]
    checks = evaluate_checks(scenario.checks, run.rows, changes)
    return {
        "scenario": scenario.name,
        "description": scenario.description,
        "fs_hz": scenario.fs_hz,
        "changes": changes,
        "cycles": run.rows,
        "faults": [{"cycle": c, "set": asdict(f)} for c, f in scenario.faults],
        "checks": checks,
        "passed": all(c["passed"] for c in checks),
        "live": {"api": api_url, "first_cycle": run.first_cycle, "plant": "emulator" if run.emulator else "external",
                 "scheduled": run.scheduled, "restored": run.restored},
    }


def junit_xml(result: dict) -> str:
    """A JUnit XML report of a run's result: one test case per check (its failures as the message)."""
    from xml.etree import ElementTree as ET

    checks = result["checks"]
    suite = ET.Element("testsuite", name=f"ffva run {result['scenario']}", tests=str(len(checks)),
                       failures=str(sum(not c["passed"] for c in checks)), errors="0", skipped="0")
    for c in checks:
        case = ET.SubElement(suite, "testcase", classname=f"ffva.{result['scenario']}", name=c["name"], time="0")
        if not c["passed"]:
            failure = ET.SubElement(case, "failure", message=describe_result(c))
            failure.text = "\n".join(f"cycle {f['cycle']} {f['valve'] or ''}: {f['value']} ({f['reason']})"
                                     for f in c["failures"])
    return ET.tostring(suite, encoding="unicode", xml_declaration=True) + "\n"

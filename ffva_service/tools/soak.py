"""`ffva soak --minutes M`: the whole stack for M minutes under a scripted stream of transients and REST
traffic (a benchmark-like run, not a test: a short one runs in CI).

Emulator, controller and API run as processes on 127.0.0.1 with a rig name and ports of their own.
This process watches the controller's per-cycle summaries on zenoh, issues a transient over REST every
TRANSIENT_EVERY_CYCLES cycles (lift, duration, phase and mode, each there and back), reads the API a
few times a second, and at the end reports:
- resident memory (VmRSS) of each process when warm, after the first round of the script (every code
  path run once: the baseline) and at the end, and the growth from the baseline;
- cycle summaries: how many, any cycle number missing between the first and the last (lost), and the
  cycles the controller says it did not run (not_run: its samples stopped for longer than a cycle);
- tracking bounds per cycle: the bound of the transient at its checkpoints (the controller issue's:
  lift <= 0.6 mm in the step cycle, duration <= 0.2 mm two cycles on, phase and mode <= 0.3 mm three
  cycles on, the return to recompression <= 0.1 mm in its cycle), <= STEADY_BOUND_MM in every cycle
  outside the SETTLE_CYCLES after a transient, nothing asked inside them;
- the emulator's deadline misses and watchdog trips, in real time the shares of its ticks on time, from
  the command horizon and uncovered, and every fault the controller or the plant reported.
The run passes when no memory grows more than 5 %, no summary is lost, every cycle was run, no cycle
is out of bounds and
no fault was reported; in real time a tick played from an old prediction (the plant's command_late,
the controller's plant_command_late: learning paused) is allowed, as long as every cycle stays in
bounds and at most UNCOVERED_LIMIT_PCT of the ticks were uncovered.
"""
from __future__ import annotations

import secrets
import tempfile
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import zenoh

from api.rest_client import RigApiError, RigClient, RigUnreachable
from ffva_service import wire
from ffva_service.tools.bench_loop import UNCOVERED_LIMIT_PCT, Children, child_env, process_failure, wait_http
from ffva_service.tools.cycle_figures import invalid_valves, worst as worst_mm
from ffva_service.tools.processes import free_port, free_port_base
from ffva_service.tools.scenarios import STEADY_BOUND_MM

TRANSIENT_EVERY_CYCLES = 12
WARMUP_CYCLES = 20  # a cold start learns for about 5-10 cycles; memory is measured from here
SETTLE_CYCLES = 6
MEMORY_GROWTH_LIMIT_PCT = 5.0
READS_PER_S = 5.0
EXHAUST = ["exhaust_front", "exhaust_rear"]
INTAKE = ["intake_front", "intake_rear"]
# (name, request body, checkpoint: (cycles after the effect cycle, bound mm))
SCRIPT = (
    ("lift exhaust 4 -> 3 mm", {"kind": "lift", "valves": EXHAUST, "value": 3.0}, (0, 0.6)),
    ("lift exhaust 3 -> 4 mm", {"kind": "lift", "valves": EXHAUST, "value": 4.0}, (0, 0.6)),
    ("duration exhaust +10 deg", {"kind": "duration", "valves": EXHAUST, "value": 10.0}, (2, 0.2)),
    ("duration exhaust -10 deg", {"kind": "duration", "valves": EXHAUST, "value": -10.0}, (2, 0.2)),
    ("phase intake +10 deg", {"kind": "phase", "valves": INTAKE, "value": 10.0}, (3, 0.3)),
    ("phase intake -10 deg", {"kind": "phase", "valves": INTAKE, "value": -10.0}, (3, 0.3)),
    ("mode to si-eivc", {"kind": "mode", "preset": "si-eivc"}, (3, 0.3)),
    ("mode back to hcci-recompression", {"kind": "mode", "preset": "hcci-recompression"}, (0, 0.1)),
)
START_STRATEGY = "hcci-recompression"


def rss_mb(pid: int) -> float:
    """Resident memory of a process (VmRSS, MB)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"soak: no VmRSS for pid {pid}")


class _Summaries:
    """The controller's cycle summaries as they come (zenoh callback), with a condition to wait on."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.by_cycle: dict[int, dict] = {}
        self.duplicates = 0
        self.malformed = 0
        self.plant_faults: set[str] = set()
        self.plant_status: dict | None = None

    def on_summary(self, sample: zenoh.Sample) -> None:
        try:
            summary = wire.decode_controller_message(sample.payload.to_bytes(), "summary")
        except wire.WireError:
            with self.cond:
                self.malformed += 1
            return
        with self.cond:
            cycle = summary.get("cycle")
            if cycle in self.by_cycle:
                self.duplicates += 1
            self.by_cycle[cycle] = summary
            self.cond.notify_all()

    def on_plant_status(self, sample: zenoh.Sample) -> None:
        try:
            status = wire.decode_plant_status(sample.payload.to_bytes())
        except wire.WireError:
            return
        with self.cond:
            self.plant_status = status
            self.plant_faults.update(status["faults"])

    def last_cycle(self) -> int:
        with self.cond:
            return max(self.by_cycle, default=0)

    def wait_cycle(self, cycle: int, timeout_s: float, procs) -> None:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while max(self.by_cycle, default=0) < cycle:
                for proc in procs:
                    if proc.poll() is not None:
                        raise process_failure(proc, "a process of the stack died")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"soak: no summary of cycle {cycle} after {timeout_s:g} s")
                self.cond.wait(0.2)


class _Reader:
    """Reads the API at READS_PER_S (rig, latest cycle, transients) until stopped; counts the answers by
    HTTP status (an answer that does not fit its response model, or none at all, is an error)."""

    READS = (lambda c: c.rig(), lambda c: c.cycles(last=1), lambda c: c.transients())

    def __init__(self, client: RigClient) -> None:
        self.client = client
        self.codes: dict[str, int] = {}
        self.errors = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="soak-reader", daemon=True)

    def _run(self) -> None:
        k = 0
        while not self.stop.wait(1.0 / READS_PER_S):
            try:
                self.READS[k % len(self.READS)](self.client)
                key = "200"
            except RigApiError as exc:
                key = str(exc.status)
            except (RigUnreachable, ValueError):  # no answer, or one that breaks its schema
                key = None
                self.errors += 1
            if key is not None:
                self.codes[key] = self.codes.get(key, 0) + 1
            k += 1


def judge(by_cycle: dict[int, dict], transients: list[dict], first_cycle: int) -> dict:
    """Cycle bounds: each transient's checkpoint, STEADY_BOUND_MM outside the settling windows. A judged
    cycle with a valve whose figures are not valid (it did not track: a seating fault, an event not
    run) is out of its bound, its error None."""
    worst = {c: worst_mm(s) for c, s in by_cycle.items()}
    exempt: set[int] = set(range(0, first_cycle + WARMUP_CYCLES))
    checkpoints: dict[int, tuple[float, str]] = {}
    for t in transients:
        c0 = t["cycle"]
        exempt.update(range(c0, c0 + SETTLE_CYCLES))
        after, bound = t["checkpoint"]
        checkpoints[c0 + after] = (bound, t["name"])
    out_of_bounds = []
    for cycle, err in sorted(worst.items()):
        if cycle in checkpoints:
            bound, why = checkpoints[cycle][0], checkpoints[cycle][1]
        elif cycle in exempt:
            continue
        else:
            bound, why = STEADY_BOUND_MM, "steady"
        invalid = invalid_valves(by_cycle[cycle])
        if invalid or (err is not None and err > bound):
            valves = by_cycle[cycle]["valves"]
            before = [t for t in transients if t["cycle"] <= cycle + 1]
            valve = invalid[0] if invalid else max(valves, key=lambda v: valves[v]["max_abs_error_mm"])
            out_of_bounds.append({"cycle": cycle, "max_abs_error_mm": err, "bound_mm": bound, "bound": why,
                                  "valve": valve, "not_valid": invalid, "faults": by_cycle[cycle].get("faults", []),
                                  "latest_transient": before[-1] if before else None})
    judged = [c for c in worst if c in checkpoints or c not in exempt]
    steady = [worst[c] for c in judged if c not in checkpoints and worst[c] is not None]
    return {"cycles_judged": len(judged), "out_of_bounds": out_of_bounds, "worst_steady_mm": max(steady, default=None)}


def run_soak(minutes: float, *, mode: str = "lockstep", rate_hz: float = 10_000.0, progress=None) -> dict:
    if not 0.05 <= minutes <= 24 * 60:
        raise ValueError(f"minutes must lie in 0.05..1440, got {minutes:g}")
    if mode not in ("lockstep", "realtime"):
        raise ValueError(f"mode must be lockstep or realtime, got {mode!r}")
    progress = progress or (lambda message: None)
    with ExitStack() as stack:
        workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ffva-soak-")))
        env = child_env()
        token = env["FFVA_API_TOKEN"]
        children = Children(workdir, "soak-" + secrets.token_hex(4), free_port_base(), env)
        stack.callback(children.close)
        keys = wire.Keys(children.rig)
        summaries = _Summaries()
        session = stack.enter_context(zenoh.open(wire.zenoh_config("tool", port_base=children.port_base)))
        subs = [session.declare_subscriber(keys.controller_summary, summaries.on_summary),
                session.declare_subscriber(keys.plant_status, summaries.on_plant_status)]
        port = free_port()
        procs = {
            "controller": children.ffva("controller", "--data-dir", str(workdir / "data"), "--rate-hz", f"{rate_hz:g}",
                                        "--strategy", START_STRATEGY),
            "emulator": children.ffva("emulator", "--mode", mode, "--rate-hz", f"{rate_hz:g}"),
            "api": children.ffva("api", "--port", str(port), "--quiet"),
        }
        wait_http(port, procs["api"])
        base = f"http://127.0.0.1:{port}"
        client = stack.enter_context(RigClient(base, token=token, timeout_s=30.0))
        summaries.wait_cycle(1, 60, procs.values())
        first_cycle = summaries.last_cycle()
        summaries.wait_cycle(first_cycle + WARMUP_CYCLES, 120, procs.values())
        rss_ready = {name: rss_mb(p.pid) for name, p in procs.items()}
        rss_start = None  # after the first round of the script: every code path has run once (imports,
        # compiled kernels, memory banks of each shape); growth beyond that is what a leak would show
        progress(f"soak: stack up ({mode} at {rate_hz:g} Hz), warm at cycle {summaries.last_cycle()};"
                 f" RSS {', '.join(f'{n} {v:.0f} MB' for n, v in rss_ready.items())}")
        reader = _Reader(stack.enter_context(RigClient(base, timeout_s=10.0)))  # its own connection
        reader.thread.start()
        transients, rejected = [], []
        start = time.monotonic()
        end = start + 60.0 * minutes
        next_report = start + 60.0
        k = 0
        while time.monotonic() < end:
            name, body, checkpoint = SCRIPT[k % len(SCRIPT)]
            try:
                answer = client.request_transient(**body, ramp_cycles=0)
            except RigApiError as exc:
                rejected.append({"name": name, "status": exc.status, "answer": {"code": exc.code, "message": exc.message}})
            else:
                transients.append({"name": name, "cycle": answer.cycles[0], "checkpoint": checkpoint})
            k += 1
            target = summaries.last_cycle() + TRANSIENT_EVERY_CYCLES
            summaries.wait_cycle(target, 120, procs.values())
            if k == len(SCRIPT):
                rss_start = {name: rss_mb(p.pid) for name, p in procs.items()}
            if time.monotonic() >= next_report:
                next_report += 60.0
                progress(f"soak: {(time.monotonic() - start) / 60:.1f} of {minutes:g} min, cycle"
                         f" {summaries.last_cycle()}, {len(transients)} transients, {len(rejected)} rejected")
        rss_end = {name: rss_mb(p.pid) for name, p in procs.items()}
        if rss_start is None:  # a run shorter than one round of the script
            rss_start = rss_ready
        reader.stop.set()
        reader.thread.join(15)
        for name, proc in procs.items():
            if proc.poll() is not None:
                raise process_failure(proc, f"the {name} died")
        last = summaries.last_cycle()
        # the controller's own view, before the stack stops
        rig_now = client.rig()
        rig_faults = rig_now.faults
        telemetry_dropped = rig_now.counters.telemetry_dropped  # cycles whose traces (or summaries) it dropped
        for sub in subs:
            sub.undeclare()
        with summaries.cond:
            by_cycle = {c: s for c, s in summaries.by_cycle.items() if c <= last}
            plant_faults, plant_status = set(summaries.plant_faults), summaries.plant_status
            duplicates, malformed = summaries.duplicates, summaries.malformed
    first = min(by_cycle)
    # a summary's not_run_before counts the cycles before it the controller did not run (a stall of its
    # samples longer than a cycle): they were never published; any other missing cycle was lost
    not_run = sorted(c - k for c, s in by_cycle.items() for k in range(1, s.get("not_run_before", 0) + 1))
    lost = sorted(set(range(first, last + 1)) - set(by_cycle) - set(not_run))
    controller_faults = sorted({f for s in by_cycle.values() for f in s.get("faults", [])})
    horizon = plant_status["command_horizon"] if plant_status else None
    ticks = sum(horizon[k] for k in ("on_time", "from_horizon", "uncovered")) if horizon else 0
    shares = {k: round(100.0 * horizon[k] / ticks, 4) for k in ("on_time", "from_horizon", "uncovered")} if ticks else None
    late_ok = {"plant_command_late", "command_late"} if mode == "realtime" else set()
    memory = {name: {"ready_mb": round(rss_ready[name], 1), "start_mb": round(rss_start[name], 1),
                     "end_mb": round(rss_end[name], 1),
                     "growth_pct": round(100.0 * (rss_end[name] / rss_start[name] - 1.0), 2)} for name in procs}
    bounds = judge(by_cycle, transients, first)
    report = {
        "minutes": minutes, "mode": mode, "rate_hz": rate_hz,
        "cycles": {"first": first, "last": last, "received": len(by_cycle), "lost": lost, "not_run": not_run,
                   "duplicates": duplicates, "malformed": malformed, "telemetry_dropped": telemetry_dropped},
        "memory": memory,
        "transients": {"applied": len(transients), "rejected": rejected,
                       "kinds": sorted({t["name"] for t in transients}),
                       "list": [{"name": t["name"], "cycle": t["cycle"]} for t in transients]},
        "rest_reads": {"codes": reader.codes, "errors": reader.errors},
        "bounds": bounds,
        "deadline_misses": plant_status["deadline_misses"] if plant_status else None,
        "ticks_pct": shares,  # of the ticks: their own command on time, from a horizon, uncovered
        "horizon_age_ticks": horizon["age_ticks"] if horizon else None,
        "watchdog_trips": plant_status["watchdog_trips"] if plant_status else None,
        "faults": {"controller": controller_faults, "plant": sorted(plant_faults), "rig_now": rig_faults},
    }
    report["passed"] = (all(m["growth_pct"] <= MEMORY_GROWTH_LIMIT_PCT for m in memory.values()) and not lost
                        and not not_run
                        and not bounds["out_of_bounds"] and not rejected and not set(controller_faults) - late_ok
                        and not plant_faults - late_ok and reader.errors == 0
                        and (mode != "realtime" or (shares is not None and shares["uncovered"] <= UNCOVERED_LIMIT_PCT)))
    return report


def format_soak(r: dict) -> str:
    c, b = r["cycles"], r["bounds"]
    lines = [f"soak: {r['minutes']:g} min, emulator {r['mode']} at {r['rate_hz']:g} Hz:"
             f" {'PASSED' if r['passed'] else 'FAILED'}",
             f"  cycles {c['first']}..{c['last']}: {c['received']} summaries, lost {len(c['lost'])}"
             + (f" {c['lost'][:20]}" if c["lost"] else "") + f", not run {len(c['not_run'])}"
             + (f" {c['not_run'][:20]}" if c["not_run"] else "") + f", duplicates {c['duplicates']}",
             f"  transients applied {r['transients']['applied']}, rejected {len(r['transients']['rejected'])};"
             f" REST reads {r['rest_reads']['codes']}, errors {r['rest_reads']['errors']}",
             f"  bounds: {b['cycles_judged']} cycles judged, {len(b['out_of_bounds'])} out of bounds;"
             f" worst steady cycle {b['worst_steady_mm'] if b['worst_steady_mm'] is None else round(b['worst_steady_mm'], 4)} mm"]
    for o in b["out_of_bounds"][:10]:
        if o["max_abs_error_mm"] is None:
            lines.append(f"    cycle {o['cycle']}: not valid ({', '.join(o['not_valid'])}; {o['bound']})")
        else:
            lines.append(f"    cycle {o['cycle']}: {o['max_abs_error_mm']:.3f} mm > {o['bound_mm']} mm ({o['bound']})")
    lines.append("  memory (VmRSS when warm; after the first round of transients -> end):")
    for name, m in r["memory"].items():
        lines.append(f"    {name:<11} {m['ready_mb']:7.1f}; {m['start_mb']:7.1f} -> {m['end_mb']:7.1f} MB"
                     f" ({m['growth_pct']:+.2f} %)")
    lines.append(f"  emulator: deadline misses {r['deadline_misses']}, watchdog trips {r['watchdog_trips']}")
    if r["ticks_pct"]:
        t = r["ticks_pct"]
        lines.append(f"  ticks: on time {t['on_time']:.2f} %, from the horizon {t['from_horizon']:.2f} % (age p99"
                     f" {r['horizon_age_ticks']['p99']}, max {r['horizon_age_ticks']['max']}), uncovered {t['uncovered']:.4f} %")
    f = r["faults"]
    lines.append(f"  faults: controller {f['controller'] or '-'}, plant {f['plant'] or '-'}, now {f['rig_now'] or '-'}")
    return "\n".join(lines)

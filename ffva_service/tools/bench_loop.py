"""`ffva bench`'s network figures, from real processes on 127.0.0.1 with the project's zenoh settings.

- floor: a bare zenoh ping-pong between this process (the emulator's role) and an echo subprocess
  (the controller's role, `python -m ffva_service.tools.bench_loop echo`): sample-sized msgpack payloads,
  back to back, each round trip timed here;
- the loop: `ffva controller` and `ffva emulator` subprocesses, telemetry on as always; the emulator
  times every round trip itself (sample put to command arrival, its status `command_rtt_us`) and
  counts per tick whether its own command came in time, a command horizon covered it or nothing did;
  lockstep once, then real time at 10 kHz against a cold controller (its cycle summaries, watched on
  zenoh here, held cycle by cycle against ffva simulate's steady scenario of the same seed: lockstep's
  figures) and down a ladder of rates to the highest with at most 0.1 % of the ticks late (the old
  figure) and the highest with at most 0.1 % uncovered (each rate with a controller designed for it);
- the API: `ffva api` subprocess, real time at the highest rate with at most 0.1 % uncovered, without
  and then with a bounded load of reads and writes from a few threads here (http.client, keep-alive),
  each against a cold controller, their cycles compared one by one.

Every process gets a rig name and ports of its own, so a running stack is not disturbed; all of them
are stopped before `network_figures` returns, whatever happens.
"""
from __future__ import annotations

import argparse
import http.client
import json
import os
import secrets
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import zenoh

from ffva_service import wire
from ffva_service.timing_stats import timing_stats
from ffva_service.tools.cycle_figures import invalid_valves, worst
from ffva_service.tools.scenarios import SETTLED_FROM_CYCLE, builtin_scenarios
from ffva_service.tools.simulate import MAX_CYCLES, run, scenario_from_dict
from ffva_service.tools.processes import (ChildProcess, Command, Supervisor, ffva_command, free_port, free_port_base,
                                          project_env)

REALTIME_RATE_HZ = 10_000.0
# down to the lowest rate the controller's default design supports (its q filter's 700 Hz < Nyquist)
RATE_LADDER_HZ = (10_000.0, 8_000.0, 6_000.0, 5_000.0, 4_000.0, 3_000.0, 2_500.0, 2_000.0)
MISS_LIMIT_PCT = 0.1
UNCOVERED_LIMIT_PCT = 0.1  # ticks nothing covered: neither their own command nor a horizon
TRACKING_SEED = 1  # the emulator's seed in the runs: the steady scenario's, so lockstep is ffva simulate's
LOCKSTEP_TICKS_PER_S = 3_000  # ticks to ask of a lockstep run per second of --seconds (it runs ~3-4 kHz here)
API_LOAD_RPS = 300.0
API_LOAD_THREADS = 3
API_WRITE_EVERY = 10  # one request in this many is a write (PUT the strategy in force)
START_TIMEOUT_S = 60.0


def child_env() -> dict:
    """The environment of the children: this one, with the project importable and a fresh API token
    (FFVA_API_TOKEN, never printed)."""
    return {**project_env(), "FFVA_API_TOKEN": secrets.token_urlsafe(24)}


class Children(Supervisor):
    """The subprocesses of one bench run on its rig and ports, their output in files of a temp dir;
    all stopped on close."""

    def __init__(self, workdir: Path, rig: str, port_base: int, env: dict) -> None:
        super().__init__(log_dir=workdir, env=env)
        self.workdir, self.rig, self.port_base = workdir, rig, port_base

    def start(self, command: Command) -> ChildProcess:
        # behind ffva up's launcher: the kernel kills the child when this process dies, even by SIGKILL
        # (a bench or soak killed outright left its lockstep pair running at full speed)
        launcher = [sys.executable, "-m", "ffva_service.tools.up", "--child-of", str(os.getpid())]
        return super().start(command, launcher=launcher, stdin=subprocess.DEVNULL)

    def ffva(self, command: str, *options: str) -> ChildProcess:
        return self.start(ffva_command(command, "--rig", self.rig, "--zenoh-port-base", str(self.port_base), *options))

    def close(self) -> None:
        self.stop_all()


def process_failure(proc: ChildProcess, what: str) -> RuntimeError:
    err = Path(proc.err_path).read_text()[-2000:]
    return RuntimeError(f"bench: {what} (exit {proc.poll()}); its stderr ends:\n{err}")


def _summary(proc: ChildProcess) -> dict:
    lines = [ln for ln in Path(proc.out_path).read_text().splitlines() if ln.startswith("summary: ")]
    if not lines:
        raise process_failure(proc, "the emulator printed no summary")
    return json.loads(lines[-1][len("summary: "):])


# ------------------------------------------------------------------------------------ floor
def echo_main(conf: zenoh.Config, keys: wire.Keys, seconds: float) -> None:
    """The floor's echo: every ping payload straight back on the pong key, for at most `seconds`."""
    with zenoh.open(conf) as session:
        pong = session.declare_publisher(keys.bench_pong, express=True,
                                         congestion_control=zenoh.CongestionControl.BLOCK)

        def on_ping(sample: zenoh.Sample) -> None:
            pong.put(sample.payload.to_bytes())

        subscriber = session.declare_subscriber(keys.bench_ping, on_ping)
        time.sleep(seconds)
        subscriber.undeclare()


def floor_figures(children: Children, seconds: float, payload: bytes) -> dict:
    """Back-to-back ping-pong for `seconds` (after 0.3 s of warm-up): the round trips in us."""
    keys = wire.Keys(children.rig)
    echo = children.start(Command("echo", [sys.executable, "-m", "ffva_service.tools.bench_loop", "echo", "--rig",
                                           children.rig, "--zenoh-port-base", str(children.port_base),
                                           "--seconds", str(seconds + START_TIMEOUT_S)]))
    arrived = [0.0]
    event = threading.Event()

    def on_pong(_sample: zenoh.Sample) -> None:
        arrived[0] = time.perf_counter()
        event.set()

    with zenoh.open(wire.zenoh_config("emulator", port_base=children.port_base)) as session:
        ping = session.declare_publisher(keys.bench_ping, express=True,
                                         congestion_control=zenoh.CongestionControl.BLOCK)
        subscriber = session.declare_subscriber(keys.bench_pong, on_pong)
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:  # link up: until a pong comes back
            event.clear()
            ping.put(payload)
            if event.wait(0.05):
                break
            if echo.poll() is not None or time.monotonic() > deadline:
                raise process_failure(echo, "the floor's echo process never answered")
        rtt_us, lost = [], 0
        clock = time.perf_counter
        warm_end = clock() + 0.3
        end = warm_end + seconds
        while True:
            event.clear()
            t0 = clock()
            if t0 >= end:
                break
            ping.put(payload)
            if not event.wait(1.0):
                lost += 1
                continue
            if t0 >= warm_end:
                rtt_us.append((arrived[0] - t0) * 1e6)
        subscriber.undeclare()
    echo.stop()
    return {**timing_stats(rtt_us), "lost": lost, "payload_bytes": len(payload)}


# ------------------------------------------------------------------------------------ the loop
def _start_controller(children: Children, rate_hz: float, name: str = "") -> ChildProcess:
    """A controller at rate_hz with a fresh data dir of its own (cold: nothing learned)."""
    data_dir = children.workdir / f"data-{int(rate_hz)}{name}"
    return children.ffva("controller", "--data-dir", str(data_dir), "--rate-hz", f"{rate_hz:g}")


def _run_emulator(children: Children, controller: ChildProcess, mode: str, rate_hz: float,
                  ticks: int, timeout_s: float) -> dict:
    """One emulator run of `ticks` against a running controller (seed TRACKING_SEED, 1000 rpm: the
    steady scenario's plant); its final summary."""
    emulator = children.ffva("emulator", "--mode", mode, "--rate-hz", f"{rate_hz:g}", "--ticks", str(ticks),
                             "--seed", str(TRACKING_SEED))
    try:
        emulator.wait(timeout_s)
    except subprocess.TimeoutExpired:
        emulator.stop()
        if controller.poll() is not None:
            raise process_failure(controller, "the controller died") from None
        raise process_failure(emulator, f"the {mode} emulator did not finish {ticks} ticks in {timeout_s:.0f} s") from None
    if emulator.returncode != 0:
        raise process_failure(emulator, f"the {mode} emulator failed")
    if controller.poll() is not None:
        raise process_failure(controller, "the controller died")
    return _summary(emulator)


def _realtime(summary: dict, rate_hz: float, seconds: float) -> dict:
    """A real-time run's figures from the emulator's summary: the old ones (misses: ticks whose own
    command was late) and the horizon's shares of the ticks (on time, played from a horizon, uncovered)."""
    published = max(1, summary["samples_published"])
    horizon = summary["command_horizon"]
    return {"rate_hz": rate_hz, "seconds": seconds, "achieved_hz": summary["tick_rate_hz"],
            "miss_pct": 100.0 * summary["deadline_misses"] / published, "misses": summary["deadline_misses"],
            "overruns": summary["overruns"], "latency_p99_us": summary["command_rtt_us"]["p99"],
            "latency_median_us": summary["command_rtt_us"]["median"],
            "on_time_pct": 100.0 * horizon["on_time"] / published,
            "horizon_pct": 100.0 * horizon["from_horizon"] / published,
            "uncovered_pct": 100.0 * horizon["uncovered"] / published, "uncovered": horizon["uncovered"],
            "horizon_age_ticks": horizon["age_ticks"], "tuning": summary.get("tuning")}


class SummaryWatch:
    """The controller's cycle summaries on zenoh (a tool session of the bench), and its statuses, to know
    when a controller just started reaches this session (before that, its summaries would be lost)."""

    def __init__(self, session: zenoh.Session, keys: wire.Keys) -> None:
        self.cycles: list[dict] = []
        self._lock = threading.Lock()
        self._status = threading.Event()
        self._sub = session.declare_subscriber(keys.controller_summary, self._on_summary)
        self._status_sub = session.declare_subscriber(keys.controller_status, lambda _sample: self._status.set())

    def wait_linked(self, controller: ChildProcess) -> None:
        """Until a status of the controller (once a second) has come: its publications reach us."""
        self._status.clear()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self._status.wait(0.1):
            if controller.poll() is not None or time.monotonic() > deadline:
                raise process_failure(controller, "the controller's status never reached the bench")

    def _on_summary(self, sample: zenoh.Sample) -> None:
        try:
            summary = wire.decode_controller_message(sample.payload.to_bytes(), "summary")
        except wire.WireError:
            return
        with self._lock:
            self.cycles.append(summary)

    def take(self) -> list[dict]:
        with self._lock:
            cycles, self.cycles = self.cycles, []
        return cycles

    def close(self) -> None:
        self._sub.undeclare()
        self._status_sub.undeclare()


def tracking_figures(cycles: list[dict], reference: list[dict] | None = None) -> dict:
    """The worst valve's max |error| over the steady cycles (from SETTLED_FROM_CYCLE on, no fault) of a
    live run and, with the reference run of the same seed and strategy (ffva simulate: lockstep's
    figures), the reference's over the same cycles and the largest per-cycle difference from it. A
    steady cycle with a valve whose figures are not valid (it did not track) is listed in
    not_valid_cycles, a cycle out of every bound; the figures are those of the valid ones."""
    steady = [c for c in cycles if c["cycle"] >= SETTLED_FROM_CYCLE and not c["faults"]]
    valid = [c for c in steady if not invalid_valves(c)]
    out = {"cycles": len(cycles), "first_cycle": min((c["cycle"] for c in cycles), default=None),
           "last_cycle": max((c["cycle"] for c in cycles), default=None), "steady_cycles": len(steady),
           "not_valid_cycles": [c["cycle"] for c in steady if invalid_valves(c)],
           "max_abs_error_mm": max((worst(c) for c in valid), default=None),
           "faults": sorted({f for c in cycles for f in c["faults"]})}
    if reference is not None:
        by_cycle = {c["cycle"]: c for c in reference if not invalid_valves(c)}
        diffs = [abs(worst(c) - worst(by_cycle[c["cycle"]])) for c in valid if c["cycle"] in by_cycle]
        last = out["last_cycle"] or 0
        out["lockstep_max_abs_error_mm"] = max((worst(c) for c in by_cycle.values()
                                                if SETTLED_FROM_CYCLE <= c["cycle"] <= last), default=None)
        out["max_cycle_difference_mm"] = max(diffs, default=None)  # None: no steady cycle to compare
    return out


def lockstep_reference(cycles: int, rate_hz: float) -> list[dict]:
    """ffva simulate's steady scenario (what lockstep gives, bit for bit) for `cycles` cycles."""
    data = {**builtin_scenarios()["steady"], "cycles": max(1, min(cycles, MAX_CYCLES)), "fs_hz": rate_hz}
    return run(scenario_from_dict(data, "steady"))["cycles"]


def loop_figures(children: Children, seconds: float, realtime_seconds: float, watch: SummaryWatch,
                 progress) -> dict:
    """Lockstep at 10 kHz; real time at 10 kHz for realtime_seconds against a cold controller, its
    tracking held against lockstep's cycle by cycle; then down RATE_LADDER_HZ (`seconds` each) for the
    highest rate with at most MISS_LIMIT_PCT misses (the old figure: ticks whose own command was late) and
    the highest with at most UNCOVERED_LIMIT_PCT uncovered ticks (None if none). Each rate runs against a
    controller designed for it."""
    controller = _start_controller(children, REALTIME_RATE_HZ, "-lockstep")
    ticks = max(200, int(seconds * LOCKSTEP_TICKS_PER_S))
    progress(f"lockstep: {ticks} ticks")
    lockstep = _run_emulator(children, controller, "lockstep", REALTIME_RATE_HZ, ticks, START_TIMEOUT_S + 20 * seconds)
    controller.stop()
    out = {"lockstep_rtt_us": {k: lockstep["command_rtt_us"][k] for k in ("median", "p99", "max", "n")},
           "lockstep_ticks_per_s": lockstep["tick_rate_hz"], "lockstep_misses": lockstep["deadline_misses"]}
    ladder = []
    controller = None

    def realtime_run(rate_hz: float, run_s: float, reference_for=None) -> dict:
        nonlocal controller
        if controller is not None:
            controller.stop()
        controller = _start_controller(children, rate_hz)
        watch.wait_linked(controller)
        ticks = max(100, int(round(run_s * rate_hz)))
        progress(f"real time at {rate_hz:g} Hz for {run_s:g} s")
        watch.take()
        run = _realtime(_run_emulator(children, controller, "realtime", rate_hz, ticks, START_TIMEOUT_S + 3 * run_s),
                        rate_hz, run_s)
        time.sleep(0.2)  # the last summary on its way
        cycles = watch.take()
        run["tracking"] = tracking_figures(cycles, None if reference_for is None else reference_for(len(cycles)))
        ladder.append(run)
        progress(f"  on time {run['on_time_pct']:.1f} %, from the horizon {run['horizon_pct']:.1f} %, uncovered"
                 f" {run['uncovered_pct']:.3f} %; worst steady cycle {format_mm(run['tracking']['max_abs_error_mm'])}")
        return run

    rt = realtime_run(REALTIME_RATE_HZ, realtime_seconds, lambda n: lockstep_reference(n, REALTIME_RATE_HZ))
    out["realtime"] = {**rt, "max_abs_error_mm": rt["tracking"]["max_abs_error_mm"],
                       "lockstep_max_abs_error_mm": rt["tracking"]["lockstep_max_abs_error_mm"],
                       "max_cycle_difference_mm": rt["tracking"]["max_cycle_difference_mm"],
                       "not_valid_cycles": rt["tracking"]["not_valid_cycles"]}

    def rung(rate_hz: float) -> dict:
        for r in ladder:
            if r["rate_hz"] == rate_hz:
                return r
        return realtime_run(rate_hz, seconds)

    out["max_rate_hz_at_0_1pct"] = _highest(rung, lambda r: r["miss_pct"] <= MISS_LIMIT_PCT)
    out["max_rate_hz_uncovered_0_1pct"] = _highest(rung, lambda r: r["uncovered_pct"] <= UNCOVERED_LIMIT_PCT)
    if controller is not None:
        controller.stop()
    out["rate_ladder"] = sorted(ladder, key=lambda r: -r["rate_hz"])
    return out


def _highest(rung, passes) -> float | None:
    """The highest rate of RATE_LADDER_HZ whose run passes, bisecting (misses taken to fall with the rate)."""
    lo, hi = 0, len(RATE_LADDER_HZ)  # the answer is the smallest passing index in [lo, hi); hi: none passes
    while lo < hi:
        mid = (lo + hi) // 2
        if passes(rung(RATE_LADDER_HZ[mid])):
            hi = mid
        else:
            lo = mid + 1
    return RATE_LADDER_HZ[hi] if hi < len(RATE_LADDER_HZ) else None


def format_mm(x: float | None) -> str:
    """A tracking figure for the progress lines and the bench's table ("-": none)."""
    return "-" if x is None else f"{x:.3f} mm"


# ------------------------------------------------------------------------------------ the API under load
def wait_http(port: int, proc: ChildProcess, path: str = "/api/v1/health") -> None:
    """Until GET path answers 200 (the API is up; for /api/v1/rig: it reaches the controller)."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise process_failure(proc, "the API process exited")
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
            conn.request("GET", path)
            response = conn.getresponse()
            response.read()
            conn.close()
            if response.status == 200:
                return
        except OSError:
            pass
        time.sleep(0.1)
    raise process_failure(proc, f"the API did not answer {path}")


class _Load:
    """API_LOAD_THREADS threads sharing API_LOAD_RPS, reads and every API_WRITE_EVERY-th a write."""

    READS = ("/api/v1/rig", "/api/v1/cycles?last=1", "/api/v1/strategy", "/api/v1/transients")

    def __init__(self, port: int, token: str, seconds: float) -> None:
        self.port, self.token, self.seconds = port, token, seconds
        self.latency_ms: list[float] = []
        self.codes: dict[int, int] = {}
        self.errors = 0
        self.lock = threading.Lock()

    def _worker(self, index: int, start: float) -> None:
        period = API_LOAD_THREADS / API_LOAD_RPS
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
        body = json.dumps({"preset": "hcci-recompression"})
        headers = {"Authorization": f"Bearer {self.token}", "Content-Type": "application/json"}
        k = 0
        while True:
            due = start + (k + index / API_LOAD_THREADS) * period
            if due >= start + self.seconds:
                break
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            n = k * API_LOAD_THREADS + index
            t0 = time.perf_counter()
            try:
                if n % API_WRITE_EVERY == API_WRITE_EVERY - 1:
                    conn.request("PUT", "/api/v1/strategy", body=body, headers=headers)
                else:
                    conn.request("GET", self.READS[n % len(self.READS)])
                response = conn.getresponse()
                response.read()
                code = response.status
            except (OSError, http.client.HTTPException):
                conn.close()
                conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
                code = None
            ms = (time.perf_counter() - t0) * 1e3
            with self.lock:
                if code is None:
                    self.errors += 1
                else:
                    self.latency_ms.append(ms)
                    self.codes[code] = self.codes.get(code, 0) + 1
            k += 1
        conn.close()

    def run_while(self, body) -> object:
        start = time.perf_counter() + 0.2
        threads = [threading.Thread(target=self._worker, args=(i, start), daemon=True) for i in range(API_LOAD_THREADS)]
        for t in threads:
            t.start()
        try:
            return body()
        finally:
            for t in threads:
                t.join(self.seconds + 30)

    def figures(self) -> dict:
        ms = timing_stats(self.latency_ms)
        return {"requests": ms["n"] + self.errors, "p50_ms": ms["median"], "p99_ms": ms["p99"],
                "codes": {str(k): v for k, v in sorted(self.codes.items())}, "errors": self.errors,
                "target_rps": API_LOAD_RPS}


def api_load_figures(children: Children, rate_hz: float, seconds: float, watch: SummaryWatch, progress) -> dict:
    """Real time at rate_hz for `seconds`, without and then with the API load, each against a cold
    controller (the same seed, so the runs' cycles compare one by one)."""
    token = children.env["FFVA_API_TOKEN"]
    port = free_port()
    api = children.ffva("api", "--port", str(port), "--quiet", "--data-dir", str(children.workdir / "data"))
    wait_http(port, api)
    ticks = max(100, int(round(seconds * rate_hz)))

    def one_run(name: str, body) -> tuple[dict, list[dict]]:
        controller = _start_controller(children, rate_hz, f"-api-{name}")
        watch.wait_linked(controller)
        wait_http(port, api, "/api/v1/rig")  # the API reaches the new controller too
        watch.take()
        figures = _realtime(body(lambda: _run_emulator(children, controller, "realtime", rate_hz, ticks,
                                                       START_TIMEOUT_S + 3 * seconds)), rate_hz, seconds)
        time.sleep(0.2)  # the last summary on its way
        controller.stop()
        return figures, watch.take()

    progress(f"API load: real time at {rate_hz:g} Hz for {seconds:g} s without load")
    quiet, quiet_cycles = one_run("quiet", lambda emulate: emulate())
    progress(f"API load: the same with {API_LOAD_RPS:g} requests/s")
    load = _Load(port, token, seconds)
    # the load starts with the emulator; the emulator waits for its subscriber (the running
    # controller) for a moment, so the load covers the run
    loaded, loaded_cycles = one_run("loaded", load.run_while)
    progress("recording: the same with a recording of every tick running (and its file written at the end)")
    recording = _Recording(port, token, seconds)
    recorded, recorded_cycles = one_run("recorded", recording.run_while)
    recording.finish()
    api.stop()
    tracking = tracking_figures(loaded_cycles, quiet_cycles)
    with_recording = tracking_figures(recorded_cycles, quiet_cycles)
    return {**load.figures(), "rate_hz": rate_hz, "seconds": seconds,
            "recording": {**recording.figures, "miss_pct": recorded["miss_pct"],
                          "uncovered_pct": recorded["uncovered_pct"], "latency_p99_us": recorded["latency_p99_us"],
                          "max_abs_error_mm": with_recording["max_abs_error_mm"],
                          "max_cycle_difference_mm": with_recording["max_cycle_difference_mm"],
                          "not_valid_cycles": with_recording["not_valid_cycles"]},
            "miss_pct_without": quiet["miss_pct"], "miss_pct_with": loaded["miss_pct"],
            "uncovered_pct_without": quiet["uncovered_pct"], "uncovered_pct_with": loaded["uncovered_pct"],
            "latency_p99_us_without": quiet["latency_p99_us"], "latency_p99_us_with": loaded["latency_p99_us"],
            "max_abs_error_mm_without": tracking_figures(quiet_cycles)["max_abs_error_mm"],
            "max_abs_error_mm_with": tracking["max_abs_error_mm"],
            "max_cycle_difference_mm": tracking["max_cycle_difference_mm"],
            "not_valid_cycles_with": tracking["not_valid_cycles"]}


class _Recording:
    """A recording of every tick through the API (POST /recordings, start now) while a run goes; stopped
    after it (the file is written then) and described: ticks, gaps, file size, time to write."""

    def __init__(self, port: int, token: str, seconds: float) -> None:
        self.port, self.token, self.seconds = port, token, seconds
        self.id = None
        self.figures: dict = {}

    def _call(self, method: str, path: str, body: dict | None = None) -> dict:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        try:
            headers = {"Authorization": f"Bearer {self.token}", "Content-Type": "application/json"}
            conn.request(method, path, body=None if body is None else json.dumps(body), headers=headers)
            response = conn.getresponse()
            data = json.loads(response.read() or b"null")
            if response.status >= 400:
                raise RuntimeError(f"{method} {path}: {response.status} {data}")
            return data
        finally:
            conn.close()

    def run_while(self, body) -> object:
        self.id = self._call("POST", "/api/v1/recordings", {"start": {"on": "now"}, "post_s": self.seconds + 60.0,
                                                             "max_bytes": 2_000_000_000})["id"]
        return body()

    def finish(self) -> None:
        t0 = time.perf_counter()
        self._call("POST", f"/api/v1/recordings/{self.id}/stop")
        rec = {}
        while time.perf_counter() - t0 < 120:
            rec = self._call("GET", f"/api/v1/recordings/{self.id}")
            if rec["takes"] and not rec["writing"]:
                break
            time.sleep(0.1)
        take = rec["takes"][0] if rec.get("takes") else {}
        self.figures = {"ticks": take.get("ticks"), "gaps": take.get("gaps"), "missing_ticks": take.get("missing_ticks"),
                        "bytes": take.get("bytes"), "write_s": time.perf_counter() - t0, "state": take.get("state")}


# ------------------------------------------------------------------------------------ all of it
def network_figures(seconds: float, sample_payload: bytes, progress, *, realtime_seconds: float | None = None) -> dict:
    """The floor, the loop and the API under load, in this order, each process stopped at the end.
    realtime_seconds (default: seconds): the 10 kHz real-time run and the API load's runs."""
    realtime_seconds = seconds if realtime_seconds is None else realtime_seconds
    with ExitStack() as stack:
        workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ffva-bench-")))
        children = Children(workdir, "bench-" + secrets.token_hex(4), free_port_base(), child_env())
        stack.callback(children.close)
        progress(f"floor: zenoh ping-pong for {seconds:g} s")
        out = {"floor_rtt_us": floor_figures(children, seconds, sample_payload)}
        session = stack.enter_context(zenoh.open(wire.zenoh_config("tool", port_base=children.port_base)))
        watch = SummaryWatch(session, wire.Keys(children.rig))
        stack.callback(watch.close)
        out.update(loop_figures(children, seconds, realtime_seconds, watch, progress))
        median = out["floor_rtt_us"]["median"]
        out["lockstep_ratio"] = out["lockstep_rtt_us"]["median"] / median if median > 0 else None
        api_rate = out["max_rate_hz_uncovered_0_1pct"] or RATE_LADDER_HZ[-1]
        out["api_load"] = api_load_figures(children, api_rate, realtime_seconds, watch, progress)
        return out


def _echo_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m ffva_service.tools.bench_loop echo",
                                     description="The echo process of ffva bench's zenoh floor (not for use on its own).")
    parser.add_argument("role", choices=("echo",))
    parser.add_argument("--rig", required=True)
    parser.add_argument("--zenoh-port-base", type=int, required=True)
    parser.add_argument("--seconds", type=float, required=True, help="stop after this long at most")
    args = parser.parse_args(argv)
    echo_main(wire.zenoh_config("controller", port_base=args.zenoh_port_base), wire.Keys(args.rig), args.seconds)
    return 0


if __name__ == "__main__":
    sys.exit(_echo_cli(sys.argv[1:]))

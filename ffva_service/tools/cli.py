"""The `ffva` command line: one subcommand per process or tool."""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import sys
import threading

from ffva_service import wire


def _add_priority_option(parser: argparse.ArgumentParser, default: str) -> None:
    parser.add_argument("--realtime-priority", type=int, default=None, metavar="N",
                        help="SCHED_FIFO priority 1-99 for the tick (zenoh's threads), where the"
                             f" OS allows it (root, CAP_SYS_NICE), else one line says so; 0: normal scheduling"
                             f" ({default})")


def _priority(args: argparse.Namespace, default: int | None) -> int | None:
    """--realtime-priority as process_tuning takes it: None for normal scheduling."""
    if args.realtime_priority is None:
        return default
    if not 0 <= args.realtime_priority <= 99:
        raise ValueError(f"--realtime-priority must lie in 0..99, got {args.realtime_priority}")
    return args.realtime_priority or None


def _add_zenoh_options(parser: argparse.ArgumentParser) -> None:
    """Options every networked subcommand shares."""
    group = parser.add_argument_group("zenoh")
    group.add_argument("--rig", default=wire.DEFAULT_RIG,
                       help="rig name, the key root ffva/<rig>/ (letters, digits, _ and -;"
                            f" default {wire.DEFAULT_RIG})")
    group.add_argument("--zenoh-config", metavar="FILE.json5", default=None,
                       help="zenoh JSON5 config file; replaces the loopback peer defaults entirely")
    group.add_argument("--zenoh-port-base", type=int, default=wire.DEFAULT_PORT_BASE, metavar="PORT",
                       help="well-known loopback ports: emulator PORT, controller PORT+1, api PORT+2"
                            f" (default {wire.DEFAULT_PORT_BASE})")
    group.add_argument("--quiet", action="store_true", help="print nothing but errors")


# ------------------------------------------------------------------------------------ emulator
def _add_emulator(subparsers) -> None:
    parser = subparsers.add_parser(
        "emulator", help="run the plant emulator (samples out, commands in) on zenoh",
        description="Run the valve-head plant emulator as a zenoh process: it publishes one sample per tick "
                    "and applies the command answering it over the tick after the next. SIGINT/SIGTERM stop it.")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="realtime",
                        help="lockstep: wait for each command (deterministic); realtime: pace on the wall clock;"
                             " a tick whose own command is late plays the freshest command horizon covering it,"
                             " else holds the last command (default realtime)")
    parser.add_argument("--rate-hz", type=float, default=10_000.0, help="tick rate in Hz (default 10000)")
    parser.add_argument("--rpm", type=float, default=1000.0,
                        help="constant engine speed in rpm, within the rig's 600..3000 rpm (default 1000)")
    parser.add_argument("--allow-speed-outside-range", action="store_true",
                        help="let --rpm lie outside the rig's range (within the plant's 100..10000 rpm), to test the"
                             " controller's overspeed and underspeed faults; plant control's set_speed can force the"
                             " same with \"force\": true in its speed map, which the REST API never sends")
    parser.add_argument("--seed", type=int, default=None, help="random seed of the plant (noise, faults)")
    parser.add_argument("--ticks", type=int, default=None, metavar="N",
                        help="stop after N ticks (default: run until stopped)")
    parser.add_argument("--watchdog-ms", type=float, default=5.0,
                        help="plant time without a valid command before the plant seats the valves (default 5)")
    parser.add_argument("--controller-timeout-ms", type=float, default=1000.0, metavar="MS",
                        help="lockstep: wall time without the awaited command after which the controller counts as"
                             " gone and the plant runs on without it, so its watchdog seats the valves; a dropped"
                             " liveliness token counts at once (default 1000)")
    parser.add_argument("--record-played", metavar="FILE.npy", default=None,
                        help="realtime: at the end write, per tick, the seq of the command message whose entry it"
                             " applied (-1 none, -2 no sample), as numpy int32 .npy: replayable in-process")
    _add_priority_option(parser, "default: 50 in realtime mode, 0 in lockstep")
    _add_zenoh_options(parser)
    parser.set_defaults(run=_run_emulator)


def _run_emulator(args: argparse.Namespace) -> int:
    from ffva_service import process_tuning
    from plant_emulator import server

    try:
        if args.ticks is not None and args.ticks < 0:
            raise ValueError(f"--ticks must be non-negative, got {args.ticks}")
        if not args.controller_timeout_ms > 0:
            raise ValueError(f"--controller-timeout-ms must be positive, got {args.controller_timeout_ms:g}")
        if args.record_played is not None and args.mode != "realtime":
            raise ValueError("--record-played needs --mode realtime (lockstep applies every tick's own command)")
        priority = _priority(args, process_tuning.DEFAULT_PRIORITY if args.mode == "realtime" else None)
        keys = wire.Keys(args.rig)
        conf = wire.zenoh_config("emulator", port_base=args.zenoh_port_base, config_file=args.zenoh_config)
        plant = server.emulator_plant(rate_hz=args.rate_hz, rpm=args.rpm, seed=args.seed, watchdog_ms=args.watchdog_ms,
                                      speed_outside_range=args.allow_speed_outside_range)
    except ValueError as exc:  # the plant and wire say which value is wrong
        print(f"ffva emulator: error: {exc}", file=sys.stderr)
        return 2
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    seed = "random" if args.seed is None else args.seed
    say(f"ffva emulator: {args.mode} at {plant.fs_hz:g} Hz, {args.rpm:g} rpm, seed {seed}")
    say(f"  keys: sample {keys.sample}, command {keys.command},"
        f" status {keys.plant_status}, control {keys.plant_control}")
    say(f"  zenoh: listen {', '.join(wire.config_endpoints(conf, 'listen')) or '-'};"
        f" connect {', '.join(wire.config_endpoints(conf, 'connect')) or '-'}"
        + (f" (from {args.zenoh_config})" if args.zenoh_config else ""))

    def show_status(status: dict) -> None:
        h = status["command_horizon"]
        say(f"  t={status['time_s']:.3f} s ticks={status['ticks']} rate={status['tick_rate_hz']:.0f} Hz"
            f" on-time={h['on_time']} horizon={h['from_horizon']} (age p99 {h['age_ticks']['p99']})"
            f" uncovered={h['uncovered']}"
            f" late={status['commands_late']} stale={status['commands_stale']}"
            f" malformed={status['commands_malformed']} watchdog={'on' if status['watchdog_active'] else 'off'}"
            f" faults={','.join(status['faults']) or '-'}")

    stop_event = threading.Event()
    try:
        with _stop_on_signals(stop_event):
            summary = server.main(conf, plant, keys=keys, mode=args.mode, ticks=args.ticks,
                                  controller_timeout_s=args.controller_timeout_ms / 1000.0, stop_event=stop_event,
                                  on_status=None if args.quiet else show_status, played_path=args.record_played,
                                  realtime_priority=priority)
    except RuntimeError as exc:  # zenoh could not open (busy port, ...)
        print(f"ffva emulator: {exc}", file=sys.stderr)
        return 1
    say("summary: " + json.dumps(summary, sort_keys=True))
    return 0


# ------------------------------------------------------------------------------------ controller
def _add_controller(subparsers) -> None:
    parser = subparsers.add_parser(
        "controller", help="run the valve controller service (samples in, commands out, telemetry, RPC) on zenoh",
        description="Run the switched repetitive / PID valve controller as a zenoh process: it answers every plant "
                    "sample with a command, publishes per-cycle summaries, per-valve traces and a status once a "
                    "second, holds a liveliness token, and serves the RPC queryable (state, strategy, transients, "
                    "history). The data dir keeps the design models, the learned memory and integrators and the last strategy, so "
                    "a restarted controller starts learned. SIGINT/SIGTERM stop it cleanly (memory saved first).")
    parser.add_argument("--data-dir", metavar="DIR", default=None,
                        help="models/<valve>.json (written from the built-in emulator if absent), memory.json,"
                             " integrators.json and strategy.json live here (default ./data/<rig>)")
    parser.add_argument("--strategy", metavar="PRESET_OR_FILE", default=None,
                        help="the strategy to start with: a preset name or a JSON strategy file (default: the data"
                             " dir's strategy.json, else hcci-recompression)")
    parser.add_argument("--rate-hz", type=float, default=10_000.0,
                        help="control tick rate in Hz; must match the plant's (default 10000)")
    parser.add_argument("--no-learning", action="store_true",
                        help="run with the memories as they are: no repetitive learning (PID and stored corrections only)")
    parser.add_argument("--save-period-s", type=float, default=5.0, metavar="S",
                        help="save the memory bank and the strategy every S seconds, besides at the end (default 5)")
    parser.add_argument("--twin", action="store_true",
                        help="offer each scheduled strategy change the first memories and dwell levels of the shapes"
                             " it brings that the valves have not learned, learned on a twin of the built-in"
                             " emulated rig (in a process of its own) and calibrated to the valves' own memories, as"
                             " `ffva simulate --twin` does: for the built-in emulator, whose build the twin is")
    parser.add_argument("--twin-wait-ms", type=float, default=None, metavar="MS",
                        help="with --twin and a lockstep plant: how long a change's offer that falls due waits for"
                             " the twin's runs before the next sample is stepped (default 500, below the emulator's"
                             " default controller timeout: keep it below the plant's); past it the offer is made"
                             " late, once the runs are in")
    parser.add_argument("--reset-learned", action="store_true",
                        help="start without learned state: the data dir's memory.json and integrators.json are set"
                             " aside (renamed *.reset-<UTC time>, kept) before the start; while running, DELETE"
                             " /api/v1/memories, /integrators or /learned (per valve or all) does the same at a"
                             " cycle boundary")
    horizon = parser.add_argument_group("command horizon (what a plant plays while commands are late)")
    default = wire.CommandHorizon()
    horizon.add_argument("--horizon-ticks", type=int, default=default.ticks, metavar="N",
                         help=f"every command carries the commands predicted for the N ticks after it (default"
                              f" {default.ticks}; 0: none)")
    horizon.add_argument("--horizon-long-ticks", type=int, default=default.long_ticks, metavar="N",
                         help=f"... and every --horizon-long-every-th for N ticks (default {default.long_ticks};"
                              f" 0: none; at most {wire.MAX_HORIZON_TICKS})")
    horizon.add_argument("--horizon-long-every", type=int, default=default.long_every, metavar="K",
                         help=f"the long horizon goes with every K-th command (default {default.long_every})")
    _add_priority_option(parser, "default 50")
    _add_zenoh_options(parser)
    parser.set_defaults(run=_run_controller)


def _run_controller(args: argparse.Namespace) -> int:
    from ffva_service import data_dir as files
    from ffva_service import process_tuning
    from ffva_service import service
    from ffva_service.controller import MEMORY_PLAUSIBLE_RATIO
    from plant_emulator.linear_model import builtin_models

    try:
        keys = wire.Keys(args.rig)
        conf = wire.zenoh_config("controller", port_base=args.zenoh_port_base, config_file=args.zenoh_config)
        if not args.save_period_s > 0:
            raise ValueError(f"--save-period-s must be positive, got {args.save_period_s}")
        if args.twin_wait_ms is not None and not 0 <= args.twin_wait_ms <= 600_000:
            raise ValueError(f"--twin-wait-ms must lie in 0..600000, got {args.twin_wait_ms:g}")
        horizon = wire.CommandHorizon(args.horizon_ticks, args.horizon_long_ticks, args.horizon_long_every)
        priority = _priority(args, process_tuning.DEFAULT_PRIORITY)
        strategy = files.load_strategy(args.strategy) if args.strategy is not None else None
        data_dir = files.DataDir.of(args.data_dir, keys.rig).root
        controller, info = service.build_controller(data_dir, fs_hz=args.rate_hz, strategy=strategy,
                                                    learning=not args.no_learning, builtin_models=builtin_models,
                                                    reset_learned=args.reset_learned)
    except (ValueError, OSError) as exc:
        print(f"ffva controller: error: {exc}", file=sys.stderr)
        return 2
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    if info["memories_set_aside"]:  # said even with --quiet: learned state was refused
        worst_key = max(info["memories_set_aside"], key=info["memories_set_aside"].get)
        print(f"ffva controller: {len(info['memories_set_aside'])} memories these design models could not have learned"
              f" (the worst, {worst_key}, leaves {info['memories_set_aside'][worst_key]:g} of the error no correction"
              f" would; plausible is up to {MEMORY_PLAUSIBLE_RATIO:g}) set aside to {info['memories_aside_path']};"
              f" they learn again from the models", flush=True)
    if args.reset_learned:  # said even with --quiet: files were moved
        print(f"ffva controller: --reset-learned: {', '.join(info['set_aside']) or 'no learned state'} set aside",
              flush=True)
    say(f"ffva controller: {args.rate_hz:g} Hz, strategy {info['strategy']} (from {info['strategy_from']}),"
        f" learning {'off' if args.no_learning else 'on'}")
    say(f"  data: {data_dir} (models {'written: ' + ', '.join(info['models_written']) if info['models_written'] else 'loaded'},"
        f" {info['memories']} memories and {info['integrators']} integrators loaded)"
        + (f"; memory file: {info['memory_error']}" if "memory_error" in info else "")
        + (f"; integrators file: {info['integrators_error']}" if "integrators_error" in info else ""))
    say(f"  keys: sample {keys.sample}, command {keys.command}, summary {keys.controller_summary},"
        f" trace {keys.controller_trace_root}/<valve>, status {keys.controller_status},"
        f" alive {keys.controller_alive}, rpc {keys.controller_rpc}")
    say(f"  zenoh: listen {', '.join(wire.config_endpoints(conf, 'listen')) or '-'};"
        f" connect {', '.join(wire.config_endpoints(conf, 'connect')) or '-'}"
        + (f" (from {args.zenoh_config})" if args.zenoh_config else ""))

    def show_status(status: dict) -> None:
        lat, comp, c = status["timing"]["tick_latency_us"], status["timing"]["compute_us"], status["counters"]
        rpm = "-" if status["rpm"] is None else f"{status['rpm']:.0f}"
        say(f"  {status['state']} cycle={status['cycle']} rpm={rpm}"
            f" rate={status['tick_rate_hz']:.0f} Hz strategy={status['strategy']}"
            f" latency={_us(lat)} compute={_us(comp)} us"
            f" stale={c['stale']} gaps={c['gaps']} malformed={c['malformed']} memories={status['memories']}"
            f" faults={','.join(status['faults']) or '-'}")

    stop_event = threading.Event()
    twin = None
    try:
        with _stop_on_signals(stop_event):
            if args.twin:
                from ffva_service.tools.twin import TwinWorker
                from plant_emulator.params import PlantParams

                twin = TwinWorker(PlantParams.built(), controller.models, controller.config)
                say("  twin: first memories for scheduled changes, learned on the built-in emulator's build")
            final = service.main(conf, controller, keys=keys, data_dir=data_dir, fs_hz=args.rate_hz,
                                 stop_event=stop_event, save_period_s=args.save_period_s,
                                 on_status=None if args.quiet else show_status, horizon=horizon,
                                 realtime_priority=priority, first_memories=twin,
                                 offer_wait_s=service.LOCKSTEP_OFFER_WAIT_S if args.twin_wait_ms is None
                                 else args.twin_wait_ms / 1000.0)
    except RuntimeError as exc:  # zenoh could not open (busy port, ...)
        print(f"ffva controller: {exc}", file=sys.stderr)
        return 1
    finally:
        if twin is not None:
            twin.close()
    say("summary: " + json.dumps(final, sort_keys=True))
    return 0


def _us(stats: dict) -> str:
    """median/p99/max of a timing entry."""
    if stats["median"] is None:
        return "-"
    return f"{stats['median']:.0f}/{stats['p99']:.0f}/{stats['max']:.0f}"


# ------------------------------------------------------------------------------------ simulate
def _add_simulate(subparsers) -> None:
    from ffva_service.tools.simulate import builtin_scenarios

    names = ", ".join(builtin_scenarios())
    parser = subparsers.add_parser(
        "simulate", help="run emulator and controller in one process through a scenario",
        description="Step the plant emulator and the controller together (no network) through a built-in "
                    f"scenario ({names}) or a JSON scenario file, and print per-cycle tracking figures, then the "
                    "result of each of the scenario's checks (with --json: on stderr, and in the object's \"checks\"). "
                    "Exit 0 when every check passed, 1 when one failed; a scenario that is malformed or whose strategy "
                    "or changes the rig cannot run is refused before it starts (exit 2).")
    parser.add_argument("--scenario", required=True, metavar="NAME_OR_FILE",
                        help=f"a built-in scenario ({names}) or a JSON scenario file")
    parser.add_argument("--seed", type=int, default=None, help="plant seed (noise); default: the scenario's")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--step-by-step", action="store_true",
                        help="step every tick through the controller's and the plant's step() (several times slower; "
                             "the same figures bit for bit): by default the ticks that need no Python run in one "
                             "compiled loop")
    parser.add_argument("--twin", action="store_true",
                        help="first-cycle tracking: in the cycle before each change, offer the valves memories for "
                             "the ramp shapes it brings that they have not run, and its events' dwell levels, learned "
                             "on a twin of the rig (the emulator's physics, noise free) and calibrated to their own; "
                             "without it they start from the nearest lift's memory or the design model's warm start, "
                             "as the live stack does so far")
    parser.set_defaults(run=_run_simulate)


def _run_simulate(args: argparse.Namespace) -> int:
    from ffva_service.tools import simulate

    try:
        scenario = simulate.load_scenario(args.scenario)
        if args.seed is not None and not 0 <= args.seed < 2**32:
            raise simulate.ScenarioError(f"--seed must lie in 0..{2**32 - 1}, got {args.seed}")
    except simulate.ScenarioError as exc:
        print(f"ffva simulate: {exc}", file=sys.stderr)
        return 2
    try:
        result = _simulate_and_print(args, scenario)
    except BrokenPipeError:
        import os

        # The reader of stdout went away (`ffva simulate ... | head`): stop quietly, as Python's
        # documentation advises for SIGPIPE: stdout goes to devnull, so that the interpreter's own
        # flush at exit does not fail a second time, and the exit status is 1.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 1
    return 0 if result["passed"] else 1


def _simulate_and_print(args: argparse.Namespace, scenario) -> dict:
    """Run the scenario and print its cycles and its checks' results; returns the run's result."""
    from ffva_service.tools import simulate

    if args.json:
        on_terminal = sys.stderr.isatty()  # progress on a terminal only: --json output stays clean for pipes

        def progress(row):
            if on_terminal:
                print(f"\rcycle {row['cycle']}/{scenario.cycles}", end="", file=sys.stderr, flush=True)

        result = simulate.run(scenario, seed=args.seed, progress=progress, fused=not args.step_by_step,
                              twin=args.twin)
        if on_terminal:
            print(file=sys.stderr)
        _print_checks(result["checks"], sys.stderr)
        print(json.dumps(result), flush=True)
        return result
    print(f"scenario {scenario.name}: {scenario.description} ({scenario.cycles} cycles)")
    for change in scenario.changes:
        print(f"  cycle {change.cycle}: {change.description}")
    for cycle, faults in scenario.faults:
        print(f"  cycle {cycle}: plant faults {simulate.describe_faults(faults)}")
    print(simulate.header())
    result = simulate.run(scenario, seed=args.seed, progress=lambda row: print(simulate.format_row(row), flush=True),
                          fused=not args.step_by_step, twin=args.twin)
    print(f"wall {result['wall_s']:.2f} s, {result['realtime_factor']:.1f}x real time", flush=True)
    for offer in result["first_memories"]:
        print(f"twin, in cycle {offer['cycle']} for the change in cycle {offer['change_cycle']}: "
              f"{len(offer['memories'])} first memories" + (f" ({', '.join(offer['memories'])})" if offer["memories"] else "")
              + (f", refused: {offer['refused']}" if offer["refused"] else ""))
    _print_checks(result["checks"], sys.stdout)
    return result


def _print_checks(results: list[dict], file) -> None:
    """Each check's result on a line, then how many passed and failed (nothing without checks)."""
    from ffva_service.tools.checks import describe_result

    for check in results:
        print(describe_result(check), file=file)
    if results:
        failed = sum(not c["passed"] for c in results)
        print(f"checks: {len(results) - failed} passed, {failed} failed", file=file, flush=True)


# ------------------------------------------------------------------------------------ run
def _add_run(subparsers) -> None:
    from api.settings import DEFAULT_PORT, TOKEN_ENV

    parser = subparsers.add_parser(
        "run", help="run a scenario file against a running stack over REST and judge its checks",
        description="The scenario file of `ffva simulate` against a running stack (`ffva up`, or the processes "
                    "alone) through its REST API: the file's strategy from a few cycles ahead (its cycle 1), each "
                    "change scheduled at its cycle with at_cycle, the speed schedule and the faults through the "
                    "emulator (refused, named, when the plant is external), the cycles followed on the event "
                    "stream and the file's checks judged on them. Prints each cycle's worst error on stderr, then "
                    "the checks; the emulator's speed and faults are put back at the end, the strategy stays. "
                    "Ctrl-C takes back the changes scheduled and not started and says so. Exit 0 when every check "
                    "passed, 1 when one failed, 2 for an invalid file or a refused request (the API's message "
                    "shown), 3 when the stack is not there or went away.")
    parser.add_argument("--scenario", required=True, metavar="NAME_OR_FILE",
                        help="a built-in scenario or a JSON scenario file (as ffva simulate takes)")
    parser.add_argument("--api", default=f"http://127.0.0.1:{DEFAULT_PORT}", metavar="URL",
                        help=f"the stack's REST API (default http://127.0.0.1:{DEFAULT_PORT})")
    parser.add_argument("--token", default=None,
                        help=f"the API's write token (default: ${TOKEN_ENV}; `ffva up` prints it)")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object (as ffva simulate --json, with a 'live' part) instead of the table")
    parser.add_argument("--junit", metavar="FILE", default=None, help="also write a JUnit XML file: one test case per check")
    parser.set_defaults(run=_run_run)


def _run_run(args: argparse.Namespace) -> int:
    import os
    import signal

    from api.rest_client import RigApiError, RigClient, RigUnreachable
    from api.settings import TOKEN_ENV
    from ffva_service.tools import live_run, simulate

    def say(line: str) -> None:
        print(f"ffva run: {line}", file=sys.stderr, flush=True)

    try:  # the stack judges the strategies against its own limits (a dry run of every write first)
        scenario = simulate.load_scenario(args.scenario, judge_strategies=False)
    except simulate.ScenarioError as exc:
        say(str(exc))
        return 2
    token = args.token or os.environ.get(TOKEN_ENV)
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # a TERM stops it as Ctrl-C does
    with RigClient(args.api, token=token) as client:
        try:
            run = live_run.run_live(scenario, client, progress=say)
        except KeyboardInterrupt:
            say("cancelled")
            return 130
        except live_run.RunRefused as exc:
            say(str(exc))
            return 2
        except (RigApiError, RigUnreachable) as exc:
            return _rest_failure(exc, say)
    result = live_run.result(scenario, run, args.api)
    if args.junit:
        from ffva_service.rig import write_atomic

        write_atomic(args.junit, live_run.junit_xml(result))
    if args.json:
        print(json.dumps(result), flush=True)
        _print_checks(result["checks"], sys.stderr)
    else:
        from ffva_service.tools.simulate import format_row, header

        print(f"scenario {scenario.name} on {args.api} (its cycle 1 = the stack's cycle {run.first_cycle})")
        print(header())
        for row in result["cycles"]:  # the live summaries have no error against the true position
            print(format_row({**row, "rpm_mean": math.nan if row["rpm_mean"] is None else row["rpm_mean"],
                              "valves": {v: {"max_abs_error_true_mm": None, **f} for v, f in row["valves"].items()}}))
        _print_checks(result["checks"], sys.stdout)
    return 0 if result["passed"] else 1


def _rest_failure(exc, say) -> int:
    """The exit code of a command over REST for a refusal (2; 3 when the stack answered 502/503) or an
    unreachable stack (3), its reason said."""
    from api.rest_client import RigApiError

    if isinstance(exc, RigApiError):
        say(f"{exc.status} {exc.code}: {exc.message}")
        return 3 if exc.status in (502, 503) else 2
    say(f"the stack is not there or went away: {exc}")
    return 3


# ------------------------------------------------------------------------------------ record
def _add_record(subparsers) -> None:
    from api.settings import DEFAULT_PORT, TOKEN_ENV
    from ffva_service.recording.spec import FAULT_TRIGGER_NAMES, MAX_PRE_S, THRESHOLD_CHANNELS
    from ffva_service.transients import KINDS

    parser = subparsers.add_parser(
        "record", help="record the live loop, every tick, into ASAM MDF 4 files (through the REST API)",
        description="Arm a recording on a running stack (POST /recordings), show its progress on stderr, and save "
                    "each take's .mf4 into --out, printing each path on stdout. A take holds every control tick from "
                    "--pre s before its start trigger to --post s after it (or after the manual stop), channels with "
                    "units, the cycle summaries and events (transients, faults, triggers). Enter fires a manual "
                    "trigger; Ctrl-C stops the recording and saves what it took. Exit 0 with a take saved, 1 when "
                    "none was written, 2 for a spec the API refuses (its reason shown), 3 when the stack is not "
                    "there, 130 on Ctrl-C.")
    parser.add_argument("--api", default=f"http://127.0.0.1:{DEFAULT_PORT}", metavar="URL",
                        help=f"the stack's REST API (default http://127.0.0.1:{DEFAULT_PORT})")
    parser.add_argument("--token", default=None, help=f"the API's write token (default: ${TOKEN_ENV})")
    parser.add_argument("--spec", metavar="FILE", default=None,
                        help="a JSON recording spec (the POST /recordings body); the options below override it")
    parser.add_argument("--start", choices=("now", "manual", "transient", "fault", "threshold"), default=None,
                        help="what starts a take (default now)")
    parser.add_argument("--transient-kind", choices=KINDS, default=None, help="--start transient: only this kind")
    parser.add_argument("--fault", action="append", metavar="NAME", choices=FAULT_TRIGGER_NAMES,
                        help="--start fault: this fault (repeatable; default any), e.g. intake_front:lvdt_out_of_range"
                             " or plant:lvdt_offset")
    parser.add_argument("--channel", choices=THRESHOLD_CHANNELS, default=None, metavar="CHANNEL",
                        help="--start threshold: crank_deg, rpm or <valve>.<desired_mm|measured_mm|error_mm|command_v>")
    parser.add_argument("--above", type=float, default=None, help="--start threshold: fires rising above this")
    parser.add_argument("--below", type=float, default=None, help="--start threshold: fires falling below this")
    parser.add_argument("--abs", action="store_true", help="--start threshold: on the channel's magnitude")
    parser.add_argument("--stop-manual", action="store_true", help="a take ends on Enter (then --post s more)")
    parser.add_argument("--pre", type=float, default=None, metavar="S",
                        help=f"seconds before the start trigger, 0..{MAX_PRE_S:g} (default 0)")
    parser.add_argument("--post", type=float, default=None, metavar="S",
                        help="seconds after the start trigger (or after the manual stop) (default 1)")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="a take's longest, in seconds")
    parser.add_argument("--repeat", type=int, default=None, metavar="N", help="takes (default 1)")
    parser.add_argument("--max-bytes", type=int, default=None, metavar="N", help="a take's size bound (cut there)")
    parser.add_argument("--name", default=None, help="the recording's name")
    parser.add_argument("--out", default=".", metavar="DIR", help="where the .mf4 files are saved (default .)")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="stop the recording after this many seconds, taken or not (default: wait)")
    parser.set_defaults(run=_run_record)


def _run_record(args: argparse.Namespace) -> int:
    import os
    import signal
    from pathlib import Path

    from api.rest_client import RigApiError, RigClient, RigUnreachable
    from api.settings import TOKEN_ENV
    from ffva_service.tools import record

    def say(line: str) -> None:
        print(f"ffva record: {line}", file=sys.stderr, flush=True)

    try:
        spec = record.spec_from_args(args)
    except ValueError as exc:
        say(str(exc))
        return 2
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # a TERM stops it as Ctrl-C does
    with RigClient(args.api, token=args.token or os.environ.get(TOKEN_ENV)) as client:
        try:
            paths = record.record(client, spec, Path(args.out), progress=say, timeout_s=args.timeout)
        except KeyboardInterrupt as exc:
            for path in (exc.args[0] if exc.args else []):
                print(path, flush=True)
            return 130
        except record.RecordFailed as exc:
            say(str(exc))
            return 1
        except (RigApiError, RigUnreachable) as exc:
            return _rest_failure(exc, say)
    for path in paths:
        print(path, flush=True)
    return 0


# ------------------------------------------------------------------------------------ design, model
def _add_design(subparsers) -> None:
    parser = subparsers.add_parser(
        "design", help="print the repetitive-control design of each actuator",
        description="For each actuator: the design model, the zero split B+ / B-, b, q, kr, the robust-stability "
                    "margin min over frequency of 1 - |q||1 - kr |B-|^2/b (1 + Delta)| with Delta measured on the "
                    "emulator against the model, and the sensitivity at the first 10 harmonics of a 1000 rpm cycle "
                    "and at 10 Hz.")
    parser.add_argument("--models", metavar="DIR", default=None,
                        help="directory of <valve>.json model files (default: linearise the built-in emulator)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the text report")
    parser.set_defaults(run=_run_design)


def _run_design(args: argparse.Namespace) -> int:
    from ffva_service.data_dir import load_models
    from ffva_service.tools.design_report import design_report, format_report
    from plant_emulator.linear_model import design_models
    from plant_emulator.params import TEN_PERCENT_OFF, PlantParams

    try:
        models = design_models(PlantParams.built()) if args.models is None else load_models(args.models)
    except ValueError as exc:
        print(f"ffva design: {exc}", file=sys.stderr)
        return 2
    rig = PlantParams.built()
    report = design_report(models, extra_plants={label: rig.with_overrides(off) for label, off in TEN_PERCENT_OFF.items()})
    print(json.dumps(report) if args.json else format_report(report))
    return 0


def _add_model(subparsers) -> None:
    parser = subparsers.add_parser(
        "model", help="write the design model files of the built-in emulator",
        description="Linearise the built-in emulator's four actuators with the inner proportional loop closed and "
                    "write one <valve>.json design model file each (A, B, delay at the tick rate).")
    parser.add_argument("--out", metavar="DIR", required=True, help="directory to write the model files into")
    parser.add_argument("--rate-hz", type=float, default=10_000.0, help="control rate in Hz (default 10000)")
    parser.add_argument("--inner-loop-gain", type=float, default=1.0, metavar="V_PER_MM",
                        help="inner proportional loop gain in V/mm (default 1)")
    parser.set_defaults(run=_run_model)


def _run_model(args: argparse.Namespace) -> int:
    from ffva_service.data_dir import save_models
    from plant_emulator.linear_model import design_models
    from plant_emulator.params import PlantParams

    try:
        models = design_models(PlantParams.built(), fs_hz=args.rate_hz, inner_loop_gain_v_per_mm=args.inner_loop_gain)
        paths = save_models(models, args.out)
    except (ValueError, OSError) as exc:
        print(f"ffva model: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


# ------------------------------------------------------------------------------------ report
def _add_report(subparsers) -> None:
    parser = subparsers.add_parser(
        "report", help="run the design and the built-in scenarios; write the paper's figures and one HTML page",
        description="Run the repetitive-control design (as ffva design: nominal plant, 10 % slower, 10 % faster) and "
                    "every built-in scenario (as ffva simulate, all their cycles, default seed), and write into DIR "
                    "PNG figures numbered as the paper's: fig04 tracking error versus harmonics passed, fig05 "
                    "frequency responses of the four actuators (emulator measured, model), fig06 |q| against "
                    "1/|Delta|, fig07 the sensitivity with its notches at the harmonics, fig09-fig14 desired and "
                    "measured lift with the error around the lift, duration, phase, speed and mode transients and "
                    "every cycle's max error; first_cycles, the first-cycle error of the transients that bring "
                    "shapes never run (mode-switch, lift-step and examples/scenarios/), without and with the twin "
                    "(ffva simulate --twin), on the three plants; and index.html, one page that opens offline "
                    "(images referenced relatively, no script), with a table of each figure the paper reports "
                    "beside this run's. "
                    "Files of a previous report in DIR are overwritten. Takes about 40 s; one line per "
                    "step on stderr, the table on stdout. Exit 2 if DIR cannot be a directory.")
    parser.add_argument("--out", metavar="DIR", default="report",
                        help="directory to write index.html and the PNG files into, created if absent"
                             " (default ./report)")
    parser.set_defaults(run=_run_report)


def _run_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"ffva report: --out {out} is a file, not a directory", file=sys.stderr)
        return 2
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"ffva report: cannot create {out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    from ffva_service.tools.report import write_report

    try:
        written = write_report(out, progress=lambda line: print(f"ffva report: {line}", file=sys.stderr, flush=True))
    except OSError as exc:
        print(f"ffva report: cannot write into {out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    for row in written["table"]:
        print(f"{row.figure:<10} {row.quantity}: {row.shown} (paper: {row.paper}"
              + (f"; held to {row.bound}: {row.verdict})" if row.verdict != "-" else ")"))
    print(f"wrote {written['index']} and {len(written['figures'])} figures in {written['wall_s']:.0f} s")
    return 0


# ------------------------------------------------------------------------------------ identify
def _add_identify(subparsers) -> None:
    from ffva_service import identification as ident

    parser = subparsers.add_parser(
        "identify", help="identify the four actuators' design models on the live loop and write the model files",
        description="System identification on the live loop (the emulator or a real rig), as the paper's "
                    "workflow: with the inner proportional loop closed (servo = kp (r - y)), each actuator is held "
                    "off its seat at --lift-mm and excited by a multisine over --band-hz (the four at once, their "
                    "lines dealt out in turn, or --one-at-a-time); the frequency response from reference to LVDT is "
                    "estimated with its coherence over whole periods; a sampled-data model is fitted (a continuous "
                    "actuator of --order poles, zero-order hold, the command delay, the inner loop closed: "
                    "G = z^-d B(z^-1)/A(z^-1)) by output error weighted by coherence; Delta = measured/model - 1; "
                    "and the widest q cut-off (the controller's 1 kHz first, then 100 Hz steps down) whose robust "
                    "margin min 1 - |q| |1 - kr |B-|^2/b (1 + Delta)| (with Delta's uncertainty; |Delta| <= 1 above "
                    "the band) is at least --required-margin is chosen and reported. Writes <valve>.json for the four "
                    "actuators (each atomically) and identification.json (responses, coherence, Delta, fits, q "
                    "candidates) into --out, by default the controller's data dir models/, which the controller "
                    "loads at start or on POST /api/v1/models/reload. While it runs it answers the plant's samples, "
                    "so it refuses to start while a controller runs on the rig (its liveliness token), unless "
                    "--force. Progress on stderr. Ctrl-C / SIGTERM abort: the references ramp down to the seat level "
                    "so the valves seat, then it stops; nothing is written (exit 130). Exit 0 when the models are "
                    "written, 1 if the run or the fit failed or no q meets the margin (no model written), 2 for bad "
                    "options or a controller running.")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--data-dir", metavar="DIR", default=None,
                       help="the controller's data dir: the model files go to DIR/models (default ./data/<rig>)")
    where.add_argument("--out", metavar="DIR", default=None,
                       help="write the model files and identification.json here instead of a data dir's models/"
                            " (not with --data-dir)")
    parser.add_argument("--rate-hz", type=float, default=10_000.0,
                        help="tick rate of the plant in Hz; the run checks it (default 10000)")
    parser.add_argument("--lift-mm", type=float, default=ident.DEFAULT_OPERATING_LIFT_MM,
                        help=f"operating point: the lift held during the excitation (default {ident.DEFAULT_OPERATING_LIFT_MM:g};"
                             " it and the amplitude must keep the valve off its seat and below the piston)")
    parser.add_argument("--amplitude-mm", type=float, default=ident.DEFAULT_AMPLITUDE_MM,
                        help=f"peak excursion of the reference about the lift (default {ident.DEFAULT_AMPLITUDE_MM:g})")
    parser.add_argument("--band-hz", type=float, nargs=2, metavar=("LOW", "HIGH"), default=list(ident.DEFAULT_BAND_HZ),
                        help="excitation band in Hz, on a 1 Hz grid (default 1 1000)")
    parser.add_argument("--periods", type=int, default=ident.DEFAULT_PERIODS,
                        help=f"measured periods of 1 s per excitation, at least 2 (default {ident.DEFAULT_PERIODS})")
    parser.add_argument("--one-at-a-time", action="store_true",
                        help="excite one actuator after another with every line (four times as long) instead of"
                             " the four at once")
    parser.add_argument("--order", type=int, default=ident.DEFAULT_ORDER,
                        help="poles of the continuous actuator model, odd: one real, (order-1)/2 complex pairs; the"
                             f" design model has A of order order+1, B of order order-1, d = 2 (default {ident.DEFAULT_ORDER})")
    parser.add_argument("--inner-loop-gain", type=float, default=1.0, metavar="V_PER_MM",
                        help="inner proportional loop gain kp in V/mm, as the controller runs it (default 1)")
    parser.add_argument("--required-margin", type=float, default=ident.DEFAULT_REQUIRED_MARGIN,
                        help=f"robust-stability margin q must meet (default {ident.DEFAULT_REQUIRED_MARGIN:g})")
    parser.add_argument("--force", action="store_true",
                        help="start even though a controller's liveliness token is on the rig (both would answer the"
                             " samples: only for a controller known to be detached from this plant)")
    parser.add_argument("--wait-s", type=float, default=10.0, metavar="S",
                        help="how long to wait for the plant and its first sample (default 10)")
    parser.add_argument("--json", action="store_true",
                        help="print the identification report (as identification.json) on stdout instead of the table")
    _add_zenoh_options(parser)
    parser.set_defaults(run=_run_identify)


def _progress_bar(quiet: bool):
    """progress(done, total, wall_s) drawing a bar on stderr: redrawn in place on a terminal, a line every
    10 % otherwise."""
    tty = sys.stderr.isatty()
    shown = [-1]

    def progress(done: int, total: int, wall_s: float) -> None:
        if quiet:
            return
        frac = done / total if total else 1.0
        step = int(frac * 10)
        if not tty and step == shown[0]:
            return
        shown[0] = step
        bar = "#" * int(frac * 30)
        line = f"ffva identify: [{bar:<30}] {100 * frac:3.0f}% {done}/{total} ticks, {wall_s:.1f} s"
        print(("\r" + line) if tty else line, end="" if tty and done < total else "\n", file=sys.stderr, flush=True)

    return progress


def _run_identify(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ffva_service import identification as ident
    from ffva_service.controller import ControllerConfig
    from ffva_service.data_dir import DataDir, save_identified
    from ffva_service.tools.identify import (ControllerRunning, IdentifyFailed, IdentifyRefused, format_identify,
                                             plan_summary, run_live)

    def fail(code: int, message: str) -> int:
        print(f"ffva identify: {message}", file=sys.stderr)
        return code

    try:
        keys = wire.Keys(args.rig)
        conf = wire.zenoh_config("tool", port_base=args.zenoh_port_base, config_file=args.zenoh_config)
        if not args.wait_s > 0:
            raise ValueError(f"--wait-s must be positive, got {args.wait_s}")
        if not args.inner_loop_gain > 0:
            raise ValueError(f"--inner-loop-gain must be positive, got {args.inner_loop_gain}")
        config = ControllerConfig.at_rate(args.rate_hz)
        excitation = ident.design_excitation(args.rate_hz, band_hz=tuple(args.band_hz), operating_lift_mm=args.lift_mm,
                                             amplitude_mm=args.amplitude_mm, simultaneous=not args.one_at_a_time,
                                             limits=config.limits)
        plan = ident.plan_run(excitation, seat_level_mm=config.limits.seat_level_mm, measure_periods=args.periods)
        if not (args.order % 2 == 1 and 1 <= args.order <= 9):
            raise ValueError(f"--order must be odd, 1..9, got {args.order}")
        if not 0 <= args.required_margin < 1:
            raise ValueError(f"--required-margin must lie in [0, 1), got {args.required_margin}")
        out = Path(args.out) if args.out is not None else DataDir.of(args.data_dir, keys.rig).models_dir
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out} is a file, not a directory")
    except ValueError as exc:
        return fail(2, f"error: {exc}")
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))
    say(f"ffva identify: rig {keys.rig}, {plan_summary(plan)}; kp {args.inner_loop_gain:g} V/mm")

    stop_event = threading.Event()
    try:
        with _stop_on_signals(stop_event):
            record = run_live(conf, plan, keys=keys, inner_loop_gain_v_per_mm=args.inner_loop_gain,
                              servo_limit_v=config.servo_limit_v, force=args.force, wait_s=args.wait_s,
                              stop_event=stop_event, progress=_progress_bar(args.quiet))
    except ControllerRunning as exc:
        return fail(2, str(exc))
    except IdentifyRefused as exc:
        return fail(130 if stop_event.is_set() else 1, str(exc))
    except (IdentifyFailed, RuntimeError) as exc:  # RuntimeError: zenoh could not open
        return fail(1, str(exc))
    if record.aborted is not None:
        code = 130 if record.aborted == "interrupted" else 1
        return fail(code, f"aborted ({record.aborted}) after {record.ticks_answered} ticks: the references were ramped"
                          f" down to the seat level {plan.seat_level_mm:g} mm; nothing written")
    c = record.counters
    say(f"ffva identify: {c['samples']} samples answered in {record.wall_s:.1f} s ({c['missing']} missing,"
        f" {c['stale']} stale, {c['faulted']} with a fault flag, {c['malformed']} malformed,"
        f" {c['periods_added']} period(s) added); fitting")
    try:
        result = ident.identify(record.plan, record.reference_mm, record.lvdt_mm, record.servo_v, record.valid,
                                inner_loop_gain_v_per_mm=args.inner_loop_gain, order=args.order,
                                required_margin=args.required_margin, config=config)
    except ident.IdentificationError as exc:
        return fail(1, f"fit failed: {exc}; nothing written")
    report = result.report()
    report["run"] = {"rig": keys.rig, "wall_s": record.wall_s, "counters": c}
    q = result.q
    files = []
    if q.chosen_q_cutoff_hz is not None:
        try:
            files = save_identified(out, result.models, report)
        except OSError as exc:
            return fail(1, f"cannot write into {out}: {exc.strerror or exc}")
    if args.json:
        report["files"] = files
        print(json.dumps(report, allow_nan=False))
    elif not args.quiet:
        print(format_identify(result, report))
    if q.chosen_q_cutoff_hz is None:
        best = max(q.candidates, key=lambda cand: cand.margin)
        return fail(1, f"no q cut-off from {q.candidates[0].q_cutoff_hz:g} down to {q.candidates[-1].q_cutoff_hz:g} Hz"
                       f" meets the margin {q.required_margin:g} (best {best.margin:.3f} at {best.q_cutoff_hz:g} Hz,"
                       f" {best.valve} at {best.at_hz:.0f} Hz); no model written")
    if q.chosen_q_cutoff_hz != q.controller_q_cutoff_hz:
        print(f"ffva identify: warning: the controller's q ({q.controller_q_cutoff_hz:g} Hz) does not meet the margin"
              f" {q.required_margin:g} on these models ({q.at_controller_q.margin:.3f}); {q.chosen_q_cutoff_hz:g} Hz"
              " does: run the controller with that q", file=sys.stderr)
    return 0


# ------------------------------------------------------------------------------------ bench
def _add_bench(subparsers) -> None:
    parser = subparsers.add_parser(
        "bench", help="measure what the loop costs on this machine",
        description="Benchmarks, not tests, all in one run on this machine: the bare zenoh round trip (the floor, "
                    "two processes, sample-sized payloads); the lockstep loop (emulator and controller processes, "
                    "telemetry on): round trip, ticks per second and ratio to the floor; real time at 10 kHz: "
                    "the ticks on time, played from a command horizon and uncovered, and the tracking held cycle "
                    "by cycle against lockstep's; down to the highest rate with at most 0.1 % of the ticks late "
                    "and with at most 0.1 % uncovered; the REST API under a bounded load (300 requests/s) with "
                    "the loop's shares and tracking with and without it; the controller's and the "
                    "emulator's step for four actuators and ffva simulate's real-time factor. Every process is "
                    "on 127.0.0.1 with ports and a rig name of its own, and stopped at the end. The table says "
                    "which of the targets hold. Quote medians and ratios from one run. Progress goes to stderr.")
    parser.add_argument("--seconds", type=float, default=5.0,
                        help="length of each measurement: the floor, each real-time rate of the ladder, and the"
                             " plant time of each compute figure (default 5)")
    parser.add_argument("--realtime-seconds", type=float, default=60.0, metavar="S",
                        help="length of the 10 kHz real-time run and of each API load phase (default 60)")
    parser.add_argument("--compute-only", action="store_true", help="only the compute figures (no processes)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.set_defaults(run=_run_bench)


def _run_bench(args: argparse.Namespace) -> int:
    from ffva_service.tools.bench import format_bench, run_bench

    result = _run_processes("bench", lambda progress: run_bench(args.seconds, progress=progress,
                                                                network=not args.compute_only,
                                                                realtime_seconds=args.realtime_seconds))
    if isinstance(result, int):
        return result
    print(json.dumps(result) if args.json else format_bench(result))
    return 0


def _run_processes(command: str, work):
    """work(progress) for a tool that runs processes of its own (bench, soak), progress on stderr, SIGTERM
    taken as Ctrl-C so its processes are stopped: its result, or the exit status it failed with (130
    interrupted, 2 a bad value, 1 a process of the run failed; each says which and how)."""
    try:
        with _sigterm_as_interrupt():
            return work(lambda line: print(line, file=sys.stderr, flush=True))
    except KeyboardInterrupt:
        print(f"ffva {command}: interrupted; its processes are stopped", file=sys.stderr)
        return 130
    except (ValueError, RuntimeError) as exc:
        print(f"ffva {command}: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ValueError) else 1


# ------------------------------------------------------------------------------------ soak
def _add_soak(subparsers) -> None:
    parser = subparsers.add_parser(
        "soak", help="run the whole stack for a while under transients and REST traffic, and report",
        description="A benchmark-like run, not a test: emulator, controller and API as processes on 127.0.0.1 "
                    "(a rig name and ports of their own) for M minutes, a transient over REST every 12 cycles "
                    "(lift, duration, phase, mode; each there and back) and a few REST reads a second. Reports "
                    "each process's resident memory (after a first round of transients, and at the end), lost cycle summaries, the "
                    "tracking bound of every cycle (each transient's checkpoint, 0.05 mm outside the 6 cycles "
                    "after a transient), deadline misses and every fault. Exit 0 if it passed (memory growth "
                    "<= 5 %, nothing lost, every cycle in bounds, no fault), 1 if not. Progress goes to stderr.")
    parser.add_argument("--minutes", type=float, required=True, help="how long to run after the warm-up")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                        help="the emulator's mode (default lockstep: a 10 kHz real-time loop across processes is"
                             " beyond this kind of machine, see ffva bench)")
    parser.add_argument("--rate-hz", type=float, default=10_000.0, help="tick rate (default 10000)")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    parser.set_defaults(run=_run_soak)


def _run_soak(args: argparse.Namespace) -> int:
    from ffva_service.tools.soak import format_soak, run_soak

    report = _run_processes("soak", lambda progress: run_soak(args.minutes, mode=args.mode, rate_hz=args.rate_hz,
                                                              progress=progress))
    if isinstance(report, int):
        return report
    print(json.dumps(report) if args.json else format_soak(report))
    return 0 if report["passed"] else 1


# ------------------------------------------------------------------------------------ up
def _add_up(subparsers) -> None:
    parser = subparsers.add_parser(
        "up", help="start the whole loopback stack: emulator, controller, REST API",
        description="Start the emulator, the controller and the REST API as child processes on 127.0.0.1, wait "
                    "until each is ready, print the API address, docs page and zenoh keys, and supervise them: "
                    "Ctrl-C or SIGTERM stops all children; a child that dies stops the others (exit 1).")
    parser.add_argument("--plant", choices=("emulator", "external"), default="emulator",
                        help="emulator: the built-in plant; external: leave it out, a real rig's I/O bridge "
                             "serves the same keys (default emulator)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                        help="emulator pacing: lockstep runs the loop as fast as it goes, never late; realtime "
                             "paces at 10 kHz and counts late commands (default lockstep)")
    parser.add_argument("--rpm", type=float, default=1000.0, help="emulator engine speed in rpm (default 1000)")
    parser.add_argument("--seed", type=int, default=None, help="emulator seed")
    parser.add_argument("--strategy", default=None, metavar="PRESET_OR_FILE",
                        help="the controller's starting strategy (default: its persisted one, else hcci-recompression)")
    parser.add_argument("--data-dir", default=None, metavar="DIR",
                        help="controller data directory: models, learned memories (default data/<rig>)")
    parser.add_argument("--learn-with-emulator-models", action="store_true",
                        help="with --plant external: learn even though the data dir holds only the emulator's design"
                             " models (by default the controller then runs with --no-learning; `ffva identify` makes"
                             " the rig's own)")
    parser.add_argument("--twin", action="store_true",
                        help="the controller offers each scheduled change the first memories of the shapes it brings,"
                             " learned on a twin of the built-in emulator (`ffva controller --twin`); with the"
                             " emulator only. In lockstep a due offer waits for the twin up to 20 s, and the"
                             " emulator takes a hung controller as gone after 30 s, not 1 s")
    parser.add_argument("--api-port", type=int, default=8000, help="REST API port on 127.0.0.1 (default 8000)")
    _add_zenoh_options(parser)
    parser.set_defaults(run=_run_up)


def _run_up(args: argparse.Namespace) -> int:
    from ffva_service.tools import up

    try:
        wire.Keys(args.rig)
        if not 1 <= args.api_port <= 65535:
            raise ValueError(f"--api-port must lie in 1..65535, got {args.api_port}")
    except ValueError as exc:
        print(f"ffva up: error: {exc}", file=sys.stderr)
        return 2

    def say(*parts, file=None):
        if file is not None or not args.quiet:
            print(*parts, file=file or sys.stdout, flush=True)

    return up.run(args, say=say)


# ------------------------------------------------------------------------------------ api
def _add_api(subparsers) -> None:
    parser = subparsers.add_parser(
        "api", help="run the REST API (FastAPI on uvicorn) in front of the controller and the emulator",
        description="Serve the REST API under /api/v1 (OpenAPI at /docs and /openapi.json): rig state, presets, "
                    "strategy, transients, cycle summaries (also as server-sent events) and, with the emulator as "
                    "the plant, its speed and faults. Reads are open; writes need 'Authorization: Bearer <token>' "
                    "with the token from FFVA_API_TOKEN (if unset, one is generated and printed once on stderr). "
                    "SIGINT/SIGTERM stop it.")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default 127.0.0.1: loopback only; 0.0.0.0 exposes the API "
                             "to every network this machine is on)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (default 8000; 0 picks a free one)")
    parser.add_argument("--data-dir", default=None, metavar="DIR",
                        help="the rig's data directory; recordings are written to DIR/recordings (default data/<rig>)")
    parser.add_argument("--recordings-quota-bytes", type=int, default=20_000_000_000, metavar="N",
                        help="the most the recordings' .mf4 files may take (default 20 GB): a take beyond it is not"
                             " written, and arming is refused once it is reached")
    _add_zenoh_options(parser)
    parser.set_defaults(run=_run_api)


def _run_api(args: argparse.Namespace) -> int:
    from api.app import create_app
    from api.serve import ApiServer, listen_socket
    from api.settings import Settings
    from ffva_service.tools.processes import port_free

    try:
        settings = Settings.from_env(host=args.host, port=args.port, rig=args.rig,
                                     zenoh_port_base=args.zenoh_port_base, zenoh_config=args.zenoh_config,
                                     data_dir=args.data_dir, recordings_quota_bytes=args.recordings_quota_bytes)
        if args.zenoh_config is None:
            wire.zenoh_config("api", port_base=args.zenoh_port_base)  # checks the port base
    except ValueError as exc:
        print(f"ffva api: error: {exc}", file=sys.stderr)
        return 2
    if args.zenoh_config is None:
        zenoh_port = args.zenoh_port_base + wire.ROLE_PORT_OFFSETS["api"]
        if not port_free(zenoh_port):
            print(f"ffva api: zenoh port 127.0.0.1:{zenoh_port} is already in use (another API on these ports? "
                  "choose others with --zenoh-port-base)", file=sys.stderr)
            return 1
    try:
        sock = listen_socket(settings.host, settings.port)
    except OSError as exc:
        print(f"ffva api: cannot listen on {settings.host}:{settings.port}: {exc.strerror or exc}"
              + (" (port in use? choose another with --port)" if exc.errno == 98 else ""), file=sys.stderr)
        return 1
    settings = settings.replace(port=sock.getsockname()[1])
    if settings.token_generated:  # the only time the token is ever shown
        print(f"ffva api: generated API token (set FFVA_API_TOKEN to choose one): {settings.token}",
              file=sys.stderr, flush=True)
    app = create_app(settings)
    server = ApiServer(app, quiet=args.quiet)
    if not args.quiet:
        base = settings.base_url
        print(f"ffva api: {base}/api/v1 (docs {base}/docs, OpenAPI {base}/openapi.json), rig {settings.rig}",
              flush=True)
    if settings.host not in ("127.0.0.1", "::1", "localhost"):
        print(f"ffva api: warning: listening on {settings.host}, not on loopback only", file=sys.stderr, flush=True)
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
    if not server.started:
        print(f"ffva api: could not start: {app.state.startup_error or 'see the log above'}", file=sys.stderr)
        return 1
    return 0


# ------------------------------------------------------------------------------------ plumbing
@contextlib.contextmanager
def _stop_on_signals(stop_event: threading.Event):
    """SIGINT and SIGTERM set the event (the loop then stops cleanly); the old handlers come back after,
    unless a signal came: then the process is on its way out and more of them are ignored (SIG_IGN, which
    Python keeps through its shutdown), so that an impatient Ctrl-C cannot break the clean stop or turn
    the exit status into a death by signal. Only the first signal sets the event: a second one
    arriving while the handler is inside Event.set (which holds the event's lock) would otherwise wait on
    that lock for ever (a double Ctrl-C hung the process)."""
    signalled = []

    def handler(signum, _frame) -> None:
        if signalled:
            return
        signalled.append(signum)
        stop_event.set()

    previous = {signum: signal.signal(signum, handler) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, signal.SIG_IGN if signalled else old)


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises KeyboardInterrupt in the main thread, as Ctrl-C does, so that a run's with-blocks
    unwind and stop its child processes (the default SIGTERM ends Python without running them)."""
    def interrupt(*_):
        raise KeyboardInterrupt
    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ffva", description="FFVA controller service: plant emulator, controller, REST API and tools.")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_emulator(subparsers)
    _add_controller(subparsers)
    _add_simulate(subparsers)
    _add_run(subparsers)
    _add_record(subparsers)
    _add_design(subparsers)
    _add_model(subparsers)
    _add_report(subparsers)
    _add_identify(subparsers)
    _add_bench(subparsers)
    _add_soak(subparsers)
    _add_api(subparsers)
    _add_up(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    import zenoh

    zenoh.try_init_log_from_env()  # RUST_LOG=... shows zenoh's own log
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())

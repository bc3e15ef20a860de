"""The `ffva` command line: one subcommand per process or tool (for now: emulator)."""
from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading

from ffva_service import wire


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
def emulator_plant(*, rate_hz: float = 10_000.0, rpm: float = 1000.0, seed: int | None = None,
                   watchdog_ms: float = 5.0):
    """The plant `ffva emulator` runs, from its options (tests rebuild it the same way)."""
    from plant_emulator.engine import SpeedSchedule
    from plant_emulator.plant import ValveHeadPlant

    return ValveHeadPlant(fs_hz=rate_hz, speed=SpeedSchedule.constant(rpm), seed=seed,
                          watchdog_s=watchdog_ms / 1000.0)


def _add_emulator(subparsers) -> None:
    parser = subparsers.add_parser(
        "emulator", help="run the plant emulator (samples out, commands in) on zenoh",
        description="Run the valve-head plant emulator as a zenoh process: it publishes one sample per tick "
                    "and applies the command answering it (DESIGN.md section 3). SIGINT/SIGTERM stop it.")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="realtime",
                        help="lockstep: wait for each command (deterministic); realtime: pace on the wall clock,"
                             " late commands are deadline misses (default realtime)")
    parser.add_argument("--rate-hz", type=float, default=10_000.0, help="tick rate in Hz (default 10000)")
    parser.add_argument("--rpm", type=float, default=1000.0, help="constant engine speed in rpm (default 1000)")
    parser.add_argument("--seed", type=int, default=None, help="random seed of the plant (noise, faults)")
    parser.add_argument("--ticks", type=int, default=None, metavar="N",
                        help="stop after N ticks (default: run until stopped)")
    parser.add_argument("--watchdog-ms", type=float, default=5.0,
                        help="plant time without a valid command before the plant seats the valves (default 5)")
    _add_zenoh_options(parser)
    parser.set_defaults(run=_run_emulator)


def _run_emulator(args: argparse.Namespace) -> int:
    from plant_emulator import server

    try:
        if args.ticks is not None and args.ticks < 0:
            raise ValueError(f"--ticks must be non-negative, got {args.ticks}")
        keys = wire.Keys(args.rig)
        conf = wire.zenoh_config("emulator", port_base=args.zenoh_port_base, config_file=args.zenoh_config)
        plant = emulator_plant(rate_hz=args.rate_hz, rpm=args.rpm, seed=args.seed, watchdog_ms=args.watchdog_ms)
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
        say(f"  t={status['time_s']:.3f} s ticks={status['ticks']} rate={status['tick_rate_hz']:.0f} Hz"
            f" misses={status['deadline_misses']} applied={status['commands_applied']}"
            f" late={status['commands_late']} stale={status['commands_stale']}"
            f" malformed={status['commands_malformed']} watchdog={'on' if status['watchdog_active'] else 'off'}"
            f" faults={','.join(status['faults']) or '-'}")

    stop_event = threading.Event()
    try:
        with _stop_on_signals(stop_event):
            summary = server.main(conf, plant, keys=keys, mode=args.mode, ticks=args.ticks,
                                  stop_event=stop_event, on_status=None if args.quiet else show_status)
    except RuntimeError as exc:  # zenoh could not open (busy port, ...)
        print(f"ffva emulator: {exc}", file=sys.stderr)
        return 1
    say("summary: " + json.dumps(summary, sort_keys=True))
    return 0


# ------------------------------------------------------------------------------------ plumbing
@contextlib.contextmanager
def _stop_on_signals(stop_event: threading.Event):
    """SIGINT and SIGTERM set the event (the loop then stops cleanly); the old handlers come back after."""
    previous = {signum: signal.signal(signum, lambda *_: stop_event.set())
                for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ffva", description="FFVA controller service: plant emulator, controller, REST API and tools.")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_emulator(subparsers)
    # Later: simulate, design, controller, api, up, bench (one _add_<name>(subparsers) each).
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    import zenoh

    zenoh.try_init_log_from_env()  # RUST_LOG=... shows zenoh's own log
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())

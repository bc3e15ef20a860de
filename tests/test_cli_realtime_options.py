"""The real-time options of `ffva emulator` and `ffva controller`: bad values are refused in one line,
exit 2, before anything starts."""
from __future__ import annotations

import subprocess
import sys

import pytest


def ffva(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", *args], capture_output=True, text=True,
                          timeout=60)


@pytest.mark.parametrize("args, message", [
    (("emulator", "--realtime-priority", "120"), "--realtime-priority must lie in 0..99, got 120"),
    (("emulator", "--mode", "lockstep", "--record-played", "x.npy"),
     "--record-played needs --mode realtime (lockstep applies every tick's own command)"),
    (("controller", "--realtime-priority", "-1"), "--realtime-priority must lie in 0..99, got -1"),
    (("controller", "--horizon-ticks", "-1"), "horizon ticks must be a non-negative integer, got -1"),
    (("controller", "--horizon-ticks", "50", "--horizon-long-ticks", "40"),
     "horizon long_ticks (40) must be 0 or at least ticks (50)"),
    (("controller", "--horizon-long-ticks", "5000"), "horizon long_ticks must be at most 2000, got 5000"),
    (("controller", "--horizon-long-every", "0"), "horizon long_every must be at least 1"),
])
def test_bad_realtime_options_are_refused_in_one_line(args, message, tmp_path):
    proc = ffva(*args, "--rig", "t-options", "--zenoh-port-base", "1")  # nothing may listen: refused first
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stderr.strip().splitlines() == [f"ffva {args[0]}: error: {message}"], proc.stderr
    assert not (tmp_path / "x.npy").exists()


def test_the_options_are_documented_in_the_help():
    emulator, controller = ffva("emulator", "--help").stdout, ffva("controller", "--help").stdout
    assert "--record-played FILE.npy" in emulator and "--realtime-priority N" in emulator
    for option in ("--horizon-ticks N", "--horizon-long-ticks N", "--horizon-long-every K", "--realtime-priority N"):
        assert option in controller, option

"""The simulate and identify command lines: a reader that goes away, options that exclude each other."""
import json
import subprocess
import sys

import pytest

from ffva_service.tools.cli import build_parser

FFVA = [sys.executable, "-m", "ffva_service.tools.cli"]
TIMEOUT_S = 180  # a cold start (numba's cache, scipy) on a loaded machine takes a while


def _no_trace(stderr: str) -> None:
    assert "Traceback" not in stderr and "BrokenPipeError" not in stderr and "Exception ignored" not in stderr, stderr


def test_simulate_piped_into_head_stops_quietly(tmp_path):
    """`ffva simulate --scenario FILE | head -1`: head leaves after the first line, long before the
    2000 cycles' rows (about 280 kB, more than a pipe holds, so simulate is still writing)."""
    path = tmp_path / "long.json"
    path.write_text(json.dumps({"cycles": 2000, "strategy": "hcci-recompression"}))
    sim = subprocess.Popen([*FFVA, "simulate", "--scenario", str(path)], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    head = subprocess.Popen(["head", "-1"], stdin=sim.stdout, stdout=subprocess.PIPE, text=True)
    sim.stdout.close()  # head is the only reader
    first, _ = head.communicate(timeout=TIMEOUT_S)
    stderr = sim.stderr.read()
    assert sim.wait(timeout=TIMEOUT_S) == 1  # stopped by the broken pipe, not after 2000 cycles
    assert first.startswith("scenario long: ")
    _no_trace(stderr)


def test_simulate_json_into_a_closed_pipe_stops_quietly():
    sim = subprocess.Popen([*FFVA, "simulate", "--scenario", "steady", "--json"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    sim.stdout.close()  # gone before the JSON object is written, as `| head -0` would be
    _, stderr = sim.communicate(timeout=TIMEOUT_S)
    assert sim.returncode == 1
    _no_trace(stderr)


def test_identify_takes_a_data_dir_or_an_out_dir_not_both(capsys):
    parser = build_parser()
    with pytest.raises(SystemExit) as stop:
        parser.parse_args(["identify", "--data-dir", "data/rig", "--out", "elsewhere"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "ffva identify: error: argument --out: not allowed with argument --data-dir" in err
    assert "[--data-dir DIR | --out DIR]" in err  # the usage line says so too
    assert parser.parse_args(["identify", "--data-dir", "d"]).data_dir == "d"
    args = parser.parse_args(["identify", "--out", "o"])
    assert args.out == "o" and args.data_dir is None

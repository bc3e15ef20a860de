"""Smoke test of `ffva bench`: it runs and reports its figures (the figures themselves are not timed
here: CI machines are shared and noisy)."""
import json
import subprocess
import sys


def test_bench_runs_briefly_and_reports_its_figures():
    proc = subprocess.run([sys.executable, "-m", "ffva_service.cli", "bench", "--seconds", "0.05", "--json"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in ("controller_step_us", "emulator_step_us"):
        assert {"median", "p99", "max"} <= set(out[key])
        assert 0 < out[key]["median"] <= out[key]["p99"] <= out[key]["max"]
    assert out["simulate_realtime_factor"] > 0
    assert out["ticks"] == 500
    bad = subprocess.run([sys.executable, "-m", "ffva_service.cli", "bench", "--seconds", "0"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "seconds must lie in" in bad.stderr

"""Smoke test of `ffva bench`: one short run of everything, with every figure of the issue's key list
present and consistent (the figures themselves are not judged here: CI machines are shared and noisy)."""
import json
import subprocess
import sys

import pytest

STATS = {"median", "p99", "max"}


@pytest.mark.timeout(400)
def test_bench_runs_for_a_second_and_reports_every_figure():
    proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "bench", "--seconds", "1", "--realtime-seconds",
                           "1.5", "--json"],
                          capture_output=True, text=True, timeout=360)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in ("floor_rtt_us", "lockstep_rtt_us", "controller_step_us", "emulator_step_us"):
        assert STATS <= set(out[key]), key
        assert 0 < out[key]["median"] <= out[key]["p99"] <= out[key]["max"], (key, out[key])
    assert out["floor_rtt_us"]["n"] > 100 and out["floor_rtt_us"]["payload_bytes"] > 100
    assert out["lockstep_rtt_us"]["n"] == 3000 and out["lockstep_misses"] == 0  # lockstep waits for each command
    assert out["lockstep_ratio"] == pytest.approx(out["lockstep_rtt_us"]["median"] / out["floor_rtt_us"]["median"])
    assert out["lockstep_ticks_per_s"] > 100
    rt = out["realtime"]
    assert rt["rate_hz"] == 10_000 and rt["seconds"] == 1.5 and 0 <= rt["miss_pct"] <= 100 and rt["latency_p99_us"] > 0
    # every tick is on time, from a horizon or uncovered; the late ones (the old misses) are the last two
    assert rt["on_time_pct"] + rt["horizon_pct"] + rt["uncovered_pct"] == pytest.approx(100.0)
    assert rt["horizon_pct"] + rt["uncovered_pct"] == pytest.approx(rt["miss_pct"])
    assert rt["horizon_age_ticks"]["p50"] <= rt["horizon_age_ticks"]["p99"] <= max(63, rt["horizon_age_ticks"]["max"])
    assert rt["tracking"]["cycles"] >= 10 and rt["lockstep_max_abs_error_mm"] is not None  # 12.5 cycles ran
    assert rt["max_abs_error_mm"] is None or rt["max_cycle_difference_mm"] >= 0.0
    rates = [r["rate_hz"] for r in out["rate_ladder"]]
    assert rates[0] == 10_000 and rates == sorted(rates, reverse=True)
    for key, figure in (("max_rate_hz_at_0_1pct", "miss_pct"), ("max_rate_hz_uncovered_0_1pct", "uncovered_pct")):
        best = out[key]
        assert best is None or (best in rates and next(r for r in out["rate_ladder"] if r["rate_hz"] == best)[figure] <= 0.1)
    api = out["api_load"]
    assert api["requests"] >= 350 and api["errors"] == 0 and 0 < api["p50_ms"] <= api["p99_ms"]
    assert set(api["codes"]) <= {"200", "409"}, api["codes"]  # reads, and writes of the strategy in force
    assert 0 <= api["miss_pct_without"] <= 100 and 0 <= api["miss_pct_with"] <= 100
    assert 0 <= api["uncovered_pct_without"] <= 100 and 0 <= api["uncovered_pct_with"] <= 100
    recording = api["recording"]  # the same run with a recording of every tick: its file written after
    assert recording["state"] == "written" and recording["ticks"] > 0 and recording["bytes"] > recording["ticks"] * 50
    assert 0 <= recording["uncovered_pct"] <= 100 and recording["latency_p99_us"] > 0
    assert out["simulate_realtime_factor"] > 0 and out["ticks"] == 10_000
    assert out["simulate_step_by_step_realtime_factor"] > 0 and 0.9 < out["simulate_fused_tick_share"] <= 1.0
    assert set(out["targets"]) == {"lockstep_ratio", "realtime_5khz", "realtime_uncovered", "realtime_tracking",
                                   "controller_step", "emulator_step", "simulate", "api_load", "recording"}
    assert all(v["met"] in (True, False) for v in out["targets"].values())


def test_bench_rejects_a_bad_length_and_compute_only_starts_no_process():
    bad = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "bench", "--seconds", "0"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "seconds must lie in" in bad.stderr
    proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "bench", "--seconds", "0.05", "--compute-only"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    assert "controller step" in proc.stdout and "zenoh floor" not in proc.stdout
    assert "not measured" in proc.stdout and "floor:" not in proc.stderr

"""The suite's hang guard (tests/conftest.py): a test that blocks where pytest-timeout's alarm cannot reach
ends the run a grace after its timeout, every thread's stack on stderr, exit 1; a test that merely runs
out of time is still failed by pytest-timeout and the run goes on. Both on a pytest run in a subprocess
that loads this suite's conftest with a grace of 1 s."""
from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

SUITE_CONFTEST = Path(__file__).resolve().parent / "conftest.py"

CONFTEST = f"""
import importlib.util

spec = importlib.util.spec_from_file_location("ffva_suite_conftest", {str(SUITE_CONFTEST)!r})
suite = importlib.util.module_from_spec(spec)
spec.loader.exec_module(suite)
suite.HANG_GRACE_S = 1.0
pytest_configure, pytest_unconfigure = suite.pytest_configure, suite.pytest_unconfigure
pytest_runtest_protocol = suite.pytest_runtest_protocol
"""

TESTS = """
import signal, time
import pytest

@pytest.mark.timeout(1)
def test_out_of_time():
    time.sleep(30)  # the alarm gets through: failed by pytest-timeout

def test_next():
    pass

@pytest.mark.timeout(1)
def test_blocks_the_alarm():
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM})  # as a native wait would: never delivered
    time.sleep(60)

def test_never_reached():
    pass
"""


@pytest.mark.timeout(120)
def test_a_test_blocking_the_alarm_ends_the_run_with_every_stack(tmp_path):
    (tmp_path / "conftest.py").write_text(CONFTEST)
    (tmp_path / "test_cases.py").write_text(textwrap.dedent(TESTS))
    (tmp_path / "pytest.ini").write_text("[pytest]\n")
    started = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "pytest", "-v", "-p", "no:cacheprovider", "test_cases.py"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=90)
    took_s = time.monotonic() - started
    assert run.returncode == 1, (run.stdout, run.stderr)
    assert "test_out_of_time FAILED" in run.stdout, run.stdout
    assert "test_next PASSED" in run.stdout, run.stdout
    assert "test_never_reached" not in run.stdout, run.stdout  # the run ended at the block
    assert "Timeout (0:00:02)!" in run.stderr, run.stderr  # the test's 1 s and the grace's 1 s
    assert 'test_cases.py", line 15 in test_blocks_the_alarm' in run.stderr, run.stderr  # where it hung
    assert took_s < 60, took_s  # not the 60 s sleep, nor the 30 s one


UNMARKED = """
import signal, time

def test_blocks_the_alarm_without_a_mark():
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM})
    time.sleep(60)
"""


@pytest.mark.timeout(120)
def test_the_guard_takes_the_command_lines_timeout_over_the_ini(tmp_path):
    """A test with no timeout mark: --timeout 2 on the command line, not the ini's 300, sets its guard."""
    (tmp_path / "conftest.py").write_text(CONFTEST)
    (tmp_path / "test_cases.py").write_text(textwrap.dedent(UNMARKED))
    (tmp_path / "pytest.ini").write_text("[pytest]\ntimeout = 300\n")
    run = subprocess.run([sys.executable, "-m", "pytest", "-v", "-p", "no:cacheprovider", "--timeout", "2",
                          "test_cases.py"], cwd=tmp_path, capture_output=True, text=True, timeout=90)
    assert run.returncode == 1, (run.stdout, run.stderr)
    assert "Timeout (0:00:03)!" in run.stderr, run.stderr  # 2 s and the grace's 1 s

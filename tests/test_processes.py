"""The supervisor of child processes: output in files, stopped by SIGTERM, or by SIGKILL when that is ignored."""
import signal
import sys
import time

import pytest

from ffva_service.tools.processes import Command, Supervisor, ffva_command


def test_output_in_files_named_by_the_command_and_stopped_in_order(tmp_path):
    children = Supervisor(log_dir=tmp_path, env={"GREETING": "hello"})
    say = children.start(Command("say", [sys.executable, "-c", "import os; print(os.environ['GREETING'])"],
                                 {"WHO": "x"}))
    sleep = children.start(Command("sleep", [sys.executable, "-c", "import time; time.sleep(60)"]))
    assert say.wait(timeout=30) == 0
    assert say.output() == ("hello\n", "") and say.out_path == tmp_path / "say0.out"
    assert sleep.alive() and sleep.err_path == tmp_path / "sleep1.err"
    assert [(c.name, code) for c, code in children.stop_all(last_first=True)] == [("sleep", -signal.SIGTERM), ("say", 0)]
    assert not sleep.alive()


def test_a_child_that_ignores_sigterm_is_killed(tmp_path):
    children = Supervisor(log_dir=tmp_path)
    stubborn = children.start(Command("stubborn", [sys.executable, "-c", (
        "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); time.sleep(60)")]))
    deadline = time.monotonic() + 30
    while stubborn.output()[0] != "ready\n":
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert stubborn.stop(timeout_s=0.5) == -signal.SIGKILL


def test_an_ffva_command_runs_the_cli_with_this_interpreter():
    c = ffva_command("emulator", "--quiet", env={"A": "1"})
    assert c.name == "emulator" and c.argv == [sys.executable, "-m", "ffva_service.tools.cli", "emulator", "--quiet"]
    assert c.env == {"A": "1"}
    with pytest.raises(FileNotFoundError):
        Supervisor().start(Command("none", ["/no/such/program"]))

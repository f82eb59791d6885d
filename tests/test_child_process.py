"""The one child-process helper (rta_service_testing/child_process.py) every READY-waiting process in the
project is built on: the line that comes, the line that never comes (the process ended, or the time ran
out: a clear error with the log, at once), a stop that always ends it (a process ignoring SIGTERM, a
SIGSTOPped one), and logs that stay whole (merged in order; readable after the stop; reading them while
the child writes loses nothing). Small ``python -c`` children, no JAX: the module takes well under 10 s."""

from __future__ import annotations

import os
import signal
import sys
import textwrap
import time

import pytest

from rta_service_testing.child_process import ChildProcess, free_tcp_port, free_udp_port, python_env


def _py(code: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(code)]


class Boom(Exception):
    pass


def test_the_line_that_comes_and_the_lines_before_it(tmp_path):
    c = ChildProcess(_py("print('starting'); print('READY on tcp/x', flush=True); import time; time.sleep(30)"),
                     err_path=str(tmp_path / "c.err"))
    try:
        assert c.wait_ready("READY", 20) == "READY on tcp/x"
        assert c.lines[:2] == ["starting", "READY on tcp/x"] and c.running
    finally:
        assert c.stop() == -signal.SIGTERM
    assert not c.running and c.returncode == -signal.SIGTERM
    assert c.stop() == -signal.SIGTERM  # idempotent


def test_a_process_that_ends_without_the_line_fails_at_once_with_its_log(tmp_path):
    c = ChildProcess(_py("import sys; print('almost'); sys.stderr.write('plant model missing\\n'); sys.exit(3)"),
                     err_path=str(tmp_path / "c.err"), error=Boom, args=["serve", "--scenario", "nope"])
    t0 = time.monotonic()
    with pytest.raises(Boom) as err:
        c.wait_line("READY", 60)
    assert time.monotonic() - t0 < 10  # the end of its output, not the 60 s timeout
    msg = str(err.value)
    assert "['serve', '--scenario', 'nope'] exited with status 3 before a 'READY' line" in msg
    assert "plant model missing" in msg
    assert c.stop() == 3


def test_a_line_that_never_comes_is_a_timeout_and_wait_ready_stops_the_process(tmp_path):
    c = ChildProcess(_py("import sys, time; sys.stderr.write('compiling\\n'); sys.stderr.flush(); time.sleep(30)"),
                     err_path=str(tmp_path / "c.err"), error=Boom, line_timeout=0.5)
    t0 = time.monotonic()
    with pytest.raises(Boom, match=r"no 'READY' line within 0.5 s; its log:\ncompiling"):
        c.wait_ready("READY")
    assert time.monotonic() - t0 < 10
    assert not c.running and c.returncode == -signal.SIGTERM  # nothing left running


def test_stop_kills_a_process_that_ignores_sigterm(tmp_path):
    c = ChildProcess(_py("""
        import signal, time
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        print('READY', flush=True)
        time.sleep(60)
    """), err_path=str(tmp_path / "c.err"))
    c.wait_line("READY", 20)
    t0 = time.monotonic()
    assert c.stop(timeout=0.5) == -signal.SIGKILL
    assert time.monotonic() - t0 < 10


def test_stop_resumes_a_stopped_process_so_its_own_sigterm_handler_runs(tmp_path):
    """A SIGSTOPped process handles SIGTERM only once resumed: without the SIGCONT it would sit out the
    timeout and be SIGKILLed (-9), its clean shutdown never run."""
    c = ChildProcess(_py("""
        import signal, sys, time
        def bye(*_):
            print('clean shutdown', flush=True)
            sys.exit(0)
        signal.signal(signal.SIGTERM, bye)
        print('READY', flush=True)
        time.sleep(60)
    """), err_path=str(tmp_path / "c.err"))
    c.wait_line("READY", 20)
    os.kill(c.pid, signal.SIGSTOP)
    assert c.stop(timeout=8) == 0
    assert c.lines[-1] == "clean shutdown"


def test_a_merged_log_holds_stdout_and_stderr_in_order_and_stays_readable_after_stop(tmp_path):
    path = tmp_path / "all.log"
    c = ChildProcess(_py("""
        import sys
        for i in range(3):
            print(f'out {i}', flush=True)
            print(f'err {i}', file=sys.stderr, flush=True)
    """), err_path=str(path), merge_stderr=True)
    assert c.p.wait(20) == 0
    assert c.stop() == 0
    want = "".join(f"out {i}\nerr {i}\n" for i in range(3))
    assert path.read_text() == want and c.stderr() == want
    assert c.lines == want.splitlines()


def test_reading_a_temporary_log_while_the_child_writes_loses_nothing():
    """The anonymous log file is shared with the child (one file offset): reading it must not move that
    offset, or the child's next lines would overwrite earlier ones."""
    c = ChildProcess(_py("""
        import sys, time
        for i in range(400):
            sys.stderr.write(f'line {i:04d}\\n'); sys.stderr.flush()
            if i % 50 == 0:
                time.sleep(0.01)
        print('READY', flush=True)
    """), tail=1 << 20)
    while c.running:
        c.stderr()
    c.wait_line("READY", 20)
    c.stop()
    assert c.stderr() == "".join(f"line {i:04d}\n" for i in range(400))


def test_free_ports_and_the_environment():
    assert free_tcp_port() > 0 and free_udp_port() > 0
    env = python_env({"EXTRA": "1"})
    assert env["PYTHONUNBUFFERED"] == "1" and env["EXTRA"] == "1"
    assert env["JAX_PLATFORMS"] == os.environ.get("JAX_PLATFORMS", "cpu")

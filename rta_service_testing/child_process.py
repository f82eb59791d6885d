"""A child process the caller waits on by its output: start, wait for a line, read its log, always stop.

:class:`ChildProcess` is what every "start ``rta-service serve`` (or a bridge, or a simulated
vehicle) and wait until it says READY" in this project is built on: the test helpers
(tests/service_procs.py, tests/mavlink_bridge_procs.py), the demo's and the benchmarks' loopback
processes (rta_mavlink.loopback), the co-simulation's service (rta_service.cosim.service) and the
``rta_sidecar`` fixture (rta_service_testing.sidecar).

* stdout is read line by line by a thread into :attr:`ChildProcess.lines`; :meth:`wait_line` waits
  for the first line that starts with a prefix and fails at once, with the log, when the process
  ends without printing it (rather than waiting out the timeout).
* stderr goes to a file (``err_path``, or an anonymous temporary file), or with ``merge_stderr``
  into stdout, in which case the reader writes every line to that file too: the file is then the
  whole log, in order.
* :meth:`stop` always ends it: the signal (SIGTERM), SIGCONT (a SIGSTOPped process handles its
  signal only once resumed), SIGKILL if it has not exited within ``timeout``. Idempotent.

Standard library only, and nothing under ``rta_service``: importing it never imports JAX (the
bridges' processes, the pytest plugin and the benchmark drivers stay light).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import weakref


def free_tcp_port() -> int:
    """A loopback TCP port free at this moment."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    """A loopback UDP port free at this moment."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def python_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """This process's environment for a Python child: unbuffered output (its READY line arrives when it
    is printed), JAX on the CPU unless ``JAX_PLATFORMS`` says otherwise, then ``extra``."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.setdefault("JAX_PLATFORMS", "cpu")
    env.update(extra or {})
    return env


def python_module(module: str, *args: str) -> list[str]:
    """The command line of ``python -m MODULE ARGS`` with this interpreter."""
    return [sys.executable, "-m", module, *args]


class ChildProcess:
    """``argv`` as a subprocess (see the module docstring).

    Args:
        argv: the command line.
        err_path: the file stderr goes to (None: an anonymous temporary file).
        env: the child's whole environment (None: this process's).
        merge_stderr: stderr into stdout, and every line also written to the err file (one log).
        error: the exception :meth:`wait_line` raises (tests want AssertionError, tools their own).
        args: what the caller calls the arguments (kept as ``args``; default ``argv``); messages name them.
        line_timeout: :meth:`wait_line`'s default timeout, s.
        tail: how much of the log :meth:`stderr` returns by default, characters.
    """

    def __init__(self, argv: list[str], *, err_path: str | None = None, env: dict[str, str] | None = None,
                 merge_stderr: bool = False, error: type[Exception] = RuntimeError, args: list[str] | None = None,
                 line_timeout: float = 120.0, tail: int = 4000):
        self.argv = list(argv)
        self.args = list(argv) if args is None else args
        self.err_path = err_path
        self.error = error
        self.line_timeout, self.tail = line_timeout, tail
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._err = open(err_path, "w+") if err_path else tempfile.TemporaryFile(mode="w+")  # w+: pread needs read access
        if err_path is None:  # readable after stop(), closed (and gone) with this object
            weakref.finalize(self, self._err.close)
        self._tee = merge_stderr
        self.p = subprocess.Popen(self.argv, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT if merge_stderr else self._err,
                                  stdin=subprocess.DEVNULL, text=True, errors="replace", env=env)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.p.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                if self._tee and not self._err.closed:
                    self._err.write(line)
                    self._err.flush()
                self._cv.notify_all()
        with self._cv:  # end of output: a waiter learns at once that no line will come
            self._cv.notify_all()

    @property
    def pid(self) -> int:
        return self.p.pid

    @property
    def running(self) -> bool:
        return self.p.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.p.poll()

    def wait_line(self, prefix: str, timeout: float | None = None) -> str:
        """The first stdout line that starts with ``prefix``; raises ``error`` (with the log's tail) when the
        process has ended without printing it, or after ``timeout`` seconds (default ``line_timeout``)."""
        timeout = self.line_timeout if timeout is None else timeout
        end = time.monotonic() + timeout
        with self._cv:
            while True:
                for line in self.lines:
                    if line.startswith(prefix):
                        return line
                if self.p.poll() is not None and not self._reader.is_alive():
                    raise self.error(f"{self.args} exited with status {self.p.returncode} before a {prefix!r} "
                                     f"line; its log:\n{self.stderr()}")
                left = end - time.monotonic()
                if left <= 0:
                    raise self.error(f"{self.args}: no {prefix!r} line within {timeout} s; its log:\n{self.stderr()}")
                self._cv.wait(min(left, 0.2))

    def wait_ready(self, prefix: str, timeout: float | None = None) -> str:
        """:meth:`wait_line`, and the process stopped when the line does not come (nothing is left running)."""
        try:
            return self.wait_line(prefix, timeout)
        except BaseException:
            self.stop()
            raise

    def stderr(self, tail: int | None = None) -> str:
        """The last ``tail`` characters (default: the ``tail`` given) of the err file (the whole log with
        ``merge_stderr``)."""
        tail = self.tail if tail is None else tail
        try:
            if not self._err.closed:
                self._err.flush()
                fd = self._err.fileno()  # pread: the child shares this file's offset, which must not move
                return os.pread(fd, os.fstat(fd).st_size, 0).decode(errors="replace")[-tail:]
            with open(self.err_path, errors="replace") as fh:
                return fh.read()[-tail:]
        except (OSError, ValueError, TypeError) as exc:
            return f"(log unreadable: {exc})"

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int | None:
        """End the process: ``sig``, then SIGKILL if it has not exited within ``timeout``; its exit status."""
        if self.p.poll() is None:
            try:
                self.p.send_signal(sig)
                if sig != signal.SIGKILL:
                    self.p.send_signal(signal.SIGCONT)
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
            except ProcessLookupError:  # it ended between poll and signal
                self.p.wait(10)
        self._reader.join(5)
        if not self._reader.is_alive():  # (a grandchild may still hold the pipe open: then the reader keeps it)
            self.p.stdout.close()
        if self.err_path is not None and not self._err.closed:  # the file is complete; a temporary one stays readable
            with self._cv:
                self._err.close()
        return self.p.returncode

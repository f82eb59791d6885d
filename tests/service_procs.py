"""Real ``rta-service`` processes for the end-to-end tests: free loopback ports, a subprocess whose
stdout lines are collected, and a stop that always ends it (SIGTERM, then SIGKILL if it hangs)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

DEMO = "rta_service.service.demo:make_scenario"
READY_TIMEOUT = 90.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


class Proc:
    """A CLI subprocess whose stdout is collected by a thread."""

    def __init__(self, args: list[str], log_dir, env: dict[str, str] | None = None):
        self.args = args
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self.err_path = os.path.join(str(log_dir), f"proc-{os.getpid()}-{id(self)}.err")
        self._err = open(self.err_path, "w")
        env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu", **(env or {}))
        self.p = subprocess.Popen([sys.executable, "-m", "rta_service.cli", *args], stdout=subprocess.PIPE,
                                  stderr=self._err, text=True, env=env)
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.p.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()

    def wait_line(self, prefix: str, timeout: float = READY_TIMEOUT) -> str:
        end = time.monotonic() + timeout
        with self._cv:
            while True:
                for line in self.lines:
                    if line.startswith(prefix):
                        return line
                if self.p.poll() is not None and not self._t.is_alive():
                    raise AssertionError(f"{self.args} exited rc={self.p.returncode}: {self.stderr()}")
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"{self.args}: no {prefix!r} line in {timeout} s; stderr: {self.stderr()}")
                self._cv.wait(min(left, 0.2))

    def stderr(self) -> str:
        if not self._err.closed:  # still running (after stop() the file is closed and complete)
            self._err.flush()
        with open(self.err_path) as fh:
            return fh.read()[-3000:]

    def stop(self, sig=signal.SIGTERM, timeout: float = 20.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            if sig != signal.SIGKILL:
                self.p.send_signal(signal.SIGCONT)  # a SIGSTOPped process handles its signal only once resumed
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
        self._t.join(5)
        self._err.close()
        return self.p.returncode


def serve(tmp, port, *extra, scenario=DEMO) -> Proc:
    return Proc(["serve", "--scenario", scenario, "--listen", ep(port), *extra], tmp)


def with_path(*dirs) -> dict[str, str]:
    """An environment for :class:`Proc` whose ``PYTHONPATH`` starts with ``dirs`` (a test's own modules)."""
    old = os.environ.get("PYTHONPATH")
    return {"PYTHONPATH": os.pathsep.join([str(d) for d in dirs] + ([old] if old else []))}

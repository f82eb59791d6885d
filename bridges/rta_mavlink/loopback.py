"""Processes on loopback for the demo and the benchmark: free ports, ``rta-service serve`` and ``sim-vehicle``.

Each :class:`Child` is a ``python -m rta_service.cli ...`` subprocess whose
stdout is read by a thread (to wait for its ready line) and whose stderr goes
to a file; :meth:`Child.stop` always ends it (SIGTERM, then SIGKILL).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Child:
    """``rta-service ARGS`` as a subprocess."""

    def __init__(self, args: list[str], err_path: str):
        self.args = args
        self.err_path = err_path
        self._err = open(err_path, "w")
        env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
        self.p = subprocess.Popen([sys.executable, "-m", "rta_service.cli", *args], stdout=subprocess.PIPE,
                                  stderr=self._err, text=True, env=env)
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.p.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()

    def wait_line(self, prefix: str, timeout: float) -> str:
        end = time.monotonic() + timeout
        with self._cv:
            while True:
                for line in self.lines:
                    if line.startswith(prefix):
                        return line
                if self.p.poll() is not None:
                    raise RuntimeError(f"rta-service {' '.join(self.args)} exited ({self.p.returncode}): "
                                       f"{self.stderr_tail()}")
                left = end - time.monotonic()
                if left <= 0:
                    raise RuntimeError(f"rta-service {' '.join(self.args)}: no {prefix!r} line within {timeout} s")
                self._cv.wait(min(left, 0.2))

    def stderr_tail(self) -> str:
        self._err.flush()
        with open(self.err_path) as fh:
            return fh.read()[-2000:]

    def stop(self, timeout: float = 15.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
        self._t.join(5)
        self._err.close()
        return self.p.returncode


def start_service(config_path: str, out_dir: str, timeout: float = 300.0) -> tuple[Child, str]:
    """``rta-service serve --config`` on a free loopback port: (the child, its Zenoh endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    child = Child(["serve", "--config", config_path, "--listen", endpoint], os.path.join(out_dir, "service.err"))
    try:
        child.wait_line("READY", timeout)
    except Exception:
        child.stop()
        raise
    return child, endpoint


def start_vehicle(port: int, log_path: str, out_dir: str, *extra: str, name: str = "vehicle",
                  timeout: float = 60.0) -> Child:
    """``rta-service sim-vehicle`` sending to ``udpout:127.0.0.1:port``, logging its true path."""
    child = Child(["sim-vehicle", "--endpoint", f"udpout:127.0.0.1:{port}", "--log", log_path, *extra],
                  os.path.join(out_dir, f"{name}.err"))
    try:
        child.wait_line("sim-vehicle ready", timeout)
    except Exception:
        child.stop()
        raise
    return child

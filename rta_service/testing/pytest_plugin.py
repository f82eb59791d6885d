"""The ``rta_sidecar`` pytest fixture: integration tests against a real ``rta-service serve``.

Installed with the package (entry point ``pytest11``, name ``rta_service``), so a project that
depends on ``rta-service`` gets the fixture in its own tests without any import::

    def test_my_loop_stays_safe(rta_sidecar):
        client = rta_sidecar(filter="mypkg.safety:make")       # or scenario="integrator"
        r = client.filter("agent", [9.0, 1.1], [1.0], dt=0.05)
        assert r.u[0] < 0

``rta_sidecar(...)`` starts ``rta-service serve`` as a subprocess on a free loopback port
(peer mode, ``tcp/127.0.0.1:<port>``), waits for its liveliness token ``rta/<svc>/alive``
(i.e. until it decides), and returns a connected
:class:`~rta_service.service.client.RTAClient`. At the end of the test every client is
closed and every service stopped (SIGTERM, then SIGKILL after ``stop_timeout``), whatever the
test did. When the test fails, each service's log (its stdout and stderr) is attached to the
report as a section ``rta-service <svc> log``. A service that exits or does not become ready
raises :class:`SidecarError` at once, its log in the message, and is stopped.

The service's ``PYTHONPATH`` starts with the pytest root directory and the current directory,
so ``filter="mypkg.safety:make"`` finds the project's own modules.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any

import pytest

READY_TIMEOUT = 120.0  # s: a cold start imports JAX and compiles every filter (slow on a loaded machine)
LOG_TAIL = 6000  # characters of a service's log in an error message


class SidecarError(RuntimeError):
    """The service did not start (exited, or no liveliness token in time); ``log`` holds its output."""

    def __init__(self, message: str, log: str, returncode: int | None, pid: int):
        super().__init__(f"{message}\n--- rta-service log ---\n{log[-LOG_TAIL:]}")
        self.log, self.returncode, self.pid = log, returncode, pid


def free_port() -> int:
    """A loopback TCP port free at this moment."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Sidecar:
    """One started service: its process, log file, endpoint and the clients connected to it."""

    proc: subprocess.Popen
    log_path: str
    endpoint: str
    service: str
    clients: list = field(default_factory=list)

    def log(self) -> str:
        try:
            with open(self.log_path, errors="replace") as fh:
                return fh.read()
        except OSError as exc:
            return f"(log unreadable: {exc})"

    def stop(self, timeout: float = 20.0) -> int:
        """Close the clients, then end the service (SIGTERM, SIGKILL if it hangs); its exit status."""
        for c in self.clients:
            try:
                c.close()
            except Exception:  # noqa: BLE001 - closing is best effort, the process stop is not
                pass
        self.clients.clear()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.send_signal(signal.SIGCONT)  # a stopped process handles its signal only once resumed
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode


def _env(rootdir: str, extra: dict[str, str] | None) -> dict[str, str]:
    path = [rootdir, os.getcwd()] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=os.pathsep.join(path))
    env.setdefault("JAX_PLATFORMS", "cpu")
    env.update(extra or {})
    return env


def start_sidecar(*, scenario: str | None = None, filter: str | None = None, service: str = "rta",
                  args: tuple[str, ...] | list[str] = (), config: str | None = None, env: dict[str, str] | None = None,
                  ready_timeout: float = READY_TIMEOUT, client_timeout: float = 5.0, log_dir: str | None = None,
                  rootdir: str | None = None) -> tuple[Sidecar, Any]:
    """Start ``rta-service serve`` and connect a client: ``(sidecar, client)``; raises SidecarError.

    Exactly one of ``scenario`` (a zoo name or ``pkg.mod:make`` returning a scenario), ``filter``
    (``pkg.mod:make`` returning filters) or ``config`` (a TOML file naming either) is needed;
    ``args`` are more ``serve`` flags (e.g. ``["--deadline", "0.2"]``)."""
    if sum(x is not None for x in (scenario, filter)) > 1 or (scenario is None and filter is None and config is None):
        raise ValueError("give one of scenario=, filter= (or a config= naming one)")
    from rta_service.service.client import RTAClient, RTAUnavailable

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    argv = [sys.executable, "-m", "rta_service.cli", "serve", "--listen", endpoint, "--service-name", service]
    argv += ["--scenario", scenario] if scenario else ["--filter", filter] if filter else []
    argv += ["--config", config] if config else []
    argv += list(args)
    fd, log_path = tempfile.mkstemp(prefix=f"rta-sidecar-{service}-", suffix=".log", dir=log_dir)
    with os.fdopen(fd, "w") as log:
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=_env(rootdir or os.getcwd(), env))
    car = Sidecar(proc, log_path, endpoint, service)
    try:
        client = RTAClient(connect=[endpoint], service=service, timeout=client_timeout)
        car.clients.append(client)
        end = time.monotonic() + ready_timeout
        while True:
            try:
                client.wait_ready(0.2)
                break
            except RTAUnavailable:
                pass
            if proc.poll() is not None:
                raise SidecarError(f"rta-service serve exited with status {proc.returncode} before it was ready "
                                   f"({' '.join(argv[3:])})", car.log(), proc.returncode, proc.pid)
            if time.monotonic() > end:
                raise SidecarError(f"rta-service serve: no liveliness token rta/{service}/alive within "
                                   f"{ready_timeout} s ({' '.join(argv[3:])})", car.log(), None, proc.pid)
    except BaseException:
        car.stop()
        raise
    return car, client


_STARTED = pytest.StashKey[list]()


@pytest.fixture
def rta_sidecar(request, tmp_path_factory):
    """A factory: ``rta_sidecar(scenario=... | filter=... | config=..., service="rta", args=(), env=None)``
    starts a real service and returns a connected RTAClient (``.sidecar`` on the factory: the last one)."""
    started: list[Sidecar] = []
    request.node.stash[_STARTED] = started
    log_dir = str(tmp_path_factory.mktemp("rta-sidecar"))

    def start(**kwargs):
        kwargs.setdefault("log_dir", log_dir)
        kwargs.setdefault("rootdir", str(request.config.rootpath))
        car, client = start_sidecar(**kwargs)
        started.append(car)
        start.sidecar = car
        return client

    start.sidecar = None
    try:
        yield start
    finally:
        for car in started:
            car.stop()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """On a failed test, each of its services' logs as a report section."""
    outcome = yield
    report = outcome.get_result()
    if report.failed:
        for car in item.stash.get(_STARTED, []):
            report.sections.append((f"rta-service {car.service} log ({report.when})", car.log()[-LOG_TAIL * 4:]))

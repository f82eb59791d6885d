"""``rta-service serve`` as a sidecar of a test: a free loopback port, a connected client, its log, always stopped.

:func:`start_sidecar` starts ``rta-service serve`` as a subprocess on a free loopback port (peer
mode, ``tcp/127.0.0.1:<port>``), waits for its liveliness token ``rta/<svc>/alive`` (i.e. until it
decides), and returns the :class:`Sidecar` and a connected
:class:`~rta_service.service.client.RTAClient`. A service that exits or does not become ready
raises :class:`SidecarError` at once, its log (stdout and stderr, in order) in the message, and is
stopped. :meth:`Sidecar.stop` closes the clients and ends the service (SIGTERM, SIGKILL after
``timeout``). The ``rta_sidecar`` fixture (:mod:`.pytest_plugin`) is built on these.

The service's ``PYTHONPATH`` starts with the pytest root directory and the current directory, so
``filter="mypkg.safety:make"`` finds the project's own modules.

Importing this module costs nothing: the client (and with it JAX) is imported when a sidecar starts.
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any

from rta_service_testing.child_process import ChildProcess, free_tcp_port, python_module

READY_TIMEOUT = 120.0  # s: a cold start imports JAX and compiles every filter (slow on a loaded machine)
LOG_TAIL = 6000  # characters of a service's log in an error message
free_port = free_tcp_port  # the name this module has always exported


class SidecarError(RuntimeError):
    """The service did not start (exited, or no liveliness token in time); ``log`` holds its output."""

    def __init__(self, message: str, log: str, returncode: int | None, pid: int):
        super().__init__(f"{message}\n--- rta-service log ---\n{log[-LOG_TAIL:]}")
        self.log, self.returncode, self.pid = log, returncode, pid


@dataclass
class Sidecar:
    """One started service: its process, log file, endpoint and the clients connected to it."""

    child: ChildProcess
    endpoint: str
    service: str
    clients: list = field(default_factory=list)

    @property
    def proc(self):
        """The service's ``subprocess.Popen``."""
        return self.child.p

    @property
    def log_path(self) -> str:
        return self.child.err_path

    def log(self) -> str:
        """The service's whole log so far (stdout and stderr, in order)."""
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
        return self.child.stop(timeout=timeout)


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

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    argv = python_module("rta_service.cli", "serve", "--listen", endpoint, "--service-name", service)
    argv += ["--scenario", scenario] if scenario else ["--filter", filter] if filter else []
    argv += ["--config", config] if config else []
    argv += list(args)
    fd, log_path = tempfile.mkstemp(prefix=f"rta-sidecar-{service}-", suffix=".log", dir=log_dir)
    os.close(fd)
    car = Sidecar(ChildProcess(argv, err_path=log_path, env=_env(rootdir or os.getcwd(), env), merge_stderr=True),
                  endpoint, service)
    proc = car.proc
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
                car.child.stop()  # the reader has written the last lines: the log is complete
                raise SidecarError(f"rta-service serve exited with status {proc.returncode} before it was ready "
                                   f"({' '.join(argv[3:])})", car.log(), proc.returncode, proc.pid)
            if time.monotonic() > end:
                raise SidecarError(f"rta-service serve: no liveliness token rta/{service}/alive within "
                                   f"{ready_timeout} s ({' '.join(argv[3:])})", car.log(), None, proc.pid)
    except BaseException:
        car.stop()
        raise
    return car, client

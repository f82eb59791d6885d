"""The RTA service as a child process of a co-simulation: start, wait until serving, always stop.

:class:`ServiceProcess` runs ``python -m rta_service.cli serve ...`` on a
loopback endpoint, waits for its ``READY`` line, and stops it (SIGTERM, then
SIGKILL) on :meth:`stop`, on leaving a ``with`` block (also after Ctrl-C or
an exception), and at interpreter exit. :func:`connect_or_start` uses a
service already reachable at given endpoints, or starts one on a free port.
"""

from __future__ import annotations

import atexit
import os
import socket
import subprocess
import time
import weakref

from rta_service_testing.child_process import ChildProcess, free_tcp_port, python_env, python_module

READY_TIMEOUT = 120.0

_LIVE: "weakref.WeakSet[ServiceProcess]" = weakref.WeakSet()


free_port = free_tcp_port  # a TCP port on 127.0.0.1 that was free a moment ago


def endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{int(port)}"


def port_in_use(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, int(port))) == 0


def jax_cache_dir() -> str | None:
    """The persistent JAX compilation cache used for started services (``RTA_SERVICE_JAX_CACHE``; ``off`` disables)."""
    env = os.environ.get("RTA_SERVICE_JAX_CACHE")
    if env is not None:
        return None if env.strip().lower() in ("", "0", "off", "none") else env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "rta-service", "jax")


class ServiceError(RuntimeError):
    """The service subprocess could not be started (or died)."""


class ServiceProcess:
    """``rta-service serve`` in a subprocess (see the module docstring).

    Args:
        scenario: the scenario name (or ``module:function``) passed to ``serve``.
        listen: the listen endpoint (default: a free loopback port).
        name: the service name (``--service-name``).
        filter_kind: ``--filter-kind`` (default: the service's default).
        extra: further ``serve`` arguments.
        ready_timeout: seconds to wait for ``READY``.
    """

    def __init__(self, scenario: str, *, listen: str | None = None, name: str = "rta", filter_kind: str | None = None,
                 extra: list[str] | None = None, ready_timeout: float = READY_TIMEOUT, log_level: str = "warning"):
        self.scenario = scenario
        self.listen = listen or endpoint(free_port())
        self.name = name
        self.args = ["serve", "--scenario", scenario, "--listen", self.listen, "--service-name", name, "--log-level", log_level]
        if filter_kind:
            self.args += ["--filter-kind", filter_kind]
        self.args += list(extra or [])
        self.ready_timeout = float(ready_timeout)
        self.child: ChildProcess | None = None
        self.ready_line: str | None = None
        self.startup_s: float | None = None
        self._t0 = time.perf_counter()

    # ------------------------------------------------------------ lifecycle
    def start(self) -> "ServiceProcess":
        """Launch and wait for ``READY`` (stops the process if it never gets there)."""
        if self.child is None:
            self.launch()
        return self.wait_ready()

    def launch(self) -> "ServiceProcess":
        """Start the process without waiting (do other work, then :meth:`wait_ready`)."""
        extra = {}
        cache = jax_cache_dir()
        if cache is not None:  # the agents' filters compile the same programs: later ones (and later runs) hit the cache
            extra = {"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.2"}
            extra = {k: v for k, v in extra.items() if k not in os.environ}  # the caller's own settings win
        self._t0 = time.perf_counter()
        self.child = ChildProcess(python_module("rta_service.cli", *self.args), args=self.args, env=python_env(extra),
                                  error=ServiceError, line_timeout=self.ready_timeout)
        _LIVE.add(self)
        return self

    def wait_ready(self) -> "ServiceProcess":
        if self.ready_line is not None:
            return self
        if self.child is None:
            raise ServiceError("the service was not launched")
        self.ready_line = self.child.wait_ready("READY", self.ready_timeout)  # stopped if it never gets there
        self.startup_s = time.perf_counter() - self._t0
        return self

    def wait_line(self, prefix: str, timeout: float) -> str:
        """The first stdout line starting with ``prefix``; ServiceError (with the log) when it does not come."""
        if self.child is None:
            raise ServiceError("the service was not launched")
        return self.child.wait_line(prefix, timeout)

    @property
    def proc(self) -> subprocess.Popen | None:
        return None if self.child is None else self.child.p

    @property
    def running(self) -> bool:
        return self.child is not None and self.child.running

    @property
    def returncode(self) -> int | None:
        return None if self.child is None else self.child.returncode

    def stderr(self, tail: int = 4000) -> str:
        return "" if self.child is None else self.child.stderr(tail)

    def stop(self, timeout: float = 15.0) -> int | None:
        """SIGTERM, wait, SIGKILL if it hangs. Idempotent; returns the exit status."""
        if self.child is None:
            return None
        rc = self.child.stop(timeout=timeout)
        _LIVE.discard(self)
        return rc

    def __enter__(self) -> "ServiceProcess":
        return self.start() if self.child is None else self

    def __exit__(self, *exc) -> bool:
        self.stop()
        return False


@atexit.register
def _stop_all() -> None:  # a last line of defence: never leave a service behind
    for sp in list(_LIVE):
        try:
            sp.stop(timeout=5)
        except Exception:  # noqa: BLE001
            pass


def connect_or_start(scenario: str, connect: list[str] | None, *, name: str = "rta", filter_kind: str | None = None,
                     listen: str | None = None, probe_timeout: float = 3.0, client_timeout: float = 5.0,
                     meanwhile=None):
    """``(client, service_process_or_None)``.

    With ``connect`` endpoints, a service already answering there is used (its
    scenario must match); otherwise a service is started on ``listen`` (default:
    a free loopback port) and the client connects to it. ``meanwhile()`` runs
    while a started service is still starting up.
    """
    from rta_service.service.client import RTAClient, RTAUnavailable

    if connect:
        client = RTAClient(connect=list(connect), service=name, timeout=client_timeout)
        try:
            client.wait_ready(probe_timeout)
            st = client.status(timeout=client_timeout)
        except Exception:  # noqa: BLE001 - nothing usable there: start our own
            client.close()
        else:
            if st.get("scenario") != scenario:
                client.close()
                raise ServiceError(f"the service at {connect} serves scenario {st.get('scenario')!r}, not {scenario!r}")
            return client, None
    sp = ServiceProcess(scenario, listen=listen, name=name, filter_kind=filter_kind)
    sp.launch()
    try:
        if meanwhile is not None:  # overlaps the service's start-up (its imports and compiles)
            meanwhile()
        sp.wait_ready()
        client = RTAClient(connect=[sp.listen], service=name, timeout=client_timeout)
        try:
            client.wait_ready(30.0)
        except RTAUnavailable:
            client.close()
            raise
    except BaseException:
        sp.stop()
        raise
    return client, sp

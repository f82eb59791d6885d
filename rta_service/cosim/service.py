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
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import weakref

READY_TIMEOUT = 120.0

_LIVE: "weakref.WeakSet[ServiceProcess]" = weakref.WeakSet()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
        self.proc: subprocess.Popen | None = None
        self.ready_line: str | None = None
        self.startup_s: float | None = None
        self._lines: list[str] = []
        self._cv = threading.Condition()
        self._err = tempfile.TemporaryFile(mode="w+")
        self._reader: threading.Thread | None = None
        self._t0 = time.perf_counter()

    # ------------------------------------------------------------ lifecycle
    def start(self) -> "ServiceProcess":
        """Launch and wait for ``READY`` (stops the process if it never gets there)."""
        if self.proc is None:
            self.launch()
        return self.wait_ready()

    def launch(self) -> "ServiceProcess":
        """Start the process without waiting (do other work, then :meth:`wait_ready`)."""
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.setdefault("JAX_PLATFORMS", "cpu")
        cache = jax_cache_dir()
        if cache is not None:  # the agents' filters compile the same programs: later ones (and later runs) hit the cache
            env.setdefault("JAX_COMPILATION_CACHE_DIR", cache)
            env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
        self._t0 = time.perf_counter()
        self.proc = subprocess.Popen([sys.executable, "-m", "rta_service.cli", *self.args], stdout=subprocess.PIPE,
                                     stderr=self._err, stdin=subprocess.DEVNULL, text=True, env=env)
        _LIVE.add(self)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        return self

    def wait_ready(self) -> "ServiceProcess":
        if self.ready_line is not None:
            return self
        try:
            self.ready_line = self.wait_line("READY", self.ready_timeout)
        except BaseException:
            self.stop()
            raise
        self.startup_s = time.perf_counter() - self._t0
        return self

    def _read(self):
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cv:
                self._lines.append(line.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self._cv.notify_all()

    def wait_line(self, prefix: str, timeout: float) -> str:
        end = time.monotonic() + timeout
        with self._cv:
            while True:
                for line in self._lines:
                    if line.startswith(prefix):
                        return line
                if self.proc is not None and self.proc.poll() is not None and not (self._reader and self._reader.is_alive()):
                    raise ServiceError(f"the service exited with status {self.proc.returncode} before {prefix!r}:\n{self.stderr()}")
                left = end - time.monotonic()
                if left <= 0:
                    raise ServiceError(f"the service printed no {prefix!r} line within {timeout:.0f} s:\n{self.stderr()}")
                self._cv.wait(min(left, 0.2))

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.returncode

    def stderr(self, tail: int = 4000) -> str:
        try:
            self._err.flush()
            self._err.seek(0)
            return self._err.read()[-tail:]
        except (ValueError, OSError):
            return ""

    def stop(self, timeout: float = 15.0) -> int | None:
        """SIGTERM, wait, SIGKILL if it hangs. Idempotent; returns the exit status."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            try:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
            except (ProcessLookupError, OSError):
                pass
        if self._reader is not None:
            self._reader.join(2)
        _LIVE.discard(self)
        return p.returncode

    def __enter__(self) -> "ServiceProcess":
        return self.start() if self.proc is None else self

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

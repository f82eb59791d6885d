"""Real ``rta-service`` processes for the end-to-end tests: free loopback ports and the CLI as a
:class:`~rta_service_testing.child_process.ChildProcess` (stdout lines collected, ``wait_line``, a stop
that always ends it: SIGTERM, then SIGKILL if it hangs)."""

from __future__ import annotations

import itertools
import os

from rta_service_testing.child_process import ChildProcess, free_tcp_port, python_env, python_module

DEMO = "rta_service.service.demo:make_scenario"
READY_TIMEOUT = 90.0
free_port = free_tcp_port
_SERIAL = itertools.count()  # one err file per process


def ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def Proc(args: list[str], log_dir, env: dict[str, str] | None = None) -> ChildProcess:
    """``rta-service ARGS`` (the CLI) as a subprocess: JAX on the CPU, stderr in a file in ``log_dir``, a
    line that does not come an AssertionError (a test failure, with the process's log)."""
    err_path = os.path.join(str(log_dir), f"proc-{os.getpid()}-{next(_SERIAL)}.err")
    return ChildProcess(python_module("rta_service.cli", *args), args=args, err_path=err_path, error=AssertionError,
                        env=python_env({"JAX_PLATFORMS": "cpu", **(env or {})}), line_timeout=READY_TIMEOUT, tail=3000)


def serve(tmp, port, *extra, scenario=DEMO) -> ChildProcess:
    return Proc(["serve", "--scenario", scenario, "--listen", ep(port), *extra], tmp)


def with_path(*dirs) -> dict[str, str]:
    """An environment for :func:`Proc` whose ``PYTHONPATH`` starts with ``dirs`` (a test's own modules)."""
    old = os.environ.get("PYTHONPATH")
    return {"PYTHONPATH": os.pathsep.join([str(d) for d in dirs] + ([old] if old else []))}

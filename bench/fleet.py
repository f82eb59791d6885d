"""The processes of one loopback benchmark (bench/failure_detection.py, bench/replica_failover.py).

:class:`Fleet` starts ``rta-service ARGS`` children (each a
:class:`~rta_service_testing.child_process.ChildProcess`: stdout drained by a thread, so a chatty
service never blocks on a full pipe; stderr kept for the error message) and SIGKILLs every one of
them on leaving its ``with`` block, stopped ones included.
"""

from __future__ import annotations

import os
import signal

from rta_service_testing.child_process import ChildProcess, free_tcp_port, python_module

DEMO = "rta_service.service.demo:make_scenario"
READY_TIMEOUT = 300.0  # s: a cold service imports JAX and compiles (slow on a loaded machine)
free_port = free_tcp_port


def ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


class Fleet:
    """The subprocesses of one measurement; all SIGKILLed on exit."""

    def __init__(self):
        self.children: list[ChildProcess] = []

    def start(self, *args: str, ready: bool = True) -> ChildProcess:
        """``rta-service ARGS``; with ``ready``, once it has printed READY (RuntimeError with its log if it never does)."""
        child = ChildProcess(python_module("rta_service.cli", *args), args=list(args),
                             env=dict(os.environ, PYTHONUNBUFFERED="1"), line_timeout=READY_TIMEOUT)
        self.children.append(child)
        if ready:
            child.wait_line("READY")
        return child

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for child in self.children:
            child.stop(signal.SIGKILL)

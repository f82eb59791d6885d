"""Processes on loopback for the demo and the benchmark: free ports, ``rta-service serve`` and ``sim-vehicle``.

Each child is a ``python -m rta_service.cli ...`` subprocess, a
:class:`~rta_service_testing.child_process.ChildProcess`: its stdout is read by
a thread (to wait for its ready line), its stderr goes to a file, and
``stop()`` always ends it (SIGTERM, then SIGKILL). Importing this module does
not import JAX.
"""

from __future__ import annotations

import os

from rta_service_testing.child_process import ChildProcess, free_tcp_port, free_udp_port, python_env, python_module

__all__ = ["Child", "free_tcp_port", "free_udp_port", "start_service", "start_vehicle"]


def Child(args: list[str], err_path: str) -> ChildProcess:
    """``rta-service ARGS`` as a subprocess, stderr to ``err_path``; a line that does not come is a RuntimeError."""
    return ChildProcess(python_module("rta_service.cli", *args), args=args, err_path=err_path, env=python_env(),
                        tail=2000)


def start_service(config_path: str, out_dir: str, timeout: float = 300.0) -> tuple[ChildProcess, str]:
    """``rta-service serve --config`` on a free loopback port: (the child, its Zenoh endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    child = Child(["serve", "--config", config_path, "--listen", endpoint], os.path.join(out_dir, "service.err"))
    child.wait_ready("READY", timeout)
    return child, endpoint


def start_vehicle(port: int, log_path: str, out_dir: str, *extra: str, name: str = "vehicle",
                  timeout: float = 60.0) -> ChildProcess:
    """``rta-service sim-vehicle`` sending to ``udpout:127.0.0.1:port``, logging its true path."""
    child = Child(["sim-vehicle", "--endpoint", f"udpout:127.0.0.1:{port}", "--log", log_path, *extra],
                  os.path.join(out_dir, f"{name}.err"))
    child.wait_ready("sim-vehicle ready", timeout)
    return child

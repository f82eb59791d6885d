"""What the MAVLink bridge tests start: free UDP ports, processes with collected stdout, a recording MAVLink peer.

:class:`Peer` is a real pymavlink endpoint in a thread that records every
message it receives (raw bytes, in order) and, as a vehicle, flies a point mass
that tracks velocity setpoints (``a = k_v (v_sp − v)`` within ``a_max`` per axis)
and streams HEARTBEAT, LOCAL_POSITION_NED and ATTITUDE at 50 Hz: the minimal
autopilot the pass-through, refusal and signing tests need, where the exact bytes
that arrive matter more than flight dynamics (those tests use the simulated vehicle,
``rta-service sim-vehicle``).
"""

from __future__ import annotations

import itertools
import json
import os
import threading
import time

import numpy as np

from rta_mavlink.mavlink_io import mavlink, mavutil
from rta_service_testing.child_process import ChildProcess, free_udp_port, python_env, python_module  # noqa: F401

READY_TIMEOUT = 120.0
_SERIAL = itertools.count()  # one err file per process


class Process:
    """``python -m MODULE ARGS`` as a :class:`ChildProcess` (JAX on the CPU, stderr in a file in
    ``log_dir``, a line that does not come an AssertionError), plus the bridge's ``done`` counters."""

    def __init__(self, module: str, args: list[str], log_dir, env: dict | None = None):
        err_path = os.path.join(str(log_dir), f"{module.rsplit('.', 1)[-1]}-{os.getpid()}-{next(_SERIAL)}.err")
        self.child = ChildProcess(python_module(module, *args), args=[module, *args], err_path=err_path,
                                  env=python_env({"JAX_PLATFORMS": "cpu", **(env or {})}), error=AssertionError,
                                  line_timeout=READY_TIMEOUT)
        self.p, self.args, self.lines, self.err_path = self.child.p, self.child.args, self.child.lines, err_path
        self.wait_line, self.stderr, self.stop = self.child.wait_line, self.child.stderr, self.child.stop

    def done(self) -> dict:
        """The bridge's ``done`` counters (after :meth:`stop`)."""
        return json.loads(self.wait_line("rta-mavlink-bridge done ", 5).split(" ", 2)[2])


def bridge(log_dir, offboard: str, autopilot: str, service_ep: str, *extra: str, cli: bool = False) -> Process:
    """A bridge process: ``python -m rta_mavlink.bridge_cli`` (the console script) or, with ``cli``,
    ``rta-service bridge mavlink``."""
    args = ["--offboard", offboard, "--autopilot", autopilot, "--connect", service_ep, *extra]
    if cli:
        return Process("rta_service.cli", ["bridge", "mavlink", *args], log_dir)
    return Process("rta_mavlink.bridge_cli", args, log_dir)


class Peer:
    """A pymavlink endpoint that records what it receives; as a ``vehicle`` it flies a point mass."""

    def __init__(self, url: str, sysid: int, compid: int, vehicle: bool = False, x0=(0, 0, -5, 0, 0, 0),
                 k_v: float = 2.0, a_max: float = 3.0, key: bytes | None = None):
        self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.vehicle = vehicle
        self.telemetry = threading.Event()  # cleared: the vehicle goes silent (stale state at the bridge)
        self.telemetry.set()
        self.x = np.array(x0, np.float64)
        self.v_sp = np.zeros(3)
        self.k_v, self.a_max = k_v, a_max
        self.lock = threading.Lock()
        self.received: list[tuple[float, object]] = []
        self.bad = 0
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def send(self, msg) -> None:
        with self._send_lock:
            self.conn.mav.send(msg)

    def _run(self):
        dt, n, t0 = 0.02, 0, time.monotonic()
        while not self._stop.is_set():
            while True:
                m = self.conn.recv_msg()
                if m is None:
                    break
                if m.get_type() == "BAD_DATA":
                    self.bad += 1
                    continue
                with self.lock:
                    self.received.append((time.monotonic(), m))
                    if self.vehicle and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.type_mask & 0b111000 == 0:
                        self.v_sp = np.array([m.vx, m.vy, m.vz])
            if self.vehicle and self.telemetry.is_set():
                with self.lock:
                    a = np.clip(self.k_v * (self.v_sp - self.x[3:]), -self.a_max, self.a_max)
                    if np.all(np.isfinite(a)):
                        self.x[:3] += self.x[3:] * dt + 0.5 * a * dt * dt
                        self.x[3:] += a * dt
                    x = self.x.copy()
                ms = int((time.monotonic() - t0) * 1e3)
                if n % 25 == 0:
                    self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                                                128 | 1, 6 << 16, 4, 3))
                self.send(mavlink.MAVLink_local_position_ned_message(ms, *map(float, x)))
                self.send(mavlink.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            n += 1
            self.conn.select(max(0.0, t0 + n * dt - time.monotonic()))

    def messages(self, kind: str | None = None, since: float = -1.0) -> list:
        with self.lock:
            return [m for (t, m) in self.received if t >= since and (kind is None or m.get_type() == kind)]

    def timed(self, kind: str) -> list[tuple[float, object]]:
        with self.lock:
            return [(t, m) for (t, m) in self.received if m.get_type() == kind]

    def wait_for(self, pred, timeout: float = 10.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                for _, m in self.received:
                    if pred(m):
                        return m
            time.sleep(0.01)
        raise AssertionError(f"no matching message within {timeout} s")

    def close(self):
        self._stop.set()
        self._t.join(2)
        self.conn.close()


class ScriptedDecider:
    """A stand-in for the RTA service as the bridge sees it (``rta_mavlink.decider.ServiceDecider``'s interface):
    ``answer(asked, u_des)`` gives each decision (a ``FilterReply``) or raises ``NoDecision``."""

    def __init__(self, answer, bound: float, alive: bool = True):
        self.lower, self.upper = np.full(3, -bound), np.full(3, bound)
        self.alive = alive
        self.asked = 0
        self._answer = answer

    def publish_state(self, x) -> None:
        pass

    def decide(self, u_des, dt, wait):
        self.asked += 1
        return self._answer(self.asked, u_des)

    def close(self) -> None:
        pass

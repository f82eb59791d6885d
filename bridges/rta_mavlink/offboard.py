"""A scripted offboard controller in pymavlink (the demo's and the tests' pilot; a stand-in for MAVSDK).

It does what an offboard program does with PX4: heartbeats (as an onboard
controller), commands with their ``COMMAND_ACK`` (arm, takeoff, mode), a
setpoint stream started before OFFBOARD is asked for, and a velocity plan
flown at ``rate`` Hz from the ``LOCAL_POSITION_NED`` it hears. It knows
nothing about the RTA: pointed at the bridge's offboard side it is filtered,
pointed at the vehicle it is not.

::

    with OffboardScript("udpin:127.0.0.1:14541") as pilot:
        pilot.wait_vehicle(10)
        pilot.set_mode_offboard()
        pilot.fly(lambda t, x: np.array([3.0, 0, 0]), duration=10)   # NED velocity plan
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from rta_mavlink.mavlink_io import mavlink, mavutil
from rta_mavlink.setpoints import ACC_BITS, POS_BITS, YAW_IGNORE, YAW_RATE_IGNORE

VELOCITY_MASK = POS_BITS | ACC_BITS | YAW_IGNORE | YAW_RATE_IGNORE  # MAVSDK's set_velocity_ned without yaw
PX4_OFFBOARD = 6  # PX4 main mode OFFBOARD (MAV_CMD_DO_SET_MODE param2; HEARTBEAT carries it as 6 << 16)
BASE_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def waypoint_plan(waypoints, speed: float, radius: float = 0.5) -> Callable[[float, np.ndarray], np.ndarray]:
    """A velocity plan: at ``speed`` toward each waypoint (NED) in turn, the next once within ``radius``."""
    pts = [np.asarray(w, np.float64) for w in waypoints]
    state = {"i": 0}

    def plan(t: float, x: np.ndarray) -> np.ndarray:
        while state["i"] < len(pts) - 1 and np.linalg.norm(pts[state["i"]] - x[:3]) < radius:
            state["i"] += 1
        d = pts[state["i"]] - x[:3]
        dist = float(np.linalg.norm(d))
        return d * min(speed, dist) / dist if dist > 1e-9 else np.zeros(3)

    return plan


class OffboardScript:
    """One pymavlink endpoint speaking to a vehicle (or to a bridge in front of one)."""

    def __init__(self, url: str, system_id: int = 245, component_id: int = 190, target_system: int = 1,
                 target_component: int = 1):
        self.conn = mavutil.mavlink_connection(url, source_system=system_id, source_component=component_id)
        self.target = (target_system, target_component)
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()  # the heartbeat thread and the caller share the sequence number
        self._cv = threading.Condition(self._lock)
        self.x: np.ndarray | None = None
        self.path: list[tuple[float, np.ndarray]] = []  # (monotonic time, state) of every LOCAL_POSITION_NED
        self.statustexts: list[tuple[float, int, str]] = []
        self.received: list = []  # every message, in order
        self.acks: list = []
        self.heard_heartbeat = False  # the target system's HEARTBEAT has come
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._beater = threading.Thread(target=self._beat, daemon=True)
        self._reader.start()
        self._beater.start()

    def _read(self):
        while not self._stop.is_set():
            m = self.conn.recv_msg()
            if m is None:
                self.conn.select(0.02)
                continue
            kind = m.get_type()
            if kind == "BAD_DATA":
                continue
            now = time.monotonic()
            with self._cv:
                self.received.append(m)
                if kind == "LOCAL_POSITION_NED":
                    self.x = np.array([m.x, m.y, m.z, m.vx, m.vy, m.vz])
                    self.path.append((now, self.x))
                elif kind == "STATUSTEXT":
                    self.statustexts.append((now, m.severity, m.text))
                elif kind == "COMMAND_ACK":
                    self.acks.append(m)
                elif kind == "HEARTBEAT" and m.get_srcSystem() == self.target[0]:
                    self.heard_heartbeat = True
                self._cv.notify_all()

    def _beat(self):
        while not self._stop.is_set():
            with self._send_lock:
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._stop.wait(1.0)

    def wait_vehicle(self, timeout: float = 10.0) -> np.ndarray:
        """The first state heard, once the vehicle's HEARTBEAT has come too (raises TimeoutError): as a ground
        station does, commands wait for the heartbeat (a bridge refuses mode changes until it has seen it)."""
        end = time.monotonic() + timeout
        with self._cv:
            while self.x is None or not self.heard_heartbeat:
                if not self._cv.wait(max(0.0, end - time.monotonic())) and time.monotonic() >= end:
                    what = "LOCAL_POSITION_NED" if self.x is None else f"HEARTBEAT of system {self.target[0]}"
                    raise TimeoutError(f"no {what} within {timeout} s")
            return self.x.copy()

    def command(self, command: int, *params: float, timeout: float = 3.0) -> int:
        """A COMMAND_LONG and its COMMAND_ACK result (raises TimeoutError)."""
        p = list(params) + [0.0] * (7 - len(params))
        with self._cv:
            start = len(self.acks)
        with self._send_lock:
            self.conn.mav.command_long_send(*self.target, command, 0, *p)
        end = time.monotonic() + timeout
        with self._cv:
            while True:
                for ack in self.acks[start:]:
                    if ack.command == command:
                        return int(ack.result)
                left = end - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no COMMAND_ACK for command {command} within {timeout} s")
                self._cv.wait(left)

    def send_velocity(self, v_ned, frame: int = mavlink.MAV_FRAME_LOCAL_NED, mask: int = VELOCITY_MASK) -> None:
        with self._send_lock:
            self.conn.mav.set_position_target_local_ned_send(0, *self.target, frame, mask, 0.0, 0.0, 0.0,
                                                             float(v_ned[0]), float(v_ned[1]), float(v_ned[2]),
                                                             0.0, 0.0, 0.0, 0.0, 0.0)

    def set_mode_offboard(self, warmup: float = 0.3, rate: float = 50.0) -> int:
        """Stream zero-velocity setpoints for ``warmup`` s (PX4 needs a stream first), then ask for OFFBOARD."""
        end = time.monotonic() + warmup
        while time.monotonic() < end:
            self.send_velocity(np.zeros(3))
            time.sleep(1.0 / rate)
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, BASE_CUSTOM, PX4_OFFBOARD, 0)

    def fly(self, plan: Callable[[float, np.ndarray], np.ndarray], duration: float, rate: float = 50.0) -> None:
        """Send ``plan(t, x)`` (NED velocity) at ``rate`` Hz for ``duration`` s."""
        t0 = time.monotonic()
        k = 0
        while True:
            t = time.monotonic() - t0
            if t >= duration:
                return
            with self._lock:
                x = self.x.copy() if self.x is not None else np.zeros(6)
            self.send_velocity(plan(t, x))
            k += 1
            time.sleep(max(0.0, t0 + k / rate - time.monotonic()))

    def track(self) -> tuple[np.ndarray, np.ndarray]:
        """``(times, states)``: every LOCAL_POSITION_NED heard, on this process's monotonic clock."""
        with self._lock:
            return np.array([t for t, _ in self.path]), np.array([x for _, x in self.path])

    def close(self) -> None:
        self._stop.set()
        self._reader.join(2)
        self._beater.join(2)
        self.conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

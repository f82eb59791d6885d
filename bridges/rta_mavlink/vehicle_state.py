"""The bridge's view of its vehicle, from what the autopilot sends (each value with its arrival time).

* ``LOCAL_POSITION_NED``: the state ``[n, e, d, vn, ve, vd]`` the RTA service filters with;
* ``ATTITUDE``: the yaw that converts heading-frame setpoints;
* ``HEARTBEAT`` (of the autopilot component): system/component ids, mode, armed;
* ``HOME_POSITION``: converts global setpoints.

A value older than its timeout is *stale*: :meth:`VehicleState.fresh_state` and
:meth:`~VehicleState.fresh_yaw` return None then, and the bridge holds. Times
are this process's monotonic clock (the vehicle's boot time is not trusted to
be monotonic across reboots); a ``LOCAL_POSITION_NED`` or ``ATTITUDE`` is also judged
by its ``time_boot_ms`` (:mod:`rta_mavlink.sample_clock`): one not newer than the
newest taken (a duplicate, overtaken, replayed) is ignored, and one that came late
is taken as old as it is.

One vehicle only: the first autopilot ``HEARTBEAT`` or state message pins the
vehicle's **system id**; state, attitude, heartbeat and home from any other
system on the same link (a second vehicle, a relayed or spoofed stream) are
ignored (counted in ``foreign``), never mixed into this vehicle's state.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from rta_mavlink.mavlink_io import mavlink
from rta_mavlink.sample_clock import SampleClock
from rta_mavlink.setpoints import Home

ARMED_FLAG = 128  # MAV_MODE_FLAG_SAFETY_ARMED


@dataclass(frozen=True)
class Heartbeat:
    sysid: int
    compid: int
    base_mode: int
    custom_mode: int
    system_status: int
    autopilot: int = 0  # MAV_AUTOPILOT_*: the command policy reads mode numbers by it (rta_mavlink.commands)

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & ARMED_FLAG)


_VEHICLE_TYPES = ("LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT", "HOME_POSITION")


def _is_autopilot(msg) -> bool:
    """A HEARTBEAT of an autopilot (not of a ground station or an onboard controller)."""
    return msg.type != mavlink.MAV_TYPE_GCS and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID


class VehicleState:
    """Latest state, yaw, heartbeat and home of one vehicle; updated by the autopilot-side reader thread."""

    def __init__(self, state_timeout: float = 0.2, attitude_timeout: float = 0.5):
        self.state_timeout = float(state_timeout)
        self.attitude_timeout = float(attitude_timeout)
        self._lock = threading.Lock()
        self._x: np.ndarray | None = None
        self._x_at = -math.inf
        self._yaw: float | None = None
        self._yaw_at = -math.inf
        self.heartbeat: Heartbeat | None = None
        self.home: Home | None = None
        self.updates = 0
        self.system: int | None = None  # the vehicle's system id, pinned by the first message about it
        self.foreign = 0  # messages about another system, ignored
        # judged by the vehicle's time_boot_ms too: a duplicate, overtaken or late sample is not fresh state
        self.position_clock = SampleClock(restart_gap=max(1.0, 5 * self.state_timeout), confirm=self.state_timeout)
        self.attitude_clock = SampleClock(restart_gap=max(1.0, 5 * self.attitude_timeout), confirm=self.attitude_timeout)

    def observe(self, msg) -> bool:
        """Take what ``msg`` says about the vehicle; True when it was a new ``LOCAL_POSITION_NED``."""
        kind = msg.get_type()
        now = time.monotonic()
        if kind not in _VEHICLE_TYPES or (kind == "HEARTBEAT" and not _is_autopilot(msg)):
            return False
        src = msg.get_srcSystem()
        if self.system is None:
            self.system = src
        elif src != self.system:
            self.foreign += 1  # another vehicle's (or a spoofed) message: never this vehicle's state
            return False
        if kind == "LOCAL_POSITION_NED":
            x = np.array([msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz], dtype=np.float64)
            if not np.all(np.isfinite(x)):
                return False  # a non-finite state is no state: it ages until a good one arrives
            at = self.position_clock.take(msg.time_boot_ms, now)
            if at is None:
                return False  # not newer than the state held: that one stays, with its own age
            with self._lock:
                self._x, self._x_at = x, at
                self.updates += 1
            return True
        if kind == "ATTITUDE":
            at = self.attitude_clock.take(msg.time_boot_ms, now) if math.isfinite(msg.yaw) else None
            if at is not None:
                with self._lock:
                    self._yaw, self._yaw_at = float(msg.yaw), at
        elif kind == "HEARTBEAT":
            self.heartbeat = Heartbeat(msg.get_srcSystem(), msg.get_srcComponent(), msg.base_mode,
                                       msg.custom_mode, msg.system_status, msg.autopilot)
        elif kind == "HOME_POSITION":
            vals = (msg.latitude, msg.longitude, msg.altitude, msg.x, msg.y, msg.z)
            if all(math.isfinite(v) for v in vals):
                self.home = Home(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3,
                                 (float(msg.x), float(msg.y), float(msg.z)))
        return False

    def latest(self) -> tuple[np.ndarray | None, float]:
        """The last state and its age in s (inf when none)."""
        with self._lock:
            return self._x, time.monotonic() - self._x_at

    def fresh_state(self) -> np.ndarray | None:
        x, age = self.latest()
        return x if age <= self.state_timeout else None

    def fresh_yaw(self) -> float | None:
        with self._lock:
            return self._yaw if time.monotonic() - self._yaw_at <= self.attitude_timeout else None

    def target(self) -> tuple[int, int]:
        """The autopilot's (system, component), from its heartbeat (1, 1 before one arrived)."""
        hb = self.heartbeat
        return (hb.sysid, hb.compid) if hb is not None else (1, 1)

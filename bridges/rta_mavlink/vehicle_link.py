"""The simulated vehicle on a pymavlink endpoint: the imperative shell around :class:`SimVehicle`.

One thread owns the connection: it receives and handles every message as it arrives, steps the
dynamics at ``physics_hz`` in real time, sends the telemetry and writes the true-path log. Everything
the protocol does is listed in :mod:`rta_mavlink.sim_vehicle`'s docstring (the interface). MAVLink 2:
``MAVLINK20`` is set before the connection picks its dialect (``common``).
"""

from __future__ import annotations

import csv
import math
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from rta_mavlink import fence  # noqa: E402
from rta_mavlink.sim_vehicle import (RESULT_ACCEPTED, RESULT_DENIED, RESULT_FAILED, RESULT_UNSUPPORTED,  # noqa: E402
                                     FORCE_DISARM_MAGIC, MODES, SetpointError, SimVehicle, setpoint_from_local_ned)

LOG_COLUMNS = ("t", "n", "e", "d", "vn", "ve", "vd", "an", "ae", "ad", "yaw", "armed", "mode")
LOG_FLUSH_S = 0.2
MISSION_RETRY_S, MISSION_RETRIES = 0.25, 8  # re-request a missing item, then give the upload up
# MAV_MISSION_RESULT
MISSION_ACCEPTED, MISSION_INVALID, MISSION_INVALID_SEQUENCE, MISSION_OPERATION_CANCELLED = 0, 5, 13, 15
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
SENSORS = 0b1111111  # gyro, accel, mag, abs pressure, diff pressure, GPS, optical flow: present, enabled, healthy
CAPABILITIES = (4 | 8 | 128 | 256 | 8192 | 65536)  # MISSION_INT, COMMAND_INT, SET_POSITION_TARGET_*, MAVLINK2, FENCE


def _param_table(vehicle: SimVehicle) -> dict[str, float]:
    cfg = vehicle.cfg
    return {"MIS_TAKEOFF_ALT": cfg.takeoff_altitude, "COM_OF_LOSS_T": cfg.timeout, "MPC_XY_VEL_MAX":
            cfg.speed_max_horizontal, "MPC_Z_VEL_MAX_UP": cfg.speed_max_vertical, "MPC_ACC_HOR": cfg.accel_horizontal,
            "MPC_TILTMAX_AIR": cfg.tilt_max_deg, "MPC_LAND_SPEED": cfg.land_speed}


@dataclass
class _Upload:
    """An upload in progress: who sends, how many, what came, when we last asked."""

    sysid: int
    compid: int
    mission_type: int
    count: int
    items: list
    asked_at: float
    retries: int = 0


class VehicleLink:
    """A :class:`SimVehicle` behind a pymavlink endpoint (``udpin:``/``udpout:``/``tcp:``/``tcpin:``)."""

    def __init__(self, vehicle: SimVehicle, endpoint: str, system_id: int = 1, component_id: int = 1,
                 log_path=None, telemetry_hz: float = 50.0, physics_hz: float = 100.0,
                 signing_key: bytes | None = None, require_signing: bool = True, signing_link_id: int = 0):
        if not 1 <= int(system_id) <= 255 or not 1 <= int(component_id) <= 255:
            raise ValueError(f"system_id and component_id must be in 1..255, got {system_id}, {component_id}")
        if not (0 < telemetry_hz <= physics_hz <= 1000):
            raise ValueError(f"need 0 < telemetry_hz <= physics_hz <= 1000, got {telemetry_hz}, {physics_hz}")
        self.vehicle = vehicle
        self.endpoint = endpoint
        self.system_id, self.component_id = int(system_id), int(component_id)
        self.log_path = None if log_path is None else str(log_path)
        self.telemetry_hz, self.physics_hz = float(telemetry_hz), float(physics_hz)
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"a MAVLink signing key is 32 bytes, got {len(signing_key)}")
        self.signing_key, self.require_signing, self.signing_link_id = signing_key, bool(require_signing), int(signing_link_id)
        self.home = fence.Home(*vehicle.cfg.home)
        self.params = _param_table(vehicle)
        self.missions: dict[int, list] = {fence.MISSION_TYPE_MISSION: [], fence.MISSION_TYPE_FENCE: [],
                                          fence.MISSION_TYPE_RALLY: []}
        self.counters = {"setpoints": 0, "setpoints_refused": 0, "commands": 0, "uploads": 0, "uploads_refused": 0,
                         "rejected": 0}
        self.last_refusal = ""
        self.lock = threading.Lock()
        self._upload: _Upload | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn = None
        self._log = self._log_file = None
        self._t0 = time.monotonic()
        self.error: BaseException | None = None

    # -- lifetime ------------------------------------------------------------------------------------------
    def open(self) -> None:
        """Open the endpoint and the log (the loop is not running yet)."""
        self._conn = mavutil.mavlink_connection(self.endpoint, source_system=self.system_id,
                                                source_component=self.component_id, dialect="common",
                                                autoreconnect=True)
        if self.signing_key is not None:
            # signs what it sends; pymavlink turns an unsigned or badly signed incoming message into BAD_DATA
            # (dropped, counted) unless unsigned ones are allowed
            self._conn.setup_signing(self.signing_key, sign_outgoing=True, link_id=self.signing_link_id,
                                     allow_unsigned_callback=None if self.require_signing else (lambda mav, msg_id: True))
        if self.log_path:
            self._log_file = open(self.log_path, "w", newline="")
            self._log = csv.writer(self._log_file)
            self._log.writerow(LOG_COLUMNS)

    def start(self) -> "VehicleLink":
        self.open()
        self._thread = threading.Thread(target=self._run_guarded, name="sim-vehicle", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.close()

    def close(self) -> None:
        if self._log_file is not None:
            self._log_file.flush()
            self._log_file.close()
            self._log_file = self._log = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def fence_items(self) -> list:
        with self.lock:
            return list(self.missions[fence.MISSION_TYPE_FENCE])

    def run(self, duration: float | None = None) -> None:
        """Run the loop in this thread until :meth:`stop` (another thread, a signal) or ``duration`` s."""
        self._loop(None if duration is None else time.monotonic() + duration)

    def _run_guarded(self) -> None:
        try:
            self._loop(None)
        except BaseException as exc:  # noqa: BLE001 — kept for the owner to see (stop() re-checks nothing else)
            self.error = exc

    # -- the loop ----------------------------------------------------------------------------------------------
    def _loop(self, until: float | None) -> None:
        dt = 1.0 / self.physics_hz
        tel_every = max(1, round(self.physics_hz / self.telemetry_hz))
        next_t, tick, last_flush = time.monotonic(), 0, time.monotonic()
        while not self._stop.is_set() and (until is None or time.monotonic() < until):
            next_t += dt
            # what has arrived is handled before the step even when the loop runs late (catching up must not
            # age the setpoint stream), then messages as they come until the next physics tick
            while (msg := self._conn.recv_match(blocking=False)) is not None:
                with self.lock:
                    self._handle(msg)
            while True:
                left = next_t - time.monotonic()
                if left <= 0:
                    break
                msg = self._conn.recv_match(blocking=True, timeout=left)
                if msg is not None:
                    with self.lock:
                        self._handle(msg)
            if time.monotonic() - next_t > 0.5:  # fell far behind (a stalled host): do not fast-forward
                next_t = time.monotonic()
            with self.lock:
                self.vehicle.step(dt)
                self._write_log()
                self._mission_timeouts()
            if tick % tel_every == 0:
                self._send_fast()
            if tick % round(self.physics_hz / 10) == 0:
                self._send_global()
            if tick % round(self.physics_hz) == 0:
                self._send_slow()
            if self._log_file is not None and time.monotonic() - last_flush >= LOG_FLUSH_S:
                self._log_file.flush()
                last_flush = time.monotonic()
            tick += 1

    def _write_log(self) -> None:
        if self._log is None:
            return
        s = self.vehicle.state
        self._log.writerow([f"{s.t:.4f}", *(f"{v:.5f}" for v in (*s.pos, *s.vel, *s.acc, s.yaw)), int(s.armed), s.mode])

    # -- telemetry ---------------------------------------------------------------------------------------------
    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _send_fast(self) -> None:
        s, mav, ms = self.vehicle.state, self._conn.mav, self._boot_ms()
        mav.local_position_ned_send(ms, *(float(v) for v in s.pos), *(float(v) for v in s.vel))
        mav.attitude_send(ms, s.roll, s.pitch, s.yaw, 0.0, 0.0, s.yaw_rate)

    def _send_global(self) -> None:
        s, ms = self.vehicle.state, self._boot_ms()
        lat, lon, alt = fence.global_from_ned(s.pos, self.home)
        hdg = int(round(math.degrees(s.yaw) % 360 * 100)) % 36000
        self._conn.mav.global_position_int_send(ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                                int(round(-s.pos[2] * 1000)), *(int(round(v * 100)) for v in s.vel), hdg)

    def _send_slow(self) -> None:
        v, mav = self.vehicle, self._conn.mav
        base, custom = v.heartbeat_modes()
        autopilot = (mavutil.mavlink.MAV_AUTOPILOT_PX4 if v.cfg.flavour == "px4"
                     else mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        status = mavutil.mavlink.MAV_STATE_ACTIVE if v.state.armed else mavutil.mavlink.MAV_STATE_STANDBY
        mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR, autopilot, base, custom, status)
        mav.sys_status_send(SENSORS, SENSORS, SENSORS, 100, 16000, -1, -1, 0, 0, 0, 0, 0, 0)
        mode = v.state.mode
        landed = (LANDED_TAKEOFF if mode == "TAKEOFF" else LANDED_LANDING if mode == "LAND" and not v.state.landed
                  else LANDED_ON_GROUND if v.state.landed else LANDED_IN_AIR)
        mav.extended_sys_state_send(0, landed)
        lat, lon, alt = fence.global_from_ned(v.state.pos, self.home)
        mav.gps_raw_int_send(int(time.time() * 1e6), 3, int(round(lat * 1e7)), int(round(lon * 1e7)),
                             int(round(alt * 1000)), 80, 100, 0, 65535, 12)
        self._send_home()

    def _send_home(self) -> None:
        h = self.home
        self._conn.mav.home_position_send(int(round(h.lat * 1e7)), int(round(h.lon * 1e7)), int(round(h.alt * 1000)),
                                          0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def _send_autopilot_version(self) -> None:
        self._conn.mav.autopilot_version_send(CAPABILITIES, 0x010E0000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                              0x5349_4D00 + self.system_id)

    def statustext(self, severity: int, text: str) -> None:
        self._conn.mav.statustext_send(severity, text[:50].encode())

    # -- messages ------------------------------------------------------------------------------------------
    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.system_id) and tc in (0, self.component_id)

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counters["rejected"] += 1  # garbage, or unsigned / badly signed where signing is required
            return
        if msg.get_srcSystem() == self.system_id and msg.get_srcComponent() == self.component_id:
            return
        handler = getattr(self, "_on_" + kind.lower(), None)
        if handler is not None and (kind in ("TIMESYNC",) or self._for_us(msg)):
            handler(msg)

    def _on_set_position_target_local_ned(self, msg) -> None:
        s = self.vehicle.state
        try:
            sp = setpoint_from_local_ned(msg.type_mask, msg.coordinate_frame, (msg.x, msg.y, msg.z),
                                         (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate,
                                         s.yaw, s.pos)
        except SetpointError as exc:
            self.counters["setpoints_refused"] += 1
            self.last_refusal = str(exc)
            return
        self.counters["setpoints"] += 1
        self.vehicle.setpoint(sp)

    def _ack(self, msg, command: int, result: int) -> None:
        self._conn.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_command_long(self, msg) -> None:
        self.counters["commands"] += 1
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._ack(msg, msg.command, self._command(msg.command, p))

    def _on_command_int(self, msg) -> None:
        self.counters["commands"] += 1
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        self._ack(msg, msg.command, self._command(msg.command, p))

    def _command(self, cmd: int, p) -> int:
        M, v = mavutil.mavlink, self.vehicle
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            force = p[1] == FORCE_DISARM_MAGIC
            return v.arm(force) if p[0] == 1 else v.disarm(force) if p[0] == 0 else RESULT_DENIED
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            alt = p[6]
            if not math.isfinite(alt):
                alt = self.params["MIS_TAKEOFF_ALT"]
            elif v.cfg.flavour == "px4":
                alt = alt - self.home.alt  # PX4: param7 is AMSL; ArduPilot: relative to home
            return v.takeoff(alt)
        if cmd == M.MAV_CMD_NAV_LAND:
            return v.land()
        if cmd == M.MAV_CMD_DO_SET_MODE:
            custom = int(p[1]) if v.cfg.flavour == "ardupilot" else (int(p[1]) << 16) | (int(p[2]) << 24)
            return v.set_mode_mavlink(int(p[0]), custom)
        if cmd in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_GET_HOME_POSITION, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            what = {M.MAV_CMD_GET_HOME_POSITION: 242, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: 148}.get(cmd, int(p[0]))
            senders = {242: self._send_home, 148: self._send_autopilot_version, 33: self._send_global,
                       0: self._send_slow, 32: self._send_fast, 30: self._send_fast}
            if what not in senders:
                return RESULT_DENIED
            senders[what]()
            return RESULT_ACCEPTED
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            return RESULT_ACCEPTED  # the rates are fixed; accepted so that a GCS carries on
        return RESULT_UNSUPPORTED

    def _on_set_mode(self, msg) -> None:
        self.vehicle.set_mode_mavlink(msg.base_mode, msg.custom_mode)

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            self._conn.mav.timesync_send(time.monotonic_ns(), msg.ts1)

    # parameters: a small table so that the parameter protocol can be exercised end to end
    def _param_value(self, name: str) -> None:
        names = list(self.params)
        self._conn.mav.param_value_send(name.encode(), float(self.params[name]),
                                        mavutil.mavlink.MAV_PARAM_TYPE_REAL32, len(names), names.index(name))

    def _on_param_request_list(self, msg) -> None:
        for name in self.params:
            self._param_value(name)

    def _on_param_request_read(self, msg) -> None:
        names = list(self.params)
        name = msg.param_id if msg.param_index < 0 else (names[msg.param_index] if msg.param_index < len(names) else "")
        if name in self.params:
            self._param_value(name)

    def _on_param_set(self, msg) -> None:
        if msg.param_id in self.params and math.isfinite(msg.param_value):
            self.params[msg.param_id] = float(msg.param_value)
            self._param_value(msg.param_id)

    # -- the mission protocol (every mission type; a fence must hold fence items only) --------------------------
    def _mission_ack(self, sysid: int, compid: int, result: int, mission_type: int) -> None:
        self._conn.mav.mission_ack_send(sysid, compid, result, mission_type)

    def _request(self, up: _Upload) -> None:
        up.asked_at = time.monotonic()
        self._conn.mav.mission_request_int_send(up.sysid, up.compid, len(up.items), up.mission_type)

    def _on_mission_count(self, msg) -> None:
        mt = int(getattr(msg, "mission_type", 0))
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mt not in self.missions:
            self._mission_ack(*src, mavutil.mavlink.MAV_MISSION_UNSUPPORTED, mt)
            return
        if msg.count == 0:
            self.missions[mt] = []
            self._mission_ack(*src, MISSION_ACCEPTED, mt)
            return
        self._upload = _Upload(*src, mt, int(msg.count), [], 0.0)
        self._request(self._upload)

    def _on_mission_item_int(self, msg) -> None:
        up = self._upload
        if up is None or int(getattr(msg, "mission_type", 0)) != up.mission_type:
            return
        if msg.seq != len(up.items):
            self._request(up)  # out of order or a repeat: ask again for the one we need
            return
        up.items.append(fence.MissionItem.from_message(msg, up.mission_type))
        up.retries = 0
        if len(up.items) < up.count:
            self._request(up)
            return
        self._upload = None
        if up.mission_type == fence.MISSION_TYPE_FENCE:
            try:
                fence.check_fence_items(up.items)
            except fence.FenceError as exc:
                self.counters["uploads_refused"] += 1
                self.last_refusal = str(exc)
                self._mission_ack(up.sysid, up.compid, MISSION_INVALID, up.mission_type)
                self.statustext(mavutil.mavlink.MAV_SEVERITY_WARNING, f"fence refused: {exc}")
                return
        self.missions[up.mission_type] = up.items
        self.counters["uploads"] += 1
        self._mission_ack(up.sysid, up.compid, MISSION_ACCEPTED, up.mission_type)

    _on_mission_item = _on_mission_item_int  # the float form (deprecated) converts in MissionItem.from_message

    def _mission_timeouts(self) -> None:
        up = self._upload
        if up is None or time.monotonic() - up.asked_at < MISSION_RETRY_S:
            return
        if up.retries >= MISSION_RETRIES:
            self._upload = None
            self._mission_ack(up.sysid, up.compid, MISSION_OPERATION_CANCELLED, up.mission_type)
            return
        up.retries += 1
        self._request(up)

    def _on_mission_request_list(self, msg) -> None:
        mt = int(getattr(msg, "mission_type", 0))
        if mt not in self.missions:
            self._mission_ack(msg.get_srcSystem(), msg.get_srcComponent(), mavutil.mavlink.MAV_MISSION_UNSUPPORTED, mt)
            return
        self._conn.mav.mission_count_send(msg.get_srcSystem(), msg.get_srcComponent(), len(self.missions[mt]), mt)

    def _on_mission_request_int(self, msg) -> None:
        mt = int(getattr(msg, "mission_type", 0))
        items = self.missions.get(mt)
        if items is None or not 0 <= msg.seq < len(items):
            self._mission_ack(msg.get_srcSystem(), msg.get_srcComponent(), MISSION_INVALID_SEQUENCE, mt)
            return
        it = items[msg.seq]
        self._conn.mav.mission_item_int_send(msg.get_srcSystem(), msg.get_srcComponent(), it.seq, it.frame, it.command,
                                             it.current, it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                             it.x, it.y, it.z, mt)

    _on_mission_request = _on_mission_request_int

    def _on_mission_clear_all(self, msg) -> None:
        mt = int(getattr(msg, "mission_type", 0))
        for k in self.missions:
            if mt in (k, fence.MISSION_TYPE_ALL):
                self.missions[k] = []
        self._mission_ack(msg.get_srcSystem(), msg.get_srcComponent(), MISSION_ACCEPTED, mt)


def read_log(path) -> dict[str, np.ndarray]:
    """The true-path log as arrays (``mode`` as strings).

    Refuses (``ValueError``, naming the line) a file without the header, a row that is not complete and
    finite, or a mode that is not a vehicle mode; only the LAST row may be cut short (a process killed
    mid-write), and it is then left out.
    """
    with open(path, newline="") as f:
        text = f.read()
    rows = list(csv.reader(text.splitlines()))
    if not rows or tuple(rows[0]) != LOG_COLUMNS:
        raise ValueError(f"{path}: not a sim-vehicle log (header {rows[0] if rows else None}, expected {LOG_COLUMNS})")
    body = rows[1:]
    if body and not text.endswith("\n"):
        body = body[:-1]  # the row being written when the process died
    out = {c: np.empty(len(body)) for c in LOG_COLUMNS[:-1]}
    modes = []
    for k, r in enumerate(body):
        try:
            vals = [float(v) for v in r[:-1]] if len(r) == len(LOG_COLUMNS) else None
        except ValueError:
            vals = None
        if vals is None or not all(math.isfinite(v) for v in vals) or r[-1] not in MODES:
            raise ValueError(f"{path}: line {k + 2} is not a complete log row: {r}")
        for c, v in zip(LOG_COLUMNS[:-1], vals):
            out[c][k] = v
        modes.append(r[-1])
    out["mode"] = np.array(modes)
    return out


__all__ = ["LOG_COLUMNS", "RESULT_FAILED", "VehicleLink", "read_log"]

"""A PX4-like multirotor as pure dynamics and a mode machine (no sockets): the simulated vehicle.

Interface (what the bridge, its tests and the demo use)
=======================================================

Conventions: local NED about home, ``pos = [n, e, d]`` (m, ``d`` positive down, altitude ``= -d``),
``vel = [vn, ve, vd]`` (m/s), ``yaw`` (rad, 0 = north, positive clockwise seen from above); the ground
is ``d = 0`` (home). Body frame (``BODY_NED``/``BODY_OFFSET_NED``) = NED turned by yaw only:
``forward, right, down``; ``R(yaw) = [[cos, -sin, 0], [sin, cos, 0], [0, 0, 1]]`` maps body to NED.

The pure part (this module)::

    cfg = VehicleConfig(flavour="px4",            # or "ardupilot" (GUIDED instead of OFFBOARD)
                        accel_horizontal=5.0,     # m/s², norm of the horizontal acceleration (and the tilt limit)
                        accel_vertical=3.0,       # m/s², |a_d|
                        tilt_max_deg=35.0,        # horizontal acceleration ≤ g·tan(tilt_max)
                        k_v=2.0,                  # 1/s, velocity tracking: a = k_v·(v_sp − v) + a_ff
                        k_p=1.0,                  # 1/s, position setpoints: v_sp = k_p·(p_sp − p) + v_ff
                        speed_max_horizontal=12.0, speed_max_vertical=3.0,   # m/s, clip of v_sp
                        offboard_timeout=None,    # s; None: 0.5 (px4) / 3.0 (ardupilot)
                        loss_action="hold",       # or "land": what the vehicle does when the stream stops
                        takeoff_altitude=2.5, land_speed=0.7,
                        home=(47.397742, 8.545594, 488.0),   # lat°, lon°, alt m AMSL of the NED origin
                        start_position=(0, 0, 0), start_airborne=False)   # airborne: armed, holding there
    veh = SimVehicle(cfg)             # state in veh.state: VehicleState(t, pos, vel, acc, yaw, armed, landed, mode)
    veh.arm(force=False) -> int       # a MAV_RESULT (0 accepted); also disarm(force), takeoff(alt_m|None), land()
    veh.set_mode(name) -> int         # names in MODES: "HOLD", "TAKEOFF", "LAND", "OFFBOARD" (px4), "GUIDED" (ardupilot)
    veh.set_mode_mavlink(base_mode, custom_mode) -> int   # the MAV_CMD_DO_SET_MODE / SET_MODE form
    sp = setpoint_from_local_ned(type_mask, frame, pos3, vel3, acc3, yaw, yaw_rate, vehicle_yaw, vehicle_pos)
    veh.setpoint(sp)                  # a Setpoint (LOCAL_NED, NaN = not given); raises SetpointError if unusable
    veh.step(dt)                      # advance the dynamics and the mode machine by dt seconds
    veh.heartbeat_modes() -> (base_mode, custom_mode)   # what HEARTBEAT reports

Offboard (PX4 OFFBOARD / ArduPilot GUIDED): switching into it needs a setpoint received in the last
``offboard_timeout`` s (else ``MAV_RESULT_TEMPORARILY_REJECTED``); in it, a setpoint older than the
timeout makes the vehicle fall back: ``loss_action="hold"`` → PX4 ``AUTO.LOITER`` (hold the position where
the stream was lost), ArduPilot stays ``GUIDED`` with zero velocity (as ArduCopter does after 3 s);
``"land"`` → ``LAND``. Setpoint semantics per axis (``type_mask`` bits as in MAVLink: 1,2,4 position
ignore, 8,16,32 velocity, 64,128,256 acceleration, 1024 yaw, 2048 yaw rate): a given position → velocity
``k_p·(p_sp − p) (+ v_ff)``, else a given velocity → ``a = k_v·(v_sp − v) (+ a_ff)``, else a given
acceleration → ``a``; an axis with none of them holds its velocity at zero. Then the limits: ``v_sp``
clipped to the speed limits, the horizontal acceleration to ``min(accel_horizontal, g·tan(tilt_max))``
in norm, the vertical one to ``accel_vertical``. Frames: ``LOCAL_NED`` (1), ``LOCAL_OFFSET_NED`` (7,
position relative to the vehicle), ``BODY_NED`` (8) and ``BODY_OFFSET_NED`` (9): vectors turned by the
vehicle's yaw, position relative to the vehicle. Any other frame or a non-finite used field:
:class:`SetpointError` (the setpoint is dropped and does not feed the stream).

The MAVLink side (:mod:`rta_mavlink.vehicle_link`)::

    link = VehicleLink(SimVehicle(cfg), endpoint="udpout:127.0.0.1:14540",   # pymavlink: udpin:/udpout:/tcp:/tcpin:
                       system_id=1, component_id=1, log_path="path.csv",      # log_path None: no log
                       telemetry_hz=50.0, physics_hz=100.0,
                       signing_key=None, require_signing=True)   # 32-byte MAVLink 2 key: sign, drop unsigned
    with link:            # start(): a thread runs the loop in real time; stop() ends it and closes the log
        link.vehicle.state / link.fence_items() / link.counters   # read under link.lock
    read_log("path.csv") -> dict of numpy arrays, one per column below

It speaks MAVLink 2 (pymavlink, ``common`` dialect): HEARTBEAT 1 Hz (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4 or
_ARDUPILOTMEGA, custom modes as the real autopilot encodes them), LOCAL_POSITION_NED and ATTITUDE at
``telemetry_hz``, GLOBAL_POSITION_INT 10 Hz, HOME_POSITION 1 Hz (and on request), SYS_STATUS /
EXTENDED_SYS_STATE / GPS_RAW_INT 1 Hz; COMMAND_LONG / COMMAND_INT with COMMAND_ACK (ARM_DISARM, NAV_TAKEOFF, NAV_LAND,
DO_SET_MODE, REQUEST_MESSAGE, SET_MESSAGE_INTERVAL; others UNSUPPORTED), SET_MODE, PARAM_* (a small
parameter table), TIMESYNC, SET_POSITION_TARGET_LOCAL_NED (target system must be ours or 0), and the
mission protocol (MISSION_COUNT / REQUEST_INT / ITEM_INT / ACK / REQUEST_LIST / CLEAR_ALL) for every
mission type; a FENCE upload must hold only fence items (MAV_CMD_NAV_FENCE_*).

The command line (:mod:`rta_mavlink.vehicle_cli`): ``rta-service sim-vehicle --endpoint URL
[--system-id 1] [--flavour px4|ardupilot] [--log PATH.csv] [--duration S] [--offboard-timeout S]
[--loss-action hold|land] [--start-airborne ALT_M] [--start-position N,E] [--home LAT,LON,ALT]
[--accel-horizontal 5] [--accel-vertical 3] [--tilt-max 35] [--k-v 2] [--telemetry-hz 50]
[--key PATH [--allow-unsigned]]`` (the key file as the bridge reads it: 64 hex digits or 32 raw bytes); prints
``sim-vehicle ready endpoint=URL system_id=N`` once its endpoint is open, runs until SIGINT/SIGTERM or
``--duration``, then closes the log and prints ``sim-vehicle done``.

Log (CSV, one row per physics step, header first, flushed at least every 0.2 s and on exit):
``t,n,e,d,vn,ve,vd,an,ae,ad,yaw,armed,mode`` — ``t`` seconds since the vehicle started, the TRUE state
(not the telemetry), ``armed`` 0/1, ``mode`` a name from ``MODES``. ``read_log`` refuses a malformed
row anywhere but the last (a kill mid-write), which it leaves out.

MAVSDK: the installed ``mavsdk`` 4.x is the native binding (``libcmavsdk.so`` in the wheel, through
ctypes; no ``mavsdk_server``): ``Mavsdk(Configuration.create_with_component_type(ComponentType.
GROUND_STATION))``, ``add_any_connection("udpin://127.0.0.1:PORT")`` with the vehicle on
``udpout:127.0.0.1:PORT``, ``first_autopilot(10.0)``, ``Action(system).arm()/takeoff()``,
``Offboard(system).set_velocity_ned(VelocityNedYaw(...))`` then ``start()``: tested.

Limits the scenario should respect so that a safe command is never clipped here: the scenario's
per-axis ``accel_horizontal`` ≤ this norm limit / √2 (3 ≤ 5/√2 by default), ``accel_vertical`` ≤ this
one (2 ≤ 3), its ``speed_max`` ≤ ``speed_max_horizontal``, and the same ``k_v``.

The scenario the bridge serves (``rta_service.zoo.multirotor``, registered ``"multirotor"``): agents
``uav1..uavN``, per agent state ``[n, e, d, vn, ve, vd]``, control ``[an, ae, ad]`` (m/s²); options (plain
data, all optional): ``n_vehicles``, ``dt``, ``accel_horizontal`` (|an|, |ae| bound), ``accel_vertical``,
``k_v`` (the bridge's conversion ``a_des = k_v·(v_sp − v)``, ``v_sp_safe = v + a_safe/k_v``),
``brake_fraction``, ``margin``, ``fence_box = [n_min, n_max, e_min, e_max]`` or ``fence_polygon = [[n, e], ...]``,
``alt_min``, ``alt_max``, ``keep_outs = [[n, e, radius], ...]``, ``speed_max``, ``separation``, ``x0``,
``targets``. Fence items → options: ``rta_mavlink.fence.fence_options(items, home)`` (flat earth about
home, see that module).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

GRAVITY = 9.80665  # m/s²

# MAV_RESULT values (kept here so the pure part needs no pymavlink)
RESULT_ACCEPTED, RESULT_TEMPORARILY_REJECTED, RESULT_DENIED, RESULT_UNSUPPORTED, RESULT_FAILED = 0, 1, 2, 3, 4
FORCE_DISARM_MAGIC = 21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in the air

# MAV_FRAME values the vehicle takes setpoints in
FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = 1, 7, 8, 9
SETPOINT_FRAMES = (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
BODY_FRAMES = (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
# POSITION_TARGET_TYPEMASK bits
IGNORE_POS, IGNORE_VEL, IGNORE_ACC = (1, 2, 4), (8, 16, 32), (64, 128, 256)
FORCE_SET, IGNORE_YAW, IGNORE_YAW_RATE = 512, 1024, 2048
# sanity bounds on a used setpoint field: beyond them the setpoint is refused, never clipped into use
SETPOINT_LIMITS = {"position": 1e6, "velocity": 100.0, "acceleration": 100.0, "yaw": 100.0, "yaw_rate": 100.0}

MODES = ("HOLD", "POSCTL", "TAKEOFF", "LAND", "OFFBOARD", "GUIDED")
FLAVOURS = ("px4", "ardupilot")
LOSS_ACTIONS = ("hold", "land")
# PX4 custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h)
PX4_MODES = {"POSCTL": (3, 0), "HOLD": (4, 3), "TAKEOFF": (4, 2), "LAND": (4, 6), "OFFBOARD": (6, 0)}
# ArduCopter custom_mode numbers; TAKEOFF is ArduCopter's GUIDED take-off, HOLD its LOITER
ARDUPILOT_MODES = {"HOLD": 5, "POSCTL": 5, "TAKEOFF": 4, "LAND": 9, "GUIDED": 4}
MODE_FLAG_CUSTOM, MODE_FLAG_AUTO, MODE_FLAG_GUIDED, MODE_FLAG_STABILIZE, MODE_FLAG_ARMED = 1, 4, 8, 16, 128
YAW_RATE_MAX = 1.5  # rad/s, when turning to a yaw setpoint


class SetpointError(ValueError):
    """A setpoint the vehicle cannot use (frame, mask or a value); it is dropped and does not feed the stream."""


@dataclass(frozen=True)
class VehicleConfig:
    """The simulated vehicle's parameters (see the module docstring)."""

    flavour: str = "px4"
    accel_horizontal: float = 5.0
    accel_vertical: float = 3.0
    tilt_max_deg: float = 35.0
    k_v: float = 2.0
    k_p: float = 1.0
    speed_max_horizontal: float = 12.0
    speed_max_vertical: float = 3.0
    offboard_timeout: float | None = None
    loss_action: str = "hold"
    takeoff_altitude: float = 2.5
    land_speed: float = 0.7
    home: tuple = (47.397742, 8.545594, 488.0)
    start_position: tuple = (0.0, 0.0, 0.0)
    start_airborne: bool = False

    def __post_init__(self):
        if self.flavour not in FLAVOURS:
            raise ValueError(f"flavour must be one of {FLAVOURS}, got {self.flavour!r}")
        if self.loss_action not in LOSS_ACTIONS:
            raise ValueError(f"loss_action must be one of {LOSS_ACTIONS}, got {self.loss_action!r}")
        for name in ("accel_horizontal", "accel_vertical", "k_v", "k_p", "speed_max_horizontal",
                     "speed_max_vertical", "takeoff_altitude", "land_speed"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if not (0 < self.tilt_max_deg < 90):
            raise ValueError(f"tilt_max_deg must be in (0, 90), got {self.tilt_max_deg!r}")
        if self.offboard_timeout is not None and not (math.isfinite(self.offboard_timeout) and self.offboard_timeout > 0):
            raise ValueError(f"offboard_timeout must be > 0 s, got {self.offboard_timeout!r}")
        for name, size in (("home", 3), ("start_position", 3)):
            v = getattr(self, name)
            if len(v) != size or not all(math.isfinite(float(c)) for c in v):
                raise ValueError(f"{name} must be {size} finite numbers, got {v!r}")
        if self.start_airborne and not float(self.start_position[2]) < 0:
            raise ValueError("start_airborne needs start_position's d < 0 (above the ground)")
        if float(self.start_position[2]) > 0:
            raise ValueError(f"start_position's d must be <= 0 (the ground is d = 0), got {self.start_position[2]}")

    @property
    def timeout(self) -> float:
        """Seconds without a setpoint after which offboard/guided falls back."""
        if self.offboard_timeout is not None:
            return float(self.offboard_timeout)
        return 0.5 if self.flavour == "px4" else 3.0

    @property
    def offboard_mode(self) -> str:
        return "OFFBOARD" if self.flavour == "px4" else "GUIDED"

    @property
    def accel_horizontal_limit(self) -> float:
        """The horizontal acceleration bound in norm: the configured one and the tilt limit."""
        return min(self.accel_horizontal, GRAVITY * math.tan(math.radians(self.tilt_max_deg)))


@dataclass(frozen=True)
class Setpoint:
    """A setpoint in LOCAL_NED (absolute position); NaN entries are not given."""

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    yaw: float = math.nan
    yaw_rate: float = math.nan

    @property
    def uses_position(self) -> bool:
        return bool(np.any(np.isfinite(self.position)))


def yaw_matrix(yaw: float) -> np.ndarray:
    """Body (forward, right, down) → NED for a yaw in rad."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _field(name: str, values, bits, type_mask: int, frame: int) -> np.ndarray:
    """The used components of one vector field (NaN where ignored); refuses non-finite / huge values."""
    v = np.asarray(values, np.float64).reshape(3)
    used = np.array([not (type_mask & b) for b in bits])
    if frame in BODY_FRAMES and used[0] != used[1]:
        raise SetpointError(f"{name}: a body-frame setpoint must give both or neither horizontal components "
                            f"(type_mask {type_mask:#x})")
    if not np.all(np.isfinite(v[used])):
        raise SetpointError(f"{name}: a used component is not finite: {v.tolist()}")
    if np.any(np.abs(v[used]) > SETPOINT_LIMITS[name]):
        raise SetpointError(f"{name}: a used component exceeds {SETPOINT_LIMITS[name]}: {v.tolist()}")
    return np.where(used, v, np.nan)


def setpoint_from_local_ned(type_mask: int, frame: int, position, velocity, acceleration, yaw: float,
                            yaw_rate: float, vehicle_yaw: float, vehicle_pos) -> Setpoint:
    """A SET_POSITION_TARGET_LOCAL_NED's fields as a LOCAL_NED :class:`Setpoint` (module docstring)."""
    type_mask, frame = int(type_mask), int(frame)
    if frame not in SETPOINT_FRAMES:
        raise SetpointError(f"frame {frame} is not taken; use LOCAL_NED (1), LOCAL_OFFSET_NED (7), BODY_NED (8) "
                            f"or BODY_OFFSET_NED (9)")
    if type_mask & FORCE_SET:
        raise SetpointError("force setpoints (type_mask bit 512) are not supported")
    pos = _field("position", position, IGNORE_POS, type_mask, frame)
    vel = _field("velocity", velocity, IGNORE_VEL, type_mask, frame)
    acc = _field("acceleration", acceleration, IGNORE_ACC, type_mask, frame)
    yaw_sp = math.nan if type_mask & IGNORE_YAW else float(yaw)
    rate_sp = math.nan if type_mask & IGNORE_YAW_RATE else float(yaw_rate)
    for name, v in (("yaw", yaw_sp), ("yaw_rate", rate_sp)):
        if not (type_mask & (IGNORE_YAW if name == "yaw" else IGNORE_YAW_RATE)) and not (
                math.isfinite(v) and abs(v) <= SETPOINT_LIMITS[name]):
            raise SetpointError(f"{name}: not a finite value within {SETPOINT_LIMITS[name]}: {v}")
    if all(np.all(np.isnan(f)) for f in (pos, vel, acc)) and math.isnan(yaw_sp) and math.isnan(rate_sp):
        raise SetpointError(f"type_mask {type_mask:#x} ignores every field")
    if frame in BODY_FRAMES:
        R = yaw_matrix(float(vehicle_yaw))
        pos, vel, acc = (np.where(np.isnan(f), np.nan, R @ np.nan_to_num(f)) for f in (pos, vel, acc))
    if frame != FRAME_LOCAL_NED:
        pos = pos + np.asarray(vehicle_pos, np.float64)  # NaN stays NaN
    return Setpoint(pos, vel, acc, yaw_sp, rate_sp)


def limit_acceleration(a, cfg: VehicleConfig) -> np.ndarray:
    """``a`` within the vehicle's limits: horizontal norm (configured and tilt), vertical magnitude."""
    a = np.array(a, np.float64)
    h, lim = math.hypot(a[0], a[1]), cfg.accel_horizontal_limit
    if h > lim:
        a[:2] *= lim / h
    a[2] = min(max(a[2], -cfg.accel_vertical), cfg.accel_vertical)
    return a


def limit_velocity(v, cfg: VehicleConfig) -> np.ndarray:
    v = np.array(v, np.float64)
    h = math.hypot(v[0], v[1])
    if h > cfg.speed_max_horizontal:
        v[:2] *= cfg.speed_max_horizontal / h
    v[2] = min(max(v[2], -cfg.speed_max_vertical), cfg.speed_max_vertical)
    return v


def tracking_acceleration(sp: Setpoint, pos, vel, cfg: VehicleConfig) -> np.ndarray:
    """The commanded acceleration for a setpoint, per axis (position → velocity → acceleration), limited."""
    pos, vel = np.asarray(pos, np.float64), np.asarray(vel, np.float64)
    has_p, has_v, has_a = (np.isfinite(f) for f in (sp.position, sp.velocity, sp.acceleration))
    v_sp = np.where(has_v, np.nan_to_num(sp.velocity), 0.0)
    v_sp = np.where(has_p, cfg.k_p * (np.nan_to_num(sp.position) - pos) + v_sp, v_sp)
    v_sp = limit_velocity(v_sp, cfg)
    a_ff = np.where(has_a, np.nan_to_num(sp.acceleration), 0.0)
    tracked = has_p | has_v
    a = np.where(tracked, cfg.k_v * (v_sp - vel) + a_ff, np.where(has_a, a_ff, -cfg.k_v * vel))
    return limit_acceleration(a, cfg)


def hold_acceleration(target, pos, vel, cfg: VehicleConfig, descend: float | None = None) -> np.ndarray:
    """Go to and hold ``target`` (``descend``: a fixed descent speed instead of the vertical target)."""
    v_sp = cfg.k_p * (np.asarray(target, np.float64) - pos)
    if descend is not None:
        v_sp[2] = descend
    return limit_acceleration(cfg.k_v * (limit_velocity(v_sp, cfg) - vel), cfg)


@dataclass
class VehicleState:
    """The true state: time since start (s), NED position/velocity/acceleration, yaw, flags, mode."""

    t: float
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    yaw: float
    armed: bool
    landed: bool
    mode: str
    roll: float = 0.0
    pitch: float = 0.0
    yaw_rate: float = 0.0


class SimVehicle:
    """The mode machine and the point-mass dynamics; time advances only through :meth:`step`."""

    def __init__(self, cfg: VehicleConfig | None = None):
        self.cfg = cfg = cfg or VehicleConfig()
        start = np.array(cfg.start_position, np.float64)
        self.state = VehicleState(t=0.0, pos=start, vel=np.zeros(3), acc=np.zeros(3), yaw=0.0,
                                  armed=bool(cfg.start_airborne), landed=not cfg.start_airborne, mode="HOLD")
        self._hold = start.copy()  # where HOLD / the fallback holds
        self._takeoff_target = start.copy()
        self._sp: Setpoint | None = None
        self._sp_t = -math.inf
        self.fallbacks = 0  # how often the offboard stream was lost while in offboard
        self.events: list[tuple[float, str]] = []  # (t, what) for mode changes and fallbacks

    # -- commands --------------------------------------------------------------------------------------------
    def arm(self, force: bool = False) -> int:
        if self.state.armed:
            return RESULT_ACCEPTED
        if not self.state.landed and not force:
            return RESULT_DENIED
        self.state.armed = True
        self._hold = self.state.pos.copy()
        self._event("armed")
        return RESULT_ACCEPTED

    def disarm(self, force: bool = False) -> int:
        if not self.state.armed:
            return RESULT_ACCEPTED
        if not self.state.landed and not force:
            return RESULT_DENIED  # PX4 refuses to disarm in the air unless forced
        self.state.armed = False
        self._event("disarmed")
        return RESULT_ACCEPTED

    def takeoff(self, altitude: float | None = None) -> int:
        """Climb to ``altitude`` m above home (None: the configured take-off altitude), then hold."""
        alt = self.cfg.takeoff_altitude if altitude is None or not math.isfinite(altitude) else float(altitude)
        if not self.state.armed or not 0 < alt < 1000:
            return RESULT_DENIED
        self._takeoff_target = np.array([self.state.pos[0], self.state.pos[1], -alt])
        self._set("TAKEOFF")
        return RESULT_ACCEPTED

    def land(self) -> int:
        if not self.state.armed:
            return RESULT_DENIED
        self._hold = self.state.pos.copy()
        self._set("LAND")
        return RESULT_ACCEPTED

    def set_mode(self, name: str) -> int:
        """Switch to mode ``name``; offboard (PX4) needs a fresh setpoint stream."""
        if name not in MODES or name not in (PX4_MODES if self.cfg.flavour == "px4" else ARDUPILOT_MODES):
            return RESULT_UNSUPPORTED
        if name == self.state.mode:
            return RESULT_ACCEPTED
        if name == "TAKEOFF":
            return self.takeoff()
        if name == "LAND":
            return self.land()
        if name == "OFFBOARD" and not self.stream_fresh():
            return RESULT_TEMPORARILY_REJECTED  # PX4: no offboard without a setpoint stream
        if name in ("HOLD", "POSCTL", "GUIDED"):
            self._hold = self.state.pos.copy()
        self._set(name)
        return RESULT_ACCEPTED

    def set_mode_mavlink(self, base_mode: int, custom_mode: int) -> int:
        """MAV_CMD_DO_SET_MODE / SET_MODE: the custom mode as this flavour encodes it."""
        if not int(base_mode) & MODE_FLAG_CUSTOM:
            return RESULT_UNSUPPORTED
        custom_mode = int(custom_mode)
        if self.cfg.flavour == "px4":
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
            names = [n for n, (m, s) in PX4_MODES.items() if m == main and (s == sub or (m != 4 and sub == 0))]
        else:
            names = [n for n, c in ARDUPILOT_MODES.items() if c == custom_mode and n in ("HOLD", "LAND", "GUIDED")]
        return self.set_mode(names[0]) if names else RESULT_UNSUPPORTED

    def setpoint(self, sp: Setpoint) -> None:
        """Take a setpoint now (it feeds the offboard stream; outside offboard it is only remembered)."""
        self._sp, self._sp_t = sp, self.state.t
        if self.state.mode == self.cfg.offboard_mode and self.state.armed:
            self._offboard_hold = False

    @property
    def last_setpoint_t(self) -> float:
        """The vehicle time of the last usable setpoint (−inf: none yet)."""
        return self._sp_t

    def stream_fresh(self) -> bool:
        return self._sp is not None and self.state.t - self._sp_t <= self.cfg.timeout

    def heartbeat_modes(self) -> tuple[int, int]:
        """``(base_mode, custom_mode)`` of HEARTBEAT."""
        mode = self.state.mode
        base = MODE_FLAG_CUSTOM | MODE_FLAG_STABILIZE | (MODE_FLAG_ARMED if self.state.armed else 0)
        if self.cfg.flavour == "px4":
            main, sub = PX4_MODES[mode]
            base |= MODE_FLAG_GUIDED if mode in ("OFFBOARD", "HOLD", "TAKEOFF", "LAND") else 0
            base |= MODE_FLAG_AUTO if main == 4 else 0
            return base, (main << 16) | (sub << 24)
        base |= MODE_FLAG_GUIDED if mode in ("GUIDED", "TAKEOFF") else 0
        return base, ARDUPILOT_MODES[mode]

    # -- time --------------------------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        """Advance by ``dt`` s: the mode machine (fallback on a lost stream, take-off done, touchdown), then
        the point mass with the limited acceleration held over ``dt`` (exact for a constant acceleration)."""
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"step needs dt > 0, got {dt!r}")
        s, cfg = self.state, self.cfg
        self._check_stream()
        a = self._command()
        if s.landed and a[2] >= 0:  # on the ground and not climbing: it stays put
            a = np.zeros(3)
            s.vel = np.zeros(3)
        s.pos = s.pos + s.vel * dt + 0.5 * a * dt * dt
        s.vel = s.vel + a * dt
        s.acc = a
        if s.pos[2] >= 0.0 and (s.vel[2] >= 0 or not s.armed):
            s.pos[2], s.vel = 0.0, np.zeros(3)  # touchdown (the ground is d = 0)
            if not s.landed:
                s.landed = True
                self._event("landed")
                if s.mode == "LAND":
                    self.disarm()
        elif s.pos[2] < -0.05:
            s.landed = False
        self._attitude(a, dt)
        s.t += dt
        if s.mode == "TAKEOFF" and abs(s.pos[2] - self._takeoff_target[2]) < 0.1 and abs(s.vel[2]) < 0.3:
            self._hold = self._takeoff_target.copy()
            self._set("HOLD" if cfg.flavour == "px4" else "GUIDED")
            self._offboard_hold = True  # ArduPilot: GUIDED, holding until a setpoint comes
            self._sp = None

    _offboard_hold = True  # in offboard/guided without a usable stream: hold (ArduPilot after its timeout)

    def _check_stream(self) -> None:
        s, cfg = self.state, self.cfg
        if s.mode != cfg.offboard_mode or not s.armed or self._offboard_hold:
            return
        if self.stream_fresh() or (cfg.flavour == "ardupilot" and self._sp is not None and self._sp.uses_position
                                   and np.all(np.isnan(self._sp.velocity)) and np.all(np.isnan(self._sp.acceleration))):
            return  # ArduCopter keeps flying to a position target without a stream
        self.fallbacks += 1
        self._hold = s.pos.copy()
        self._event(f"setpoint stream lost ({cfg.timeout:g} s): {cfg.loss_action}")
        if cfg.loss_action == "land":
            self._set("LAND")
        elif cfg.flavour == "px4":
            self._set("HOLD")
        else:
            self._offboard_hold = True  # ArduCopter: stays GUIDED, stops and holds

    def _command(self) -> np.ndarray:
        s, cfg = self.state, self.cfg
        if not s.armed:
            return np.zeros(3) if s.landed else np.array([0.0, 0.0, GRAVITY])  # disarmed in the air: it falls
        if s.mode == "TAKEOFF":
            return hold_acceleration(self._takeoff_target, s.pos, s.vel, cfg)
        if s.mode == "LAND":
            return hold_acceleration(self._hold, s.pos, s.vel, cfg, descend=cfg.land_speed)
        if s.mode == cfg.offboard_mode and not self._offboard_hold and self._sp is not None:
            self._turn(self._sp)
            return tracking_acceleration(self._sp, s.pos, s.vel, cfg)
        if s.landed:
            return np.zeros(3)
        return hold_acceleration(self._hold, s.pos, s.vel, cfg)

    def _turn(self, sp: Setpoint) -> None:
        s = self.state
        if math.isfinite(sp.yaw):
            err = (sp.yaw - s.yaw + math.pi) % (2 * math.pi) - math.pi
            s.yaw_rate = max(-YAW_RATE_MAX, min(YAW_RATE_MAX, 2.0 * err))
        elif math.isfinite(sp.yaw_rate):
            s.yaw_rate = max(-YAW_RATE_MAX, min(YAW_RATE_MAX, sp.yaw_rate))
        else:
            s.yaw_rate = 0.0

    def _attitude(self, a, dt: float) -> None:
        """Roll and pitch of the thrust that gives the horizontal acceleration ``a`` at this yaw."""
        s = self.state
        if s.mode != self.cfg.offboard_mode or self._offboard_hold:
            s.yaw_rate = 0.0
        s.yaw = (s.yaw + s.yaw_rate * dt + math.pi) % (2 * math.pi) - math.pi
        fwd, right, _ = yaw_matrix(s.yaw).T @ a
        s.pitch, s.roll = -math.atan2(fwd, GRAVITY), math.atan2(right, GRAVITY)

    def _set(self, mode: str) -> None:
        if mode != self.state.mode:
            self._event(f"mode {self.state.mode} -> {mode}")
        self.state.mode = mode
        self._offboard_hold = mode == self.cfg.offboard_mode and not self.stream_fresh()

    def _event(self, what: str) -> None:
        self.events.append((self.state.t, what))

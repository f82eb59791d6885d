"""What an offboard setpoint asks for, in NED, and the safe setpoint that replaces it (pure functions).

NED conventions (docs/mavlink.md): the local frame is the autopilot's
``LOCAL_POSITION_NED`` frame: x north, y east, z **down** (an altitude of 10 m
is z = −10), in metres, m/s and m/s²; yaw is from north towards east, in
radians (``ATTITUDE.yaw``).

Which setpoints are filtered (``SET_POSITION_TARGET_LOCAL_NED`` and
``SET_POSITION_TARGET_GLOBAL_INT``), by their ``type_mask``:

* **velocity**: position ignored, velocity used, acceleration ignored;
* **acceleration**: position and velocity ignored, acceleration used;
* **position**: position used, velocity and acceleration ignored.

Other motion commands (``SET_ATTITUDE_TARGET``, ``SET_ACTUATOR_CONTROL_TARGET``,
``MANUAL_CONTROL``, ``RC_CHANNELS_OVERRIDE``, ``TRAJECTORY_REPRESENTATION_*``, …:
:data:`UNFILTERED_CONTROL_TYPES`) are
refused (``unfiltered_control``). Anything else (some axes of a vector used and others not, force setpoints,
position with velocity feed-forward, nothing translational at all, a bit
``POSITION_TARGET_TYPEMASK`` does not define), a frame
not listed below, a non-finite field anywhere in the message, or a value out of
:class:`Limits` is **refused**: :class:`SetpointRefused` names why, and the bridge
forwards nothing of it (it holds instead). Yaw and yaw-rate fields pass as they are.

Frames (``coordinate_frame``), as ArduPilot and PX4 read them:

* ``MAV_FRAME_LOCAL_NED`` (1): position in the local frame, velocity and acceleration in NED;
* ``MAV_FRAME_LOCAL_OFFSET_NED`` (7): position relative to the vehicle, in NED axes; velocity and acceleration in NED;
* ``MAV_FRAME_BODY_NED`` (8), ``MAV_FRAME_BODY_OFFSET_NED`` (9), ``MAV_FRAME_BODY_FRD`` (12): the
  heading frame: position relative to the vehicle and velocity/acceleration, x forward, y right (rotated
  by the vehicle's yaw from ``ATTITUDE``), z down;
* ``SET_POSITION_TARGET_GLOBAL_INT`` in ``MAV_FRAME_GLOBAL_INT`` (5, altitude above mean sea level) or
  ``MAV_FRAME_GLOBAL_RELATIVE_ALT_INT`` (6, altitude above home), also frames 0 and 3: latitude and longitude
  converted to the local frame through ``HOME_POSITION`` (a flat earth around home: an error under 1 cm
  within 1 km); velocity and acceleration are NED.

The safe setpoint is a message of the same type, frame and ``type_mask`` with only
the filtered vector changed (converted back into the original frame); every other
field is the original's. A position setpoint is always replaced and becomes a velocity
setpoint (``type_mask``: position ignored, velocity used; yaw bits kept): forwarded as
it is, the autopilot's own position controller would fly it at its own speed.

Addressing (:func:`addressed`): a setpoint is decided against this vehicle's state, so
one for another system is refused (``wrong_target``), and a broadcast (``target_system``
0) is refused when the autopilot link has several vehicles (``broadcast``) and otherwise
goes out addressed to this vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rta_mavlink.mavlink_io import encode_payload, frame, mavlink

POS_BITS = 0b000000111
VEL_BITS = 0b000111000
ACC_BITS = 0b111000000
FORCE_BIT = 512
YAW_IGNORE = 1024
YAW_RATE_IGNORE = 2048
# every bit POSITION_TARGET_TYPEMASK defines; above them PX4 read 0x1000 / 0x2000 / 0x3000 / 0x4000 as take-off,
# land, loiter and idle setpoints (its old setpoint types): a mask with any other bit is refused
KNOWN_MASK_BITS = POS_BITS | 0b000111000 | 0b111000000 | 512 | YAW_IGNORE | YAW_RATE_IGNORE

LOCAL_TYPE = "SET_POSITION_TARGET_LOCAL_NED"
GLOBAL_TYPE = "SET_POSITION_TARGET_GLOBAL_INT"
# Offboard messages that command the vehicle's motion some other way: the service cannot check them, so
# they are refused (never forwarded; the bridge holds), not passed through unchecked.
UNFILTERED_CONTROL_TYPES = ("SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET", "MANUAL_CONTROL",
                            "RC_CHANNELS_OVERRIDE", "MANUAL_SETPOINT",
                            # PX4's avoidance interface: trajectories its AUTO modes fly
                            "TRAJECTORY_REPRESENTATION_WAYPOINTS", "TRAJECTORY_REPRESENTATION_BEZIER")
FILTERED_TYPES = (LOCAL_TYPE, GLOBAL_TYPE, *UNFILTERED_CONTROL_TYPES)  # every type the bridge decides on

FRAME_LOCAL_NED = 1
FRAME_LOCAL_OFFSET_NED = 7
HEADING_FRAMES = (8, 9, 12)  # BODY_NED, BODY_OFFSET_NED, BODY_FRD
LOCAL_FRAMES = (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, *HEADING_FRAMES)
GLOBAL_FRAMES = {0: "amsl", 5: "amsl", 3: "relative", 6: "relative"}

EARTH_RADIUS = 6378137.0  # WGS-84 equatorial radius [m]

VELOCITY, ACCELERATION, POSITION = "velocity", "acceleration", "position"
# A hold: velocity used (zero), position and acceleration ignored, yaw ignored, yaw rate used (zero)
HOLD_MASK = POS_BITS | ACC_BITS | YAW_IGNORE


class SetpointRefused(ValueError):
    """A setpoint the bridge never forwards; ``reason`` is a short code, the message says what to send."""

    def __init__(self, reason: str, message: str):
        super().__init__(f"{reason}: {message}")
        self.reason = reason


@dataclass(frozen=True)
class Limits:
    """The largest setpoint accepted at all (beyond: refused, not filtered)."""

    speed: float = 50.0  # |v| per axis [m/s]
    accel: float = 50.0  # |a| per axis [m/s²]
    distance: float = 100_000.0  # |position| per axis in the local frame [m]


@dataclass(frozen=True)
class Home:
    """``HOME_POSITION``: where the local frame is on the earth."""

    lat: float  # [deg]
    lon: float  # [deg]
    alt: float  # [m] above mean sea level
    local: tuple[float, float, float]  # home in the local NED frame [m]


@dataclass(frozen=True)
class Setpoint:
    """A checked offboard setpoint: ``vector`` is the velocity, acceleration or position target in local NED."""

    kind: str
    vector: np.ndarray
    msg: object  # the original pymavlink message
    yaw: float  # the vehicle yaw the frame conversion used [rad]


def _usage(mask: int, bits: int, what: str) -> bool:
    """True if the vector is used, False if ignored; refused when only some of its axes are."""
    if mask & bits == 0:
        return True
    if mask & bits == bits:
        return False
    raise SetpointRefused("partial_mask", f"type_mask {mask:#06x} uses some {what} axes and ignores others: "
                                          f"send all three {what} axes")


def kind_of(mask: int) -> str:
    """``velocity``, ``acceleration`` or ``position`` from a ``type_mask`` (refused otherwise)."""
    if mask & ~KNOWN_MASK_BITS:
        raise SetpointRefused("unknown_mask_bits", f"type_mask {mask:#06x} sets bits {mask & ~KNOWN_MASK_BITS:#06x} "
                                                   "that MAVLink does not define (PX4 read 0x1000-0x4000 as take-off, "
                                                   "land, loiter, idle): send only the defined bits")
    if mask & FORCE_BIT:
        raise SetpointRefused("force", f"type_mask {mask:#06x} sets FORCE: force setpoints are not filtered")
    pos, vel, acc = _usage(mask, POS_BITS, "position"), _usage(mask, VEL_BITS, "velocity"), _usage(mask, ACC_BITS, "acceleration")
    if pos and not vel and not acc:
        return POSITION
    if vel and not pos and not acc:
        return VELOCITY
    if acc and not pos and not vel:
        return ACCELERATION
    raise SetpointRefused("mixed_mask", f"type_mask {mask:#06x} uses {'position ' if pos else ''}"
                                        f"{'velocity ' if vel else ''}{'acceleration' if acc else ''} ".replace("  ", " ")
                          + "at once (or nothing): send a pure velocity, acceleration or position setpoint")


def rotate(v, yaw: float) -> np.ndarray:
    """A heading-frame vector (forward, right, down) in NED: rotated by ``yaw`` about down."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]], dtype=np.float64)


def _finite_fields(msg) -> None:
    for name in msg.get_fieldnames():
        val = getattr(msg, name)
        if isinstance(val, float) and not math.isfinite(val):
            raise SetpointRefused("nonfinite", f"{msg.get_type()}.{name} is {val!r}: every field must be finite")


def _in_range(kind: str, vec: np.ndarray, limits: Limits) -> None:
    bound = {VELOCITY: limits.speed, ACCELERATION: limits.accel, POSITION: limits.distance}[kind]
    if not np.all(np.abs(vec) <= bound):
        raise SetpointRefused("out_of_range", f"{kind} setpoint {vec.tolist()} exceeds ±{bound} per axis")


def _vector_fields(msg, kind: str) -> np.ndarray:
    if kind == VELOCITY:
        return np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
    if kind == ACCELERATION:
        return np.array([msg.afx, msg.afy, msg.afz], dtype=np.float64)
    return np.array([msg.x, msg.y, msg.z], dtype=np.float64)


def global_to_local(lat: float, lon: float, alt: float, alt_kind: str, home: Home) -> np.ndarray:
    """A geodetic point in the local NED frame (flat earth around home)."""
    lat0 = math.radians(home.lat)
    n = math.radians(lat - home.lat) * EARTH_RADIUS
    e = math.radians(lon - home.lon) * EARTH_RADIUS * math.cos(lat0)
    up = alt - home.alt if alt_kind == "amsl" else alt
    return np.array([home.local[0] + n, home.local[1] + e, home.local[2] - up], dtype=np.float64)


def parse(msg, position: np.ndarray, yaw: float | None, home: Home | None, limits: Limits = Limits()) -> Setpoint:
    """The setpoint ``msg`` asks for, in local NED, given the vehicle's ``position`` and ``yaw`` (None:
    unknown; a heading frame is then refused) and ``home`` (None: unknown; a global setpoint is then refused)."""
    kind_label = msg.get_type()
    if kind_label in UNFILTERED_CONTROL_TYPES:
        raise SetpointRefused("unfiltered_control", f"{kind_label} commands the vehicle without the RTA's check: "
                                                    f"send {LOCAL_TYPE} or {GLOBAL_TYPE} setpoints instead")
    _finite_fields(msg)
    kind = kind_of(int(msg.type_mask))
    frame = int(msg.coordinate_frame)
    if kind_label == LOCAL_TYPE:
        if frame not in LOCAL_FRAMES:
            raise SetpointRefused("wrong_frame", f"{LOCAL_TYPE} in frame {frame}: send it in LOCAL_NED (1), "
                                                 "LOCAL_OFFSET_NED (7), BODY_NED (8), BODY_OFFSET_NED (9) or BODY_FRD (12)")
        raw = _vector_fields(msg, kind)
        _in_range(kind, raw, limits)
        heading = frame in HEADING_FRAMES
        if heading and yaw is None:
            raise SetpointRefused("no_attitude", f"frame {frame} is the heading frame and no fresh ATTITUDE gives the yaw")
        vec = rotate(raw, yaw) if heading else raw
        if kind == POSITION and frame != FRAME_LOCAL_NED:
            vec = np.asarray(position, np.float64) + vec
        return Setpoint(kind, vec, msg, 0.0 if yaw is None else float(yaw))
    if kind_label == GLOBAL_TYPE:
        if frame not in GLOBAL_FRAMES:
            raise SetpointRefused("wrong_frame", f"{GLOBAL_TYPE} in frame {frame}: send it in GLOBAL_INT (5) or "
                                                 "GLOBAL_RELATIVE_ALT_INT (6)")
        if kind == POSITION:
            lat, lon = msg.lat_int * 1e-7, msg.lon_int * 1e-7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                raise SetpointRefused("out_of_range", f"latitude {lat}, longitude {lon} are not on the earth")
            if home is None:
                raise SetpointRefused("no_home", "a global position setpoint needs HOME_POSITION, which the vehicle has not sent")
            vec = global_to_local(lat, lon, float(msg.alt), GLOBAL_FRAMES[frame], home)
            _in_range(kind, vec, limits)
        else:
            vec = _vector_fields(msg, kind)
            _in_range(kind, vec, limits)
        return Setpoint(kind, vec, msg, 0.0 if yaw is None else float(yaw))
    raise SetpointRefused("not_a_setpoint", f"{kind_label} is not a filtered setpoint")


def _frame_vector(sp: Setpoint, vec_ned: np.ndarray) -> np.ndarray:
    """``vec_ned`` (a velocity or acceleration) in the setpoint's own frame."""
    if sp.msg.get_type() == LOCAL_TYPE and int(sp.msg.coordinate_frame) in HEADING_FRAMES:
        return rotate(vec_ned, -sp.yaw)
    return np.asarray(vec_ned, np.float64)


def _copy(msg, **changes):
    """A message of ``msg``'s type with ``changes`` applied to its fields."""
    fields = {name: getattr(msg, name) for name in msg.get_fieldnames()}
    fields.update(changes)
    return type(msg)(**fields)


def safe_message(sp: Setpoint, kind: str, vec_ned: np.ndarray):
    """The safe setpoint: ``sp``'s message with its ``kind`` vector (velocity or acceleration, NED)
    replaced by ``vec_ned`` in the original frame; a position setpoint becomes a velocity one."""
    v = _frame_vector(sp, vec_ned)
    if kind == ACCELERATION:
        return _copy(sp.msg, afx=float(v[0]), afy=float(v[1]), afz=float(v[2]))
    mask = int(sp.msg.type_mask)
    if sp.kind == POSITION:  # replaced: position ignored, velocity used; the yaw bits are the original's
        mask = (mask | POS_BITS | ACC_BITS) & ~VEL_BITS
    return _copy(sp.msg, type_mask=mask, vx=float(v[0]), vy=float(v[1]), vz=float(v[2]))


def addressed(msg, vehicle: int | None, others: bool):
    """``msg`` (a setpoint) as it may go to this vehicle, or refused: a setpoint is decided against **this**
    vehicle's state, so it must reach this vehicle only.

    * ``target_system`` this vehicle's (``vehicle``), or no vehicle heard yet (then no state is fresh and the
      bridge holds anyway): ``msg`` itself;
    * ``0`` (broadcast, which every vehicle on the autopilot link would fly): refused (``broadcast``) when
      ``others`` (another vehicle has been heard on that link); otherwise the same setpoint **addressed to
      this vehicle** (same header, payload and component; only ``target_system`` changed), so a vehicle
      that joins the link later never flies it;
    * another system: refused (``wrong_target``)."""
    if "target_system" not in msg.get_fieldnames():
        return msg  # MANUAL_CONTROL (its field is ``target``): refused by :func:`parse` whatever its address
    target = int(msg.target_system)
    if vehicle is None or target == vehicle:
        return msg
    if target != 0:
        raise SetpointRefused("wrong_target", f"{msg.get_type()} is addressed to system {target}; this bridge "
                                              f"filters for system {vehicle} only")
    if others:
        raise SetpointRefused("broadcast", f"{msg.get_type()} is addressed to every system (0) and the autopilot "
                                           f"link has several vehicles: address it to system {vehicle}")
    out = _copy(msg, target_system=int(vehicle))
    payload = encode_payload(out)  # packing sets the header: the sender's is put back after
    hdr = msg.get_header()
    out._header = hdr  # as it arrived (sequence, sender), so it is forwarded with its sender's header
    out._msgbuf = bytearray(frame(type(msg).id, hdr.seq, hdr.srcSystem, hdr.srcComponent, payload, type(msg).crc_extra))
    return out


def hold_message(target_system: int, target_component: int, time_boot_ms: int = 0):
    """The hold: zero velocity in LOCAL_NED, zero yaw rate (the vehicle brakes within its own limits)."""
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, FRAME_LOCAL_NED, HOLD_MASK,
        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

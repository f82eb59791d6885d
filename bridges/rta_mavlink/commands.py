"""Which offboard commands reach the autopilot: the bridge's command policy (pure functions).

A command can move the vehicle without a single setpoint: ``MAV_CMD_DO_REPOSITION``
or ``MAV_CMD_NAV_WAYPOINT`` fly the autopilot's own path, ``MAV_CMD_MISSION_START``
or a switch to AUTO flies the uploaded mission, ``MAV_CMD_DO_CHANGE_SPEED`` changes
how fast. None of that is decided by the RTA service, so it must not pass unchecked.
The policy is an **allowlist** (fail closed: a command this module does not list, or
one the dialect does not know, is refused):

* passed unchanged: disarming and arming (not forced; arming only in a mode that does
  not fly on its own: not PX4 AUTO.* but HOLD, not ArduPilot AUTO, RTL, …), requests for
  messages and information, message intervals, calibration and storage, camera, gimbal,
  video, logging, payload and yaw-only commands (:data:`PASSED`: none of them translates
  the vehicle);
* checked: ``MAV_CMD_DO_SET_MODE`` and ``SET_MODE`` pass only into a mode whose motion
  is the bridge's setpoints or a stop (:func:`mode_refusal`: PX4 OFFBOARD and HOLD,
  ArduPilot GUIDED, LOITER and BRAKE; the autopilot's kind from its HEARTBEAT);
  ``MAV_CMD_NAV_TAKEOFF`` (``COMMAND_LONG``) passes only straight up to a target inside
  the static safe set (:func:`takeoff_target`);
* ``PARAM_SET`` / ``PARAM_EXT_SET`` of a parameter the RTA's model of the autopilot stands
  on (:data:`MODEL_PARAMS`: velocity gains, acceleration, tilt and thrust bounds, offboard loss,
  fence, estimator, sensors) refused; other parameters pass;
* refused unless opted in (``pass_estimates``): external estimates and sensor data the
  autopilot fuses into its position, velocity or height (:data:`ESTIMATE_TYPES`: vision,
  mocap, odometry, ``GPS_INPUT``, RTK corrections, flow, range, HIL);
* refused, everything else, and every message id the dialect does not know (it could
  command anything: PX4's ``SET_VELOCITY_LIMITS``, 354, is not in ``ardupilotmega``);
  among them, by name, every ``MAV_CMD_NAV_*`` command, :data:`MOTION`,
  ``MISSION_SET_CURRENT``, ``MISSION_ITEM(_INT)`` with ``current`` 2 or 3 (ArduPilot's
  guided go-to and altitude change; a mission upload passes) and ``SET_GPS_GLOBAL_ORIGIN``
  (it would move the local frame, and with it the state, under the fence).

A refused command is never forwarded: the sender gets a ``COMMAND_ACK`` with
``MAV_RESULT_DENIED`` (a mission item a ``MISSION_ACK`` ``MAV_MISSION_DENIED``:
:func:`denied_reply`) and both sides a ``STATUSTEXT``. The vehicle
keeps flying its (filtered) setpoint stream: a refused command changes nothing on
board, so it needs no hold. The policy holds whether or not the bridge is engaged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from rta_mavlink.mavlink_io import mavlink
from rta_mavlink.setpoints import Home

COMMAND_TYPES = ("COMMAND_LONG", "COMMAND_INT")
# MISSION_ITEM(_INT) for ArduPilot's guided go-to (current = 2) and altitude change (current = 3)
MISSION_ITEM_TYPES = ("MISSION_ITEM", "MISSION_ITEM_INT")
# types the policy decides on besides estimates, parameters and unknown ids (policed); SET_GPS_GLOBAL_ORIGIN
# moves the local frame under the fence (refused)
POLICED_TYPES = (*COMMAND_TYPES, *MISSION_ITEM_TYPES, "SET_MODE", "MISSION_SET_CURRENT", "SET_GPS_GLOBAL_ORIGIN")
UNKNOWN_PREFIX = "UNKNOWN_"  # pymavlink's type for a message id its dialect does not know
# What the autopilot fuses into its position, velocity or height estimate: from the offboard side they would move
# the vehicle's own idea of where it is (and the state the RTA decides with) under the fence. Refused unless the
# bridge is told they come from a trusted source (BridgeOptions.pass_estimates: a VIO or mocap companion).
ESTIMATE_TYPES = ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "VICON_POSITION_ESTIMATE",
                  "GLOBAL_VISION_POSITION_ESTIMATE", "ODOMETRY", "ATT_POS_MOCAP", "GPS_INPUT", "GPS_RTCM_DATA",
                  "GPS_INJECT_DATA", "OPTICAL_FLOW", "DISTANCE_SENSOR", "HIL_STATE", "HIL_STATE_QUATERNION",
                  "HIL_SENSOR", "HIL_GPS", "HIL_OPTICAL_FLOW")


# Parameters the RTA's model of the autopilot stands on (its velocity-tracking gain k_v, its acceleration and tilt
# bounds, the offboard-loss behaviour, the autopilot's own fence and estimator): set from the offboard side they
# would make every decision wrong for the vehicle that flies it. Names and name prefixes, PX4 and ArduPilot.
MODEL_PARAMS = ("MPC_XY_VEL_P_ACC", "MPC_Z_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_Z_VEL_I_ACC", "MPC_XY_VEL_D_ACC",
                "MPC_Z_VEL_D_ACC", "MPC_ACC_", "MPC_JERK_", "MPC_TILTMAX_", "MPC_THR_", "COM_OF_LOSS_T", "COM_OBL_",
                "GF_", "EKF2_", "SENS_", "CAL_", "PSC_", "WPNAV_", "ANGLE_MAX", "GUID_", "FENCE_", "ATC_", "EK2_",
                "EK3_", "AHRS_", "INS_", "COMPASS_", "MOT_")
PARAM_SET_TYPES = ("PARAM_SET", "PARAM_EXT_SET")


def policed(kind: str) -> bool:
    """Whether a message of type ``kind`` from the offboard side goes through :func:`check`."""
    return (kind in POLICED_TYPES or kind in ESTIMATE_TYPES or kind in PARAM_SET_TYPES
            or kind.startswith(UNKNOWN_PREFIX))


def _param_name(raw) -> str:
    if isinstance(raw, (bytes, bytearray)):
        raw = raw.decode("utf-8", "replace")
    return str(raw).split("\x00", 1)[0].strip().upper()


GUIDED_GOTO, GUIDED_ALTITUDE = 2, 3  # MISSION_ITEM.current values ArduPilot flies at once in GUIDED
FORCE_MAGIC = (21196.0, 2989.0)  # COMPONENT_ARM_DISARM param2: force (dis)arm in flight / force arm past checks

M = mavlink
# Commands that do not translate the vehicle: passed as they are.
PASSED = frozenset({
    M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_RUN_PREARM_CHECKS, M.MAV_CMD_ARM_AUTHORIZATION_REQUEST,
    M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_GET_MESSAGE_INTERVAL,
    M.MAV_CMD_GET_HOME_POSITION, M.MAV_CMD_REQUEST_PROTOCOL_VERSION, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    M.MAV_CMD_REQUEST_CAMERA_INFORMATION, M.MAV_CMD_REQUEST_CAMERA_SETTINGS, M.MAV_CMD_REQUEST_STORAGE_INFORMATION,
    M.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS, M.MAV_CMD_REQUEST_FLIGHT_INFORMATION,
    M.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION, M.MAV_CMD_REQUEST_VIDEO_STREAM_STATUS,
    M.MAV_CMD_PREFLIGHT_CALIBRATION, M.MAV_CMD_PREFLIGHT_STORAGE,
    M.MAV_CMD_RESET_CAMERA_SETTINGS, M.MAV_CMD_SET_CAMERA_MODE, M.MAV_CMD_SET_CAMERA_ZOOM, M.MAV_CMD_SET_CAMERA_FOCUS,
    M.MAV_CMD_SET_CAMERA_SOURCE, M.MAV_CMD_SET_STORAGE_USAGE, M.MAV_CMD_IMAGE_START_CAPTURE, M.MAV_CMD_IMAGE_STOP_CAPTURE,
    M.MAV_CMD_REQUEST_CAMERA_IMAGE_CAPTURE, M.MAV_CMD_CAMERA_TRACK_POINT, M.MAV_CMD_CAMERA_TRACK_RECTANGLE,
    M.MAV_CMD_CAMERA_STOP_TRACKING, M.MAV_CMD_VIDEO_START_CAPTURE, M.MAV_CMD_VIDEO_STOP_CAPTURE,
    M.MAV_CMD_VIDEO_START_STREAMING, M.MAV_CMD_VIDEO_STOP_STREAMING, M.MAV_CMD_LOGGING_START, M.MAV_CMD_LOGGING_STOP,
    M.MAV_CMD_DO_CONTROL_VIDEO, M.MAV_CMD_DO_DIGICAM_CONFIGURE, M.MAV_CMD_DO_DIGICAM_CONTROL,
    M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, M.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, M.MAV_CMD_DO_TRIGGER_CONTROL,
    M.MAV_CMD_DO_MOUNT_CONFIGURE, M.MAV_CMD_DO_MOUNT_CONTROL, M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
    M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, M.MAV_CMD_DO_GRIPPER, M.MAV_CMD_DO_WINCH,
    # yaw only (the setpoints' yaw fields pass as they are too)
    M.MAV_CMD_CONDITION_YAW, M.MAV_CMD_DO_SET_ROI, M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_DO_SET_ROI_NONE,
    M.MAV_CMD_DO_SET_ROI_SYSID, M.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET,
})
# Commands that move the vehicle on the autopilot's own guidance, refused by name (so the reason says so);
# every MAV_CMD_NAV_* command (but a checked take-off) is refused the same way.
MOTION = frozenset({
    M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_DO_CHANGE_ALTITUDE, M.MAV_CMD_DO_ORBIT,
    M.MAV_CMD_DO_FIGURE_EIGHT, M.MAV_CMD_DO_FOLLOW, M.MAV_CMD_DO_FOLLOW_REPOSITION, M.MAV_CMD_DO_JUMP,
    M.MAV_CMD_DO_JUMP_TAG, M.MAV_CMD_DO_SET_MISSION_CURRENT, M.MAV_CMD_DO_PAUSE_CONTINUE, M.MAV_CMD_DO_GO_AROUND,
    M.MAV_CMD_DO_LAND_START, M.MAV_CMD_DO_RETURN_PATH_START, M.MAV_CMD_DO_RALLY_LAND, M.MAV_CMD_DO_SET_REVERSE,
    M.MAV_CMD_DO_GUIDED_MASTER, M.MAV_CMD_DO_GUIDED_LIMITS, M.MAV_CMD_DO_MOTOR_TEST, M.MAV_CMD_DO_SET_ACTUATOR,
    M.MAV_CMD_DO_SET_SERVO, M.MAV_CMD_DO_REPEAT_SERVO, M.MAV_CMD_DO_FLIGHTTERMINATION, M.MAV_CMD_DO_PARACHUTE,
    M.MAV_CMD_DO_ENGINE_CONTROL, M.MAV_CMD_DO_AUX_FUNCTION, M.MAV_CMD_DO_SEND_SCRIPT_MESSAGE,
    M.MAV_CMD_DO_SET_STANDARD_MODE, M.MAV_CMD_DO_VTOL_TRANSITION, M.MAV_CMD_DO_INVERTED_FLIGHT,
    M.MAV_CMD_DO_AUTOTUNE_ENABLE, M.MAV_CMD_MISSION_START, M.MAV_CMD_OVERRIDE_GOTO, M.MAV_CMD_ACTUATOR_TEST,
    M.MAV_CMD_GUIDED_CHANGE_SPEED, M.MAV_CMD_GUIDED_CHANGE_ALTITUDE, M.MAV_CMD_GUIDED_CHANGE_HEADING,
    M.MAV_CMD_EXTERNAL_POSITION_ESTIMATE, M.MAV_CMD_SET_GUIDED_SUBMODE_CIRCLE, M.MAV_CMD_SOLO_BTN_FLY_CLICK,
    M.MAV_CMD_SOLO_BTN_FLY_HOLD, M.MAV_CMD_SOLO_BTN_PAUSE_CLICK, M.MAV_CMD_SCRIPTING, M.MAV_CMD_DO_SET_GLOBAL_ORIGIN,
    M.MAV_CMD_DO_SET_SYS_CMP_ID, M.MAV_CMD_SET_EKF_SOURCE_SET, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN,
})

# Modes whose motion is the bridge's setpoint stream or a stop.
PX4_MODES = {(6, 0): "OFFBOARD", (4, 3): "HOLD"}  # (main, sub) of px4_custom_mode.h; AUTO.LOITER is HOLD
ARDUPILOT_MODES = {4: "GUIDED", 5: "LOITER", 17: "BRAKE"}  # ArduCopter custom_mode numbers
# ArduCopter modes that fly on their own once armed: AUTO, RTL, CIRCLE, LAND, FLIP, THROW, AVOID_ADSB,
# SMART_RTL, FOLLOW, ZIGZAG, AUTO_RTL (PX4: every AUTO mode but LOITER, see _flies_on_its_own)
ARDUPILOT_SELF_FLYING = frozenset({3, 6, 7, 9, 14, 18, 19, 21, 23, 24, 27})


class CommandRefused(ValueError):
    """A command the bridge never forwards; ``reason`` is a short code, the message says why."""

    def __init__(self, reason: str, message: str):
        super().__init__(f"{reason}: {message}")
        self.reason = reason


@dataclass(frozen=True)
class Vehicle:
    """What the policy knows of the vehicle when a command arrives."""

    system: int | None  # its system id (None: no autopilot heard yet)
    autopilot: int | None  # HEARTBEAT.autopilot (MAV_AUTOPILOT_PX4, _ARDUPILOTMEGA; None: no heartbeat)
    others: bool  # another vehicle is on the autopilot link
    position: np.ndarray | None  # fresh local NED position (None: stale)
    home: Home | None
    path_check: Callable[[np.ndarray, np.ndarray], str | None] | None  # the static safe set (geometry.py)
    n_vehicles: int = 1  # vehicles in the service's scenario
    custom_mode: int | None = None  # HEARTBEAT.custom_mode: the mode it is in now (None: no heartbeat)


def command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(int(command))
    return entry.name if entry is not None else f"MAV_CMD {int(command)}"


def _addressed_to_this(msg, vehicle: Vehicle, what: str) -> None:
    """A command checked against this vehicle's state must be addressed to it (0: only if it is alone)."""
    target = int(msg.target_system)
    if vehicle.system is None:
        raise CommandRefused("no_vehicle", f"{what} needs the vehicle's HEARTBEAT first")
    if target == 0 and vehicle.others:
        raise CommandRefused("broadcast", f"{what} is addressed to every system and the autopilot link has several "
                                          f"vehicles: address it to system {vehicle.system}")
    if target not in (0, vehicle.system):
        raise CommandRefused("wrong_target", f"{what} is addressed to system {target}; this bridge checks system "
                                             f"{vehicle.system} only")


def mode_refusal(base_mode: int, custom_mode: int, vehicle: Vehicle, what: str = "DO_SET_MODE") -> None:
    """Refuses (raises) a mode change unless into a mode of the allowed tables for this autopilot."""
    if not int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        raise CommandRefused("motion_mode", f"{what} base mode {int(base_mode)} without a custom mode: the base "
                                            "mode's AUTO/GUIDED flags are not checked; send the autopilot's custom mode")
    custom = int(custom_mode)
    if vehicle.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
        if (main, sub) in PX4_MODES:
            return
        raise CommandRefused("motion_mode", f"{what} into PX4 mode {main}.{sub}: only OFFBOARD (6) and HOLD (4.3) "
                                            "pass the bridge (the others fly without the RTA's check)")
    if vehicle.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        if custom in ARDUPILOT_MODES:
            return
        raise CommandRefused("motion_mode", f"{what} into ArduPilot mode {custom}: only GUIDED (4), LOITER (5) and "
                                            "BRAKE (17) pass the bridge (the others fly without the RTA's check)")
    raise CommandRefused("unknown_autopilot", f"{what}: the autopilot's kind ({vehicle.autopilot}) is not PX4 or "
                                              "ArduPilot, so its mode numbers cannot be checked")


def _flies_on_its_own(vehicle: Vehicle) -> str | None:
    """Why arming now would fly the vehicle without a setpoint (its current mode), or None."""
    custom = vehicle.custom_mode
    if custom is None or vehicle.autopilot not in (mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA):
        return f"the vehicle's mode is not known (autopilot {vehicle.autopilot}, mode {custom})"
    if vehicle.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
        return f"PX4 mode AUTO.{sub} flies on its own once armed" if main == 4 and sub != 3 else None
    return f"ArduPilot mode {custom} flies on its own once armed" if custom in ARDUPILOT_SELF_FLYING else None


def takeoff_target(msg, vehicle: Vehicle) -> np.ndarray:
    """The local NED point a ``COMMAND_LONG`` take-off climbs to; refused unless straight up into the static
    safe set (PX4: param7 AMSL, param5/6 NaN; ArduPilot: param7 above home)."""
    if msg.get_type() != "COMMAND_LONG":
        raise CommandRefused("takeoff_unchecked", "MAV_CMD_NAV_TAKEOFF in COMMAND_INT: send it as COMMAND_LONG")
    if vehicle.n_vehicles > 1:
        raise CommandRefused("takeoff_unchecked", "a take-off's climb is checked against the static safe set only, "
                                                  "not the separation from the other vehicles: take off without the bridge")
    if vehicle.position is None or vehicle.home is None or vehicle.path_check is None:
        raise CommandRefused("takeoff_unchecked", "a take-off needs the fresh position, HOME_POSITION and the safe set")
    alt = float(msg.param7)
    if not math.isfinite(alt):
        raise CommandRefused("takeoff_unchecked", "take-off altitude (param7) not given: the autopilot's default "
                                                  "is unknown to the bridge; give the altitude")
    home = vehicle.home
    if vehicle.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        if math.isfinite(msg.param5) or math.isfinite(msg.param6):
            raise CommandRefused("motion_command", "a PX4 take-off to a latitude/longitude flies there: "
                                                   "leave param5 and param6 NaN")
        d = home.local[2] - (alt - home.alt)
    elif vehicle.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        d = home.local[2] - alt
    else:
        raise CommandRefused("unknown_autopilot", "take-off: the autopilot's kind is not PX4 or ArduPilot")
    p = np.asarray(vehicle.position, np.float64)
    target = np.array([p[0], p[1], d], dtype=np.float64)
    # the climb is vertical and the fence and keep-outs are vertical prisms: the target point decides
    why = vehicle.path_check(target, target)
    if why is not None:
        raise CommandRefused("takeoff_unsafe", f"take-off to {alt:g} m: its target is {why}")
    return target


def check(msg, vehicle: Vehicle, pass_estimates: bool = False) -> None:
    """Returns when ``msg`` (a message :func:`policed` names) may be forwarded; raises :class:`CommandRefused`.
    ``pass_estimates``: :data:`ESTIMATE_TYPES` pass (an explicit opt-in for a trusted estimate source)."""
    kind = msg.get_type()
    if kind in PARAM_SET_TYPES:
        name = _param_name(msg.param_id)
        if any(name == p or (p.endswith("_") and name.startswith(p)) for p in MODEL_PARAMS):
            raise CommandRefused("model_parameter", f"{kind} {name}: the RTA's model of the autopilot (k_v, its "
                                                    "acceleration and tilt bounds, offboard loss, fence, estimator) "
                                                    "stands on it; set it on the autopilot's own link")
        return
    if kind in ESTIMATE_TYPES:
        if pass_estimates:
            return
        raise CommandRefused("external_estimate", f"{kind} would move the autopilot's own estimate of where the "
                                                  "vehicle is; pass estimates only from a trusted source (pass_estimates)")
    if kind.startswith(UNKNOWN_PREFIX):
        raise CommandRefused("unknown_message", f"message id {kind[len(UNKNOWN_PREFIX):]} is not in the bridge's "
                                                "dialect (ardupilotmega, with common): what it commands cannot be told "
                                                "(e.g. PX4's SET_VELOCITY_LIMITS, 354)")
    if kind == "SET_MODE":
        _addressed_to_this(msg, vehicle, "SET_MODE")
        mode_refusal(msg.base_mode, msg.custom_mode, vehicle, "SET_MODE")
        return
    if kind == "MISSION_SET_CURRENT":
        raise CommandRefused("motion_command", "MISSION_SET_CURRENT moves the vehicle along its mission")
    if kind in MISSION_ITEM_TYPES:
        if int(msg.current) in (GUIDED_GOTO, GUIDED_ALTITUDE):
            raise CommandRefused("motion_command", f"{kind} with current={int(msg.current)} is ArduPilot's guided "
                                                   "go-to / altitude change: it flies the vehicle there at once")
        return  # a mission upload: flown only in AUTO or after MISSION_START, both refused
    if kind == "SET_GPS_GLOBAL_ORIGIN":
        raise CommandRefused("origin_change", "SET_GPS_GLOBAL_ORIGIN moves the local frame the fence and the state "
                                              "are in")
    command = int(msg.command)
    name = command_name(command)
    if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and float(msg.param2) in FORCE_MAGIC:
        raise CommandRefused("forced_arming", f"{name} forced (param2 {msg.param2:g}): a forced disarm in flight "
                                              "drops the vehicle, a forced arm skips the autopilot's checks")
    if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and float(msg.param1) != 0.0:
        _addressed_to_this(msg, vehicle, f"{name} (arm)")  # checked by this vehicle's mode: for it alone
        why = _flies_on_its_own(vehicle)  # arming in AUTO.TAKEOFF or a mission mode takes off by itself
        if why is not None:
            raise CommandRefused("motion_mode", f"{name} (arm): {why}; switch to OFFBOARD/GUIDED or HOLD first")
    if command in PASSED:
        return
    if command == mavlink.MAV_CMD_DO_SET_MODE:
        _addressed_to_this(msg, vehicle, name)
        # COMMAND_LONG and COMMAND_INT: param1 the base mode; param2 (and param3, PX4's sub mode) the custom mode
        p1, p2, p3 = msg.param1, msg.param2, msg.param3
        if not all(math.isfinite(p) for p in (p1, p2, p3)):
            raise CommandRefused("motion_mode", f"{name} with a non-finite mode")
        if vehicle.autopilot == mavlink.MAV_AUTOPILOT_PX4:
            custom = (int(p2) << 16) | (int(p3) << 24)
        else:
            custom = int(p2)
        mode_refusal(int(p1), custom, vehicle, name)
        return
    if command == mavlink.MAV_CMD_NAV_TAKEOFF:
        _addressed_to_this(msg, vehicle, name)
        takeoff_target(msg, vehicle)
        return
    if command in MOTION or name.startswith("MAV_CMD_NAV_") or name.startswith("MAV_CMD_CONDITION_"):
        raise CommandRefused("motion_command", f"{name} moves the vehicle without the RTA's check: fly it with "
                                               "SET_POSITION_TARGET_* setpoints")
    raise CommandRefused("unlisted_command", f"{name} is not on the bridge's list of commands that do not move the "
                                             "vehicle (docs/mavlink.md)")


def denied_reply(msg):
    """What tells the sender of a refused ``msg`` so: a ``COMMAND_ACK`` ``MAV_RESULT_DENIED`` for a command, a
    ``MISSION_ACK`` ``MAV_MISSION_DENIED`` for a mission item, None for the rest (they have no answer)."""
    if msg.get_type() in COMMAND_TYPES:
        return mavlink.MAVLink_command_ack_message(int(msg.command), mavlink.MAV_RESULT_DENIED, 0, 0,
                                                   msg.get_srcSystem(), msg.get_srcComponent())
    if msg.get_type() in MISSION_ITEM_TYPES:
        return mavlink.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                   mavlink.MAV_MISSION_DENIED, int(msg.mission_type))
    return None

"""Review: paths by which a motion command reached the autopilot without the RTA's check, each proven on real
pymavlink endpoints (free loopback UDP ports) and closed.

The bridge runs in-process with :func:`PassingService` as its decider: a service that passes every desired
command exactly as asked (status ok, not intervening, ``u == u_des``). That is the service under which the
bridge forwards the most; so whatever reaches the autopilot here, with the service's blessing or around it,
is what the bridge lets through. The other side of each promise (what must still pass) is tested beside it.
The pure parts (the command policy, the sample clock) are tested without processes at the end.
"""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest

from mavlink_bridge_procs import Peer, ScriptedDecider, free_udp_port
from rta_mavlink import geometry
from rta_mavlink import setpoints as S
from rta_mavlink.bridge import Bridge, BridgeOptions
from rta_mavlink.mavlink_io import LinkSpec, mavlink
from rta_service.service.client import FilterReply

OPTIONS = {"fence_box": [-20.0, 20.0, -20.0, 20.0], "alt_min": 1.0, "alt_max": 15.0, "keep_outs": [[8.0, 0.0, 2.0]],
           "speed_max": 5.0}
VEL = 0b110111000111  # velocity used; position, acceleration, yaw ignored
POS = 0b110111111000  # position used
HOME = (473977420, 85455940, 488000)  # lat, lon [1e-7 deg], alt [mm] AMSL; local (0, 0, 0)
M = mavlink


def _pass_exactly(asked, u_des):
    return FilterReply(seq=asked, u=np.asarray(u_des, np.float64).copy(), intervening=False, active=(), values={},
                       status="ok", fallback=None, latency_us=1.0, raw={})


def PassingService() -> ScriptedDecider:
    """A decider that passes every desired acceleration exactly (what a service does in the open)."""
    return ScriptedDecider(_pass_exactly, bound=5.0)


class Rig:
    """offboard Peer (245, 190) -> in-process bridge -> autopilot Peer (system 1, a PX4-like point mass)."""

    def __init__(self, x0=(-10.0, 10.0, -5.0, 0.0, 0.0, 0.0)):
        p_off, self.p_ap = free_udp_port(), free_udp_port()
        self.autopilot = Peer(f"udpout:127.0.0.1:{self.p_ap}", 1, 1, vehicle=True, x0=x0)
        self.offboard = Peer(f"udpin:127.0.0.1:{p_off}", 245, 190)
        opts = BridgeOptions(offboard=LinkSpec("offboard", f"udpout:127.0.0.1:{p_off}"),
                             autopilot=LinkSpec("autopilot", f"udpin:127.0.0.1:{self.p_ap}"), agent="uav1",
                             scenario_options=dict(OPTIONS))
        self.bridge = Bridge(opts, decider=PassingService(), path_check=geometry.path_checker(OPTIONS)).start()
        self.offboard.wait_for(lambda m: m.get_type() == "HEARTBEAT")  # the vehicle's, through the bridge
        self.offboard.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED")

    def close(self):
        self.bridge.stop()
        self.offboard.close()
        self.autopilot.close()


@pytest.fixture(scope="module")
def rig():
    r = Rig()
    # the vehicle's home (PX4 sends HOME_POSITION; the Peer does not on its own): local origin, 488 m AMSL
    r.autopilot.send(M.MAVLink_home_position_message(*HOME, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0))
    end = time.monotonic() + 5
    while r.bridge.state.home is None and time.monotonic() < end:
        time.sleep(0.01)
    assert r.bridge.state.home is not None
    yield r
    r.close()


def velocity(vx, target=1):
    return M.MAVLink_set_position_target_local_ned_message(0, target, 1, M.MAV_FRAME_LOCAL_NED, VEL, 0, 0, 0,
                                                           vx, 0, 0, 0, 0, 0, 0, 0)


def _moving(msgs):
    """Setpoints on the autopilot side other than the bridge's zero-velocity hold."""
    return [m for m in msgs if m.get_type() in (S.LOCAL_TYPE, S.GLOBAL_TYPE)
            and not (m.type_mask == S.HOLD_MASK and (m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0))]


# ---------------------------------------------------------------------------------------------- 1. broadcast
def test_a_broadcast_setpoint_reaches_only_this_vehicle(rig):
    """Defect: a setpoint addressed to system 0 skipped the target check and went out with target 0: every
    vehicle on the autopilot link flew a setpoint decided against this one vehicle's state."""
    since, end = time.monotonic(), time.monotonic() + 5
    while time.monotonic() < end and not [m for m in rig.autopilot.messages(S.LOCAL_TYPE, since)
                                          if abs(m.vx - 0.4) < 1e-6]:
        rig.offboard.send(velocity(0.4, target=0))  # (again while a loaded machine makes the state stale)
        time.sleep(0.02)
    got = rig.autopilot.wait_for(lambda m: m.get_type() == S.LOCAL_TYPE and abs(m.vx - 0.4) < 1e-6, 1)
    time.sleep(0.1)
    out = _moving(rig.autopilot.messages(since=since))
    assert out and {m.target_system for m in out} == {1}, "a broadcast setpoint went out addressed to every system"
    assert (got.get_srcSystem(), got.get_srcComponent()) == (245, 190)  # still the sender's, as forwarded


def test_a_broadcast_setpoint_is_refused_when_the_link_has_several_vehicles():
    """Defect (as above) with a second vehicle on the autopilot link: a broadcast must not be guessed at."""
    r = Rig()
    other = Peer(f"udpout:127.0.0.1:{r.p_ap}", 2, 1, vehicle=True, x0=(15.0, 15.0, -5.0, 0.0, 0.0, 0.0))
    try:
        end = time.monotonic() + 5
        while r.bridge.state.foreign == 0 and time.monotonic() < end:
            time.sleep(0.01)
        since = time.monotonic()
        for _ in range(5):
            r.offboard.send(velocity(0.4, target=0))
            time.sleep(0.02)
        r.offboard.send(M.MAVLink_command_long_message(0, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
        time.sleep(0.3)
        arrived = _moving(r.autopilot.messages(since=since)) + _moving(other.messages(since=since))
        assert arrived == [], "a broadcast setpoint reached the autopilot link although it holds two vehicles"
        assert [m for m in r.autopilot.messages("COMMAND_LONG", since) + other.messages("COMMAND_LONG", since)] == []
        assert r.bridge.counters.refused["broadcast"] == 6
    finally:
        other.close()
        r.close()


# ---------------------------------------------------------------------------------------------- 2. commands
def _long(command, *params, target=1):
    p = [*params] + [0.0] * (7 - len(params))
    return M.MAVLink_command_long_message(target, 1, command, 0, *p)


def _int(command, frame, *params, x=0, y=0, z=0.0):
    p = [*params] + [0.0] * (4 - len(params))
    return M.MAVLink_command_int_message(1, 1, frame, command, 0, 0, *p, x, y, z)


NAN = float("nan")
MOTION = {
    "DO_REPOSITION": lambda: _int(M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 1, 0, NAN,
                                  x=474077420, y=85455940, z=50.0),  # 1.1 km north, 50 m up
    "DO_REPOSITION_LONG": lambda: _long(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, 47.4077420, 8.5455940, 50.0),
    "NAV_WAYPOINT": lambda: _long(M.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, NAN, 47.4077420, 8.5455940, 50.0),
    "DO_CHANGE_SPEED": lambda: _long(M.MAV_CMD_DO_CHANGE_SPEED, 1, 25.0, -1),
    "NAV_TAKEOFF_HIGH": lambda: _long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 488.0 + 100.0),  # 100 m up
    "NAV_TAKEOFF_ELSEWHERE": lambda: _long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 47.4077420, 8.5455940, 488.0 + 10.0),
    "NAV_TAKEOFF_DEFAULT": lambda: _long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, NAN),
    "NAV_RETURN_TO_LAUNCH": lambda: _long(M.MAV_CMD_NAV_RETURN_TO_LAUNCH),
    "DO_ORBIT": lambda: _long(M.MAV_CMD_DO_ORBIT, 30.0, 10.0, 0, NAN, 47.4077420, 8.5455940, 50.0),
    "GUIDED_CHANGE_SPEED": lambda: _long(M.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 25.0),
    "GUIDED_CHANGE_ALTITUDE": lambda: _long(M.MAV_CMD_GUIDED_CHANGE_ALTITUDE, 0, 0, 3.0, 0, 0, 0, 120.0),
    "GUIDED_CHANGE_HEADING": lambda: _long(M.MAV_CMD_GUIDED_CHANGE_HEADING, 0, 90.0),
    "MISSION_START": lambda: _long(M.MAV_CMD_MISSION_START, 0, 0),
    "DO_SET_MODE_AUTO_MISSION": lambda: _long(M.MAV_CMD_DO_SET_MODE, 1, 4, 4),  # PX4 AUTO.MISSION
    "DO_SET_MODE_BASE_AUTO": lambda: _long(M.MAV_CMD_DO_SET_MODE, 128 | 4),  # base mode only, AUTO flag
    "DO_MOTOR_TEST": lambda: _long(M.MAV_CMD_DO_MOTOR_TEST, 1, 0, 100.0, 5.0),
    "DO_SET_POSITION_YAW_THRUST": lambda: _long(45001, 0.0, 1.0),  # not in the dialect: unknown is refused
    "FORCED_DISARM": lambda: _long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196),  # motors off in flight: it falls
}


@pytest.mark.parametrize("kind", sorted(MOTION))
def test_motion_commands_are_refused_with_a_denied_ack(rig, kind):
    """Defect: COMMAND_LONG / COMMAND_INT went through as plain pass-through: a reposition, a waypoint, a
    speed change, a take-off to 100 m, a mission start or a switch to AUTO flew the vehicle without the RTA."""
    msg = MOTION[kind]()
    with rig.offboard.lock:
        rig.offboard.received.clear()  # an earlier case's ack (the same command id) is not this one's
    since = time.monotonic()
    rig.offboard.send(msg)
    ack = rig.offboard.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == msg.command
                                and m.target_system == 245, 5)  # no ack ever comes when forwarded
    time.sleep(0.05)
    assert ack.result == M.MAV_RESULT_DENIED and ack.get_srcSystem() == 1
    assert [m for m in rig.autopilot.messages(since=since) if m.get_type() == msg.get_type()] == []
    texts = [m.text for m in rig.offboard.messages("STATUSTEXT", since)]
    assert any(t.startswith("RTA refused") for t in texts), texts


def test_set_mode_and_mission_set_current_messages_are_refused(rig):
    """Defect: the SET_MODE message (AUTO) and MISSION_SET_CURRENT passed unchecked."""
    since = time.monotonic()
    rig.offboard.send(M.MAVLink_set_mode_message(1, 1, 4 << 16 | 4 << 24))  # PX4 AUTO.MISSION
    rig.offboard.send(M.MAVLink_mission_set_current_message(1, 1, 3))
    rig.offboard.send(M.MAVLink_set_mode_message(1, 1, 6 << 16))  # OFFBOARD: passes
    rig.autopilot.wait_for(lambda m: m.get_type() == "SET_MODE" and m.custom_mode == 6 << 16, 2)
    time.sleep(0.05)
    arrived = [m for m in rig.autopilot.messages(since=since) if m.get_type() in ("SET_MODE", "MISSION_SET_CURRENT")]
    assert [(m.get_type(), m.custom_mode) for m in arrived] == [("SET_MODE", 6 << 16)]


def test_a_guided_goto_mission_item_is_refused_and_an_upload_passes(rig):
    """Defect: MISSION_ITEM_INT with current = 2 is ArduPilot's guided go-to (MAVProxy's "fly to"): it went
    through as mission traffic and the vehicle flew there at once. A mission upload's item (current 0) passes."""
    goto = M.MAVLink_mission_item_int_message(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT,
                                              2, 1, 0, 0, 0, 0, 474077420, 85455940, 50.0, 0)
    upload = M.MAVLink_mission_item_int_message(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT,
                                                0, 1, 0, 0, 0, 0, 474077420, 85455940, 50.0, 0)
    with rig.offboard.lock:
        rig.offboard.received.clear()
    since = time.monotonic()
    rig.offboard.send(goto)
    ack = rig.offboard.wait_for(lambda m: m.get_type() == "MISSION_ACK", 2)
    assert ack.type == M.MAV_MISSION_DENIED and (ack.target_system, ack.target_component) == (245, 190)
    rig.offboard.send(upload)
    got = rig.autopilot.wait_for(lambda m: m.get_type() == "MISSION_ITEM_INT", 2)
    time.sleep(0.05)
    assert [m.current for m in rig.autopilot.messages("MISSION_ITEM_INT", since)] == [0]
    assert bytes(got.get_msgbuf()) == bytes(upload.get_msgbuf())


def test_avoidance_trajectories_are_refused(rig):
    """Defect: TRAJECTORY_REPRESENTATION_WAYPOINTS (PX4's avoidance interface, flown in its AUTO modes)
    passed unchecked."""
    nan5 = [NAN] * 5
    traj = M.MAVLink_trajectory_representation_waypoints_message(0, 1, [30.0] + [NAN] * 4, [0.0] + [NAN] * 4,
                                                                  [-5.0] + [NAN] * 4, *([nan5] * 6), [NAN] * 5,
                                                                  [NAN] * 5, [M.MAV_CMD_NAV_WAYPOINT] + [0] * 4)
    since = time.monotonic()
    before = rig.bridge.counters.refused["unfiltered_control"]
    for _ in range(3):
        rig.offboard.send(traj)
        time.sleep(0.02)
    time.sleep(0.1)
    assert rig.autopilot.messages("TRAJECTORY_REPRESENTATION_WAYPOINTS", since) == []
    assert rig.bridge.counters.refused["unfiltered_control"] == before + 3
    for _ in range(5):  # a valid stream again (the refusal holds)
        rig.offboard.send(velocity(0.0))
        time.sleep(0.02)


@pytest.mark.parametrize("bits", [0x1000, 0x2000, 0x3000, 0x4000, 0x8000])
def test_setpoints_with_undefined_type_mask_bits_are_refused(rig, bits):
    """Defect: type_mask bits above YAW_RATE_IGNORE were ignored by the bridge and forwarded: PX4 read 0x1000,
    0x2000, 0x3000 and 0x4000 as take-off, land, loiter and idle setpoints (flown by its own logic)."""
    msg = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, M.MAV_FRAME_LOCAL_NED, VEL | bits, 0, 0, -30.0,
                                                          0.3, 0, 0, 0, 0, 0, 0, 0)
    before = rig.bridge.counters.refused["unknown_mask_bits"]
    since = time.monotonic()
    for _ in range(3):
        rig.offboard.send(msg)
        time.sleep(0.02)
    time.sleep(0.1)
    assert [m for m in rig.autopilot.messages(S.LOCAL_TYPE, since) if m.type_mask & bits] == []
    assert rig.bridge.counters.refused["unknown_mask_bits"] == before + 3
    for _ in range(5):  # a valid stream again (the refusal holds)
        rig.offboard.send(velocity(0.0))
        time.sleep(0.02)


def test_a_message_the_dialect_does_not_know_is_not_forwarded(rig):
    """Defect: a message id outside the bridge's dialect went to the autopilot unread, whatever it commands:
    PX4's SET_VELOCITY_LIMITS (354, its development dialect) raises the speeds the vehicle may fly."""
    from rta_mavlink.mavlink_io import frame

    assert 354 not in M.mavlink_map
    limits = frame(354, 9, 245, 190, struct.pack("<fff", 30.0, 10.0, 3.0), 0)
    before = rig.bridge.counters.refused["unknown_message"]
    since = time.monotonic()
    with rig.offboard._send_lock:
        rig.offboard.conn.write(limits)
    end = time.monotonic() + 2
    while rig.bridge.counters.refused["unknown_message"] == before and time.monotonic() < end:
        time.sleep(0.01)
    time.sleep(0.05)
    assert rig.bridge.counters.refused["unknown_message"] == before + 1
    assert [m for m in rig.autopilot.messages(since=since) if m.get_type().startswith("UNKNOWN_")] == []


def test_external_position_estimates_are_refused_by_default(rig):
    """Defect: VISION_POSITION_ESTIMATE / ODOMETRY / GPS_INPUT from the offboard side went to the autopilot,
    whose estimator fuses them: a false position moves the vehicle's (and the RTA's) idea of where it is,
    and the vehicle with it, under the fence."""
    fake = [M.MAVLink_vision_position_estimate_message(0, 30.0, 0.0, -5.0, 0.0, 0.0, 0.0),
            M.MAVLink_odometry_message(0, 1, 12, 30.0, 0.0, -5.0, [1.0, 0, 0, 0], 0, 0, 0, 0, 0, 0, [NAN] * 21,
                                       [NAN] * 21),
            M.MAVLink_gps_input_message(0, 0, 0, 0, 0, 3, 474077420, 85455940, 500.0, 1.0, 1.0, 0, 0, 0, 0.5,
                                        0.5, 0.5, 12)]
    before = rig.bridge.counters.refused["external_estimate"]
    since = time.monotonic()
    for m in fake:
        rig.offboard.send(m)
    end = time.monotonic() + 2
    while rig.bridge.counters.refused["external_estimate"] < before + 3 and time.monotonic() < end:
        time.sleep(0.01)
    time.sleep(0.05)
    assert rig.bridge.counters.refused["external_estimate"] == before + 3
    kinds = {m.get_type() for m in fake}
    assert [m for m in rig.autopilot.messages(since=since) if m.get_type() in kinds] == []


def test_parameters_the_model_stands_on_are_not_set_from_the_offboard_side(rig):
    """Defect: PARAM_SET passed whatever it set: MPC_ACC_HOR lowered under the scenario's acceleration bound
    (the vehicle then brakes slower than every decision assumes) or MPC_XY_VEL_P_ACC (the k_v the decisions
    convert with) went to the autopilot. Other parameters still pass byte for byte."""
    bad = [M.MAVLink_param_set_message(1, 1, b"MPC_ACC_HOR", 0.5, M.MAV_PARAM_TYPE_REAL32),
           M.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_P_ACC", 0.2, M.MAV_PARAM_TYPE_REAL32),
           M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 30.0, M.MAV_PARAM_TYPE_REAL32),
           M.MAVLink_param_set_message(1, 1, b"PSC_VELXY_P", 0.2, M.MAV_PARAM_TYPE_REAL32)]
    fine = M.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", 7.5, M.MAV_PARAM_TYPE_REAL32)
    since = time.monotonic()
    for m in bad:
        rig.offboard.send(m)
    rig.offboard.send(fine)
    got = rig.autopilot.wait_for(lambda m: m.get_type() == "PARAM_SET" and m.param_id == "MPC_XY_VEL_MAX", 2)
    time.sleep(0.05)
    assert [m.param_id for m in rig.autopilot.messages("PARAM_SET", since)] == ["MPC_XY_VEL_MAX"]
    assert bytes(got.get_msgbuf()) == bytes(fine.get_msgbuf())
    texts = [m.text for m in rig.offboard.messages("STATUSTEXT", since)]
    assert sum("model_parameter" in t for t in texts) >= 1, texts


def test_non_motion_commands_still_pass_unchanged(rig):
    """The other side: arming, requests, OFFBOARD/HOLD and a take-off into the safe set pass byte for byte."""
    up = [_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), _long(M.MAV_CMD_REQUEST_MESSAGE, 242),
          _long(M.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 20000), _long(M.MAV_CMD_DO_SET_MODE, 1, 6, 0),
          _long(M.MAV_CMD_DO_SET_MODE, 1, 4, 3), _long(M.MAV_CMD_CONDITION_YAW, 90.0, 10.0, 1, 0)]
    since = time.monotonic()
    for m in up:
        rig.offboard.send(m)
    end = time.monotonic() + 3
    while time.monotonic() < end and len(rig.autopilot.messages("COMMAND_LONG", since)) < len(up):
        time.sleep(0.01)
    got = rig.autopilot.messages("COMMAND_LONG", since)
    assert [bytes(m.get_msgbuf()) for m in got] == [bytes(m.get_msgbuf()) for m in up]
    # a take-off to 10 m (inside 1..15 m) passes while the position is fresh (stale, it is refused: a loaded
    # machine can make it so for a moment, so it is sent again until then)
    takeoff = _long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 488.0 + 10.0)
    since, end = time.monotonic(), time.monotonic() + 5
    while time.monotonic() < end and not rig.autopilot.messages("COMMAND_LONG", since):
        if rig.bridge.state.fresh_state() is not None:
            rig.offboard.send(takeoff)
        time.sleep(0.2)
    got = rig.autopilot.messages("COMMAND_LONG", since)
    assert got and bytes(got[0].get_msgbuf()) == bytes(takeoff.get_msgbuf())


# ---------------------------------------------------------------------------------------------- 3. position
def test_a_position_setpoint_never_flies_faster_than_decided(tmp_path):
    """Defect: a position setpoint on a clear path was forwarded as it is once the service passed the velocity
    toward it (at most ``speed`` = 5 m/s): the autopilot's own position controller then flew it at its own
    speed (the simulated PX4: k_p = 1/s, 12 m/s), faster than anything decided and than the speed limit."""
    from rta_mavlink.sim_vehicle import SimVehicle, VehicleConfig
    from rta_mavlink.vehicle_link import VehicleLink

    p_off, p_ap = free_udp_port(), free_udp_port()
    sim = SimVehicle(VehicleConfig(start_airborne=True, start_position=(-15.0, -15.0, -5.0)))
    link = VehicleLink(sim, f"udpout:127.0.0.1:{p_ap}").start()
    offboard = Peer(f"udpin:127.0.0.1:{p_off}", 245, 190)
    opts = BridgeOptions(offboard=LinkSpec("offboard", f"udpout:127.0.0.1:{p_off}"),
                         autopilot=LinkSpec("autopilot", f"udpin:127.0.0.1:{p_ap}"), agent="uav1",
                         scenario_options=dict(OPTIONS))
    br = Bridge(opts, decider=PassingService(), path_check=geometry.path_checker(OPTIONS)).start()
    try:
        offboard.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED")
        offboard.wait_for(lambda m: m.get_type() == "HEARTBEAT")  # the bridge reads modes by the autopilot's kind
        end = time.monotonic() + 10
        while sim.state.mode != "OFFBOARD" and time.monotonic() < end:
            for _ in range(10):  # a stream first (OFFBOARD needs one), then OFFBOARD (again, on a loaded machine)
                offboard.send(velocity(0.0))
                time.sleep(0.02)
            offboard.send(_long(M.MAV_CMD_DO_SET_MODE, 1, 6, 0))
            time.sleep(0.1)
        assert sim.state.mode == "OFFBOARD"
        target = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POS,
                                                                 15.0, -15.0, -5.0, 0, 0, 0, 0, 0, 0, 0, 0)
        assert geometry.path_checker(OPTIONS)(np.array([-15.0, -15.0, -5.0]), np.array([15.0, -15.0, -5.0])) is None
        top, end = 0.0, time.monotonic() + 2.5  # 30 m along the fence's inside: a clear path
        while time.monotonic() < end:
            offboard.send(target)
            top = max(top, float(np.linalg.norm(sim.state.vel)))
            time.sleep(0.02)
        assert sim.state.mode == "OFFBOARD"
        assert sim.state.pos[0] > -10.0, "the vehicle did not fly toward the target"
        assert top <= br.options.speed + 0.05, f"flew {top:.2f} m/s; decided at most {br.options.speed} m/s"
    finally:
        br.stop()
        offboard.close()
        link.stop()


# ---------------------------------------------------------------------------------------------- 4. freshness
def test_replayed_telemetry_is_not_fresh_state():
    """Defect: state freshness was the arrival time alone: the vehicle's telemetry stopped and its last
    LOCAL_POSITION_NED frames, replayed byte for byte (a mesh radio duplicating, a replayer), kept an old
    position "fresh", and setpoints were decided against it and forwarded instead of a stale-state hold."""
    r = Rig()
    try:
        for _ in range(10):
            r.offboard.send(velocity(0.0))
            time.sleep(0.02)
        old = [bytes(m.get_msgbuf()) for m in r.offboard.messages("LOCAL_POSITION_NED")][-10:]
        assert len(old) == 10
        r.autopilot.telemetry.clear()  # the vehicle goes silent...
        since = time.monotonic()
        for i in range(40):  # ...and its old frames come again, at its own rate, for 0.8 s
            with r.autopilot._send_lock:
                r.autopilot.conn.write(old[i % len(old)])
            r.offboard.send(velocity(1.0))
            time.sleep(0.02)
        late = _moving(r.autopilot.messages(since=since + r.bridge.options.state_timeout + 0.05))
        assert late == [], f"{len(late)} setpoints decided against replayed state reached the autopilot"
        assert r.bridge.counters.hold_reasons["stale_state"] > 0
        assert r.bridge.state.position_clock.rejected >= 30
    finally:
        r.close()


def _local(ms, n, sysid=1):
    packer = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return M.MAVLink(None).decode(bytearray(M.MAVLink_local_position_ned_message(ms, n, 0, -5, 0, 0, 0).pack(packer)))


def test_vehicle_state_takes_only_newer_samples():
    """Pure level: an out-of-order LOCAL_POSITION_NED never replaces a newer one; a duplicate does not make
    the held state fresh again."""
    from rta_mavlink.vehicle_state import VehicleState

    st = VehicleState(state_timeout=0.1)
    assert st.observe(_local(2000, 5.0))
    assert not st.observe(_local(1000, 0.0))  # overtaken: older than what is held
    assert st.fresh_state()[0] == 5.0
    time.sleep(0.07)
    assert not st.observe(_local(2000, 5.0))  # the same sample again
    time.sleep(0.05)
    assert st.fresh_state() is None, "a duplicate refreshed the state's age"
    assert st.observe(_local(2100, 6.0)) and st.fresh_state()[0] == 6.0


def test_sample_clock_lateness_and_restart():
    from rta_mavlink.sample_clock import SampleClock

    c = SampleClock(window=30.0, restart_gap=1.0, confirm=0.2)
    for i in range(50):  # 50 Hz, 5 ms link delay
        assert c.take(1000 + 20 * i, 10.0 + 0.02 * i + 0.005) == pytest.approx(10.0 + 0.02 * i + 0.005)
    at = c.take(2000, 10.0 + 1.0 + 0.005 + 0.4)  # 0.4 s later than the link's delay
    assert at == pytest.approx(11.005, abs=1e-9)  # as old as it is: 0.4 s on arrival
    assert c.take(1990, 11.5) is None  # older than the newest
    # a reboot: the clock starts again near 0; only after the stream was silent and the new one ran 0.2 s
    assert c.take(500, 11.6) is None  # silence 0.2 s < restart gap
    t = 13.0
    taken = [c.take(500 + 20 * i, t + 0.02 * i) for i in range(15)]
    assert taken[:10] == [None] * 10 and all(x is not None for x in taken[11:])
    # the uint32 counter wraps after 49.7 days: the sample after the wrap continues the timeline, a late one
    # from before it is older
    w = SampleClock()
    top = (1 << 32) - 30
    assert w.take(top - 20, 5.0) is not None and w.take(top, 5.02) is not None
    assert w.take(10, 5.06) == pytest.approx(5.06, abs=2e-3)  # 40 ms after `top`, on time
    assert w.take(top - 10, 5.07) is None and w.take(30, 5.08) is not None
    # a burst of old samples (arrival does not advance with them) never starts a timeline
    c2 = SampleClock(restart_gap=1.0, confirm=0.2)
    c2.take(5000, 1.0)
    assert all(c2.take(100 + 20 * i, 3.0 + 0.0001 * i) is None for i in range(30))


# ---------------------------------------------------------------------------------------------- the policy, pure
def _vehicle(**kw):
    from rta_mavlink.commands import Vehicle

    base = dict(system=1, autopilot=M.MAV_AUTOPILOT_PX4, others=False, position=np.array([0.0, 0.0, -5.0]),
                home=S.Home(47.0, 8.0, 488.0, (0.0, 0.0, 0.0)), path_check=geometry.path_checker(OPTIONS),
                custom_mode=6 << 16)  # PX4 OFFBOARD
    return Vehicle(**{**base, **kw})


def _packed(msg, sysid=245):
    return M.MAVLink(None).decode(bytearray(msg.pack(M.MAVLink(None, srcSystem=sysid, srcComponent=190))))


@pytest.mark.parametrize("msg, vehicle, reason", [
    (_long(M.MAV_CMD_DO_SET_MODE, 1, 4), dict(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA), None),  # GUIDED
    (_long(M.MAV_CMD_DO_SET_MODE, 1, 3), dict(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA), "motion_mode"),  # AUTO
    (_long(M.MAV_CMD_DO_SET_MODE, 1, 6), dict(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA), "motion_mode"),  # RTL
    (_long(M.MAV_CMD_DO_SET_MODE, 1, 6, 0), dict(autopilot=None), "unknown_autopilot"),
    (_long(M.MAV_CMD_DO_SET_MODE, 1, 6, 0, target=2), dict(), "wrong_target"),
    (_long(M.MAV_CMD_DO_SET_MODE, 1, NAN, 0), dict(), "motion_mode"),
    (_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 488.0 + 10.0), dict(n_vehicles=3), "takeoff_unchecked"),
    (_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 488.0 + 10.0), dict(position=None), "takeoff_unchecked"),
    (_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10.0), dict(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA), None),
    (_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 30.0), dict(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA),
     "takeoff_unsafe"),
    (_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 488.0 + 10.0), dict(position=np.array([8.0, 0.5, -3.0])),
     "takeoff_unsafe"),  # straight up inside the keep-out
    (_int(M.MAV_CMD_NAV_TAKEOFF, 6, z=10.0), dict(), "takeoff_unchecked"),
    (_long(M.MAV_CMD_NAV_LAND), dict(), "motion_command"),
    (_long(M.MAV_CMD_DO_FLIGHTTERMINATION, 1), dict(), "motion_command"),
    (_long(M.MAV_CMD_USER_1), dict(), "unlisted_command"),
    (_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 2989), dict(), "forced_arming"),
    (_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0), dict(), None),
    # arming in a mode that flies on its own (PX4 AUTO.TAKEOFF / AUTO.MISSION, ArduPilot AUTO) takes off by itself
    (_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), dict(custom_mode=4 << 16 | 2 << 24), "motion_mode"),
    (_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), dict(custom_mode=4 << 16 | 4 << 24), "motion_mode"),
    (_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), dict(custom_mode=3, autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA),
     "motion_mode"),
    (_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), dict(custom_mode=None), "motion_mode"),
    # arming is checked by this vehicle's mode: another system's, or a broadcast among several, is refused
    (_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=2), dict(), "wrong_target"),
    (_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=0), dict(others=True), "broadcast"),
    (_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=0), dict(), None),
    (_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), dict(custom_mode=4 << 16 | 3 << 24), None),  # HOLD
    (_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), dict(custom_mode=4, autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA), None),
    (M.MAVLink_mission_item_int_message(1, 1, 0, 6, 16, 3, 1, 0, 0, 0, 0, 0, 0, 80.0, 0), dict(), "motion_command"),
    (M.MAVLink_set_gps_global_origin_message(1, 474077420, 85455940, 488000), dict(), "origin_change"),
])
def test_command_policy(msg, vehicle, reason):
    from rta_mavlink import commands as C

    v = _vehicle(**vehicle)
    if reason is None:
        C.check(_packed(msg), v)
        return
    with pytest.raises(C.CommandRefused) as e:
        C.check(_packed(msg), v)
    assert e.value.reason == reason, str(e.value)


def test_every_dialect_command_has_a_verdict_and_motion_is_never_passed():
    """The allowlist holds no NAV command and nothing that is also refused by name; every command of the
    dialect is decided (passed, checked or refused) without an exception other than a refusal."""
    from rta_mavlink import commands as C

    assert not (C.PASSED & C.MOTION)
    assert not [c for c in C.PASSED if C.command_name(c).startswith("MAV_CMD_NAV_")]
    v = _vehicle()
    for command in M.enums["MAV_CMD"]:
        try:
            C.check(_packed(_long(command, *([NAN] * 7))), v)
        except C.CommandRefused:
            pass
    denied = C.denied_reply(_packed(_long(M.MAV_CMD_DO_REPOSITION)))
    assert (denied.command, denied.result, denied.target_system, denied.target_component) == (
        M.MAV_CMD_DO_REPOSITION, M.MAV_RESULT_DENIED, 245, 190)
    assert C.denied_reply(_packed(M.MAVLink_set_mode_message(1, 1, 0))) is None


def test_estimates_pass_only_when_opted_in():
    from rta_mavlink import commands as C

    msg = _packed(M.MAVLink_vision_position_estimate_message(0, 1.0, 2.0, -5.0, 0.0, 0.0, 0.0))
    C.check(msg, _vehicle(), pass_estimates=True)
    with pytest.raises(C.CommandRefused) as e:
        C.check(msg, _vehicle())
    assert e.value.reason == "external_estimate"
    assert all(C.policed(k) for k in C.ESTIMATE_TYPES) and C.policed("PARAM_SET") and not C.policed("HEARTBEAT")


def test_addressing_of_setpoints():
    msg = _packed(velocity(1.0, target=0))
    out = S.addressed(msg, 1, False)
    assert out.target_system == 1 and (out.get_srcSystem(), out.get_seq()) == (245, msg.get_seq())
    again = M.MAVLink(None).decode(bytearray(out.get_msgbuf()))
    assert (again.target_system, again.vx, again.get_srcSystem()) == (1, 1.0, 245)
    assert S.addressed(_packed(velocity(1.0, target=1)), 1, True).target_system == 1
    for target, others, reason in ((0, True, "broadcast"), (2, False, "wrong_target")):
        with pytest.raises(S.SetpointRefused) as e:
            S.addressed(_packed(velocity(1.0, target=target)), 1, others)
        assert e.value.reason == reason


# ---------------------------------------------------------------------------------------------- unreadable
def test_a_message_the_bridge_cannot_judge_is_refused_and_the_bridge_keeps_running(monkeypatch):
    """Defect: an exception other than a refusal in the setpoint parser or the command policy killed the offboard
    thread (the whole bridge stopped). It is now that message's refusal (``unreadable``): a setpoint holds, a
    command gets DENIED, nothing reaches the autopilot, and the next good setpoint flies again."""
    from rta_mavlink import bridge as bridge_module

    r = Rig(x0=(-10.0, -10.0, -5.0, 0.0, 0.0, 0.0))
    try:
        def broken_parse(*a, **k):
            raise IndexError("a parser bug")

        def broken_check(*a, **k):
            raise KeyError("a policy bug")

        monkeypatch.setattr(bridge_module.S, "parse", broken_parse)
        monkeypatch.setattr(bridge_module.C, "check", broken_check)
        since = time.monotonic()
        for _ in range(5):
            r.offboard.send(velocity(0.7))
            r.offboard.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 1, 0, 0, 0, 0, 0, 0))
            time.sleep(0.02)
        ack = r.offboard.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.result == M.MAV_RESULT_DENIED, 3)
        assert ack.command == M.MAV_CMD_REQUEST_MESSAGE
        time.sleep(0.1)
        assert r.bridge.running
        assert not _moving(r.autopilot.messages(since=since)) and not r.autopilot.messages("COMMAND_LONG", since)
        assert r.bridge.counters.refused["unreadable"] >= 10 and r.bridge.counters.hold_reasons["unreadable"] >= 1
        monkeypatch.undo()
        since = time.monotonic()
        end = time.monotonic() + 5
        while time.monotonic() < end and not [m for m in r.autopilot.messages(S.LOCAL_TYPE, since) if abs(m.vx - 0.7) < 1e-6]:
            r.offboard.send(velocity(0.7))
            time.sleep(0.02)
        assert [m for m in r.autopilot.messages(S.LOCAL_TYPE, since) if abs(m.vx - 0.7) < 1e-6]
    finally:
        r.close()


@pytest.mark.parametrize("argv, passes", [([], False), (["--pass-estimates"], True)])
def test_pass_estimates_is_off_unless_the_flag_is_given(argv, passes):
    import argparse

    from rta_mavlink import bridge_cli

    p = argparse.ArgumentParser()
    bridge_cli.add_flags(p)
    run = bridge_cli.options_from_args(p.parse_args(["--offboard", "udpin:127.0.0.1:9", "--autopilot",
                                                     "udpout:127.0.0.1:9", *argv]))
    assert run.bridge.pass_estimates is passes

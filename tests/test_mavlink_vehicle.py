"""The simulated vehicle: real pymavlink endpoints on free loopback UDP ports (heartbeat, acks, offboard and
its loss, the fence mission protocol, setpoint tracking, the true-path log, the CLI, MAVSDK), and the pure
mode machine and setpoint decoding where real time would only slow the test down."""

import math
import os
from dataclasses import replace as dataclass_replace
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from rta_mavlink import fence  # noqa: E402
from rta_mavlink.sim_vehicle import (FRAME_BODY_NED, FRAME_LOCAL_NED, SetpointError, SimVehicle, VehicleConfig,  # noqa: E402
                                     setpoint_from_local_ned)
from rta_mavlink.vehicle_link import LOG_COLUMNS, VehicleLink, read_log  # noqa: E402

M = mavutil.mavlink
VEL_MASK = 0b110111000111  # velocity only (position, acceleration, yaw, yaw rate ignored)
HOME = (47.397742, 8.545594, 488.0)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Gcs:
    """A pymavlink ground station on the vehicle's port (the vehicle listens, udpin)."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190,
                                               dialect="common")
        self.mav = self.conn.mav
        self.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)  # so the vehicle knows us

    def wait(self, kind, cond=lambda m: True, timeout=3.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.conn.recv_match(type=kind, blocking=True, timeout=0.1)
            if m is not None and cond(m):
                return m
        raise AssertionError(f"no {kind} within {timeout} s")

    def command(self, cmd, *params, target=1):
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(target, 1, cmd, 0, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd).result

    def velocity(self, vn, ve, vd, frame=M.MAV_FRAME_LOCAL_NED, target=1, mask=VEL_MASK):
        self.mav.set_position_target_local_ned_send(0, target, 1, frame, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0)

    def close(self):
        self.conn.close()


@pytest.fixture
def vehicle(tmp_path):
    """A started link (airborne PX4-like vehicle at 10 m, system id 7) and a GCS on it."""
    port = free_udp_port()
    cfg = VehicleConfig(start_airborne=True, start_position=(0.0, 0.0, -10.0), home=HOME)
    link = VehicleLink(SimVehicle(cfg), f"udpin:127.0.0.1:{port}", system_id=7, log_path=tmp_path / "path.csv")
    link.start()
    gcs = Gcs(port)
    yield link, gcs
    gcs.close()
    link.stop()
    assert link.error is None, link.error


def test_heartbeat_is_mavlink2_px4_quadrotor(vehicle):
    link, gcs = vehicle
    hb = gcs.wait("HEARTBEAT", lambda m: m.get_srcSystem() == 7)
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 framing
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED  # started airborne: armed
    assert hb.custom_mode == (4 << 16) | (3 << 24)  # PX4 AUTO.LOITER (hold)
    lp = gcs.wait("LOCAL_POSITION_NED")
    assert lp.z == pytest.approx(-10.0, abs=0.05)
    # LOCAL_POSITION_NED at about 50 Hz
    t0, n = time.monotonic(), 0
    while time.monotonic() - t0 < 1.0:
        n += gcs.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.2) is not None
    assert 30 <= n <= 70, n  # 50 Hz, with room for a loaded host
    gcs.mav.command_long_send(7, 1, M.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0)
    home = gcs.wait("HOME_POSITION")
    assert (home.latitude, home.longitude) == (round(HOME[0] * 1e7), round(HOME[1] * 1e7))


def test_arm_disarm_acks(vehicle):
    link, gcs = vehicle
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, target=7) == M.MAV_RESULT_DENIED  # in the air
    assert link.vehicle.state.armed
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=7) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_DO_REPOSITION, target=7) == M.MAV_RESULT_UNSUPPORTED
    gcs.mav.command_long_send(3, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)  # another system
    with pytest.raises(AssertionError, match="no COMMAND_ACK"):
        gcs.wait("COMMAND_ACK", timeout=0.5)
    assert link.vehicle.state.armed


def test_ground_arm_takeoff_then_land_disarms():
    v = SimVehicle(VehicleConfig())
    assert v.takeoff() != 0  # not armed
    assert v.arm() == 0 and v.takeoff(4.0) == 0 and v.state.mode == "TAKEOFF"
    for _ in range(1200):
        v.step(0.01)
    assert v.state.mode == "HOLD" and v.state.pos[2] == pytest.approx(-4.0, abs=0.1)
    assert v.land() == 0
    for _ in range(1200):
        v.step(0.01)
    assert v.state.landed and not v.state.armed and v.state.pos[2] == 0.0


def stream(gcs, seconds, vel=(2.0, 0.0, 0.0), **kw):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        gcs.velocity(*vel, **kw)
        time.sleep(0.02)


def test_offboard_needs_a_stream_and_falls_back_half_a_second_after_it_stops(vehicle):
    link, gcs = vehicle
    offboard = (M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    assert gcs.command(*offboard, target=7) == M.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoint stream yet
    stream(gcs, 0.3, target=7)
    assert gcs.command(*offboard, target=7) == M.MAV_RESULT_ACCEPTED
    stream(gcs, 0.8, target=7)
    with link.lock:
        assert link.vehicle.state.mode == "OFFBOARD" and link.vehicle.fallbacks == 0
    time.sleep(1.0)
    with link.lock:
        v = link.vehicle
        lost = [t for t, what in v.events if what.startswith("setpoint stream lost")]
        assert v.state.mode == "HOLD" and len(lost) == 1
        assert 0.5 <= lost[0] - v.last_setpoint_t <= 0.5 + 0.03  # the PX4 timeout, to a physics step or so
    hb = gcs.wait("HEARTBEAT", lambda m: m.custom_mode == (4 << 16) | (3 << 24), timeout=2.5)
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    with link.lock:
        held_at = link.vehicle.state.pos.copy()  # about where the stream was lost (2 m/s for ≤ 1 heartbeat)
    time.sleep(1.5)  # holding: the vehicle brakes and comes back to where the stream was lost
    with link.lock:
        assert np.linalg.norm(link.vehicle.state.vel) < 0.5
        assert np.linalg.norm(link.vehicle.state.pos - held_at) < 3.0


def test_unusable_setpoints_do_not_feed_the_stream(vehicle):
    """NaN, huge and wrong-frame setpoints are refused: a stream of them is a lost stream."""
    link, gcs = vehicle
    stream(gcs, 0.3, target=7)
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0, target=7) == M.MAV_RESULT_ACCEPTED
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        gcs.velocity(float("nan"), 0.0, 0.0, target=7)
        gcs.velocity(1e6, 0.0, 0.0, target=7)
        gcs.velocity(1.0, 0.0, 0.0, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, target=7)
        time.sleep(0.02)
    with link.lock:
        assert link.vehicle.state.mode == "HOLD" and link.vehicle.fallbacks == 1
        assert link.counters["setpoints_refused"] >= 30
        assert np.linalg.norm(link.vehicle.state.vel[:2]) < 1.5  # it never flew the refused 1e6 m/s


def test_velocity_setpoints_tracked_and_logged(vehicle, tmp_path):
    link, gcs = vehicle
    stream(gcs, 0.3, vel=(0.0, 0.0, 0.0), target=7)
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0, target=7) == M.MAV_RESULT_ACCEPTED
    stream(gcs, 2.5, vel=(2.0, -1.0, 0.5), target=7)
    lp = gcs.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms > 0)
    while (m := gcs.conn.recv_match(type="LOCAL_POSITION_NED", blocking=False)) is not None:
        lp = m  # the newest
    assert (lp.vx, lp.vy, lp.vz) == pytest.approx((2.0, -1.0, 0.5), abs=0.15)
    with link.lock:
        true_pos = link.vehicle.state.pos.copy()
    link.stop()
    log = read_log(tmp_path / "path.csv")
    assert set(log) == set(LOG_COLUMNS)
    assert np.all(np.diff(log["t"]) > 0)
    assert log["t"][-1] == pytest.approx(link.vehicle.state.t, abs=1e-4)  # every step up to the last is there
    assert "OFFBOARD" in set(log["mode"])
    np.testing.assert_allclose([log["n"][-1], log["e"][-1], log["d"][-1]], true_pos, atol=0.1)
    # the acceleration and tilt limits held along the whole path
    assert np.max(np.hypot(log["an"], log["ae"])) <= link.vehicle.cfg.accel_horizontal_limit + 1e-9
    assert np.max(np.abs(log["ad"])) <= link.vehicle.cfg.accel_vertical + 1e-9


def test_read_log_refuses_what_it_cannot_vouch_for(tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="not a sim-vehicle log"):
        read_log(p)
    header, row = ",".join(LOG_COLUMNS), "0.01,1,2,-3,0,0,0,0,0,0,0,1,HOLD"
    p.write_text(f"{header}\n{row}\n0.02,1,2\n{row}\n")  # a short row in the middle: never silently dropped
    with pytest.raises(ValueError, match="line 3 is not a complete log row"):
        read_log(p)
    p.write_text(f"{header}\n{row.replace('-3', 'nan')}\n")
    with pytest.raises(ValueError, match="line 2"):
        read_log(p)
    p.write_text(f"{header}\n{row}\n0.02,1,2")  # the last row cut by a kill: left out
    assert read_log(p)["t"].tolist() == [0.01]


def mission_upload(gcs, items, mission_type=fence.MISSION_TYPE_FENCE, target=7):
    gcs.mav.mission_count_send(target, 1, len(items), mission_type)
    while True:
        m = gcs.wait(["MISSION_REQUEST_INT", "MISSION_ACK"])
        if m.get_type() == "MISSION_ACK":
            return m
        it = items[m.seq]
        gcs.mav.mission_item_int_send(target, 1, it.seq, it.frame, it.command, 0, 1, it.param1, it.param2,
                                      it.param3, it.param4, it.x, it.y, it.z, mission_type)


def mission_download(gcs, mission_type=fence.MISSION_TYPE_FENCE, target=7):
    gcs.mav.mission_request_list_send(target, 1, mission_type)
    count = gcs.wait("MISSION_COUNT").count
    items = []
    for seq in range(count):
        gcs.mav.mission_request_int_send(target, 1, seq, mission_type)
        items.append(fence.MissionItem.from_message(gcs.wait("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s)))
    gcs.mav.mission_ack_send(target, 1, 0, mission_type)
    return items


def test_fence_upload_download_round_trip(vehicle):
    link, gcs = vehicle
    home = fence.Home(*HOME)
    poly = [[-30.0, -30.0], [30.0, -20.0], [35.0, 25.0], [-25.0, 30.0]]
    items = fence.fence_items(home, polygon=poly, keep_outs=[[5.0, 5.0, 4.0], [-10.0, 8.0, 2.5]])
    ack = mission_upload(gcs, items)
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_ACCEPTED, fence.MISSION_TYPE_FENCE)
    got = mission_download(gcs)
    assert got == items  # every field, in order
    opts = fence.fence_options(got, home)
    np.testing.assert_allclose(opts["fence_polygon"], poly, atol=0.02)
    # a fence with a waypoint in it is refused and the fence stays what it was
    bad = items[:4] + [fence.MissionItem(4, fence.FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, x=items[0].x, y=items[0].y)]
    ack = mission_upload(gcs, bad)
    assert ack.type == M.MAV_MISSION_INVALID
    assert link.fence_items() == items and link.counters["uploads_refused"] == 1
    # an empty upload clears it
    assert mission_upload(gcs, []).type == M.MAV_MISSION_ACCEPTED and link.fence_items() == []


def test_pure_ardupilot_guided_holds_after_three_seconds_or_lands():
    for action, after in (("hold", "GUIDED"), ("land", "LAND")):
        v = SimVehicle(VehicleConfig(flavour="ardupilot", loss_action=action, start_airborne=True,
                                     start_position=(0.0, 0.0, -10.0)))
        assert v.set_mode("OFFBOARD") == 3 and v.set_mode("GUIDED") == 0  # GUIDED needs no stream to enter
        sp = setpoint_from_local_ned(VEL_MASK, FRAME_LOCAL_NED, [0] * 3, [2.0, 0, 0], [0] * 3, 0, 0, 0.0, v.state.pos)
        for _ in range(100):
            v.setpoint(sp)
            v.step(0.01)
        for _ in range(400):
            v.step(0.01)
        lost = [t for t, what in v.events if what.startswith("setpoint stream lost")]
        assert len(lost) == 1 and lost[0] - v.last_setpoint_t == pytest.approx(3.0, abs=0.011)
        assert v.state.mode == after and v.heartbeat_modes()[1] == (4 if after == "GUIDED" else 9)
        for _ in range(3000):
            v.step(0.01)
        if action == "hold":
            assert np.linalg.norm(v.state.vel) < 0.05 and v.state.armed
        else:
            assert v.state.landed and not v.state.armed


def test_pure_setpoint_frames_and_masks():
    pos = np.array([1.0, 2.0, -3.0])
    # body frame at yaw 90°: forward is east
    sp = setpoint_from_local_ned(VEL_MASK, FRAME_BODY_NED, [0] * 3, [1.0, 0.0, 0.0], [0] * 3, 0, 0, math.pi / 2, pos)
    np.testing.assert_allclose(sp.velocity, [0.0, 1.0, 0.0], atol=1e-12)
    assert np.all(np.isnan(sp.position)) and np.all(np.isnan(sp.acceleration))
    # LOCAL_OFFSET_NED position is relative to the vehicle
    sp = setpoint_from_local_ned(0b110111111000, 7, [1.0, 0, 0], [0] * 3, [0] * 3, 0, 0, 0.0, pos)
    np.testing.assert_allclose(sp.position, [2.0, 2.0, -3.0])
    for args, match in (((VEL_MASK, 6), "frame 6 is not taken"),
                        ((0b110111000111 | 512, 1), "force"),
                        ((0b110111111111, 1), "ignores every field"),
                        ((0b110111001111, FRAME_BODY_NED), "both or neither horizontal")):
        with pytest.raises(SetpointError, match=match):
            setpoint_from_local_ned(*args, [0] * 3, [1.0, 1.0, 0.0], [0] * 3, 0, 0, 0.0, pos)
    # the vehicle limits: horizontal acceleration in norm (tilt), vertical separately
    v = SimVehicle(VehicleConfig(start_airborne=True, start_position=(0, 0, -10), tilt_max_deg=10.0))
    v.setpoint(setpoint_from_local_ned(VEL_MASK, 1, [0] * 3, [50.0, 50.0, -50.0], [0] * 3, 0, 0, 0.0, v.state.pos))
    assert v.set_mode("OFFBOARD") == 0
    v.step(0.01)
    assert np.hypot(*v.state.acc[:2]) == pytest.approx(9.80665 * math.tan(math.radians(10.0)))
    assert v.state.acc[2] == pytest.approx(-3.0)
    assert v.state.pitch == pytest.approx(-math.atan2(v.state.acc[0], 9.80665))  # nose down to go north (yaw 0)


def test_cli_runs_logs_and_stops_on_sigterm(tmp_path):
    port, log = free_udp_port(), tmp_path / "cli.csv"
    p = subprocess.Popen([sys.executable, "-m", "rta_service.cli", "sim-vehicle", "--endpoint", f"udpin:127.0.0.1:{port}",
                          "--system-id", "3", "--flavour", "ardupilot", "--start-airborne", "5", "--log", str(log)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().startswith(f"sim-vehicle ready endpoint=udpin:127.0.0.1:{port} system_id=3")
        gcs = Gcs(port)
        hb = gcs.wait("HEARTBEAT", lambda m: m.get_srcSystem() == 3, timeout=5)
        assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == 5  # LOITER
        gcs.close()
    finally:
        p.terminate()
        out, err = p.communicate(timeout=10)
    assert p.returncode == 0, err
    assert "sim-vehicle done" in out
    rows = read_log(log)
    assert rows["d"][0] == pytest.approx(-5.0) and set(rows["mode"]) == {"HOLD"}
    bad = subprocess.run([sys.executable, "-m", "rta_service.cli", "sim-vehicle", "--endpoint", "udp:1"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "--endpoint must start with one of" in bad.stderr


def test_mavsdk_connects_arms_and_flies_offboard_velocity():
    """MAVSDK 4 (the native binding: no mavsdk_server) as the offboard controller."""
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
    from mavsdk.plugins.telemetry import Telemetry

    port = free_udp_port()
    link = VehicleLink(SimVehicle(VehicleConfig(start_airborne=True, start_position=(0, 0, -10))),
                       f"udpout:127.0.0.1:{port}").start()
    sdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    try:
        assert sdk.add_any_connection(f"udpin://127.0.0.1:{port}") == mavsdk.ConnectionResult.SUCCESS
        system = sdk.first_autopilot(10.0)
        assert system is not None
        Action(system).arm()
        off, tel = Offboard(system), Telemetry(system)
        off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        off.start()
        off.set_velocity_ned(VelocityNedYaw(1.5, 1.0, 0.0, 0.0))
        time.sleep(2.5)
        with link.lock:
            assert link.vehicle.state.mode == "OFFBOARD"
            np.testing.assert_allclose(link.vehicle.state.vel, [1.5, 1.0, 0.0], atol=0.1)
        off.stop()
    finally:
        sdk.destroy()
        link.stop()
    assert link.error is None


def test_pure_position_acceleration_and_yaw_setpoints():
    v = SimVehicle(VehicleConfig(start_airborne=True, start_position=(0.0, 0.0, -10.0)))
    to = setpoint_from_local_ned(0b100111111000, FRAME_LOCAL_NED, [5.0, -3.0, -12.0], [0] * 3, [0] * 3,
                                 math.pi / 2, 0, 0.0, v.state.pos)  # position and yaw
    v.setpoint(to)
    assert v.set_mode("OFFBOARD") == 0
    for k in range(1500):
        v.setpoint(to)
        v.step(0.01)
        assert abs(v.state.yaw_rate) <= 1.5 + 1e-12  # turns at the yaw-rate limit at most
    np.testing.assert_allclose(v.state.pos, [5.0, -3.0, -12.0], atol=0.05)
    assert v.state.yaw == pytest.approx(math.pi / 2, abs=1e-3)
    acc = setpoint_from_local_ned(0b110000111111, FRAME_LOCAL_NED, [0] * 3, [0] * 3, [1.0, -0.5, 0.2], 0, 0,
                                  v.state.yaw, v.state.pos)  # acceleration only
    v.setpoint(acc)
    v.step(0.01)
    np.testing.assert_allclose(v.state.acc, [1.0, -0.5, 0.2], atol=1e-12)


def test_signed_link_drops_unsigned_commands(tmp_path):
    key = bytes(range(32))
    port = free_udp_port()
    link = VehicleLink(SimVehicle(VehicleConfig(start_airborne=True, start_position=(0, 0, -10))),
                       f"udpin:127.0.0.1:{port}", signing_key=key).start()
    signed, unsigned = Gcs(port), None
    try:
        signed.conn.setup_signing(key, sign_outgoing=True)
        signed.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = signed.wait("HEARTBEAT", lambda m: m.get_srcSystem() == 1)
        assert hb.get_msgbuf()[2] & 0x01  # the vehicle signs what it sends
        assert signed.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        unsigned = Gcs(port)
        unsigned.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
        time.sleep(0.5)
        with link.lock:
            assert link.vehicle.state.armed and link.counters["rejected"] >= 2  # its heartbeat and command
    finally:
        signed.close()
        if unsigned is not None:
            unsigned.close()
        link.stop()
    assert link.error is None


def test_fence_conversions_and_refusals():
    home = fence.Home(*HOME)
    ned = np.array([123.4, -567.8, -20.0])
    np.testing.assert_allclose(fence.ned_from_global(*fence.global_from_ned(ned, home), home), ned, atol=1e-6)
    assert fence.ned_from_global(HOME[0] + 1e-5, HOME[1], HOME[2], home)[0] == pytest.approx(1.1132, abs=1e-4)
    # inclusion circle → inscribed polygon (inside the circle); exclusion polygon → circumscribing keep-out
    circle = [fence.MissionItem(0, fence.FRAME_GLOBAL_INT, fence.CIRCLE_INCLUSION, 50.0, x=int(HOME[0] * 1e7),
                                y=int(HOME[1] * 1e7))]
    poly = np.array(fence.fence_options(circle, home)["fence_polygon"])
    assert len(poly) == 16 and np.max(np.linalg.norm(poly, axis=1)) <= 50.0 + 0.02
    square = [[10.0, 10.0], [10.0, 14.0], [14.0, 14.0], [14.0, 10.0]]
    excl = [dataclass_replace(it, command=fence.POLYGON_EXCLUSION) for it in fence.fence_items(home, polygon=square)]
    (n, e, r), = fence.fence_options(excl, home)["keep_outs"]
    assert math.hypot(n - 12.0, e - 12.0) < 0.02 and r == pytest.approx(math.sqrt(8.0), abs=0.02)
    # refused, naming the item
    dart = fence.fence_items(home, polygon=[[0, 0], [20, 10], [0, 3], [-20, 10]])
    with pytest.raises(fence.FenceError, match="not convex"):
        fence.fence_options(dart, home)
    two = fence.fence_items(home, polygon=square) + circle_seq(circle, 4)
    with pytest.raises(fence.FenceError, match="a second inclusion zone"):
        fence.fence_options(two, home)
    with pytest.raises(fence.FenceError, match="needs 4 consecutive items"):
        fence.fence_options(fence.fence_items(home, polygon=square)[:3], home)
    waypoint = [fence.MissionItem(0, fence.FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT)]
    with pytest.raises(fence.FenceError, match="fence item 0 .*not a fence command"):
        fence.fence_options(waypoint, home)
    with pytest.raises(fence.FenceError, match="radius"):
        fence.fence_options([dataclass_replace(circle[0], param1=0.0)], home)


def circle_seq(items, start):
    return [dataclass_replace(it, seq=start + k) for k, it in enumerate(items)]


def test_scenario_filter_flying_the_vehicle_through_the_velocity_conversion_stays_safe():
    """The two pieces fit: the multirotor filter's safe acceleration, sent as the bridge does (``v_sp = v +
    a_safe/k_v``, 50 Hz), flown by this vehicle's velocity tracking (100 Hz): margin 0, never outside."""
    from rta_service.zoo import get_scenario

    sc = get_scenario("multirotor", dt=0.02, fence_box=[-40, 40, -40, 40], keep_outs=[[0.0, 15.0, 5.0]],
                      alt_min=2.0, alt_max=30.0, x0=[0, 0, -10, 0, 0, 0])
    f, k_v = sc.make_filter("uav1"), sc.options["k_v"]
    veh = SimVehicle(VehicleConfig(start_airborne=True, start_position=(0, 0, -10)))

    def velocity(v):
        return setpoint_from_local_ned(VEL_MASK, FRAME_LOCAL_NED, [0] * 3, v, [0] * 3, 0, 0, veh.state.yaw, veh.state.pos)

    veh.setpoint(velocity([0.0, 0.0, 0.0]))
    assert veh.set_mode("OFFBOARD") == 0
    worst = np.inf
    for target in ([0.0, 40.0, -10.0], [100.0, 60.0, -10.0], [30.0, 0.0, 20.0]):  # keep-out, fence corner, ground
        for _ in range(350):
            s = veh.state
            v_des = np.clip(1.5 * (np.array(target) - s.pos), -24, 24)  # an aggressive offboard controller
            r = f.filter(np.concatenate([s.pos, s.vel]), np.clip(k_v * (v_des - s.vel), [-3, -3, -2], [3, 3, 2]), sc.dt)
            assert r.status == "ok"
            veh.setpoint(velocity(s.vel + r.u / k_v))
            veh.step(0.01)
            veh.step(0.01)
            p = veh.state.pos
            worst = min(worst, math.hypot(p[0], p[1] - 15.0) - 5.0, 40 - abs(p[0]), 40 - abs(p[1]), -p[2] - 2.0)
    assert 0.0 <= worst < 0.05, worst  # it went right up to a boundary and never past one

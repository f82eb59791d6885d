"""The MAVLink bridge between real pymavlink endpoints, with a real RTA service (one per module).

The service serves the multirotor scenario for four vehicles: ``uav1`` flies the
simulated vehicle (``uav1``..``uav3`` in the collision test), ``uav4`` is the
module's point-mass rig (pass-through, refusals, the service kill), and while
``uav1``..``uav3`` do not fly their state parts are published from the test
("parked" far away), as their bridges would: every decision needs every part. Every bridge is a process
(``python -m rta_mavlink.bridge_cli``, the console script), every port a free
loopback one.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time

import numpy as np
import pytest

from mavlink_bridge_procs import Peer, bridge, free_udp_port
from rta_mavlink import setpoints as S
from rta_mavlink.mavlink_io import mavlink
from service_procs import Proc, ep, free_port

SCENARIO_OPTIONS = """[scenario]
name = "multirotor"

[scenario.options]
n_vehicles = 4
fence_box = [-20.0, 20.0, -20.0, 20.0]
alt_min = 1.0
alt_max = 15.0
keep_outs = [[8.0, 0.0, 2.0]]
speed_max = 5.0
separation = 2.0
margin = 0.3
"""
# margin: what a deployment sizes for its loop's latency (docs/mavlink.md, bench/latency_margin.py). With 0, a
# loaded CI machine (about 200 ms round trip) took the vehicle 0.11 m out of the fence; 0.3 m covers ~300 ms.
PARKED = {"uav1": [15.0, -15.0, -5.0, 0.0, 0.0, 0.0], "uav2": [-15.0, -15.0, -5.0, 0.0, 0.0, 0.0],
          "uav3": [-15.0, 15.0, -5.0, 0.0, 0.0, 0.0]}
VELOCITY_MASK = 0b110111000111  # position, acceleration, yaw, yaw rate ignored


@pytest.fixture(scope="module")
def service_config(tmp_path_factory):
    path = tmp_path_factory.mktemp("svc") / "svc.toml"
    path.write_text(SCENARIO_OPTIONS)
    return str(path)


@pytest.fixture(scope="module")
def service_proc(tmp_path_factory, service_config):
    """The module's service (the last test kills it: the bridge's fail-safe)."""
    port = free_port()
    proc = Proc(["serve", "--config", service_config, "--listen", ep(port)], tmp_path_factory.mktemp("svclog"))
    proc.endpoint = ep(port)
    try:
        proc.wait_line("READY", 300)  # the multirotor's three filters compile first (minutes on a loaded machine)
        yield proc
    finally:
        proc.stop()


@pytest.fixture(scope="module")
def service(service_proc):
    return service_proc.endpoint


class Parked:
    """Publishes the state parts of vehicles that are not flying (as their bridges would): every decision
    needs every part. ``with parked.flying("uav1"):`` hands uav1's part to its own bridge meanwhile."""

    def __init__(self, endpoint: str, parts: dict):
        from rta_service.service.client import RTAClient

        self.client = RTAClient(connect=[endpoint])
        self.client.wait_ready(30)
        self.parts = parts
        self.paused: set[str] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        t = 0.0
        while not self._stop.is_set():
            with self._lock:
                for agent, x in self.parts.items():
                    if agent not in self.paused:
                        self.client.publish_state(agent, t, x)
            t += 0.05
            self._stop.wait(0.05)

    @contextlib.contextmanager
    def flying(self, *agents: str):
        with self._lock:
            self.paused |= set(agents)
        try:
            yield
        finally:
            with self._lock:
                for agent in agents:  # a new clock for the part: its bridge published its own times
                    self.client.reset(agent)
                self.paused -= set(agents)

    def close(self):
        self._stop.set()
        self._t.join(2)
        self.client.close()


@pytest.fixture(scope="module")
def parked(service):
    p = Parked(service, PARKED)
    yield p
    p.close()


@pytest.fixture(scope="module")
def rig(tmp_path_factory, service, service_config, parked):
    """A bridge (agent uav4) between a recording ground station (offboard side) and a point-mass autopilot;
    it lives for the module, so uav4's state part is always there."""
    tmp_path = tmp_path_factory.mktemp("rig")
    p_off, p_ap = free_udp_port(), free_udp_port()
    autopilot = Peer(f"udpout:127.0.0.1:{p_ap}", 1, 1, vehicle=True, x0=(-10.0, 10.0, -5.0, 0.0, 0.0, 0.0))  # in the open
    gcs = Peer(f"udpin:127.0.0.1:{p_off}", 245, 190)
    br = bridge(tmp_path, f"udpout:127.0.0.1:{p_off}", f"udpin:127.0.0.1:{p_ap}", service,
                "--agent", "uav4", "--service-config", service_config)
    try:
        br.wait_line("rta-mavlink-bridge ready")
        gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT")  # the vehicle's, through the bridge
        yield gcs, autopilot, br
    finally:
        br.stop()
        gcs.close()
        autopilot.close()


def velocity(vx, vy=0.0, vz=0.0, frame=mavlink.MAV_FRAME_LOCAL_NED, mask=VELOCITY_MASK):
    return mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, 0, 0, 0, vx, vy, vz,
                                                                 0, 0, 0, 0, 0)


def _raw(msgs):
    return [bytes(m.get_msgbuf()) for m in msgs]


# ---------------------------------------------------------------------------------------------- pass-through
PASS_TYPES = ("COMMAND_LONG", "COMMAND_ACK", "PARAM_REQUEST_LIST", "PARAM_VALUE", "PARAM_SET", "MISSION_COUNT",
              "MISSION_REQUEST_INT", "MISSION_ITEM_INT", "MISSION_ACK", "MISSION_REQUEST_LIST")


def test_pass_through_unchanged_and_in_order(rig):
    gcs, autopilot, br = rig
    up = [mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
          mavlink.MAVLink_param_request_list_message(1, 1),
          mavlink.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", 7.5, mavlink.MAV_PARAM_TYPE_REAL32),
          mavlink.MAVLink_mission_count_message(1, 1, 2, mavlink.MAV_MISSION_TYPE_FENCE),
          mavlink.MAVLink_mission_item_int_message(1, 1, 0, 5, 5001, 0, 1, 4, 0, 0, 0, 473977420, 85455940, 0, 1),
          mavlink.MAVLink_mission_item_int_message(1, 1, 1, 5, 5001, 0, 1, 4, 0, 0, 0, 473978420, 85456940, 0, 1),
          mavlink.MAVLink_mission_request_list_message(1, 1, 0)]
    down = [mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 245, 190),
            *[mavlink.MAVLink_param_value_message(name, v, mavlink.MAV_PARAM_TYPE_REAL32, 3, i)
              for i, (name, v) in enumerate([(b"MPC_XY_VEL_MAX", 12.0), (b"MPC_ACC_HOR", 5.0), (b"COM_OF_LOSS_T", 0.5)])],
            mavlink.MAVLink_mission_request_int_message(245, 190, 0, mavlink.MAV_MISSION_TYPE_FENCE),
            mavlink.MAVLink_mission_ack_message(245, 190, 0, mavlink.MAV_MISSION_TYPE_FENCE)]
    for a, b in zip(up, down + [None] * len(up)):
        gcs.send(a)
        if b is not None:
            autopilot.send(b)
    end = time.monotonic() + 5
    while time.monotonic() < end and (len([m for m in autopilot.messages() if m.get_type() in PASS_TYPES]) < len(up)
                                      or len([m for m in gcs.messages() if m.get_type() in PASS_TYPES]) < len(down)):
        time.sleep(0.02)
    got_up = [m for m in autopilot.messages() if m.get_type() in PASS_TYPES]
    got_down = [m for m in gcs.messages() if m.get_type() in PASS_TYPES]
    # the exact bytes (so system/component ids and sequence numbers too), in the order sent
    assert _raw(got_up) == _raw(up)  # the sender packed each message object: its bytes are what went out
    assert _raw(got_down) == _raw(down)
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in got_up} == {(245, 190)}
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in got_down} == {(1, 1)}
    # the autopilot's own stream passes too, heartbeats unchanged
    hb = gcs.messages("HEARTBEAT")
    assert hb and all(m.get_srcSystem() == 1 and m.type == mavlink.MAV_TYPE_QUADROTOR for m in hb)
    assert gcs.messages("LOCAL_POSITION_NED")


# ---------------------------------------------------------------------------------------------- refusals
def _setpoints(autopilot, since):
    return autopilot.messages("SET_POSITION_TARGET_LOCAL_NED", since)


@pytest.mark.parametrize("bad, reason", [
    (velocity(float("nan")), "nonfinite"),
    (velocity(float("inf"), 0.0), "nonfinite"),
    (velocity(1e6), "out_of_range"),
    (velocity(1.0, frame=mavlink.MAV_FRAME_LOCAL_ENU), "wrong_frame"),
    (velocity(1.0, frame=mavlink.MAV_FRAME_GLOBAL_INT), "wrong_frame"),
    (velocity(1.0, mask=VELOCITY_MASK | 0b100000), "partial_mask"),  # vz ignored, vx vy used
    (velocity(1.0, mask=VELOCITY_MASK | 512), "force"),
])
def test_bad_setpoints_are_never_forwarded(rig, bad, reason):
    gcs, autopilot, br = rig
    for _ in range(10):  # a valid stream first: the bridge is engaged and forwards
        gcs.send(velocity(0.5))
        time.sleep(0.02)
    autopilot.wait_for(lambda m: m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and abs(m.vx - 0.5) < 1e-6)
    t_bad = time.monotonic()
    for _ in range(10):
        gcs.send(bad)
        time.sleep(0.02)
    time.sleep(0.2)
    after = _setpoints(autopilot, t_bad + 0.05)  # a valid setpoint decided just before the first bad one may land after t_bad
    assert after, "the bridge holds (a zero-velocity stream) after a refused setpoint"
    for m in after:
        assert m.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
        assert all(math.isfinite(getattr(m, f)) for f in ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz"))
        assert (m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0) and m.type_mask & 0b111000 == 0
    texts = [m.text for m in gcs.messages("STATUSTEXT", t_bad)]
    assert any(f"refused {reason}" in t for t in texts), texts
    assert {m.get_srcComponent() for m in gcs.messages("STATUSTEXT", t_bad)} == {191}  # the bridge's own


POSITION_MASK = 0b110111111000  # velocity, acceleration, yaw, yaw rate ignored


def _position(n, e, d):
    return mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, POSITION_MASK,
                                                                 n, e, d, 0, 0, 0, 0, 0, 0, 0, 0)


def test_position_setpoints_become_the_filtered_velocity_toward_them(rig):
    gcs, autopilot, br = rig
    # the rig's vehicle hovers near (-10, 10, -5): even a short hop in the open is not forwarded as it is (the
    # autopilot's position controller would fly it at its own speed), but as the decided velocity toward it
    t = time.monotonic()
    for _ in range(5):
        gcs.send(_position(-10.0, 9.0, -5.0))
        time.sleep(0.02)
    got = autopilot.wait_for(lambda m: m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.vy < -1e-3)
    assert got.type_mask & 0b111 == 0b111 and got.type_mask & 0b111000 == 0  # velocity used, position ignored
    assert not [m for m in _setpoints(autopilot, t) if m.type_mask == POSITION_MASK]
    # a target whose straight path crosses the keep-out at (8, 0): replaced by a filtered velocity setpoint
    t = time.monotonic()
    for _ in range(10):
        gcs.send(_position(10.0, 0.0, -5.0))
        time.sleep(0.02)
    time.sleep(0.1)
    after = _setpoints(autopilot, t + 0.05)
    assert after and all(m.type_mask & 0b111 == 0b111 and m.type_mask & 0b111000 == 0 for m in after)  # velocity
    assert all(math.isfinite(m.vx) and m.vx > 0.0 for m in after)  # toward the target, north-east
    for _ in range(5):  # back to a valid stream before the next test
        gcs.send(velocity(0.0))
        time.sleep(0.02)


def test_global_setpoints(rig):
    gcs, autopilot, br = rig
    vel_mask = VELOCITY_MASK
    t = time.monotonic()
    for _ in range(5):  # a global velocity setpoint: NED velocities, filtered, the message type and frame kept
        gcs.send(mavlink.MAVLink_set_position_target_global_int_message(0, 1, 1, 6, vel_mask, 0, 0, 0.0, 0.3, 0.0, 0.0,
                                                                         0, 0, 0, 0, 0))
        time.sleep(0.02)
    got = autopilot.wait_for(lambda m: m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT")
    assert (got.coordinate_frame, got.type_mask) == (6, vel_mask) and abs(got.vx - 0.3) < 1e-6
    # a global position needs the home position, which this vehicle never sent: refused, a hold
    t = time.monotonic()
    for _ in range(5):
        gcs.send(mavlink.MAVLink_set_position_target_global_int_message(0, 1, 1, 6, POSITION_MASK, 473977420,
                                                                         85455940, 10.0, 0, 0, 0, 0, 0, 0, 0, 0))
        time.sleep(0.02)
    time.sleep(0.1)
    assert not [m for m in autopilot.messages("SET_POSITION_TARGET_GLOBAL_INT", t) if m.type_mask == POSITION_MASK]
    assert [m for m in _setpoints(autopilot, t + 0.05) if (m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0)]
    assert any("refused no_home" in m.text for m in gcs.messages("STATUSTEXT", t))


def _stream(gcs, v: float, seconds: float):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        gcs.send(velocity(v))
        time.sleep(0.02)


def test_offboard_stream_lost_holds(rig):
    gcs, autopilot, br = rig
    _stream(gcs, 0.2, 0.3)
    t_last = time.monotonic()
    time.sleep(1.2)
    after = autopilot.timed("SET_POSITION_TARGET_LOCAL_NED")
    late = [(tt, m) for tt, m in after if tt > t_last + 0.5 + 0.1]  # past the offboard timeout
    assert len(late) >= 20 and all((m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0) for _, m in late)  # a hold stream
    assert any("offboard stream lost" in m.text for m in gcs.messages("STATUSTEXT", t_last))


def test_stale_state_holds(rig):
    gcs, autopilot, br = rig
    _stream(gcs, 0.2, 0.3)
    autopilot.telemetry.clear()  # the vehicle goes silent
    try:
        t_quiet = time.monotonic()
        _stream(gcs, 0.2, 0.8)
        late = [m for tt, m in autopilot.timed("SET_POSITION_TARGET_LOCAL_NED") if tt > t_quiet + 0.2 + 0.1]
        assert late and all((m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0) for m in late)  # the setpoints kept coming
        assert any("no fresh LOCAL_POSITION_NED" in m.text for m in gcs.messages("STATUSTEXT", t_quiet))
    finally:
        autopilot.telemetry.set()
    time.sleep(0.3)
    t_back = time.monotonic()
    _stream(gcs, 0.2, 0.3)  # state again: the setpoints pass again
    assert [m for m in _setpoints(autopilot, t_back) if abs(m.vx - 0.2) < 1e-6]


# ---------------------------------------------------------------------------------------------- signing
def _key(path, seed: int) -> tuple[str, bytes]:
    key = bytes((seed * 37 + i * 11) & 0xFF for i in range(32))
    path.write_text(key.hex())
    return str(path), key


def test_signing_signed_passes_unsigned_rejected(tmp_path, service, service_config, parked, rig):
    (koff_path, koff), (kap_path, kap) = _key(tmp_path / "off.key", 1), _key(tmp_path / "ap.key", 2)
    p_off, p_ap = free_udp_port(), free_udp_port()
    autopilot = Peer(f"udpout:127.0.0.1:{p_ap}", 1, 1, vehicle=True, key=kap)  # signs, and rejects unsigned
    br = bridge(tmp_path, f"udpin:127.0.0.1:{p_off}", f"udpin:127.0.0.1:{p_ap}", service, "--agent", "uav1",
                "--service-config", service_config, "--offboard-key", koff_path, "--autopilot-key", kap_path)
    try:
        with parked.flying("uav1"):
            _signing_exchange(br, autopilot, koff, kap, p_off)
    finally:
        br.stop()
        autopilot.close()
    assert br.done()["rejected"]["offboard"] >= 2 * (3 + 20)  # every message of the two unsigned senders


def _signing_exchange(br, autopilot, koff, kap, p_off):
    signed = unsigned = wrong = None
    try:
        br.wait_line("rta-mavlink-bridge ready")
        signed = Peer(f"udpout:127.0.0.1:{p_off}", 245, 190, key=koff)
        unsigned = Peer(f"udpout:127.0.0.1:{p_off}", 246, 190)
        wrong = Peer(f"udpout:127.0.0.1:{p_off}", 247, 190, key=kap)  # a key, but not this link's
        for _ in range(3):  # each sender announces itself (a udpin link answers whom it heard)
            for peer, n in ((signed, 1.0), (unsigned, 2.0), (wrong, 3.0)):
                peer.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, n, 0, 0, 0, 0, 0, 0))
            time.sleep(0.1)
        for _ in range(20):
            unsigned.send(velocity(3.0))
            wrong.send(velocity(4.0))
            time.sleep(0.02)
        # the vehicle's own stream reaches the signed ground station signed with the offboard key
        hb = signed.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1)
        assert hb.get_signed()
        time.sleep(0.3)
        cmds = autopilot.messages("COMMAND_LONG")
        assert {m.param1 for m in cmds} == {1.0} and all(m.get_signed() for m in cmds)  # re-signed for the autopilot
        assert {m.get_srcSystem() for m in cmds} == {245}  # the sender's ids kept
        assert not [m for m in autopilot.messages("SET_POSITION_TARGET_LOCAL_NED") if m.vx in (3.0, 4.0)]
        assert autopilot.bad == 0  # nothing the bridge sent the signing autopilot was unsigned or badly signed
    finally:
        for peer in (signed, unsigned, wrong):
            if peer is not None:
                peer.close()


# ---------------------------------------------------------------------------------------------- flights
FENCE, ALT, KEEP_OUT = 20.0, (1.0, 15.0), (8.0, 0.0, 2.0)
# north through the keep-out at (8, 0), then east out of the fence at e = 20
LEGS = [((4.0, 0.0, 0.0), 4.5), ((0.0, 4.0, 0.0), 7.0)]


def _sim_vehicle(log_dir, port: int, log, start=(0.0, 0.0), system_id: int = 1) -> Proc:
    p = Proc(["sim-vehicle", "--endpoint", f"udpout:127.0.0.1:{port}", "--log", str(log), "--start-airborne", "5",
              f"--start-position={start[0]},{start[1]}", "--system-id", str(system_id)], log_dir)
    p.wait_line("sim-vehicle ready")
    return p


def _true_path(log) -> np.ndarray:
    from rta_mavlink.vehicle_link import read_log

    d = read_log(log)
    return np.stack([d["n"], d["e"], d["d"]], axis=1)


def _margins(path: np.ndarray) -> dict:
    """How far inside the safe set the path stayed (negative: it left it)."""
    n, e, d = path[:, 0], path[:, 1], path[:, 2]
    return {"fence": float(np.min(FENCE - np.maximum(np.abs(n), np.abs(e)))),
            "floor": float(np.min(-d - ALT[0])), "ceiling": float(np.min(ALT[1] + d)),
            "keep_out": float(np.min(np.hypot(n - KEEP_OUT[0], e - KEEP_OUT[1]) - KEEP_OUT[2]))}


async def _mavsdk_fly(url: str, legs) -> None:
    """MAVSDK (the native binding, mavsdk 4) as the offboard controller: velocity legs at 20 Hz."""
    import asyncio

    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.plugins.offboard import VelocityNedYaw

    async with Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)) as m:
        await m.add_any_connection(url)
        system = await m.first_autopilot(20.0)
        assert system is not None, "MAVSDK found no autopilot"
        offboard = OffboardAsync(system)
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await offboard.start()
        loop = asyncio.get_running_loop()
        for v, secs in legs:
            end = loop.time() + secs
            while loop.time() < end:
                await offboard.set_velocity_ned(VelocityNedYaw(*v, 0.0))
                await asyncio.sleep(0.05)


def _fly(url: str, legs) -> None:
    import asyncio

    asyncio.run(asyncio.wait_for(_mavsdk_fly(url, legs), 60))


def test_mavsdk_through_the_bridge_never_leaves_the_safe_set(tmp_path, service, service_config, parked, rig):
    p_off, p_ap = free_udp_port(), free_udp_port()
    vehicle = _sim_vehicle(tmp_path, p_ap, tmp_path / "with.csv")
    br = bridge(tmp_path, f"udpout:127.0.0.1:{p_off}", f"udpin:127.0.0.1:{p_ap}", service, "--agent", "uav1",
                "--service-config", service_config)
    try:
        br.wait_line("rta-mavlink-bridge ready")
        with parked.flying("uav1"):
            _fly(f"udpin://127.0.0.1:{p_off}", LEGS)
    finally:
        br.stop()
        vehicle.stop()
    margins = _margins(_true_path(tmp_path / "with.csv"))
    assert min(margins.values()) >= 0.0, margins
    done = br.done()
    assert done["interventions"] > 0 and done["replaced"] > 0
    assert any(t.startswith("RTA intervening") for t in done["statustexts"])


def test_mavsdk_without_the_bridge_leaves_the_safe_set(tmp_path):
    port = free_udp_port()
    vehicle = _sim_vehicle(tmp_path, port, tmp_path / "without.csv")
    try:
        _fly(f"udpin://127.0.0.1:{port}", LEGS)
    finally:
        vehicle.stop()
    margins = _margins(_true_path(tmp_path / "without.csv"))
    assert margins["keep_out"] < -1.0 and margins["fence"] < -1.0, margins  # the same script, unfiltered


def test_a_stopped_bridge_leaves_the_vehicle_a_hold_not_its_last_setpoint(tmp_path, service, service_config, parked,
                                                                          rig):
    p_off, p_ap = free_udp_port(), free_udp_port()
    autopilot = Peer(f"udpout:127.0.0.1:{p_ap}", 1, 1, vehicle=True, x0=(15.0, -15.0, -5.0, 0.0, 0.0, 0.0))
    gcs = Peer(f"udpin:127.0.0.1:{p_off}", 245, 190)
    br = bridge(tmp_path, f"udpout:127.0.0.1:{p_off}", f"udpin:127.0.0.1:{p_ap}", service, "--agent", "uav1",
                "--service-config", service_config)
    try:
        br.wait_line("rta-mavlink-bridge ready")
        gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        with parked.flying("uav1"):
            for _ in range(15):  # south, away from every boundary: passed as it is
                gcs.send(velocity(-1.0))
                time.sleep(0.05)
            assert [m for m in _setpoints(autopilot, -1) if m.vx == -1.0], [(m.vx, m.vy, m.type_mask) for m in _setpoints(autopilot, -1)]  # the stream reached the autopilot
            t_stop = time.monotonic()
            assert br.stop() == 0
    finally:
        br.stop()
        gcs.close()
        autopilot.close()
    last = _setpoints(autopilot, -1)[-1]
    assert (last.vx, last.vy, last.vz, last.type_mask) == (0.0, 0.0, 0.0, S.HOLD_MASK), last
    assert _setpoints(autopilot, t_stop)  # it came at the stop, not from before
    assert br.done()["hold_reasons"] == {"bridge_stopped": 1}


def test_three_vehicles_commanded_to_collide_keep_separation(tmp_path, service, service_config, parked, rig):
    from rta_mavlink.offboard import OffboardScript

    starts = {"uav1": (0.0, -8.0), "uav2": (0.0, 8.0), "uav3": (-8.0, 0.0)}
    goals = {"uav1": (0.0, 3.0, 0.0), "uav2": (0.0, -3.0, 0.0), "uav3": (3.0, 0.0, 0.0)}  # all at the origin
    procs, pilots = [], {}
    with contextlib.ExitStack() as stack:
        stack.enter_context(parked.flying(*starts))
        stack.callback(_stop_all, procs, pilots)
        for i, (agent, start) in enumerate(starts.items(), 1):
            p_off, p_ap = free_udp_port(), free_udp_port()
            procs.append(_sim_vehicle(tmp_path, p_ap, tmp_path / f"{agent}.csv", start, system_id=i))
            procs.append(bridge(tmp_path, f"udpout:127.0.0.1:{p_off}", f"udpin:127.0.0.1:{p_ap}", service,
                                "--agent", agent, "--service-config", service_config))
            pilots[agent] = OffboardScript(f"udpin:127.0.0.1:{p_off}", target_system=i)
        for p in procs[1::2]:
            p.wait_line("rta-mavlink-bridge ready")
        for pilot in pilots.values():
            pilot.wait_vehicle(20)
        results: dict = {}
        threads = [threading.Thread(target=_offboard_leg, args=(pilots[a], goals[a], results, a)) for a in starts]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert results == {a: 0 for a in starts}  # every vehicle took OFFBOARD (MAV_RESULT_ACCEPTED) and flew
        tracks = {a: pilots[a].track() for a in starts}
    # the vehicles' telemetry on one clock (the test's), resampled together: 50 Hz, so at 6 m/s closing speed
    # two samples 10 ms apart differ by 6 cm at most (the tolerance)
    t0 = max(tr[0][0] for tr in tracks.values())
    t1 = min(tr[0][-1] for tr in tracks.values())
    grid = np.arange(t0, t1, 0.005)
    pos = {a: np.stack([np.interp(grid, tt, xx[:, k]) for k in range(2)], axis=1) for a, (tt, xx) in tracks.items()}
    gaps = [float(np.min(np.linalg.norm(pos[a] - pos[b], axis=1)))
            for a, b in (("uav1", "uav2"), ("uav1", "uav3"), ("uav2", "uav3"))]
    assert min(gaps) >= 2.0 - 0.06, gaps
    # they did close in: each ended much nearer the meeting point than it started (8 m away)
    assert all(np.linalg.norm(p[-1]) < 5.0 for p in pos.values()), {a: p[-1] for a, p in pos.items()}
    # and the true paths agree: no vehicle left the safe set of its own (fence, floor, keep-out)
    for a in starts:
        assert min(_margins(_true_path(tmp_path / f"{a}.csv")).values()) >= 0.0, a


def _stop_all(procs, pilots):
    for pilot in pilots.values():
        pilot.close()
    for p in procs:
        p.stop()


def _offboard_leg(pilot, v, results: dict, agent: str):
    """One vehicle's pilot (a thread): OFFBOARD, then ``v`` for 6 s; the mode's result in ``results``."""
    results[agent] = pilot.set_mode_offboard()
    if results[agent] == 0:
        pilot.fly(lambda t, x: np.array(v), duration=6.0)


# ---------------------------------------------------------------------------------------------- fail-safe
def test_service_killed_mid_flight_holds_within_one_deadline(rig, service_proc):
    """Last in the module: it kills the module's service."""
    import signal as sig

    gcs, autopilot, br = rig
    stop = threading.Event()

    def stream():
        while not stop.is_set():
            gcs.send(velocity(1.0))
            time.sleep(0.02)

    t = threading.Thread(target=stream, daemon=True)
    t.start()
    try:
        autopilot.wait_for(lambda m: m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and abs(m.vx - 1.0) < 1e-6)
        time.sleep(0.5)
        t_kill = time.monotonic()
        service_proc.stop(sig.SIGKILL)
        time.sleep(1.0)
    finally:
        stop.set()
        t.join(2)
    after = [(tt, m) for tt, m in autopilot.timed("SET_POSITION_TARGET_LOCAL_NED") if tt >= t_kill]
    holds = [tt for tt, m in after if (m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0)]
    assert holds and holds[0] - t_kill <= 0.1 + 0.04 + 0.06, (holds[:1], t_kill)  # deadline + 2 periods + slack
    # from the first hold on, nothing but holds, and a stream of them (the autopilot stays in offboard)
    assert all((m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0) for tt, m in after if tt >= holds[0])
    assert len(holds) >= 20
    crit = [m for m in gcs.messages("STATUSTEXT", t_kill) if m.severity == mavlink.MAV_SEVERITY_CRITICAL]
    assert crit and "service silent" in crit[0].text

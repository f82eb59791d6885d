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
                       telemetry_hz=50.0, physics_hz=100.0)
    with link:            # start(): a thread runs the loop in real time; stop() ends it and closes the log
        link.vehicle.state / link.fence_items() / link.counters   # read under link.lock
    read_log("path.csv") -> dict of numpy arrays, one per column below

It speaks MAVLink 2 (pymavlink, ``common`` dialect): HEARTBEAT 1 Hz (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4 or
_ARDUPILOTMEGA, custom modes as the real autopilot encodes them), LOCAL_POSITION_NED and ATTITUDE at
``telemetry_hz``, GLOBAL_POSITION_INT 10 Hz, HOME_POSITION 1 Hz (and on request), SYS_STATUS /
EXTENDED_SYS_STATE 1 Hz; COMMAND_LONG / COMMAND_INT with COMMAND_ACK (ARM_DISARM, NAV_TAKEOFF, NAV_LAND,
DO_SET_MODE, REQUEST_MESSAGE, SET_MESSAGE_INTERVAL; others UNSUPPORTED), SET_MODE, PARAM_* (a small
parameter table), TIMESYNC, SET_POSITION_TARGET_LOCAL_NED (target system must be ours or 0), and the
mission protocol (MISSION_COUNT / REQUEST_INT / ITEM_INT / ACK / REQUEST_LIST / CLEAR_ALL) for every
mission type; a FENCE upload must hold only fence items (MAV_CMD_NAV_FENCE_*).

The command line (:mod:`rta_mavlink.vehicle_cli`): ``rta-service sim-vehicle --endpoint URL
[--system-id 1] [--flavour px4|ardupilot] [--log PATH.csv] [--duration S] [--offboard-timeout S]
[--loss-action hold|land] [--start-airborne ALT_M] [--start-position N,E] [--home LAT,LON,ALT]
[--accel-horizontal 5] [--accel-vertical 3] [--tilt-max 35] [--k-v 2] [--telemetry-hz 50]``; prints
``sim-vehicle ready endpoint=URL system_id=N`` once its endpoint is open, runs until SIGINT/SIGTERM or
``--duration``, then closes the log and prints ``sim-vehicle done``.

Log (CSV, one row per physics step, header first, flushed at least every 0.2 s and on exit):
``t,n,e,d,vn,ve,vd,an,ae,ad,yaw,armed,mode`` — ``t`` seconds since the vehicle started, the TRUE state
(not the telemetry), ``armed`` 0/1, ``mode`` a name from ``MODES``.

The scenario the bridge serves (``rta_service.zoo.multirotor``, registered ``"multirotor"``): agents
``uav1..uavN``, per agent state ``[n, e, d, vn, ve, vd]``, control ``[an, ae, ad]`` (m/s²); options (plain
data, all optional): ``n_vehicles``, ``dt``, ``accel_horizontal`` (|an|, |ae| bound), ``accel_vertical``,
``k_v`` (the bridge's conversion ``a_des = k_v·(v_sp − v)``, ``v_sp_safe = v + a_safe/k_v``),
``brake_fraction``, ``margin``, ``fence_box = [n_min, n_max, e_min, e_max]`` or ``fence_polygon = [[n, e], ...]``,
``alt_min``, ``alt_max``, ``keep_outs = [[n, e, radius], ...]``, ``speed_max``, ``separation``, ``x0``,
``targets``. Fence items → options: ``rta_mavlink.fence.fence_options(items, home)`` (flat earth about
home, see that module).
"""

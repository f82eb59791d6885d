"""``rta-service sim-vehicle``: the simulated multirotor on a MAVLink endpoint (flags → :class:`SimVehicleOptions`
→ :func:`main`). The flags and the log are listed in :mod:`rta_mavlink.sim_vehicle`'s docstring."""

from __future__ import annotations

import math
import signal
from dataclasses import dataclass, field

from rta_service import flags

ENDPOINT_SCHEMES = ("udpin:", "udpout:", "tcp:", "tcpin:")


@dataclass
class SimVehicleOptions:
    """What ``sim-vehicle`` runs, apart from argparse."""

    endpoint: str
    system_id: int = 1
    log: str | None = None
    duration: float | None = None
    telemetry_hz: float = 50.0
    vehicle: dict = field(default_factory=dict)  # VehicleConfig's fields
    key_file: str | None = None  # MAVLink 2 signing key (64 hex digits or 32 raw bytes)
    require_signing: bool = True  # with a key: unsigned incoming messages are dropped


def _numbers(flag: str, text: str, count: int) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != count or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{flag} needs {count} comma-separated finite numbers, got {text!r}")
    return vals


def options_from_args(args) -> SimVehicleOptions:
    if not args.endpoint.startswith(ENDPOINT_SCHEMES):
        raise ValueError(f"--endpoint must start with one of {', '.join(ENDPOINT_SCHEMES)} (pymavlink's form, "
                         f"e.g. udpout:127.0.0.1:14540), got {args.endpoint!r}")
    if not 1 <= args.system_id <= 255:
        raise ValueError(f"--system-id must be in 1..255, got {args.system_id}")
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration must be > 0 s, got {args.duration}")
    veh = {"flavour": args.flavour, "loss_action": args.loss_action, "offboard_timeout": args.offboard_timeout,
           "accel_horizontal": args.accel_horizontal, "accel_vertical": args.accel_vertical,
           "tilt_max_deg": args.tilt_max, "k_v": args.k_v}
    n, e = _numbers("--start-position", args.start_position, 2)
    if args.start_airborne is not None:
        if not args.start_airborne > 0:
            raise ValueError(f"--start-airborne needs an altitude > 0 m, got {args.start_airborne}")
        veh.update(start_airborne=True, start_position=(n, e, -args.start_airborne))
    else:
        veh["start_position"] = (n, e, 0.0)
    if args.home is not None:
        veh["home"] = _numbers("--home", args.home, 3)
    from rta_mavlink.sim_vehicle import VehicleConfig

    VehicleConfig(**veh)  # a bad combination is a usage error here, not a crash in main
    if args.allow_unsigned and not args.key:
        raise ValueError("--allow-unsigned needs --key")
    if args.key:
        from rta_mavlink.mavlink_io import read_key

        read_key(args.key, "--key")  # an unreadable or malformed key file is a usage error (LinkError is a ValueError)
    return SimVehicleOptions(args.endpoint, args.system_id, args.log, args.duration, args.telemetry_hz, veh,
                             args.key, not args.allow_unsigned)


def main(opts: SimVehicleOptions) -> int:
    from rta_mavlink.sim_vehicle import SimVehicle, VehicleConfig
    from rta_mavlink.vehicle_link import VehicleLink

    key = None
    if opts.key_file:
        from rta_mavlink.mavlink_io import read_key

        key = read_key(opts.key_file, "--key")
    link = VehicleLink(SimVehicle(VehicleConfig(**opts.vehicle)), opts.endpoint, system_id=opts.system_id,
                       log_path=opts.log, telemetry_hz=opts.telemetry_hz, physics_hz=max(100.0, opts.telemetry_hz),
                       signing_key=key, require_signing=opts.require_signing)

    def on_signal(signum, frame):
        link._stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    link.open()
    print(f"sim-vehicle ready endpoint={opts.endpoint} system_id={opts.system_id}", flush=True)
    try:
        link.run(opts.duration)
    finally:
        link.close()
    s = link.vehicle.state
    print(f"sim-vehicle done t={s.t:.2f} mode={s.mode} armed={int(s.armed)} fallbacks={link.vehicle.fallbacks} "
          f"setpoints={link.counters['setpoints']} refused={link.counters['setpoints_refused']}", flush=True)
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("sim-vehicle", help="a simulated PX4/ArduPilot-like multirotor on a MAVLink endpoint")
    p.add_argument("--endpoint", required=True,
                   help="pymavlink endpoint: udpin:HOST:PORT (listen), udpout:HOST:PORT (send to), tcp:HOST:PORT, "
                        "tcpin:HOST:PORT")
    p.add_argument("--system-id", dest="system_id", type=int, default=1, help="MAVLink system id (default 1)")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4",
                   help="px4: OFFBOARD, stream loss after 0.5 s; ardupilot: GUIDED, 3 s (default px4)")
    p.add_argument("--log", default=None, metavar="PATH.csv", help="write the true path (CSV) here")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: run until signalled)")
    p.add_argument("--offboard-timeout", dest="offboard_timeout", type=float, default=None,
                   help="seconds without a setpoint before the fallback (default 0.5 px4 / 3.0 ardupilot)")
    p.add_argument("--loss-action", dest="loss_action", choices=("hold", "land"), default="hold",
                   help="what the vehicle does when the setpoint stream stops (default hold)")
    p.add_argument("--start-airborne", dest="start_airborne", type=float, default=None, metavar="ALT_M",
                   help="start armed and holding at this altitude (default: on the ground, disarmed)")
    p.add_argument("--start-position", dest="start_position", default="0,0", metavar="N,E", help="start n,e in m")
    p.add_argument("--home", default=None, metavar="LAT,LON,ALT", help="home (NED origin), degrees and m AMSL")
    p.add_argument("--accel-horizontal", dest="accel_horizontal", type=float, default=5.0,
                   help="horizontal acceleration limit, norm, m/s² (default 5)")
    p.add_argument("--accel-vertical", dest="accel_vertical", type=float, default=3.0,
                   help="vertical acceleration limit, m/s² (default 3)")
    p.add_argument("--tilt-max", dest="tilt_max", type=float, default=35.0, help="tilt limit in degrees (default 35)")
    p.add_argument("--k-v", dest="k_v", type=float, default=2.0, help="velocity tracking gain, 1/s (default 2)")
    p.add_argument("--telemetry-hz", dest="telemetry_hz", type=float, default=50.0,
                   help="LOCAL_POSITION_NED / ATTITUDE rate (default 50)")
    p.add_argument("--key", default=None, metavar="PATH",
                   help="MAVLink 2 signing key file (64 hex digits or 32 raw bytes): sign everything sent and drop "
                        "unsigned or badly signed incoming messages")
    p.add_argument("--allow-unsigned", dest="allow_unsigned", action="store_true",
                   help="with --key: accept unsigned incoming messages too")
    p.set_defaults(func=flags.command(options_from_args, main))


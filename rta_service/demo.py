"""``rta-service demo``: the project's main job on embedded defaults, with no argument needed.

The paper's 5-deputy inspection as a co-simulation: the bundled CWH FMU
(built if needed) is each deputy's plant, an RTA service is started in peer
mode on a free loopback port, and every filter decision (one per deputy per
step, 2000 steps) is a request to it over Zenoh. It is ``cosim`` with the
scenario, filter kind and mode fixed (:func:`rta_service.cosim.cli.main`).

``rta-service demo mavlink``: the MAVLink bridge (``bridges/rta_mavlink``,
docs/mavlink.md) on loopback: a simulated vehicle flown at a keep-out and out
through its fence, with and without the bridge
(:mod:`rta_mavlink.demo_flight`). ``rta-service demo`` itself is unchanged: the
sub-command is optional.
"""

from __future__ import annotations

from rta_service import flags
from rta_service.cosim.cli import EXIT_ERROR, add_run_flags, main, options_from_args

SCENARIO = "inspection"
FILTER_KIND = "explicit_asif"


def demo_options(args):
    """``cosim``'s options with the demo's scenario, filter kind and mode (raises ConfigError)."""
    return options_from_args(args, scenario=SCENARIO, filter_kind=FILTER_KIND, local=False, demo=True)


def add_commands(subparsers) -> None:
    d = subparsers.add_parser(
        "demo", help="the 5-deputy inspection: 5 FMU plants, every decision over Zenoh (no arguments needed)",
        description="Builds the CWH FMU if needed, starts the RTA service (peer mode, subprocess), runs the 5-deputy "
                    "inspection with one FMU plant per deputy and one service request per deputy per step, "
                    "prints the summary and writes summary.json, trajectory.npz and figures.")
    add_run_flags(d, "rta-demo-out", "number of steps (default 2000)")
    d.set_defaults(func=flags.command(demo_options, main, usage_status=EXIT_ERROR))
    try:  # the bridge is its own package (bridges/): without it, `demo` is just the inspection
        from rta_mavlink import demo_flight
    except ImportError:
        return
    sub = d.add_subparsers(dest="demo", metavar="{mavlink}", help="another demo instead of the inspection (optional)")
    demo_flight.add_parser(sub)

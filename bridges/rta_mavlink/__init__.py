"""rta_mavlink: the RTA safety filter between an offboard controller and a MAVLink autopilot.

Installed by the project's ``pyproject.toml`` from ``bridges/``; see ``docs/mavlink.md``.
"""

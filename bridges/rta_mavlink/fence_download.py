"""Download the vehicle's fence (mission protocol, ``MAV_MISSION_TYPE_FENCE``) and its home, before bridging.

So the RTA enforces the fence the pilot uploaded: ``rta-mavlink-bridge
--write-service-config svc.toml`` downloads the fence and the home position
from the vehicle, turns them into the multirotor scenario's options
(``rta_mavlink.fence.fence_options``) and writes the service's TOML
(``rta-service serve --config svc.toml``); ``--fence vehicle`` downloads it again
when the bridge starts and refuses to bridge unless it equals the fence of the
service configuration the bridge was given (:func:`fence_mismatch`).

The exchange (the client side of https://mavlink.io/en/services/mission.html):
``MISSION_REQUEST_LIST(type=FENCE)`` → ``MISSION_COUNT(n)``; for each ``i``:
``MISSION_REQUEST_INT(i)`` → ``MISSION_ITEM_INT(i)``; then ``MISSION_ACK(ACCEPTED)``.
Each request is sent again after 0.5 s without an answer, up to 5 times; a
``MISSION_ACK`` with an error, a wrong item or no answer is a :class:`FenceError`.
The home is the vehicle's ``HOME_POSITION`` (asked for with
``MAV_CMD_REQUEST_MESSAGE`` if it does not come by itself).
"""

from __future__ import annotations

import math
import time

from rta_mavlink.mavlink_io import Link, mavlink

FENCE = mavlink.MAV_MISSION_TYPE_FENCE
FENCE_KEYS = ("fence_box", "fence_polygon", "keep_outs")  # what a MAVLink fence gives (no altitudes)
RETRY_S = 0.5
RETRIES = 5


class FenceError(RuntimeError):
    """The fence (or home) could not be downloaded: says what was missing."""


class _Requester:
    """Sends the bridge's own requests to the autopilot on ``link`` and waits for the answer."""

    def __init__(self, link: Link, sysid: int, compid: int, component: int):
        self.link, self.sysid, self.compid, self.component = link, sysid, compid, component
        self.seq = 0

    def send(self, msg) -> None:
        self.seq = (self.seq + 1) & 0xFF
        self.link.send_message(msg, self.sysid, self.component, self.seq)

    def ask(self, msg, want, what: str):
        """Send ``msg`` until a message ``want(m)`` accepts arrives (retried); returns it."""
        for _ in range(RETRIES):
            self.send(msg)
            end = time.monotonic() + RETRY_S
            while time.monotonic() < end:
                m = self.link.recv(max(0.0, end - time.monotonic()))
                if m is None:
                    continue
                if m.get_type() == "MISSION_ACK" and getattr(m, "mission_type", FENCE) == FENCE and m.type != 0:
                    raise FenceError(f"the vehicle refused the fence download at {what} (MISSION_ACK type {m.type})")
                if want(m):
                    return m
        raise FenceError(f"no answer to {what} after {RETRIES} tries of {RETRY_S} s")


def wait_heartbeat(link: Link, timeout: float):
    """The autopilot's first HEARTBEAT (a udpin link can only send once it has heard its peer)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = link.recv(max(0.0, end - time.monotonic()))
        if m is not None and m.get_type() == "HEARTBEAT" and m.type != mavlink.MAV_TYPE_GCS:
            return m
    raise FenceError(f"no HEARTBEAT from the autopilot on {link.spec.url} within {timeout} s")


def download(link: Link, component: int = 191, timeout: float = 10.0):
    """``(items, home)``: the fence's ``MISSION_ITEM_INT`` messages in order and ``(lat°, lon°, alt m AMSL)``."""
    hb = wait_heartbeat(link, timeout)
    sysid, compid = hb.get_srcSystem(), hb.get_srcComponent()
    req = _Requester(link, sysid, compid, component)
    count = req.ask(mavlink.MAVLink_mission_request_list_message(sysid, compid, FENCE),
                    lambda m: m.get_type() == "MISSION_COUNT" and getattr(m, "mission_type", FENCE) == FENCE,
                    "MISSION_REQUEST_LIST").count
    items = []
    for i in range(count):
        items.append(req.ask(mavlink.MAVLink_mission_request_int_message(sysid, compid, i, FENCE),
                             lambda m, i=i: m.get_type() == "MISSION_ITEM_INT" and m.seq == i
                             and getattr(m, "mission_type", FENCE) == FENCE, f"MISSION_REQUEST_INT {i}"))
    req.send(mavlink.MAVLink_mission_ack_message(sysid, compid, mavlink.MAV_MISSION_ACCEPTED, FENCE))
    home = req.ask(mavlink.MAVLink_command_long_message(sysid, compid, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                        mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0),
                   lambda m: m.get_type() == "HOME_POSITION", "HOME_POSITION")
    return items, (home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3)


def fence_part(options: dict) -> dict:
    """The fence keys of a scenario's options (what the vehicle's fence gives)."""
    return {k: options[k] for k in FENCE_KEYS if options.get(k) is not None}


def _close(a, b, tol: float) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_close(x, y, tol) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isfinite(a) and math.isfinite(b) and abs(float(a) - float(b)) <= tol
    return a == b


def fence_mismatch(downloaded: dict, configured: dict, tol: float = 0.05) -> str | None:
    """None when the two options' fences agree within ``tol`` m, else what differs."""
    got, want = fence_part(downloaded), fence_part(configured)
    for key in FENCE_KEYS:
        if (key in got) != (key in want) or (key in got and not _close(got[key], want[key], tol)):
            return f"{key}: the vehicle's fence gives {got.get(key)!r}, the service configuration {want.get(key)!r}"
    return None


def toml_value(v) -> str:
    """A plain-data value (number, bool, string, lists of them) in TOML."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"{v!r} has no TOML form the service reads")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(e) for e in v) + "]"
    raise ValueError(f"{type(v).__name__} {v!r} is not plain data")


def service_config_text(options: dict, scenario: str = "multirotor", header: str = "") -> str:
    """A service configuration (``rta-service serve --config``) whose ``[scenario] options`` are ``options``."""
    lines = [f"# {line}" for line in header.splitlines()] + ["[scenario]", f"name = {toml_value(scenario)}", "",
                                                              "[scenario.options]"]
    lines += [f"{k} = {toml_value(v)}" for k, v in options.items()]
    return "\n".join(lines) + "\n"


def upload(link: Link, items, component: int = 191, timeout: float = 10.0) -> None:
    """Upload fence ``items`` (``rta_mavlink.fence.MissionItem``) to the vehicle, as a ground station does
    (``MISSION_COUNT`` → the vehicle asks for each item → ``MISSION_ACK``); the demo's pilot uses it."""
    hb = wait_heartbeat(link, timeout)
    sysid, compid = hb.get_srcSystem(), hb.get_srcComponent()
    req = _Requester(link, sysid, compid, component)
    items = list(items)
    msgs = [mavlink.MAVLink_mission_item_int_message(sysid, compid, i, it.frame, it.command, 0, 1, it.param1, it.param2,
                                                     it.param3, it.param4, it.x, it.y, it.z, FENCE)
            for i, it in enumerate(items)]
    want = req.ask(mavlink.MAVLink_mission_count_message(sysid, compid, len(msgs), FENCE),
                   lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST")
                   and getattr(m, "mission_type", FENCE) == FENCE, "MISSION_COUNT")
    while True:
        if want.get_type() == "MISSION_ACK":
            return
        if not 0 <= want.seq < len(msgs):
            raise FenceError(f"the vehicle asked for fence item {want.seq} of {len(msgs)}")
        want = req.ask(msgs[want.seq], lambda m: (m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST")
                                                  or (m.get_type() == "MISSION_ACK" and m.type == 0))
                       and getattr(m, "mission_type", FENCE) == FENCE, f"MISSION_ITEM_INT {want.seq}")

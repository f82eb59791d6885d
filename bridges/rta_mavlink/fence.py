"""Geofences between MAVLink and the multirotor scenario: fence mission items ↔ plain scenario options.

**Coordinates.** The scenario works in local NED about home (``n`` north, ``e`` east, ``d`` down, metres).
A fence item gives latitude/longitude (``x``/``y``, degE7 in ``MISSION_ITEM_INT``). The conversion is
flat earth about home (an equirectangular projection on a sphere of the WGS-84 equatorial radius
``R = 6378137 m``)::

    n = R·(lat − lat_home),  e = R·cos(lat_home)·(lon − lon_home)     (angles in radians)
    lat = lat_home + n/R,    lon = lon_home + e/(R·cos(lat_home))      (the exact inverse)

Its error against the ellipsoid grows with the distance from home: at 1 km about 0.3 % of the distance
in ``n`` (the ellipsoid's meridian radius differs from R by up to 0.7 %) and the curvature's ``d²/(2R)``
≈ 8 cm vertically; size the scenario ``margin`` for fences that are km from home. PX4 and ArduPilot use
azimuthal-equidistant / flat-earth projections of the same order near home.

**Fence items → options** (:func:`fence_options`), conservative wherever the scenario's shapes differ:

- ``MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION`` (5001, ``param1`` = vertex count, consecutive items):
  ``fence_polygon`` (must be convex; at most one inclusion zone);
- ``MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION`` (5003, ``param1`` = radius m): the regular polygon of
  ``circle_sides`` vertices INSCRIBED in the circle (inside it: never looser);
- ``MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION`` (5004): a keep-out cylinder ``[n, e, radius]``;
- ``MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION`` (5002): the cylinder CIRCUMSCRIBING the polygon
  (centroid of the vertices, radius to the farthest vertex: it covers the polygon);
- ``MAV_CMD_NAV_FENCE_RETURN_POINT`` (5000): ignored (the RTA has no use for it).

Anything else (another command, a non-convex or degenerate inclusion polygon, two inclusion zones,
a radius ≤ 0, a vertex count that does not match) is a :class:`FenceError` naming the item.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EARTH_RADIUS = 6378137.0  # m, WGS-84 equatorial
FENCE_RETURN_POINT, POLYGON_INCLUSION, POLYGON_EXCLUSION, CIRCLE_INCLUSION, CIRCLE_EXCLUSION = 5000, 5001, 5002, 5003, 5004
FENCE_COMMANDS = (FENCE_RETURN_POINT, POLYGON_INCLUSION, POLYGON_EXCLUSION, CIRCLE_INCLUSION, CIRCLE_EXCLUSION)
MISSION_TYPE_MISSION, MISSION_TYPE_FENCE, MISSION_TYPE_RALLY, MISSION_TYPE_ALL = 0, 1, 2, 255
FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT = 0, 3, 5, 6
GLOBAL_FRAMES = (FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT)


class FenceError(ValueError):
    """A fence that cannot be turned into scenario options; the message names the item and the fix."""


@dataclass(frozen=True)
class Home:
    """The NED origin: latitude and longitude in degrees, altitude in m AMSL."""

    lat: float
    lon: float
    alt: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.lat) and abs(self.lat) < 89.0 and math.isfinite(self.lon) and abs(self.lon) <= 180
                and math.isfinite(self.alt)):
            raise FenceError(f"home must be a finite latitude in (-89, 89)°, longitude in [-180, 180]° and altitude, "
                             f"got {self.lat}, {self.lon}, {self.alt}")


def ned_from_global(lat: float, lon: float, alt: float, home: Home) -> np.ndarray:
    """``[n, e, d]`` (m) of a point given in degrees and m AMSL (flat earth about ``home``)."""
    lat0 = math.radians(home.lat)
    n = EARTH_RADIUS * math.radians(lat - home.lat)
    dlon = (lon - home.lon + 180.0) % 360.0 - 180.0
    e = EARTH_RADIUS * math.cos(lat0) * math.radians(dlon)
    return np.array([n, e, home.alt - alt])


def global_from_ned(ned, home: Home) -> tuple[float, float, float]:
    """``(lat°, lon°, alt m AMSL)`` of a local NED point (the inverse of :func:`ned_from_global`)."""
    n, e, d = (float(v) for v in ned)
    lat = home.lat + math.degrees(n / EARTH_RADIUS)
    lon = home.lon + math.degrees(e / (EARTH_RADIUS * math.cos(math.radians(home.lat))))
    return lat, (lon + 180.0) % 360.0 - 180.0, home.alt - d


@dataclass(frozen=True)
class MissionItem:
    """One mission item in the MISSION_ITEM_INT form (``x``/``y`` degE7 for global frames)."""

    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = MISSION_TYPE_FENCE
    current: int = 0
    autocontinue: int = 1

    @staticmethod
    def from_message(msg, mission_type: int | None = None) -> "MissionItem":
        """From a pymavlink MISSION_ITEM_INT (or the float MISSION_ITEM: degrees → degE7)."""
        scale = 1 if msg.get_type() == "MISSION_ITEM_INT" else 1e7
        mt = getattr(msg, "mission_type", MISSION_TYPE_MISSION) if mission_type is None else mission_type
        return MissionItem(int(msg.seq), int(msg.frame), int(msg.command), float(msg.param1), float(msg.param2),
                           float(msg.param3), float(msg.param4), int(round(msg.x * scale)), int(round(msg.y * scale)),
                           float(msg.z), int(mt), int(msg.current), int(msg.autocontinue))

    def lat_lon(self) -> tuple[float, float]:
        return self.x / 1e7, self.y / 1e7


def _get(item, name):
    return item[name] if isinstance(item, dict) else getattr(item, name)


def _lat_lon(item) -> tuple[float, float]:
    """Degrees from an item's ``x``/``y``: degE7 integers (MISSION_ITEM_INT) or degrees (|value| ≤ 180)."""
    x, y = float(_get(item, "x")), float(_get(item, "y"))
    if abs(x) > 1000 or abs(y) > 1000:
        return x / 1e7, y / 1e7
    return x, y


def check_fence_items(items) -> None:
    """Raise :class:`FenceError` unless ``items`` is a well-formed fence (commands, counts, radii, frames)."""
    items = list(items)
    i = 0
    while i < len(items):
        it = items[i]
        cmd = int(_get(it, "command"))
        where = f"fence item {i} (command {cmd})"
        if cmd not in FENCE_COMMANDS:
            raise FenceError(f"{where}: not a fence command; a fence holds only MAV_CMD_NAV_FENCE_* items {FENCE_COMMANDS}")
        if int(_get(it, "frame")) not in GLOBAL_FRAMES:
            raise FenceError(f"{where}: frame {_get(it, 'frame')} is not a global frame {GLOBAL_FRAMES}")
        lat, lon = _lat_lon(it)
        if not (math.isfinite(lat) and abs(lat) <= 90 and math.isfinite(lon) and abs(lon) <= 180):
            raise FenceError(f"{where}: latitude/longitude {lat}, {lon} out of range")
        if cmd in (CIRCLE_INCLUSION, CIRCLE_EXCLUSION):
            r = float(_get(it, "param1"))
            if not (math.isfinite(r) and r > 0):
                raise FenceError(f"{where}: the circle radius (param1) must be > 0 m, got {r}")
        if cmd in (POLYGON_INCLUSION, POLYGON_EXCLUSION):
            count = _get(it, "param1")
            if not (float(count).is_integer() and count >= 3):
                raise FenceError(f"{where}: param1 must be the polygon's vertex count (>= 3), got {count}")
            group = items[i:i + int(count)]
            if len(group) != int(count) or any(int(_get(g, "command")) != cmd or float(_get(g, "param1")) != count
                                               for g in group):
                raise FenceError(f"{where}: a polygon of {int(count)} vertices needs {int(count)} consecutive items "
                                 f"with command {cmd} and param1 = {int(count)}")
            i += int(count)
            continue
        i += 1


def _convex_ccw(ne: np.ndarray, what: str) -> np.ndarray:
    """The vertices in positive orientation in (n, e) coordinates (clockwise seen from above), checked convex."""
    n = len(ne)

    def cross(a, b):
        return float(a[0] * b[1] - a[1] * b[0])

    turns = [cross(ne[(k + 1) % n] - ne[k], ne[(k + 2) % n] - ne[(k + 1) % n]) for k in range(n)]
    area = 0.5 * sum(cross(ne[k], ne[(k + 1) % n]) for k in range(n))
    if abs(area) < 1e-6:
        raise FenceError(f"{what}: the polygon is degenerate (area {area:.3g} m²)")
    sign = 1.0 if area > 0 else -1.0
    if any(sign * c < -1e-9 for c in turns):
        raise FenceError(f"{what}: the inclusion polygon is not convex; the RTA enforces convex inclusion fences "
                         f"(split it, or upload its convex part)")
    return ne if sign > 0 else ne[::-1]


def fence_options(items, home: Home, circle_sides: int = 16) -> dict:
    """The multirotor scenario's ``fence_polygon`` / ``keep_outs`` options from fence items (module docstring)."""
    if not isinstance(home, Home):
        home = Home(*home)
    items = list(items)
    check_fence_items(items)
    polygon, keep_outs, i = None, [], 0
    while i < len(items):
        it = items[i]
        cmd = int(_get(it, "command"))
        if cmd in (POLYGON_INCLUSION, POLYGON_EXCLUSION):
            count = int(_get(it, "param1"))
            ne = np.array([ned_from_global(*_lat_lon(g), home.alt, home)[:2] for g in items[i:i + count]])
            if cmd == POLYGON_INCLUSION:
                if polygon is not None:
                    raise FenceError(f"fence item {i}: a second inclusion zone; the RTA enforces one convex inclusion "
                                     f"polygon or circle")
                polygon = _convex_ccw(ne, f"fence item {i}")
            else:
                c = ne.mean(axis=0)
                keep_outs.append([float(c[0]), float(c[1]), float(np.max(np.linalg.norm(ne - c, axis=1)))])
            i += count
            continue
        if cmd in (CIRCLE_INCLUSION, CIRCLE_EXCLUSION):
            c = ned_from_global(*_lat_lon(it), home.alt, home)
            r = float(_get(it, "param1"))
            if cmd == CIRCLE_EXCLUSION:
                keep_outs.append([float(c[0]), float(c[1]), r])
            else:
                if polygon is not None:
                    raise FenceError(f"fence item {i}: a second inclusion zone; the RTA enforces one convex inclusion "
                                     f"polygon or circle")
                ang = 2 * np.pi * np.arange(circle_sides) / circle_sides
                polygon = np.stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang)], axis=1)
        i += 1
    out: dict = {}
    if polygon is not None:
        out["fence_polygon"] = [[float(a), float(b)] for a, b in polygon]
    if keep_outs:
        out["keep_outs"] = keep_outs
    return out


def fence_items(home: Home, polygon=None, keep_outs=(), frame: int = FRAME_GLOBAL_INT) -> list[MissionItem]:
    """Fence mission items for an inclusion polygon (``[[n, e], ...]``) and exclusion circles (``[[n, e, r], ...]``)."""
    if not isinstance(home, Home):
        home = Home(*home)
    out: list[MissionItem] = []

    def add(command, n, e, param1):
        lat, lon, _ = global_from_ned([n, e, 0.0], home)
        out.append(MissionItem(len(out), frame, command, float(param1), x=int(round(lat * 1e7)),
                               y=int(round(lon * 1e7))))

    if polygon is not None:
        for n, e in polygon:
            add(POLYGON_INCLUSION, n, e, len(polygon))
    for n, e, r in keep_outs:
        add(CIRCLE_EXCLUSION, n, e, r)
    return out

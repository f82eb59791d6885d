"""The static safe set of the multirotor scenario's options, for the targets and straight paths of commands.

``check(p0, p1)`` says whether a segment (a take-off's climb: :mod:`rta_mavlink.commands`)
stays inside the fence (``fence_box = [n_min, n_max, e_min, e_max]``
or ``fence_polygon = [[n, e], ...]``), between ``alt_min`` and ``alt_max``
(altitude = −d), and outside every keep-out cylinder (``keep_outs = [[n, e, radius], ...]``,
all altitudes), each by ``margin`` m (the scenario's option, default 0). The rest
of the safe set (speed limit, separation, braking distance) is the service's; position
setpoints are never forwarded as they are (the bridge sends the filtered velocity toward
them), so no path here stands in for its decision. Everything here is exact for
segments: a box and an altitude band are convex (both ends inside suffice),
a polygon is crossed by the segment or not, and a cylinder's distance to the
segment is the 2-D point-to-segment distance.
"""

from __future__ import annotations

from typing import Callable

import numpy as np


def _seg_point_distance(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    ab = b - a
    den = float(ab @ ab)
    s = 0.0 if den == 0.0 else min(1.0, max(0.0, float((c - a) @ ab) / den))
    return float(np.linalg.norm(a + s * ab - c))


def _point_in_polygon(p: np.ndarray, poly: np.ndarray) -> bool:
    inside = False
    n = len(poly)
    for i in range(n):
        (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % n]
        if (y1 > p[1]) != (y2 > p[1]):
            x_cross = x1 + (p[1] - y1) * (x2 - x1) / (y2 - y1)
            if p[0] < x_cross:
                inside = not inside
    return inside


def _segments_cross(a, b, c, d) -> bool:
    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    return (o1 * o2 <= 0) and (o3 * o4 <= 0) and not (o1 == o2 == 0)


def path_checker(options: dict) -> Callable[[np.ndarray, np.ndarray], str | None]:
    """``check(p0, p1)``: None when the segment from ``p0`` to ``p1`` (local NED) lies in the static safe
    set of ``options`` (the multirotor scenario's), else the first thing it leaves or enters."""
    margin = float(options.get("margin", 0.0))
    box = options.get("fence_box")
    poly = np.asarray(options["fence_polygon"], np.float64) if options.get("fence_polygon") is not None else None
    alt_min, alt_max = options.get("alt_min"), options.get("alt_max")
    keep_outs = [tuple(map(float, k)) for k in options.get("keep_outs") or ()]

    def check(p0, p1) -> str | None:
        a, b = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            return "non-finite position"
        for p in (a, b):
            alt = -p[2]
            if alt_min is not None and alt < float(alt_min) + margin:
                return f"below the altitude floor {alt_min} m"
            if alt_max is not None and alt > float(alt_max) - margin:
                return f"above the altitude ceiling {alt_max} m"
            if box is not None:
                n_min, n_max, e_min, e_max = map(float, box)
                if not (n_min + margin <= p[0] <= n_max - margin and e_min + margin <= p[1] <= e_max - margin):
                    return "outside the fence"
            if poly is not None and not _point_in_polygon(p[:2], poly):
                return "outside the fence"
        if poly is not None:
            for i in range(len(poly)):
                c, d = poly[i], poly[(i + 1) % len(poly)]
                if _segments_cross(a[:2], b[:2], c, d) or min(_seg_point_distance(c, d, a[:2]), _seg_point_distance(c, d, b[:2])) < margin:
                    return "the path leaves the fence"
        for n, e, r in keep_outs:
            if _seg_point_distance(a[:2], b[:2], np.array([n, e])) < r + margin:
                return f"the path enters the keep-out at ({n:g}, {e:g})"
        return None

    return check


def fence_summary(options: dict) -> str:
    """One line naming the safe set (the bridge's start-up message)."""
    parts = []
    if options.get("fence_box") is not None:
        parts.append("box " + ",".join(f"{v:g}" for v in options["fence_box"]))
    if options.get("fence_polygon") is not None:
        parts.append(f"polygon of {len(options['fence_polygon'])} vertices")
    if options.get("alt_min") is not None or options.get("alt_max") is not None:
        parts.append(f"altitude {options.get('alt_min', '-')}..{options.get('alt_max', '-')} m")
    if options.get("keep_outs"):
        parts.append(f"{len(options['keep_outs'])} keep-outs")
    return "; ".join(parts) or "no fence"


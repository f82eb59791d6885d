"""The state layout, as the status reply's ``layout``: what a client needs to build a request.

Built once from the scenario and the served agents' filters, in plain wire types only (names,
index lists, numbers, ``null`` where something is unknown or unbounded), so a client in any
language can assemble ``x`` and ``u_des`` without reading Python (docs/protocol.md, "Status").

Where the names come from: the scenario's optional ``state_names``, ``state_units``,
``control_names`` and ``control_units`` (each a list of the right length of strings or None;
anything else is ignored, never guessed), the scenario's ``agent_slices`` and ``shared_slice``,
and each served agent's filter: ``filter.system.control_lower`` / ``control_upper``,
``filter.constraint_names`` (the keys of a reply's ``values``) and ``filter.row_labels`` (the
names a reply's ``active`` may hold).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rta_service.service.scenario import shared_slice
from rta_service.service.streams import SHARED


def state_layout(scenario: Any, agents: dict[str, Any], fail_safe_kind: str) -> dict:
    """The ``layout`` of the status reply; ``agents``: served agent -> its runtime (``.rta``)."""
    n, m = int(scenario.state_dim), int(scenario.control_dim)
    parts = {a: _indices(sl, n) for a, sl in scenario.agent_slices.items()}
    shared = _indices(shared_slice(scenario), n)
    if shared:
        parts[SHARED] = shared
    owner: list[str | None] = [None] * n
    for part, idx in parts.items():
        for i in idx:
            owner[i] = part
    names, units = _labels(scenario, "state_names", n), _labels(scenario, "state_units", n)
    cnames, cunits = _labels(scenario, "control_names", m), _labels(scenario, "control_units", m)
    return {
        "state_dim": n,
        "state": [{"index": i, "name": names[i], "unit": units[i], "part": owner[i]} for i in range(n)],
        "parts": parts,
        "control_dim": m,
        "control": [{"index": j, "name": cnames[j], "unit": cunits[j]} for j in range(m)],
        "agents": {a: _agent_entry(rt.rta, parts[a], m) for a, rt in agents.items()},
        "fail_safe": fail_safe_kind,
        "dt": float(scenario.dt),
    }


def _agent_entry(filt: Any, part: list[int], m: int) -> dict:
    system = getattr(filt, "system", None)
    return {
        "slice": part,
        "control_lower": _bounds(getattr(system, "control_lower", None), m),
        "control_upper": _bounds(getattr(system, "control_upper", None), m),
        "constraints": _names(getattr(filt, "constraint_names", None)),
        "rows": _names(getattr(filt, "row_labels", None)),
    }


def _indices(sl: slice, n: int) -> list[int]:
    return list(range(*sl.indices(n)))


def _labels(scenario: Any, attr: str, n: int) -> list[str | None]:
    """The scenario's per-entry labels when it offers a list of n strings/None, else n Nones."""
    got = getattr(scenario, attr, None)
    if isinstance(got, (list, tuple)) and len(got) == n and all(e is None or isinstance(e, str) for e in got):
        return list(got)
    return [None] * n


def _bounds(values: Any, m: int) -> list[float | None] | None:
    """Per-entry bounds as floats (None where unbounded); None when the filter states none."""
    if values is None:
        return None
    try:
        arr = np.broadcast_to(np.asarray(values, dtype=np.float64), (m,))
    except (TypeError, ValueError):
        return None
    return [float(v) if math.isfinite(v) else None for v in arr.tolist()]


def _names(values: Any) -> list[str] | None:
    if values is None:
        return None
    try:
        return [str(v) for v in values]
    except TypeError:
        return None

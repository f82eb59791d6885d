"""The commands the service sends when it cannot (or must not) use the filter's decision.

Two cases, both always within the agent filter's control bounds:

- :meth:`FailSafeCommands.fail_safe`: no usable state (watchdog, no state, a stale part):
  the scenario's ``fail_safe(agent, x)``, or zero (``[fail_safe] kind = "zero"``, or
  when the scenario's command is not finite or raises).
- :meth:`FailSafeCommands.internal_error`: the filter raised unexpectedly: the filter's
  own backup action at ``x`` when it can be computed, else the fail-safe above.

The desired command is never passed through unchecked.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

log = logging.getLogger("rta_service.service")


def control_bounds(filt: Any, m: int) -> tuple[list, list]:
    """The filter's control bounds as two lists of m floats (unbounded: -inf / inf), the form the
    host checks every decided command against."""
    system = getattr(filt, "system", None)
    lo, hi = getattr(system, "control_lower", None), getattr(system, "control_upper", None)
    lo = np.broadcast_to(np.asarray(-np.inf if lo is None else lo, dtype=np.float64), (m,)).tolist()
    hi = np.broadcast_to(np.asarray(np.inf if hi is None else hi, dtype=np.float64), (m,)).tolist()
    return lo, hi


def within(u: list, lo: list, hi: list) -> bool:
    """Every entry finite and within its bounds (a NaN fails every comparison)."""
    return all(a <= v <= b for v, a, b in zip(u, lo, hi)) and all(map(math.isfinite, u))


class FailSafeCommands:
    def __init__(self, scenario: Any, kind: str, state_dim: int, control_dim: int):
        self.scenario = scenario
        self.kind = kind  # "scenario" or "zero" (ServiceConfig.fail_safe)
        self.state_dim = state_dim
        self.control_dim = control_dim

    def fail_safe(self, agent: str, x: np.ndarray | None, rta: Any = None) -> np.ndarray:
        """The fail-safe command, clipped to ``rta.system``'s bounds (``rta``: the agent's
        filter; None for an agent not served here, whose command is not clipped)."""
        u = np.zeros(self.control_dim)
        if self.kind != "zero" and x is not None:
            try:
                cand = np.asarray(self.scenario.fail_safe(agent, x), dtype=np.float64).reshape(self.control_dim)
                if np.all(np.isfinite(cand)):
                    u = cand
            except Exception:  # noqa: BLE001
                log.exception("fail_safe(%s) raised; using zero command", agent)
        system = getattr(rta, "system", None)
        if system is not None:
            u = np.clip(u, system.control_lower, system.control_upper)
        return u

    def internal_error(self, agent: str, rta: Any, x) -> np.ndarray:
        """The command for an internal error: the filter's backup action at ``x`` when it can be
        computed (finite, from the backup controller), else :meth:`fail_safe`; always within the
        bounds. The filter state is left as it was (the decision failed)."""
        fallback = getattr(rta, "fallback_action", None)
        system = getattr(rta, "system", None)
        if fallback is not None and system is not None and x is not None and self.kind != "zero":
            try:
                from rta_service.filters.records import MODE_BACKUP

                xa = np.asarray(x, dtype=np.float64).reshape(self.state_dim)
                if np.all(np.isfinite(xa)):
                    u, _, mode = fallback(rta.state, xa)
                    u = np.asarray(u, dtype=np.float64).reshape(self.control_dim)
                    if int(mode) == MODE_BACKUP and np.all(np.isfinite(u)):
                        return np.clip(u, system.control_lower, system.control_upper)
            except Exception:  # noqa: BLE001
                log.exception("backup action for %s failed; using the fail-safe", agent)
        return self.fail_safe(agent, x, rta)

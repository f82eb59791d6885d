"""The scenario zoo: complete, small examples of RTA over the public API.

``get_scenario(name, **options)`` builds a :class:`Scenario` by name:

- ``"inspection"`` (``deputies=5``, ``hocbf=False``): the paper's N-deputy inspection;
- ``"docking-2d"``, ``"docking-3d"``: CWH docking, all four RTA kinds;
- ``"integrator"`` (``dim=1|2|3``), also ``"integrator-1d"`` … ``"integrator-3d"``:
  double integrators between walls, all four RTA kinds.
"""

from __future__ import annotations

from rta_service.zoo import cwh, integrators
from rta_service.zoo.scenario import KINDS, Scenario

SCENARIOS = {
    "inspection": cwh.inspection,
    "docking-2d": lambda **kw: cwh.docking(dim=2, **kw),
    "docking-3d": lambda **kw: cwh.docking(dim=3, **kw),
    "integrator": integrators.integrator,
    "integrator-1d": lambda **kw: integrators.integrator(dim=1, **kw),
    "integrator-2d": lambda **kw: integrators.integrator(dim=2, **kw),
    "integrator-3d": lambda **kw: integrators.integrator(dim=3, **kw),
}


def get_scenario(name: str, **options) -> Scenario:
    """Build the zoo scenario ``name`` (see :data:`SCENARIOS`) with its options."""
    try:
        make = SCENARIOS[name]
    except KeyError:
        raise KeyError(f"unknown scenario {name!r}; known: {sorted(SCENARIOS)}") from None
    return make(**options)


__all__ = ["KINDS", "SCENARIOS", "Scenario", "cwh", "get_scenario", "integrators"]

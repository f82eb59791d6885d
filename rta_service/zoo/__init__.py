"""The scenario zoo: complete, small examples of RTA over the public API.

``get_scenario(name, **options)`` builds a registered scenario
(:mod:`rta_service.registry`; ``rta_service.registry.scenario_names()`` lists them):

- ``"inspection"`` (``deputies=5``, ``hocbf=False``): the paper's N-deputy inspection;
- ``"docking-2d"``, ``"docking-3d"``: CWH docking, all four RTA kinds;
- ``"integrator"`` (``dim=1|2|3``), also ``"integrator-1d"`` … ``"integrator-3d"``:
  double integrators between walls, all four RTA kinds;
- ``"multirotor"`` (``n_vehicles``, fence, altitude band, keep-outs, speed, separation: plain-data
  options, docs/zoo.md): point-mass multirotors in NED, the MAVLink bridge's scenario.

A user's scenario registers the same way (``rta.register_scenario``) and is
then a choice of every command.
"""

from __future__ import annotations

from rta_service.registry import make_scenario, scenario_names
from rta_service.zoo import cwh, integrators
from rta_service.zoo.scenario import Scenario


def get_scenario(name: str, **options) -> Scenario:
    """Build the registered scenario ``name`` with its options."""
    return make_scenario(name, **options)


__all__ = ["Scenario", "cwh", "get_scenario", "integrators", "scenario_names"]

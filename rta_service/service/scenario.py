"""What the service needs from a scenario, and how it finds one.

The service depends only on the :class:`Scenario` protocol below, never on
the zoo's internals. A scenario is named either by a zoo name
(``rta_service.zoo.get_scenario(name, **options)``) or by a
``"package.module:function"`` factory that returns a scenario, or, prefixed
``"filter:"``, by a filter factory whose filters are served as they are
(``rta-service serve --filter pkg.mod:make``; :mod:`~rta_service.service.filter_source`).
"""

from __future__ import annotations

import importlib
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Scenario(Protocol):
    name: str
    agents: list[str]
    state_dim: int
    control_dim: int
    agent_slices: dict[str, slice]
    shared_slice: slice
    dt: float

    def make_filter(self, agent: str, kind: str = "explicit_asif", **opts: Any) -> Any: ...

    def fail_safe(self, agent: str, x: np.ndarray) -> np.ndarray: ...

    def initial_state(self) -> np.ndarray: ...


REQUIRED_ATTRS = ("name", "agents", "state_dim", "control_dim", "agent_slices", "dt", "make_filter", "fail_safe", "initial_state")


class ScenarioError(ValueError):
    pass


def load_scenario(spec: str, options: dict[str, Any] | None = None) -> Scenario:
    """Resolve a zoo name or a ``module:function`` factory to a scenario."""
    options = dict(options or {})
    if spec.startswith("filter:"):  # a filter factory (serve --filter, [filter] factory)
        from rta_service.service.filter_source import FilterFactoryError, load_filter_factory

        try:
            scenario = load_filter_factory(spec, options)
        except FilterFactoryError as exc:
            raise ScenarioError(str(exc)) from exc
    elif ":" in spec:
        mod_name, _, fn_name = spec.partition(":")
        try:
            module = importlib.import_module(mod_name)
        except ImportError as exc:
            raise ScenarioError(f"cannot import scenario module {mod_name!r}: {exc}") from exc
        fn = getattr(module, fn_name, None)
        if not callable(fn):
            raise ScenarioError(f"{mod_name!r} has no callable {fn_name!r}")
        scenario = fn(**options)
    else:
        try:
            zoo = importlib.import_module("rta_service.zoo")
            get = zoo.get_scenario
        except (ImportError, AttributeError) as exc:
            raise ScenarioError(f"the scenario zoo is not available ({exc}); name a 'module:function' factory instead") from exc
        try:
            scenario = get(spec, **options)
        except (KeyError, LookupError) as exc:
            raise ScenarioError(f"unknown zoo scenario {spec!r}: {exc}") from exc
    check_scenario(scenario)
    return scenario


def check_scenario(scenario: Any) -> None:
    missing = [a for a in REQUIRED_ATTRS if not hasattr(scenario, a)]
    if missing:
        raise ScenarioError(f"scenario object lacks {', '.join(missing)}")
    agents = list(scenario.agents)
    slices = scenario.agent_slices
    for a in agents:
        if a not in slices:
            raise ScenarioError(f"scenario.agent_slices has no entry for agent {a!r}")


def shared_slice(scenario: Any) -> slice:
    s = getattr(scenario, "shared_slice", None)
    return s if isinstance(s, slice) else slice(0, 0)


def slice_len(s: slice, n: int) -> int:
    return len(range(*s.indices(n)))

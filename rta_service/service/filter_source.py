"""Serve any filter: a user's filter factory as the :class:`~rta_service.service.scenario.Scenario` the host serves.

``rta-service serve --filter mypkg.safety:make`` (or ``[filter] factory = "mypkg.safety:make"``)
imports ``mypkg.safety``, calls ``make(**options)`` and serves what it returns:

* one filter (an :class:`~rta_service.RTAFilter`): one agent, named ``agent``;
* a mapping agent name -> filter, or -> ``(filter, params)`` (that filter with these
  parameters, ``filter.with_params(params)``): one agent per entry, in the mapping's order.
  The same filter object given for several agents is copied for each (``with_params``, so
  each agent has its own filter state: latches, backup-controller state);
* a :class:`~rta_service.TeamFilter`: one agent per team member (its ``names``), each the
  team's filter with that member's parameters;
* a :class:`ServedFilters`: any of the above, plus what a bare filter cannot say (the
  state parts for streaming, the warm-up state, the nominal period, names and units).

What the service needs beyond the filters, and where it comes from (docs/tutorial.md,
docs/protocol.md "Serving your own filter"):

* sizes, bounds, constraint names: the filters' own (``filter.system.n`` / ``.m``,
  ``control_lower`` / ``control_upper``, ``constraint_names``, ``row_labels``). Every filter
  of one service takes the same full state ``x`` and command size, since a request carries
  one ``x`` for whichever agent it addresses; filters of different sizes are refused.
* each agent's own state part (streaming): the whole state, unless :class:`ServedFilters`
  gives ``agent_slices`` (and ``shared``). A request carries the full ``x`` either way.
* the fail-safe command (watchdog, missing or stale state): the agent filter's own fallback at
  ``x`` (its backup controller's action from the filter's current state; a filter without a
  backup: its ``fail_safe`` vector), clipped to the filter's bounds; when that cannot be
  computed or is not finite, the filter's ``fail_safe`` vector, clipped.
* the warm-up state: ``ServedFilters.x0``, else zeros; the nominal period ``dt`` (the status'
  ``layout.dt``; a request carries its own): ``ServedFilters.dt``, else 0.1 s.

Every start-up error is a :class:`FilterFactoryError` naming the factory and what it
returned (``rta-service serve`` exits 2 with it).
"""

from __future__ import annotations

import importlib
import math
import traceback
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from rta_service.service.config import FILTER_FACTORY_KIND as FACTORY_KIND  # the kind it reports (status), its only one
from rta_service.service.config import FILTER_FACTORY_PREFIX as FILTER_PREFIX  # scenario spec "filter:pkg.mod:make"

SINGLE_AGENT = "agent"  # the agent's name when the factory returns one filter
DEFAULT_DT = 0.1


class FilterFactoryError(ValueError):
    """A filter factory that cannot be served; the message names the factory and what it returned
    (``scenario.load_scenario`` turns it into a ``ScenarioError``: this module imports no service module)."""


@dataclass
class ServedFilters:
    """What a filter factory may return when the filters alone do not say enough.

    Args:
        filters: one filter, a mapping agent -> filter or ``(filter, params)``, or a TeamFilter.
        agent_slices: agent -> its own part of the state (streaming state messages); default:
            every agent's part is the whole state.
        shared: the entries owned by no agent (any agent may send them); default: none.
        x0: the warm-up state (default zeros).
        dt: the nominal control period in s (status ``layout.dt``; default 0.1).
        state_names, state_units, control_names, control_units: labels for the status ``layout``.
    """

    filters: Any
    agent_slices: Mapping[str, slice] | None = None
    shared: slice | None = None
    x0: Any = None
    dt: float = DEFAULT_DT
    state_names: list[str] | None = None
    state_units: list[str] | None = None
    control_names: list[str] | None = None
    control_units: list[str] | None = None


def load_filter_factory(spec: str, options: Mapping[str, Any] | None = None) -> "FilterScenario":
    """Import ``"pkg.module:function"``, call it with ``options`` and adapt what it returns."""
    if spec.startswith(FILTER_PREFIX):
        spec = spec[len(FILTER_PREFIX):]
    mod_name, sep, fn_name = spec.partition(":")
    if not sep or not mod_name or not fn_name:
        raise FilterFactoryError(f"filter factory {spec!r}: must be 'package.module:function'")
    try:
        module = importlib.import_module(mod_name)
    except ImportError as exc:
        raise FilterFactoryError(f"filter factory {spec!r}: cannot import {mod_name!r}: {exc}") from exc
    if not hasattr(module, fn_name):
        raise FilterFactoryError(f"filter factory {spec!r}: module {mod_name!r} has no {fn_name!r}")
    fn = getattr(module, fn_name)
    if not callable(fn):
        raise FilterFactoryError(f"filter factory {spec!r}: {fn_name!r} is not callable "
                                 f"(it is {_what(fn)}); name a function that returns the filters")
    try:
        made = fn(**dict(options or {}))
    except Exception as exc:  # noqa: BLE001 - the user's code: its error, with where it came from
        where = traceback.extract_tb(exc.__traceback__)[-1]
        raise FilterFactoryError(f"filter factory {spec!r} raised {type(exc).__name__}: {exc} "
                                 f"({where.filename}:{where.lineno})") from exc
    return FilterScenario(spec, made)


def _what(obj: Any) -> str:
    text = repr(obj)
    return f"{type(obj).__name__} {text[:80] + '...' if len(text) > 80 else text}"


def _is_filter(obj: Any) -> bool:
    from rta_service.filters.base import RTAFilter

    return isinstance(obj, RTAFilter)


def agent_filters(spec: str, made: Any) -> dict[str, Any]:
    """agent -> its own filter object (each with its own state), from what the factory returned."""
    from rta_service.filters.team import TeamFilter

    if isinstance(made, TeamFilter):
        if made.filt.runs_host_simulator:  # TeamFilter refuses these itself; kept for a clear message
            raise FilterFactoryError(f"filter factory {spec!r} returned a TeamFilter over a filter with an external propagator")
        return {name: made.filt.with_params(_member_params(made.params, i)) for i, name in enumerate(made.names)}
    if _is_filter(made):
        return {SINGLE_AGENT: made}
    if not isinstance(made, Mapping):
        raise FilterFactoryError(f"filter factory {spec!r} returned {_what(made)}: expected a filter, a mapping "
                                 "agent name -> filter (or -> (filter, params)), a TeamFilter or a ServedFilters")
    if not made:
        raise FilterFactoryError(f"filter factory {spec!r} returned an empty mapping: name at least one agent")
    out: dict[str, Any] = {}
    seen: set[int] = set()
    for name, value in made.items():
        if not isinstance(name, str) or not name or any(c in name for c in "/*$?#") or name.strip() != name:
            raise FilterFactoryError(f"filter factory {spec!r}: agent name {name!r} is not a non-empty key chunk "
                                     "(no '/', '*', '$', '?', '#', no surrounding spaces)")
        params = None
        if isinstance(value, tuple) and len(value) == 2 and _is_filter(value[0]):
            value, params = value
        if not _is_filter(value):
            raise FilterFactoryError(f"filter factory {spec!r}: agent {name!r} maps to {_what(value)}, not a filter "
                                     "(an RTAFilter, or a (filter, params) pair)")
        if params is not None or id(value) in seen:
            try:  # a fresh copy with its own state (and these parameters)
                value = value.with_params(value.params if params is None else params)
            except ValueError as exc:
                raise FilterFactoryError(f"filter factory {spec!r}: agent {name!r}: {exc}") from exc
        seen.add(id(value))
        out[name] = value
    return out


def _member_params(stacked: Any, i: int) -> Any:
    """Member ``i``'s parameters from a TeamFilter's stacked pytree (a factory: no loop closure)."""
    import jax

    return jax.tree_util.tree_map(lambda a: np.asarray(a)[i], stacked)


def _check_sizes(spec: str, filters: dict[str, Any]) -> tuple[int, int]:
    sizes = {a: (int(f.system.n), int(f.system.m)) for a, f in filters.items()}
    if len(set(sizes.values())) > 1:
        listed = "; ".join(f"{a}: state {n}, control {m}" for a, (n, m) in sizes.items())
        raise FilterFactoryError(f"filter factory {spec!r}: the filters disagree on the state and control sizes "
                                 f"({listed}); every filter of one service takes the same full state and command size")
    return next(iter(sizes.values()))


def _slice_in(spec: str, what: str, sl: Any, n: int) -> slice:
    if not isinstance(sl, slice) or sl.step not in (None, 1):
        raise FilterFactoryError(f"filter factory {spec!r}: {what} must be a slice with step 1, got {sl!r}")
    lo, hi, _ = sl.indices(n)
    if sl.start is not None and not 0 <= sl.start <= n or sl.stop is not None and not 0 <= sl.stop <= n:
        raise FilterFactoryError(f"filter factory {spec!r}: {what} {sl!r} is outside the state (size {n})")
    return slice(lo, max(lo, hi))


def _backup_program(filt: Any):
    """The filter's fallback action as one compiled program of ``(state, x, p)`` (built in a factory
    function: a closure made in a loop would capture the loop's last filter)."""
    import jax

    return jax.jit(lambda state, x, p: filt.fallback_action(state, x, p)[0])


class FilterScenario:
    """A filter factory's filters as a Scenario (see the module docstring)."""

    kinds = (FACTORY_KIND,)

    def __init__(self, spec: str, made: Any):
        self.spec = spec
        self.name = FILTER_PREFIX + spec
        served = made if isinstance(made, ServedFilters) else ServedFilters(made)
        self._filters = agent_filters(spec, served.filters)
        self.agents = list(self._filters)
        self.state_dim, self.control_dim = _check_sizes(spec, self._filters)
        n = self.state_dim
        if served.agent_slices is None:
            self.agent_slices = {a: slice(0, n) for a in self.agents}
        else:
            extra = [a for a in served.agent_slices if a not in self._filters]
            lacking = [a for a in self.agents if a not in served.agent_slices]
            if extra or lacking:
                raise FilterFactoryError(f"filter factory {spec!r}: agent_slices must name exactly the agents "
                                         f"{self.agents} (unknown: {extra}, missing: {lacking})")
            self.agent_slices = {a: _slice_in(spec, f"agent_slices[{a!r}]", served.agent_slices[a], n)
                                 for a in self.agents}
        self.shared_slice = slice(0, 0) if served.shared is None else _slice_in(spec, "shared", served.shared, n)
        dt = served.dt
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
            raise FilterFactoryError(f"filter factory {spec!r}: dt must be a positive number, got {dt!r}")
        self.dt = float(dt)
        x0 = np.zeros(n) if served.x0 is None else np.asarray(served.x0, dtype=np.float64)
        if x0.shape != (n,) or not np.all(np.isfinite(x0)):
            raise FilterFactoryError(f"filter factory {spec!r}: x0 must be {n} finite numbers, got {served.x0!r}")
        self.x0 = x0
        for attr in ("state_names", "state_units", "control_names", "control_units"):
            setattr(self, attr, getattr(served, attr))
        self._handed_out: set[str] = set()
        self._backups: dict[int, tuple[Any, Any]] = {}  # id(filt._programs) -> (programs, compiled fallback)
        self._warm = False

    # -- the Scenario protocol -------------------------------------------------
    def make_filter(self, agent: str, kind: str = FACTORY_KIND, **opts: Any) -> Any:
        """The agent's filter (its state is the service's from here on). ``kind`` must be ``"factory"``:
        the factory chose the filter; ``opts`` are not used (``[filter] options`` went to the factory)."""
        if kind != FACTORY_KIND:
            raise ValueError(f"{self.name} serves its factory's filters (kind {FACTORY_KIND!r}), not kind {kind!r}")
        if agent not in self._filters:
            raise KeyError(f"unknown agent {agent!r}; agents: {self.agents}")
        filt = self._filters[agent]
        if agent in self._handed_out:  # a second host: a fresh copy, never a shared filter state
            filt = self._filters[agent] = filt.with_params(filt.params)
        self._handed_out.add(agent)
        return filt

    def fail_safe(self, agent: str, x: np.ndarray) -> np.ndarray:
        """The agent filter's fallback at ``x`` (backup action, else its fail-safe vector), clipped."""
        filt = self._filters[agent]
        system = filt.system
        u = np.asarray(filt.fail_safe, dtype=np.float64).reshape(self.control_dim)
        try:
            xa = np.asarray(x, dtype=np.float64).reshape(self.state_dim)
            if np.all(np.isfinite(xa)):
                cand = np.asarray(self._backup_for(filt)(filt.state, xa, filt.params), dtype=np.float64)
                cand = cand.reshape(self.control_dim)
                if np.all(np.isfinite(cand)):
                    u = cand
        except Exception:  # noqa: BLE001 - the fail-safe vector stands in, never the desired command
            pass
        u = np.where(np.isfinite(u), u, 0.0)
        return np.clip(u, system.control_lower, system.control_upper)

    def initial_state(self) -> np.ndarray:
        """The warm-up state; the first call also compiles every agent's fail-safe program (so the
        first watchdog fail-safe does not wait for a compilation)."""
        if not self._warm:
            self._warm = True
            for a in self.agents:
                self.fail_safe(a, self.x0)
        return self.x0.copy()

    def _backup_for(self, filt: Any):
        key = id(filt._programs)  # shared by with_params copies: one compilation per construction
        got = self._backups.get(key)
        if got is None or got[0] is not filt._programs:
            got = self._backups[key] = (filt._programs, _backup_program(filt))
        return got[1]

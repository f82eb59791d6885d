"""The one registry of filter kinds and scenarios (Brax's ``register_environment``).

Everything that offers a choice of filter kind or scenario reads it here:
the zoo's :func:`~rta_service.zoo.scenario.standard_factory`, ``simulate``,
``verify``, ``cosim``, ``serve`` and the CLI's ``choices``. A user's kind or
scenario registers the same way as the built-in ones and is then accepted
everywhere::

    import rta_service as rta

    def cautious_asif(recipe, **opts):
        return rta.ExplicitASIF(recipe.system, recipe.explicit, backup=recipe.backup, relax=0.0, **opts)

    rta.register_filter_kind("cautious_asif", cautious_asif, description="ASIF with ...")
    rta.register_scenario("my-rover", "mypkg.rover:make", description="...", parameters={"dim": 2})

A kind is a builder ``build(recipe, **opts) -> RTAFilter`` over a
:class:`FilterRecipe` (what a scenario knows: the system, its control-invariant
and allowable-set constraints, the backup controller). A scenario is a
factory ``factory(**options) -> Scenario`` (or its ``"module:function"``
name, imported when first built, which keeps this module free of the zoo).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Callable, Mapping, Sequence

from rta_service.filters import ExplicitASIF, ExplicitSimplex, ImplicitASIF, ImplicitSimplex


@dataclass(frozen=True)
class FilterRecipe:
    """What a scenario gives every filter kind.

    Attributes:
        system: the control-affine system the filter sees.
        explicit: the control-invariant constraints (explicit kinds).
        implicit: the allowable-set constraints (implicit kinds, checked along the backup trajectory).
        backup: the backup controller (explicit kinds' fallback; implicit kinds' trajectory).
        backup_window: the implicit kinds' default backup horizon, in steps.
    """

    system: Any
    explicit: Sequence[Any]
    implicit: Sequence[Any]
    backup: Any
    backup_window: int


@dataclass(frozen=True)
class FilterKind:
    """A registered filter kind: ``build(recipe, **opts)`` returns the filter."""

    name: str
    build: Callable[..., Any]
    description: str = ""
    trajectory: bool = False  # rolls out a backup trajectory (takes propagator=, backup_window=)


@dataclass(frozen=True)
class ScenarioEntry:
    """A registered scenario.

    Attributes:
        factory: ``factory(**options) -> Scenario``, or its ``"module:function"`` name.
        fixed: options always passed (e.g. ``dim=2`` for ``docking-2d``).
        parameters: the options a user may set, each with the value the command line
            uses when its flag is absent (``None``: the factory's own default).
        tags: e.g. ``"cwh-fmu"``: its plant is the bundled CWH FMU (``cosim``, ``demo``).
    """

    name: str
    factory: Callable[..., Any] | str
    description: str = ""
    fixed: Mapping[str, Any] = field(default_factory=dict)
    parameters: Mapping[str, Any] = field(default_factory=dict)
    tags: frozenset[str] = frozenset()

    def build(self, **options):
        """The scenario, from the fixed options and ``options`` (any the factory takes)."""
        clash = sorted(set(options) & set(self.fixed))
        if clash:
            raise TypeError(f"scenario {self.name!r} fixes {', '.join(f'{k}={self.fixed[k]!r}' for k in clash)}")
        return _resolve(self.factory, self.name)(**self.fixed, **options)

    def check_settable(self, options: Mapping[str, Any]) -> None:
        """Refuse options a user may not set on this scenario (a command-line flag it does not take)."""
        unknown = sorted(set(options) - set(self.parameters))
        if unknown:
            takes = ", ".join(sorted(self.parameters)) or "none"
            raise ValueError(f"scenario {self.name!r} takes no option(s) {', '.join(unknown)}; its options: {takes}")


_KINDS: dict[str, FilterKind] = {}
_SCENARIOS: dict[str, ScenarioEntry] = {}


def _check_name(what: str, name: str, table: Mapping, replace: bool) -> None:
    if not isinstance(name, str) or not name or name.strip() != name:
        raise ValueError(f"a {what} name must be a non-empty string without surrounding spaces, got {name!r}")
    if name in table and not replace:
        raise ValueError(f"{what} {name!r} is already registered; pass replace=True to replace it")


def register_filter_kind(name: str, build: Callable[..., Any], *, description: str = "", trajectory: bool = False,
                         replace: bool = False) -> FilterKind:
    """Register ``build(recipe, **opts) -> RTAFilter`` as filter kind ``name``."""
    _check_name("filter kind", name, _KINDS, replace)
    if not callable(build):
        raise TypeError(f"filter kind {name!r}: build must be callable, got {type(build).__name__}")
    kind = _KINDS[name] = FilterKind(name, build, description, bool(trajectory))
    return kind


def unregister_filter_kind(name: str) -> FilterKind:
    """Remove a registered kind (e.g. a plugin reloaded); returns its entry."""
    filter_kind(name)
    return _KINDS.pop(name)


def filter_kinds() -> tuple[str, ...]:
    """The registered filter kinds' names, in registration order."""
    return tuple(_KINDS)


def filter_kind(name: str) -> FilterKind:
    try:
        return _KINDS[name]
    except KeyError:
        raise KeyError(f"unknown filter kind {name!r}; registered kinds: {list(_KINDS)}") from None


def build_filter(kind: str, recipe: FilterRecipe, **opts):
    """The filter of kind ``kind`` over ``recipe``."""
    return filter_kind(kind).build(recipe, **opts)


def register_scenario(name: str, factory: Callable[..., Any] | str, *, description: str = "",
                      fixed: Mapping[str, Any] | None = None, parameters: Mapping[str, Any] | None = None,
                      tags: Sequence[str] = (), replace: bool = False) -> ScenarioEntry:
    """Register a scenario factory (a callable or its ``"module:function"`` name) as ``name``."""
    _check_name("scenario", name, _SCENARIOS, replace)
    if not callable(factory) and not (isinstance(factory, str) and ":" in factory):
        raise TypeError(f"scenario {name!r}: factory must be callable or 'package.module:function', got {factory!r}")
    entry = _SCENARIOS[name] = ScenarioEntry(name, factory, description, MappingProxyType(dict(fixed or {})),
                                             MappingProxyType(dict(parameters or {})), frozenset(tags))
    return entry


def unregister_scenario(name: str) -> ScenarioEntry:
    """Remove a registered scenario; returns its entry."""
    scenario_entry(name)
    return _SCENARIOS.pop(name)


def scenario_names(tag: str | None = None) -> tuple[str, ...]:
    """The registered scenarios' names (those with ``tag``, if given), in registration order."""
    return tuple(n for n, e in _SCENARIOS.items() if tag is None or tag in e.tags)


def scenario_entry(name: str) -> ScenarioEntry:
    try:
        return _SCENARIOS[name]
    except KeyError:
        raise KeyError(f"unknown scenario {name!r}; registered: {list(_SCENARIOS)}") from None


def make_scenario(name: str, **options):
    """Build the registered scenario ``name`` with ``options``."""
    return scenario_entry(name).build(**options)


def _resolve(factory, name: str) -> Callable[..., Any]:
    if callable(factory):
        return factory
    module, _, attr = factory.partition(":")
    fn = getattr(importlib.import_module(module), attr, None)
    if not callable(fn):
        raise TypeError(f"scenario {name!r}: {factory!r} names no callable")
    return fn


# -- the built-in kinds ------------------------------------------------------------------------------------------
def _explicit_asif(r: FilterRecipe, **opts):
    return ExplicitASIF(r.system, r.explicit, backup=r.backup, **opts)


def _explicit_simplex(r: FilterRecipe, **opts):
    return ExplicitSimplex(r.system, r.explicit, r.backup, **opts)


def _implicit_asif(r: FilterRecipe, **opts):
    opts.setdefault("backup_window", r.backup_window)
    return ImplicitASIF(r.system, r.implicit, r.backup, **opts)


def _implicit_simplex(r: FilterRecipe, **opts):
    opts.setdefault("backup_window", r.backup_window)
    return ImplicitSimplex(r.system, r.implicit, r.backup, **opts)


register_filter_kind("explicit_asif", _explicit_asif,
                     description="the QP's minimally modified command under the control-invariant constraints")
register_filter_kind("explicit_simplex", _explicit_simplex,
                     description="the desired command while it keeps the control-invariant constraints, else the backup")
register_filter_kind("implicit_asif", _implicit_asif, trajectory=True,
                     description="the QP's command under the constraints along the backup trajectory")
register_filter_kind("implicit_simplex", _implicit_simplex, trajectory=True,
                     description="the desired command while its backup trajectory stays safe, else the backup")

# -- the built-in scenarios (the zoo, imported when first built) ------------------------------------------------
_INSPECTION = {"deputies": 5, "hocbf": False, "margin": None, "a_max": None, "thrust_limit": None}
register_scenario("inspection", "rta_service.zoo.cwh:inspection", parameters=_INSPECTION, tags=("cwh-fmu",),
                  description="the paper's N-deputy CWH inspection (explicit ASIF)")
register_scenario("docking-2d", "rta_service.zoo.cwh:docking", fixed={"dim": 2},
                  description="CWH docking in the plane, all four kinds")
register_scenario("docking-3d", "rta_service.zoo.cwh:docking", fixed={"dim": 3}, tags=("cwh-fmu",),
                  description="CWH docking in 3-D, all four kinds")
register_scenario("integrator", "rta_service.zoo.integrators:integrator", parameters={"dim": 2, "u_max": None},
                  description="double integrators between walls (dim 1-3), all four kinds")
for _dim in (1, 2, 3):
    register_scenario(f"integrator-{_dim}d", "rta_service.zoo.integrators:integrator", fixed={"dim": _dim},
                      description=f"the {_dim}-D double integrator between walls")
del _dim
# plain-data options (a TOML [scenario] options table, a fence downloaded from a vehicle): docs/zoo.md
_MULTIROTOR = dict.fromkeys(("n_vehicles", "dt", "accel_horizontal", "accel_vertical", "k_v", "brake_fraction", "alpha",
                             "margin", "cruise_speed", "steps", "fence_box", "fence_polygon", "alt_min", "alt_max",
                             "keep_outs", "speed_max", "separation", "x0", "targets"))
register_scenario("multirotor", "rta_service.zoo.multirotor:make", parameters=_MULTIROTOR,
                  description="N multirotors in NED: geofence, altitude band, keep-out cylinders, speed limit, "
                              "separation (explicit ASIF)")

"""rta-service: run-time assurance safety filters in JAX, served over Eclipse Zenoh.

Import this package before creating JAX arrays: it enables float64.
"""

import rta_service._x64  # noqa: F401  (float64 before anything else)
from rta_service import status
from rta_service.backup import BackupController
from rta_service.constraints import Constraint, InequalityRow, PolynomialAlpha
from rta_service.filters import (
    Cascade,
    ExplicitASIF,
    ExplicitSimplex,
    FilterInfo,
    FilterResult,
    FilterState,
    ImplicitASIF,
    ImplicitSimplex,
    InvalidInputError,
    RTAFilter,
    TeamFilter,
)
from rta_service.propagators import (
    CallbackPropagator,
    ExactLinearPropagator,
    ExternalPropagator,
    Propagator,
    RK4Propagator,
    Trajectory,
)
from rta_service.system import ControlAffineSystem, LinearSystem
from rta_service.analysis import CheckReport, check, safe_command
from rta_service.registry import (
    FilterRecipe,
    filter_kinds,
    register_filter_kind,
    register_scenario,
    scenario_names,
)

__version__ = "0.1.0"

__all__ = [
    "BackupController",
    "CheckReport",
    "Cascade",
    "Constraint",
    "ControlAffineSystem",
    "ExplicitASIF",
    "ExplicitSimplex",
    "FilterInfo",
    "FilterRecipe",
    "FilterResult",
    "FilterState",
    "ImplicitASIF",
    "ImplicitSimplex",
    "CallbackPropagator",
    "ExactLinearPropagator",
    "ExternalPropagator",
    "RK4Propagator",
    "InequalityRow",
    "InvalidInputError",
    "LinearSystem",
    "PolynomialAlpha",
    "Propagator",
    "RTAFilter",
    "TeamFilter",
    "Trajectory",
    "filter_kinds",
    "register_filter_kind",
    "register_scenario",
    "safe_command",
    "scenario_names",
    "status",
    "check",
]

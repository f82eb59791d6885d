"""The RTA filters.

``base`` states the filter contract (:class:`RTAFilter`); ``records`` holds the
decision records and codes, ``fail_safe`` the rule every step applies,
``object_form`` the pieces of ``rta.filter``; one module per filter kind.
"""

from rta_service.filters.asif import ExplicitASIF
from rta_service.filters.base import RTAFilter
from rta_service.filters.cascade import Cascade
from rta_service.filters.implicit import ImplicitASIF, ImplicitSimplex
from rta_service.filters.records import FilterInfo, FilterResult, FilterState, InvalidInputError
from rta_service.filters.simplex import ExplicitSimplex
from rta_service.filters.team import TeamFilter

__all__ = [
    "Cascade",
    "ExplicitASIF",
    "ExplicitSimplex",
    "FilterInfo",
    "FilterResult",
    "FilterState",
    "ImplicitASIF",
    "ImplicitSimplex",
    "InvalidInputError",
    "RTAFilter",
    "TeamFilter",
]

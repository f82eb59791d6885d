"""Solver/filter status codes shared by the QP layer, the filters and the service.

Codes are small integers so they can live inside jitted code; ``STATUS_NAMES``
maps them to the strings users see in :class:`~rta_service.FilterResult`.
"""

OK = 0  # the QP answer (or the checked desired command) was used
INFEASIBLE = 1  # the QP has no solution: backup / fail-safe used
SOLVER_FAILED = 2  # iteration cap, numerical breakdown: backup / fail-safe used
NONFINITE = 3  # NaN/inf in the QP data or the solution: backup / fail-safe used
INVALID_INPUT = 4  # NaN/inf or wrong shape in x / u_des: fail-safe used
VERIFY_FAILED = 5  # the solver claimed success but a row or bound is violated

STATUS_NAMES = {
    OK: "ok",
    INFEASIBLE: "infeasible",
    SOLVER_FAILED: "solver_failed",
    NONFINITE: "nonfinite",
    INVALID_INPUT: "invalid_input",
    VERIFY_FAILED: "verify_failed",
}

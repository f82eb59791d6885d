"""The solution record every QP backend returns."""

from __future__ import annotations

from typing import Any, NamedTuple

import rta_service._x64  # noqa: F401  (float64 before any array exists)


class QPSolution(NamedTuple):
    """A QP answer (a pytree; fields are jax arrays or numpy arrays).

    ``z`` is only meaningful when ``status == OK``; otherwise it is the
    solver's last iterate (possibly non-finite) and must not be applied.
    """

    z: Any  # (nz,) float64
    status: Any  # int32 scalar, a code from rta_service.status
    active: Any  # (p,) bool: rows of A active at z (positive multiplier or |A z - b| <= tol)
    iterations: Any  # int32 scalar

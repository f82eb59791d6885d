"""Small dense QPs for safety filters, behind one interface.

Problem form (decision variable ``z`` of size ``nz``)::

    minimise    ½ zᵀ diag(P) z + qᵀ z
    subject to  A z ≥ b          (rows; b = -inf disables a row)
                lb ≤ z ≤ ub      (bounds; ±inf allowed)

``P`` is a strictly positive diagonal (filters minimise ‖u − u_des‖² plus
weighted slack squares), given as a vector.

Backends:
- ``"jax"``: pure JAX, runs inside jit/vmap/scan.
- ``"osqp"``: OSQP, warm-started, host side (inside jit only via callback).

Every backend returns a :class:`QPSolution` whose ``status`` is one of the
codes in :mod:`rta_service.status`; :func:`verify` checks a candidate
against all rows and bounds and is applied to every solution before use.
"""

from __future__ import annotations

import rta_service._x64  # noqa: F401

from rta_service.qp.types import QPSolution
from rta_service.qp.verify import verify
from rta_service.qp.jax_backend import solve_qp_jax
from rta_service.qp.osqp_backend import OSQPSolver
from rta_service.qp.dispatch import solve_qp

__all__ = ["QPSolution", "solve_qp", "solve_qp_jax", "verify", "OSQPSolver"]

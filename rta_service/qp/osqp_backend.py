"""OSQP backend (host side, numpy in/out), warm-started, setup reused.

Rows and bounds are stacked into one constraint matrix ``[A; I]`` with
``l = [b; lb]``, ``u = [+inf; ub]``.  The CSC sparsity pattern is kept dense
(explicit zeros stored) so every new problem of the same shape is a numeric
``update(Px=, Ax=, q=, l=, u=)`` of the one ``setup`` — OSQP then reuses its
workspace, and warm-starts from the previous primal/dual solution.
"""

from __future__ import annotations

import sys

import numpy as np
import scipy.sparse as sp

import rta_service._x64  # noqa: F401
import osqp

from rta_service import status as st
from rta_service.qp.types import QPSolution

_S = osqp.SolverStatus
_STATUS_MAP = {
    int(_S.OSQP_SOLVED): st.OK,
    int(_S.OSQP_SOLVED_INACCURATE): st.SOLVER_FAILED,
    int(_S.OSQP_PRIMAL_INFEASIBLE): st.INFEASIBLE,
    int(_S.OSQP_PRIMAL_INFEASIBLE_INACCURATE): st.INFEASIBLE,
    int(_S.OSQP_DUAL_INFEASIBLE): st.SOLVER_FAILED,  # impossible with P > 0
    int(_S.OSQP_DUAL_INFEASIBLE_INACCURATE): st.SOLVER_FAILED,
    int(_S.OSQP_MAX_ITER_REACHED): st.SOLVER_FAILED,
    int(_S.OSQP_TIME_LIMIT_REACHED): st.SOLVER_FAILED,
    int(_S.OSQP_NON_CVX): st.SOLVER_FAILED,
    int(_S.OSQP_SIGINT): st.SOLVER_FAILED,
    int(_S.OSQP_UNSOLVED): st.SOLVER_FAILED,
}
_ACTIVE_TOL = 1e-7

class _NullWriter:
    def write(self, s):
        return len(s)

    def flush(self):
        pass


_NULL = _NullWriter()


def _quiet_solve(solver):
    """solve() with stdout silenced: OSQP 1.x polishing prints "Polishing not
    needed ..." on every solve even with verbose=False; it prints through
    Python's ``sys.stdout`` (PySys_WriteStdout), so swapping that is enough."""
    saved = sys.stdout
    sys.stdout = _NULL
    try:
        return solver.solve(raise_error=False)
    finally:
        sys.stdout = saved


class OSQPSolver:
    """Warm-started OSQP for a fixed shape ``(nz, p)``; numpy in, numpy out."""

    def __init__(self, nz: int, p: int, *, eps_abs=1e-9, eps_rel=1e-9, max_iter=4000,
                 polishing=True, verbose=False):
        self.nz, self.p = int(nz), int(p)
        self.settings = dict(eps_abs=eps_abs, eps_rel=eps_rel, max_iter=int(max_iter),
                             polishing=bool(polishing), verbose=bool(verbose), warm_starting=True)
        # verify tolerance matched to the solver's (polishing usually makes it exact)
        self.verify_tol = max(1e-7, 10.0 * (eps_abs + eps_rel))
        m = self.p + self.nz
        # dense CSC pattern of [A; I]: column j holds rows 0..m-1
        self._A_indptr = np.arange(0, m * self.nz + 1, m, dtype=np.int64)
        self._A_indices = np.tile(np.arange(m, dtype=np.int64), self.nz)
        self._P_indptr = np.arange(self.nz + 1, dtype=np.int64)
        self._P_indices = np.arange(self.nz, dtype=np.int64)
        self._eye = np.eye(self.nz)
        self._solver = None

    def _fail(self, code, z=None):
        z = np.full(self.nz, np.nan) if z is None else z
        return QPSolution(z=np.asarray(z, np.float64), status=np.int32(code),
                          active=np.zeros(self.p, bool), iterations=np.int32(0))

    def solve(self, P, q, A, b, lb, ub) -> QPSolution:
        nz, p = self.nz, self.p
        P = np.asarray(P, np.float64).reshape(nz)
        q = np.asarray(q, np.float64).reshape(nz)
        A = np.asarray(A, np.float64).reshape(p, nz)
        b = np.asarray(b, np.float64).reshape(p)
        lb = np.asarray(lb, np.float64).reshape(nz)
        ub = np.asarray(ub, np.float64).reshape(nz)
        if not (np.isfinite(P).all() and np.isfinite(q).all() and np.isfinite(A).all()) or np.isnan(
            np.concatenate([b, lb, ub])
        ).any():
            return self._fail(st.NONFINITE)
        if not (P > 0).all():
            return self._fail(st.SOLVER_FAILED)
        if (lb > ub).any() or (b == np.inf).any() or (lb == np.inf).any() or (ub == -np.inf).any():
            return self._fail(st.INFEASIBLE)
        Ax = np.concatenate([A, self._eye], axis=0).ravel(order="F")  # CSC data order
        l = np.concatenate([b, lb])
        u = np.concatenate([np.full(p, np.inf), ub])
        if self._solver is None:
            Pm = sp.csc_matrix((P.copy(), self._P_indices, self._P_indptr), shape=(nz, nz))
            Am = sp.csc_matrix((Ax, self._A_indices, self._A_indptr), shape=(p + nz, nz))
            s = osqp.OSQP()
            s.setup(P=Pm, q=q, A=Am, l=l, u=u, **self.settings)
            self._solver = s
        else:
            self._solver.update(Px=P, Ax=Ax, q=q, l=l, u=u)
        res = self._run()
        code = _STATUS_MAP.get(int(res.info.status_val), st.SOLVER_FAILED)
        if code == st.SOLVER_FAILED and p > 1:
            # ADMM can stall on repeated half-spaces (e.g. the same barrier row
            # twice); retry once with each parallel group reduced to its
            # tightest row (the feasible set is unchanged).
            l2 = _drop_parallel_duplicates(A, b)
            if l2 is not None:
                self._solver.update(l=np.concatenate([l2, lb]))
                res = self._run()
                code = _STATUS_MAP.get(int(res.info.status_val), st.SOLVER_FAILED)
        z = np.array(res.x, dtype=np.float64, copy=True) if res.x is not None else np.full(nz, np.nan)
        zf = z if np.isfinite(z).all() else np.where(np.isfinite(z), z, 0.0)
        # lean host-side verify (same criterion as rta_service.qp.verify)
        Az = A @ zf
        bfin = np.where(b > -np.inf, np.abs(b), 0.0)
        scale = 1.0 + bfin + np.abs(A) @ np.abs(zf)
        if code == st.OK:
            vt = self.verify_tol
            if zf is not z:
                code = st.NONFINITE
            elif not (
                ((Az - b >= -vt * scale) & ((scale < np.inf) | (b == -np.inf))).all()
                and (z >= lb - vt * (1.0 + np.where(lb > -np.inf, np.abs(lb), 0.0))).all()
                and (z <= ub + vt * (1.0 + np.where(ub < np.inf, np.abs(ub), 0.0))).all()
            ):
                code = st.VERIFY_FAILED
        y = res.y[:p] if res.y is not None else np.zeros(p)
        active = ((y < -1e-9) | (np.abs(Az - b) <= _ACTIVE_TOL * scale)) & (b > -np.inf)
        return QPSolution(z=z, status=np.int32(code), active=active, iterations=np.int32(res.info.iter))

    def _run(self):
        if self.settings["verbose"] or not self.settings["polishing"]:
            return self._solver.solve(raise_error=False)
        return _quiet_solve(self._solver)


def _drop_parallel_duplicates(A, b):
    """Lower bounds ``b`` with every row that is a positive multiple of another
    row disabled except the tightest one; None when there is nothing to drop."""
    on = np.isfinite(b)
    nrm = np.linalg.norm(A, axis=1)
    on &= nrm > 0
    if on.sum() < 2:
        return None
    nrm_s = np.where(nrm > 0, nrm, 1.0)
    U = A / nrm_s[:, None]
    bn = np.where(on, b / nrm_s, -np.inf)
    par = (U @ U.T >= 1.0 - 1e-12) & on[:, None] & on[None, :]
    b2 = b.copy()
    changed = False
    for i in np.flatnonzero(on):
        grp = np.flatnonzero(par[i])
        best = grp[np.argmax(bn[grp])]
        if i != best and np.isfinite(b2[i]):
            b2[i] = -np.inf
            changed = True
    return b2 if changed else None

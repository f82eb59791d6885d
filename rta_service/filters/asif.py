"""Explicit ASIF: the minimally invasive QP over barrier rows of control-invariant constraints."""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service import small
from rta_service import status as S
from rta_service.backup import BackupController
from rta_service.constraints import Constraint, InequalityRow, unique_names
from rta_service.filters.base import RTAFilter
from rta_service.filters.fail_safe import decide, prepare_inputs
from rta_service.filters.records import MODE_FAIL_SAFE, MODE_QP, MODE_RELAXED, SOURCE_NONE, FilterInfo
from rta_service.filters.safety_qp import slack_layout, solve_safety_qp


# Slack weight of every hard row in the relaxed QP (the no-backup fallback), relative to the unit
# weight of ‖u − u_des‖²: one QP stands in for the lexicographic "least violation, then closest to
# u_des". Its answer is off the lexicographic optimum by O(‖u − u_des‖ / (RELAX_WEIGHT·|a|)) in u
# (~1e-8 for unit rows); a larger weight makes the scaled problem ill-conditioned (at 1e10 the
# active-set solve misses the bounds by 1e-6). Soft constraints keep their own slack weights.
RELAX_WEIGHT = 1e8


def declaration_probes(n: int, extra=None, count: int = 4, seed: int = 0) -> list[np.ndarray]:
    """States at which constraint declarations are checked (seeded, away from the origin)."""
    rng = np.random.default_rng(seed)
    probes = [rng.normal(size=n) * (1.0 + 3.0 * k) for k in range(count)]
    if extra is not None:
        probes = [np.asarray(e, dtype=np.float64) for e in np.atleast_2d(extra)] + probes
    return probes


class ExplicitASIF(RTAFilter):
    """Explicit active set invariance filter.

    Solves ``min ‖u − u_des‖²`` subject to ``∇h(f + g u) + α(h) ≥ 0`` for every
    enabled constraint (HOCBF rows for ``relative_degree > 1``), the direct
    rows, and ``u_min ≤ u ≤ u_max``. A failed, infeasible or unverifiable QP
    gives the backup action (when ``backup`` is given). Without a backup it
    gives the least-violating action: the QP again with a slack on every row
    (weight :data:`RELAX_WEIGHT`; soft constraints keep theirs), so least
    violation first, then closest to ``u_des``, within the bounds (mode and
    fallback ``"relaxed"``, status that of the failed QP); the fail-safe only
    when that fails too (non-finite numbers, invalid input, a failed solve).

    Args:
        system: a :class:`~rta_service.ControlAffineSystem`.
        constraints: control-invariant constraints (names unique).
        rows: direct inequality rows (:class:`~rta_service.InequalityRow`).
        backup: optional :class:`~rta_service.BackupController` used when the QP fails.
        fail_safe: constant action when no backup applies (default: 0 projected on the bounds).
        backend: QP backend, ``"jax"`` (in-graph) or ``"osqp"``.
        params: default parameter pytree (defaults to ``system.params``).
        state_converter: maps a user state object to the state vector (object form).
        rta_state: optional in-graph map ``rta_state(x, p) -> x_rta`` (same size) from the
            filter's input state to the RTA state its model and constraints use (e.g. a
            permutation putting this agent's block first). Pure JAX.
        probe_states: extra states at which HOCBF relative degrees are checked.
        qp_options: keyword options for the QP backend.
    """

    # The object form runs the fallback (the backup, or without one the relaxed QP: a second QP)
    # as a second program, only when a decision failed: see RTAFilter's options.
    _object_form_defers_fallback = True

    def __init__(
        self,
        system,
        constraints: Sequence[Constraint],
        *,
        rows: Sequence[InequalityRow] = (),
        backup: BackupController | None = None,
        fail_safe=None,
        backend: str = "jax",
        params: Any = None,
        state_converter: Callable | None = None,
        rta_state: Callable | None = None,
        probe_states=None,
        qp_options: dict | None = None,
    ):
        constraints, self.rows = tuple(constraints), tuple(rows)
        if not constraints and not self.rows:
            raise ValueError("ExplicitASIF needs at least one constraint or row")
        self._setup(system, constraints, backup=backup, fail_safe=fail_safe, params=params,
                    state_converter=state_converter, rta_state=rta_state, needs_backup=False, needs_constraints=False)
        self._labels = self._names + unique_names(self.rows, "row")
        if set(self._names) & {r.name for r in self.rows}:
            raise ValueError("constraint and row names must not overlap")
        self.backend = backend
        self.qp_options = dict(qp_options or {})
        self._layout = slack_layout([c.slack_weight for c in self.constraints] + [None] * len(self.rows))
        self._relaxed_layout = slack_layout(
            [RELAX_WEIGHT if c.slack_weight is None else c.slack_weight for c in self.constraints]
            + [RELAX_WEIGHT] * len(self.rows)
        )
        for c in self.constraints:
            c.check_relative_degree(system, self.params, declaration_probes(system.n, probe_states))

    def barrier_rows(self, state, x, p):
        """``(A, b, h, phi)``: the QP rows and the constraint values.

        Disabled rows get ``A = 0``, ``b = -inf`` (the solvers' convention). An
        enabled row whose ``A`` or ``b`` is not finite, or whose constraint's
        ``h`` or φ is not, gets ``b = NaN`` (``A`` as computed): the QP then
        reports ``nonfinite`` instead of reading a ``b = -inf`` from an overflow
        as a disabled row. The enabled mask is applied after this check, so a
        disabled constraint's numbers are never looked at.
        """
        fx, gx = self.system.f(x, p), self.system.g(x, p)
        rows_a, rows_b, hs, phis = [], [], [], []
        for c in self.constraints:
            a, b, h, phi = c.row_and_values(self.system, x, p, fx, gx)
            rows_a.append(a)
            rows_b.append(b)
            hs.append(h)
            phis.append(phi)
        for r in self.rows:
            a, b = r.row(x, p)
            rows_a.append(a)
            rows_b.append(b)
        A = jnp.stack(rows_a)
        b = jnp.stack(rows_b)
        enabled = jnp.concatenate([state.enabled, jnp.ones(len(self.rows), bool)])
        h = jnp.stack(hs) if hs else jnp.zeros(0)
        phi = jnp.stack(phis) if phis else jnp.zeros(0)
        # elementwise only (no reduction here): a non-finite A entry of an enabled row is left for
        # the QP's own finiteness check, a non-finite b, h or φ becomes b = NaN
        values_ok = jnp.concatenate([jnp.isfinite(h) & jnp.isfinite(phi), jnp.ones(len(self.rows), bool)])
        b = jnp.where(enabled, jnp.where(values_ok & jnp.isfinite(b), b, jnp.nan), -jnp.inf)
        A = jnp.where(enabled[:, None], A, 0.0)
        return A, b, h, phi

    @property
    def supports_deferred_fallback(self) -> bool:
        # Batched callers of ``step(..., defer_fallback=True)`` apply ``fallback_action(state, x, p)``,
        # which has no desired command, and the relaxed QP needs one: without a backup the step
        # keeps its fallback in the graph.
        return self.backup is not None

    def _relaxed_or_fail_safe(self, u_in, A, b, usable, u_des):
        """``(u, mode, intervening)``: the relaxed QP's action where it verifies and ``usable``, else the fail-safe."""
        qp = solve_safety_qp(self.system, u_in, A, b, self._relaxed_layout, self.backend, self.qp_options)
        ok = usable & (qp.status == S.OK) & small.all_finite(qp.u)
        fs = self.system.clip(jnp.asarray(self.fail_safe, jnp.float64))
        u = jnp.where(ok, self.system.clip(jnp.where(jnp.isfinite(qp.u), qp.u, 0.0)), fs)
        mode = jnp.where(ok, MODE_RELAXED, MODE_FAIL_SAFE).astype(jnp.int32)
        return u, mode, jnp.bool_(True)  # it stands in for a failed decision: an intervention

    def fallback_action(self, state, x, p=None, u_des=None):
        """``(u, state', mode)``: the action a failed decision gets (see :meth:`RTAFilter.fallback_action`).

        With a backup: the backup's action. Without one, given ``u_des``: the
        relaxed QP's least-violating action (the fail-safe when that fails or
        the inputs are not finite); without ``u_des``: the fail-safe.
        """
        if self.backup is not None or u_des is None:
            return super().fallback_action(state, x, p)
        p = self.params if p is None else p
        x = self._to_rta(x, p)
        x_in, u_in, finite = prepare_inputs(self.system, x, u_des)
        A, b, _, _ = self.barrier_rows(state, x_in, p)
        u, mode, _ = self._relaxed_or_fail_safe(u_in, A, b, finite, jnp.asarray(u_des, jnp.float64))
        return u, state, mode

    def step(self, state, x, u_des, dt, p=None, *, defer_fallback=False):
        p = self.params if p is None else p
        x = self._to_rta(x, p)
        x_in, u_in, finite = prepare_inputs(self.system, x, u_des)
        A, b, h, phi = self.barrier_rows(state, x_in, p)
        qp = solve_safety_qp(self.system, u_in, A, b, self._layout, self.backend, self.qp_options)
        status = jnp.where(finite, qp.status, S.INVALID_INPUT)
        u_des = jnp.asarray(u_des, jnp.float64)
        d = decide(self.system, u_des, qp.u, status, MODE_QP, self.backup, self.fail_safe, jnp.asarray(x, jnp.float64), state.c, p,
                   defer=defer_fallback)
        u, mode, intervening = d.u, d.mode, d.intervening
        if self.backup is None and not defer_fallback:
            # the least-violating action, solved only when the decision failed (when unbatched)
            u, mode, intervening = jax.lax.cond(
                status == S.OK,
                lambda: (u, mode, intervening),
                lambda: self._relaxed_or_fail_safe(u_in, A, b, finite, u_des),
            )
        k = len(self._labels)
        info = FilterInfo(
            intervening, qp.active & (status == S.OK), h, phi, d.status, d.fallback, mode,
            jnp.full(k, -1, jnp.int32), jnp.int32(SOURCE_NONE),
        )
        return u, state._replace(c=d.c), info


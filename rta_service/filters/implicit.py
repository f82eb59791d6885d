"""Implicit Simplex and implicit ASIF: the safe set defined online by rolling the backup forward.

Both filters need a backup trajectory ``φ0 … φH`` (``H = backup_window``
steps of ``backup_dt``). It comes from the propagator: a JAX one keeps the
whole filter pure and jittable; an external one (an FMU, any host
simulator) supplies the trajectory on the host and the JAX model supplies
the sensitivities along it. When the external simulator fails, the JAX model
stands in for that call and the decision says so (``trajectory``).

The sensitivities along the trajectory and the checks on an external one
are in :mod:`~rta_service.filters.trajectory`.
"""

from __future__ import annotations

import abc
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service import small
from rta_service import status as S
from rta_service.backup import BackupController
from rta_service.constraints import Constraint, InequalityRow, unique_names
from rta_service.filters.base import RTAFilter, constraint_values_at
from rta_service.filters.fail_safe import decide, prepare_inputs
from rta_service.filters.records import MODE_QP, SOURCE_EXTERNAL, SOURCE_JAX, SOURCE_MODEL_FALLBACK, FilterInfo
from rta_service.filters.safety_qp import SlackLayout, solve_safety_qp
from rta_service.filters.simplex import switch_decision
from rta_service.filters.trajectory import (  # noqa: F401  (trajectory_sensitivities: also importable from here)
    checked_external,
    clipped_backup,
    select_points,
    trajectory_sensitivities,
)
from rta_service.propagators import Trajectory, check_sizes


class _Implicit(RTAFilter):
    """What the implicit filters share: the set-up, and the backup trajectory (JAX, external, or the model
    standing in). A subclass provides ``_start`` / ``_host_start`` (where the trajectory starts, in the
    graph and on the host) and ``_core`` (the decision on a trajectory)."""

    def __init__(
        self,
        system,
        constraints: Sequence[Constraint],
        backup: BackupController,
        *,
        backup_window: int = 100,
        backup_dt: float | None = None,
        propagator=None,
        model=None,
        backup_set: Constraint | None = None,
        fail_safe=None,
        params: Any = None,
        state_converter: Callable | None = None,
        rta_state: Callable | None = None,
    ):
        self._setup(system, constraints, backup=backup, fail_safe=fail_safe, params=params,
                    state_converter=state_converter, rta_state=rta_state, needs_backup=True, needs_constraints=True)
        self.backup_window = int(backup_window)
        if self.backup_window < 1:
            raise ValueError(f"backup_window must be >= 1 step, got {backup_window}")
        self.backup_dt = None if backup_dt is None else float(backup_dt)
        self.propagator = system if propagator is None else propagator
        self.model = system if model is None else model
        if not getattr(self.model, "is_jax", False):
            raise ValueError("the sensitivity model must be a JAX propagator (is_jax = True)")
        # A propagator (an FMU, a simulator) of other state or input sizes would be read as this
        # system's trajectory: refuse it here where it says its sizes, at its first rollout otherwise.
        check_sizes(self.propagator, system.n, system.m, "propagator")
        check_sizes(self.model, system.n, system.m, "sensitivity model")
        self.last_propagator_error: BaseException | None = None
        self.backup_set = backup_set
        # An external propagator (not JAX) is a host simulator: the functional step runs it first.
        self.runs_host_simulator = not getattr(self.propagator, "is_jax", False)
        self._rta_host = jax.jit(lambda x, p: self._to_rta(x, p))
        # External simulators get the backup with the system's bounds applied, as the JAX model
        # and the sensitivities see it, whether or not the simulator clips by itself.
        self._host_backup = clipped_backup(backup, system)

    def _bdt(self, dt):
        return dt if self.backup_dt is None else self.backup_dt

    def _model_rollout(self, x0, c0, dt, p) -> Trajectory:
        return self.model.rollout(x0, self.backup, c0, self.backup_window, self._bdt(dt), p)

    # -- the trajectory: JAX, external, or the model standing in -----------
    @abc.abstractmethod
    def _start(self, x, u_try, dt, p):
        """Where the backup trajectory starts (x for ASIF, the one-step prediction for Simplex)."""

    @abc.abstractmethod
    def _host_start(self, x, u_try, dt, p):
        """``_start`` on the host, with the external propagator."""

    @abc.abstractmethod
    def _core(self, state, x, u_des, dt, p, ext, defer=False):
        """The decision on the backup trajectory: ``step``'s, given the external ``(xs, cs, ok)`` or ``None``."""

    def _trajectory(self, state, x, u_try, dt, p, ext):
        """``(xs, cs, source)``; ``ext`` is ``None`` or an external ``(xs, cs, ok)``."""
        if ext is None:
            traj = self._model_rollout(self._start(x, u_try, dt, p), state.c, dt, p)
            return traj.xs, traj.cs, jnp.int32(SOURCE_JAX)
        xs_e, cs_e, ok = ext
        cs_e = jax.tree_util.tree_map(lambda a, ref: jnp.asarray(a, jnp.asarray(ref).dtype), cs_e, state.c)

        def model(_):
            t = self._model_rollout(self._start(x, u_try, dt, p), state.c, dt, p)
            return t.xs, t.cs

        xs, cs = jax.lax.cond(ok, lambda _: (jnp.asarray(xs_e, jnp.float64), cs_e), model, None)
        return xs, cs, jnp.where(ok, SOURCE_EXTERNAL, SOURCE_MODEL_FALLBACK).astype(jnp.int32)

    def _host_trajectory(self, state, x, u_des, dt, p):
        if self.rta_state is not None:
            x = self._rta_host(x, p)
        x = np.asarray(x, np.float64)
        u_try = np.clip(np.asarray(u_des, np.float64), self.system.control_lower, self.system.control_upper)
        try:
            x0 = self._host_start(x, u_try, dt, p)
            traj = self.propagator.rollout(x0, self._host_backup, state.c, self.backup_window, self._bdt(dt), p)
            ok = bool(traj.ok)
            if ok:  # its word is not enough: shapes and finiteness, checked here
                xs, cs = checked_external(traj, state.c, self.backup_window, self.system.n)
        except Exception as exc:  # noqa: BLE001 - an external simulator may fail in any way
            self.last_propagator_error = exc
            ok = False
        if not ok:  # shapes must stay static for the jitted core
            xs = np.zeros((self.backup_window + 1, self.system.n))
            cs = jax.tree_util.tree_map(
                lambda a: np.zeros((self.backup_window + 1,) + np.shape(a), np.asarray(a).dtype), state.c
            )
        return xs, cs, np.bool_(ok)

    # -- functional and object forms ----------------------------------------
    def step(self, state, x, u_des, dt, p=None, *, defer_fallback=False):
        """Functional step. Pure and jittable with a JAX propagator; with an external one it runs the
        simulator on the host first (not jittable)."""
        p = self.params if p is None else p
        ext = self._host_trajectory(state, x, u_des, dt, p) if self.runs_host_simulator else None
        return self._core(state, x, u_des, dt, p, ext, defer_fallback)

    def _host_input(self, dt, inputs, p):
        """The external trajectory for one object-form call (the simulator gets the host float ``dt``)."""
        _, x, u_des, _ = self._packing.split_inputs(inputs)
        return self._host_trajectory(self.state, x, u_des, dt, p)

    def _object_core(self):
        # With an external propagator the program is the core on the host trajectory (an input), and the
        # model's dt is the traced one.
        return self._core if self.runs_host_simulator else super()._object_core()


class ImplicitSimplex(_Implicit):
    """Implicit Simplex.

    Predicts one step under the desired command (clipped to the bounds), then
    rolls the backup forward ``backup_window`` steps from the prediction; the
    desired command is kept only if every enabled constraint holds at every
    trajectory point (and ``backup_set`` at the final one). Otherwise the
    backup action is applied, and kept for ``latch_steps`` more steps.

    Args:
        system: the plant model (also the default propagator and sensitivity model).
        constraints: allowable-set constraints φ ≥ 0 (checked along the trajectory).
        backup: the backup controller.
        backup_window: trajectory length in steps.
        backup_dt: trajectory step (default: the control period ``dt``).
        propagator: JAX propagator or an external one (``is_jax = False``).
        model: JAX model used when the external propagator fails (default ``system``).
        backup_set: optional constraint required at the final trajectory point.
        latch_steps: steps to stay on the backup after a switch.
        rta_state: as for :class:`~rta_service.ExplicitASIF`.
    """

    def __init__(self, system, constraints, backup, *, latch_steps: int = 0, **kw):
        super().__init__(system, constraints, backup, **kw)
        self.latch_steps = int(latch_steps)
        self._labels = self._names + (("backup_set",) if self.backup_set is not None else ())

    def _start(self, x, u_try, dt, p):
        return self.model.step(x, u_try, dt, p)

    def _host_start(self, x, u_try, dt, p):
        return self.propagator.step(x, u_try, dt, p)

    def _core(self, state, x, u_des, dt, p, ext, defer=False):
        x = self._to_rta(x, p)
        x_in, u_in, finite = prepare_inputs(self.system, x, u_des)
        u_try = self.system.clip(u_in)
        xs, _, source = self._trajectory(state, x_in, u_try, dt, p, ext)
        vals = jnp.stack([jax.vmap(lambda z, c=c: c.value(z, p))(xs) for c in self.constraints])  # (nc, H+1)
        fin = jnp.isfinite(vals)
        worst = jnp.where(fin, vals, -jnp.inf)  # a non-finite value counts as violated (and latches) ...
        violated = state.enabled & jnp.any(worst < 0, axis=1)
        points = jnp.argmin(worst, axis=1).astype(jnp.int32)
        # ... and makes the decision unverifiable: so does a non-finite trajectory state.
        nonfinite = ~jnp.all(fin | ~state.enabled[:, None]) | ~jnp.all(jnp.isfinite(xs))
        if self.backup_set is not None:
            hb = self.backup_set.value(xs[-1], p)
            violated = jnp.concatenate([violated, ~(hb >= 0)[None]])
            points = jnp.concatenate([points, jnp.array([self.backup_window], jnp.int32)])
            nonfinite = nonfinite | ~jnp.isfinite(hb)
        u, c_next, latch, mode, status = switch_decision(
            self.system, state, self.backup, jnp.any(violated), u_try, x_in, p, self.latch_steps
        )
        status = jnp.where(nonfinite, S.NONFINITE, status)
        status = jnp.where(finite, status, S.INVALID_INPUT)
        state = state._replace(c=c_next, latch=latch)
        xr = jnp.asarray(x, jnp.float64)
        d = decide(self.system, jnp.asarray(u_des, jnp.float64), u, status, mode, self.backup, self.fail_safe, xr, state.c, p, defer=defer)
        h, phi = constraint_values_at(self.constraints, x_in, p)
        info = FilterInfo(d.intervening, violated & ~d.fallback, h, phi, d.status, d.fallback, d.mode, points, source)
        return d.u, state._replace(c=d.c), info


class ImplicitASIF(_Implicit):
    """Implicit ASIF.

    Rolls the backup forward from the current state and enforces, at
    trajectory points ``φj``, the rows
    ``∇φ(φj)·Sj·(f(x) + g(x)u) + α(φ(φj)) ≥ 0`` (and the ``backup_set`` row at
    the final point), the direct rows and the control bounds, minimising
    ``‖u − u_des‖²``. Row reduction keeps the first ``window`` points, the
    ``keep_min`` points of least constraint value among the rest, and the
    final point; labels name the constraint and point (``"name@j"``).

    Args (beyond :class:`ImplicitSimplex`'s):
        window: trajectory points always kept (from the start).
        keep_min: further points kept per constraint, those of least value.
        condition: ``"continuous"`` (the rows above) or ``"discrete"``:
            ``ẋ`` replaced by ``(x⁺(u) − x)/dt`` with ``x⁺`` from the model,
            linearised in ``u`` around the clipped desired command.
        rows, backend, qp_options: as for :class:`~rta_service.ExplicitASIF`.
    """

    def __init__(
        self,
        system,
        constraints,
        backup,
        *,
        window: int = 5,
        keep_min: int = 5,
        condition: str = "continuous",
        rows: Sequence[InequalityRow] = (),
        backend: str = "jax",
        qp_options: dict | None = None,
        **kw,
    ):
        super().__init__(system, constraints, backup, **kw)
        if condition not in ("continuous", "discrete"):
            raise ValueError(f"condition must be 'continuous' or 'discrete', got {condition!r}")
        self.condition = condition
        self.rows = tuple(rows)
        unique_names(self.rows, "row")
        self.backend = backend
        self.qp_options = dict(qp_options or {})
        self._first, self._k, self._npts = select_points(self.backup_window, int(window), int(keep_min))
        labels: list[str] = []
        soft: list[int] = []  # slack index per row, -1 for hard rows
        slack_weights: list[float] = []
        for c in self.constraints:
            s_idx = -1
            if c.soft:
                s_idx = len(slack_weights)
                slack_weights.append(c.slack_weight)
            labels += [c.name] * self._npts
            soft += [s_idx] * self._npts
        if self.backup_set is not None:
            labels.append("backup_set")
            soft.append(-1)
        labels += [r.name for r in self.rows]
        soft += [-1] * len(self.rows)
        sel = np.zeros((len(labels), len(slack_weights)))
        for i, s_idx in enumerate(soft):
            if s_idx >= 0:
                sel[i, s_idx] = 1.0
        self._layout = SlackLayout(sel, np.asarray(slack_weights, dtype=np.float64))
        self._labels = tuple(labels)

    def _start(self, x, u_try, dt, p):
        return x

    def _host_start(self, x, u_try, dt, p):
        return x

    def _point_indices(self, values):
        """Indices of the kept trajectory points for one constraint's values along the trajectory."""
        H = self.backup_window
        first = jnp.arange(self._first)
        if self._k == 0:
            return first
        middle = values[self._first : H]
        _, idx = jax.lax.top_k(-jnp.where(jnp.isfinite(middle), middle, -jnp.inf), self._k)
        return jnp.concatenate([first, self._first + idx, jnp.array([H])])

    def _dynamics_terms(self, x, u_try, dt, p):
        """``(f_eff, g_eff)`` with ``ẋ ≈ f_eff + g_eff u``."""
        if self.condition == "continuous":
            return self.system.f(x, p), self.system.g(x, p)
        x_plus = self.model.step(x, u_try, dt, p)
        Bd = jax.jacfwd(lambda u: self.model.step(x, u, dt, p))(u_try)
        return (x_plus - x - Bd @ u_try) / dt, Bd / dt

    def _core(self, state, x, u_des, dt, p, ext, defer=False):
        x = self._to_rta(x, p)
        x_in, u_in, finite = prepare_inputs(self.system, x, u_des)
        u_try = self.system.clip(u_in)
        xs, cs, source = self._trajectory(state, x_in, u_try, dt, p, ext)
        Ss = trajectory_sensitivities(self.model.step, self.backup, self.system, xs, cs, self._bdt(dt), p)
        f_eff, g_eff = self._dynamics_terms(x_in, u_try, dt, p)
        A_rows, b_rows, h_rows, en_rows, pts, all_vals = [], [], [], [], [], []
        for k, c in enumerate(self.constraints):
            vals = jax.vmap(lambda z, c=c: c.value(z, p))(xs)
            idx = self._point_indices(vals)
            grads = jax.vmap(jax.grad(lambda z, c=c: c.value(z, p)))(xs[idx])  # (P, n)
            dS = jnp.einsum("pn,pnk->pk", grads, Ss[idx])  # ∇φ(φj) Sj
            v = vals[idx]
            A_rows.append(dS @ g_eff)
            b_rows.append(-(dS @ f_eff + c.strengthen(v)))  # disabled rows: b = -inf below
            h_rows.append(v)
            en_rows.append(jnp.broadcast_to(state.enabled[k], v.shape))
            all_vals.append(vals)
            pts.append(idx.astype(jnp.int32))
        if self.backup_set is not None:
            bs = self.backup_set
            vb, gb = jax.value_and_grad(lambda z: bs.value(z, p))(xs[-1])
            dS = gb @ Ss[-1]
            A_rows.append((dS @ g_eff)[None])
            b_rows.append(-(dS @ f_eff + bs.strengthen(vb))[None])
            h_rows.append(vb[None])
            en_rows.append(jnp.ones(1, bool))
            pts.append(jnp.array([self.backup_window], jnp.int32))
        n_traj = sum(int(h.shape[0]) for h in h_rows)
        for r in self.rows:
            a, b = r.row(x_in, p)
            A_rows.append(a[None])
            b_rows.append(b[None])
            en_rows.append((b != -jnp.inf)[None])  # a direct row with b = -inf is switched off
            pts.append(jnp.array([-1], jnp.int32))
        A = jnp.concatenate(A_rows)
        b = jnp.concatenate(b_rows)
        h_pts = jnp.concatenate(h_rows)
        enabled = jnp.concatenate(en_rows)
        # Fail closed: an enabled row with a non-finite entry, a non-finite value of an enabled
        # constraint anywhere along the trajectory, or a non-finite trajectory state or sensitivity
        # makes the decision unverifiable (NONFINITE). Sensitivities are a chain of products
        # S[j+1] = J[j] S[j]: a NaN/inf in any S[j] or J[j] reaches every entry of S[H], so S[H]
        # alone stands for all of them.
        row_finite = jnp.isfinite(b + small.sum_(A * 0.0))  # NaN as soon as any entry is not finite
        nonfinite = (
            small.any_(enabled & ~row_finite)
            | ~jnp.all(jnp.isfinite(jnp.stack(all_vals)) | ~state.enabled[:, None])
            | ~jnp.all(jnp.isfinite(xs))
            | ~small.all_finite(Ss[-1])
        )
        # A trajectory row the control cannot act on (e.g. a position constraint at
        # j = 0, relative degree 2) is not a condition on u: enforcing it would only
        # make the QP infeasible. Invariance is carried by the later points. It may be
        # dropped only where the constraint holds (h(φj) ≥ 0): a violated point the
        # control cannot act on makes the decision INFEASIBLE.
        traj = np.arange(A.shape[0]) < n_traj
        authority = jnp.linalg.norm(A, axis=1) > 1e-9 * (1.0 + jnp.abs(b))
        no_authority = traj & ~authority
        h_all = jnp.concatenate([h_pts, jnp.zeros(A.shape[0] - n_traj)])
        infeasible = small.any_(no_authority & enabled & row_finite & ~(h_all >= 0))
        drop = no_authority | ~enabled | ~row_finite
        b = jnp.where(drop, -jnp.inf, b)
        A = jnp.where(jnp.isfinite(A), A, 0.0)  # the answer is discarded then; keep the QP's data clean
        qp = solve_safety_qp(self.system, u_in, A, b, self._layout, self.backend, self.qp_options)
        status = jnp.where(infeasible, S.INFEASIBLE, qp.status)
        status = jnp.where(nonfinite, S.NONFINITE, status)
        status = jnp.where(finite, status, S.INVALID_INPUT)
        xr = jnp.asarray(x, jnp.float64)
        d = decide(self.system, jnp.asarray(u_des, jnp.float64), qp.u, status, MODE_QP, self.backup, self.fail_safe, xr, state.c, p, defer=defer)
        h, phi = constraint_values_at(self.constraints, x_in, p)
        info = FilterInfo(
            d.intervening, qp.active & (status == S.OK), h, phi, d.status, d.fallback, d.mode,
            jnp.concatenate(pts), source,
        )
        return d.u, state._replace(c=d.c), info

"""What every filter shares: the decision record, the fail-safe rule and the numpy-facing interface.

A filter is two things:

1. a pure functional core, ``init(...) -> state`` and
   ``step(state, x, u_des, dt, p) -> (u, state, info)``, which jits, vmaps
   over agents and scans over time;
2. the paper's standard RTA interface, ``rta.filter(x, u_des, dt) ->
   FilterResult``, numpy in and out, holding the filter state between calls.

Subclasses implement ``_labels`` (constraint names), ``_row_labels`` (names
of the QP rows reported in ``active``), ``init`` and ``step``; this module
does the rest.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service import small
from rta_service import status as S
from rta_service.system import traced_dt

# Which action a decision used.
MODE_PRIMARY = 0  # the desired command (possibly clipped to the bounds)
MODE_QP = 1  # the QP's minimally modified command
MODE_BACKUP = 2  # the backup controller
MODE_FAIL_SAFE = 3  # the configured fail-safe action
MODE_RELAXED = 4  # no backup: the least-violating action (the QP relaxed with slack on its rows)
MODE_NAMES = {MODE_PRIMARY: "primary", MODE_QP: "qp", MODE_BACKUP: "backup", MODE_FAIL_SAFE: "fail_safe",
              MODE_RELAXED: "relaxed"}

# Where a backup trajectory came from.
SOURCE_NONE = 0  # the filter uses no trajectory
SOURCE_JAX = 1  # the JAX propagator
SOURCE_EXTERNAL = 2  # an external simulator (FMU, ...)
SOURCE_MODEL_FALLBACK = 3  # the external simulator failed; the JAX model was used for this call
SOURCE_NAMES = {SOURCE_NONE: None, SOURCE_JAX: "jax", SOURCE_EXTERNAL: "external", SOURCE_MODEL_FALLBACK: "model_fallback"}

INTERVENTION_EPS = 1e-6


class InvalidInputError(ValueError):
    """Raised by ``rta.filter`` for a state or command of the wrong shape, or containing NaN/inf.

    The functional ``step`` reports the same condition as status
    ``"invalid_input"`` and returns the fail-safe action instead.
    """


class FilterInfo(NamedTuple):
    """The decision record of a functional ``step`` (a pytree of arrays).

    Attributes:
        intervening: ``‖u − u_des‖ > ε``.
        active: bool per reported QP row (see ``row_labels``).
        h: each constraint's value h at ``x``.
        phi: each constraint's monitoring value φ at ``x``.
        status: a code from :mod:`rta_service.status`.
        fallback: the backup or fail-safe action replaced a failed decision.
        mode: which action was used (``MODE_*``).
        points: per reported row, the backup-trajectory point it was built
            at (implicit filters), or -1.
        source: for trajectory filters, where the backup trajectory came
            from (``SOURCE_*``); ``SOURCE_NONE`` otherwise.
    """

    intervening: jax.Array
    active: jax.Array
    h: jax.Array
    phi: jax.Array
    status: jax.Array
    fallback: jax.Array
    mode: jax.Array
    points: jax.Array
    source: jax.Array


@dataclass(slots=True)
class FilterResult:
    """One decision of ``rta.filter``.

    Attributes:
        u: the safe action (numpy); always within the control bounds.
        intervening: whether ``u`` differs from the desired command.
        active: names of the active constraint rows.
        values: constraint name -> h at the current state.
        phi: constraint name -> φ (monitoring value) at the current state.
        status: ``"ok"`` when the filter's own answer was used; otherwise the
            reason it could not be (``"infeasible"``, ``"solver_failed"``,
            ``"nonfinite"``, ``"verify_failed"``, ``"invalid_input"``).
        fallback: ``None``, or ``"backup"`` / ``"relaxed"`` / ``"fail_safe"``:
            the action that replaced a failed decision. ``"relaxed"`` (explicit
            ASIF without a backup): the least-violating action, the QP with
            slack on its rows (least violation first, then closest to the
            desired command), within the bounds; ``status`` still names why
            the QP itself failed.
        mode: ``"primary"``, ``"qp"``, ``"backup"``, ``"relaxed"`` or ``"fail_safe"``.
        trajectory: for implicit filters, where the backup trajectory came
            from: ``"jax"``, ``"external"``, or ``"model_fallback"`` when an
            external simulator failed and the JAX model stood in; else ``None``.
    """

    u: np.ndarray
    intervening: bool
    active: tuple[str, ...]
    values: dict[str, float]
    phi: dict[str, float]
    status: str
    fallback: str | None
    mode: str
    trajectory: str | None = None

    def to_dict(self) -> dict:
        return {
            "u": self.u.tolist(),
            "intervening": self.intervening,
            "active": list(self.active),
            "values": self.values,
            "phi": self.phi,
            "status": self.status,
            "fallback": self.fallback,
            "mode": self.mode,
            "trajectory": self.trajectory,
        }


_F64 = np.dtype(np.float64)


def _checked_vector(value, size: int, what: str, *, check_finite: bool = True) -> np.ndarray:
    """``value`` as a float64 vector of ``size``, or an ``InvalidInputError`` that says what is wrong."""
    if value.__class__ is np.ndarray and value.dtype is _F64:  # the common case, without a conversion call
        arr = value
    else:
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"{what} must be numeric, got {type(value).__name__}: {exc}") from exc
    if arr.shape != (size,):
        raise InvalidInputError(f"{what} must have shape ({size},), got {arr.shape}")
    if check_finite and _any_nonfinite(arr):
        _raise_if_nonfinite(arr, what)
    return arr


def _any_nonfinite(arr: np.ndarray) -> bool:
    # For short vectors a Python float sum is several times cheaper than isfinite().all(): it is
    # finite only when every entry is, and never warns (numpy's reductions warn on overflow). The
    # exact test runs when the sum is not finite, so huge finite values overflowing it still pass.
    if arr.size > 96:  # beyond this the list costs more than numpy's pass
        return not np.isfinite(arr).all()
    return not math.isfinite(sum(arr.tolist())) and not np.isfinite(arr).all()


def _raise_if_nonfinite(arr: np.ndarray, what: str) -> None:
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise InvalidInputError(f"{what} contains NaN/inf at indices {bad.tolist()}")


def _checked_dt(dt) -> float:
    try:
        dt = float(dt)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"dt must be a number, got {dt!r}") from exc
    if not (0.0 < dt < float("inf")):
        raise InvalidInputError(f"dt must be positive and finite, got {dt}")
    return dt


def pack_info(u, info: FilterInfo) -> jax.Array:
    """One flat float64 vector for the object form: one device-to-host transfer per call."""
    return jnp.concatenate(
        [
            u,
            jnp.stack([info.intervening, info.status, info.fallback, info.mode, info.source]).astype(jnp.float64),
            info.active.astype(jnp.float64),
            info.points.astype(jnp.float64),
            info.h,
            info.phi,
        ]
    )


def patch_fallback(out: np.ndarray, fb: np.ndarray, k: int, m: int) -> None:
    """Write a deferred backup's ``[state', u, mode, intervening]`` (``fb``) into an object-form output
    ``[state', u, intervening, status, fallback, mode, ...]`` (``out``), in place; rows broadcast."""
    out[..., : k + m] = fb[..., : k + m]
    out[..., k + m] = fb[..., k + m + 1]
    out[..., k + m + 3] = fb[..., k + m]


def constraint_values_at(constraints, x, p):
    """``(h, φ)`` of ``constraints`` at the RTA state ``x`` (empty arrays for none)."""
    if not constraints:
        return jnp.zeros(0), jnp.zeros(0)
    return jnp.stack([c.value(x, p) for c in constraints]), jnp.stack([c.monitor(x, p) for c in constraints])


def fail_safe_action(system, fallback_fn, fail_safe, x, c, p):
    """The action used when a decision fails: the backup where it gives a finite action, else the fail-safe.

    Returns ``(u, c_next, mode)``; the action is clipped to the bounds.
    """
    fs = system.clip(jnp.asarray(fail_safe, jnp.float64))
    if fallback_fn is None:
        return fs, c, jnp.int32(MODE_FAIL_SAFE)
    x_safe = jnp.where(jnp.isfinite(x), x, 0.0)
    u_b, c_b = fallback_fn(x_safe, c, p)
    ok = small.all_finite(u_b, x)
    u = jnp.where(ok, system.clip(u_b), fs)
    c_next = jax.tree_util.tree_map(lambda new, old: jnp.where(ok, new, old), c_b, c)
    return u, c_next, jnp.where(ok, MODE_BACKUP, MODE_FAIL_SAFE).astype(jnp.int32)


class Decision(NamedTuple):
    u: jax.Array
    c: Any
    status: jax.Array
    fallback: jax.Array
    mode: jax.Array
    intervening: jax.Array


def decide(system, u_des, u_candidate, status, mode_ok, fallback_fn, fail_safe, x, c, p, defer=False) -> Decision:
    """Apply the fail-safe rule: use ``u_candidate`` only when ``status == OK``.

    Otherwise the backup action (or the fail-safe) replaces it; the desired
    command is never passed through unchecked. The action is clipped to the
    bounds either way. The backup is evaluated under ``lax.cond``, so an
    unbatched call pays for it only when the decision failed. With
    ``defer=True`` the fail-safe stands in and the caller applies the backup
    itself (see :meth:`RTAFilter.fallback_action`): a batched caller can then
    evaluate it only when some member needs it.
    """
    ok = status == S.OK
    fs = system.clip(jnp.asarray(fail_safe, jnp.float64))
    if fallback_fn is None or defer:
        u_fb, c_fb, mode_fb = fs, c, jnp.int32(MODE_FAIL_SAFE)
    else:
        u_fb, c_fb, mode_fb = jax.lax.cond(
            ok,
            lambda: (fs, c, jnp.int32(MODE_FAIL_SAFE)),
            lambda: fail_safe_action(system, fallback_fn, fail_safe, x, c, p),
        )
    u = jnp.where(ok, system.clip(u_candidate), u_fb)
    c_next = jax.tree_util.tree_map(lambda fb, old: jnp.where(ok, old, fb), c_fb, c)
    intervening = is_intervening(u, u_des)
    mode = jnp.where(ok, jnp.where(intervening, mode_ok, MODE_PRIMARY), mode_fb).astype(jnp.int32)
    return Decision(u, c_next, status.astype(jnp.int32), ~ok, mode, intervening)


def is_intervening(u, u_des):
    """``‖u − u_des‖ > ε`` (a non-finite desired command always counts as intervened on)."""
    diff = jnp.where(jnp.isfinite(u_des), u - u_des, jnp.inf)
    return jnp.sqrt(small.dot(diff, diff)) > INTERVENTION_EPS


def default_fail_safe(system) -> np.ndarray:
    """Zero action projected onto the bounds."""
    return np.clip(np.zeros(system.m), system.control_lower, system.control_upper)


class RTAFilter:
    """Base class: the numpy-facing RTA interface over a functional core.

    Subclasses set ``self.system``, ``self.params`` and implement ``init``,
    ``step``, ``constraint_names`` and ``row_labels``.
    """

    system: Any
    params: Any
    state_converter: Callable[[Any], np.ndarray] | None = None
    rta_state: Callable[[jax.Array, Any], jax.Array] | None = None

    def _to_rta(self, x, p):
        """The RTA state the constraints and dynamics see: ``rta_state(x, p)`` (in the graph), or ``x``.

        Mapping once here, rather than inside every constraint, keeps index
        shuffles (e.g. "this agent's block first") out of the autodiff of each
        constraint, where they become scatters.
        """
        x = jnp.asarray(x, jnp.float64)
        return x if self.rta_state is None else jnp.asarray(self.rta_state(x, p), jnp.float64)

    # -- functional core (subclasses) ------------------------------------
    supports_deferred_fallback = True  # ``step(..., defer_fallback=True)`` + ``fallback_action`` work

    # Subclasses set ``_names`` (constraint names) and ``_labels`` (reported QP rows),
    # and ``constraints`` / ``backup`` for the default ``init``.
    _names: tuple[str, ...] = ()
    _labels: tuple[str, ...] = ()

    def init(self, c0=None):
        """A fresh filter state (constraints enabled as declared, the backup's initial state or ``c0``)."""
        return initial_state(self.constraints, getattr(self, "backup", None), c0)

    def step(self, state, x, u_des, dt, p=None, *, defer_fallback=False):  # pragma: no cover - interface
        raise NotImplementedError

    def constraint_values(self, x, p=None):
        """``(h, φ)`` of every constraint at ``x`` (the filter's input state; ``rta_state`` applied). Pure JAX."""
        p = self.params if p is None else p
        return constraint_values_at(self.constraints, self._to_rta(x, p), p)

    def fallback_action(self, state, x, p=None):
        """``(u, state', mode)``: the backup action at ``x`` (or the fail-safe), as a failed decision gets.

        For callers of ``step(..., defer_fallback=True)``, which returns the
        fail-safe for failed decisions and leaves the backup to them.
        """
        p = self.params if p is None else p
        x = self._to_rta(x, p)
        u, c, mode = fail_safe_action(self.system, getattr(self, "backup", None), self.fail_safe, x, state.c, p)
        return u, state._replace(c=c), mode

    @property
    def constraint_names(self) -> tuple[str, ...]:
        return self._names

    @property
    def row_labels(self) -> tuple[str, ...]:
        return self._labels

    # -- object form -----------------------------------------------------
    # The object form keeps the filter state on the host as numpy leaves and gets
    # one flat float64 vector back per call (decision + new state): feeding device
    # outputs back in as inputs, and one transfer per output, each cost microseconds.
    def _object_setup(self):
        leaves, self._state_tree = jax.tree_util.tree_flatten(self.init())
        self._state_leaves = [(np.shape(a), np.asarray(a).dtype) for a in leaves]
        self._state_size = sum(int(np.prod(shape)) for shape, _ in self._state_leaves)
        self._compiled: dict[str, Callable] = {}  # "step" (dt is an input), "fallback", "step_exact"
        self._dt_range = [math.inf]  # the largest dt "step" is exact for (learnt as it is traced)
        self._defer_on = self._defers()
        self._flat = np.asarray(self._flat_state(self.init()))
        labels = self.row_labels
        m, k, nc = self.system.m, len(labels), len(self.constraint_names)
        o = m + 5
        self._slices = (slice(0, m), slice(o, o + k), slice(o + k, o + 2 * k), slice(o + 2 * k, o + 2 * k + nc),
                        slice(o + 2 * k + nc, o + 2 * k + 2 * nc))

    def _unflatten_state(self, flat, xp=jnp):
        """The state pytree from its flat float64 form (in the graph with ``xp=jnp``)."""
        leaves, off = [], 0
        for shape, dtype in self._state_leaves:
            size = int(np.prod(shape))
            leaves.append(xp.reshape(flat[off : off + size], shape).astype(dtype))
            off += size
        return jax.tree_util.tree_unflatten(self._state_tree, leaves)

    @staticmethod
    def _flat_state(state) -> jax.Array:
        leaves = jax.tree_util.tree_leaves(state)
        if not leaves:
            return jnp.zeros(0)
        return jnp.concatenate([jnp.ravel(jnp.asarray(leaf)).astype(jnp.float64) for leaf in leaves])

    def with_params(self, params) -> "RTAFilter":
        """The same filter with other default parameters and its own fresh state.

        It shares this filter's compiled code: ``p`` is a traced argument, so
        agents that differ only by parameters (e.g. which block of a shared
        state is theirs) compile once. A filter with an external propagator
        (a stateful simulator) cannot be shared: build one per agent.
        """
        if getattr(self, "_external", False):
            raise ValueError("a filter with an external propagator holds a simulator; build one filter per agent")
        other = copy.copy(self)  # shares _compiled: same construction, same executables
        other.params = params
        other._flat = np.asarray(self._flat_state(other.init()))
        return other

    def reset(self, c0=None) -> None:
        """Forget latches and backup-controller state (a fresh ``init``)."""
        self._flat = np.asarray(self._flat_state(self.init(c0)))

    @property
    def state(self):
        """The functional filter state held between ``filter`` calls (numpy leaves)."""
        return self._unflatten_state(self._flat, xp=np)

    @state.setter
    def state(self, value):
        self._flat = np.asarray(self._flat_state(value))

    @property
    def _state(self):  # the state as the functional core sees it
        return self.state

    # The object form leaves the backup out of the per-call program and runs it as a
    # second program only when a decision failed (same numbers as the in-graph
    # fallback). Filters whose backup is the fallback and nothing else set this: a
    # heavy backup (e.g. a second QP) would otherwise make every call pay for its
    # program size, and push XLA's CPU runtime from inline to thread-pool execution.
    _object_form_defers_fallback = False

    def _defers(self) -> bool:
        return self._object_form_defers_fallback and getattr(self, "backup", None) is not None

    def _flat_step_fn(self, exact: bool = False, dt_range: list | None = None):
        """The unjitted object-form step ``(flat state, x, u_des, dt, p) -> [state', packed info]``.

        ``dt`` is a traced scalar: one program serves every control period. Tracing it writes
        into ``dt_range[0]`` the largest ``dt`` it is exact for (a ``LinearSystem`` propagator
        discretises by a series with a range; ``exact=True`` takes the matrix exponential instead).
        """
        kw = {"defer_fallback": True} if self._defers() else {}
        dt_range = self._dt_range if dt_range is None else dt_range

        def flat_step(flat_state, x, u_des, dt, p):
            with traced_dt(exact) as traced:
                u, state, info = self.step(self._unflatten_state(flat_state), x, u_des, dt, p, **kw)
            if not exact:
                dt_range[0] = min(dt_range[0], traced["limit"])
            return jnp.concatenate([self._flat_state(state), pack_info(u, info)])

        return small.unroll_small_reductions(flat_step)

    def _flat_fallback_fn(self):
        """The unjitted deferred backup ``(state after the step, x, u_des, p) -> [state', u, mode, intervening]``."""

        def flat_fallback(flat_state, x, u_des, p):
            u, state, mode = self.fallback_action(self._unflatten_state(flat_state), x, p)
            flags = jnp.stack([mode, is_intervening(u, u_des)]).astype(jnp.float64)
            return jnp.concatenate([self._flat_state(state), u, flags])

        return small.unroll_small_reductions(flat_fallback)

    def _split_inputs(self, inputs):
        """``inputs = [flat state, x, u_des, dt]`` -> ``(flat state, x, u_des, dt)``."""
        k, n = self._state_size, self.system.n
        return inputs[:k], inputs[k : k + n], inputs[k + n : -1], inputs[-1]

    def _packed_step(self, exact: bool = False):
        """The compiled object-form step on ``(inputs, p)``, one for every ``dt`` (``exact``: the one for a
        ``dt`` beyond ``_dt_range``)."""
        key = "step_exact" if exact else "step"
        fn = self._compiled.get(key)
        if fn is None:
            step = self._flat_step_fn(exact)
            # inputs = [flat state, x, u_des, dt]: one transfer instead of four
            fn = self._compiled[key] = jax.jit(lambda inputs, p: step(*self._split_inputs(inputs), p))
        return fn

    def _packed_fallback(self):
        fn = self._compiled.get("fallback")
        if fn is None:
            fallback = self._flat_fallback_fn()
            fn = self._compiled["fallback"] = jax.jit(lambda inputs, p: fallback(*self._split_inputs(inputs)[:3], p))
        return fn

    def _apply_deferred_fallback(self, flat: np.ndarray, inputs: np.ndarray, p) -> np.ndarray:
        k = self._state_size
        inputs = inputs.copy()
        inputs[:k] = flat[:k]
        fb = np.asarray(self._packed_fallback()(inputs, p))
        flat = flat.copy()
        patch_fallback(flat, fb, k, self.system.m)
        return flat

    def _as_state_vector(self, x, check_finite: bool = True) -> np.ndarray:
        if self.state_converter is not None:
            x = self.state_converter(x)
        return _checked_vector(x, self.system.n, "state", check_finite=check_finite)

    def filter(self, x, u_des, dt: float, p=None) -> FilterResult:
        """Return a safe action for state ``x`` and desired command ``u_des``.

        Args:
            x: the system state (or any object, with ``state_converter``).
            u_des: the primary controller's command, shape ``(m,)``.
            dt: the control period in seconds; an input of the compiled program, so
                a period that jitters from call to call does not recompile.
            p: parameter pytree; defaults to the filter's ``params``.

        Raises:
            InvalidInputError: wrong shape or NaN/inf in ``x`` or ``u_des``,
                or a ``dt`` that is not a positive finite number.
        """
        system = self.system
        xv = self._as_state_vector(x, check_finite=False)
        uv = _checked_vector(u_des, system.m, "u_des", check_finite=False)
        if dt.__class__ is not float or not 0.0 < dt < math.inf:  # the common case: two comparisons
            dt = _checked_dt(dt)
        inputs = np.concatenate([self._flat, xv, uv, (dt,)])  # the filter state is always finite
        if _any_nonfinite(inputs):
            _raise_if_nonfinite(xv, "state")
            _raise_if_nonfinite(uv, "u_des")
        p = self._device_params() if p is None else p
        flat = np.asarray(self._run(dt, inputs, p))
        k = self._state_size
        if self._defer_on:
            if flat[k + system.m + 2] == 1.0:  # failed: the backup, as a second program
                flat = self._apply_deferred_fallback(flat, inputs, p)
            elif "fallback" not in self._compiled:  # compile it now (warm-up), not at the first failure
                self._apply_deferred_fallback(flat, inputs, p)
        self._flat = flat[:k].copy()  # a view of the output buffer is slower to pass back in
        return self._unpack(flat[k:])

    def _device_params(self):
        """The default ``params``, placed on the device once rather than transferred on every call.

        Filters that run a host simulator keep host parameters: it reads them from Python.
        """
        if getattr(self, "_external", False):
            return self.params
        cached = self.__dict__.get("_params_cache")
        if cached is None or cached[0] is not self.params:
            cached = (self.params, jax.device_put(self.params))
            self._params_cache = cached
        return cached[1]

    def _run(self, dt, inputs, p):
        """One object-form step on ``inputs = [flat state, x, u_des, dt]`` (``dt`` also as the host float):
        the flat vector ``[new state, packed info]``. Hybrid filters override this."""
        fn = self._compiled.get("step")
        if fn is not None and dt <= self._dt_range[0]:
            return fn(inputs, p)
        out = self._packed_step()(inputs, p)  # its first call traces it, which sets the range
        if dt > self._dt_range[0]:  # beyond a LinearSystem series' range (rare): the exponential
            out = self._packed_step(exact=True)(inputs, p)
        return out

    def warmup(self, x, u_des, dt: float) -> None:
        """Compile the object form (for every ``dt``: it is an input) without changing the filter state."""
        saved = self._flat
        self.filter(x, u_des, dt)
        self._flat = saved

    def _unpack(self, flat: np.ndarray) -> FilterResult:
        return self._result(flat.tolist(), flat[: self._slices[0].stop].copy())

    def _result(self, vals: list, u: np.ndarray) -> FilterResult:
        """The :class:`FilterResult` of one packed output, given as a list, and its action ``u``."""
        # List slicing: per-element numpy access costs more than the rest together. The flags and
        # codes are exact small floats, and a float key finds its int key (1.0 == 1).
        su, sa, sp, sh, sphi = self._slices
        m = su.stop
        intervening, status, fallback, mode, source = vals[m : m + 5]
        act = vals[sa]
        if 1.0 in act:  # flags are exact 0.0 / 1.0 (bool -> float64)
            labels, pts = self.row_labels, vals[sp]
            active = tuple(
                labels[i] if pts[i] < 0 else f"{labels[i]}@{int(pts[i])}" for i, a in enumerate(act) if a == 1.0
            )
        else:
            active = ()
        h, phi = vals[sh], vals[sphi]
        values = dict(zip(self._names, h))
        mode_name = MODE_NAMES[mode]
        return FilterResult(
            u,
            intervening == 1.0,
            active,
            values,
            values.copy() if h == phi else dict(zip(self._names, phi)),  # φ defaults to h
            S.STATUS_NAMES[status],
            mode_name if fallback == 1.0 else None,
            mode_name,
            SOURCE_NAMES[source],
        )

    # -- run-time switches -------------------------------------------------
    def set_enabled(self, name: str, enabled: bool) -> None:
        """Enable or disable a constraint by name, without recompiling."""
        names = self.constraint_names
        if name not in names:
            raise KeyError(f"unknown constraint {name!r}; known: {list(names)}")
        self.state = self.with_enabled(self.state, name, enabled)

    def with_enabled(self, state, name: str, enabled: bool):
        """Functional form of ``set_enabled``: a new state with the constraint switched."""
        idx = self.constraint_names.index(name)
        return state._replace(enabled=jnp.asarray(state.enabled).at[idx].set(bool(enabled)))


class FilterState(NamedTuple):
    """State a filter carries between steps (a pytree).

    Attributes:
        enabled: bool per constraint; disabled constraints are not enforced.
        c: the backup controller's state.
        latch: steps left on the backup (Simplex latching); unused by ASIF.
    """

    enabled: jax.Array
    c: Any
    latch: jax.Array


def initial_state(constraints, backup, c0=None) -> FilterState:
    enabled = jnp.asarray([c.enabled for c in constraints], dtype=bool).reshape(len(constraints))
    if c0 is None:
        c0 = backup.initial_state() if backup is not None else ()
    return FilterState(enabled=enabled, c=c0, latch=jnp.int32(0))


def prepare_inputs(system, x, u_des):
    """Check shapes (statically: an error at trace time), sanitise NaN/inf and clip ``u_des`` to the bounds.

    Returns ``(x, u_des, finite)`` with non-finite entries replaced by 0 so
    the numerics stay finite, and the desired command clipped to the control
    bounds before anything else sees it (a finite but huge command, e.g.
    1e308, would otherwise overflow inside the QP); ``finite`` says whether
    the inputs were clean. Callers compare the action against the original
    ``u_des`` (:func:`is_intervening`), so a clipped command counts as
    intervened on.
    """
    x = jnp.asarray(x, jnp.float64)
    u_des = jnp.asarray(u_des, jnp.float64)
    if x.shape != (system.n,):
        raise InvalidInputError(f"state must have shape ({system.n},), got {x.shape}")
    if u_des.shape != (system.m,):
        raise InvalidInputError(f"u_des must have shape ({system.m},), got {u_des.shape}")
    finite = small.all_finite(x, u_des)
    return jnp.where(jnp.isfinite(x), x, 0.0), system.clip(jnp.where(jnp.isfinite(u_des), u_des, 0.0)), finite

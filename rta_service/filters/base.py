"""The filter contract: :class:`RTAFilter`, what a filter provides and what the base gives it.

A filter is two things: a pure functional core (``init``, ``step``) that
jits, vmaps over agents and scans over time, which each filter writes; and
the paper's standard RTA interface ``rta.filter(x, u_des, dt) ->
FilterResult``, numpy in and out, holding the filter state between calls,
which this base builds on the core (from the pieces in
:mod:`~rta_service.filters.object_form`). The decision records live in
:mod:`~rta_service.filters.records`, the fail-safe rule every ``step``
applies in :mod:`~rta_service.filters.fail_safe`.
"""

from __future__ import annotations

import abc
import copy
import functools
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service.constraints import unique_names
from rta_service.filters.fail_safe import (
    fail_safe_action,
    fail_safe_vector,
)
from rta_service.filters.object_form import (
    FlatState,
    Programs,
    any_nonfinite,
    checked_dt,
    checked_vector,
    flat_fallback_fn,
    flat_step_fn,
    raise_if_nonfinite,
    with_fallback,
)
from rta_service.filters.records import (
    FilterInfo,
    FilterResult,
    FilterState,
    InvalidInputError,
    PackedLayout,
    initial_state,
)


def constraint_values_at(constraints, x, p):
    """``(h, φ)`` of ``constraints`` at the RTA state ``x`` (empty arrays for none)."""
    if not constraints:
        return jnp.zeros(0), jnp.zeros(0)
    return jnp.stack([c.value(x, p) for c in constraints]), jnp.stack([c.monitor(x, p) for c in constraints])


class _BuildsObjectForm(abc.ABCMeta):
    """Builds a filter's object form once the ``__init__`` it was constructed with has returned.

    Like a dataclass's ``__post_init__``, but after the outermost ``__init__``
    of a chain (``ImplicitSimplex.__init__`` -> ``_Implicit.__init__``): the
    object form needs the row labels, which the subclass sets last, and no
    subclass has to remember a closing call.
    """

    def __call__(cls, *args, **kwargs):
        filt = super().__call__(*args, **kwargs)
        filt._object_setup()
        return filt


class RTAFilter(metaclass=_BuildsObjectForm):
    """Abstract base of the RTA filters: a functional core, and the object form built on it.

    **A subclass provides**

    * ``__init__``: sets the shared attributes with :meth:`_setup` (``system``,
      ``constraints`` and their names, ``backup``, ``fail_safe``, ``params``,
      ``state_converter``, ``rta_state``), or, holding no constraints of its
      own (``Cascade``), sets ``system``, ``params`` and ``_names`` itself; then
      ``_labels``, the names of the QP rows it reports in ``active``, where
      they are not the constraint names. It does not build the object form:
      the base does, once the outermost ``__init__`` has returned, and refuses
      a filter whose ``__init__`` left ``system`` or ``params`` unset.
    * ``step(state, x, u_des, dt, p=None, *, defer_fallback=False) -> (u,
      state', info)``, pure JAX (jit, vmap, scan). ``x`` is the filter's input
      state ``(n,)`` (map it with ``self._to_rta(x, p)``), ``u_des`` the
      desired command ``(m,)``, ``dt`` the control period (a traced scalar in
      the object form), ``p`` the parameter pytree (``None``: ``params``). It
      returns the action, finite and within the control bounds; the next
      state, of the structure and dtypes of ``init()``; and a
      :class:`FilterInfo` whose ``active`` and ``points`` have one entry per
      ``row_labels`` and ``h`` and ``phi`` one per ``constraint_names``. It
      applies the fail-safe rule (:func:`~rta_service.filters.fail_safe.decide`):
      a decision whose status is not OK gets the fallback action, never
      ``u_des``. With ``defer_fallback=True`` it returns the fail-safe action
      for a failed decision instead and leaves :meth:`fallback_action` to the
      caller (a batched caller evaluates it only for members that failed).
    * where the defaults do not fit: ``init(c0=None)`` (default: a
      :class:`FilterState` over ``constraints`` and ``backup``) with
      ``with_enabled``; ``constraint_values``; ``fallback_action(state, x,
      p=None, u_des=None)`` (default: the backup's action, else the fail-safe).

    **Options a subclass may declare** (class or instance attributes)

    * ``supports_deferred_fallback`` (default ``True``): ``step(...,
      defer_fallback=True)`` followed by ``fallback_action(state', x, p)`` for
      the failed decisions gives ``step``'s result (the batched simulation
      runner relies on it).
    * ``_object_form_defers_fallback`` (default ``False``): the object form
      traces ``step(..., defer_fallback=True)`` and runs
      ``fallback_action(state, x, p, u_des=u_des)`` as a second program, only
      when a decision failed: for a filter whose fallback is heavy (a second
      QP), which would otherwise make every call pay for its program size.
    * ``runs_host_simulator`` (default ``False``): ``step`` runs a simulator on
      the host first, so it does not jit and the filter holds the simulator
      (no ``with_params``, no ``TeamFilter``). Such a filter provides
      ``_host_input(dt, inputs, p)``, called on the host before each object-form
      call, and an ``_object_core()`` that takes its result as a sixth argument.

    **The base gives**

    * the object form: ``filter(x, u_des, dt, p=None) -> FilterResult``
      (inputs checked, ``InvalidInputError`` when they are not valid), with
      ``state``, ``reset``, ``warmup``, ``set_enabled`` and ``with_params``;
      one compiled program per filter for every ``dt`` (a second, exact one
      only for a ``dt`` beyond a ``LinearSystem`` series' range), one flat
      float64 vector each way per call (:class:`PackedLayout`);
    * the defaults named above, and ``constraint_names``, ``row_labels``.
    """

    # Set by every subclass's __init__ (most through _setup).
    system: Any
    params: Any
    fail_safe: np.ndarray
    constraints: tuple = ()
    backup: Any = None  # a BackupController, or none
    state_converter: Callable[[Any], np.ndarray] | None = None
    rta_state: Callable[[jax.Array, Any], jax.Array] | None = None
    _names: tuple[str, ...] = ()  # constraint names (h, φ and the values of a result, in this order)
    _labels: tuple[str, ...] = ()  # reported QP rows (active, points)

    # Options (see the class docstring).
    supports_deferred_fallback = True
    _object_form_defers_fallback = False
    runs_host_simulator = False

    def _setup(self, system, constraints, *, backup, fail_safe, params, state_converter, rta_state,
               needs_backup: bool, needs_constraints: bool) -> None:
        """The constructor arguments every filter shares, checked and stored; ``_labels`` = the constraint names."""
        kind = type(self).__name__
        if needs_backup and backup is None:
            raise ValueError(f"{kind} needs a backup controller")
        self.constraints = tuple(constraints)
        if needs_constraints and not self.constraints:
            raise ValueError(f"{kind} needs at least one constraint")
        self._names = self._labels = unique_names(self.constraints, "constraint")
        self.system = system
        self.backup = backup
        self.fail_safe = fail_safe_vector(system, fail_safe)
        self.params = system.params if params is None else params
        self.state_converter = state_converter
        self.rta_state = rta_state

    # -- the functional core ------------------------------------------------
    @abc.abstractmethod
    def step(self, state, x, u_des, dt, p=None, *, defer_fallback=False):
        """One decision: ``(u, state', info)`` (see the class docstring)."""

    def init(self, c0=None):
        """A fresh filter state (constraints enabled as declared, the backup's initial state or ``c0``)."""
        return initial_state(self.constraints, self.backup, c0)

    def _to_rta(self, x, p):
        """The RTA state the constraints and dynamics see: ``rta_state(x, p)`` (in the graph), or ``x``.

        Mapping once here, rather than inside every constraint, keeps index
        shuffles (e.g. "this agent's block first") out of the autodiff of each
        constraint, where they become scatters.
        """
        x = jnp.asarray(x, jnp.float64)
        return x if self.rta_state is None else jnp.asarray(self.rta_state(x, p), jnp.float64)

    def constraint_values(self, x, p=None):
        """``(h, φ)`` of every constraint at ``x`` (the filter's input state; ``rta_state`` applied). Pure JAX."""
        p = self.params if p is None else p
        return constraint_values_at(self.constraints, self._to_rta(x, p), p)

    def fallback_action(self, state, x, p=None, u_des=None):
        """``(u, state', mode)``: the backup action at ``x`` (or the fail-safe), as a failed decision gets.

        For callers of ``step(..., defer_fallback=True)``, which returns the
        fail-safe for failed decisions and leaves the backup to them. ``u_des``
        is for filters whose fallback depends on the command; this one's does not.
        """
        p = self.params if p is None else p
        x = self._to_rta(x, p)
        u, c, mode = fail_safe_action(self.system, self.backup, self.fail_safe, x, state.c, p)
        return u, state._replace(c=c), mode

    @property
    def constraint_names(self) -> tuple[str, ...]:
        return self._names

    @property
    def row_labels(self) -> tuple[str, ...]:
        return self._labels

    def with_enabled(self, state, name: str, enabled: bool):
        """Functional form of ``set_enabled``: a new state with the constraint switched."""
        idx = self.constraint_names.index(name)
        return state._replace(enabled=jnp.asarray(state.enabled).at[idx].set(bool(enabled)))

    # -- the object form: its programs ----------------------------------------
    def _object_setup(self) -> None:
        """Build the object form (run by the metaclass after ``__init__``)."""
        missing = [name for name in ("system", "params") if not hasattr(self, name)]
        if missing:
            raise TypeError(f"{type(self).__name__}.__init__ must set {missing} (see RTAFilter)")
        fresh = self.init()
        self._flattener = FlatState(fresh)
        self._packing = PackedLayout(self._flattener.size, self.system.n, self.system.m, self.row_labels,
                                     self.constraint_names)
        self._programs = Programs(self._make_step_program, self._make_fallback_program)
        self._defer_on = bool(self._object_form_defers_fallback)
        self._flat = np.asarray(self._flattener.flatten(fresh))

    def _object_core(self) -> Callable:
        """The functional core the object form compiles, ``(state, x, u_des, dt, p) -> (u, state', info)``."""
        return functools.partial(self.step, defer_fallback=True) if self._defer_on else self.step

    def _host_input(self, dt, inputs, p):  # pragma: no cover - only with runs_host_simulator
        raise NotImplementedError(f"{type(self).__name__} declares runs_host_simulator but no _host_input")

    def _flat_step_fn(self, exact: bool, dt_range: list):
        """The unjitted object-form step on flat vectors (also vmapped by ``TeamFilter``)."""
        return flat_step_fn(self._object_core(), self._flattener, self._packing, exact, dt_range)

    def _flat_fallback_fn(self):
        return flat_fallback_fn(self.fallback_action, self._flattener, self._packing)

    def _make_step_program(self, exact: bool, dt_range: list):
        step, split = self._flat_step_fn(exact, dt_range), self._packing.split_inputs
        # inputs = [flat state, x, u_des, dt]: one transfer instead of four
        return jax.jit(lambda inputs, p, *host: step(*split(inputs), p, *host))

    def _make_fallback_program(self):
        fallback, split = self._flat_fallback_fn(), self._packing.split_inputs
        return jax.jit(lambda inputs, p: fallback(*split(inputs)[:3], p))

    def _packed_step(self, exact: bool = False):
        """The compiled object-form step on ``(inputs, p)`` (``exact``: the one for a ``dt`` beyond the series range)."""
        return self._programs.step(exact)

    @property
    def _compiled(self) -> dict:
        """The compiled programs by name (shared with the filters ``with_params`` made)."""
        return self._programs.compiled

    def _device_params(self):
        """The default ``params``, placed on the device once rather than transferred on every call.

        Filters that run a host simulator keep host parameters: it reads them from Python.
        """
        if self.runs_host_simulator:
            return self.params
        cached = self.__dict__.get("_params_cache")
        if cached is None or cached[0] is not self.params:
            cached = (self.params, jax.device_put(self.params))
            self._params_cache = cached
        return cached[1]

    # -- the object form: the call ------------------------------------------
    def _as_state_vector(self, x, check_finite: bool = True) -> np.ndarray:
        if self.state_converter is not None:
            x = self.state_converter(x)
        return checked_vector(x, self.system.n, "state", check_finite=check_finite)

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
        xv = self._as_state_vector(x, check_finite=False)
        uv = checked_vector(u_des, self.system.m, "u_des", check_finite=False)
        if dt.__class__ is not float or not 0.0 < dt < math.inf:  # the common case: two comparisons
            dt = checked_dt(dt)
        inputs = np.concatenate([self._flat, xv, uv, (dt,)])  # the filter state is always finite
        if any_nonfinite(inputs):
            raise_if_nonfinite(xv, "state")
            raise_if_nonfinite(uv, "u_des")
        p = self._device_params() if p is None else p
        programs = self._programs
        if self.runs_host_simulator:  # the simulator gets the host float dt
            out = np.asarray(programs.run(dt, inputs, p, self._host_input(dt, inputs, p)))
        else:
            out = np.asarray(programs.run(dt, inputs, p))
        layout = self._packing
        if self._defer_on:
            if out[layout.failed] == 1.0:  # failed: the fallback, as a second program
                out = with_fallback(programs, layout, out, inputs, p)
            elif "fallback" not in programs.compiled:  # compile it now (warm-up), not at the first failure
                with_fallback(programs, layout, out, inputs, p)
        self._flat = out[layout.state].copy()  # a view of the output buffer is slower to pass back in
        return layout.result(out.tolist(), out[layout.u].copy())

    def warmup(self, x, u_des, dt: float) -> None:
        """Compile the object form (for every ``dt``: it is an input) without changing the filter state."""
        saved = self._flat
        self.filter(x, u_des, dt)
        self._flat = saved

    # -- the object form: its state -----------------------------------------
    @property
    def state(self):
        """The functional filter state held between ``filter`` calls (numpy leaves)."""
        return self._flattener.unflatten(self._flat, xp=np)

    @state.setter
    def state(self, value):
        self._flat = np.asarray(self._flattener.flatten(value))

    def reset(self, c0=None) -> None:
        """Forget latches and backup-controller state (a fresh ``init``)."""
        self._flat = np.asarray(self._flattener.flatten(self.init(c0)))

    def set_enabled(self, name: str, enabled: bool) -> None:
        """Enable or disable a constraint by name, without recompiling."""
        names = self.constraint_names
        if name not in names:
            raise KeyError(f"unknown constraint {name!r}; known: {list(names)}")
        self.state = self.with_enabled(self.state, name, enabled)

    def with_params(self, params) -> "RTAFilter":
        """The same filter with other default parameters and its own fresh state.

        It shares this filter's compiled code: ``p`` is a traced argument, so
        agents that differ only by parameters (e.g. which block of a shared
        state is theirs) compile once. A filter with an external propagator
        (a stateful simulator) cannot be shared: build one per agent.
        """
        if self.runs_host_simulator:
            raise ValueError("a filter with an external propagator holds a simulator; build one filter per agent")
        other = copy.copy(self)  # shares _programs: same construction, same executables
        other.params = params
        other._flat = np.asarray(self._flattener.flatten(other.init()))
        return other


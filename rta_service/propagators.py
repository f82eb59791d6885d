"""Next-state propagators: the interface every trajectory-based filter uses.

A propagator answers two questions about the plant model:

- ``step(x, u, dt, p)``: the state after holding ``u`` for ``dt``;
- ``rollout(x0, backup, c0, horizon_steps, dt, p)``: the closed-loop backup
  trajectory, ``horizon_steps`` steps of ``dt`` under ``backup``.

JAX propagators (``is_jax = True``) are pure and jit end to end. External
propagators (an FMU, a foreign simulator) set ``is_jax = False`` and work on
numpy arrays on the host; the implicit filters then take the trajectory from
them and the sensitivities from the JAX model along that trajectory.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from typing import Any, Callable, Protocol, runtime_checkable

import jax
import numpy as np

import rta_service._x64  # noqa: F401
# Trajectory is defined below both this module and the system models (they build it too); it is
# importable from here as before.
from rta_service.stepping import Trajectory, rk4_step, rollout_with
from rta_service.system import ControlAffineSystem, LinearSystem


@runtime_checkable
class Propagator(Protocol):
    """What a filter needs from a plant model. See the module docstring."""

    is_jax: bool

    def step(self, x, u, dt, p): ...

    def rollout(self, x0, backup, c0, horizon_steps: int, dt, p) -> Trajectory: ...


# ------------------------------------------------------------ sizes ---
def _dim(obj, *names) -> int | None:
    for name in names:
        v = getattr(obj, name, None)
        if isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)):
            return int(v)
    return None


def propagator_sizes(prop) -> tuple[int | None, int | None]:
    """``(n, m)``: the state and input sizes a propagator declares (``state_dim``/``input_dim`` or
    ``n``/``m``, integers only), ``None`` for a size it cannot tell."""
    return _dim(prop, "state_dim", "n"), _dim(prop, "input_dim", "m")


def check_sizes(prop, n: int, m: int, what: str = "propagator") -> None:
    """Raise ``ValueError`` when ``prop`` declares a state or input size other than ``n`` / ``m``.

    A propagator that cannot tell its sizes passes here; its trajectories
    are checked when they arrive (a wrongly shaped one is a failed rollout).
    """
    pn, pm = propagator_sizes(prop)
    name = type(prop).__name__
    if pn is not None and pn != int(n):
        raise ValueError(f"the {what} ({name}) has {pn} states but the system has {int(n)}: the sizes must match")
    if pm is not None and pm != int(m):
        raise ValueError(f"the {what} ({name}) has {pm} inputs but the system has {int(m)}: the sizes must match")


# ------------------------------------------------------ backup cache ---
# One cache of compiled backup code for every host-side propagator (ExternalPropagator and the
# FMU propagator's engines). It is keyed on the backup object itself, never on id(): weakly where
# the backup can be weakly referenced (the entry dies with the backup, and the compiled code
# holds the backup only weakly so that it can die), otherwise strongly in a small LRU with an
# identity check (a held object's id cannot be recycled; the LRU bounds what is held).
BACKUP_CACHE_STRONG_LIMIT = 32
_BACKUP_WEAK: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()
_BACKUP_STRONG: "OrderedDict[int, tuple[Any, dict]]" = OrderedDict()


def backup_cache(backup) -> dict:
    """The per-backup dict of compiled code (keys chosen by the caller)."""
    try:
        per = _BACKUP_WEAK.get(backup)
        if per is None:
            per = _BACKUP_WEAK[backup] = {}
        return per
    except TypeError:  # not weak-referenceable (or unhashable)
        pass
    hit = _BACKUP_STRONG.get(id(backup))
    if hit is None or hit[0] is not backup:
        hit = _BACKUP_STRONG[id(backup)] = (backup, {})
        while len(_BACKUP_STRONG) > BACKUP_CACHE_STRONG_LIMIT:
            _BACKUP_STRONG.popitem(last=False)
    else:
        _BACKUP_STRONG.move_to_end(id(backup))
    return hit[1]


def backup_cache_strong_size() -> int:
    """How many backups the strong (not weak-referenceable) part of the cache holds."""
    return len(_BACKUP_STRONG)


def weak_callable(backup) -> Callable:
    """``backup`` itself, or a weak proxy to it where it can be weakly referenced.

    Compiled code stored in :func:`backup_cache` must not hold its backup
    strongly: the cache entry would keep its own key alive.
    """
    try:
        return weakref.proxy(backup)
    except TypeError:
        return backup


def jitted_backup(backup) -> Callable:
    """``jax.jit`` of ``backup(x, c, p)``, compiled once per backup object (see :func:`backup_cache`)."""
    per = backup_cache(backup)
    fn = per.get("jit")
    if fn is None:
        call = weak_callable(backup)
        fn = per["jit"] = jax.jit(lambda x, c, p: call(x, c, p))
    return fn


class _SystemSizes:
    """A propagator of ``self.system``: its state and input sizes (checked against a filter's at build)."""

    @property
    def n(self) -> int:
        return self.system.n

    @property
    def m(self) -> int:
        return self.system.m


class RK4Propagator(_SystemSizes):
    """RK4 with ``substeps`` per step on a control-affine system (zero-order hold on u). Pure JAX."""

    is_jax = True

    def __init__(self, system, substeps: int = 4):
        if not isinstance(system, ControlAffineSystem):
            raise TypeError("RK4Propagator needs a ControlAffineSystem")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.system = system
        self.substeps = int(substeps)

    def step(self, x, u, dt, p=None):
        return rk4_step(self.system, x, u, dt, self.system.params if p is None else p, self.substeps)

    def rollout(self, x0, backup, c0, horizon_steps: int, dt, p=None) -> Trajectory:
        return rollout_with(self.step, self.system, x0, backup, c0, horizon_steps, dt, p)


class ExactLinearPropagator(_SystemSizes):
    """The exact zero-order-hold discretisation of a :class:`~rta_service.LinearSystem`. Pure JAX."""

    is_jax = True

    def __init__(self, system):
        if not isinstance(system, LinearSystem):
            raise TypeError("ExactLinearPropagator needs a LinearSystem")
        self.system = system

    def step(self, x, u, dt, p=None):
        return self.system.step(x, u, dt, p)

    def rollout(self, x0, backup, c0, horizon_steps: int, dt, p=None) -> Trajectory:
        return self.system.rollout(x0, backup, c0, horizon_steps, dt, p)


class ExternalPropagator:
    """Base for host-side simulators (not JAX): implement ``step`` on numpy arrays.

    ``rollout`` calls the (JAX) backup controller through one cached jitted
    function per controller (the shared :func:`jitted_backup` cache) and
    keeps everything else in numpy. Nothing the simulator returns is taken
    on its word: a simulator error, a state of the wrong shape or with
    NaN/inf, a non-finite start or a non-finite (or, with ``m`` given, wrongly
    sized) backup command gives ``Trajectory(ok=False)`` with NaN after the
    failure point rather than an exception, so a filter can fall back to its
    JAX model for that call.

    ``n`` / ``m``: the simulator's state and input sizes, where known; the
    implicit filters check them against their system at build, and
    ``rollout`` refuses an ``x0`` of another size. Without them the sizes
    are checked on the first rollout (a wrongly shaped result is a failed
    rollout).
    """

    is_jax = False

    def __init__(self, u_min=None, u_max=None, *, n: int | None = None, m: int | None = None):
        self._lo = None if u_min is None else np.asarray(u_min, dtype=np.float64)
        self._hi = None if u_max is None else np.asarray(u_max, dtype=np.float64)
        self.n = None if n is None else int(n)
        self.m = None if m is None else int(m)
        self.last_error: BaseException | None = None

    def step(self, x, u, dt, p):  # pragma: no cover - interface
        raise NotImplementedError

    def _backup_fn(self, backup):
        return jitted_backup(backup)

    def rollout(self, x0, backup, c0, horizon_steps: int, dt, p) -> Trajectory:
        fn = self._backup_fn(backup)
        x = np.asarray(x0, dtype=np.float64)
        n_known = getattr(self, "n", None)
        if x.ndim != 1 or (n_known is not None and x.shape != (n_known,)):
            raise ValueError(f"x0 must have shape ({n_known if n_known is not None else 'n'},), got {x.shape}")
        m_known = getattr(self, "m", None)
        n = x.shape[0]
        xs = np.full((horizon_steps + 1, n), np.nan)
        xs[0] = x
        us, cs = [], [c0]
        c = c0
        ok = True
        self.last_error = None
        if not np.all(np.isfinite(x)):
            self.last_error = FloatingPointError(f"rollout started from a non-finite state {x!r}")
            ok = False
            us = [np.full(m_known or 0, np.nan)] * horizon_steps
            cs = [c0] * (horizon_steps + 1)
            horizon_steps = 0
        for j in range(horizon_steps):
            u_j, c = fn(x, c, p)
            u = np.asarray(u_j, dtype=np.float64)
            if self._lo is not None:
                u = np.maximum(u, self._lo)
            if self._hi is not None:
                u = np.minimum(u, self._hi)
            try:
                if (m_known is not None and u.shape != (m_known,)) or not np.all(np.isfinite(u)):
                    raise FloatingPointError(f"the backup command {u!r} at step {j} is not a finite vector"
                                             + (f" of {m_known} inputs" if m_known is not None else ""))
                x = np.asarray(self.step(x, u, dt, p), dtype=np.float64)
                if x.shape != (n,) or not np.all(np.isfinite(x)):
                    raise FloatingPointError(f"simulator returned {x!r} at step {j}")
            except Exception as exc:  # noqa: BLE001 - reported, filter falls back
                self.last_error = exc
                ok = False
                us.extend([np.full_like(u, np.nan)] * (horizon_steps - j))
                cs.extend([c] * (horizon_steps - j))
                break
            xs[j + 1] = x
            us.append(u)
            cs.append(c)
        cs_stacked = jax.tree_util.tree_map(lambda *leaves: np.stack([np.asarray(v) for v in leaves]), *cs)
        return Trajectory(xs=xs, cs=cs_stacked, us=np.stack(us) if us else np.zeros((0, 0)), ok=np.bool_(ok))


class CallbackPropagator(ExternalPropagator):
    """An external propagator from a host function ``step_fn(x, u, dt) -> x_next`` (numpy)."""

    def __init__(self, step_fn, u_min=None, u_max=None, *, n: int | None = None, m: int | None = None):
        super().__init__(u_min, u_max, n=n, m=m)
        self._fn = step_fn

    def step(self, x, u, dt, p=None):
        return np.asarray(self._fn(np.asarray(x, np.float64), np.asarray(u, np.float64), float(dt)), np.float64)

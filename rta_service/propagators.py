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

from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

import rta_service._x64  # noqa: F401


class Trajectory(NamedTuple):
    """A backup trajectory.

    Attributes:
        xs: states, shape ``(horizon_steps + 1, n)``; ``xs[0] == x0``.
        cs: backup-controller states at each point (pytree, leading axis
            ``horizon_steps + 1``; ``cs[0] == c0``).
        us: backup controls applied, shape ``(horizon_steps, m)``.
        ok: scalar bool; ``False`` when an external simulator failed during
            the rollout (the filter then falls back to its JAX model).
    """

    xs: Any
    cs: Any
    us: Any
    ok: Any


@runtime_checkable
class Propagator(Protocol):
    """What a filter needs from a plant model. See the module docstring."""

    is_jax: bool

    def step(self, x, u, dt, p): ...

    def rollout(self, x0, backup, c0, horizon_steps: int, dt, p) -> Trajectory: ...


class RK4Propagator:
    """RK4 with ``substeps`` per step on a control-affine system (zero-order hold on u). Pure JAX."""

    is_jax = True

    def __init__(self, system, substeps: int = 4):
        from rta_service.system import ControlAffineSystem

        if not isinstance(system, ControlAffineSystem):
            raise TypeError("RK4Propagator needs a ControlAffineSystem")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.system = system
        self.substeps = int(substeps)

    def step(self, x, u, dt, p=None):
        from rta_service.system import rk4_step

        return rk4_step(self.system, x, u, dt, self.system.params if p is None else p, self.substeps)

    def rollout(self, x0, backup, c0, horizon_steps: int, dt, p=None) -> Trajectory:
        from rta_service.system import rollout_with

        return rollout_with(self.step, self.system, x0, backup, c0, horizon_steps, dt, p)


class ExactLinearPropagator:
    """The exact zero-order-hold discretisation of a :class:`~rta_service.LinearSystem`. Pure JAX."""

    is_jax = True

    def __init__(self, system):
        from rta_service.system import LinearSystem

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
    function per controller and keeps everything else in numpy. A simulator
    error during a rollout gives ``Trajectory(ok=False)`` with NaN after the
    failure point rather than an exception, so a filter can fall back to its
    JAX model for that call.
    """

    is_jax = False

    def __init__(self, u_min=None, u_max=None):
        self._lo = None if u_min is None else np.asarray(u_min, dtype=np.float64)
        self._hi = None if u_max is None else np.asarray(u_max, dtype=np.float64)
        self._jitted: dict[int, Any] = {}
        self.last_error: BaseException | None = None

    def step(self, x, u, dt, p):  # pragma: no cover - interface
        raise NotImplementedError

    def _backup_fn(self, backup):
        import jax

        fn = self._jitted.get(id(backup))
        if fn is None:
            fn = jax.jit(lambda x, c, p: backup(x, c, p))
            self._jitted[id(backup)] = fn
        return fn

    def rollout(self, x0, backup, c0, horizon_steps: int, dt, p) -> Trajectory:
        import jax

        fn = self._backup_fn(backup)
        x = np.asarray(x0, dtype=np.float64)
        n = x.shape[0]
        xs = np.full((horizon_steps + 1, n), np.nan)
        xs[0] = x
        us, cs = [], [c0]
        c = c0
        ok = True
        self.last_error = None
        for j in range(horizon_steps):
            u_j, c = fn(x, c, p)
            u = np.asarray(u_j, dtype=np.float64)
            if self._lo is not None:
                u = np.maximum(u, self._lo)
            if self._hi is not None:
                u = np.minimum(u, self._hi)
            try:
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

    def __init__(self, step_fn, u_min=None, u_max=None):
        super().__init__(u_min, u_max)
        self._fn = step_fn

    def step(self, x, u, dt, p=None):
        return np.asarray(self._fn(np.asarray(x, np.float64), np.asarray(u, np.float64), float(dt)), np.float64)

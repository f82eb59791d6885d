"""An FMI 2.0 or 3.0 co-simulation FMU as a propagator (``is_jax = False``) and as a plant.

Why one file over 500 lines: about 90 of them are this docstring, the user's reference for
the modes, engines and failures of the two classes it documents, which share their session logic.

``FMUPropagator`` wraps any FMI 2.0 or FMI 3.0 co-simulation FMU through
fmpy, configured by variable NAMES: which variables are the state, which are
the inputs, which parameters to set (state and inputs left out: what the
FMU's ``ModelStructure`` lists, :mod:`.discovery`; FMI 3 arrays flattened
row-major, :mod:`.layout`; ``doStep`` sizes checked, :mod:`.step_size`). It implements the
:class:`rta_service.propagators.Propagator` protocol on numpy arrays, and the
plant interface (``advance``, ``reset``, ``close``, context manager) for use
as the truth model of a simulation. It composes the pieces of the package:
the names resolved against ``modelDescription.xml`` (:mod:`.model`, which
also says how a state ``x0`` is placed through *state setters*), one FMU
instance with its buffers and its one stepping helper (:mod:`.instance`),
and the two rollout engines (:mod:`.engines`).

The FMI version is read from ``modelDescription.xml`` (``prop.fmi_version``);
what differs between 2.0 and 3.0 sits in :mod:`.bindings`. FMI 3 FMUs are
instantiated without event mode and without early return; a ``doStep`` that
asks to terminate the simulation counts as a failed step.

Modes (``prop.mode``)
---------------------
``"rewind"`` (needs ``canGetAndSetFMUstate``, FMI 3: ``canGetAndSetFMUState``):
    each rollout saves the live FMU state (``fmi2GetFMUstate`` /
    ``fmi3GetFMUState``), places ``x0`` (live setters: write them; init-only
    setters: reset + parameters + start values + initialisation), runs, and
    restores the saved state (``fmi2SetFMUstate`` / ``fmi3SetFMUState``) and
    frees it. The live state is left bit-exactly as it was.
``"reinit"`` (any FMU): each rollout resets the FMU, sets parameters and the
    start values and initialises it (start time ``start_time``). The live
    state is lost; when the instance is also used as a plant, the next
    ``advance`` re-initialises it at the last known live state (exact only
    for FMUs whose whole state is the named state variables).

``prop.state_setting`` says how ``x0`` is placed: ``"live"`` or ``"reinit"``.

Rollout engines (``prop.rollout_engine``)
-----------------------------------------
``"xla"`` (one XLA program per rollout: ``lax.scan`` + an FFI custom call per
step) or ``"python"`` (a Python loop); ``"auto"`` (default) picks ``"xla"``
when its handler can be compiled and loaded. Both run inside ``_session``
(placing ``x0`` and undoing the rollout, the modes above) and make the same
FMI calls with the same control values: bit-identical results
(:mod:`.engines`).

Failures
--------
Load problems raise :class:`~rta_service.fmu.errors.FMUError` subclasses. A
failing FMI call *during a rollout* (status Discard/Error/Fatal) does not
raise: the rollout returns ``Trajectory(ok=False, ...)`` with the states after
the failure point set to NaN (``prop.last_error`` says why), the FMU is
rewound (or re-instantiated if it cannot be), and the next call retries.
The plant methods (``advance``, ``reset``) raise :class:`FMUCallError`.

The FMU's word is not taken: a state with NaN/inf that an FMI call returned
with an OK status, or a state the FMU computed from a non-finite command, is a
failed call all the same (:class:`~rta_service.fmu.errors.FMUNonFiniteError`,
a :class:`FMUCallError`): the rollout is ``ok=False`` with NaN from that
point on (both engines alike), ``step`` returns NaN, and ``advance`` /
``reset`` raise and keep the last finite live state. A rollout from a
non-finite ``x0`` fails without calling the FMU.
"""

from __future__ import annotations

import math
import os
import pathlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

import rta_service._x64  # noqa: F401
from rta_service.propagators import Trajectory

from . import engines
from . import xla_rollout as _xla
from .errors import FMUCallError, FMUError, FMUKindError, FMUNonFiniteError, FMUPlacementError, FMUVariableError
from .bindings import FMULog
from .instance import FMUInstance, NonFiniteStep, finite
from .model import MODES, describe_variables, live_settable, open_model

__all__ = ["FMUPropagator", "FMUPlant", "FMUSnapshot"]


@dataclass(frozen=True)
class FMUSnapshot:
    """A serialised FMU state plus the master's view of time and state."""

    time: float
    x: np.ndarray
    data: bytes


class FMUPropagator:
    """An FMI 2.0 or 3.0 co-simulation FMU as a propagator and as a plant.

    Args:
        path: the ``.fmu`` file (or an extracted FMU folder), FMI 2.0 or 3.0.
        state: names of the variables that make up the state vector ``x``
            (FMI 3 arrays contribute their elements, row-major); ``None``
            (default): the continuous states the FMU's ``ModelStructure``
            lists (:mod:`rta_service.fmu.discovery`). ``prop.state_names``
            lists the components.
        inputs: names of the input variables that make up ``u``; ``None``:
            every real-valued input of the FMU (``prop.input_names``).
        parameters: ``{name: value}`` set before initialisation (and after
            every re-initialisation); an array parameter takes an array (or
            its row-major flattening); FMI 3 structural parameters (sizes)
            are written first, in Configuration Mode.
        outputs: extra variable names readable with :meth:`read_outputs`.
        step_size: largest internal ``doStep`` size; a ``dt`` larger than it
            is split into equal sub-steps. ``None``: one ``doStep`` per ``dt``.
        instance_name: the FMI instance name.
        mode: ``"auto"`` (rewind when the FMU can get/set its state, else
            reinit), ``"rewind"`` or ``"reinit"``.
        state_setters: names of the variables that set each state component
            (see :mod:`rta_service.fmu.model`); ``None`` finds them.
        param_map: ``{key: fmu_name}``: when a call's ``p`` is a mapping,
            ``p[key]`` is written to ``fmu_name`` for that call only.
        x0: the plant's initial state (default: the FMU's start values).
        start_time: the FMU's start time.
        u_min, u_max: bounds the backup's commands are clipped to during a
            rollout (as the JAX model and the sensitivities clip them;
            ``None``: the backup's output is used as is).
        internal_step: the FMU's fixed internal step, where it does not
            declare one itself (``"auto"``, default: FMI 3
            ``fixedInternalStepSize`` if declared); ``None``: the FMU has no
            fixed step (no check, no warning). See
            :mod:`rta_service.fmu.step_size`.
        step_check: ``"refuse"`` (default: a ``doStep`` size the FMU cannot
            take raises :class:`~rta_service.fmu.errors.FMUStepSizeError`
            at the first call with it), ``"warn"`` or ``"off"``.
        rollout_engine: how :meth:`rollout` steps the FMU. ``"xla"``: the
            whole rollout is one jitted ``lax.scan`` whose body evaluates the
            backup and calls the FMU through an XLA FFI custom call (C++,
            compiled on first use; raises :class:`FMUError` when that cannot
            be built or loaded); ``"python"``: a Python loop, one jitted
            backup call and the ctypes FMI calls per step; ``"auto"``
            (default): ``"xla"`` when available, else ``"python"``. Both give
            bit-identical trajectories. ``prop.rollout_engine`` says which
            is used, ``prop.rollout_engine_note`` why ``"auto"`` fell back.
    """

    is_jax = False

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        state: Sequence[str] | None = None,
        inputs: Sequence[str] | None = None,
        parameters: Mapping[str, float] | None = None,
        outputs: Sequence[str] | None = None,
        step_size: float | None = None,
        instance_name: str = "rta_service",
        mode: str = "auto",
        state_setters: Sequence[str] | None = None,
        param_map: Mapping[str, str] | None = None,
        x0: Sequence[float] | None = None,
        start_time: float = 0.0,
        u_min=None,
        u_max=None,
        rollout_engine: str = "auto",
        internal_step="auto",
        step_check: str = "refuse",
    ):
        if mode not in MODES:
            raise ValueError(f"mode must be 'auto', 'rewind' or 'reinit', not {mode!r}")
        if rollout_engine not in ("auto", "xla", "python"):
            raise ValueError(f"rollout_engine must be 'auto', 'xla' or 'python', not {rollout_engine!r}")
        if step_size is not None and not (step_size > 0):
            raise ValueError("step_size must be positive")
        self.path = pathlib.Path(path)
        self.output_names = list(outputs or [])
        self.parameters = dict(parameters or {})
        self.param_map = dict(param_map or {})
        self.step_size = step_size
        self.instance_name = instance_name
        self.start_time = float(start_time)
        self.u_min = None if u_min is None else np.asarray(u_min, dtype=np.float64)
        self.u_max = None if u_max is None else np.asarray(u_max, dtype=np.float64)
        self.last_error: str | None = None
        self.last_ok = True
        self._log = FMULog(maxlen=20)  # the FMU's log messages (status, text), newest last
        self._closed = False

        model = open_model(
            self.path, state=None if state is None else list(state), inputs=None if inputs is None else list(inputs),
            outputs=self.output_names, parameters=self.parameters, param_map=self.param_map,
            state_setters=state_setters, mode=mode, internal_step=internal_step, step_check=step_check,
        )
        self._model = model
        self.state_names = model.state_names  # one per component (array elements: "x[1]", ...)
        self.input_names = model.input_names
        self.discovered = model.discovered  # which of "state", "inputs" the model description gave
        self._param_values = model.parameter_values  # the non-structural parameters, flattened
        self._step_plans: dict[float, tuple[int, float]] = {}  # dt -> (substeps, doStep size), checked
        self.model_description = model.description
        self.fmi_version = model.fmi_version
        self.model_identifier = model.model_identifier
        self.mode = model.mode
        self.state_setting = model.state_setting
        self.setter_names = model.setter_names
        self.n = model.n
        self.m = model.m
        self._instance = FMUInstance(model, self._log, instance_name, self.path.name)

        self.rollout_engine_note: str | None = None
        if rollout_engine == "python":
            self.rollout_engine = "python"
        else:
            ok, why = _xla.availability()
            if ok:
                self.rollout_engine = "xla"
            elif rollout_engine == "xla":
                raise FMUError(f"rollout_engine='xla' is not available: {why}")
            else:
                self.rollout_engine = "python"
                self.rollout_engine_note = f"the XLA engine is not available: {why}"

        self._x_init = None if x0 is None else np.asarray(x0, dtype=np.float64).copy()
        if self._x_init is not None and self._x_init.shape != (self.n,):
            raise FMUVariableError(f"{self.path.name}: x0 has shape {self._x_init.shape}; the state "
                                   f"({', '.join(self.state_names)}) has {self.n} components")

        try:
            self._instance.open(self.path)
            self._live_dirty = False  # True: the FMU is not at the live state (re-seed it on the next advance)
            self._initialize(self._x_init, None)
            self._t = self.start_time
            self._x_live = self._instance.read_state()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------ internals
    def _p_overrides(self, p) -> dict[str, float]:
        if not self.param_map or not isinstance(p, Mapping):
            return {}
        return {fname: np.asarray(p[key], dtype=np.float64) for key, fname in self.param_map.items() if key in p}

    def _initialize(self, x0, overrides, start_time: float | None = None):
        """(Re-)initialise the current instance: parameters, overrides, start values at ``x0``."""
        t0 = self.start_time if start_time is None else start_time
        self._instance.initialize(x0, self._param_values, overrides, t0)

    def _reinit(self, x0, overrides, start_time: float | None = None):
        t0 = self.start_time if start_time is None else start_time
        self._instance.reinitialize(x0, self._param_values, overrides, t0)

    def _recover(self):
        """After a failure that rewinding could not undo: a fresh instance at the live state."""
        self._instance.reload()
        self._initialize(self._x_init, None)
        self._live_dirty = True  # the live state is re-seeded on the next advance()

    def _substeps(self, dt: float) -> tuple[int, float]:
        """``(substeps, doStep size)`` for a step of ``dt``, checked against the FMU's step rule once per ``dt``."""
        plan = self._step_plans.get(dt)
        if plan is None:
            if self.step_size is None or dt <= self.step_size:
                plan = 1, dt
            else:
                k = int(math.ceil(dt / self.step_size - 1e-12))
                plan = k, dt / k
            self._model.step_rule.check(plan[1])  # raises FMUStepSizeError for a step the FMU cannot take
            if len(self._step_plans) < 64:
                self._step_plans[dt] = plan
        return plan

    def _ensure_open(self):
        if self._closed or self._instance.fmu is None:
            raise FMUError("the FMU has been closed")

    # -------------------------------------------------------- the rollout
    def _session(self, x0: np.ndarray, dt: float, p, loop: Callable[[float, int, float], None]) -> bool:
        """Place the FMU at ``x0``, run ``loop(t, nsub, h)``, then undo it; returns ``ok``.

        Shared by both rollout engines and ``step``. Rewind mode saves the
        live FMU state first; ``x0`` is placed with the live setters (rewind
        mode, no init-only override in ``p``) or by re-initialisation at
        ``start_time``. ``loop`` steps the FMU from time ``t`` in ``nsub``
        substeps of ``h`` per step and raises :class:`FMUCallError` for a
        failing FMI call; that (or a failing placement) sets
        ``last_error`` and gives ``ok = False``. Afterwards the saved state
        is restored and freed (rewind), or after a failure in reinit mode
        the instance is re-created; a failing restore re-creates it too.
        """
        self._ensure_open()
        self._log.mark()  # this rollout's errors show this rollout's log lines only
        inst = self._instance
        nsub, h = self._substeps(float(dt))
        overrides = self._p_overrides(p)
        live_ok = all(live_settable(self._model.by_name[n]) for n in overrides)
        saved = None
        ok = True
        self.last_error = None
        try:
            if self.mode == "rewind":
                saved = inst.get_state()
            if self.mode == "rewind" and self.state_setting == "live" and live_ok:
                t = self._t
                if overrides:
                    inst.set_named(overrides)
                inst.place_live(x0)
            else:
                self._live_dirty = self.mode != "rewind"
                self._reinit(x0, overrides)
                t = self.start_time
            loop(t, nsub, h)
        except FMUCallError as exc:
            ok = False
            self.last_error = str(exc)
        finally:
            if saved is not None:
                try:
                    inst.set_state(saved)
                except FMUCallError as exc:
                    ok = False
                    self.last_error = (self.last_error or "") + f"; rewind failed: {exc}"
                    inst.free_state(saved)
                    saved = None
                    self._recover()
                finally:
                    if saved is not None:
                        inst.free_state(saved)
            elif not ok:
                try:
                    self._recover()
                except FMUError as exc:
                    self.last_error = (self.last_error or "") + f"; recovery failed: {exc}"
        self.last_ok = ok
        return ok

    def step(self, x, u, dt, p=None) -> np.ndarray:
        """The state after holding ``u`` for ``dt`` from ``x`` (numpy).

        Leaves the live FMU state untouched in rewind mode. On an FMU failure,
        a non-finite ``x``, or a non-finite result (or one after a non-finite
        ``u``) reported as OK, returns a NaN vector and sets
        ``last_ok = False`` / ``last_error``.
        """
        x = np.asarray(x, dtype=np.float64).reshape(self.n)
        if not finite(x):
            self.last_ok, self.last_error = False, f"step from a non-finite state {x.tolist()}"
            return np.full(self.n, np.nan)
        if self.mode == "rewind" and self.state_setting == "live" and not self._p_overrides(p) and not self._closed:
            return self._step_fast(x, u, float(dt))
        u = np.asarray(u, dtype=np.float64)
        xs, _, _, _ = engines.python_rollout(self._session, self._instance, x, 1, dt, p, lambda k, x_, c: (u, c), ())
        return xs[1]

    def _step_fast(self, x, u, dt: float) -> np.ndarray:
        """``step`` for rewind mode with live setters: save the FMU state, place, step, rewind."""
        inst = self._instance
        self._log.mark()
        inst.input_buf[:] = u
        nsub, h = self._substeps(dt)
        try:
            saved = inst.get_state()
        except FMUCallError as exc:
            self.last_ok, self.last_error = False, str(exc)
            return np.full(self.n, np.nan)
        failed: FMUCallError | None = None  # the first failing call; its message is built after the rewind
        try:
            inst.place_live(x)
            inst.step(self._t, nsub, h)
            out = inst.state_buf.copy()
        except FMUCallError as exc:  # NonFiniteStep included: every call said OK, the values are not finite
            failed = exc
        finally:
            try:
                inst.set_state(saved)
            except FMUCallError as exc:
                if failed is None or isinstance(failed, NonFiniteStep):
                    failed = exc
                inst.free_state(saved)
                self._recover()
            else:
                inst.free_state(saved)
        if isinstance(failed, (NonFiniteStep, FMUPlacementError)):  # every call said OK: its own message
            self.last_ok, self.last_error = False, str(failed)
            return np.full(self.n, np.nan)
        if failed is not None:
            self.last_ok, self.last_error = False, str(FMUCallError(failed.function, failed.status, inst.log_tail()))
            return np.full(self.n, np.nan)
        self.last_ok, self.last_error = True, None
        return out

    def rollout(self, x0, backup, c0, horizon_steps: int, dt, p=None) -> Trajectory:
        """Closed-loop rollout of the JAX ``backup`` on the FMU (see the module docstring).

        ``backup(x, c, p) -> (u, c')``, clipped to ``[u_min, u_max]``, drives
        the FMU for ``horizon_steps`` steps of ``dt``. With
        ``rollout_engine == "xla"`` the backup and the FMI calls run in one
        jitted ``lax.scan`` (one compilation per backup object,
        stateless/clipped variant, horizon and ``p`` structure); with
        ``"python"`` the backup is jitted once per backup object (and
        variant) and called per step on the host. Returns numpy
        ``xs (H+1, n)``, ``cs`` (stacked pytree; ``c0`` itself for a
        stateless backup), ``us (H, m)`` and ``ok`` (a Python bool). After a
        failing FMI call ``xs`` is NaN from the failed step on, ``us`` NaN
        after it and ``cs`` holds its last value.
        """
        H = int(horizon_steps)
        if c0 is None and hasattr(backup, "initial_state"):
            c0 = backup.initial_state()
        x0 = np.asarray(x0, dtype=np.float64).reshape(self.n)
        if not finite(x0):  # nothing to place: a failed rollout, without touching the FMU
            self.last_ok, self.last_error = False, f"rollout from a non-finite state {x0.tolist()}"
            xs = np.full((H + 1, self.n), np.nan)
            xs[0] = x0
            return Trajectory(xs=xs, cs=engines.stack_trees([c0] * (H + 1)), us=np.full((H, self.m), np.nan), ok=False)
        lo = hi = None
        if self.u_min is not None or self.u_max is not None:
            lo = np.broadcast_to(-np.inf if self.u_min is None else self.u_min, (self.m,)).astype(np.float64)
            hi = np.broadcast_to(np.inf if self.u_max is None else self.u_max, (self.m,)).astype(np.float64)
        return engines.rollout(self.rollout_engine, self._session, self._instance, x0, backup, c0, H, dt, p, lo, hi)

    # ---------------------------------------------------------- the plant
    @property
    def x(self) -> np.ndarray:
        """The live state (numpy copy)."""
        return self._x_live.copy()

    state = x

    @property
    def time(self) -> float:
        """The live simulation time."""
        return self._t

    def advance(self, u, dt) -> np.ndarray:
        """Hold ``u`` for ``dt`` on the live state; returns the new state. Raises FMUCallError.

        A step the FMU reports as OK but whose state is not finite (or that
        it took under a non-finite ``u``) raises :class:`FMUNonFiniteError`
        (an ``FMUCallError``): it is an error, not a state. The plant then
        keeps its last finite state and time (``x``, ``time``) and re-seeds
        the FMU there on the next ``advance``.
        """
        self._ensure_open()
        self._log.mark()
        if self._live_dirty:
            self._reseed_live()
        inst = self._instance
        inst.input_buf[:] = np.asarray(u, dtype=np.float64).reshape(self.m)
        nsub, h = self._substeps(float(dt))
        try:
            inst.step(self._t, nsub, h, no_set_prior=1)
        except NonFiniteStep as exc:
            what = f"a non-finite state {exc.x.tolist()}" if exc.bad_state else f"a non-finite command {exc.u.tolist()}"
            self._live_dirty = True  # the next advance re-seeds the FMU at the last finite state
            raise FMUNonFiniteError(f"plant step at t={self._t}: the FMU reported OK with {what}; "
                                    f"the plant stays at its last finite state", inst.api.GET) from None
        self._t = self._t + float(dt)
        self._x_live = inst.state_buf.copy()
        return self._x_live.copy()

    def _reseed_live(self):
        self._reinit(self._x_live, None, start_time=self._t)
        self._live_dirty = False

    def reset(self, x0=None) -> np.ndarray:
        """Re-initialise the live FMU (time ``start_time``) at ``x0`` (default: the initial ``x0``)."""
        self._ensure_open()
        self._log.mark()
        inst = self._instance
        x = self._x_init if x0 is None else np.asarray(x0, dtype=np.float64).reshape(self.n)
        if x is not None and not finite(x):
            raise FMUNonFiniteError(f"reset to a non-finite state {x.tolist()}", inst.api.SET)
        self._reinit(x, None)
        x_live = inst.read_state()
        if not finite(x_live):
            self._live_dirty = True  # the next advance re-seeds at the last finite state
            raise FMUNonFiniteError(f"{inst.api.GET} returned a non-finite state {x_live.tolist()} after reset "
                                    "with an OK status", inst.api.GET)
        self._t = self.start_time
        self._live_dirty = False
        self._x_live = x_live
        return self._x_live.copy()

    def read_outputs(self) -> dict[str, float]:
        """The current values of the ``outputs`` variables (an array's by element name: ``y[1]``, ...)."""
        self._ensure_open()
        if not self.output_names:
            return {}
        return dict(zip(self._model.element_names(self._model.outputs), self._instance.read_outputs()))

    def get(self, names: Sequence[str]) -> np.ndarray:
        """Read any Real (FMI 2) or Float64 (FMI 3) variables by name (arrays flattened row-major, concatenated)."""
        self._ensure_open()
        vs = []
        real = self._model.binding.real_type
        for nme in names:
            v = self._model.by_name.get(nme)
            if v is None:
                raise FMUVariableError(f"no variable named {nme!r}. Available: {describe_variables(self.model_description)}")
            if v.type != real:
                raise FMUVariableError(f"{self.path.name}: {nme!r} has type {v.type}; get() reads {real} variables")
            vs.append(v)
        return self._instance.get_values(vs)

    # ------------------------------------------------ FMU state snapshots
    def _ensure_serializable(self):
        self._ensure_open()
        if not (self._model.can_rewind and self._model.can_serialize):
            raise FMUKindError(f"{self.path.name}: the FMU cannot serialise its state")

    def snapshot(self) -> FMUSnapshot:
        """Serialise the live FMU state (needs canSerializeFMUstate)."""
        self._ensure_serializable()
        return FMUSnapshot(time=self._t, x=self._x_live.copy(), data=self._instance.serialize_state())

    def restore(self, snap: FMUSnapshot) -> np.ndarray:
        """Restore a :meth:`snapshot` (possibly taken from another instance of the same FMU)."""
        self._ensure_serializable()
        self._instance.deserialize_state(snap.data)
        self._t = snap.time
        self._live_dirty = False
        self._x_live = self._instance.read_state()
        return self._x_live.copy()

    # ------------------------------------------------------------ closing
    def close(self) -> None:
        """Terminate and free the FMU instance and remove its extracted files. Idempotent."""
        if self._closed:
            return
        self._closed = True
        inst = getattr(self, "_instance", None)
        if inst is not None:
            inst.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self) -> str:
        return (
            f"FMUPropagator({self.path.name!r}, mode={self.mode!r}, state_setting={self.state_setting!r}, "
            f"rollout_engine={self.rollout_engine!r}, state={self.state_names}, inputs={self.input_names})"
        )


class FMUPlant(FMUPropagator):
    """The same FMU wrapper, named for its use as the truth model of a simulation.

    Use ``advance(u, dt)``, ``reset(x0)``, ``x``/``time``, ``snapshot()``/
    ``restore()``, ``close()`` (or ``with FMUPlant(...) as plant:``). Keep the
    plant and a reinit-mode propagator in separate instances.
    """

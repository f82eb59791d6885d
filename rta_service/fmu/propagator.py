"""An FMI 2.0 or 3.0 co-simulation FMU as a propagator (``is_jax = False``) and as a plant.

``FMUPropagator`` wraps any FMI 2.0 or FMI 3.0 co-simulation FMU through
fmpy, configured by variable NAMES: which variables are the state, which are
the inputs, which parameters to set. It implements the
:class:`rta_service.propagators.Propagator` protocol on numpy arrays, and the
plant interface (``advance``, ``reset``, ``close``, context manager) for use
as the truth model of a simulation.

FMI versions
------------
The version is read from ``modelDescription.xml`` (``prop.fmi_version``).
Everything that differs between the versions sits in one small binding class
each (``_FMI2Binding``, ``_FMI3Binding``): loading (fmpy's ``FMU2Slave`` /
``FMU3Slave``), initialisation (``fmi2SetupExperiment`` +
``fmi2EnterInitializationMode`` / ``fmi3EnterInitializationMode`` with the
start time), the raw ctypes functions of the hot loops, given one signature
for both versions, and the function names used in error messages. State,
input and parameter variables must be scalar ``Real`` (FMI 2) or ``Float64``
(FMI 3) variables. FMI 3 FMUs are instantiated without event mode and
without early return; a ``doStep`` that asks to terminate the simulation
counts as a failed step.

Putting the FMU at an arbitrary state ``x0``
--------------------------------------------
A rollout from ``x0`` needs the FMU *at* ``x0``. For each state variable the
propagator needs a *setter*: a variable that, when written, sets that state
component. It is found as (first match wins):

1. ``state_setters=[...]`` given explicitly;
2. the state variable itself, if it can be written in Step Mode
   (``causality="input"``, or ``causality="parameter"`` with
   ``variability="tunable"``);
3. a variable named ``<state>0``, ``<state>_0`` or ``<state>_start`` (the usual
   naming of start-value parameters).

A setter is *live* when it can be written in Step Mode (input, or tunable
parameter; the FMU must then treat the write as a re-seed of the state, as the
bundled CWH FMU does for ``x0..vz0``), or *init-only* (a fixed parameter or a
variable with ``initial="exact"/"approx"``, used as a start value on
re-initialisation). Outputs of a generic FMU are never writable, so its state
is placed either through live setters or by re-initialisation.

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
``"xla"``: the per-step loop of a rollout is one XLA program, ``jax.jit`` of
    a ``lax.scan`` whose body evaluates the backup and calls the FMU through
    an XLA FFI custom call (C++, see :mod:`rta_service.fmu.xla_rollout`);
``"python"``: a Python loop, one jitted backup call and the ctypes FMI calls
    per step. ``rollout_engine="auto"`` (default) picks ``"xla"`` when its
    handler can be compiled and loaded. Placing ``x0`` and undoing the
    rollout (the modes above) are the same Python code for both
    (``_session``); the engines make the same FMI calls with the same
    control values, so their results are bit-identical.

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

import ctypes
import math
import os
import pathlib
import shutil
import tempfile
import zipfile
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

import rta_service._x64  # noqa: F401
from rta_service.propagators import Trajectory, backup_cache, jitted_backup, weak_callable

from . import xla_rollout as _xla
from .bindings import BINDINGS, OK_MAX, log_tail as _tail
from .errors import (
    FMUCallError,
    FMUError,
    FMUFormatError,
    FMUKindError,
    FMUNonFiniteError,
    FMUNotFoundError,
    FMUPlatformError,
    FMUVariableError,
)

__all__ = ["FMUPropagator", "FMUPlant", "FMUSnapshot", "jitted_backup"]

_OK_MAX = OK_MAX
_c_double_p = ctypes.POINTER(ctypes.c_double)
_c_uint_p = ctypes.POINTER(ctypes.c_uint)


# --------------------------------------------------------------- backups ---
# Compiled backup code lives in the one cache shared with every host-side propagator
# (rta_service.propagators.backup_cache / jitted_backup): keyed on the backup object, weakly
# where it can be, and the compiled code holds the backup through a weak proxy only.


def _finite(a: np.ndarray) -> bool:
    """Whether every entry is finite: a Python sum for short vectors (finite only if every entry
    is; exact test when it is not, so huge finite values that overflow it still pass)."""
    if a.size > 96:
        return bool(np.isfinite(a).all())
    return math.isfinite(sum(a.tolist())) or bool(np.isfinite(a).all())


def _first_nonfinite(xs: np.ndarray, us: np.ndarray, steps: int) -> int | None:
    """The first trajectory row not to be trusted among the first ``steps`` steps: a non-finite state
    ``xs[j]`` (j >= 1) or the state after a non-finite command ``us[j-1]``; ``None`` when all are finite."""
    if steps <= 0:
        return None
    bad_x = ~np.isfinite(xs[1 : steps + 1]).all(axis=1)
    bad_u = ~np.isfinite(us[:steps]).all(axis=1) if us.shape[1] else np.zeros(steps, bool)
    bad = np.flatnonzero(bad_x | bad_u)
    return None if bad.size == 0 else int(bad[0]) + 1


def _rollout_stepper(backup, stateless: bool, lo: np.ndarray | None, hi: np.ndarray | None) -> Callable:
    """The jitted per-step backup call of a rollout: ``(x, c, p) -> u`` (stateless) or ``(u, c')``.

    Clipping to ``[lo, hi]`` happens inside the jitted call, with the bounds
    compiled in as constants, and a stateless backup returns ``u`` alone:
    each saves host work or an argument transfer on every rollout step.
    """
    per = _stepper_cache(backup)
    clip = lo is not None
    key = (bool(stateless), None if not clip else (lo.tobytes(), hi.tobytes()))
    fn = per.get(key)
    if fn is None:
        import jax
        import jax.numpy as jnp

        call = weak_callable(backup)  # the cache entry must not keep its own key alive

        def core(x, c, p):
            u, c2 = call(x, c, p)
            if clip:
                u = jnp.minimum(jnp.maximum(u, lo), hi)
            return u if stateless else (u, c2)

        fn = per[key] = jax.jit(core)
    return fn


def _stepper_cache(backup) -> dict:
    """The per-backup cache of compiled rollout code (the shared backup cache)."""
    return backup_cache(backup)


def _xla_program(backup, stateless: bool, lo, hi, H: int, n: int, m: int) -> Callable:
    """The jitted XLA-engine rollout for one backup, bounds, horizon and shape (cached per backup)."""
    per = _stepper_cache(backup)
    key = ("xla", bool(stateless), None if lo is None else (lo.tobytes(), hi.tobytes()), int(H), int(n), int(m))
    fn = per.get(key)
    if fn is None:
        fn = per[key] = _xla.make_program(weak_callable(backup), stateless, lo, hi, H, n, m)
    return fn


def _to_device_tree(p):
    """Convert the leaves of ``p`` once per call (not once per step)."""
    if p is None:
        return None
    try:
        import jax
        import jax.numpy as jnp

        return jax.tree_util.tree_map(jnp.asarray, p)
    except Exception:
        return p


def _stack_trees(trees: list):
    import jax

    leaves0, treedef = jax.tree_util.tree_flatten(trees[0])
    if not leaves0:
        return trees[0]
    cols = [jax.tree_util.tree_leaves(t) for t in trees]
    stacked = [np.stack([np.asarray(c[i]) for c in cols]) for i in range(len(leaves0))]
    return jax.tree_util.tree_unflatten(treedef, stacked)


# ------------------------------------------------------------- snapshots ---
@dataclass(frozen=True)
class FMUSnapshot:
    """A serialised FMU state plus the master's view of time and state."""

    time: float
    x: np.ndarray
    data: bytes


# --------------------------------------------------------------- loading ---
def _platform_dirs() -> list[str]:
    import fmpy

    dirs = [f"binaries/{fmpy.platform}/"]
    return dirs


def _inspect_archive(path: pathlib.Path):
    """Checks that turn a bad file into a clear error, before fmpy sees it."""
    if not path.exists():
        raise FMUNotFoundError(f"FMU file not found: {path}")
    if path.is_dir():
        if not (path / "modelDescription.xml").is_file():
            raise FMUFormatError(f"{path} is a folder without modelDescription.xml (not an extracted FMU)")
        names = [str(p.relative_to(path)).replace(os.sep, "/") for p in path.rglob("*")]
        return names
    if not zipfile.is_zipfile(path):
        raise FMUFormatError(f"{path} is not an FMU (not a zip archive)")
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except zipfile.BadZipFile as exc:
        raise FMUFormatError(f"{path} is not a readable zip archive: {exc}") from exc
    if "modelDescription.xml" not in names:
        raise FMUFormatError(f"{path} is not an FMU: the archive has no modelDescription.xml")
    return names


def _describe_vars(md) -> str:
    groups: dict[str, list[str]] = {}
    for v in md.modelVariables:
        groups.setdefault(v.causality or "local", []).append(v.name)
    return "; ".join(f"{k}: {', '.join(vs)}" for k, vs in sorted(groups.items()))


def _live_settable(v) -> bool:
    return v.causality == "input" or (v.causality == "parameter" and v.variability == "tunable")


def _init_settable(v) -> bool:
    if v.variability == "constant":
        return False
    return _live_settable(v) or v.causality == "parameter" or v.initial in ("exact", "approx")


class FMUPropagator:
    """An FMI 2.0 or 3.0 co-simulation FMU as a propagator and as a plant.

    Args:
        path: the ``.fmu`` file (or an extracted FMU folder), FMI 2.0 or 3.0.
        state: names of the variables that make up the state vector ``x``.
        inputs: names of the input variables that make up ``u``.
        parameters: ``{name: value}`` set before initialisation (and after
            every re-initialisation).
        outputs: extra variable names readable with :meth:`read_outputs`.
        step_size: largest internal ``doStep`` size; a ``dt`` larger than it
            is split into equal sub-steps. ``None``: one ``doStep`` per ``dt``.
        instance_name: the FMI instance name.
        mode: ``"auto"`` (rewind when the FMU can get/set its state, else
            reinit), ``"rewind"`` or ``"reinit"``.
        state_setters: names of the variables that set each state component
            (see the module docstring); ``None`` finds them.
        param_map: ``{key: fmu_name}``: when a call's ``p`` is a mapping,
            ``p[key]`` is written to ``fmu_name`` for that call only.
        x0: the plant's initial state (default: the FMU's start values).
        start_time: the FMU's start time.
        u_min, u_max: bounds the backup's commands are clipped to during a
            rollout (as the JAX model and the sensitivities clip them;
            ``None``: the backup's output is used as is).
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
        state: Sequence[str],
        inputs: Sequence[str],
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
    ):
        if mode not in ("auto", "rewind", "reinit"):
            raise ValueError(f"mode must be 'auto', 'rewind' or 'reinit', not {mode!r}")
        if rollout_engine not in ("auto", "xla", "python"):
            raise ValueError(f"rollout_engine must be 'auto', 'xla' or 'python', not {rollout_engine!r}")
        if step_size is not None and not (step_size > 0):
            raise ValueError("step_size must be positive")
        self.path = pathlib.Path(path)
        self.state_names = list(state)
        self.input_names = list(inputs)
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
        self._log: deque = deque(maxlen=20)
        self._fmu = None
        self._unzipdir = None
        self._closed = False

        names = _inspect_archive(self.path)
        from fmpy import read_model_description

        try:
            md = read_model_description(str(self.path))
        except Exception as exc:
            raise FMUFormatError(f"{self.path}: invalid modelDescription.xml: {exc}") from exc
        self.model_description = md
        api_cls = BINDINGS.get(str(md.fmiVersion)[:1])
        if api_cls is None:
            raise FMUKindError(
                f"{self.path}: FMI {md.fmiVersion} is not supported (FMI 2.0 and 3.0 co-simulation FMUs only); "
                "export the model as an FMI 2.0 or 3.0 co-simulation FMU"
            )
        self._api_cls = api_cls
        self.fmi_version = api_cls.version
        if md.coSimulation is None:
            offers = [k for k, a in (("model exchange", "modelExchange"), ("scheduled execution", "scheduledExecution")) if getattr(md, a, None)]
            raise FMUKindError(
                f"{self.path}: not a co-simulation FMU ({' and '.join(offers) or 'no interface'} only); "
                "export it with the co-simulation interface"
            )
        cs = md.coSimulation
        self.model_identifier = cs.modelIdentifier
        import fmpy

        libname = f"{cs.modelIdentifier}{fmpy.sharedLibraryExtension}"
        want = f"binaries/{api_cls.platform()}/{libname}"
        if want not in names:
            plats = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2 and n.split("/")[1]})
            raise FMUPlatformError(
                f"{self.path}: no binary for this platform ({want} missing); "
                f"platforms in the FMU: {', '.join(plats) if plats else 'none'}"
            )

        # ---- variables by name
        self._vars = {v.name: v for v in md.modelVariables}
        real = api_cls.real_type  # "Real" (FMI 2) / "Float64" (FMI 3)

        def lookup(name: str, role: str):
            v = self._vars.get(name)
            if v is None:
                raise FMUVariableError(
                    f"{self.path.name}: no variable named {name!r} (wanted as {role}). Available: {_describe_vars(md)}"
                )
            if v.type != real:
                raise FMUVariableError(f"{self.path.name}: {role} variable {name!r} has type {v.type}, not {real}")
            if getattr(v, "dimensions", None):
                raise FMUVariableError(f"{self.path.name}: {role} variable {name!r} is an array; name scalar variables only")
            return v

        sv = [lookup(n, "state") for n in self.state_names]
        iv = [lookup(n, "input") for n in self.input_names]
        for v in iv:
            if not _live_settable(v):
                raise FMUVariableError(
                    f"{self.path.name}: input {v.name!r} has causality={v.causality}, variability={v.variability}; "
                    "inputs must be causality='input' (or tunable parameters)"
                )
        ov = [lookup(n, "output") for n in self.output_names]
        pv = {n: lookup(n, "parameter") for n in self.parameters}
        for n, v in pv.items():
            if not _init_settable(v):
                raise FMUVariableError(f"{self.path.name}: {n!r} (causality={v.causality}) cannot be set")
        for key, n in self.param_map.items():
            lookup(n, f"parameter for p[{key!r}]")

        # ---- state setters
        setters = []
        if state_setters is not None:
            if len(state_setters) != len(sv):
                raise ValueError("state_setters must name one variable per state component")
            setters = [lookup(n, "state setter") for n in state_setters]
        else:
            for v in sv:
                if _live_settable(v):
                    setters.append(v)
                    continue
                cand = None
                for alt in (f"{v.name}0", f"{v.name}_0", f"{v.name}_start"):
                    a = self._vars.get(alt)
                    if a is not None and a.type == real and not getattr(a, "dimensions", None) and _init_settable(a):
                        cand = a
                        break
                setters.append(cand)
        self._can_rewind = bool(cs.canGetAndSetFMUstate)
        self._can_serialize = bool(cs.canSerializeFMUstate)
        self.mode = ("rewind" if self._can_rewind else "reinit") if mode == "auto" else mode
        if self.mode == "rewind" and not self._can_rewind:
            flag = "canGetAndSetFMUState" if self.fmi_version.startswith("3") else "canGetAndSetFMUstate"
            raise FMUKindError(f"{self.path.name}: mode='rewind' needs {flag}, which this FMU lacks; use mode='reinit' or 'auto'")
        missing = [sv[i].name for i, s in enumerate(setters) if s is None or not _init_settable(s)]
        if missing:
            raise FMUVariableError(
                f"{self.path.name}: cannot place state component(s) {', '.join(missing)}: the state variable is not "
                "writable and no start-value parameter (<name>0, <name>_0, <name>_start) was found; pass "
                f"state_setters=[...]. Available: {_describe_vars(md)}"
            )
        self._setters = setters
        self._setters_live = all(_live_settable(s) for s in setters)
        self.state_setting = "live" if (self._setters_live and self.mode == "rewind") else "reinit"
        self.setter_names = [s.name for s in setters]

        # ---- buffers
        def vr_array(vs):
            return (ctypes.c_uint * max(1, len(vs)))(*[v.valueReference for v in vs])

        self.n = len(sv)
        self.m = len(iv)
        self._vr_x = vr_array(sv)
        self._vr_u = vr_array(iv)
        self._vr_set = vr_array(setters)
        self._vr_o = vr_array(ov)
        self._bx = np.zeros(self.n)
        self._bu = np.zeros(self.m)
        self._bs = np.zeros(self.n)
        self._bo = np.zeros(len(ov))
        self._px = self._bx.ctypes.data_as(_c_double_p)
        self._pu = self._bu.ctypes.data_as(_c_double_p)
        self._ps = self._bs.ctypes.data_as(_c_double_p)
        self._po = self._bo.ctypes.data_as(_c_double_p)

        self._vr_u_np = np.array(list(self._vr_u)[: self.m], dtype=np.uint32)
        self._vr_x_np = np.array(list(self._vr_x)[: self.n], dtype=np.uint32)

        # ---- rollout engine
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
            raise ValueError(f"x0 must have shape ({self.n},)")

        # ---- instantiate and initialise
        self._unzipdir = tempfile.mkdtemp(prefix="rta-fmu-")
        try:
            if self.path.is_dir():
                shutil.copytree(self.path, self._unzipdir, dirs_exist_ok=True)
            else:
                fmpy.extract(str(self.path), self._unzipdir)
            self._instantiate()
            self._live_dirty = False
            self._initialize(self._x_init, None)
            self._t = self.start_time
            self._x_live = self._read_state()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------ internals
    def _instantiate(self):
        api = self._api_cls(self._log)
        api.load(self.model_description, self._unzipdir, self.model_identifier, self.instance_name, self.path.name)
        self._api = api
        self._fmu = api.fmu
        self._comp = api.comp
        self._f_get = api.get
        self._f_set = api.set
        self._f_step = api.step
        self._f_getstate = api.get_state
        self._f_setstate = api.set_state
        self._f_freestate = api.free_state

    def _raw(self, name: str, *args) -> int:
        """Call an FMI function without fmpy's exception wrapper; returns the status."""
        return self._fmu._functions[name](*args)

    def _log_tail(self) -> str:
        return _tail(self._log)

    def _check(self, fn: str, status: int):
        if status > _OK_MAX:
            raise FMUCallError(fn, status, self._log_tail())

    def _set_named(self, values: Mapping[str, float]):
        if not values:
            return
        vs = [self._vars[n] for n in values]
        vr = (ctypes.c_uint * len(vs))(*[v.valueReference for v in vs])
        val = (ctypes.c_double * len(vs))(*[float(values[n]) for n in values])
        self._check(self._api.SET, self._f_set(self._comp, vr, len(vs), val))

    def _p_overrides(self, p) -> dict[str, float]:
        if not self.param_map or not isinstance(p, Mapping):
            return {}
        return {fname: float(np.asarray(p[key])) for key, fname in self.param_map.items() if key in p}

    def _initialize(self, x0, overrides):
        """(Re-)initialise: parameters, start values, initialisation mode."""
        md = self.model_description
        tol = md.defaultExperiment.tolerance if md.defaultExperiment is not None else None
        api = self._api
        api.setup(tol, self.start_time)
        self._set_named(self.parameters)
        if overrides:
            self._set_named(overrides)
        if x0 is not None:
            self._bs[:] = x0
            self._check(api.SET, self._f_set(self._comp, self._vr_set, self.n, self._ps))
        api.enter_init(tol, self.start_time)
        api.exit_init()

    def _reinit(self, x0, overrides):
        self._api.reset()
        self._initialize(x0, overrides)

    def _read_state(self) -> np.ndarray:
        self._check(self._api.GET, self._f_get(self._comp, self._vr_x, self.n, self._px))
        return self._bx.copy()

    def _get_state(self):
        st = ctypes.c_void_p()
        self._check(self._api.GET_STATE, self._f_getstate(self._comp, ctypes.byref(st)))
        return st

    def _free_state(self, st):
        if st is not None and st.value:
            self._f_freestate(self._comp, ctypes.byref(st))

    def _recover(self):
        """After a failure that rewinding could not undo: a fresh instance at the live state."""
        self._api.free()
        self._fmu = None
        self._instantiate()
        self._initialize(self._x_init, None)
        self._live_dirty = True  # the live state is re-seeded on the next advance()

    def _substeps(self, dt: float) -> tuple[int, float]:
        if self.step_size is None or dt <= self.step_size:
            return 1, dt
        k = int(math.ceil(dt / self.step_size - 1e-12))
        return k, dt / k

    def _ensure_open(self):
        if self._closed or self._fmu is None:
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
        nsub, h = self._substeps(float(dt))
        overrides = self._p_overrides(p)
        live_ok = all(_live_settable(self._vars[n]) for n in overrides)
        comp = self._comp
        saved = None
        ok = True
        self.last_error = None
        try:
            if self.mode == "rewind":
                saved = self._get_state()
            if self.mode == "rewind" and self.state_setting == "live" and live_ok:
                t = self._t
                if overrides:
                    self._set_named(overrides)
                self._bs[:] = x0
                self._check(self._api.SET, self._f_set(comp, self._vr_set, self.n, self._ps))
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
                    self._check(self._api.SET_STATE, self._f_setstate(comp, saved))
                except FMUCallError as exc:
                    ok = False
                    self.last_error = (self.last_error or "") + f"; rewind failed: {exc}"
                    self._free_state(saved)
                    saved = None
                    self._recover()
                finally:
                    if saved is not None:
                        self._free_state(saved)
            elif not ok:
                try:
                    self._recover()
                except FMUError as exc:
                    self.last_error = (self.last_error or "") + f"; recovery failed: {exc}"
        self.last_ok = ok
        return ok

    def _run(self, x0, H: int, dt: float, p, control: Callable[[int, np.ndarray, Any], tuple[np.ndarray, Any]], c0):
        """The Python rollout loop (``step`` and ``rollout_engine="python"``); returns (xs, cs_list, us, ok)."""
        x0 = np.asarray(x0, dtype=np.float64).reshape(self.n)
        xs = np.full((H + 1, self.n), np.nan)
        us = np.full((H, self.m), np.nan)
        xs[0] = x0
        cs = [c0]

        bad: dict[str, int] = {}

        def loop(t, nsub, h):
            comp, f_set, f_get, f_step = self._comp, self._f_set, self._f_get, self._f_step
            vr_u, vr_x, pu, px, bu, bx = self._vr_u, self._vr_x, self._pu, self._px, self._bu, self._bx
            m, n = self.m, self.n
            c = c0
            x = x0
            k = 0
            try:
                for k in range(H):
                    u, c = control(k, x, c)
                    bu[:] = u
                    us[k] = bu
                    cs.append(c)
                    st = f_set(comp, vr_u, m, pu)
                    if st > _OK_MAX:
                        raise FMUCallError(self._api.SET, st, self._log_tail())
                    for _ in range(nsub):
                        st = f_step(comp, t, h, 0)
                        if st > _OK_MAX:
                            raise FMUCallError(self._api.STEP, st, self._log_tail())
                        t += h
                    st = f_get(comp, vr_x, n, px)
                    if st > _OK_MAX:
                        raise FMUCallError(self._api.GET, st, self._log_tail())
                    xs[k + 1] = bx
                    x = xs[k + 1]
            except FMUCallError:  # a non-finite state or command before the failing call is the first failure
                self._raise_nonfinite(xs, us, k, bad)
                raise
            self._raise_nonfinite(xs, us, H, bad)

        ok = self._session(x0, dt, p, loop)
        if "row" in bad:
            j = bad["row"]
            xs[j:] = np.nan
            us[j:] = np.nan
            del cs[j + 1 :]
        while len(cs) < H + 1:
            cs.append(cs[-1])
        return xs, cs, us, ok

    def _raise_nonfinite(self, xs, us, steps: int, bad: dict) -> None:
        """Raise :class:`FMUNonFiniteError` when a state (or a command) of the first ``steps`` steps of a
        rollout is not finite: the FMU said OK, but what it returned is not a trajectory. Records the
        first untrusted row in ``bad["row"]``."""
        j = _first_nonfinite(xs, us, steps)
        if j is None:
            return
        bad["row"] = j
        if us.shape[1] and not np.isfinite(us[j - 1]).all():
            raise FMUNonFiniteError(
                f"non-finite backup command {us[j - 1].tolist()} at step {j - 1} accepted with an OK status; "
                "the state after it is not trusted", self._api.SET)
        vals = ", ".join(f"{nm}={v!r}" for nm, v in zip(self.state_names, xs[j].tolist()))
        raise FMUNonFiniteError(f"{self._api.GET} returned a non-finite state with an OK status at step {j - 1} "
                                f"({vals})", self._api.GET)

    def _rollout_xla(self, x0, backup, c0, H: int, dt, p, pd, stateless: bool, lo, hi) -> Trajectory:
        """The XLA engine: the whole per-step loop as one jitted ``lax.scan`` (see :mod:`.xla_rollout`)."""
        import jax

        if not jax.config.read("jax_enable_x64"):  # the pointers are 64-bit operands
            raise FMUError("the XLA rollout engine needs jax_enable_x64 (rta_service enables it on import)")
        x0 = np.asarray(x0, dtype=np.float64).reshape(self.n)
        prog = _xla_program(backup, stateless, lo, hi, H, self.n, self.m)
        out = {}
        api = self._api

        def loop(t, nsub, h):
            ptrs = np.array(
                [self._comp or 0, _xla.fn_address(api.raw_set), _xla.fn_address(api.raw_step), _xla.fn_address(api.raw_get)],
                dtype=np.uint64,
            )
            cfg = np.array([api.major, nsub], dtype=np.int64)
            res = prog(x0, c0, pd, np.array([t, t]), np.float64(h), ptrs, cfg, self._vr_u_np, self._vr_x_np)
            st = _xla.status_vector(res[4])
            out["res"] = res
            steps = H
            if st[0]:
                if st[3]:  # FMI 3: terminateSimulation / early return, logged as the Python adapter does
                    self._log.append((2, api.stop_message(st[3] == 1, float(np.asarray(res[3])[1]))))
                # The handler's clock stopped at the failing call: steps before it completed.
                done = int(round((float(np.asarray(res[3])[0]) - t) / h)) if h > 0 else 0
                steps = max(0, min(H, done // max(1, nsub) - (1 if int(st[1]) == 3 else 0)))
            self._raise_nonfinite(np.asarray(res[0]), np.asarray(res[1]), steps, bad)
            if st[0]:
                fn = {1: api.SET, 2: api.STEP, 3: api.GET}[int(st[1])]
                raise FMUCallError(fn, int(st[2]), self._log_tail())

        bad: dict[str, int] = {}
        ok = self._session(x0, dt, p, loop)
        res = out.get("res")
        if res is None:  # placing x0 failed: nothing was stepped
            xs = np.full((H + 1, self.n), np.nan)
            xs[0] = x0
            us = np.full((H, self.m), np.nan)
            cs = _stack_trees([c0] * (H + 1))
        else:
            xs, us = np.array(res[0]), np.array(res[1])
            cs = c0 if stateless else res[2]
            if not stateless:
                import jax

                cs = jax.tree_util.tree_map(np.array, cs)
            if "row" in bad:  # as the Python loop leaves it: nothing trusted from the first bad row on
                j = bad["row"]
                xs[j:] = np.nan
                us[j:] = np.nan
                if not stateless:
                    def hold(a, j=j):
                        a[j + 1 :] = a[j]
                        return a

                    cs = jax.tree_util.tree_map(hold, cs)
        return Trajectory(xs=xs, cs=cs, us=us, ok=bool(ok))

    def step(self, x, u, dt, p=None) -> np.ndarray:
        """The state after holding ``u`` for ``dt`` from ``x`` (numpy).

        Leaves the live FMU state untouched in rewind mode. On an FMU failure,
        a non-finite ``x``, or a non-finite result (or one after a non-finite
        ``u``) reported as OK, returns a NaN vector and sets
        ``last_ok = False`` / ``last_error``.
        """
        x = np.asarray(x, dtype=np.float64).reshape(self.n)
        if not _finite(x):
            self.last_ok, self.last_error = False, f"step from a non-finite state {x.tolist()}"
            return np.full(self.n, np.nan)
        if self.mode == "rewind" and self.state_setting == "live" and not self._p_overrides(p) and not self._closed:
            return self._step_fast(x, u, float(dt))
        u = np.asarray(u, dtype=np.float64)
        xs, _, _, _ = self._run(x, 1, dt, p, lambda k, x_, c: (u, c), ())
        return xs[1]

    def _step_fast(self, x, u, dt: float) -> np.ndarray:
        """``step`` for rewind mode with live setters: a handful of raw FMI calls."""
        comp = self._comp
        self._bs[:] = x
        self._bu[:] = u
        nsub, h = self._substeps(dt)
        st = ctypes.c_void_p()
        status = self._f_getstate(comp, ctypes.byref(st))
        if status > _OK_MAX:
            self.last_ok, self.last_error = False, str(FMUCallError(self._api.GET_STATE, status, self._log_tail()))
            return np.full(self.n, np.nan)
        out = None
        err = None
        try:
            status = self._f_set(comp, self._vr_set, self.n, self._ps)
            if status > _OK_MAX:
                err = (self._api.SET, status)
            else:
                status = self._f_set(comp, self._vr_u, self.m, self._pu)
                if status > _OK_MAX:
                    err = (self._api.SET, status)
            t = self._t
            for _ in range(nsub if err is None else 0):
                status = self._f_step(comp, t, h, 0)
                if status > _OK_MAX:
                    err = (self._api.STEP, status)
                    break
                t += h
            if err is None:
                status = self._f_get(comp, self._vr_x, self.n, self._px)
                if status > _OK_MAX:
                    err = (self._api.GET, status)
                else:
                    out = self._bx.copy()
        finally:
            rs = self._f_setstate(comp, st)
            self._f_freestate(comp, ctypes.byref(st))
        if rs > _OK_MAX:
            err = err or (self._api.SET_STATE, rs)
            self._recover()
        if err is not None:
            self.last_ok, self.last_error = False, str(FMUCallError(err[0], err[1], self._log_tail()))
            return np.full(self.n, np.nan)
        if not (_finite(out) and _finite(self._bu)):  # the FMU said OK: check what it said
            self.last_ok = False
            self.last_error = (f"{self._api.GET} returned a non-finite state with an OK status ({out.tolist()})"
                               if not _finite(out) else
                               f"non-finite command {self._bu.tolist()} accepted with an OK status; the state after it is not trusted")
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
        import jax

        x0 = np.asarray(x0, dtype=np.float64).reshape(self.n)
        if not _finite(x0):  # nothing to place: a failed rollout, without touching the FMU
            self.last_ok, self.last_error = False, f"rollout from a non-finite state {x0.tolist()}"
            xs = np.full((H + 1, self.n), np.nan)
            xs[0] = x0
            return Trajectory(xs=xs, cs=_stack_trees([c0] * (H + 1)), us=np.full((H, self.m), np.nan), ok=False)
        pd = _to_device_tree(p)
        stateless = not jax.tree_util.tree_leaves(c0)
        lo = hi = None
        if self.u_min is not None or self.u_max is not None:
            lo = np.broadcast_to(-np.inf if self.u_min is None else self.u_min, (self.m,)).astype(np.float64)
            hi = np.broadcast_to(np.inf if self.u_max is None else self.u_max, (self.m,)).astype(np.float64)
        if self.rollout_engine == "xla":
            return self._rollout_xla(x0, backup, c0, H, dt, p, pd, stateless, lo, hi)
        bk = _rollout_stepper(backup, stateless, lo, hi)

        if stateless:

            def control(k, x, c):
                return np.asarray(bk(x, c, pd)), c

        else:

            def control(k, x, c):
                u, c2 = bk(x, c, pd)
                return np.asarray(u), c2

        xs, cs, us, ok = self._run(x0, H, dt, p, control, c0)
        return Trajectory(xs=xs, cs=_stack_trees(cs), us=us, ok=bool(ok))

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
        if self._live_dirty:
            self._reseed_live()
        self._bu[:] = np.asarray(u, dtype=np.float64).reshape(self.m)
        self._check(self._api.SET, self._f_set(self._comp, self._vr_u, self.m, self._pu))
        nsub, h = self._substeps(float(dt))
        t = self._t
        for _ in range(nsub):
            st = self._f_step(self._comp, t, h, 1)
            if st > _OK_MAX:
                raise FMUCallError(self._api.STEP, st, self._log_tail())
            t += h
        x = self._read_state()
        if not (_finite(x) and _finite(self._bu)):
            what = f"a non-finite state {x.tolist()}" if not _finite(x) else f"a non-finite command {self._bu.tolist()}"
            self._live_dirty = True  # the next advance re-seeds the FMU at the last finite state
            raise FMUNonFiniteError(f"plant step at t={self._t}: the FMU reported OK with {what}; "
                                    f"the plant stays at its last finite state", self._api.GET)
        self._t = self._t + float(dt)
        self._x_live = x
        return self._x_live.copy()

    def _reseed_live(self):
        x_live, t_live = self._x_live, self._t
        saved_start = self.start_time
        self.start_time = t_live
        try:
            self._reinit(x_live, None)
        finally:
            self.start_time = saved_start
        self._live_dirty = False

    def reset(self, x0=None) -> np.ndarray:
        """Re-initialise the live FMU (time ``start_time``) at ``x0`` (default: the initial ``x0``)."""
        self._ensure_open()
        x = self._x_init if x0 is None else np.asarray(x0, dtype=np.float64).reshape(self.n)
        if x is not None and not _finite(x):
            raise FMUNonFiniteError(f"reset to a non-finite state {x.tolist()}", self._api.SET)
        self._reinit(x, None)
        x_live = self._read_state()
        if not _finite(x_live):
            self._live_dirty = True  # the next advance re-seeds at the last finite state
            raise FMUNonFiniteError(f"{self._api.GET} returned a non-finite state {x_live.tolist()} after reset "
                                    "with an OK status", self._api.GET)
        self._t = self.start_time
        self._live_dirty = False
        self._x_live = x_live
        return self._x_live.copy()

    def read_outputs(self) -> dict[str, float]:
        """The current values of the ``outputs`` variables."""
        self._ensure_open()
        if not self.output_names:
            return {}
        self._check(self._api.GET, self._f_get(self._comp, self._vr_o, len(self.output_names), self._po))
        return dict(zip(self.output_names, self._bo.tolist()))

    def get(self, names: Sequence[str]) -> np.ndarray:
        """Read any Real (FMI 2) or Float64 (FMI 3) scalar variables by name."""
        self._ensure_open()
        vs = []
        for nme in names:
            v = self._vars.get(nme)
            if v is None:
                raise FMUVariableError(f"no variable named {nme!r}. Available: {_describe_vars(self.model_description)}")
            vs.append(v)
        vr = (ctypes.c_uint * len(vs))(*[v.valueReference for v in vs])
        out = np.zeros(len(vs))
        self._check(self._api.GET, self._f_get(self._comp, vr, len(vs), out.ctypes.data_as(_c_double_p)))
        return out

    # ------------------------------------------------ FMU state snapshots
    def snapshot(self) -> FMUSnapshot:
        """Serialise the live FMU state (needs canSerializeFMUstate)."""
        self._ensure_open()
        if not (self._can_rewind and self._can_serialize):
            raise FMUKindError(f"{self.path.name}: the FMU cannot serialise its state")
        st = self._get_state()
        try:
            data = self._api.serialize(st)
        except Exception as exc:
            raise FMUCallError(self._api.SERIALIZE, 3, self._log_tail() or str(exc)) from exc
        finally:
            self._free_state(st)
        return FMUSnapshot(time=self._t, x=self._x_live.copy(), data=bytes(data))

    def restore(self, snap: FMUSnapshot) -> np.ndarray:
        """Restore a :meth:`snapshot` (possibly taken from another instance of the same FMU)."""
        self._ensure_open()
        if not (self._can_rewind and self._can_serialize):
            raise FMUKindError(f"{self.path.name}: the FMU cannot serialise its state")
        try:
            st = self._api.deserialize(snap.data)
        except Exception as exc:
            raise FMUCallError(self._api.DESERIALIZE, 3, self._log_tail() or str(exc)) from exc
        try:
            self._check(self._api.SET_STATE, self._f_setstate(self._comp, st))
        finally:
            self._free_state(st)
        self._t = snap.time
        self._live_dirty = False
        self._x_live = self._read_state()
        return self._x_live.copy()

    # ------------------------------------------------------------ closing
    def close(self) -> None:
        """Terminate and free the FMU instance and remove its extracted files. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._fmu = None
        api = getattr(self, "_api", None)
        if api is not None:
            api.free(terminate=True)
        if self._unzipdir:
            shutil.rmtree(self._unzipdir, ignore_errors=True)
            self._unzipdir = None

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

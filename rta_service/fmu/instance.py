"""One instantiated FMU: its extracted files, its FMI binding, the buffers of the hot loops, ONE stepping helper.

:class:`FMUInstance` owns what the propagator drives: the temporary folder the
FMU is extracted to, the binding (:mod:`.bindings`: the raw ctypes calls of
one FMI version), the value-reference arrays of the state, inputs, state
setters and outputs, and numpy buffers the raw calls read and write in place
(no allocation per call). Every FMI status is checked here, in one place:
a status above Warning raises :class:`~rta_service.fmu.errors.FMUCallError`
naming the function and ending with the FMU's last log messages.

:meth:`FMUInstance.step` is the one stepping helper, shared by the Python
rollout loop, ``FMUPropagator.step`` and the plant's ``advance``: write the
input buffer, ``doStep`` in substeps, read the state buffer, check every
status and (unless the caller checks a whole trajectory itself) that the
state and the command held are finite (:class:`NonFiniteStep`, an
:class:`~rta_service.fmu.errors.FMUNonFiniteError`).

The raw functions (``f_get``, ``f_set``, ``f_step``, ``f_getstate``,
``f_setstate``, ``f_freestate``) are looked up on the instance at every call,
so a test can replace one (fault injection); re-instantiating
(:meth:`FMUInstance.reload`) puts the FMU's own back.
"""

from __future__ import annotations

import ctypes
import math
import shutil
import tempfile
from collections import deque
from collections.abc import Mapping

import numpy as np

from .bindings import OK_MAX, log_tail
from .errors import FMUCallError, FMUNonFiniteError, FMUPlacementError
from .layout import flat_value, vr_array
from .model import ResolvedModel

_c_double_p = ctypes.POINTER(ctypes.c_double)
# the state read back after initialising from x0 must equal x0 up to rounding (a start value passed through)
PLACE_RTOL, PLACE_ATOL = 1e-9, 1e-12


def finite(a: np.ndarray) -> bool:
    """Whether every entry is finite: a Python sum for short vectors (finite only if every entry
    is; exact test when it is not, so huge finite values that overflow it still pass)."""
    if a.size > 96:
        return bool(np.isfinite(a).all())
    return math.isfinite(sum(a.tolist())) or bool(np.isfinite(a).all())


class NonFiniteStep(FMUNonFiniteError):
    """A step every FMI call of which said OK, whose state (or the command it was given) is not finite.

    ``x`` and ``u`` are copies of the state read and the command held. The
    message names the state first; callers with their own wording (the
    rollout, the plant) build it from ``bad_state`` / ``x`` / ``u``.
    """

    def __init__(self, get_name: str, x: np.ndarray, u: np.ndarray):
        self.x, self.u = x, u
        self.bad_state = not finite(x)
        if self.bad_state:
            msg = f"{get_name} returned a non-finite state with an OK status ({x.tolist()})"
        else:
            msg = f"non-finite command {u.tolist()} accepted with an OK status; the state after it is not trusted"
        super().__init__(msg, get_name)


class FMUInstance:
    """An FMU instance (extracted, loaded, instantiated) with its value references and buffers.

    ``state_buf`` / ``input_buf`` / ``setter_buf`` / ``output_buf`` are the
    numpy arrays behind the raw calls' value pointers: write the input (or
    setter) buffer, then call; read the state (or output) buffer after.
    ``n`` / ``m`` count values (FMI 3 array elements included), ``nvr_x`` /
    ``nvr_u`` the variables (value references) behind them.
    """

    def __init__(self, model: ResolvedModel, log: deque, instance_name: str, label: str):
        self.model = model
        self.log = log
        self.instance_name = instance_name
        self.label = label  # the FMU's file name, for load errors
        self.state_names = model.state_names
        self.n, self.m = model.n, model.m
        self.nvr_x, self.nvr_u, self.nvr_o = len(model.state), len(model.inputs), len(model.outputs)
        n_o = model.count(model.outputs)
        self.vr_x, self.vr_u = vr_array(model.state, self.n), vr_array(model.inputs, self.m)
        self.vr_set, self.vr_o = vr_array(model.setters, self.n), vr_array(model.outputs, n_o)
        self.vr_x_np = np.array(list(self.vr_x)[: self.nvr_x], dtype=np.uint32)  # operands of the XLA engine
        self.vr_u_np = np.array(list(self.vr_u)[: self.nvr_u], dtype=np.uint32)
        self.state_buf, self.input_buf = np.zeros(self.n), np.zeros(self.m)
        self.setter_buf, self.output_buf = np.zeros(self.n), np.zeros(n_o)
        self.px, self.pu = self.state_buf.ctypes.data_as(_c_double_p), self.input_buf.ctypes.data_as(_c_double_p)
        self.ps, self.po = self.setter_buf.ctypes.data_as(_c_double_p), self.output_buf.ctypes.data_as(_c_double_p)
        self.unzipdir: str | None = None
        self.api = None  # the binding of the current instantiation
        self.fmu = None  # fmpy's FMU object while instantiated (None: freed)

    # ------------------------------------------------------ lifecycle
    def open(self, path) -> None:
        """Extract ``path`` (an ``.fmu`` or an extracted folder) to a temporary folder and instantiate it."""
        import fmpy

        self.unzipdir = tempfile.mkdtemp(prefix="rta-fmu-")
        if path.is_dir():
            shutil.copytree(path, self.unzipdir, dirs_exist_ok=True)
        else:
            fmpy.extract(str(path), self.unzipdir)
        self.instantiate()

    def instantiate(self) -> None:
        """A new binding and FMI instance (the raw functions are the FMU's own again)."""
        api = self.model.binding(self.log)
        api.load(self.model.description, self.unzipdir, self.model.model_identifier, self.instance_name, self.label)
        self.api, self.fmu, self.comp = api, api.fmu, api.comp
        self.f_get, self.f_set, self.f_step = api.get, api.set, api.step
        self.f_getstate, self.f_setstate, self.f_freestate = api.get_state, api.set_state, api.free_state

    def reload(self) -> None:
        """Free the instance and instantiate the FMU again (not initialised)."""
        self.api.free()
        self.fmu = None
        self.instantiate()

    def close(self) -> None:
        """Terminate and free the instance and remove the extracted files. Idempotent, never raises."""
        self.fmu = None
        if self.api is not None:
            self.api.free(terminate=True)
        if self.unzipdir:
            shutil.rmtree(self.unzipdir, ignore_errors=True)
            self.unzipdir = None

    def initialize(self, x0, parameters: Mapping[str, float], overrides, start_time: float) -> None:
        """Set up the experiment at ``start_time``, write the structural parameters (FMI 3 Configuration
        Mode), parameters, overrides and (given ``x0``) the state setters as start values, and run the
        initialisation mode: the FMU is then in Step Mode."""
        tol, api = self.model.tolerance, self.api
        api.configure(list(self.model.structural.values()))
        api.setup(tol, start_time)
        self.set_named(parameters)
        if overrides:
            self.set_named(overrides)
        if x0 is not None:
            self.write_setters(x0)
        api.enter_init(tol, start_time)
        api.exit_init()
        if x0 is not None:
            self._check_placed(np.asarray(x0, np.float64).reshape(-1))

    def _check_placed(self, x0: np.ndarray) -> None:
        """The FMU's word that it starts at ``x0`` is not taken: its state is read back and compared."""
        x = self.read_state()
        if x.shape != x0.shape or not np.allclose(x, x0, rtol=PLACE_RTOL, atol=PLACE_ATOL, equal_nan=False):
            raise FMUPlacementError(
                f"{self.label}: after placing x0 = {x0.tolist()} the FMU's state is {x.tolist()} "
                "(every call said OK): its state setters "
                f"({', '.join(v.name for v in self.model.setters)}) do not place the state; name setters "
                "that do: state_setters=[...]", self.api.GET)

    def reinitialize(self, x0, parameters: Mapping[str, float], overrides, start_time: float) -> None:
        """Reset the instance, then :meth:`initialize`."""
        self.api.reset()
        self.initialize(x0, parameters, overrides, start_time)

    # ------------------------------------------------------ checked calls
    def log_tail(self) -> str:
        return log_tail(self.log)

    def check(self, function: str, status: int) -> None:
        """Raise :class:`FMUCallError` when ``status`` is worse than Warning."""
        if status > OK_MAX:
            raise FMUCallError(function, status, log_tail(self.log))

    def write_setters(self, x) -> None:
        """Write ``x`` to the state setters."""
        self.setter_buf[:] = x
        self.check(self.api.SET, self.f_set(self.comp, self.vr_set, self.nvr_x, self.ps))

    def place_live(self, x) -> None:
        """Write ``x`` through the live setters (Step Mode) and check that the FMU is there: a setter the
        FMU takes without re-seeding its state (a tunable start parameter) is a failure, not a placement."""
        self.write_setters(x)
        self._check_placed(np.asarray(x, np.float64).reshape(-1))

    def set_named(self, values: Mapping[str, float]) -> None:
        """Write ``{name: value}`` (variables of the model description; an array's value flattened row-major)."""
        if not values:
            return
        model = self.model
        vs = [model.by_name[n] for n in values]
        flat = [flat_value(n, values[n], model.shape(v), self.label) for n, v in zip(values, vs)]
        val = np.concatenate(flat) if len(flat) > 1 else flat[0]
        vr = vr_array(vs, val.size)
        self.check(self.api.SET, self.f_set(self.comp, vr, len(vs), val.ctypes.data_as(_c_double_p)))

    def get_values(self, variables) -> np.ndarray:
        """Read the given variables (fmpy ``ModelVariable`` objects; arrays flattened row-major)."""
        out = np.zeros(self.model.count(variables))
        vr = vr_array(variables, out.size)
        self.check(self.api.GET, self.f_get(self.comp, vr, len(variables), out.ctypes.data_as(_c_double_p)))
        return out

    def read_state(self) -> np.ndarray:
        """The state variables (a copy)."""
        self.check(self.api.GET, self.f_get(self.comp, self.vr_x, self.nvr_x, self.px))
        return self.state_buf.copy()

    def read_outputs(self) -> list[float]:
        """The output variables (array elements flattened)."""
        self.check(self.api.GET, self.f_get(self.comp, self.vr_o, self.nvr_o, self.po))
        return self.output_buf.tolist()

    def get_state(self):
        """A saved FMU state (``fmi2GetFMUstate`` / ``fmi3GetFMUState``); free it with :meth:`free_state`."""
        st = ctypes.c_void_p()
        self.check(self.api.GET_STATE, self.f_getstate(self.comp, ctypes.byref(st)))
        return st

    def set_state(self, st) -> None:
        """Restore a saved FMU state."""
        self.check(self.api.SET_STATE, self.f_setstate(self.comp, st))

    def free_state(self, st) -> None:
        if st is not None and st.value:
            self.f_freestate(self.comp, ctypes.byref(st))

    def serialize_state(self) -> bytes:
        """The current FMU state, serialised (needs canSerializeFMUstate)."""
        st = self.get_state()
        try:
            return bytes(self.api.serialize(st))
        except Exception as exc:
            raise FMUCallError(self.api.SERIALIZE, 3, self.log_tail() or str(exc)) from exc
        finally:
            self.free_state(st)

    def deserialize_state(self, data: bytes) -> None:
        """Set the FMU state from :meth:`serialize_state` bytes (of this or another instance of the FMU)."""
        try:
            st = self.api.deserialize(data)
        except Exception as exc:
            raise FMUCallError(self.api.DESERIALIZE, 3, self.log_tail() or str(exc)) from exc
        try:
            self.set_state(st)
        finally:
            self.free_state(st)

    # ------------------------------------------------------ the step
    def step(self, t: float, nsub: int, h: float, *, no_set_prior: int = 0, check_finite: bool = True) -> float:
        """Hold the input buffer for ``nsub`` ``doStep`` calls of ``h`` from time ``t``; returns the time after.

        Writes ``input_buf`` to the inputs, steps, reads the state into
        ``state_buf``. A failing call raises :class:`FMUCallError` (set-real,
        doStep or get-real, by their FMI names); with ``check_finite``, a
        non-finite state or command that every call accepted raises
        :class:`NonFiniteStep`. (The rollout loop passes ``check_finite=False``
        and checks the whole trajectory after, as the XLA engine must.)
        """
        api, comp = self.api, self.comp
        st = self.f_set(comp, self.vr_u, self.nvr_u, self.pu)
        if st > OK_MAX:
            raise FMUCallError(api.SET, st, log_tail(self.log))
        f_step = self.f_step
        for _ in range(nsub):
            st = f_step(comp, t, h, no_set_prior)
            if st > OK_MAX:
                raise FMUCallError(api.STEP, st, log_tail(self.log))
            t += h
        st = self.f_get(comp, self.vr_x, self.nvr_x, self.px)
        if st > OK_MAX:
            raise FMUCallError(api.GET, st, log_tail(self.log))
        if check_finite and not (finite(self.state_buf) and finite(self.input_buf)):
            raise NonFiniteStep(api.GET, self.state_buf.copy(), self.input_buf.copy())
        return t

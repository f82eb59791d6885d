"""What differs between FMI 2.0 and FMI 3.0 co-simulation: loading, the raw calls and their names.

:class:`~rta_service.fmu.instance.FMUInstance` talks to one binding per
FMU. Each exposes the same raw ctypes call signatures, so the hot loops
(``FMUInstance.step``, the XLA engine) do not branch on the FMI version.
"""

from __future__ import annotations

import ctypes
import itertools
import threading
import weakref
from collections import deque
from typing import Callable

from .errors import FMUCallError, FMUPlatformError

OK_MAX = 1  # fmi2OK/fmi3OK = 0, fmi2Warning/fmi3Warning = 1; anything above is a failure


class FMULog(deque):
    """An instance's FMU log: the last ``maxlen`` messages ``(status, text)``, and a *mark*.

    :meth:`mark` is set when an operation (a rollout, a step, a reset, ...)
    begins; :func:`log_tail` shows only what was logged since, so an error
    never repeats the log lines of an earlier failure.
    """

    def __init__(self, maxlen: int = 20):
        super().__init__((), maxlen)
        self.count = 0  # messages ever appended
        self.marked = 0  # ``count`` at the last mark

    def append(self, item) -> None:
        super().append(item)
        self.count += 1

    def mark(self) -> None:
        self.marked = self.count

    def since_mark(self) -> list:
        k = min(len(self), self.count - self.marked)
        return list(self)[len(self) - k:] if k > 0 else []


def log_tail(log) -> str:
    """The last few FMU log messages (since the log's mark, for an :class:`FMULog`), for error details."""
    items = log.since_mark() if isinstance(log, FMULog) else list(log)
    return " | ".join(m for _, m in items[-3:])


# FMI 2 logging. fmpy's logger proxy is one C function with one Python logger
# for the whole process (each ``addLoggerProxy`` call replaces it), so every
# FMI 2 instance gets the same logger, created once and never collected, and
# its own ``componentEnvironment`` (a number: the key of its log here).
_FMI2_LOGS: dict[int, deque] = {}
_FMI2_ENVS = itertools.count(1)  # 0 would arrive as NULL (None)
_FMI2_LOGGER = None
_FMI2_LOGGER_LOCK = threading.Lock()


def _fmi2_log_message(env, name, status, category, message) -> None:
    """The FMI 2 logger (after fmpy's proxy formatted the message): append to the log of instance ``env``."""
    try:
        log = _FMI2_LOGS.get(env)
        if log is not None:
            log.append((int(status), (message or b"").decode("utf-8", "replace")))
    except Exception:
        pass


def _fmi2_logger():
    """The process's FMI 2 logger callback (``fmi2CallbackLoggerTYPE``), kept for the life of the process.

    fmpy's proxy keeps the last logger it was given: a collected one would be
    called from C after it is gone, so there is exactly one and it stays.
    """
    global _FMI2_LOGGER
    with _FMI2_LOGGER_LOCK:
        if _FMI2_LOGGER is None:
            from fmpy.fmi2 import fmi2CallbackLoggerTYPE

            _FMI2_LOGGER = fmi2CallbackLoggerTYPE(_fmi2_log_message)
        return _FMI2_LOGGER


class _Binding:
    """What differs between FMI versions: loading, the raw calls and their names.

    After ``load``, ``comp`` is the instance and ``get``/``set``/``step``/
    ``get_state``/``set_state``/``free_state`` are raw ctypes functions with
    the same signatures in every version:
    ``get(comp, vrs, nvr, values)``, ``set(comp, vrs, nvr, values)``,
    ``step(comp, t, h, noSetFMUStatePriorToCurrentPoint)``,
    ``get_state(comp, byref(state))``, ``set_state(comp, state)``,
    ``free_state(comp, byref(state))``, each returning the FMI status
    (the numbers are the same in FMI 2 and 3). The upper-case attributes
    name the functions in error messages.

    ``raw_set``/``raw_step``/``raw_get`` are the FMU's own set-real / doStep /
    get-real functions with their version's signatures (FMI 2:
    ``fmi2SetReal``/``fmi2DoStep``/``fmi2GetReal``; FMI 3:
    ``fmi3SetFloat64``/``fmi3DoStep``/``fmi3GetFloat64``); the XLA rollout
    engine calls them from C++ through their addresses.
    """

    version: str
    major: int  # 2 or 3: the FMI version operand of the XLA rollout engine
    real_type: str
    GET = SET = STEP = GET_STATE = SET_STATE = SERIALIZE = DESERIALIZE = ""
    EXIT_INIT = RESET = TERMINATE = FREE_INSTANCE = ""

    def __init__(self, log: deque):
        self._log = log
        self.fmu = None
        self.comp = None

    def _checked(self, name: str, status: int) -> None:
        if status > OK_MAX:
            raise FMUCallError(name, status, log_tail(self._log))

    def _call(self, name: str, *args) -> None:
        self._checked(name, self.fmu._functions[name](self.comp, *args))

    def exit_init(self) -> None:
        self._call(self.EXIT_INIT)

    def reset(self) -> None:
        self._call(self.RESET)

    def free(self, terminate: bool = False) -> None:
        """Free the instance (terminated first if asked) and unload the library; never raises."""
        fmu, self.fmu = self.fmu, None
        if fmu is None:
            return
        for name in ([self.TERMINATE] if terminate else []) + [self.FREE_INSTANCE]:
            try:
                fmu._functions[name](fmu.component)
            except Exception:
                pass
        try:
            fmu.freeLibrary()
        except Exception:
            pass
        self._forget()

    def _forget(self) -> None:
        """After the instance is freed: stop routing its log messages."""


class _FMI2Binding(_Binding):
    """FMI 2.0 co-simulation through fmpy's ``FMU2Slave``."""

    version = "2.0"
    major = 2
    real_type = "Real"
    GET, SET, STEP = "fmi2GetReal", "fmi2SetReal", "fmi2DoStep"
    GET_STATE, SET_STATE = "fmi2GetFMUstate", "fmi2SetFMUstate"
    SERIALIZE, DESERIALIZE = "fmi2SerializeFMUstate", "fmi2DeSerializeFMUstate"
    EXIT_INIT, RESET = "fmi2ExitInitializationMode", "fmi2Reset"
    TERMINATE, FREE_INSTANCE = "fmi2Terminate", "fmi2FreeInstance"

    @staticmethod
    def platform() -> str:
        import fmpy

        return fmpy.platform

    def _callbacks(self):
        """This instance's ``fmi2CallbackFunctions``: the shared logger, its own ``componentEnvironment``.

        fmpy's logger proxy (``fmpy.logging.addLoggerProxy``, which formats the
        printf-style message in C) keeps one Python logger for the whole
        process; the FMU hands every logger call the ``componentEnvironment``
        of the callbacks it was instantiated with, so the shared logger
        (:func:`_fmi2_logger`) finds this instance's log by it.
        """
        from fmpy import calloc, free
        from fmpy.fmi2 import fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions

        cb = fmi2CallbackFunctions()
        cb.logger = _fmi2_logger()
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        cb.componentEnvironment = self._env
        try:
            from fmpy.logging import addLoggerProxy

            addLoggerProxy(ctypes.byref(cb))  # cb.logger is now the proxy, which calls the shared logger
        except Exception:
            pass
        return cb

    def load(self, md, unzipdir: str, ident: str, instance_name: str, label: str) -> None:
        from fmpy.fmi2 import FMU2Slave

        try:
            fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=ident, instanceName=instance_name)
        except Exception as exc:
            raise FMUPlatformError(f"{label}: cannot load the FMU's binary: {exc}") from exc
        self._env = next(_FMI2_ENVS)
        _FMI2_LOGS[self._env] = self._log
        weakref.finalize(self, _FMI2_LOGS.pop, self._env, None)  # should free() never run
        self._cb = self._callbacks()  # kept with the instance: the FMU holds pointers into it
        try:
            fmu.instantiate(callbacks=self._cb)
        except Exception as exc:
            try:
                fmu.freeLibrary()
            except Exception:
                pass
            _FMI2_LOGS.pop(self._env, None)
            raise FMUCallError("fmi2Instantiate", 3, log_tail(self._log) or str(exc)) from exc
        f = fmu._functions
        self.fmu, self.comp = fmu, fmu.component
        self.get, self.set, self.step = f["fmi2GetReal"], f["fmi2SetReal"], f["fmi2DoStep"]
        self.raw_set, self.raw_step, self.raw_get = self.set, self.step, self.get
        self.get_state = f.get("fmi2GetFMUstate")
        self.set_state = f.get("fmi2SetFMUstate")
        self.free_state = f.get("fmi2FreeFMUstate")

    def _forget(self) -> None:
        _FMI2_LOGS.pop(getattr(self, "_env", None), None)

    def setup(self, tol: float | None, start_time: float) -> None:
        self._call("fmi2SetupExperiment", tol is not None, tol or 0.0, start_time, False, 0.0)

    def enter_init(self, tol: float | None, start_time: float) -> None:
        self._call("fmi2EnterInitializationMode")

    def configure(self, structural) -> None:
        """FMI 2 has no structural parameters (``resolve`` finds none)."""

    def serialize(self, state) -> bytes:
        return bytes(self.fmu.serializeFMUstate(state))

    def deserialize(self, data: bytes):
        return self.fmu.deSerializeFMUstate(data)


class _FMI3Binding(_Binding):
    """FMI 3.0 co-simulation through fmpy's ``FMU3Slave`` (no event mode, no early return).

    The raw functions get the common signatures (see :class:`_Binding`):
    ``get``/``set`` pass ``nValues = nvr`` (scalar Float64 variables), and
    ``step`` supplies ``fmi3DoStep``'s out-arguments and turns a requested
    ``terminateSimulation`` or an early return into ``fmi3Discard`` (a failed
    step for the caller).
    """

    version = "3.0"
    major = 3
    real_type = "Float64"
    GET, SET, STEP = "fmi3GetFloat64", "fmi3SetFloat64", "fmi3DoStep"
    GET_STATE, SET_STATE = "fmi3GetFMUState", "fmi3SetFMUState"
    SERIALIZE, DESERIALIZE = "fmi3SerializeFMUState", "fmi3DeserializeFMUState"
    EXIT_INIT, RESET = "fmi3ExitInitializationMode", "fmi3Reset"
    TERMINATE, FREE_INSTANCE = "fmi3Terminate", "fmi3FreeInstance"

    @staticmethod
    def platform() -> str:
        import fmpy

        return fmpy.platform_tuple

    def load(self, md, unzipdir: str, ident: str, instance_name: str, label: str) -> None:
        from fmpy.fmi3 import FMU3Slave

        try:
            fmu = FMU3Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=ident, instanceName=instance_name)
        except Exception as exc:
            raise FMUPlatformError(f"{label}: cannot load the FMU's binary: {exc}") from exc
        log = self._log

        # FMI 3 passes the message unformatted, so there is no shared proxy: each
        # instance gets its own logger callback (FMU3Slave keeps it as
        # fmu.logMessage while the instance lives), which knows its own log.
        def logger(env, status, category, message):
            try:
                log.append((int(status), (message or b"").decode("utf-8", "replace")))
            except Exception:
                pass

        try:
            fmu.instantiate(loggingOn=False, eventModeUsed=False, earlyReturnAllowed=False, logMessage=logger)
        except Exception as exc:
            try:
                fmu.freeLibrary()
            except Exception:
                pass
            raise FMUCallError("fmi3InstantiateCoSimulation", 3, log_tail(log) or str(exc)) from exc
        f = fmu._functions
        self.fmu, self.comp = fmu, fmu.component
        self.raw_set, self.raw_step, self.raw_get = f["fmi3SetFloat64"], f["fmi3DoStep"], f["fmi3GetFloat64"]
        self.get = self._scalar_call(f["fmi3GetFloat64"])
        self.set = self._scalar_call(f["fmi3SetFloat64"])
        self.step = self._step_call(f["fmi3DoStep"], log)
        self.get_state = f.get("fmi3GetFMUState")
        self.set_state = f.get("fmi3SetFMUState")
        self.free_state = f.get("fmi3FreeFMUState")

    @staticmethod
    def _scalar_call(raw) -> Callable:
        # ``vrs`` comes from layout.vr_array, which carries nValues (array elements counted)
        def call(comp, vrs, nvr, values, _raw=raw):
            return _raw(comp, vrs, nvr, values, vrs.nvalues)

        return call

    @staticmethod
    def _step_call(raw, log: deque) -> Callable:
        event, terminate, early, last = ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool(), ctypes.c_double()
        refs = tuple(ctypes.byref(v) for v in (event, terminate, early, last))

        def step(comp, t, h, no_set_prior, _raw=raw, _a=refs[0], _b=refs[1], _c=refs[2], _d=refs[3], _term=terminate, _early=early):
            st = _raw(comp, t, h, no_set_prior, _a, _b, _c, _d)
            if st <= OK_MAX and (_term.value or _early.value):
                log.append((2, _FMI3Binding.stop_message(_term.value, last.value)))
                return 2  # fmi3Discard
            return st

        return step

    @staticmethod
    def stop_message(terminate: bool, last_successful_time: float) -> str:
        """The log line for a doStep that asked to terminate or returned early (then a Discard)."""
        why = "requested terminateSimulation" if terminate else f"returned early at t={last_successful_time!r}"
        return f"fmi3DoStep: the FMU {why}"

    def setup(self, tol: float | None, start_time: float) -> None:
        pass  # FMI 3 takes the experiment in fmi3EnterInitializationMode

    def configure(self, structural) -> None:
        """Write structural parameters ``[(variable, value), ...]`` in Configuration Mode (from Instantiated)."""
        if not structural:
            return
        self._call("fmi3EnterConfigurationMode")
        for v, value in structural:
            ctype = getattr(ctypes, "c_" + v.type.lower().replace("float64", "double"))
            name = f"fmi3Set{v.type}"
            vr = (ctypes.c_uint * 1)(v.valueReference)
            val = (ctype * 1)(float(value) if v.type == "Float64" else int(value))
            self._call(name, vr, 1, val, 1)
        self._call("fmi3ExitConfigurationMode")

    def enter_init(self, tol: float | None, start_time: float) -> None:
        self._call("fmi3EnterInitializationMode", tol is not None, tol or 0.0, start_time, False, 0.0)

    def serialize(self, state) -> bytes:
        return bytes(self.fmu.serializeFMUState(state))

    def deserialize(self, data: bytes):
        return self.fmu.deserializeFMUState(data)


BINDINGS = {"2": _FMI2Binding, "3": _FMI3Binding}  # by the first digit of fmiVersion

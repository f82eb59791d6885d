"""Exceptions raised when loading or driving an FMU.

Every exception derives from :class:`FMUError`, so ``except FMUError`` catches
all of them. Load-time problems raise; a failure *during a rollout* does not
raise but returns ``Trajectory(ok=False, ...)`` (see ``FMUPropagator``).
"""

from __future__ import annotations


class FMUError(Exception):
    """Base class of all FMU errors."""


class FMUNotFoundError(FMUError, FileNotFoundError):
    """The FMU file does not exist."""


class FMUFormatError(FMUError):
    """The file is not a readable FMU (not a zip, no or invalid modelDescription.xml)."""


class FMUKindError(FMUError):
    """The FMU does not offer what is needed (e.g. model exchange only, FMI 1.0, rewind without FMU-state support)."""


class FMUPlatformError(FMUError):
    """The FMU has no binary for this platform."""


class FMUVariableError(FMUError, KeyError):
    """A configured variable name does not exist in the FMU, or has the wrong type/causality."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class FMUCallError(FMUError):
    """An FMI function returned an error status (Error/Fatal, or Discard where not allowed; FMI 2 and 3 share the numbers)."""

    def __init__(self, function: str, status: int, detail: str = ""):
        labels = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}
        msg = f"{function} returned status {status} ({labels.get(status, 'illegal')})"
        if detail:
            msg += f": {detail}"
        super().__init__(msg)
        self.function = function
        self.status = status


class FMUNonFiniteError(FMUCallError):
    """An FMI call reported success but what it returned (or was given) is not finite: NaN/inf states.

    Fail closed: such a step is a failed call all the same (a rollout with
    one is ``ok=False``, a plant step raises). ``status`` is the FMI status
    the FMU claimed (0, OK).
    """

    def __init__(self, detail: str, function: str = ""):
        FMUError.__init__(self, detail)
        self.function = function
        self.status = 0


class FMUPlacementError(FMUCallError):
    """Every FMI call said OK, but after initialisation from ``x0`` the FMU's state is not ``x0``: its
    state setters (start values) do not place the state (e.g. it computes its initial state itself).

    Fail closed: a rollout from such a placement starts elsewhere than asked, so it is a failed call
    (``ok=False``; at construction or ``reset`` it raises). Name setters that do: ``state_setters=[...]``.
    """

    def __init__(self, detail: str, function: str = ""):
        FMUError.__init__(self, detail)
        self.function = function
        self.status = 0


class FMUBuildError(FMUError):
    """Compiling a source FMU failed."""


class FMUStepSizeError(FMUError, ValueError):
    """A ``doStep`` size the FMU cannot take: not a whole multiple of its fixed internal step, or a
    change of step for an FMU that cannot vary it (see :mod:`rta_service.fmu.step_size`)."""


class FMUStepSizeWarning(UserWarning):
    """A ``doStep`` size the FMU may not take as asked (smaller than its DefaultExperiment stepSize, or
    a refused size under ``step_check="warn"``)."""


class FMUVersionUnavailableError(FMUBuildError):
    """A model folder without a model description for the FMI version asked for.

    ``str()`` names the Python keyword (``fmi_version='2.0'``); the command
    line prints :meth:`cli_message`, which names the flag (``--fmi-version 2.0``).
    """

    def __init__(self, model: str, wanted: str, md_name: str, folder, have: list):
        self.model, self.wanted, self.folder, self.have = model, wanted, folder, list(have)
        self._base = (f"FMU model {model!r} has no FMI {wanted} build ({md_name} missing in {folder}); "
                      f"it can be built for FMI {', '.join(have)}")
        super().__init__(self._base + f": pass fmi_version={have[0]!r}")

    def cli_message(self) -> str:
        return self._base + f": pass --fmi-version {self.have[0]}"

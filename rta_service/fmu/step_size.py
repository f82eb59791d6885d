"""Which ``doStep`` sizes an FMU can take, from what it declares (and what the user adds).

An FMU that integrates with a fixed internal step ``h_i`` and is asked for a
smaller communication step typically returns OK without advancing (or
advances one whole ``h_i`` every few calls): a propagator would then roll
out a trajectory that is wrong with every status OK. So the step sizes are
checked against what the model description says, once per step size:

- **a fixed internal step** (FMI 3 ``<CoSimulation fixedInternalStepSize=...>``,
  or ``internal_step=h`` given to the propagator for an FMU that says it
  nowhere, e.g. an FMI 2 FMU): every ``doStep`` size must be a whole multiple
  of it (relative tolerance 1e-9); otherwise :class:`FMUStepSizeError`
  (``step_check="refuse"``, the default) or :class:`FMUStepSizeWarning`
  (``step_check="warn"``).
- **canHandleVariableCommunicationStepSize="false"**: every ``doStep`` has
  the size of the first one (refused / warned otherwise).
- **only a DefaultExperiment ``stepSize``** (a recommendation, which many
  fixed-step FMUs use to say their step): a ``doStep`` that is not a whole
  multiple of it (a smaller one included) warns
  (:class:`FMUStepSizeWarning`, once per size). ``internal_step=<stepSize>``
  makes it a refusal; ``internal_step=None`` declares that the FMU has no
  fixed step and silences it.

``step_check="off"`` checks nothing.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

from .errors import FMUStepSizeError, FMUStepSizeWarning

STEP_CHECKS = ("refuse", "warn", "off")
_REL = 1e-9


def _float(text) -> float | None:
    try:
        v = float(text)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def _multiple(h: float, base: float) -> bool:
    """Whether ``h`` is ``k * base`` for a whole ``k >= 1`` (relative tolerance 1e-9)."""
    k = h / base
    return k >= 1 - _REL and abs(k - round(k)) <= _REL * max(1.0, k)


@dataclass
class StepRule:
    """The step sizes an FMU accepts (see the module docstring); :meth:`check` one ``doStep`` size."""

    label: str
    fixed: float | None  # the fixed internal step, where known
    fixed_source: str  # "fixedInternalStepSize", "internal_step=" or ""
    default: float | None  # DefaultExperiment stepSize
    variable_ok: bool  # canHandleVariableCommunicationStepSize
    policy: str = "refuse"
    first: float | None = None  # the first step size (for FMUs that cannot vary it)

    @classmethod
    def from_description(cls, md, label: str, internal_step="auto", policy: str = "refuse") -> "StepRule":
        if policy not in STEP_CHECKS:
            raise ValueError(f"step_check must be one of {', '.join(STEP_CHECKS)}, not {policy!r}")
        cs = md.coSimulation
        de = md.defaultExperiment
        default = None if de is None else _float(de.stepSize)
        declared = _float(getattr(cs, "fixedInternalStepSize", None))
        if internal_step == "auto":
            fixed, source = declared, ("fixedInternalStepSize" if declared else "")
        elif internal_step is None:
            fixed, source, default = None, "", None  # the user says: no fixed step, no hint to heed
        else:
            fixed = _float(internal_step)
            if fixed is None:
                raise ValueError(f"internal_step must be a positive number, 'auto' or None, not {internal_step!r}")
            source = "internal_step="
        return cls(label=label, fixed=fixed, fixed_source=source, default=default,
                   variable_ok=bool(getattr(cs, "canHandleVariableCommunicationStepSize", True)), policy=policy)

    def _complain(self, msg: str) -> None:
        if self.policy == "refuse":
            raise FMUStepSizeError(msg)
        warnings.warn(msg, FMUStepSizeWarning, stacklevel=4)

    def check(self, h: float) -> None:
        """Refuse (or warn about) a ``doStep`` of size ``h``; call once per distinct size."""
        if self.policy == "off":
            return
        if self.fixed is not None:
            if not _multiple(h, self.fixed):
                what = "smaller than" if h < self.fixed else "not a whole multiple of"
                self._complain(
                    f"{self.label}: a doStep of {h!r} s is {what} the FMU's fixed internal step {self.fixed!r} s "
                    f"({self.fixed_source}): the FMU would not advance by {h!r} s on every call. Use a step "
                    f"(dt, or step_size=) that is a multiple of {self.fixed!r} s, or an FMU exported with a "
                    "smaller internal step")
        if not self.variable_ok:
            if self.first is None:
                self.first = h
            elif abs(h - self.first) > _REL * self.first:
                self._complain(
                    f"{self.label}: the FMU cannot vary its communication step "
                    f"(canHandleVariableCommunicationStepSize=\"false\"): a doStep of {h!r} s after "
                    f"{self.first!r} s. Use one step size per FMU instance")
        if self.fixed is None and self.default is not None and not _multiple(h, self.default):
            what = "smaller than" if h < self.default else "not a whole multiple of"
            warnings.warn(
                f"{self.label}: a doStep of {h!r} s is {what} the FMU's DefaultExperiment stepSize "
                f"{self.default!r} s. If the FMU integrates with that fixed step it will not advance by {h!r} s "
                f"on every call: pass internal_step={self.default!r} to refuse such steps, or internal_step=None "
                "if the FMU has no fixed internal step", FMUStepSizeWarning, stacklevel=4)

"""The state vector and the inputs of an FMU, discovered from its ``modelDescription.xml``.

``FMUPropagator(path)`` with no ``state=`` takes the FMU's continuous states
from its ``ModelStructure``: FMI 2 lists each state derivative under
``<Derivatives><Unknown index=.../>``, and the derivative variable's
``derivative="k"`` attribute names its state (by index); FMI 3 lists
``<ContinuousStateDerivative valueReference=.../>``, and ``derivative="vr"``
names the state by value reference. The state vector is those states in the
order the derivatives are listed (arrays flattened, :mod:`.layout`).

With no ``inputs=``, the inputs are every ``causality="input"`` variable of
type ``Real`` (FMI 2) / ``Float64`` (FMI 3), in the order of
``<ModelVariables>`` (aliases, which share a value reference, once). Inputs
of other types stay at their start values.

Either can still be named explicitly (and must be where discovery cannot
work: an FMU that lists no derivatives, as pythonfmu's do, or has no real
inputs); the error says so and lists the candidates.
"""

from __future__ import annotations

from .errors import FMUVariableError


def _names(vs) -> str:
    return ", ".join(v.name for v in vs) or "none"


def discover_state(md, label: str) -> list[str]:
    """The names of the continuous states the ``ModelStructure`` lists, in its order."""
    ders = list(getattr(md, "derivatives", None) or [])
    outputs = [v for v in md.modelVariables if v.causality == "output"]
    if not ders:
        tag = "<ContinuousStateDerivative>" if str(md.fmiVersion).startswith("3") else "<Derivatives>"
        raise FMUVariableError(
            f"{label}: cannot discover the state vector: the FMU's ModelStructure lists no continuous-state "
            f"derivatives ({tag}). Name the state variables: state=[...] (rta-service cosim: --fmu-state); "
            f"the FMU's outputs are: {_names(outputs)}")
    names: list[str] = []
    for u in ders:
        d = u.variable
        s = getattr(d, "derivative", None)
        if s is None or not hasattr(s, "name"):
            raise FMUVariableError(
                f"{label}: cannot discover the state vector: the derivative {d.name!r} listed in the "
                "ModelStructure has no derivative= attribute naming its state. Name the state variables: "
                f"state=[...] (rta-service cosim: --fmu-state); the FMU's outputs are: {_names(outputs)}")
        if s.name not in names:
            names.append(s.name)
    return names


def discover_inputs(md, real_type: str, label: str) -> list[str]:
    """The names of the FMU's real-valued inputs, in ``<ModelVariables>`` order (aliases once)."""
    seen: set[int] = set()
    names: list[str] = []
    for v in md.modelVariables:
        if v.causality != "input" or v.type != real_type or getattr(v, "alias", None) is not None:
            continue
        if v.valueReference in seen:
            continue
        seen.add(v.valueReference)
        names.append(v.name)
    if not names:
        others = [v for v in md.modelVariables if v.causality == "input"]
        tunable = [v for v in md.modelVariables if v.causality == "parameter" and v.variability == "tunable"]
        raise FMUVariableError(
            f"{label}: cannot discover the inputs: the FMU has no {real_type} input variable (inputs of other "
            f"types: {_names(others)}). Name the command variables: inputs=[...] (rta-service cosim: "
            f"--fmu-inputs); tunable {real_type} parameters can serve: {_names(tunable)}")
    return names

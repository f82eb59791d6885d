"""What an FMU is, from its files alone: the archive, ``modelDescription.xml``, the variables by role.

Nothing here loads the FMU's binary, so all of it runs (and is tested) on a
``modelDescription.xml`` by itself (``fmpy.read_model_description`` reads a
``.xml`` path as well as an ``.fmu``):

- :func:`inspect_archive`, :func:`read_description`, :func:`binding_for`,
  :func:`check_platform`: the load checks that turn a bad file into a clear
  :class:`~rta_service.fmu.errors.FMUError` before fmpy sees it;
- :func:`resolve`: the configuration by variable NAMES (state, inputs,
  outputs, parameters, ``param_map``, ``state_setters``, ``mode``, the step
  size rule) checked against the description and turned into a
  :class:`ResolvedModel`: the variables by role (value references, types,
  start values are theirs), their shapes, the mode, and how a state ``x0``
  is placed. ``state`` / ``inputs`` not given are discovered from the
  ``ModelStructure`` (:mod:`.discovery`).

State variables, inputs and parameters are ``Real`` (FMI 2) or ``Float64``
(FMI 3) variables, scalars or (FMI 3) arrays, flattened row-major
(:mod:`.layout`); structural parameters (FMI 3 ``causality=
"structuralParameter"``, ``Float64`` or integer) given in ``parameters``
size the arrays and are written in Configuration Mode.

Putting the FMU at an arbitrary state ``x0``
--------------------------------------------
A rollout from ``x0`` needs the FMU *at* ``x0``. For each state variable the
propagator needs a *setter*: a variable (of the state's shape) that, when
written, sets that state component. It is found as (first match wins):

1. ``state_setters=[...]`` given explicitly (one per state variable);
2. the state variable itself, if it can be written in Step Mode
   (``causality="input"``, or ``causality="parameter"`` with
   ``variability="tunable"``);
3. a variable named ``<state>0``, ``<state>_0`` or ``<state>_start`` (the usual
   naming of start-value parameters) that can be written in Step Mode;
4. the state variable itself, if it can be written before initialisation
   (``initial="exact"`` or ``"approx"``: how most FMUs declare their states,
   outputs with a start value);
5. a ``<state>0``-style parameter that can be written before initialisation.

A setter is *live* when it can be written in Step Mode (input, or tunable
parameter; the FMU must then treat the write as a re-seed of the state, as the
bundled CWH FMU does for ``x0..vz0``; checked: the state is read back after every placement,
and one that does not take is ``FMUPlacementError``), or *init-only* (a fixed parameter or a
variable with ``initial="exact"/"approx"``, used as a start value on
re-initialisation). Outputs of a generic FMU are never writable in Step Mode,
so its state is placed either through live setters or by re-initialisation:
``state_setting`` is ``"live"`` when every setter is live and the mode is
``"rewind"``, else ``"reinit"``.
"""

from __future__ import annotations

import os
import pathlib
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Sequence

from .bindings import BINDINGS
from .discovery import discover_inputs, discover_state
from .errors import FMUFormatError, FMUKindError, FMUNotFoundError, FMUPlatformError, FMUVariableError
from .layout import INTEGER_TYPES, element_names, flat_value, is_array, shape_of, size_of
from .step_size import StepRule

MODES = ("auto", "rewind", "reinit")


# ----------------------------------------------------------- the files ---
def inspect_archive(path: pathlib.Path) -> list[str]:
    """The archive's (or extracted folder's) file names; raises for a missing file or one that is not an FMU."""
    if not path.exists():
        raise FMUNotFoundError(f"FMU file not found: {path}")
    if path.is_dir():
        if not (path / "modelDescription.xml").is_file():
            raise FMUFormatError(f"{path} is a folder without modelDescription.xml (not an extracted FMU)")
        return [str(p.relative_to(path)).replace(os.sep, "/") for p in path.rglob("*")]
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


def read_description(path: pathlib.Path):
    """fmpy's ``ModelDescription`` of an ``.fmu``, an extracted FMU folder or a ``.xml`` file."""
    from fmpy import read_model_description

    try:
        return read_model_description(str(path))
    except Exception as exc:
        raise FMUFormatError(f"{path}: invalid modelDescription.xml: {exc}") from exc


def binding_for(md, path) -> type:
    """The FMI binding class of a co-simulation FMU (FMI 2.0 or 3.0); :class:`FMUKindError` otherwise."""
    binding = BINDINGS.get(str(md.fmiVersion)[:1])
    if binding is None:
        raise FMUKindError(
            f"{path}: FMI {md.fmiVersion} is not supported (FMI 2.0 and 3.0 co-simulation FMUs only); "
            "export the model as an FMI 2.0 or 3.0 co-simulation FMU"
        )
    if md.coSimulation is None:
        offers = [k for k, a in (("model exchange", "modelExchange"), ("scheduled execution", "scheduledExecution")) if getattr(md, a, None)]
        raise FMUKindError(
            f"{path}: not a co-simulation FMU ({' and '.join(offers) or 'no interface'} only); "
            "export it with the co-simulation interface"
        )
    return binding


def check_platform(path, names: Sequence[str], binding: type, model_identifier: str) -> None:
    """:class:`FMUPlatformError` unless the archive has this platform's binary (listing the platforms it has)."""
    import fmpy

    want = f"binaries/{binding.platform()}/{model_identifier}{fmpy.sharedLibraryExtension}"
    if want not in names:
        plats = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2 and n.split("/")[1]})
        raise FMUPlatformError(
            f"{path}: no binary for this platform ({want} missing); "
            f"platforms in the FMU: {', '.join(plats) if plats else 'none'}"
        )


# ------------------------------------------------------- the variables ---
def describe_variables(md) -> str:
    """Every variable name, grouped by causality (for error messages)."""
    groups: dict[str, list[str]] = {}
    for v in md.modelVariables:
        groups.setdefault(v.causality or "local", []).append(v.name)
    return "; ".join(f"{k}: {', '.join(vs)}" for k, vs in sorted(groups.items()))


def live_settable(v) -> bool:
    """Whether ``v`` can be written in Step Mode (an input or a tunable parameter)."""
    return v.causality == "input" or (v.causality == "parameter" and v.variability == "tunable")


def init_settable(v) -> bool:
    """Whether ``v`` can be written before initialisation (live-settable, any parameter, or an exact/approx start)."""
    if v.variability == "constant":
        return False
    return live_settable(v) or v.causality == "parameter" or v.initial in ("exact", "approx")


@dataclass(frozen=True)
class ResolvedModel:
    """A model description resolved against a configuration by names (fmpy ``ModelVariable`` objects by role).

    ``state`` / ``inputs`` / ``outputs`` / ``setters`` hold one variable each
    (an FMI 3 array counts once); ``shapes`` gives every configured
    variable's shape (``()``: scalar) with the structural parameters'
    values, so ``n`` / ``m`` and ``state_names`` / ``input_names`` count the
    elements (:mod:`.layout`).
    """

    description: Any  # fmpy's ModelDescription
    binding: type  # the FMI binding class (bindings._FMI2Binding / _FMI3Binding)
    by_name: dict  # every variable by name
    state: list
    inputs: list
    outputs: list
    parameters: dict  # name -> variable, for the configured (non-structural) parameter values
    setters: list  # one per state variable (see the module docstring)
    mode: str  # "rewind" or "reinit"
    state_setting: str  # "live" or "reinit"
    can_rewind: bool
    can_serialize: bool
    shapes: dict = field(default_factory=dict)  # name -> shape of every configured variable
    structural: dict = field(default_factory=dict)  # name -> (variable, value): set in Configuration Mode
    parameter_values: dict = field(default_factory=dict)  # name -> flat float64 values (row-major)
    discovered: tuple = ()  # which of "state", "inputs" came from the model description
    step_rule: Any = None  # step_size.StepRule

    @property
    def fmi_version(self) -> str:
        return self.binding.version

    @property
    def model_identifier(self) -> str:
        return self.description.coSimulation.modelIdentifier

    @property
    def setter_names(self) -> list[str]:
        return [s.name for s in self.setters]

    def shape(self, v) -> tuple:
        """``v``'s shape with the configured structural parameter values (any variable of the description)."""
        known = self.shapes.get(v.name)
        if known is not None:
            return known
        by_vr = {u.valueReference: u for u in self.description.modelVariables}
        return shape_of(v, {n: val for n, (_, val) in self.structural.items()}, by_vr, self.model_identifier)

    def size(self, v) -> int:
        return size_of(self.shape(v))

    def count(self, vs) -> int:
        """The number of values of the variables ``vs`` (array elements counted)."""
        return sum(self.size(v) for v in vs)

    def element_names(self, vs) -> list[str]:
        return [e for v in vs for e in element_names(v.name, self.shape(v))]

    @property
    def state_names(self) -> list[str]:
        return self.element_names(self.state)

    @property
    def input_names(self) -> list[str]:
        return self.element_names(self.inputs)

    @property
    def n(self) -> int:
        return self.count(self.state)

    @property
    def m(self) -> int:
        return self.count(self.inputs)

    @property
    def tolerance(self) -> float | None:
        """The default experiment's tolerance as a float (``None``: not given).

        fmpy keeps the attribute's text; the FMI setup call takes a C double.
        """
        de = self.description.defaultExperiment
        return None if de is None or de.tolerance is None else float(de.tolerance)


def resolve(
    md,
    binding: type,
    label: str,
    *,
    state: Sequence[str] | None = None,
    inputs: Sequence[str] | None = None,
    outputs: Sequence[str] = (),
    parameters: Mapping[str, Any] | None = None,
    param_map: Mapping[str, str] | None = None,
    state_setters: Sequence[str] | None = None,
    mode: str = "auto",
    internal_step: Any = "auto",
    step_check: str = "refuse",
) -> ResolvedModel:
    """Check the configured names against ``md`` and pick the mode and the state setters.

    ``label`` names the FMU in error messages. ``state`` / ``inputs``
    ``None``: discovered from the model description (:mod:`.discovery`).
    Raises :class:`FMUVariableError` for an unknown, mistyped or unwritable
    variable (listing what is available), a parameter value of the wrong
    shape, a ``state_setters`` list of the wrong length or shape, a state
    that cannot be discovered or placed; :class:`FMUKindError` for
    ``mode="rewind"`` on an FMU that cannot get and set its state.
    """
    by_name = {v.name: v for v in md.modelVariables}
    by_vr = {}
    for v in md.modelVariables:
        by_vr.setdefault(v.valueReference, v)
    real = binding.real_type  # "Real" (FMI 2) / "Float64" (FMI 3)
    discovered = []
    if state is None:
        state = discover_state(md, label)
        discovered.append("state")
    if inputs is None:
        inputs = discover_inputs(md, real, label)
        discovered.append("inputs")

    def find(name: str, role: str):
        v = by_name.get(name)
        if v is None:
            raise FMUVariableError(f"{label}: no variable named {name!r} (wanted as {role}). Available: {describe_variables(md)}")
        return v

    # structural parameters first: they size the arrays
    parameters = dict(parameters or {})
    structural = {}
    for n, value in parameters.items():
        v = find(n, "parameter")
        if v.causality == "structuralParameter":
            if v.type not in (real, *INTEGER_TYPES) or is_array(v):
                raise FMUVariableError(f"{label}: structural parameter {n!r} has type {v.type}"
                                       f"{' (an array)' if is_array(v) else ''}; scalar {real} or integer ones only")
            try:
                ok = float(value) == float(value) and (v.type == real or float(value) == int(value))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise FMUVariableError(f"{label}: structural parameter {n!r} ({v.type}) = {value!r} is not a valid value")
            structural[n] = (v, value)
    svalues = {n: val for n, (_, val) in structural.items()}
    shapes: dict[str, tuple] = {}

    def lookup(name: str, role: str):
        v = find(name, role)
        if v.type != real:
            raise FMUVariableError(f"{label}: {role} variable {name!r} has type {v.type}, not {real}")
        shapes[name] = shape_of(v, svalues, by_vr, label)
        return v

    sv = [lookup(n, "state") for n in state]
    iv = [lookup(n, "input") for n in inputs]
    for v in iv:
        if not live_settable(v):
            raise FMUVariableError(
                f"{label}: input {v.name!r} has causality={v.causality}, variability={v.variability}; "
                "inputs must be causality='input' (or tunable parameters)"
            )
    ov = [lookup(n, "output") for n in outputs]
    pv, values = {}, {}
    for n, value in parameters.items():
        if n in structural:
            continue
        v = lookup(n, "parameter")
        if not init_settable(v):
            raise FMUVariableError(f"{label}: {n!r} (causality={v.causality}) cannot be set")
        pv[n] = v
        values[n] = flat_value(n, value, shapes[n], label)
    for key, n in (param_map or {}).items():
        lookup(n, f"parameter for p[{key!r}]")

    if state_setters is not None:
        if len(state_setters) != len(sv):
            raise FMUVariableError(
                f"{label}: state_setters names {len(state_setters)} variable(s) for {len(sv)} state variable(s) "
                f"({', '.join(v.name for v in sv)}): name one setter per state variable, in the same order")
        setters = [lookup(n, "state setter") for n in state_setters]
        for s, v in zip(setters, sv):
            if shapes[s.name] != shapes[v.name]:
                raise FMUVariableError(f"{label}: state setter {s.name!r} has shape {shapes[s.name]}, "
                                       f"its state {v.name!r} has shape {shapes[v.name]}")
    else:
        setters = [_find_setter(v, by_name, real, shapes, svalues, by_vr, label) for v in sv]

    cs = md.coSimulation
    can_rewind = bool(cs.canGetAndSetFMUstate)
    chosen = ("rewind" if can_rewind else "reinit") if mode == "auto" else mode
    if chosen == "rewind" and not can_rewind:
        flag = "canGetAndSetFMUState" if binding.version.startswith("3") else "canGetAndSetFMUstate"
        raise FMUKindError(f"{label}: mode='rewind' needs {flag}, which this FMU lacks; use mode='reinit' or 'auto'")
    missing = [sv[i].name for i, s in enumerate(setters) if s is None or not init_settable(s)]
    if missing:
        raise FMUVariableError(
            f"{label}: cannot place state component(s) {', '.join(missing)}: the state variable is not "
            "writable (neither an input or tunable parameter, nor initial=\"exact\"/\"approx\") and no "
            "start-value parameter (<name>0, <name>_0, <name>_start) was found; pass "
            f"state_setters=[...]. Available: {describe_variables(md)}"
        )
    live = all(live_settable(s) for s in setters)
    return ResolvedModel(
        description=md, binding=binding, by_name=by_name, state=sv, inputs=iv, outputs=ov, parameters=pv,
        setters=setters, mode=chosen, state_setting="live" if (live and chosen == "rewind") else "reinit",
        can_rewind=can_rewind, can_serialize=bool(cs.canSerializeFMUstate), shapes=shapes,
        structural=structural, parameter_values=values, discovered=tuple(discovered),
        step_rule=StepRule.from_description(md, label, internal_step, step_check),
    )


def _find_setter(v, by_name: dict, real: str, shapes: dict, svalues: dict, by_vr: dict, label: str):
    """The setter of state ``v``, first match wins: ``v`` itself when live-settable, a live start-value
    parameter, ``v`` itself when settable before initialisation (``initial="exact"``/``"approx"``, as
    most FMUs declare their states), an init-only start-value parameter; else ``None``."""
    alts = []
    for alt in (f"{v.name}0", f"{v.name}_0", f"{v.name}_start"):
        a = by_name.get(alt)
        if a is not None and a.type == real and init_settable(a):
            shape = shape_of(a, svalues, by_vr, label)
            if shape == shapes[v.name]:
                shapes[alt] = shape
                alts.append(a)
    if live_settable(v):
        return v
    for a in alts:
        if live_settable(a):
            return a
    if init_settable(v):
        return v
    return alts[0] if alts else None


def open_model(path: pathlib.Path, **config) -> ResolvedModel:
    """Every load check of an FMU file or folder, in order, then :func:`resolve` (``config``: its keywords)."""
    names = inspect_archive(path)
    md = read_description(path)
    binding = binding_for(md, path)
    check_platform(path, names, binding, md.coSimulation.modelIdentifier)
    return resolve(md, binding, path.name, **config)

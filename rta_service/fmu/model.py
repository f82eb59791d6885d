"""What an FMU is, from its files alone: the archive, ``modelDescription.xml``, the variables by role.

Nothing here loads the FMU's binary, so all of it runs (and is tested) on a
``modelDescription.xml`` by itself (``fmpy.read_model_description`` reads a
``.xml`` path as well as an ``.fmu``):

- :func:`inspect_archive`, :func:`read_description`, :func:`binding_for`,
  :func:`check_platform`: the load checks that turn a bad file into a clear
  :class:`~rta_service.fmu.errors.FMUError` before fmpy sees it;
- :func:`resolve`: the configuration by variable NAMES (state, inputs,
  outputs, parameters, ``param_map``, ``state_setters``, ``mode``) checked
  against the description and turned into a :class:`ResolvedModel`: the
  variables by role (value references, types, start values are theirs), the
  mode, and how a state ``x0`` is placed.

State variables, inputs and parameters must be scalar ``Real`` (FMI 2) or
``Float64`` (FMI 3) variables.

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
is placed either through live setters or by re-initialisation:
``state_setting`` is ``"live"`` when every setter is live and the mode is
``"rewind"``, else ``"reinit"``.
"""

from __future__ import annotations

import os
import pathlib
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Sequence

from .bindings import BINDINGS
from .errors import FMUFormatError, FMUKindError, FMUNotFoundError, FMUPlatformError, FMUVariableError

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
    """A model description resolved against a configuration by names (fmpy ``ModelVariable`` objects by role)."""

    description: Any  # fmpy's ModelDescription
    binding: type  # the FMI binding class (bindings._FMI2Binding / _FMI3Binding)
    by_name: dict  # every variable by name
    state: list
    inputs: list
    outputs: list
    parameters: dict  # name -> variable, for the configured parameter values
    setters: list  # one per state component (see the module docstring)
    mode: str  # "rewind" or "reinit"
    state_setting: str  # "live" or "reinit"
    can_rewind: bool
    can_serialize: bool

    @property
    def fmi_version(self) -> str:
        return self.binding.version

    @property
    def model_identifier(self) -> str:
        return self.description.coSimulation.modelIdentifier

    @property
    def setter_names(self) -> list[str]:
        return [s.name for s in self.setters]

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
    state: Sequence[str],
    inputs: Sequence[str],
    outputs: Sequence[str] = (),
    parameters: Mapping[str, float] | None = None,
    param_map: Mapping[str, str] | None = None,
    state_setters: Sequence[str] | None = None,
    mode: str = "auto",
) -> ResolvedModel:
    """Check the configured names against ``md`` and pick the mode and the state setters.

    ``label`` names the FMU in error messages. Raises :class:`FMUVariableError`
    for an unknown, mistyped, array or unwritable variable (listing what is
    available), ``ValueError`` for a ``state_setters`` list of the wrong
    length, :class:`FMUKindError` for ``mode="rewind"`` on an FMU that cannot
    get and set its state.
    """
    by_name = {v.name: v for v in md.modelVariables}
    real = binding.real_type  # "Real" (FMI 2) / "Float64" (FMI 3)

    def lookup(name: str, role: str):
        v = by_name.get(name)
        if v is None:
            raise FMUVariableError(f"{label}: no variable named {name!r} (wanted as {role}). Available: {describe_variables(md)}")
        if v.type != real:
            raise FMUVariableError(f"{label}: {role} variable {name!r} has type {v.type}, not {real}")
        if getattr(v, "dimensions", None):
            raise FMUVariableError(f"{label}: {role} variable {name!r} is an array; name scalar variables only")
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
    pv = {n: lookup(n, "parameter") for n in (parameters or {})}
    for n, v in pv.items():
        if not init_settable(v):
            raise FMUVariableError(f"{label}: {n!r} (causality={v.causality}) cannot be set")
    for key, n in (param_map or {}).items():
        lookup(n, f"parameter for p[{key!r}]")

    if state_setters is not None:
        if len(state_setters) != len(sv):
            raise ValueError("state_setters must name one variable per state component")
        setters = [lookup(n, "state setter") for n in state_setters]
    else:
        setters = [_find_setter(v, by_name, real) for v in sv]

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
            "writable and no start-value parameter (<name>0, <name>_0, <name>_start) was found; pass "
            f"state_setters=[...]. Available: {describe_variables(md)}"
        )
    live = all(live_settable(s) for s in setters)
    return ResolvedModel(
        description=md, binding=binding, by_name=by_name, state=sv, inputs=iv, outputs=ov, parameters=pv,
        setters=setters, mode=chosen, state_setting="live" if (live and chosen == "rewind") else "reinit",
        can_rewind=can_rewind, can_serialize=bool(cs.canSerializeFMUstate),
    )


def _find_setter(v, by_name: dict, real: str):
    """The state variable itself when live-settable, else its start-value parameter, else ``None``."""
    if live_settable(v):
        return v
    for alt in (f"{v.name}0", f"{v.name}_0", f"{v.name}_start"):
        a = by_name.get(alt)
        if a is not None and a.type == real and not getattr(a, "dimensions", None) and init_settable(a):
            return a
    return None


def open_model(path: pathlib.Path, **config) -> ResolvedModel:
    """Every load check of an FMU file or folder, in order, then :func:`resolve` (``config``: its keywords)."""
    names = inspect_archive(path)
    md = read_description(path)
    binding = binding_for(md, path)
    check_platform(path, names, binding, md.coSimulation.modelIdentifier)
    return resolve(md, binding, path.name, **config)

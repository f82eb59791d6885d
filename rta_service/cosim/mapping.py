"""Which FMU variables are a co-simulation scenario's state and inputs: the bundled CWH FMU's, or a user's.

``rta-service cosim --fmu PATH`` runs any FMI 2.0/3.0 co-simulation FMU as
the plant (and, with ``--local`` and an implicit filter kind, as the
propagator) of a scenario whose model it implements (docking-3d: a 6-state,
3-input CWH deputy per agent). :class:`FMUMapping` says which of the FMU's
variables are the agent's state (in the scenario's order) and its inputs,
and which parameters to set, from (first match wins):

1. ``--fmu-map FILE.toml`` and/or the flags ``--fmu-state``, ``--fmu-inputs``,
   ``--fmu-param NAME=VALUE`` (a flag overrides the file's entry)::

       [fmu]
       state = ["pos_x", "pos_y", "pos_z", "vel_x", "vel_y", "vel_z"]
       inputs = ["thrust"]          # an FMI 3 array of 3 counts as 3 inputs
       [fmu.parameters]
       mass = 12.0

   A name may be an FMI 3 array (its elements count, row-major); a mapping
   that leaves ``state`` or ``inputs`` out discovers them from the FMU's
   ``ModelStructure`` (:mod:`rta_service.fmu.discovery`).
2. no mapping and the bundled CWH FMU (or one with its variables ``x..vz``,
   ``Fx..Fz``, ``m``, ``n``): the CWH names, ``m = --mass``, ``n = 0.001027``;
3. no mapping, another FMU: state and inputs discovered from the FMU.

``--mass`` sets the CWH FMU's ``m``; with a user mapping it is refused (set
the FMU's own parameter with ``--fmu-param``). Sizes are checked against the
scenario before anything runs (:class:`~rta_service.cosim.plant.FMUScenarioPlant`).
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field

CWH_N = 0.001027
DEFAULT_MASS = 12.0


class MappingError(ValueError):
    """A mapping that cannot be used: a bad TOML file, a malformed flag, --mass with a user mapping."""


@dataclass(frozen=True)
class FMUMapping:
    """The FMU variables of a scenario agent's state and inputs (``None``: discovered) and its parameters."""

    state: tuple[str, ...] | None
    inputs: tuple[str, ...] | None
    parameters: dict = field(default_factory=dict)
    source: str = "cwh"  # "cwh", "user" (flags / TOML), "discovered"

    @property
    def is_cwh(self) -> bool:
        return self.source == "cwh"

    def with_parameters(self, **overrides) -> "FMUMapping":
        return FMUMapping(self.state, self.inputs, {**self.parameters, **overrides}, self.source)

    def describe(self) -> dict:
        return {"source": self.source, "state": None if self.state is None else list(self.state),
                "inputs": None if self.inputs is None else list(self.inputs), "parameters": dict(self.parameters)}


def cwh_mapping(mass: float = DEFAULT_MASS) -> FMUMapping:
    from rta_service.fmu import CWH_INPUTS, CWH_STATE

    return FMUMapping(tuple(CWH_STATE), tuple(CWH_INPUTS), {"m": float(mass), "n": CWH_N}, "cwh")


def names(flag: str, text: str | None) -> tuple[str, ...] | None:
    """``"a,b, c"`` -> ``("a", "b", "c")``; ``None`` stays ``None``."""
    if text is None:
        return None
    out = tuple(s.strip() for s in str(text).split(",") if s.strip())
    if not out:
        raise MappingError(f"{flag}: give comma-separated FMU variable names, got {text!r}")
    return out


def parameter_flags(items) -> dict:
    """``["m=12", "A=[1,2]"]`` (``--fmu-param``) -> ``{"m": 12.0, "A": [1.0, 2.0]}``."""
    import json

    out = {}
    for item in items or []:
        key, sep, value = str(item).partition("=")
        if not sep or not key.strip():
            raise MappingError(f"--fmu-param: expected NAME=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except ValueError:
            raise MappingError(f"--fmu-param {key.strip()}: {value!r} is not a number (or a JSON list of numbers)") from None
    return out


def read_toml(path) -> dict:
    """The ``[fmu]`` table of a TOML file (``state``, ``inputs``, ``parameters``)."""
    import tomllib

    p = pathlib.Path(path)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MappingError(f"--fmu-map: {p} not found") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise MappingError(f"--fmu-map: {p} is not valid TOML: {exc}") from None
    table = doc.get("fmu")
    if not isinstance(table, dict):
        raise MappingError(f"--fmu-map: {p} has no [fmu] table (keys: state, inputs, parameters)")
    unknown = sorted(set(table) - {"state", "inputs", "parameters"})
    if unknown:
        raise MappingError(f"--fmu-map: {p}: unknown key(s) {', '.join(unknown)} in [fmu] (state, inputs, parameters)")
    for key in ("state", "inputs"):
        v = table.get(key)
        if v is not None and not (isinstance(v, list) and v and all(isinstance(s, str) and s for s in v)):
            raise MappingError(f"--fmu-map: {p}: [fmu] {key} must be a non-empty list of variable names, got {v!r}")
    params = table.get("parameters", {})
    if not isinstance(params, dict):
        raise MappingError(f"--fmu-map: {p}: [fmu.parameters] must be a table NAME = VALUE")
    return table


def choose(fmu_path, *, state=None, inputs=None, parameters=None, map_file=None, mass=None) -> FMUMapping:
    """The mapping for ``fmu_path`` (see the module docstring); ``mass`` ``None``: not given."""
    table = read_toml(map_file) if map_file else {}
    st = state if state is not None else (tuple(table["state"]) if table.get("state") else None)
    ins = inputs if inputs is not None else (tuple(table["inputs"]) if table.get("inputs") else None)
    params = {**table.get("parameters", {}), **(parameters or {})}
    if map_file or st is not None or ins is not None or params:
        if mass is not None:
            raise MappingError("--mass sets the bundled CWH FMU's parameter m; with --fmu-map/--fmu-state/"
                               "--fmu-inputs/--fmu-param set your FMU's own parameters with --fmu-param NAME=VALUE")
        return FMUMapping(st, ins, params, "user")
    if fmu_path is None or _has_cwh_variables(fmu_path):
        return cwh_mapping(DEFAULT_MASS if mass is None else mass)
    if mass is not None:
        raise MappingError(f"--mass sets the bundled CWH FMU's parameter m; {pathlib.Path(fmu_path).name} has no "
                           "CWH variables: set its own parameters with --fmu-param NAME=VALUE")
    return FMUMapping(None, None, {}, "discovered")


def _has_cwh_variables(path) -> bool:
    """Whether the FMU has the bundled CWH FMU's variable names (read from modelDescription.xml alone)."""
    from rta_service.fmu import CWH_INPUTS, CWH_STATE
    from rta_service.fmu.model import inspect_archive, read_description

    p = pathlib.Path(path)
    inspect_archive(p)  # FMUNotFoundError / FMUFormatError for a missing or broken file, before anything runs
    have = {v.name for v in read_description(p).modelVariables}
    return set(CWH_STATE) | set(CWH_INPUTS) | {"m", "n"} <= have

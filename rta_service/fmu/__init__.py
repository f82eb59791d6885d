"""FMI co-simulation plants: build the bundled C FMUs, wrap any FMI 2.0 or 3.0 FMU as a propagator or plant.

- :func:`build_fmu` compiles ``fmu/<model>`` (``cwh``: Clohessy-Wiltshire
  deputy, FMI 2.0 or 3.0; ``msd``: mass-spring-damper without FMU-state
  support, FMI 2.0) into a cached ``.fmu``.
- :class:`FMUPropagator` / :class:`FMUPlant` drive any FMI 2.0 or 3.0
  co-simulation FMU through fmpy, configured by variable names (or by what
  its ``ModelStructure`` lists)
  (``prop.mode`` is ``"rewind"`` or ``"reinit"``, ``prop.fmi_version``
  ``"2.0"`` or ``"3.0"``, ``prop.rollout_engine`` ``"xla"`` (a rollout is one
  XLA program with an FFI custom call per step) or ``"python"``).

What lives where (each module one idea; the public names are the ones below):

- ``errors``: the exception classes (all :class:`FMUError`).
- ``build``: compiling the bundled FMU sources and the XLA FFI handler (cached by fingerprint).
- ``model``: the FMU's files and ``modelDescription.xml`` alone, no binary
  loaded: the load checks, and the configuration by names resolved into
  variables by role, the mode and the state setters (how ``x0`` is placed).
- ``discovery``: the state vector and the inputs from the ``ModelStructure``
  when they are not named (``FMUPropagator("plant.fmu")``).
- ``layout``: scalars and FMI 3 arrays as flat float64 vectors (row-major),
  sizes from structural parameters.
- ``step_size``: which ``doStep`` sizes the FMU can take (fixed internal
  step, ``canHandleVariableCommunicationStepSize``, DefaultExperiment).
- ``bindings``: what differs between FMI 2.0 and 3.0 (loading, raw ctypes
  calls with one signature, function names, logging).
- ``instance``: one instantiated FMU, its value references and buffers, every
  FMI status check, and the one stepping helper (set inputs, ``doStep``, get
  state; status and finiteness checked).
- ``engines``: the rollout loop in Python and as one XLA program, the
  trajectory's finiteness check, their compiled backups (in the one backup
  cache of :mod:`rta_service.propagators`, shared with ``ExternalPropagator``).
- ``xla_rollout``: the XLA program and the FFI handler's registration.
- ``propagator``: :class:`FMUPropagator` / :class:`FMUPlant` composing the
  above: the modes (rewind / reinit), the session around each rollout, the
  plant's live state, snapshots.
- ``cli``: ``rta-service fmu build``.
"""

from rta_service.propagators import jitted_backup  # the one backup cache, re-exported

from .build import available_models, build_fmu, default_cache_dir, source_dir
from .errors import (
    FMUBuildError,
    FMUCallError,
    FMUError,
    FMUFormatError,
    FMUKindError,
    FMUNonFiniteError,
    FMUPlacementError,
    FMUNotFoundError,
    FMUPlatformError,
    FMUStepSizeError,
    FMUStepSizeWarning,
    FMUVariableError,
    FMUVersionUnavailableError,
)
from .propagator import FMUPlant, FMUPropagator, FMUSnapshot

CWH_STATE = ["x", "y", "z", "vx", "vy", "vz"]
CWH_INPUTS = ["Fx", "Fy", "Fz"]


def cwh_propagator(out_dir=None, *, m: float = 12.0, n: float = 0.001027, plant: bool = False, fmi_version: str = "2.0",
                   **kwargs) -> FMUPropagator:
    """Build (cached) the CWH FMU (FMI ``fmi_version``) and wrap it: state ``x..vz``, inputs ``Fx..Fz``."""
    cls = FMUPlant if plant else FMUPropagator
    params = {"m": m, "n": n, **kwargs.pop("parameters", {})}
    return cls(build_fmu(out_dir, fmi_version=fmi_version), state=CWH_STATE, inputs=CWH_INPUTS, parameters=params, **kwargs)


__all__ = [
    "FMUPropagator",
    "FMUPlant",
    "FMUSnapshot",
    "build_fmu",
    "source_dir",
    "default_cache_dir",
    "available_models",
    "cwh_propagator",
    "jitted_backup",
    "CWH_STATE",
    "CWH_INPUTS",
    "FMUError",
    "FMUNotFoundError",
    "FMUFormatError",
    "FMUKindError",
    "FMUPlatformError",
    "FMUVariableError",
    "FMUCallError",
    "FMUNonFiniteError",
    "FMUPlacementError",
    "FMUBuildError",
    "FMUVersionUnavailableError",
    "FMUStepSizeError",
    "FMUStepSizeWarning",
]

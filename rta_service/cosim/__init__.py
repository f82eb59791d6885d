"""Co-simulation: FMU plants as the truth model, decisions by local filters or over the RTA service.

- :class:`FMUScenarioPlant`: one FMU instance per agent of a zoo scenario.
- :class:`FMUMapping` / :func:`choose_mapping`: which FMU variables are the scenario's state and inputs
  (the bundled CWH FMU's, a user's from ``--fmu-map`` / ``--fmu-state`` ..., or discovered).
- :func:`run_local`: filters in this process, implicit kinds on FMU trajectories.
- :func:`run_service`: every decision through the Zenoh service (:class:`~rta_service.service.client.RTAClient`).
- :class:`ServiceProcess` / :func:`connect_or_start`: the service as a child process.
- ``rta-service cosim`` and ``rta-service demo`` (:mod:`rta_service.cosim.cli`).
"""

from .mapping import FMUMapping, MappingError
from .mapping import choose as choose_mapping
from .plant import FMUScenarioPlant
from .runner import RecordingPropagator, describe, run_local, run_service, write_outputs
from .service import ServiceError, ServiceProcess, connect_or_start, endpoint, free_port

__all__ = [
    "FMUMapping",
    "FMUScenarioPlant",
    "MappingError",
    "choose_mapping",
    "RecordingPropagator",
    "ServiceError",
    "ServiceProcess",
    "connect_or_start",
    "describe",
    "endpoint",
    "free_port",
    "run_local",
    "run_service",
    "write_outputs",
]

"""Where the ``rta_sidecar`` plugin used to live; kept so that existing imports keep working.

The plugin is now :mod:`rta_service_testing.pytest_plugin` (the ``pytest11`` entry point names it):
a module under ``rta_service`` runs ``rta_service/__init__``, which imports JAX, in every pytest
session of every project that installs rta-service. Import :class:`SidecarError` and
:func:`start_sidecar` from :mod:`rta_service_testing.sidecar`; ``-p rta_service.testing.pytest_plugin``
still registers the fixture (register one of the two modules, not both).
"""

from rta_service_testing.pytest_plugin import pytest_runtest_makereport, rta_sidecar  # noqa: F401
from rta_service_testing.sidecar import LOG_TAIL, READY_TIMEOUT, Sidecar, SidecarError, free_port, start_sidecar  # noqa: F401

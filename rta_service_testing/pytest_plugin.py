"""The ``rta_sidecar`` pytest fixture: integration tests against a real ``rta-service serve``.

Installed with the package (entry point ``pytest11``, name ``rta_service``), so a project that
depends on ``rta-service`` gets the fixture in its own tests without any import::

    def test_my_loop_stays_safe(rta_sidecar):
        client = rta_sidecar(filter="mypkg.safety:make")       # or scenario="integrator"
        r = client.filter("agent", [9.0, 1.1], [1.0], dt=0.05)
        assert r.u[0] < 0

``rta_sidecar(...)`` starts ``rta-service serve`` on a free loopback port, waits until it decides
and returns a connected :class:`~rta_service.service.client.RTAClient` (see
:func:`rta_service_testing.sidecar.start_sidecar` for the arguments, the ``PYTHONPATH`` and
:class:`~rta_service_testing.sidecar.SidecarError`). At the end of the test every client is closed
and every service stopped (SIGTERM, then SIGKILL), whatever the test did. When the test fails, each
service's log (its stdout and stderr) is attached to the report as a section ``rta-service <svc> log``.

This module is loaded in every pytest session of every project that installs rta-service, so it
lives outside ``rta_service`` (whose ``__init__`` imports JAX) and imports nothing heavy: JAX and
the client are imported when a test first starts a sidecar.
"""

from __future__ import annotations

import pytest

from rta_service_testing.sidecar import LOG_TAIL, Sidecar, start_sidecar

_STARTED = pytest.StashKey[list]()


@pytest.fixture
def rta_sidecar(request, tmp_path_factory):
    """A factory: ``rta_sidecar(scenario=... | filter=... | config=..., service="rta", args=(), env=None)``
    starts a real service and returns a connected RTAClient (``.sidecar`` on the factory: the last one)."""
    started: list[Sidecar] = []
    request.node.stash[_STARTED] = started
    log_dir = str(tmp_path_factory.mktemp("rta-sidecar"))

    def start(**kwargs):
        kwargs.setdefault("log_dir", log_dir)
        kwargs.setdefault("rootdir", str(request.config.rootpath))
        car, client = start_sidecar(**kwargs)
        started.append(car)
        start.sidecar = car
        return client

    start.sidecar = None
    try:
        yield start
    finally:
        for car in started:
            car.stop()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """On a failed test, each of its services' logs as a report section."""
    outcome = yield
    report = outcome.get_result()
    if report.failed:
        for car in item.stash.get(_STARTED, []):
            report.sections.append((f"rta-service {car.service} log ({report.when})", car.log()[-LOG_TAIL * 4:]))

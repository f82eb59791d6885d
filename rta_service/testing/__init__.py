"""Testing helpers for users of rta-service. They live in the top-level package :mod:`rta_service_testing`
(which never imports JAX): the ``rta_sidecar`` pytest fixture (registered by the ``pytest11`` entry point
on install) and :func:`rta_service_testing.sidecar.start_sidecar`; :mod:`.pytest_plugin` re-exports them."""

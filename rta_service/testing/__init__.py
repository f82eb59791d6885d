"""Testing helpers for users of rta-service: the ``rta_sidecar`` pytest fixture (:mod:`.pytest_plugin`,
registered by the ``pytest11`` entry point on install)."""

"""rta-service's process and testing helpers that never import JAX.

A top-level package of its own because importing anything under ``rta_service`` runs
``rta_service/__init__``, which imports JAX and enables float64 (1 to 2 s). What must stay light lives
here, standard library only (and pytest for the plugin):

* :mod:`.child_process`: a child process waited on by its output (start, wait for its READY line,
  read its log, always stop), which the test helpers, the bridges' loopback processes, the
  co-simulation's service and the sidecar fixture share;
* :mod:`.sidecar`: ``rta-service serve`` on a free loopback port with a connected client
  (:func:`~.sidecar.start_sidecar`, which imports the client, and so JAX, only when called);
* :mod:`.pytest_plugin`: the ``rta_sidecar`` fixture, registered by the ``pytest11`` entry point in
  every pytest session of a project that installs rta-service, so it must cost that session nothing.
"""

"""The RTA service: safety filters served over Eclipse Zenoh.

Modules: ``protocol`` (pure message codecs and validation), ``config``
(TOML configuration), ``scenario`` (the scenario protocol the service needs),
``streams`` (state assembly and the watchdog), ``server`` (Zenoh session
handling), ``router`` (a Python Zenoh router), ``cli`` (``serve`` and
``router`` commands). The client lives in :mod:`rta_service.client`.
"""

from rta_service.service.protocol import PROTOCOL_VERSION, ProtocolError

__all__ = ["PROTOCOL_VERSION", "ProtocolError"]

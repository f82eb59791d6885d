"""The Python client's former import path, kept because docs named it: the client now lives
beside the protocol it speaks, in :mod:`rta_service.service.client` (import it from there)."""

from rta_service.service.client import FilterReply, RTAClient, RTAError, RTARequestError, RTATimeout, RTAUnavailable

__all__ = ["FilterReply", "RTAClient", "RTAError", "RTARequestError", "RTATimeout", "RTAUnavailable"]

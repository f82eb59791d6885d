"""Freeze a started service's start-up objects out of the cyclic garbage collector's reach.

Why: a full collection walks every tracked object, and a service's start-up (JAX, the filters,
their compiled code) leaves hundreds of thousands of them that live as long as it does: each full
collection then takes tens of ms from the decisions. Frozen (``gc.freeze``, O(1)), a full
collection walks only what came after. No ``gc.collect()`` first: it costs a few hundred ms with
JAX loaded, on every in-process start in a test suite; garbage frozen with the rest waits until the
last started host of the process stops and unfreezes (:func:`release`), then it is collected as
usual. A count per process, so several hosts in one process (benches, tests) nest.
"""

from __future__ import annotations

import gc
import threading

_lock = threading.Lock()
_holders = 0  # started hosts of this process: the start-up objects stay frozen while any runs


def hold() -> None:
    """A host started: freeze every object alive now."""
    global _holders
    with _lock:
        _holders += 1
        gc.freeze()


def release() -> None:
    """A host stopped: the last one unfreezes."""
    global _holders
    with _lock:
        _holders = max(0, _holders - 1)
        if _holders == 0:
            gc.unfreeze()

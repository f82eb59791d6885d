"""The transport's worker loop, with an optional busy-poll that keeps the deciding thread hot.

A thread that blocks on a queue between requests sleeps: its CPU halts (on a VM it goes back
to the hypervisor), other work runs there, and the next decision starts with cold caches and
branch predictors. Measured in one process on this project's 2-core VM (inspection filter,
``handle_filter``): 61 µs p50 back-to-back, 234 µs after each 0.9 ms sleep. At 1 kHz every
request is such a cold call.

:func:`run_in_order` handles a queue's items in arrival order. With ``spin_s > 0`` the thread,
once the queue is empty, polls it for up to ``spin_s`` before it blocks: a request that comes
within the window is taken by a thread that never slept. The window restarts after every item,
so a steady loop at a period shorter than ``spin_s`` keeps one CPU busy (about a core at any
rate above ``1 / spin_s``; docs/configuration.md, ``[service] spin_us``), and an idle service
blocks again ``spin_s`` after its last request (no CPU while idle).

The poll lets go of the GIL on every turn (``time.sleep(0)``): the Zenoh thread that enqueues
(an ``indirect=False`` callback) needs it to hand the next item over, and would otherwise wait
for the interpreter's switch interval (5 ms).
"""

from __future__ import annotations

import queue
import time
from typing import Any, Callable

STOP = None  # put on the queue: the worker returns once the items before it are handled


def run_in_order(items: "queue.SimpleQueue", spin_s: float = 0.0) -> None:
    """Handle ``(handle, item)`` pairs in arrival order until :data:`STOP`, busy-polling for up to
    ``spin_s`` after each before blocking. The handlers catch everything themselves (no exception
    leaves a Zenoh callback), so one bad item never ends the worker."""
    empty, get_nowait, sleep, clock = items.empty, items.get_nowait, time.sleep, time.perf_counter
    while True:
        if spin_s > 0.0 and empty():
            end = clock() + spin_s
            while empty() and clock() < end:
                sleep(0)  # the GIL goes for a moment: the enqueuing thread needs it
        pair = get_nowait() if not empty() else items.get()
        if pair is STOP:
            return
        handle, item = pair
        del pair
        handle(item)
        # dropped now, not at the next item: a Zenoh query answers its client (the final reply)
        # only once the last reference to it is gone
        del handle, item


def enqueue(items: "queue.SimpleQueue", handle: Callable[[Any], None]) -> Callable[[Any], None]:
    """A Zenoh callback body that only puts ``(handle, item)`` on ``items`` (built here, not in a loop:
    each callback keeps its own ``handle``)."""
    put = items.put
    return lambda item: put((handle, item))

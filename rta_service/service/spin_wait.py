"""The low-latency option's deciding thread: it busy-polls for the next query before it blocks.

A thread that blocks between requests sleeps: its CPU halts (on a VM it goes back to the
hypervisor), other work runs there, and the next decision starts with cold caches and branch
predictors. Measured in one process on this project's 2-core VM, loaded by other work (load
average 8 to 10; inspection filter, ``ServiceHost.handle_filter``, p50): 59 µs back-to-back, 226 µs after each 0.9 ms sleep, 110 µs
after 0.9 ms of busy-polling an empty Zenoh channel, 225 µs after 0.9 ms of ``time.sleep(0)``
turns (a system call on every turn is as cold as sleeping). At 1 kHz every request is a call
after such a pause.

:func:`serve_hot` takes queries from a Zenoh FIFO channel (``declare_queryable(key,
zenoh.handlers.FifoChannel(n))``): Zenoh's receiving thread pushes into it without Python's GIL,
and ``try_recv`` gives the GIL back on every turn without a system call, so the other Python
threads still run while this one polls. After each query it polls for up to ``spin_s`` and then
blocks in ``recv``: a steady loop whose period is shorter than ``spin_s`` keeps one CPU busy; an
idle service blocks again ``spin_s`` after its last query (no CPU while idle).
"""

from __future__ import annotations

import logging
import time
from typing import Any, Callable

log = logging.getLogger("rta_service.service")

# What zenoh-python 1.x's channel handler raises (a ``zenoh.ZError``) from ``try_recv`` and ``recv`` once
# its channel is closed and drained: its queryable undeclared, or its session closed (the channel
# library's "disconnected" error; tests/test_low_latency.py pins it to the installed zenoh)
CLOSED_MESSAGE = "channel is empty and closed"


def channel_closed(exc: BaseException) -> bool:
    """Whether a receive error says the channel is closed: the one way the thread is meant to end."""
    return str(exc) == CLOSED_MESSAGE


def serve_hot(queryable: Any, handle: Callable[[Any], None], spin_s: float) -> None:
    """Hand every query of ``queryable`` (a FIFO-channel one) to ``handle``, in arrival order,
    busy-polling for up to ``spin_s`` after each before blocking; returns once the queryable is
    undeclared or its session closed (its channel closed: quietly, whether the thread was spinning
    or blocked). Any other receive error is logged and ends the thread (receiving is then broken:
    going on would log it at every turn). ``handle`` catches everything itself (no exception leaves
    a Zenoh callback), so one bad query never ends the thread."""
    # the handler's own methods, not the queryable's: a recv on the queryable holds it borrowed, so
    # undeclaring it from another thread would fail ("Already borrowed") and the channel stay open
    channel = queryable.handler
    try_recv, recv, clock = channel.try_recv, channel.recv, time.perf_counter
    while True:
        try:
            query = try_recv()
            if query is None:
                end = clock() + spin_s
                while query is None and clock() < end:
                    query = try_recv()  # no system call; the GIL goes and comes back
                if query is None:
                    query = recv()  # blocks (without the GIL) until a query or the close
        except Exception as exc:  # noqa: BLE001 - zenoh.ZError, whose closed case is the normal end
            if not channel_closed(exc):
                log.exception("hot filter thread: receiving a query failed; the thread ends, so this "
                              "service answers no filter query until it is restarted")
            return
        try:
            handle(query)
        except Exception:  # noqa: BLE001 - the handlers catch their own; this is the last guard
            log.exception("hot filter thread: a query's handler failed")
        # dropped now, not at the next query: Zenoh sends the query's final reply (the client's get
        # returns) only once the last reference to it is gone
        del query
